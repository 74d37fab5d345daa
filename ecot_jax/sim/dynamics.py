"""Kinematic dynamics of the tabletop: the gripper moves by the commanded deltas inside its
workspace, grasps only what its closing fingers surround at the right height, carries what it
holds, and what it lets go of falls onto what is below it: a container, the table, or the floor.

Owns `SimState` (the whole world state at one step) and `advance(state, action)`. No contact
forces: pickable objects are pushed out of the way by the fingers (and can be pushed off the
table), containers are too heavy to move, objects never push each other.

Conventions: pose `[x, y, z, roll, pitch, yaw]` of the tool centre point (TCP; world frame, m
and rad), opening in [0, 1] (1 = open), object positions are the centre of the object's
footprint at its bottom (z = 0 on the table). The action is Bridge's: `[dx, dy, dz, droll,
dpitch, dyaw, gripper]`, the gripper absolute (> 0.5 opens, otherwise closes).

>>> import numpy as np
>>> from ecot_jax.sim.world import TableObject
>>> state = SimState.initial([TableObject("block", "red", (0.35, 0.0, 0.0))],
...                          np.array([0.35, 0.0, 0.02, 0.0, 0.0, 0.0]))
>>> for _ in range(2):
...     events = advance(state, np.array([0, 0, 0, 0, 0, 0, 0.0]))   # close around the block
>>> state.held, round(state.opening, 3), events
(0, 0.6, ['grasped the red block'])
>>> events = advance(state, np.array([0, 0, 0.05, 0, 0, 0, 0.0]))   # lift: it follows
>>> round(state.objects[0].position[2], 3)
0.05
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ecot_jax.sim.world import TABLE_X, TABLE_Y, TableObject, finger_gap, hold_opening

# TCP limits (m): a little past the table's sides, so things can be carried off it.
WORKSPACE_LIMITS = np.array([[0.10, 0.70], [-0.45, 0.45], [0.01, 0.35]])
TILT_LIMIT = 0.6            # |roll|, |pitch| (rad)
MAX_STEP = 0.06             # per-axis translation per step (m)
MAX_TURN = 0.3              # per-axis rotation per step (rad)
GRIPPER_RATE = 0.3          # opening change per step
# The object's centre must be this close to the TCP axis (m). 18 mm, not a tighter 12: the policy
# reads the gripper and the target off 64 patches of 28 px (~5 cm each at the target), so a
# grasp should forgive a few mm (docs/results.md, "The world the base is trained for").
GRASP_RADIUS = 0.018
GRASP_HEIGHT = 0.4          # |TCP z - object mid-height| <= this fraction of its height
DROP_HEIGHT = 0.03          # a fall longer than this is a drop (m)
FINGER_RADIUS = 0.006       # fingers as discs in the table plane (m)
FINGER_DEPTH = 0.01         # fingertips reach this far below the TCP (m)
OFF_TABLE = -1              # `support` of an object that fell off the table
ON_TABLE = None             # `support` of an object resting on the table (or held)


def container_floor(container: TableObject) -> float:
    """Height (m) at which something put in/on `container` rests."""
    return container.position[2] + (0.005 if container.kind == "bowl" else container.height)


def _inner_radius(container: TableObject) -> float:
    return container.radius * (0.82 if container.kind == "bowl" else 1.0)


@dataclasses.dataclass
class SimState:
    """The world at one step. `support[i]`: index of the container object i rests in/on,
    ON_TABLE (None) or OFF_TABLE (-1). `steps` counts `advance` calls."""

    pose: np.ndarray                    # f64[6]
    opening: float
    objects: list[TableObject]
    support: list[int | None]
    held: int | None = None
    steps: int = 0
    fallen: list[tuple[int, float]] = dataclasses.field(default_factory=list)   # (object, height) this step

    @classmethod
    def initial(cls, objects, pose, opening: float = 1.0) -> "SimState":
        return cls(np.asarray(pose, np.float64).copy(), float(opening), list(objects),
                   [ON_TABLE] * len(objects))

    def copy(self) -> "SimState":
        return dataclasses.replace(self, pose=self.pose.copy(), objects=list(self.objects),
                                   support=list(self.support), fallen=list(self.fallen))

    @property
    def proprio(self) -> np.ndarray:
        """f32[7] `[x, y, z, roll, pitch, yaw, opening]`, Bridge's `observation/state`."""
        return np.concatenate([self.pose, [self.opening]]).astype(np.float32)

    def on_table(self, index: int) -> bool:
        return self.support[index] != OFF_TABLE


def _over_table(x: float, y: float) -> bool:
    return TABLE_X[0] <= x <= TABLE_X[1] and TABLE_Y[0] <= y <= TABLE_Y[1]


def _fingers(pose: np.ndarray, opening: float) -> np.ndarray:
    """Centres f64[2, 2] of the two fingers in the table plane."""
    offset = finger_gap(opening) / 2 + 0.004
    c, s = math.cos(pose[5]), math.sin(pose[5])
    side = np.array([-s, c])
    return np.stack([pose[:2] + offset * side, pose[:2] - offset * side])


def _graspable(state: SimState) -> int | None:
    """The pickable object the fingers surround at the right height (the nearest one)."""
    best, best_distance = None, GRASP_RADIUS
    for index, obj in enumerate(state.objects):
        if obj.is_container or not state.on_table(index):
            continue
        distance = float(np.hypot(obj.position[0] - state.pose[0], obj.position[1] - state.pose[1]))
        mid = obj.position[2] + obj.height / 2
        if distance <= best_distance and abs(state.pose[2] - mid) <= GRASP_HEIGHT * obj.height:
            best, best_distance = index, distance
    return best


def _rest_on(state: SimState, index: int) -> tuple[float, int | None]:
    """Where object `index` lands if let go now: (rest height, support)."""
    obj = state.objects[index]
    x, y = obj.position[0], obj.position[1]
    for other, container in enumerate(state.objects):
        if other != index and container.is_container and state.on_table(other):
            if np.hypot(x - container.position[0], y - container.position[1]) <= _inner_radius(container):
                return container_floor(container), other
    if _over_table(x, y):
        return 0.0, ON_TABLE
    return -0.5, OFF_TABLE


def _release(state: SimState, events: list[str]) -> None:
    index = state.held
    obj = state.objects[index]
    rest, support = _rest_on(state, index)
    state.fallen.append((index, obj.position[2] - rest if support != OFF_TABLE else math.inf))
    state.objects[index] = obj.moved_to((obj.position[0], obj.position[1], rest))
    state.support[index] = support
    state.held = None
    where = ("off the table" if support == OFF_TABLE else "on the table" if support is None
             else f"{'in' if state.objects[support].kind == 'bowl' else 'on'} "
                  f"{state.objects[support].phrase}")
    events.append(f"released {obj.phrase} {where}")


def _push(state: SimState, before: np.ndarray, events: list[str]) -> None:
    """Fingers low enough to touch a pickable object push it out of their way: ahead of them
    along their motion when they moved through it (swept, so a fast finger cannot tunnel
    through), radially away when they only opened or closed onto it."""
    fingertip = state.pose[2] - FINGER_DEPTH
    for start, finger in zip(before, _fingers(state.pose, state.opening)):
        motion = finger - start
        length = float(np.linalg.norm(motion))
        for index, obj in enumerate(state.objects):
            if index == state.held or obj.is_container or not state.on_table(index):
                continue
            if fingertip >= obj.position[2] + obj.height:
                continue
            centre = np.array(obj.position[:2])
            reach = obj.radius + FINGER_RADIUS
            if length > 1e-9:
                unit = motion / length
                along = float((centre - start) @ unit)
                lateral = (centre - start) - along * unit
                side = float(np.linalg.norm(lateral))
                if side >= reach or along < 0.0 or along >= length + math.sqrt(reach ** 2 - side ** 2):
                    continue
                x, y = finger + lateral + unit * (math.sqrt(reach ** 2 - side ** 2) + 1e-4)
            else:
                away = centre - finger
                distance = float(np.linalg.norm(away))
                if distance >= reach:
                    continue
                direction = away / distance if distance > 1e-9 else np.array([1.0, 0.0])
                x, y = finger + direction * (reach + 1e-4)
            state.objects[index] = obj.moved_to((x, y, obj.position[2]))
            events.append(f"pushed {obj.phrase}")
            if not _over_table(x, y):
                state.objects[index] = obj.moved_to((x, y, -0.5))
                state.support[index] = OFF_TABLE
                state.fallen.append((index, math.inf))
                events.append(f"knocked {obj.phrase} off the table")


def advance(state: SimState, action: np.ndarray) -> list[str]:
    """Apply one action f[7] to `state` in place; returns what happened, in words."""
    action = np.asarray(action, np.float64)
    events: list[str] = []
    state.fallen = []
    delta = np.concatenate([np.clip(action[:3], -MAX_STEP, MAX_STEP),
                            np.clip(action[3:6], -MAX_TURN, MAX_TURN)])
    pose = state.pose + delta
    pose[:3] = np.clip(pose[:3], WORKSPACE_LIMITS[:, 0], WORKSPACE_LIMITS[:, 1])
    pose[3:5] = np.clip(pose[3:5], -TILT_LIMIT, TILT_LIMIT)
    pose[5] = (pose[5] + math.pi) % (2 * math.pi) - math.pi
    moved = pose - state.pose
    fingers_before = _fingers(state.pose, state.opening)
    state.pose = pose
    if state.held is not None:                      # a held object rides with the gripper
        obj = state.objects[state.held]
        yaw = obj.yaw + moved[5] if obj.kind == "block" else obj.yaw
        state.objects[state.held] = dataclasses.replace(
            obj, position=tuple(float(p) for p in np.array(obj.position) + moved[:3]), yaw=float(yaw))

    opening_goal = 1.0 if action[6] > 0.5 else 0.0
    step = float(np.clip(opening_goal - state.opening, -GRIPPER_RATE, GRIPPER_RATE))
    opening = state.opening + step
    if step < 0:
        if state.held is not None:
            opening = max(opening, hold_opening(state.objects[state.held]))
        else:
            index = _graspable(state)
            if index is not None and opening <= hold_opening(state.objects[index]) + 1e-9:
                obj = state.objects[index]
                # Closing fingers centre the object between them (and square a block to them).
                yaw = obj.yaw
                if obj.kind == "block":
                    quarter = math.pi / 2
                    yaw = state.pose[5] + quarter * round((obj.yaw - state.pose[5]) / quarter)
                state.objects[index] = dataclasses.replace(
                    obj, position=(float(state.pose[0]), float(state.pose[1]), obj.position[2]),
                    yaw=float(yaw))
                state.held, state.support[index] = index, ON_TABLE
                opening = hold_opening(obj)
                events.append(f"grasped {obj.phrase}")
    state.opening = float(np.clip(opening, 0.0, 1.0))
    if state.held is not None and state.opening > hold_opening(state.objects[state.held]) + 1e-6:
        _release(state, events)
    _push(state, fingers_before, events)
    state.steps += 1
    return events

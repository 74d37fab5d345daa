"""Scripted pick-and-place episodes: 7-d states, delta actions, instructions, object tracks.

Owns the robot's motion. One episode = wait, approach, descend, grasp, lift, carry, lower,
release, retreat, each a straight constant-speed segment, so the action at every step is a
function of what the image shows (where the gripper, its target and the container are, whether
the gripper holds the object) and of the instruction.

Conventions (Bridge's): `states[t] = [x, y, z, roll, pitch, yaw, opening]`, opening 1 = open,
0 = closed; `actions[t] = [states[t+1, :6] - states[t, :6], command]` with the absolute gripper
command (1 open, 0 close); the last action has zero motion. T states, T actions.

>>> import numpy as np
>>> from ecot_jax.sim.tasks import sample_task
>>> rng = np.random.default_rng(0)
>>> ep = script_pick_and_place(rng, sample_task(rng))
>>> ep.states.shape[1], ep.actions.shape == ep.states.shape, ep.phases[0], ep.phases[-1]
(7, True, 'wait', 'done')
>>> bool(np.allclose(ep.states[1:, :6] - ep.states[:-1, :6], ep.actions[:-1, :6], atol=1e-6))
True
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ecot_jax.sim.render import GripperPose
from ecot_jax.sim.tasks import Task
from ecot_jax.sim.world import Scene, TableObject

STEP_METRES = 0.04       # translation per step (Bridge-like 20-30 step episodes)
STEP_RADIANS = 0.15
PHASES = ("wait", "approach", "descend", "grasp", "lift", "carry", "lower", "release",
          "retreat", "done")


@dataclasses.dataclass(frozen=True)
class Episode:
    """A scripted episode; arrays have a leading time axis of length T."""

    scene: Scene
    target_index: int
    container_index: int
    instruction: str
    states: np.ndarray             # f32[T, 7]
    actions: np.ndarray            # f32[T, 7]
    phases: tuple[str, ...]        # phase of the action taken at each step; "done" at the end
    object_positions: np.ndarray   # f64[T, N, 3]

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[0])

    @property
    def target(self) -> TableObject:
        return self.scene.objects[self.target_index]

    @property
    def container(self) -> TableObject:
        return self.scene.objects[self.container_index]

    def objects_at(self, step: int) -> list[TableObject]:
        return [obj.moved_to(self.object_positions[step, i])
                for i, obj in enumerate(self.scene.objects)]

    def gripper_at(self, step: int) -> GripperPose:
        state = self.states[step]
        return GripperPose(tuple(float(v) for v in state[:3]), float(state[5]), float(state[6]))


def _grasp_yaw(current: float, obj: TableObject) -> float:
    """A block can be grasped across either pair of faces: take the one nearest the current yaw."""
    if obj.kind != "block":
        return current
    quarter = math.pi / 2
    return obj.yaw + quarter * round((current - obj.yaw) / quarter)


def _hold_opening(obj: TableObject) -> float:
    """Opening at which the fingers touch the object (inverse of GripperPose.finger_gap)."""
    return (2 * obj.radius - 0.008) / 0.06


def script_pick_and_place(rng: np.random.Generator, task: Task) -> Episode:
    """Put `task.target` in/on `task.container`."""
    scene, target_index, container_index = task.scene, task.target_index, task.container_index
    target, container = task.target, task.container
    instruction = task.instruction

    pose = np.array([rng.uniform(0.26, 0.40), rng.uniform(-0.10, 0.10), rng.uniform(0.12, 0.18),
                     0.0, 0.0, rng.uniform(-0.3, 0.3)])
    grasp_z = target.height / 2
    hover_z = grasp_z + rng.uniform(0.06, 0.08)
    carry_z = rng.uniform(0.11, 0.14)
    floor = 0.005 if container.kind == "bowl" else container.height
    place_z = floor + target.height / 2
    tx, ty, _ = target.position
    cx, cy, _ = container.position
    # The carry arcs sideways through a raised midpoint and the retreat heads back towards the
    # start, so the path is not planar: a camera fit on one episode's points is well posed.
    side = np.array([ty - cy, cx - tx]) / max(float(np.hypot(tx - cx, ty - cy)), 1e-6)
    mx, my = np.array([(tx + cx) / 2, (ty + cy) / 2]) + side * rng.choice([-1, 1]) * rng.uniform(0.03, 0.05)
    rx, ry = np.array([cx, cy]) + 0.35 * (pose[:2] - np.array([cx, cy]))
    yaw = _grasp_yaw(float(pose[5]), target)
    hold = _hold_opening(target)

    # (phase, goal pose or None to stay, gripper command, goal opening)
    plan = [("wait", None, 1.0, 1.0),
            ("approach", (tx, ty, hover_z, yaw), 1.0, 1.0),
            ("descend", (tx, ty, grasp_z, yaw), 1.0, 1.0),
            ("grasp", None, 0.0, hold),
            ("lift", (tx, ty, carry_z, yaw), 0.0, hold),
            ("carry", (mx, my, carry_z + rng.uniform(0.02, 0.04), yaw), 0.0, hold),
            ("carry", (cx, cy, carry_z, yaw), 0.0, hold),
            ("lower", (cx, cy, place_z, yaw), 0.0, hold),
            ("release", None, 1.0, 1.0),
            ("retreat", (rx, ry, place_z + rng.uniform(0.06, 0.09), yaw), 1.0, 1.0)]

    states, commands, phases = [], [], []
    opening = 1.0
    for phase, goal, command, goal_opening in plan:
        if goal is None:
            steps = 1 if phase == "wait" else 2
            waypoints = [pose.copy() for _ in range(steps)]
        else:
            goal_pose = np.array([goal[0], goal[1], goal[2], 0.0, 0.0, goal[3]])
            distance = float(np.linalg.norm(goal_pose[:3] - pose[:3]))
            turn = abs(float(goal_pose[5] - pose[5]))
            steps = max(2, math.ceil(max(distance / STEP_METRES, turn / STEP_RADIANS)))
            waypoints = [pose + (goal_pose - pose) * (k / steps) for k in range(steps)]
            pose = goal_pose
        for waypoint in waypoints:
            states.append(np.concatenate([waypoint, [opening]]))
            commands.append(command)
            phases.append(phase)
            opening += float(np.clip(goal_opening - opening, -0.3, 0.3))
    states.append(np.concatenate([pose, [opening]]))
    commands.append(commands[-1])
    phases.append("done")

    states_arr = np.array(states, np.float64)
    actions = np.zeros_like(states_arr)
    actions[:-1, :6] = states_arr[1:, :6] - states_arr[:-1, :6]
    actions[:, 6] = commands

    object_positions = _object_tracks(scene, target_index, states_arr, phases)
    return Episode(scene, target_index, container_index, instruction,
                   states_arr.astype(np.float32), actions.astype(np.float32), tuple(phases),
                   object_positions)


def _object_tracks(scene: Scene, target_index: int, states: np.ndarray,
                   phases: list[str]) -> np.ndarray:
    """Object positions per step: the target rides with the gripper from the end of the grasp
    until the release starts, then stays where it was put down."""
    positions = np.tile(np.array([o.position for o in scene.objects], np.float64),
                        (len(states), 1, 1))
    grasp_end = max(i for i, p in enumerate(phases) if p == "grasp") + 1
    release_start = phases.index("release")
    offset = states[grasp_end, :3] - positions[0, target_index]
    for t in range(len(states)):
        if grasp_end <= t <= release_start:
            positions[t, target_index] = states[t, :3] - offset
        elif t > release_start:
            positions[t, target_index] = positions[release_start, target_index]
    return positions

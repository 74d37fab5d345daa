"""The scripted expert: a reactive pick-and-place controller that acts in `TabletopEnv`, and the
recorder that turns its episodes into the arrays the synthetic datasets are written from.

Owns the robot's motion. Each call to `Expert.act(state)` reads the current world state (where
the gripper, the target and the container are, what is held) and moves one step towards the
goal of its current phase, re-planned from that state: wait, approach (above the target),
descend, grasp, lift, carry (through a raised sideways midpoint, so an episode's gripper path is
not planar and a camera fit on it is well posed), lower, release, retreat, done. A phase is
left when its goal is reached; when the world disagrees with the plan (the grasp closed on
nothing, the object slipped away) the expert goes back to approaching the target where it now is.
Motion is quantised per axis: each axis moves a full step (`STEP_METRES`, `STEP_RADIANS`) while
its goal is further than that, then a whole number of quanta (`QUANTUM_METRES`, ...), then the
residual below half a quantum. So each action dimension takes one of seven values (0, +-1, +-2,
+-3 quanta) or a small residual, and the action at every step is a function of what the image
shows and of the instruction. Why quantised: a policy decodes each action token by argmax over
256 bins; with straight constant-speed segments every segment has its own continuous velocity,
about half of all translation components are exactly 0, and an argmax over a blurred estimate of
a continuous value lands on the one bin that has mass: 0 (measured: a from-scratch baseline
then outputs zero motion whatever the image).

Recorded conventions (Bridge's): `states[t] = [x, y, z, roll, pitch, yaw, opening]`;
`actions[t] = [states[t+1, :6] - states[t, :6], command]` with the absolute gripper command
(1 open, 0 close); the last action has zero motion. T states, T actions, T phases.

>>> from ecot_jax.sim.tasks import suite_task
>>> episode = record_episode(TabletopEnv(render=False), 0, suite_task("in_distribution", 0))
>>> episode.phases[0], episode.phases[-1], episode.success
('wait', 'done', True)
>>> bool(np.allclose(episode.states[1:, :6] - episode.states[:-1, :6], episode.actions[:-1, :6], atol=1e-6))
True
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from ecot_jax.client.protocols import Observation, PolicyAct
from ecot_jax.sim.dynamics import MAX_STEP, MAX_TURN, SimState, container_floor
from ecot_jax.sim.env import TabletopEnv
from ecot_jax.sim.render import GripperPose
from ecot_jax.sim.tasks import Task
from ecot_jax.sim.world import Scene, TableObject

STEP_METRES = 0.03       # full per-axis translation per step (Bridge-like 25-45 step episodes)
QUANTUM_METRES = 0.01    # the quantum of the last steps before an axis reaches its goal
STEP_RADIANS = 0.15
QUANTUM_RADIANS = 0.05
# A full step stays inside the env's per-step limits, so the recorded action is the motion.
assert STEP_METRES <= MAX_STEP and STEP_RADIANS <= MAX_TURN
PHASES = ("wait", "approach", "descend", "grasp", "lift", "carry", "lower", "release",
          "retreat", "done")
_REACHED = 1e-6
MAX_EPISODE_STEPS = 200


@dataclasses.dataclass(frozen=True)
class Episode:
    """A recorded expert episode; arrays have a leading time axis of length T."""

    task: Task
    seed: int                      # the env seed: cameras and start pose (`env.episode_cameras`)
    view: str
    poses: np.ndarray              # f64[T, 7] the env's exact [x, y, z, roll, pitch, yaw, opening]
    actions: np.ndarray            # f32[T, 7]
    phases: tuple[str, ...]        # phase of the action taken at each step; "done" at the end
    object_positions: np.ndarray   # f64[T, N, 3]
    object_yaws: np.ndarray        # f64[T, N]
    success: bool

    @property
    def scene(self) -> Scene:
        return self.task.scene

    @property
    def target_index(self) -> int:
        return self.task.target_index

    @property
    def container_index(self) -> int:
        return self.task.container_index

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def states(self) -> np.ndarray:
        """f32[T, 7]: Bridge's `observation/state` as recorded."""
        return self.poses.astype(np.float32)

    @property
    def num_steps(self) -> int:
        return int(self.poses.shape[0])

    @property
    def target(self) -> TableObject:
        return self.scene.objects[self.target_index]

    @property
    def container(self) -> TableObject:
        return self.scene.objects[self.container_index]

    def objects_at(self, step: int) -> list[TableObject]:
        return [dataclasses.replace(obj, position=tuple(float(p) for p in self.object_positions[step, i]),
                                    yaw=float(self.object_yaws[step, i]))
                for i, obj in enumerate(self.scene.objects)]

    def gripper_at(self, step: int) -> GripperPose:
        state = self.poses[step]
        return GripperPose(tuple(float(v) for v in state[:3]), float(state[5]), float(state[6]))


def quantised_step(error: np.ndarray, step: float, quantum: float) -> np.ndarray:
    """The per-axis motion towards a goal `error` away: a full `step` while further than that,
    then the nearest whole number of quanta, then (below half a quantum) the exact residual.

    >>> quantised_step(np.array([0.1, -0.1, 0.024, 0.004, 0.0]), 0.03, 0.01).round(4).tolist()
    [0.03, -0.03, 0.02, 0.004, 0.0]
    """
    magnitude = np.abs(error)
    quanta = np.round(magnitude / quantum) * quantum
    motion = np.where(magnitude >= step, step, np.where(magnitude >= quantum / 2, quanta, magnitude))
    return np.sign(error) * np.minimum(motion, step)


def _quarter_yaw(current: float, obj: TableObject) -> float:
    """A block can be grasped across either pair of faces: the one nearest the current yaw."""
    if obj.kind != "block":
        return current
    quarter = math.pi / 2
    return obj.yaw + quarter * round((current - obj.yaw) / quarter)


class Expert:
    """Acts for one episode of `task`; its free choices (heights, the carry's sideways arc)
    come from `seed`, so an episode is a function of (seed, task)."""

    def __init__(self, task: Task, seed: int):
        rng = np.random.default_rng([int(seed), 6])
        self.task = task
        self.hover = float(rng.uniform(0.06, 0.08))
        self.carry_z = float(rng.uniform(0.11, 0.14))
        self.arc_lift = float(rng.uniform(0.02, 0.04))
        self.arc_side = float(rng.choice([-1, 1]) * rng.uniform(0.03, 0.05))
        self.retreat_lift = float(rng.uniform(0.06, 0.09))
        self.phase = "wait"
        self.phase_steps = 0
        self.start_xy: np.ndarray | None = None
        self.midpoint: np.ndarray | None = None
        self.yaw: float | None = None

    # ------------------------------------------------------------------------- goals
    def _goal(self, state: SimState) -> np.ndarray | None:
        """The pose f64[6] the current phase heads for (None: stay where it is)."""
        target = state.objects[self.task.target_index]
        container = state.objects[self.task.container_index]
        tx, ty, tz = target.position
        cx, cy, _ = container.position
        grasp_z = tz + target.height / 2
        place_z = container_floor(container) + target.height / 2
        yaw = self.yaw
        x, y = state.pose[0], state.pose[1]
        goals = {
            "approach": (tx, ty, grasp_z + self.hover),
            "descend": (tx, ty, grasp_z),
            "lift": (x, y, self.carry_z),
            "lift_empty": (x, y, self.carry_z),
            "carry_mid": None if self.midpoint is None else (*self.midpoint, self.carry_z + self.arc_lift),
            "carry": (cx, cy, self.carry_z),
            "lower": (cx, cy, place_z),
            "retreat": None,
        }
        if self.phase == "retreat":
            rx, ry = np.array([cx, cy]) + 0.35 * (self.start_xy - np.array([cx, cy]))
            goals["retreat"] = (rx, ry, place_z + self.retreat_lift)
        goal = goals.get(self.phase)
        return None if goal is None else np.array([goal[0], goal[1], goal[2], 0.0, 0.0, yaw])

    def _enter(self, phase: str, state: SimState) -> None:
        self.phase, self.phase_steps = phase, 0

    def _reached(self, state: SimState) -> bool:
        goal = self._goal(state)
        return goal is not None and float(np.abs(goal - state.pose).max()) < _REACHED

    # ------------------------------------------------------------------------ control
    def _next_phase(self, state: SimState) -> None:
        """Leave phases whose goal is reached, and re-plan when the world disagrees."""
        held = state.held == self.task.target_index
        placed = state.held is None and state.support[self.task.target_index] == self.task.container_index
        target = state.objects[self.task.target_index]
        for _ in range(len(PHASES) + 2):
            phase = self.phase
            if phase == "wait" and self.phase_steps >= 1:
                self.start_xy = state.pose[:2].copy()
                self.yaw = _quarter_yaw(float(state.pose[5]), target)
                self._enter("approach", state)
            elif phase in ("lift", "carry_mid", "carry", "lower") and not held:
                self._enter("release" if placed else "reopen", state)
            elif phase in ("approach", "descend") and (state.held is not None or state.opening < 1.0):
                self._enter("reopen", state)
            elif phase == "reopen" and state.held is None and state.opening >= 1.0:
                self.yaw = _quarter_yaw(float(state.pose[5]), target)
                self._enter("approach" if state.pose[2] > target.position[2] + target.height + 0.02
                            else "lift_empty", state)
            elif phase == "lift_empty" and self._reached(state):
                self._enter("approach", state)
            elif phase in ("approach", "descend", "lift", "carry_mid", "carry", "lower") \
                    and self._reached(state):
                following = {"approach": "descend", "descend": "grasp", "lift": "carry_mid",
                             "carry_mid": "carry", "carry": "lower", "lower": "release"}[phase]
                if following == "carry_mid":
                    container = state.objects[self.task.container_index]
                    a, b = state.pose[:2], np.array(container.position[:2])
                    side = np.array([a[1] - b[1], b[0] - a[0]]) / max(float(np.linalg.norm(a - b)), 1e-6)
                    self.midpoint = (a + b) / 2 + side * self.arc_side
                self._enter(following, state)
            elif phase == "grasp" and held:
                self._enter("lift", state)
            elif phase == "grasp" and state.opening <= 0.0:
                self._enter("reopen", state)              # closed on nothing
            elif phase == "release" and state.opening >= 1.0:
                self._enter("retreat" if placed else "approach", state)
            elif phase == "retreat" and self._reached(state):
                self._enter("done", state)
            else:
                return

    def act(self, state: SimState) -> tuple[np.ndarray, str]:
        """(action f32[7], phase label) for `state`; the label is one of PHASES."""
        self._next_phase(state)
        command = 0.0 if self.phase in ("grasp", "lift", "carry_mid", "carry", "lower") else 1.0
        goal = self._goal(state)
        motion = np.zeros(6)
        if goal is not None:
            error = goal - state.pose
            motion = np.concatenate([quantised_step(error[:3], STEP_METRES, QUANTUM_METRES),
                                     quantised_step(error[3:], STEP_RADIANS, QUANTUM_RADIANS)])
        self.phase_steps += 1
        label = {"carry_mid": "carry", "reopen": "release", "lift_empty": "lift"}.get(self.phase, self.phase)
        return np.concatenate([motion, [command]]).astype(np.float32), label


def record_episode(env: TabletopEnv, seed: int, task: Task) -> Episode:
    """Run the expert on `task` in `env` (success does not end the recording: the expert
    retreats) and return the recorded arrays."""
    keep = env.end_on_success
    env.end_on_success = False
    try:
        env.reset(seed, task)
        expert = Expert(task, seed)
        states, actions, phases, positions, yaws = [], [], [], [], []
        while True:
            state = env.state
            action, phase = expert.act(state)
            if phase == "done":
                action[:6] = 0.0
            states.append(np.concatenate([state.pose, [state.opening]]))
            actions.append(action)
            phases.append(phase)
            positions.append([o.position for o in state.objects])
            yaws.append([o.yaw for o in state.objects])
            if phase == "done":
                break
            if len(states) >= MAX_EPISODE_STEPS:
                raise RuntimeError(f"the expert did not finish task {task.instruction!r} at seed "
                                   f"{seed} in {MAX_EPISODE_STEPS} steps (last phase {phase})")
            env.step(action)
            if env.done:
                raise RuntimeError(f"the expert's episode at seed {seed} ended early: "
                                   f"{env._end_reason()} ({task.instruction!r})")
        return Episode(task, int(seed), env.view, np.stack(states), np.stack(actions), tuple(phases),
                       np.array(positions, np.float64), np.array(yaws, np.float64), env.success())
    finally:
        env.end_on_success = keep


def expert_for(env: TabletopEnv) -> Expert:
    """The expert following `env`'s current episode (a new one after each reset)."""
    expert = env._expert
    if expert is None or env._expert_episode != env.episode:
        expert = Expert(env.task, env.seed)
        env._expert, env._expert_episode = expert, env.episode
    return expert


class ExpertBatchPolicy:
    """`BatchPolicy` that acts for slot i by reading `envs[i]`'s true state (the expert needs
    no images). `reset(slots)` may come before or after the envs' own resets."""

    def __init__(self, envs: Sequence[TabletopEnv]):
        self.envs = list(envs)

    def reset(self, slots: Sequence[int]) -> None:
        for slot in slots:
            self.envs[slot]._expert = None

    def act(self, slots: Sequence[int], observations: Sequence[Observation]) -> list[PolicyAct]:
        if len(slots) != len(observations):
            raise ValueError(f"got {len(observations)} observations for {len(slots)} slots")
        acts = []
        for slot in slots:
            env = self.envs[slot]
            action, _ = expert_for(env).act(env.state)
            acts.append(PolicyAct(action=action, chain_text="", action_valid=True))
        return acts

"""The scripted expert: a reactive pick-and-place controller that acts in `TabletopEnv`, and the
recorder that turns its episodes into the arrays the synthetic datasets are written from.

Owns the robot's motion. `Expert.plan(state)` is a pure function of the world state (where the
gripper, the target and the container are, how open the gripper is, what is held): it names the
phase the state is in and the pose that phase heads for. No history is kept and no choice is
hidden, so the expert acts the same from any state, on its own path or off it (after noise, a
slip, a drop, a pushed object, a failed grasp, or a policy's steps), `act` re-plans at every step,
and the action at every step is a function of what the image shows and of the instruction. The
phases: wait (the first step), approach (above the target), descend, grasp, lift, carry (through
a raised midpoint to the left of the straight line from the target to the container, so an
episode's gripper path is not planar and a camera fit on it is well posed), lower, release,
retreat, done.

Why no free choices: heights and an arc side drawn per episode would be invisible in the image,
and a policy cannot learn a label it cannot see. Measured with `tools/label_ambiguity.py` on the
expert that drew them (hover, carry and retreat heights and the arc's side and size, per seed):
at 50% of the frames another seed's draws would have given a different action.

A waypoint counts as reached within a tolerance, not exactly: `REACH_METRES` per axis (half a
quantum, so on the expert's own path only a last sub-quantum correction is ever cut short: it rides
along with the next phase's first step), `REACH_RADIANS` for the yaw. Where precision matters the
tolerances follow the simulator's grasp geometry: the descent starts once the tool is within
`COLUMN_METRES` of the target's axis and goes on while it stays within the grasp radius
(`dynamics.GRASP_RADIUS`); closing goes on while the target is graspable and is abandoned (the
gripper reopens where it is) when it is not; an object is let go once it is over the container's
floor (`PLACE_METRES`), lowered to within `REACH_METRES` of its resting height.

Motion is quantised per axis: each axis moves a full step (`STEP_METRES`, `STEP_RADIANS`) while
its goal is further than that, then the nearest whole number of quanta (`QUANTUM_METRES`, ...),
and not at all below half a quantum. So each action dimension takes one of seven values (0, +-1,
+-2, +-3 quanta). Why quantised: a policy decodes each action token by argmax over 256 bins; with
straight constant-speed segments every segment has its own continuous velocity, about half of all
translation components are exactly 0, and an argmax over a blurred estimate of a continuous value
lands on the one bin that has mass: 0 (measured: a from-scratch baseline then outputs zero motion
whatever the image). Why no sub-quantum residual: an exact residual lands in one of a hundred
0.23 mm bins, which no policy reads off a 224 px image (30% of the frames carried one); the
tolerances below are half a quantum, so the residual is never needed.

Recorded conventions (Bridge's): `states[t] = [x, y, z, roll, pitch, yaw, opening]`;
`actions[t] = [motion, command]` is the expert's clean action at `states[t]` with the absolute
gripper command (1 open, 0 close); the last action has zero motion. T states, T actions, T
phases. Without action noise the env executes exactly that action, so
`actions[t, :6] = states[t+1, :6] - states[t, :6]`; with noise (`record_episode(...,
action_noise=K)`, DART-style recovery data) the env executes the action plus Gaussian noise of
`K` x the full step per motion axis and `actions` stay the clean labels of the visited states.

>>> from ecot_jax.sim.tasks import suite_task
>>> episode = record_episode(TabletopEnv(render=False), 0, suite_task("in_distribution", 0))
>>> episode.phases[0], episode.phases[-1], episode.success
('wait', 'done', True)
>>> bool(np.allclose(episode.states[1:, :6] - episode.states[:-1, :6], episode.actions[:-1, :6], atol=1e-6))
True
>>> noisy = record_episode(TabletopEnv(render=False), 0, suite_task("in_distribution", 0), action_noise=0.25)
>>> noisy.success, noisy.action_noise
(True, 0.25)
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from typing import Sequence

import numpy as np

from ecot_jax.client.protocols import Observation, PolicyAct
from ecot_jax.sim.dynamics import (FINGER_DEPTH, GRASP_HEIGHT, MAX_STEP, MAX_TURN, SimState,
                                   container_floor)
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
# Tolerances (see the module docstring). Half a quantum: below it the quantised motion is an exact
# residual, so on the clean path a phase ends at most one sub-quantum correction early.
REACH_METRES = QUANTUM_METRES / 2
REACH_RADIANS = 0.1              # the yaw before the descent (a grasp does not depend on it)
COLUMN_METRES = REACH_METRES     # the descent starts this close (per axis) to the target's axis
PLACE_METRES = 0.02              # released this close to the container's centre (bowl floor: 41 mm)
LOWER_METRES = REACH_METRES      # the lowering starts this close (per axis) above the container
CATCH_METRES = 0.02              # closing goes on while the target is this close to the axis
SAFE_CLEARANCE = 0.02            # an empty gripper this far above the target's top may move sideways
MAX_EPISODE_STEPS = 200
# The labels the recorded data carries for internal sub-phases.
_LABELS = {"carry_mid": "carry", "reopen": "approach", "lift_empty": "approach"}
_CLOSE = ("grasp", "lift", "carry_mid", "carry", "lower")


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
    action_noise: float = 0.0      # std of the executed noise, in full steps (0: actions were executed)
    end_reason: str = "done"       # "done" (the expert finished) or the env's reason for ending it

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
    then the nearest whole number of quanta, at least one down to half a quantum, then none.

    >>> quantised_step(np.array([0.1, -0.1, 0.024, 0.005, 0.004, 0.0]), 0.03, 0.01).round(4).tolist()
    [0.03, -0.03, 0.02, 0.01, 0.0, 0.0]
    """
    magnitude = np.abs(error)
    quanta = np.maximum(np.round(magnitude / quantum), 1.0) * quantum
    motion = np.where(magnitude >= step, step, np.where(magnitude >= quantum / 2, quanta, 0.0))
    return np.sign(error) * np.minimum(motion, step)


def _quarter_yaw(current: float, obj: TableObject) -> float:
    """A block can be grasped across either pair of faces: the one nearest the current yaw."""
    if obj.kind != "block":
        return current
    quarter = math.pi / 2
    return obj.yaw + quarter * round((current - obj.yaw) / quarter)


@dataclasses.dataclass(frozen=True)
class Plan:
    """What the expert does from one state: its phase (`PHASES`, or an internal sub-phase:
    carry_mid, reopen, lift_empty), the pose f64[6] it heads for (None: no motion) and the
    gripper command (1 open, 0 close)."""

    phase: str
    goal: np.ndarray | None
    command: float

    @property
    def label(self) -> str:
        """The phase as the recorded data names it (one of PHASES)."""
        return _LABELS.get(self.phase, self.phase)

    def action(self, state: SimState) -> np.ndarray:
        """f32[7]: the quantised motion towards `goal` from `state`, and the command."""
        motion = np.zeros(6)
        if self.goal is not None and self.phase != "done":
            error = self.goal - state.pose
            motion = np.concatenate([quantised_step(error[:3], STEP_METRES, QUANTUM_METRES),
                                     quantised_step(error[3:], STEP_RADIANS, QUANTUM_RADIANS)])
        return np.concatenate([motion, [self.command]]).astype(np.float32)


class Expert:
    """Acts for one episode of `task`. `seed` (the env's) does not change what it does: the episode
    is a function of (seed, task) through the env's start pose and cameras. Stateless: `plan(state)`
    and `act(state)` depend on the state alone, and nothing they depend on is hidden from the
    camera (the module docstring)."""

    hover = 0.07          # the approach's height above the grasp height (m)
    carry_z = 0.125       # the tool's height while carrying (m)
    arc_lift = 0.03       # the carry's midpoint is this much higher (m) ...
    arc_side = 0.04       # ... and this far to the left of the straight line (m)
    retreat_lift = 0.075  # the retreat's height above the resting height of what was placed (m)

    def __init__(self, task: Task, seed: int):
        self.task = task
        # The carry's arc runs from where the target starts to the container, through a point
        # `arc_side` to the left of the halfway point (seen along the travel) and `arc_lift` higher.
        a = np.array(task.target.position[:2])
        b = np.array(task.container.position[:2])
        self._pick_xy, self._place_xy = a, b
        side = np.array([a[1] - b[1], b[0] - a[0]]) / max(float(np.linalg.norm(a - b)), 1e-6)
        self._midpoint = (a + b) / 2 + side * self.arc_side

    def plan(self, state: SimState) -> Plan:
        """The phase of `state` and where it heads (see the module docstring)."""
        ti, ci = self.task.target_index, self.task.container_index
        target, container = state.objects[ti], state.objects[ci]
        pose = state.pose
        hold_yaw = float(pose[5])

        def pose_at(x, y, height, yaw=hold_yaw):
            return np.array([x, y, height, 0.0, 0.0, yaw])

        if state.steps == 0:
            return Plan("wait", None, 1.0)
        place_z = container_floor(container) + target.height / 2
        cx, cy = container.position[0], container.position[1]
        if state.held is None and state.support[ti] == self.task.container_index:
            if state.opening < 1.0:
                return Plan("release", None, 1.0)
            # Straight up from where it let go: a retreat towards the start pose would head for a
            # place the image no longer shows.
            goal = pose_at(pose[0], pose[1], place_z + self.retreat_lift)
            if np.abs(goal[:3] - pose[:3]).max() < REACH_METRES:
                return Plan("done", goal, 1.0)
            return Plan("retreat", goal, 1.0)
        if state.held is not None and state.held != ti:
            return Plan("reopen", None, 1.0)                      # holding the wrong object
        if state.held == ti:
            return self._plan_holding(state, container, pose_at, place_z, cx, cy)
        return self._plan_reaching(state, target, pose_at)

    def _plan_holding(self, state, container, pose_at, place_z, cx, cy) -> Plan:
        xy, z = state.pose[:2], float(state.pose[2])
        to_container = np.array([cx, cy]) - xy
        if float(np.hypot(*to_container)) <= PLACE_METRES and z <= place_z + REACH_METRES:
            return Plan("release", None, 1.0)
        lowering = z < self.carry_z - REACH_METRES          # below the carry height: going down
        near = float(np.hypot(*to_container)) <= container.radius + STEP_METRES if lowering else \
            float(np.abs(to_container).max()) <= LOWER_METRES
        if near:
            return Plan("lower", pose_at(cx, cy, place_z), 0.0)
        near_pick = float(np.abs(xy - self._pick_xy).max()) <= PLACE_METRES
        if lowering and (near_pick or z < self._clear_z(state)):
            return Plan("lift", pose_at(xy[0], xy[1], self.carry_z), 0.0)
        a, b, m = self._pick_xy, self._place_xy, self._midpoint
        progress = float((xy - a) @ (b - a)) / max(float((b - a) @ (b - a)), 1e-12)
        if progress < 0.5 and float(np.abs(m - xy).max()) >= REACH_METRES:
            return Plan("carry_mid", pose_at(m[0], m[1], self.carry_z + self.arc_lift), 0.0)
        return Plan("carry", pose_at(cx, cy, self.carry_z), 0.0)

    def _clear_z(self, state: SimState) -> float:
        """Tool height at which anything held or the fingers clear every object on the table."""
        tallest = max(o.height for o in state.objects)
        return tallest + SAFE_CLEARANCE + state.objects[self.task.target_index].height

    def _plan_reaching(self, state, target, pose_at) -> Plan:
        xy, z = state.pose[:2], float(state.pose[2])
        tx, ty, tz = target.position
        grasp_z = tz + target.height / 2
        hover_z = grasp_z + self.hover
        yaw = _quarter_yaw(float(state.pose[5]), target)
        offset = np.array([tx, ty]) - xy
        radial = float(np.hypot(*offset))
        grasp = Plan("grasp", pose_at(tx, ty, grasp_z, yaw), 0.0)
        at_grasp_height = abs(z - grasp_z) <= GRASP_HEIGHT * target.height
        if state.opening < 1.0:
            # Closing goes on while the next step can still bring the target between the fingers
            # at the grasp height (a failed check at one opening leaves the next), else reopen.
            catchable = radial <= CATCH_METRES and abs(z - grasp_z) <= GRASP_HEIGHT * target.height + REACH_METRES
            if catchable and state.opening > 0.0:
                return grasp
            # Reopen where it is; a target still near is re-centred on at the same time.
            near = radial <= STEP_METRES and z - FINGER_DEPTH < tz + target.height
            return Plan("reopen", pose_at(tx, ty, z, yaw) if near else None, 1.0)
        if radial <= CATCH_METRES and at_grasp_height and z <= grasp_z + REACH_METRES:
            return grasp
        column = float(np.abs(offset).max()) <= COLUMN_METRES
        if z > hover_z - REACH_METRES:                # at or above the hover height: line up first
            if column and z <= hover_z + REACH_METRES and abs(float(state.pose[5]) - yaw) < REACH_RADIANS:
                return Plan("descend", pose_at(tx, ty, grasp_z, yaw), 1.0)
            return Plan("approach", pose_at(tx, ty, hover_z, yaw), 1.0)
        if radial <= STEP_METRES:        # below the hover height: descend, centring on the way
            return Plan("descend", pose_at(tx, ty, grasp_z, yaw), 1.0)
        if z - FINGER_DEPTH < tz + target.height + SAFE_CLEARANCE / 4:
            # Fingers low enough to push the target: straight up before moving sideways.
            return Plan("lift_empty", pose_at(xy[0], xy[1], hover_z), 1.0)
        return Plan("approach", pose_at(tx, ty, z, yaw), 1.0)  # re-centre at this height

    def act(self, state: SimState) -> tuple[np.ndarray, str]:
        """(action f32[7], phase label) for `state`; the label is one of PHASES."""
        plan = self.plan(state)
        return plan.action(state), plan.label


def noise_scale(action_noise: float) -> np.ndarray:
    """f64[7]: the std of the executed noise per action dimension, `action_noise` x the full step
    (metres for xyz, radians for rpy; the gripper command is not perturbed)."""
    return float(action_noise) * np.array([STEP_METRES] * 3 + [STEP_RADIANS] * 3 + [0.0])


def record_episode(env: TabletopEnv, seed: int, task: Task, *, action_noise: float = 0.0) -> Episode:
    """Run the expert on `task` in `env` (success does not end the recording: the expert
    retreats) and return the recorded arrays.

    With `action_noise` K > 0 the env executes each action plus Gaussian noise of std K x the full
    step (`noise_scale`, drawn from the seed's own stream) while the recorded action is the clean
    one; such an episode may also end before the expert is done (the env's reason is then
    `end_reason`). Without noise an episode that does not finish is an error."""
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise must be >= 0 (a multiple of the full step); got {action_noise}")
    keep = env.end_on_success, env.max_steps
    env.end_on_success, env.max_steps = False, MAX_EPISODE_STEPS
    noise_rng = np.random.default_rng([int(seed), 8])
    scale = noise_scale(action_noise)
    try:
        env.reset(seed, task)
        expert = Expert(task, seed)
        states, actions, phases, positions, yaws = [], [], [], [], []
        end_reason = "done"
        while True:
            state = env.state
            action, phase = expert.act(state)
            states.append(np.concatenate([state.pose, [state.opening]]))
            actions.append(action)
            phases.append(phase)
            positions.append([o.position for o in state.objects])
            yaws.append([o.yaw for o in state.objects])
            if phase == "done":
                break
            if len(states) >= MAX_EPISODE_STEPS:
                if action_noise > 0:
                    end_reason = "timeout"
                    break
                raise RuntimeError(f"the expert did not finish task {task.instruction!r} at seed "
                                   f"{seed} in {MAX_EPISODE_STEPS} steps (last phase {phase})")
            executed = action.astype(np.float64)
            if action_noise > 0:
                executed = executed + noise_rng.normal(0.0, 1.0, 7) * scale
            env.step(executed)
            if env.done:
                if action_noise > 0:
                    end_reason = env._end_reason() or "timeout"
                    break
                raise RuntimeError(f"the expert's episode at seed {seed} ended early: "
                                   f"{env._end_reason()} ({task.instruction!r})")
        return Episode(task, int(seed), env.view, np.stack(states), np.stack(actions), tuple(phases),
                       np.array(positions, np.float64), np.array(yaws, np.float64), env.success(),
                       float(action_noise), end_reason)
    finally:
        env.end_on_success, env.max_steps = keep


# The expert following each env's current episode, with the episode it follows (`env.episode`
# counts resets); weak, so an env that is dropped takes its expert with it.
_FOLLOWING: weakref.WeakKeyDictionary[TabletopEnv, tuple[int, Expert]] = weakref.WeakKeyDictionary()


def expert_for(env: TabletopEnv) -> Expert:
    """The expert following `env`'s current episode (a new one after each reset)."""
    episode, expert = _FOLLOWING.get(env, (None, None))
    if expert is None or episode != env.episode:
        expert = Expert(env.task, env.seed)
        _FOLLOWING[env] = (env.episode, expert)
    return expert


def expert_action(env: TabletopEnv) -> np.ndarray:
    """The scripted expert's action f32[7] for `env`'s current state."""
    return expert_for(env).act(env.state)[0]


class ExpertBatchPolicy:
    """`BatchPolicy` that acts for slot i by reading `envs[i]`'s true state (the expert needs
    no images). `reset(slots)` may come before or after the envs' own resets."""

    def __init__(self, envs: Sequence[TabletopEnv]):
        self.envs = list(envs)

    def reset(self, slots: Sequence[int]) -> None:
        for slot in slots:
            _FOLLOWING.pop(self.envs[slot], None)

    def act(self, slots: Sequence[int], observations: Sequence[Observation]) -> list[PolicyAct]:
        if len(slots) != len(observations):
            raise ValueError(f"got {len(observations)} observations for {len(slots)} slots")
        acts = []
        for slot in slots:
            env = self.envs[slot]
            action, _ = expert_for(env).act(env.state)
            acts.append(PolicyAct(action=action, chain_text="", action_valid=True))
        return acts

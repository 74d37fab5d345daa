"""Oracle reasoning in the closed loop: the chain the synthetic data would hold for the
simulator's *current* state, forced into the policy so that it writes only the rest.

The ECoT paper corrects a policy's reasoning by hand (its interventions); here the correction is
the ground truth, every step. That separates the two halves of an ECoT policy: a policy that fails
with its own chains but succeeds with the true ones fails at *writing* the chain (perception:
boxes, gripper points, the task phase), not at acting on it. Two levels (`ORACLE_SCOPES`):

- `chain`: the whole chain is forced; the policy writes only the action tokens.
- `high_level`: TASK, PLAN, VISIBLE OBJECTS (true boxes), SUBTASK REASONING and SUBTASK are
  forced; the policy writes MOVE REASONING, MOVE, GRIPPER POSITION and the action itself.

The true chain of a state is what `ecot_jax.synthetic` records for an expert episode at that
state. The scripted expert (`sim.expert.Expert`) plans from the state alone, so this holds for any
state, on the expert's path or off it (after noise, or where a policy drove): the step's phase is
the expert's phase there, and the expert acting ahead from a copy of the state (`HORIZON` steps,
no rendering) gives its movement primitive and the next gripper points; the boxes are those of the
current frame. On a trajectory the expert drives, these are exactly the recorded training chains,
and anywhere the chain's phase and MOVE are those of the action the expert takes (tests).

>>> from ecot_jax.sim.tasks import suite_task
>>> env = TabletopEnv()
>>> _ = env.reset(3, suite_task("in_distribution", 3))
>>> oracle = OracleReasoner([env], layout="released")
>>> chain = oracle.chain(0)                          # once per control step
>>> chain[:44]
'TASK: Put the blue block in the purple bowl.'
>>> chain[chain.index("MOVE:"):]
'MOVE: move down GRIPPER POSITION: [125, 91, 125, 91, 125, 104, 126, 111, 126, 120]'
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ecot_jax.client.protocols import Observation, PolicyAct
from ecot_jax.data.reasoning.schema import gripper_position_entries
from ecot_jax.synthetic.reasoning import HORIZON, look_ahead, reasoning_for_step  # noqa: F401 (HORIZON: re-exported)
from ecot_jax.primitives import movement_primitives
from ecot_jax.sim.env import TabletopEnv, render_state
from ecot_jax.sim.expert import Expert
from ecot_jax.sim.render import visible_boxes
from ecot_jax.text.chains import build_chain, get_layout

ORACLE_SCOPES = ("chain", "high_level")


def true_chain(env: TabletopEnv, expert: Expert | None = None, layout: str = "released") -> str:
    """The recorded-data chain of `env`'s current state (`expert`: the episode's expert; a new one
    for `env`'s task and seed by default)."""
    expert = expert or Expert(env.task, env.seed)
    states, phases = look_ahead(expert, env.state)
    main_camera = env.cameras[0]
    view, objects = render_state(main_camera, env.state, labels=True)
    boxes = visible_boxes(view.labels, view.silhouette_area, objects)
    pixels = main_camera.project(states[:, :3])
    features = {"gripper_position": gripper_position_entries(pixels), "bboxes": [boxes]}
    target, container = env.task.target, env.task.container
    # float32, as the dataset records the state: the expert's whole 1-3 cm steps sit exactly on the
    # primitives' 3 cm threshold, where the rounding decides the label.
    move = movement_primitives(states.astype(np.float32))[0]
    reasoning = reasoning_for_step(phases[0], target.phrase, container.phrase, container.kind, move)
    return build_chain(reasoning, features, 0, layout)


class OracleReasoner:
    """The true chain of each env slot's current state (`chain(slot)`), whatever drove it there."""

    def __init__(self, envs: Sequence[TabletopEnv], layout: str = "released"):
        self.envs = list(envs)
        self.layout = get_layout(layout).name
        self._experts: dict[int, tuple[int, Expert]] = {}  # slot -> (its env's episode, that episode's expert)

    def chain(self, slot: int) -> str:
        env = self.envs[slot]
        episode, expert = self._experts.get(slot, (None, None))
        if episode != env.episode:
            expert = Expert(env.task, env.seed)
            self._experts[slot] = (env.episode, expert)
        return true_chain(env, expert, self.layout)


class OracleReasoningPolicy:
    """`BatchPolicy` over a `LocalBatchPolicy` whose chains are corrected to the truth each step
    (`scope` one of `ORACLE_SCOPES`); the acts' `chain_text` is what the model then saw and wrote."""

    def __init__(self, local, envs: Sequence[TabletopEnv], scope: str, layout: str):
        if scope not in ORACLE_SCOPES:
            raise ValueError(f"oracle reasoning scope {scope!r} is not one of {ORACLE_SCOPES}")
        if not all(isinstance(env, TabletopEnv) for env in envs):
            raise ValueError("oracle reasoning reads the simulator's state: it runs in the built-in tabletop world only")
        self.local, self.scope = local, scope
        self.oracle = OracleReasoner(envs, layout)

    def reset(self, slots: Sequence[int]) -> None:
        self.local.reset(slots)

    def act(self, slots: Sequence[int], observations: Sequence[Observation]) -> list[PolicyAct]:
        for slot in slots:
            self.local.policy.correct(self.oracle.chain(slot), hold_steps=1, scope=self.scope, slot=slot)
        return self.local.act(slots, observations)

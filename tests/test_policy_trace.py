"""tools/policy_trace.py: the step-by-step trace of a policy beside the expert, on the policy's own
states: the expert itself agrees with itself and succeeds; a policy that stops is shown stalled; a
world's recorded training episode can be traced instead of a suite's."""

import numpy as np
import pytest

from ecot_jax.client.protocols import PolicyAct
from ecot_jax.sim.env import TabletopEnv
from ecot_jax.sim.expert import ExpertBatchPolicy, expert_for
from ecot_jax.sim.tasks import suite_task


class StopAfter:
    """Moves down for `moves` steps, then stops (zero motion, gripper open) for good."""

    def __init__(self, moves: int):
        self.moves, self.steps = moves, 0

    def reset(self, slots):
        self.steps = 0

    def act(self, slots, observations):
        self.steps += 1
        action = np.array([0, 0, -0.03 if self.steps <= self.moves else 0.0, 0, 0, 0, 1.0], np.float32)
        return [PolicyAct(action=action, chain_text="", action_valid=True)]


def _env(seed=0):
    env = TabletopEnv("train", render=False)
    env.reset(seed, suite_task("in_distribution", seed))
    return env


def test_the_expert_traced_against_itself_agrees_and_succeeds(load_tool):
    trace = load_tool("policy_trace")
    env = _env()
    rows = trace.trace_rows(ExpertBatchPolicy([env]), env, expert_for, env.max_steps)
    assert rows[-1]["end"] == "success"
    assert all(r["policy"] == r["expert"] for r in rows)
    assert "direction differs from the expert's on x 0, y 0, z 0" in trace.summary(rows)
    assert rows[0]["phase"] == "wait" and {"approach", "grasp", "release"} <= {r["phase"] for r in rows}


def test_a_policy_that_stops_is_shown_stalled_until_the_time_limit(load_tool):
    trace = load_tool("policy_trace")
    env = _env(seed=1)
    rows = trace.trace_rows(StopAfter(moves=2), env, expert_for, env.max_steps)
    assert len(rows) == env.max_steps and rows[-1]["end"] == "timeout"
    assert rows[2]["position"] == rows[-1]["position"]          # nothing moved after the second step
    line = trace.summary(rows)
    assert f"policy did not move on {env.max_steps - 2}" in line and "ended: timeout" in line
    table = trace.format_rows(rows[:3])
    assert table.splitlines()[0].split()[:3] == ["step", "phase", "x"] and len(table.splitlines()) == 4


def test_a_recorded_training_episode_is_traced_from_its_recorded_start(load_tool, small_synthetic_world):
    trace = load_tool("policy_trace")
    specs = load_tool("replay_check").training_episode_specs(small_synthetic_world, 2)
    env, title = trace.episode_env("in_distribution", "train", 0, training_episode=1, data_root=small_synthetic_world)
    assert env.task == specs[1].task and title.startswith(f"training episode 1 of {small_synthetic_world} / train:")
    rows = trace.trace_rows(ExpertBatchPolicy([env]), env, expert_for, env.max_steps)
    assert rows[-1]["end"] == "success"
    suite_env, suite_title = trace.episode_env("in_distribution", "train", 3)
    assert suite_title.startswith("in_distribution / train / seed 3:") and suite_env.task == suite_task("in_distribution", 3)


def test_training_episode_without_its_world_is_refused(load_tool, capsys):
    with pytest.raises(SystemExit):
        load_tool("policy_trace").main(["--checkpoint", "unused", "--training_episode", "0"])
    assert "--training_episode and --data_root go together" in capsys.readouterr().err

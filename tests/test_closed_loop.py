"""The closed-loop runner on a toy env (fast, JAX-free): determinism across runs and batch sizes,
invalid and non-finite actions as counted zero-motion steps, Wilson intervals, garbage-proof
frame drawing, and the CLI path (JSON, GIFs, index.html, --compare) with a random checkpoint."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from ecot_jax.client.protocols import PolicyAct
from ecot_jax.eval.closed_loop.runner import run_closed_loop, zero_motion
from ecot_jax.eval.drawing import draw_step, sanitize_box, sanitize_points
from ecot_jax.eval.closed_loop.stats import format_table, summarize, wilson_interval
from ecot_jax.testing.toy_env import PIXELS_PER_METRE, ToyExpert, ToyReachEnv, toy_specs, toy_world


def test_wilson_interval_matches_known_values():
    from scipy.stats import binomtest

    # Wilson (1927) score interval; 5/10 -> [0.2366, 0.7634] and 0/10 -> [0, 0.2775] are the textbook values.
    np.testing.assert_allclose(wilson_interval(5, 10), (0.236593, 0.763407), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(0, 10), (0.0, 0.277533), atol=1e-6)
    for k, n in [(49, 50), (1, 3), (20, 20), (17, 50)]:
        reference = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(wilson_interval(k, n), (reference.low, reference.high), atol=1e-9)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="3 of 2"):
        wilson_interval(3, 2)


class NoisyExpert(ToyExpert):
    """The expert with noise drawn from the env's own state (so it is a function of the episode,
    not of the slot or the batch), sometimes overshooting off the table or giving up."""

    def act(self, slots, observations):
        acts = super().act(slots, observations)
        out = []
        for slot, act in zip(slots, acts):
            env = self.envs[slot]
            rng = np.random.default_rng([int(env.target[0] * 1000), env.steps])
            action = act.action + rng.normal(0, 6.0 / PIXELS_PER_METRE, 7).astype(np.float32)
            out.append(PolicyAct(action=action, chain_text=f"TASK: t MOVE: step {env.steps}", action_valid=True, tokens=3))
        return out


def _outcomes(result):
    return [(r.suite, r.view, r.seed, r.success, r.reason, r.steps, r.tokens) for r in result.records]


def test_progress_bar_ends_on_the_same_success_count_as_the_table(capsys):
    specs = toy_specs(["near"], ["train"], 5)
    result = run_closed_loop(specs, ToyReachEnv, ToyExpert, batch=2, progress=True)
    assert sum(r.success for r in result.records) == 5
    bar = capsys.readouterr().err
    assert "5/5" in bar and bar.rsplit("success=", 1)[1].startswith("5"), bar[-500:]


def test_runner_is_deterministic_across_runs_and_batch_sizes(tmp_path):
    specs = toy_specs(["near", "far"], ["train", "ood"], 5)
    runs = [run_closed_loop(specs, ToyReachEnv, NoisyExpert, batch=batch, progress=False) for batch in (3, 3, 1, 8)]
    assert _outcomes(runs[0]) == _outcomes(runs[1]) == _outcomes(runs[2]) == _outcomes(runs[3])
    outcomes = _outcomes(runs[0])
    assert [(o[0], o[1], o[2]) for o in outcomes] == [(s.suite, s.view, s.seed) for s in specs]  # spec order
    reasons = {o[4] for o in outcomes}
    assert "success" in reasons and len(reasons) > 1  # the noise really makes some episodes fail
    summary = runs[0].summaries["far"]["ood"]
    records = [r for r in runs[0].records if (r.suite, r.view) == ("far", "ood")]
    assert summary["episodes"] == 5 and summary["successes"] == sum(r.success for r in records)
    assert summary["mean_steps"] == pytest.approx(np.mean([r.steps for r in records]))
    assert summary["tokens_per_step"] == pytest.approx(3.0)
    assert sum(summary["failure_reasons"].values()) == 5 - summary["successes"]
    assert summary["policy_steps_per_s"] > 0
    # The plain expert succeeds everywhere.
    expert = run_closed_loop(specs, ToyReachEnv, ToyExpert, batch=4, progress=False)
    assert all(r.success for r in expert.records)


class GarbagePolicy:
    """Every kind of unusable act a remote or broken policy might send."""

    def reset(self, slots):
        pass

    def act(self, slots, observations):
        kinds = [PolicyAct(np.full(7, np.nan, np.float32), "TASK: x", True),
                 PolicyAct(np.ones(3, np.float32), "garbage", True),
                 PolicyAct(np.ones(7, np.float32), "TASK:", False),
                 PolicyAct("not an action", "", True)]
        return [kinds[(slot + int(obs.proprio[0] * 1e3)) % len(kinds)] for slot, obs in zip(slots, observations)]


def test_unusable_actions_become_counted_zero_motion_steps():
    specs = toy_specs(["near"], ["train"], 4)
    result = run_closed_loop(specs, ToyReachEnv, lambda envs: GarbagePolicy(), batch=2, progress=False)
    for record in result.records:
        assert record.reason == "timeout" and record.steps == 12 and record.invalid_actions == 12
    assert result.summaries["near"]["train"]["invalid_action_rate"] == 1.0
    np.testing.assert_array_equal(zero_motion(1.0), [0, 0, 0, 0, 0, 0, 1])


GARBAGE_CHAINS = [
    "TASK: t VISIBLE OBJECTS: the cup [300, -40, 10, 1e999], the bowl [nan, 1, 2, 3], x [1, 2] "
    "GRIPPER POSITION: [1e308, -1e308, 5, 5, 9]",
    "TASK: \x00\x1b[31m\u202e\U0001F600 PLAN: " + "very long " * 500,
    "VISIBLE OBJECTS: [[[[ GRIPPER POSITION: [a, b] ACTION: \ue000",
    "GRIPPER POSITION: [" + ", ".join(["99999999999999999999"] * 200) + "]",
    "", "ACTION:", "TASK: a VISIBLE OBJECTS: a [5, 5, 5, 5] GRIPPER POSITION: [-3, 70]",
]


@pytest.mark.parametrize("chain", GARBAGE_CHAINS, ids=[f"chain{i}" for i in range(len(GARBAGE_CHAINS))])
def test_frames_survive_garbage_chains(chain):
    frame = draw_step(np.full((64, 64, 3), 77, np.uint8), chain, instruction="reach \u202e", step=3,
                      action=np.array([np.nan, np.inf, 0, 0, 0, 0, 1]), action_valid=False)
    assert frame.size == (64 + 320, 200)
    assert (np.asarray(frame)[:64, :64] == 77).mean() > 0.5  # the camera image is there, under the drawing


def test_frames_draw_the_chain_boxes_and_gripper_points():
    from ecot_jax.eval.drawing import BOX_COLOR, POINT_COLOR

    chain = "TASK: t VISIBLE OBJECTS: the cup [10, 20, 40, 50] GRIPPER POSITION: [30, 5, 32, 6]"
    frame = np.asarray(draw_step(np.full((64, 64, 3), 77, np.uint8), chain, instruction="t", step=0,
                                 action=np.zeros(7), action_valid=True))
    assert (frame[20:51, 10] == BOX_COLOR).all(axis=-1).sum() >= 25  # the box's left edge
    assert (frame[:12, 25:37] == POINT_COLOR).all(axis=-1).any()       # the first gripper point
    assert (frame[30:45, 15:35] == 77).all()                           # the box is an outline


def test_box_and_point_sanitizing():
    assert sanitize_box((60, 50, -10, 200), width=64, height=64) == (0.0, 50.0, 60.0, 63.0)
    assert sanitize_box((1, 2, 3), width=64, height=64) is None
    assert sanitize_box("1, 2, 3, 4", width=64, height=64) is None
    assert sanitize_points([(1, 2), (float("inf"), 3), ("a", 1), (100, -5), (7,)], width=64, height=64) == [
        (1.0, 2.0), (63.0, 0.0)]


def test_table_has_one_row_per_suite_and_view():
    record = {"success": True, "reason": "success", "steps": 4, "tokens": 8, "invalid_actions": 0, "policy_s": 2.0}
    results = {"near": {"train": summarize([record, dict(record, success=False, reason="timeout")])}}
    table = format_table(results).splitlines()
    assert len(table) == 3 and table[2].split()[:4] == ["near", "train", "0.50", "[0.09,"]
    assert "timeout 1" in table[2]


@pytest.fixture(scope="module")
def random_checkpoint_run(tmp_path_factory, random_checkpoint_dir):
    """A random-weight checkpoint (garbage chains, mostly invalid actions) against the expert on the
    toy world, through the CLI's code path."""
    from ecot_jax.eval.closed_loop.evaluate import ClosedLoopSettings, run_closed_loop_eval

    root = tmp_path_factory.mktemp("closed_loop")
    settings = ClosedLoopSettings(checkpoint=str(random_checkpoint_dir), episodes=2, out=str(root / "out"), view="both",
                                  batch=4, compare="expert", max_new_tokens=12, gif_episodes=1, progress=False)
    report = run_closed_loop_eval(settings, world=toy_world())
    return root / "out", report


def test_random_checkpoint_runs_through_the_closed_loop(random_checkpoint_run):
    out, report = random_checkpoint_run
    saved = json.loads((out / "closed_loop.json").read_text())
    assert saved["suites"] == report["suites"] and saved["label"] == "random" and saved["reasoning"] == "every_step"
    assert set(saved["suites"]) == {"near", "far"} and set(saved["suites"]["near"]) == {"train", "ood"}
    assert len(saved["episodes"]) == 8
    for suite in saved["suites"].values():
        for s in suite.values():
            assert s["episodes"] == 2 and 0 <= s["wilson_95"][0] <= s["success_rate"] <= s["wilson_95"][1] <= 1
            assert 0 < s["tokens_per_step"] <= 12 and s["policy_steps_per_s"] > 0
    steps = sum(r["steps"] for r in saved["episodes"])
    assert sum(r["invalid_actions"] for r in saved["episodes"]) > 0 and steps > 8  # garbage was handled, not fatal
    gifs = [r["gif"] for r in saved["episodes"] if r["gif"]]
    assert len(gifs) == 4  # one per suite and view
    for name in gifs:
        gif = Image.open(out / name)
        record = next(r for r in saved["episodes"] if r["gif"] == name)
        assert gif.n_frames == record["steps"] + 1
    expert = json.loads((out / "compare" / "closed_loop.json").read_text())
    assert expert["label"] == "expert" and expert["overall"]["success_rate"] == 1.0
    assert [(r["suite"], r["view"], r["seed"]) for r in expert["episodes"]] == [
        (r["suite"], r["view"], r["seed"]) for r in saved["episodes"]]  # the same seeds
    assert (out / "index.html").is_file()
    # Garbage chains of 12 tokens never hold every tag: each step counts as a parse failure; the
    # scripted expert writes no chain, so it has no rate.
    assert all(r["chain_steps"] == r["steps"] and r["chain_parse_failures"] == r["steps"] for r in saved["episodes"])
    assert saved["suites"]["near"]["train"]["chain_parse_failure_rate"] == 1.0
    assert expert["suites"]["near"]["train"]["chain_parse_failure_rate"] is None


class SometimesUnparsed(NoisyExpert):
    """Says its chain fails to parse at every fourth step of an episode."""

    def act(self, slots, observations):
        acts = super().act(slots, observations)
        return [dataclasses.replace(act, chain_parsed=self.envs[slot].steps % 4 != 0)
                for slot, act in zip(slots, acts)]


def test_chain_parse_failures_are_counted_over_the_steps_whose_policy_says():
    specs = toy_specs(["near", "far"], ["train"], 4)
    result = run_closed_loop(specs, ToyReachEnv, SometimesUnparsed, batch=3, progress=False)
    for record in result.records:  # the steps 0, 4, 8, ... of each episode
        assert record.chain_steps == record.steps and record.chain_parse_failures == -(-record.steps // 4)
    far = [r for r in result.records if r.suite == "far"]
    assert result.summaries["far"]["train"]["chain_parse_failure_rate"] == pytest.approx(
        sum(r.chain_parse_failures for r in far) / sum(r.steps for r in far))


class SometimesConstrained(NoisyExpert):
    """Says constrained decoding finished its action (two tokens overruled) at every third step."""

    def act(self, slots, observations):
        acts = super().act(slots, observations)
        return [dataclasses.replace(act, timings={"overruled": 2.0 if self.envs[slot].steps % 3 == 0 else 0.0})
                for slot, act in zip(slots, acts)]


def test_constrained_steps_are_counted_apart_from_invalid_ones():
    specs = toy_specs(["near"], ["train"], 3)
    result = run_closed_loop(specs, ToyReachEnv, SometimesConstrained, batch=2, progress=False)
    for record in result.records:  # the steps 0, 3, 6, ... of each episode
        assert record.constrained_steps == -(-record.steps // 3) and record.invalid_actions == 0
    summary = result.summaries["near"]["train"]
    assert summary["constrained_step_rate"] == pytest.approx(
        sum(r.constrained_steps for r in result.records) / sum(r.steps for r in result.records))
    assert summary["invalid_action_rate"] == 0.0


def test_an_interrupted_run_keeps_its_finished_episodes_and_resumes(tmp_path):
    """Ctrl-C mid-run: the finished episodes are in OUT/episodes.jsonl; the same run again runs
    only the rest and ends with the same outcomes; another run into that OUT is refused."""
    from ecot_jax.eval.closed_loop.runner import EPISODES_FILE, ResumeMismatch

    specs = toy_specs(["near", "far"], ["train"], 3)
    calls = {"n": 0, "stop": None}

    class InterruptedExpert(NoisyExpert):
        def act(self, slots, observations):
            calls["n"] += 1
            if calls["n"] == calls["stop"]:
                raise KeyboardInterrupt
            return super().act(slots, observations)

    run_closed_loop(specs, ToyReachEnv, InterruptedExpert, batch=2, progress=False)
    calls.update(stop=calls["n"] // 2 + 1, n=0)  # half way through

    with pytest.raises(KeyboardInterrupt):
        run_closed_loop(specs, ToyReachEnv, InterruptedExpert, batch=2, progress=False, out_dir=tmp_path,
                        fingerprint={"policy": "noisy"})
    kept = (tmp_path / EPISODES_FILE).read_text().splitlines()[1:]
    assert 0 < len(kept) < len(specs)
    calls["stop"] = None  # no more interruptions
    resumed = run_closed_loop(specs, ToyReachEnv, InterruptedExpert, batch=2, progress=False, out_dir=tmp_path,
                              fingerprint={"policy": "noisy"})
    whole = run_closed_loop(specs, ToyReachEnv, NoisyExpert, batch=2, progress=False)
    assert [(r.suite, r.seed) for r in resumed.records] == [(s.suite, s.seed) for s in specs]
    assert len((tmp_path / EPISODES_FILE).read_text().splitlines()) == 1 + len(specs)
    kept_outcomes = {(r["suite"], r["seed"]): (r["success"], r["steps"]) for r in map(json.loads, kept)}
    assert all(kept_outcomes[(r.suite, r.seed)] == (r.success, r.steps) for r in whole.records
               if (r.suite, r.seed) in kept_outcomes)
    with pytest.raises(ResumeMismatch, match="holds the episodes of another run"):
        run_closed_loop(specs, ToyReachEnv, NoisyExpert, batch=2, progress=False, out_dir=tmp_path,
                        fingerprint={"policy": "other"})

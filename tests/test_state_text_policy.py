"""tools/state_text_policy.py: the perfect-perception upper bound. Its rows must be the expert's
clean labels on the states it visited, its text the simulator's state, its loss only on the action
tokens and EOS, and the whole tool must train and run its closed loop."""

import doctest
import json

import numpy as np
import pytest

from ecot_jax.sim.env import TabletopEnv
from ecot_jax.sim.expert import record_episode
from ecot_jax.sim.tasks import sample_task


def test_doctests(load_tool):
    assert doctest.testmod(load_tool("state_text_policy")).failed == 0


def test_clean_rows_are_the_experts_recorded_episode(load_tool):
    tool = load_tool("state_text_policy")
    rows = [(tool.state_text(state), t.instruction, action) for state, t, action, _ in tool.record([4], 0.0)]
    task = sample_task(np.random.default_rng([4, 31]), "training")
    episode = record_episode(TabletopEnv(render=False), 4, task)
    assert [instruction for _, instruction, _ in rows] == [task.instruction] * len(rows)
    # every recorded step but the first ("wait", dropped as the Bridge transform drops it) and the
    # final "done" one, with the same clean actions
    assert episode.phases[0] == "wait" and len(rows) == episode.num_steps - 2
    np.testing.assert_allclose(np.stack([a for _, _, a in rows]), episode.actions[1:-1], atol=1e-6)
    carrying = [text for (text, _, _), phase in zip(rows, episode.phases) if phase == "carry"]
    assert carrying and all(f"holding {task.target.phrase}" in text for text in carrying)
    assert "holding nothing" in rows[0][0]
    # under noise the executed path leaves the clean one, the labels stay the expert's
    noisy = [(tool.state_text(state), t.instruction, a) for state, t, a, _ in tool.record([4], 0.25)]
    assert [t for t, _, _ in noisy][:3] != [t for t, _, _ in rows][:3]


def test_rows_put_the_scene_after_bos_and_train_only_the_actions(load_tool, tiny_tokenizer):
    tool = load_tool("state_text_policy")
    from ecot_jax.sim.dynamics import SimState
    from ecot_jax.sim.tasks import Task
    from ecot_jax.sim.world import Scene, TableObject

    objects = [TableObject("ball", "red", (0.3, 0.01, 0.0)), TableObject("bowl", "blue", (0.4, -0.1, 0.0))]
    state = SimState.initial(objects, [0.3, 0.0, 0.15, 0, 0, 0])
    task = Task(Scene(tuple(objects)), 0, 1, "put the red ball in the blue bowl")
    ids = tool.SceneRows(tiny_tokenizer, 160).actions.encode(np.linspace(-1, 1, 7)[None])
    text = tiny_tokenizer(tool.state_text(state), add_special_tokens=False)["input_ids"]
    for scene, prefix in (("text", text), ("tokens", [tiny_tokenizer.pad_token_id] * tool.SLOTS),
                          ("tokens_relative", [tiny_tokenizer.pad_token_id] * tool.SLOTS)):
        built = tool.SceneRows(tiny_tokenizer, 160, scene).build([state], [task], ids)
        tokens, targets = built["tokens"][0], built["loss_mask"][0]
        assert tokens[0] == tiny_tokenizer.bos_token_id and tokens[1:1 + len(prefix)].tolist() == prefix
        assert tokens[targets].tolist() == ids[0].tolist() + [tiny_tokenizer.eos_token_id]
        assert ("features" in built) == (scene != "text")
        features = built.get("features")
    # the privileged offsets: target and container from the tool point, in decimetres, on the gripper's row
    np.testing.assert_allclose(features[0, -1, -6:], [0.0, 0.1, -1.5, 1.0, -1.0, -1.5], atol=1e-6)
    np.testing.assert_array_equal(features[0, :, :-6], tool.state_features(state)[:, :-6])
    assert not tool.state_features(state)[:, -6:].any()
    # not privileged: every object's own offset from the tool point, in its own row
    own = tool.state_features(state, offsets=True)
    np.testing.assert_allclose(own[:2, -6:-3], [[0.0, 0.1, -1.5], [1.0, -1.0, -1.5]], atol=1e-6)
    assert not own[-1, -6:].any() and not own[:, -3:].any()
    with pytest.raises(ValueError, match="max_len"):
        tool.SceneRows(tiny_tokenizer, 20).build([state], [task], ids)
    with pytest.raises(ValueError, match="scene tokens"):
        tool.state_features(SimState.initial([objects[0]] * tool.SLOTS, [0.3, 0, 0.15, 0, 0, 0]))


@pytest.mark.parametrize("scene", ["text", "tokens_relative"])
def test_it_trains_and_runs_its_closed_loop(load_tool, random_checkpoint_dir, tiny_tokenizer_dir, tmp_path, scene):
    tool = load_tool("state_text_policy")
    assert tool.main(["--init", str(random_checkpoint_dir), "--tokenizer", str(tiny_tokenizer_dir), "--episodes", "1",
                      "--scene", scene, "--steps", "2", "--batch", "4", "--eval_episodes", "2",
                      "--eval_max_steps", "2", "--held_out_episodes", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    (last,) = report["log"]
    assert last["step"] == 2 and np.isfinite(last["loss"]) and 0 <= last["action_accuracy"] <= 1
    held = last["held_out"]
    assert held["frames"] > 10 and 0 <= held["whole"] <= min(held["axes"].values()) <= 1
    assert set(held["phases"]) >= {"approach", "carry"}
    loop = last["closed_loop"]
    assert loop["episodes"] == 2 and sum(loop["reasons"].values()) == 2 and 0 <= loop["successes"] <= 2

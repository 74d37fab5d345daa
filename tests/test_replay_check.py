"""tools/replay_check.py: the closed loop on a world's own recorded training episodes. Its specs
must be those episodes (the env's first frame and instruction are the TFDS episode's), the
scripted expert must act them all out, and a request past the train split is a clear error."""

import json

import numpy as np
import pytest
import tensorflow_datasets as tfds

from ecot_jax.sim.env import TabletopEnv
from ecot_jax.synthetic import read_manifest
from ecot_jax.synthetic.generate import bridge_file_key


def _train_episodes(root):
    version = read_manifest(root)["datasets"]["bridge_orig"]["version"]
    builder = tfds.builder_from_directory(f"{root}/tfds/bridge_orig/{version}")
    episodes = {}
    for episode in tfds.as_numpy(builder.as_dataset(split="train")):
        meta = episode["episode_metadata"]
        first = next(iter(episode["steps"]))
        episodes[(meta["file_path"].decode(), int(meta["episode_id"]))] = first
    return episodes


def test_specs_are_the_recorded_training_episodes(load_tool, small_synthetic_world):
    tool = load_tool("replay_check")
    specs = tool.training_episode_specs(small_synthetic_world, 3)
    recorded = _train_episodes(small_synthetic_world)
    assert len(specs) == len(recorded) == 3 and {s.suite for s in specs} == {"training_episodes"}
    env = TabletopEnv(end_on_success=False)
    for index, spec in enumerate(specs):
        first = recorded[bridge_file_key(index)]
        observation = env.reset(spec.seed, spec.task)
        assert observation.instruction == first["language_instruction"].decode()
        # the stored frame is the env's frame after JPEG (quality 95): a few grey levels apart
        stored = first["observation"]["image_0"].astype(float)
        assert np.abs(observation.image_0.astype(float) - stored).mean() < 2.0
        # ... and through the dataset's own image feature it is the stored frame, pixel for pixel
        assert np.array_equal(tool.StoredFrames(None).stored(observation.image_0), stored)
    # another episode's frame is far from it: the comparison above can fail
    other = env.reset(specs[1].seed, specs[1].task).image_0.astype(float)
    assert np.abs(other - recorded[bridge_file_key(0)]["observation"]["image_0"].astype(float)).mean() > 2.0


def test_the_expert_acts_out_every_training_episode(load_tool, small_synthetic_world, tmp_path, capsys):
    tool = load_tool("replay_check")
    assert tool.main(["--checkpoint", "expert", "--data_root", small_synthetic_world, "--episodes", "3",
                      "--out", str(tmp_path / "out"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 3 and summary["success_rate"] == 1.0
    assert (tmp_path / "out" / "closed_loop.json").is_file()


def test_more_episodes_than_the_train_split_is_an_error(load_tool, small_synthetic_world):
    tool = load_tool("replay_check")
    with pytest.raises(ValueError, match=r"has 3 bridge_orig training episodes; choose 1\.\.3"):
        tool.training_episode_specs(small_synthetic_world, 4)


class _AnswersWith:
    """A `BatchPolicy` that answers env i's frame with `answer(envs[i])` (it reads the state, as
    the scripted expert does, instead of the image)."""

    def __init__(self, envs, answer):
        self.envs, self.answer = envs, answer

    def reset(self, slots):
        pass

    def act(self, slots, observations):
        from ecot_jax.client.protocols import PolicyAct

        return [PolicyAct(action=self.answer(self.envs[slot]), chain_text="", action_valid=True) for slot in slots]


def _base_stats():
    import pathlib

    config = pathlib.Path(__file__).resolve().parents[1] / "data" / "base_mini" / "config.json"
    return json.loads(config.read_text())["norm_stats"]["bridge_orig"]


def test_on_path_agreement_scores_the_expert_whole_and_a_still_policy_by_its_zero_labels(load_tool, small_synthetic_world):
    from ecot_jax.sim.expert import expert_action, record_episode

    tool = load_tool("replay_check")
    specs = tool.training_episode_specs(small_synthetic_world, 2)
    stats = _base_stats()

    def agreement(answer):
        envs = tool.recorded_envs(specs)
        return tool.on_path_agreement(_AnswersWith(envs, answer), envs, stats, "bounds_q99")

    # the frames training reads are scored: each recorded episode but its first ("wait") and last ("done") frame
    labels = np.concatenate([record_episode(TabletopEnv(render=False), s.seed, s.task).actions[1:-1] for s in specs])

    def decoded(action):
        """The expert's action as a policy that writes its tokens exactly returns it (bin centres,
        un-normalised: the open gripper's 1.0 comes back as 0.996)."""
        from ecot_jax.data.normalization import normalize_actions, unnormalize_actions
        from ecot_jax.text.actions import ActionTokenizer

        tokens = ActionTokenizer(base_vocab_size=1024)
        return unnormalize_actions(tokens.decode(tokens.encode(normalize_actions(action[None], stats))), stats)[0]

    expert = agreement(lambda env: decoded(expert_action(env)))
    assert expert["frames"] == len(labels) and expert["left_out"] == 2 * len(specs)
    assert expert["whole_action"] == 1.0 and expert["invalid"] == 0
    assert set(expert["direction"].values()) == {1.0}
    assert {"approach", "descend"} <= set(expert["per_phase"])
    assert sum(part["frames"] for part in expert["per_phase"].values()) == expert["frames"]
    assert all(part["whole_action"] == 1.0 for part in expert["per_phase"].values())

    still = agreement(lambda env: np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32))
    bins = tool.action_bins(labels, stats, "bounds_q99")
    zero = tool.action_bins(np.array([0, 0, 0, 0, 0, 0, 1.0]), stats, "bounds_q99")
    assert still["whole_action"] == round(float((bins == zero).all(axis=1).mean()), 4) < 0.3
    assert still["per_axis"]["x"] == round(float((bins[:, 0] == zero[0]).mean()), 4) < 1.0
    # standing still is the right way exactly where the label stands still too
    assert still["direction"]["x"] == still["per_axis"]["x"]
    assert still["per_phase"]["descend"]["direction"]["z"] < 0.5   # descending is moving down

    broken = agreement(lambda env: np.full(7, np.nan, np.float32))
    assert broken["invalid"] == broken["frames"] == len(labels) and broken["whole_action"] == 0.0


def test_a_checkpoint_run_reports_its_agreement_on_the_recorded_states(load_tool, small_synthetic_world,
                                                                       random_checkpoint_dir, tmp_path, capsys):
    tool = load_tool("replay_check")
    out = tmp_path / "out"
    assert tool.main(["--checkpoint", str(random_checkpoint_dir), "--data_root", small_synthetic_world,
                      "--episodes", "1", "--out", str(out), "--stored_frames", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    on_path = json.loads((out / "on_path.json").read_text())
    assert summary["on_path"] == on_path and summary["episodes"] == 1
    stored = json.loads((out / "on_path_stored_frames.json").read_text())
    assert summary["on_path_stored_frames"] == stored and stored["frames"] == on_path["frames"]
    assert on_path["frames"] > 20 and set(on_path["per_axis"]) == set(tool.AXES)
    assert 0.0 <= on_path["whole_action"] <= min(on_path["per_axis"].values())


def test_the_tool_examples_pass(load_tool):
    import doctest

    result = doctest.testmod(load_tool("replay_check"))
    assert result.attempted >= 2 and result.failed == 0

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

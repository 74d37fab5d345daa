"""tools/gripper_state_probe.py: whether the gripper's patch token says if the gripper is open and
if it holds something. Its states must be the recorded training frames' own, its features the
gripper's patch read off the same layers as tools/perception_probe.py, and a read of a feature
that holds the state must score R^2 near 1."""

import doctest

import numpy as np
import pytest

from ecot_jax.sim.env import TabletopEnv
from ecot_jax.sim.expert import record_episode


def test_patch_index_doctest(load_tool):
    tool = load_tool("gripper_state_probe")
    assert doctest.run_docstring_examples(tool.patch_index, {"np": np}, verbose=False) is None
    assert doctest.testmod(tool).failed == 0


def test_the_states_are_the_recorded_frames_own(load_tool, small_synthetic_world):
    replay, tool = load_tool("replay_check"), load_tool("gripper_state_probe")
    images, points, opening, holding, episode = tool.recorded_states(small_synthetic_world, 2, image_size=56)
    specs = replay.training_episode_specs(small_synthetic_world, 2)
    recorded = [record_episode(TabletopEnv(render=False), s.seed, s.task) for s in specs]
    # the frames training reads: each episode but its first ("wait") and last ("done") step
    assert np.allclose(opening, np.concatenate([e.poses[1:-1, 6] for e in recorded]))
    assert images.shape == (len(opening), 56, 56, 3) and images.dtype == np.uint8
    assert np.array_equal(np.unique(episode), [0, 1]) and set(np.unique(holding)) == {0.0, 1.0}
    phases = np.concatenate([e.phases[1:-1] for e in recorded])
    assert holding[phases == "carry"].all() and not holding[phases == "approach"].any()
    assert ((points >= -28) & (points <= 56 + 28)).all()   # the tool point is on (or by) the frame


def test_the_features_are_the_gripper_patch_of_each_layer(load_tool, random_checkpoint_dir):
    tool, perception = load_tool("gripper_state_probe"), load_tool("perception_probe")
    from ecot_jax.checkpoints import load_checkpoint

    params, meta = load_checkpoint(str(random_checkpoint_dir))
    tower = meta.model.dino or meta.model.siglip
    size, patch = tower.image_size, tower.patch_size
    images = np.random.default_rng(0).integers(0, 256, (3, size, size, 3), dtype=np.uint8)
    patches = np.array([0, 1, (size // patch) ** 2 - 1])
    features = tool.gripper_patch_features(params, meta, images, patches, patch)
    assert np.allclose(features["pixels"][1] * 255, images[1, :patch, patch:2 * patch].ravel())
    for layer in ("projector", "towers"):
        tokens = perception.image_tokens(str(random_checkpoint_dir), images, layer=layer).reshape(3, (size // patch) ** 2, -1)
        assert np.allclose(features[layer], tokens[np.arange(3), patches], atol=1e-5)
    assert features["projector"].shape == (3, meta.model.llm.width)


def test_too_few_episodes_is_refused_before_any_model_runs(load_tool, small_synthetic_world, random_checkpoint_dir):
    tool = load_tool("gripper_state_probe")
    with pytest.raises(ValueError, match="--episodes=2"):
        tool.measure(str(random_checkpoint_dir), small_synthetic_world, episodes=2)


def test_a_feature_that_holds_the_state_reads_near_one_and_noise_near_zero(load_tool, random_checkpoint_dir,
                                                                           monkeypatch):
    tool = load_tool("gripper_state_probe")
    rng = np.random.default_rng(0)
    n = 240
    opening, holding = rng.uniform(0, 1, n), (rng.random(n) < 0.4).astype(float)
    states = (np.zeros((n, 8, 8, 3), np.uint8), np.zeros((n, 2)), opening, holding, np.repeat(np.arange(8), n // 8))
    monkeypatch.setattr(tool, "recorded_states", lambda *args: states)
    noise = rng.normal(size=(n, 16))
    monkeypatch.setattr(tool, "gripper_patch_features", lambda *args, **kwargs: {
        "pixels": noise, "towers": np.concatenate([noise, opening[:, None], holding[:, None]], 1),
        "projector": np.concatenate([noise, opening[:, None]], 1)})
    result = tool.measure(str(random_checkpoint_dir), "unused", episodes=8)
    r2 = result["r2"]
    assert r2["towers"]["opening"] > 0.95 and r2["towers"]["holding"] > 0.95
    assert r2["projector"]["opening"] > 0.95 and r2["projector"]["holding"] < 0.2
    assert r2["pixels"]["opening"] < 0.2 and result["frames"] == n and result["episodes"] == 8

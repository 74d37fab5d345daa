"""tools/perception_probe.py's regression: held-out R^2 near 1 for features that hold the position
linearly, about 0 or below for features that do not, scored on episodes the fit never saw."""

import numpy as np


def test_probe_finds_a_linear_position_and_not_a_missing_one(load_tool):
    tool = load_tool("perception_probe")
    rng = np.random.default_rng(0)
    frames, dims = 240, 500
    episode = np.repeat(np.arange(12), frames // 12)
    target = rng.uniform(0, 256, (frames, 2)).astype(np.float32)
    mixing = rng.normal(0, 1, (2, dims))
    holds = target @ mixing + rng.normal(0, 5.0, (frames, dims))       # the position, linearly, plus noise
    lacks = rng.normal(0, 1, (frames, dims))                             # nothing about it
    found, missing = tool.probe(holds, target, episode), tool.probe(lacks, target, episode)
    assert found["r2"] > 0.95 and found["px_error"] < 0.2 * found["mean_px_error"]
    assert missing["r2"] < 0.1 and found["frames"] == missing["frames"] == 4 * 20  # the last 4 of 12 episodes
    # Whitened (top principal components at unit variance), the position is still found: the fit
    # episodes alone set the components.
    assert tool.probe(tool.whitened(holds, episode, 64), target, episode)["r2"] > 0.95
    # Unknown positions (NaN) are left out; too few episodes give no answer.
    target[:40] = np.nan
    assert tool.probe(holds, target, episode)["r2"] > 0.95
    assert tool.probe(holds[:100], target[:100], episode[:100]) is None


def test_target_and_container_are_the_objects_in_the_order_the_instruction_names_them(load_tool):
    from types import SimpleNamespace

    frame = SimpleNamespace(gripper=[(10.0, 20.0)], instruction="put the red ball in the blue bowl",
                            objects=[("the blue bowl", (0, 0, 10, 10)), ("the green block", (50, 50, 60, 60)),
                                     ("the red ball", (100, 100, 110, 120))])
    points = load_tool("perception_probe").frame_points(frame)
    assert points["target"] == (105.0, 110.0) and points["container"] == (5.0, 5.0)
    assert points["gripper"] == (10.0, 20.0) and points["the green block"] == (55.0, 55.0)


def test_patch_position_reads_a_position_code_and_not_its_absence(load_tool):
    """Tokens that carry a code of their patch give R^2 ~1 for row and column; tokens that are only
    content (the same for every patch, plus noise) give ~0."""
    probe = load_tool("perception_probe")
    rng = np.random.default_rng(1)
    frames, patches, width = 18, 16, 24   # wider than the grid: a random code per patch is linearly decodable
    episode = np.arange(frames)
    code = rng.normal(size=(patches, width))
    coded = np.tile(code, (frames, 1, 1)) + 0.05 * rng.normal(size=(frames, patches, width))
    blind = np.tile(rng.normal(size=(1, 1, width)), (frames, patches, 1)) + rng.normal(size=(frames, patches, width))
    seen = probe.patch_position(coded.reshape(frames, -1), episode, patches)
    unseen = probe.patch_position(blind.reshape(frames, -1), episode, patches)
    assert seen["row"] > 0.95 and seen["column"] > 0.95
    assert unseen["row"] < 0.25 and unseen["column"] < 0.25

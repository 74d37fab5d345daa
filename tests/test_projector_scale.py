"""tools/projector_scale.py: its norm split on known tokens, and a rescaled copy whose image tokens are
exactly the factor times the original's while its text embeddings stay as they were."""

import doctest

import numpy as np


def test_the_split_of_known_tokens(load_tool):
    tool = load_tool("projector_scale")
    assert doctest.testmod(tool, verbose=False).failed == 0
    tokens = np.zeros((3, 4, 8)) + 2.0           # every token the same: all of it is the mean
    scale = tool.token_scale(tokens, np.ones((5, 8)))
    assert np.isclose(scale["mean_norm"], scale["image_token_norm"]) and scale["scene_rms"] == scale["place_rms"] == 0


def test_a_rescaled_copy_scales_the_image_tokens_and_nothing_else(load_tool, random_checkpoint_dir,
                                                                  small_synthetic_world, tmp_path, capsys):
    tool = load_tool("projector_scale")
    out = tmp_path / "scaled"
    assert tool.main(["--checkpoints", str(random_checkpoint_dir), "--images", f"{small_synthetic_world}/vlm/images",
                      "--frames", "6", "--rescale", "0.25", "--out", str(out), "--json"]) == 0
    import json

    printed = capsys.readouterr().out
    report = json.loads(printed[printed.index("{"):])
    before, after = report["checkpoints"][str(random_checkpoint_dir)], report["checkpoints"][str(out)]
    assert report["frames"] == 6
    assert np.isclose(after["image_token_norm"], 0.25 * before["image_token_norm"], rtol=1e-5)
    assert np.isclose(after["scene_rms"], 0.25 * before["scene_rms"], rtol=1e-4)
    assert after["text_embedding_norm"] == before["text_embedding_norm"]
    assert (out / "projector_scale.json").is_file()

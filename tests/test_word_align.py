"""training.word_align: each patch's target is the LLM's embedding of the words naming what covers
it; the stage trains the projector alone towards them and keeps everything else. Its tool
(tools/word_align_probe.py) runs it on one checkpoint."""

import doctest
import json

import numpy as np
import pytest

from ecot_jax.training import word_align


def test_word_ids_refuse_a_word_the_tokenizer_splits(tiny_tokenizer):
    assert doctest.testmod(word_align, verbose=False).failed == 0
    assert word_align.word_ids(tiny_tokenizer, ["table", "red"]).shape == (2,)
    with pytest.raises(ValueError, match="'purple' is 5 tokens"):
        word_align.word_ids(tiny_tokenizer, ["red", "purple"])


def test_patch_targets_split_between_colour_and_kind_words():
    # Two patches of four cells: one half covered by class-3 colour / class-4 kind and one cell by
    # the gripper (class 1 of both); one empty.
    colour = np.array([[[3, 3, 1, 0], [0, 0, 0, 0]]])
    kind = np.array([[[4, 4, 1, 0], [0, 0, 0, 0]]])
    colour_words, kind_words = np.array([50, 51, 52, 53]), np.array([50, 51, 60, 61, 62])
    weights = word_align.patch_word_weights(colour, kind, colour_words, kind_words, background_word=50, vocab=70)
    assert weights.sum(-1).tolist() == [[1.0, 1.0]]
    assert weights[0, 0, [53, 62, 51, 50]].tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.0])
    assert weights[0, 1, 50] == 1.0


def test_the_tool_aligns_the_projector_and_keeps_the_rest(load_tool, random_checkpoint_dir, world_words_tokenizer,
                                                          tmp_path, capsys):
    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.testing.param_trees import changed_leaf_share, changed_parts

    tool = load_tool("word_align_probe")
    out = tmp_path / "aligned"
    assert tool.main(["--init", str(random_checkpoint_dir), "--tokenizer", str(world_words_tokenizer), "--out", str(out),
                      "--frames", "12", "--steps", "30", "--batch", "8", "--learning_rate", "3e-3",
                      "--where_weight", "0.5"]) == 0
    assert "word align step 30/30" in capsys.readouterr().out
    before, _ = load_checkpoint(random_checkpoint_dir)
    after, _ = load_checkpoint(out)
    assert changed_parts(before, after) == {"projector"}
    assert changed_leaf_share(before["projector"], after["projector"]) == 1.0
    record = json.loads((out / "word_align.json").read_text())
    assert record["settings"]["where_weight"] == 0.5
    assert record["after"]["word_loss"] < 0.5 * record["before"]["word_loss"]
    assert record["after"]["where_loss"] < record["before"]["where_loss"]
    assert (out / "tokenizer").is_dir()
    with pytest.raises(SystemExit):
        tool.main(["--init", str(random_checkpoint_dir), "--out", str(out)])   # --out exists


def test_with_the_gripper_state_every_token_also_says_whether_it_holds(load_tool, random_checkpoint_dir,
                                                                     world_words_tokenizer, small_synthetic_world,
                                                                     tmp_path):
    from transformers import AutoTokenizer

    # the synthetic world's own tokenizer has the state words as single tokens, as the stage needs
    world = AutoTokenizer.from_pretrained(f"{small_synthetic_world}/tokenizer")
    assert word_align.word_ids(world, word_align.GRIPPER_STATE_WORDS).shape == (2,)
    out = tmp_path / "aligned_state"
    assert load_tool("word_align_probe").main([
        "--init", str(random_checkpoint_dir), "--tokenizer", str(world_words_tokenizer), "--out", str(out),
        "--frames", "24", "--steps", "60", "--batch", "8", "--learning_rate", "3e-3", "--gripper_state", "true",
        "--offset_unit", "7"]) == 0       # half the small model's 14-px patch
    record = json.loads((out / "word_align.json").read_text())
    assert record["settings"]["gripper_state"] is True and record["settings"]["offset_unit"] == 7
    before, after = record["before"], record["after"]
    assert {"holding", "opening_quarter"} <= set(after) and after["where_loss"] < before["where_loss"]
    assert after["word_loss"] < 0.5 * before["word_loss"]


def test_a_config_stage_without_a_tokenizer_says_so(random_checkpoint_dir, tmp_path):
    from ecot_jax.training import config_defaults

    config = config_defaults.base_config()
    config.init_checkpoint = str(random_checkpoint_dir)
    config.data.root = str(tmp_path)
    config.word_align.steps = 3
    with pytest.raises(ValueError, match="config.word_align.steps > 0 needs config.tokenizer"):
        word_align.ensure_word_align(config)
    assert not (tmp_path / "checkpoints").exists()

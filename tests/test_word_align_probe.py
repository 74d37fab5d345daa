"""tools/word_align_probe.py: each patch's target is the LLM's embedding of the words naming what
covers it; a run trains the projector alone towards them and keeps everything else."""

import doctest
import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def world_words_tokenizer(tmp_path_factory):
    """A tokenizer with the world's colour and kind words as single tokens, as the synthetic world's own."""
    from ecot_jax.text.tokenizer import train_tiny_tokenizer
    from ecot_jax.training.tower_targets import COLOUR_CLASSES, KIND_CLASSES

    texts = [f"the {colour} {kind} on the table near the gripper" for colour in COLOUR_CLASSES[2:]
             for kind in KIND_CLASSES[2:]] * 10
    return train_tiny_tokenizer(texts, tmp_path_factory.mktemp("world_words") / "tokenizer")


def test_word_ids_refuse_a_word_the_tokenizer_splits(load_tool, tiny_tokenizer):
    tool = load_tool("word_align_probe")
    assert doctest.testmod(tool, verbose=False).failed == 0
    assert tool.word_ids(tiny_tokenizer, ["table", "red"]).shape == (2,)
    with pytest.raises(ValueError, match="'purple' is 5 tokens"):
        tool.word_ids(tiny_tokenizer, ["red", "purple"])


def test_patch_targets_split_between_colour_and_kind_words(load_tool):
    tool = load_tool("word_align_probe")
    # Two patches of four cells: one half covered by class-3 colour / class-4 kind and one cell by
    # the gripper (class 1 of both); one empty.
    colour = np.array([[[3, 3, 1, 0], [0, 0, 0, 0]]])
    kind = np.array([[[4, 4, 1, 0], [0, 0, 0, 0]]])
    colour_words, kind_words = np.array([50, 51, 52, 53]), np.array([50, 51, 60, 61, 62])
    weights = tool.patch_word_weights(colour, kind, colour_words, kind_words, background_word=50, vocab=70)
    assert weights.sum(-1).tolist() == [[1.0, 1.0]]
    assert weights[0, 0, [53, 62, 51, 50]].tolist() == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.0])
    assert weights[0, 1, 50] == 1.0


def test_a_run_aligns_the_projector_and_keeps_the_rest(load_tool, random_checkpoint_dir, world_words_tokenizer, tmp_path,
                                                       capsys):
    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.testing.param_trees import changed_leaf_share, changed_parts

    tool = load_tool("word_align_probe")
    out = tmp_path / "aligned"
    assert tool.main(["--init", str(random_checkpoint_dir), "--tokenizer", str(world_words_tokenizer), "--out", str(out),
                      "--frames", "12", "--steps", "30",
                      "--batch", "8", "--learning_rate", "3e-3", "--where_weight", "0.5"]) == 0
    assert "step 30/30" in capsys.readouterr().out
    before, _ = load_checkpoint(random_checkpoint_dir)
    after, _ = load_checkpoint(out)
    assert changed_parts(before, after) == {"projector"}
    assert changed_leaf_share(before["projector"], after["projector"]) == 1.0
    record = json.loads((out / "word_align.json").read_text())
    assert record["after"]["word_loss"] < 0.5 * record["before"]["word_loss"]
    assert record["after"]["where_loss"] < record["before"]["where_loss"]
    assert (out / "tokenizer").is_dir()
    with pytest.raises(SystemExit):
        tool.main(["--init", str(random_checkpoint_dir), "--out", str(out)])   # --out exists

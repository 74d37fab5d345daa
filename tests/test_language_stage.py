"""training.language_stage: the scene written as text sits right after BOS and is never a target;
the answers are the targets `TokenBatcher.vlm` makes; a run trains the LLM only. Its tool
(tools/language_stage_probe.py) runs it on one checkpoint; a config chains the stages."""

import doctest
import json
from pathlib import Path

from ecot_jax.training import language_stage



def test_scene_rows_put_the_scene_after_bos_and_keep_the_answers(tiny_tokenizer_dir):
    from ecot_jax.text.actions import ActionTokenizer
    from ecot_jax.text.batches import TokenBatcher
    from ecot_jax.text.tokenizer import load_tokenizer

    tool = language_stage
    assert doctest.testmod(tool, verbose=False).failed == 0
    rows = tool.scene_rows(6, seed=0)
    assert all(text.startswith("Scene: ") and text.endswith(".") for text, _ in rows)
    assert all(turns[0][0] == "human" and turns[-1][0] == "gpt" for _, turns in rows)
    tokenizer = load_tokenizer(tiny_tokenizer_dir)
    batcher = TokenBatcher(tokenizer, 512, "pure", ActionTokenizer.for_tokenizer(tokenizer))
    spliced = tool.token_rows(batcher, tokenizer, rows, 512)
    plain = batcher.vlm([turns for _, turns in rows])
    for r, (text, _) in enumerate(rows):
        scene = tokenizer(text, add_special_tokens=False)["input_ids"]
        n = int(plain.token_mask[r].sum())
        assert spliced["tokens"][r, 0] == tokenizer.bos_token_id
        assert spliced["tokens"][r, 1:1 + len(scene)].tolist() == scene
        assert spliced["tokens"][r, 1 + len(scene):len(scene) + n].tolist() == plain.tokens[r, 1:n].tolist()
        assert not spliced["loss_mask"][r, :1 + len(scene)].any()
        assert spliced["loss_mask"][r].sum() == plain.loss_mask[r].sum() > 0
        assert spliced["token_mask"][r].sum() == n + len(scene)


def test_a_run_trains_the_llm_and_keeps_the_rest(load_tool, random_checkpoint_dir, tiny_tokenizer_dir, tmp_path, capsys):
    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.testing.param_trees import changed_parts

    tool = load_tool("language_stage_probe")
    out = tmp_path / "language_stage"
    assert tool.main(["--init", str(random_checkpoint_dir), "--tokenizer", str(tiny_tokenizer_dir), "--out", str(out),
                      "--rows", "410", "--steps", "2", "--batch", "4", "--max_len", "192"]) == 0
    printed = capsys.readouterr().out
    assert "language stage step 2/2" in printed and "colour" in printed
    before, _ = load_checkpoint(random_checkpoint_dir)
    after, _ = load_checkpoint(out)
    assert changed_parts(before, after) == {"llm"}
    record = json.loads((out / "language_stage.json").read_text())
    assert record["steps"] == 2 and "box" in record["kinds"]


def test_a_config_chains_the_stages_and_reuses_each(random_checkpoint_dir, world_words_tokenizer, tmp_path, capsys):
    """The trainer's stages on a config: the language stage, then word align on its output (the
    vision stage before them chains the same way; tests/test_tower_pretrain.py), each cached under
    data.root/checkpoints/ and reused by a second start; a changed word align setting remakes only
    that stage."""
    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.testing.param_trees import changed_parts
    from ecot_jax.training import config_defaults, word_align

    config = config_defaults.base_config()
    config.init_checkpoint = str(random_checkpoint_dir)
    config.tokenizer = str(world_words_tokenizer)
    config.data.root = str(tmp_path)
    config.language_stage.update(steps=2, rows=410, batch=4, max_len=192)
    config.word_align.update(steps=3, frames=8, batch=4)

    def start(config):
        for ensure in (language_stage.ensure_language_stage, word_align.ensure_word_align):
            config = ensure(config)
        return config

    resolved = start(config)
    assert capsys.readouterr().out.count("made now") == 2
    name = Path(resolved.init_checkpoint).name
    assert name.startswith(random_checkpoint_dir.name + "-language-") and "-words-" in name
    assert "language stage (" in resolved.init_checkpoint_source and "words stage (" in resolved.init_checkpoint_source
    words, _ = load_checkpoint(resolved.init_checkpoint)
    language, _ = load_checkpoint(resolved.init_checkpoint.rsplit("-words-", 1)[0])
    assert changed_parts(language, words) == {"projector"}

    assert start(config).init_checkpoint == resolved.init_checkpoint
    assert capsys.readouterr().out.count("cached") == 2
    config.word_align.where_weight = 0.0
    other = start(config)
    printed = capsys.readouterr().out
    assert printed.count("cached") == 1 and printed.count("made now") == 1
    assert other.init_checkpoint != resolved.init_checkpoint
    assert other.init_checkpoint.rsplit("-words-", 1)[0] == resolved.init_checkpoint.rsplit("-words-", 1)[0]

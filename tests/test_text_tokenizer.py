"""The tiny tokenizer is a real Llama-2-style tokenizer, loaded through AutoTokenizer like a checkpoint's."""

import json

import pytest
from transformers import AutoTokenizer

from ecot_jax.text.tokenizer import load_tokenizer, metaspace_id, reserved_action_token, train_tiny_tokenizer
from ecot_jax.testing.tiny_tokenizer import build_tiny_tokenizer, tiny_corpus


def test_llama_id_layout(tiny_tokenizer):
    tok = tiny_tokenizer
    assert (tok.unk_token_id, tok.bos_token_id, tok.eos_token_id) == (0, 1, 2)
    assert tok.convert_ids_to_tokens([3, 3 + 0x41, 258]) == ["<0x00>", "<0x41>", "<0xFF>"]
    assert tok.vocab_size == 1024 and len(tok) == 1025
    assert tok.pad_token == "<PAD>" and tok.pad_token_id == 1024
    assert tok.convert_ids_to_tokens([768, 1023]) == [reserved_action_token(0), reserved_action_token(255)]
    assert tok.convert_ids_to_tokens(metaspace_id(tok)) == "▁"


def test_bos_added_metaspace_prepended_and_byte_fallback(tiny_tokenizer):
    tok = tiny_tokenizer
    ids = tok("pick up é").input_ids
    assert ids[0] == 1 and ids[1:] == tok("pick up é", add_special_tokens=False).input_ids
    pieces = tok.convert_ids_to_tokens(ids)
    assert pieces[1].startswith("▁") and pieces[-3:] == ["▁", "<0xC3>", "<0xA9>"]  # é = C3 A9, no piece for it
    assert tok.decode(ids, skip_special_tokens=True) == "pick up é"
    assert tok("a</s>").input_ids[-1] == 2  # "</s>" text is the EOS special token, as for Llama-2


def test_ordinary_text_never_produces_reserved_action_ids(tiny_tokenizer):
    for text in tiny_corpus()[:60] + ["¿Qué? 123 [4, 5] ~!@#$%^&*()"]:
        assert max(tiny_tokenizer(text).input_ids) < 768, text


def test_reserved_tokens_round_trip_through_text(tiny_tokenizer):
    ids = list(range(768, 1024, 37))
    text = tiny_tokenizer.decode(ids)
    # Like Llama-2's last 256 pieces, each is one character with no merges: only the prepended "▁" is added.
    assert tiny_tokenizer(text, add_special_tokens=False).input_ids == [metaspace_id(tiny_tokenizer), *ids]


def test_saved_as_a_llama_checkpoint_and_loaded_by_autotokenizer(tiny_tokenizer_dir):
    config = json.loads((tiny_tokenizer_dir / "tokenizer_config.json").read_text())
    assert config["tokenizer_class"] == "LlamaTokenizer" and config["pad_token"] == "<PAD>"
    auto = AutoTokenizer.from_pretrained(str(tiny_tokenizer_dir))
    assert type(auto).__name__ == "LlamaTokenizer" and auto.is_fast
    assert auto("open the drawer").input_ids == load_tokenizer(tiny_tokenizer_dir)("open the drawer").input_ids


def test_training_is_deterministic(tmp_path, tiny_tokenizer_dir):
    again = build_tiny_tokenizer(tmp_path / "again")
    assert (again / "tokenizer.json").read_text() == (tiny_tokenizer_dir / "tokenizer.json").read_text()


def test_small_corpus_is_filled_up_to_the_reserved_block(tmp_path):
    tok = load_tokenizer(train_tiny_tokenizer(["just a few words", "a few more words"], tmp_path / "small", vocab_size=700))
    assert tok.vocab_size == 700 and tok.pad_token_id == 700
    assert tok.convert_ids_to_tokens(444) == reserved_action_token(0)


def test_training_errors(tmp_path):
    with pytest.raises(ValueError, match="vocab_size=600"):
        train_tiny_tokenizer(["abc"], tmp_path / "x", vocab_size=600)
    with pytest.raises(ValueError, match="Training text 1"):
        train_tiny_tokenizer(["ok", "bad " + reserved_action_token(3)], tmp_path / "y")


def test_load_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "missing")):
        load_tokenizer(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no tokenizer files"):
        load_tokenizer(tmp_path / "empty")

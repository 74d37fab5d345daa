"""Action tokenizer = OpenVLA's binning (`prismatic/vla/action_tokenizer.py`), numpy and jax alike."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.text.actions import ActionTokenizer


def test_known_ids_and_centres_of_the_7b_layout():
    tok = ActionTokenizer()  # 32000 / 256
    # digitize(x, linspace(-1, 1, 256)): -1 -> 1, 1 -> 256; id = 32000 - bin.
    values = np.array([-1.0, -2.0, 1.0, 5.0, 0.0, 0.004, -0.004], np.float32)
    # Edges e_k = -1 + 2k/255; e_127 = -0.00392, e_128 = +0.00392: 0.0 -> bin 128, 0.004 -> 129, -0.004 -> 127.
    assert tok.encode(values).tolist() == [31999, 31999, 31744, 31744, 31872, 31871, 31873]
    centres = tok.decode(np.array([31999, 31744, 31872, 32000, 31000]))
    # centre k = -1 + (2k + 1)/255; id 31999 -> k 0, 31744 -> k 255 clipped to 254, 31872 -> k 127.
    expected = [-1 + 1 / 255, -1 + 509 / 255, -1 + 255 / 255, -1 + 1 / 255, -1 + 509 / 255]
    np.testing.assert_allclose(centres, expected, rtol=0, atol=1e-7)
    assert centres.dtype == np.float32
    assert (tok.first_id, tok.last_id) == (31744, 31999)


@pytest.mark.parametrize("base, n_bins", [(32000, 256), (1024, 256), (100, 10)])
def test_jax_equals_numpy_including_exact_bin_edges(base, n_bins):
    tok = ActionTokenizer(base_vocab_size=base, n_bins=n_bins)
    rng = np.random.default_rng(0)
    edges = tok.bins.astype(np.float32)
    near = np.concatenate([edges, np.nextafter(edges, np.float32(-2)), np.nextafter(edges, np.float32(2))])
    values = np.concatenate([rng.uniform(-1.2, 1.2, 500).astype(np.float32), near]).reshape(-1, 1)
    ids_np = tok.encode(values)
    ids_jax = jax.jit(tok.encode)(jnp.asarray(values))
    assert ids_np.dtype == np.int32 and ids_jax.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(ids_jax), ids_np)
    assert ids_np.min() == base - n_bins and ids_np.max() == base - 1
    np.testing.assert_allclose(np.asarray(jax.jit(tok.decode)(jnp.asarray(ids_np))), tok.decode(ids_np), atol=1e-7)


def test_decode_error_is_within_half_a_bin_and_shapes_are_kept():
    tok = ActionTokenizer(1024, 256)
    actions = np.random.default_rng(1).uniform(-0.99, 0.99, (3, 5, 7)).astype(np.float32)
    ids = tok.encode(actions)
    assert ids.shape == (3, 5, 7) and tok.is_action(ids).all()
    assert np.abs(tok.decode(ids) - actions).max() <= (2 / 255) / 2 + 1e-6


def test_bad_inputs_raise_clear_errors():
    tok = ActionTokenizer()
    with pytest.raises(ValueError, match="NaN"):
        tok.encode(np.array([0.0, np.nan]))
    with pytest.raises(TypeError, match="floating"):
        tok.encode(np.array([1, 2]))
    with pytest.raises(ValueError, match="n_bins"):
        ActionTokenizer(base_vocab_size=100, n_bins=300)


def test_for_tokenizer_uses_base_vocab_without_pad():
    class Fake:
        vocab_size = 1024
    assert ActionTokenizer.for_tokenizer(Fake()).first_id == 768

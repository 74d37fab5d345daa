"""The fast decode paths give the same numbers as the plain ones they replace.

- layer by layer (`unstack_layers` + `KVCache.unstacked`, what the sampler's token loop uses)
  against the scanned stacked layers of `VLA.decode_step`;
- text-only prefill (`images=None`: no towers, no patch slots) against all-False `has_image`;
- the sampler on a batch without images against full recomputation without the cache.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sampler import images, random_prompt, reference_greedy, tiny_vla  # noqa: F401 (fixtures)

from ecot_jax.inference.sampler import Sampler, pad_prompts
from ecot_jax.models.kv_cache import KVCache
from ecot_jax.models.llama import unstack_layers
from ecot_jax.models.vla import VLA


def _prefill(model, params, tokens, mask, pixels, has_image, cache_size):
    return jax.jit(lambda p, t, m, i, h: model.apply({"params": p}, t, i, h, m, cache_size=cache_size,
                                                     method=VLA.prefill))(params, tokens, mask, pixels, has_image)


_decode = jax.jit(lambda model, p, token, cache, layers: model.apply({"params": p}, token, cache, layers,
                                                                     method=VLA.decode_step), static_argnums=0)


def test_kv_cache_unstacked_round_trip():
    cache = KVCache.empty(num_layers=3, batch=2, size=5, num_kv_heads=2, head_dim=4, dtype="float32")
    cache = cache.replace(k=jnp.arange(cache.k.size, dtype=jnp.float32).reshape(cache.k.shape))
    split = cache.unstacked()
    assert split.is_unstacked and not cache.is_unstacked and split.size == cache.size == 5
    assert [k.shape for k in split.k] == [(2, 2, 5, 4)] * 3  # per layer [B, KV, C, hd]
    np.testing.assert_array_equal(split.k[1], cache.k[1])
    np.testing.assert_array_equal(split.stacked().k, cache.k)
    assert split.unstacked() is split and cache.stacked() is cache


def test_layer_by_layer_decode_equals_scanned_decode(tiny_vla, images):  # noqa: F811
    model, params = tiny_vla
    prompts = [random_prompt(5, seed=11), random_prompt(9, seed=12)]
    tokens, mask = pad_prompts(prompts, 16, model.config.pad_token_id)
    _, cache = _prefill(model, params, tokens, mask, images[:2], np.array([True, False]), 16 + 16 + 4)
    layers = unstack_layers(params["llm"])
    assert len(layers) == model.config.llm.depth
    scanned, split = cache, cache.unstacked()
    for step, token in enumerate([[7, 9], [300, 4], [55, 56]]):
        token = jnp.asarray(token, jnp.int32)
        want, scanned = _decode(model, params, token, scanned, None)
        got, split = _decode(model, params, token, split, layers)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=f"step {step}")
        assert split.is_unstacked and int(split.index) == int(scanned.index)
    np.testing.assert_allclose(split.stacked().k, scanned.k, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(split.stacked().v, scanned.v, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(split.valid, scanned.valid)
    np.testing.assert_array_equal(split.position, scanned.position)


def test_layer_params_and_cache_layout_must_match(tiny_vla, images):  # noqa: F811
    model, params = tiny_vla
    tokens, mask = pad_prompts([random_prompt(4, seed=1)], 16, model.config.pad_token_id)
    _, cache = _prefill(model, params, tokens, mask, images[:1], np.array([True]), 40)
    token = jnp.asarray([5], jnp.int32)
    with pytest.raises(ValueError, match="cache.unstacked"):
        _decode(model, params, token, cache, unstack_layers(params["llm"]))
    with pytest.raises(ValueError, match="layer_params"):
        _decode(model, params, token, cache.unstacked(), None)


def test_text_only_prefill_equals_masked_patch_slots(tiny_vla, images):  # noqa: F811
    model, params = tiny_vla
    prompts = [random_prompt(6, seed=3), random_prompt(13, seed=4)]
    tokens, mask = pad_prompts(prompts, 16, model.config.pad_token_id)
    patches = model.config.num_patches
    want, with_slots = _prefill(model, params, tokens, mask, images[:2], np.array([False, False]), 16 + patches + 3)
    got, text_only = _prefill(model, params, tokens, mask, None, None, 16 + 3)
    # Logits reach ~50 (the sharpened head): f32 round-off of the differently sized reductions.
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    assert int(text_only.index) == 16 and text_only.size == 19 and int(with_slots.index) == 16 + patches
    np.testing.assert_array_equal(text_only.position, with_slots.position)
    # Decoding on from either cache gives the same logits.
    token = jnp.asarray([8, 21], jnp.int32)
    want, _ = _decode(model, params, token, with_slots, None)
    got, _ = _decode(model, params, token, text_only, None)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="has_image=None"):
        _prefill(model, params, tokens, mask, None, np.array([False, False]), 19)


def test_sampler_without_images_equals_full_recomputation(tiny_vla, images):  # noqa: F811
    model, params = tiny_vla
    prompts = [random_prompt(7, seed=21), random_prompt(12, seed=22)]
    has_image = np.array([False, False])
    sampler = Sampler(model, params, max_new_tokens=6)
    out = sampler(prompts, images[:2], has_image)
    for row, prompt in enumerate(prompts):
        expected = reference_greedy(params, prompt, images[row], False, 6, model.config.eos_token_id)
        assert out.row(row) == expected, f"row {row}"
    sampler(prompts, images[:2])  # with images: a second program (towers and patch slots)
    assert sampler.num_compiles == 2


def test_sampler_with_and_without_split_layers_agree(tiny_vla, images):  # noqa: F811
    model, params = tiny_vla
    prompts = [random_prompt(5, seed=31), random_prompt(10, seed=32)]
    split = Sampler(model, params, max_new_tokens=5)
    scanned = Sampler(model, params, max_new_tokens=5, split_layers=False)
    assert split.split_layers and not scanned.split_layers  # params on CPU: split by default
    a, b = split(prompts, images[:2], np.array([True, False])), scanned(prompts, images[:2], np.array([True, False]))
    np.testing.assert_array_equal(a.tokens, b.tokens)
    np.testing.assert_allclose(a.logprobs, b.logprobs, rtol=1e-5, atol=1e-5)

"""The KV-cache sampler against argmax decoding by full recomputation (no cache) on random tiny VLAs.

The reference decodes each row on its own, unpadded, calling the model's full forward on the
whole sequence every step; the sampler uses left-padded ragged batches, prefill + while_loop decode.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.inference.sampler import Sampler, bucket_length, pad_prompts
from ecot_jax.inference.samplers import Greedy, Temperature, TopP
from ecot_jax.models import get_model_config
from ecot_jax.models.vla import VLA


def tiny_config(**changes):
    """The tiny config in float32 with 56px images (16 patches) so full recomputation is cheap."""
    cfg = get_model_config("tiny")
    dino = dataclasses.replace(cfg.dino, image_size=56)
    siglip = dataclasses.replace(cfg.siglip, image_size=56)
    return cfg.replace(dino=dino, siglip=siglip, dtype="float32", remat_policy="none", **changes)


@pytest.fixture(scope="module")
def tiny_vla():
    cfg = tiny_config()
    model = VLA(cfg)
    tokens = jnp.ones((1, 4), jnp.int32)
    images = jnp.zeros((1, 56, 56, 3), jnp.uint8)
    params = model.init(jax.random.key(0), tokens, images, jnp.ones((1,), bool), jnp.ones((1, 4), bool))["params"]
    # Random init gives nearly flat logits; sharpen them so argmax is far from float round-off ties.
    params = jax.tree_util.tree_map(lambda x: x, params)
    params["llm"]["lm_head"]["kernel"] = params["llm"]["lm_head"]["kernel"] * 30.0
    return model, params


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(3, 56, 56, 3), dtype=np.uint8)


def random_prompt(length, seed, vocab=1000):
    rng = np.random.default_rng(seed)
    return [1] + rng.integers(3, vocab, size=length - 1).tolist()


REFERENCE_LENGTH = 48  # right-padded length of the reference's sequences: one compiled forward


@jax.jit
def _text_logits(params, tokens, images, has_image, token_mask):
    return VLA(tiny_config()).apply({"params": params}, tokens, images, has_image, token_mask, method=VLA.text_logits)


def reference_greedy(params, prompt, image, has_image, steps, eos_id):
    """Argmax by full recomputation: the whole sequence through the model's forward every step.

    The sequence is right-padded (pads masked, so causal attention never sees them) to a fixed
    length so one compiled forward serves every step."""
    tokens = list(prompt)
    out = []
    for _ in range(steps):
        padded = np.zeros((1, REFERENCE_LENGTH), np.int32)
        padded[0, :len(tokens)] = tokens
        mask = np.arange(REFERENCE_LENGTH)[None] < len(tokens)
        logits = _text_logits(params, padded, image[None], np.array([has_image]), mask)
        token = int(jnp.argmax(logits[0, len(tokens) - 1]))
        out.append(token)
        tokens.append(token)
        if token == eos_id:
            break
    return out


def test_bucket_length_and_padding():
    assert [bucket_length(n) for n in (1, 16, 17, 33, 64, 65, 129)] == [16, 16, 32, 64, 64, 128, 192]
    tokens, mask = pad_prompts([[1, 5, 6], [1]], 5, pad_id=9)
    np.testing.assert_array_equal(tokens, [[9, 9, 1, 5, 6], [9, 9, 9, 9, 1]])
    np.testing.assert_array_equal(mask, [[0, 0, 1, 1, 1], [0, 0, 0, 0, 1]])
    with pytest.raises(ValueError, match="prompt 0 has 3 tokens"):
        pad_prompts([[1, 2, 3]], 2, pad_id=0)


def test_greedy_equals_full_recomputation_batch_one(tiny_vla, images):
    model, params = tiny_vla
    prompt = random_prompt(7, seed=1)
    sampler = Sampler(model, params, max_new_tokens=10)
    out = sampler([prompt], images[:1])
    expected = reference_greedy(params, prompt, images[0], True, 10, model.config.eos_token_id)
    assert out.row(0) == expected
    assert out.lengths[0] == len(expected)
    # logprobs are the model's log-softmax at the chosen token: all finite and <= 0.
    assert np.all(out.logprobs[0, : out.lengths[0]] <= 0) and np.all(np.isfinite(out.logprobs))


def test_greedy_equals_full_recomputation_ragged_batch(tiny_vla, images):
    model, params = tiny_vla
    prompts = [random_prompt(5, seed=2), random_prompt(11, seed=3), random_prompt(18, seed=4)]
    has_image = np.array([True, False, True])
    out = Sampler(model, params, max_new_tokens=8)(prompts, images, has_image)
    assert out.prompt_length == 32  # the longest prompt (18) is bucketed up
    for row, prompt in enumerate(prompts):
        expected = reference_greedy(params, prompt, images[row], has_image[row], 8, model.config.eos_token_id)
        assert out.row(row) == expected, f"row {row}"


def test_eos_stops_one_row_while_others_continue(tiny_vla, images):
    model, params = tiny_vla
    prompts = [random_prompt(6, seed=7), random_prompt(9, seed=8)]
    free = Sampler(model, params, max_new_tokens=8)(prompts, images[:2])
    row0, row1 = free.row(0), free.row(1)
    # Declare a token that row 0 emits early (and row 1 later or never) to be EOS.
    candidates = [t for i, t in enumerate(row0) if i >= 2 and t not in row0[:i] and (t not in row1 or row1.index(t) > i + 1)]
    assert candidates, f"the random model gave no usable EOS candidate: {row0} {row1}; pick other seeds"
    eos = candidates[0]
    stop_at = row0.index(eos) + 1
    eos_model = VLA(model.config.replace(eos_token_id=eos))
    out = Sampler(eos_model, params, max_new_tokens=8)(prompts, images[:2])
    assert out.row(0) == row0[:stop_at] and out.finished[0]
    assert np.all(out.tokens[0, stop_at:] == model.config.pad_token_id)
    assert np.all(out.logprobs[0, stop_at:] == 0)
    expected1 = row1[: row1.index(eos) + 1] if eos in row1 else row1
    assert out.row(1) == expected1 and out.lengths[1] == len(expected1) > stop_at
    assert out.finished[1] == (eos in row1)


def test_forced_prefix_is_honoured(tiny_vla, images):
    model, params = tiny_vla
    prompt = random_prompt(8, seed=7)
    sampler = Sampler(model, params, max_new_tokens=8)
    free = sampler([prompt], images[:1]).row(0)
    # Forcing the model's own first 3 tokens continues exactly where free decoding went.
    continued = sampler([prompt + free[:3]], images[:1], max_new_tokens=5).row(0)
    assert continued == free[3:8]
    # Forcing other tokens: the continuation is the argmax after that prefix, not the free one.
    forced = [17, 23, 42]
    out = sampler([prompt + forced], images[:1], max_new_tokens=5).row(0)
    expected = reference_greedy(params, prompt + forced, images[0], True, 5, model.config.eos_token_id)
    assert out == expected


def test_recompiles_bounded_within_a_bucket(tiny_vla, images):
    model, params = tiny_vla
    sampler = Sampler(model, params, max_new_tokens=3)
    for length in (17, 20, 25, 32):
        sampler([random_prompt(length, seed=length)], images[:1])
    assert sampler.num_compiles == 1
    sampler([random_prompt(33, seed=33)], images[:1])
    assert sampler.num_compiles == 2


def test_top_p_to_zero_is_greedy_and_sampling_is_seeded(tiny_vla, images):
    model, params = tiny_vla
    prompts = [random_prompt(6, seed=8), random_prompt(10, seed=9)]
    sampler = Sampler(model, params, max_new_tokens=6)
    greedy = sampler(prompts, images[:2], rule=Greedy())
    top_p = sampler(prompts, images[:2], rule=TopP(p=1e-6), rng=jax.random.key(5))
    np.testing.assert_array_equal(top_p.tokens, greedy.tokens)
    # Unsharpen the model so temperature sampling has real choices.
    flat = dict(params, llm=dict(params["llm"], lm_head={"kernel": params["llm"]["lm_head"]["kernel"] / 30.0}))
    warm = Sampler(model, flat, max_new_tokens=6, rule=Temperature(1.0))
    a = warm(prompts, images[:2], rng=jax.random.key(1))
    b = warm(prompts, images[:2], rng=jax.random.key(1))
    c = warm(prompts, images[:2], rng=jax.random.key(2))
    np.testing.assert_array_equal(a.tokens, b.tokens)
    assert not np.array_equal(a.tokens, c.tokens)


def test_top_p_keeps_exactly_the_nucleus():
    probs = jnp.array([[0.5, 0.3, 0.15, 0.05]])
    logits = jnp.log(probs)
    keys = jax.random.split(jax.random.key(0), 2000)
    draw = jax.vmap(lambda rule_key: TopP(p=0.75)(logits, rule_key)[0])
    ids = np.asarray(draw(keys))
    assert set(ids.tolist()) == {0, 1}
    assert abs((ids == 0).mean() - 0.5 / 0.8) < 0.04  # renormalised inside the nucleus
    ids = np.asarray(jax.vmap(lambda k: TopP(p=0.85)(logits, k)[0])(keys))
    assert set(ids.tolist()) == {0, 1, 2}
    with pytest.raises(ValueError, match="p must be in"):
        TopP(p=0.0)
    with pytest.raises(ValueError, match="use Greedy"):
        Temperature(0.0)

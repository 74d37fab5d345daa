"""Model tests on the `tiny` size in float32 (plus `7b` shapes via `jax.eval_shape`, no allocation).

What they prove: the sequence layout and masks, that padding and text-only rows behave exactly like
running the real tokens alone, that the KV-cache path (prefill + one-token decode) reproduces the
full-sequence logits, that GQA matches Hugging Face's repeat_kv semantics, that remat policies and
dtypes do not change the maths, and that the `7b` param tree has the OpenVLA checkpoint's shapes.
Numerical parity against transformers' PyTorch models lives in tests/test_parity.py.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.models import VLA, Llama, LlamaConfig, VLAConfig, ViTConfig, get_model_config

P = 256  # patch tokens of every size (224px / patch 14)
PAD = 1024  # tiny pad id


# ------------------------------------------------------------------------------------------------
# fixtures / helpers


@pytest.fixture(scope="module")
def tiny():
    return get_model_config("tiny").replace(dtype="float32")


@pytest.fixture(scope="module")
def params(tiny):
    tokens, images = _tokens(1, 4), _images(1)
    return jax.jit(VLA(tiny).init)(jax.random.PRNGKey(0), tokens, images)["params"]


def _tokens(batch, length, seed=0):
    rng = np.random.default_rng(seed)
    tokens = rng.integers(3, 1000, size=(batch, length)).astype(np.int32)
    tokens[:, 0] = 1  # BOS
    return jnp.asarray(tokens)


def _images(batch, seed=0):
    rng = np.random.default_rng(seed + 100)
    return jnp.asarray(rng.integers(0, 256, size=(batch, 224, 224, 3), dtype=np.uint8))


@functools.lru_cache(maxsize=None)
def _fn(cfg: VLAConfig, method: str, **static):
    model = VLA(cfg)
    return jax.jit(lambda p, *args: model.apply({"params": p}, *args, method=getattr(VLA, method), **static))


def _forward(cfg, p, *args):
    return _fn(cfg, "__call__")(p, *args)


def _text_logits(cfg, p, *args):
    return _fn(cfg, "text_logits")(p, *args)


def _close(a, b, atol=1e-5):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=atol, rtol=0)


# ------------------------------------------------------------------------------------------------
# configs


@pytest.mark.parametrize("name", ["tiny", "tiny_fast", "mini", "mini16", "small", "7b"])
def test_config_json_round_trip(name):
    cfg = get_model_config(name)
    assert VLAConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_config_sizes_and_errors():
    cfg = get_model_config("7b")
    assert (cfg.dino.run_depth, cfg.siglip.run_depth, cfg.num_patches, cfg.vision_width) == (23, 26, 256, 2176)
    assert (get_model_config("mini").num_patches, get_model_config("mini16").num_patches) == (64, 16)
    tiny = get_model_config("tiny")
    assert (tiny.llm.vocab_size, tiny.pad_token_id, tiny.base_vocab_size, tiny.dino.run_depth) == (1088, 1024, 1024, 2)
    with pytest.raises(ValueError, match="unknown model size 'huge'"):
        get_model_config("huge")
    with pytest.raises(ValueError, match="num_heads 4 is not a multiple of num_kv_heads 3"):
        LlamaConfig(vocab_size=64, width=64, depth=1, num_heads=4, num_kv_heads=3, mlp_dim=8)
    with pytest.raises(ValueError, match="unknown keys \\['colour'\\]"):
        ViTConfig.from_dict({**tiny.dino.to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="remat_policy 'some'"):
        tiny.replace(remat_policy="some")


# ------------------------------------------------------------------------------------------------
# sequence layout


def test_output_shapes_and_patch_mask(tiny, params):
    tokens, images = _tokens(2, 6), _images(2)
    logits, patch_mask = _forward(tiny, params, tokens, images, None, None)
    assert logits.shape == (2, 6 + P, tiny.llm.vocab_size) and logits.dtype == jnp.float32
    expected = np.zeros((2, 6 + P), bool)
    expected[:, 1 : 1 + P] = True  # [BOS][patches][text]
    np.testing.assert_array_equal(patch_mask, expected)
    assert np.isfinite(np.asarray(logits)).all()


def test_images_change_logits_and_wrong_images_fail(tiny, params):
    tokens = _tokens(2, 6)  # the shapes of test_output_shapes_and_patch_mask: no new compile
    a, _ = _forward(tiny, params, tokens, _images(2, seed=1), None, None)
    b, _ = _forward(tiny, params, tokens, _images(2, seed=2), None, None)
    assert np.abs(np.asarray(a[:, -1] - b[:, -1])).max() > 1e-3
    with pytest.raises(TypeError, match="uint8"):
        VLA(tiny).apply({"params": params}, tokens, _images(2).astype(jnp.float32))
    with pytest.raises(ValueError, match="224, 224, 3"):
        VLA(tiny).apply({"params": params}, tokens, jnp.zeros((2, 112, 112, 3), jnp.uint8))


def test_text_only_rows_equal_llm_without_patch_slots(tiny, params):
    tokens, images = _tokens(2, 6, seed=3), _images(2)
    has_image = jnp.array([False, True])
    logits = _text_logits(tiny, params, tokens, images, has_image, None)

    llm = Llama(tiny.llm)
    embeds = llm.apply({"params": params["llm"]}, tokens, method=Llama.embed)
    positions = jnp.broadcast_to(jnp.arange(6), (2, 6))
    text_only, _ = llm.apply({"params": params["llm"]}, embeds, positions, jnp.ones((2, 6), bool))
    _close(logits[0], text_only[0])
    # the image row does see its patches: same tokens, different logits
    assert np.abs(np.asarray(logits[1, 1:] - text_only[1, 1:])).max() > 1e-3


def test_text_logits_equal_text_positions_of_full_logits(tiny, params):
    tokens, images = _tokens(2, 6, seed=4), _images(2)
    has_image = jnp.array([True, False])
    full, patch_mask = _forward(tiny, params, tokens, images, has_image, None)
    text = _text_logits(tiny, params, tokens, images, has_image, None)
    _close(text, full[~patch_mask].reshape(2, 6, -1))


@pytest.mark.parametrize("side", ["right", "left"])
def test_padding_does_not_change_real_token_logits(tiny, params, side):
    real, images = _tokens(1, 5, seed=5), _images(1)
    padded = np.full((1, 9), PAD, np.int32)
    mask = np.zeros((1, 9), bool)
    if side == "right":
        padded[:, :5], mask[:, :5] = real, True
    else:
        padded[:, 4:], mask[:, 4:] = real, True
    ref = _text_logits(tiny, params, real, images, None, None)
    got = _text_logits(tiny, params, jnp.asarray(padded), images, None, jnp.asarray(mask))
    _close(got[np.asarray(mask)], ref[0])


# ------------------------------------------------------------------------------------------------
# KV cache


def _decode_matches_full(cfg, p, prompts, continuations, has_image, images, cache_size):
    """Left-pads `prompts` (lists of ids), prefills, decodes `continuations` column by column, and
    compares every step with the full-sequence `text_logits` of prompt + continuation."""
    batch, prompt_len = len(prompts), max(len(x) for x in prompts)
    tokens = np.full((batch, prompt_len), PAD, np.int32)
    mask = np.zeros((batch, prompt_len), bool)
    for b, prompt in enumerate(prompts):
        tokens[b, prompt_len - len(prompt) :], mask[b, prompt_len - len(prompt) :] = prompt, True

    prefill = _fn(cfg, "prefill", cache_size=cache_size)
    decode = _fn(cfg, "decode_step")
    logits, cache = prefill(p, jnp.asarray(tokens), images, has_image, jnp.asarray(mask))
    steps = [logits]
    for j in range(continuations.shape[1]):
        logits, cache = decode(p, jnp.asarray(continuations[:, j]), cache)
        steps.append(logits)
    steps = np.stack([np.asarray(s) for s in steps], axis=1)  # [B, 1 + n, V]

    # Reference: the full sequences, no cache, right-padded into one batch (right padding is
    # proven harmless by test_padding_does_not_change_real_token_logits).
    n = continuations.shape[1]
    full = np.full((batch, prompt_len + n), PAD, np.int32)
    full_mask = np.zeros(full.shape, bool)
    for b, prompt in enumerate(prompts):
        full[b, : len(prompt) + n] = np.concatenate([prompt, continuations[b]])
        full_mask[b, : len(prompt) + n] = True
    ref = np.asarray(_text_logits(cfg, p, jnp.asarray(full), images, has_image, jnp.asarray(full_mask)))

    assert int(cache.index) == prompt_len + P + n
    for b, prompt in enumerate(prompts):
        _close(steps[b], ref[b, len(prompt) - 1 : len(prompt) + n])
        assert int(cache.position[b]) == len(prompt) + n + P * int(has_image[b])


def test_prefill_then_decode_equals_full_sequence_batch_1(tiny, params):
    prompt = np.asarray(_tokens(1, 6, seed=6)[0])
    continuation = np.asarray(_tokens(1, 4, seed=7))
    _decode_matches_full(tiny, params, [prompt], continuation, jnp.array([True]), _images(1), cache_size=280)


def test_prefill_then_decode_equals_full_sequence_ragged_left_padded(tiny, params):
    prompts = [np.asarray(_tokens(1, 3, seed=8)[0]), np.asarray(_tokens(1, 7, seed=9)[0]), np.asarray(_tokens(1, 5, seed=10)[0])]
    continuation = np.asarray(_tokens(3, 3, seed=11))
    has_image = jnp.array([True, True, False])
    _decode_matches_full(tiny, params, prompts, continuation, has_image, _images(3), cache_size=272)


def test_prefill_rejects_small_cache(tiny, params):
    with pytest.raises(ValueError, match="cache_size 100 < prompt length 260"):
        VLA(tiny).apply({"params": params}, _tokens(1, 4), _images(1), cache_size=100, method=VLA.prefill)


# ------------------------------------------------------------------------------------------------
# GQA, remat, dtypes


def test_gqa_equals_multi_head_with_repeated_kv_heads(tiny, params):
    """Hugging Face's repeat_kv: query head h reads kv head h // (H / KV)."""
    gqa_cfg = tiny.llm
    assert gqa_cfg.num_kv_heads < gqa_cfg.num_heads  # the tiny size exercises the GQA path
    mha_cfg = LlamaConfig(**{**gqa_cfg.to_dict(), "num_kv_heads": gqa_cfg.num_heads})
    group, hd = gqa_cfg.num_heads // gqa_cfg.num_kv_heads, gqa_cfg.head_dim

    def repeat(kernel):  # [L, D, KV * hd] -> [L, D, H * hd]
        depth, width, _ = kernel.shape
        per_head = kernel.reshape(depth, width, gqa_cfg.num_kv_heads, hd)
        return jnp.repeat(per_head, group, axis=2).reshape(depth, width, gqa_cfg.num_heads * hd)

    gqa_params = params["llm"]
    mha_params = jax.tree_util.tree_map(lambda x: x, gqa_params)
    attn = dict(mha_params["layers"]["self_attn"])
    for name in ("k_proj", "v_proj"):
        attn[name] = {"kernel": repeat(gqa_params["layers"]["self_attn"][name]["kernel"])}
    mha_params = {**mha_params, "layers": {**mha_params["layers"], "self_attn": attn}}

    embeds = jax.random.normal(jax.random.PRNGKey(1), (2, 9, gqa_cfg.width))
    positions = jnp.broadcast_to(jnp.arange(9), (2, 9))
    valid = jnp.ones((2, 9), bool)
    gqa, _ = jax.jit(Llama(gqa_cfg).apply)({"params": gqa_params}, embeds, positions, valid)
    mha, _ = jax.jit(Llama(mha_cfg).apply)({"params": mha_params}, embeds, positions, valid)
    _close(gqa, mha)


def test_remat_policies_give_identical_outputs_and_grads(tiny, params):
    """Every policy recomputes the same maths: loss and grads of a text batch agree. (The LLM is
    checked; the towers are stacked by the same `stacked_layers`. Compiling the whole VLA's
    backward pass four times would cost a minute on two cores.)"""
    tokens = _tokens(2, 12, seed=12)
    positions = jnp.broadcast_to(jnp.arange(12), (2, 12))
    valid = jnp.ones((2, 12), bool)

    def loss_and_grads(policy):
        llm = Llama(tiny.llm, remat_policy=policy)

        def loss(p):
            embeds = llm.apply({"params": p}, tokens, method=Llama.embed)
            logits, _ = llm.apply({"params": p}, embeds, positions, valid)
            return jnp.mean(jax.nn.logsumexp(logits, axis=-1) - logits[..., 7])

        return jax.jit(jax.value_and_grad(loss))(params["llm"])

    ref_loss, ref_grads = loss_and_grads("none")
    for policy in ("nothing_saveable", "dots_saveable", "everything_saveable"):
        got_loss, got_grads = loss_and_grads(policy)
        _close(got_loss, ref_loss, atol=1e-6)
        jax.tree_util.tree_map(lambda a, b: _close(a, b, atol=1e-6), got_grads, ref_grads)


def test_bf16_compute_close_to_fp32(tiny, params):
    """bf16 compute (fp32 params) tolerance: max |logit diff| <= 0.05 * max |logit| (measured ~0.01)."""
    tokens, images = _tokens(2, 6, seed=13), _images(2)
    bf16 = tiny.replace(dtype="bfloat16")
    ref = np.asarray(_text_logits(tiny, params, tokens, images, None, None))
    got = np.asarray(_text_logits(bf16, params, tokens, images, None, None))
    assert got.dtype == np.float32
    assert np.abs(got - ref).max() <= 0.05 * np.abs(ref).max()
    assert np.abs(got - ref).max() > 0  # bf16 really ran


# ------------------------------------------------------------------------------------------------
# 7b shapes against the OpenVLA Hugging Face checkpoint

# (Hugging Face key with N for the layer index, torch shape, our param path). Per-layer keys are
# stacked on a leading axis of run_depth; torch Linear [out, in] -> kernel [in, out]; conv
# [O, I, kh, kw] -> [kh, kw, I, O]. DINOv2 block 23, SigLIP block 26, `norm` and `attn_pool`
# are unused by the forward (kept as extras by the importer).
_DINO, _SIG, _LLM = "vision_backbone.featurizer", "vision_backbone.fused_featurizer", "language_model"


def _vit_keys(prefix, ours, width, mlp, layer_scale, prefix_tokens):
    keys = [
        (f"{prefix}.patch_embed.proj.weight", (width, 3, 14, 14), f"{ours}/patch_embed/kernel"),
        (f"{prefix}.patch_embed.proj.bias", (width,), f"{ours}/patch_embed/bias"),
        (f"{prefix}.pos_embed", (1, 256, width), f"{ours}/pos_embed"),
    ]
    if prefix_tokens:
        keys += [(f"{prefix}.cls_token", (1, 1, width), f"{ours}/cls_token"),
                 (f"{prefix}.reg_token", (1, 4, width), f"{ours}/reg_token")]
    block = [("norm1.weight", (width,), "norm1/scale"), ("norm1.bias", (width,), "norm1/bias"),
             ("attn.qkv.weight", (3 * width, width), "attn/qkv/kernel"), ("attn.qkv.bias", (3 * width,), "attn/qkv/bias"),
             ("attn.proj.weight", (width, width), "attn/proj/kernel"), ("attn.proj.bias", (width,), "attn/proj/bias"),
             ("norm2.weight", (width,), "norm2/scale"), ("norm2.bias", (width,), "norm2/bias"),
             ("mlp.fc1.weight", (mlp, width), "mlp/fc1/kernel"), ("mlp.fc1.bias", (mlp,), "mlp/fc1/bias"),
             ("mlp.fc2.weight", (width, mlp), "mlp/fc2/kernel"), ("mlp.fc2.bias", (width,), "mlp/fc2/bias")]
    if layer_scale:
        block += [("ls1.scale_factor", (width,), "ls1/scale"), ("ls2.scale_factor", (width,), "ls2/scale")]
    return keys + [(f"{prefix}.blocks.N.{k}", s, f"{ours}/blocks/{o}") for k, s, o in block]


OPENVLA_7B_KEYS = (
    _vit_keys(_DINO, "dino", 1024, 4096, layer_scale=True, prefix_tokens=True)
    + _vit_keys(_SIG, "siglip", 1152, 4304, layer_scale=False, prefix_tokens=False)
    + [("projector.fc1.weight", (8704, 2176), "projector/fc1/kernel"), ("projector.fc1.bias", (8704,), "projector/fc1/bias"),
       ("projector.fc2.weight", (4096, 8704), "projector/fc2/kernel"), ("projector.fc2.bias", (4096,), "projector/fc2/bias"),
       ("projector.fc3.weight", (4096, 4096), "projector/fc3/kernel"), ("projector.fc3.bias", (4096,), "projector/fc3/bias"),
       (f"{_LLM}.model.embed_tokens.weight", (32064, 4096), "llm/embed_tokens/embedding"),
       (f"{_LLM}.model.norm.weight", (4096,), "llm/norm/scale"),
       (f"{_LLM}.lm_head.weight", (32064, 4096), "llm/lm_head/kernel")]
    + [(f"{_LLM}.model.layers.N.{k}", s, f"llm/layers/{o}") for k, s, o in [
        ("input_layernorm.weight", (4096,), "input_layernorm/scale"),
        ("post_attention_layernorm.weight", (4096,), "post_attention_layernorm/scale"),
        ("self_attn.q_proj.weight", (4096, 4096), "self_attn/q_proj/kernel"),
        ("self_attn.k_proj.weight", (4096, 4096), "self_attn/k_proj/kernel"),
        ("self_attn.v_proj.weight", (4096, 4096), "self_attn/v_proj/kernel"),
        ("self_attn.o_proj.weight", (4096, 4096), "self_attn/o_proj/kernel"),
        ("mlp.gate_proj.weight", (11008, 4096), "mlp/gate_proj/kernel"),
        ("mlp.up_proj.weight", (11008, 4096), "mlp/up_proj/kernel"),
        ("mlp.down_proj.weight", (4096, 11008), "mlp/down_proj/kernel")]]
)
RUN_DEPTH = {"dino": 23, "siglip": 26, "llm": 32}


def _expected_shape(hf_key, torch_shape, ours):
    if len(torch_shape) == 4:  # conv
        shape = tuple(torch_shape[i] for i in (2, 3, 1, 0))
    elif len(torch_shape) == 2 and ours.endswith("kernel"):
        shape = torch_shape[::-1]
    else:
        shape = torch_shape
    if ".N." in hf_key:
        shape = (RUN_DEPTH[ours.split("/")[0]],) + shape
    return shape


def test_7b_param_shapes_match_openvla_checkpoint():
    cfg = get_model_config("7b")
    tokens = jax.ShapeDtypeStruct((1, 8), jnp.int32)
    images = jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.uint8)
    abstract = jax.eval_shape(VLA(cfg).init, jax.random.PRNGKey(0), tokens, images)["params"]
    ours = {"/".join(k.key for k in path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}

    expected = {o: _expected_shape(k, s, o) for k, s, o in OPENVLA_7B_KEYS}
    assert sorted(ours) == sorted(expected)
    for path, shape in expected.items():
        assert ours[path].shape == shape, (path, ours[path].shape, shape)
        assert ours[path].dtype == jnp.float32
    # spot checks written out in full
    assert ours["llm/embed_tokens/embedding"].shape == (32064, 4096)
    assert ours["dino/blocks/attn/qkv/kernel"].shape == (23, 1024, 3072)
    assert ours["siglip/blocks/mlp/fc1/kernel"].shape == (26, 1152, 4304)
    assert ours["projector/fc1/kernel"].shape == (2176, 8704)
    assert ours["llm/layers/mlp/down_proj/kernel"].shape == (32, 11008, 4096)

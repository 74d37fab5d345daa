"""Llama decoder (Llama-2 as in Hugging Face `LlamaForCausalLM`), full-sequence or against a KV cache.

Owns: RMSNorm (fp32, eps 1e-5), rotary embeddings in Hugging Face's rotate-half layout, grouped-
query attention (`num_kv_heads`; fp32 logits and softmax), SwiGLU MLP, untied `lm_head`, and
the KV-cache write/read inside the scanned layers, and the layer-by-layer decode path.

Decode is memory-bound: every token reads every weight once. Slicing layer `l` out of the stacked
`[L, ...]` params (what `nn.scan` does each iteration) makes XLA copy that slice before each
matmul, tripling the weight traffic. So the token loop (`Sampler`) slices the params and the cache
into per-layer arrays once, outside the loop (`unstack_layers`, `KVCache.unstacked`), and hands
them to `hidden_states(..., layer_params=...)`, which applies the same `LlamaLayer` one layer at a
time; the param tree stays stacked.

Inputs are embeddings, so the VLA can splice patch tokens in; `valid` marks real tokens (pads are
masked out as keys) and `positions` are the rotary position ids.

Example (a sketch, not run)::

    llm = Llama(cfg.llm)
    embeds = llm.apply({"params": p}, tokens, method=Llama.embed)           # [B, S, D]
    logits, _ = llm.apply({"params": p}, embeds, positions, valid)         # f32[B, S, V]
    logits, cache = llm.apply({"params": p}, embeds, positions, valid, init_cache(cfg.llm, B, 128, "float32"))
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ecot_jax.models.configs import LlamaConfig
from ecot_jax.models.kv_cache import KVCache
from ecot_jax.models.lora import linear
from ecot_jax.models.stacking import resolve_dtype, stacked_layers


def init_cache(cfg: LlamaConfig, batch: int, size: int, dtype) -> KVCache:
    """An empty cache of `size` slots for `cfg`, stored in `dtype` (the compute dtype)."""
    return KVCache.empty(cfg.depth, batch, size, cfg.num_kv_heads, cfg.head_dim, resolve_dtype(dtype))


def unstack_layers(llm_params) -> tuple:
    """`params["llm"]` -> one param dict per layer (static slices of the stacked `layers` subtree).

    Example (a sketch, not run)::

        per_layer = unstack_layers(params["llm"])
        len(per_layer), per_layer[0]["self_attn"]["q_proj"]["kernel"].shape
        # -> (4, (512, 512))
    """
    stacked = llm_params["layers"]
    depth = jax.tree.leaves(stacked)[0].shape[0]
    return tuple(jax.tree.map(lambda leaf, i=i: leaf[i], stacked) for i in range(depth))


def write_slots(buffer, new, layer, index):
    """`new: [B, S, KV, hd]` written into `buffer: [L, B, KV, C, hd]` at layer `layer` (or into one
    layer's `[B, KV, C, hd]`), slots
    `[index, index + S)`: one shared `index: int32[]`, or one start per row (`int32[B]`, the
    speculative verifier's rows accept different numbers of draft tokens)."""
    new = jnp.swapaxes(new.astype(buffer.dtype), 1, 2)  # [B, KV, S, hd]: head-major like the buffer
    # The stacked buffer is written at `layer`; one layer's own `[B, KV, C, hd]` buffer
    # (`KVCache.unstacked()`) has no layer axis.
    lead = () if buffer.ndim == 4 else (layer,)

    def at_layer(update):
        return update.reshape((1,) * len(lead) + update.shape)

    if jnp.ndim(index) == 0:
        return jax.lax.dynamic_update_slice(buffer, at_layer(new), (*lead, 0, 0, index, 0))
    write_row = lambda rows, row_new, start: jax.lax.dynamic_update_slice(rows, at_layer(row_new), (*lead, 0, start, 0))  # noqa: E731
    batch_axis = len(lead)
    return jax.vmap(write_row, in_axes=(batch_axis, 0, 0), out_axes=batch_axis)(buffer, new, index)


def rope_tables(positions, head_dim: int, theta: float):
    """`positions: int[B, S]` -> `(cos, sin): f32[B, S, head_dim]`, halves repeated (rotate-half layout)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    freqs = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x, cos, sin):
    """`x: [B, S, H, hd]` rotated as `x * cos + rotate_half(x) * sin`, with rotate_half(x) = [-x2, x1]."""
    x32 = x.astype(jnp.float32)
    x1, x2 = jnp.split(x32, 2, axis=-1)
    rotated = jnp.concatenate([-x2, x1], axis=-1)
    return (x32 * cos[:, :, None, :] + rotated * sin[:, :, None, :]).astype(x.dtype)


class RMSNorm(nn.Module):
    """`scale * x / sqrt(mean(x^2) + eps)`, the statistics in fp32 (like Hugging Face's LlamaRMSNorm)."""

    eps: float
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), self.param_dtype)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return scale.astype(self.dtype) * normed.astype(self.dtype)


class LlamaAttention(nn.Module):
    cfg: LlamaConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x, cos, sin, mask, cache_kv, layer, cache_index):
        """x: [B, S, D]; mask: bool[B, S, K] over the K keys (the S new ones, or the C cache slots);
        cache_kv: every layer's (k, v) [L, B, KV, C, hd] or None; layer: int32[] index of this layer.
        Returns (out [B, S, D], cache_kv with this layer's new keys written at slot cache_index)."""
        cfg = self.cfg
        batch, length, _ = x.shape
        heads, kv_heads, head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim

        def dense(features, name):
            return linear(features, name, cfg, self.dtype, self.param_dtype)

        q = dense(heads * head_dim, "q_proj")(x).reshape(batch, length, heads, head_dim)
        k = dense(kv_heads * head_dim, "k_proj")(x).reshape(batch, length, kv_heads, head_dim)
        v = dense(kv_heads * head_dim, "v_proj")(x).reshape(batch, length, kv_heads, head_dim)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)

        if cache_kv is None:
            keys, values, slots = k, v, "bcnd"  # [B, S, KV, hd]: the new tokens attend to each other
        else:
            # Write only the new tokens into the full [L, ...] buffer (in place inside the scan
            # carry), then read this layer's slots back for attention.
            cache_k, cache_v = cache_kv
            cache_k = write_slots(cache_k, k, layer, cache_index)
            cache_v = write_slots(cache_v, v, layer, cache_index)
            if cache_k.ndim == 4:  # this layer's own buffer
                keys, values = cache_k, cache_v
            else:
                keys = jax.lax.dynamic_index_in_dim(cache_k, layer, axis=0, keepdims=False)
                values = jax.lax.dynamic_index_in_dim(cache_v, layer, axis=0, keepdims=False)
            cache_kv = (cache_k, cache_v)
            # An attention window (a mask over fewer slots than the cache, see `hidden_states`)
            # reads only the first slots (none are cut when the buffer is the window's size).
            keys, values, slots = keys[:, :, : mask.shape[-1]], values[:, :, : mask.shape[-1]], "bncd"

        # GQA: query head h uses kv head h // group (Hugging Face's repeat_kv order).
        group = heads // kv_heads
        q = q.reshape(batch, length, kv_heads, group, head_dim)
        # A head-major cache's keys ([B, KV, C, hd]) as the left operand: each head's slots are read
        # as they lie, with no transposed copy of the cache.
        if slots == "bcnd":
            logits = jnp.einsum("bqngd,bcnd->bngqc", q, keys.astype(self.dtype), preferred_element_type=jnp.float32)
        else:
            logits = jnp.einsum("bncd,bqngd->bngqc", keys.astype(self.dtype), q, preferred_element_type=jnp.float32)
        logits = logits * head_dim**-0.5
        # A finite fill keeps fully masked rows (pad queries) finite instead of NaN.
        logits = jnp.where(mask[:, None, None, :, :], logits, jnp.finfo(jnp.float32).min)
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum(f"bngqc,{slots}->bqngd", probs, values.astype(self.dtype)).reshape(batch, length, heads * head_dim)
        return dense(cfg.width, "o_proj")(out), cache_kv


class LlamaMlp(nn.Module):
    """SwiGLU: `down(silu(gate(x)) * up(x))`."""

    cfg: LlamaConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x):
        def dense(features, name):
            return linear(features, name, self.cfg, self.dtype, self.param_dtype)

        gate = dense(self.cfg.mlp_dim, "gate_proj")(x)
        up = dense(self.cfg.mlp_dim, "up_proj")(x)
        return dense(self.cfg.width, "down_proj")(nn.silu(gate) * up)


class LlamaLayer(nn.Module):
    cfg: LlamaConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, carry, cos, sin, mask, cache_index):
        """carry = (x [B, S, D], cache_kv (k, v) [L, B, KV, C, hd] or None, layer int32[])."""
        x, cache_kv, layer = carry
        cfg, dt, pdt = self.cfg, self.dtype, self.param_dtype
        h = RMSNorm(cfg.norm_eps, dt, pdt, name="input_layernorm")(x)
        h, cache_kv = LlamaAttention(cfg, dt, pdt, name="self_attn")(h, cos, sin, mask, cache_kv, layer, cache_index)
        x = x + h
        x = x + LlamaMlp(cfg, dt, pdt, name="mlp")(RMSNorm(cfg.norm_eps, dt, pdt, name="post_attention_layernorm")(x))
        return (x, cache_kv, layer + 1), None


class Llama(nn.Module):
    """`(embeds [B, S, D], positions int32[B, S], valid bool[B, S], cache=None) -> (logits f32[B, S, V], cache)`.

    Without a cache: causal attention among the S tokens. With a cache: the S tokens are written
    into slots [cache.index, cache.index + S) and attend causally to every valid slot before them;
    the returned cache has `index += S` and `position += valid.sum(1)`.
    """

    config: LlamaConfig
    dtype: Any = "float32"
    param_dtype: Any = "float32"
    remat_policy: str = "none"

    def setup(self):
        cfg = self.config
        dtype, param_dtype = resolve_dtype(self.dtype), resolve_dtype(self.param_dtype)
        self._dtype = dtype
        self.embed_tokens = nn.Embed(cfg.vocab_size, cfg.width, dtype=dtype, param_dtype=param_dtype)
        Layers = stacked_layers(LlamaLayer, cfg.depth, self.remat_policy,
                                in_axes=(nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast))
        self.layers = Layers(cfg, dtype, param_dtype)
        self.norm = RMSNorm(cfg.norm_eps, dtype, param_dtype)
        self.lm_head = nn.Dense(cfg.vocab_size, use_bias=False, dtype=dtype, param_dtype=param_dtype)

    def embed(self, tokens):
        """`tokens: int32[B, S]` -> `[B, S, D]` in the compute dtype."""
        return self.embed_tokens(tokens)

    def hidden_states(self, embeds, positions, valid, cache: KVCache | None = None, layer_params=None,
                      window: int | None = None):
        """The final-norm hidden states `[B, S, D]` and the updated cache (None without one).

        `layer_params` (from `unstack_layers`, with a `cache.unstacked()` cache) runs the layers one
        by one from those per-layer arrays instead of scanning the stacked params; same numbers.
        `window` (static): attend to cache slots `[0, window)` only; the caller keeps every new
        token's slot below it. A decode loop grows it with the answer (`Sampler`), so a step
        costs what the filled slots cost, not the whole cache (masked slots add exact zeros)."""
        batch, length = valid.shape
        layerwise = layer_params is not None
        if layerwise and (cache is None or not cache.is_unstacked):
            raise ValueError("Llama: layer_params needs a cache split per layer (cache.unstacked())")
        if cache is not None and cache.is_unstacked and not layerwise:
            raise ValueError("Llama: a per-layer cache (cache.unstacked()) needs layer_params=unstack_layers(...)")
        cos, sin = rope_tables(positions, self.config.head_dim, self.config.rope_theta)
        if cache is None:
            key_valid, query_slots, layer_cache, cache_index = valid, jnp.arange(length), None, None
        else:
            if length > cache.size:
                raise ValueError(f"Llama: {length} new tokens do not fit a KV cache of {cache.size} slots")
            if jnp.ndim(cache.index) == 0:
                key_valid = jax.lax.dynamic_update_slice(cache.valid, valid.astype(bool), (0, cache.index))
            else:  # one write slot per row
                key_valid = jax.vmap(lambda row, new, start: jax.lax.dynamic_update_slice(row, new, (start,)))(
                    cache.valid, valid.astype(bool), cache.index)
            query_slots = jnp.reshape(cache.index, (-1, 1)) + jnp.arange(length)  # [1 or B, S]
            layer_cache, cache_index = (cache.k, cache.v), cache.index
        attended = key_valid.shape[1] if window is None else min(int(window), key_valid.shape[1])
        key_slots = jnp.arange(attended)
        mask = key_valid[:, None, :attended] & (key_slots[None, None, :] <= jnp.atleast_2d(query_slots)[:, :, None])

        x = embeds.astype(self._dtype)
        if layerwise:
            x, new_kv = self._layer_by_layer(x, layer_params, layer_cache, cos, sin, mask, cache_index)
        else:
            # The cache rides in the scan carry, so each layer writes only its new slots in place.
            carry = (x, layer_cache, jnp.zeros((), jnp.int32))
            (x, new_kv, _), _ = self.layers(carry, cos, sin, mask, cache_index)
        x = self.norm(x)
        if cache is None:
            return x, None
        new_cache = KVCache(
            k=new_kv[0],
            v=new_kv[1],
            valid=key_valid,
            position=cache.position + valid.sum(axis=1).astype(jnp.int32),
            index=cache.index + length,
        )
        return x, new_cache

    def _layer_by_layer(self, x, layer_params, layer_cache, cos, sin, mask, cache_index):
        """The scanned stack unrolled over per-layer params and per-layer `[B, KV, C, hd]` caches."""
        cfg = self.config
        if len(layer_params) != cfg.depth or len(layer_cache[0]) != cfg.depth:
            raise ValueError(f"Llama: {len(layer_params)} layer params / {len(layer_cache[0])} cache layers "
                             f"for a {cfg.depth}-layer model")
        layer = LlamaLayer(cfg, self._dtype, resolve_dtype(self.param_dtype), parent=None)
        new_k, new_v = [], []
        for params, k, v in zip(layer_params, *layer_cache):
            # Each layer's cache is its own [B, KV, C, hd] buffer.
            (x, (k, v), _), _ = layer.apply({"params": params}, (x, (k, v), jnp.zeros((), jnp.int32)),
                                            cos, sin, mask, cache_index)
            new_k.append(k)
            new_v.append(v)
        return x, (tuple(new_k), tuple(new_v))

    def lm_logits(self, hidden):
        """`[..., D]` hidden states -> f32 logits `[..., V]`."""
        return self.lm_head(hidden).astype(jnp.float32)

    def __call__(self, embeds, positions, valid, cache: KVCache | None = None, layer_params=None):
        if self.is_initializing():
            self.embed(jnp.zeros((1, 1), jnp.int32))  # create the embedding table too
        hidden, cache = self.hidden_states(embeds, positions, valid, cache, layer_params)
        return self.lm_logits(hidden), cache

"""One ViT tower in timm's layout, covering both OpenVLA towers: DINOv2 with registers
(class + 4 register tokens, LayerScale) and SigLIP (no prefix tokens).

Owns: on-device normalisation of uint8 images, patch embedding, the patch-only position
embedding, the pre-norm blocks, and the feature read-out (output of block `feature_block`,
prefix tokens dropped, no final norm; blocks after `feature_block` are never created).

Example (a sketch, not run)::

    vit = ViT(get_model_config("tiny").dino, dtype="float32")
    params = vit.init(rng, images)["params"]            # images: uint8[B, 224, 224, 3]
    vit.apply({"params": params}, images).shape
    # -> (B, 256, 32)
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ecot_jax.models.configs import ViTConfig
from ecot_jax.models.stacking import resolve_dtype, stacked_layers

# timm initialises DINOv2's LayerScale at 1e-5; checkpoints overwrite it anyway.
LAYER_SCALE_INIT = 1e-5


def _layer_norm(cfg: ViTConfig, dtype, param_dtype, name: str) -> nn.LayerNorm:
    # use_fast_variance=False: E[(x - mean)^2] like torch, not E[x^2] - mean^2.
    return nn.LayerNorm(epsilon=cfg.norm_eps, dtype=dtype, param_dtype=param_dtype, use_fast_variance=False, name=name)


class LayerScale(nn.Module):
    """Per-channel scale `x * scale` (timm `ls1` / `ls2`)."""

    width: int
    param_dtype: Any

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.constant(LAYER_SCALE_INIT), (self.width,), self.param_dtype)
        return x * scale.astype(x.dtype)


class ViTAttention(nn.Module):
    """Bidirectional multi-head attention with timm's fused `qkv` (columns ordered q | k | v, then heads)."""

    cfg: ViTConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x):  # x: [B, N, W]
        cfg = self.cfg
        batch, length, width = x.shape
        head_dim = width // cfg.num_heads
        qkv = nn.Dense(3 * width, dtype=self.dtype, param_dtype=self.param_dtype, name="qkv")(x)
        q, k, v = jnp.moveaxis(qkv.reshape(batch, length, 3, cfg.num_heads, head_dim), 2, 0)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * head_dim**-0.5
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(batch, length, width)
        return nn.Dense(width, dtype=self.dtype, param_dtype=self.param_dtype, name="proj")(out)


class ViTMlp(nn.Module):
    cfg: ViTConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x):
        h = nn.Dense(self.cfg.mlp_dim, dtype=self.dtype, param_dtype=self.param_dtype, name="fc1")(x)
        h = nn.gelu(h, approximate=False)  # timm's nn.GELU is the exact erf form
        return nn.Dense(self.cfg.width, dtype=self.dtype, param_dtype=self.param_dtype, name="fc2")(h)


class ViTBlock(nn.Module):
    """Pre-norm block: `x + ls1(attn(norm1(x)))`, then `x + ls2(mlp(norm2(x)))`."""

    cfg: ViTConfig
    dtype: Any
    param_dtype: Any

    @nn.compact
    def __call__(self, x, _=None):
        cfg, dt, pdt = self.cfg, self.dtype, self.param_dtype
        h = ViTAttention(cfg, dt, pdt, name="attn")(_layer_norm(cfg, dt, pdt, "norm1")(x))
        if cfg.layer_scale:
            h = LayerScale(cfg.width, pdt, name="ls1")(h)
        x = x + h
        h = ViTMlp(cfg, dt, pdt, name="mlp")(_layer_norm(cfg, dt, pdt, "norm2")(x))
        if cfg.layer_scale:
            h = LayerScale(cfg.width, pdt, name="ls2")(h)
        return x + h, None


class ViT(nn.Module):
    """`images: uint8[B, H, W, 3]` -> `features: [B, num_patches, width]` (compute dtype)."""

    config: ViTConfig
    dtype: Any = "float32"
    param_dtype: Any = "float32"
    remat_policy: str = "none"

    @nn.compact
    def __call__(self, images):
        cfg = self.config
        dtype, param_dtype = resolve_dtype(self.dtype), resolve_dtype(self.param_dtype)
        expected = (cfg.image_size, cfg.image_size, 3)
        if images.ndim != 4 or tuple(images.shape[1:]) != expected:
            raise ValueError(f"ViT: images must be uint8[B, {cfg.image_size}, {cfg.image_size}, 3], got shape {images.shape}")
        if images.dtype != jnp.uint8:
            raise TypeError(f"ViT: images must be uint8 (each tower normalises on device), got {images.dtype}")

        # Normalise in fp32 exactly as the reference's ToTensor + Normalize: x / 255, then (x - mean) / std.
        pixels = images.astype(jnp.float32) / 255.0
        pixels = (pixels - jnp.asarray(cfg.mean, jnp.float32)) / jnp.asarray(cfg.std, jnp.float32)

        p = cfg.patch_size
        x = nn.Conv(cfg.width, (p, p), strides=(p, p), padding="VALID", dtype=dtype, param_dtype=param_dtype,
                    name="patch_embed")(pixels.astype(dtype))
        batch = x.shape[0]
        x = x.reshape(batch, cfg.num_patches, cfg.width)

        # timm `no_embed_class` / reg models: pos_embed covers the patches only, and is added
        # before the prefix tokens are concatenated in front: [cls, reg_0..reg_R-1, patches].
        init = nn.initializers.normal(0.02)
        pos_embed = self.param("pos_embed", init, (1, cfg.num_patches, cfg.width), param_dtype)
        x = x + pos_embed.astype(dtype)
        prefix = []
        if cfg.class_token:
            prefix.append(self.param("cls_token", init, (1, 1, cfg.width), param_dtype))
        if cfg.num_registers > 0:
            prefix.append(self.param("reg_token", init, (1, cfg.num_registers, cfg.width), param_dtype))
        if prefix:
            prefix = [jnp.broadcast_to(t.astype(dtype), (batch,) + t.shape[1:]) for t in prefix]
            x = jnp.concatenate(prefix + [x], axis=1)

        Blocks = stacked_layers(ViTBlock, cfg.run_depth, self.remat_policy, in_axes=())
        x, _ = Blocks(cfg, dtype, param_dtype, name="blocks")(x)
        return x[:, cfg.num_prefix_tokens:]

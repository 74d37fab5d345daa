"""Model FLOPs of a train step, for the MFU estimate (model FLOPs, so remat recompute is not counted).

A dense matmul of an [m, k] by [k, n] costs 2mkn forward and twice that backward. Per example:
each tower runs its blocks over its patch + prefix tokens, the projector and the LLM over all
S = T + P slots, attention adds its score and value matmuls. Frozen towers need no backward at
all (nothing before them trains). Example, the tiny model, 64 text tokens, towers trained:

>>> cfg = get_model_config("tiny")
>>> train_flops_per_example(cfg, text_len=64, frozen_towers=False) > 3 * forward_flops_per_example(cfg, 64) * 0.99
True
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from ecot_jax.models.configs import VLAConfig, ViTConfig, get_model_config  # noqa: F401  (docstring)

# Dense bf16 peaks per chip (vendor numbers), for MFU on known accelerators.
PEAK_TFLOPS = {"TPU v4": 275.0, "TPU v5 lite": 197.0, "TPU v5e": 197.0, "TPU v5p": 459.0, "TPU v6 lite": 918.0,
               "NVIDIA H100": 989.0, "NVIDIA H200": 989.0, "NVIDIA A100": 312.0}


def _tower_forward(t: ViTConfig) -> float:
    tokens = t.num_patches + t.num_prefix_tokens
    per_block = 2 * tokens * (t.width * 3 * t.width + t.width * t.width + 2 * t.width * t.mlp_dim) + 4 * tokens * tokens * t.width
    patchify = 2 * t.num_patches * (t.patch_size ** 2 * 3) * t.width
    return t.run_depth * per_block + patchify


def _projector_forward(cfg: VLAConfig) -> float:
    d_in, d = cfg.vision_width, cfg.llm.width
    dims = [d_in, 4 * d_in, d, d] if len(cfg.towers) == 2 else [d_in, d, d]
    return 2 * cfg.num_patches * sum(a * b for a, b in zip(dims[:-1], dims[1:]))


def _llm_forward(cfg: VLAConfig, text_len: int) -> float:
    llm, seq = cfg.llm, text_len + cfg.num_patches
    hd = llm.head_dim
    attn_proj = llm.width * (llm.num_heads * hd) * 2 + llm.width * (llm.num_kv_heads * hd) * 2
    per_layer = 2 * seq * (attn_proj + 3 * llm.width * llm.mlp_dim) + 4 * seq * seq * llm.num_heads * hd
    return llm.depth * per_layer + 2 * text_len * llm.width * llm.vocab_size  # lm_head on the text slots


def forward_flops_per_example(cfg: VLAConfig, text_len: int) -> float:
    return sum(_tower_forward(t) for t in cfg.towers) + _projector_forward(cfg) + _llm_forward(cfg, text_len)


def train_flops_per_example(cfg: VLAConfig, text_len: int, frozen_towers: bool) -> float:
    towers = sum(_tower_forward(t) for t in cfg.towers)
    rest = _projector_forward(cfg) + _llm_forward(cfg, text_len)
    return (1 if frozen_towers else 3) * towers + 3 * rest


def measure_matmul_tflops(size: int = 1024, repeats: int = 5, dtype=jnp.float32) -> float:
    """Achieved TFLOP/s of one device on a square matmul: the CPU stand-in for a vendor peak."""
    a = jnp.ones((size, size), dtype)
    matmul = jax.jit(lambda x: x @ x)
    matmul(a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        matmul(a).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return 2 * size ** 3 / best / 1e12


def peak_tflops_per_device(configured: float = 0.0) -> tuple[float, str]:
    """(peak, how it was found): the config's value, the device kind's vendor peak, or a measured matmul."""
    if configured > 0:
        return configured, "config"
    kind = jax.devices()[0].device_kind
    for name, peak in PEAK_TFLOPS.items():
        if kind.startswith(name):
            return peak, f"vendor peak of {kind}"
    return measure_matmul_tflops(), f"measured matmul on {kind}"

"""The OpenVLA / Prismatic model in Flax Linen: configs, ViT towers, projector, Llama, VLA, KV cache.

The configs import without JAX (a PyTorch-only benchmark process reads them); the modules load
on first use of their names.
"""

import importlib

from ecot_jax.models.configs import (
    LlamaConfig,
    VLAConfig,
    ViTConfig,
    get_model_config,
)

_LAZY = {"KVCache": "kv_cache", "Llama": "llama", "init_cache": "llama", "Projector": "projector", "ViT": "vit",
         "VLA": "vla"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"ecot_jax.models.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'ecot_jax.models' has no attribute {name!r}")


__all__ = [
    "KVCache",
    "Llama",
    "LlamaConfig",
    "Projector",
    "VLA",
    "VLAConfig",
    "ViT",
    "ViTConfig",
    "get_model_config",
    "init_cache",
]

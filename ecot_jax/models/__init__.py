"""The OpenVLA / Prismatic model in Flax Linen: configs, ViT towers, projector, Llama, VLA, KV cache."""

from ecot_jax.models.configs import (
    LlamaConfig,
    VLAConfig,
    ViTConfig,
    get_model_config,
)
from ecot_jax.models.kv_cache import KVCache
from ecot_jax.models.llama import Llama, init_cache
from ecot_jax.models.projector import Projector
from ecot_jax.models.vit import ViT
from ecot_jax.models.vla import VLA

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

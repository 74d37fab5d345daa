"""A randomly initialised OpenVLA Hugging Face checkpoint directory, for any model size.

Owns what such a directory holds when nothing was trained: the tensors (the model's own Flax
init from a seed, mapped to OpenVLA's keys and torch layouts by `keymap`, plus random values for
the tower tensors OpenVLA's checkpoints carry but the forward never reads), `config.json` in
OpenVLA's format (`hf_config.hf_config_from_vla`, with the given `norm_stats`),
`dataset_statistics.json` (the same statistics, as OpenVLA's fine-tuning runs save them), one
`model.safetensors` (float32, written with numpy: no torch needed) and the tokenizer files. It is
the "released checkpoint" the `:tiny` runs import (`ecot_jax.training.generated_init`), so the
import -> fine-tune path runs in the main job. Example:

Example (a sketch, not run)::

    cfg = get_model_config("tiny")
    write_openvla_checkpoint("hf/tiny", cfg, random_openvla_tensors(cfg, seed=0),
                             tokenizer_dir="data/synthetic/tokenizer", norm_stats=stats)
    sorted(os.listdir("hf/tiny"))[:3]
    # -> ['config.json', 'dataset_statistics.json', 'model.safetensors']
    import_hf_checkpoint("hf/tiny", "ckpt/tiny")      # as `python -m ecot_jax.hf import` does
"""

from __future__ import annotations

import functools
import json
import os
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ecot_jax.checkpoints.side_files import TOKENIZER_FILES
from ecot_jax.convert.hf_config import UnsupportedConfigError, hf_config_from_vla, vla_config_from_hf
from ecot_jax.convert.keymap import checkpoint_tensor_shapes, hf_tensors_from_params, unused_tower_tensors
from ecot_jax.convert.safetensors_io import write_sharded
from ecot_jax.models.configs import VLAConfig
from ecot_jax.models.vla import VLA, init_params

GENERATOR_VERSION = 1  # bump whenever the generated content changes (it is part of the cache key)
# Stands in for the trained values of the tower tensors the forward never reads.
UNUSED_TENSOR_STD = 0.02


@functools.lru_cache(maxsize=4)
def _compiled_init(cfg: VLAConfig):
    """The jitted init of `cfg` (compiled once per process: a new seed costs no compile)."""
    model = VLA(cfg.replace(param_dtype="float32", dtype="float32", remat_policy="none"))
    return jax.jit(lambda rng: init_params(model, rng))


def random_openvla_tensors(cfg: VLAConfig, seed: int) -> dict[str, np.ndarray]:
    """`{HF key: float32 torch-layout array}` of every tensor of an OpenVLA checkpoint of `cfg`.

    The tensors the forward uses are the model's own random init (`VLA(cfg)`'s initialisers, so a
    run from them starts like a run from scratch); the unused tower tensors are N(0, 0.02), their
    norm weights ones. Deterministic from `seed` on a given JAX version.
    """
    params = jax.device_get(_compiled_init(cfg)(jax.random.key(seed)))
    used = hf_tensors_from_params(cfg, params)
    rng = np.random.default_rng(seed)
    unused = {key: np.ones(shape, np.float32) if fill == "ones" else rng.normal(0, UNUSED_TENSOR_STD, shape)
              for key, (shape, fill) in unused_tower_tensors(cfg).items()}
    tensors = {**used, **unused}
    return {key: np.asarray(tensors[key], np.float32) for key in checkpoint_tensor_shapes(cfg)}


def _check_round_trip(cfg: VLAConfig, config: dict, shapes: dict[str, tuple[int, ...]]) -> None:
    """The importer must read back exactly `cfg`'s towers and LLM from these files."""
    try:
        again = vla_config_from_hf(config, shapes)
    except (ValueError, KeyError) as error:
        raise UnsupportedConfigError(f"model config {cfg} cannot be written in OpenVLA's format: {error}") from error
    for part in ("dino", "siglip", "llm"):
        if getattr(again, part) != getattr(cfg, part):
            raise UnsupportedConfigError(f"model config: OpenVLA's format would import `{part}` as {getattr(again, part)}, "
                                         f"not {getattr(cfg, part)}; choose a size whose {part} it can express")
    if (again.pad_token_id, again.base_vocab_size) != (cfg.pad_token_id, cfg.base_vocab_size):
        raise UnsupportedConfigError(f"model config: pad_token_id {cfg.pad_token_id} / base_vocab_size "
                                     f"{cfg.base_vocab_size} differ; OpenVLA's format stores one pad_token_id for both")


def write_openvla_checkpoint(out_dir: str | os.PathLike, cfg: VLAConfig, tensors: dict[str, np.ndarray], *,
                             tokenizer_dir: str | os.PathLike, norm_stats: dict[str, Any]) -> Path:
    """Writes an OpenVLA Hugging Face directory into `out_dir` (new or empty; the caller makes it
    atomic): config.json, dataset_statistics.json, model.safetensors, the tokenizer files."""
    out_dir, tokenizer_dir = Path(out_dir), Path(tokenizer_dir)
    found = [name for name in TOKENIZER_FILES if (tokenizer_dir / name).is_file()]
    if "tokenizer.json" not in found and "tokenizer.model" not in found:
        raise FileNotFoundError(f"{tokenizer_dir}: no tokenizer.json or tokenizer.model to put in the checkpoint")
    expected = checkpoint_tensor_shapes(cfg)
    wrong = [k for k in expected if k not in tensors or tuple(tensors[k].shape) != expected[k]]
    if wrong or len(tensors) != len(expected):
        raise ValueError(f"write_openvla_checkpoint: tensors do not match {cfg}'s OpenVLA layout (e.g. {wrong[:3]}); "
                         "make them with random_openvla_tensors(cfg, seed)")
    config = hf_config_from_vla(cfg, norm_stats=norm_stats, torch_dtype="float32")
    _check_round_trip(cfg, config, expected)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = [(key, expected[key], np.dtype(np.float32)) for key in expected]
    write_sharded(out_dir, entries, lambda key: np.ascontiguousarray(tensors[key], np.float32),
                  max_shard_bytes=2**62, single_file=True)
    for name, content in (("config.json", config), ("dataset_statistics.json", norm_stats)):
        with open(out_dir / name, "w") as f:
            json.dump(content, f, indent=2)
    for name in found:
        shutil.copy2(tokenizer_dir / name, out_dir / name)
    return out_dir

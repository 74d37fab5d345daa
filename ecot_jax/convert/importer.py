"""OpenVLA Hugging Face checkpoint directory -> our checkpoint directory (params, meta, tokenizer, extras).

Owns the import: validate config.json, keys and shapes against the layout the config implies, then
stream the shards one tensor at a time into preallocated, disk-backed (np.memmap) param stacks, so
a 7B checkpoint converts in bounded RAM at either param dtype. Example:

Example (a sketch, not run)::

    import_hf_checkpoint("openvla-7b", "ckpt/openvla-7b")        # writes ckpt/openvla-7b/0/...
    params, meta = load_checkpoint("ckpt/openvla-7b")
    meta.prompt_style, meta.model.llm.vocab_size, meta.source.kind
    # -> ('pure', 32064, 'openvla-hf')
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ecot_jax.checkpoints import Checkpointer, CheckpointMeta, CheckpointSource
from ecot_jax.convert.hf_config import default_prompt_style, vla_config_from_hf
from ecot_jax.convert.keymap import TensorSpec, is_unused_tower_tensor, tensor_specs, to_flax_layout
from ecot_jax.convert.safetensors_io import ShardedReader
from ecot_jax.models.configs import VLAConfig

_SHOW = 20  # keys listed in an error message


class CheckpointKeyError(KeyError):
    """The checkpoint's tensor keys do not match the layout its config.json implies."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


def _listing(keys: list[str]) -> str:
    shown = ", ".join(keys[:_SHOW])
    return shown + (f", ... ({len(keys) - _SHOW} more)" if len(keys) > _SHOW else "")


def read_hf_config(hf_dir: Path) -> dict:
    path = hf_dir / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{hf_dir}: no config.json; point --hf_dir at an OpenVLA Hugging Face checkpoint directory")
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON: {error}") from error


def check_layout(cfg: VLAConfig, reader: ShardedReader, where: str) -> dict[str, TensorSpec]:
    """Raises on missing / unexpected keys (listed) or shape mismatches (key, expected, found)."""
    specs = tensor_specs(cfg)
    present = set(reader.keys())
    missing = [k for k in specs if k not in present]
    unexpected = sorted(k for k in present if k not in specs and not is_unused_tower_tensor(cfg, k))
    if missing or unexpected:
        lines = [f"{where}: tensor keys do not match the OpenVLA layout implied by config.json"]
        if missing:
            lines.append(f"  missing ({len(missing)}): {_listing(missing)}")
        if unexpected:
            lines.append(f"  unexpected ({len(unexpected)}): {_listing(unexpected)}")
        raise CheckpointKeyError("\n".join(lines))
    for key, spec in specs.items():
        if reader.shape(key) != spec.hf_shape:
            raise ValueError(f"{where}: shape mismatch for {key}: expected {list(spec.hf_shape)}, found {list(reader.shape(key))}")
    return specs


def _set_path(tree: dict, path: tuple[str, ...], value: Any) -> None:
    for name in path[:-1]:
        tree = tree.setdefault(name, {})
    tree[path[-1]] = value


def _dtype_summary(reader: ShardedReader, keys: list[str]) -> tuple[str, dict[str, str]]:
    counts = collections.Counter(reader.dtype(k).name for k in keys)
    main = counts.most_common(1)[0][0]
    return main, {k: reader.dtype(k).name for k in keys if reader.dtype(k).name != main}


def import_hf_checkpoint(hf_dir: str | os.PathLike, out_dir: str | os.PathLike, *, dtype: str = "float32",
                         prompt_style: str | None = None, chain_layout: str = "none",
                         rms_norm_eps: float | None = None, show_progress: bool = True) -> VLAConfig:
    """Converts `hf_dir` into step 0 of a new checkpoint directory `out_dir`; returns the model config.

    `dtype` is the stored param dtype (float32 keeps bfloat16 checkpoints exact); `prompt_style`
    defaults to the LLM backbone's (`pure` for Llama-2 backbones such as openvla-7b);
    `rms_norm_eps` overrides the LLM's (see hf_config: 1e-6 reproduces OpenVLA's HF port).
    """
    hf_dir, out_dir = Path(hf_dir), Path(out_dir)
    if not hf_dir.is_dir():
        raise FileNotFoundError(f"--hf_dir {hf_dir} is not a directory")
    config = read_hf_config(hf_dir)
    reader = ShardedReader(hf_dir)
    cfg = vla_config_from_hf(config, reader.shapes(), param_dtype=dtype, rms_norm_eps=rms_norm_eps)
    specs = check_layout(cfg, reader, str(hf_dir))
    if not any((hf_dir / name).exists() for name in ("tokenizer.json", "tokenizer.model")):
        raise FileNotFoundError(f"{hf_dir}: no tokenizer files (tokenizer.json or tokenizer.model)")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"--out {out_dir} is not empty; import into a new directory")
    out_dir.mkdir(parents=True, exist_ok=True)

    scratch = Path(tempfile.mkdtemp(prefix=".import-tmp-", dir=out_dir))
    try:
        leaves: dict[tuple[str, ...], np.memmap] = {}
        for spec in specs.values():
            if spec.path not in leaves:
                name = scratch / ("__".join(spec.path) + ".bin")
                leaves[spec.path] = np.memmap(name, dtype=np.dtype(dtype), mode="w+", shape=spec.param_shape)
        extras: dict[str, np.ndarray] = {}
        keys = list(reader.keys_in_file_order())
        total = sum(reader.nbytes(k) for k in keys)
        with tqdm(total=total, unit="B", unit_scale=True, desc="import", disable=not show_progress) as bar:
            for key in keys:
                tensor = reader.read(key)
                spec = specs.get(key)
                if spec is None:
                    extras[key] = np.array(tensor)  # bit-exact copy in the file's dtype
                else:
                    leaf = leaves[spec.path]
                    value = to_flax_layout(tensor, spec.layout).astype(leaf.dtype)
                    if spec.layer is None:
                        leaf[...] = value
                    else:
                        leaf[spec.layer] = value
                bar.update(reader.nbytes(key))
        reader.close()
        params: dict = {}
        for path, leaf in leaves.items():
            leaf.flush()
            _set_path(params, path, np.asarray(leaf))  # still disk-backed: orbax reads it in chunks
        main_dtype, overrides = _dtype_summary(reader, keys)
        meta = CheckpointMeta(model=cfg, prompt_style=prompt_style or default_prompt_style(config),
                              chain_layout=chain_layout, norm_stats=config.get("norm_stats"),
                              source=CheckpointSource.imported(str(hf_dir.absolute()), config, main_dtype, overrides))
        with Checkpointer(out_dir) as ckpt:
            ckpt.save(0, params, meta, force=True, copy_host_arrays=False)
            ckpt.wait()
            ckpt.save_tokenizer(hf_dir)
            ckpt.save_extras(extras)
        del params, leaves
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return cfg

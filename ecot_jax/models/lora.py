"""LoRA adapters on the LLM's linear layers: `y = x W + (alpha / r) * dropout(x) A B`.

Owns the adapter layer (`LoraDense`: same `kernel` as `nn.Dense`, plus `lora_a: [in, r]` and
`lora_b: [r, out]`), which params are adapters (`is_adapter_path`), folding adapters into the
kernels for export or fast inference (`merge_lora`), and the memory arithmetic of full fine-tuning
vs LoRA (`training_memory`). The settings live on `LlamaConfig` (`lora_rank`, `lora_alpha`,
`lora_dropout`, `lora_targets`) so a checkpoint's meta says whether its params carry adapters.

Initialisation follows PEFT's "gaussian" init that OpenVLA's `finetune.py` uses: `A ~ N(0, 1/r)`,
`B = 0`, so a fresh adapter leaves the model's outputs exactly unchanged. Dropout acts on the
adapter's input only and needs a `"dropout"` rng in `apply` (the train step passes one); without
it (evaluation, the policy) dropout is off.

>>> merged = merge_lora({"q_proj": {"kernel": np.ones((1, 2, 3)), "lora_a": np.ones((1, 2, 1)),
...                                 "lora_b": np.ones((1, 1, 3))}}, scale=0.5)
>>> sorted(merged["q_proj"]), merged["q_proj"]["kernel"][0, 0].tolist()
(['kernel'], [1.5, 1.5, 1.5])
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# The Llama linear layers LoRA can adapt; "all-linear" in PEFT (OpenVLA's choice) means all of them.
LLAMA_LINEAR_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
ADAPTER_KEYS = ("lora_a", "lora_b")


def resolve_targets(targets) -> tuple[str, ...]:
    """`"all-linear"` or an iterable of module names -> a validated tuple of names.

    >>> resolve_targets("all-linear")[:2], resolve_targets(["v_proj", "q_proj"])
    (('q_proj', 'k_proj'), ('q_proj', 'v_proj'))
    """
    if isinstance(targets, str):
        targets = LLAMA_LINEAR_MODULES if targets == "all-linear" else tuple(t for t in targets.split(",") if t)
    targets = tuple(targets)
    unknown = sorted(set(targets) - set(LLAMA_LINEAR_MODULES))
    if unknown:
        raise ValueError(f"LoRA targets {unknown} are not Llama linear layers; choose from "
                         f"{list(LLAMA_LINEAR_MODULES)} or 'all-linear'")
    return tuple(m for m in LLAMA_LINEAR_MODULES if m in targets)


class LoraDense(nn.Module):
    """`nn.Dense(use_bias=False)` with a rank-`rank` adapter. The base product is computed exactly
    as `nn.Dense` computes it, so with `lora_b = 0` the output is bit-identical to the plain layer."""

    features: int
    rank: int
    alpha: float
    dropout: float = 0.0
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), self.param_dtype)
        lora_a = self.param("lora_a", nn.initializers.normal(stddev=1.0 / self.rank), (x.shape[-1], self.rank),
                            self.param_dtype)
        lora_b = self.param("lora_b", nn.initializers.zeros, (self.rank, self.features), self.param_dtype)
        x, kernel, lora_a, lora_b = nn.dtypes.promote_dtype(x, kernel, lora_a, lora_b, dtype=self.dtype)
        contract = (((x.ndim - 1,), (0,)), ((), ()))
        y = jax.lax.dot_general(x, kernel, contract)
        if self.dropout > 0.0 and self.has_rng("dropout"):
            x = nn.Dropout(self.dropout, deterministic=False)(x)
        low = jax.lax.dot_general(x, lora_a, contract)
        return y + (self.alpha / self.rank) * jax.lax.dot_general(low, lora_b, (((low.ndim - 1,), (0,)), ((), ())))


def with_lora(config, *, rank: int, alpha: float, dropout: float = 0.0, targets="all-linear"):
    """A `VLAConfig` whose LLM carries adapters of `rank` on `targets` (rank 0: unchanged)."""
    if rank <= 0:
        return config
    llm = dataclasses.replace(config.llm, lora_rank=int(rank), lora_alpha=float(alpha), lora_dropout=float(dropout),
                              lora_targets=resolve_targets(targets))
    return config.replace(llm=llm)


def linear(features: int, name: str, cfg, dtype, param_dtype) -> nn.Module:
    """The LLM's bias-free linear layer `name`: a `LoraDense` when `cfg` adapts it, else `nn.Dense`."""
    if cfg.lora_rank > 0 and name in cfg.lora_targets:
        return LoraDense(features, cfg.lora_rank, cfg.lora_alpha, cfg.lora_dropout, dtype=dtype,
                         param_dtype=param_dtype, name=name)
    return nn.Dense(features, use_bias=False, dtype=dtype, param_dtype=param_dtype, name=name)


def is_adapter_path(path: tuple) -> bool:
    """True for the leaves `lora_a` / `lora_b` (path from `jax.tree_util.tree_flatten_with_path`)."""
    last = path[-1]
    name = getattr(last, "key", getattr(last, "name", last))
    return name in ADAPTER_KEYS


def adapter_mask(params: Any) -> Any:
    """A tree of bools like `params`: True on adapter leaves (the only ones LoRA trains)."""
    return jax.tree_util.tree_map_with_path(lambda path, _: is_adapter_path(path), params)


def _merge_node(node: Any, scale: float) -> Any:
    if not isinstance(node, Mapping):
        return node
    if "lora_a" in node and "lora_b" in node:
        kernel, a, b = node["kernel"], node["lora_a"], node["lora_b"]
        xp = np if isinstance(kernel, np.ndarray) else jnp
        delta = xp.einsum("...ir,...ro->...io", xp.asarray(a, xp.float32), xp.asarray(b, xp.float32))
        merged = (xp.asarray(kernel, xp.float32) + scale * delta).astype(kernel.dtype)
        rest = {k: v for k, v in node.items() if k not in ("kernel", *ADAPTER_KEYS)}
        return {"kernel": merged, **rest}
    return {k: _merge_node(v, scale) for k, v in node.items()}


def merge_lora(params: Any, scale: float) -> Any:
    """Fold every adapter into its kernel (`W + scale * A @ B`, in fp32, stacked layers too) and
    drop the adapter leaves; `scale = lora_alpha / lora_rank`."""
    return _merge_node(params, scale)


def merge_vla_lora(params: dict, config) -> tuple[dict, Any]:
    """`(params, VLAConfig)` with adapters -> the plain model: merged params, `lora_rank=0` config."""
    llm = config.llm
    if llm.lora_rank == 0:
        return params, config
    merged = dict(params)
    merged["llm"] = merge_lora(params["llm"], llm.lora_alpha / llm.lora_rank)
    plain = config.replace(llm=llm.without_lora())
    return merged, plain


def training_memory(params_shape: Any, trainable: Any, *, param_bytes: int = 4, frozen_param_bytes: int | None = None,
                    grad_bytes: int = 4, opt_state_per_param: int = 2, opt_bytes: int = 4) -> dict[str, float]:
    """GiB held by params, gradients and AdamW state, from shapes only.

    `trainable` is a bool tree like `params_shape`; frozen leaves hold no gradient and no optimizer
    state (as `make_optimizer` arranges) and are stored at `frozen_param_bytes` per element
    (default: `param_bytes`). Activations are not counted (they depend on batch and remat).

    >>> shapes = {"w": jax.ShapeDtypeStruct((1024, 1024), jnp.float32), "a": jax.ShapeDtypeStruct((1024, 8), jnp.float32)}
    >>> m = training_memory(shapes, {"w": False, "a": True})
    >>> round(m["optimizer_gib"] * 2**30 / (1024 * 8 * 4 * 2))
    1
    """
    frozen_param_bytes = param_bytes if frozen_param_bytes is None else frozen_param_bytes
    sizes = [int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(params_shape)]
    flags = [bool(t) for t in jax.tree.leaves(trainable)]
    if len(sizes) != len(flags):
        raise ValueError(f"training_memory: {len(sizes)} params but {len(flags)} trainable flags")
    n_train = sum(s for s, t in zip(sizes, flags) if t)
    n_frozen = sum(s for s, t in zip(sizes, flags) if not t)
    gib = 2.0**30
    out = {"trainable_params": float(n_train), "frozen_params": float(n_frozen),
           "params_gib": (n_train * param_bytes + n_frozen * frozen_param_bytes) / gib,
           "gradients_gib": n_train * grad_bytes / gib,
           "optimizer_gib": n_train * opt_state_per_param * opt_bytes / gib}
    out["total_gib"] = out["params_gib"] + out["gradients_gib"] + out["optimizer_gib"]
    return out


def without_adapters(tree: Any) -> Any:
    """`tree` (params, shapes or shardings) with every `lora_a` / `lora_b` leaf removed: what a
    checkpoint of the base model holds."""
    if not isinstance(tree, Mapping):
        return tree
    return {k: without_adapters(v) for k, v in tree.items() if k not in ADAPTER_KEYS}


def init_adapters(params_shape: Any, rng: jax.Array, rank: int) -> Any:
    """Fresh adapters for every adapter leaf of `params_shape` (A ~ N(0, 1/r), B = 0), as a tree
    holding only those leaves; `with_adapters(base, init_adapters(...))` is the full param tree."""
    leaves = [(path, leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(params_shape)[0] if is_adapter_path(path)]
    keys = jax.random.split(rng, max(len(leaves), 1))
    out: dict = {}
    for key, (path, leaf) in zip(keys, leaves):
        names = [getattr(p, "key", p) for p in path]
        if names[-1] == "lora_a":
            value = jax.random.normal(key, leaf.shape, jnp.float32).astype(leaf.dtype) / rank
        else:
            value = jnp.zeros(leaf.shape, leaf.dtype)
        sharding = getattr(leaf, "sharding", None)
        if sharding is not None:
            value = jax.device_put(value, sharding)
        node = out
        for name in names[:-1]:
            node = node.setdefault(name, {})
        node[names[-1]] = value
    return out


def with_adapters(base: Any, adapters: Any) -> Any:
    """The union of two nested dicts (base params and adapter leaves)."""
    if not isinstance(base, Mapping):
        return base
    merged = {k: with_adapters(v, adapters.get(k, {})) if isinstance(v, Mapping) else v for k, v in base.items()}
    for k, v in adapters.items():
        if k not in merged:
            merged[k] = v
    return merged

"""Layer stacking shared by the towers and the LLM: `nn.scan` over one layer class, wrapped in
`nn.remat` with the configured policy, plus dtype-name resolution.

Example (a sketch, not run)::

    Blocks = stacked_layers(MyBlock, length=4, remat_policy="nothing_saveable", in_axes=())
    x, _ = Blocks(..., name="blocks")(x)     # params get a leading [4] axis
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

_POLICIES = {
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "everything_saveable": jax.checkpoint_policies.everything_saveable,
}


def resolve_dtype(dtype: Any) -> jnp.dtype:
    """`"bfloat16"` or `jnp.bfloat16` -> `dtype('bfloat16')`."""
    return jnp.dtype(dtype)


def stacked_layers(layer_cls: type[nn.Module], length: int, remat_policy: str, in_axes: tuple) -> type[nn.Module]:
    """`layer_cls` scanned `length` times (params stacked on axis 0), rematerialised per layer.

    `layer_cls.__call__(carry, *args) -> (carry, out)`; `in_axes` says per arg whether it is scanned
    (0) or shared by all layers (`nn.broadcast`). `remat_policy="none"` keeps every activation.
    """
    if remat_policy != "none":
        if remat_policy not in _POLICIES:
            raise ValueError(f"unknown remat_policy {remat_policy!r}; choose one of {sorted(_POLICIES) + ['none']}")
        # prevent_cse=False is safe (and faster) inside scan, where CSE across iterations cannot happen.
        layer_cls = nn.remat(layer_cls, policy=_POLICIES[remat_policy], prevent_cse=False)
    return nn.scan(
        layer_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True, "dropout": True},  # dropout: LoRA adapters only
        in_axes=in_axes,
        length=length,
    )

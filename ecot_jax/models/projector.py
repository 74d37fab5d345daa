"""Vision-to-LLM projector (Prismatic): maps concatenated tower features to LLM embeddings.

Two towers: the fused 3-layer MLP `fc1 Dv -> 4*Dv, GELU, fc2 -> D, GELU, fc3 D -> D`
(OpenVLA: 2176 -> 8704 -> 4096 -> 4096). One tower: Prismatic's `gelu-mlp`
`fc1 Dv -> D, GELU, fc2 D -> D`. GELU is exact (erf); every layer has a bias.

Example (a sketch, not run)::

    Projector(llm_width=4096, fused=True).apply({"params": p}, feats)   # feats: [B, 256, 2176]
    # -> [B, 256, 4096]
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn

from ecot_jax.models.stacking import resolve_dtype


class Projector(nn.Module):
    llm_width: int
    fused: bool  # True when both towers are present
    dtype: Any = "float32"
    param_dtype: Any = "float32"

    @nn.compact
    def __call__(self, features):  # features: [B, P, Dv]
        dtype, param_dtype = resolve_dtype(self.dtype), resolve_dtype(self.param_dtype)
        widths = [4 * features.shape[-1], self.llm_width, self.llm_width] if self.fused else [self.llm_width, self.llm_width]
        x = features.astype(dtype)
        for i, width in enumerate(widths):
            if i > 0:
                x = nn.gelu(x, approximate=False)
            x = nn.Dense(width, dtype=dtype, param_dtype=param_dtype, name=f"fc{i + 1}")(x)
        return x

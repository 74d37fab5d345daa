"""The fixed-size KV cache that `Llama` / `VLA.prefill` fill and `VLA.decode_step` extends.

Slots are shared across the batch: prompts are prefilled into slots [0, S) (pads marked invalid,
so left- or right-padding both work), and every decode step writes one token per row into slot
`index`. Positions are per row (`position`: the next position id), so pads never shift them.

>>> cache = KVCache.empty(num_layers=2, batch=3, size=64, num_kv_heads=2, head_dim=16, dtype="float32")
>>> cache.k.shape, cache.valid.shape, int(cache.index)
((2, 3, 64, 2, 16), (3, 64), 0)
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class KVCache:
    k: jax.Array  # [L, B, C, KV, hd] (compute dtype)
    v: jax.Array  # [L, B, C, KV, hd]
    valid: jax.Array  # bool[B, C]: slot holds a real (non-pad) token
    position: jax.Array  # int32[B]: position id the next token of each row gets
    index: jax.Array  # int32[]: next slot to write

    @classmethod
    def empty(cls, num_layers: int, batch: int, size: int, num_kv_heads: int, head_dim: int, dtype) -> "KVCache":
        shape = (num_layers, batch, size, num_kv_heads, head_dim)
        return cls(
            k=jnp.zeros(shape, dtype),
            v=jnp.zeros(shape, dtype),
            valid=jnp.zeros((batch, size), bool),
            position=jnp.zeros((batch,), jnp.int32),
            index=jnp.zeros((), jnp.int32),
        )

    @property
    def size(self) -> int:
        return self.k.shape[2]

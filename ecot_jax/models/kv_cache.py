"""The fixed-size KV cache that `Llama` / `VLA.prefill` fill and `VLA.decode_step` extends.

Slots are shared across the batch: prompts are prefilled into slots [0, S) (pads marked invalid,
so left- or right-padding both work), and every decode step writes one token per row into slot
`index`. Positions are per row (`position`: the next position id), so pads never shift them.

>>> cache = KVCache.empty(num_layers=2, batch=3, size=64, num_kv_heads=2, head_dim=16, dtype="float32")
>>> cache.k.shape, cache.valid.shape, int(cache.index)
((2, 3, 64, 2, 16), (3, 64), 0)

A decode loop splits `k` and `v` per layer once (`unstacked()`: tuples of `[1, B, C, KV, hd]`, so
no step copies a layer out of the stacked buffer) and joins them back with `stacked()`:

>>> split = cache.unstacked()
>>> len(split.k), split.k[0].shape, split.size, split.stacked().k.shape
(2, (1, 3, 64, 2, 16), 64, (2, 3, 64, 2, 16))
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class KVCache:
    k: jax.Array  # [L, B, C, KV, hd] (compute dtype); `unstacked()`: L arrays [1, B, C, KV, hd]
    v: jax.Array  # [L, B, C, KV, hd]
    valid: jax.Array  # bool[B, C]: slot holds a real (non-pad) token
    position: jax.Array  # int32[B]: position id the next token of each row gets
    index: jax.Array  # int32[]: next slot to write; int32[B] (one per row) in the speculative verifier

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
    def is_unstacked(self) -> bool:
        return isinstance(self.k, tuple)

    @property
    def size(self) -> int:
        return (self.k[0] if self.is_unstacked else self.k).shape[2]

    def unstacked(self) -> KVCache:
        """`k`, `v` as tuples of per-layer `[1, B, C, KV, hd]` arrays (a no-op if already split)."""
        if self.is_unstacked:
            return self
        def split(x):
            return tuple(x[i : i + 1] for i in range(x.shape[0]))

        return self.replace(k=split(self.k), v=split(self.v))

    def stacked(self) -> KVCache:
        """The inverse of `unstacked()`: `k`, `v` back to `[L, B, C, KV, hd]`."""
        if not self.is_unstacked:
            return self
        return self.replace(k=jnp.concatenate(self.k, axis=0), v=jnp.concatenate(self.v, axis=0))

"""The fixed-size KV cache that `Llama` / `VLA.prefill` fill and `VLA.decode_step` extends.

Slots are shared across the batch: prompts are prefilled into slots [0, S) (pads marked invalid,
so left- or right-padding both work), and every decode step writes one token per row into slot
`index`. Positions are per row (`position`: the next position id), so pads never shift them.

>>> cache = KVCache.empty(num_layers=2, batch=3, size=64, num_kv_heads=2, head_dim=16, dtype="float32")
>>> cache.k.shape, cache.valid.shape, int(cache.index)
((2, 3, 2, 64, 16), (3, 64), 0)

Keys and values are head-major (`[L, B, KV, C, hd]`): attention's two products then read each
head's slots as they lie, where a slot-major buffer had XLA on CPU transpose every layer's cache
for every decode step. A decode loop splits `k` and `v` per layer once (`unstacked()`: tuples of
`[B, KV, C, hd]`) and joins them back with `stacked()`. Per-layer buffers mean no step copies a
layer out of the stacked one; having no length-1 layer axis matters too (XLA on CPU fuses the
write into a bitcast of a `[1, ...]` buffer and then copies it to keep the write in place).
`resized(n)` gives a buffer of n slots: a loop over a growing attention window attends to all of
a window-sized buffer, so no step slices the window out of a bigger one.

>>> split = cache.unstacked()
>>> len(split.k), split.k[0].shape, split.size, split.stacked().k.shape
(2, (3, 2, 64, 16), 64, (2, 3, 2, 64, 16))
>>> small = split.resized(32); small.size, small.valid.shape, small.resized(64).k[0].shape
(32, (3, 32), (3, 2, 64, 16))
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


SLOT_AXIS = -2  # of k and v, stacked [L, B, KV, C, hd] or per layer [B, KV, C, hd]


@flax.struct.dataclass
class KVCache:
    k: jax.Array  # [L, B, KV, C, hd] (compute dtype); `unstacked()`: L arrays [B, KV, C, hd]
    v: jax.Array  # [L, B, KV, C, hd]
    valid: jax.Array  # bool[B, C]: slot holds a real (non-pad) token
    position: jax.Array  # int32[B]: position id the next token of each row gets
    index: jax.Array  # int32[]: next slot to write; int32[B] (one per row) in the speculative verifier

    @classmethod
    def empty(cls, num_layers: int, batch: int, size: int, num_kv_heads: int, head_dim: int, dtype) -> "KVCache":
        shape = (num_layers, batch, num_kv_heads, size, head_dim)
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
        return (self.k[0] if self.is_unstacked else self.k).shape[SLOT_AXIS]

    def unstacked(self) -> KVCache:
        """`k`, `v` as tuples of per-layer `[B, KV, C, hd]` arrays (a no-op if already split)."""
        if self.is_unstacked:
            return self
        def split(x):
            return tuple(x[i] for i in range(x.shape[0]))

        return self.replace(k=split(self.k), v=split(self.v))

    def stacked(self) -> KVCache:
        """The inverse of `unstacked()`: `k`, `v` back to `[L, B, KV, C, hd]`."""
        if not self.is_unstacked:
            return self
        return self.replace(k=jnp.stack(self.k), v=jnp.stack(self.v))

    def resized(self, size: int) -> KVCache:
        """The same cache with `size` slots: the last ones cut off, or empty (invalid) ones added.
        A caller cuts only slots it never wrote (or no longer attends to)."""
        grow = size - self.size

        def fit(x, axis):
            if grow <= 0:
                return jax.lax.slice_in_dim(x, 0, size, axis=axis)
            widths = [(0, 0)] * x.ndim
            widths[axis] = (0, grow)
            return jnp.pad(x, widths)

        def fit_kv(x):
            return tuple(fit(layer, SLOT_AXIS) for layer in x) if isinstance(x, tuple) else fit(x, SLOT_AXIS)

        return self.replace(k=fit_kv(self.k), v=fit_kv(self.v), valid=fit(self.valid, 1))

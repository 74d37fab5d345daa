"""OpenVLA's action tokenizer: uniform bins over [-1, 1] mapped onto the last ids of the vocabulary.

Reference: `prismatic/vla/action_tokenizer.py`. Each normalised action value is clipped to
[-1, 1], binned with `digitize(a, linspace(-1, 1, n_bins))` (1..n_bins) and mapped to
`id = base_vocab_size - bin`, i.e. the last `n_bins` ids of the base vocabulary. Decoding returns
the centre of the bin interval. Unlike the reference (which decodes ids to a string and lets the
text tokenizer re-tokenize it: not always a round trip, openvla issues #226/#246) ids are built
directly.

>>> tok = ActionTokenizer()
>>> tok.encode(np.array([-1.0, 0.0, 1.0])).tolist()
[31999, 31872, 31744]
>>> [round(float(v), 4) for v in tok.decode(np.array([31999, 31744]))]
[-0.9961, 0.9961]
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class ActionTokenizer:
    """Encode `f[..., D]` actions to `int32[..., D]` ids and back; numpy or jax.numpy inputs.

    numpy inputs give numpy outputs with the reference's float64 arithmetic; jax inputs give
    jax outputs (jit-safe). For float32 (or narrower) inputs both give identical ids: the jax path
    compares against the float64 bin edges rounded *up* to float32, which is the same test.
    """

    def __init__(self, base_vocab_size: int = 32000, n_bins: int = 256, min_action: float = -1.0, max_action: float = 1.0):
        if n_bins < 2 or n_bins > base_vocab_size:
            raise ValueError(f"n_bins={n_bins} must be in [2, base_vocab_size={base_vocab_size}].")
        if not min_action < max_action:
            raise ValueError(f"min_action={min_action} must be below max_action={max_action}.")
        self.base_vocab_size, self.n_bins = int(base_vocab_size), int(n_bins)
        self.min_action, self.max_action = float(min_action), float(max_action)
        self.bins = np.linspace(self.min_action, self.max_action, self.n_bins)  # f64[n_bins], bin edges
        self.bin_centers = (self.bins[:-1] + self.bins[1:]) / 2.0  # f64[n_bins - 1]
        # Smallest float32 >= each float64 edge: for a float32 x, x >= edge64 <=> x >= edge32.
        edges32 = self.bins.astype(np.float32)
        below = edges32.astype(np.float64) < self.bins
        edges32[below] = np.nextafter(edges32[below], np.float32(np.inf))
        self._edges32 = edges32
        self._centers32 = self.bin_centers.astype(np.float32)

    @classmethod
    def for_tokenizer(cls, tokenizer, n_bins: int = 256) -> "ActionTokenizer":
        """Bins on the last `n_bins` ids of `tokenizer.vocab_size` (the base vocabulary, without <PAD>)."""
        return cls(base_vocab_size=tokenizer.vocab_size, n_bins=n_bins)

    @property
    def first_id(self) -> int:
        """Smallest action id (the bin of `max_action`)."""
        return self.base_vocab_size - self.n_bins

    @property
    def last_id(self) -> int:
        """Largest action id (the bin of `min_action`)."""
        return self.base_vocab_size - 1

    def is_action(self, ids):
        """bool[...]: True where an id is one of the action ids."""
        return (ids >= self.first_id) & (ids <= self.last_id)

    def encode(self, actions):
        """f[..., D] normalised actions -> int32[..., D] token ids (values outside the range are clipped).

        NaN has no bin; numpy inputs with NaN raise, jax inputs map NaN to the bin of `max_action`
        like `np.digitize` does.
        """
        if isinstance(actions, jax.Array):
            x = jnp.clip(actions.astype(jnp.float32), self.min_action, self.max_action)
            bins = jnp.searchsorted(jnp.asarray(self._edges32), x, side="right")  # == np.digitize
            return (self.base_vocab_size - bins).astype(jnp.int32)
        actions = np.asarray(actions)
        if not np.issubdtype(actions.dtype, np.floating):
            raise TypeError(f"Actions must be floating point, got dtype {actions.dtype}.")
        if np.isnan(actions).any():
            raise ValueError(f"Actions contain NaN at indices {np.argwhere(np.isnan(actions))[:4].tolist()}; "
                             "check the dataset statistics used for normalisation.")
        clipped = np.clip(actions, a_min=self.min_action, a_max=self.max_action)
        return (self.base_vocab_size - np.digitize(clipped, self.bins)).astype(np.int32)

    def decode(self, ids):
        """int[..., D] token ids -> f32[..., D] bin centres; ids outside the action range are clipped
        to the nearest bin, as in the reference (check with `is_action` first where it matters)."""
        if isinstance(ids, jax.Array):
            index = jnp.clip(self.base_vocab_size - ids.astype(jnp.int32) - 1, 0, self.n_bins - 2)
            return jnp.asarray(self._centers32)[index]
        ids = np.asarray(ids)
        if not np.issubdtype(ids.dtype, np.integer):
            raise TypeError(f"Action token ids must be integers, got dtype {ids.dtype}.")
        index = np.clip(self.base_vocab_size - ids.astype(np.int64) - 1, 0, self.n_bins - 2)
        return self.bin_centers[index].astype(np.float32)

"""The stop-at-action rule: a row is done once its answer holds ` ACTION:` and the action's tokens.

OpenVLA's `predict_action` generates exactly the action's tokens; an ECoT answer is
`<chain> ACTION: ▁ a1 .. a7 </s>`. Whatever a model writes after its seventh action token (EOS,
or more text when it has not learnt to stop) costs a robot time and changes nothing, so the decode
loops end a row there, whether or not EOS follows. EOS still ends a row wherever it comes.

The rule is a small automaton over the tokens, one `int32` state per row, advanced with each
emitted token inside the jitted loops (`advance`) and run on the host over a forced prefix
(`start`), so a prefix that already ends in ` ACTION:` (a whole-chain correction) starts counting
at once:

- states `0 .. K-1`: how much of the `K`-token marker (the ` ACTION:` tag's ids) the newest tokens
  match, as in Knuth-Morris-Pratt string matching;
- states `K .. K + dims`: the marker is out, and `state - K` action tokens (ids in
  `[first_id, last_id]`) have followed it; `K + dims` is `final`: the row is done.

An action-only layout (OpenVLA's, no tag) has an empty marker: counting starts at the first token.

With `constrained=True` the same states also decide what may come next (`constrain`): once the
marker is out and until the action is complete, only action ids (and, right after the marker,
`spacer`, the `▁` training puts before the actions) can be chosen, EOS included among the
excluded. A model that writes six action tokens and EOS, or text after its ` ACTION:`, then still
gives a complete action; the chain before the marker is the model's own. The reference
(OpenVLA's `predict_action`, ECoT's `get_action`) does not constrain: it reads whatever seven ids
come last, clipped into the bins.

>>> stop = ActionStop(marker=(7, 8), first_id=100, last_id=199, dims=3)
>>> stop.start([5, 7, 8]), stop.final          # a forced prefix ending in the marker
(2, 5)
>>> stop.run([5, 7, 7, 8, 29, 100, 150, 101, 2])  # the state after each token; the spacer 29 is no action
[0, 1, 1, 2, 2, 3, 4, 5, 5]
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class ActionStop:
    """`marker`: the ids of the ` ACTION:` tag as the model writes it (empty: no tag); `dims`
    action tokens (ids in `[first_id, last_id]`) after it end the row. Frozen, hence hashable: a
    static argument of the jitted decode loops."""

    marker: tuple[int, ...]
    first_id: int
    last_id: int
    dims: int = 7
    constrained: bool = False
    spacer: int = -1           # the `▁` id allowed right after the marker (-1: none)

    def __post_init__(self):
        if self.dims < 1:
            raise ValueError(f"ActionStop: dims must be >= 1, got {self.dims}")
        if self.first_id > self.last_id:
            raise ValueError(f"ActionStop: first_id {self.first_id} > last_id {self.last_id}")

    @property
    def final(self) -> int:
        """The state of a row whose action is complete."""
        return len(self.marker) + self.dims

    @functools.cached_property
    def _tokens(self) -> tuple[int, ...]:
        """The distinct ids of the marker (the only ids that move a matching state off 0)."""
        return tuple(sorted(set(self.marker)))

    @functools.cached_property
    def _table(self) -> np.ndarray:
        """`int32[K, M]`: the matching state after token `_tokens[m]` in state `k < K`: the longest
        prefix of the marker that ends the text `marker[:k] + [token]`."""
        k_max = len(self.marker)
        table = np.zeros((max(k_max, 1), max(len(self._tokens), 1)), np.int32)
        for k in range(k_max):
            for m, token in enumerate(self._tokens):
                text = list(self.marker[:k]) + [token]
                table[k, m] = next(n for n in range(min(len(text), k_max), -1, -1)
                                   if n == 0 or text[len(text) - n:] == list(self.marker[:n]))
        return table

    def _next_host(self, state: int, token: int) -> int:
        k_max = len(self.marker)
        if state >= k_max:
            return min(state + int(self.first_id <= token <= self.last_id), self.final)
        if token not in self._tokens:
            return 0
        return int(self._table[state, self._tokens.index(token)])

    def run(self, ids: Sequence[int], state: int = 0) -> list[int]:
        """The state after each of `ids`, from `state` (host side)."""
        states = []
        for token in ids:
            state = self._next_host(state, int(token))
            states.append(state)
        return states

    def start(self, prefix_ids: Sequence[int]) -> int:
        """The state after a forced answer prefix (0 for none)."""
        states = self.run(prefix_ids)
        return states[-1] if states else 0

    def advance(self, state, token):
        """Traced: `state: int32[B]` after `token: int32[B]` (the same rule as `run`)."""
        k_max = len(self.marker)
        is_action = (token >= self.first_id) & (token <= self.last_id)
        counted = jnp.minimum(state + is_action.astype(jnp.int32), self.final)
        if k_max == 0:
            return counted
        tokens = jnp.asarray(self._tokens, jnp.int32)
        equal = token[:, None] == tokens[None, :]  # [B, M]
        matched = jnp.asarray(self._table)[jnp.minimum(state, k_max - 1), jnp.argmax(equal, axis=1)]
        matching = jnp.where(jnp.any(equal, axis=1), matched, 0)
        return jnp.where(state >= k_max, counted, matching).astype(jnp.int32)

    def done(self, state):
        return state >= self.final

    def constrain(self, state, logits):
        """Traced: the logits the next token is chosen from, `f[B, V]`, given the rows' `state:
        int32[B]`: unchanged unless `constrained`; then, for rows inside their action (the marker
        out, fewer than `dims` action ids after it), -inf on every id but the action ids (and
        `spacer` while no action id has come).

        >>> stop = ActionStop(marker=(1,), first_id=4, last_id=5, dims=2, constrained=True, spacer=3)
        >>> logits = jnp.zeros((4, 6))
        >>> jnp.isfinite(stop.constrain(jnp.array([0, 1, 2, 3]), logits)).astype(int).tolist()
        [[1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 1, 1], [0, 0, 0, 0, 1, 1], [1, 1, 1, 1, 1, 1]]
        """
        if not self.constrained:
            return logits
        k = len(self.marker)
        ids = jnp.arange(logits.shape[-1])
        action = (ids >= self.first_id) & (ids <= self.last_id)
        allowed = jnp.where((state == k)[:, None], (action | (ids == self.spacer))[None], action[None])
        inside = (state >= k) & (state < self.final)
        return jnp.where(inside[:, None] & ~allowed, -jnp.inf, logits)

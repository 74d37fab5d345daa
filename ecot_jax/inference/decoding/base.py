"""The interface between `Sampler` and a decoding strategy: what runs after the prompt's prefill.

The sampler owns padding, bucketing, the prefill, attention windows, the split of the stacked
layer weights and the host-side result; a strategy owns only the loop that turns the prompt's
logits and KV cache into tokens. A strategy is a `flax.struct.dataclass`: its static fields
(`pytree_node=False`) pick the compiled program, its array fields (e.g. the drafts of
`Speculate`) are the call's inputs, so one compiled program serves every call with the same
static fields and shapes. A new strategy is one file with one such class; nothing in the sampler
changes (gemma keeps `_sampler_loop.py` apart from its sampling methods the same way).

Contract of `decode` (traced inside `jax.jit`), for every strategy:
- the result is `(tokens int32[B, N], logprobs f32[B, N], lengths int32[B], done bool[B], stats)`
  with N = `max_new_tokens`, pad after a row's end, `logprobs` under the model's untempered
  distribution, `stats` a dict of arrays (empty for none);
- a row ends at EOS, at its action's last token when `stop` (an `ActionStop`) is given (from
  `stop_states`, which may already be done: then it generates nothing), or at the budget;
- tokens are chosen with `rule` (`Greedy`, `Temperature`, `TopP`) from the logits a constrained
  `stop` leaves (`ActionStop.constrain`: only action ids inside the action); a lossless strategy
  keeps the one-token loop's tokens for `Greedy` and its distribution when sampling.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class ModelCalls:
    """What a strategy may call inside its loop (the sampler binds them to its params).

    `step(token int32[B], cache, window) -> (logits f32[B, V], cache)`: one token per row
    (`VLA.decode_step`); `chunk(tokens int32[B, K], cache, window) -> (logits f32[B, K, V], cache)`:
    K tokens per row in one call (`VLA.decode_chunk`, per-row cache indices). `window`: the
    attention window of the loop the call runs in (`attention_windows`; None: the whole cache).
    """

    step: Callable
    chunk: Callable
    eos_id: int
    pad_id: int


class DecodeStrategy:
    """Base class of the loop strategies (subclasses are `flax.struct.dataclass`es)."""

    def extra_slots(self) -> int:
        """KV-cache slots the loop writes beyond the prompt and the token budget."""
        return 0

    def prepared(self, batch: int, budget: int, pad_id: int) -> "DecodeStrategy":
        """Host side, before compiling: this strategy with its inputs as fixed-shape arrays for a
        batch of `batch` rows and `budget` new tokens; raises ValueError for bad options."""
        return self

    def decode(self, model: ModelCalls, logits, cache, rng, stop_states, *, rule, max_new_tokens: int,
               windows: tuple[int, ...], stop=None):
        raise NotImplementedError(f"{type(self).__name__}.decode")

    def output_fields(self, stats: dict) -> dict:
        """`SampleOutput` fields from the host copy of `decode`'s stats (e.g. `passes`)."""
        return {}


def as_int_rows(rows, batch: int, name: str) -> list[list[int]]:
    """One list of ints per row (a helper for strategies with per-row inputs)."""
    if len(rows) != batch:
        raise ValueError(f"Sampler: {len(rows)} {name} for {batch} prompts; pass one (possibly empty) per row")
    return [[int(t) for t in np.asarray(row).reshape(-1)] for row in rows]

"""Lossless speculative decoding against a fixed draft per row: the previous ECoT step's answer.

Owns the `Speculate` decode strategy (`decoding.base.DecodeStrategy`) and its verify loop, which
`Sampler` runs instead of the one-token loop when it is handed one
(`Sampler(...)(prompts, images, strategy=Speculate(drafts))`, or `drafts=...` for short). Between consecutive control steps most of an ECoT
chain repeats (task, plan, objects, often the subtask), so the previous answer is a draft that
costs nothing to propose. Each pass feeds a chunk `[last token, d_1 .. d_{K-1}]` of the draft
through the model at once (`VLA.decode_chunk`: K cache slots, one weight read), accepts the
longest prefix the model agrees with, and always emits one more token of its own: the model's
choice after the accepted prefix. Rows keep their own cache slot counts (`KVCache.index: int32[B]`),
so each rewinds to what it accepted and the rejected slots are overwritten by its next pass.

Alignment with the draft: a row drafts from position `ptr` while its text follows the draft. At
the first disagreement it decodes one token per pass (the plain loop, K = 1, whenever no row has
anything to propose) until its last `ngram` tokens re-appear in the draft at or after the point
where it diverged; from there it drafts again. A row's first tokens align only with the start
of the draft.

Acceptance is the standard speculative-sampling rule for a deterministic draft: draft token `d`
is accepted with probability `p(d)` under the rule's distribution (`rule.probs`), and after a
rejection the row's own token is drawn from `p` with `d` removed, renormalised. So the output has
exactly the distribution of one-token decoding; for `Greedy` (`p` one-hot) it is the same tokens
(the chunk's logits equal the one-token loop's up to float round-off, which can only matter at an
exact tie).

Used inside a jitted function (this is what `Sampler` does with its params):

    verify = DraftVerifier(decode_chunk, eos_id=2, pad_id=0, chunk=8)
    tokens, logprobs, lengths, done, stats = verify(logits, cache, rng, drafts, draft_lengths,
                                                   rule=Greedy(), max_new_tokens=64)
    stats["passes"], stats["accepted"]   # model calls in the loop, draft tokens emitted per row
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.inference.action_stop import ActionStop
from ecot_jax.inference.decoding.base import DecodeStrategy, ModelCalls, as_int_rows
from ecot_jax.inference.sampling_rules import Greedy, SamplingRule
from ecot_jax.inference.shapes import bucket_length


@flax.struct.dataclass
class DraftState:
    """What the verify loop carries (nothing is mutated; each pass returns a new one)."""

    passes: jax.Array  # int32[]: model calls so far
    chunk_passes: jax.Array  # int32[]: of which K-token verify passes
    wide: jax.Array  # bool[]: the next verify pass is K tokens wide (else `narrow`; see DraftVerifier)
    tokens: jax.Array  # int32[B, N]: generated ids, pad after a row's end
    logprobs: jax.Array  # f32[B, N]: log p(token) under the model's untempered distribution
    lengths: jax.Array  # int32[B]: generated tokens per row, EOS included
    done: jax.Array  # bool[B]: row emitted EOS, or its action is complete (`ActionStop`)
    stop_state: jax.Array  # int32[B]: the `ActionStop` automaton's state (0 without a stop rule)
    last: jax.Array  # int32[B]: the newest generated token, not yet in the cache
    ptr: jax.Array  # int32[B]: draft index of the token expected next; -1 while not aligned
    floor: jax.Array  # int32[B]: re-alignment looks for the n-gram at or after this draft index
    accepted: jax.Array  # int32[B]: draft tokens accepted so far
    proposed: jax.Array  # int32[B]: draft tokens proposed so far
    cache: Any  # KVCache with a per-row index
    rng: jax.Array


@dataclasses.dataclass(frozen=True)
class DraftVerifier:
    """The verify loop (a pure function to `jax.jit`, with `rule` and `max_new_tokens` static).

    `decode_chunk(tokens int32[B, K], cache, window) -> (logits f32[B, K, V], cache)` is the model's
    multi-token decode (`VLA.decode_chunk` with the sampler's params; `window`: the attention
    window of the loop it runs in, None for the whole cache); `chunk` is K, the tokens of
    one verify pass (the newest token + K - 1 draft tokens); `ngram` the tokens that must match the
    draft again before a row that diverged drafts again.

    Pass width adapts to acceptance: a verify pass is `narrow` (4) tokens wide after a pass in
    which no row accepted `narrow - 1` draft tokens (a fresh re-alignment, or a draft that keeps
    failing), and K wide once one did. On a CPU a 16-token pass costs ~2.5 one-token passes, so a
    draft that is wrong at once should not pay for a wide one; the tokens are the same either way.
    """

    decode_chunk: Callable
    eos_id: int
    pad_id: int
    chunk: int = 16
    ngram: int = 3
    narrow: int = 4

    def __post_init__(self):
        if self.chunk < 2:
            raise ValueError(f"DraftVerifier: chunk must be >= 2 (the newest token + at least one draft token), got {self.chunk}")
        if self.narrow < 2:
            raise ValueError(f"DraftVerifier: narrow must be >= 2, got {self.narrow}")
        if self.ngram < 1:
            raise ValueError(f"DraftVerifier: ngram must be >= 1, got {self.ngram}")

    def __call__(self, logits, cache, rng, drafts, draft_lengths, *, rule: SamplingRule, max_new_tokens: int,
                 windows: tuple[int, ...] | None = None, stop: ActionStop | None = None, stop_states=None):
        """`logits: f32[B, V]` after the prompt, `cache` after prefill (shared index), `drafts:
        int32[B, D]` (pad beyond `draft_lengths: int32[B]`; D >= 1); `stop`: end a row once its
        action is out, from `stop_states: int32[B]` (`Sampler`'s rule). Returns `(tokens int32[B, N],
        logprobs f32[B, N], lengths int32[B], done bool[B], stats)`."""
        batch = logits.shape[0]
        budget = max_new_tokens
        logits = logits.astype(jnp.float32)
        stop_states = jnp.zeros((batch,), jnp.int32) if stop_states is None else stop_states
        first = self._choose(rule, logits if stop is None else stop.constrain(stop_states, logits),
                             jax.random.fold_in(rng, 0))
        ended = jnp.zeros((batch,), bool) if stop is None else stop.done(stop_states)  # by the forced prefix
        if stop is not None:
            stop_states = jnp.where(ended, stop_states, stop.advance(stop_states, first))
        first = jnp.where(ended, self.pad_id, first)
        state = DraftState(
            passes=jnp.zeros((), jnp.int32), chunk_passes=jnp.zeros((), jnp.int32), wide=jnp.ones((), bool),
            tokens=jnp.full((batch, budget), self.pad_id, jnp.int32).at[:, 0].set(first),
            logprobs=jnp.zeros((batch, budget), jnp.float32).at[:, 0].set(jnp.where(ended, 0.0, _logprob(logits, first))),
            lengths=(~ended).astype(jnp.int32), last=first, stop_state=stop_states,
            done=(first == self.eos_id) | (False if stop is None else stop.done(stop_states)),
            ptr=jnp.full((batch,), -1, jnp.int32), floor=jnp.zeros((batch,), jnp.int32),
            accepted=jnp.zeros((batch,), jnp.int32), proposed=jnp.zeros((batch,), jnp.int32),
            cache=cache.replace(index=jnp.broadcast_to(cache.index, (batch,)).astype(jnp.int32)), rng=rng)
        state = self._realign(state, drafts, draft_lengths)

        def active(s: DraftState) -> jax.Array:
            return ~s.done & (s.lengths < budget)

        def has_proposals(s: DraftState) -> jax.Array:
            return jnp.any(active(s) & (s.ptr >= 0) & (s.ptr < draft_lengths))

        widths = (1, self.chunk) if self.narrow >= self.chunk else (1, self.narrow, self.chunk)

        def width_index(s: DraftState) -> jax.Array:
            """Which of `widths` the next pass uses: 1 token when no live row has a proposal."""
            return jnp.where(has_proposals(s), jnp.where(s.wide, len(widths) - 1, 1), 0)

        # One loop per attention window (`Sampler`'s `attention_windows`): each runs while every
        # live row's next pass writes inside it. Inside it, one loop per pass width, each running
        # while its width is the one to use; not a `lax.switch` over the widths, whose branches
        # XLA on CPU hands copies of every cache buffer each pass (a third of a pass's time).
        windows = tuple(windows or (None,))
        for window in windows:
            def fits(s, window=window):
                if window is None or window == windows[-1]:
                    return jnp.any(active(s))
                return jnp.any(active(s)) & (jnp.max(jnp.where(active(s), s.cache.index, 0)) + self.chunk <= window)

            def run_widths(s, window=window):
                for index, width in enumerate(widths):
                    s = jax.lax.while_loop(
                        lambda s, index=index: fits(s) & (width_index(s) == index),
                        lambda s, width=width: self._realign(
                            self._pass(s, drafts, draft_lengths, active(s), rule, budget, width, window, stop),
                            drafts, draft_lengths),
                        s)
                return s

            # A buffer of the window's size: no pass slices its window out of a bigger cache.
            state = state.replace(cache=state.cache.resized(window or state.cache.size))
            state = jax.lax.while_loop(fits, run_widths, state)
        final = state
        stats = {"passes": final.passes, "chunk_passes": final.chunk_passes, "accepted": final.accepted,
                 "proposed": final.proposed}
        return final.tokens, final.logprobs, final.lengths, final.done, stats

    # -- one model call ---------------------------------------------------------------------------
    def _pass(self, s: DraftState, drafts, draft_lengths, active, rule, budget: int, width: int,
              window: int | None = None, stop: ActionStop | None = None) -> DraftState:
        """Feeds `[last, d_ptr .. d_ptr+width-2]` (just `[last]` for width 1), accepts, emits."""
        batch = s.last.shape[0]
        offsets = jnp.arange(width - 1)
        draft_index = s.ptr[:, None] + offsets[None, :]  # [B, W-1]
        proposal_ok = active[:, None] & (s.ptr[:, None] >= 0) & (draft_index < draft_lengths[:, None])
        proposals = jnp.take_along_axis(drafts, jnp.clip(draft_index, 0, drafts.shape[1] - 1), axis=1)
        proposals = jnp.where(proposal_ok, proposals, self.pad_id)
        chunk = jnp.concatenate([s.last[:, None], proposals], axis=1)  # [B, W]
        logits, cache = self.decode_chunk(chunk, s.cache, window)
        logits = logits.astype(jnp.float32)  # [B, W, V]: logits[:, i] predict the token after chunk[:, i]
        # The tokens are chosen from the logits a constrained `ActionStop` leaves at each position
        # (its state after the chunk's tokens up to there), as the one-token loop chooses them.
        raw_logits = logits
        if stop is not None and stop.constrained:
            states = [s.stop_state]
            for w in range(width - 1):
                states.append(stop.advance(states[-1], proposals[:, w]))
            logits = jnp.stack([stop.constrain(state, logits[:, w]) for w, state in enumerate(states)], axis=1)

        rng_accept, rng_token = jax.random.split(jax.random.fold_in(s.rng, s.passes + 1))
        if isinstance(rule, Greedy):
            agree = jnp.argmax(logits[:, :-1], axis=-1).astype(jnp.int32) == proposals
        else:
            probs = rule.probs(logits[:, :-1])  # [B, W-1, V]
            p_draft = jnp.take_along_axis(probs, proposals[:, :, None], axis=-1)[:, :, 0]
            agree = jax.random.uniform(rng_accept, p_draft.shape) < p_draft
        # A draft EOS ends the row: nothing after it can be accepted.
        after_eos = jnp.cumsum(proposals == self.eos_id, axis=1) - (proposals == self.eos_id) > 0
        accepted_mask = jnp.cumprod(agree & proposal_ok & ~after_eos, axis=1).astype(bool)
        accepted = accepted_mask.sum(axis=1).astype(jnp.int32)  # [B]
        ended_on_eos = jnp.any(accepted_mask & (proposals == self.eos_id), axis=1)

        # The row's own token after the accepted prefix (from the residual after a rejection).
        at_stop = jnp.take_along_axis(logits, accepted[:, None, None], axis=1)[:, 0]  # [B, V]
        rejected_token = jnp.take_along_axis(proposals, jnp.minimum(accepted, width - 2)[:, None], axis=1)[:, 0] \
            if width > 1 else jnp.zeros((batch,), jnp.int32)
        was_rejected = (jnp.take_along_axis(proposal_ok, jnp.minimum(accepted, width - 2)[:, None], axis=1)[:, 0]
                        & (accepted < width - 1)) if width > 1 else jnp.zeros((batch,), bool)
        own = self._choose_residual(rule, at_stop, rejected_token, was_rejected, rng_token)

        # Emitted this pass: the accepted draft tokens, then `own` (unless the draft's EOS ended it).
        emitted = jnp.concatenate([proposals, jnp.zeros((batch, 1), jnp.int32)], axis=1)  # [B, W]
        emitted = jnp.where(jnp.arange(width)[None, :] == accepted[:, None], own[:, None], emitted)
        count = accepted + (~ended_on_eos).astype(jnp.int32)
        count = jnp.where(active, jnp.minimum(count, budget - s.lengths), 0)
        stop_state = s.stop_state
        if stop is not None:  # emit nothing past the action's last token
            states = [stop_state]
            for w in range(width):
                states.append(stop.advance(states[-1], emitted[:, w]))
            states = jnp.stack(states[1:], axis=1)  # [B, W]: the state after each emitted token
            completes = stop.done(states) & (jnp.arange(width)[None, :] < count[:, None])
            count = jnp.where(jnp.any(completes, axis=1), jnp.argmax(completes, axis=1) + 1, count).astype(jnp.int32)
            stop_state = jnp.where(count > 0, jnp.take_along_axis(states, jnp.maximum(count - 1, 0)[:, None],
                                                                  axis=1)[:, 0], stop_state)
        write = jnp.arange(width)[None, :] < count[:, None]
        columns = jnp.where(write, s.lengths[:, None] + jnp.arange(width)[None, :], budget)  # budget: dropped
        rows = jnp.broadcast_to(jnp.arange(batch)[:, None], columns.shape)
        tokens = s.tokens.at[rows, columns].set(emitted, mode="drop")
        logprobs = s.logprobs.at[rows, columns].set(_logprob(raw_logits, emitted), mode="drop")
        done = s.done | jnp.any(write & (emitted == self.eos_id), axis=1)
        if stop is not None:
            done = done | stop.done(stop_state)
        last = jnp.take_along_axis(emitted, jnp.maximum(count - 1, 0)[:, None], axis=1)[:, 0]

        # Rewind each row's cache to what is now known right: `last` and the accepted draft tokens.
        kept = jnp.where(active, accepted + 1, 0)
        index = s.cache.index + kept
        cache = cache.replace(index=index, position=s.cache.position + kept,
                              valid=cache.valid & (jnp.arange(cache.valid.shape[1])[None, :] < index[:, None]))

        # Still aligned if the own token is the draft's next one too (the whole chunk was accepted).
        next_index = s.ptr + accepted
        next_draft = jnp.take_along_axis(drafts, jnp.clip(next_index, 0, drafts.shape[1] - 1)[:, None], axis=1)[:, 0]
        stays = active & (s.ptr >= 0) & ~ended_on_eos & (next_index < draft_lengths) & (own == next_draft)
        diverged = active & (s.ptr >= 0) & ~stays
        return s.replace(
            passes=s.passes + 1, chunk_passes=s.chunk_passes + int(width > 1),
            wide=s.wide if width == 1 else jnp.any(active & (accepted >= min(self.narrow, width) - 1)),
            tokens=tokens, logprobs=logprobs,
            lengths=s.lengths + count, done=done, stop_state=stop_state, last=jnp.where(active, last, s.last),
            ptr=jnp.where(stays, next_index + 1, jnp.where(diverged, -1, s.ptr)),
            floor=jnp.where(stays | diverged, next_index, s.floor),
            accepted=s.accepted + jnp.minimum(accepted, count),  # emitted draft tokens (count is 0 when inactive)
            proposed=s.proposed + proposal_ok.sum(axis=1).astype(jnp.int32), cache=cache)

    # -- alignment ------------------------------------------------------------------------------
    def _realign(self, s: DraftState, drafts, draft_lengths) -> DraftState:
        """Rows without alignment whose last `ngram` tokens occur in the draft (before its end)
        draft from just after the earliest such occurrence at or after `floor`, else the earliest
        anywhere. While a row has fewer than `ngram` tokens, only the draft's own start counts."""
        n = self.ngram
        length = drafts.shape[1]
        m = jnp.minimum(s.lengths, n)  # [B] tokens to match
        i = jnp.arange(n)  # compare the last n generated tokens; the first n - m of them are skipped
        generated = jnp.take_along_axis(s.tokens, jnp.clip(s.lengths[:, None] - n + i[None, :], 0, None), axis=1)  # [B, n]
        j = jnp.arange(1, length + 1)  # candidate ptr: next expected draft index
        draft_at = j[None, :, None] - n + i[None, None, :]  # [1, D, n]
        drafted = drafts[:, jnp.clip(draft_at[0], 0, length - 1)]  # [B, D, n]
        used = i[None, None, :] >= (n - m)[:, None, None]
        equal = jnp.all((drafted == generated[:, None, :]) | ~used, axis=-1)  # [B, D]
        start = j[None, :] - m[:, None]
        anywhere = equal & (start >= 0) & (j[None, :] < draft_lengths[:, None]) & ((m[:, None] == n) | (start == 0))
        # Forward from `floor` first; else anywhere, since a draft of several answers may continue
        # in an earlier (newer) one than the one the row left.
        ahead = anywhere & (start >= s.floor[:, None])
        candidate = jnp.where(jnp.any(ahead, axis=1, keepdims=True), ahead, anywhere)
        found = jnp.any(candidate, axis=1)
        where = jnp.argmax(candidate, axis=1).astype(jnp.int32) + 1
        realign = (s.ptr < 0) & found & ~s.done
        return s.replace(ptr=jnp.where(realign, where, s.ptr))

    # -- token choice -----------------------------------------------------------------------------
    @staticmethod
    def _choose(rule, logits, rng):
        return rule(logits, rng).astype(jnp.int32)

    @staticmethod
    def _choose_residual(rule, logits, rejected, was_rejected, rng):
        """`rule`'s token from `logits: f32[B, V]`; where `was_rejected`, from its distribution
        with the rejected draft token removed and renormalised (for greedy: the argmax, which the
        rejected token was not)."""
        if isinstance(rule, Greedy):
            return rule(logits, rng).astype(jnp.int32)
        probs = rule.probs(logits)
        removed = jnp.where(was_rejected[:, None] & (jnp.arange(probs.shape[-1])[None, :] == rejected[:, None]), 0.0, probs)
        # p(d) = 1 leaves nothing to sample (and is accepted with probability 1 anyway).
        removed = jnp.where(removed.sum(-1, keepdims=True) > 0, removed, probs)
        return jax.random.categorical(rng, jnp.log(removed), axis=-1).astype(jnp.int32)


def _logprob(logits, tokens):
    """log softmax(logits)[tokens]: `logits f32[..., V]`, `tokens int32[...]`."""
    return jnp.take_along_axis(jax.nn.log_softmax(logits, axis=-1), tokens[..., None], axis=-1)[..., 0]


@flax.struct.dataclass
class Speculate(DecodeStrategy):
    """Lossless speculative decoding of each row against its draft (`DraftVerifier`).

    `drafts`: one guess of the continuation per row (possibly empty), e.g. the previous step's
    answer; `chunk`, `ngram`: the verifier's tokens per pass and re-alignment n-gram.

    A draft may hold several answers back to back (each ending with EOS; the verifier re-aligns
    across them), so it is cut at 4x the budget; its padded width is a bucket of the longest
    (`bucket_length` in steps of 256), so drafts of similar lengths share one compiled program
    while the re-alignment search stays short.
    """

    drafts: Any  # per row: a list of ids; after `prepared`, int32[B, W]
    draft_lengths: Any = None  # int32[B] after `prepared`
    chunk: int = flax.struct.field(pytree_node=False, default=16)
    ngram: int = flax.struct.field(pytree_node=False, default=3)

    def extra_slots(self) -> int:
        return self.chunk  # a verify pass writes up to `chunk` slots past the last accepted token

    def prepared(self, batch: int, budget: int, pad_id: int) -> "Speculate":
        drafts = [d[: 4 * budget] for d in as_int_rows(self.drafts, batch, "drafts")]
        DraftVerifier(None, 0, pad_id, self.chunk, self.ngram)  # checks the options before compiling
        width = bucket_length(max([len(d) for d in drafts] + [1]), 64, 256)
        padded = np.full((batch, width), pad_id, np.int32)
        for row, draft in enumerate(drafts):
            padded[row, :len(draft)] = draft
        return self.replace(drafts=padded, draft_lengths=np.array([len(d) for d in drafts], np.int32))

    def decode(self, model: ModelCalls, logits, cache, rng, stop_states, *, rule, max_new_tokens, windows,
               stop=None):
        verify = DraftVerifier(model.chunk, model.eos_id, model.pad_id, self.chunk, self.ngram)
        return verify(logits, cache, rng, self.drafts, self.draft_lengths, rule=rule, max_new_tokens=max_new_tokens,
                      windows=windows, stop=stop, stop_states=stop_states)

    def output_fields(self, stats: dict) -> dict:
        return {"passes": int(stats["passes"]), "draft_accepted": np.asarray(stats["accepted"]),
                "draft_proposed": np.asarray(stats["proposed"])}

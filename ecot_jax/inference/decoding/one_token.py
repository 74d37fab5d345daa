"""`OneToken`: the default decode loop, one model call per generated token (a `lax.while_loop`
with a per-row `done` flag), grown through the sampler's attention windows."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.inference.decoding.base import DecodeStrategy, ModelCalls


@flax.struct.dataclass
class SamplingState:
    """Everything the decode loop carries; each step returns a new one (nothing is mutated)."""

    step: jax.Array  # int32[]: tokens generated so far (all rows)
    tokens: jax.Array  # int32[B, N]: generated ids, pad after a row's EOS
    logprobs: jax.Array  # f32[B, N]: log p(token) under the model's (untempered) distribution
    lengths: jax.Array  # int32[B]: generated tokens per row, EOS included
    done: jax.Array  # bool[B]: row emitted EOS, or its action is complete (`ActionStop`)
    stop_state: jax.Array  # int32[B]: the `ActionStop` automaton's state (0 without a stop rule)
    overruled: jax.Array  # int32[B]: tokens where a constrained `ActionStop` excluded the model's most likely one
    logits: jax.Array  # f32[B, V]: the model's logits for the next token
    cache: Any  # KVCache
    rng: jax.Array


@flax.struct.dataclass
class OneToken(DecodeStrategy):
    """Choose a token with the rule, feed it back, until every row is done or the budget is out."""

    def decode(self, model: ModelCalls, logits, cache, rng, stop_states, *, rule, max_new_tokens, windows,
               stop=None):
        batch = logits.shape[0]
        state = SamplingState(
            step=jnp.zeros((), jnp.int32),
            tokens=jnp.full((batch, max_new_tokens), model.pad_id, jnp.int32),
            logprobs=jnp.zeros((batch, max_new_tokens), jnp.float32),
            lengths=jnp.zeros((batch,), jnp.int32),
            done=jnp.zeros((batch,), bool) if stop is None else stop.done(stop_states),
            stop_state=stop_states,
            overruled=jnp.zeros((batch,), jnp.int32),
            logits=logits.astype(jnp.float32),
            cache=cache,
            rng=rng,
        )

        def body(s: SamplingState, window: int) -> SamplingState:
            constrained = stop is not None and stop.constrained
            allowed = stop.constrain(s.stop_state, s.logits) if constrained else s.logits
            chosen = rule(allowed, jax.random.fold_in(s.rng, s.step))
            if constrained:  # the model's own most likely token excluded (no work in the loop otherwise)
                best = jnp.argmax(s.logits, axis=-1)
                overruled = ~s.done & ~jnp.isfinite(jnp.take_along_axis(allowed, best[:, None], axis=-1)[:, 0])
            else:
                overruled = jnp.zeros_like(s.done)
            token = jnp.where(s.done, model.pad_id, chosen)
            logprob = jnp.take_along_axis(jax.nn.log_softmax(s.logits, axis=-1), token[:, None], axis=-1)[:, 0]
            logprob = jnp.where(s.done, 0.0, logprob)
            stop_state = s.stop_state if stop is None else jnp.where(s.done, s.stop_state,
                                                                      stop.advance(s.stop_state, token))
            done = s.done | (token == model.eos_id) | (False if stop is None else stop.done(stop_state))
            step = s.step + 1
            # The call after the last token is wasted (its logits are never used), but skipping it
            # with a `lax.cond` made XLA on CPU copy every cache buffer into the branches each step.
            new_logits, cache = model.step(token, s.cache, window)
            return s.replace(
                step=step,
                tokens=s.tokens.at[:, s.step].set(token),
                logprobs=s.logprobs.at[:, s.step].set(logprob),
                lengths=s.lengths + (~s.done).astype(jnp.int32),
                done=done,
                stop_state=stop_state,
                overruled=s.overruled + overruled.astype(jnp.int32),
                logits=new_logits.astype(jnp.float32),
                cache=cache,
            )

        def cond(s: SamplingState) -> jax.Array:
            return (s.step < max_new_tokens) & ~jnp.all(s.done)

        # One loop per attention window: each runs while the slot it writes next is inside it, over
        # a cache of the window's size (grown between loops), so no step cuts its window out of a
        # bigger buffer.
        windows = windows or (cache.size,)
        for window in windows:
            fits = (lambda s: cond(s) & (s.cache.index < window)) if window < windows[-1] else cond
            state = state.replace(cache=state.cache.resized(window))
            state = jax.lax.while_loop(fits, lambda s, window=window: body(s, window), state)
        return state.tokens, state.logprobs, state.lengths, state.done, {"overruled": state.overruled}

    def output_fields(self, stats: dict) -> dict:
        return {"overruled": np.asarray(stats["overruled"])}

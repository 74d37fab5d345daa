"""Next-token cross-entropy on the loss mask (docs/interfaces.md section 3).

`text_logits[:, :-1]` predicts `tokens[:, 1:]`; only targets with `loss_mask[:, 1:]` count, and
the loss is the mean over every counted target of the *global* batch (OpenVLA's token mean), so
splitting a batch into micro-batches or over devices never changes it. Example:

>>> logits = jnp.zeros((1, 3, 4))                      # uniform over 4 ids
>>> tokens = jnp.array([[1, 2, 3]]); mask = jnp.array([[False, True, False]])
>>> t = shifted_targets(logits, tokens, mask)
>>> round(float(t.ce.sum() / t.mask.sum()), 4)         # log(4)
1.3863
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Targets:
    """Per-target-token results of one batch, all `[B, T-1]`."""

    ce: jax.Array          # f32 cross-entropy, 0 where not counted
    predicted: jax.Array   # int32 argmax prediction
    target: jax.Array      # int32 target id
    mask: jax.Array        # bool, counted targets
    correct: jax.Array     # bool, predicted == target and counted


def shifted_targets(text_logits: jax.Array, tokens: jax.Array, loss_mask: jax.Array) -> Targets:
    """`text_logits: f32[B, T, V]`, `tokens: int32[B, T]`, `loss_mask: bool[B, T]` -> Targets."""
    logits = text_logits[:, :-1].astype(jnp.float32)
    target = tokens[:, 1:].astype(jnp.int32)
    mask = loss_mask[:, 1:].astype(bool)
    log_norm = jax.nn.logsumexp(logits, axis=-1)
    picked = jnp.take_along_axis(logits, target[..., None], axis=-1)[..., 0]
    ce = jnp.where(mask, log_norm - picked, 0.0)
    predicted = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    return Targets(ce=ce, predicted=predicted, target=target, mask=mask, correct=mask & (predicted == target))


def num_targets(loss_mask: jax.Array) -> jax.Array:
    """Counted targets of a batch (at least 1, so an all-masked batch has loss 0, not NaN)."""
    return jnp.maximum(loss_mask[:, 1:].sum(), 1).astype(jnp.float32)

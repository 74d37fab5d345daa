"""Training metrics as (sum, count) pairs, so micro-batches, devices and log intervals add up
exactly, and the host reduction that turns them into means.

Every metric is a `f32[..., 2]` array `[sum, count]`; means are taken only when logged:

>>> acc = MetricAccumulator()
>>> acc.add({"loss": np.array([6.0, 3.0])}); acc.add({"loss": np.array([2.0, 1.0])})
>>> acc.summary([])["loss"]
2.0

Token-level metrics use the *target* token's kind (`kinds[:, 1:]`, see ecot_jax.text.kinds):
action accuracy and action L1 (OpenVLA's: predicted and true action ids both decoded to bin
centres, in normalised space), reasoning accuracy (kinds TASK..ACTION_TAG), one accuracy per
kind, the loss of robot rows apart from vision-language rows, and per-dataset loss / action
accuracy / action L1 indexed by `dataset_id`.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.text.kinds import TokenKind
from ecot_jax.training.loss import Targets

REASONING_KINDS = tuple(range(int(TokenKind.TASK), int(TokenKind.ACTION_TAG) + 1))
PER_DATASET = ("loss", "action_accuracy", "action_l1")


def _pair(values: jax.Array, where: jax.Array) -> jax.Array:
    where = where.astype(jnp.float32)
    return jnp.stack([(values.astype(jnp.float32) * where).sum(), where.sum()])


def _per_dataset(values: jax.Array, where: jax.Array, rows: jax.Array) -> jax.Array:
    """`values, where: [B, T]`, `rows: f32[B, D]` one-hot datasets -> `[D, 2]`."""
    where = where.astype(jnp.float32)
    sums = jnp.einsum("bt,bd->d", values.astype(jnp.float32) * where, rows)
    counts = jnp.einsum("bt,bd->d", where, rows)
    return jnp.stack([sums, counts], axis=-1)


def token_statistics(t: Targets, kinds: jax.Array, is_robot: jax.Array, dataset_id: jax.Array,
                     num_datasets: int, action_tokenizer) -> dict[str, jax.Array]:
    """(sum, count) of every token metric of one (micro-)batch; `kinds: int8[B, T]`."""
    target_kind = kinds[:, 1:].astype(jnp.int32)
    robot_rows = is_robot.astype(bool)[:, None]
    is_action = t.mask & (target_kind == int(TokenKind.ACTION))
    l1 = jnp.abs(action_tokenizer.decode(t.predicted) - action_tokenizer.decode(t.target))
    stats = {
        "loss": _pair(t.ce, t.mask),
        "robot_loss": _pair(t.ce, t.mask & robot_rows),
        "vlm_loss": _pair(t.ce, t.mask & ~robot_rows),
        "action_accuracy": _pair(t.correct, is_action),
        "action_l1": _pair(l1, is_action),
        "reasoning_accuracy": _pair(t.correct, t.mask & jnp.isin(target_kind, jnp.array(REASONING_KINDS))),
    }
    for kind in TokenKind:
        if kind != TokenKind.PAD:
            stats[f"accuracy/{kind.name.lower()}"] = _pair(t.correct, t.mask & (target_kind == int(kind)))
    if num_datasets:
        rows = jax.nn.one_hot(dataset_id, num_datasets, dtype=jnp.float32)  # id -1 (VLM) -> all zeros
        stats["dataset/loss"] = _per_dataset(t.ce, t.mask, rows)
        stats["dataset/action_accuracy"] = _per_dataset(t.correct, is_action, rows)
        stats["dataset/action_l1"] = _per_dataset(l1, is_action, rows)
    return stats


def scalar(value) -> jax.Array:
    """A per-step value (grad norm, lr) as a (sum, count) pair that averages over a log interval."""
    return jnp.stack([jnp.asarray(value, jnp.float32), jnp.float32(1.0)])


def host_value(x) -> np.ndarray:
    """A replicated metric on the host; across processes each holds a full copy of it."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return np.asarray(x)


class MetricAccumulator:
    """Collects per-step (sum, count) metrics (device arrays are fetched only at `summary`)."""

    def __init__(self):
        self._pending: list[dict] = []

    def add(self, metrics: dict) -> None:
        self._pending.append(metrics)

    def __len__(self) -> int:
        return len(self._pending)

    def summary(self, dataset_names: Sequence[str]) -> dict[str, float]:
        """Means over everything added since the last summary; metrics never counted are left out."""
        if not self._pending:
            return {}
        fetched = jax.tree.map(host_value, self._pending)
        self._pending = []
        totals = {key: np.sum([np.asarray(m[key], np.float64) for m in fetched], axis=0) for key in fetched[0]}
        out: dict[str, float] = {}
        for key, total in totals.items():
            if key.startswith("dataset/"):
                metric = key.split("/", 1)[1]
                for name, (s, c) in zip(dataset_names, total):
                    if c > 0:
                        out[f"{name}/{metric}"] = float(s / c)
            elif total[1] > 0:
                out[key] = float(total[0] / total[1])
        return out

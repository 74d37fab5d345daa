"""The optimizer: optax AdamW behind a clip by global norm, a learning-rate schedule and masks
for frozen parts (e.g. the vision towers) and for weight decay (kernels and embeddings only).

>>> schedule = make_schedule(learning_rate=1e-3, schedule="constant", warmup_steps=10, num_steps=100)
>>> [round(float(schedule(s)), 6) for s in (0, 5, 50)]
[0.0, 0.0005, 0.001]

Gradient accumulation is not here: the train step sums micro-batch gradients itself so that the
loss normalisation (tokens over the whole global batch) stays exact.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import optax

SCHEDULES = ("constant", "cosine", "linear")


def make_schedule(learning_rate: float, schedule: str, warmup_steps: int, num_steps: int) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_steps`, then constant / cosine to 0 / linear to 0."""
    if schedule not in SCHEDULES:
        raise ValueError(f"optimizer.schedule {schedule!r} is not one of {SCHEDULES}")
    warmup_steps = int(warmup_steps)
    decay_steps = max(int(num_steps) - warmup_steps, 1)
    if schedule == "constant":
        main = optax.constant_schedule(learning_rate)
    elif schedule == "cosine":
        main = optax.cosine_decay_schedule(learning_rate, decay_steps)
    else:
        main = optax.linear_schedule(learning_rate, 0.0, decay_steps)
    if warmup_steps == 0:
        return main
    warmup = optax.linear_schedule(0.0, learning_rate, warmup_steps)
    return optax.join_schedules([warmup, main], [warmup_steps])


def trainable_mask(params: Any, frozen: tuple[str, ...]) -> Any:
    """True for params that train: everything outside the top-level sub-trees named in `frozen`."""
    unknown = sorted(set(frozen) - set(params))
    if unknown:
        raise ValueError(f"optimizer.frozen names {unknown}, which are not top-level params; "
                         f"the model has {sorted(params)}")
    return {name: jax.tree.map(lambda _: name not in frozen, sub) for name, sub in params.items()}


def decay_mask(params: Any) -> Any:
    """Weight decay on matrices only (kernels, embeddings); never on norms, biases or scalars."""
    return jax.tree.map(lambda p: p.ndim >= 2, params)


def make_optimizer(optimizer_config, num_steps: int, params_shape: Any,
                   trainable: Any = None) -> tuple[optax.GradientTransformation, Callable]:
    """(optax transform, schedule). `params_shape` (arrays or ShapeDtypeStructs) fixes the masks;
    `trainable` (a bool tree, e.g. LoRA's adapter mask) overrides `optimizer.frozen`."""
    c = optimizer_config
    schedule = make_schedule(c.learning_rate, c.schedule, c.warmup_steps, num_steps)
    adamw = optax.adamw(schedule, b1=c.b1, b2=c.b2, eps=c.eps, weight_decay=c.weight_decay,
                        mask=decay_mask(params_shape))
    chain = [optax.clip_by_global_norm(c.clip_norm)] if c.clip_norm and c.clip_norm > 0 else []
    train = optax.chain(*chain, adamw)
    if trainable is None:
        frozen = tuple(c.frozen)
        if not frozen:
            return train, schedule
        trainable = trainable_mask(params_shape, frozen)
    labels = jax.tree.map(lambda t: "train" if t else "frozen", trainable)
    # Frozen leaves get no optimizer state at all (set_to_zero keeps none), saving 2x their memory.
    return optax.multi_transform({"train": train, "frozen": optax.set_to_zero()}, labels), schedule

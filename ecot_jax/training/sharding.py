"""Sharding rules: FSDP for params and optimizer state, batch over ("data", "fsdp").

FSDP rule (as in openpi): each array is split over "fsdp" along its largest dimension that the
axis size divides; arrays under `min_elements` stay replicated (their all-gathers cost more than
they save), and the leading layer axis of `nn.scan`-stacked blocks is never split (the scan
would gather every layer on every step). Example with fsdp = 4:

>>> fsdp_spec((32, 4096, 11008), fsdp_size=4, stacked=True)
P(None, None, 'fsdp')
>>> fsdp_spec((4096,), fsdp_size=4, min_elements=2**16)
P()
>>> fsdp_spec((6, 10), fsdp_size=4, min_elements=1)   # nothing divisible: replicated
P()
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ecot_jax.training.mesh import BATCH_AXES

# Sub-trees whose arrays carry the nn.scan layer axis first (see docs/interfaces.md section 1).
STACKED_KEYS = ("blocks", "layers")
DEFAULT_MIN_ELEMENTS = 2**14


def fsdp_spec(shape: tuple[int, ...], fsdp_size: int, *, stacked: bool = False,
              min_elements: int = DEFAULT_MIN_ELEMENTS) -> P:
    """The PartitionSpec of one param of `shape` under FSDP over an axis of `fsdp_size`."""
    if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) < min_elements:
        return P()
    first = 1 if stacked else 0
    candidates = [d for d in range(first, len(shape)) if shape[d] % fsdp_size == 0]
    if not candidates:
        return P()
    best = max(candidates, key=lambda d: (shape[d], -d))  # largest; the earliest on ties
    return P(*([None] * best + ["fsdp"]))


def _is_stacked(path) -> bool:
    return any(getattr(key, "key", None) in STACKED_KEYS for key in path)


def fsdp_shardings(tree: Any, mesh: Mesh, min_elements: int = DEFAULT_MIN_ELEMENTS) -> Any:
    """NamedShardings for a pytree of arrays or ShapeDtypeStructs (params or optimizer state).

    Optimizer moments mirror the param tree, so they get the same rule; scalars (counts) replicate.
    """
    fsdp_size = mesh.shape["fsdp"]

    def one(path, leaf):
        shape = tuple(getattr(leaf, "shape", ()))
        spec = fsdp_spec(shape, fsdp_size, stacked=_is_stacked(path), min_elements=min_elements)
        return NamedSharding(mesh, spec)

    return jax.tree_util.tree_map_with_path(one, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) dimension over ("data", "fsdp"); the other dimensions whole."""
    return NamedSharding(mesh, P(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def constrain_batch(x: jax.Array, mesh: Mesh) -> jax.Array:
    """Pin an activation's batch dimension to the batch axes (inside jit), e.g. the logits."""
    return jax.lax.with_sharding_constraint(x, batch_sharding(mesh))


def global_batch_from_host(batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Global batch-sharded arrays from the same global numpy batch on every process.

    Each process materialises only the rows its devices hold, so this works on one host and many.
    """
    sharding = batch_sharding(mesh)
    batch_size = {int(np.shape(v)[0]) for v in batch.values()}
    if len(batch_size) != 1:
        raise ValueError(f"batch arrays disagree on the batch size: { {k: np.shape(v) for k, v in batch.items()} }")
    (size,) = batch_size
    num_shards = mesh.shape["data"] * mesh.shape["fsdp"]
    if size % num_shards:
        raise ValueError(f"global batch size {size} is not divisible by the {num_shards} batch shards of the mesh "
                         f"(data {mesh.shape['data']} x fsdp {mesh.shape['fsdp']})")

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return {k: put(v) for k, v in batch.items()}

"""Checksums of param / optimizer-state trees, written with each step and verified on restore.

A checkpoint step stores, beside its arrays, `{leaf path: {"shape", "dtype", "sum"}}` for every
leaf. `sum` is a position-weighted sum of the leaf's raw bits modulo 2**32 (odd weights, so
changing any one element always changes it); it is computed where the array lives (numpy on the
host, a jitted reduction over sharded `jax.Array`s on the devices, no gather), so it costs one pass
over the params and works multi-host. Restoring recomputes it over what was read back: a truncated
file (unreadable) or flipped bytes (a different sum) make the step fail `verify`.

>>> import numpy as np
>>> tree = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}
>>> sums = tree_checksums(tree)
>>> sums["w"]["shape"], sums["w"]["dtype"]
([2, 3], 'float32')
>>> flipped = {"w": tree["w"].copy()}
>>> flipped["w"][1, 2] = 5.000001
>>> mismatches(sums, tree_checksums(flipped))
['w: checksum 2886385970 != stored 2111832064']
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

_MULTIPLIER = 0x9E3779B8  # even, so every weight index * M + 1 is odd
_CHUNK = 1 << 20  # elements per numpy pass (bounded memory for disk-backed 7B stacks)
_WIDTH = {1: np.uint8, 2: np.uint16, 4: np.uint32}


class CheckpointIntegrityError(RuntimeError):
    """A checkpoint step is unreadable or its arrays differ from the checksums written with it."""


def path_name(path: tuple) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _numpy_bits(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    if x.dtype == np.bool_:
        return x.astype(np.uint8)
    if x.dtype.itemsize == 8:
        return x.view(np.uint32).reshape(x.shape + (2,))
    return x.view(_WIDTH[x.dtype.itemsize])


def numpy_checksum(x: np.ndarray) -> int:
    flat = _numpy_bits(np.asarray(x)).reshape(-1)
    total = np.uint32(0)
    for start in range(0, flat.size, _CHUNK):
        part = flat[start:start + _CHUNK].astype(np.uint32, copy=False)
        index = np.arange(part.size, dtype=np.uint32) + np.uint32(start & 0xFFFFFFFF)  # wraps like the jax side
        weights = index * np.uint32(_MULTIPLIER) + np.uint32(1)
        total = np.uint32((int(total) + int(np.sum(part * weights, dtype=np.uint32))) & 0xFFFFFFFF)
    return int(total)


def _jax_checksum(x: jax.Array) -> jax.Array:
    if x.dtype == jnp.bool_:
        bits = x.astype(jnp.uint32)
    elif x.dtype.itemsize == 8:
        bits = jax.lax.bitcast_convert_type(x, jnp.uint32)
    else:
        bits = jax.lax.bitcast_convert_type(x, jnp.dtype(_WIDTH[x.dtype.itemsize])).astype(jnp.uint32)
    # The flat (row-major) index from per-dimension iotas: elementwise, so a sharded leaf stays sharded.
    index = jnp.zeros(bits.shape, jnp.uint32)
    stride = 1
    for dim in reversed(range(bits.ndim)):
        index = index + jax.lax.broadcasted_iota(jnp.uint32, bits.shape, dim) * jnp.uint32(stride & 0xFFFFFFFF)
        stride *= bits.shape[dim]
    weights = index * jnp.uint32(_MULTIPLIER) + jnp.uint32(1)
    return jnp.sum(bits * weights, dtype=jnp.uint32)


@functools.partial(jax.jit)
def _jax_checksums(leaves: list) -> list:
    return [_jax_checksum(x) for x in leaves]


def tree_checksums(tree: Any) -> dict[str, dict]:
    """`{leaf path: {"shape": [...], "dtype": name, "sum": int}}` of a pytree of arrays."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    out: dict[str, dict] = {}
    # One jitted call per set of devices (jit needs its inputs on one device set).
    groups: dict[frozenset, list[tuple[str, jax.Array]]] = {}
    for p, x in flat:
        if isinstance(x, jax.Array):
            groups.setdefault(frozenset(d.id for d in x.sharding.device_set), []).append((path_name(p), x))
    sums: dict[str, int] = {}
    for leaves in groups.values():
        values = jax.device_get(_jax_checksums([x for _, x in leaves]))
        sums.update((name, int(v)) for (name, _), v in zip(leaves, values))
    for path, x in flat:
        name = path_name(path)
        if name not in sums:
            x = np.asarray(x)
            sums[name] = numpy_checksum(x)
        out[name] = {"shape": [int(d) for d in np.shape(x)], "dtype": np.dtype(x.dtype).name, "sum": sums[name]}
    return out


def mismatches(expected: dict[str, dict], actual: dict[str, dict]) -> list[str]:
    """Human lines for every leaf whose path set, shape, dtype or checksum differ."""
    problems = []
    for name in sorted(set(expected) | set(actual)):
        e, a = expected.get(name), actual.get(name)
        if e is None or a is None:
            problems.append(f"{name}: {'not in the stored checksums' if e is None else 'missing from what was read'}")
        elif (e["shape"], e["dtype"]) != (a["shape"], a["dtype"]):
            problems.append(f"{name}: {a['dtype']}{a['shape']} != stored {e['dtype']}{e['shape']}")
        elif e["sum"] != a["sum"]:
            problems.append(f"{name}: checksum {a['sum']} != stored {e['sum']}")
    return problems

"""What a restore reads a step into: targets in the stored dtypes, then casts to the requested ones.

Checksums are computed over the arrays as stored, so a step is read in its stored dtypes (and
verified) before anything is cast to the dtypes the caller's target asks for. A target whose
paths or shapes differ from the stored ones is a different model: `CheckpointMismatchError`
before any array is read. Example:

>>> sums = {"w": {"shape": [2], "dtype": "float32"}}
>>> stored, requested = stored_dtype_target({"w": np.zeros(2, np.float16)}, sums, "ckpt/0/params")
>>> stored["w"].dtype.name, requested["w"].name
('float32', 'float16')
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from ecot_jax.checkpoints import integrity
from ecot_jax.checkpoints.side_files import ML_DTYPES

_DTYPE_NAMES = {np.dtype(t).name for t in (np.float32, np.float16, np.float64, np.int8, np.int16, np.int32, np.int64,
                                           np.uint8, np.uint16, np.uint32, np.uint64, np.bool_, *ML_DTYPES)}


class CheckpointMismatchError(ValueError):
    """The model being restored into has other param shapes than the checkpoint holds."""


def stored_dtype_target(target: Any, sums: dict[str, dict], where: str, subset: bool = False) -> tuple[Any, Any]:
    """`target` with each leaf's dtype set to the stored one (so checksums can be verified), and the
    requested dtypes to cast to afterwards. Raises CheckpointMismatchError on other shapes/paths;
    `subset=True` allows stored arrays the target does not ask for."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(target)
    names = [integrity.path_name(path) for path, _ in flat]
    problems = []
    unknown = [n for n in names if n not in sums]
    if unknown:
        problems.append(f"{len(unknown)} arrays the checkpoint lacks, e.g. {unknown[:3]}")
    if not subset:
        extra = sorted(set(sums) - set(names))
        if extra:
            problems.append(f"{len(extra)} stored arrays the model lacks, e.g. {extra[:3]}")
    for name, (_, leaf) in zip(names, flat):
        if name in sums and list(np.shape(leaf)) != sums[name]["shape"]:
            problems.append(f"{name}: the model has shape {list(np.shape(leaf))}, the checkpoint {sums[name]['shape']}")
    if problems:
        shown = "; ".join(problems[:4]) + (f"; ... ({len(problems) - 4} more)" if len(problems) > 4 else "")
        raise CheckpointMismatchError(f"{where} holds another model than the one restoring it: {shown}. "
                                      "Restore it with the model config it was written with (see its meta)")
    stored, requested = [], []
    for name, (_, leaf) in zip(names, flat):
        dtype = np.dtype(sums[name]["dtype"]) if sums[name]["dtype"] in _DTYPE_NAMES else np.dtype(leaf.dtype)
        requested.append(np.dtype(leaf.dtype))
        sharding = getattr(leaf, "sharding", None)
        stored.append(jax.ShapeDtypeStruct(np.shape(leaf), dtype, sharding=sharding))
    return jax.tree_util.tree_unflatten(treedef, stored), jax.tree_util.tree_unflatten(treedef, requested)


def read_numpy_tree(path: Path) -> Any:
    """A saved pytree as numpy arrays in its saved dtypes, whatever devices wrote it."""
    with ocp.PyTreeCheckpointer() as reader:
        tree = reader.metadata(path).item_metadata.tree
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
        return reader.restore(path, args=ocp.args.PyTreeRestore(item=tree, restore_args=restore_args))


def cast(tree: Any, dtypes: Any) -> Any:
    """`tree` with every leaf in its dtype from `dtypes` (a matching tree; None: unchanged)."""
    if dtypes is None:
        return tree
    return jax.tree.map(lambda x, d: x if x.dtype == d else x.astype(d), tree, dtypes)

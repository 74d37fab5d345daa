"""Comparing parameter trees in tests: which parts of a model a stage or a step changed.

>>> import numpy as np
>>> before = {"llm": {"w": np.zeros(2)}, "projector": {"w": np.ones(2), "b": np.zeros(1)}}
>>> after = {"llm": {"w": np.zeros(2)}, "projector": {"w": np.ones(2) * 2, "b": np.zeros(1)}}
>>> changed_parts(before, after), changed_leaf_share(before["projector"], after["projector"])
({'projector'}, 0.5)
"""

from __future__ import annotations

import numpy as np


def _leaf_changes(before, after) -> list[bool]:
    import jax

    return jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))), before, after))


def changed_parts(before: dict, after: dict) -> set[str]:
    """The top-level names (e.g. "llm", "projector", "dino") with any leaf that differs; both trees
    must have the same names."""
    if set(before) != set(after):
        raise ValueError(f"the trees name different parts: {sorted(before)} against {sorted(after)}")
    return {name for name in before if any(_leaf_changes(before[name], after[name]))}


def changed_leaf_share(before, after) -> float:
    """The share of leaves (arrays) with any element that differs."""
    changes = _leaf_changes(before, after)
    return sum(changes) / max(len(changes), 1)

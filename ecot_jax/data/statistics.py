"""Dataset statistics: computed once over every standardised transition of a dataset, then
cached as JSON keyed by a hash of the dataset build and its standardisation.

Format (OpenVLA `norm_stats`, python lists / ints):
    {"action": {"mean", "std", "max", "min", "q01", "q99"}, "proprio": {...},
     "num_transitions": int, "num_trajectories": int}
(`make_trajectory_dataset` adds `action["mask"]` from the dataset spec after loading.)
Computed like the reference's `get_dataset_statistics`: over every standardised, un-normalised,
un-chunked transition of split "all" (before the language filter), float32, numpy quantiles.
The "proprio" entry is that of the reference run with `load_proprio=True` (the concatenated
state keys); OpenVLA / ECoT train with `load_proprio=False`, where it is the summary of
`zeros_like(action)` -- unused by the model either way. Episodes that are empty after
standardisation are not counted in `num_trajectories` (the reference counts them).

    >>> key = statistics_hash(["bridge_orig", "1.0.0", "..."])
    >>> path = statistics_cache_path("/data/bridge_orig/1.0.0", key)   # .../dataset_statistics_<key>.json
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from typing import Iterable

import numpy as np
from tqdm import tqdm

from ecot_jax.fileio import atomic_path

log = logging.getLogger(__name__)

FALLBACK_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "ecot_jax", "dataset_statistics")


def statistics_hash(dependencies: Iterable[str]) -> str:
    joined = "\x1f".join(dependencies)  # unit separator: no two lists join to the same string
    return hashlib.sha256(joined.encode("utf-8")).hexdigest()


def statistics_cache_path(cache_dir: str, key: str) -> str:
    return os.path.join(cache_dir, f"dataset_statistics_{key}.json")


def _summary(values: np.ndarray) -> dict:
    return {
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "max": values.max(0).tolist(),
        "min": values.min(0).tolist(),
        "q01": np.quantile(values, 0.01, axis=0).tolist(),
        "q99": np.quantile(values, 0.99, axis=0).tolist(),
    }


_EPISODES_SHOWN = 5


class NonFiniteDataError(ValueError):
    """A dataset holds NaN / infinite actions or states; the message names dataset and episodes."""


def _episode_name(traj: dict, index: int) -> str:
    file_path = traj["file_path"].decode("utf-8", "replace") if traj["file_path"] else ""
    episode_id = traj["episode_id"].decode("utf-8", "replace") if traj["episode_id"] else ""
    if file_path or episode_id:
        return f"episode {file_path!r} id {episode_id}"
    return f"episode #{index} (in file order)"


def compute_dataset_statistics(trajectories, *, description: str = "statistics") -> dict:
    """trajectories: tf.data.Dataset of restructured trajectories (`action: f32[T, A]`,
    `observation/proprio: f32[T, P]`), iterated once with a progress bar."""
    import tensorflow as tf

    def keep(traj):
        first = lambda key: traj[key][0] if key in traj else tf.constant("")  # noqa: E731
        return {"action": traj["action"], "proprio": traj["observation"]["proprio"],
                "file_path": first("file_path"), "episode_id": first("episode_id")}

    arrays = trajectories.map(keep, num_parallel_calls=tf.data.AUTOTUNE)
    total = int(arrays.cardinality().numpy())
    if total == tf.data.INFINITE_CARDINALITY:
        raise ValueError(f"{description}: cannot compute statistics over an infinite (repeated) dataset")
    actions, proprios, non_finite = [], [], []
    for index, traj in enumerate(tqdm(arrays.as_numpy_iterator(), total=total if total >= 0 else None,
                                      desc=description, unit="traj")):
        actions.append(traj["action"])
        proprios.append(traj["proprio"])
        bad = [key for key in ("action", "proprio") if not np.isfinite(traj[key]).all()]
        if bad:
            non_finite.append(_episode_name(traj, index) + " (" + ", ".join(
                f"{key} step {int(np.flatnonzero(~np.isfinite(traj[key]).all(axis=-1))[0])}" for key in bad) + ")")
    if non_finite:  # before anything is cached: statistics over NaN would poison every run
        shown = "; ".join(non_finite[:_EPISODES_SHOWN]) + ("; ..." if len(non_finite) > _EPISODES_SHOWN else "")
        raise NonFiniteDataError(
            f"{description}: {len(non_finite)} episode(s) hold NaN or infinite actions/states: {shown}. "
            "Fix or drop these episodes in the dataset (or its standardisation); nothing was cached.")
    if not actions:
        raise ValueError(f"{description}: the dataset has no trajectories; statistics need at least one transition")
    action = np.concatenate(actions).astype(np.float32)
    proprio = np.concatenate(proprios).astype(np.float32)
    if len(action) == 0:
        raise ValueError(f"{description}: every trajectory is empty after standardisation")
    if proprio.shape[-1] == 0:  # a dataset without proprio still gets a well-formed entry
        proprio = np.zeros_like(action)
    return {
        "action": _summary(action),
        "proprio": _summary(proprio),
        "num_transitions": int(len(action)),
        "num_trajectories": int(len(actions)),
    }


def write_statistics_atomically(path: str, statistics: dict) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(statistics, f)


def _read(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"Cannot read cached dataset statistics {path}: {err}. Delete the file to recompute.") from err


def load_or_compute_statistics(trajectories_fn, *, key: str, cache_dir: str, description: str) -> dict:
    """Returns the cached statistics for `key` in `cache_dir` (or the user fallback cache);
    otherwise builds the dataset with `trajectories_fn()`, computes and caches them.

    `cache_dir` is tried first for writing; if it is read-only the fallback cache is used."""
    candidates = [statistics_cache_path(cache_dir, key), statistics_cache_path(FALLBACK_CACHE_DIR, key)]
    for path in candidates:
        if os.path.exists(path):
            log.info("Loading dataset statistics from %s", path)
            return _read(path)
    statistics = compute_dataset_statistics(trajectories_fn(), description=description)
    for path in candidates:
        try:
            write_statistics_atomically(path, statistics)
            log.info("Wrote dataset statistics to %s", path)
            break
        except OSError as err:
            log.warning("Could not write dataset statistics to %s (%s)", path, err)
    return statistics

"""Action / proprio normalisation with dataset statistics (OpenVLA `norm_stats` format).

Two schemes, exactly as the reference (`rlds/utils/data_utils.py`):
  bounds_q99: where(mask, clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1), x), then every
              dim with min == max becomes 0 (the reference applies this to unmasked dims too).
  normal:     where(mask, (x - mean) / (std + 1e-8), x).
Inverse (bounds_q99): where(mask, 0.5 (a + 1) (q99 - q01) + q01, a).

The numpy functions are for policies / evaluation and import nothing heavy; the TF variant
(`normalize_trajectory_tf`) is used inside the tf.data pipeline and imports TensorFlow lazily.

    >>> stats = {"q01": [0.0, -1.0], "q99": [2.0, 1.0], "min": [0.0, -1.0], "max": [2.0, 1.0],
    ...          "mask": [True, False]}
    >>> normalize_actions(np.array([2.0, 0.5]), stats).tolist()
    [1.0, 0.5]
    >>> unnormalize_actions(np.array([0.0, 0.5]), stats).tolist()
    [1.0, 0.5]
"""

from __future__ import annotations

import numpy as np

NORMALIZATIONS = ("bounds_q99", "normal", "none")
EPS = 1e-8


def _check_normalization(normalization: str) -> None:
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"Unknown normalization {normalization!r}; expected one of {NORMALIZATIONS}")


def action_statistics(stats: dict) -> dict:
    """Accepts a dataset's full statistics (`{"action": {...}, ...}`) or its `action` entry."""
    return stats["action"] if "action" in stats else stats


def _mask(stats: dict, mask, width: int) -> np.ndarray:
    if mask is None:
        mask = stats.get("mask", [True] * width)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (width,):
        raise ValueError(f"Normalisation mask has shape {mask.shape}, expected ({width},) to match the statistics")
    return mask


def _array(stats: dict, key: str) -> np.ndarray:
    if key not in stats:
        raise KeyError(f"Statistics lack {key!r} (have {sorted(stats)}); recompute them with ecot_jax.data.statistics")
    return np.asarray(stats[key], dtype=np.float64)


def normalize_actions(
    actions: np.ndarray, stats: dict, mask=None, *, normalization: str = "bounds_q99"
) -> np.ndarray:
    """actions: f[..., D] raw -> f32[..., D] normalised."""
    _check_normalization(normalization)
    stats = action_statistics(stats)
    x = np.asarray(actions, dtype=np.float64)
    if normalization == "none":
        return x.astype(np.float32)
    m = _mask(stats, mask, x.shape[-1])
    if normalization == "normal":
        out = np.where(m, (x - _array(stats, "mean")) / (_array(stats, "std") + EPS), x)
    else:
        q01, q99 = _array(stats, "q01"), _array(stats, "q99")
        out = np.where(m, np.clip(2.0 * (x - q01) / (q99 - q01 + EPS) - 1.0, -1.0, 1.0), x)
        out = np.where(_array(stats, "min") == _array(stats, "max"), 0.0, out)
    return out.astype(np.float32)


def unnormalize_actions(
    actions: np.ndarray, stats: dict, mask=None, *, normalization: str = "bounds_q99"
) -> np.ndarray:
    """actions: f[..., D] normalised (e.g. decoded bins in [-1, 1]) -> f32[..., D] raw."""
    _check_normalization(normalization)
    stats = action_statistics(stats)
    a = np.asarray(actions, dtype=np.float64)
    if normalization == "none":
        return a.astype(np.float32)
    m = _mask(stats, mask, a.shape[-1])
    if normalization == "normal":
        out = np.where(m, a * (_array(stats, "std") + EPS) + _array(stats, "mean"), a)
    else:
        q01, q99 = _array(stats, "q01"), _array(stats, "q99")
        out = np.where(m, 0.5 * (a + 1.0) * (q99 - q01) + q01, a)
    return out.astype(np.float32)


def normalize_tf(x, stats: dict, normalization: str):
    """TF version of `normalize_actions` for one tensor f32[..., D] and one statistics entry.

    Bit-exact with the reference, which holds the statistics as float64 numpy arrays and mixes
    them into float32 tensor ops: each operand is rounded to float32 where it meets the tensor,
    but `q99 - q01 + 1e-8` (and `std + 1e-8`) and the `min == max` test are evaluated in float64
    first. Rounding the statistics to float32 before subtracting can move the denominator by an
    ulp and flip an action bin at a bin edge.
    """
    import tensorflow as tf

    _check_normalization(normalization)
    if normalization == "none":
        return x
    width = len(stats["mean"])
    mask = tf.constant(_mask(stats, None, width))
    f64 = {k: _array(stats, k) for k in ("mean", "std", "min", "max", "q01", "q99")}

    def f32(value: np.ndarray):
        return tf.constant(value.astype(np.float32))

    if normalization == "normal":
        return tf.where(mask, (x - f32(f64["mean"])) / f32(f64["std"] + EPS), x)
    denominator = f32(f64["q99"] - f64["q01"] + EPS)
    scaled = tf.clip_by_value(2.0 * (x - f32(f64["q01"])) / denominator - 1.0, -1.0, 1.0)
    out = tf.where(mask, scaled, x)
    unused = tf.constant(f64["min"] == f64["max"])  # dims that never vary -> 0
    return tf.where(unused, tf.zeros_like(out), out)


def normalize_trajectory_tf(trajectory: dict, statistics: dict, normalization: str) -> dict:
    """Normalises `action` and `observation/proprio` of a restructured trajectory in place."""
    trajectory["action"] = normalize_tf(trajectory["action"], statistics["action"], normalization)
    observation = trajectory["observation"]
    if "proprio" in observation and observation["proprio"].shape[-1]:
        observation["proprio"] = normalize_tf(observation["proprio"], statistics["proprio"], normalization)
    return trajectory

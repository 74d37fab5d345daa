"""Offline evaluation metrics of generated chains and actions against the ground truth.

Pure numpy / Python; each function owns one metric, `EvalAccumulator` gathers them over frames:

>>> box_iou((0, 0, 10, 10), (5, 0, 15, 10))
0.3333333333333333
>>> per_dim_errors(np.zeros((2, 7)), np.ones((2, 7)))["l1"][:2]
[1.0, 1.0]

Definitions (free-running generation, not teacher forcing):
- action token accuracy: predicted action id == ground-truth id (per dim and mean).
- action L1 / MSE per dim: in normalised units ([-1, 1]) and real units (both sides
  un-normalised with the same statistics).
- per-tag exact match: the tag's content string equals the ground truth's; per-tag token
  accuracy: position-wise equal token ids over the ground truth's tokens of that content.
- boxes: each ground-truth object is matched to the predicted box with the same phrase; IoU is 0
  for an object the prediction lacks; recall@0.5 counts IoU >= 0.5.
- gripper pixel error: Euclidean distance per listed point (current point separately).
- chain parse failure: the parser reported a problem or a layout tag is missing.
"""

from __future__ import annotations

import collections
from typing import Callable, Sequence

import numpy as np

from ecot_jax.text.chains import Tag, first_problem, parse_chain

IOU_THRESHOLD = 0.5


def _area(x0: float, y0: float, x1: float, y1: float) -> float:
    return max(0.0, x1 - x0) * max(0.0, y1 - y0)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two `[x0, y0, x1, y1]` pixel boxes.

    A box with swapped corners (x1 < x0 or y1 < y0) has no area, as has a degenerate one: its
    IoU is 0, never negative or above 1 (a model may write such a box; see `parse_chain`).

    >>> box_iou((10, 10, 0, 0), (0, 0, 10, 10))
    0.0
    """
    ax0, ay0, ax1, ay1 = map(float, a)
    bx0, by0, bx1, by1 = map(float, b)
    inter = _area(max(ax0, bx0), max(ay0, by0), min(ax1, bx1), min(ay1, by1))
    union = _area(ax0, ay0, ax1, ay1) + _area(bx0, by0, bx1, by1) - inter
    return inter / union if union > 0 else 0.0


def match_boxes(truth: Sequence[tuple[str, tuple]], predicted: Sequence[tuple[str, tuple]] | None) -> list[float]:
    """IoU per ground-truth object against the best same-phrase predicted box (0 when absent)."""
    by_name = collections.defaultdict(list)
    for name, box in predicted or []:
        if len(box) == 4:
            by_name[name.strip().lower()].append(box)
    return [max((box_iou(box, p) for p in by_name.get(name.strip().lower(), [])), default=0.0) for name, box in truth]


def gripper_errors(truth: Sequence[tuple], predicted: Sequence[tuple] | None) -> list[float]:
    """Pixel distance per point, over the points both lists have."""
    return [float(np.hypot(p[0] - t[0], p[1] - t[1])) for t, p in zip(truth, predicted or []) if len(p) == 2]


def per_dim_errors(predicted: np.ndarray, truth: np.ndarray) -> dict[str, list[float]]:
    """`{"l1": [D], "mse": [D]}` over rows of `f[N, D]` arrays."""
    diff = np.asarray(predicted, np.float64) - np.asarray(truth, np.float64)
    return {"l1": np.abs(diff).mean(0).tolist(), "mse": (diff ** 2).mean(0).tolist()}


def token_accuracy(predicted_ids: Sequence[int], truth_ids: Sequence[int]) -> float:
    """Fraction of the ground truth's positions where the prediction has the same id."""
    if not truth_ids:
        return float(not predicted_ids)
    hits = sum(p == t for p, t in zip(predicted_ids, truth_ids))
    return hits / len(truth_ids)


class EvalAccumulator:
    """Adds up per-frame metrics; `summary()` returns the JSON report's `metrics` section.

    `encode(text) -> list[int]` tokenizes tag contents (the checkpoint's tokenizer, no BOS).
    """

    def __init__(self, layout: str, encode: Callable[[str], list[int]], unnormalize: Callable[[np.ndarray], np.ndarray]):
        self.layout, self.encode, self.unnormalize = layout, encode, unnormalize
        self.pred_ids, self.true_ids, self.pred_norm, self.true_norm = [], [], [], []
        self.tag_exact = collections.defaultdict(list)
        self.tag_tokens = collections.defaultdict(list)
        self.ious: list[float] = []
        self.gripper_current: list[float] = []
        self.gripper_all: list[float] = []
        self.failures: list[bool] = []
        self.first_problems: collections.Counter = collections.Counter()
        self.invalid_actions: list[bool] = []
        self.constrained: list[bool] = []  # frames whose action constrained decoding finished
        self.tokens: list[int] = []
        self.generation_s = 0.0

    def add(self, frame, generation, true_ids: np.ndarray) -> dict:
        """One frame (`EvalFrame`) and its `Generation`; returns this frame's headline numbers."""
        self.pred_ids.append(generation.action_ids)
        self.true_ids.append(np.asarray(true_ids))
        self.pred_norm.append(generation.normalized_action)
        self.true_norm.append(frame.normalized_action)
        self.invalid_actions.append(not generation.action_valid)
        self.constrained.append(generation.overruled > 0)
        self.tokens.append(generation.num_tokens)
        frame_metrics = {"action_token_accuracy": float(np.mean(generation.action_ids == true_ids))}
        if self.layout == "none" or not frame.chain:
            return frame_metrics
        parsed, truth = generation.parsed, parse_chain(frame.chain)
        problem = first_problem(parsed, self.layout, finished=bool(generation.finished))
        failed = problem is not None
        self.failures.append(failed)
        if failed:
            self.first_problems[problem] += 1
        for tag, content in truth.raw.items():
            predicted = parsed.raw.get(tag)
            self.tag_exact[tag.value].append(predicted == content)
            self.tag_tokens[tag.value].append(token_accuracy(self.encode(predicted or ""), self.encode(content)))
        if Tag.VISIBLE_OBJECTS in truth.raw:
            ious = match_boxes(frame.objects, parsed.objects)
            self.ious.extend(ious)
            frame_metrics["box_iou"] = float(np.mean(ious)) if ious else None
        if Tag.GRIPPER_POSITION in truth.raw and frame.gripper:
            errors = gripper_errors(frame.gripper, parsed.gripper)
            if errors:
                self.gripper_current.append(errors[0])
                self.gripper_all.extend(errors)
            frame_metrics["gripper_px_error"] = errors[0] if errors else None
        frame_metrics["chain_parse_failed"] = failed
        return frame_metrics

    def summary(self) -> dict:
        if not self.pred_ids:
            raise ValueError("EvalAccumulator.summary: no frames were added")
        pred_ids, true_ids = np.stack(self.pred_ids), np.stack(self.true_ids)
        pred_norm, true_norm = np.stack(self.pred_norm), np.stack(self.true_norm)
        # Real units: both sides through the same statistics (the truth was clipped to [q01, q99] by
        # normalisation, exactly what the model was trained to reproduce).
        real = per_dim_errors(self.unnormalize(pred_norm), self.unnormalize(true_norm))
        norm = per_dim_errors(pred_norm, true_norm)
        per_dim_acc = (pred_ids == true_ids).mean(0)
        mean = lambda xs: float(np.mean(xs)) if len(xs) else None  # noqa: E731
        out = {
            "frames": len(self.pred_ids),
            "action_token_accuracy": float(per_dim_acc.mean()),
            "action_token_accuracy_per_dim": per_dim_acc.tolist(),
            "action_l1_normalized": float(np.mean(norm["l1"])), "action_l1_normalized_per_dim": norm["l1"],
            "action_mse_normalized": float(np.mean(norm["mse"])), "action_mse_normalized_per_dim": norm["mse"],
            "action_l1_real": float(np.mean(real["l1"])), "action_l1_real_per_dim": real["l1"],
            "action_mse_real": float(np.mean(real["mse"])), "action_mse_real_per_dim": real["mse"],
            "action_invalid_rate": mean(self.invalid_actions),
            "action_constrained_rate": mean(self.constrained),
            "tokens_per_step": mean(self.tokens),
            "steps_per_s": len(self.pred_ids) / self.generation_s if self.generation_s > 0 else None,
        }
        if self.layout != "none":
            out.update({
                "chain_parse_failure_rate": mean(self.failures),
                # failed chains by what went wrong first, most frequent first
                "chain_first_problems": dict(self.first_problems.most_common()),
                "tag_exact_match": {tag: mean(v) for tag, v in self.tag_exact.items()},
                "tag_token_accuracy": {tag: mean(v) for tag, v in self.tag_tokens.items()},
                "box_mean_iou": mean(self.ious),
                f"box_recall@{IOU_THRESHOLD}": mean([iou >= IOU_THRESHOLD for iou in self.ious]),
                "gripper_px_error_current": mean(self.gripper_current),
                "gripper_px_error_all_points": mean(self.gripper_all),
            })
        return out

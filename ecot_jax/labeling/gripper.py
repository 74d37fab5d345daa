"""Stage 3, gripper pixels: a `GripperLocator` per frame, then one projective camera per
episode fitted by RANSAC (`camera.ransac_projection`) from the end-effector xyz to the detected
pixels. The fitted camera gives every frame's point: it fills frames where detection failed and
replaces detections it rejects as outliers.

`locate_gripper(episode, xyz, locator)` returns a `GripperResult`: `points` f64[T, 2] (or None
when no camera could be fitted: too few detections, or coplanar motion) and a `report`:

    {"frames": 26, "detected": 21, "inliers": 20, "reprojection_px": {"median": 0.7, "max": 2.9},
     "model": "projective" | "none", "error": None | "why no camera"}
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ecot_jax.labeling.backends.base import FrameContext, GripperLocator
from ecot_jax.labeling.camera import ransac_projection


@dataclasses.dataclass(frozen=True)
class GripperSettings:
    inlier_threshold_px: float = 8.0
    iterations: int = 300
    seed: int = 0


@dataclasses.dataclass
class GripperResult:
    points: np.ndarray | None        # f64[T, 2] fitted pixels of every kept frame
    detections: list                 # per frame [u, v] or None
    report: dict


def detect_points(episode, locator: GripperLocator) -> list:
    """The locator's answer per frame ([u, v] floats or None); a locator that raises or returns
    something that is not two finite numbers counts as a miss for that frame."""
    found = []
    for t in range(episode.num_steps):
        context = FrameContext(episode.dataset, episode.file_path, episode.episode_id,
                               int(episode.raw_steps[t]))
        point = locator.locate(episode.images[t], context)
        try:
            u, v = (float(c) for c in point) if point is not None else (np.nan, np.nan)
        except (TypeError, ValueError):
            u, v = np.nan, np.nan
        found.append([u, v] if np.isfinite(u) and np.isfinite(v) else None)
    return found


def fit_gripper_points(xyz, detections: list, settings: GripperSettings = GripperSettings()) -> GripperResult:
    """The camera fit over already detected points (see the module docstring)."""
    xyz = np.asarray(xyz, np.float64)
    frames = len(detections)
    hit = np.array([d is not None for d in detections], bool)
    report = {"frames": frames, "detected": int(hit.sum()), "inliers": 0,
              "reprojection_px": None, "model": "none", "error": None}
    if not hit.any():
        report["error"] = "the detector found the gripper in no frame"
        return GripperResult(None, detections, report)
    pixels = np.array([d for d in detections if d is not None], np.float64)
    try:
        fit = ransac_projection(xyz[hit], pixels, threshold=settings.inlier_threshold_px,
                                iterations=settings.iterations, seed=settings.seed)
    except ValueError as error:
        report["error"] = str(error)
        return GripperResult(None, detections, report)
    from ecot_jax.labeling.camera import project

    points = project(fit.matrix, xyz)
    if not np.all(np.isfinite(points)):
        report["error"] = "the fitted camera puts some end-effector positions at infinity"
        return GripperResult(None, detections, report)
    inlier_errors = fit.errors[fit.inliers]
    report.update(inliers=int(fit.inliers.sum()), model="projective",
                  reprojection_px={"median": round(float(np.median(inlier_errors)), 3),
                                   "max": round(float(inlier_errors.max()), 3)},
                  camera=[[round(float(v), 8) for v in row] for row in fit.matrix])
    return GripperResult(points, detections, report)


def locate_gripper(episode, xyz, locator: GripperLocator,
                   settings: GripperSettings = GripperSettings()) -> GripperResult:
    return fit_gripper_points(xyz, detect_points(episode, locator), settings)

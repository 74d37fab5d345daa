"""A full 3x4 projective camera from 3D end-effector positions and their detected pixels:
the normalised direct linear transform (DLT) inside RANSAC.

The ECoT reference fits an affine map from homogeneous xyz to homogeneous pixels (no
perspective divide); the paper describes a projection matrix, which is what is fitted here:
`pixel = (P @ [x, y, z, 1])[:2] / (P @ [x, y, z, 1])[2]`.

>>> rng = np.random.default_rng(0)
>>> true = np.array([[250., 0, 128, 20], [0, 250, 128, 30], [0, 0, 1, 0.5]])
>>> xyz = rng.uniform([0.2, -0.2, 0.0], [0.5, 0.2, 0.2], (30, 3))
>>> pixels = project(true, xyz)
>>> pixels[:3] += 40.0                                  # three gross outliers
>>> fit = ransac_projection(xyz, pixels, threshold=2.0, seed=0)
>>> fit.inliers.sum(), bool(np.abs(project(fit.matrix, xyz[3:]) - pixels[3:]).max() < 1e-6)
(np.int64(27), True)
"""

from __future__ import annotations

import dataclasses

import numpy as np

MIN_POINTS = 6


def project(matrix, points) -> np.ndarray:
    """Points f[N, 3] -> pixels f64[N, 2] through a 3x4 camera (NaN where depth is ~0)."""
    homogeneous = np.c_[np.asarray(points, np.float64), np.ones(len(points))] @ np.asarray(matrix).T
    depth = homogeneous[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(depth) > 1e-12, homogeneous[:, :2] / depth, np.nan)


def _similarity(points: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centroid to the origin, mean distance sqrt(dim)."""
    centre = points.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(points - centre, axis=1)))
    scale = np.sqrt(points.shape[1]) / max(spread, 1e-12)
    transform = np.eye(points.shape[1] + 1)
    transform[:-1, :-1] *= scale
    transform[:-1, -1] = -scale * centre
    return transform


def is_degenerate(points, tolerance: float = 1e-3) -> bool:
    """True when the 3D points are (nearly) coplanar or collinear: the DLT then has no unique
    solution. Measured as the smallest / largest singular value of the centred points."""
    points = np.asarray(points, np.float64)
    if len(points) < 4:
        return True
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(singular[-1] <= tolerance * max(singular[0], 1e-12))


def fit_projection(points, pixels) -> np.ndarray:
    """Least-squares (algebraic) 3x4 camera from N >= 6 points f[N, 3] and pixels f[N, 2]."""
    points = np.asarray(points, np.float64)
    pixels = np.asarray(pixels, np.float64)
    if len(points) < MIN_POINTS or points.shape != (len(pixels), 3) or pixels.shape[1:] != (2,):
        raise ValueError(f"need >= {MIN_POINTS} points [N, 3] and pixels [N, 2]; got "
                         f"{points.shape} and {pixels.shape}")
    t_world, t_image = _similarity(points), _similarity(pixels)
    world = np.c_[points, np.ones(len(points))] @ t_world.T
    image = (np.c_[pixels, np.ones(len(pixels))] @ t_image.T)[:, :2]
    zeros = np.zeros_like(world)
    rows_u = np.concatenate([world, zeros, -image[:, :1] * world], axis=1)
    rows_v = np.concatenate([zeros, world, -image[:, 1:] * world], axis=1)
    _, _, vt = np.linalg.svd(np.concatenate([rows_u, rows_v]))
    matrix = np.linalg.inv(t_image) @ vt[-1].reshape(3, 4) @ t_world
    return matrix / np.linalg.norm(matrix)


@dataclasses.dataclass(frozen=True)
class CameraFit:
    """`matrix` f64[3, 4]; `inliers` bool[N] over the fitted points; `errors` f64[N] pixel
    distance of every fitted point to its reprojection."""

    matrix: np.ndarray
    inliers: np.ndarray
    errors: np.ndarray

    @property
    def inlier_error(self) -> float:
        """Median reprojection error of the inliers (px)."""
        return float(np.median(self.errors[self.inliers]))


def refine_projection(matrix, points, pixels, iterations: int = 20) -> np.ndarray:
    """Levenberg-Marquardt on the geometric (pixel) error, starting from `matrix`: the DLT
    minimises an algebraic error, which weighs points unevenly; this minimises what is reported."""
    matrix = np.asarray(matrix, np.float64) / np.linalg.norm(matrix)
    params, damping = matrix.ravel().copy(), 1e-3

    def residuals(p):
        r = (project(p.reshape(3, 4), points) - pixels).ravel()
        return np.where(np.isfinite(r), r, 1e6)

    current = residuals(params)
    for _ in range(iterations):
        jacobian = np.empty((current.size, 12))
        for k in range(12):
            step = np.zeros(12)
            step[k] = 1e-6 * max(1.0, abs(params[k]))
            jacobian[:, k] = (residuals(params + step) - current) / step[k]
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ current
        while damping < 1e8:
            delta = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), -gradient)
            candidate = params + delta
            trial = residuals(candidate)
            if trial @ trial < current @ current:
                params, current, damping = candidate / np.linalg.norm(candidate), residuals(
                    candidate / np.linalg.norm(candidate)), damping / 10
                break
            damping *= 10
        else:
            break
    return params.reshape(3, 4)


def _local_fit(points, pixels, inliers, threshold):
    """LO-RANSAC step: refit on the consensus and re-select it, a few times."""
    matrix = None
    for _ in range(3):
        if inliers.sum() < MIN_POINTS or is_degenerate(points[inliers]):
            break
        matrix = refine_projection(fit_projection(points[inliers], pixels[inliers]),
                                   points[inliers], pixels[inliers])
        refined = _errors(matrix, points, pixels) <= threshold
        if np.array_equal(refined, inliers):
            break
        inliers = refined
    return matrix, inliers


def ransac_projection(points, pixels, *, threshold: float = 8.0, iterations: int = 300,
                      seed: int = 0, adaptive: bool = True) -> CameraFit:
    """LO-RANSAC over minimal 6-point DLT fits: each best-so-far consensus is refitted on all
    its inliers (DLT, then pixel-error refinement) and re-selected; the largest consensus (ties:
    lower total inlier error) wins; `adaptive` widens `threshold` to 3 sigma of the estimated
    detector noise when that is larger. Raises ValueError when fewer than 6 points or only
    degenerate (coplanar) configurations exist."""
    points = np.asarray(points, np.float64)
    pixels = np.asarray(pixels, np.float64)
    count = len(points)
    if count < MIN_POINTS:
        raise ValueError(f"a projective camera needs >= {MIN_POINTS} detected frames; got {count}")
    if is_degenerate(points):
        raise ValueError("the end-effector positions are (nearly) coplanar: a projective camera "
                         "is not determined by them")
    rng = np.random.default_rng(seed)
    best_matrix, best_inliers, best_key = None, None, (-1, 0.0)
    for _ in range(iterations):
        sample = rng.choice(count, MIN_POINTS, replace=False)
        if is_degenerate(points[sample]):
            continue
        inliers = _errors(fit_projection(points[sample], pixels[sample]), points, pixels) <= threshold
        if inliers.sum() < max(MIN_POINTS, best_key[0]):
            continue
        matrix, inliers = _local_fit(points, pixels, inliers, threshold)
        if matrix is None:
            continue
        errors = _errors(matrix, points, pixels)
        key = (int(inliers.sum()), -float(np.sum(errors[inliers])))
        if key > best_key:
            best_matrix, best_inliers, best_key = matrix, inliers, key
        if key[0] == count:
            break
    if best_matrix is None:
        raise ValueError(f"RANSAC found no consensus of >= {MIN_POINTS} non-coplanar points within "
                         f"{threshold} px among {count} detections")
    if adaptive:
        # Detector noise above the threshold would make RANSAC keep a lucky, overfitted subset:
        # estimate the noise from the median residual of all points (robust while most are
        # inliers; a Rayleigh median is 1.1774 sigma)
        # and widen the threshold to 3 sigma when that is larger, then polish once more.
        sigma = float(np.median(_errors(best_matrix, points, pixels))) / 1.1774
        wider = 3.0 * sigma
        if wider > threshold:
            matrix, inliers = _local_fit(points, pixels, _errors(best_matrix, points, pixels) <= wider, wider)
            if matrix is not None and inliers.sum() >= best_inliers.sum():
                best_matrix, best_inliers = matrix, inliers
    return CameraFit(best_matrix, best_inliers, _errors(best_matrix, points, pixels))


def _errors(matrix, points, pixels) -> np.ndarray:
    distance = np.linalg.norm(project(matrix, points) - pixels, axis=1)
    return np.where(np.isfinite(distance), distance, np.inf)

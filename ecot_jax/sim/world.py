"""The synthetic tabletop world: object catalogue, scene sampling and pinhole cameras.

Owns the 3D geometry only (no pixels; see `render.py`). World frame, metres, like Bridge's
robot base frame: x forward (away from the robot), y left, z up; the table top is z = 0.

Cameras are full 3x4 pinhole projections `P = K [R | t]` with OpenCV axes (x right, y down,
z forward), so pixel `(u, v) = (P @ [X, 1])[:2] / (P @ [X, 1])[2]`:

>>> cam = look_at_camera(eye=(-0.1, 0.0, 0.45), target=(0.35, 0.0, 0.0), focal=230.0,
...                      size=(256, 256))
>>> [round(float(c)) for c in cam.project([[0.35, 0.0, 0.0]])[0]]   # the look-at point
[128, 128]
>>> bool(cam.project([[0.35, 0.1, 0.0]])[0, 0] < 128)   # +y (robot's left) is image left
True
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (205, 40, 40),
    "green": (40, 165, 60),
    "blue": (40, 75, 210),
    "yellow": (235, 205, 40),
    "purple": (135, 60, 175),
    "orange": (245, 135, 30),
}
PICKABLE_KINDS = ("block", "ball")
CONTAINER_KINDS = ("bowl", "plate")

# Half-extent in the table plane (m) of each kind; used for spacing and grasp heights. The
# pickables are a 5.6 cm cube and a 6 cm ball (generator version 8; 4 and 4.4 cm before): at
# the old sizes a trained base read them least of all the objects, in step with their pixels
# (docs/results.md, "The world the base is trained for").
KIND_RADIUS = {"block": 0.028, "ball": 0.03, "bowl": 0.05, "plate": 0.055}
KIND_HEIGHT = {"block": 0.056, "ball": 0.06, "bowl": 0.035, "plate": 0.01}
# The parallel gripper: the gap between the inner finger faces is FINGER_GAP_CLOSED +
# FINGER_GAP_TRAVEL * opening (opening 1 = open), so the open fingers clear the 6 cm ball by
# 1.2 cm on either side of the tool axis.
FINGER_GAP_CLOSED = 0.008
FINGER_GAP_TRAVEL = 0.08

TABLE_X = (0.05, 0.75)
TABLE_Y = (-0.40, 0.40)
WORKSPACE_X = (0.24, 0.48)
WORKSPACE_Y = (-0.16, 0.16)


@dataclasses.dataclass(frozen=True)
class TableObject:
    """One object on the table; `position` is the centre of its footprint on the table (z=0)."""

    kind: str
    colour: str
    position: tuple[float, float, float]
    yaw: float = 0.0

    @property
    def phrase(self) -> str:
        """The referring expression used in instructions, chains and boxes: "the red block"."""
        return f"the {self.colour} {self.kind}"

    @property
    def radius(self) -> float:
        return KIND_RADIUS[self.kind]

    @property
    def height(self) -> float:
        return KIND_HEIGHT[self.kind]

    @property
    def is_container(self) -> bool:
        return self.kind in CONTAINER_KINDS

    def moved_to(self, position: Sequence[float]) -> "TableObject":
        return dataclasses.replace(self, position=tuple(float(p) for p in position))


@dataclasses.dataclass(frozen=True)
class Scene:
    """Objects on the table at the start of an episode (positions change only for the held one)."""

    objects: tuple[TableObject, ...]

    def describe(self) -> str:
        """A caption like the ECoT scene descriptions: what is on the table and where."""
        names = [o.phrase.removeprefix("the ") for o in self.objects]
        listing = ", ".join(_article(n) for n in names[:-1]) + f" and {_article(names[-1])}"
        first, second = self.objects[0], self.objects[1]
        side = "left" if first.position[1] > second.position[1] else "right"
        return (f"There is {listing} on a wooden table. "
                f"{first.phrase.capitalize()} is to the {side} of {second.phrase}.")


def finger_gap(opening: float) -> float:
    """Distance (m) between the inner finger faces at `opening` in [0, 1] (clipped).

    >>> round(finger_gap(0.0), 3), round(finger_gap(1.0), 3)
    (0.008, 0.088)
    """
    return FINGER_GAP_CLOSED + FINGER_GAP_TRAVEL * float(np.clip(opening, 0.0, 1.0))


def hold_opening(obj: "TableObject") -> float:
    """The opening at which the fingers touch `obj` (the inverse of `finger_gap`).

    >>> round(hold_opening(TableObject("ball", "red", (0.3, 0.0, 0.0))), 3)
    0.65
    """
    return (2 * obj.radius - FINGER_GAP_CLOSED) / FINGER_GAP_TRAVEL


def _article(noun_phrase: str) -> str:
    return ("an " if noun_phrase[0] in "aeiou" else "a ") + noun_phrase


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera: `intrinsics` K f64[3, 3], world->camera `rotation` R f64[3, 3] and
    `translation` t f64[3]; `size` is (height, width) in pixels."""

    intrinsics: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    size: tuple[int, int]

    @property
    def projection(self) -> np.ndarray:
        """P = K [R | t], f64[3, 4]."""
        return self.intrinsics @ np.concatenate([self.rotation, self.translation[:, None]], axis=1)

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, f64[3]."""
        return -self.rotation.T @ self.translation

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points f[N, 3] -> camera-frame points f64[N, 3] (z = depth along the axis)."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def project(self, points) -> np.ndarray:
        """World points f[N, 3] -> pixel coordinates f64[N, 2] as (u = column, v = row)."""
        cam = self.to_camera(np.atleast_2d(points))
        if np.any(cam[:, 2] <= 1e-6):
            raise ValueError("a point lies behind the camera; the scene geometry is invalid")
        pix = cam @ self.intrinsics.T
        return pix[:, :2] / pix[:, 2:3]


def look_at_camera(eye, target, focal: float, size: tuple[int, int],
                   principal: tuple[float, float] | None = None,
                   up=(0.0, 0.0, 1.0)) -> Camera:
    """A camera at `eye` looking at `target`; `principal` defaults to the image centre (u, v)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera looks along its up vector {up.tolist()}; pick another up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    height, width = size
    cu, cv = principal if principal is not None else (width / 2.0, height / 2.0)
    intrinsics = np.array([[focal, 0.0, cu], [0.0, focal, cv], [0.0, 0.0, 1.0]])
    return Camera(intrinsics, rotation, -rotation @ eye, (int(height), int(width)))


def jittered_camera(rng: np.random.Generator, eye, target, focal: float,
                    size: tuple[int, int], eye_jitter: float = 0.03,
                    target_jitter: float = 0.02, focal_jitter: float = 0.05,
                    principal_jitter: float = 3.0, up=(0.0, 0.0, 1.0)) -> Camera:
    """`look_at_camera` with a per-episode random perturbation of pose and intrinsics."""
    height, width = size
    return look_at_camera(
        eye=np.asarray(eye) + rng.uniform(-eye_jitter, eye_jitter, 3),
        target=np.asarray(target) + rng.uniform(-target_jitter, target_jitter, 3),
        focal=focal * (1.0 + rng.uniform(-focal_jitter, focal_jitter)),
        size=size,
        principal=(width / 2.0 + rng.uniform(-principal_jitter, principal_jitter),
                   height / 2.0 + rng.uniform(-principal_jitter, principal_jitter)),
        up=up,
    )


def sample_scene(rng: np.random.Generator, min_objects: int = 3, max_objects: int = 5,
                 max_tries: int = 100, *, exclude: frozenset = frozenset()) -> Scene:
    """3-5 objects of distinct colours, at least one pickable and one container, not
    overlapping, inside the workspace, none of them a (colour, kind) pair in `exclude`.
    Deterministic given the generator state. (Training scenes come from `tasks.py`, which
    passes the held-out pairs of `splits.py` as `exclude`.)"""
    count = int(rng.integers(min_objects, max_objects + 1))
    kinds = [str(rng.choice(PICKABLE_KINDS)), str(rng.choice(CONTAINER_KINDS))]
    kinds += [str(rng.choice(PICKABLE_KINDS + CONTAINER_KINDS)) for _ in range(count - 2)]
    return compose_scene(rng, kinds, assign_colours(rng, kinds, exclude), max_tries)


def assign_colours(rng: np.random.Generator, kinds: Sequence[str], exclude: frozenset = frozenset(),
                   fixed: dict | None = None, distinct: bool = True) -> list[str]:
    """A colour per kind, none forming an `exclude` pair; colours are all distinct when
    `distinct` (else only the (colour, kind) pairs are). `fixed` {index: colour} are kept."""
    fixed = fixed or {}
    names = list(COLOURS)
    for _ in range(200):
        colours, used = [], set()
        order = [names[i] for i in rng.permutation(len(names))]
        for index, kind in enumerate(kinds):
            if index in fixed:
                choice = fixed[index]
            else:
                options = [c for c in order if (c, kind) not in exclude
                           and (c not in used if distinct else (c, kind) not in used)]
                if not options:
                    break
                choice = options[int(rng.integers(len(options)))] if not distinct else options[0]
            colours.append(choice)
            used.add(choice if distinct else (choice, kind))
        if len(colours) == len(kinds):
            return colours
    raise RuntimeError(f"no colours for kinds {list(kinds)} avoid {sorted(exclude)}")


def compose_scene(rng: np.random.Generator, kinds: Sequence[str], colours: Sequence[str],
                  max_tries: int = 100) -> Scene:
    """Place the given (kind, colour) objects without overlap in the workspace, in a random order."""
    for _ in range(max_tries):
        objects = _place(rng, kinds, colours)
        if objects is not None:
            order = rng.permutation(len(objects))
            return Scene(tuple(objects[i] for i in order))
    raise RuntimeError(f"could not place {list(kinds)} without overlap in {max_tries} tries; "
                       "lower max_objects or widen the workspace")


def _place(rng: np.random.Generator, kinds, colours) -> list[TableObject] | None:
    objects: list[TableObject] = []
    for kind, colour in zip(kinds, colours):
        for _ in range(30):
            x = rng.uniform(*WORKSPACE_X)
            y = rng.uniform(*WORKSPACE_Y)
            if all(np.hypot(x - o.position[0], y - o.position[1])
                   > KIND_RADIUS[kind] + o.radius + 0.025 for o in objects):
                break
        else:
            return None
        yaw = float(rng.uniform(-np.pi / 4, np.pi / 4)) if kind == "block" else 0.0
        objects.append(TableObject(kind, colour, (float(x), float(y), 0.0), yaw))
    return objects


def rpy_to_quaternion(rpy: np.ndarray) -> np.ndarray:
    """Extrinsic roll-pitch-yaw f[..., 3] -> quaternion f64[..., 4] in (x, y, z, w) order."""
    roll, pitch, yaw = (np.asarray(rpy, np.float64)[..., i] / 2.0 for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=-1)


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centre the points and scale their mean distance to sqrt(dim)."""
    centre = points.mean(axis=0)
    scale = np.sqrt(points.shape[1]) / max(float(np.mean(np.linalg.norm(points - centre, axis=1))), 1e-12)
    transform = np.eye(points.shape[1] + 1)
    transform[:-1, :-1] *= scale
    transform[:-1, -1] = -scale * centre
    return transform


def fit_projection(points, pixels) -> np.ndarray:
    """Fit a full 3x4 projective camera to world points f[N, 3] and their pixels f[N, 2] by the
    normalised direct linear transform (N >= 6, not all on a plane). The ECoT reference fits an
    affine map instead; the paper describes this projective fit.

    >>> cam = look_at_camera((0.0, 0.0, 0.4), (0.38, 0.0, 0.0), 240.0, (256, 256))
    >>> pts = np.random.default_rng(0).uniform([0.2, -0.2, 0.0], [0.5, 0.2, 0.2], (12, 3))
    >>> p = fit_projection(pts, cam.project(pts))
    >>> h = np.c_[pts, np.ones(12)] @ p.T
    >>> bool(np.abs(h[:, :2] / h[:, 2:] - cam.project(pts)).max() < 1e-6)
    True
    """
    points = np.asarray(points, np.float64)
    pixels = np.asarray(pixels, np.float64)
    if points.shape[0] < 6 or points.shape != (pixels.shape[0], 3) or pixels.shape[1] != 2:
        raise ValueError(f"need >= 6 matching points [N, 3] and pixels [N, 2]; got {points.shape} "
                         f"and {pixels.shape}")
    t_world, t_pixel = _normaliser(points), _normaliser(pixels)
    world = np.c_[points, np.ones(len(points))] @ t_world.T
    image = (np.c_[pixels, np.ones(len(pixels))] @ t_pixel.T)[:, :2]
    rows = []
    for (x, y, z, w), (u, v) in zip(world, image):
        rows.append([x, y, z, w, 0, 0, 0, 0, -u * x, -u * y, -u * z, -u * w])
        rows.append([0, 0, 0, 0, x, y, z, w, -v * x, -v * y, -v * z, -v * w])
    _, _, vt = np.linalg.svd(np.array(rows))
    normalised = vt[-1].reshape(3, 4)
    return np.linalg.inv(t_pixel) @ normalised @ t_world

"""What the vision stage (`training.tower_pretrain`) trains the towers to read: rendered training
scenes and, per patch of the model's image, the targets (what colour and kind covers each 7-px
cell, where the gripper's tool point is from the patch).

Only what training may show is rendered: scenes from `sim.tasks.training_scene` (no held-out
colour x kind pair, training object counts) seen by the cameras of the training datasets (Bridge's
main camera at the training view, fractal's and taco's static cameras), never the OOD view. The
gripper is placed anywhere over the workspace, open or closed, sometimes holding an object.

>>> colour_class("gripper"), kind_class("bowl")
(1, 4)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ecot_jax.sim import cameras
from ecot_jax.sim.render import GRIPPER_LABEL, GripperPose, render_view
from ecot_jax.sim.tasks import training_scene
from ecot_jax.sim.world import (COLOURS, CONTAINER_KINDS, KIND_HEIGHT, PICKABLE_KINDS, WORKSPACE_X,
                                WORKSPACE_Y, hold_opening)

COLOUR_CLASSES = ("none", "gripper") + tuple(COLOURS)
KIND_CLASSES = ("none", "gripper") + PICKABLE_KINDS + CONTAINER_KINDS
CELL_PIXELS = 7                 # cell side in the model's pixels: a 28-px patch has 4 x 4 cells, a 14-px one 2 x 2
# A cell is named after an object (or the gripper) covering at least this share of it; the table
# needs three times as many pixels to win, so a small object's edge cells still name it.
BACKGROUND_HANDICAP = 3.0


def colour_class(name: str) -> int:
    return COLOUR_CLASSES.index(name)


def kind_class(name: str) -> int:
    return KIND_CLASSES.index(name)


def _camera(rng: np.random.Generator):
    """Training datasets' static cameras: Bridge's main camera (training view) most of the time."""
    draw = rng.random()
    if draw < 0.7:
        return cameras.bridge_main_camera(rng, "train")
    if draw < 0.85:
        return cameras.fractal_camera(rng)
    return cameras.taco_static_camera(rng)


def _gripper(rng: np.random.Generator, objects) -> tuple[GripperPose, list, bool]:
    """(a gripper pose over the workspace, the objects, whether it holds one): a third of the time
    it holds a pickable object, moved into its fingers."""
    pickable = [i for i, o in enumerate(objects) if not o.is_container]
    x = rng.uniform(WORKSPACE_X[0] - 0.04, WORKSPACE_X[1] + 0.04)
    y = rng.uniform(WORKSPACE_Y[0] - 0.04, WORKSPACE_Y[1] + 0.04)
    z = rng.uniform(0.015, 0.20)
    yaw = rng.uniform(-math.pi / 2, math.pi / 2)
    if pickable and rng.random() < 1 / 3:
        index = pickable[int(rng.integers(len(pickable)))]
        held = objects[index]
        z = max(z, held.height / 2 + 0.002)
        objects = list(objects)
        objects[index] = held.moved_to((x, y, z - KIND_HEIGHT[held.kind] / 2))
        opening = hold_opening(held)
        return GripperPose((x, y, z), yaw, float(np.clip(opening, 0.0, 1.0))), objects, True
    return GripperPose((x, y, z), yaw, float(rng.uniform(0.0, 1.0))), list(objects), False


def cell_classes(labels: np.ndarray, objects, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel labels uint8[S, S] (0 table, i + 1 object i, GRIPPER_LABEL) -> the colour and kind
    class of each of `grid x grid` cells (uint8[grid, grid] each).

    >>> from ecot_jax.sim.world import TableObject
    >>> labels = np.zeros((8, 8), np.uint8); labels[:2, :2] = 1; labels[6:, 6:] = GRIPPER_LABEL
    >>> colour, kind = cell_classes(labels, [TableObject("ball", "red", (0, 0, 0))], grid=4)
    >>> int(colour[0, 0]) == colour_class("red"), int(kind[3, 3]) == kind_class("gripper"), int(colour[1, 1])
    (True, True, 0)
    """
    size = labels.shape[0]
    if labels.shape != (size, size) or size % grid:
        raise ValueError(f"labels {labels.shape}: a square map whose side is a multiple of {grid}")
    codes = np.where(labels == GRIPPER_LABEL, len(objects) + 1, labels).astype(np.int64)
    cell = size // grid
    blocks = codes.reshape(grid, cell, grid, cell).transpose(0, 2, 1, 3).reshape(grid, grid, -1)
    counts = np.stack([(blocks == c).sum(-1) for c in range(len(objects) + 2)], -1).astype(np.float64)
    counts[..., 0] /= BACKGROUND_HANDICAP
    winner = counts.argmax(-1)
    colour_of = np.array([0] + [colour_class(o.colour) for o in objects] + [colour_class("gripper")], np.uint8)
    kind_of = np.array([0] + [kind_class(o.kind) for o in objects] + [kind_class("gripper")], np.uint8)
    return colour_of[winner], kind_of[winner]


OPENING_BINS = 4                # the gripper's opening as a target: which quarter of its range


class Renders(NamedTuple):
    """`render_frames`' output: N rendered training scenes at the model's size S."""

    images: np.ndarray          # uint8[N, S, S, 3]
    colours: np.ndarray         # uint8[N, grid, grid] colour class of each cell
    kinds: np.ndarray           # uint8[N, grid, grid] kind class of each cell
    tool_points: np.ndarray     # f32[N, 2] the gripper's tool point in the model's pixels (u = column, v = row)
    openings: np.ndarray        # f32[N] the gripper's opening (0 closed .. 1 open)
    holding: np.ndarray         # bool[N] whether it holds an object


def render_frames(count: int, seed: int, image_size: int, grid: int, progress=None) -> Renders:
    """`count` rendered training scenes with their per-cell classes and the gripper's state."""
    from PIL import Image

    from ecot_jax.image_resize import resize_frames

    rng = np.random.default_rng([int(seed), 11])
    images, colours, kinds, tool_points, openings, holding = [], [], [], [], [], []
    for _ in range(count):
        scene = training_scene(rng)
        camera = _camera(rng)
        gripper, objects, held = _gripper(rng, scene.objects)
        view = render_view(camera, objects, gripper, labels=True)
        images.append(resize_frames(view.image, image_size))
        labels = np.asarray(Image.fromarray(view.labels).resize((image_size, image_size), Image.NEAREST))
        colour, kind = cell_classes(labels, objects, grid)
        colours.append(colour)
        kinds.append(kind)
        height, width = view.image.shape[:2]
        scale = np.array([image_size / width, image_size / height])
        tool_points.append(camera.project(np.array(gripper.position))[0] * scale)
        openings.append(gripper.opening)
        holding.append(held)
        if progress is not None:
            progress()
    return Renders(np.stack(images), np.stack(colours), np.stack(kinds), np.stack(tool_points).astype(np.float32),
                   np.asarray(openings, np.float32), np.asarray(holding, bool))


def scene_map(colours: np.ndarray, kinds: np.ndarray, per_side: int) -> np.ndarray:
    """Cell classes uint8[N, G, G] (colour and kind) -> the scene's map bool[N, M, per_side ** 2]:
    for each colour class and each kind class but "none" (M of them, colours first), whether any
    cell of that class lies in each patch (row-major). The vision stage's `scene_summary` asks every
    patch token for this whole map, so any one token (or their mean) tells where each colour and
    kind is.

    >>> colour = np.zeros((1, 4, 4), np.uint8); colour[0, 3, 0] = colour_class("red")
    >>> kind = np.zeros((1, 4, 4), np.uint8); kind[0, 3, 0] = kind_class("ball")
    >>> m = scene_map(colour, kind, per_side=2)
    >>> m.shape, m[0, colour_class("red") - 1].tolist(), int(m.sum())
    ((1, 12, 4), [False, False, True, False], 2)
    """
    planes = []
    for classes, names in ((colours, COLOUR_CLASSES), (kinds, KIND_CLASSES)):
        one_hot = classes[:, None] == np.arange(1, len(names), dtype=classes.dtype)[None, :, None, None]
        n, m, g, _ = one_hot.shape
        c = g // per_side
        planes.append(one_hot.reshape(n, m, per_side, c, per_side, c).any(axis=(3, 5)).reshape(n, m, per_side ** 2))
    return np.concatenate(planes, axis=1)


def patch_cells(classes: np.ndarray, patches_per_side: int) -> np.ndarray:
    """uint8[N, G, G] cell classes -> int32[N, P, C * C] (C cells per patch side), patches in the
    towers' row-major order."""
    n = classes.shape[0]
    p = patches_per_side
    c = classes.shape[1] // p
    return classes.reshape(n, p, c, p, c).transpose(0, 1, 3, 2, 4).reshape(n, p * p, c * c).astype(np.int32)


def gripper_state_targets(openings: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """int32[N, 2]: (holds an object, its opening's quarter 0..OPENING_BINS - 1) per frame (the
    gripper-state targets of the vision stage and the word align stage).

    >>> gripper_state_targets(np.array([0.0, 0.3, 1.0]), np.array([False, True, False])).tolist()
    [[0, 0], [1, 1], [0, 3]]
    """
    quarter = np.clip(np.floor(np.asarray(openings) * OPENING_BINS), 0, OPENING_BINS - 1)
    return np.stack([np.asarray(holding, np.int32), quarter.astype(np.int32)], -1)


def gripper_offsets(tool_points: np.ndarray, patch: int, per_side: int, unit: int = 0) -> np.ndarray:
    """f32[N, 2] tool points (model pixels) -> int32[N, P, 2]: for each patch, the gripper's offset
    from the patch along u and v in steps of `unit` pixels (0: whole patches), shifted to class ids
    0 .. `offset_classes(...)` - 1. In whole patches the offset is the gripper's patch minus this
    patch (per_side - 1 = the gripper's own patch); in finer units it is the gripper's `unit`-cell
    minus this patch's first cell, so it also says where in its patch the gripper is.

    >>> gripper_offsets(np.array([[40.0, 10.0]]), patch=28, per_side=2)[0].tolist()  # gripper in patch (row 0, col 1)
    [[2, 1], [1, 1], [2, 0], [1, 0]]
    >>> gripper_offsets(np.array([[40.0, 10.0]]), patch=28, per_side=2, unit=7)[0].tolist()  # cell (u 5, v 1); shift 4
    [[9, 5], [5, 5], [9, 1], [5, 1]]
    """
    unit = unit or patch
    if patch % unit:
        raise ValueError(f"the offset unit {unit} px must divide the patch size {patch}")
    rows, columns = np.indices((per_side, per_side)).reshape(2, -1)
    cells = per_side * patch // unit
    gripper = np.clip(np.floor(tool_points / unit), 0, cells - 1).astype(np.int32)        # [N, 2] (u, v) in units
    du = gripper[:, None, 0] - columns[None, :] * (patch // unit)
    dv = gripper[:, None, 1] - rows[None, :] * (patch // unit)
    return np.stack([du, dv], -1) + (per_side - 1) * (patch // unit)


def offset_classes(patch: int, per_side: int, unit: int = 0) -> int:
    """How many classes `gripper_offsets` uses per axis.

    >>> offset_classes(28, 8), offset_classes(28, 8, unit=7)
    (15, 60)
    """
    per_patch = patch // (unit or patch)
    return per_side * per_patch + (per_side - 1) * per_patch

"""Numpy/PIL rasteriser for the tabletop world: RGB images, per-pixel object labels, depth.

Owns turning 3D geometry (`world.py`) into pixels and the ground truth read off those pixels
(which object covers which pixel, the gripper's pixel position). Objects are flat-shaded convex
polygons drawn far-to-near (painter's algorithm) with back faces culled; flat things (a plate's
top, a bowl's opening) are pushed back so that what rests on or in them is drawn over them.
Pixel (u, v) = (column, row); a polygon vertex at (u, v) lands on pixel (round(u), round(v)).

>>> from ecot_jax.sim.world import Scene, TableObject, look_at_camera
>>> cam = look_at_camera((-0.1, 0.0, 0.45), (0.35, 0.0, 0.0), 230.0, (256, 256))
>>> block = TableObject("block", "red", (0.35, 0.0, 0.0))
>>> out = render_view(cam, [block], GripperPose((0.3, 0.1, 0.15), 0.0, 1.0), labels=True)
>>> out.image.shape, out.image.dtype, int((out.labels == 1).sum()) > 100
((256, 256, 3), dtype('uint8'), True)
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from ecot_jax.sim.world import COLOURS, TABLE_X, TABLE_Y, Camera, TableObject, finger_gap

WALL_RGB = (196, 202, 210)
TABLE_RGB = (178, 138, 96)
GRIPPER_RGB = (42, 42, 48)
GRIPPER_LABEL = 255
FAR_DEPTH = 3.0
_LIGHT = np.array([-0.3, 0.25, 1.0]) / np.linalg.norm([-0.3, 0.25, 1.0])
_NEAR = 0.01


@dataclasses.dataclass(frozen=True)
class GripperPose:
    """Tool centre point `position` (m), `yaw` (rad) and `opening` in [0, 1] (1 = fully open)."""

    position: tuple[float, float, float]
    yaw: float
    opening: float

    def finger_gap(self) -> float:
        """Distance between the inner finger faces (m), the simulator's law (`world.finger_gap`)."""
        return finger_gap(self.opening)


@dataclasses.dataclass(frozen=True)
class _Face:
    points: np.ndarray          # f64[K, 3] world coordinates, counter-clockwise seen from outside
    rgb: tuple[int, int, int]
    label: int                  # 0 table/shadow, i + 1 object i, GRIPPER_LABEL
    normal: np.ndarray | None   # outward normal for culling and shading; None: never culled
    depth_bias: float = 0.0


@dataclasses.dataclass(frozen=True)
class View:
    """One rendered view: `image` uint8[H, W, 3]; `labels` uint8[H, W] (0 table/background,
    i + 1 for object i, 255 gripper) or None; `depth` f32[H, W] camera-z metres or None;
    `silhouette_area` int[N] pixels each object would cover if nothing occluded it (or None)."""

    image: np.ndarray
    labels: np.ndarray | None
    depth: np.ndarray | None
    silhouette_area: np.ndarray | None


def _shade(rgb, normal) -> tuple[int, int, int]:
    if normal is None:
        return tuple(int(c) for c in rgb)
    intensity = 0.55 + 0.45 * max(0.0, float(normal @ _LIGHT))
    return tuple(int(min(255, round(c * intensity))) for c in rgb)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_faces(centre, half, yaw, rgb, label) -> list[_Face]:
    rot = _rot_z(yaw)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    corners = np.asarray(centre) + (signs * np.asarray(half)) @ rot.T
    quads = {(1, 0, 0): (4, 6, 7, 5), (-1, 0, 0): (0, 1, 3, 2), (0, 1, 0): (2, 3, 7, 6),
             (0, -1, 0): (0, 4, 5, 1), (0, 0, 1): (1, 5, 7, 3), (0, 0, -1): (0, 2, 6, 4)}
    return [_Face(corners[list(idx)], rgb, label, rot @ np.array(n, float))
            for n, idx in quads.items()]


def _circle(centre, radius, z, segments) -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles),
                     np.full(segments, z)], axis=1)


def _cylinder_faces(base, r_bottom, r_top, height, rgb, label, top_rgb, top_bias,
                    segments=16) -> list[_Face]:
    bottom = _circle(base, r_bottom, base[2], segments)
    top = _circle(base, r_top, base[2] + height, segments)
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        quad = np.stack([bottom[i], bottom[j], top[j], top[i]])
        mid = quad.mean(axis=0) - np.asarray(base)
        normal = np.array([mid[0], mid[1], (r_bottom - r_top) / height * np.hypot(mid[0], mid[1])])
        faces.append(_Face(quad, rgb, label, normal / np.linalg.norm(normal)))
    faces.append(_Face(top, top_rgb, label, None, depth_bias=top_bias))
    return faces


def _bowl_faces(obj: TableObject, rgb, label) -> list[_Face]:
    """Outer wall, a light rim ring and the darker inside seen through the opening."""
    x, y, z = obj.position
    rim_rgb = tuple(int(min(255, c * 1.1 + 20)) for c in rgb)
    faces = _cylinder_faces((x, y, z), obj.radius * 0.65, obj.radius, obj.height, rgb, label,
                            rim_rgb, top_bias=obj.radius)
    inside = _circle((x, y), obj.radius * 0.82, z + obj.height, 16)
    faces.append(_Face(inside, tuple(int(c * 0.62) for c in rgb), label, None,
                       depth_bias=obj.radius - 1e-4))
    return faces


def object_faces(obj: TableObject, label: int, camera: Camera) -> list[_Face]:
    """The polygons of one object (its `label` goes into the label map)."""
    rgb = COLOURS[obj.colour]
    x, y, z = obj.position
    if obj.kind == "block":
        half = obj.height / 2
        return _box_faces((x, y, z + half), (half, half, half), obj.yaw, rgb, label)
    if obj.kind == "bowl":
        return _bowl_faces(obj, rgb, label)
    if obj.kind == "plate":
        top = _shade(rgb, np.array([0.0, 0.0, 1.0]))
        return _cylinder_faces((x, y, z), obj.radius, obj.radius, obj.height, rgb, label,
                               top, top_bias=obj.radius)
    if obj.kind == "ball":
        centre = np.array([x, y, z + obj.height / 2])
        view = centre - camera.position
        view /= np.linalg.norm(view)
        e1 = np.cross(view, [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(view, e1)
        angles = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)[:, None]
        radius = obj.height / 2
        rim = centre + radius * (np.cos(angles) * e1 + np.sin(angles) * e2)
        glint = centre - 0.35 * radius * e2 + 0.4 * radius * (np.cos(angles) * e1 + np.sin(angles) * e2)
        body = tuple(int(c * 0.85) for c in rgb)
        light = tuple(int(min(255, c * 1.15 + 25)) for c in rgb)
        return [_Face(rim, body, label, None),
                _Face(glint - 0.01 * view, light, label, None, depth_bias=-1e-3)]
    raise ValueError(f"unknown object kind {obj.kind!r}; expected block, ball, bowl or plate")


def gripper_faces(pose: GripperPose) -> list[_Face]:
    """Two fingers, a palm and a wrist column around the tool centre point."""
    p = np.asarray(pose.position, np.float64)
    rot = _rot_z(pose.yaw)
    gap = pose.finger_gap()
    faces = []
    for side in (-1.0, 1.0):
        centre = p + rot @ np.array([0.0, side * (gap / 2 + 0.004), 0.0125])
        faces += _box_faces(centre, (0.007, 0.004, 0.0225), pose.yaw, GRIPPER_RGB, GRIPPER_LABEL)
    palm_rgb = (68, 68, 76)
    faces += _box_faces(p + [0.0, 0.0, 0.045], (0.011, gap / 2 + 0.013, 0.01), pose.yaw,
                        palm_rgb, GRIPPER_LABEL)
    faces += _box_faces(p + [0.0, 0.0, 0.1], (0.015, 0.015, 0.045), pose.yaw,
                        palm_rgb, GRIPPER_LABEL)
    return faces


def _table_face() -> _Face:
    corners = np.array([[TABLE_X[0], TABLE_Y[0], 0.0], [TABLE_X[1], TABLE_Y[0], 0.0],
                        [TABLE_X[1], TABLE_Y[1], 0.0], [TABLE_X[0], TABLE_Y[1], 0.0]])
    return _Face(corners, TABLE_RGB, 0, None)


def _clip_near(cam_points: np.ndarray) -> np.ndarray:
    """Clip a polygon (camera frame) to z >= _NEAR (Sutherland-Hodgman, one plane)."""
    out = []
    count = len(cam_points)
    for i in range(count):
        a, b = cam_points[i], cam_points[(i + 1) % count]
        a_in, b_in = a[2] >= _NEAR, b[2] >= _NEAR
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (_NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _to_pixels(camera: Camera, face: _Face):
    """One polygon -> (pixel vertices or None when fully behind the camera, mean camera z)."""
    return _project_faces(camera, [face])[0]


def _project_faces(camera: Camera, faces: Sequence[_Face]) -> list[tuple[list | None, float]]:
    """All polygons in one camera transform; only polygons crossing the near plane are clipped."""
    sizes = [len(face.points) for face in faces]
    cam = camera.to_camera(np.concatenate([face.points for face in faces]))
    pix = cam @ camera.intrinsics.T
    safe_z = np.where(np.abs(pix[:, 2:3]) < 1e-12, 1e-12, pix[:, 2:3])
    pix = pix[:, :2] / safe_z
    out, start = [], 0
    for size in sizes:
        stop = start + size
        points = cam[start:stop]
        if points[:, 2].min() >= _NEAR:
            out.append((pix[start:stop].tolist(), float(points[:, 2].mean())))
        else:
            clipped = _clip_near(points)
            if len(clipped) < 3:
                out.append((None, 0.0))
            else:
                projected = clipped @ camera.intrinsics.T
                out.append(((projected[:, :2] / projected[:, 2:3]).tolist(),
                            float(clipped[:, 2].mean())))
        start = stop
    return out


def _table_depth(camera: Camera) -> np.ndarray:
    """Camera-z depth f32[H, W] of the table plane where a pixel's ray hits the table."""
    height, width = camera.size
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.intrinsics).T
    rays_world = rays_cam @ camera.rotation
    origin = camera.position
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = -origin[2] / rays_world[..., 2]          # rays_cam has z = 1, so scale = depth
    hit = origin + scale[..., None] * rays_world
    on_table = ((scale > 0) & (hit[..., 0] >= TABLE_X[0]) & (hit[..., 0] <= TABLE_X[1])
                & (hit[..., 1] >= TABLE_Y[0]) & (hit[..., 1] <= TABLE_Y[1]))
    return np.where(on_table, scale, FAR_DEPTH).astype(np.float32)


def render_view(camera: Camera, objects: Sequence[TableObject], gripper: GripperPose | None,
                *, labels: bool = False, depth: bool = False) -> View:
    """Render `objects` (and the gripper, with its shadow, unless None) seen by `camera`."""
    height, width = camera.size
    image = Image.new("RGB", (width, height), WALL_RGB)
    label_map = Image.new("L", (width, height), 0) if labels else None
    depth_map = Image.fromarray(_table_depth(camera), mode="F") if depth else None
    cam_pos = camera.position

    table_pts, _ = _to_pixels(camera, _table_face())
    if table_pts:
        ImageDraw.Draw(image).polygon(table_pts, fill=TABLE_RGB)

    faces: list[_Face] = []
    per_object: list[list[_Face]] = []
    for index, obj in enumerate(objects):
        obj_faces = object_faces(obj, index + 1, camera)
        per_object.append(obj_faces)
        faces += obj_faces
    if gripper is not None:
        x, y, _ = gripper.position
        shadow = np.array(_circle((x, y), 0.022, 0.0005, 16))
        faces.append(_Face(shadow, tuple(int(c * 0.62) for c in TABLE_RGB), 0, None, depth_bias=10.0))
        faces += gripper_faces(gripper)

    centres = np.array([face.points.mean(axis=0) for face in faces])
    facing = np.array([face.normal is None or float(face.normal @ (cam_pos - centre)) > 0
                       for face, centre in zip(faces, centres)])
    kept = [face for face, keep in zip(faces, facing) if keep]
    drawable = []
    for face, (pts, mean_depth) in zip(kept, _project_faces(camera, kept)):
        if pts is not None:
            drawable.append((mean_depth + face.depth_bias, mean_depth, [tuple(p) for p in pts], face))
    drawable.sort(key=lambda item: -item[0])

    draw_rgb = ImageDraw.Draw(image)
    draw_label = ImageDraw.Draw(label_map) if labels else None
    draw_depth = ImageDraw.Draw(depth_map) if depth else None
    for _, mean_depth, pts, face in drawable:
        draw_rgb.polygon(pts, fill=_shade(face.rgb, face.normal))
        if draw_label is not None:
            draw_label.polygon(pts, fill=face.label)
        if draw_depth is not None and face.depth_bias < 1.0:
            draw_depth.polygon(pts, fill=mean_depth)

    areas = None
    if labels:
        # An object's unoccluded silhouette is the union of its front-facing polygons.
        areas = np.zeros(len(objects), np.int64)
        masks = [None] * len(objects)
        for _, _, pts, face in drawable:
            if 1 <= face.label <= len(objects):
                if masks[face.label - 1] is None:
                    masks[face.label - 1] = Image.new("1", (width, height), 0)
                ImageDraw.Draw(masks[face.label - 1]).polygon(pts, fill=1)
        for index, mask in enumerate(masks):
            areas[index] = 0 if mask is None else int(np.count_nonzero(np.asarray(mask)))
    return View(np.asarray(image, np.uint8).copy(),
                np.asarray(label_map, np.uint8).copy() if labels else None,
                np.asarray(depth_map, np.float32).copy() if depth else None,
                areas)


def visible_boxes(labels: np.ndarray, silhouette_area: np.ndarray, objects: Sequence[TableObject],
                  min_pixels: int = 12) -> list[list]:
    """ECoT-style detections from the label map: `[[score, phrase, [x0, y0, x1, y1]], ...]`.

    Boxes are tight and inclusive around the object's *visible* pixels: every pixel (row r,
    column c) labelled with the object satisfies x0 <= c <= x1 and y0 <= r <= y1. Objects with
    fewer than `min_pixels` visible pixels are not detected. The score grows with the visible
    fraction of the object, like a detector's confidence under occlusion.
    """
    detections = []
    for index, obj in enumerate(objects):
        rows, cols = np.nonzero(labels == index + 1)
        if rows.size < min_pixels:
            continue
        visible = rows.size / max(int(silhouette_area[index]), 1)
        score = round(0.35 + 0.6 * min(1.0, visible), 3)
        detections.append([score, obj.phrase,
                           [int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())]])
    return detections

"""The camera rigs of the tabletop world: a nominal pose per camera, jittered per episode.

Owns where every camera of every recorded dataset sits and its image size; the simulator's
observations and the synthetic datasets both take their cameras from here, so they cannot
differ. The Bridge main camera (`image_0`) has two nominal poses (`splits.VIEWS`): "train" (all
training data) and "ood" (evaluation only).

>>> import numpy as np
>>> cam = bridge_main_camera(np.random.default_rng(0))
>>> ood = bridge_main_camera(np.random.default_rng(0), view="ood")
>>> cam.size, bool(np.linalg.norm(ood.position - cam.position) > 0.2)
((256, 256), True)
"""

from __future__ import annotations

import math

import numpy as np

from ecot_jax.sim.splits import VIEWS, check_view
from ecot_jax.sim.world import Camera, jittered_camera, look_at_camera

BRIDGE_IMAGE = (256, 256)
FRACTAL_IMAGE = (256, 320)
TACO_STATIC = (150, 200)
TACO_GRIPPER = (84, 84)


def bridge_main_camera(rng: np.random.Generator, view: str = "train") -> Camera:
    """`image_0` of bridge_orig and of the simulator's observations."""
    pose = VIEWS[check_view(view)]
    return jittered_camera(rng, pose.eye, pose.target, pose.focal, BRIDGE_IMAGE)


def bridge_side_camera(rng: np.random.Generator) -> Camera:
    """`image_1` of bridge_orig and of the simulator's observations."""
    return jittered_camera(rng, (0.36, 0.48, 0.34), (0.36, 0.0, 0.02), 230.0, BRIDGE_IMAGE)


def fractal_camera(rng: np.random.Generator) -> Camera:
    return jittered_camera(rng, (-0.07, 0.0, 0.48), (0.36, 0.0, 0.05), 260.0, FRACTAL_IMAGE)


def taco_static_camera(rng: np.random.Generator) -> Camera:
    return jittered_camera(rng, (0.80, -0.05, 0.42), (0.36, 0.0, 0.0), 140.0, TACO_STATIC)


def taco_wrist_camera(state: np.ndarray) -> Camera:
    """Rides on the wrist (state f[7]), behind and above the fingers, looking down past them."""
    x, y, z, _, _, yaw, _ = (float(v) for v in state)
    c, s = math.cos(yaw), math.sin(yaw)
    eye = (x - 0.05 * c, y - 0.05 * s, z + 0.10)
    target = (x + 0.06 * c, y + 0.06 * s, z - 0.06)
    return look_at_camera(eye, target, 55.0, TACO_GRIPPER)


def camera_rng(seed: int, dataset: str, index: int) -> np.random.Generator:
    """Per-episode camera jitter of a recorded dataset, independent of write order."""
    code = {"bridge_orig": 1, "fractal20220817_data": 2, "taco_play": 3, "vlm": 4, "sim": 5}[dataset]
    return np.random.default_rng([seed, code, index])

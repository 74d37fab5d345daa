"""The device mesh of a training run: axes ("data", "fsdp") sized from the config.

Batches are split over both axes; params and optimizer state over "fsdp" only, so "data" is
pure replication (use it across slow links, "fsdp" within fast ones). Example, 8 devices:

>>> make_mesh(data=2, fsdp=-1).shape
OrderedDict([('data', 2), ('fsdp', 4)])
>>> make_mesh(data=-1, fsdp=1).shape
OrderedDict([('data', 8), ('fsdp', 1)])
"""

from __future__ import annotations

import jax
import jax.experimental.mesh_utils  # noqa: F401  (not imported by `import jax`)
import numpy as np
from jax.sharding import Mesh

AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")


def resolve_axis_sizes(data: int, fsdp: int, num_devices: int) -> tuple[int, int]:
    """Fill in the one axis given as -1 with the devices the other leaves.

    >>> resolve_axis_sizes(1, -1, 8), resolve_axis_sizes(-1, 2, 8), resolve_axis_sizes(2, 4, 8)
    ((1, 8), (4, 2), (2, 4))
    """
    if data == -1 and fsdp == -1:
        raise ValueError("mesh: at most one of mesh.data / mesh.fsdp may be -1 (the rest of the devices)")
    for name, size in (("data", data), ("fsdp", fsdp)):
        if size != -1 and size < 1:
            raise ValueError(f"mesh.{name} must be a positive size or -1, got {size}")
    known = data if fsdp == -1 else fsdp
    if data == -1 or fsdp == -1:
        if num_devices % known:
            raise ValueError(f"mesh: {num_devices} devices cannot be split into a {known}-sized axis")
        rest = num_devices // known
        data, fsdp = (rest, fsdp) if data == -1 else (data, rest)
    if data * fsdp != num_devices:
        raise ValueError(f"mesh: data {data} x fsdp {fsdp} = {data * fsdp} but there are {num_devices} devices; "
                         "set one of them to -1 to use the rest")
    return data, fsdp


def make_mesh(data: int = 1, fsdp: int = -1, devices: list | None = None) -> Mesh:
    """A ("data", "fsdp") mesh over `devices` (default: all devices of all processes)."""
    devices = list(jax.devices() if devices is None else devices)
    data, fsdp = resolve_axis_sizes(data, fsdp, len(devices))
    try:
        grid = jax.experimental.mesh_utils.create_device_mesh((data, fsdp), devices=devices)
    except Exception:  # simulated CPU devices have no topology: plain order is as good as any
        grid = np.asarray(devices).reshape(data, fsdp)
    return Mesh(grid, AXES)


def mesh_from_config(mesh_config) -> Mesh:
    return make_mesh(int(mesh_config.data), int(mesh_config.fsdp))

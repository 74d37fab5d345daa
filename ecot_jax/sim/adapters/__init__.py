"""Benchmark envs behind the closed-loop `Env` protocol, chosen by a spec string:
`"tabletop"` (the built-in simulator), `"simpler:<task>"` (`simpler.SimplerEnv`, a SIMPLER
WidowX task) and `"libero:<suite>"` (`libero.LiberoEnv`). The benchmark packages are imported
only when such an env is built; a missing one raises `BenchmarkNotInstalled` naming the install.

>>> make_env("tabletop", render=False).__class__.__name__
'TabletopEnv'
>>> make_env("mujoco:cheetah")
Traceback (most recent call last):
...
ValueError: unknown env spec 'mujoco:cheetah': use 'tabletop', 'simpler:<task>' or 'libero:<suite>'
"""

from __future__ import annotations

from ecot_jax.client.protocols import Env
from ecot_jax.sim.adapters.conversions import BenchmarkNotInstalled

__all__ = ["BenchmarkNotInstalled", "make_env"]


def make_env(spec: str, **kwargs) -> Env:
    """The env `spec` names; `kwargs` go to its constructor (e.g. `image_size`, `max_steps`)."""
    kind, _, name = str(spec).partition(":")
    if kind == "tabletop" and not name:
        from ecot_jax.sim.env import TabletopEnv

        return TabletopEnv(**kwargs)
    if kind == "simpler" and name:
        from ecot_jax.sim.adapters.simpler import SimplerEnv

        return SimplerEnv(name, **kwargs)
    if kind == "libero" and name:
        from ecot_jax.sim.adapters.libero import LiberoEnv

        return LiberoEnv(name, **kwargs)
    raise ValueError(f"unknown env spec {spec!r}: use 'tabletop', 'simpler:<task>' or 'libero:<suite>'")

"""Compatibility name of the robot-side client: it now lives, JAX-free, in `ecot_jax.client.http`
(import it from there on a robot; this module imports nothing else either)."""

from ecot_jax.client.http import PolicyClient, PolicyServerError

__all__ = ["PolicyClient", "PolicyServerError"]

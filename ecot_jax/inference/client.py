"""Compatibility name of the robot-side client: it now lives, JAX-free, in `ecot_jax.client.http`
(import it from there on a robot; importing this module also imports `ecot_jax.inference`)."""

from ecot_jax.client.http import PolicyClient, PolicyServerError

__all__ = ["PolicyClient", "PolicyServerError"]

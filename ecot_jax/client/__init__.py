"""The robot side, with no ML dependencies (numpy and the standard library only): the env and
policy protocols of the closed loop, the wire format, the HTTP client and the runtime loop.
Nothing here may import jax, flax, orbax, tensorflow or transformers (a test enforces it)."""

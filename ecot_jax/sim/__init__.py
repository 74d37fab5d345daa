"""The tabletop world: geometry, cameras, renderer, scripted motion (numpy only; knows nothing of
models or data formats). `ecot_jax.data.synthetic` records it into training formats."""

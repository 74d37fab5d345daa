"""Open X-Embodiment dataset registry (`specs.OXE_DATASETS`) and per-dataset standardisations."""

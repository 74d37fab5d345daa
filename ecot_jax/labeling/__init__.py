"""The ECoT data-labelling pipeline (movement primitives first; more stages to come)."""

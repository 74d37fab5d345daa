"""OpenVLA Hugging Face checkpoint conversion: config.json rules, the key map, safetensors I/O,
import and export. The command line is `python -m ecot_jax.hf`."""

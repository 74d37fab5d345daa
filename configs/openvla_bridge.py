"""The no-reasoning baseline: OpenVLA-style action-only training on Bridge (chain layout "none"),
the `bridge_ecot.py` recipe otherwise.

    python train.py --config=configs/openvla_bridge.py:tiny --workdir=runs/openvla_tiny
"""

from ecot_jax.training import config_defaults


def get_config(variant: str = ""):
    config = config_defaults.bridge_recipe("openvla_bridge")
    config.data.mixture = "bridge"
    config.data.reasoning_json = ""
    config.data.chain_layout = "none"
    config.data.max_tokens = 128  # prompt + 7 action tokens
    return config_defaults.apply_variant(config, variant, tiny_mixture="synthetic_bridge_ecot")

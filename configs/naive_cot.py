"""The paper's "naive CoT" ablation: Bridge-ECoT with only the non-embodied tags (TASK, PLAN,
SUBTASK REASONING, SUBTASK; chain layout "naive"), the `bridge_ecot.py` recipe otherwise.

    python train.py --config=configs/naive_cot.py:tiny --workdir=runs/naive_tiny
"""

from ecot_jax.training import config_defaults


def get_config(variant: str = ""):
    config = config_defaults.bridge_recipe("naive_cot")
    config.data.chain_layout = "naive"
    config.data.max_tokens = 384
    return config_defaults.apply_variant(config, variant, tiny_mixture="synthetic_bridge_ecot")

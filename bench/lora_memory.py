"""Memory of full fine-tuning vs LoRA at a named size, computed from the param shapes (nothing is
allocated, so `7b` runs on a laptop): params, gradients and AdamW state as this project's trainer
holds them (fp32 master params; frozen leaves get no gradient update and no optimizer state).
Activations are not included (they depend on batch, sequence and remat).

    python bench/lora_memory.py --size 7b --rank 32 [--json]
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from ecot_jax.models import lora  # noqa: E402
from ecot_jax.models.configs import get_model_config  # noqa: E402
from ecot_jax.models.vla import VLA  # noqa: E402
from ecot_jax.training import optimizer as optimizer_lib  # noqa: E402
from ecot_jax.training import train_step as step_lib  # noqa: E402


def memory_rows(size: str, rank: int, alpha: float, targets: str) -> list[dict]:
    base = get_model_config(size)
    full_shapes = step_lib.params_shape(VLA(base))
    adapted = lora.with_lora(base, rank=rank, alpha=alpha, targets=targets)
    lora_shapes = step_lib.params_shape(VLA(adapted))
    everything = optimizer_lib.trainable_mask(full_shapes, ())
    frozen_towers = optimizer_lib.trainable_mask(full_shapes, ("dino", "siglip"))
    adapters = lora.adapter_mask(lora_shapes)
    return [
        {"setup": "full fine-tuning (fp32 params, AdamW)", **lora.training_memory(full_shapes, everything)},
        {"setup": "full fine-tuning, towers frozen", **lora.training_memory(full_shapes, frozen_towers)},
        {"setup": f"LoRA r={rank} ({targets}), fp32 base", **lora.training_memory(lora_shapes, adapters)},
        {"setup": f"LoRA r={rank}, bf16 base (arithmetic only)", **lora.training_memory(lora_shapes, adapters, frozen_param_bytes=2)},
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="7b")
    parser.add_argument("--rank", type=int, default=32)
    parser.add_argument("--alpha", type=float, default=16.0)
    parser.add_argument("--targets", default="all-linear")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args()
    rows = memory_rows(args.size, args.rank, args.alpha, args.targets)
    if args.json:
        print(json.dumps({"size": args.size, "rows": rows}))
        return
    print(f"{'setup':48s} {'trainable':>12s} {'params GiB':>10s} {'grads GiB':>10s} {'AdamW GiB':>10s} {'total GiB':>10s}")
    for r in rows:
        print(f"{r['setup']:48s} {r['trainable_params'] / 1e6:11.1f}M {r['params_gib']:10.2f} {r['gradients_gib']:10.2f} "
              f"{r['optimizer_gib']:10.2f} {r['total_gib']:10.2f}")


if __name__ == "__main__":
    main()

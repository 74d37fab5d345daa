"""Forward and forward+backward throughput of our Flax VLA against the PyTorch reference (transformers'
DINOv2-with-registers, SigLIP and Llama with OpenVLA's splice, ecot_jax.testing.hf_fixtures.TorchOpenVLA), both
holding the same random weights, at the `small` size on CPU. Prints samples/s and the ratio
ours / reference from one run.

    python bench/forward.py                                  # defaults: batch 2, 32 tokens, 3 timed steps
    python bench/forward.py --batch 1 --tokens 8 --steps 1   # a quick proof that it runs

Both sides compute in fp32 (the reference's dtype on CPU) over the full sequence (T + 256 patch
slots) and, for the backward, the same scalar loss (mean log-softmax of all logits) with gradients
for every parameter. Ours is jitted (compile time excluded: warm-up steps); torch runs eagerly.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ecot_jax.convert.keymap import params_from_hf_tensors  # noqa: E402
from ecot_jax.models.configs import get_model_config  # noqa: E402
from ecot_jax.models.vla import VLA  # noqa: E402
from ecot_jax.testing.hf_fixtures import TorchOpenVLA, random_hf_tensors, stored_tensors  # noqa: E402


def _timed(step, warmup: int, steps: int) -> float:
    """Seconds per step after `warmup` untimed calls."""
    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - start) / steps


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="small")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--tokens", type=int, default=32)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--remat_policy", default="none", help="ours only (the reference keeps every activation)")
    args = parser.parse_args(argv)

    cfg = get_model_config(args.size).replace(dtype="float32", param_dtype="float32", remat_policy=args.remat_policy)
    tensors = random_hf_tensors(cfg, seed=0)
    params = jax.device_put(params_from_hf_tensors(cfg, tensors))
    reference = TorchOpenVLA(cfg, stored_tensors(tensors, "float32"))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (args.batch, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    tokens = np.concatenate([np.ones((args.batch, 1), np.int64),
                             rng.integers(3, cfg.base_vocab_size, (args.batch, args.tokens - 1))], axis=1)
    tokens_jax, images_jax, tokens_torch = jnp.asarray(tokens, jnp.int32), jnp.asarray(images), torch.from_numpy(tokens)

    model = VLA(cfg)
    forward = jax.jit(lambda p, t, i: model.apply({"params": p}, t, i)[0])
    loss_fn = lambda p, t, i: jnp.mean(jax.nn.log_softmax(model.apply({"params": p}, t, i)[0]))  # noqa: E731
    backward = jax.jit(jax.value_and_grad(loss_fn))

    def ours_forward():
        forward(params, tokens_jax, images_jax).block_until_ready()

    def ours_backward():
        jax.block_until_ready(backward(params, tokens_jax, images_jax))

    def torch_forward():
        with torch.no_grad():
            reference(images, tokens_torch)

    def torch_backward():
        reference.zero_grad(set_to_none=True)
        torch.log_softmax(reference(images, tokens_torch), dim=-1).mean().backward()

    n_params = sum(x.size for x in jax.tree.leaves(params))
    print(f"size {args.size} ({n_params / 1e6:.1f}M params), batch {args.batch}, {args.tokens} tokens + "
          f"{cfg.num_patches} patches, fp32, jax {jax.devices()[0].platform} / torch {torch.get_num_threads()} threads")
    print(f"{'':18s}{'ours (samples/s)':>18s}{'torch (samples/s)':>19s}{'ours / torch':>14s}")
    for name, ours, theirs in (("forward", ours_forward, torch_forward),
                               ("forward+backward", ours_backward, torch_backward)):
        ours_s, torch_s = _timed(ours, args.warmup, args.steps), _timed(theirs, args.warmup, args.steps)
        print(f"{name:18s}{args.batch / ours_s:18.2f}{args.batch / torch_s:19.2f}{torch_s / ours_s:13.2f}x")


if __name__ == "__main__":
    main()

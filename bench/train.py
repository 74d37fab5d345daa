"""Train-step throughput: our jitted JAX step against a PyTorch reference step on CPU.

The reference is transformers' `LlamaForCausalLM` with transformers' DINOv2-with-registers and
SigLIP vision models and a torch projector, at the same `small` size, same batch, AdamW with
the same clip; both in float32 (CPU bf16 is emulated on both sides). Prints examples/s of each,
their ratio, and the MFU of each against a matmul peak measured in the same run:

    python bench/train.py                      # batch 4, 64 text tokens
    python bench/train.py --batch_size 2 --steps 2 --warmup 1   # a quick proof that it runs
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ecot_jax.models import VLA, get_model_config  # noqa: E402
from ecot_jax.text.actions import ActionTokenizer  # noqa: E402
from ecot_jax.training import config_defaults, flops, mesh as mesh_lib, optimizer, sharding  # noqa: E402
from ecot_jax.training import train_step as ts  # noqa: E402
from ecot_jax.testing.random_batches import random_batch  # noqa: E402


def jax_examples_per_s(cfg, batch, steps: int, warmup: int) -> float:
    model = VLA(cfg)
    opt_config = config_defaults.base_config().optimizer
    mesh = mesh_lib.make_mesh(1, 1, jax.devices()[:1])
    pshape = ts.params_shape(model)
    tx, schedule = optimizer.make_optimizer(opt_config, 1000, pshape)
    shardings = ts.state_shardings(ts.state_shape(model, tx, pshape), mesh)
    state = ts.init_state(model, tx, jax.random.key(0), shardings)
    step = ts.make_train_step(model, tx, schedule, mesh, shardings, grad_accum_steps=1, num_datasets=3,
                              action_tokenizer=ActionTokenizer(cfg.base_vocab_size),
                              trainable=optimizer.trainable_mask(pshape, ()))
    device_batch = sharding.global_batch_from_host(batch, mesh)
    for _ in range(warmup):
        state, metrics = step(state, device_batch)
    jax.block_until_ready(metrics)
    start = time.perf_counter()
    for _ in range(steps):
        state, metrics = step(state, device_batch)
    jax.block_until_ready(metrics)
    return len(batch["tokens"]) * steps / (time.perf_counter() - start)


def torch_examples_per_s(cfg, batch, steps: int, warmup: int) -> float:
    import torch
    from transformers import (Dinov2WithRegistersConfig, Dinov2WithRegistersModel, LlamaConfig, LlamaForCausalLM,
                              SiglipVisionConfig, SiglipVisionModel)

    torch.manual_seed(0)
    d, s, llm = cfg.dino, cfg.siglip, cfg.llm
    # Towers built with only the blocks the feature needs (our `run_depth`), features before the final norm.
    dino = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(
        hidden_size=d.width, num_hidden_layers=d.run_depth, num_attention_heads=d.num_heads,
        mlp_ratio=d.mlp_dim // d.width, image_size=d.image_size, patch_size=d.patch_size,
        num_register_tokens=d.num_registers, layer_norm_eps=d.norm_eps, hidden_act="gelu"))
    siglip = SiglipVisionModel(SiglipVisionConfig(
        hidden_size=s.width, intermediate_size=s.mlp_dim, num_hidden_layers=s.run_depth,
        num_attention_heads=s.num_heads, image_size=s.image_size, patch_size=s.patch_size,
        layer_norm_eps=s.norm_eps, hidden_act="gelu"))
    fused = d.width + s.width
    projector = torch.nn.Sequential(torch.nn.Linear(fused, 4 * fused), torch.nn.GELU(),
                                    torch.nn.Linear(4 * fused, llm.width), torch.nn.GELU(),
                                    torch.nn.Linear(llm.width, llm.width))
    lm = LlamaForCausalLM(LlamaConfig(
        vocab_size=llm.vocab_size, hidden_size=llm.width, intermediate_size=llm.mlp_dim,
        num_hidden_layers=llm.depth, num_attention_heads=llm.num_heads, num_key_value_heads=llm.num_kv_heads,
        rms_norm_eps=llm.norm_eps, rope_theta=llm.rope_theta, tie_word_embeddings=False))
    modules = torch.nn.ModuleList([dino, siglip, projector, lm])
    adamw = torch.optim.AdamW(modules.parameters(), lr=2e-5, weight_decay=0.0)

    images = torch.from_numpy(batch["images"]).permute(0, 3, 1, 2).float() / 255.0
    mean_d, std_d = torch.tensor(d.mean)[:, None, None], torch.tensor(d.std)[:, None, None]
    mean_s, std_s = torch.tensor(s.mean)[:, None, None], torch.tensor(s.std)[:, None, None]
    tokens = torch.from_numpy(batch["tokens"]).long()
    text_mask = torch.from_numpy(batch["token_mask"])
    labels = torch.where(torch.from_numpy(batch["loss_mask"]), tokens, torch.full_like(tokens, -100))
    num_patches = cfg.num_patches

    def step():
        patch_d = dino((images - mean_d) / std_d, output_hidden_states=True).hidden_states[-1][:, 1 + d.num_registers:]
        patch_s = siglip(pixel_values=(images - mean_s) / std_s, output_hidden_states=True).hidden_states[-1]
        patches = projector(torch.cat([patch_d, patch_s], dim=-1))
        embeds = lm.get_input_embeddings()(tokens)
        inputs = torch.cat([embeds[:, :1], patches, embeds[:, 1:]], dim=1)
        mask = torch.cat([text_mask[:, :1], torch.ones(len(tokens), num_patches, dtype=torch.bool), text_mask[:, 1:]], 1)
        full_labels = torch.cat([labels[:, :1], torch.full((len(tokens), num_patches), -100), labels[:, 1:]], 1)
        loss = lm(inputs_embeds=inputs, attention_mask=mask.long(), labels=full_labels).loss
        adamw.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(modules.parameters(), 1.0)
        adamw.step()

    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return len(tokens) * steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="small")
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument("--text_len", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    args = parser.parse_args()

    cfg = get_model_config(args.model).replace(dtype="float32", remat_policy="none")
    batch = random_batch(np.random.default_rng(0), batch_size=args.batch_size,
                         text_len=args.text_len, vocab_size=cfg.base_vocab_size, image_size=cfg.image_size)
    peak = flops.measure_matmul_tflops(size=1024, dtype=jnp.float32)
    flops_per_example = flops.train_flops_per_example(cfg, args.text_len, frozen_towers=False)
    ours = jax_examples_per_s(cfg, batch, args.steps, args.warmup)
    reference = torch_examples_per_s(cfg, batch, args.steps, args.warmup)
    print(f"model {args.model}, batch {args.batch_size} x {args.text_len} text tokens + {cfg.num_patches} patches, float32, "
          f"{jax.devices()[0].device_kind}")
    print(f"matmul peak (measured, jax f32 1024^2): {peak:.3f} TFLOP/s; model FLOPs/example {flops_per_example / 1e9:.1f} G")
    for name, rate in (("ecot-jax", ours), ("torch reference", reference)):
        print(f"{name:16s} {rate:8.3f} examples/s   MFU {flops_per_example * rate / (peak * 1e12):6.1%}")
    print(f"ratio ecot-jax / torch: {ours / reference:.2f}x")


if __name__ == "__main__":
    main()

"""Decode speed of our KV-cache sampler against transformers' `LlamaForCausalLM.generate`, and the
speed-ups of the freeze and async reasoning-reuse modes over every-step, all from one run (CPU).

    python bench/decode.py [--size small] [--new_tokens 64] [--prompt_tokens 32] [--reuse_steps 10]

1. Same random weights in both (ours -> Hugging Face layout through `ecot_jax.convert.keymap`),
   greedy, KV cache, float32, torch threads = XLA's CPU threads. The LM head column of EOS is
   zeroed in both so neither stops early (logit 0 is never the argmax of a 32k vocabulary); the
   greedy tokens are compared too. Text prompts are text-only batches on both sides (our sampler
   then runs no towers and keeps no patch slots).
   - decode tokens/s: the per-token loop alone: ours (N - 1) / the sampler's own decode time,
     transformers (N - 1) / (t(N tokens) - t(1 token)), the difference paired within a repeat;
   - every figure is the median of `--repeats` interleaved runs, after a warm-up of both;
   - ECoT steps/s: one answer of N tokens after an image prompt (ours: towers + LLM with the
     P patch tokens; transformers: the LLM on a text prompt of the same length T + P).
2. Reuse modes: a model (tiny towers, 384-wide 4-layer LLM) memorised on two ECoT chains
   (`demo_checkpoint`), `--reuse_steps` policy steps per mode after warm-up; speed-up = steps/s
   of the mode / steps/s of every-step. On a CPU shared by both threads async cannot gain much.
Prints a table and one JSON line; nothing is asserted (see tests/ for correctness).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def xla_cpu_threads() -> int:
    """Threads XLA's CPU client computes with: one per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


import jax  # noqa: E402
import numpy as np  # noqa: E402


def hf_llama_from_params(cfg, params):
    """transformers `LlamaForCausalLM` holding exactly our `params["llm"]`."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    from ecot_jax.convert.hf_config import LLM_PREFIX
    from ecot_jax.convert.keymap import tensor_specs, to_torch_layout

    state = {}
    for key, spec in tensor_specs(cfg).items():
        if not key.startswith(LLM_PREFIX):
            continue
        leaf = params
        for name in spec.path:
            leaf = leaf[name]
        leaf = np.asarray(leaf if spec.layer is None else leaf[spec.layer], np.float32)
        state[key[len("language_model."):]] = torch.from_numpy(np.ascontiguousarray(to_torch_layout(leaf, spec.layout)))
    llm = cfg.llm
    config = LlamaConfig(vocab_size=llm.vocab_size, hidden_size=llm.width, intermediate_size=llm.mlp_dim,
                         num_hidden_layers=llm.depth, num_attention_heads=llm.num_heads,
                         num_key_value_heads=llm.num_kv_heads, rms_norm_eps=llm.norm_eps, rope_theta=llm.rope_theta,
                         tie_word_embeddings=False, bos_token_id=cfg.bos_token_id, eos_token_id=cfg.eos_token_id,
                         pad_token_id=cfg.pad_token_id)
    model = LlamaForCausalLM(config).eval()
    model.load_state_dict(state, strict=True)
    return model


def bench_sampler(size: str, prompt_tokens: int, new_tokens: int, repeats: int) -> dict:
    import torch

    # Same intra-op threads on both sides. torch's default (one per physical core) usually equals
    # XLA's already; only then is it left alone: pinning it explicitly (torch.set_num_threads or
    # OMP_NUM_THREADS, even to the same 2) made transformers ~25x slower in runs interleaved with
    # XLA's on the shared 2-core machine, a contention between the two runtimes' worker threads.
    if torch.get_num_threads() != xla_cpu_threads():
        torch.set_num_threads(xla_cpu_threads())

    from ecot_jax.testing.random_checkpoint import random_params
    from ecot_jax.inference.sampler import Sampler
    from ecot_jax.models.configs import get_model_config
    from ecot_jax.models.vla import VLA

    cfg = get_model_config(size).replace(dtype="float32", remat_policy="none")
    params = random_params(cfg, seed=0)
    head = np.array(params["llm"]["lm_head"]["kernel"])
    head[:, cfg.eos_token_id] = 0.0  # never stop early (see module doc)
    params["llm"]["lm_head"]["kernel"] = head
    rng = np.random.default_rng(0)
    prompt = [cfg.bos_token_id] + rng.integers(3, cfg.base_vocab_size, prompt_tokens - 1).tolist()
    image = rng.integers(0, 256, (1, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    sampler = Sampler(VLA(cfg), jax.device_put(params), max_new_tokens=new_tokens)
    hf = hf_llama_from_params(cfg, params)

    def ours(n, has_image):
        return sampler([prompt], image, np.array([has_image]), max_new_tokens=n)

    def theirs(ids, n):
        with torch.no_grad():
            return hf.generate(ids, max_new_tokens=n, min_new_tokens=n, do_sample=False, use_cache=True,
                               attention_mask=torch.ones_like(ids))

    text_ids = torch.tensor([prompt])
    long_prompt = [cfg.bos_token_id] + rng.integers(3, cfg.base_vocab_size, prompt_tokens + cfg.num_patches - 1).tolist()
    long_ids = torch.tensor([long_prompt])
    for n in (1, new_tokens):  # compile / warm up
        ours(n, False), ours(n, True), theirs(text_ids, n), theirs(long_ids, n)
    ours_tokens = ours(new_tokens, False).row(0)
    theirs_tokens = theirs(text_ids, new_tokens)[0, len(prompt):].tolist()
    # Interleaved repeats, medians: drift in a shared machine's load hits both sides alike.
    cases = {
        "ours_1": lambda: ours(1, False), "ours_n": lambda: ours(new_tokens, False),
        "ours_step": lambda: ours(new_tokens, True),
        "theirs_1": lambda: theirs(text_ids, 1), "theirs_n": lambda: theirs(text_ids, new_tokens),
        "theirs_step": lambda: theirs(long_ids, new_tokens),
    }
    times = {name: [] for name in cases}
    decode_times = []
    for _ in range(repeats):
        for name, case in cases.items():
            start = time.perf_counter()
            result = case()
            times[name].append(time.perf_counter() - start)
            if name == "ours_n":
                decode_times.append(result.decode_s)  # our sampler times its decode loop itself
    best = {name: float(np.median(values)) for name, values in times.items()}
    t_ours = {1: best["ours_1"], new_tokens: best["ours_n"]}
    t_theirs = {1: best["theirs_1"], new_tokens: best["theirs_n"]}
    step_ours, step_theirs = best["ours_step"], best["theirs_step"]
    decode_s_ours = float(np.median(decode_times))
    decode_ours = (new_tokens - 1) / decode_s_ours
    # Paired per repeat (same load), then the median; nan where the prompt-only run was not faster
    # (tiny models: the difference drowns in noise).
    theirs_decode_s = float(np.median(np.subtract(times["theirs_n"], times["theirs_1"])))
    decode_theirs = (new_tokens - 1) / theirs_decode_s if theirs_decode_s > 0 else float("nan")
    return {
        "size": size, "prompt_tokens": prompt_tokens, "new_tokens": new_tokens, "patches": cfg.num_patches,
        "greedy_tokens_identical": ours_tokens == theirs_tokens,
        "first_mismatch": next((i for i, (a, b) in enumerate(zip(ours_tokens, theirs_tokens)) if a != b), None),
        "decode_tokens_per_s": {"ours": decode_ours, "transformers": decode_theirs, "ratio": decode_ours / decode_theirs},
        "end_to_end_tokens_per_s": {"ours": new_tokens / t_ours[new_tokens], "transformers": new_tokens / t_theirs[new_tokens],
                                    "ratio": t_theirs[new_tokens] / t_ours[new_tokens]},
        "ecot_steps_per_s": {"ours": 1 / step_ours, "transformers_llm_only": 1 / step_theirs,
                             "ratio": step_theirs / step_ours},
        "torch_threads": torch.get_num_threads(), "xla_threads": xla_cpu_threads(), "repeats": repeats,
    }


def bench_reuse(steps: int, freeze_every: int) -> dict:
    from ecot_jax.inference.policy import ECoTPolicy
    from ecot_jax.testing.random_checkpoint import demo_checkpoint
    from ecot_jax.inference.reuse import Async, EveryStep, Freeze
    from ecot_jax.models.configs import LlamaConfig

    # A wider LLM than the tests' demo model, so the per-token loop (what reuse saves) dominates.
    llm = LlamaConfig(vocab_size=1088, width=384, depth=4, num_heads=6, num_kv_heads=6, mlp_dim=1024)
    directory, examples = demo_checkpoint(llm=llm, steps=150, learning_rate=2e-3)
    base = ECoTPolicy.from_checkpoint(directory, unnorm_key="bridge_orig", max_new_tokens=160)
    example = examples[0]
    results = {}
    for name, mode in (("every_step", EveryStep()), ("freeze", Freeze(freeze_every)), ("async", Async())):
        policy = base.with_options(reuse=mode)
        try:
            for _ in range(2):  # compile every prompt bucket the mode uses
                policy.step(example.image, example.instruction)
            if isinstance(mode, Async):
                policy.background.wait_for_new(1, timeout_s=600)
            policy.step(example.image, example.instruction)
            policy.reset()
            if isinstance(mode, Async):
                policy.step(example.image, example.instruction)  # first full chain, outside the timing
                policy.background.wait_for_new(1, timeout_s=600)
            sources, tokens = [], []
            start = time.perf_counter()
            for _ in range(steps):
                out = policy.step(example.image, example.instruction)
                sources.append(out.source)
                tokens.append(out.timings["tokens"])
            elapsed = time.perf_counter() - start
            background = policy.background.chains_generated if policy.background else 0
        finally:
            policy.close()
        results[name] = {"steps_per_s": steps / elapsed, "chain_matches_memorised": out.chain_text == example.chain, "tokens_per_step": float(np.mean(tokens)),
                         "sources": {s: sources.count(s) for s in sorted(set(sources))},
                         "background_chains": background}
    for name in ("freeze", "async"):
        results[name]["speedup_over_every_step"] = results[name]["steps_per_s"] / results["every_step"]["steps_per_s"]
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="small", choices=("tiny", "small"))
    parser.add_argument("--prompt_tokens", type=int, default=32)
    parser.add_argument("--new_tokens", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--reuse_steps", type=int, default=10)
    parser.add_argument("--freeze_every", type=int, default=5)
    args = parser.parse_args(argv)

    sampler = bench_sampler(args.size, args.prompt_tokens, args.new_tokens, args.repeats)
    reuse = bench_reuse(args.reuse_steps, args.freeze_every)
    d, e, s = sampler["decode_tokens_per_s"], sampler["end_to_end_tokens_per_s"], sampler["ecot_steps_per_s"]
    print(f"model {args.size}, prompt {args.prompt_tokens} tokens (+{sampler['patches']} patches), "
          f"{args.new_tokens} new tokens, greedy, float32, CPU ({jax.devices()[0].platform}, "
          f"{sampler['xla_threads']} XLA / {sampler['torch_threads']} torch threads, median of {args.repeats})")
    print(f"  greedy tokens identical to transformers: {sampler['greedy_tokens_identical']}")
    print(f"  decode tokens/s      ours {d['ours']:9.1f}   transformers {d['transformers']:9.1f}   ratio {d['ratio']:.2f}x")
    print(f"  end-to-end tokens/s  ours {e['ours']:9.1f}   transformers {e['transformers']:9.1f}   ratio {e['ratio']:.2f}x")
    print(f"  ECoT steps/s         ours {s['ours']:9.2f}   transformers {s['transformers_llm_only']:9.2f}   "
          f"ratio {s['ratio']:.2f}x (theirs: LLM only)")
    print("reasoning reuse (memorised demo model):")
    for name, r in reuse.items():
        extra = f"   speed-up {r['speedup_over_every_step']:.2f}x" if "speedup_over_every_step" in r else ""
        print(f"  {name:10s} steps/s {r['steps_per_s']:7.2f}   tokens/step {r['tokens_per_step']:6.1f}{extra}")
    print(json.dumps({"sampler": sampler, "reuse": reuse}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

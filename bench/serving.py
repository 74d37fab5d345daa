"""Policy steps/s at batch 1, 8 and 32: the in-process batched generator, and concurrent HTTP
clients of a policy server running in its own process (the server batches them).

    python bench/serving.py [--checkpoint DIR] [--sizes 1,8,32] [--repeats 3] [--max_new_tokens 160] [--json]
    python bench/serving.py --checkpoint runs/recipe_ecot --sim_frames --only in_process --max_new_tokens 1024 --json

Without `--checkpoint` the memorised demo checkpoint (`ecot_jax.testing.random_checkpoint
.demo_checkpoint`: the small model, 56 px images) is built in a subprocess. Rows are ragged and
mixed: instructions of different lengths, half the rows generating a full chain from `TASK:` and
half only the low-level part after a frozen high-level prefix (as `--reuse freeze` does), so
chain lengths differ within a batch.

1. in-process: `ChainGenerator.generate` (a subprocess of its own) serving the same 32 rows (the
   largest size) B at a time; steps/s = 32 / the wall time of all calls (tokenising, towers,
   decode, parsing), after one untimed warm-up pass per size; median and range over `--repeats`.
2. HTTP: `python -m ecot_jax.inference.server --reuse freeze --freeze_every 2` in its own process;
   B client threads (this process, JAX-free), each its own session, each stepping in a loop;
   steps/s = steps answered / wall time of a round of `--http_steps` steps per client, after
   warm-up batches of every padded size; median and range over `--repeats` rounds.
Prints a table, or one JSON object with `--json`; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

INSTRUCTIONS = ("put the cup in the bowl", "open the drawer",
                "pick up the small red block and put it in the blue bowl on the left",
                "move the cup", "put the green ball into the bowl that is nearest to the plate",
                "open the top drawer of the cabinet slowly")


def observations(count: int, image_size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (count, image_size, image_size, 3), dtype=np.uint8)
    return images, [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(count)]


def sim_observations(count: int, suite: str = "in_distribution"):
    """`count` real simulator observations: the first frame (main camera, 256x256) and instruction
    of tabletop episodes at seeds 0.. of `suite` (different tasks: ragged prompts, mixed chains)."""
    from ecot_jax.sim.env import TabletopEnv
    from ecot_jax.sim.tasks import suite_task

    env = TabletopEnv(view="train")
    frames = [env.reset(seed, suite_task(suite, seed)) for seed in range(count)]
    return np.stack([f.image_0 for f in frames]), [f.instruction for f in frames]


def summary(values: list[float]) -> dict:
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "n": len(values)}


# -- 1. the in-process batched generator (runs in a subprocess) ----------------------------------
def run_in_process(args) -> dict:
    from ecot_jax.inference.generation import high_level_prefix
    from ecot_jax.inference.policy import ECoTPolicy

    # "auto" (float32 on CPU), as the server and the evals run: not a bf16 checkpoint's own dtype.
    policy = ECoTPolicy.from_checkpoint(args.checkpoint, max_new_tokens=args.max_new_tokens, unnorm_key=args.unnorm_key,
                                        dtype="auto")
    generator = policy.generator
    rows = max(args.sizes)
    images, instructions = sim_observations(rows) if args.sim_frames else observations(rows, generator.image_size)
    # Frozen prefixes: the high-level part of a full chain the model wrote.
    full = generator.generate(images[:1], instructions[:1], [generator.full_prefix])
    frozen = high_level_prefix(full[0].chain_text) or generator.full_prefix
    prefixes = [generator.full_prefix if i % 2 == 0 else frozen for i in range(rows)]
    out = {}
    for size in args.sizes:
        # The same `rows` observations at every size, served `size` at a time, so every size does
        # the same work (prompt lengths and chain lengths included).
        chunks = [slice(start, start + size) for start in range(0, rows, size)]

        def serve_all():
            generations, prefill_s, decode_s = [], 0.0, 0.0
            for chunk in chunks:
                generations += generator.generate(images[chunk], instructions[chunk], prefixes[chunk])
                prefill_s += generator.last_sample.prefill_s
                decode_s += generator.last_sample.decode_s
            return generations, prefill_s, decode_s

        serve_all()  # warm-up: compiles every prompt bucket at this size
        rates, prefills, decodes = [], [], []
        for _ in range(args.repeats):
            began = time.perf_counter()
            generations, prefill_s, decode_s = serve_all()
            rates.append(rows / (time.perf_counter() - began))
            prefills.append(prefill_s / len(chunks))
            decodes.append(decode_s / len(chunks))
        tokens = [g.num_tokens for g in generations]
        out[str(size)] = dict(summary(rates), rows=rows, calls=len(chunks),
                              prefill_s_per_call=statistics.median(prefills),
                              decode_s_per_call=statistics.median(decodes),
                              tokens_per_row={"mean": float(np.mean(tokens)), "min": min(tokens), "max": max(tokens)})
    return out


# -- 2. concurrent HTTP clients of a server process ----------------------------------------------
def run_http(args) -> dict:
    from ecot_jax.client.http import PolicyClient
    from ecot_jax.testing.server_process import ServerProcess

    flags = ["--reuse", "freeze", "--freeze_every", "2", "--max_batch", str(max(args.sizes)),
             "--batch_window_ms", str(args.window_ms), "--max_new_tokens", str(args.max_new_tokens)]
    if args.unnorm_key:
        flags += ["--unnorm_key", args.unnorm_key]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
    with ServerProcess(args.checkpoint, *flags, env=env) as server:
        client = PolicyClient(server.url, encoding="raw")
        size = client.health()
        images, instructions = observations(max(args.sizes), args.image_size)
        # Warm-up: every padded batch size, a full then a frozen step (compiles both prompt buckets).
        warm = 1
        while warm <= max(args.sizes):
            sessions = [f"warm-{warm}-{i}" for i in range(warm)]
            for _ in range(2):
                client.act_batch(list(images[:warm]), instructions[:warm], sessions)
            warm *= 2
        out = {}
        for clients in args.sizes:
            rates, batch_sizes = [], []
            for repeat in range(args.repeats + 1):  # the first round is a warm-up
                errors, served = [], []

                def loop(index):
                    one = PolicyClient(server.url, encoding="raw", session=f"c{clients}-{repeat}-{index}")
                    try:
                        for step in range(args.http_steps):
                            reply = one.act(images[index], instructions[index])
                            served.append(reply["batch_size"])
                    except Exception as error:  # reported below
                        errors.append(error)

                threads = [threading.Thread(target=loop, args=(i,)) for i in range(clients)]
                began = time.perf_counter()
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join()
                elapsed = time.perf_counter() - began
                if errors:
                    raise RuntimeError(f"{len(errors)} client errors, first: {errors[0]}")
                if repeat:
                    rates.append(len(served) / elapsed)
                    batch_sizes.extend(served)
            out[str(clients)] = dict(summary(rates), mean_padded_batch=float(np.mean(batch_sizes)))
            print(f"http {clients} clients: {json.dumps(out[str(clients)])}", file=sys.stderr, flush=True)
        out["server"] = size
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--unnorm_key", default="bridge_orig")
    parser.add_argument("--sizes", default="1,8,32")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--http_steps", type=int, default=3, help="steps per client per timed round")
    parser.add_argument("--max_new_tokens", type=int, default=160)
    parser.add_argument("--window_ms", type=float, default=5.0)
    parser.add_argument("--image_size", type=int, default=56, help="client frame size (the demo model's own)")
    parser.add_argument("--only", choices=("in_process", "http"), default=None)
    parser.add_argument("--sim_frames", action="store_true",
                        help="in-process rows from the tabletop simulator (a checkpoint trained on it) instead of noise")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--_phase", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.sizes = [int(n) for n in args.sizes.split(",")]
    if args._phase == "checkpoint":
        from ecot_jax.testing.random_checkpoint import demo_checkpoint

        print(demo_checkpoint()[0])
        return 0
    if args._phase == "in_process":
        print(json.dumps(run_in_process(args)))
        return 0
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])),
               JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    me = [sys.executable, os.path.abspath(__file__)]
    if args.checkpoint is None:
        made = subprocess.run(me + ["--_phase", "checkpoint"], capture_output=True, text=True, env=env, check=True)
        args.checkpoint = made.stdout.strip().splitlines()[-1]
    result = {"checkpoint": args.checkpoint, "max_new_tokens": args.max_new_tokens, "repeats": args.repeats,
              "window_ms": args.window_ms, "cpus": os.cpu_count(), "load_average": os.getloadavg()}
    if args.only in (None, "in_process"):
        flags = ["--checkpoint", args.checkpoint, "--sizes", ",".join(map(str, args.sizes)), "--repeats",
                 str(args.repeats), "--max_new_tokens", str(args.max_new_tokens), "--unnorm_key", args.unnorm_key]
        flags += ["--sim_frames"] if args.sim_frames else []
        done = subprocess.run(me + ["--_phase", "in_process", *flags], capture_output=True, text=True, env=env)
        if done.returncode:
            sys.stderr.write(done.stderr[-3000:])
            return done.returncode
        result["in_process_steps_per_s"] = json.loads(done.stdout.strip().splitlines()[-1])
        print(f"in-process: {json.dumps(result['in_process_steps_per_s'])}", file=sys.stderr, flush=True)
    if args.only in (None, "http"):
        result["http_steps_per_s"] = run_http(args)
    for key in ("in_process_steps_per_s", "http_steps_per_s"):
        if key in result and "1" in result[key] and "8" in result[key]:
            result[key.replace("steps_per_s", "batch8_over_batch1")] = \
                result[key]["8"]["median"] / result[key]["1"]["median"]
    result["load_average_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(result))
        return 0
    for key, title in (("in_process_steps_per_s", "in-process generator"), ("http_steps_per_s", "HTTP clients")):
        if key not in result:
            continue
        print(f"{title}: policy steps/s (median [min, max] of {args.repeats})")
        for size in args.sizes:
            row = result[key][str(size)]
            print(f"  batch {size:>3}: {row['median']:8.2f}  [{row['min']:.2f}, {row['max']:.2f}]")
    print(json.dumps({k: v for k, v in result.items() if "over" in k or k.startswith("load")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`python -m ecot_jax.synthetic --out DIR [--episodes N] [--vlm_rows R] [--seed S]
[--size small|medium] [--action_noise K]`
`python -m ecot_jax.synthetic --dagger=CHECKPOINT --episodes N --out DIR [--seed S] [--max_steps M]`

Generates the synthetic world at DIR (atomically; an existing complete world is kept). With
`--action_noise K` the world also holds `bridge_noisy`, recovery data recorded while the env
executes the expert's action plus noise of K x its full step, labelled with its clean actions
(mixture `synthetic_bridge_ecot_noisy` trains on both).

With `--dagger=CHECKPOINT` the complete world at DIR gets a DAgger round instead: the checkpoint's
policy drives N episodes of training tasks (round seed S, each stopped at M steps if given), the
scripted expert labels every visited state, and they are written as `bridge_dagger` (mixture
`synthetic_bridge_ecot_dagger`); the manifest records the checkpoint, its step and fingerprint.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from ecot_jax import quiet

if __name__ == "__main__":
    quiet.configure(quiet.verbose_requested(sys.argv))  # before transformers and TensorFlow load

from ecot_jax.synthetic import ensure_synthetic, read_manifest
from ecot_jax.synthetic.layout import SIZES, resolve_size


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ecot_jax.synthetic", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="root folder of the world (created)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="Bridge episodes (the other two robot datasets get a third each)")
    parser.add_argument("--vlm_rows", type=int, default=None,
                        help="vision-language rows (default: the size's own)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", choices=sorted(SIZES), default="small")
    parser.add_argument("--action_noise", type=float, default=None,
                        help="noise std in the expert's full steps for the bridge_noisy recovery data (default 0: none)")
    parser.add_argument("--dagger", default=None, metavar="CHECKPOINT",
                        help="add a DAgger round to the world at --out, driven by this checkpoint's policy")
    parser.add_argument("--max_steps", type=int, default=None, help="DAgger: stop each episode after this many steps")
    parser.add_argument("--batch", type=int, default=8, help="DAgger: env slots acting in one policy call")
    parser.add_argument("--verbose", action="store_true", help=quiet.VERBOSE_HELP)
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"--episodes must be >= 1; got {args.episodes}")
    if args.vlm_rows is not None and args.vlm_rows < 1:
        parser.error(f"--vlm_rows must be >= 1; got {args.vlm_rows}")
    if args.action_noise is not None and not args.action_noise >= 0:
        parser.error(f"--action_noise must be >= 0; got {args.action_noise}")
    if args.dagger is not None:
        return _dagger(parser, args)
    if args.max_steps is not None:
        parser.error("--max_steps is a --dagger option")
    size = args.size if args.episodes is None and args.vlm_rows is None else \
        resolve_size(args.size, args.episodes, vlm_rows=args.vlm_rows)
    start = time.time()
    ensure_synthetic(args.out, seed=args.seed, size=size, action_noise=args.action_noise, progress=True)
    manifest = read_manifest(args.out)
    print(f"synthetic world at {args.out} ({time.time() - start:.1f}s):")
    print(json.dumps({"seed": manifest["seed"], "sizes": manifest["sizes"], "options": manifest.get("options"),
                      "datasets": manifest["datasets"]}, indent=1))
    return 0


def _dagger(parser, args) -> int:
    from ecot_jax.synthetic.dagger import add_dagger_round, checkpoint_policy_factory

    if args.episodes is None:
        parser.error("--dagger needs --episodes N (the round's episodes)")
    if args.action_noise is not None:
        parser.error("--action_noise is an option of a new world, not of a DAgger round")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error(f"--max_steps must be >= 1; got {args.max_steps}")
    read_manifest(args.out)       # a complete world first (the error says how to make one)
    start = time.time()
    make_policy, source = checkpoint_policy_factory(args.dagger)
    manifest = add_dagger_round(args.out, make_policy, episodes=args.episodes, seed=args.seed, source=source,
                                batch=args.batch, max_steps=args.max_steps)
    print(f"DAgger round written to {args.out} ({time.time() - start:.1f}s):")
    print(json.dumps(manifest["datasets"]["bridge_dagger"], indent=1))
    return 0


if __name__ == "__main__":
    from ecot_jax import error_boundary

    sys.exit(error_boundary.run(lambda argv: main(argv[1:]), prog="python -m ecot_jax.synthetic"))

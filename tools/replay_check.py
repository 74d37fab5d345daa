"""Can a checkpoint act out the episodes it was trained on? The closed loop on a synthetic world's
own recorded training episodes: each runs from the seed and task it was recorded with, so a policy
that answers its training labels exactly replays the expert's trajectory step for step (the env is
deterministic and its frames are the recorded frames, `tests/test_sim_env.py`) and succeeds.

It separates the two ways a trained policy fails in the closed loop: where it succeeds here and
fails on new scenes (`eval.py --closed_loop`), it has learned its data and does not generalise;
where it fails here too, with a low training loss, something between training and acting differs.

    python tools/replay_check.py --checkpoint runs/replay --data_root data/replay_world --episodes 8 \\
        --out runs/replay/replay_check
    python tools/replay_check.py ... --json      # the closed-loop report as JSON

Writes what `eval.py --closed_loop` writes (closed_loop.json, GIFs, index.html) into --out, with
one suite, `training_episodes`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SUITE = "training_episodes"


def training_episode_specs(data_root: str, episodes: int) -> list:
    """The first `episodes` episodes of the world's bridge_orig train split, as closed-loop specs.

    Each spec's seed and task are the ones the episode was recorded with (the world's manifest
    re-derives them: `synthetic.generate.bridge_episode_table`), in the order of the TFDS files.
    """
    from ecot_jax.sim.adapters.worlds import EpisodeSpec
    from ecot_jax.synthetic import read_manifest
    from ecot_jax.synthetic.generate import bridge_episode_table

    manifest = read_manifest(data_root)
    train = int(manifest["datasets"]["bridge_orig"]["splits"]["train"])
    if not 1 <= episodes <= train:
        raise ValueError(f"--episodes={episodes}: the world in {data_root} has {train} bridge_orig training episodes; "
                         f"choose 1..{train}")
    table = bridge_episode_table(manifest)   # in file order: the train split first
    recorded = [episode for episode, _ in list(table.values())[:episodes]]
    return [EpisodeSpec(SUITE, episode.view, episode.seed, episode.task) for episode in recorded]


def recorded_world(specs: list):
    """The tabletop world with one suite: `specs` (whatever number of episodes is asked, these)."""
    from ecot_jax.sim.adapters.worlds import World, tabletop_world

    tabletop = tabletop_world()
    by_view = {}
    for spec in specs:
        by_view.setdefault(spec.view, []).append(spec)

    def world_specs(suite, view, episodes, first_seed):
        return by_view.get(view, [])[first_seed:first_seed + episodes]

    return World(tabletop.name, (SUITE,), world_specs, tabletop.make_env, tabletop.make_expert)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a training run's --workdir, or 'expert'")
    parser.add_argument("--data_root", required=True, help="the synthetic world the checkpoint trained on")
    parser.add_argument("--episodes", type=int, default=8, help="the first N training episodes")
    parser.add_argument("--out", required=True)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    from ecot_jax.eval.closed_loop.evaluate import ClosedLoopSettings, run_closed_loop_eval

    specs = training_episode_specs(args.data_root, args.episodes)
    expert = args.checkpoint == "expert"
    settings = ClosedLoopSettings(checkpoint=None if expert else args.checkpoint, policy="expert" if expert else "checkpoint",
                                  suites=(SUITE,), episodes=len(specs), out=args.out, view="train", batch=args.batch,
                                  step=args.step, progress=not args.json)
    if any(spec.view != "train" for spec in specs):
        raise ValueError(f"{args.data_root}: bridge_orig episodes recorded at a view other than 'train'")
    report = run_closed_loop_eval(settings, world=recorded_world(specs))
    if args.json:
        print(json.dumps(report["suites"][SUITE]["train"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

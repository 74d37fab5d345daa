"""Does a policy know which way to move? On a world's own recorded training episodes (the expert
driving, so every frame is a training frame, as in `tools/replay_check.py`), the probability the
policy's action tokens put, teacher-forced, on moving each axis the label's way and the other way,
for each phase of the expert's plan, with each frame's own image and with another frame's.

A closed loop counts only successes, and action-token accuracy counts only the argmax; a policy that
has started to see where its target is shows it here first: more probability on the label's way
than on the other, with its own image only. A policy that moves at random has the two equal.

    python tools/action_direction.py --checkpoint runs/base_mini --step 4000 --data_root data/base_world
    python tools/action_direction.py ... --episodes 16 --json

Only frames whose label moves on an axis count for that axis. For a reasoning checkpoint each
frame's true chain (`synthetic.oracle_reasoning.true_chain`) is teacher-forced before the action,
as training shows it. Writes nothing; `--json` prints the summary as one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

# This checkout's package first (a worktree at another commit must not act with the installed one).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

AXES = ("x", "y", "z")
# The phases whose x and y labels steer towards an object: the approach to the target and the
# carry to the container ("navigation" in the summary).
STEERING_PHASES = ("approach", "carry")


@dataclasses.dataclass(frozen=True)
class RecordedFrame:
    image: np.ndarray          # uint8[H, W, 3], the live frame (the training frame before its JPEG)
    instruction: str
    chain: str                 # the true chain ("" for a checkpoint without reasoning)
    label: np.ndarray          # f64[7], the expert's action in world units
    phase: str


def recorded_frames(specs: list, *, chain_layout: str = "none") -> list[RecordedFrame]:
    """The frames training reads of each recorded episode of `specs` (`replay_check.
    training_episode_specs`, driven by `replay_check.expert_driven`), with the true chain for
    `chain_layout`."""
    from replay_check import expert_driven

    from ecot_jax.synthetic.oracle_reasoning import true_chain

    frames = []
    for _, env, expert, observation, label, phase in expert_driven(specs):
        chain = "" if chain_layout == "none" else true_chain(env, expert, layout=chain_layout)
        frames.append(RecordedFrame(observation.image_0, observation.instruction, chain,
                                    np.asarray(label, np.float64), phase))
    return frames


def way_mass(probabilities: np.ndarray, bin_values: np.ndarray, zero: float, label_values: np.ndarray):
    """(toward, away): f[N] each, the probability on the bins that move the label's way (the
    same side of the zero action's bin as the label's bin) and on those that move the other way,
    for one axis. `probabilities: f[N, n_bins]`, `bin_values: f[n_bins]` (each bin's decoded
    value), `label_values: f[N]` (the label's decoded value), `zero`: the zero action's decoded
    value. Rows whose label does not move have no "way": both are NaN.

    >>> p = np.array([[0.1, 0.2, 0.7], [0.5, 0.5, 0.0], [0.2, 0.6, 0.2]])   # bins -1, 0, +1
    >>> toward, away = way_mass(p, np.array([-1.0, 0.0, 1.0]), 0.0, np.array([1.0, -1.0, 0.0]))
    >>> toward.round(2).tolist()[:2], away.round(2).tolist()[:2], bool(np.isnan(toward[2]))
    ([0.7, 0.5], [0.1, 0.0], True)
    """
    side = np.sign(np.asarray(bin_values) - zero)                      # [n_bins]
    wanted = np.sign(np.asarray(label_values) - zero)[:, None]         # [N, 1]
    toward = np.where(side[None] == wanted, probabilities, 0.0).sum(-1)
    away = np.where(side[None] == -wanted, probabilities, 0.0).sum(-1)
    moving = wanted[:, 0] != 0
    return np.where(moving, toward, np.nan), np.where(moving, away, np.nan)


def summarise(phases: np.ndarray, toward: dict, away: dict) -> dict:
    """`toward` / `away`: {"own" | "other": f[N, 3]} (NaN where the label does not move) ->
    {"per_phase": {phase: {axis: {"frames", "toward", "away", "toward_other_image",
    "away_other_image"}}}, "steering": {"frames", "margin", "margin_other_image"}}, where a margin
    is the mean of toward - away over the x and y labels of the steering phases.

    >>> nan = np.nan
    >>> t = {"own": np.array([[0.6, nan, 0.5]]), "other": np.array([[0.3, nan, 0.5]])}
    >>> a = {"own": np.array([[0.2, nan, 0.1]]), "other": np.array([[0.3, nan, 0.2]])}
    >>> s = summarise(np.array(["approach"]), t, a)
    >>> s["steering"], s["per_phase"]["approach"]["x"]["toward"], "y" in s["per_phase"]["approach"]
    ({'frames': 1, 'margin': 0.4, 'margin_other_image': 0.0}, 0.6, False)
    """
    per_phase = {}
    for phase in dict.fromkeys(phases.tolist()):
        rows = phases == phase
        cells = {}
        for k, axis in enumerate(AXES):
            moving = rows & ~np.isnan(toward["own"][:, k])
            if moving.any():
                cells[axis] = {"frames": int(moving.sum()),
                               **{f"{name}{suffix}": round(float(values[which][moving, k].mean()), 4)
                                  for name, values in (("toward", toward), ("away", away))
                                  for which, suffix in (("own", ""), ("other", "_other_image"))}}
        per_phase[phase] = cells
    steering = np.isin(phases, STEERING_PHASES)[:, None] & ~np.isnan(toward["own"][:, :2])
    margins = {which: (toward[which][:, :2] - away[which][:, :2])[steering] for which in ("own", "other")}
    return {"per_phase": per_phase,
            "steering": {"frames": int(steering.sum()),
                         "margin": round(float(margins["own"].mean()), 4) if steering.any() else None,
                         "margin_other_image": round(float(margins["other"].mean()), 4) if steering.any() else None}}


def measure(checkpoint: str, data_root: str, *, episodes: int = 8, step: int | None = None) -> dict:
    """The summary (`summarise`) of `checkpoint` on the first `episodes` training episodes of its
    world, with "episodes" and "frames" added."""
    from replay_check import training_episode_specs

    from ecot_jax.data.normalization import normalize_actions
    from ecot_jax.eval.closed_loop.evaluate import WORLD_DATASET
    from ecot_jax.eval.offline.image_reliance import action_token_probabilities
    from ecot_jax.inference.generation import prepare_images
    from ecot_jax.inference.policy import load_policy

    policy = load_policy(checkpoint, step=step, dataset=WORLD_DATASET)
    generator, meta = policy.generator, policy.meta
    specs = training_episode_specs(data_root, episodes)
    frames = recorded_frames(specs, chain_layout=meta.chain_layout)
    if len(frames) < 2:
        raise ValueError(f"{data_root}: {len(frames)} recorded training frames; need at least 2")
    normalise = lambda actions: normalize_actions(np.asarray(actions), policy.action_stats,  # noqa: E731
                                                  normalization=policy.normalization)
    tokens = generator.action_tokenizer
    ids = np.arange(tokens.first_id, tokens.last_id + 1)
    bin_values = np.asarray(tokens.decode(np.repeat(ids[:, None], 7, axis=1)))          # [n_bins, 7]
    zero = np.asarray(tokens.decode(tokens.encode(normalise(np.zeros((1, 7))))))[0]      # [7]
    labels = normalise(np.stack([f.label for f in frames]))
    label_values = np.asarray(tokens.decode(tokens.encode(labels)))                      # [N, 7]
    images = prepare_images([f.image for f in frames], generator.image_size)
    batcher = meta.token_batcher(generator.tokenizer, meta.training_row_tokens or 512)
    toward, away = {}, {}
    for which, pictures in (("own", images), ("other", np.roll(images, len(images) // 2, axis=0))):
        probabilities = action_token_probabilities(generator, batcher, [f.instruction for f in frames],
                                                   [f.chain for f in frames], labels, pictures)
        masses = [way_mass(probabilities[:, k], bin_values[:, k], zero[k], label_values[:, k]) for k in range(3)]
        toward[which] = np.stack([m[0] for m in masses], axis=1)
        away[which] = np.stack([m[1] for m in masses], axis=1)
    return {"episodes": len(specs), "frames": len(frames),
            **summarise(np.array([f.phase for f in frames]), toward, away)}


def print_summary(summary: dict) -> None:
    steering = summary["steering"]
    print(f"{summary['frames']} recorded training frames of {summary['episodes']} episodes; steering (x and y of "
          f"{' and '.join(STEERING_PHASES)}, {steering['frames']} moving labels): P(label's way) - P(other way) "
          f"{steering['margin']:+.3f} with its own image, {steering['margin_other_image']:+.3f} with another frame's")
    print("phase      axis  frames  label's way (own / other image)  other way (own / other image)")
    for phase, cells in summary["per_phase"].items():
        for axis, c in cells.items():
            print(f"{phase:<10} {axis:<5} {c['frames']:>6}  {c['toward']:.3f} / {c['toward_other_image']:.3f}"
                  f"{'':<18} {c['away']:.3f} / {c['away_other_image']:.3f}")


def recorded_frames_parser(doc: str, episodes: int) -> argparse.ArgumentParser:
    """The command line of a tool that reads a checkpoint on its world's recorded training frames."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a training run's --workdir or an imported checkpoint")
    parser.add_argument("--data_root", required=True, help="the synthetic world it trained on")
    parser.add_argument("--episodes", type=int, default=episodes, help="the first N training episodes")
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    return parser


def main(argv=None) -> int:
    args = recorded_frames_parser(__doc__, episodes=8).parse_args(argv)
    summary = measure(args.checkpoint, args.data_root, episodes=args.episodes, step=args.step)
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())

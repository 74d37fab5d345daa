"""Can a checkpoint act out the episodes it was trained on? The closed loop on a synthetic world's
own recorded training episodes: each runs from the seed and task it was recorded with, so a policy
that answers its training labels exactly replays the expert's trajectory step for step (the env is
deterministic and its frames are the recorded frames, `tests/test_replay_check.py`) and succeeds.

It separates the two ways a trained policy fails in the closed loop: where it succeeds here and
fails on new scenes (`eval.py --closed_loop`), it has learned its data and does not generalise;
where it fails here too, with a low training loss, something between training and acting differs.
Beside the closed loop it measures how much of its training data the policy answers exactly: on
every recorded state (the env driven by the expert's own actions, so the frames are the training
frames), the policy's greedy action against the label, bin for bin (`on_path_agreement`).

    python tools/replay_check.py --checkpoint runs/replay --data_root data/replay_world --episodes 8 \\
        --out runs/replay/replay_check
    python tools/replay_check.py ... --json      # the closed-loop report as JSON

Writes what `eval.py --closed_loop` writes (closed_loop.json, GIFs, index.html) into --out, with
one suite, `training_episodes`, and on_path.json (the agreement; with `--stored_frames` also
on_path_stored_frames.json).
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

SUITE = "training_episodes"
AXES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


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


def action_bins(actions: np.ndarray, stats: dict, normalization: str) -> np.ndarray:
    """f[..., 7] actions in world units -> f32[..., 7] the normalised bin centre each dimension
    decodes to, as a policy's action token does (normalised with the checkpoint's statistics, then
    through `ActionTokenizer`). Centres, not token ids: OpenVLA's top token and the one below it
    decode to the same centre, so a label of exactly 1.0 (the open gripper) and the policy's
    0.996 for it are the same action:

    >>> stats = {"q01": [-1.0] * 7, "q99": [1.0] * 7, "min": [-1.0] * 7, "max": [1.0] * 7,
    ...          "mask": [True] * 6 + [False]}
    >>> bool(action_bins(np.array([0, 0, 0, 0, 0, 0, 1.0]), stats, "bounds_q99")[6]
    ...      == action_bins(np.array([0, 0, 0, 0, 0, 0, 0.996]), stats, "bounds_q99")[6])
    True
    """
    from ecot_jax.data.normalization import normalize_actions
    from ecot_jax.text.actions import ActionTokenizer

    tokens = ActionTokenizer(base_vocab_size=1024)
    return tokens.decode(tokens.encode(normalize_actions(np.asarray(actions), stats, normalization=normalization)))


class StoredFrames:
    """A `BatchPolicy` wrapper that shows `policy` each live frame as the world's TFDS files store
    it: JPEG-encoded by the dataset's own image feature and decoded again, as training read it."""

    def __init__(self, policy):
        self.policy, self._feature = policy, None

    def reset(self, slots):
        self.policy.reset(slots)

    def act(self, slots, observations):
        return self.policy.act(slots, [dataclasses.replace(o, image_0=self.stored(o.image_0)) for o in observations])

    def stored(self, image: np.ndarray) -> np.ndarray:
        import tensorflow as tf

        from ecot_jax.synthetic.schemas import image_feature

        if self._feature is None:
            self._feature = image_feature(image.shape[:2])
        encoded = self._feature.encode_example(image)
        return tf.io.decode_image(encoded, channels=3, expand_animations=False).numpy()


def recorded_envs(specs: list) -> list:
    """One env per spec, reset to its recorded start, that runs as the recording did: to the
    expert's "done" frame, past the moment of success (`record_episode`)."""
    from ecot_jax.sim.env import TabletopEnv
    from ecot_jax.sim.expert import MAX_EPISODE_STEPS

    envs = []
    for spec in specs:
        env = TabletopEnv(spec.view, max_steps=MAX_EPISODE_STEPS, end_on_success=False)
        env.reset(spec.seed, spec.task)
        envs.append(env)
    return envs


def expert_driven(specs: list):
    """Yields `(episode index, env, expert, observation, label, phase)` for each frame training reads of
    each recorded episode of `specs`: the expert drives each env from its recorded start; the
    first ("wait") and the "done" frames are left out, as the Bridge transform leaves them out.
    `env.state` is the frame's state; the env steps on after each yield."""
    from ecot_jax.sim.expert import expert_for

    for index, env in enumerate(recorded_envs(specs)):
        observation, expert = env.observation(), expert_for(env)
        while True:
            label, phase = expert.act(env.state)
            if phase == "done":
                break
            if env.state.steps > 0:
                yield index, env, expert, observation, label, phase
            observation, _, done, _ = env.step(label)
            if done:
                break


def on_path_agreement(policy, envs: list, stats: dict, normalization: str) -> dict:
    """How often the policy's action is the label's, bin for bin, on the recorded training states.

    Each env of `envs` (`recorded_envs`) runs its episode with the expert acting, so each state and
    frame is the one the episode was recorded with, to the expert's "done" frame, while `policy`
    (a `BatchPolicy`, all episodes in one batch) answers each frame. Scored are the frames training
    reads: the Bridge transform drops each episode's first frame (its all-zero "wait" action, whose
    frame is the next one's too) and relabelling from states drops the last (`data.oxe.transforms.
    bridge_orig`), so those two are left out (`left_out`). Returns the scored frames, the fraction
    answered whole (all 7 bins) and per axis, and the invalid answers (no action: wrong on every
    axis), e.g. `{"frames": 65, "left_out": 4, "whole_action": 0.91, "per_axis": {"x": 0.95, ...,
    "gripper": 1.0}, "invalid": 0, ...}`. Also:
    - `direction`: per axis, the share of frames whose answer moves the label's way (more, less or
      not at all, the bin against the zero action's bin); right here and wrong in `per_axis` is
      the right direction by the wrong amount;
    - `per_phase`: the same three numbers for the frames of each phase of the expert's plan
      (`{"approach": {"frames": 20, "whole_action": 0.8, "per_axis": {...}, "direction": {...}}, ...}`),
      so a policy's errors can be placed: lining up above the object, descending, carrying.
    """
    from ecot_jax.sim.expert import expert_for

    observations = [env.observation() for env in envs]
    slots = list(range(len(envs)))
    policy.reset(slots)
    zero = action_bins(np.zeros(7), stats, normalization)
    right, same_way, phases, invalid, left_out = [], [], [], 0, 0
    while slots:
        acts = policy.act(slots, [observations[i] for i in slots])
        running = []
        for i, act in zip(slots, acts):
            label, phase = expert_for(envs[i]).act(envs[i].state)
            action = None if act.action is None or not act.action_valid else np.asarray(act.action, np.float64)
            if envs[i].state.steps == 0 or phase == "done":
                left_out += 1
            elif action is None or action.shape != (7,) or not np.isfinite(action).all():
                invalid += 1
                right.append(np.zeros(7, bool))
                same_way.append(np.zeros(7, bool))
                phases.append(phase)
            else:
                answer, wanted = action_bins(action, stats, normalization), action_bins(label, stats, normalization)
                right.append(answer == wanted)
                same_way.append(np.sign(answer - zero) == np.sign(wanted - zero))
                phases.append(phase)
            if phase != "done":
                observations[i], _, done, _ = envs[i].step(label)
                if not done:
                    running.append(i)
        slots = running
    right, same_way, phases = np.stack(right), np.stack(same_way), np.array(phases)

    def scores(rows: np.ndarray) -> dict:
        return {"frames": int(rows.sum()), "whole_action": round(float(right[rows].all(axis=1).mean()), 4),
                "per_axis": {axis: round(float(v), 4) for axis, v in zip(AXES, right[rows].mean(axis=0))},
                "direction": {axis: round(float(v), 4) for axis, v in zip(AXES, same_way[rows].mean(axis=0))}}

    every = scores(np.ones(len(right), bool))
    return {"frames": every["frames"], "left_out": left_out, "whole_action": every["whole_action"],
            "per_axis": every["per_axis"], "invalid": invalid, "direction": every["direction"],
            "per_phase": {phase: scores(phases == phase) for phase in dict.fromkeys(phases)}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a training run's --workdir, or 'expert'")
    parser.add_argument("--data_root", required=True, help="the synthetic world the checkpoint trained on")
    parser.add_argument("--episodes", type=int, default=8, help="the first N training episodes")
    parser.add_argument("--out", required=True)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--stored_frames", action="store_true",
                        help="also measure the agreement with each live frame JPEG round-tripped as the world "
                             "stores it (on_path_stored_frames)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    from ecot_jax.eval.closed_loop.evaluate import ClosedLoopSettings, checkpoint_policy, run_closed_loop_eval

    specs = training_episode_specs(args.data_root, args.episodes)
    expert = args.checkpoint == "expert"
    settings = ClosedLoopSettings(checkpoint=None if expert else args.checkpoint, policy="expert" if expert else "checkpoint",
                                  suites=(SUITE,), episodes=len(specs), out=args.out, view="train", batch=args.batch,
                                  step=args.step, progress=not args.json)
    if any(spec.view != "train" for spec in specs):
        raise ValueError(f"{args.data_root}: bridge_orig episodes recorded at a view other than 'train'")
    report = run_closed_loop_eval(settings, world=recorded_world(specs))
    summary = dict(report["suites"][SUITE]["train"])
    if not expert:
        batch_policy, _ = checkpoint_policy(args.checkpoint, settings)
        inner = batch_policy.policy
        measures = {"on_path": batch_policy}
        if args.stored_frames:
            measures["on_path_stored_frames"] = StoredFrames(batch_policy)
        for name, policy in measures.items():
            summary[name] = on_path_agreement(policy, recorded_envs(specs), inner.action_stats, inner.normalization)
            Path(args.out, f"{name}.json").write_text(json.dumps(summary[name], indent=1) + "\n")
            if not args.json:
                agreement = summary[name]
                print(f"{name}: on the recorded states ({agreement['frames']} trained frames) whole action right "
                      f"{agreement['whole_action']:.3f}; per axis "
                      + ", ".join(f"{axis} {v:.3f}" for axis, v in agreement["per_axis"].items())
                      + f"; invalid {agreement['invalid']}")
                for phase, part in agreement["per_phase"].items():
                    print(f"  {phase:>12} ({part['frames']:>4} frames): whole {part['whole_action']:.3f}; right / right way "
                          + ", ".join(f"{axis} {part['per_axis'][axis]:.2f} / {part['direction'][axis]:.2f}"
                                      for axis in ("x", "y", "z", "yaw", "gripper")))
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where a closed-loop episode goes wrong: a checkpoint's action beside the scripted expert's, step by
step, on the states the policy itself visits.

    python tools/policy_trace.py --checkpoint runs/base_mini --seed 0 [--suite in_distribution] [--view train]
    python tools/policy_trace.py --checkpoint runs/base_mini --training_episode 0 --data_root data/base_world

Each row is one step: the expert's phase at the state, the gripper's position and opening, the
policy's translation, yaw and gripper command, and the expert's for the same state; a closing line
counts the steps where the two disagree on the direction of each axis and the steps the gripper
did not move. The policy acts as `eval.py --closed_loop` runs it (greedy, the world's Bridge
units); nothing is trained. `--json` writes the rows instead.

A policy that stops (zero motion, gripper unchanged) sees the same frame next step and, decoded
greedily, answers the same: the episode stalls there until its time limit. The trace shows where.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads

AXES = ("x", "y", "z")


def trace_rows(policy, env, expert_for, max_steps: int) -> list[dict]:
    """One dict per step of the episode `env` was just reset to, the policy acting."""
    from ecot_jax.eval.closed_loop.runner import applied_action

    rows, gripper = [], 1.0
    observation = env.observation()
    policy.reset([0])
    for step in range(max_steps):
        expert_action, phase = expert_for(env).act(env.state)
        act = policy.act([0], [observation])[0]
        action, usable = applied_action(act, gripper)
        if usable:
            gripper = float(action[6])
        state = env.state
        rows.append({"step": step, "phase": phase, "position": [round(float(v), 4) for v in state.pose[:3]],
                     "opening": round(float(state.opening), 3), "policy": [round(float(v), 4) for v in action],
                     "expert": [round(float(v), 4) for v in expert_action], "valid": bool(usable)})
        observation, _, done, info = env.step(action)
        if done:
            rows[-1]["end"] = str(info.get("reason"))
            break
    return rows


def summary(rows: list[dict]) -> str:
    """Disagreements on each axis's direction, and the steps on which nothing moved."""
    def sign(v):
        return 0 if abs(v) < 1e-6 else (1 if v > 0 else -1)
    wrong = {axis: sum(sign(r["policy"][i]) != sign(r["expert"][i]) for r in rows) for i, axis in enumerate(AXES)}
    still = sum(all(abs(v) < 1e-6 for v in r["policy"][:6]) for r in rows)
    end = rows[-1].get("end", "running") if rows else "no steps"
    return (f"{len(rows)} steps, ended: {end}; direction differs from the expert's on "
            + ", ".join(f"{axis} {n}" for axis, n in wrong.items()) + f"; policy did not move on {still}")


def format_rows(rows: list[dict]) -> str:
    def motion(a):
        return " ".join(f"{v:+.3f}" for v in (a[0], a[1], a[2], a[5])) + f" | {a[6]:.2f}"
    lines = [f"{'step':>4}  {'phase':<10} {'x':>6} {'y':>6} {'z':>6} {'open':>5}   "
             f"{'policy dx dy dz dyaw | grip':<34} expert dx dy dz dyaw | grip"]
    for r in rows:
        x, y, z = r["position"]
        lines.append(f"{r['step']:>4}  {r['phase']:<10} {x:6.3f} {y:6.3f} {z:6.3f} {r['opening']:5.2f}   "
                     f"{motion(r['policy']):<34} {motion(r['expert'])}" + ("" if r["valid"] else "  (invalid)"))
    return "\n".join(lines)


def episode_env(suite: str, view: str, seed: int, training_episode: int | None = None, data_root: str | None = None):
    """The env reset to the episode to trace, and a line naming it.

    By default the suite's episode `seed` at `view`; with `training_episode=K` the world's K-th
    recorded bridge_orig training episode (`tools/replay_check.py`), from the seed and task it was
    recorded with, e.g. `episode_env(..., training_episode=0, data_root="data/base_world")`.
    """
    from ecot_jax.sim.env import TabletopEnv
    from ecot_jax.sim.tasks import suite_task

    if training_episode is None:
        env = TabletopEnv(view)
        env.reset(seed, suite_task(suite, seed))
        return env, f"{suite} / {view} / seed {seed}: {env.task.instruction}"
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from replay_check import training_episode_specs

    spec = training_episode_specs(data_root, training_episode + 1)[training_episode]
    env = TabletopEnv(spec.view)
    env.reset(spec.seed, spec.task)
    return env, f"training episode {training_episode} of {data_root} / {spec.view}: {env.task.instruction}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a training run's --workdir or a checkpoint directory")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest)")
    parser.add_argument("--seed", type=int, default=0, help="the episode's seed in the suite")
    parser.add_argument("--suite", default="in_distribution")
    parser.add_argument("--view", default="train", choices=("train", "ood"))
    parser.add_argument("--max_steps", type=int, default=None, help="default: the env's time limit")
    parser.add_argument("--training_episode", type=int, default=None,
                        help="trace the world's recorded training episode K instead (tools/replay_check.py; "
                             "needs --data_root)")
    parser.add_argument("--data_root", default=None, help="the synthetic world of --training_episode")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON lines")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)

    from ecot_jax.eval.closed_loop.evaluate import ClosedLoopSettings, checkpoint_policy
    from ecot_jax.sim.expert import expert_for
    from ecot_jax.sim.tasks import SUITES

    if args.suite not in SUITES:
        parser.error(f"--suite {args.suite!r} is not one of {list(SUITES)}")
    if (args.training_episode is None) != (args.data_root is None):
        parser.error("--training_episode and --data_root go together")
    env, title = episode_env(args.suite, args.view, args.seed, args.training_episode, args.data_root)
    policy, _ = checkpoint_policy(args.checkpoint, ClosedLoopSettings(checkpoint=args.checkpoint, step=args.step))
    print(title)
    rows = trace_rows(policy, env, expert_for, args.max_steps or env.max_steps)
    if args.json:
        for row in rows:
            print(json.dumps(row))
    else:
        print(format_rows(rows))
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

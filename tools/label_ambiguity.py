"""How much of the scripted expert's labels a policy cannot read off its observation.

Runs the expert on training tasks and, at every state it visits, asks two questions of the action
it records there:
- `hidden`: would the expert of another seed (same task, same state) act differently? Then the
  label depends on a choice the image does not show.
- `sub_quantum`: does a motion component fall off the quantum grid (an exact residual)? Then it
  lands in one of the 0.23 mm action bins, which no policy reads off a 224 px image.

    python tools/label_ambiguity.py --episodes 40 --json

>>> report = measure(episodes=2, other_seeds=2)
>>> report["frames"] > 40, report["hidden"], report["sub_quantum"]
(True, 0.0, 0.0)
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, also from a worktree

import numpy as np  # noqa: E402

from ecot_jax.sim.env import TabletopEnv  # noqa: E402
from ecot_jax.sim.expert import MAX_EPISODE_STEPS, QUANTUM_METRES, QUANTUM_RADIANS, Expert  # noqa: E402
from ecot_jax.sim.tasks import sample_task  # noqa: E402

QUANTA = np.array([QUANTUM_METRES] * 3 + [QUANTUM_RADIANS] * 3)


def measure(episodes: int = 40, other_seeds: int = 8, seed: int = 0) -> dict:
    """Shares of the visited frames whose label is hidden or sub-quantum, overall and per phase."""
    rng = np.random.default_rng(seed)
    env = TabletopEnv(render=False)
    env.end_on_success, env.max_steps = False, MAX_EPISODE_STEPS
    per_phase = collections.defaultdict(lambda: [0, 0, 0])   # phase -> [frames, hidden, sub_quantum]
    for index in range(episodes):
        episode_seed = 1000 + index
        task = sample_task(rng, "training")
        env.reset(episode_seed, task)
        expert = Expert(task, episode_seed)
        others = [Expert(task, 50_000 + other_seeds * index + k) for k in range(other_seeds)]
        while True:
            action, phase = expert.act(env.state)
            is_hidden = any(bool(np.any(np.abs(other.act(env.state)[0] - action) > 1e-6)) for other in others)
            off_grid = np.abs(action[:6] / QUANTA - np.round(action[:6] / QUANTA)) > 1e-3
            is_sub_quantum = bool(np.any(off_grid))
            counts = per_phase[phase]
            counts[0] += 1
            counts[1] += is_hidden
            counts[2] += is_sub_quantum
            if phase == "done":
                break
            env.step(action.astype(np.float64))
            if env.done:
                break
    frames, hidden, sub_quantum = (sum(counts[i] for counts in per_phase.values()) for i in range(3))
    return {"episodes": episodes, "other_seeds": other_seeds, "frames": frames,
            "hidden": round(hidden / frames, 3), "sub_quantum": round(sub_quantum / frames, 3),
            "per_phase": {phase: {"frames": n, "hidden": round(h / n, 3), "sub_quantum": round(q / n, 3)}
                          for phase, (n, h, q) in per_phase.items()}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--other_seeds", type=int, default=8, help="experts of other seeds asked at each state")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    report = measure(args.episodes, args.other_seeds)
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{report['frames']} frames of {report['episodes']} episodes: label hidden from the image "
          f"{report['hidden']:.1%}, sub-quantum motion {report['sub_quantum']:.1%}")
    for phase, row in report["per_phase"].items():
        print(f"  {phase:9s} {row['frames']:5d} frames  hidden {row['hidden']:.1%}  sub-quantum {row['sub_quantum']:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

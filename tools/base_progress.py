"""Progress of a long training run, measured at its checkpoints: the training loss, image reliance
(teacher-forced action accuracy with each frame's own image against another episode's) on
held-out frames, grounding (the same comparison on the world's vision-language answers), the
replay of its own training episodes (`tools/replay_check.py`: how many it acts out, and the share
of their frames it answers whole), the steering margin (`tools/action_direction.py`: whether its
actions move towards the target and the container, the first sign of acting on what it sees) and
a short closed loop. Appends one JSON line per evaluated
step to `RUN/progress.jsonl` and prints the table of all of them; steps already there are
skipped, so it can be re-run while the run trains.

    python tools/base_progress.py --run runs/base_mini --data_root data/base_world
    python tools/base_progress.py --run runs/base_mini --data_root data/base_world --steps 2000,4000 --episodes 20

Each evaluation runs in its own processes (`eval.py` offline on `--offline_episodes` held-out
episodes, `tools/replay_check.py` on `--replay_episodes` training episodes, `eval.py --closed_loop`
on `in_distribution`), so this tool holds no model itself. The replay is the first gate: a
checkpoint that cannot act out the episodes it was trained on will not act out new ones.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def checkpoint_steps(run: str) -> list[int]:
    return sorted(int(name) for name in os.listdir(run) if name.isdigit() and os.path.isdir(os.path.join(run, name)))


def training_loss(run: str, step: int, window: int = 3) -> float | None:
    """Mean logged loss over the last `window` logged steps up to `step`."""
    path = os.path.join(run, "logs", "metrics.jsonl")
    if not os.path.isfile(path):
        return None
    losses = []
    with open(path) as f:
        for line in f:
            record = json.loads(line)
            if record.get("step", 0) <= step and "loss" in record:
                losses.append(record["loss"])
    return sum(losses[-window:]) / len(losses[-window:]) if losses else None


def replay(run: str, step: int, data_root: str, episodes: int, out: str) -> dict:
    """`tools/replay_check.py` on the first `episodes` training episodes: {"replay_success": k,
    "replay_episodes": n, "replay_whole_action": the share of their trained frames answered whole}."""
    if episodes <= 0:
        return {}
    command = [sys.executable, os.path.join(ROOT, "tools", "replay_check.py"), f"--checkpoint={run}", f"--step={step}",
               f"--data_root={data_root}", f"--episodes={episodes}", f"--batch={episodes}", f"--out={out}", "--json"]
    lines = subprocess.run(command, check=True, capture_output=True, text=True).stdout.strip().splitlines()
    summary = json.loads(lines[-1])
    return {"replay_success": summary["successes"], "replay_episodes": summary["episodes"],
            "replay_whole_action": summary["on_path"]["whole_action"]}


def steering(run: str, step: int, data_root: str, episodes: int) -> dict:
    """`tools/action_direction.py` on the first `episodes` training episodes: {"steering_margin":
    P(label's way) - P(other way) over the x and y labels of the approach and the carry, with each
    frame's own image, "steering_margin_other_image": the same with another frame's}."""
    if episodes <= 0:
        return {}
    command = [sys.executable, os.path.join(ROOT, "tools", "action_direction.py"), f"--checkpoint={run}",
               f"--step={step}", f"--data_root={data_root}", f"--episodes={episodes}", "--json"]
    lines = subprocess.run(command, check=True, capture_output=True, text=True).stdout.strip().splitlines()
    summary = json.loads(lines[-1])["steering"]
    return {"steering_margin": summary["margin"], "steering_margin_other_image": summary["margin_other_image"]}


def evaluate(run: str, step: int, data_root: str, episodes: int, offline_episodes: int,
             replay_episodes: int = 0, direction_episodes: int = 0) -> dict:
    out = os.path.join(run, "progress", str(step))
    common = [sys.executable, os.path.join(ROOT, "eval.py"), f"--checkpoint={run}", f"--step={step}"]
    subprocess.run(common + [f"--data_root={data_root}", f"--episodes={offline_episodes}",
                             f"--out={out}/offline"], check=True, stdout=subprocess.DEVNULL)
    replayed = replay(run, step, data_root, replay_episodes, f"{out}/replay")
    steered = steering(run, step, data_root, direction_episodes)
    subprocess.run(common + ["--closed_loop", "--suites=in_distribution", "--view=train", f"--episodes={episodes}",
                             f"--out={out}/closed_loop"], check=True, stdout=subprocess.DEVNULL)
    with open(os.path.join(out, "offline", "report.json")) as f:
        metrics = json.load(f)["metrics"]
    with open(os.path.join(out, "closed_loop", "closed_loop.json")) as f:
        cell = json.load(f)["suites"]["in_distribution"]["train"]
    reliance = metrics.get("image_reliance", {})
    return {"step": step, "loss": training_loss(run, step),
            "action_accuracy": reliance.get("accuracy", {}).get("ACTION"),
            "action_reliance": reliance.get("image_reliance", {}).get("ACTION"),
            "action_loss_increase": reliance.get("loss_increase", {}).get("ACTION"),
            "vlm_reliance": metrics.get("vlm_image_reliance", {}).get("image_reliance"),
            "vlm_loss_increase": metrics.get("vlm_image_reliance", {}).get("loss_increase"),
            "success": cell["successes"], "episodes": cell["episodes"], "wilson_95": cell["wilson_95"],
            "grasp_rate": cell.get("grasp_rate"), "closest_approach_m": cell.get("median_min_target_distance_m"),
            **replayed, **steered}


def replay_cell(record: dict) -> str:
    """The replay column, e.g. "3/8 (0.912)"; "-" for a record made without a replay."""
    if "replay_success" not in record:
        return "-"
    return f"{record['replay_success']}/{record['replay_episodes']} ({record['replay_whole_action']:.3f})"


def steering_cell(record: dict) -> str:
    """The steering column, e.g. "+0.121 (-0.013)" (with another frame's image in brackets); "-"
    for a record made without it."""
    if record.get("steering_margin") is None:
        return "-"
    return f"{record['steering_margin']:+.3f} ({record['steering_margin_other_image']:+.3f})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="the training run's --workdir")
    parser.add_argument("--data_root", required=True, help="the world it trains on (held-out frames come from it)")
    parser.add_argument("--steps", default="", help="comma-separated steps (default: every checkpoint not yet done)")
    parser.add_argument("--episodes", type=int, default=10, help="closed-loop in_distribution episodes")
    parser.add_argument("--offline_episodes", type=int, default=4, help="held-out episodes of the offline eval")
    parser.add_argument("--replay_episodes", type=int, default=8,
                        help="training episodes replayed (tools/replay_check.py); 0 skips the replay")
    parser.add_argument("--direction_episodes", type=int, default=8,
                        help="training episodes for the steering margin (tools/action_direction.py); 0 skips it")
    args = parser.parse_args(argv)
    path = os.path.join(args.run, "progress.jsonl")
    done = []
    if os.path.isfile(path):
        with open(path) as f:
            done = [json.loads(line) for line in f if line.strip()]
    available = checkpoint_steps(args.run) if os.path.isdir(args.run) else []
    wanted = [int(s) for s in args.steps.split(",") if s] or available
    evaluated = {record["step"] for record in done}
    missing = [step for step in wanted if step not in available and step not in evaluated]
    if missing:
        # Checked before any evaluation: a run's older checkpoints rotate out (checkpoint.max_to_keep).
        parser.error(f"--steps {','.join(map(str, missing))}: no such checkpoint in {args.run} (it has "
                     f"{available or 'none'}; older ones are deleted as the run keeps its newest)")
    for step in wanted:
        if any(record["step"] == step for record in done):
            continue
        record = evaluate(args.run, step, args.data_root, args.episodes, args.offline_episodes, args.replay_episodes,
                          args.direction_episodes)
        with open(path, "a") as f:
            f.write(json.dumps(record) + "\n")
        done.append(record)
    print("step   loss    action acc  image reliance  loss increase  grounding (loss increase)  replay (whole frames)  "
          "steering (other image)  closed loop (in_distribution)  grasps  closest")
    for r in sorted(done, key=lambda r: r["step"]):
        fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
        print(f"{r['step']:<6} {fmt(r['loss'], '.3f'):<7} {fmt(r['action_accuracy'], '.3f'):<11} "
              f"{fmt(r['action_reliance'], '+.3f'):<15} {fmt(r['action_loss_increase'], '+.3f'):<14} "
              f"{fmt(r.get('vlm_reliance'), '+.3f') + ' (' + fmt(r.get('vlm_loss_increase'), '+.3f') + ')':<26} "
              f"{replay_cell(r):<22} {steering_cell(r):<23} "
              f"{r['success']}/{r['episodes']} [{r['wilson_95'][0]:.2f}, {r['wilson_95'][1]:.2f}]"
              f"{'':<13} {fmt(r.get('grasp_rate'), '.2f'):<7} "
              + ("-" if r.get("closest_approach_m") is None else f"{100 * r['closest_approach_m']:.1f} cm"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

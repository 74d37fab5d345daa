"""The closed-loop runner: any `Env` x any `BatchPolicy`, many episodes in lockstep batches.

`run_closed_loop(specs, make_env, make_policy)` runs every `EpisodeSpec` (suite, view, seed, task; `sim.adapters.worlds`)
with `batch` env slots per view: all slots with a running episode act together in one
`policy.act` call per control step, and a slot whose episode ends starts the next pending one.
Given a deterministic env and policy the run is deterministic (episodes are assigned to slots
in a fixed order). An act without a valid, finite f32[7] action becomes a zero-motion step (no
translation or rotation, the gripper held where it was last commanded; open at the start) and
is counted in `invalid_actions`. `write_results` writes `OUT/closed_loop.json`; frames of the
first `gif_episodes` episodes of each suite and view are drawn into `OUT/gifs/`.

With `out_dir`, each finished episode is appended to `OUT/episodes.jsonl` as it ends (after a
first line holding the run's `fingerprint`), so a run stopped by Ctrl-C or a kill keeps what it
finished; the same run started again (same fingerprint) skips those episodes and runs the rest.
A different run into the same directory is refused (`ResumeMismatch`) rather than mixed in.

>>> from ecot_jax.testing.toy_env import ToyReachEnv, ToyExpert, toy_specs
>>> result = run_closed_loop(toy_specs(["near", "far"], ["train"], 3), ToyReachEnv, ToyExpert, batch=2,
...                          progress=False)
>>> [(r.suite, r.seed, r.success, r.reason) for r in result.records][:2]
[('near', 0, True, 'success'), ('near', 1, True, 'success')]
>>> result.summaries["far"]["train"]["success_rate"]
1.0
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from ecot_jax.client.protocols import BatchPolicy, Env, Observation, PolicyAct
from ecot_jax.eval.closed_loop.stats import summaries
from ecot_jax.eval.drawing import draw_step, save_gif
from ecot_jax.sim.adapters.worlds import EpisodeSpec

RESULTS_FILE = "closed_loop.json"
EPISODES_FILE = "episodes.jsonl"
GIF_DIR = "gifs"


class ResumeMismatch(ValueError):
    """OUT/episodes.jsonl holds the episodes of a run with other settings."""


@dataclasses.dataclass
class EpisodeRecord:
    suite: str
    view: str
    seed: int
    instruction: str = ""
    success: bool = False
    reason: str = ""            # the env's info["reason"] (END_REASONS), "timeout" at the runner's max_steps
    steps: int = 0
    invalid_actions: int = 0    # acts without a valid finite action (run as zero-motion steps)
    constrained_steps: int = 0  # acts whose action constrained decoding completed (PolicyAct.timings["overruled"] > 0)
    tokens: int = 0             # tokens the policy generated over the episode
    chain_steps: int = 0        # steps whose act said whether its chain parses (PolicyAct.chain_parsed)
    chain_parse_failures: int = 0  # of those, chains that do not parse with every tag of the layout
    policy_s: float = 0.0       # this episode's share of the wall time inside policy.act
    gif: str | None = None      # path relative to the output directory
    # Progress, from the env's info where it reports them (TabletopEnv does; adapters may not):
    grasped_target: bool = False             # the target was held at some step
    min_target_distance: float | None = None  # closest gripper-to-target distance (m)


@dataclasses.dataclass
class ClosedLoopResult:
    records: list[EpisodeRecord]
    summaries: dict[str, dict[str, dict]]  # {suite: {view: summary}} (stats.summarize)
    wall_s: float
    policy_s: float
    steps: int

    def to_json(self, **extra) -> dict:
        return {**extra, "suites": self.summaries, "overall": {
                    "episodes": len(self.records), "steps": self.steps, "wall_s": self.wall_s,
                    "policy_steps_per_s": self.steps / self.policy_s if self.policy_s > 0 else None,
                    "success_rate": (sum(r.success for r in self.records) / len(self.records)) if self.records else 0.0},
                "episodes": [dataclasses.asdict(r) for r in self.records]}


def zero_motion(gripper: float) -> np.ndarray:
    """f32[7]: no translation or rotation, the gripper at `gripper`."""
    action = np.zeros(7, np.float32)
    action[6] = gripper
    return action


def applied_action(act: PolicyAct, gripper: float) -> tuple[np.ndarray, bool]:
    """The action an env is stepped with, and whether the policy's own action was usable: an
    answer without a valid action (`action` None) holds still, and the step counts as invalid."""
    if act.action is None or not act.action_valid:
        return zero_motion(gripper), False
    try:
        action = np.asarray(act.action, np.float32).reshape(-1)
    except (TypeError, ValueError):
        return zero_motion(gripper), False
    if not act.action_valid or action.shape != (7,) or not np.isfinite(action).all():
        return zero_motion(gripper), False
    return action, True


@dataclasses.dataclass
class _Running:
    record: EpisodeRecord
    observation: Observation
    gripper: float = 1.0
    frames: list | None = None  # PIL frames, for episodes that get a GIF


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.bar = tqdm(total=total, unit="ep", desc="closed loop", disable=not enabled, dynamic_ncols=True,
                        mininterval=1.0)
        self.steps, self.policy_s, self.successes = 0, 0.0, 0

    def _postfix(self) -> None:
        self.bar.set_postfix(steps=self.steps, success=self.successes,
                             policy_steps_per_s=f"{self.steps / max(self.policy_s, 1e-9):.2f}", refresh=False)

    def step(self, rows: int, policy_s: float) -> None:
        self.steps += rows
        self.policy_s += policy_s
        self._postfix()
        self.bar.update(0)  # redraws at most every `mininterval`, so step counts move between episodes

    def episode(self, success: bool) -> None:
        self.successes += int(success)
        self._postfix()  # before the update, so the bar's last frame counts the last episode's success
        self.bar.update(1)


def _key(suite: str, view: str, seed: int) -> str:
    return f"{suite}/{view}/{seed}"


def _open_journal(out_dir: Path, fingerprint: dict, specs: Sequence[EpisodeSpec],
                  replace_other: bool = False) -> dict[str, EpisodeRecord]:
    """The records already in OUT/episodes.jsonl (a run resumed), or {} after starting a new journal
    (`replace_other`: also when the journal is another run's)."""
    path = out_dir / EPISODES_FILE
    wanted = json.loads(json.dumps(fingerprint, default=str))
    found = None
    if path.exists() and path.stat().st_size:
        lines = path.read_text().splitlines()
        try:
            found = json.loads(lines[0]).get("fingerprint")
        except (ValueError, AttributeError):
            found = None
    if found is not None and (found == wanted or not replace_other):
        if found != wanted:
            raise ResumeMismatch(f"{path} holds the episodes of another run ({found}); this run is {wanted}. Use "
                                 "another --out, or delete that file to start over.")
        done = {}
        names = {f.name for f in dataclasses.fields(EpisodeRecord)}
        for line in lines[1:]:
            try:
                record = EpisodeRecord(**{k: v for k, v in json.loads(line).items() if k in names})
            except (ValueError, TypeError):
                continue  # a line cut short by a kill: that episode runs again
            done[_key(record.suite, record.view, record.seed)] = record
        wanted_keys = {_key(s.suite, s.view, s.seed) for s in specs}
        return {k: r for k, r in done.items() if k in wanted_keys}
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"fingerprint": wanted}) + "\n")
    return {}


def run_closed_loop(specs: Sequence[EpisodeSpec], make_env: Callable[[str], Env],
                    make_policy: Callable[[Sequence[Env]], BatchPolicy], *, batch: int = 8,
                    max_steps: int | None = None, gif_episodes: int = 2, out_dir: str | Path | None = None,
                    progress: bool = True, fingerprint: dict | None = None,
                    replace_other_run: bool = False) -> ClosedLoopResult:
    """Run `specs`; `make_env(view)` builds one env slot, `make_policy(envs)` the policy acting in
    them (slot i is envs[i]; a policy that reads env state, like a scripted expert, binds to them).
    GIFs are written under `out_dir` (none without it). `max_steps` caps episodes the env does not end.
    With `out_dir`, finished episodes are journalled and a rerun with the same `fingerprint`
    (the run's settings) resumes (the module docstring); another run's journal is refused, or
    replaced with `replace_other_run` (the evaluation after training, whose checkpoint moves on).
    """
    if batch < 1:
        raise ValueError(f"run_closed_loop: batch must be >= 1, got {batch}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"run_closed_loop: max_steps must be >= 1, got {max_steps}")
    started = time.perf_counter()
    records: list[EpisodeRecord | None] = [None] * len(specs)
    journal = None
    if out_dir is not None:
        fingerprint = dict(fingerprint or {}, batch=batch, max_steps=max_steps)
        done = _open_journal(Path(out_dir), fingerprint, specs, replace_other_run)
        for index, spec in enumerate(specs):
            records[index] = done.get(_key(spec.suite, spec.view, spec.seed))
        journal = Path(out_dir) / EPISODES_FILE
    gif_indices = _gif_indices(specs, gif_episodes if out_dir is not None else 0)
    views = list(dict.fromkeys(spec.view for spec in specs))
    bar = _Progress(len(specs), progress)
    bar.bar.update(sum(r is not None for r in records))
    for view in views:
        queue = deque(i for i, spec in enumerate(specs) if spec.view == view and records[i] is None)
        if not queue:
            continue
        envs = [make_env(view) for _ in range(min(batch, len(queue)))]
        policy = make_policy(envs)
        _run_view(specs, queue, envs, policy, records, gif_indices, out_dir, max_steps, bar, journal)
    bar.bar.close()
    done = [r for r in records if r is not None]
    return ClosedLoopResult(records=done, summaries=summaries(dataclasses.asdict(r) for r in done),
                            wall_s=time.perf_counter() - started, policy_s=bar.policy_s, steps=bar.steps)


def _gif_indices(specs: Sequence[EpisodeSpec], per_group: int) -> set[int]:
    counts: dict[tuple[str, str], int] = {}
    chosen = set()
    for index, spec in enumerate(specs):
        key = (spec.suite, spec.view)
        if counts.get(key, 0) < per_group:
            counts[key] = counts.get(key, 0) + 1
            chosen.add(index)
    return chosen


def _run_view(specs, queue: deque, envs, policy, records, gif_indices, out_dir, max_steps, bar,
              journal: Path | None = None) -> None:
    running: dict[int, tuple[int, _Running]] = {}

    def start(slots: list[int]) -> None:
        slots = slots[:len(queue)]
        if not slots:
            return
        policy.reset(slots)
        for slot in slots:
            index = queue.popleft()
            spec = specs[index]
            observation = envs[slot].reset(spec.seed, spec.task)
            record = EpisodeRecord(spec.suite, spec.view, spec.seed, instruction=observation.instruction)
            running[slot] = (index, _Running(record, observation, frames=[] if index in gif_indices else None))

    start(list(range(len(envs))))
    while running:
        slots = sorted(running)
        began = time.perf_counter()
        acts = policy.act(slots, [running[s][1].observation for s in slots])
        elapsed = time.perf_counter() - began
        if len(acts) != len(slots):
            raise ValueError(f"closed loop: the policy answered {len(acts)} acts for {len(slots)} slots")
        bar.step(len(slots), elapsed)
        ended = []
        for slot, act in zip(slots, acts):
            index, run = running[slot]
            record = run.record
            action, usable = applied_action(act, run.gripper)
            if usable:
                run.gripper = float(action[6])
            if run.frames is not None:
                run.frames.append(draw_step(run.observation.image_0, act.chain_text, instruction=record.instruction,
                                            step=record.steps, action=action, action_valid=usable,
                                            title=f"{record.suite} / {record.view} / seed {record.seed}"))
            observation, _, done, info = envs[slot].step(action)
            run.observation = observation
            record.steps += 1
            record.invalid_actions += int(not usable)
            record.constrained_steps += int(act.timings.get("overruled", 0) > 0)
            record.tokens += int(act.tokens)
            if act.chain_parsed is not None:
                record.chain_steps += 1
                record.chain_parse_failures += int(not act.chain_parsed)
            record.policy_s += elapsed / len(slots)
            record.grasped_target |= bool(info.get("target_held", False))
            if info.get("target_distance") is not None:
                distance = float(info["target_distance"])
                record.min_target_distance = distance if record.min_target_distance is None else \
                    min(record.min_target_distance, distance)
            if done or (max_steps is not None and record.steps >= max_steps):
                record.success = bool(info.get("success", False))
                record.reason = str(info.get("reason", "unknown")) if done else "timeout"
                if run.frames is not None:
                    run.frames.append(draw_step(observation.image_0, "", instruction=record.instruction,
                                                step=record.steps, action=zero_motion(run.gripper), action_valid=True,
                                                title=f"{record.reason.upper()}  seed {record.seed}"))
                    name = f"{GIF_DIR}/{record.suite}_{record.view}_{record.seed:05d}.gif"
                    save_gif(run.frames, Path(out_dir) / name, frame_ms=250, hold_last=4)  # the outcome held
                    record.gif = name
                records[index] = record
                if journal is not None:  # kept at once: an interrupted run loses no finished episode
                    with open(journal, "a") as f:
                        f.write(json.dumps(dataclasses.asdict(record)) + "\n")
                bar.episode(record.success)
                del running[slot]
                ended.append(slot)
        start(ended)


def write_results(result: ClosedLoopResult, out_dir: str | Path, **extra) -> Path:
    """`out_dir/closed_loop.json` with the summaries, the overall numbers and every episode."""
    from ecot_jax.fileio import atomic_path

    path = Path(out_dir) / RESULTS_FILE
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(result.to_json(**extra), indent=1))
    return path

"""What `python eval.py --closed_loop` does: build the policy (a checkpoint's `ECoTPolicy` in a
reuse mode, or the scripted expert), run every suite and view of a world (`--env`, through
`ecot_jax.sim.adapters.world_for`) in lockstep batches, write `OUT/closed_loop.json`, the GIFs and
`OUT/index.html`, and print the table. With `compare` a second checkpoint runs on the same seeds
into `OUT/compare/` and the page shows both.

    settings = ClosedLoopSettings(policy="expert", suites=("in_distribution",), episodes=4, out="out")
    report = run_closed_loop_eval(settings)                   # the tabletop simulator
    report["suites"]["in_distribution"]["train"]["success_rate"]   # 1.0
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

from ecot_jax.eval.closed_loop.report import write_index
from ecot_jax.eval.closed_loop.runner import EPISODES_FILE, run_closed_loop, write_results
from ecot_jax.eval.closed_loop.stats import format_table
from ecot_jax.sim.adapters import world_for
from ecot_jax.sim.adapters.worlds import EpisodeSpec, World

VIEW_CHOICES = {"train": ("train",), "ood": ("ood",), "both": ("train", "ood")}


@dataclasses.dataclass(frozen=True)
class ClosedLoopSettings:
    checkpoint: str | None = None
    env: str = "tabletop"  # or "simpler:<task>" / "maniskill3:<env id>" / "libero:<suite>" (ecot_jax.sim.adapters)
    policy: str = "checkpoint"  # "checkpoint" | "expert"
    suites: tuple[str, ...] | str = "all"
    episodes: int = 50
    out: str = "eval_out/closed_loop"
    view: str = "train"  # "train" | "ood" | "both"
    reasoning: str = "every_step"  # the reuse mode (a key of inference.decoding.REUSE_MODES; flag --reuse)
    freeze_every: int = 5
    batch: int = 8
    compare: str | None = None  # a second checkpoint (or "expert"), run on the same seeds
    unnorm_key: str | None = None  # default: the world's dataset (bridge_orig) when the checkpoint has it
    max_new_tokens: int | None = None
    # Once a chain's ` ACTION:` is out, only action tokens until all seven are (ActionStop.constrain):
    # a robot gets an action whenever the model reaches its action; the steps where that overruled
    # the model are counted (`constrained_step_rate`).
    constrain_actions: bool = True
    dtype: str | None = "auto"  # float32 on CPU (inference.policy.resolve_compute_dtype)
    step: int | None = None
    first_seed: int = 0
    max_steps: int | None = None  # a cap on top of the env's own time limit
    gif_episodes: int = 2  # per suite and view
    progress: bool = True
    oracle_reasoning: str | None = None  # "chain" | "high_level": the true chain forced each step (synthetic.oracle_reasoning)
    replace_other_run: bool = False  # OUT/episodes.jsonl of other settings: start over (True) or refuse (False)


# The dataset whose action units the worlds act in (the tabletop world is recorded as Bridge, the
# adapters' WidowX tasks are Bridge's): `load_policy`'s `dataset`.
WORLD_DATASET = "bridge_orig"


def _reuse(settings: ClosedLoopSettings):
    from ecot_jax.inference.decoding import reuse_mode, reuse_mode_names

    if settings.reasoning not in reuse_mode_names():
        raise ValueError(f"--reuse={settings.reasoning!r} is not one of {reuse_mode_names()}")
    return reuse_mode(settings.reasoning, freeze_every=settings.freeze_every)


def checkpoint_policy(directory: str, settings: ClosedLoopSettings):
    """A `LocalBatchPolicy` on the checkpoint in `directory` (`load_policy`, acting in
    `WORLD_DATASET` units unless `settings.unnorm_key` says otherwise)."""
    from ecot_jax.inference.batch_policy import LocalBatchPolicy
    from ecot_jax.inference.policy import load_policy

    if not Path(directory).exists():
        raise FileNotFoundError(f"checkpoint directory {directory} does not exist; train one with train.py "
                                "or pass --policy=expert")
    policy = load_policy(directory, unnorm_key=settings.unnorm_key, dataset=WORLD_DATASET, reuse=_reuse(settings),
                         step=settings.step, max_new_tokens=settings.max_new_tokens, dtype=settings.dtype,
                         constrain_actions=settings.constrain_actions)
    return LocalBatchPolicy(policy), policy.meta


def _suites(settings: ClosedLoopSettings, world: World) -> tuple[str, ...]:
    names = settings.suites
    if names == "all" or names == ("all",):
        return world.suites
    names = tuple(n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip())
    unknown = [n for n in names if n not in world.suites]
    if unknown or not names:
        raise ValueError(f"--suites: unknown suite(s) {unknown or names}; choose from {list(world.suites)} or 'all'")
    return names


def _views(settings: ClosedLoopSettings) -> tuple[str, ...]:
    if settings.view not in VIEW_CHOICES:
        raise ValueError(f"--view={settings.view!r} is not one of {sorted(VIEW_CHOICES)}")
    return VIEW_CHOICES[settings.view]


def _warm_up(policy, world: World, specs: list[EpisodeSpec], batch: int) -> float:
    """One full-batch act before the run, so the first compile is not counted in policy steps/s."""
    import time

    began = time.perf_counter()
    spec = specs[0]
    observation = world.make_env(spec.view).reset(spec.seed, spec.task)
    slots = list(range(min(batch, len(specs))))
    policy.reset(slots)
    policy.act(slots, [observation] * len(slots))
    policy.reset(slots)
    return time.perf_counter() - began


def _oracle_policy(local, scope: str, chain_layout: str, world: World):
    """envs -> the checkpoint's policy with the true chain forced each step (`synthetic.oracle_reasoning`)."""
    from ecot_jax.synthetic.oracle_reasoning import ORACLE_SCOPES, OracleReasoningPolicy

    if scope not in ORACLE_SCOPES:
        raise ValueError(f"--oracle_reasoning={scope!r} is not one of {ORACLE_SCOPES}")
    if world.name != "tabletop":
        raise ValueError(f"--oracle_reasoning reads the simulator's state: the built-in tabletop world only, not {world.name}")
    if chain_layout in (None, "none"):
        raise ValueError("--oracle_reasoning: this checkpoint writes no reasoning (chain_layout 'none')")
    return lambda envs: OracleReasoningPolicy(local, envs, scope, chain_layout)


def _run_policy(label: str, source: str | None, settings: ClosedLoopSettings, world: World,
                specs: list[EpisodeSpec], out_dir: Path) -> dict:
    if source is None:
        make_policy, described = world.make_expert, {"policy": "expert"}
    else:
        local, meta = checkpoint_policy(source, settings)
        make_policy = lambda envs: local  # noqa: E731  (one model for every view)
        if settings.oracle_reasoning:
            make_policy = _oracle_policy(local, settings.oracle_reasoning, meta.chain_layout, world)
        warm_up_s = _warm_up(local, world, specs, settings.batch)
        described = {"policy": "checkpoint", "checkpoint": str(source), "chain_layout": meta.chain_layout,
                     "step": meta.step, "unnorm_key": local.policy.unnorm_key, "reasoning": settings.reasoning,
                     "oracle_reasoning": settings.oracle_reasoning, "warm_up_s": warm_up_s}
    # What decides the episodes' outcomes: a rerun with the same ones resumes (OUT/episodes.jsonl).
    fingerprint = {"world": world.name, "policy": described.get("policy"), "checkpoint": described.get("checkpoint"),
                   "step": described.get("step"), "unnorm_key": described.get("unnorm_key"),
                   "reasoning": described.get("reasoning"), "freeze_every": settings.freeze_every,
                   "oracle_reasoning": described.get("oracle_reasoning"), "max_new_tokens": settings.max_new_tokens,
                   "dtype": settings.dtype, "constrain_actions": settings.constrain_actions}
    try:
        result = run_closed_loop(specs, world.make_env, make_policy, batch=settings.batch, max_steps=settings.max_steps,
                                 gif_episodes=settings.gif_episodes, out_dir=out_dir, progress=settings.progress,
                                 fingerprint=fingerprint, replace_other_run=settings.replace_other_run)
    except KeyboardInterrupt:
        print(f"interrupted: the finished episodes are kept in {Path(out_dir) / EPISODES_FILE}; rerun the same "
              "command to run the rest", file=sys.stderr, flush=True)
        raise
    finally:
        if source is not None:
            local.close()
    report = result.to_json(label=label, world=world.name, **described,
                            settings={k: v if not isinstance(v, tuple) else list(v)
                                      for k, v in dataclasses.asdict(settings).items()})
    write_results(result, out_dir, **{k: v for k, v in report.items() if k not in ("suites", "overall", "episodes")})
    return report


def run_closed_loop_eval(settings: ClosedLoopSettings, world: World | None = None) -> dict:
    """Run, write OUT/closed_loop.json (+ OUT/compare/ with `compare`) and OUT/index.html; print the table."""
    if settings.policy not in ("checkpoint", "expert"):
        raise ValueError(f"--policy={settings.policy!r} is not 'checkpoint' or 'expert'")
    if settings.policy == "checkpoint" and not settings.checkpoint:
        raise ValueError("--closed_loop needs --checkpoint=DIR, or --policy=expert for the scripted expert")
    if settings.episodes < 1:
        raise ValueError(f"--episodes must be >= 1 for the closed loop, got {settings.episodes}")
    from ecot_jax.error_boundary import check_output_dir

    # Every input and output path before the first episode: a bad --compare or --out must not
    # cost the first evaluation's time.
    for flag, source in (("--checkpoint", settings.checkpoint if settings.policy == "checkpoint" else None),
                         ("--compare", settings.compare if settings.compare != "expert" else None)):
        if source and not Path(source).is_dir():
            raise FileNotFoundError(f"{flag} {source}: checkpoint directory does not exist; train one with "
                                    "train.py, or pass expert for the scripted expert")
    check_output_dir(settings.out, "--out")
    world = world or world_for(settings.env)
    suites, views = _suites(settings, world), _views(settings)
    specs = [spec for view in views for suite in suites
             for spec in world.specs(suite, view, settings.episodes, settings.first_seed)]
    out = Path(settings.out)
    source = None if settings.policy == "expert" else settings.checkpoint
    label = "expert" if source is None else os.path.basename(os.path.normpath(source))
    report = _run_policy(label, source, settings, world, specs, out)
    other = None
    if settings.compare:
        other_source = None if settings.compare == "expert" else settings.compare
        other_label = "expert" if other_source is None else os.path.basename(os.path.normpath(other_source))
        if other_label == label:
            other_label = f"{other_label} (compare)"
        other = _run_policy(other_label, other_source, settings, world, specs, out / "compare")
    write_index(out, report, other)
    print(format_table(report["suites"], other["suites"] if other else None,
                       names=(label, other["label"] if other else "")))
    return report

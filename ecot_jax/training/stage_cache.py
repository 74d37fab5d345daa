"""The stages a config runs before its training (the vision stage, the language stage, the word
align stage): each turns the run's init checkpoint into a new one, written once under
`DATA_ROOT/checkpoints/` and reused after.

A stage's checkpoint is named after its init and a key of the stage's settings and version, so
stages chain (`openvla-mini-KEY-towers-KEY-language-KEY-words-KEY`) and any change to one stage's
settings remakes it and every stage after it:

>>> import dataclasses
>>> @dataclasses.dataclass(frozen=True)
... class Settings:
...     steps: int = 10
>>> stage_dir("runs/openvla-mini-abc", "towers", Settings(), 1, "data/world").as_posix()
'data/world/checkpoints/openvla-mini-abc-towers-5951ee6a0b'
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path


class StageStopped(Exception):
    """A stage was told to stop (a SIGTERM, by `should_stop`) before it finished; nothing was cached.
    The stages are deterministic, so a rerun makes the same checkpoint."""


def stage_dir(init_dir: str | Path, kind: str, settings, version: int, data_root: str | Path) -> Path:
    """`DATA_ROOT/checkpoints/INIT-KIND-KEY`: KEY hashes the init's name, the settings and the version."""
    identity = {"init": Path(init_dir).resolve().name, "settings": dataclasses.asdict(settings), "version": version}
    key = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:10]
    return Path(data_root) / "checkpoints" / f"{Path(init_dir).resolve().name}-{kind}-{key}"


def settings_from_config(settings_type, section):
    """A stage's settings dataclass from its config section (`config.word_align`, ...): each field
    the section has, as the field's type; a field it lacks keeps its default.

    >>> @dataclasses.dataclass(frozen=True)
    ... class Settings:
    ...     steps: int = 10
    ...     weight: float = 1.0
    >>> settings_from_config(Settings, {"steps": 3, "other": "x"})
    Settings(steps=3, weight=1.0)
    """
    return settings_type(**{f.name: type(f.default)(section[f.name]) for f in dataclasses.fields(settings_type)
                            if f.name in section})


def config_section(settings_type, **overrides):
    """The config section (a ConfigDict) of a stage: its settings' defaults with `overrides`.

    >>> @dataclasses.dataclass(frozen=True)
    ... class Settings:
    ...     steps: int = 10
    >>> config_section(Settings, steps=0).steps
    0
    """
    import ml_collections

    return ml_collections.ConfigDict({**dataclasses.asdict(settings_type()), **overrides})


def add_settings_arguments(parser, settings_type) -> None:
    """One `--NAME` command-line flag per settings field, with the field's default (booleans take
    true/false, 1/0, yes/no)."""
    for field in dataclasses.fields(settings_type):
        parse = (lambda v: v.lower() in ("1", "true", "yes")) if isinstance(field.default, bool) else type(field.default)
        parser.add_argument(f"--{field.name}", type=parse, default=field.default)


def settings_from_args(settings_type, args):
    """The settings the `add_settings_arguments` flags of `args` give."""
    return settings_type(**{f.name: getattr(args, f.name) for f in dataclasses.fields(settings_type)})


def stage_parser(description: str, settings_type, init_help: str, out_help: str):
    """The command line of a stage run on one checkpoint (`python -m ecot_jax.training.tower_pretrain`,
    the stage tools): --init, --out (must not exist), one flag per settings field, --verbose."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--init", required=True, help=init_help)
    parser.add_argument("--out", required=True, help=f"{out_help} (must not exist)")
    add_settings_arguments(parser, settings_type)
    parser.add_argument("--verbose", action="store_true")
    return parser


def parse_stage_args(parser, settings_type, argv):
    """`(args, settings)` from a `stage_parser` command line; an --out that exists is a usage error."""
    args = parser.parse_args(argv)
    if Path(args.out).exists():
        parser.error(f"--out {args.out} exists; pick a new directory")
    return args, settings_from_args(settings_type, args)


def write_stage_output(args, params: dict, meta, settings, report: dict, record: str) -> Path:
    """A stage run's checkpoint at `args.out`: `args.init` with `params`, `record` holding the
    settings and the stage's report (as a config's stage writes it)."""
    return write_checkpoint(args.out, params, meta, args.init, {"settings": dataclasses.asdict(settings), **report},
                            record=record)


def config_tokenizer(config, section: str):
    """The world's tokenizer a text-side stage (`section`) works in: `config.tokenizer`, loaded.
    Raises ValueError when the config names none."""
    from ecot_jax.text.tokenizer import load_tokenizer

    if not config.tokenizer:
        raise ValueError(f"config.{section}.steps > 0 needs config.tokenizer, the world's tokenizer directory "
                         f"(e.g. data/base_world/tokenizer); it is ''")
    return load_tokenizer(config.tokenizer)


def write_checkpoint(out_dir: str | Path, params: dict, meta, init_dir: str | Path, metrics: dict,
                     record: str = "tower_pretrain.json") -> Path:
    """The init checkpoint at `init_dir` with `params` (a stage's output): its `meta`, tokenizer and
    extras, plus `record` holding `metrics` (the stage's settings and held-out results). Atomic."""
    from ecot_jax.checkpoints import Checkpointer
    from ecot_jax.fileio import atomic_directory

    with Checkpointer(init_dir) as source:
        tokenizer, extras = source.tokenizer_dir, source.load_extras()
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as partial:
        with Checkpointer(partial) as ckpt:
            ckpt.save(0, params, meta, force=True)
            ckpt.wait()
            if tokenizer.is_dir():
                ckpt.save_tokenizer(tokenizer)
            if extras:
                ckpt.save_extras(extras)
        (Path(partial) / record).write_text(json.dumps(metrics, indent=1) + "\n")
    return out_dir


def cached_stage(config, section: str, kind: str, settings_type, version: int, make, what: str):
    """`config` itself when `config.<section>.steps` is 0 (or there is no such section); else a copy
    whose init_checkpoint is the stage's output: `make(params, meta, settings) -> (params, metrics)`
    run on the init now, unless the stage's checkpoint is cached. Prints one line saying which.
    `kind` names the stage in checkpoint names; `what` says what it did, for that line."""
    import jax

    from ecot_jax.checkpoints import load_checkpoint

    stage = config.get(section)
    if stage is None or int(stage.steps) <= 0:
        return config
    if not config.init_checkpoint:
        raise ValueError(f"config.{section}.steps > 0 trains on from config.init_checkpoint, which is ''; "
                         f"set an init checkpoint (e.g. generated:openvla) or {section}.steps=0")
    settings = settings_from_config(settings_type, stage)
    out = stage_dir(config.init_checkpoint, kind, settings, version, config.data.root)
    how = "cached"
    if not out.is_dir():
        if jax.process_count() > 1:
            raise RuntimeError(f"{kind} stage: {out} is missing; make it once with a single-process run of the same "
                               f"config before a multi-process run")
        params, meta = load_checkpoint(config.init_checkpoint)
        params, metrics = make(params, meta, settings)
        write_checkpoint(out, params, meta, config.init_checkpoint,
                         {"settings": dataclasses.asdict(settings), **metrics}, record=f"{section}.json")
        how = "made now"
    print(f"init_checkpoint: {out} ({how}: {config.init_checkpoint} with {what})", flush=True)
    resolved = copy.deepcopy(config)
    resolved.init_checkpoint_source = f"{config.init_checkpoint_source}; {kind} stage ({out.name})"
    resolved.init_checkpoint = str(out)
    return resolved

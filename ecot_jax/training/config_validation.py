"""Checks of a training config before a run starts: every value in range, every override key known.

`validate_config(config)` raises one `ConfigError` listing every bad value (key, value, what is
allowed); `check_override_keys(argv)` raises one for a `--config.KEY=...` that `base_config` does
not declare, with the nearest declared keys. Both run before JAX compiles anything:

>>> from ecot_jax.training.config_defaults import base_config
>>> config = base_config()
>>> config.checkpoint.every = 0
>>> validate_config(config)
Traceback (most recent call last):
...
ecot_jax.training.config_validation.ConfigError: bad config value:
  config.checkpoint.every=0: must be an integer >= 1 (save every N steps)
>>> near_keys("data.max_token", base_config())
['data.max_tokens']
"""

from __future__ import annotations

import difflib
import importlib.util
import os
from typing import Any, Sequence

import ml_collections

from ecot_jax.error_boundary import UserError


class ConfigError(UserError, ValueError):
    """A training config value or override key is invalid."""


def flat_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    """Every dotted key of `config`, nested dicts included (`data`, `data.max_tokens`, ...)."""
    keys = []
    for key, value in config.items():
        name = f"{prefix}{key}"
        keys.append(name)
        if isinstance(value, ml_collections.ConfigDict):
            keys.extend(flat_keys(value, name + "."))
    return keys


def near_keys(key: str, config: ml_collections.ConfigDict, n: int = 3) -> list[str]:
    return difflib.get_close_matches(key, flat_keys(config), n=n, cutoff=0.75)


def _has_key(config: Any, dotted: str) -> bool:
    node = config
    for part in dotted.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            return False
        node = node[part]
    return True


def config_spec(argv: Sequence[str], flag: str = "config") -> str | None:
    """The `--config=FILE[:VARIANT]` of `argv` (None when not given)."""
    spec = None
    for i, arg in enumerate(argv):
        if arg.startswith(f"--{flag}="):
            spec = arg.split("=", 1)[1]
        elif arg == f"--{flag}" and i + 1 < len(argv):
            spec = argv[i + 1]
    return spec


def load_config_spec(spec: str, flag: str = "config") -> ml_collections.ConfigDict:
    """`get_config(VARIANT)` of `FILE[:VARIANT]`, or one ConfigError naming the file: missing,
    a syntax error (with its line) or an unknown variant."""
    path, _, variant = spec.partition(":")
    if not path:
        raise ConfigError(f"--{flag}={spec!r} names no file; pass --{flag}=configs/NAME.py[:VARIANT]")
    if not os.path.isfile(path):
        here = os.path.dirname(path) or "."
        shipped = sorted(f for f in os.listdir(here) if f.endswith(".py")) if os.path.isdir(here) else []
        listing = f"; the .py files in {here}: {', '.join(shipped)}" if shipped else ""
        raise ConfigError(f"--{flag}: config file {path} does not exist{listing}")
    module_spec = importlib.util.spec_from_file_location("_ecot_config_for_key_check", path)
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except SyntaxError as error:
        raise ConfigError(f"--{flag}: config file {path} line {error.lineno}: {error.msg}; fix the file "
                          f"({(error.text or '').strip()!r:.80})") from None
    if not callable(getattr(module, "get_config", None)):
        raise ConfigError(f"--{flag}: config file {path} defines no get_config(variant) function")
    try:
        return module.get_config(variant) if variant else module.get_config()
    except ValueError as error:  # apply_variant's unknown variant, or the file's own check
        raise ConfigError(f"--{flag}={spec}: {error}") from None


def check_config_spec(argv: Sequence[str], flag: str = "config") -> None:
    """Loads `--config` once before absl does, so a missing file, a syntax error or an unknown
    variant is one ConfigError (absl's parser turns them into a traceback)."""
    spec = config_spec(argv, flag)
    if spec is not None:
        load_config_spec(spec, flag)


def config_keys_help(argv: Sequence[str], flag: str = "config") -> str:
    """What `--help` adds: every key of the given `--config` with its value, or how to list them."""
    spec = config_spec(argv, flag)
    if spec is None:
        return (f"\nConfig keys: every --{flag}.KEY=VALUE override names a key of the config file. List a "
                f"config's keys and values with --{flag}=FILE[:VARIANT] --help, e.g.\n"
                f"  python train.py --{flag}=configs/finetune_oxe.py:tiny --help")
    config = load_config_spec(spec, flag)
    lines = [f"\nConfig keys of {spec} (override any with --{flag}.KEY=VALUE):"]
    for key in flat_keys(config):
        value = _get(config, key)
        if not isinstance(value, ml_collections.ConfigDict):
            lines.append(f"  {key} = {value!r}")
    return "\n".join(lines)


def check_override_keys(argv: Sequence[str], flag: str = "config") -> None:
    """Raises ConfigError for an override `--config.KEY[=V]` whose KEY the config does not declare."""
    spec = config_spec(argv, flag)
    overrides = [arg[len(f"--{flag}."):].split("=", 1)[0] for arg in argv if arg.startswith(f"--{flag}.")]
    if spec is None or not overrides:
        return
    config = load_config_spec(spec, flag)
    for key in overrides:
        if not _has_key(config, key):
            near = near_keys(key, config)
            hint = f"did you mean {', '.join(f'--{flag}.{k}' for k in near)}? " if near else ""
            raise ConfigError(f"unknown config key --{flag}.{key} (config {spec}); {hint}every key is declared with "
                              "its default in ecot_jax/training/config_defaults.py::base_config")


def _problems(config: ml_collections.ConfigDict) -> list[str]:
    from ecot_jax.checkpoints.meta import NORMALIZATIONS
    from ecot_jax.models.configs import DTYPES, MODEL_SIZES, REMAT_POLICIES
    from ecot_jax.text.chains import LAYOUTS
    from ecot_jax.text.prompts import PROMPT_STYLES
    from ecot_jax.training.config_defaults import GENERATED_INIT
    from ecot_jax.training.optimizer import SCHEDULES

    problems = []

    def need(ok: bool, key: str, rule: str) -> None:
        if not ok:
            problems.append(f"config.{key}={_get(config, key)!r}: {rule}")

    def integer(key: str, minimum: int, rule: str) -> None:
        value = _get(config, key)
        need(isinstance(value, int) and not isinstance(value, bool) and value >= minimum, key,
             f"must be an integer >= {minimum} ({rule})")

    def choice(key: str, allowed) -> None:
        need(_get(config, key) in allowed, key, f"must be one of {sorted(allowed)}")

    integer("num_steps", 1, "training steps")
    integer("checkpoint.every", 1, "save every N steps")
    integer("logging.every", 1, "log every N steps")
    integer("checkpoint.max_to_keep", 0, "0 keeps every step")
    integer("checkpoint.keep_every", 0, "0 = off")
    integer("data_restart_every", -1, "0 = at every checkpoint, -1 = never")
    need(isinstance(_get(config, "checkpoint.data_state"), bool), "checkpoint.data_state", "must be True or False")
    integer("data.global_batch_size", 1, "examples per step over all hosts")
    integer("data.max_tokens", 1, "tokens per row")
    integer("optimizer.grad_accum_steps", 1, "micro-batches per step")
    integer("optimizer.warmup_steps", 0, "linear warm-up steps")
    integer("data.action_window", 1, "frames of action context")
    integer("data.future_action_horizon", 0, "future actions predicted")
    integer("data.synthetic_episodes", 0, "0 = the default synthetic world")
    integer("data.synthetic_vlm_rows", 0, "0 = the synthetic world size's own vision-language rows")
    integer("final_closed_loop.episodes", 0, "0 = no closed loop after training")
    integer("final_closed_loop.max_steps", 0, "0 = the env's time limit")
    integer("final_closed_loop.gif_episodes", 0, "episode GIFs per suite")
    integer("tower_pretrain.steps", 0, "vision-stage steps; 0 = none")
    integer("tower_pretrain.batch", 1, "rendered frames per vision-stage step")
    integer("tower_pretrain.frames", 1, "frames rendered for the vision stage")
    integer("tower_pretrain.seed", 0, "the vision stage's render and sampling seed")
    stage_lr = _get(config, "tower_pretrain.learning_rate")
    need(isinstance(stage_lr, (int, float)) and stage_lr > 0, "tower_pretrain.learning_rate", "must be > 0")
    integer("language_stage.steps", 0, "language-stage steps; 0 = none")
    integer("language_stage.rows", 401, "scenes written as text for the language stage (400 are held out)")
    integer("language_stage.batch", 1, "rows per language-stage step")
    integer("language_stage.max_len", 16, "tokens per language-stage row")
    integer("language_stage.seed", 0, "the language stage's scene and sampling seed")
    integer("word_align.steps", 0, "word-align steps; 0 = none")
    integer("word_align.frames", 1, "frames rendered for the word align stage")
    integer("word_align.batch", 1, "rendered frames per word-align step")
    integer("word_align.seed", 0, "the word align stage's render and init seed")
    for name in ("language_stage.learning_rate", "word_align.learning_rate"):
        value = _get(config, name)
        need(isinstance(value, (int, float)) and value > 0, name, "must be > 0")
    weight = _get(config, "word_align.where_weight")
    need(isinstance(weight, (int, float)) and weight >= 0, "word_align.where_weight",
         "must be >= 0 (0: the tokens carry the words only)")
    fraction = _get(config, "data.robot_fraction")
    need(isinstance(fraction, (int, float)) and 0 < fraction <= 1, "data.robot_fraction",
         "must be in (0, 1]: the robot share of every batch (0.75 = robot : vision-language 3:1; "
         "a run with no robot rows trains no actions)")
    if isinstance(fraction, (int, float)) and 0 < fraction < 1 and not _get(config, "data.vlm_json"):
        problems.append(f"config.data.robot_fraction={fraction!r} < 1 asks for vision-language rows but "
                        "config.data.vlm_json is empty: set it, or robot_fraction=1.0")
    noise = _get(config, "data.synthetic_action_noise")
    need(isinstance(noise, (int, float)) and not isinstance(noise, bool) and noise >= 0, "data.synthetic_action_noise",
         "must be a number >= 0 (the recovery data's noise std in the expert's full steps; 0 = none)")
    dropout = _get(config, "data.reasoning_dropout")
    need(isinstance(dropout, (int, float)) and 0 <= dropout <= 1, "data.reasoning_dropout", "must be in [0, 1]")
    lr = _get(config, "optimizer.learning_rate")
    need(isinstance(lr, (int, float)) and lr >= 0, "optimizer.learning_rate", "must be >= 0")
    choice("optimizer.schedule", SCHEDULES)
    choice("data.chain_layout", LAYOUTS)
    choice("data.prompt_style", PROMPT_STYLES)
    choice("data.normalization", NORMALIZATIONS)
    choice("data.reasoning_join", ("raw_step", "reference"))
    choice("model.size", MODEL_SIZES)
    choice("model.dtype", DTYPES)
    choice("model.param_dtype", DTYPES)
    choice("model.remat_policy", REMAT_POLICIES)
    init = _get(config, "init_checkpoint")
    if isinstance(init, str) and init.startswith("generated:") and init != GENERATED_INIT:
        problems.append(f"config.init_checkpoint={init!r}: the one generated checkpoint is {GENERATED_INIT!r} (a random-init "
                        "OpenVLA checkpoint of config.model.size); else give a checkpoint dir, or '' for a random init")
    if init == GENERATED_INIT and not _get(config, "tokenizer"):
        problems.append(f"config.tokenizer='': init_checkpoint={GENERATED_INIT!r} puts the run's tokenizer into the "
                        "checkpoint it generates; set config.tokenizer (the synthetic world's is ROOT/tokenizer)")
    budget = _get(config, "data.ram_budget_gb")
    need(isinstance(budget, (int, float)) and budget > 0, "data.ram_budget_gb", "must be > 0 (GB of host RAM for caches)")
    batch, accum = _get(config, "data.global_batch_size"), _get(config, "optimizer.grad_accum_steps")
    if isinstance(batch, int) and isinstance(accum, int) and accum >= 1 and batch % accum:
        problems.append(f"config.data.global_batch_size={batch} does not divide into "
                        f"config.optimizer.grad_accum_steps={accum} micro-batches")
    return problems


def _get(config: ml_collections.ConfigDict, dotted: str) -> Any:
    node = config
    for part in dotted.split("."):
        node = node[part]
    return node


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Raises one ConfigError listing every out-of-range or unknown value of `config`."""
    problems = _problems(config)
    if problems:
        raise ConfigError("bad config value" + ("s" if len(problems) > 1 else "") + ":\n  " + "\n  ".join(problems))

"""The training loop: inputs, state (resume > init checkpoint > random), data, steps, logs, saves.

The init checkpoint of the `:tiny` variants is generated and imported at start (`generated_init`).

    result = train(get_config("tiny"), workdir="runs/tiny")   # what `train.py` runs
    result.step, result.metrics["loss"]

Owns the run's life cycle and its guarantees:
- resume: a workdir with checkpoints continues from its latest complete step (orbax only lists
  finalised steps, so a `kill -9` mid-save loses at most the steps since the last checkpoint);
- determinism: the data stream restarts every `data_restart_every` steps (default: at every
  checkpoint; -1: never) with a seed made from (seed, step), in an uninterrupted run too; a resume
  at step k restores the step's data state (`checkpoint.data_state`: tf.data's iterator checkpoint,
  saved per process beside the step), else restarts at the last restart point and skips the batches
  since on the host (`data_stream`, one printed line says which), so it sees exactly the batches of
  the uninterrupted run and reaches the same params at the same step;
- SIGTERM (pre-emption): finish the current step, save, and return `stopped_by_signal` (train.py
  then exits 75, "pre-empted at step N; re-run to resume");
- a NaN/Inf loss stops the run with `NonFiniteLossError` before anything after it is saved (this and
  the other stops with one clear message, SIGTERM, a full disk, the token budget: `run_guards`);
- integrity: a damaged latest step is skipped (warning) for the newest intact one, which it
  resumes from; the damaged steps move to WORKDIR/corrupt/ (ecot_jax.checkpoints);
- resume checks: the saved run's config against this one (`ecot_jax.training.resume`): refused
  when the model, vocabulary or recorded meaning differ, a warning for anything else; metrics.jsonl
  rows past the resumed step (logged after its last checkpoint by the run that was killed) are dropped;
- config checks before anything starts (`config_validation`), and a stop when the token budget
  drops every row of the first batch (a loud warning when it drops or truncates most of them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from ecot_jax.checkpoints import CheckpointIntegrityError, CheckpointMeta, Checkpointer, CheckpointSource, load_checkpoint
from ecot_jax.checkpoints.lock import WorkdirLock
from ecot_jax.fileio import atomic_path
from ecot_jax.models import lora as lora_lib
from ecot_jax.models.configs import VLAConfig, get_model_config
from ecot_jax.models.vla import VLA
from ecot_jax.training import config_defaults, flops, mesh as mesh_lib, optimizer as optimizer_lib
from ecot_jax.training import config_validation, data_stream, generated_init, resume as resume_lib
from ecot_jax.training import language_stage, train_step as step_lib, tower_pretrain, word_align
from ecot_jax.training.stage_cache import StageStopped
from ecot_jax.training.metric_logging import MetricLogger, drop_records_after
from ecot_jax.training.metrics import MetricAccumulator
from ecot_jax.training.run_guards import (SigtermFlag, check_finite, check_token_budget, disk_full_as_user_error,
                                           tree_bytes)

TOWERS = ("dino", "siglip")


@dataclasses.dataclass
class TrainResult:
    step: int                      # the last step trained (== num_steps unless stopped early)
    metrics: dict[str, float]      # the last logged metrics
    stopped_by_signal: bool
    workdir: str


data_seed = data_stream.data_seed  # re-exported: callers and docs name it here


def _jsonable(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {str(k): _jsonable(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_jsonable(v) for v in tree]
    if isinstance(tree, (np.ndarray, np.generic)):
        return tree.tolist()
    return tree


def prepare_inputs(config: ml_collections.ConfigDict, config_name: str) -> None:
    """Generate the synthetic world if the run uses it; otherwise fail early on missing files."""
    from ecot_jax.synthetic import ensure_if_synthetic

    ensure_if_synthetic(config.data)
    config_defaults.check_required_files(config, config_name)


def model_config(config: ml_collections.ConfigDict) -> VLAConfig:
    """The init checkpoint's model (if any) else the named size, with the run's dtypes and remat."""
    if config.init_checkpoint:
        with Checkpointer(config.init_checkpoint) as checkpoint:
            base = checkpoint.checkpoint_meta().model
    else:
        base = get_model_config(config.model.size)
    base = base.replace(dtype=config.model.dtype, param_dtype=config.model.param_dtype,
                        remat_policy=config.model.remat_policy)
    lora = config.model.lora
    return lora_lib.with_lora(base, rank=int(lora.rank), alpha=float(lora.alpha), dropout=float(lora.dropout),
                              targets=lora.targets)


def _with_shardings(shapes: Any, shardings: Any) -> Any:
    return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings)


def train(config: ml_collections.ConfigDict, workdir: str, config_name: str = "the config") -> TrainResult:
    """Runs (or resumes) `config` in `workdir` until `config.num_steps`, holding the workdir's lock
    (`WorkdirLock`: a second run on the same workdir is refused at once)."""
    with SigtermFlag() as sigterm:  # from the very start: a SIGTERM during start-up is honoured too
        workdir = os.path.abspath(workdir)
        lock = WorkdirLock(workdir, what="--workdir") if jax.process_index() == 0 else contextlib.nullcontext()
        with lock:  # before any work; multi-host: process 0 speaks for the run
            return _train(config, workdir, config_name, sigterm)


def _stopped_in_start_up(workdir: str) -> TrainResult:
    """A SIGTERM before the first step: nothing new to save; the workdir's newest step stands."""
    steps = sorted(int(name) for name in os.listdir(workdir) if name.isdigit()) if os.path.isdir(workdir) else []
    return TrainResult(step=steps[-1] if steps else 0, metrics={}, stopped_by_signal=True, workdir=workdir)


def _check_workdir(config: ml_collections.ConfigDict, workdir: str) -> None:
    init = config.init_checkpoint
    if init and not init.startswith("generated:") and os.path.realpath(init) == os.path.realpath(workdir):
        raise config_validation.ConfigError(
            f"--workdir {workdir} is the checkpoint the run starts from (config.init_checkpoint={init}): training "
            "there would write over it. Choose a new --workdir.")


def _saved_run_meta(checkpointer: Checkpointer) -> CheckpointMeta | None:
    """The meta of the newest step whose meta is readable (a damaged step is skipped by restore too)."""
    for step in reversed(checkpointer.all_steps()):
        try:
            return checkpointer.checkpoint_meta(step)
        except CheckpointIntegrityError:
            continue
    return None


def _check_resume(checkpointer: Checkpointer, config: ml_collections.ConfigDict, vla_config: VLAConfig,
                  tokenizer) -> list[str]:
    """Refuses (ResumeConfigError) or returns the allowed differences from the saved run."""
    saved = _saved_run_meta(checkpointer)
    if saved is None:
        return []
    saved_vocab = None
    if checkpointer.tokenizer_dir.is_dir():
        from ecot_jax.text.tokenizer import load_tokenizer
        saved_vocab = load_tokenizer(checkpointer.tokenizer_dir).get_vocab()
    return resume_lib.check_resume(str(checkpointer.directory), saved.step, saved.config,
                                   json.loads(config.to_json_best_effort()), saved.model, vla_config,
                                   saved_vocab, tokenizer.get_vocab())


def _copy_init_extras(config: ml_collections.ConfigDict, checkpointer: Checkpointer) -> None:
    """An imported init checkpoint's unused HF tensors go with the run, so its export stays exact."""
    if not config.init_checkpoint or checkpointer.extras_path.exists() or jax.process_index() != 0:
        return
    source = os.path.join(config.init_checkpoint, os.path.basename(checkpointer.extras_path))
    if os.path.isfile(source):
        with atomic_path(checkpointer.extras_path) as tmp:
            shutil.copyfile(source, tmp)


def _train(config: ml_collections.ConfigDict, workdir: str, config_name: str, sigterm: "SigtermFlag") -> TrainResult:
    config_validation.validate_config(config)
    if sigterm.raised:
        return _stopped_in_start_up(workdir)
    _check_workdir(config, workdir)
    prepare_inputs(config, config_name)
    config = generated_init.resolve_init_checkpoint(config)  # "generated:openvla" or a HF folder -> its import
    try:  # the stages before training, each on the last one's output; a SIGTERM stops one within a step
        for ensure in (tower_pretrain.ensure_pretrained_towers, language_stage.ensure_language_stage,
                       word_align.ensure_word_align):
            config = ensure(config, should_stop=lambda: sigterm.raised)
    except StageStopped as stopped:
        print(f"{stopped}; rerun the same command to make it again and train", flush=True)
        return _stopped_in_start_up(workdir)
    if sigterm.raised:  # during the world's generation or the init's import
        return _stopped_in_start_up(workdir)
    _check_workdir(config, workdir)  # the generated checkpoint's cached dir, now that it is known
    mesh = mesh_lib.mesh_from_config(config.mesh)
    vla_config = model_config(config)
    model = VLA(vla_config)
    from ecot_jax.data.loader import batcher_from_config  # TensorFlow: only once needed

    batcher = batcher_from_config(config)
    tokenizer, action_tokenizer = batcher.tokenizer, batcher.action_tokenizer

    params_shape = step_lib.params_shape(model)
    frozen = tuple(config.optimizer.frozen)
    use_lora = vla_config.llm.lora_rank > 0
    # LoRA trains the adapters only: everything else is frozen and holds no optimizer state.
    trainable = (lora_lib.adapter_mask(params_shape) if use_lora
                 else optimizer_lib.trainable_mask(params_shape, frozen))
    tx, schedule = optimizer_lib.make_optimizer(config.optimizer, int(config.num_steps), params_shape,
                                                trainable=trainable if use_lora else None)
    shape = step_lib.state_shape(model, tx, params_shape)
    shardings = step_lib.state_shardings(shape, mesh, int(config.mesh.min_shard_elements))

    checkpointer = Checkpointer(workdir, max_to_keep=int(config.checkpoint.max_to_keep) or None,
                                keep_every=int(config.checkpoint.keep_every) or None,
                                async_save=bool(config.checkpoint.async_save))
    resume_step = checkpointer.latest_step()
    config_changes = []
    if resume_step is not None:
        config_changes = _check_resume(checkpointer, config, vla_config, tokenizer)
        resume_step, params, opt_state, _ = checkpointer.restore(  # the newest intact step
            params_target=_with_shardings(shape.params, shardings.params),
            opt_state_target=_with_shardings(shape.opt_state, shardings.opt_state))
        damaged = [s for s in checkpointer.all_steps() if s > resume_step]
        if damaged:
            where = checkpointer.quarantine(damaged)
            print(f"WARNING: checkpoint steps {damaged} of {workdir} failed their integrity check; resuming from "
                  f"step {resume_step} (the damaged steps were moved to {where})", file=sys.stderr, flush=True)
        state = step_lib.TrainState(step=jax.device_put(jnp.int32(resume_step), shardings.step),
                                    params=params, opt_state=opt_state)
        source = f"resumed from step {resume_step} of {workdir}"
    elif config.init_checkpoint:
        target = _with_shardings(shape.params, shardings.params)
        params, _ = load_checkpoint(config.init_checkpoint,
                                    params_target=lora_lib.without_adapters(target) if use_lora else target)
        if use_lora:  # the base checkpoint has no adapters: start them fresh (B = 0: the base model exactly)
            params = lora_lib.with_adapters(params, lora_lib.init_adapters(
                target, jax.random.fold_in(jax.random.key(config.seed), 1), vla_config.llm.lora_rank))
        state = step_lib.init_state(model, tx, jax.random.key(config.seed), shardings, params=params)
        source = f"initialised from {config.init_checkpoint}"
    else:
        state = step_lib.init_state(model, tx, jax.random.key(config.seed), shardings)
        source = f"random init (seed {config.seed})"
    start_step = resume_step or 0
    if jax.process_index() == 0 and not checkpointer.tokenizer_dir.exists():
        checkpointer.save_tokenizer(tokenizer)
    _copy_init_extras(config, checkpointer)
    if sigterm.any_process():  # before the data stream and the first compile: nothing new to save
        checkpointer.wait()
        checkpointer.close()
        return TrainResult(step=start_step, metrics={}, stopped_by_signal=True, workdir=workdir)

    restart_every = data_stream.restart_every(config)  # 0 = never
    loader = data_stream.open_stream(config, batcher, mesh, start_step,
                                     checkpointer=checkpointer if resume_step is not None else None)
    batches = iter(loader)
    step_fn = step_lib.make_train_step(model, tx, schedule, mesh, shardings,
                                       grad_accum_steps=int(config.optimizer.grad_accum_steps),
                                       num_datasets=len(loader.dataset_names), action_tokenizer=action_tokenizer,
                                       trainable=trainable,
                                       dropout_rng=jax.random.key(config.seed) if vla_config.llm.lora_dropout else None)
    meta = CheckpointMeta(model=vla_config, prompt_style=config.data.prompt_style, chain_layout=config.data.chain_layout,
                          norm_stats=_jsonable(loader.dataset_statistics), normalization=config.data.normalization,
                          config=json.loads(config.to_json_best_effort()),
                          source=CheckpointSource.training(f"train.py {config.name} ({source})"))

    num_steps = int(config.num_steps)
    log_dir = os.path.join(workdir, "logs")
    if jax.process_index() == 0:
        dropped_rows = drop_records_after(os.path.join(log_dir, "metrics.jsonl"), start_step)
    logger = MetricLogger(config, log_dir, start_step=start_step, num_steps=num_steps)
    logger.message(f"{config.name}: {source}; mesh {dict(mesh.shape)}; {num_steps} steps; workdir {workdir}")
    if jax.process_index() == 0 and dropped_rows:
        logger.message(f"metrics.jsonl: dropped {dropped_rows} rows past step {start_step} (logged after the last "
                       "checkpoint by the run that stopped; they are logged again)")
    if config_changes:
        logger.message(f"WARNING: resuming with a config that differs from the saved run's (a change of seed, data "
                       f"or optimizer makes results differ from an uninterrupted run): {'; '.join(config_changes)}")
    peak, peak_source = flops.peak_tflops_per_device(float(config.logging.peak_tflops_per_device))
    total_peak = peak * (1 if jax.devices()[0].platform == "cpu" else jax.device_count())  # CPU: one shared pool
    accumulator, last_metrics = MetricAccumulator(), {}
    step, previous_metrics, stopped = start_step, None, False
    interval_start, interval_steps = None, 0
    batch_size = int(config.data.global_batch_size)

    last_saved = [resume_step]

    def save(at_step: int) -> None:
        if last_saved[0] != at_step:
            with disk_full_as_user_error(workdir, at_step, lambda: tree_bytes((state.params, state.opt_state)),
                                         lambda: last_saved[0]):
                data_stream.save_stream(config, loader, checkpointer, at_step)  # before the step is listed
                checkpointer.save(at_step, state.params, meta, state.opt_state, force=True)
            last_saved[0] = at_step

    try:
        while step < num_steps:
            if sigterm.any_process():
                logger.message(f"SIGTERM: saving step {step} and exiting")
                save(step)
                stopped = True
                break
            batch = next(batches)
            if step == start_step:  # before the first step compiles
                check_token_budget(loader.counters, batch, config)
            state, metrics = step_fn(state, batch)
            step += 1
            accumulator.add(metrics)
            if previous_metrics is not None:  # one step behind, so the host never stalls the device
                check_finite(step - 1, previous_metrics, checkpointer)
            previous_metrics = metrics
            if interval_start is None:  # the first step compiles (or follows a restart): clock from its end
                jax.block_until_ready(metrics)
                interval_start, interval_steps = time.perf_counter(), 0
            else:
                interval_steps += 1
            logger.advance(step)
            is_last = step == num_steps
            if step % int(config.logging.every) == 0 or is_last:
                check_finite(step, previous_metrics, checkpointer)
                summary = accumulator.summary(loader.dataset_names)
                if interval_steps:
                    elapsed = time.perf_counter() - interval_start
                    step_time = elapsed / interval_steps
                    text_len = int(batch["tokens"].shape[1])
                    examples_per_s = batch_size / step_time
                    summary.update(step_time=step_time, examples_per_s=examples_per_s,
                                   tokens_per_s=summary.get("tokens_per_batch", 0.0) / step_time,
                                   mfu=flops.train_flops_per_example(vla_config, text_len, set(TOWERS) <= set(frozen))
                                   * examples_per_s / (total_peak * 1e12))
                interval_start, interval_steps = time.perf_counter(), 0
                logger.log(step, summary)
                last_metrics = summary
            if step % int(config.checkpoint.every) == 0 or is_last:
                check_finite(step, previous_metrics, checkpointer)
                save(step)
            if data_stream.is_restart_point(step, restart_every) and not is_last:  # as a resume here would
                loader.close()
                loader = data_stream.open_stream(config, batcher, mesh, step)
                batches = iter(loader)
                interval_start, interval_steps = None, 0  # throughput counts training, not restarts
    finally:
        loader.close()
        checkpointer.wait()
        checkpointer.close()
        logger.close()
    if stopped:
        logger.message(f"pre-empted at step {step}; re-run to resume")
    else:
        logger.message(f"done at step {step}; MFU peak: {peak:.3g} TFLOP/s per device ({peak_source})")
    return TrainResult(step=step, metrics=last_metrics, stopped_by_signal=stopped, workdir=workdir)

"""Where training metrics go: a console progress bar with ETA and throughput, a JSONL log,
TensorBoard (tensorboardX) and, when installed and asked for, Weights & Biases.

Only process 0 writes. Every record is `{"step": int, **metrics}` with float values, e.g.
`{"step": 100, "loss": 2.31, "action_accuracy": 0.41, "examples_per_s": 12.5, "mfu": 0.31}`;
`read_jsonl(path)` gives them back as a list.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import jax
import tqdm

from ecot_jax.fileio import atomic_path

CONSOLE_KEYS = ("loss", "action_accuracy", "action_l1", "reasoning_accuracy", "examples_per_s", "mfu")


def read_jsonl(path: str) -> list[dict[str, Any]]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def drop_records_after(path: str, step: int) -> int:
    """Rewrites the JSONL log at `path` without its records past `step` (and any half-written last
    line); returns how many were dropped. A resumed run logs those steps again, so the log keeps
    one record per step."""
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        lines = f.read().split("\n")
    kept, dropped = [], 0
    for line in lines:
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # the line a kill cut short
            dropped += 1
            continue
        if int(record.get("step", 0)) > step:
            dropped += 1
        else:
            kept.append(line)
    if dropped:
        with atomic_path(path) as tmp, open(tmp, "w") as f:
            f.write("".join(line + "\n" for line in kept))
    return dropped


def _wandb(config, log_dir: str):
    try:
        import wandb
    except ImportError as error:
        raise ImportError("config.logging.wandb is True but wandb is not installed: `pip install wandb`, "
                          "or run with --config.logging.wandb=False") from error
    return wandb.init(project=config.logging.wandb_project, name=config.name, dir=log_dir,
                      config=json.loads(config.to_json_best_effort()))


class MetricLogger:
    """`log(step, metrics)` at each log interval; `advance(step, loss)` after every step."""

    def __init__(self, config, log_dir: str, *, start_step: int, num_steps: int):
        self.enabled = jax.process_index() == 0
        self.jsonl_path = os.path.join(log_dir, "metrics.jsonl")
        self._jsonl = self._tb = self._wandb = None
        self._bar = None
        if not self.enabled:
            return
        os.makedirs(log_dir, exist_ok=True)
        self._jsonl = open(self.jsonl_path, "a")
        if config.logging.tensorboard:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(os.path.join(log_dir, "tensorboard"))
        if config.logging.wandb:
            self._wandb = _wandb(config, log_dir)
        self._bar = tqdm.tqdm(total=num_steps, initial=start_step, desc=config.name, unit="step",
                              dynamic_ncols=True, smoothing=0.1)

    def advance(self, step: int) -> None:
        if self._bar is not None:
            self._bar.update(step - self._bar.n)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        self._jsonl.write(json.dumps(record, allow_nan=True) + "\n")
        self._jsonl.flush()
        if self._tb is not None:
            for key, value in metrics.items():
                if math.isfinite(value):
                    self._tb.add_scalar(key, value, step)
            self._tb.flush()
        if self._wandb is not None:
            self._wandb.log(metrics, step=step)
        shown = {k: f"{metrics[k]:.4g}" for k in CONSOLE_KEYS if k in metrics}
        self._bar.set_postfix(shown, refresh=False)
        self._bar.write(f"step {step}: " + " ".join(f"{k}={v}" for k, v in shown.items()))

    def message(self, text: str) -> None:
        if self.enabled:
            (self._bar.write if self._bar is not None else print)(text)

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()

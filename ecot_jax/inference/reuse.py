"""Reasoning-reuse modes of `ECoTPolicy` and the background reasoner of the async mode.

- `EveryStep()`: a full chain from `TASK:` at every step (the ECoT paper's default).
- `Freeze(every=5)`: a full chain every `every` steps; in between the previous chain's high-level
  part (everything before ` MOVE REASONING:`) is forced and only the rest is generated.
- `Async()`: a second generator in a background thread keeps producing full chains from the
  newest observation; each foreground step forces the newest chain's high-level part.
- `Speculative()`: a full chain every step, decoded speculatively with the previous step's answer
  as the draft (`ecot_jax.inference.speculative`): lossless (greedy: the same tokens as
  `EveryStep`; sampling: the same distribution), faster where consecutive chains repeat.

>>> Freeze(every=5).regenerate(step_index=10), Freeze(every=5).regenerate(step_index=11)
(True, False)
>>> reuse_mode("speculative"), reuse_mode("freeze", freeze_every=3)
(Speculative(chunk=16, ngram=3), Freeze(every=3))
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np


@dataclasses.dataclass(frozen=True)
class EveryStep:
    def regenerate(self, step_index: int) -> bool:
        return True


@dataclasses.dataclass(frozen=True)
class Freeze:
    every: int = 5

    def __post_init__(self):
        if self.every < 1:
            raise ValueError(f"Freeze: every must be >= 1 step, got {self.every}")

    def regenerate(self, step_index: int) -> bool:
        return step_index % self.every == 0


@dataclasses.dataclass(frozen=True)
class Async:
    """Foreground steps force the high-level part of the newest background chain."""


@dataclasses.dataclass(frozen=True)
class Speculative:
    """Every step in full, with the previous answer as a speculative draft: `chunk` tokens per
    verify pass, `ngram` matching tokens to re-align with the draft after a disagreement."""

    chunk: int = 16
    ngram: int = 3

    def __post_init__(self):
        if self.chunk < 2 or self.ngram < 1:
            raise ValueError(f"Speculative: chunk must be >= 2 and ngram >= 1, got chunk={self.chunk}, ngram={self.ngram}")

    def regenerate(self, step_index: int) -> bool:
        return True

    def sampler_options(self) -> dict:
        return {"draft_chunk": self.chunk, "draft_ngram": self.ngram}


ReuseMode = EveryStep | Freeze | Async | Speculative
REUSE_MODE_NAMES = ("every_step", "freeze", "async", "speculative")


def reuse_mode(name: str, *, freeze_every: int = 5, chunk: int = 16, ngram: int = 3) -> ReuseMode:
    """The reuse mode called `name` (one of `REUSE_MODE_NAMES`), for command lines and configs."""
    if name == "every_step":
        return EveryStep()
    if name == "freeze":
        return Freeze(freeze_every)
    if name == "async":
        return Async()
    if name == "speculative":
        return Speculative(chunk, ngram)
    raise ValueError(f"unknown reuse mode {name!r}; choose one of {REUSE_MODE_NAMES}")


class BackgroundReasoner:
    """A thread that regenerates full chains from the newest observation with its own generator.

    `observe` hands over the newest (image, instruction); `latest(instruction)` returns the newest
    finished `Generation` made for that instruction (None before the first one). JAX arrays are
    immutable, so both threads may read the same params.
    """

    def __init__(self, generator):
        self.generator = generator
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._observation: tuple[np.ndarray, str, int] | None = None
        self._latest: dict[str, object] = {}
        self._version = 0
        self.chains_generated = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ecot-async-reasoner", daemon=True)
        self._thread.start()

    def observe(self, image: np.ndarray, instruction: str) -> None:
        with self._lock:
            self._version += 1
            self._observation = (np.array(image, copy=True), instruction, self._version)
        self._wake.set()

    def latest(self, instruction: str):
        self._raise_if_failed()
        with self._lock:
            return self._latest.get(instruction)

    def offer(self, instruction: str, generation) -> None:
        """Record a chain generated elsewhere (the foreground's first full chain)."""
        with self._lock:
            self._latest.setdefault(instruction, generation)

    def wait_for_new(self, count: int, timeout_s: float = 60.0) -> bool:
        """Blocks until at least `count` chains were generated in the background (tests, benchmarks)."""
        deadline = time.monotonic() + timeout_s
        while self.chains_generated < count and time.monotonic() < deadline:
            self._raise_if_failed()
            time.sleep(0.005)
        return self.chains_generated >= count

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=120)

    def _raise_if_failed(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"the async background reasoner failed: {self.error!r}") from self.error

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.wait(timeout=0.05)
                self._wake.clear()
                with self._lock:
                    observation = self._observation
                if observation is None or self._stop.is_set():
                    continue
                image, instruction, version = observation
                [generation] = self.generator.generate(image[None], [instruction], [self.generator.full_prefix])
                with self._lock:
                    self._latest[instruction] = generation
                    self.chains_generated += 1
                    newer = self._version != version
                if newer:  # keep going while the foreground keeps stepping
                    self._wake.set()
        except BaseException as error:  # surfaced to the foreground by latest()
            self.error = error

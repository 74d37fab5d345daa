"""Batch inference for evaluation: many (image, instruction) frames through one `ChainGenerator`
in fixed-size batches (the last one padded by repeating a row), so one compiled program serves
the whole run.

Example (a sketch, not run)::

    runner = BatchRunner(generator, batch_size=8)
    generations = runner.run(images, instructions)       # list[Generation], one per frame
    runner.generation_s, runner.batches
    # -> (12.3, 5)
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from ecot_jax.inference.generation import ChainGenerator, Generation


class BatchRunner:
    def __init__(self, generator: ChainGenerator, batch_size: int = 8):
        if batch_size < 1:
            raise ValueError(f"BatchRunner: batch_size must be >= 1, got {batch_size}")
        self.generator, self.batch_size = generator, batch_size
        self.generation_s = 0.0  # wall time inside generate (tokenizing, sampling, decoding)
        self.batches = 0

    def run(self, images: Sequence[np.ndarray], instructions: Sequence[str], prefixes: Sequence[str] | None = None,
            *, on_batch: Callable[[int], None] | None = None) -> list[Generation]:
        """One `Generation` per frame, in order; `prefixes` default to a fresh answer (`TASK:`)."""
        if len(images) != len(instructions):
            raise ValueError(f"BatchRunner.run: {len(images)} images but {len(instructions)} instructions")
        prefixes = [self.generator.full_prefix] * len(images) if prefixes is None else list(prefixes)
        out: list[Generation] = []
        for start in range(0, len(images), self.batch_size):
            rows = list(range(start, min(start + self.batch_size, len(images))))
            padded = rows + [rows[-1]] * (self.batch_size - len(rows))
            began = time.perf_counter()
            generations = self.generator.generate(np.stack([images[i] for i in padded]),
                                                  [instructions[i] for i in padded], [prefixes[i] for i in padded])
            self.generation_s += time.perf_counter() - began
            self.batches += 1
            out.extend(generations[:len(rows)])
            if on_batch is not None:
                on_batch(len(rows))
        return out

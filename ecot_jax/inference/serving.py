"""Batched serving: many clients' policy steps through one `ECoTPolicy.step_batch` call.

`SessionPool` maps each client-chosen session id to a slot of one `ECoTPolicy` (its per-slot
episode state: step counter, frozen or background chain, correction), so stateful reuse modes stay
per robot. `StepBatcher` collects the requests that arrive within a short window (`window_s`, a
few ms) into one batch and runs it as one `step_batch` call (one sampler call, padded to a power
of two so only a few programs compile): every-step sessions and sessions reusing a frozen chain
batch together (each row has its own forced prefix). One session never has two steps in one
batch: its second request waits for the next batch, so each episode's steps stay in order.

    pool = SessionPool(policy, max_sessions=64)            # policy: an ECoTPolicy
    batcher = StepBatcher(pool, window_s=0.005, max_batch=32).start()
    [request] = batcher.submit([StepRequest("robot-1", image, "put the cup in the bowl")])
    request.output.action                                  # f32[7], as policy.step would give
"""

from __future__ import annotations

import collections
import dataclasses
import sys
import threading
import time
from typing import Sequence

import jax
import numpy as np

from ecot_jax.inference.policy import ECoTPolicy, PolicyOutput
from ecot_jax.inference.reuse import padded_batch

DEFAULT_SESSION = "default"


@dataclasses.dataclass
class StepRequest:
    session: str
    image: np.ndarray  # uint8[H, W, 3]
    instruction: str
    output: PolicyOutput | None = None
    error: BaseException | None = None
    refused: bool = False  # `error` is this request's own fault (e.g. a prompt past the context): a 400
    batch_size: int = 0  # rows of the generate call that served it (padding included)
    done: threading.Event = dataclasses.field(default_factory=threading.Event)


class SessionPool:
    """Session ids -> slots of one `ECoTPolicy` (`step_batch`); the least recently used session
    is dropped beyond `max_sessions`.

    The `default` session is slot 0 (so `policy.step_index` is what a single-robot client sees).
    `lock` guards every state change: the batcher holds it while a batch runs, `reset`/`correct`
    take it in between.
    """

    def __init__(self, policy: ECoTPolicy, max_sessions: int = 256):
        if max_sessions < 1:
            raise ValueError(f"SessionPool: max_sessions must be >= 1, got {max_sessions}")
        self.policy, self.max_sessions = policy, max_sessions
        self.lock = threading.RLock()
        self._slots: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._free: list[int] = []
        self._next_slot = 1
        self.evicted = 0

    def slot(self, session: str) -> int:
        """The policy slot of `session`; a new episode on first use."""
        with self.lock:
            if session in self._slots:
                self._slots.move_to_end(session)
                return self._slots[session]
            while len(self._slots) >= self.max_sessions:
                old, slot = self._slots.popitem(last=False)
                self.policy.reset([slot])
                if slot:
                    self._free.append(slot)
                self.evicted += 1
                print(f"warning: session {old!r} dropped (more than --max_sessions={self.max_sessions} sessions); "
                      "its next step starts a new episode", file=sys.stderr, flush=True)
            if session == DEFAULT_SESSION:
                slot = 0
            elif self._free:
                slot = self._free.pop()
            else:
                slot, self._next_slot = self._next_slot, self._next_slot + 1
            self.policy.reset([slot])
            self._slots[session] = slot
            return slot

    def step_index(self, session: str) -> int:
        """Steps taken in `session`'s episode."""
        with self.lock:
            return self.policy._slot(self.slot(session)).step_index

    def reset(self, session: str) -> None:
        with self.lock:
            self.policy.reset([self.slot(session)])

    def correct(self, session: str, text: str, *, hold_steps: int, scope: str) -> None:
        with self.lock:
            self.policy.correct(text, hold_steps=hold_steps, scope=scope, slot=self.slot(session))

    def __len__(self) -> int:
        return len(self._slots)

    def close(self) -> None:
        with self.lock:
            self.policy.reset(list(self._slots.values()))
            self._slots.clear()


class StepBatcher:
    """A worker thread that turns queued `StepRequest`s into batched generator calls."""

    def __init__(self, pool: SessionPool, *, window_s: float = 0.005, max_batch: int = 32):
        if max_batch < 1:
            raise ValueError(f"StepBatcher: max_batch must be >= 1, got {max_batch}")
        if not 0 <= window_s <= 1:
            raise ValueError(f"StepBatcher: window_s must be within [0, 1] seconds, got {window_s}")
        self.pool, self.window_s, self.max_batch = pool, window_s, max_batch
        self._queue: collections.deque[StepRequest] = collections.deque()
        self._ready = threading.Condition()
        self._stop = False
        self.batches_run = 0
        self.steps_served = 0
        self._thread = threading.Thread(target=self._run, name="ecot-step-batcher", daemon=True)

    def start(self) -> "StepBatcher":
        self._thread.start()
        return self

    def submit(self, requests: Sequence[StepRequest], timeout_s: float | None = None) -> list[StepRequest]:
        """Queue `requests` together (they may still be split over batches) and wait for them."""
        with self._ready:
            if self._stop:
                raise RuntimeError("the step batcher is closed")
            self._queue.extend(requests)
            self._ready.notify()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for request in requests:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not request.done.wait(left):
                raise TimeoutError(f"the policy did not answer within {timeout_s} s")
        return list(requests)

    def close(self) -> None:
        with self._ready:
            self._stop = True
            self._ready.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=60)
        for request in self._queue:
            request.error = RuntimeError("the server shut down before this step ran")
            request.done.set()

    # -- the worker -------------------------------------------------------------------------------
    def _take_batch(self) -> list[StepRequest]:
        """Waits for a first request, then collects for `window_s`; at most one step per session."""
        with self._ready:
            while not self._queue and not self._stop:
                self._ready.wait()
            if self._stop:
                return []
            deadline = time.monotonic() + self.window_s
            while len(self._queue) < self.max_batch and not self._stop:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._ready.wait(left)
            batch, later, sessions = [], collections.deque(), set()
            while self._queue and len(batch) < self.max_batch:
                request = self._queue.popleft()
                (later if request.session in sessions else batch).append(request)
                sessions.add(request.session)
            self._queue.extendleft(reversed(later))
            return batch

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if not batch:
                return
            try:
                self._run_batch(batch)
            except BaseException as error:  # the policy failed: every waiting client hears why
                for request in batch:
                    if request.error is None:
                        request.error = error
            for request in batch:
                request.done.set()

    def _refuse_bad_prompts(self, batch: list[StepRequest]) -> list[StepRequest]:
        """The requests whose prompt the generator accepts; the others are answered with their
        error, so one client's instruction cannot fail the steps of the clients batched with it."""
        generator = self.pool.policy.generator
        check = getattr(generator, "checked_prompt_ids", None)  # the policy's own prompt checks, where present
        if check is None:
            return batch
        accepted = []
        for request in batch:
            try:
                check([request.instruction], [generator.full_prefix])
                accepted.append(request)
            except ValueError as error:
                request.error, request.refused = error, True
        return accepted

    def _run_batch(self, batch: list[StepRequest]) -> None:
        batch = self._refuse_bad_prompts(batch)
        if not batch:
            return
        with self.pool.lock:
            slots = [self.pool.slot(request.session) for request in batch]
            rng = jax.random.fold_in(jax.random.key(0), self.batches_run)
            outputs = self.pool.policy.step_batch(slots, [r.image for r in batch], [r.instruction for r in batch],
                                                  rng=rng)
            size = padded_batch(len(batch))
            for request, output in zip(batch, outputs):
                request.output, request.batch_size = output, size
            self.batches_run += 1
            self.steps_served += len(batch)

"""Batched serving: many clients' policy steps through one `ChainGenerator` call.

`SessionPool` keeps one episode state (an `ECoTPolicy` sharing the loaded model and its compiled
programs) per client-chosen session id, so stateful reuse modes (freeze, async, corrections) stay
per robot. `StepBatcher` collects the requests that arrive within a short window (`window_s`, a
few ms) into one batch, padded to a power-of-two size so only a handful of programs compile, and
runs it as one `generate` call: sessions in every-step mode and sessions reusing a frozen chain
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

DEFAULT_SESSION = "default"


@dataclasses.dataclass
class StepRequest:
    session: str
    image: np.ndarray  # uint8[H, W, 3]
    instruction: str
    output: PolicyOutput | None = None
    error: BaseException | None = None
    batch_size: int = 0  # rows of the generate call that served it (padding included)
    done: threading.Event = dataclasses.field(default_factory=threading.Event)


class SessionPool:
    """Episode state per session id; the least recently used session is dropped beyond `max_sessions`.

    The `default` session is `policy` itself (so `policy.step_index` is what a single-robot
    client sees); others are `policy.with_options()` copies made on first use. `lock` guards every
    state change: the batcher holds it while a batch runs, `reset`/`correct` take it in between.
    """

    def __init__(self, policy: ECoTPolicy, max_sessions: int = 256):
        if max_sessions < 1:
            raise ValueError(f"SessionPool: max_sessions must be >= 1, got {max_sessions}")
        self.policy, self.max_sessions = policy, max_sessions
        self.lock = threading.RLock()
        self._sessions: collections.OrderedDict[str, ECoTPolicy] = collections.OrderedDict()
        self.evicted = 0

    def get(self, session: str) -> ECoTPolicy:
        with self.lock:
            if session in self._sessions:
                self._sessions.move_to_end(session)
                return self._sessions[session]
            while len(self._sessions) >= self.max_sessions:
                old, state = self._sessions.popitem(last=False)
                if state is not self.policy:
                    state.close()
                self.evicted += 1
                print(f"warning: session {old!r} dropped (more than --max_sessions={self.max_sessions} sessions); "
                      "its next step starts a new episode", file=sys.stderr, flush=True)
            state = self.policy if session == DEFAULT_SESSION else self.policy.with_options()
            if state is self.policy:
                state.reset()
            self._sessions[session] = state
            return state

    def reset(self, session: str) -> None:
        with self.lock:
            self.get(session).reset()

    def correct(self, session: str, text: str, *, hold_steps: int, scope: str) -> None:
        with self.lock:
            self.get(session).correct(text, hold_steps=hold_steps, scope=scope)

    def __len__(self) -> int:
        return len(self._sessions)

    def close(self) -> None:
        with self.lock:
            for state in self._sessions.values():
                state.close()
            self._sessions.clear()


def default_batch_sizes(max_batch: int) -> tuple[int, ...]:
    """Powers of two below `max_batch`, then `max_batch`: the sizes a batch is padded to.

    >>> default_batch_sizes(32), default_batch_sizes(6)
    ((1, 2, 4, 8, 16, 32), (1, 2, 4, 6))
    """
    sizes = [1]
    while sizes[-1] * 2 < max_batch:
        sizes.append(sizes[-1] * 2)
    return tuple(sorted(set(sizes + [max_batch])))


def padded_batch_size(rows: int, batch_sizes: Sequence[int]) -> int:
    """The smallest compiled batch size that holds `rows` requests.

    >>> [padded_batch_size(n, (1, 2, 4, 8)) for n in (1, 2, 3, 5, 8)]
    [1, 2, 4, 8, 8]
    """
    return min(size for size in batch_sizes if size >= rows)


class StepBatcher:
    """A worker thread that turns queued `StepRequest`s into batched generator calls."""

    def __init__(self, pool: SessionPool, *, window_s: float = 0.005, max_batch: int = 32,
                 batch_sizes: Sequence[int] | None = None):
        if max_batch < 1:
            raise ValueError(f"StepBatcher: max_batch must be >= 1, got {max_batch}")
        # Every size compiles its own programs: a few sizes bound the compiles, padding the rest.
        self.batch_sizes = tuple(sorted(set(batch_sizes))) if batch_sizes else default_batch_sizes(max_batch)
        if self.batch_sizes[0] < 1 or self.batch_sizes[-1] != max_batch:
            raise ValueError(f"StepBatcher: batch_sizes {self.batch_sizes} must be >= 1 and end at max_batch "
                             f"{max_batch}")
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
                    request.error = error
            for request in batch:
                request.done.set()

    def _run_batch(self, batch: list[StepRequest]) -> None:
        with self.pool.lock:
            start = time.perf_counter()
            states = [self.pool.get(request.session) for request in batch]
            plans = [state.begin_step(request.image, request.instruction) for state, request in zip(states, batch)]
            size = padded_batch_size(len(batch), self.batch_sizes)
            rows = list(range(len(batch))) + [len(batch) - 1] * (size - len(batch))  # pad by repeating a row
            generator = self.pool.policy.generator
            rng = jax.random.fold_in(jax.random.key(0), self.batches_run)
            generations = generator.generate([batch[i].image for i in rows], [batch[i].instruction for i in rows],
                                             [plans[i][0] for i in rows], rng=rng)
            for request, state, (_, source), generation in zip(batch, states, plans, generations):
                request.output = state.end_step(generation, source, request.instruction, start)
                request.batch_size = size
            self.batches_run += 1
            self.steps_served += len(batch)

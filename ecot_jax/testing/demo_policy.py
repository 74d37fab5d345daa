"""One loaded policy on the memorised demo checkpoint per process, so the test modules that need
it share its compiled programs (each `Sampler` compiles its own) instead of compiling again."""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=None)
def demo_policy(max_new_tokens: int = 160, unnorm_key: str = "bridge_orig"):
    """`ECoTPolicy` (every-step, greedy) on `demo_checkpoint()`; callers use their own slots or
    `with_options()` copies, never its slot state across tests."""
    from ecot_jax.inference.policy import ECoTPolicy
    from ecot_jax.testing.random_checkpoint import demo_checkpoint

    directory, _ = demo_checkpoint()
    return ECoTPolicy.from_checkpoint(directory, unnorm_key=unnorm_key, max_new_tokens=max_new_tokens)

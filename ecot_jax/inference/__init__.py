"""Inference: the KV-cache sampler, the ECoT policy (freeze / async / correction), batch runs, server.

Modules: `samplers` (greedy / temperature / top-p rules), `sampler` (prefill + while_loop decode), `speculative` (the draft-verify decode),
`generation` (prompts -> decoded chains and actions), `reuse` (reuse modes, background reasoner),
`policy` (`ECoTPolicy`), `intervention` (LLM-built corrections), `batch` (evaluation batches),
`server` / `client` (HTTP), `random_checkpoint` (random or memorised checkpoints for tests and demos).
"""

from ecot_jax.inference.policy import ECoTPolicy, PolicyOutput
from ecot_jax.inference.reuse import Async, EveryStep, Freeze, Speculative
from ecot_jax.inference.sampler import SampleOutput, Sampler
from ecot_jax.inference.samplers import Greedy, Temperature, TopP

__all__ = ["Async", "ECoTPolicy", "EveryStep", "Freeze", "Greedy", "PolicyOutput", "SampleOutput", "Sampler",
           "Speculative", "Temperature", "TopP"]

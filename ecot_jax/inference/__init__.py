"""Inference: the KV-cache sampler, the ECoT policy (freeze / async / correction), batch runs, server.

Modules: `samplers` (greedy / temperature / top-p rules), `sampler` (prefill + while_loop decode),
`generation` (prompts -> decoded chains and actions), `reuse` (reuse modes, background reasoner),
`policy` (`ECoTPolicy`), `intervention` (LLM-built corrections), `batch` (evaluation batches),
`server` (HTTP). Nothing is imported here, so `ecot_jax.inference.client` (the compatibility name of
the JAX-free `ecot_jax.client.http`) stays free of JAX.
"""

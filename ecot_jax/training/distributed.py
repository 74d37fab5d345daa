"""Multi-host start-up: `jax.distributed.initialize()` when the command line or environment asks.

Asked for by `--coordinator_address` / `--num_processes` / `--process_id`, by the environment
variables `JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`, or by
`--distributed=auto` (cluster auto-detection: TPU pods, SLURM, ...). Must run before any other
JAX call. Example, two processes on one machine:

    JAX_COORDINATOR_ADDRESS=127.0.0.1:12345 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 python train.py ...
    JAX_COORDINATOR_ADDRESS=127.0.0.1:12345 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 python train.py ...
"""

from __future__ import annotations

import os

import jax


def maybe_initialize(coordinator_address: str = "", num_processes: int = 0, process_id: int = -1,
                     auto: bool = False) -> bool:
    """Initialises the distributed runtime if asked; returns whether it did."""
    coordinator_address = coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    num_processes = num_processes or int(os.environ.get("JAX_NUM_PROCESSES", "0"))
    if process_id < 0:
        process_id = int(os.environ.get("JAX_PROCESS_ID", "-1"))
    if auto and not coordinator_address:
        jax.distributed.initialize()
        return True
    if not coordinator_address:
        return False
    if num_processes <= 0 or process_id < 0:
        raise ValueError(f"multi-host run asked for (coordinator {coordinator_address}) but the number of processes "
                         f"({num_processes}) or this process id ({process_id}) is missing: pass --num_processes and "
                         "--process_id, or set JAX_NUM_PROCESSES and JAX_PROCESS_ID")
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id)
    return True

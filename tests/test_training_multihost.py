"""Multi-host: two CPU processes on 127.0.0.1 (4 devices each, one 8-device mesh) train with the
same losses as one process with 8 devices. Run as a script, this file is one such process:

    JAX_COORDINATOR_ADDRESS=127.0.0.1:12345 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \
        python tests/test_training_multihost.py --worker
"""

import argparse
import json
import os
import socket
import subprocess
import sys

import numpy as np

NUM_STEPS = 2


def losses_on_all_devices(num_steps: int = NUM_STEPS) -> list[float]:
    """The train step of tests/test_training_step.py over every device of every process."""
    import jax

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from test_training_step import build, host_batch  # the same model, optimizer and batches

    from ecot_jax.training import sharding

    model, mesh, state, step = build(jax.devices(), data=2)
    losses = []
    for i in range(num_steps):
        state, metrics = step(state, sharding.global_batch_from_host(host_batch(i), mesh))
        loss = np.asarray(metrics["loss"].addressable_data(0))  # replicated: every process holds it
        losses.append(float(loss[0] / loss[1]))
    return losses


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_losses_of_one():
    port = free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_COORDINATOR_BIND_ADDRESS=f"127.0.0.1:{port}",
               JAX_NUM_PROCESSES="2")
    workers = [subprocess.Popen([sys.executable, __file__, "--worker"], env=dict(env, JAX_PROCESS_ID=str(i)),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:  # wait for both: process 0 may finish while process 1 still shuts the runtime down
        results = [worker.communicate(timeout=400) for worker in workers]
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
    outputs = []
    for worker, (out, err) in zip(workers, results):
        assert worker.returncode == 0, err[-3000:]
        outputs.append(json.loads(out.strip().splitlines()[-1]))
    assert outputs[0]["process_count"] == 2 and outputs[0]["device_count"] == 8
    assert outputs[0]["losses"] == outputs[1]["losses"]
    import jax
    assert jax.device_count() == 8  # conftest's 8 simulated devices in this one process
    np.testing.assert_allclose(outputs[0]["losses"], losses_on_all_devices(), rtol=1e-5)


def _worker() -> None:
    from ecot_jax.training import distributed

    assert distributed.maybe_initialize(), "the environment names no coordinator"
    import jax
    losses = losses_on_all_devices()
    print(json.dumps({"process_count": jax.process_count(), "device_count": jax.device_count(), "losses": losses}))


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--worker", action="store_true")
    if parser.parse_args().worker:
        _worker()

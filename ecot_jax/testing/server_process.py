"""A policy server in a process of its own (`python -m ecot_jax.inference.server`), for tests and
benches that need the real command line, a real port and no JAX in the caller's process.

    with ServerProcess(checkpoint_dir, "--max_batch", "8") as server:
        PolicyClient(server.url).health()
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time

_SERVING = re.compile(r"serving .* on (http://\S+)")


class ServerProcess:
    def __init__(self, checkpoint, *flags: str, start_timeout_s: float = 600.0, env: dict | None = None):
        self.command = [sys.executable, "-m", "ecot_jax.inference.server", "--checkpoint", os.fspath(checkpoint),
                        "--port", "0", *flags]
        self.start_timeout_s = start_timeout_s
        self.env = dict(os.environ if env is None else env)
        self.url: str | None = None
        self.stderr_lines: list[str] = []

    def __enter__(self) -> "ServerProcess":
        self.process = subprocess.Popen(self.command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                                        env=self.env)
        found = threading.Event()

        def read():  # keeps draining stderr so the server never blocks on a full pipe
            for line in self.process.stderr:
                self.stderr_lines.append(line)
                match = _SERVING.search(line)
                if match and self.url is None:
                    self.url = match.group(1)
                    found.set()
            found.set()

        threading.Thread(target=read, daemon=True).start()
        began = time.monotonic()
        while not found.wait(0.2):
            if time.monotonic() - began > self.start_timeout_s:
                self.__exit__(None, None, None)
                raise TimeoutError(f"the server did not start within {self.start_timeout_s} s: "
                                   f"{''.join(self.stderr_lines)[-2000:]}")
        if self.url is None:
            self.__exit__(None, None, None)
            raise RuntimeError(f"the server exited ({self.process.returncode}): {''.join(self.stderr_lines)[-2000:]}")
        return self

    def __exit__(self, *exc) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=30)

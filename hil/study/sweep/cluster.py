"""A Dask cluster on this machine, as a user starts one: ``dask scheduler`` and
``dask worker`` processes on loopback (no nanny: a worker is one process, and a
killed one stays dead). For ``hil sweep bench`` and the tests; a real cluster is
started by hand (README)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["LoopbackCluster"]


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackCluster:
    """A scheduler and ``workers`` single-threaded workers (context manager);
    ``address`` is the scheduler's, ``workers`` the worker processes."""

    def __init__(self, workers: int = 2, log: Path | None = None, timeout_s: float = 60.0):
        self.n = int(workers)
        self.port = _free_tcp_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.log_path = log
        self.timeout_s = timeout_s
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    def __enter__(self) -> "LoopbackCluster":
        out = open(self.log_path, "w") if self.log_path else subprocess.DEVNULL
        env = dict(os.environ)
        try:
            self.scheduler = subprocess.Popen(
                [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                 str(self.port), "--no-dashboard"], stdout=out, stderr=out, env=env)
            self.workers = [subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", self.address, "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--name", f"w{i}"], stdout=out, stderr=out,
                env=env) for i in range(self.n)]
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self) -> None:
        from distributed import Client

        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                with Client(self.address, timeout="5s") as c:
                    if len(c.scheduler_info()["workers"]) >= self.n:
                        return
            except OSError:
                pass
            dead = any(p.poll() is not None for p in [self.scheduler, *self.workers])
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"the loopback Dask cluster did not come up in "
                                   f"{self.timeout_s:g} s ({self.address}; see "
                                   f"{self.log_path or 'its log'})")
            time.sleep(0.3)

    def worker_pids(self) -> list[int]:
        return [w.pid for w in self.workers if w.poll() is None]

    def stop(self) -> None:
        procs = [p for p in [*self.workers, self.scheduler] if p is not None]
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def __exit__(self, *exc) -> None:
        self.stop()

"""A real Dask cluster for tests: a ``dask scheduler`` process and ``dask worker`` processes on 127.0.0.1.

Started with the command-line tools a user runs (not a LocalCluster), each worker single-threaded and
without a nanny, so that killing a worker's process kills the worker for good.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from tests.ports import free_port

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 60.0  # the bound of every wait below
_POLL_S = 0.2


def _dask_command() -> list[str]:
    found = shutil.which("dask")
    if found is None:
        pytest.skip("the `dask` command (distributed) is not installed")
    return [found]


class DaskCluster:
    """``dask scheduler`` and `n_workers` ``dask worker`` processes; a context manager.

    Attributes
    ----------
    address : str
        ``tcp://127.0.0.1:PORT`` of the scheduler.
    workers : list of subprocess.Popen
    """

    def __init__(self, n_workers: int = 2, *, env: dict[str, str] | None = None, log_dir: Path | None = None) -> None:
        self.n_workers = n_workers
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
                    **(env or {})}
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.log_dir = log_dir
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    def _spawn(self, args: list[str], name: str) -> subprocess.Popen:
        out = subprocess.DEVNULL if self.log_dir is None else open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115
        return subprocess.Popen([*_dask_command(), *args], env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                cwd=REPO, start_new_session=True)

    def __enter__(self) -> DaskCluster:
        self.scheduler = self._spawn(["scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                      "--dashboard-address", f"127.0.0.1:{free_port()}"], "scheduler")
        for i in range(self.n_workers):
            self.add_worker(f"w{i}")
        self.wait_for_workers(self.n_workers)
        return self

    def add_worker(self, name: str) -> subprocess.Popen:
        worker = self._spawn(["worker", self.address, "--nthreads", "1", "--nworkers", "1", "--no-nanny",
                              "--host", "127.0.0.1", "--name", name, "--no-dashboard", "--death-timeout", "60"], name)
        self.workers.append(worker)
        return worker

    def client(self):
        from distributed import Client

        return Client(self.address, timeout="30s", set_as_default=False)

    def wait_for_workers(self, n: int) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.scheduler.poll() is not None:
                raise RuntimeError(f"dask scheduler exited with {self.scheduler.returncode}")
            try:
                with self.client() as client:
                    client.wait_for_workers(n, timeout=START_TIMEOUT_S)
                    return
            except OSError:
                time.sleep(_POLL_S)
        raise RuntimeError(f"the test cluster did not get {n} workers in {START_TIMEOUT_S} s")

    def kill_worker(self, index: int) -> None:
        """SIGKILL worker `index` (no nanny: it stays dead)."""
        self.workers[index].send_signal(signal.SIGKILL)
        self.workers[index].wait(timeout=START_TIMEOUT_S)

    def __exit__(self, *exc_info) -> None:
        for process in [*self.workers, self.scheduler]:
            if process is not None and process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in [*self.workers, self.scheduler]:
            if process is None:
                continue
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(timeout=15)


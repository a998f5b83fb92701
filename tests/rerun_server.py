"""A real Rerun gRPC server on 127.0.0.1 that saves what it receives: for the live view's tests and benchmark."""

from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path
from tests.ports import free_port, stop


class ServerError(RuntimeError):
    """The server could not be started (no ``rerun`` binary, it exited, or it did not listen)."""


def rerun_binary() -> Path:
    """The ``rerun`` program of the installed rerun-sdk; ServerError when there is none."""
    try:
        import rerun_cli
    except ImportError:
        raise ServerError("no rerun_cli (the rerun-sdk's CLI)") from None
    binary = Path(rerun_cli.__file__).parent / "rerun"
    if not binary.is_file():
        raise ServerError(f"no rerun binary at {binary}")
    return binary


class GrpcServer:
    """``rerun --serve-grpc --bind 127.0.0.1 --save SAVED`` on a free port, listening when constructed."""

    LISTEN_TIMEOUT_S = 20.0

    def __init__(self, saved: Path) -> None:
        self.port, self.saved = free_port(), saved
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        self.process = subprocess.Popen(
            [str(rerun_binary()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(self.port), "--save", str(saved)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + self.LISTEN_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise ServerError(f"rerun --serve-grpc exited with {self.process.returncode}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1.0).close()
                return
            except OSError:
                time.sleep(0.1)
        self.stop()
        raise ServerError(f"rerun --serve-grpc did not listen within {self.LISTEN_TIMEOUT_S:g} s")

    def stop(self) -> None:
        stop(self.process)

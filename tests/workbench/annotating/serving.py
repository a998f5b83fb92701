"""Start ``workbench annotate``'s labelling page in a real process, for the page's and the server's tests."""

from __future__ import annotations

import contextlib
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
URL_LINE = re.compile(r"labelling page: (http://\S+)")
START_TIMEOUT_S = 120.0  # a cold start imports OpenCV and Rerun; bounded all the same


@contextlib.contextmanager
def start_page(session: Path, root: Path, *extra_args: object, env: dict | None = None
               ) -> Iterator[tuple[subprocess.Popen, str]]:
    """``workbench annotate SESSION --annotations ROOT --no-browser`` in a subprocess: (process, page URL).

    The process is stopped with SIGTERM at the end (SIGKILL if it does not
    stop within a bounded wait); a test may stop or kill it first.
    """
    command = [sys.executable, "-m", "workbench.cli", "annotate", str(session), "--annotations", str(root),
               "--no-browser", *map(str, extra_args)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               cwd=REPO, env={**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"})
    try:
        yield process, _wait_for_url(process)
    finally:
        stop(process)


def _wait_for_url(process: subprocess.Popen) -> str:
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + START_TIMEOUT_S
    seen = []
    while time.monotonic() < deadline:
        if not selector.select(timeout=max(0.0, deadline - time.monotonic())):
            break
        line = process.stdout.readline()
        if not line:
            break
        seen.append(line)
        found = URL_LINE.search(line)
        if found:
            return found.group(1)
    process.kill()
    _, err = process.communicate(timeout=30)
    raise AssertionError(f"the page did not start: {''.join(seen)}{err}")


def stop(process: subprocess.Popen, *, timeout_s: float = 60.0) -> tuple[str, str]:
    """SIGTERM, then wait (bounded); what the process printed after its URL line."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        out, err = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate(timeout=30)
    return out or "", err or ""

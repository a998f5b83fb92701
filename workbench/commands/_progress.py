"""The progress bar every long command shows: one look, one place."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeRemainingColumn


@contextlib.contextmanager
def progress_bar(label: str, total: int | None) -> Iterator[tuple[Progress, TaskID]]:
    """A rich progress bar on stderr, silent when stderr is not a terminal (pipes, tests, CI logs).

    Parameters
    ----------
    label : str
        What is being done, e.g. ``"detecting"``.
    total : int or None
        Steps to the end (None: unknown).
    """
    console = Console(stderr=True)
    columns = (TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not console.is_terminal, transient=True) as progress:
        yield progress, progress.add_task(label, total=total)

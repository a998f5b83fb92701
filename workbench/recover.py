"""``workbench recover``: rewrite every complete frame of a truncated session into a complete file."""

from __future__ import annotations

from pathlib import Path

import typer

from .session import recover as recover_session


def recover(
    session: Path = typer.Argument(..., help="A truncated session (e.g. recordings/walk.mcap.partial)."),
    output: Path = typer.Option(..., "-o", "--output", help="The complete session to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
) -> None:
    """Rewrite every complete frame of SESSION into a complete file at OUTPUT."""
    report = recover_session(session, output, overwrite=overwrite)
    state = "complete already" if report.complete_source else "truncated"
    span = ""
    if report.frames:
        span = f", {(report.last_time_ns - report.first_time_ns) / 1e9:.3f} s"
    typer.echo(f"{session} ({state}): recovered {report.frames} frames{span} -> {output}")

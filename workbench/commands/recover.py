"""``workbench recover``: rewrite every complete frame of a truncated or damaged session into a complete file."""

from __future__ import annotations

from pathlib import Path

import typer

from workbench.store.session import SessionReader
from workbench.store.session import recover as recover_session


def recover(
    session: Path = typer.Argument(..., help="A truncated or damaged session (e.g. recordings/walk.mcap.partial)."),
    output: Path = typer.Option(..., "-o", "--output", help="The complete session to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
) -> None:
    """Rewrite every complete frame of SESSION into a complete file at OUTPUT."""
    damaged_calibration = SessionReader(session).calibration_damaged
    report = recover_session(session, output, overwrite=overwrite)
    state = "complete already" if report.complete_source else "truncated"
    if report.complete_source and report.damaged_chunks:
        state = "damaged"
    span = ""
    if report.frames:
        span = f", {(report.last_time_ns - report.first_time_ns) / 1e9:.3f} s"
    damage = ""
    if report.damaged_chunks:
        chunks = f"{report.damaged_chunks} damaged chunk{'s' if report.damaged_chunks != 1 else ''}"
        lost = f"lost frames {_ranges(report.lost_frames)} ({chunks})" if report.lost_frames else f"skipped {chunks}"
        damage = f"; {lost}"
    typer.echo(f"{session} ({state}): recovered {report.frames} frames{span} -> {output}{damage}")
    if damaged_calibration:
        typer.echo(f"warning: the calibration attachment of {session} is damaged (its CRC does not match) and was not "
                   f"copied: {output} has no calibration; give the rig's with --calibration FILE where a command "
                   "needs it", err=True)


def _ranges(indices: tuple[int, ...]) -> str:
    """Increasing frame indices as runs: ``13-24, 40``."""
    runs: list[list[int]] = []
    for index in indices:
        if runs and index == runs[-1][1] + 1:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)

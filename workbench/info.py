"""``workbench info``: what a session holds, and whether the file is complete."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from .session import SessionReader


def info(session: Path = typer.Argument(..., help="A session file (.mcap, or a .mcap.partial left by a crash).")) -> None:
    """Frames, duration, size, fps, drops, the calibration, and whether the file is complete."""
    with SessionReader(session) as reader:
        rows = _rows(reader)
    table = Table(title=str(session), show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    for field, value in rows:
        table.add_row(field, value)
    Console().print(table)


def _rows(reader: SessionReader) -> list[tuple[str, str]]:
    n_frames, first_ns, last_ns = _scan(reader)
    rows = [("frames", str(n_frames))]
    if n_frames:
        rows.append(("duration", f"{(last_ns - first_ns) / 1e9:.3f} s"))
    meta = reader.info
    if meta is not None:
        rows += [
            ("size", f"{meta.image_shape[1]}x{meta.image_shape[0]} (COLSxROWS)"),
            ("fps", f"{meta.fps:g}"),
            ("dropped frames", str(meta.dropped_frames)),
            ("rig", meta.rig),
            ("devices", ", ".join(meta.devices) or "-"),
            ("pixel format", meta.pixel_format or "-"),
            ("software", meta.software_version),
        ]
    rows.append(("calibration", _calibration_summary(reader)))
    if reader.complete:
        rows.append(("file", "complete"))
    else:
        rows.append(
            ("file", f"INCOMPLETE (no summary or footer): {n_frames} frames recoverable; "
             "run `workbench recover` to rewrite them into a complete file")
        )
    return rows


def _scan(reader: SessionReader) -> tuple[int, int, int]:
    """Frame count and first/last capture time, one frame in memory at a time."""
    n_frames, first_ns, last_ns = 0, 0, 0
    for frame in reader.frames(decode=False):
        if n_frames == 0:
            first_ns = frame.left_time_ns
        last_ns = frame.left_time_ns
        n_frames += 1
    return n_frames, first_ns, last_ns


def _calibration_summary(reader: SessionReader) -> str:
    calib = reader.calibration
    if calib is None:
        return "none (give one with --calibration where a command needs it)"
    text = f"focal {calib.focal_px:.2f} px, baseline {calib.baseline_m:.4f} m, image {calib.image_shape[1]}x{calib.image_shape[0]}"
    if reader.calibration_rms_px is not None:
        text += f", RMS {reader.calibration_rms_px:.3f} px"
    return text

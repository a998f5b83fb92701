"""``workbench info``: what a session holds, whether the file is complete, and its annotations.

``--json`` prints one JSON object on stdout (documented in ``docs/annotate.md``)::

    {"session": {"path": ..., "session_id": ..., "frames": 8, "complete": true, ...},
     "annotations": {"root": ..., "folder": ..., "counts": {"edited": 1, ...},
                     "frames": [{"index": 5, "status": "edited", "strokes": 2,
                                 "history": ["proposed", "edited"], ...}, ...]}}
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from workbench.store.annotations import AnnotationError, AnnotationStore, FrameRecord, FrameStatus
from workbench.store.session import SessionReader, duration_s, format_duration, software_name


def info(
    session: Path = typer.Argument(..., help="A session file (.mcap, or a .mcap.partial left by a crash)."),
    annotations: Path = typer.Option(Path("annotations"), "--annotations", help="Annotation root to report on."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout instead of tables."),
) -> None:
    """Frames, duration, size, fps, drops, the calibration, completeness, and the session's annotation state."""
    with SessionReader(session) as reader:
        n_frames, first_ns, last_ns = _scan(reader)
        rows = _rows(reader, n_frames, first_ns, last_ns)
        session_id = reader.session_id if n_frames or reader.info is not None and reader.info.session_id else None
    store = AnnotationStore.for_session(annotations, session)
    try:
        records, problem = store.frames(), None
    except AnnotationError as error:  # the session is still described; what is wrong with its store is said
        records, problem = [], str(error)
    if as_json:
        document = {
            "session": {"path": str(session), "session_id": session_id, "frames": n_frames,
                        "duration_s": _duration_s(n_frames, first_ns, last_ns, reader), "complete": reader.complete,
                        "size": None if reader.info is None else [reader.info.image_shape[1], reader.info.image_shape[0]],
                        "fps": None if reader.info is None else reader.info.fps},
            "annotations": _annotations_json(store, records) if problem is None else {
                "root": str(store.root), "folder": str(store.folder), "error": problem},
        }
        typer.echo(json.dumps(document, indent=1))
        return
    table = Table(title=str(session), show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    notes = _annotation_rows(store, records) if problem is None else [("annotations", f"cannot be read: {problem}")]
    for field, value in rows + notes:
        table.add_row(field, value)
    Console().print(table)


def _duration_s(n_frames: int, first_ns: int, last_ns: int, reader: SessionReader) -> float:
    """Frames times the frame period, the rule record prints too (:func:`workbench.store.session.duration_s`)."""
    return duration_s(n_frames, None if reader.info is None else reader.info.fps, first_ns=first_ns, last_ns=last_ns)


def _annotations_json(store: AnnotationStore, records: list[FrameRecord]) -> dict[str, Any]:
    return {
        "root": str(store.root),
        "folder": str(store.folder),
        "exists": store.folder.is_dir(),
        "bound_session_id": store.bound_session_id(),
        "counts": {status.value: n for status, n in _counts(records).items()},
        "frames": [
            {"index": r.index, "status": r.status.value, "strokes": len(r.strokes),
             "history": [h.status.value for h in r.history], "version": r.version, "made_by": r.kind.value,
             "capture_time_ns": r.capture_time_ns, "methods": list(r.methods), "mask": r.mask_name,
             "imported_from": r.params.get("imported_from")}
            for r in records
        ],
    }


def _counts(records: list[FrameRecord]) -> dict[FrameStatus, int]:
    counted = Counter(r.status for r in records)
    return {status: counted[status] for status in FrameStatus if counted[status]}


def _annotation_rows(store: AnnotationStore, records: list[FrameRecord]) -> list[tuple[str, str]]:
    if not records:
        return [("annotations", f"none in {store.folder}")]
    counts = ", ".join(f"{n} {status.value}" for status, n in _counts(records).items())
    return [("annotations", f"{len(records)} frames in {store.folder}: {counts}")]


def _rows(reader: SessionReader, n_frames: int, first_ns: int, last_ns: int) -> list[tuple[str, str]]:
    rows = [("frames", str(n_frames))]
    if n_frames:
        rows.append(("duration", format_duration(_duration_s(n_frames, first_ns, last_ns, reader))))
    meta = reader.info
    if meta is not None:
        rows += [
            ("size", f"{meta.image_shape[1]}x{meta.image_shape[0]} (COLSxROWS)"),
            ("fps", f"{meta.fps:g}"),
            ("dropped frames", str(meta.dropped_frames)),
            ("rig", meta.rig),
            ("devices", ", ".join(meta.devices) or "-"),
            ("pixel format", meta.pixel_format or "-"),
            ("software", software_name(meta.software_version)),  # older imports wrote the bare version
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
    if calib is None and reader.calibration_damaged:
        return "DAMAGED (the attachment's CRC does not match): give the rig's with --calibration where a command needs it"
    if calib is None:
        return "none (give one with --calibration where a command needs it)"
    text = f"focal {calib.focal_px:.2f} px, baseline {calib.baseline_m:.4f} m, image {calib.image_shape[1]}x{calib.image_shape[0]}"
    if reader.calibration_rms_px is not None:
        text += f", RMS {reader.calibration_rms_px:.3f} px"
    return text

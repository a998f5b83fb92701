"""Recovery: every complete frame of a session cut short or damaged, rewritten as a complete session."""

from __future__ import annotations

import bisect
import itertools
import os
import tempfile
from dataclasses import replace
from pathlib import Path

from workbench.store.files import check_output
from workbench.store.session.reader import SessionReader, _Skipped
from workbench.store.session.records import (
    PARTIAL_SUFFIX, SESSION_METADATA, NothingToRecoverError, RecoveryReport, SessionExistsError, SessionFormatError,
    SessionWriteError,
)
from workbench.store.session.writer import SessionWriter

def recover(source: str | os.PathLike, destination: str | os.PathLike, *, overwrite: bool = False) -> RecoveryReport:
    """Rewrite every complete frame of a session (e.g. a ``.partial`` file cut short) as a complete session.

    The images are copied as they are stored (no re-encoding); the session
    info (with the recovered ``frame_count``), its identity
    (:attr:`SessionReader.session_id`, also where the source has it only as
    a content fingerprint), calibration and source names are kept. Damaged
    chunks (a failed CRC, content that does not parse) are gone around:
    every other frame is kept, and the report names the frames lost. The
    destination is written atomically: nothing is left of it if recovery
    fails.

    Parameters
    ----------
    source : path-like
        The session to recover; it is only read.
    destination : path-like
        The complete session to write.
    overwrite : bool
        Replace an existing `destination`.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    NotASessionError
        `source` is not a session.
    SessionFormatError
        `source` has no session metadata (its image size and rate are unknown).
    NothingToRecoverError
        `source` holds no complete, undamaged frame; nothing is written.
    SessionExistsError
        `destination` exists and `overwrite` is False.
    workbench.errors.UsageError
        `destination` does not end in ``.mcap``.
    workbench.store.files.OutputIsInputError
        `destination` is `source` itself (even with `overwrite`), or lies
        inside an annotation store.
    SessionWriteError
        `destination` cannot be written.
    """
    source, destination = Path(source), Path(destination)
    if not destination.parent.is_dir():
        raise SessionWriteError(f"cannot write {destination}: the folder {destination.parent} does not exist")
    check_output(destination, overwrite=True, suffixes=(".mcap",), inputs=(source,))  # not the source itself
    if destination.exists() and not overwrite:
        raise SessionExistsError(destination)
    reader = SessionReader(source)
    if reader.info is None:
        raise SessionFormatError(f"{source} has no session metadata; its image size and frame rate are unknown")
    skipped: list[_Skipped] = []
    frames = reader._frames(start=0, stop=None, decode=False, skipped=skipped)
    try:
        return _recover_frames(reader, frames, skipped, destination, overwrite)
    finally:
        frames.close()


def _recover_frames(reader: SessionReader, frames, skipped: list, destination: Path, overwrite: bool) -> RecoveryReport:
    """:func:`recover` once the checks are done: `frames` walks the source around its damaged chunks."""
    first_frame = next(frames, None)
    if first_frame is None:
        raise NothingToRecoverError(_nothing_to_recover(reader, skipped, destination))
    info = replace(reader.info, session_id=reader.session_id)
    # A temporary name of its own: the source may be the very `<destination>.partial`.
    descriptor, temporary = tempfile.mkstemp(
        dir=destination.parent, prefix=f".{destination.name}.", suffix=f".recovering{PARTIAL_SUFFIX}"
    )
    os.close(descriptor)
    os.unlink(temporary)
    writer = SessionWriter(
        destination, info=info, calibration=reader.calibration, calibration_rms_px=reader.calibration_rms_px,
        overwrite=overwrite, partial_path=temporary,
    )
    first = last = None
    indices = []
    try:
        for frame in itertools.chain([first_frame], frames):
            writer.write_frame(
                frame.index, frame.left, frame.right,
                left_time_ns=frame.left_time_ns, right_time_ns=frame.right_time_ns, source_name=frame.source_name,
            )
            first = frame.left_time_ns if first is None else first
            last = frame.left_time_ns
            indices.append(frame.index)
    except BaseException:
        writer._discard()
        raise
    writer.close()
    final = reader.complete and any(m.name == SESSION_METADATA for m in reader._summary.metadata)
    return RecoveryReport(
        frames=writer.frame_count, first_time_ns=first, last_time_ns=last,
        complete_source=reader.complete, destination=destination, damaged_chunks=len(skipped),
        lost_frames=_lost_frames(skipped, indices, reader.info.frame_count if final else None),
    )


def _lost_frames(skipped: list, indices: list[int], frame_count: int | None) -> tuple[int, ...]:
    """The frame indices missing around each damaged chunk, given the indices recovered (increasing).

    Sessions the workbench writes number their frames 0, 1, 2...: the frames
    lost are those between the last frame recovered before a damaged chunk
    (or -1) and the first one after it; after the last frame recovered, as
    many as the source's final `frame_count` (None: unknown) says are missing.
    """
    lost: list[int] = []
    for after in sorted({-1 if s.after_index is None else s.after_index for s in skipped}):
        following = bisect.bisect_right(indices, after)
        if following < len(indices):
            lost.extend(range(after + 1, indices[following]))
        elif frame_count is not None:
            lost.extend(range(after + 1, after + 1 + max(frame_count - len(indices) - len(lost), 0)))
    return tuple(lost)


def _nothing_to_recover(reader: SessionReader, skipped: list, destination: Path) -> str:
    why = []
    if skipped:
        why.append(f"{len(skipped)} damaged chunk{'s' if len(skipped) != 1 else ''} skipped")
    if not reader.complete:
        why.append(f"it ends after {reader._size} bytes, before a whole chunk of frames")
    elif not skipped:
        why.append("the session has no frames")
    return (
        f"no complete frame can be recovered from {reader.path} ({'; '.join(why)}); expected a session with at "
        f"least one whole, undamaged chunk of frames; nothing was written to {destination}"
    )

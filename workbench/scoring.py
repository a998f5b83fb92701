"""Scoring detectors against ground truth: which frames are ground truth, their checks, and each frame's scores.

Shared by ``workbench compare`` and ``workbench tune``, so that a frame is scored one way.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from freepath import metrics
from workbench.errors import WorkbenchError
from workbench.store import locations
from workbench.store.annotations import INDEX_NAME, AnnotationStore, FrameStatus, session_stem


#: Annotation statuses that count as ground truth (``proposed`` only with --include-proposals).
TRUTH_STATUSES = (FrameStatus.IMPORTED, FrameStatus.REVIEWED, FrameStatus.EDITED)


class NoAnnotationsError(WorkbenchError):
    """A session has no frame with ground truth in the annotation store."""

    exit_code = 3


#: The default of ``--annotations``: relative, so it names a folder of the current folder, not of the session's.
DEFAULT_ANNOTATIONS_ROOT = Path("annotations")


_MAX_FOLDERS_SCANNED = 500  # subfolders looked into per folder, so that a hint never walks a huge tree


def no_ground_truth_message(session: Path | str, store: AnnotationStore, statuses: Sequence[FrameStatus]) -> str:
    """The message of :class:`NoAnnotationsError`: the folder searched and what to do about it.

    Parameters
    ----------
    session : Path or str
        The session as given on the command line.
    store : AnnotationStore
        The store searched (``--annotations ROOT`` and the session's stem).
    statuses : sequence of FrameStatus
        The statuses that count as ground truth.

    Returns
    -------
    str
        Names the folder searched, as given and resolved. When ``--annotations`` was left at its default
        (``annotations`` of the current folder, which is easy to miss when the session lies elsewhere),
        it suggests ``--annotations ROOT``: with the root of this session's annotations when one is found
        near the session or the current folder (:func:`find_annotation_roots`), else with a placeholder;
        a re-import or ``annotate`` is suggested only when no other store was found or when ROOT was given.
    """
    root = store.root
    folder = store.folder
    searched = str(folder) if folder.is_absolute() else f"{folder} (that is, {folder.resolve()})"
    wanted = ", ".join(s.value for s in statuses)
    text = f"no ground truth (frames with status {wanted}) for {session} in {searched}"
    found = find_annotation_roots(session, store.session_stem, statuses, exclude=root)
    elsewhere = ""
    if found:
        (first, count), others = found[0], [str(r) for r, _ in found[1:]]
        elsewhere = (
            f"{first / store.session_stem} holds {count} such frame(s) of this session: pass `--annotations {first}`"
            + (f" (also found under {', '.join(others)})" if others else "")
        )
    make = (
        f"make it with `workbench annotate {session}` or "
        f"`workbench import kitti DATASET -o {session} --annotations {root}`"
    )
    if Path(root) == DEFAULT_ANNOTATIONS_ROOT:
        default = f"; --annotations defaults to `{DEFAULT_ANNOTATIONS_ROOT}` in the current folder ({Path.cwd()})"
        if found:
            return f"{text}{default}; {elsewhere}"
        return (
            f"{text}{default}; if the annotations are elsewhere, pass `--annotations ROOT` (the folder holding "
            f"{store.session_stem}/), or {make}"
        )
    return f"{text}; {elsewhere}; or {make}" if found else f"{text}; {make}"


def find_annotation_roots(
    session: Path | str, stem: str, statuses: Sequence[FrameStatus], *, exclude: Path | str | None = None
) -> list[tuple[Path, int]]:
    """Annotation roots near `session` or the current folder that hold its ground truth, for a hint.

    Looked at: ``annotations/`` beside the session and beside its folder (the demo's layout and a
    project's), the session's folder itself, and each subfolder of the session's folder and of the
    current folder (e.g. ``ann/`` of ``import kitti ... --annotations ann``). A root counts when
    ``ROOT/<stem>/index.sqlite3`` is a store of this session with frames of `statuses`; stores are
    only read.

    Returns
    -------
    list of (Path, int)
        Each root (relative to the current folder when inside it) and its count of such frames, in
        the order above; `exclude` (the root already searched) left out.
    """
    session, cwd = Path(session), Path.cwd()
    places = [session.parent / "annotations", session.parent.parent / "annotations", session.parent]
    for folder in (session.parent, cwd):
        try:
            children = sorted(p for p in folder.iterdir() if not p.name.startswith(".") and p.is_dir())
        except OSError:
            continue
        places += children[:_MAX_FOLDERS_SCANNED]
    seen = set() if exclude is None else {Path(exclude).resolve()}
    found = []
    for place in places:
        resolved = place.resolve()
        if resolved in seen or not (place / stem / INDEX_NAME).is_file():
            continue
        seen.add(resolved)
        try:
            count = sum(r.status in statuses for r in AnnotationStore.for_session(place, session).frames())
        except Exception:  # noqa: BLE001 - another session's store, an unreadable index: a hint never fails the command
            continue
        if count:
            try:
                shown = resolved.relative_to(cwd.resolve())
            except ValueError:
                shown = resolved
            found.append((shown, count))
    return found


def annotation_root(annotations: str | Path, sessions: Sequence, copies: contextlib.ExitStack) -> Path:
    """``--annotations`` as a local folder: itself, or for a URL a read-only local copy of each session's store.

    The copies (``index.sqlite3`` and the masks of ``ROOT/<stem>/``, bounded by
    :func:`workbench.store.locations.local_snapshot`) live until `copies` closes; SQLite cannot work on an
    object store, and the ground truth is only read here.
    """
    if not locations.is_url(annotations):
        return Path(annotations)
    root = Path(copies.enter_context(tempfile.TemporaryDirectory(prefix="workbench-annotations-")))
    for session in sessions:
        stem = session_stem(session)
        copy = copies.enter_context(locations.local_snapshot(locations.join(annotations, stem)))
        if copy.is_dir() and not (root / stem).exists():
            shutil.copytree(copy, root / stem)
    return root


def truth_pngs(store: AnnotationStore, frames: Sequence[int]) -> dict[int, tuple[tuple[int, int], bytes]]:
    """Each frame's labels, read through the store's checks, as ``((rows, cols), PNG bytes)``: a chunk's payload
    (:func:`workbench.engine.png_bytes`), so that a worker needs only the session."""
    from workbench.engine import png_bytes

    masks = {index: store.read_mask(index) for index in frames}
    return {index: (mask.shape, png_bytes(mask)) for index, mask in masks.items()}


class GroundTruthShapeError(WorkbenchError):
    """A ground-truth mask is not the size of the session's frames."""

    exit_code = 3


class MissingFrameError(WorkbenchError):
    """The ground truth names a frame the session does not have."""

    exit_code = 3


def frame_histograms(certainty: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(2, 256) int64: pixels labelled free / not free whose certainty falls in each KITTI threshold bin.

    The histograms of a :class:`freepath.metrics.CurveAccumulator` of the
    frame alone; summed over frames and given back to one with
    ``add_counts``, they make the pooled curve.
    """
    accumulator = metrics.CurveAccumulator()
    accumulator.add(certainty, labels)
    return np.stack(accumulator.counts())


def pooled_curve(histograms: np.ndarray) -> metrics.CurveResult:
    """The KITTI curve, MaxF and AP of all frames from their summed (2, 256) histograms."""
    accumulator = metrics.CurveAccumulator()
    accumulator.add_counts(histograms[0], histograms[1])
    return accumulator.result()

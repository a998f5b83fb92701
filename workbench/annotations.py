"""The annotation store: free-path label masks per session frame, and their manifest.

Layout under a root folder (``annotations/`` by default)::

    ROOT/<session stem>/manifest.json     what each mask is, where it came from, its history
    ROOT/<session stem>/000042.png        frame 42's labels, an indexed (palette) PNG
    ROOT/<session stem>/.lock             taken around every read-modify-write of the manifest

A mask is ``(H, W) uint8`` with freepath's ground-truth labels: 0 = not free,
1 = free, 255 = ignore (unlabelled). The PNG stores those values as palette
indices (0 dark red, 1 green, 255 grey), so an image viewer shows the labels
and the file holds them exactly. Read masks back with
:meth:`AnnotationStore.read_mask`: ``cv2.imread`` expands palette PNGs to BGR
colours, even with ``IMREAD_UNCHANGED``.

Every file is replaced atomically (temporary file in the same folder, then
``os.replace``), and a frame a person edited or reviewed, or one imported from
a data set, is not replaced by a detector's proposal unless forced.

The manifest (``manifest.json``, version 1)::

    {"version": 1,
     "session": {"stem": "walk", "path": "recordings/walk.mcap"},
     "frames": [{"index": 42, "capture_time_ns": 1700000000000000000,
                 "status": "proposed", "source_name": "left",
                 "methods": ["fuzzy"], "params": {...}, "strokes": [...],
                 "history": [{"status": "proposed", "time": "2024-05-01T12:00:00.000000Z",
                              "time_ns": 1714564800000000000}]}]}
"""

from __future__ import annotations

import copy
import enum
import fcntl
import io
import json
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError  # a requirement of scikit-image (Requires-Dist: pillow)

from freepath.metrics import FREE, IGNORE, NOT_FREE

from ._files import write_atomic
from .errors import WorkbenchError

__all__ = [
    "FREE",
    "IGNORE",
    "MANIFEST_VERSION",
    "NOT_FREE",
    "AnnotationConflictError",
    "AnnotationError",
    "AnnotationPathError",
    "AnnotationStore",
    "FrameNotFoundError",
    "FrameRecord",
    "FrameStatus",
    "HistoryEntry",
    "InvalidAnnotationError",
    "ManifestError",
    "MaskFileError",
    "session_stem",
]

MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".lock"
MAX_FRAME_INDEX = 999_999  # six digits in the mask file name keep the folder sorted
_LABELS = (NOT_FREE, FREE, IGNORE)
_SESSION_SUFFIXES = (".mcap.partial", ".mcap")


def _palette() -> bytes:
    """768 bytes of RGB: 0 dark red (not free), 1 green (free), 255 grey (ignore), others black."""
    palette = bytearray(3 * 256)
    palette[3 * NOT_FREE : 3 * NOT_FREE + 3] = bytes((139, 0, 0))
    palette[3 * FREE : 3 * FREE + 3] = bytes((0, 200, 0))
    palette[3 * IGNORE : 3 * IGNORE + 3] = bytes((128, 128, 128))
    return bytes(palette)


_PALETTE = _palette()


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------


class AnnotationError(WorkbenchError):
    """Base class of the annotation store's errors."""

    exit_code = 1


class AnnotationPathError(AnnotationError):
    """A session stem that is empty or would lead outside the store's root folder."""

    exit_code = 2


class AnnotationConflictError(AnnotationError):
    """A write would replace a person's or an imported annotation by a detector's proposal."""

    exit_code = 1


class InvalidAnnotationError(AnnotationError):
    """A mask or a field given to :meth:`AnnotationStore.write` is not what the store holds."""

    exit_code = 3


class ManifestError(AnnotationError):
    """The manifest on disk is not valid JSON or not a version-1 manifest; nothing was changed."""

    exit_code = 4


class MaskFileError(AnnotationError):
    """A mask PNG on disk is missing, unreadable or holds values other than 0, 1 and 255."""

    exit_code = 4


class FrameNotFoundError(AnnotationError):
    """The store has no annotation of the asked frame."""

    exit_code = 4


# --------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------


class FrameStatus(str, enum.Enum):
    """Where a frame's mask came from, and how far a person has checked it."""

    PROPOSED = "proposed"  # a detector's output, not yet looked at
    EDITED = "edited"  # changed by a person
    REVIEWED = "reviewed"  # looked at and accepted by a person
    IMPORTED = "imported"  # ground truth of a data set


# Work a detector's proposal must not replace unless forced.
PROTECTED_STATUSES = frozenset({FrameStatus.EDITED, FrameStatus.REVIEWED, FrameStatus.IMPORTED})


@dataclass(frozen=True)
class HistoryEntry:
    """One change of a frame's annotation.

    Parameters
    ----------
    status : FrameStatus
        The status the frame got by this change.
    time_utc : str
        Wall-clock time of the change, ISO 8601 in UTC (``2024-05-01T12:00:00.000000Z``).
    time_ns : int
        The same time as integer nanoseconds since the Unix epoch.
    """

    status: FrameStatus
    time_utc: str
    time_ns: int


@dataclass(frozen=True)
class FrameRecord:
    """What the manifest says about one annotated frame.

    Parameters
    ----------
    index : int
        Frame index in the session, 0 ... 999999; the mask is ``<index as 6 digits>.png``.
    capture_time_ns : int
        Capture time of the frame, integer nanoseconds (the session's log time).
    status : FrameStatus
        Origin and review state of the mask.
    source_name : str or None
        The session's name of the camera or stream the frame came from.
    methods : tuple of str
        Detectors whose output the mask was proposed from (empty when drawn or imported).
    params : Mapping
        JSON-compatible settings the mask was made with (read-only view).
    strokes : tuple
        JSON-compatible editing strokes, in the order drawn.
    history : tuple of HistoryEntry
        Every change, oldest first.
    """

    index: int
    capture_time_ns: int
    status: FrameStatus
    source_name: str | None
    methods: tuple[str, ...]
    params: Mapping[str, Any]
    strokes: tuple[Any, ...]
    history: tuple[HistoryEntry, ...]

    @property
    def mask_file(self) -> str:
        """File name of the mask in the session's folder."""
        return _mask_name(self.index)


# --------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------


def session_stem(path: str | os.PathLike[str]) -> str:
    """The name a session is stored under: its file name without ``.mcap`` or ``.mcap.partial``.

    Any other name (a data set's folder, say) is kept whole.

    Raises
    ------
    AnnotationPathError
        The path has no file name, or the name cannot be a folder inside the store.
    """
    name = Path(path).name
    for suffix in _SESSION_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
            break
    return _checked_stem(name)


def _checked_stem(stem: object) -> str:
    """`stem` if it names one folder directly inside the root, else AnnotationPathError."""
    expected = "a plain folder name (no path separators, not '.' or '..')"
    if not isinstance(stem, str):
        raise AnnotationPathError(f"session stem: expected {expected}, got {stem!r}")
    separators = {"/", "\\", "\0", os.sep} | ({os.altsep} if os.altsep else set())
    if stem in ("", ".", "..") or any(sep in stem for sep in separators) or os.path.isabs(stem):
        raise AnnotationPathError(f"session stem: expected {expected}, got {stem!r}")
    return stem


def _mask_name(index: int) -> str:
    return f"{index:06d}.png"


# --------------------------------------------------------------------------
# The store
# --------------------------------------------------------------------------


class AnnotationStore:
    """The annotations of one session, in ``root/<session stem>/``.

    The store keeps no state besides its paths: every call reads the files,
    so several processes may use one session's store at the same time.

    Parameters
    ----------
    root : path
        The store's root folder (created on the first write).
    session_stem : str
        The session's name, e.g. from :func:`session_stem`; one folder name.
    session_path : path, optional
        Where the session's recording is, noted in the manifest on writes.

    Raises
    ------
    AnnotationPathError
        `session_stem` is empty, ``.`` or ``..``, holds a path separator, or
        the folder resolves outside `root` (e.g. through a symbolic link).
    """

    def __init__(
        self, root: str | os.PathLike[str], session_stem: str, *, session_path: str | os.PathLike[str] | None = None
    ) -> None:
        self._stem = _checked_stem(session_stem)
        self._root = Path(root)
        self._folder = self._root / self._stem
        if self._folder.resolve().parent != self._root.resolve():
            raise AnnotationPathError(
                f"session stem {self._stem!r}: its folder {self._folder} resolves outside the store's root {self._root}"
            )
        self._session_path = None if session_path is None else os.fspath(session_path)

    @classmethod
    def for_session(cls, root: str | os.PathLike[str], session_path: str | os.PathLike[str]) -> AnnotationStore:
        """The store of the session recorded at `session_path` (stem from its file name)."""
        return cls(root, session_stem(session_path), session_path=session_path)

    @property
    def root(self) -> Path:
        return self._root

    @property
    def session_stem(self) -> str:
        return self._stem

    @property
    def folder(self) -> Path:
        """``root/<session stem>``; may not exist before the first write."""
        return self._folder

    @property
    def manifest_path(self) -> Path:
        return self._folder / MANIFEST_NAME

    def mask_path(self, index: int) -> Path:
        """Path of frame `index`'s mask PNG (whether or not it exists)."""
        return self._folder / _mask_name(_checked_index(index))

    def session_path(self) -> str | None:
        """The session's recording path as noted in the manifest, or None."""
        manifest = _read_manifest(self.manifest_path)
        return None if manifest is None else manifest.session_path

    def frames(self) -> list[FrameRecord]:
        """Every annotated frame, by increasing index; empty when nothing is stored.

        Raises
        ------
        ManifestError
            The manifest is not valid JSON or not a version-1 manifest.
        """
        manifest = _read_manifest(self.manifest_path)
        return [] if manifest is None else [manifest.frames[i] for i in sorted(manifest.frames)]

    def get(self, index: int) -> FrameRecord | None:
        """Frame `index`'s record, or None when it is not annotated."""
        index = _checked_index(index)
        manifest = _read_manifest(self.manifest_path)
        return None if manifest is None else manifest.frames.get(index)

    def read_mask(self, index: int) -> np.ndarray:
        """Frame `index`'s labels.

        Returns
        -------
        mask : (H, W) uint8 ndarray
            0 = not free, 1 = free, 255 = ignore.

        Raises
        ------
        FrameNotFoundError
            The manifest has no record of the frame.
        MaskFileError
            The PNG is missing, unreadable, not a single-channel image or
            holds other values.
        """
        if self.get(index) is None:
            raise FrameNotFoundError(f"no annotation of frame {index} in {self._folder}")
        return _read_mask_png(self.mask_path(index))

    def write(
        self,
        index: int,
        mask: np.ndarray,
        *,
        status: FrameStatus | str,
        capture_time_ns: int,
        source_name: str | None = None,
        methods: Sequence[str] = (),
        params: Mapping[str, Any] | None = None,
        strokes: Sequence[Any] | None = None,
        force: bool = False,
    ) -> FrameRecord:
        """Store frame `index`'s mask and record, replacing an earlier one.

        Parameters
        ----------
        index : int
            Frame index in the session, 0 ... 999999.
        mask : (H, W) uint8 ndarray
            Labels 0 = not free, 1 = free, 255 = ignore; H, W >= 1.
        status : FrameStatus or its value
            What the mask is.
        capture_time_ns : int
            Capture time of the frame, integer nanoseconds >= 0.
        source_name : str, optional
            Camera or stream name in the session.
        methods : sequence of str
            Detectors the mask was proposed from.
        params : mapping, optional
            JSON-compatible settings (str keys; no NaN).
        strokes : sequence, optional
            JSON-compatible editing strokes.
        force : bool
            Replace an edited, reviewed or imported frame by a proposal.

        Returns
        -------
        FrameRecord
            The stored record, its history ending with this change.

        Raises
        ------
        InvalidAnnotationError
            The mask or a field is malformed.
        AnnotationConflictError
            A ``proposed`` mask would replace an edited, reviewed or imported
            one and `force` is False; nothing is written.
        ManifestError
            The manifest on disk is broken; nothing is written.
        """
        index = _checked_index(index)
        mask = _checked_mask(mask)
        fields = _checked_fields(status, capture_time_ns, source_name, methods, params, strokes)
        with _locked(self._folder):
            manifest = _read_manifest(self.manifest_path) or _Manifest(self._stem, self._session_path, {})
            previous = manifest.frames.get(index)
            if previous is not None and not force:
                _check_no_conflict(previous, fields["status"], self._stem)
            now_ns = time.time_ns()
            entry = HistoryEntry(status=fields["status"], time_utc=_iso_utc(now_ns), time_ns=now_ns)
            history = (previous.history if previous is not None else ()) + (entry,)
            record = FrameRecord(index=index, history=history, **fields)
            # The mask first: a crash in between leaves the old record with a
            # newer mask, never a record without its mask.
            write_atomic(self.mask_path(index), _encode_mask_png(mask))
            frames = {**manifest.frames, index: record}
            session_path = self._session_path if self._session_path is not None else manifest.session_path
            write_atomic(self.manifest_path, _Manifest(self._stem, session_path, frames).to_json().encode("utf-8"))
        return record


def _check_no_conflict(previous: FrameRecord, status: FrameStatus, stem: str) -> None:
    if status is FrameStatus.PROPOSED and previous.status in PROTECTED_STATUSES:
        raise AnnotationConflictError(
            f"frame {previous.index} of session {stem!r} is {previous.status.value}; a proposed mask would "
            "replace that work. Nothing was written; force the write to replace it"
        )


# --------------------------------------------------------------------------
# Checks of what is written
# --------------------------------------------------------------------------


def _checked_index(index: object) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index <= MAX_FRAME_INDEX:
        raise InvalidAnnotationError(f"frame index: expected an integer in 0 ... {MAX_FRAME_INDEX}, got {index!r}")
    return int(index)


def _checked_mask(mask: object) -> np.ndarray:
    expected = "an (H, W) uint8 array of labels 0 (not free), 1 (free) and 255 (ignore)"
    if not isinstance(mask, np.ndarray) or mask.ndim != 2 or mask.dtype != np.uint8 or mask.size == 0:
        got = f"{type(mask).__name__}" if not isinstance(mask, np.ndarray) else f"{mask.dtype} array of shape {mask.shape}"
        raise InvalidAnnotationError(f"mask: expected {expected}, got {got}")
    bad = _other_values(mask)
    if bad:
        raise InvalidAnnotationError(f"mask: expected {expected}, got values {bad}")
    return np.ascontiguousarray(mask)


def _other_values(mask: np.ndarray) -> list[int]:
    """Up to ten values of a uint8 mask that are not labels (a histogram: no sort of the pixels)."""
    counts = np.bincount(mask.ravel(), minlength=256)
    counts[list(_LABELS)] = 0
    return np.flatnonzero(counts)[:10].tolist()


def _checked_fields(status, capture_time_ns, source_name, methods, params, strokes) -> dict[str, Any]:
    """The record's fields besides index and history, checked and frozen."""
    try:
        status = FrameStatus(status)
    except ValueError:
        allowed = ", ".join(s.value for s in FrameStatus)
        raise InvalidAnnotationError(f"status: expected one of {allowed}, got {status!r}") from None
    if isinstance(capture_time_ns, bool) or not isinstance(capture_time_ns, (int, np.integer)) or capture_time_ns < 0:
        raise InvalidAnnotationError(f"capture_time_ns: expected an integer >= 0 (nanoseconds), got {capture_time_ns!r}")
    if source_name is not None and not isinstance(source_name, str):
        raise InvalidAnnotationError(f"source_name: expected a string or None, got {source_name!r}")
    if isinstance(methods, str) or not all(isinstance(m, str) for m in methods):
        raise InvalidAnnotationError(f"methods: expected a sequence of detector names, got {methods!r}")
    params = {} if params is None else params
    if not isinstance(params, Mapping) or not all(isinstance(k, str) for k in params):
        raise InvalidAnnotationError(f"params: expected a mapping with string keys, got {params!r}")
    strokes = () if strokes is None else strokes
    if isinstance(strokes, (str, bytes)) or not isinstance(strokes, Sequence):
        raise InvalidAnnotationError(f"strokes: expected a sequence, got {strokes!r}")
    params, strokes = _json_copy("params", dict(params)), _json_copy("strokes", list(strokes))
    return {
        "status": status,
        "capture_time_ns": int(capture_time_ns),
        "source_name": source_name,
        "methods": tuple(methods),
        "params": MappingProxyType(params),
        "strokes": tuple(strokes),
    }


def _json_copy(name: str, value: Any) -> Any:
    """A deep copy of `value` through JSON, so the record holds exactly what the manifest will."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as error:
        raise InvalidAnnotationError(f"{name}: expected JSON-compatible values (no NaN), {error}") from None


def _iso_utc(time_ns: int) -> str:
    seconds, rest_ns = divmod(time_ns, 1_000_000_000)
    moment = datetime.fromtimestamp(seconds, tz=timezone.utc).replace(microsecond=rest_ns // 1000)
    return moment.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# --------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive advisory lock of the session folder, for a read-modify-write of the manifest.

    Readers need none: every file is replaced whole, so they see the old or
    the new version.
    """
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _encode_mask_png(mask: np.ndarray) -> bytes:
    """The mask as an indexed PNG whose palette indices are the labels."""
    rows, cols = mask.shape
    image = Image.frombytes("P", (cols, rows), mask.tobytes())
    image.putpalette(_PALETTE)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=False, compress_level=6)
    return buffer.getvalue()


def _read_mask_png(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            mask = np.array(image) if mode in ("P", "L") else None
    except FileNotFoundError:
        raise MaskFileError(f"{path}: the manifest lists this frame but its mask file is missing") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise MaskFileError(f"{path}: not a readable PNG ({error})") from None
    if mask is None:
        raise MaskFileError(f"{path}: expected an indexed (palette) or grey PNG of labels, got mode {mode!r}")
    bad = _other_values(mask)
    if bad:
        raise MaskFileError(f"{path}: expected labels 0, 1 and 255 only, got values {bad}")
    return mask


# --------------------------------------------------------------------------
# The manifest
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Manifest:
    stem: str
    session_path: str | None
    frames: Mapping[int, FrameRecord]

    def to_json(self) -> str:
        document = {
            "version": MANIFEST_VERSION,
            "session": {"stem": self.stem, "path": self.session_path},
            "frames": [_record_to_json(self.frames[i]) for i in sorted(self.frames)],
        }
        return json.dumps(document, indent=2, allow_nan=False) + "\n"


def _record_to_json(record: FrameRecord) -> dict[str, Any]:
    return {
        "index": record.index,
        "capture_time_ns": record.capture_time_ns,
        "status": record.status.value,
        "source_name": record.source_name,
        "methods": list(record.methods),
        "params": copy.deepcopy(dict(record.params)),
        "strokes": list(record.strokes),
        "history": [{"status": h.status.value, "time": h.time_utc, "time_ns": h.time_ns} for h in record.history],
    }


def _read_manifest(path: Path) -> _Manifest | None:
    """The manifest at `path`, or None when there is none yet."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except UnicodeDecodeError:
        raise ManifestError(f"{path}: not UTF-8 text; restore it from a backup or fix it by hand") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise ManifestError(
            f"{path}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}); "
            "fix it by hand or restore it, nothing was changed"
        ) from None
    except (ValueError, RecursionError) as error:  # e.g. an integer of > 4300 digits, nesting too deep
        raise ManifestError(f"{path}: JSON that cannot be read ({error}); fix it by hand or restore it, "
                            "nothing was changed") from None
    return _parse_manifest(document, path)


class _Invalid(Exception):
    """A manifest field that is not what version 1 holds (turned into ManifestError)."""


def _get(obj: object, key: str, kinds: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise _Invalid(f"{where}: missing {key!r}")
    value = obj[key]
    bad_bool = isinstance(value, bool) and bool not in (kinds if isinstance(kinds, tuple) else (kinds,))
    if bad_bool or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in (kinds if isinstance(kinds, tuple) else (kinds,)))
        raise _Invalid(f"{where}: {key!r} should be {names}, got {value!r}")
    return value


def _parse_manifest(document: object, path: Path) -> _Manifest:
    try:
        if not isinstance(document, dict):
            raise _Invalid("expected a JSON object at the top")
        version = _get(document, "version", int, "manifest")
        if version != MANIFEST_VERSION:
            raise _Invalid(f"version {version}, this workbench reads version {MANIFEST_VERSION}")
        session = _get(document, "session", dict, "manifest")
        stem = _get(session, "stem", str, "session")
        session_path = _get(session, "path", (str, type(None)), "session")
        frames: dict[int, FrameRecord] = {}
        for position, entry in enumerate(_get(document, "frames", list, "manifest")):
            record = _parse_record(entry, f"frames[{position}]")
            if record.index in frames:
                raise _Invalid(f"frame {record.index} is listed twice")
            frames[record.index] = record
    except _Invalid as error:
        raise ManifestError(f"{path}: not a workbench annotation manifest ({error}); nothing was changed") from None
    return _Manifest(stem, session_path, frames)


def _parse_record(entry: object, where: str) -> FrameRecord:
    index = _get(entry, "index", int, where)
    if not 0 <= index <= MAX_FRAME_INDEX:
        raise _Invalid(f"{where}: index {index} outside 0 ... {MAX_FRAME_INDEX}")
    history = []
    for number, item in enumerate(_get(entry, "history", list, where)):
        at = f"{where}.history[{number}]"
        history.append(
            HistoryEntry(
                status=_status(_get(item, "status", str, at), at),
                time_utc=_get(item, "time", str, at),
                time_ns=_get(item, "time_ns", int, at),
            )
        )
    methods = _get(entry, "methods", list, where)
    if not all(isinstance(m, str) for m in methods):
        raise _Invalid(f"{where}: 'methods' should be a list of names, got {methods!r}")
    return FrameRecord(
        index=index,
        capture_time_ns=_get(entry, "capture_time_ns", int, where),
        status=_status(_get(entry, "status", str, where), where),
        source_name=_get(entry, "source_name", (str, type(None)), where),
        methods=tuple(methods),
        params=MappingProxyType(_get(entry, "params", dict, where)),
        strokes=tuple(_get(entry, "strokes", list, where)),
        history=tuple(history),
    )


def _status(value: str, where: str) -> FrameStatus:
    try:
        return FrameStatus(value)
    except ValueError:
        allowed = ", ".join(s.value for s in FrameStatus)
        raise _Invalid(f"{where}: status {value!r} is not one of {allowed}") from None

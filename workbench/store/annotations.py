"""The annotation store: free-path label masks per session frame, under a transactional index.

Layout under a root folder (``annotations/`` by default)::

    ROOT/<session stem>/index.sqlite3          every frame's record (SQLite, WAL mode)
    ROOT/<session stem>/000042.1f0c9a2e.png    frame 42's labels: an indexed (palette) PNG, a new name per write
    ROOT/<session stem>/.lock                  taken around every write

A mask is ``(H, W) uint8`` with freepath's ground-truth labels: 0 = not free,
1 = free, 255 = ignore (unlabelled). The PNG stores those values as palette
indices (0 dark red, 1 green, 255 grey), so an image viewer shows the labels
and the file holds them exactly. Read masks back with
:meth:`AnnotationStore.read_mask`: ``cv2.imread`` expands palette PNGs to BGR
colours, even with ``IMREAD_UNCHANGED``.

What the store promises (``docs/annotate.md`` says how each is tested):

* **Old or new, never a mix.** A write puts the new mask under a new file
  name first (temporary file, fsync, link), then one SQLite transaction
  points the frame's record at it. A crash or a full disk at any step leaves
  the old record with its old mask, or the new record with its new mask.
  Superseded and orphaned mask files are listed in the index and removed
  after the commit, or by the next write after a crash.
* **No lost update.** Every record has a ``version``. A write names the
  version it was based on and commits only if that is still current; the
  protection rules below are checked inside the same transaction.
* **A person's work is protected.** A mask a person edited or reviewed, or
  one made outside annotate (imported ground truth, a mask corrected in
  another tool), is replaced only as :func:`write_conflict` allows, or with
  ``force``.
* **All or nothing.** :meth:`AnnotationStore.transaction` commits several
  frames at once, or none.
* **One session per folder.** The index is bound to one session through its
  id (:attr:`workbench.store.session.SessionReader.session_id`); a different
  session of the same file name is refused.
* **Cost per write independent of the store's size**: one indexed row and
  one PNG per write.

Stores written by earlier versions (``manifest.json``, version 1) are
migrated to the index on first use; the manifest is kept as
``manifest.v1.json``. ``workbench info SESSION --annotations ROOT --json``
lists the index in a readable form.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import fcntl
import hashlib
import io
import json
import os
import secrets
import sqlite3
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError  # a requirement of scikit-image (Requires-Dist: pillow)

from freepath.metrics import FREE, IGNORE, NOT_FREE

from workbench.store.files import STORE_MARKERS
from workbench.errors import WorkbenchError
from workbench.store.limits import check_pixels, image_header_size

__all__ = [
    "ANY_VERSION",
    "FREE",
    "IGNORE",
    "INDEX_NAME",
    "NOT_FREE",
    "PROTECTED_STATUSES",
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
    "MaskKind",
    "SessionMismatchError",
    "StaleRecordError",
    "session_stem",
    "write_conflict",
]

SCHEMA_VERSION = 2  # version 1 was manifest.json
INDEX_NAME = STORE_MARKERS[0]  # "index.sqlite3"
MANIFEST_NAME = STORE_MARKERS[1]  # "manifest.json", of version-1 stores
MIGRATED_MANIFEST_NAME = "manifest.v1.json"
LOCK_NAME = ".lock"
FRAME_LOCK_NAME = ".frames.lock"
MAX_FRAME_INDEX = 999_999  # six digits in the mask file name keep the folder sorted
_LABELS = (NOT_FREE, FREE, IGNORE)
_SESSION_SUFFIXES = (".mcap.partial", ".mcap")


class _AnyVersion:
    def __repr__(self) -> str:
        return "ANY_VERSION"


#: A write that does not compare versions (the protection rules still apply).
ANY_VERSION: Any = _AnyVersion()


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
    """A write would replace a person's work or a mask made elsewhere; nothing was written."""

    exit_code = 1

    def __init__(self, message: str, *, index: int | None = None) -> None:
        self.index = index
        super().__init__(message)


class StaleRecordError(AnnotationConflictError):
    """A write was based on a version of a frame's record that is no longer current."""

    def __init__(self, index: int, expected: int | None, current: FrameRecord | None, folder: Path) -> None:
        self.expected, self.current = expected, current
        now = "no record" if current is None else f"version {current.version} ({current.status.value})"
        based = "no record" if expected is None else f"version {expected}"
        super().__init__(
            f"frame {index} of {folder} changed while this change was made (it was based on {based}, the store "
            f"now holds {now}, written by another process or tab); nothing of this change was written",
            index=index,
        )


class InvalidAnnotationError(AnnotationError):
    """A mask or a field given to :meth:`AnnotationStore.write` is not what the store holds."""

    exit_code = 3


class ManifestError(AnnotationError):
    """The store's index or a version-1 manifest on disk cannot be read; nothing was changed."""

    exit_code = 4


class MaskFileError(AnnotationError):
    """A mask PNG on disk is missing, unreadable, holds values other than 0, 1 and 255, or differs from its record."""

    exit_code = 4


class FrameNotFoundError(AnnotationError):
    """The store has no annotation of the asked frame."""

    exit_code = 4


class SessionMismatchError(AnnotationError):
    """The store's folder holds the annotations of another session with the same file name."""

    exit_code = 3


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


class MaskKind(str, enum.Enum):
    """What made a frame's current mask: who or what decided it."""

    PROPOSAL = "proposal"  # annotate, from the detectors alone
    STROKES = "strokes"  # annotate, from the detectors and a person's strokes: rebuildable
    EXTERNAL = "external"  # made outside annotate: imported ground truth, another tool

    @classmethod
    def of(cls, status: FrameStatus, params: Mapping[str, Any], strokes: Sequence[Any]) -> MaskKind:
        """The kind a write's fields imply: annotate's settings hold ``proposal``; anything else is external."""
        if "proposal" not in params:
            return cls.EXTERNAL
        return cls.STROKES if strokes else cls.PROPOSAL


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
    strokes : int
        How many strokes the frame held after the change.
    """

    status: FrameStatus
    time_utc: str
    time_ns: int
    strokes: int = 0


@dataclass(frozen=True)
class FrameRecord:
    """What the store says about one annotated frame.

    Parameters
    ----------
    index : int
        Frame index in the session, 0 ... 999999.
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
    version : int
        The record's version, 1 for the first write; every change adds one.
    kind : MaskKind
        What made the current mask.
    mask_name : str
        File name of the mask in the session's folder.
    mask_sha256 : str
        SHA-256 of the mask's shape and labels (not of the PNG bytes), hex.
    shape : (int, int)
        ``(rows, cols)`` of the mask, px.
    """

    index: int
    capture_time_ns: int
    status: FrameStatus
    source_name: str | None
    methods: tuple[str, ...]
    params: Mapping[str, Any]
    strokes: tuple[Any, ...]
    history: tuple[HistoryEntry, ...]
    version: int = 0
    kind: MaskKind = MaskKind.EXTERNAL
    mask_name: str = ""
    mask_sha256: str = ""
    shape: tuple[int, int] = (0, 0)


def write_conflict(current: FrameRecord | None, *, status: FrameStatus, kind: MaskKind, mask_sha256: str,
                   session: str = "") -> str | None:
    """The one rule that protects a person's work: why a write may not replace `current`, or None.

    A frame that is edited, reviewed or imported is replaced only

    * by the same mask (a change of status, such as accepting it);
    * by annotate's rebuild from strokes (:attr:`MaskKind.STROKES`), when the
      current mask was made by annotate too and so can be rebuilt;

    Anything else needs ``force``: a proposal replacing a person's work, a
    rebuild replacing a mask made elsewhere, or a mask made elsewhere
    replacing a person's different mask.
    """
    if current is None or current.status not in PROTECTED_STATUSES or mask_sha256 == current.mask_sha256:
        return None
    where = f"frame {current.index}" + (f" of session {session!r}" if session else "")
    if status is FrameStatus.PROPOSED or kind is MaskKind.PROPOSAL:
        return (f"{where} is {current.status.value}; a proposed mask would replace that work. "
                "Nothing was written; force the write to replace it")
    if kind is MaskKind.STROKES and current.kind is not MaskKind.EXTERNAL:
        return None
    if kind is MaskKind.STROKES:
        return (f"{where} holds a mask made outside annotate (imported or corrected in another tool), which strokes "
                "cannot rebuild: adding strokes would replace it by a corrected proposal. Nothing was written; "
                "force the write to replace it")
    return (f"{where} is {current.status.value} and holds a different mask, made by "
            f"{current.kind.value}; the incoming mask would replace it. Nothing was written; force the write to replace it")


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


# --------------------------------------------------------------------------
# The store
# --------------------------------------------------------------------------


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS settings (id INTEGER PRIMARY KEY, sha256 TEXT NOT NULL UNIQUE, json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS frames (
    idx INTEGER PRIMARY KEY,
    version INTEGER NOT NULL,
    capture_time_ns INTEGER NOT NULL,
    status TEXT NOT NULL,
    kind TEXT NOT NULL,
    source_name TEXT,
    methods TEXT NOT NULL,
    settings_id INTEGER NOT NULL REFERENCES settings(id),
    strokes TEXT NOT NULL,
    mask_name TEXT NOT NULL,
    mask_sha256 TEXT NOT NULL,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS history (
    idx INTEGER NOT NULL, version INTEGER NOT NULL, status TEXT NOT NULL, time_ns INTEGER NOT NULL,
    strokes INTEGER NOT NULL, PRIMARY KEY (idx, version)
);
-- Mask files not pointed at by any record: staged by a write not yet committed ('pending'),
-- or replaced by a newer version ('superseded'). Removed after the commit or by the next write.
CREATE TABLE IF NOT EXISTS files (name TEXT PRIMARY KEY, state TEXT NOT NULL);
"""


@dataclass
class _Op:
    """One frame's change in a transaction: a new mask (png not None) or a new status for the same mask."""

    index: int
    status: FrameStatus
    expected: Any  # int, None (no record expected) or ANY_VERSION
    force: bool
    fields: dict[str, Any] | None = None  # None: keep the record's fields (a change of status)
    png: bytes | None = None
    sha256: str = ""
    shape: tuple[int, int] = (0, 0)
    kind: MaskKind | None = None
    name: str = ""


class AnnotationStore:
    """The annotations of one session, in ``root/<session stem>/``.

    The store keeps no state besides its paths and the session's identity:
    every call reads the index, so several processes may use one session's
    store at the same time. Readers never wait; writers take the folder's
    lock for the few milliseconds of staging and committing.

    Parameters
    ----------
    root : path
        The store's root folder (created on the first write).
    session_stem : str
        The session's name, e.g. from :func:`session_stem`; one folder name.
    session_path : path, optional
        Where the session's recording is, noted in the index on writes.
    session_id : str, optional
        The session's identity (:attr:`workbench.store.session.SessionReader.session_id`).
        The first write binds the folder to it; a store bound to another id
        refuses every call with :class:`SessionMismatchError`.

    Raises
    ------
    AnnotationPathError
        `session_stem` is empty, ``.`` or ``..``, holds a path separator, or
        the folder resolves outside `root` (e.g. through a symbolic link).
    """

    def __init__(
        self, root: str | os.PathLike[str], session_stem: str, *, session_path: str | os.PathLike[str] | None = None,
        session_id: str | None = None,
    ) -> None:
        self._stem = _checked_stem(session_stem)
        self._root = Path(root)
        self._folder = self._root / self._stem
        if self._folder.resolve().parent != self._root.resolve():
            raise AnnotationPathError(
                f"session stem {self._stem!r}: its folder {self._folder} resolves outside the store's root {self._root}"
            )
        self._session_path = None if session_path is None else os.fspath(session_path)
        self._session_id = session_id

    @classmethod
    def for_session(cls, root: str | os.PathLike[str], session_path: str | os.PathLike[str]) -> AnnotationStore:
        """The store of the session recorded at `session_path` (stem from its file name, bound to its id)."""
        return cls(root, session_stem(session_path), session_path=session_path, session_id=_session_id_of(session_path))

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
    def index_path(self) -> Path:
        return self._folder / INDEX_NAME

    # -- reading -------------------------------------------------------------------

    def session_path(self) -> str | None:
        """The session's recording path as last noted in the index, or None."""
        with self._reading() as db:
            return None if db is None else _meta(db).get("session_path")

    def bound_session_id(self) -> str | None:
        """The id of the session this folder is bound to, or None while unbound."""
        with self._reading() as db:
            return None if db is None else _meta(db).get("session_id")

    def frames(self) -> list[FrameRecord]:
        """Every annotated frame, by increasing index; empty when nothing is stored.

        Raises
        ------
        ManifestError
            The index (or a version-1 manifest to migrate) cannot be read.
        SessionMismatchError
            The folder belongs to another session.
        """
        with self._reading() as db:
            return [] if db is None else _select_records(db, None)

    def get(self, index: int) -> FrameRecord | None:
        """Frame `index`'s record, or None when it is not annotated."""
        index = _checked_index(index)
        with self._reading() as db:
            if db is None:
                return None
            found = _select_records(db, index)
            return found[0] if found else None

    def mask_path(self, index: int) -> Path:
        """Path of the file that holds frame `index`'s current mask.

        Raises
        ------
        FrameNotFoundError
            The store has no record of the frame.
        """
        record = self.get(index)
        if record is None:
            raise FrameNotFoundError(f"no annotation of frame {index} in {self._folder}")
        return self._folder / record.mask_name

    def read_mask(self, index: int) -> np.ndarray:
        """Frame `index`'s labels.

        Returns
        -------
        mask : (H, W) uint8 ndarray
            0 = not free, 1 = free, 255 = ignore.

        Raises
        ------
        FrameNotFoundError
            The store has no record of the frame.
        MaskFileError
            The PNG is missing, unreadable, not a single-channel image of
            labels, or not the mask its record describes.
        """
        for attempt in range(3):  # a concurrent write may supersede the file between the record and the read
            record = self.get(index)
            if record is None:
                raise FrameNotFoundError(f"no annotation of frame {index} in {self._folder}")
            try:
                mask = _read_mask_png(self._folder / record.mask_name)
            except MaskFileError:
                newer = self.get(index)
                if attempt < 2 and newer is not None and newer.version != record.version:
                    continue
                raise
            if record.mask_sha256 and _mask_sha256(mask) != record.mask_sha256:
                raise MaskFileError(
                    f"{self._folder / record.mask_name}: the file is not the mask frame {index}'s record describes "
                    f"(changed by hand?); restore it, or write the frame again with --force"
                )
            return mask
        raise AssertionError("unreachable")

    def verify(self) -> list[str]:
        """Check every record against its mask file; the problems found, one line each (empty: consistent)."""
        problems = []
        for record in self.frames():
            try:
                self.read_mask(record.index)
            except AnnotationError as error:
                problems.append(str(error))
        return problems

    # -- writing -------------------------------------------------------------------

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
        expected_version: int | None | Any = ANY_VERSION,
    ) -> FrameRecord:
        """Store frame `index`'s mask and record, replacing an earlier one, in one transaction.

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
            JSON-compatible settings (str keys; no NaN). Annotate's hold
            ``proposal``; a mask whose settings do not is made elsewhere.
        strokes : sequence, optional
            JSON-compatible editing strokes.
        force : bool
            Replace a person's work or a mask made elsewhere (see :func:`write_conflict`).
        expected_version : int, None or ANY_VERSION
            The version of the record this write is based on (None: no
            record); the write commits only if it is still current.

        Returns
        -------
        FrameRecord
            The stored record, its history ending with this change.

        Raises
        ------
        InvalidAnnotationError
            The mask or a field is malformed.
        StaleRecordError
            The record is no longer at `expected_version`; nothing is written.
        AnnotationConflictError
            The write would replace protected work and `force` is False; nothing is written.
        ManifestError
            The index on disk cannot be read; nothing is written.
        """
        with self.transaction() as txn:
            txn.write(index, mask, status=status, capture_time_ns=capture_time_ns, source_name=source_name,
                      methods=methods, params=params, strokes=strokes, force=force, expected_version=expected_version)
        return txn.records[_checked_index(index)]

    def set_status(self, index: int, status: FrameStatus | str, *, expected_version: int | Any = ANY_VERSION) -> FrameRecord:
        """Give frame `index` a new status, its mask and everything else kept (e.g. accept it as reviewed)."""
        with self.transaction() as txn:
            txn.set_status(index, status, expected_version=expected_version)
        return txn.records[_checked_index(index)]

    @contextlib.contextmanager
    def transaction(self) -> Iterator[_Transaction]:
        """Several frames' changes, committed together when the block ends, or none if it raises.

        Nothing is written before the block ends: the masks are encoded as
        they are given, then staged and committed under the folder's lock.
        After the block, ``txn.records`` maps each changed frame to its new record.
        """
        txn = _Transaction(self)
        yield txn
        if txn.ops:
            txn.records = self._commit(txn.ops)

    def _commit(self, ops: Sequence[_Op]) -> dict[int, FrameRecord]:
        with _locked(self._folder):
            db = self._open(create=True)
            try:
                _collect_garbage(db, self._folder)
                self._check(db, ops)  # early, before any file is staged
                staged = [op for op in ops if op.png is not None]
                for op in staged:
                    op.name = _new_mask_name(op.index)
                if staged:
                    with _atomic(db):
                        db.executemany("INSERT INTO files (name, state) VALUES (?, 'pending')",
                                       [(op.name,) for op in staged])
                try:
                    for op in staged:
                        _stage_file(self._folder / op.name, op.png)
                    if staged:
                        _fsync_folder(self._folder)
                    superseded = self._apply(db, ops)
                except OSError as error:
                    _discard_staged(db, self._folder, [op.name for op in staged])
                    if error.filename is not None:
                        raise
                    # name the folder (os.write and fsync errors name no file); nothing was committed
                    raise OSError(error.errno, f"{error.strerror or error}; nothing of this change was written",
                                  str(self._folder)) from None
                except BaseException:
                    _discard_staged(db, self._folder, [op.name for op in staged])
                    raise
                _remove_files(db, self._folder, superseded)
                return {op.index: _select_records(db, op.index)[0] for op in ops}
            except sqlite3.Error as error:
                raise _index_error(self.index_path, error) from None
            finally:
                db.close()

    def _check(self, db: sqlite3.Connection, ops: Sequence[_Op]) -> dict[int, FrameRecord | None]:
        """Every op against the current records: versions, the protection rule, a status change's mask."""
        currents = {}
        for op in ops:
            found = _select_records(db, op.index)
            current = found[0] if found else None
            currents[op.index] = current
            if op.expected is not ANY_VERSION and op.expected != (None if current is None else current.version):
                raise StaleRecordError(op.index, op.expected, current, self._folder)
            if op.png is None:
                if current is None:
                    raise FrameNotFoundError(f"no annotation of frame {op.index} in {self._folder}")
                if not (self._folder / current.mask_name).is_file():
                    raise MaskFileError(f"{self._folder / current.mask_name}: frame {op.index}'s mask file is "
                                        "missing; nothing was written")
                continue
            conflict = None if op.force else write_conflict(current, status=op.status, kind=op.kind,
                                                            mask_sha256=op.sha256, session=self._stem)
            if conflict is not None:
                raise AnnotationConflictError(conflict, index=op.index)
        return currents

    def _apply(self, db: sqlite3.Connection, ops: Sequence[_Op]) -> list[str]:
        """The one transaction of a commit; returns the mask files it superseded."""
        now_ns = time.time_ns()
        superseded = []
        db.execute("BEGIN IMMEDIATE")
        try:
            currents = self._check(db, ops)  # again, inside the transaction that writes
            self._bind(db)
            for op in ops:
                current = currents[op.index]
                version = 1 if current is None else current.version + 1
                if op.png is None:
                    db.execute("UPDATE frames SET version = ?, status = ? WHERE idx = ?", (version, op.status.value, op.index))
                    strokes = len(current.strokes)
                else:
                    strokes = len(op.fields["strokes"])
                    _upsert_frame(db, op, version)
                    if current is not None and current.mask_name != op.name:
                        superseded.append(current.mask_name)
                db.execute("INSERT OR REPLACE INTO history (idx, version, status, time_ns, strokes) VALUES (?, ?, ?, ?, ?)",
                           (op.index, version, op.status.value, now_ns, strokes))
            db.executemany("DELETE FROM files WHERE name = ?", [(op.name,) for op in ops if op.png is not None])
            db.executemany("INSERT OR REPLACE INTO files (name, state) VALUES (?, 'superseded')", [(n,) for n in superseded])
            _commit_point(db)
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        return superseded

    def rebind(self) -> None:
        """Bind the folder to this store's session, replacing the session it was bound to.

        For a command that replaces a session and its annotations by a new
        recording of the same name (``import kitti --overwrite``); it checks
        itself that no person's work is in the folder.
        """
        if self._session_id is None or not (self.index_path.exists() or (self._folder / MANIFEST_NAME).exists()):
            return
        with _locked(self._folder):
            own, self._session_id = self._session_id, None  # open without the identity check
            try:
                db = self._open(create=True)
            finally:
                self._session_id = own
            try:
                with _atomic(db):
                    db.execute("DELETE FROM meta WHERE key = 'session_id'")
                    self._bind(db)
            finally:
                db.close()

    def _bind(self, db: sqlite3.Connection) -> None:
        meta = _meta(db)
        if self._session_id is not None and meta.get("session_id") is None:
            db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('session_id', ?)", (self._session_id,))
        if self._session_path is not None and meta.get("session_path") != self._session_path:
            db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('session_path', ?)", (self._session_path,))

    @contextlib.contextmanager
    def frame_lock(self, index: int) -> Iterator[None]:
        """Hold off other writers of frame `index` that ask for the same lock, while a change to it is computed.

        Cooperative: annotate takes it around reading a frame's record,
        recomputing the mask and writing it, so that concurrent runs on one
        frame take turns instead of recomputing after a refused write. The
        compare-and-swap of :meth:`write` stays the guarantee for writers that
        do not take it. A POSIX byte-range lock on a file of its own (closing
        any descriptor of a file drops a process's POSIX locks on it, so no
        other code opens this one).
        """
        index = _checked_index(index)
        self._folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self._folder / FRAME_LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX, 1, index)
            yield
        finally:
            os.close(fd)  # releases the lock

    # -- the index file ----------------------------------------------------------------

    @contextlib.contextmanager
    def _reading(self) -> Iterator[sqlite3.Connection | None]:
        if not self.index_path.exists() and not (self._folder / MANIFEST_NAME).exists():
            yield None
            return
        if not self.index_path.exists():
            with _locked(self._folder):
                db = self._open(create=False)
        else:
            db = self._open(create=False)
        try:
            yield db
        except sqlite3.Error as error:
            raise _index_error(self.index_path, error) from None
        finally:
            db.close()

    def _open(self, *, create: bool) -> sqlite3.Connection:
        """A connection to the index; migrates a version-1 store (the caller holds the lock if there is none yet)."""
        if not self.index_path.exists() and (self._folder / MANIFEST_NAME).exists():
            _migrate(self._folder, self._stem)
        if self.index_path.is_symlink():
            raise ManifestError(f"{self.index_path}: a symbolic link; the index must be a file of the folder")
        if create and not self.index_path.exists():
            _create_index(self._folder, self._stem)
        try:
            db = sqlite3.connect(self.index_path, timeout=60, isolation_level=None)
            db.execute("PRAGMA busy_timeout = 60000")
            if create:
                db.execute("PRAGMA journal_mode = WAL")
            db.execute("PRAGMA synchronous = FULL")
            meta = _meta(db)
        except sqlite3.Error as error:
            raise _index_error(self.index_path, error) from None
        if meta.get("schema_version") is None:  # an empty or foreign SQLite file: never given a schema here
            db.close()
            raise ManifestError(f"{self.index_path}: not a workbench annotation index (it has no schema version); "
                                "nothing was changed. Restore the folder from a backup")
        if meta.get("schema_version") != str(SCHEMA_VERSION):
            db.close()
            raise ManifestError(f"{self.index_path}: schema version {meta.get('schema_version')}, this workbench "
                                f"reads version {SCHEMA_VERSION}; nothing was changed")
        bound = meta.get("session_id")
        if self._session_id is not None and bound is not None and bound != self._session_id:
            db.close()
            where = meta.get("session_path") or "another file"
            raise SessionMismatchError(
                f"{self._folder} holds the annotations of another session with the same name "
                f"(session id {bound}, last seen at {where}); {self._session_path or 'this session'} is a different "
                f"recording (session id {self._session_id}). To keep both, give this one its own annotation root "
                "(--annotations OTHER_ROOT) or rename one of the files"
            )
        return db


class _Transaction:
    """The changes of one :meth:`AnnotationStore.transaction` block."""

    def __init__(self, store: AnnotationStore) -> None:
        self._store = store
        self.ops: list[_Op] = []
        self.records: dict[int, FrameRecord] = {}

    def write(self, index: int, mask: np.ndarray, *, status: FrameStatus | str, capture_time_ns: int,
              source_name: str | None = None, methods: Sequence[str] = (), params: Mapping[str, Any] | None = None,
              strokes: Sequence[Any] | None = None, force: bool = False,
              expected_version: int | None | Any = ANY_VERSION) -> None:
        """Add a frame's new mask and record to the transaction (see :meth:`AnnotationStore.write`)."""
        index = self._new_index(index)
        mask = _checked_mask(mask)
        fields = _checked_fields(status, capture_time_ns, source_name, methods, params, strokes)
        self.ops.append(_Op(
            index=index, status=fields["status"], expected=_checked_expected(expected_version), force=bool(force),
            fields=fields, png=_encode_mask_png(mask), sha256=_mask_sha256(mask), shape=mask.shape,
            kind=MaskKind.of(fields["status"], fields["params"], fields["strokes"]),
        ))

    def set_status(self, index: int, status: FrameStatus | str, *, expected_version: int | Any = ANY_VERSION) -> None:
        """Add a change of frame `index`'s status alone to the transaction."""
        index = self._new_index(index)
        self.ops.append(_Op(index=index, status=_checked_status(status), expected=_checked_expected(expected_version),
                            force=False))

    def _new_index(self, index: int) -> int:
        index = _checked_index(index)
        if any(op.index == index for op in self.ops):
            raise InvalidAnnotationError(f"frame {index} is changed twice in one transaction; expected each frame once")
        return index


def _session_id_of(session_path: str | os.PathLike[str]) -> str | None:
    """The session's identity, or None where the file is not there to ask (a store made ahead of its session)."""
    from workbench.store import locations

    if locations.is_url(session_path):
        if not locations.exists(session_path):  # an object store: one request
            return None
    elif not Path(session_path).is_file():
        return None
    from workbench.store.session import SessionFormatError, SessionReader  # the session files know their identity

    reader = SessionReader(session_path)
    try:
        return reader.session_id
    except SessionFormatError:
        return None  # no id and no frame to derive one from: nothing to annotate, nothing to bind


def _create_index(folder: Path, stem: str) -> None:
    """A new, empty index, made whole under a temporary name and renamed into place (the caller holds the lock)."""
    temp = folder / f".{INDEX_NAME}.new"
    temp.unlink(missing_ok=True)
    db = sqlite3.connect(temp, isolation_level=None)
    try:
        _create_schema(db, stem)
    finally:
        db.close()
    with open(temp, "rb+") as file:
        os.fsync(file.fileno())
    os.replace(temp, folder / INDEX_NAME)
    _fsync_folder(folder)


def _create_schema(db: sqlite3.Connection, stem: str) -> None:
    db.executescript(_SCHEMA)  # CREATE ... IF NOT EXISTS: a no-op on an index that has its schema
    with _atomic(db):
        db.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        db.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('stem', ?)", (stem,))


@contextlib.contextmanager
def _atomic(db: sqlite3.Connection) -> Iterator[None]:
    """One explicit transaction (the connections are in autocommit mode): committed, or rolled back on any error."""
    db.execute("BEGIN IMMEDIATE")
    try:
        yield
    except BaseException:
        if db.in_transaction:
            db.execute("ROLLBACK")
        raise
    db.execute("COMMIT")


def _commit_point(db: sqlite3.Connection) -> None:
    """COMMIT; its own function so that tests can inject a failure at exactly this step."""
    db.execute("COMMIT")


def _meta(db: sqlite3.Connection) -> dict[str, str]:
    try:
        return dict(db.execute("SELECT key, value FROM meta").fetchall())
    except sqlite3.OperationalError:
        return {}  # an index not yet given its schema


def _upsert_frame(db: sqlite3.Connection, op: _Op, version: int) -> None:
    fields = op.fields
    settings_json = json.dumps(dict(fields["params"]), sort_keys=True, allow_nan=False)
    settings_sha = hashlib.sha256(settings_json.encode("utf-8")).hexdigest()
    db.execute("INSERT OR IGNORE INTO settings (sha256, json) VALUES (?, ?)", (settings_sha, settings_json))
    (settings_id,) = db.execute("SELECT id FROM settings WHERE sha256 = ?", (settings_sha,)).fetchone()
    db.execute(
        "INSERT OR REPLACE INTO frames (idx, version, capture_time_ns, status, kind, source_name, methods, settings_id, "
        "strokes, mask_name, mask_sha256, rows, cols) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (op.index, version, fields["capture_time_ns"], op.status.value, op.kind.value, fields["source_name"],
         json.dumps(list(fields["methods"])), settings_id, json.dumps(list(fields["strokes"]), allow_nan=False),
         op.name, op.sha256, op.shape[0], op.shape[1]),
    )


_RECORD_QUERY = (
    "SELECT f.idx, f.version, f.capture_time_ns, f.status, f.kind, f.source_name, f.methods, s.id, s.json, f.strokes, "
    "f.mask_name, f.mask_sha256, f.rows, f.cols FROM frames f JOIN settings s ON s.id = f.settings_id"
)


def _select_records(db: sqlite3.Connection, index: int | None) -> list[FrameRecord]:
    """Records with their history: one frame's, or (index None) every frame's by increasing index."""
    if index is None:
        rows = db.execute(_RECORD_QUERY + " ORDER BY f.idx").fetchall()
        history_rows = db.execute("SELECT idx, status, time_ns, strokes FROM history ORDER BY idx, version").fetchall()
    else:
        rows = db.execute(_RECORD_QUERY + " WHERE f.idx = ?", (index,)).fetchall()
        history_rows = db.execute(
            "SELECT idx, status, time_ns, strokes FROM history WHERE idx = ? ORDER BY version", (index,)).fetchall()
    histories: dict[int, list[HistoryEntry]] = {}
    for idx, status, time_ns, strokes in history_rows:
        histories.setdefault(idx, []).append(
            HistoryEntry(status=FrameStatus(status), time_utc=_iso_utc(time_ns), time_ns=time_ns, strokes=strokes))
    settings_cache: dict[int, dict] = {}
    records = []
    for (idx, version, capture_ns, status, kind, source, methods, settings_id, settings_json, strokes, name, sha,
         rows_px, cols_px) in rows:
        if settings_id not in settings_cache:
            settings_cache[settings_id] = json.loads(settings_json)
        records.append(FrameRecord(
            index=idx, capture_time_ns=capture_ns, status=FrameStatus(status), source_name=source,
            methods=tuple(json.loads(methods)), params=MappingProxyType(settings_cache[settings_id]),
            strokes=tuple(json.loads(strokes)), history=tuple(histories.get(idx, ())), version=version,
            kind=MaskKind(kind), mask_name=name, mask_sha256=sha, shape=(rows_px, cols_px),
        ))
    return records


def _index_error(path: Path, error: sqlite3.Error) -> AnnotationError:
    if isinstance(error, sqlite3.OperationalError) and "full" in str(error).lower():
        return ManifestError(f"{path}: the disk is full ({error}); nothing of this change was written")
    return ManifestError(f"{path}: the annotation index cannot be read or written ({type(error).__name__}: {error}); "
                         "nothing was changed. Restore the folder from a backup if the file was damaged")


# -- mask files --------------------------------------------------------------------


def _new_mask_name(index: int) -> str:
    return f"{index:06d}.{secrets.token_hex(4)}.png"


def _stage_file(path: Path, data: bytes) -> None:
    """Write a new mask file under its own, new name, and fsync it.

    The name is listed as pending in the index before this runs, so a crash
    half-way leaves a file the next write removes; no record points at it
    until the commit. ``O_EXCL`` means an existing file is never overwritten.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())


def _fsync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _collect_garbage(db: sqlite3.Connection, folder: Path) -> None:
    """Remove mask files that no record points to: left by a crash, or superseded (the caller holds the lock)."""
    try:
        names = [name for (name,) in db.execute("SELECT name FROM files").fetchall()]
    except sqlite3.OperationalError:
        return
    _remove_files(db, folder, names)


def _remove_files(db: sqlite3.Connection, folder: Path, names: Sequence[str]) -> None:
    removed = []
    for name in names:
        try:
            os.unlink(folder / name)
        except FileNotFoundError:
            pass
        except OSError:
            continue  # nothing after the commit may fail the write: the row stays, for the next write
        removed.append(name)
    if not removed:
        return
    with contextlib.suppress(sqlite3.Error):  # on a full disk the rows stay; the next write removes them
        with _atomic(db):
            db.executemany("DELETE FROM files WHERE name = ?", [(n,) for n in removed])


def _discard_staged(db: sqlite3.Connection, folder: Path, names: Sequence[str]) -> None:
    """After a failed commit: the staged files go; their 'pending' rows go too where the disk allows."""
    for name in names:
        with contextlib.suppress(OSError):
            os.unlink(folder / name)
    with contextlib.suppress(sqlite3.Error):
        with _atomic(db):
            db.executemany("DELETE FROM files WHERE name = ?", [(n,) for n in names])


# -- migration of version-1 stores --------------------------------------------------


def _migrate(folder: Path, stem: str) -> None:
    """Build the index of a version-1 store from its manifest.json, then keep the manifest as manifest.v1.json.

    The index is built under a temporary name and renamed into place, so a
    crash leaves the version-1 store as it was. Mask files keep their names.
    """
    manifest = _read_manifest(folder / MANIFEST_NAME)
    if manifest is None:
        return
    temp = folder / f".{INDEX_NAME}.migrating"
    for leftover in (temp, Path(f"{temp}-journal")):
        leftover.unlink(missing_ok=True)
    db = sqlite3.connect(temp, isolation_level=None)
    try:
        _create_schema(db, stem)
        db.execute("BEGIN IMMEDIATE")
        if manifest.session_path is not None:
            db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('session_path', ?)", (manifest.session_path,))
            with contextlib.suppress(Exception):  # the recording may be gone or unreadable: then the store stays unbound
                bound = _session_id_of(manifest.session_path)
                if bound is not None:
                    db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('session_id', ?)", (bound,))
        for record in manifest.frames.values():
            _insert_migrated(db, folder, record)
        db.execute("COMMIT")
    except BaseException:
        db.close()
        temp.unlink(missing_ok=True)
        raise
    db.close()
    with open(temp, "rb+") as file:
        os.fsync(file.fileno())
    os.replace(temp, folder / INDEX_NAME)
    os.replace(folder / MANIFEST_NAME, folder / MIGRATED_MANIFEST_NAME)
    _fsync_folder(folder)


def _insert_migrated(db: sqlite3.Connection, folder: Path, record: dict[str, Any]) -> None:
    name = f"{record['index']:06d}.png"
    try:
        mask = _read_mask_png(folder / name)
        sha, shape = _mask_sha256(mask), mask.shape
    except MaskFileError:
        sha, shape = "", (0, 0)  # kept as it was: reading it reports the problem, as before
    status = FrameStatus(record["status"])
    op = _Op(index=record["index"], status=status, expected=ANY_VERSION, force=True, fields=record, sha256=sha,
             shape=shape, kind=MaskKind.of(status, record["params"], record["strokes"]), name=name)
    history = record["history"]
    _upsert_frame(db, op, max(1, len(history)))
    for version, entry in enumerate(history, start=1):
        db.execute("INSERT INTO history (idx, version, status, time_ns, strokes) VALUES (?, ?, ?, ?, ?)",
                   (record["index"], version, entry["status"], entry["time_ns"], len(record["strokes"])))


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


def _checked_status(status: object) -> FrameStatus:
    try:
        return FrameStatus(status)
    except ValueError:
        allowed = ", ".join(s.value for s in FrameStatus)
        raise InvalidAnnotationError(f"status: expected one of {allowed}, got {status!r}") from None


def _checked_expected(version: object) -> Any:
    if version is ANY_VERSION or version is None:
        return version
    if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or version < 1:
        raise InvalidAnnotationError(f"expected_version: expected a version >= 1, None or ANY_VERSION, got {version!r}")
    return int(version)


def _checked_fields(status, capture_time_ns, source_name, methods, params, strokes) -> dict[str, Any]:
    """The record's fields besides index and history, checked and frozen."""
    status = _checked_status(status)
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


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive advisory lock of the session folder, around staging and committing a write.

    Readers need none: SQLite's WAL gives them a consistent snapshot. The
    lock file is opened without following a symbolic link, so a link planted
    there cannot make the store create or lock a file elsewhere.
    """
    folder.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise AnnotationPathError(f"{folder / LOCK_NAME} is a symbolic link; the store's lock must be a plain "
                                      "file of the folder. Remove the link") from None
        raise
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


def _mask_sha256(mask: np.ndarray) -> str:
    """SHA-256 of a mask's shape and labels: the same for the same mask however its PNG was encoded."""
    digest = hashlib.sha256(f"{mask.shape[0]}x{mask.shape[1]}:".encode("ascii"))
    digest.update(np.ascontiguousarray(mask, np.uint8).data)
    return digest.hexdigest()


def _read_mask_png(path: Path) -> np.ndarray:
    size = image_header_size(path) if path.is_file() else None
    if size is not None:
        check_pixels(*size, what=f"mask {path}")  # before decoding: a PNG header may claim any size
    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            mask = np.array(image) if mode in ("P", "L") else None
    except FileNotFoundError:
        raise MaskFileError(f"{path}: the store lists this frame but its mask file is missing") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise MaskFileError(f"{path}: not a readable PNG ({error})") from None
    if mask is None:
        raise MaskFileError(f"{path}: expected an indexed (palette) or grey PNG of labels, got mode {mode!r}")
    bad = _other_values(mask)
    if bad:
        raise MaskFileError(f"{path}: expected labels 0, 1 and 255 only, got values {bad}")
    return mask


# --------------------------------------------------------------------------
# Version-1 manifests (read once, to migrate)
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Manifest:
    stem: str
    session_path: str | None
    frames: Mapping[int, dict[str, Any]]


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
        if version != 1:
            raise _Invalid(f"version {version}, this workbench migrates version 1")
        session = _get(document, "session", dict, "manifest")
        stem = _get(session, "stem", str, "session")
        session_path = _get(session, "path", (str, type(None)), "session")
        frames: dict[int, dict[str, Any]] = {}
        for position, entry in enumerate(_get(document, "frames", list, "manifest")):
            record = _parse_record(entry, f"frames[{position}]")
            if record["index"] in frames:
                raise _Invalid(f"frame {record['index']} is listed twice")
            frames[record["index"]] = record
    except _Invalid as error:
        raise ManifestError(f"{path}: not a workbench annotation manifest ({error}); nothing was changed") from None
    return _Manifest(stem, session_path, frames)


def _parse_record(entry: object, where: str) -> dict[str, Any]:
    """A version-1 frame entry, checked, as the fields of a record (history as dicts)."""
    index = _get(entry, "index", int, where)
    if not 0 <= index <= MAX_FRAME_INDEX:
        raise _Invalid(f"{where}: index {index} outside 0 ... {MAX_FRAME_INDEX}")
    history = []
    for number, item in enumerate(_get(entry, "history", list, where)):
        at = f"{where}.history[{number}]"
        history.append({"status": _status(_get(item, "status", str, at), at).value,
                        "time_ns": _get(item, "time_ns", int, at)})
    methods = _get(entry, "methods", list, where)
    if not all(isinstance(m, str) for m in methods):
        raise _Invalid(f"{where}: 'methods' should be a list of names, got {methods!r}")
    return {
        "index": index,
        "capture_time_ns": _get(entry, "capture_time_ns", int, where),
        "status": _status(_get(entry, "status", str, where), where).value,
        "source_name": _get(entry, "source_name", (str, type(None)), where),
        "methods": tuple(methods),
        "params": _get(entry, "params", dict, where),
        "strokes": tuple(_get(entry, "strokes", list, where)),
        "history": history,
    }


def _status(value: str, where: str) -> FrameStatus:
    try:
        return FrameStatus(value)
    except ValueError:
        allowed = ", ".join(s.value for s in FrameStatus)
        raise _Invalid(f"{where}: status {value!r} is not one of {allowed}") from None

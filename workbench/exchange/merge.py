"""Incoming masks into the annotation store: all checked, then written in one transaction, or none.

Nothing a person made is lost: a frame whose stored mask is edited, reviewed
or imported and differs from the incoming one is a conflict, refused without
``force``; an identical one is left as it is.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from workbench.exchange.common import _SHOWN, ExchangeFormatError, ImportConflictError, ImportStatus, IncomingFrame
from workbench.store.annotations import PROTECTED_STATUSES, AnnotationConflictError, AnnotationStore, FrameStatus, MaskFileError, MaskKind, write_conflict


@dataclass(frozen=True)
class ImportReport:
    """What an import did.

    Parameters
    ----------
    written : tuple of int
        Frames whose mask and record were written.
    unchanged : tuple of int
        Frames whose stored (edited, reviewed or imported) mask equals the incoming one; left as they are.
    """

    written: tuple[int, ...]
    unchanged: tuple[int, ...]


def import_frames(
    store: AnnotationStore,
    incoming: Sequence[IncomingFrame],
    *,
    times_ns: Mapping[int, int],
    sources: Mapping[int, str | None] | None = None,
    status: ImportStatus | str | None = None,
    force: bool = False,
    origin: Mapping[str, Any] | None = None,
) -> ImportReport:
    """Write incoming masks into the store, after checking all of them, in one transaction.

    A frame whose stored mask is edited, reviewed or imported and differs from
    the incoming one is a conflict: without `force` nothing is written and the
    error lists them. Such a frame whose stored mask is identical is left as it
    is (with `force`, it is written again with the new status). Proposed or
    unannotated frames are written, except that, when `status` is not given,
    a proposal that comes back unchanged stays as it is: a round trip through
    another tool does not turn untouched proposals into ground truth.

    Parameters
    ----------
    store : AnnotationStore
    incoming : sequence of IncomingFrame
        Frames of the session (checked by the caller), each index once.
    times_ns : mapping
        Capture time of every incoming frame, ns.
    sources : mapping, optional
        Source name of each frame.
    status : ImportStatus, optional
        Status of the written masks; default ``edited``, leaving unchanged proposals proposed.
    force : bool
        Replace differing edited, reviewed or imported masks.
    origin : mapping, optional
        JSON-compatible note of where the masks came from, stored as the records' ``params``.

    Raises
    ------
    ImportConflictError
        Conflicts and not `force`; nothing was written.
    ExchangeFormatError
        A mask that does not decode; nothing was written.
    """
    explicit = status is not None
    status = FrameStatus(ImportStatus(ImportStatus.EDITED if status is None else status).value)
    twice = sorted(i for i, n in Counter(frame.index for frame in incoming).items() if n > 1)
    if twice:
        raise ExchangeFormatError(f"frames {twice[:_SHOWN]} come more than once; expected each frame once")
    records = {r.index: r for r in store.frames()}
    params = dict(origin or {})
    to_write, unchanged, conflicts = [], [], []
    for frame in incoming:  # first pass: decode and compare all, write nothing
        mask = frame.mask()
        previous = records.get(frame.index)
        keeps = previous is not None and not force and (
            previous.status in PROTECTED_STATUSES or (previous.status is FrameStatus.PROPOSED and not explicit))
        if keeps and _same_mask(store, frame.index, mask):
            unchanged.append(frame.index)
        elif previous is None or force or write_conflict(
                previous, status=status, kind=MaskKind.of(status, params, ()), mask_sha256="") is None:
            to_write.append(frame)
        else:
            conflicts.append(previous)
    if conflicts:
        shown = ", ".join(f"{r.index} ({r.status.value})" for r in conflicts[:_SHOWN * 2])
        more = f" and {len(conflicts) - 2 * _SHOWN} more" if len(conflicts) > 2 * _SHOWN else ""
        raise ImportConflictError(
            f"{len(conflicts)} frames of {store.folder} hold a person's or imported mask that differs from the "
            f"incoming one: {shown}{more}. Nothing was written; pass --force to replace them"
        )
    # One transaction: every frame or none, each at the version compared above (a frame another
    # process changed meanwhile stops the whole import, and the store checks the protection rule again).
    try:
        with store.transaction() as txn:
            for frame in to_write:
                previous = records.get(frame.index)
                txn.write(frame.index, frame.mask(), status=status, capture_time_ns=int(times_ns[frame.index]),
                          source_name=(sources or {}).get(frame.index), params=params, force=force,
                          expected_version=None if previous is None else previous.version)
    except AnnotationConflictError as error:
        raise ImportConflictError(f"{error}. Nothing was imported: run the import again") from None
    return ImportReport(written=tuple(frame.index for frame in to_write), unchanged=tuple(unchanged))


def _same_mask(store: AnnotationStore, index: int, mask: np.ndarray) -> bool:
    try:
        stored = store.read_mask(index)
    except MaskFileError:
        return False  # a missing or broken stored mask is not the incoming one
    return stored.shape == mask.shape and np.array_equal(stored, mask)

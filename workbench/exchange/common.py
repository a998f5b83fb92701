"""What the exchange formats share: errors, the frames exported and imported, frame names.

``workbench.exchange.coco`` and ``workbench.exchange.cvat`` read and write the
two formats, ``workbench.exchange.merge`` writes incoming masks into the
store; the ``workbench export`` and ``workbench import`` commands
(``workbench.commands.export``, ``workbench.commands.import_``) use them.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from workbench.errors import WorkbenchError
from workbench.store.annotations import FREE, IGNORE, MAX_FRAME_INDEX, NOT_FREE, FrameStatus
from workbench.store.session import EncodedImage

# Label names accepted on import (after lower-casing, '-' and ' ' as '_').
_NAMES_TO_LABELS = {"free": FREE, "not_free": NOT_FREE, "ignore": IGNORE, "background": IGNORE}

_SHOWN = 8  # how many frames or values an error message lists


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------


class ExchangeError(WorkbenchError):
    """Base class of the export and import errors."""

    exit_code = 1


class ExchangeFormatError(ExchangeError):
    """A file to import is not what the format holds (garbage JSON, not a zip, bad RLE, unknown labels)."""

    exit_code = 3


class SessionMismatchError(ExchangeError):
    """The file's images do not fit the session: unknown frames, other sizes; or the store does not."""

    exit_code = 3


class ImportConflictError(ExchangeError):
    """Importing would replace an edited, reviewed or imported mask by a different one; nothing was written."""

    exit_code = 1


class NothingToExportError(ExchangeError):
    """The store holds no frame (of the asked statuses) to export."""

    exit_code = 1


class NothingToImportError(ExchangeError):
    """The file to import holds no annotated image."""

    exit_code = 1


# OutputExistsError (exit 4): an output exists and --overwrite was not given; that of every command, from workbench.store.files.


# --------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------


class ImportStatus(str, enum.Enum):
    """The status imported masks get: a person made or checked them in another tool."""

    EDITED = "edited"
    REVIEWED = "reviewed"
    IMPORTED = "imported"


@dataclass(frozen=True)
class ExportFrame:
    """One frame's mask to export.

    Parameters
    ----------
    index : int
        Frame index in the session.
    mask : (H, W) uint8 ndarray
        0 = not free, 1 = free, 255 = ignore.
    capture_time_ns : int
        Capture time, integer nanoseconds.
    status : FrameStatus
        The mask's status in the store.
    """

    index: int
    mask: np.ndarray = field(repr=False)
    capture_time_ns: int = 0
    status: FrameStatus = FrameStatus.EDITED


@dataclass(frozen=True)
class IncomingFrame:
    """One frame's mask read from a file to import, decoded on demand.

    Parameters
    ----------
    index : int
        Frame index the file gives (from ``NNNNNN.png`` or ``frame_index``).
    where : str
        The image in the file, for messages (e.g. ``"image 7 '000042.png'"``).
    shape : (int, int)
        ``(rows, cols)`` the file states for the image, px.
    load : callable
        Returns the ``(H, W) uint8`` labels (0, 1, 255); raises
        ExchangeFormatError when the data are bad. Called once to check, once
        to write, so a large import does not hold every mask in memory.
    """

    index: int
    where: str
    shape: tuple[int, int]
    load: Callable[[], np.ndarray] = field(repr=False, compare=False)

    def mask(self) -> np.ndarray:
        """The decoded labels, ``(H, W) uint8``."""
        return self.load()


def frame_name(index: int) -> str:
    """A frame's name in the exchange files: its index as 6 digits (``000042``), as the store's PNGs."""
    return f"{index:06d}"


def _label_of(name: str) -> int | None:
    return _NAMES_TO_LABELS.get(re.sub(r"[-\s]", "_", name.strip().lower()))


def _index_from_name(name: str, where: str) -> int | None:
    """The frame index of an image name ``NNNNNN`` / ``NNNNNN.png`` (any folder, any extension), or None."""
    stem = PurePosixPath(name.replace("\\", "/")).name.split(".")[0]
    if not re.fullmatch(r"\d+", stem):
        return None
    if len(stem.lstrip("0")) > len(str(MAX_FRAME_INDEX)):  # before int(): Python refuses over 4300 digits
        raise ExchangeFormatError(f"{where}: {name!r} names a frame beyond the largest index {MAX_FRAME_INDEX}")
    index = int(stem)
    if index > MAX_FRAME_INDEX:
        raise ExchangeFormatError(f"{where}: {name!r} would be frame {index}, beyond the largest index {MAX_FRAME_INDEX}")
    return index


def _decode_image(image: EncodedImage, index: int, path: Path) -> np.ndarray:
    """A session image as stored (grey or colour), for export's images and import's image size."""
    array = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise SessionMismatchError(f"{path}: the image of frame {index} cannot be decoded")
    return array

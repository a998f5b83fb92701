"""``workbench export`` and ``workbench import`` of free-path masks: COCO RLE JSON and CVAT zips.

Two exchange formats, both directions, so that masks can be corrected in
another tool (CVAT) and brought back without loss:

* **COCO RLE JSON**: one image per frame (``file_name`` ``000042.png``,
  ``frame_index`` 42), one annotation per label present in it (categories
  ``free`` and ``not_free``), each an RLE mask exactly as pycocotools writes it
  (column-major runs starting with the run of zeros, ``counts`` in the
  compressed string form of ``maskApi.c``). Pixels in no annotation are
  ignore (255).
* **CVAT "Segmentation mask 1.1"** (Pascal-VOC-like zip): ``labelmap.txt``,
  ``ImageSets/Segmentation/default.txt``, ``SegmentationClass/<name>.png``
  (RGB, a colour per label, background black = ignore) and
  ``SegmentationObject/<name>.png`` (one instance per label present, in the
  Pascal VOC instance colours), the layout CVAT's exporter writes and its
  importer (datumaro's ``voc`` format) reads.

Masks are on the session's rectified left image; ``--images DIR`` writes those
images under the same names, so that a CVAT task made from them matches the
annotations. ``docs/exchange.md`` describes the formats and the round trip
through CVAT.

Importing checks everything before it writes anything: the file's structure,
every mask's size and values, that each image names a frame of the session,
and that no edited, reviewed or imported mask would be replaced by a
different one (unless ``--force``).
"""

from __future__ import annotations

import contextlib
import enum
import functools
import io
import json
import os
import re
import time
import warnings
import zipfile
import zlib
from collections import Counter
from datetime import datetime, timezone
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np
import typer
from PIL import Image, UnidentifiedImageError

from freepath.stereo import rectification_maps, rectify

try:  # zipfile reads LZMA members only where Python was built with it
    from lzma import LZMAError
except ImportError:  # pragma: no cover - a Python without lzma
    LZMAError = zlib.error

from . import __version__
from ._files import (
    JsonInputError,
    OutputExistsError,
    OutputIsInputError,
    check_output,
    parse_json,
    write_atomic,
)
from .annotations import (
    FREE,
    IGNORE,
    MAX_FRAME_INDEX,
    NOT_FREE,
    PROTECTED_STATUSES,
    AnnotationConflictError,
    AnnotationStore,
    FrameRecord,
    FrameStatus,
    MaskFileError,
    MaskKind,
    write_conflict,
)
from .detect import session_calibration
from .errors import UsageError, WorkbenchError
from .limits import (
    ZIP_RATIO_FLOOR_BYTES,
    LimitExceededError,
    check_image_bytes,
    check_pixels,
    max_pixels,
    max_zip_member_bytes,
    max_zip_ratio,
)
from .session import EncodedImage, SessionReader

__all__ = [
    "CATEGORY_IDS",
    "COLORS_RGB",
    "ExchangeError",
    "ExchangeFormatError",
    "ExportFrame",
    "ImportConflictError",
    "ImportReport",
    "ImportStatus",
    "IncomingFrame",
    "NothingToExportError",
    "NothingToImportError",
    "OutputExistsError",
    "SessionMismatchError",
    "coco_document",
    "cvat_archive",
    "CvatContents",
    "decode_rle",
    "encode_rle",
    "export_coco",
    "export_cvat",
    "frame_name",
    "import_coco",
    "import_cvat",
    "import_frames",
    "read_coco",
    "read_cvat",
    "rle_counts",
    "rle_counts_from_string",
    "rle_counts_to_string",
    "voc_instance_color",
]

# COCO category ids of the labels; "ignore" (255) is the absence of both.
CATEGORY_IDS = {FREE: 1, NOT_FREE: 2}
CATEGORY_NAMES = {FREE: "free", NOT_FREE: "not_free"}
# The store's palette colours, so CVAT shows the labels as the store's PNGs do.
COLORS_RGB = {IGNORE: (0, 0, 0), FREE: (0, 200, 0), NOT_FREE: (139, 0, 0)}
# Label names accepted on import (after lower-casing, '-' and ' ' as '_').
_NAMES_TO_LABELS = {"free": FREE, "not_free": NOT_FREE, "ignore": IGNORE, "background": IGNORE}

LABELMAP_FILE = "labelmap.txt"
SUBSETS_DIR = "ImageSets/Segmentation"
CLASS_DIR = "SegmentationClass"
OBJECT_DIR = "SegmentationObject"
LABELMAP_HEADER = "# label:color_rgb:parts:actions"

_MAX_RLE_CHARS = 11  # 55 bits a count read: far beyond any image (pycocotools' counts are uint32)
_INT64_CHARS = 13  # 5 bits a char: enough for any int64 count written
_UNKNOWN = 7  # a marker in decoded label arrays: a colour or index no label has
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


# OutputExistsError (exit 4): an output exists and --overwrite was not given; that of every command, from _files.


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


def frame_name(index: int) -> str:
    """A frame's name in the exchange files: its index as 6 digits (``000042``), as the store's PNGs."""
    return f"{index:06d}"


# --------------------------------------------------------------------------
# RLE, exactly as pycocotools (maskApi.c)
# --------------------------------------------------------------------------


def rle_counts(mask: np.ndarray) -> np.ndarray:
    """Run lengths of a binary mask in column-major order, the first run being of zeros.

    Parameters
    ----------
    mask : (H, W) bool or 0/1 ndarray

    Returns
    -------
    counts : (K,) int64 ndarray
        Alternating runs of 0 and 1 pixels, reading columns top to bottom,
        left to right; starts with 0 when the first pixel is 1; sums to H * W.
    """
    flat = np.asarray(mask).astype(bool).ravel(order="F")
    if flat.size == 0:
        return np.zeros(0, np.int64)
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate(([0], changes, [flat.size]))).astype(np.int64)
    return np.concatenate(([0], counts)) if flat[0] else counts


def rle_counts_to_string(counts: Sequence[int] | np.ndarray) -> str:
    """maskApi.c ``rleToString``: counts as LEB128-like text, 5 bits per char in ASCII 48 ... 111.

    From the fourth count on, each is stored as its difference to the count
    two before (the run of the same value), so that similar columns cost few
    characters. The character positions are generated for all counts at once.
    """
    counts = np.asarray(counts, dtype=np.int64)
    x = counts.copy()
    x[3:] -= counts[1:-2]  # maskApi.c: `if (i > 2) x -= cnts[i-2]`
    digits = np.zeros((x.size, _INT64_CHARS), np.uint8)
    lengths = np.zeros(x.size, np.int64)
    alive = np.ones(x.size, bool)
    for position in range(digits.shape[1]):
        if not alive.any():
            break
        c = x & 0x1F
        x = x >> 5  # arithmetic shift, as C's on a signed long
        more = np.where((c & 0x10) != 0, x != -1, x != 0)
        digits[:, position] = (c | (more.astype(np.int64) << 5)) + 48
        lengths += alive
        alive &= more
    keep = np.arange(digits.shape[1])[None, :] < lengths[:, None]
    return digits[keep].tobytes().decode("ascii")


def rle_counts_from_string(text: str, *, where: str = "counts") -> np.ndarray:
    """maskApi.c ``rleFrString``: the counts of a compressed RLE string.

    Raises
    ------
    ExchangeFormatError
        A character outside ``0`` ... ``o`` (ASCII 48 ... 111), a value cut
        off at the end, a count out of range or negative.
    """
    if not isinstance(text, str):
        raise ExchangeFormatError(f"{where}: expected a compressed RLE string or a list of run lengths, got {text!r:.60}")
    try:
        codes = np.frombuffer(text.encode("ascii"), np.uint8).astype(np.int64) - 48
    except UnicodeEncodeError:
        raise ExchangeFormatError(f"{where}: not a compressed RLE string (non-ASCII characters)") from None
    if codes.size == 0:
        return np.zeros(0, np.int64)
    bad = np.flatnonzero((codes < 0) | (codes > 63))
    if bad.size:
        raise ExchangeFormatError(
            f"{where}: not a compressed RLE string: character {text[bad[0]]!r} at {bad[0]} is outside '0' ... 'o'"
        )
    last = (codes & 0x20) == 0  # a character without the continuation bit ends a value
    if not last[-1]:
        raise ExchangeFormatError(f"{where}: the compressed RLE string is cut off (its last value is incomplete)")
    ends = np.flatnonzero(last)
    starts = np.concatenate(([0], ends[:-1] + 1))
    group = np.concatenate(([0], np.cumsum(last[:-1])))
    position = np.arange(codes.size) - starts[group]
    if position.max() >= _MAX_RLE_CHARS:
        raise ExchangeFormatError(f"{where}: a run length in the compressed RLE string is too long to be a count")
    x = np.add.reduceat((codes & 0x1F) << (5 * position), starts)
    negative = (codes[ends] & 0x10) != 0
    x[negative] |= -1 << (5 * (position[ends][negative] + 1))  # sign extension of the last 5-bit group
    if int(np.abs(x).max()) * x.size >= 2**62:  # the sums below stay far inside int64
        raise ExchangeFormatError(f"{where}: the run lengths of the compressed RLE string are too large for any image")
    counts = x.copy()
    # Undo the differences to the count two before, from the fourth count on.
    counts[1::2] = np.cumsum(x[1::2])
    counts[2::2] = np.cumsum(x[2::2])
    return counts


def encode_rle(mask: np.ndarray) -> dict[str, Any]:
    """A binary mask as COCO RLE: ``{"size": [H, W], "counts": "<compressed string>"}``, as pycocotools encodes it."""
    rows, cols = np.asarray(mask).shape
    return {"size": [int(rows), int(cols)], "counts": rle_counts_to_string(rle_counts(mask))}


def decode_rle(rle: object, *, shape: tuple[int, int] | None = None, where: str = "segmentation") -> np.ndarray:
    """A COCO RLE (compressed string or uncompressed list ``counts``) as an ``(H, W)`` bool mask.

    Parameters
    ----------
    rle : mapping
        ``{"size": [H, W], "counts": str | list of int}``.
    shape : (int, int), optional
        ``(rows, cols)`` the mask must have.
    where : str
        Names the segmentation in messages.

    Raises
    ------
    ExchangeFormatError
        Not an RLE mapping (polygons included), a size other than `shape`,
        bad counts, or counts that do not sum to H * W (checked on the
        counts as integers, before any pixel is allocated).
    workbench.limits.LimitExceededError
        A size of more pixels than :func:`workbench.limits.max_pixels`.
    """
    if not isinstance(rle, Mapping) or "counts" not in rle or "size" not in rle:
        kind = "a polygon list" if isinstance(rle, list) else repr(rle)[:60]
        raise ExchangeFormatError(
            f'{where}: expected an RLE mask {{"size": [H, W], "counts": ...}}, got {kind} '
            "(polygon segmentations are not supported: export masks as RLE)"
        )
    size = rle["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(_is_int(v) and v > 0 for v in size)):
        raise ExchangeFormatError(f"{where}: 'size' should be [height, width] in pixels, got {size!r}")
    rows, cols = int(size[0]), int(size[1])
    if shape is not None and (rows, cols) != tuple(shape):
        raise ExchangeFormatError(
            f"{where}: RLE size [{rows}, {cols}] differs from its image's [height, width] [{shape[0]}, {shape[1]}]"
        )
    check_pixels(rows, cols, what=f"{where}: the RLE size")
    total = rows * cols
    counts = rle["counts"]
    if isinstance(counts, list):
        # As Python integers first: a count of 10**30 must be an error, not an overflow of int64.
        if len(counts) > total + 1:
            raise ExchangeFormatError(f"{where}: {len(counts)} run lengths, more than the {rows}x{cols} image can have")
        if not all(_is_int(v) and v >= 0 for v in counts):
            raise ExchangeFormatError(f"{where}: uncompressed 'counts' should be run lengths, integers >= 0")
        longest = max(counts, default=0)
        if longest > total:
            raise ExchangeFormatError(
                f"{where}: a run length of {_count_text(longest)} pixels is longer than the {rows}x{cols} image "
                f"({total} pixels); the run lengths should add up to {total}"
            )
        counts = np.asarray(counts, dtype=np.int64)
    else:
        if isinstance(counts, str) and len(counts) > _MAX_RLE_CHARS * (total + 1):
            raise ExchangeFormatError(
                f"{where}: a compressed RLE string of {len(counts)} characters, more than the {rows}x{cols} image can have"
            )
        counts = rle_counts_from_string(counts, where=f"{where}: counts")
    if counts.size and (counts.min() < 0 or counts.max() > total):
        raise ExchangeFormatError(f"{where}: a run length is negative or longer than the {rows}x{cols} image")
    if int(counts.sum()) != total:
        raise ExchangeFormatError(
            f"{where}: the run lengths add up to {int(counts.sum())} pixels, the {rows}x{cols} image has {total}"
        )
    values = (np.arange(counts.size) % 2).astype(bool)
    return np.repeat(values, counts).reshape((rows, cols), order="F")


def _count_text(value: int) -> str:
    """An integer for a message: its digits, or its magnitude when it has more than 30 of them."""
    return str(value) if value < 10**30 else f"about 10^{int(value.bit_length() * 0.30103)}"


def _bbox_xywh(mask: np.ndarray) -> list[float]:
    """``[x, y, width, height]`` of a mask's pixels, as pycocotools' ``toBbox`` (0s for an empty one)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(cols[0]), float(rows[0]), float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]


def _iso_utc(time_ns: int) -> str:
    """``2024-05-01T12:00:00.000000Z`` of a time in ns since the epoch."""
    seconds, rest_ns = divmod(time_ns, 1_000_000_000)
    moment = datetime.fromtimestamp(seconds, tz=timezone.utc).replace(microsecond=rest_ns // 1000)
    return moment.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# --------------------------------------------------------------------------
# COCO
# --------------------------------------------------------------------------


def coco_document(frames: Sequence[ExportFrame], *, session_stem: str, created_time_ns: int | None = None) -> dict:
    """The COCO RLE document of `frames`: one image each, one annotation per label present.

    Parameters
    ----------
    frames : sequence of ExportFrame
    session_stem : str
        Noted in ``info``.
    created_time_ns : int, optional
        Creation time for ``info`` (ns since the epoch); default now.

    Returns
    -------
    dict
        JSON-compatible: ``info``, ``licenses``, ``images``, ``annotations``, ``categories``.
    """
    created_ns = time.time_ns() if created_time_ns is None else created_time_ns
    created = _iso_utc(created_ns)
    images, annotations = [], []
    for image_id, frame in enumerate(frames, start=1):
        rows, cols = frame.mask.shape
        images.append({
            "id": image_id, "file_name": f"{frame_name(frame.index)}.png", "width": int(cols), "height": int(rows),
            "frame_index": frame.index, "capture_time_ns": frame.capture_time_ns, "status": FrameStatus(frame.status).value,
        })
        for label, category_id in CATEGORY_IDS.items():
            binary = frame.mask == label
            area = int(np.count_nonzero(binary))
            if area:
                annotations.append({
                    "id": len(annotations) + 1, "image_id": image_id, "category_id": category_id,
                    "segmentation": encode_rle(binary), "area": area, "bbox": _bbox_xywh(binary), "iscrowd": 1,
                })
    return {
        "info": {
            "description": "free-path masks exported by workbench", "workbench_version": __version__,
            "session": session_stem, "date_created": created, "created_time_ns": created_ns, "year": int(created[:4]),
        },
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": [{"id": CATEGORY_IDS[label], "name": CATEGORY_NAMES[label]} for label in (FREE, NOT_FREE)],
    }


def read_coco(data: bytes, *, source: str = "the COCO file") -> list[IncomingFrame]:
    """The frames of a COCO RLE JSON document, structure checked now, masks decoded on demand.

    Every image is a frame (``file_name`` ``NNNNNN.<ext>`` or ``frame_index``);
    its annotations of categories ``free``, ``not_free`` and ``ignore`` (by
    name, any case) make its mask, pixels in none are ignore. An image with no
    annotation is wholly ignore.

    Raises
    ------
    ExchangeFormatError
        Not UTF-8 JSON, missing or malformed fields, an unknown image or
        category, a used category of another name, two images of one frame.
        Loading a frame raises it for bad RLE and overlapping labels.
    workbench.limits.LimitExceededError
        JSON nested deeper than :func:`workbench.limits.max_json_depth`, an
        image of more pixels than :func:`workbench.limits.max_pixels`.
    """
    document = _parse_json(data, source)
    categories = _coco_categories(_list(document, "categories", source), source)
    by_id: dict[object, _CocoImage] = {}
    parts: dict[object, list] = {}
    indices: dict[int, str] = {}
    for position, entry in enumerate(_list(document, "images", source)):
        image = _coco_image(entry, f"{source}: images[{position}]", source=source)
        if image.id in by_id:
            raise ExchangeFormatError(f"{source}: image id {image.id!r} is listed twice")
        if image.index in indices:
            raise ExchangeFormatError(f"{source}: {image.name} and {indices[image.index]} are both frame {image.index}")
        by_id[image.id] = image
        parts[image.id] = []
        indices[image.index] = image.name
    for position, entry in enumerate(_list(document, "annotations", source)):
        where = f"{source}: annotations[{position}]"
        if not isinstance(entry, dict):
            raise ExchangeFormatError(f"{where}: expected an object, got {entry!r:.60}")
        image = by_id.get(entry.get("image_id"), None) if _hashable(entry.get("image_id")) else None
        if image is None:
            raise ExchangeFormatError(f"{where}: image_id {entry.get('image_id')!r} is not the id of an image in 'images'")
        category = entry.get("category_id")
        if not _hashable(category) or category not in categories:
            raise ExchangeFormatError(f"{where}: category_id {category!r} is not the id of a category in 'categories'")
        name, label = categories[category]
        if label is None:
            raise ExchangeFormatError(
                f"{where}: category {name!r} is not a free-path label; expected categories named free, not_free or ignore"
            )
        if "segmentation" not in entry:
            raise ExchangeFormatError(f"{where}: missing 'segmentation'")
        parts[image.id].append((label, entry["segmentation"], f"{where} ({name} on {image.name})"))
    complete = (replace(image, parts=tuple(parts[image.id])) for image in by_id.values())
    return [IncomingFrame(index=i.index, where=i.where, shape=i.shape, load=i.labels) for i in complete]


@dataclass(frozen=True)
class _CocoImage:
    id: object
    index: int
    name: str  # "image 7 '000042.png'"
    where: str  # the same with the file's name, for messages
    shape: tuple[int, int]
    parts: tuple = ()  # (label, segmentation, where) of its annotations

    def labels(self) -> np.ndarray:
        """The image's labels from its annotations: several of one label add up; two labels may not overlap."""
        masks = {label: np.zeros(self.shape, bool) for label in (FREE, NOT_FREE, IGNORE)}
        for label, segmentation, where in self.parts:
            masks[label] |= decode_rle(segmentation, shape=self.shape, where=where)
        names = {FREE: "free", NOT_FREE: "not_free", IGNORE: "ignore"}
        for first, second in ((FREE, NOT_FREE), (FREE, IGNORE), (NOT_FREE, IGNORE)):
            both = masks[first] & masks[second]
            if both.any():
                row, col = np.argwhere(both)[0]
                raise ExchangeFormatError(
                    f"{self.where}: {names[first]} and {names[second]} annotations overlap on {int(both.sum())} "
                    f"pixels (first at row {row}, column {col}); each pixel may have one label"
                )
        labels = np.full(self.shape, IGNORE, np.uint8)
        labels[masks[FREE]] = FREE
        labels[masks[NOT_FREE]] = NOT_FREE
        return labels


def _parse_json(data: bytes, source: str) -> dict:
    """The document, through the one bounded JSON reader (nesting depth, integer digits)."""
    try:
        document = parse_json(data, source=source, expected="a COCO JSON file")
    except JsonInputError as error:
        raise ExchangeFormatError(str(error)) from None
    if not isinstance(document, dict):
        raise ExchangeFormatError(f"{source}: expected a COCO JSON object with images, annotations and categories")
    return document


def _list(document: dict, key: str, source: str) -> list:
    value = document.get(key)
    if not isinstance(value, list):
        got = "nothing" if value is None else type(value).__name__
        raise ExchangeFormatError(f"{source}: expected a list '{key}' (COCO images, annotations and categories), got {got}")
    return value


def _hashable(value: object) -> bool:
    return isinstance(value, (int, str)) and not isinstance(value, bool)


def _label_of(name: str) -> int | None:
    return _NAMES_TO_LABELS.get(re.sub(r"[-\s]", "_", name.strip().lower()))


def _coco_categories(entries: list, source: str) -> dict[object, tuple[str, int | None]]:
    """Category id -> (name, label or None for a name that is not one of ours)."""
    categories: dict[object, tuple[str, int | None]] = {}
    for position, entry in enumerate(entries):
        where = f"{source}: categories[{position}]"
        if not isinstance(entry, dict) or not _hashable(entry.get("id")) or not isinstance(entry.get("name"), str):
            raise ExchangeFormatError(f"{where}: expected {{\"id\": integer, \"name\": string}}, got {entry!r:.80}")
        if entry["id"] in categories:
            raise ExchangeFormatError(f"{where}: category id {entry['id']!r} is listed twice")
        categories[entry["id"]] = (entry["name"], _label_of(entry["name"]))
    return categories


def _coco_image(entry: object, where: str, *, source: str) -> _CocoImage:
    if not isinstance(entry, dict):
        raise ExchangeFormatError(f"{where}: expected an object, got {entry!r:.60}")
    if not _hashable(entry.get("id")):
        raise ExchangeFormatError(f"{where}: expected an 'id' (integer), got {entry.get('id')!r}")
    width, height = entry.get("width"), entry.get("height")
    if not (_is_int(width) and _is_int(height) and width > 0 and height > 0):
        raise ExchangeFormatError(f"{where}: expected 'width' and 'height' in pixels > 0, got {width!r} and {height!r}")
    check_pixels(height, width, what=where)  # before a mask of that size is allocated
    file_name = entry.get("file_name")
    label = f"image {entry['id']!r}" + (f" {file_name!r}" if isinstance(file_name, str) else "")
    index = _index_from_name(file_name, where) if isinstance(file_name, str) else None
    explicit = entry.get("frame_index")
    if explicit is not None:
        if not (_is_int(explicit) and 0 <= explicit <= MAX_FRAME_INDEX):
            raise ExchangeFormatError(f"{where}: 'frame_index' should be an integer in 0 ... {MAX_FRAME_INDEX}, got {explicit!r}")
        if index is not None and index != explicit:
            raise ExchangeFormatError(f"{where}: file_name {file_name!r} is frame {index} but frame_index says {explicit}")
        index = explicit
    if index is None:
        raise ExchangeFormatError(
            f"{where}: cannot tell its frame: expected a file_name NNNNNN.png (the frame index, as "
            f"`workbench export` writes it) or a 'frame_index', got file_name {file_name!r}"
        )
    return _CocoImage(id=entry["id"], index=index, name=label, where=f"{source}: {label}", shape=(height, width))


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


# --------------------------------------------------------------------------
# CVAT "Segmentation mask 1.1"
# --------------------------------------------------------------------------


def voc_instance_color(instance: int) -> tuple[int, int, int]:
    """Pascal VOC's colour of instance (or class) number `instance` (0 black, 1 (128, 0, 0), 2 (0, 128, 0), ...)."""
    rgb = [0, 0, 0]
    for bit in range(7, -1, -1):
        for channel in range(3):
            rgb[channel] |= ((instance >> channel) & 1) << bit
        instance >>= 3
    return tuple(rgb)


def cvat_archive(frames: Sequence[ExportFrame]) -> bytes:
    """The CVAT "Segmentation mask 1.1" zip of `frames`, as bytes.

    ``labelmap.txt`` names background (ignore), free and not_free with the
    store's colours; ``SegmentationClass/NNNNNN.png`` holds those colours (RGB);
    ``SegmentationObject/NNNNNN.png`` one instance per label present, in
    Pascal VOC instance colours (free first), background black.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(LABELMAP_FILE, _labelmap_text())
        archive.writestr(f"{SUBSETS_DIR}/default.txt", "".join(f"{frame_name(f.index)}\n" for f in frames))
        class_lut = np.zeros((256, 3), np.uint8)
        for label, rgb in COLORS_RGB.items():
            class_lut[label] = rgb
        for frame in frames:
            name = frame_name(frame.index)
            archive.writestr(f"{CLASS_DIR}/{name}.png", _png_rgb(class_lut[frame.mask]))
            archive.writestr(f"{OBJECT_DIR}/{name}.png", _png_rgb(_instance_image(frame.mask)))
    return buffer.getvalue()


def _labelmap_text() -> str:
    lines = [LABELMAP_HEADER]
    for name, label in (("background", IGNORE), ("free", FREE), ("not_free", NOT_FREE)):
        lines.append(f"{name}:{','.join(map(str, COLORS_RGB[label]))}::")
    return "\n".join(lines) + "\n"


def _instance_image(mask: np.ndarray) -> np.ndarray:
    """RGB instance colours: instance 1, 2 for the labels present (free first), black for ignore."""
    lut = np.zeros((256, 3), np.uint8)
    present = [label for label in (FREE, NOT_FREE) if np.any(mask == label)]
    for instance, label in enumerate(present, start=1):
        lut[label] = voc_instance_color(instance)
    return lut[mask]


def _png_rgb(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(buffer, format="PNG", compress_level=6)
    return buffer.getvalue()


@dataclass(frozen=True)
class CvatContents:
    """The frames of a CVAT zip, and the listed images it has no mask of (not annotated in CVAT)."""

    frames: tuple[IncomingFrame, ...]
    unannotated: tuple[str, ...]


def read_cvat(data: bytes, *, source: str = "the CVAT zip") -> CvatContents:
    """The frames of a CVAT "Segmentation mask 1.1" zip, structure checked now, masks decoded on demand.

    The images are those of ``ImageSets/Segmentation/*.txt`` (named
    ``NNNNNN``, the frame index, as ``--images`` writes them); each one's
    ``SegmentationClass/NNNNNN.png`` is mapped to labels by the colours of
    ``labelmap.txt`` (labels free, not_free, and background or ignore, any
    case). A listed image without a class mask was not annotated in CVAT and
    is left out. The zip may hold its dataset in one folder.

    Every member is checked before any is read: not encrypted, compressed
    by a method zipfile reads, and not inflating beyond
    :func:`workbench.limits.max_zip_member_bytes` (text members: 1/64 of it)
    or by more than :func:`workbench.limits.max_zip_ratio` to one; each is
    then read no further than the size its header declares.

    Raises
    ------
    ExchangeFormatError
        Not a zip, an encrypted member or one of an unknown compression
        method, a member that does not inflate to what its header says (bad
        CRC, broken deflate data), no labelmap.txt or image list, a malformed
        labelmap, an image name that is no frame index, a mask that is no
        PNG. Loading a frame raises it for a colour no label of ours has.
    workbench.limits.LimitExceededError
        A member larger or more compressed than the limits allow, a mask of
        more pixels than :func:`workbench.limits.max_pixels`.
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = {info.filename: info for info in archive.infolist() if not info.is_dir()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as error:
        raise ExchangeFormatError(f'{source}: not a zip file ({error}); expected a CVAT "Segmentation mask 1.1" export') from None
    for info in members.values():
        _check_member(info, source)
    root = _dataset_root(members, source)
    labelmap_name = f"{root}{LABELMAP_FILE}"
    if labelmap_name not in members:
        raise ExchangeFormatError(
            f"{source}: no {labelmap_name}; it maps the mask colours to labels (CVAT's Segmentation mask 1.1 export has it)"
        )
    labelmap = _parse_labelmap(_read_member(archive, labelmap_name, source), f"{source}: {labelmap_name}")
    frames, unannotated, seen = [], [], {}
    for name in _image_names(archive, members, root, source):
        where = f"{source}: image {name!r} (in {root}{SUBSETS_DIR})"
        index = _index_from_name(name, where)
        if index is None:
            raise ExchangeFormatError(
                f"{where}: expected the frame index as 6 digits (e.g. 000042), as `workbench export --images` names "
                "the images to make the CVAT task from"
            )
        if index in seen:
            raise ExchangeFormatError(f"{source}: images {seen[index]!r} and {name!r} are both frame {index}")
        seen[index] = name
        member = f"{root}{CLASS_DIR}/{name}.png"
        if member not in members:
            unannotated.append(name)
            continue
        payload = _read_member(archive, member, source)
        check_image_bytes(payload, what=f"{source}: {member}")  # the header's size, before any pixel is decoded
        shape = _png_shape(payload, f"{source}: {member}")
        frames.append(IncomingFrame(index=index, where=f"{source}: {member}", shape=shape,
                                    load=_ClassMask(payload, f"{source}: {member}", labelmap)))
    return CvatContents(frames=tuple(frames), unannotated=tuple(unannotated))


def _dataset_root(members: Mapping[str, zipfile.ZipInfo], source: str) -> str:
    """The folder in the zip holding ImageSets/Segmentation (``""`` at the top)."""
    matches = (re.fullmatch(rf"(.*/)?{SUBSETS_DIR}/[^/]+\.txt", name) for name in members)
    roots = {match.group(1) or "" for match in matches if match}
    if not roots:
        raise ExchangeFormatError(
            f"{source}: no {SUBSETS_DIR}/default.txt (the list of images); expected a CVAT "
            '"Segmentation mask 1.1" zip with labelmap.txt, ImageSets/, SegmentationClass/ and SegmentationObject/'
        )
    if len(roots) > 1:
        raise ExchangeFormatError(f"{source}: holds several datasets (in {sorted(roots)}); expected one")
    return roots.pop()


#: Compression methods zipfile reads: stored, deflate, bzip2, LZMA (99, for one, is WinZip's AES encryption).
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate", zipfile.ZIP_BZIP2: "bzip2",
                zipfile.ZIP_LZMA: "LZMA"}
#: Text members (labelmap.txt, the image lists) may inflate to this fraction of a member's limit (16 MiB of 1 GiB).
_TEXT_MEMBER_SHARE = 64


def _is_text_member(name: str) -> bool:
    return name.lower().endswith(".txt")


def _member_limit(name: str) -> int:
    """Bytes a member may inflate to: text members get 1/64 of :func:`max_zip_member_bytes`."""
    limit = max_zip_member_bytes()
    return limit // _TEXT_MEMBER_SHARE if _is_text_member(name) else limit


def _megabytes(size: int) -> str:
    """Bytes as MiB for a message: 1536, 16, 0.01."""
    mib = size / (1 << 20)
    return f"{mib:.0f}" if mib >= 100 else f"{mib:.3g}"


def _check_member(info: zipfile.ZipInfo, source: str) -> None:
    """Refuse, from its header alone, a member that is encrypted, of an unknown method, too large or too compressed."""
    name = info.filename
    if info.flag_bits & 0x1:
        raise ExchangeFormatError(f"{source}: {name} is encrypted; expected an unencrypted CVAT export zip")
    if info.compress_type not in _ZIP_METHODS:
        aes = " (WinZip AES encryption)" if info.compress_type == 99 else ""
        raise ExchangeFormatError(
            f"{source}: {name} is compressed by method {info.compress_type}{aes}, which cannot be read; "
            f"expected one of {', '.join(_ZIP_METHODS.values())} (CVAT writes deflate)"
        )
    limit = _member_limit(name)
    if info.file_size > limit:
        share = f" (a text member: 1/{_TEXT_MEMBER_SHARE} of the limit of a zip member)" if _is_text_member(name) else ""
        raise LimitExceededError(
            f"{source}: {name}'s uncompressed size{share}", _megabytes(info.file_size),
            _megabytes(limit), unit="MiB", variable="WORKBENCH_MAX_ZIP_MEMBER_MB",
        )
    ratio_limit = max_zip_ratio()
    if info.file_size > ZIP_RATIO_FLOOR_BYTES and info.file_size > ratio_limit * max(info.compress_size, 1):
        ratio = info.file_size / max(info.compress_size, 1)
        raise LimitExceededError(
            f"{source}: {name} inflates from {info.compress_size} to {info.file_size} bytes, a compression ratio",
            f"{ratio:.0f}", f"{ratio_limit:g}", unit="to 1", variable="WORKBENCH_MAX_ZIP_RATIO",
        )


def _read_member(archive: zipfile.ZipFile, name: str, source: str) -> bytes:
    """A member's bytes, read no further than its header's size (checked by :func:`_check_member`)."""
    info = archive.getinfo(name)
    _check_member(info, source)
    try:
        with archive.open(info) as member:
            data = member.read(info.file_size + 1)  # zipfile stops at the declared size; this is the bound
    except (zipfile.BadZipFile, zlib.error, LZMAError, OSError, ValueError, EOFError, NotImplementedError,
            RuntimeError) as error:  # bad CRC-32, broken deflate data, an unknown method, a password needed
        raise ExchangeFormatError(f"{source}: {name} cannot be read from the zip ({error})") from None
    if len(data) != info.file_size:
        raise ExchangeFormatError(
            f"{source}: {name} inflates to {len(data)}{'+' if len(data) > info.file_size else ''} bytes, "
            f"not the {info.file_size} its header declares"
        )
    return data


def _image_names(archive: zipfile.ZipFile, members, root: str, source: str) -> list[str]:
    """The names of ``ImageSets/Segmentation/*.txt`` (every subset), in order, each once."""
    names: dict[str, None] = {}
    for member in sorted(m for m in members if re.fullmatch(rf"{re.escape(root)}{SUBSETS_DIR}/[^/]+\.txt", m)):
        try:
            text = _read_member(archive, member, source).decode("utf-8")
        except UnicodeDecodeError:
            raise ExchangeFormatError(f"{source}: {member} is not UTF-8 text; expected image names, one a line") from None
        names.update((line.strip(), None) for line in text.splitlines() if line.strip())
    return list(names)


@dataclass(frozen=True)
class _Labelmap:
    """``labelmap.txt``: each colour's label name and our label (None for another label), and the file's label order."""

    colors: Mapping[tuple[int, int, int], tuple[str, int | None]]
    order: tuple[int | None, ...]  # our label of each line, for grey masks of label numbers

    @functools.cached_property
    def color_lut(self) -> np.ndarray:
        """(2**24,) uint8: the label of every 24-bit colour ``r << 16 | g << 8 | b``, _UNKNOWN for most.

        16 MB, made once per zip: a lookup of the pixels, no sort of them.
        """
        lut = np.full(1 << 24, _UNKNOWN, np.uint8)
        for (r, g, b), (_, label) in self.colors.items():
            lut[(r << 16) | (g << 8) | b] = _UNKNOWN if label is None else label
        return lut


def _parse_labelmap(data: bytes, where: str) -> _Labelmap:
    """Lines ``name:r,g,b:parts:actions``; ``#`` comments and blank lines skipped."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ExchangeFormatError(f"{where}: not UTF-8 text") from None
    colors: dict[tuple[int, int, int], tuple[str, int | None]] = {}
    names: list[str] = []  # in labelmap order: grey class masks number the labels so
    seen: set[str] = set()  # the duplicate test, in constant time (a labelmap may have many lines)
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split(":")
        if len(fields) != 4:
            raise ExchangeFormatError(f"{where}, line {number}: expected 'label:r,g,b:parts:actions', got {line!r}")
        name, color_text = fields[0], fields[1].strip()
        if name in seen:
            raise ExchangeFormatError(f"{where}, line {number}: label {name!r} is defined twice")
        names.append(name)
        seen.add(name)
        label = _label_of(name)
        if not color_text:
            if label in (FREE, NOT_FREE):
                raise ExchangeFormatError(f"{where}, line {number}: label {name!r} has no colour; expected r,g,b")
            continue
        color = _parse_color(color_text, f"{where}, line {number}")
        if color in colors and colors[color][1] != label:
            raise ExchangeFormatError(f"{where}, line {number}: {name!r} and {colors[color][0]!r} have one colour {color}")
        colors.setdefault(color, (name, label))
    order = tuple(_label_of(name) for name in names)
    if FREE not in order and NOT_FREE not in order:
        raise ExchangeFormatError(f"{where}: no label free or not_free among {names[:20]}; expected the labels free and not_free")
    if (0, 0, 0) not in colors:  # datumaro's VOC reader: black is the background unless a label has it
        colors[(0, 0, 0)] = ("background", IGNORE)
    return _Labelmap(colors=colors, order=order)


def _parse_color(text: str, where: str) -> tuple[int, int, int]:
    parts = text.split(",")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(0 <= v <= 255 for v in values):
        raise ExchangeFormatError(f"{where}: expected a colour r,g,b of three integers 0 ... 255, got {text!r}")
    return values  # type: ignore[return-value]


def _png_shape(data: bytes, where: str) -> tuple[int, int]:
    try:
        with _pillow_pixels(), Image.open(io.BytesIO(data)) as image:
            if image.format != "PNG":
                raise ExchangeFormatError(f"{where}: a {image.format} image; expected a PNG mask")
            cols, rows = image.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise ExchangeFormatError(f"{where}: not a readable PNG ({error})") from None
    return rows, cols


@contextlib.contextmanager
def _pillow_pixels() -> Iterator[None]:
    """Pillow's own decompression-bomb limit set to the workbench's, which the caller checked before.

    Pillow refuses (``DecompressionBombError``) images of more than twice its
    ``MAX_IMAGE_PIXELS`` (179 megapixels) and warns above it: with our limit
    raised by ``WORKBENCH_MAX_MEGAPIXELS`` beyond that, a mask we accept
    would still end in Pillow's error.
    """
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = max_pixels()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            yield
    finally:
        Image.MAX_IMAGE_PIXELS = previous


@dataclass(frozen=True)
class _ClassMask:
    """Decodes one ``SegmentationClass`` PNG to labels (a callable, for IncomingFrame.load)."""

    data: bytes = field(repr=False)
    where: str
    labelmap: _Labelmap

    def __call__(self) -> np.ndarray:
        check_image_bytes(self.data, what=self.where)
        try:
            with _pillow_pixels(), Image.open(io.BytesIO(self.data)) as image:
                image.load()
                mode = image.mode
                if mode in ("P", "PA", "RGBA", "LA"):
                    image = image.convert("RGB")  # a palette or alpha: the colours shown are what counts
                pixels = np.array(image) if image.mode in ("RGB", "L") else None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
            raise ExchangeFormatError(f"{self.where}: not a readable PNG ({error})") from None
        if pixels is None:
            raise ExchangeFormatError(f"{self.where}: expected an RGB (or indexed) 8-bit PNG, got mode {mode!r}")
        if pixels.ndim == 2:
            return self._from_indices(pixels)
        return self._from_colors(pixels)

    def _from_colors(self, rgb: np.ndarray) -> np.ndarray:
        keys = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
        labels = self.labelmap.color_lut[keys]
        unknown = labels == _UNKNOWN
        if unknown.any():
            row, col = np.argwhere(unknown)[0]
            color = tuple(int(v) for v in rgb[row, col])
            named = self.labelmap.colors.get(color, (None, None))[0]
            what = (f"label {named!r}, which is not free, not_free or background" if named is not None
                    else "a colour that no label of labelmap.txt has")
            raise ExchangeFormatError(
                f"{self.where}: colour {color} ({what}) on {int(unknown.sum())} pixels, first at row {row}, "
                f"column {col}; expected only the colours of free, not_free and background"
            )
        return labels

    def _from_indices(self, indices: np.ndarray) -> np.ndarray:
        """A grey mask holds label numbers in labelmap.txt's order, as datumaro reads one."""
        lut = np.full(256, _UNKNOWN, np.uint8)
        for number, label in enumerate(self.labelmap.order[:256]):
            lut[number] = _UNKNOWN if label is None else label
        labels = lut[indices]
        unknown = labels == _UNKNOWN
        if unknown.any():
            row, col = np.argwhere(unknown)[0]
            raise ExchangeFormatError(
                f"{self.where}: grey value {int(indices[row, col])} (first at row {row}, column {col}) is not the "
                "number of a free, not_free or background label in labelmap.txt"
            )
        return labels


# --------------------------------------------------------------------------
# Into the store
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _SessionFrames:
    """What an import needs of the session: its image size and each frame's capture time and source."""

    path: Path
    shape: tuple[int, int]
    times_ns: Mapping[int, int]
    sources: Mapping[int, str | None]


def _session_frames(path: Path) -> _SessionFrames:
    reader = SessionReader(path)
    times, sources, shape = {}, {}, None if reader.info is None else reader.info.image_shape
    for frame in reader.frames(decode=False):
        times[frame.index] = frame.left_time_ns
        sources[frame.index] = frame.source_name
        if shape is None:
            shape = _decode_image(frame.left, frame.index, path).shape[:2]
    if not times:
        raise SessionMismatchError(f"{path} has no frames to import masks for")
    return _SessionFrames(path=path, shape=shape, times_ns=times, sources=sources)


def _check_against_session(incoming: Sequence[IncomingFrame], session: _SessionFrames) -> None:
    """Every image names a frame of the session and has its size; else one error listing them."""
    unknown = [f for f in incoming if f.index not in session.times_ns]
    if unknown:
        indices = ", ".join(str(f.index) for f in unknown[:_SHOWN]) + (" ..." if len(unknown) > _SHOWN else "")
        others = f" and {len(unknown) - 1} more images" if len(unknown) > 1 else ""
        verb = "name frames" if others else "names frame"
        has = f"{len(session.times_ns)} frames, indices {min(session.times_ns)} ... {max(session.times_ns)}"
        raise SessionMismatchError(
            f"{unknown[0].where}{others} {verb} {indices}, which {session.path} does not have (it has {has}); "
            "nothing was written"
        )
    rows, cols = session.shape
    wrong = [f for f in incoming if f.shape != session.shape]
    if wrong:
        first = wrong[0]
        raise SessionMismatchError(
            f"{first.where}: {first.shape[1]}x{first.shape[0]}, the session's images are {cols}x{rows}"
            + (f" ({len(wrong)} images differ)" if len(wrong) > 1 else "") + "; nothing was written"
        )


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


# --------------------------------------------------------------------------
# The commands
# --------------------------------------------------------------------------

SESSION_ARGUMENT = typer.Argument(..., help="The session (.mcap) the masks belong to, e.g. recordings/walk.mcap.")
ANNOTATIONS_OPTION = typer.Option(Path("annotations"), "--annotations", help="Annotation root.")
EXPORT_STATUS_OPTION = typer.Option(
    None, "--status", help="Only frames of these statuses, comma-separated (proposed,edited,reviewed,imported); default: all."
)
IMAGES_OPTION = typer.Option(
    None, "--images", help="Also write each exported frame's rectified left image as DIR/NNNNNN.png (to make the CVAT task from)."
)
OVERWRITE_OPTION = typer.Option(False, "--overwrite", help="Replace OUTPUT (and images in --images DIR) if they exist.")
IMPORT_SESSION_OPTION = typer.Option(..., "--session", help="The session (.mcap) the masks belong to.")
IMPORT_STATUS_OPTION = typer.Option(
    None, "--status", case_sensitive=False,
    help="Status of the imported masks; default: edited, and a proposal that comes back unchanged stays proposed.",
)
FORCE_OPTION = typer.Option(
    False, "--force", help="Replace edited, reviewed or imported masks that differ from the incoming ones."
)


def export_coco(
    session: Path = SESSION_ARGUMENT,
    output: Path = typer.Option(..., "-o", "--output", help="The COCO JSON file to write, e.g. walk.json."),
    annotations: Path = ANNOTATIONS_OPTION,
    status: str | None = EXPORT_STATUS_OPTION,
    images: Path | None = IMAGES_OPTION,
    overwrite: bool = OVERWRITE_OPTION,
) -> None:
    """Export a session's masks as COCO RLE JSON (categories free and not_free; other pixels are ignore)."""
    _export(session, output, annotations=annotations, status=status, images=images, overwrite=overwrite, kind="coco")


def export_cvat(
    session: Path = SESSION_ARGUMENT,
    output: Path = typer.Option(..., "-o", "--output", help='The CVAT "Segmentation mask 1.1" zip to write, e.g. walk.zip.'),
    annotations: Path = ANNOTATIONS_OPTION,
    status: str | None = EXPORT_STATUS_OPTION,
    images: Path | None = IMAGES_OPTION,
    overwrite: bool = OVERWRITE_OPTION,
) -> None:
    """Export a session's masks as a CVAT "Segmentation mask 1.1" zip, to upload as annotations of a CVAT task."""
    _export(session, output, annotations=annotations, status=status, images=images, overwrite=overwrite, kind="cvat")


def import_coco(
    file: Path = typer.Argument(..., help="The COCO RLE JSON file to import."),
    session: Path = IMPORT_SESSION_OPTION,
    annotations: Path = ANNOTATIONS_OPTION,
    status: ImportStatus | None = IMPORT_STATUS_OPTION,
    force: bool = FORCE_OPTION,
) -> None:
    """Import masks from COCO RLE JSON (images NNNNNN.png or with frame_index; categories free, not_free, ignore)."""
    frames = read_coco(file.read_bytes(), source=str(file))
    _import(frames, (), file, session=session, annotations=annotations, status=status, force=force, kind="coco")


def import_cvat(
    file: Path = typer.Argument(..., help='The CVAT "Segmentation mask 1.1" zip to import.'),
    session: Path = IMPORT_SESSION_OPTION,
    annotations: Path = ANNOTATIONS_OPTION,
    status: ImportStatus | None = IMPORT_STATUS_OPTION,
    force: bool = FORCE_OPTION,
) -> None:
    """Import masks from a CVAT "Segmentation mask 1.1" zip (as CVAT exports it)."""
    contents = read_cvat(file.read_bytes(), source=str(file))
    _import(list(contents.frames), contents.unannotated, file, session=session, annotations=annotations,
            status=status, force=force, kind="cvat")


def _export(session: Path, output: Path, *, annotations: Path, status: str | None, images: Path | None,
            overwrite: bool, kind: str) -> None:
    suffix = ".json" if kind == "coco" else ".zip"
    check_output(output, overwrite=overwrite, suffixes=(suffix,), inputs=(session,))
    statuses = _parse_statuses(status)
    reader = SessionReader(session)
    store = AnnotationStore.for_session(annotations, session)
    records = [r for r in store.frames() if statuses is None or r.status in statuses]
    if not records:
        which = "" if statuses is None else f" with status {', '.join(sorted(s.value for s in statuses))}"
        raise NothingToExportError(f"no annotated frames{which} of session {store.session_stem!r} in {store.folder}")
    shape = None if reader.info is None else reader.info.image_shape
    frames = [_export_frame(store, record, shape) for record in records]
    if images is not None:
        _check_images_folder(images, store.folder, session=session, overwrite=overwrite)
        _write_images(reader, [r.index for r in records], images, overwrite=overwrite)
    if kind == "coco":
        payload = (json.dumps(coco_document(frames, session_stem=store.session_stem), indent=1) + "\n").encode("utf-8")
    else:
        payload = cvat_archive(frames)
    write_atomic(output, payload)
    typer.echo(f"{output}: {len(frames)} frames of {store.folder}" + (f", images in {images}" if images else ""))


def _export_frame(store: AnnotationStore, record: FrameRecord, shape: tuple[int, int] | None) -> ExportFrame:
    mask = store.read_mask(record.index)
    if shape is not None and mask.shape != shape:
        raise SessionMismatchError(
            f"{store.mask_path(record.index)}: {mask.shape[1]}x{mask.shape[0]}, the session's images are "
            f"{shape[1]}x{shape[0]}; is the store of another session?"
        )
    return ExportFrame(index=record.index, mask=mask, capture_time_ns=record.capture_time_ns, status=record.status)


def _check_images_folder(folder: Path, store_folder: Path, *, session: Path, overwrite: bool) -> Path:
    """Check ``--images DIR`` before anything is written; make it if missing.

    DIR is never the session's store folder or a folder in it (the store's
    mask PNGs have the images' names), nor in any other annotation store,
    even with `overwrite` (:func:`workbench._files.check_output`).

    Raises
    ------
    workbench._files.OutputIsInputError
    workbench._files.OutputError
        DIR is a file, or cannot be made.
    """
    here, store = Path(os.path.realpath(folder)), Path(os.path.realpath(store_folder))
    if here == store or store in here.parents:
        raise OutputIsInputError(
            f"--images {folder} is the annotation store {store_folder} of {session} (or a folder in it), whose mask "
            "PNGs are the inputs of this export; choose another folder, nothing was written"
        )
    return check_output(folder, overwrite=overwrite, option="--images", inputs=(session,), folder=True)


def _parse_statuses(text: str | None) -> frozenset[FrameStatus] | None:
    if text is None:
        return None
    allowed = ", ".join(s.value for s in FrameStatus)
    try:
        statuses = frozenset(FrameStatus(part.strip().lower()) for part in text.split(",") if part.strip())
    except ValueError:
        raise UsageError("--status", f"a comma-separated list of {allowed}", text) from None
    if not statuses:
        raise UsageError("--status", f"a comma-separated list of {allowed}", text)
    return statuses


def _write_images(reader: SessionReader, indices: Sequence[int], folder: Path, *, overwrite: bool) -> None:
    """Each frame's rectified left image (the image its mask is on) as ``folder/NNNNNN.png``.

    `folder` was checked by :func:`_check_images_folder`; an existing image
    is replaced only with `overwrite`, and never when it is an input (the
    session, or a file of an annotation store through a link).
    """
    paths = {index: folder / f"{frame_name(index)}.png" for index in indices}
    existing = [p for p in paths.values() if p.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more of the images)" if len(existing) > 1 else ""
        raise OutputExistsError(f"{existing[0]}{more}", option="--images")
    for path in existing:
        check_output(path, overwrite=True, option="--images", inputs=(reader.path,))
    present = {frame.index for frame in reader.frames(decode=False)}  # check all before writing one
    missing = [i for i in indices if i not in present]
    if missing:
        raise SessionMismatchError(
            f"frames {missing[:_SHOWN]}{'...' if len(missing) > _SHOWN else ''} are annotated but not in {reader.path}"
        )
    # A session without calibration has no rectification: its masks (e.g. imported ones) are on the stored image.
    maps = rectification_maps(session_calibration(reader, None)) if reader.calibration is not None else None
    folder.mkdir(parents=True, exist_ok=True)
    for frame in _wanted_frames(reader, set(indices)):
        left = _decode_image(frame.left, frame.index, reader.path)
        if maps is not None:
            left = rectify(maps, left, _decode_image(frame.right, frame.index, reader.path))[0]
        ok, png = cv2.imencode(".png", left)
        if not ok:
            raise OSError(f"cannot encode frame {frame.index}'s image as PNG")
        write_atomic(paths[frame.index], png.tobytes())
    if maps is None:
        typer.echo(f"{reader.path} has no calibration: the images in {folder} are its stored left images")


def _wanted_frames(reader: SessionReader, wanted: set[int]) -> Iterator:
    return (frame for frame in reader.frames(decode=False) if frame.index in wanted)


def _decode_image(image: EncodedImage, index: int, path: Path) -> np.ndarray:
    array = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None:
        raise SessionMismatchError(f"{path}: the image of frame {index} cannot be decoded")
    return array


def _import(frames: list[IncomingFrame], unannotated: Iterable[str], file: Path, *, session: Path, annotations: Path,
            status: ImportStatus | None, force: bool, kind: str) -> None:
    unannotated = tuple(unannotated)
    if not frames:
        raise NothingToImportError(f"{file}: no annotated images to import")
    frames_of = _session_frames(session)
    _check_against_session(frames, frames_of)
    store = AnnotationStore.for_session(annotations, session)
    origin = {"imported_from": {"format": kind, "file": file.name}}
    report = import_frames(store, frames, times_ns=frames_of.times_ns, sources=frames_of.sources, status=status,
                           force=force, origin=origin)
    shown_status = ImportStatus(status or ImportStatus.EDITED).value
    typer.echo(f"{store.folder}: {len(report.written)} masks imported from {file} as {shown_status}"
               + (f", {len(report.unchanged)} unchanged" if report.unchanged else ""))
    if unannotated:
        shown = ", ".join(unannotated[:_SHOWN]) + (" ..." if len(unannotated) > _SHOWN else "")
        typer.echo(f"skipped {len(unannotated)} images without a mask (not annotated in CVAT): {shown}")

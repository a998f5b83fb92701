"""COCO RLE JSON: RLE exactly as pycocotools (maskApi.c) writes it, COCO documents, and reading them.

One image per frame (``file_name`` ``000042.png``, ``frame_index`` 42), one
annotation per label present in it (categories ``free`` and ``not_free``),
each an RLE mask exactly as pycocotools writes it (column-major runs starting
with the run of zeros, ``counts`` in the compressed string form of
``maskApi.c``). Pixels in no annotation are ignore (255). See
``docs/exchange.md``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from typing import Any

import numpy as np

from workbench import __version__
from workbench.exchange.common import ExchangeFormatError, ExportFrame, IncomingFrame, _index_from_name, _label_of, frame_name
from workbench.store.annotations import FREE, IGNORE, MAX_FRAME_INDEX, NOT_FREE, FrameStatus
from workbench.store.files import JsonInputError, parse_json
from workbench.store.limits import check_pixels

# COCO category ids of the labels; "ignore" (255) is the absence of both.
CATEGORY_IDS = {FREE: 1, NOT_FREE: 2}
CATEGORY_NAMES = {FREE: "free", NOT_FREE: "not_free"}

_MAX_RLE_CHARS = 11  # 55 bits a count read: far beyond any image (pycocotools' counts are uint32)
_INT64_CHARS = 13  # 5 bits a char: enough for any int64 count written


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
    workbench.store.limits.LimitExceededError
        A size of more pixels than :func:`workbench.store.limits.max_pixels`.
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
    workbench.store.limits.LimitExceededError
        JSON nested deeper than :func:`workbench.store.limits.max_json_depth`, an
        image of more pixels than :func:`workbench.store.limits.max_pixels`.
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

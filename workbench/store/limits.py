"""Bounds on what the workbench reads: the one place that says how much is too much.

Every reader of outside data (images, masks, zips, JSON, strokes) checks its
input against these limits *before* it decodes or allocates, so that a
decompression bomb or a file of absurd size ends in one ``error:`` line, not
in gigabytes of memory or a traceback.

Each limit has a default that real data stays far below and an environment
variable to raise it:

===================================  ==============================  =========
limit                                environment variable            default
===================================  ==============================  =========
decoded pixels of one image or mask  ``WORKBENCH_MAX_MEGAPIXELS``    64
uncompressed bytes of a zip member   ``WORKBENCH_MAX_ZIP_MEMBER_MB`` 1024
compression ratio of a zip member    ``WORKBENCH_MAX_ZIP_RATIO``     200
points in one strokes file           ``WORKBENCH_MAX_STROKE_POINTS`` 100000
nesting depth of a JSON document     ``WORKBENCH_MAX_JSON_DEPTH``    64
===================================  ==============================  =========
"""

from __future__ import annotations

import io
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from workbench.errors import WorkbenchError

__all__ = [
    "LimitExceededError",
    "check_pixels",
    "image_header_size",
    "max_json_depth",
    "max_pixels",
    "max_stroke_points",
    "max_zip_member_bytes",
    "max_zip_ratio",
]

#: Members of a zip below this many uncompressed bytes are not held to the ratio (tiny files compress well).
ZIP_RATIO_FLOOR_BYTES = 1 << 20


class LimitExceededError(WorkbenchError):
    """An input is larger than a limit allows; the message names the limit and how to raise it."""

    exit_code = 3

    def __init__(self, what: str, value: object, limit: object, *, unit: str, variable: str) -> None:
        self.what, self.value, self.limit, self.unit, self.variable = what, value, limit, unit, variable
        super().__init__(
            f"{what}: {value} {unit}, more than the limit of {limit} {unit}; "
            f"if the input is genuine, raise the limit with the environment variable {variable}"
        )


@dataclass(frozen=True)
class _Limit:
    variable: str
    default: float
    integer: bool = True

    def value(self) -> float:
        """The limit now in force: the environment's value if it is a positive number, else the default."""
        text = os.environ.get(self.variable)
        if text is None or not text.strip():
            return self.default
        try:
            value = float(text)
        except ValueError:
            raise WorkbenchError(f"{self.variable}: expected a positive number, got {text!r}") from None
        if not (math.isfinite(value) and value > 0) or (self.integer and value < 1):
            kind = "a whole number >= 1" if self.integer else "a positive number"
            raise WorkbenchError(f"{self.variable}: expected {kind}, got {text!r}")
        return int(value) if self.integer else value


_MEGAPIXELS = _Limit("WORKBENCH_MAX_MEGAPIXELS", 64, integer=False)
_ZIP_MEMBER_MB = _Limit("WORKBENCH_MAX_ZIP_MEMBER_MB", 1024, integer=False)
_ZIP_RATIO = _Limit("WORKBENCH_MAX_ZIP_RATIO", 200, integer=False)
_STROKE_POINTS = _Limit("WORKBENCH_MAX_STROKE_POINTS", 100_000)
_JSON_DEPTH = _Limit("WORKBENCH_MAX_JSON_DEPTH", 64)


def max_pixels() -> int:
    """Decoded pixels allowed in one image or mask (rows x cols)."""
    return int(_MEGAPIXELS.value() * 1_000_000)


def max_zip_member_bytes() -> int:
    return int(_ZIP_MEMBER_MB.value() * (1 << 20))


def max_zip_ratio() -> float:
    return float(_ZIP_RATIO.value())


def max_stroke_points() -> int:
    return int(_STROKE_POINTS.value())


def max_json_depth() -> int:
    return int(_JSON_DEPTH.value())


def check_pixels(rows: int, cols: int, *, what: str) -> None:
    """Refuse an image of more than :func:`max_pixels` pixels, before it is decoded or allocated.

    Parameters
    ----------
    rows, cols : int
        The image's size as its header (or an option) states it, px.
    what : str
        The image, as the message should name it (a file, a member, an option).

    Raises
    ------
    LimitExceededError
    """
    limit = max_pixels()
    pixels = int(rows) * int(cols)
    if pixels > limit:
        shown = f"{pixels / 1e6:.1f}" if pixels < 10**15 else f"about 10^{len(str(pixels)) - 7}"  # no float overflow
        size = f"{int(cols)}x{int(rows)}" if pixels < 10**30 else "of an absurd size"
        raise LimitExceededError(f"{what} is {size}", shown, f"{limit / 1e6:g}", unit="megapixels",
                                 variable=_MEGAPIXELS.variable)


def image_header_size(source: bytes | str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(rows, cols)`` an image file's header states, read without decoding its pixels.

    Returns None when the bytes are not an image format Pillow recognises
    (the caller's decoder then reports the file as it does today).
    """
    from PIL import Image, UnidentifiedImageError  # a requirement of scikit-image

    handle = io.BytesIO(source) if isinstance(source, (bytes, bytearray, memoryview)) else Path(source)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            previous, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None  # our own limit replaces Pillow's
            try:
                with Image.open(handle) as image:  # lazy: reads the header only
                    cols, rows = image.size
            finally:
                Image.MAX_IMAGE_PIXELS = previous
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        return None
    return int(rows), int(cols)


def check_image_bytes(source: bytes | str | os.PathLike[str], *, what: str) -> None:
    """:func:`check_pixels` on the size an encoded image's header states (nothing when it has none)."""
    size = image_header_size(source)
    if size is not None:
        check_pixels(*size, what=what)

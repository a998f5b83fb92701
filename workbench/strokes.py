"""Correction strokes: the JSON a person (or a simulated annotator) gives ``workbench annotate``.

A strokes file is a JSON list; each stroke is::

    {"frame": 12, "label": "free", "points_xy": [[x, y], ...], "radius_px": 6}

``frame`` is the session's frame index; ``label`` is ``free`` or ``not_free``;
``points_xy`` are image column (x) and row (y) on the rectified left image,
pixels, one point for a click or several for a polyline; ``radius_px``
(optional, default 6) is half the stroke's width. The annotation manifest
stores each frame's strokes in this same form, so that every mask can be
rebuilt from the session, the settings and the strokes.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from freepath.metrics import FREE, NOT_FREE
from freepath.proposal import Stroke

from .errors import WorkbenchError

DEFAULT_RADIUS_PX = 6.0
LABELS = {"free": FREE, "not_free": NOT_FREE}
_KEYS = {"frame", "label", "points_xy", "radius_px"}


class StrokesError(WorkbenchError):
    """A strokes file or stroke that is not as documented in :mod:`workbench.strokes`."""

    exit_code = 2


@dataclass(frozen=True)
class StrokeRecord:
    """One stroke as stored: frame, label name, points as (x, y) = (column, row), radius."""

    frame: int
    label: str
    points_xy: tuple[tuple[float, float], ...]
    radius_px: float = DEFAULT_RADIUS_PX

    def to_json(self) -> dict[str, Any]:
        return {
            "frame": self.frame,
            "label": self.label,
            "points_xy": [list(p) for p in self.points_xy],
            "radius_px": self.radius_px,
        }

    def to_stroke(self) -> Stroke:
        """The freepath stroke: points as (row, column)."""
        points = np.array(self.points_xy, dtype=np.float64)[:, ::-1]
        return Stroke(label=LABELS[self.label], points_rc=points, radius_px=self.radius_px)

    @classmethod
    def from_stroke(cls, frame: int, stroke: Stroke) -> StrokeRecord:
        name = "free" if stroke.label == FREE else "not_free"
        points = tuple((float(col), float(row)) for row, col in stroke.points_rc)
        return cls(frame=int(frame), label=name, points_xy=points, radius_px=float(stroke.radius_px))


def read_strokes(path: str | os.PathLike[str]) -> list[StrokeRecord]:
    """Parse a strokes file.

    Raises
    ------
    StrokesError
        The file is missing, not JSON, or a stroke is malformed (the message
        names the stroke's position and field).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StrokesError(f"--strokes: no such file: {path}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise StrokesError(f"--strokes: cannot read {path}: {error}") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise StrokesError(
            f"--strokes: {path} is not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}); "
            'expected a list like [{"frame": 12, "label": "free", "points_xy": [[x, y]], "radius_px": 6}]'
        ) from None
    except (ValueError, RecursionError) as error:  # e.g. an integer of > 4300 digits, nesting too deep
        raise StrokesError(f"--strokes: {path} holds JSON that cannot be read: {error}") from None
    return parse_strokes(document, where=str(path))


def parse_strokes(document: object, *, where: str = "strokes") -> list[StrokeRecord]:
    """Strokes from decoded JSON (a list of stroke objects); StrokesError names what is wrong."""
    if not isinstance(document, list):
        raise StrokesError(f"{where}: expected a JSON list of strokes, got {type(document).__name__}")
    return [_parse_stroke(item, f"{where}: stroke {number}") for number, item in enumerate(document)]


def _parse_stroke(item: object, where: str) -> StrokeRecord:
    if not isinstance(item, Mapping):
        raise StrokesError(f"{where}: expected an object with frame, label, points_xy, got {item!r}")
    unknown = set(item) - _KEYS
    if unknown:
        raise StrokesError(f"{where}: unknown field(s) {sorted(unknown)}; the fields are {sorted(_KEYS)}")
    frame = item.get("frame")
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise StrokesError(f"{where}: frame: expected a frame index >= 0, got {frame!r}")
    label = item.get("label")
    if label not in LABELS:
        raise StrokesError(f"{where}: label: expected one of {sorted(LABELS)}, got {label!r}")
    radius = item.get("radius_px", DEFAULT_RADIUS_PX)
    if not _is_number(radius) or not 0 < radius <= 500:
        raise StrokesError(f"{where}: radius_px: expected a number in (0, 500] pixels, got {radius!r}")
    return StrokeRecord(frame=frame, label=label, points_xy=_points(item.get("points_xy"), where), radius_px=float(radius))


def _points(points: object, where: str) -> tuple[tuple[float, float], ...]:
    expected = "a non-empty list of [x, y] pixel pairs (x = column, y = row)"
    if not isinstance(points, list) or not points:
        raise StrokesError(f"{where}: points_xy: expected {expected}, got {points!r}")
    out = []
    for point in points:
        if not isinstance(point, list) or len(point) != 2 or not all(_is_number(v) for v in point):
            raise StrokesError(f"{where}: points_xy: expected {expected}, got the point {point!r}")
        out.append((float(point[0]), float(point[1])))
    return tuple(out)


def _is_number(value: object) -> bool:
    """A finite JSON number that fits a float (a huge integer does not)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def check_strokes_fit(strokes: Iterable[StrokeRecord], *, frames: Mapping[int, object], shape: tuple[int, int]) -> None:
    """Refuse strokes on frames the session lacks, or with points outside its ``(rows, cols)`` images."""
    rows, cols = shape
    for stroke in strokes:
        if stroke.frame not in frames:
            known = sorted(frames)
            span = f"{known[0]} to {known[-1]}" if known else "none"
            raise StrokesError(f"stroke on frame {stroke.frame}: the session has no such frame (frames {span})")
        for x, y in stroke.points_xy:
            if not (-0.5 <= x <= cols - 0.5 and -0.5 <= y <= rows - 0.5):
                raise StrokesError(
                    f"stroke on frame {stroke.frame}: the point [{x:g}, {y:g}] lies outside the {cols}x{rows} image "
                    f"(x = column in 0..{cols - 1}, y = row in 0..{rows - 1})"
                )


def write_strokes_json(strokes: Iterable[StrokeRecord]) -> bytes:
    """A strokes file's content (UTF-8 JSON)."""
    return (json.dumps([s.to_json() for s in strokes], indent=1) + "\n").encode("utf-8")

"""Correction strokes: the JSON a person (or a simulated annotator) gives ``workbench annotate``.

A strokes file is a JSON list; each stroke is::

    {"frame": 12, "label": "free", "points_xy": [[x, y], ...], "radius_px": 6}

``frame`` is the session's frame index; ``label`` is ``free`` or ``not_free``;
``points_xy`` are image column (x) and row (y) on the rectified left image,
pixels, one point for a click or several for a polyline; ``radius_px``
(optional, default 6) is half the stroke's width. The annotation manifest
stores each frame's strokes in this same form, so that every mask can be
rebuilt from the session, the settings and the strokes.

A strokes file holds at most :func:`workbench.store.limits.max_stroke_points`
points in all (100,000 unless ``WORKBENCH_MAX_STROKE_POINTS`` says more),
counted in the text before it is parsed.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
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

from workbench.store.files import JsonInputError, json_array_count, parse_json
from workbench.errors import WorkbenchError
from workbench.store.limits import LimitExceededError, max_stroke_points

DEFAULT_RADIUS_PX = 6.0
LABELS = {"free": FREE, "not_free": NOT_FREE}
_KEYS = {"frame", "label", "points_xy", "radius_px"}
_POINT_DEPTH = 4  # a point [x, y] is an array in a list in a stroke object in the file's list
_EXPECTED = 'a list like [{"frame": 12, "label": "free", "points_xy": [[x, y]], "radius_px": 6}]'


class StrokesError(WorkbenchError):
    """A strokes file or stroke that is not as documented in :mod:`workbench.store.strokes`."""

    exit_code = 2


class StrokesLimitError(StrokesError, LimitExceededError):
    """A strokes file beyond a limit (points in all, JSON nesting); the message names it and how to raise it."""

    exit_code = LimitExceededError.exit_code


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
        points = tuple(map(tuple, np.asarray(stroke.points_rc, np.float64).reshape(-1, 2)[:, ::-1].tolist()))
        return cls(frame=int(frame), label=name, points_xy=points, radius_px=float(stroke.radius_px))


def read_strokes(path: str | os.PathLike[str]) -> list[StrokeRecord]:
    """Parse a strokes file.

    Raises
    ------
    StrokesError
        The file is missing, not JSON, or a stroke is malformed (the message
        names the stroke's position and field).
    StrokesLimitError
        More points than :func:`workbench.store.limits.max_stroke_points`, counted
        in the text before it is parsed, or JSON nested deeper than
        :func:`workbench.store.limits.max_json_depth`.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StrokesError(f"--strokes: no such file: {path}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise StrokesError(f"--strokes: cannot read {path}: {error}") from None
    check_point_count(json_array_count(text, depth=_POINT_DEPTH), f"--strokes: {path}")
    with _collector_paused():
        try:
            document = parse_json(text, source=f"--strokes: {path}", expected=_EXPECTED)
        except LimitExceededError as error:
            raise StrokesLimitError(error.what, error.value, error.limit, unit=error.unit,
                                    variable=error.variable) from None
        except JsonInputError as error:
            raise StrokesError(str(error)) from None
        return parse_strokes(document, where=str(path))


@contextlib.contextmanager
def _collector_paused():
    """Python's cycle collector off while a document becomes objects, which make no cycles.

    10^5 points, each a list and then a tuple, would otherwise set off
    several full collections (about half the time of parsing them).
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def check_point_count(count: int, where: str) -> None:
    """Refuse more points than :func:`workbench.limits.max_stroke_points` (a file's, or a frame's in all)."""
    limit = max_stroke_points()
    if count > limit:
        raise StrokesLimitError(f"{where}: points in all strokes", count, limit, unit="points",
                                variable="WORKBENCH_MAX_STROKE_POINTS")


def parse_strokes(document: object, *, where: str = "strokes") -> list[StrokeRecord]:
    """Strokes from decoded JSON (a list of stroke objects); StrokesError names what is wrong."""
    if not isinstance(document, list):
        raise StrokesError(f"{where}: expected a JSON list of strokes, got {type(document).__name__}")
    # Count before any point is converted: len() of each stroke's list, no per-point work.
    check_point_count(sum(len(item["points_xy"]) for item in document if isinstance(item, Mapping)
                           and isinstance(item.get("points_xy"), list)), where)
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
    """A stroke's points as floats, checked and converted by the list (C loops, no Python code per point)."""
    expected = "a non-empty list of [x, y] pixel pairs (x = column, y = row)"
    if not isinstance(points, list) or not points:
        raise StrokesError(f"{where}: points_xy: expected {expected}, got {points!r}")

    def refuse(point: object) -> StrokesError:
        return StrokesError(f"{where}: points_xy: expected {expected}, got the point {point!r}")

    def first_bad() -> object:
        return next((p for p in points if not all(_is_number(v) for v in p)), None)

    # The exact checks run only when the quick ones (the types as JSON makes them) fail: subclasses pass them.
    if set(map(type, points)) != {list} or set(map(len, points)) != {2}:
        shaped = (isinstance(p, list) and len(p) == 2 for p in points)
        if not all(shaped):
            raise refuse(next(p for p in points if not (isinstance(p, list) and len(p) == 2)))
    flatten = itertools.chain.from_iterable
    if not set(map(type, flatten(points))) <= {int, float} and first_bad() is not None:  # bool, str, None
        raise refuse(first_bad())
    try:
        flat = np.fromiter(flatten(points), np.float64, count=2 * len(points))
    except OverflowError:  # an integer beyond float range
        raise refuse(first_bad()) from None
    finite = np.isfinite(flat.reshape(-1, 2)).all(axis=1)
    if not finite.all():
        raise refuse(points[int(np.argmin(finite))])
    pairs = iter(flat.tolist())
    return tuple(zip(pairs, pairs))


def _is_number(value: object) -> bool:
    """A finite JSON number that fits a float (a huge integer does not)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def check_strokes_fit(strokes: Iterable[StrokeRecord], *, frames: Mapping[int, object], shape: tuple[int, int]) -> None:
    """Refuse strokes on frames the session lacks, or with points outside its ``(rows, cols)`` images.

    The points of all strokes are checked as one array; the first stroke at
    fault (an unknown frame or a point outside) is the one reported.
    """
    rows, cols = shape
    strokes = list(strokes)
    unknown = next((i for i, stroke in enumerate(strokes) if stroke.frame not in frames), len(strokes))
    lengths = np.array([len(stroke.points_xy) for stroke in strokes], np.int64)
    flat = itertools.chain.from_iterable(itertools.chain.from_iterable(s.points_xy for s in strokes))
    points = np.fromiter(flat, np.float64, count=2 * int(lengths.sum())).reshape(-1, 2)
    inside = (points >= -0.5).all(axis=1) & (points[:, 0] <= cols - 0.5) & (points[:, 1] <= rows - 0.5)
    outside = int(np.argmin(inside)) if not inside.all() else None
    owner = len(strokes) if outside is None else int(np.searchsorted(np.cumsum(lengths), outside, side="right"))
    if unknown < len(strokes) and unknown <= owner:
        known = sorted(frames)
        span = f"{known[0]} to {known[-1]}" if known else "none"
        raise StrokesError(f"stroke on frame {strokes[unknown].frame}: the session has no such frame (frames {span})")
    if outside is not None:
        x, y = (float(v) for v in points[outside])
        raise StrokesError(
            f"stroke on frame {strokes[owner].frame}: the point [{x:g}, {y:g}] lies outside the {cols}x{rows} image "
            f"(x = column in 0..{cols - 1}, y = row in 0..{rows - 1})"
        )


def write_strokes_json(strokes: Iterable[StrokeRecord]) -> bytes:
    """A strokes file's content (UTF-8 JSON)."""
    return (json.dumps([s.to_json() for s in strokes], indent=1) + "\n").encode("utf-8")

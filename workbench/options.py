"""Parsing of option values shared by several commands."""

from __future__ import annotations

import math
import re

import typer

from freepath import get_method, method_names
from freepath.errors import InvalidParameterError
from freepath.stereo import Matcher
from freepath.temporal import TemporalParams

from .errors import UsageError
from .limits import check_pixels


def parse_size(text: str, *, option: str = "--size") -> tuple[int, int]:
    """``"640x480"`` (columns x rows, as cameras state it) to ``(rows, cols)``.

    Raises
    ------
    UsageError
        Not COLSxROWS of positive integers.
    workbench.limits.LimitExceededError
        More pixels than :func:`workbench.limits.max_pixels` (64 megapixels
        unless ``WORKBENCH_MAX_MEGAPIXELS`` says more).
    """
    match = re.fullmatch(r"\s*(\d{1,18})\s*[xX]\s*(\d{1,18})\s*", text)  # 18 digits: no int() of thousands
    if not match or int(match[1]) == 0 or int(match[2]) == 0:
        raise UsageError(option, "COLSxROWS in pixels, e.g. 640x480", text)
    rows, cols = int(match[2]), int(match[1])
    check_pixels(rows, cols, what=option)
    if max(rows, cols) > MAX_SIDE_PX:
        raise UsageError(option, f"COLSxROWS with each side at most {MAX_SIDE_PX} px (JPEG's limit)", text)
    return rows, cols


#: The longest image side a session can store: JPEG's (and OpenCV's encoders') limit.
MAX_SIDE_PX = 65500


def parse_methods(text: str, *, option: str = "--methods") -> tuple[str, ...]:
    """``"fuzzy,linear"`` to registered method names; unknown names list the known ones."""
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    if not names:
        raise UsageError(option, f"a comma-separated list of {', '.join(method_names())}", text)
    for name in names:
        get_method(name)  # raises UnknownMethodError naming the known detectors
    if len(set(names)) != len(names):
        raise UsageError(option, "each method once", text)
    return names


# Options of the per-frame pipeline, shared by every command that runs it (detect, compare).
MATCHER_OPTION = typer.Option(Matcher.SGBM, "--matcher", case_sensitive=False, help="Disparity matcher.")
NUM_DISPARITIES_OPTION = typer.Option(
    128, "--num-disparities", min=16, help="Disparity range of the matcher, px, a multiple of 16."
)
CAMERA_HEIGHT_OPTION = typer.Option(
    1.5, "--camera-height-m", help="Height of the cameras above the ground, m (the v-disparity ground slope)."
)


def check_camera_height(height_m: float, *, option: str = "--camera-height-m") -> float:
    """A camera height in metres, finite and > 0."""
    if not (math.isfinite(height_m) and height_m > 0):
        raise UsageError(option, "a height in metres > 0", height_m)
    return height_m


# Options of what a run carries from frame to frame (detect, compare).
TRACKING_OPTION = typer.Option(
    True, "--tracking/--no-tracking",
    help="ransac: track the ground plane across consecutive frames with its Kalman filter (else a fresh fit per frame).",
)
TEMPORAL_OPTION = typer.Option(
    None, "--temporal", metavar="ALPHA",
    help="Smooth every detector's certainty over consecutive frames, c = ALPHA new + (1 - ALPHA) previous, "
    "ALPHA in (0, 1]; off by default. See docs/methods/temporal.md.",
)


def temporal_params(alpha: float | None, *, option: str = "--temporal") -> TemporalParams | None:
    """The certainty filter of ``--temporal ALPHA`` (its other settings the defaults); None when not given."""
    if alpha is None:
        return None
    try:
        return TemporalParams(alpha=alpha)
    except InvalidParameterError:
        raise UsageError(option, "a weight of the new frame in (0, 1], e.g. 0.5", alpha) from None


PARAMS_OPTION = typer.Option(
    None, "--params", help="Detector settings file (JSON, e.g. from `workbench tune`) over the rig's; see docs/tune.md."
)

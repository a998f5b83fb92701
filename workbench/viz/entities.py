"""Rerun entity paths and timelines of the workbench's recordings (.rrd), in one place.

Other commands, the tests and ``docs/rerun.md`` rely on these names: extend
the layout, never rename a path. ``workbench/viz/rerun_log.py`` is the only
module that logs to them; a detector's products go to :func:`product` (and
:func:`product_overlay`) by the names its result gives them.
"""

from __future__ import annotations

#: Timeline of the frame index (a sequence: the session's MCAP ``sequence``).
FRAME_TIMELINE = "frame"
#: Timeline of the left camera's capture time (a timestamp, ns since the Unix epoch).
CAPTURE_TIME_TIMELINE = "capture_time"
#: Wall-clock time of a change made on the labelling page (its work-session report).
WORK_TIME_TIMELINE = "work_time"

# The rectified cameras: Pinhole (and, for the right one, the baseline as a
# Transform3D) at the camera, the JPEG image beneath it.
LEFT_CAMERA = "/stereo/left"
RIGHT_CAMERA = "/stereo/right"
LEFT_IMAGE = "/stereo/left/image"
RIGHT_IMAGE = "/stereo/right/image"
#: Rerun's implicit transform frame of the left image: the frame the masks at ``/methods`` are put in
#: (a static ``CoordinateFrame``), so that views of the left camera draw them over the image.
LEFT_IMAGE_FRAME = f"tf#{LEFT_IMAGE}"

DISPARITY = "/disparity"
DENOISE_KEPT = "/denoise/kept"

METHODS = "/methods"
TIMING = "/timing"

# Stages are timed under TIMING by the names their callers give (the pipeline's, and each method's own).


def method_root(method: str) -> str:
    """``/methods/<method>``: everything one detector logs."""
    return f"{METHODS}/{method}"


def certainty(method: str) -> str:
    """``/methods/<method>/certainty``: certainty of free path, a uint8 DepthImage (255 = 1)."""
    return f"{method_root(method)}/certainty"


def free(method: str) -> str:
    """``/methods/<method>/free``: SegmentationImage, 0 not free, 1 free, 2 outside the region of interest."""
    return f"{method_root(method)}/free"


def product(method: str, name: str) -> str:
    """``/methods/<method>/<name>``: one of the products a detector's result describes
    (:meth:`freepath.result.DetectionResult.products`); ``name`` empty: the method's root."""
    return f"{method_root(method)}/{name}" if name else method_root(method)


def product_overlay(method: str, name: str) -> str:
    """``/stereo/left/image/<method>_<name>``: a GRID product, drawn over the left image."""
    return f"{LEFT_IMAGE}/{method}_{name}"


def line_key(method: str) -> str:
    """``/methods/<method>/line-key``: static Points2D, one labelled dot per class of the method's LINE_STRIPS
    products, in their own space (the v-disparity's): the key to the lines' colours. (A product name has
    no ``-``, so no product lands here.)"""
    return f"{method_root(method)}/line-key"


def fits(method: str, name: str) -> str:
    """``/methods/<method>/fits/<name>``: one of the method's intermediate fits."""
    return product(method, f"fits/{name}")


# The built-in detectors' products land here (their results name them; nothing logs by these
# constants, which are kept for readers of the recordings: the tests and docs/rerun.md).

#: The fuzzy detector's block grid, under the left image so that it overlays it.
FUZZY_GRID = product_overlay("fuzzy", "grid")
#: Fields of the fuzzy detector's plane fits logged as one Tensor each (a value per block).
FUZZY_FITS = ("a0", "a1", "a2", "r2")
#: Fields of the linear detector's line fits logged as one BarChart each (a bar per column group).
LINEAR_FITS = ("gradient", "r2")

VDISPARITY_IMAGE = "/methods/vdisparity/vdisparity"
VDISPARITY_LINES = "/methods/vdisparity/lines"
VDISPARITY_GROUND_PROFILE = "/methods/vdisparity/ground_profile"


#: The ransac detector's plane ``d = a col + b row + c`` (the tracked one when tracking):
#: one Scalars series per coefficient under it, ``/methods/ransac/plane/a`` (px per column),
#: ``.../b`` (px per row) and ``.../c`` (px).
RANSAC_PLANE = "/methods/ransac/plane"
RANSAC_PLANE_FIELDS = ("a", "b", "c")
#: SegmentationImage of the departure from the plane: 0 invalid, 1 within the threshold,
#: 2 above the plane (nearer: an obstacle), 3 below it (farther: a drop).
RANSAC_DEPARTURE = "/methods/ransac/departure"
#: SegmentationImage of the curb detector's edges: 0 none (transparent), 1 curb or drop-off edge.
CURB_EDGES = "/methods/curb/edges"


def ransac_plane(field: str) -> str:
    """``/methods/ransac/plane/<field>``: one coefficient of the ransac plane per frame (Scalars)."""
    return f"{RANSAC_PLANE}/{field}"


def timing(stage: str) -> str:
    """``/timing/<stage>``: milliseconds the stage took on each frame (Scalars)."""
    return f"{TIMING}/{stage}"


# --------------------------------------------------------------------------
# ``workbench compare`` reports
# --------------------------------------------------------------------------

#: Timeline of a compare report: the frame's index within its own session
#: (the ``frame`` timeline of a report is a running index over all sessions' frames).
SESSION_FRAME_TIMELINE = "session_frame"

COMPARE = "/compare"
#: The left image of the compared frame (JPEG, as stored in the session, rectified).
COMPARE_LEFT_IMAGE = "/compare/left"
#: The ground truth: SegmentationImage, 0 not free, 1 free, 255 ignore.
COMPARE_GROUND_TRUTH = "/compare/ground_truth"
#: TextDocument naming the session stem and frame index of the current frame.
COMPARE_FRAME_INFO = "/compare/frame_info"
#: Static markdown TextDocument: the result tables and every parameter used.
COMPARE_REPORT = "/compare/report"
COMPARE_SUMMARY = "/compare/summary"
METRICS = "/metrics"


def entity_name(method: str) -> str:
    """A method label as one entity path part: ``fuzzy:denoise`` -> ``fuzzy-denoise``."""
    return method.replace(":", "-")


def compare_method_root(method: str) -> str:
    """``/compare/methods/<method>``: one compared method's masks."""
    return f"{COMPARE}/methods/{entity_name(method)}"


def compare_free(method: str) -> str:
    """``/compare/methods/<method>/free``: SegmentationImage, 0 not free, 1 free, 2 outside roi."""
    return f"{compare_method_root(method)}/free"


def compare_errors(method: str) -> str:
    """``/compare/methods/<method>/errors``: SegmentationImage of ignore/TP/FP/FN/TN classes."""
    return f"{compare_method_root(method)}/errors"


def compare_summary(metric: str) -> str:
    """``/compare/summary/<metric>``: static BarChart, one bar per method (the mean over frames)."""
    return f"{COMPARE_SUMMARY}/{metric}"


def compare_summary_bar(metric: str, method: str) -> str:
    """``/compare/summary/<metric>/<method>``: static BarChart of one bar, the method's mean, at the
    method's position: one entity per method, so that the bar chart's legend names it."""
    return f"{compare_summary(metric)}/{entity_name(method)}"


def metric_series(metric: str, method: str) -> str:
    """``/metrics/<metric>/<method>``: the per-frame value of one metric for one method (Scalars)."""
    return f"{METRICS}/{metric}/{entity_name(method)}"


# --------------------------------------------------------------------------
# ``workbench annotate`` review recordings
# --------------------------------------------------------------------------

#: The rectified left image the mask is drawn on (JPEG).
ANNOTATE_IMAGE = "/annotate/image"
#: SegmentationImage of the seeds: 0 sure not free, 1 sure free, 2 probably not free, 3 probably free.
ANNOTATE_SEEDS = "/annotate/image/seeds"
#: SegmentationImage of the proposal without strokes: 0 not free, 1 free.
ANNOTATE_PROPOSAL = "/annotate/image/proposal"
#: The strokes: LineStrips2D (polylines) and Points2D (clicks), class 0 not free, 1 free, radius as drawn.
ANNOTATE_STROKES = "/annotate/image/strokes"
ANNOTATE_CLICKS = "/annotate/image/clicks"
#: SegmentationImage of the stored mask: 0 not free, 1 free, 255 ignore.
ANNOTATE_MASK = "/annotate/image/mask"
#: TextDocument: frame index, status, number of strokes.
ANNOTATE_FRAME_INFO = "/annotate/frame_info"

"""Curbs and negative obstacles from a median-filtered disparity map (Coughlan & Shen).

The disparity map is median filtered with a large window, which removes the
matcher's spikes but keeps step-like discontinuities; edges are where the
filtered map departs steeply from the robust ground plane; four tests keep
the edges that matter to someone on the ground: strong, not next to a pixel
without disparity, near the ground plane, near the camera, and not on
saturated intensity. As a detector, the ground beyond the first such edge
seen from the camera (from the bottom row up) is not free.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from freepath._checks import as_disparity, as_image, check_disparity, check_int, check_range, check_same_shape
from freepath.errors import InvalidParameterError
from freepath.detectors.ransac import PlaneFit, RansacParams
from freepath.detectors.ransac import params_for_rig as _ransac_params_for_rig
from freepath.detectors.ransac import _carve
from freepath.detectors.ransac import _fit as _fit_plane
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row, roi_mask
from freepath.units import PaperUnits

if TYPE_CHECKING:
    from freepath.rig import Rig

__all__ = ["CurbParams", "CurbResult", "EdgeClass", "detect_curb", "median_filter", "params_for_rig"]


@dataclass(frozen=True)
class CurbParams:
    """Settings of the curb detector.

    The paper gives the 21 x 21 window on 240 x 320 maps and the saturation
    level; it states its four tests without numbers, so the thresholds
    below are our choices.

    Parameters
    ----------
    window_paper_px : int
        Side of the median window in rows of the paper's 240-row maps (21);
        it becomes the nearest odd number of pixels at the size of the map
        filtered (21 with `paper_resolution`; without it 33 at 375 rows, 43
        at 480).
    paper_resolution : bool
        A map of more rows than the paper's 240 is reduced to 240 rows
        (bilinear over the valid pixels, the columns in proportion) before
        the median, the gradient and the tests on the filtered map, which
        then cover their block of pixels (True: the paper's own resolution,
        half the time of the full-size median at 375 and 480 rows; the
        lowest edge moves by up to about one block, ``H / 240`` rows, towards
        the camera). False filters at full size.
    median_quantum_px : float
        Resolution at which the departure from the ground plane is median
        filtered, pixels (1/16, the SGBM matcher's own step); departures
        beyond +-126 quanta (+-7.9 px) are clipped there, which only touches
        pixels far off the ground.
    edge_threshold : float
        Edge strength test: the gradient magnitude of the filtered departure
        must be at least this fraction of the ground plane's gradient
        ``|(a, b)|`` (0.5). A vertical face such as a curb's riser keeps the
        disparity of its distance, so its departure grows at the ground's
        own rate ``|(a, b)|`` (ratio 1); a drop-off is a jump (ratio >> 1);
        flat ground gives 0.
    near_ground_px : float
        Near-ground test: ``|filtered departure| <= near_ground_px`` (2.0 px;
        an object ``S`` high at ground disparity ``g`` departs by about ``g S
        / H``, 2 px is 10 cm at ``g = 30`` px with the camera at 1.5 m). The
        free test uses it on the unfiltered departure.
    min_disparity_px : float
        Near-camera test: the ground's disparity at the pixel is at least
        this (10 px: 6.3 m on the synthetic rig; see :meth:`for_rig`).
    saturation_level : int
        With an image, pixels of this grey level or brighter are no edge
        (255, an 8-bit camera's saturation).
    plane : RansacParams
        Settings of the robust ground plane fit (:func:`freepath.detectors.ransac.fit_ground_plane`).
    roi : RegionOfInterest
        Rows classified (the whole image).
    units : PaperUnits
        Gives the paper's 240 reference rows for the window.
    """

    window_paper_px: int = 21
    paper_resolution: bool = True
    median_quantum_px: float = 1.0 / 16.0
    edge_threshold: float = 0.5
    near_ground_px: float = 2.0
    min_disparity_px: float = 10.0
    saturation_level: int = 255
    plane: RansacParams = field(default_factory=RansacParams)
    roi: RegionOfInterest = RegionOfInterest.WHOLE_IMAGE
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        check_int("window_paper_px", self.window_paper_px, 1, 1001)
        if not isinstance(self.paper_resolution, bool):
            raise InvalidParameterError("paper_resolution", "True or False", self.paper_resolution)
        check_range("median_quantum_px", self.median_quantum_px, 0.0, math.inf, low_open=True, high_open=True)
        check_range("edge_threshold", self.edge_threshold, 0.0, math.inf, low_open=True, high_open=True)
        check_range("near_ground_px", self.near_ground_px, 0.0, _MAX_CODE * self.median_quantum_px, low_open=True)
        check_range("min_disparity_px", self.min_disparity_px, 0.0, math.inf, high_open=True)
        check_int("saturation_level", self.saturation_level, 1, 255)
        if not isinstance(self.plane, RansacParams):
            raise InvalidParameterError("plane", "a RansacParams", self.plane)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if not isinstance(self.units, PaperUnits):
            raise InvalidParameterError("units", "a PaperUnits instance", self.units)

    def window_px(self, n_rows: int) -> int:
        """Side of the median window for a filtered map of `n_rows` rows: odd, at least 3."""
        side = self.window_paper_px * self.units.scale(n_rows)
        return 2 * max(1, math.floor((side - 1) / 2 + 0.5)) + 1

    def filter_shape(self, shape: tuple[int, int]) -> tuple[int, int]:
        """(rows, cols) of the map filtered for a disparity map of `shape`."""
        n_rows, n_cols = shape
        rows = self.units.reference_rows
        if not self.paper_resolution or n_rows <= rows:
            return n_rows, n_cols
        return rows, max(3, round(n_cols * rows / n_rows))

    @classmethod
    def for_rig(cls, *, focal_px: float, baseline_m: float, max_distance_m: float = 5.0, **overrides) -> CurbParams:
        """Settings whose near-camera test stops at `max_distance_m` (``d = f B / Z``)."""
        for name, value in (("focal_px", focal_px), ("baseline_m", baseline_m), ("max_distance_m", max_distance_m)):
            check_range(name, value, 0.0, math.inf, low_open=True, high_open=True)
        overrides.setdefault("min_disparity_px", focal_px * baseline_m / max_distance_m)
        return cls(**overrides)


@dataclass(frozen=True, kw_only=True)
class CurbResult(DetectionResult):
    """Result of :func:`detect_curb`.

    Attributes
    ----------
    edges : (H, W) bool ndarray
        Curb and negative-obstacle edges: the pixels passing all tests.
    blocked : (H, W) bool ndarray
        Pixels at or beyond (above, in the same column) an edge.
    gradient : (H, W) float32 ndarray, px per px; NaN = invalid
        Gradient magnitude of the filtered departure, per pixel of the
        disparity map (that of the reduced map's block with
        `paper_resolution`).
    departure : (H, W) float32 ndarray, pixels; NaN = invalid
        Measured disparity minus the ground plane's.
    filtered_departure : (H, W) float32 ndarray, pixels; NaN = invalid
        The median-filtered departure, at ``median_quantum_px`` resolution
        (that of the reduced map's block with `paper_resolution`).
    plane : PlaneFit
        The robust ground plane.
    window_px : int
        Side of the median window used, in pixels of the map filtered.
    filter_shape : (int, int)
        (rows, cols) of the map filtered: the disparity map's, or the
        reduced one's (:meth:`CurbParams.filter_shape`).
    """

    method: str = "curb"
    edges: np.ndarray
    blocked: np.ndarray
    gradient: np.ndarray
    departure: np.ndarray
    filtered_departure: np.ndarray
    plane: PlaneFit
    window_px: int
    filter_shape: tuple[int, int]

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The curb and drop-off edges as classes (``edges``), over the disparity."""
        return (
            Product("edges", ProductKind.SEGMENTATION, self.edges.view(np.uint8), label="curb: edges over disparity",
                    legend=EDGE_LEGEND),
        )

    def ground_plane(self) -> tuple[float, float, float]:
        """The robust ground plane it fitted."""
        return tuple(float(v) for v in self.plane.plane)


class EdgeClass(enum.IntEnum):
    """Class ids of the logged edges (``/methods/curb/edges``)."""

    NONE = 0
    EDGE = 1


EDGE_LEGEND = (
    ProductClass(EdgeClass.NONE, "no edge", (0, 0, 0, 0)),
    ProductClass(EdgeClass.EDGE, "curb / drop-off edge", (255, 210, 0, 255)),
)


def params_for_rig(rig: Rig) -> CurbParams:
    """Near-camera test at 5 m for the rig (:meth:`CurbParams.for_rig`), on its paper units; the ground plane
    fitted with the default RANSAC settings under the rig's orientation prior (``min_row_gradient_px`` of
    ransac's settings for the rig): the curb's robust plane keeps its 1 px tolerance."""
    prior = _ransac_params_for_rig(rig).min_row_gradient_px
    return CurbParams.for_rig(
        focal_px=rig.focal_px, baseline_m=rig.baseline_m, units=rig.units,
        plane=RansacParams(min_row_gradient_px=prior),
    )


def detect_curb(disparity, *, params: CurbParams | None = None, image=None, rng=None) -> CurbResult:
    """Curb and negative-obstacle edges; free path up to the first edge of each column.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map, at least 3 x 3. Negative and non-finite values count
        as invalid.
    params : CurbParams, optional
        Settings; the defaults when omitted.
    image : (H, W) or (H, W, 3) ndarray, optional
        The left image (uint8, uint16 or float in [0, 1]); its saturated
        pixels are no edge. Without it the saturation test is skipped.
    rng : None, int or numpy.random.Generator
        Source of the plane fit's draws; None = ``params.plane.seed``.

    Returns
    -------
    CurbResult
        ``certainty = max(0, 1 - |r| / (2 near_ground_px))`` on valid pixels
        below the plane's horizon, in the roi and not blocked, 0 elsewhere
        (``r`` the unfiltered departure); ``free = certainty >= 0.5``, i.e.
        ``|r| <= near_ground_px`` and not beyond an edge. Without a ground
        plane a FreepathWarning is issued, nothing is free and there is no
        edge.

    Notes
    -----
    With the ground plane ``g = a col + b row + c`` fitted by RANSAC on the
    raw disparity and ``r = d - g``, the filtered departure is ``f = med_k(r)``
    over the valid pixels of the ``k x k`` window (:func:`median_filter`).
    The paper filters ``d`` itself; on the plane both agree, and filtering
    ``r`` lets the median run on 8-bit codes at 1/16 px. With
    `paper_resolution` a map of more than 240 rows is first reduced to 240
    rows (the paper's maps were 240 x 320), bilinear over its valid
    pixels, ``k`` is the paper's 21, and ``f``, its gradient (per pixel of
    the full map) and tests 1 and 2 are computed there and spread back over
    each reduced pixel's block (nearest neighbour). A pixel is an edge when

    1. ``|grad f| >= edge_threshold |(a, b)|`` (3 x 3 Sobel) and none of its
       8 neighbours is invalid or outside the map (at both sizes when
       reduced);
    2. ``|f| <= near_ground_px``;
    3. ``g >= min_disparity_px``;
    4. its grey level is below ``saturation_level`` (with an image).

    The paper takes the gradient of the filtered disparity, whose ground
    value is the plane's own ``|(a, b)|``; the departure's gradient is 0
    there, so one relative threshold serves every rig. ``blocked`` is the
    running maximum of `edges` from the bottom row up each column: every
    row at or above the column's lowest edge.

    References
    ----------
    J. Coughlan, H. Shen, "Terrain Analysis for Blind Wheelchair Users:
    Computer Vision Algorithms for Finding Curbs and Other Negative
    Obstacles", section 3.3.
    """
    params = _DEFAULT_PARAMS if params is None else params
    if not isinstance(params, CurbParams):
        raise InvalidParameterError("params", "a CurbParams or None", type(params).__name__)
    disp = as_disparity(disparity, min_shape=(3, 3))
    grey = None
    if image is not None:
        grey = as_image(image)
        check_same_shape(disp, grey, names=("disparity", "image"))
    # The fit's own input check would convert the map a second time.
    fit = _fit_plane(disp, params.plane, np.random.default_rng(params.plane.seed if rng is None else rng), None)
    small_shape = params.filter_shape(disp.shape)
    window = params.window_px(small_shape[0])
    if not fit.found:
        return _no_plane(disp, fit, params, window, small_shape)
    a, b, c = fit.plane
    shape = disp.shape
    # One block for the maps returned (huge pages: far fewer page faults), one for the work maps.
    departure, filtered, gradient, certainty, edges, blocked, free = _carve([(shape, np.float32)] * 4 + [(shape, bool)] * 3)
    ground, valid, below = _carve([(shape, np.float32), (shape, bool), (shape, bool)])
    ground_row = np.float32(b) * np.arange(shape[0], dtype=np.float32)[:, None] + np.float32(c)
    np.add(ground_row, np.float32(a) * np.arange(shape[1], dtype=np.float32)[None, :], out=ground)
    np.subtract(disp, ground, out=departure)
    np.isfinite(departure, out=valid)
    strong = _filtered_maps(departure, valid, small_shape, window, math.hypot(a, b), params, out=(filtered, gradient))
    np.logical_and(strong, _pixel_tests(valid, ground, grey, params), out=edges)
    _beyond_lowest(edges, out=blocked)
    np.greater(ground, np.float32(0.0), out=below)
    _certainty(departure, below, blocked, params, out=certainty)
    return CurbResult(
        certainty=certainty,
        free=np.greater_equal(certainty, np.float32(0.5), out=free),
        roi=roi_mask(disp.shape, params.roi),
        edges=edges,
        blocked=blocked,
        gradient=gradient,
        departure=departure,
        filtered_departure=filtered,
        plane=fit,
        window_px=window,
        filter_shape=small_shape,
    )


def median_filter(values, *, window_px: int, quantum_px: float = 1.0 / 16.0) -> np.ndarray:
    """Median of the valid pixels of each ``window_px x window_px`` window, at `quantum_px` resolution.

    Parameters
    ----------
    values : (H, W) float ndarray, pixels; NaN = invalid
        Values to filter, of either sign (the detector passes the departure
        from the ground plane). Non-finite values count as invalid.
    window_px : int
        Odd window side, 1 to 255.
    quantum_px : float
        Resolution: values are rounded to multiples of it and clipped to
        +-126 quanta.

    Returns
    -------
    (H, W) float32 ndarray, pixels; NaN where the input is invalid
        The lower median (the ``floor((n - 1) / 2)``-th of the ``n`` sorted
        valid values) of the quantised values of each window, windows cut
        at the map's border. Exact for the quantised values: the error
        against the median of the unquantised values is at most
        ``quantum_px / 2`` within the range.

    Notes
    -----
    The values become 8-bit codes 2..254 and ``cv2.medianBlur`` runs on
    the map padded by half a window, the invalid pixels and the pad filled
    with 0 and 255. With ``n0`` zeros and ``n255`` 255s in a window of
    ``n`` valid values the run returns the valid value of rank ``(n - 1 +
    n255 - n0) / 2``: the lower median where the excess ``n255 - n0`` is 0
    or -1, which one box filter counts for every window. A second run with
    the fills swapped, on the boxes holding pixels of excess +1, is exact
    there; the windows of larger excess are sorted. The fills alternate
    along each row around invalid pixels; a map without any has only its
    pad filled, with periodic patterns that leave just the corners' windows
    to the second run.
    """
    check_int("window_px", window_px, 1, 255)
    if window_px % 2 == 0:
        raise InvalidParameterError("window_px", "an odd integer", window_px)
    check_range("quantum_px", quantum_px, 0.0, math.inf, low_open=True, high_open=True)
    array = check_disparity(values, name="values").astype(np.float32, copy=True)
    array[~np.isfinite(array)] = np.nan
    return _median_nan(array, window_px, quantum_px)


# ----------------------------------------------------------------- internals

_MAX_CODE = 126  # codes 128 +- 126 hold values, 0 and 255 are the fills


def _median_nan(values: np.ndarray, window: int, quantum: float) -> np.ndarray:
    """NaN-aware lower median of `values` (float32, NaN = invalid) at `quantum` resolution."""
    valid = np.isfinite(values)
    codes = _codes(values, valid, quantum)
    if window == 1:
        return _decode(codes, valid, quantum)
    pad = window // 2
    first, second = _filled(codes, valid, pad)
    low = cv2.medianBlur(first, window)[pad:-pad, pad:-pad]
    excess = _excess_high_fills(first, window)[pad:-pad, pad:-pad]
    # The first run is exact where a window holds as many 255 fills as 0 fills, or one fewer.
    unsure = valid & ((excess > 0.5) | (excess < -1.5))
    if unsure.any():
        # The swapped fills are exact where the excess is 0 or 1: run them where needed.
        for rows, cols in _boxes(unsure, pad):
            high = cv2.medianBlur(second[rows.start : rows.stop + 2 * pad, cols.start : cols.stop + 2 * pad], window)
            np.copyto(low[rows, cols], high[pad:-pad, pad:-pad], where=excess[rows, cols] > 0.5)
        unsure &= np.abs(excess) > 1.5
    if unsure.any():
        sentinel = np.full(first.shape, 255, dtype=np.uint8)  # above every value code
        np.copyto(sentinel[pad:-pad, pad:-pad], codes, where=valid)
        low[unsure] = _exact_medians(sentinel, np.nonzero(unsure), window)
    return _decode(low, valid, quantum)


def _boxes(unsure: np.ndarray, pad: int) -> list[tuple[slice, slice]]:
    """Boxes (row, col slices of the map) covering the unsure pixels: corners, border bands, the inside.

    On a map without invalid pixels only the corners' windows are unsure
    (:func:`_filled_border`), so the second run covers them alone.
    """
    n_rows, n_cols = unsure.shape
    if n_rows <= 3 * pad or n_cols <= 3 * pad:
        return [(slice(0, n_rows), slice(0, n_cols))]
    first, inner_rows, last_rows = slice(0, pad), slice(pad, n_rows - pad), slice(n_rows - pad, n_rows)
    left, inner_cols, right = slice(0, pad), slice(pad, n_cols - pad), slice(n_cols - pad, n_cols)
    boxes = [(r, c) for r in (first, last_rows) for c in (left, right)]
    boxes += [(first, inner_cols), (last_rows, inner_cols), (inner_rows, left), (inner_rows, right)]
    rows, cols = np.nonzero(unsure[inner_rows, inner_cols])
    if len(rows):
        boxes.append((slice(pad + rows.min(), pad + rows.max() + 1), slice(pad + cols.min(), pad + cols.max() + 1)))
    return [box for box in boxes if unsure[box].any()]


_FILL_SIGN = np.zeros((1, 256), dtype=np.float32)
_FILL_SIGN[0, 0], _FILL_SIGN[0, 255] = -1.0, 1.0


def _excess_high_fills(filled: np.ndarray, window: int) -> np.ndarray:
    """Per window of the padded map, number of 255 fills minus number of 0 fills (exact small integers)."""
    sign = cv2.LUT(filled, _FILL_SIGN)
    return cv2.boxFilter(sign, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)


def _decode(codes: np.ndarray, valid: np.ndarray, quantum: float) -> np.ndarray:
    out = (codes.astype(np.float32) - np.float32(128)) * np.float32(quantum)
    out[~valid] = np.nan
    return out


def _codes(values: np.ndarray, valid: np.ndarray, quantum: float) -> np.ndarray:
    """uint8 codes ``128 + round(v / quantum)`` clipped to 2..254; 128 at invalid pixels."""
    scaled = np.where(valid, values, np.float32(0.0)) * np.float32(1.0 / quantum)
    np.clip(np.rint(scaled, out=scaled), -_MAX_CODE, _MAX_CODE, out=scaled)
    scaled += np.float32(128)
    return scaled.astype(np.uint8)


def _filled(codes: np.ndarray, valid: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """The codes padded by `pad`, invalid pixels and pad filled with 0/255 and, in the second, 255/0.

    The fills alternate along each row over its invalid pixels (and start
    alternately from row to row), so that a window's run of invalid pixels
    in any row splits between them within one: the fewer pixels where the
    two median runs disagree.
    """
    if valid.all():
        return _filled_border(codes, pad)
    invalid = np.ones((codes.shape[0] + 2 * pad, codes.shape[1] + 2 * pad), dtype=bool)
    invalid[pad:-pad, pad:-pad] = ~valid
    order = np.cumsum(invalid, axis=1, dtype=np.int32)
    order += np.arange(invalid.shape[0], dtype=np.int32)[:, None]
    first = ((order & 1) * 255).astype(np.uint8)
    second = 255 - first
    np.copyto(first[pad:-pad, pad:-pad], codes, where=valid)
    np.copyto(second[pad:-pad, pad:-pad], codes, where=valid)
    return first, second


def _filled_border(codes: np.ndarray, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_filled` for a map without invalid pixels: only the pad is filled, so that one run is exact.

    The pad's row (column) at distance ``i`` from the map repeats along it
    a pattern of period ``w = 2 pad + 1`` holding one more 0 than 255 for
    odd ``i`` and one more 255 for even ``i``. A window beyond one side of
    the map then holds, per row (column) of the pad it covers, a whole
    period, which sum to one 0 more or to as many: the first run is exact
    there, and only the corners are left to the second.
    """
    window = 2 * pad + 1
    n_rows, n_cols = codes.shape[0] + 2 * pad, codes.shape[1] + 2 * pad
    first = np.empty((n_rows, n_cols), dtype=np.uint8)
    first[pad:-pad, pad:-pad] = codes
    distance = np.arange(pad, 0, -1)  # pad rows (columns) before the map, outwards last
    majority = np.where(distance % 2 == 1, 0, 255)[:, None]  # 0 fills at odd distances
    along_cols = np.where(np.arange(n_cols) % window % 2 == 0, majority, 255 - majority).astype(np.uint8)
    along_rows = np.where(np.arange(n_rows) % window % 2 == 0, majority, 255 - majority).astype(np.uint8)
    first[:pad] = along_cols
    first[n_rows - pad :] = along_cols[::-1]
    first[pad:-pad, :pad] = along_rows[:, pad:-pad].T
    first[pad:-pad, n_cols - pad :] = along_rows[::-1, pad:-pad].T
    second = first.copy()
    for band in (second[:pad], second[n_rows - pad :], second[pad:-pad, :pad], second[pad:-pad, n_cols - pad :]):
        np.subtract(np.uint8(255), band, out=band)
    return first, second


_EXACT_BLOCK = 2048  # windows sorted at once in the exact fallback


def _exact_medians(sentinel: np.ndarray, where: tuple[np.ndarray, np.ndarray], window: int) -> np.ndarray:
    """Lower medians of the codes below 255 in the windows centred at `where` (map coordinates)."""
    view = np.lib.stride_tricks.sliding_window_view(sentinel, (window, window))
    rows, cols = where
    out = np.empty(len(rows), dtype=np.uint8)
    for start in range(0, len(rows), _EXACT_BLOCK):  # blocks of windows, not pixels
        stop = start + _EXACT_BLOCK
        windows = view[rows[start:stop], cols[start:stop]].reshape(-1, window * window)
        block = np.sort(windows, axis=1, kind="stable")  # a radix sort for 8-bit codes
        count = np.count_nonzero(block < 255, axis=1)
        rank = np.maximum(count - 1, 0) // 2
        out[start:stop] = np.where(count > 0, block[np.arange(len(block)), rank], 128)
    return out


def _filtered_maps(departure, valid, small_shape, window: int, ground_gradient: float, params: CurbParams, *, out) -> np.ndarray:
    """Tests 1 and 2 on the filtered departure, at full size; the filtered map and its gradient into `out`.

    With a reduced `small_shape` all three are computed there and spread
    back over the blocks.
    """
    quantum = params.median_quantum_px
    filtered_out, gradient_out = out
    if small_shape == departure.shape:
        filtered = _median_nan(departure, window, quantum)
        gradient = _gradient(filtered, 1.0, 1.0)
        np.copyto(filtered_out, filtered)
        np.copyto(gradient_out, gradient)
        return _filtered_tests(filtered, gradient, ground_gradient, params)
    n_rows, n_cols = departure.shape
    small = _reduce(departure, valid, small_shape)
    filtered = _median_nan(small, window, quantum)
    gradient = _gradient(filtered, n_rows / small_shape[0], n_cols / small_shape[1])
    strong = _filtered_tests(filtered, gradient, ground_gradient, params)
    _spread(filtered, valid, out=filtered_out)
    _spread(gradient, valid, out=gradient_out)
    return _spread(strong.view(np.uint8), valid).view(bool)


def _reduce(values: np.ndarray, valid: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """`values` resampled to `shape`, bilinear over the valid pixels only; NaN where none is valid.

    Each reduced pixel is the weighted mean of the (up to) 2 x 2 valid
    pixels around its centre: at a factor of 2 the mean of its block.
    (``cv2.INTER_AREA`` averages whole blocks but is 7 times slower at
    non-integer factors.)
    """
    size = (shape[1], shape[0])
    if valid.all():
        return cv2.resize(values, size, interpolation=cv2.INTER_LINEAR)
    total = cv2.resize(np.where(valid, values, np.float32(0.0)), size, interpolation=cv2.INTER_LINEAR)
    weight = cv2.resize(valid.view(np.uint8).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    return np.divide(total, weight, out=np.full(shape, np.nan, dtype=np.float32), where=weight > 0)


def _spread(small: np.ndarray, valid: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """`small` spread back over its blocks of the full map (nearest), into `out` when given.

    A float map gets NaN where `valid` is False.
    """
    n_rows, n_cols = valid.shape
    full = cv2.resize(small, (n_cols, n_rows), dst=out, interpolation=cv2.INTER_NEAREST_EXACT)
    if full.dtype == np.float32 and not valid.all():
        full[~valid] = np.nan
    return full


def _gradient(filtered: np.ndarray, row_scale: float, col_scale: float) -> np.ndarray:
    """Gradient magnitude of the filtered departure by 3 x 3 Sobel (NaN where invalid).

    In px per pixel of the full map: one pixel of `filtered` spans
    `row_scale` rows and `col_scale` columns of it.
    """
    zeroed = np.nan_to_num(filtered, nan=0.0)
    grad_col = cv2.Sobel(zeroed, cv2.CV_32F, 1, 0, ksize=3, scale=0.125 / col_scale, borderType=cv2.BORDER_REPLICATE)
    grad_row = cv2.Sobel(zeroed, cv2.CV_32F, 0, 1, ksize=3, scale=0.125 / row_scale, borderType=cv2.BORDER_REPLICATE)
    magnitude = cv2.magnitude(grad_col, grad_row)
    magnitude[np.isnan(filtered)] = np.nan
    return magnitude


def _inner(valid: np.ndarray) -> np.ndarray:
    """3 x 3 erosion of `valid`, the outside counting as invalid: no neighbour without disparity."""
    return cv2.erode(valid.view(np.uint8), _CROSS_3X3, borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)


_CROSS_3X3 = np.ones((3, 3), np.uint8)


def _filtered_tests(filtered, gradient, ground_gradient: float, params: CurbParams) -> np.ndarray:
    """Tests 1 and 2 on the filtered map: strong, no invalid neighbour there, near the ground."""
    edges = _inner(np.isfinite(filtered))
    edges &= gradient >= params.edge_threshold * ground_gradient
    edges &= np.abs(filtered) <= params.near_ground_px
    return edges


def _pixel_tests(valid, ground, grey, params: CurbParams) -> np.ndarray:
    """Tests on the full map: no invalid neighbour, near the camera, not saturated."""
    edges = _inner(valid)
    edges &= ground >= params.min_disparity_px
    if grey is not None:
        edges &= grey < params.saturation_level
    return edges


def _beyond_lowest(edges: np.ndarray, *, out: np.ndarray) -> np.ndarray:
    """Rows at or above each column's lowest edge (the running maximum of `edges` from the bottom up), into `out`."""
    n_rows = edges.shape[0]
    lowest = np.where(edges.any(axis=0), n_rows - 1 - np.argmax(edges[::-1], axis=0), -1)
    return np.less_equal(np.arange(n_rows)[:, None], lowest[None, :], out=out)


def _certainty(departure, below, blocked, params: CurbParams, *, out: np.ndarray) -> np.ndarray:
    """``max(0, 1 - |r| / 2 tol)`` where valid, `below` the horizon, in the roi and not blocked, into `out`.

    `below` is overwritten.
    """
    certainty = np.abs(departure, out=out)
    certainty *= np.float32(-0.5 / params.near_ground_px)
    certainty += np.float32(1.0)
    np.fmax(certainty, np.float32(0.0), out=certainty)  # fmax: NaN (invalid) becomes 0
    np.greater(below, blocked, out=below)  # below and not blocked
    certainty *= below
    certainty[: first_roi_row(departure.shape[0], params.roi)] = 0.0
    return certainty


def _no_plane(disp: np.ndarray, fit: PlaneFit, params: CurbParams, window: int, small_shape: tuple[int, int]) -> CurbResult:
    """Nothing free, no edge; the fit has already warned."""
    shape = disp.shape
    nan_map = np.full(shape, np.nan, dtype=np.float32)
    zeros = np.zeros(shape, dtype=bool)
    return CurbResult(
        certainty=np.zeros(shape, dtype=np.float32),
        free=zeros,
        roi=roi_mask(shape, params.roi),
        edges=zeros.copy(),
        blocked=zeros.copy(),
        gradient=nan_map,
        departure=nan_map.copy(),
        filtered_departure=nan_map.copy(),
        plane=fit,
        window_px=window,
        filter_shape=small_shape,
    )


_DEFAULT_PARAMS = CurbParams()

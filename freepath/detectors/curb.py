"""Curbs and negative obstacles from a median-filtered disparity map (Coughlan & Shen).

The disparity map is median filtered with a large window, which removes the
matcher's spikes but keeps step-like discontinuities; edges are where the
filtered map departs steeply from the robust ground plane; four tests keep
the edges that matter to someone on the ground: strong, not next to a pixel
without disparity, near the ground plane, near the camera, and not on
saturated intensity. As a detector, the ground beyond the first such edge
seen from the camera (from the bottom row up) is not free.

Two additions to the paper make a setting mean the same at any image size,
disparity range and rig (docs/methods/curb.md): the matcher's sub-pixel bias
(*pixel locking*, a sawtooth of the disparity's fractional part whose jumps
the median keeps, as it keeps every step) is measured on the ground plane's
inliers and subtracted first; and the near-ground tolerance and the median's
resolution are disparities the fitted ground gains over a number of paper
rows, not pixels.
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
    below are our choices. Disparities are given as *ground rows*: the
    disparity ``u = |(a, b)| H / 240`` px that the fitted ground plane
    ``g = a col + b row + c`` gains over one paper row (a row of a 240-row
    map), so that a setting means the same on a map of any size, from a
    matcher of any range, on any rig (the disparity of the ground ``n``
    paper rows lower in the image).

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
    median_quantum_paper_rows : float
        Resolution at which the departure from the ground plane is median
        filtered, ground rows (0.25: 0.018 px at 240 rows on the synthetic
        rig, 0.13 px on KITTI). The median runs on 8-bit codes, so the
        departures it can tell apart span +-125 quanta (+-31 ground rows);
        the quantum is coarsened where the near-ground tolerance needs more.
        Relative to the ground, a step of one quantum is a quarter of the
        ground's own gradient at most, whatever the rig's gradient: a fixed
        pixel quantum (1/16 px) is half the edge threshold on a 240-row map
        of the synthetic rig and above it on a rig of a flatter ground.
    edge_threshold : float
        Edge strength test: the gradient magnitude of the filtered departure
        must be at least this fraction of the ground plane's gradient
        ``|(a, b)|`` (0.5). A vertical face such as a curb's riser keeps the
        disparity of its distance, so its departure grows at the ground's
        own rate ``|(a, b)|`` (ratio 1); a drop-off is a jump (ratio >> 1);
        flat ground gives 0.
    near_ground_paper_rows : float
        Near-ground test: ``|filtered departure| <= near_ground_paper_rows u``
        (8 ground rows: 0.6 px at 240 rows and 1.2 px at 480 on the
        synthetic rig, 4.0 px on KITTI). A level surface ``S`` above the
        ground seen ``n`` paper rows below the horizon departs by ``n S /
        (h - S)`` ground rows (``h`` the camera height): 8 is ``S = h / 16``
        at 120 paper rows below the horizon (the bottom row of a level
        camera), ``h / 8`` at 56, below the paper's 10 to 15 cm curbs near
        the camera (section 3.2). The free test uses it on the unfiltered
        departure.
    near_ground_px : float or None
        The near-ground tolerance in pixels instead, > 0 (None: from
        `near_ground_paper_rows`; a number means a different thing at
        another image size or on another rig).
    min_disparity_px : float
        Near-camera test: the ground's disparity at the pixel is at least
        this (10 px: 6.3 m on the synthetic rig; see :meth:`for_rig`).
    saturation_level : int
        With an image, pixels of this grey level or brighter are no edge
        (255, an 8-bit camera's saturation).
    pixel_locking : bool
        Subtract the matcher's sub-pixel bias, measured per frame on the
        ground plane's inliers as a function of the disparity's fractional
        part, before the median (True). False filters the disparity as
        measured, as the paper does.
    pixel_locking_bins : int
        Classes of the fractional part the bias is measured in, 1 to 256
        (16: one per value of a matcher with a 1/16 px step, such as SGBM).
    plane : RansacParams
        Settings of the robust ground plane fit (:func:`freepath.detectors.ransac.fit_ground_plane`).
    roi : RegionOfInterest
        Rows classified (the whole image).
    units : PaperUnits
        Gives the paper's 240 reference rows for the window and the ground rows.
    """

    window_paper_px: int = 21
    paper_resolution: bool = True
    median_quantum_paper_rows: float = 0.25
    edge_threshold: float = 0.5
    near_ground_paper_rows: float = 8.0
    near_ground_px: float | None = None
    min_disparity_px: float = 10.0
    saturation_level: int = 255
    pixel_locking: bool = True
    pixel_locking_bins: int = 16
    plane: RansacParams = field(default_factory=RansacParams)
    roi: RegionOfInterest = RegionOfInterest.WHOLE_IMAGE
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        check_int("window_paper_px", self.window_paper_px, 1, 1001)
        for name in ("paper_resolution", "pixel_locking"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidParameterError(name, "True or False", getattr(self, name))
        for name in ("median_quantum_paper_rows", "edge_threshold", "near_ground_paper_rows"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)
        if self.near_ground_px is not None:
            check_range("near_ground_px", self.near_ground_px, 0.0, math.inf, low_open=True, high_open=True)
        check_range("min_disparity_px", self.min_disparity_px, 0.0, math.inf, high_open=True)
        check_int("saturation_level", self.saturation_level, 1, 255)
        check_int("pixel_locking_bins", self.pixel_locking_bins, 1, 256)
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

    def ground_row_px(self, n_rows: int, ground_gradient_px: float) -> float:
        """One ground row on a map of `n_rows` rows, px: ``u = |(a, b)| n_rows / 240``."""
        return ground_gradient_px * self.units.scale(n_rows)

    def near_ground_for(self, n_rows: int, ground_gradient_px: float) -> float:
        """Near-ground tolerance, px, on a map of `n_rows` rows whose ground has the gradient ``|(a, b)|``."""
        if self.near_ground_px is not None:
            return float(self.near_ground_px)
        return self.near_ground_paper_rows * self.ground_row_px(n_rows, ground_gradient_px)

    def quantum_for(self, n_rows: int, ground_gradient_px: float) -> float:
        """The median's resolution, px: `median_quantum_paper_rows` ground rows, coarser if the tolerance needs it."""
        quantum = self.median_quantum_paper_rows * self.ground_row_px(n_rows, ground_gradient_px)
        return max(quantum, self.near_ground_for(n_rows, ground_gradient_px) / (_MAX_CODE - 1))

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
        Measured disparity, less its sub-pixel bias (`pixel_locking`),
        minus the ground plane's.
    filtered_departure : (H, W) float32 ndarray, pixels; NaN = invalid
        The median-filtered departure, at `median_quantum_px` resolution
        (that of the reduced map's block with `paper_resolution`).
    plane : PlaneFit
        The robust ground plane.
    window_px : int
        Side of the median window used, in pixels of the map filtered.
    filter_shape : (int, int)
        (rows, cols) of the map filtered: the disparity map's, or the
        reduced one's (:meth:`CurbParams.filter_shape`).
    near_ground_px : float
        The near-ground tolerance used, px (:meth:`CurbParams.near_ground_for`;
        NaN without a plane).
    median_quantum_px : float
        The median's resolution used, px (:meth:`CurbParams.quantum_for`;
        NaN without a plane).
    pixel_locking : (pixel_locking_bins,) float32 ndarray, pixels
        The sub-pixel bias subtracted, per class ``k`` of the fractional
        part ``[k, k + 1) / pixel_locking_bins`` of the disparity (zeros when
        off, without a plane, or for a class of too few inliers).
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
    near_ground_px: float
    median_quantum_px: float
    pixel_locking: np.ndarray

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The curb and drop-off edges as classes (``edges``), over the rectified left image."""
        return (
            Product("edges", ProductKind.SEGMENTATION, self.edges.view(np.uint8), label="curb: edges over the left image",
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
        ``certainty = max(0, 1 - |r| / (2 t))`` on valid pixels below the
        plane's horizon, in the roi and not blocked, 0 elsewhere (``r`` the
        unfiltered departure, ``t`` the near-ground tolerance in px);
        ``free = certainty >= 0.5``, i.e. ``|r| <= t`` and not beyond an
        edge. Without a ground plane a FreepathWarning is issued, nothing is
        free and there is no edge.

    Notes
    -----
    The ground plane ``g = a col + b row + c`` is fitted by RANSAC on the
    raw disparity ``d``. A matcher that interpolates its integer-disparity
    costs is biased towards whole pixels (pixel locking): its error is a
    sawtooth of the fractional part of ``d`` with jumps of about 0.3 px
    (SGBM), a step every time the ground's disparity passes a half pixel,
    which the median keeps as it keeps every step. With `pixel_locking` the
    bias ``e_k`` of each class ``k = floor(frac(d) n)`` of the fractional
    part (``n = pixel_locking_bins``) is the median, over the plane's
    inliers of that class, of ``d - g`` less its mean over a square of one
    period ``P = 1 / |(a, b)|`` px (where the ground gains 1 px, so that the
    plane's own misfit and the terrain drop out); 0 for a class of fewer
    than 10 inliers, clipped to +-0.5 px. Then ``r = d - e_k - g``; else
    ``r = d - g``.

    The filtered departure is ``f = med_k(r)`` over the valid pixels of the
    ``k x k`` window (:func:`median_filter`) at a resolution of
    `median_quantum_paper_rows` ground rows. The paper filters ``d``
    itself; on the plane both agree, and filtering ``r`` lets the median
    run on 8-bit codes. With `paper_resolution` a map of more than 240 rows
    is first reduced to 240 rows (the paper's maps were 240 x 320),
    bilinear over its valid pixels, ``k`` is the paper's 21, and ``f``, its
    gradient (per pixel of the full map) and tests 1 and 2 are computed
    there and spread back over each reduced pixel's block (nearest
    neighbour). With the ground row ``u = |(a, b)| H / 240`` px and the
    tolerance ``t = near_ground_paper_rows u`` (or `near_ground_px`), a
    pixel is an edge when

    1. ``|grad f| >= edge_threshold |(a, b)|`` (3 x 3 Sobel) and none of its
       8 neighbours is invalid or outside the map (at both sizes when
       reduced);
    2. ``|f| <= t``;
    3. ``g >= min_disparity_px``;
    4. its grey level is below ``saturation_level`` (with an image).

    The paper takes the gradient of the filtered disparity, whose ground
    value is the plane's own ``|(a, b)|``; the departure's gradient is 0
    there, so one relative threshold serves every rig. ``blocked`` is the
    running maximum of `edges` from the bottom row up each column: every
    row at or above the column's lowest edge.

    Deviations from the paper: the pixel-locking correction; the median of
    the departure, not of the disparity; thresholds relative to the fitted
    ground (``|(a, b)|``, ground rows); the free path (the paper reports
    edges).

    References
    ----------
    J. Coughlan, H. Shen, "Terrain Analysis for Blind Wheelchair Users:
    Computer Vision Algorithms for Finding Curbs and Other Negative
    Obstacles", section 3.3. The periodic sub-pixel error of area-based
    matching: M. Shimizu, M. Okutomi, "Sub-Pixel Estimation Error
    Cancellation on Area-Based Matching", IJCV 63(3), 2005 (not among
    ../shared/papers).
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
    ground_gradient = math.hypot(a, b)
    near_ground = params.near_ground_for(shape[0], ground_gradient)
    quantum = params.quantum_for(shape[0], ground_gradient)
    # One block for the maps returned (huge pages: far fewer page faults), one for the work maps.
    departure, filtered, gradient, certainty, edges, blocked, free = _carve([(shape, np.float32)] * 4 + [(shape, bool)] * 3)
    ground, valid, below = _carve([(shape, np.float32), (shape, bool), (shape, bool)])
    ground_row = np.float32(b) * np.arange(shape[0], dtype=np.float32)[:, None] + np.float32(c)
    np.add(ground_row, np.float32(a) * np.arange(shape[1], dtype=np.float32)[None, :], out=ground)
    np.subtract(disp, ground, out=departure)
    np.isfinite(departure, out=valid)
    locking = _no_locking(params)
    if params.pixel_locking:
        locking = _locking_bias(departure, valid, disp, fit, params.pixel_locking_bins, ground_gradient)
        departure -= _bias_map(disp, valid, locking)
    strong = _filtered_maps(
        departure, valid, small_shape, window, quantum,
        edge_floor=params.edge_threshold * ground_gradient, near_ground=near_ground, out=(filtered, gradient),
    )
    np.logical_and(strong, _pixel_tests(valid, ground, grey, params), out=edges)
    _beyond_lowest(edges, out=blocked)
    np.greater(ground, np.float32(0.0), out=below)
    _certainty(departure, below, blocked, near_ground, params.roi, out=certainty)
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
        near_ground_px=near_ground,
        median_quantum_px=quantum,
        pixel_locking=locking,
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


def _filtered_maps(departure, valid, small_shape, window: int, quantum: float, *, edge_floor: float, near_ground: float,
                   out) -> np.ndarray:
    """Tests 1 and 2 on the filtered departure, at full size; the filtered map and its gradient into `out`.

    With a reduced `small_shape` all three are computed there and spread
    back over the blocks.
    """
    filtered_out, gradient_out = out
    if small_shape == departure.shape:
        filtered = _median_nan(departure, window, quantum)
        gradient = _gradient(filtered, 1.0, 1.0)
        np.copyto(filtered_out, filtered)
        np.copyto(gradient_out, gradient)
        return _filtered_tests(filtered, gradient, edge_floor, near_ground, quantum)
    n_rows, n_cols = departure.shape
    small = _reduce(departure, valid, small_shape)
    filtered = _median_nan(small, window, quantum)
    gradient = _gradient(filtered, n_rows / small_shape[0], n_cols / small_shape[1])
    strong = _filtered_tests(filtered, gradient, edge_floor, near_ground, quantum)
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


def _filtered_tests(filtered, gradient, edge_floor: float, near_ground: float, quantum: float) -> np.ndarray:
    """Tests 1 and 2 on the filtered map: strong, no invalid neighbour there, near the ground.

    A value clipped at the median's range is beyond the tolerance however
    far it was (:meth:`CurbParams.quantum_for` keeps the tolerance inside).
    """
    edges = _inner(np.isfinite(filtered))
    edges &= gradient >= edge_floor
    edges &= np.abs(filtered) <= min(near_ground, (_MAX_CODE - 0.5) * quantum)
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


def _certainty(departure, below, blocked, near_ground: float, roi: RegionOfInterest, *, out: np.ndarray) -> np.ndarray:
    """``max(0, 1 - |r| / 2 tol)`` where valid, `below` the horizon, in the roi and not blocked, into `out`.

    `below` is overwritten.
    """
    certainty = np.abs(departure, out=out)
    certainty *= np.float32(-0.5 / near_ground)
    certainty += np.float32(1.0)
    np.fmax(certainty, np.float32(0.0), out=certainty)  # fmax: NaN (invalid) becomes 0
    np.greater(below, blocked, out=below)  # below and not blocked
    certainty *= below
    certainty[: first_roi_row(departure.shape[0], roi)] = 0.0
    return certainty


_MIN_LOCKING_POINTS = 10  # inliers a class of the fractional part needs for its bias to be measured
_MAX_LOCKING_PX = 0.5  # a sub-pixel bias is less than half a pixel


def _fraction_class(values: np.ndarray, valid: np.ndarray, bins: int) -> np.ndarray:
    """Class ``floor(frac(v) bins)`` of each valid value (>= 0), uint8, 0 where invalid.

    One rule for the plane's inliers and the map, so that both fall in the same classes.
    """
    scaled = np.multiply(values, np.float32(bins), dtype=np.float32)
    np.copyto(scaled, np.float32(0.0), where=~valid)
    whole = scaled.astype(np.int32)  # truncation: the floor of a value >= 0
    if bins & (bins - 1) == 0:
        whole &= bins - 1
    else:
        whole %= bins
    return whole.astype(np.uint8)


def _locking_bias(departure: np.ndarray, valid: np.ndarray, disp: np.ndarray, fit: PlaneFit, bins: int,
                  ground_gradient: float) -> np.ndarray:
    """Per class of the fractional part, the median of ``r - mean(r)`` over the plane's inliers (the matcher's bias).

    ``mean(r)`` is the departure's mean over a square of one period ``P =
    1 / |(a, b)|`` px, the pixels over which the ground gains 1 px: it
    keeps the departure's slow part (the plane's own error, the terrain),
    and the sawtooth, periodic over ``P``, averages out of it. What is
    left follows the fractional part.
    """
    bias = np.zeros(bins, dtype=np.float32)
    points = fit.points[fit.inliers]
    if len(points) == 0:
        return bias
    rows, cols = points[:, 0].astype(np.intp), points[:, 1].astype(np.intp)
    side = 2 * max(1, min(127, round((1.0 / ground_gradient - 1) / 2))) + 1
    weight = cv2.boxFilter(valid.view(np.uint8), cv2.CV_32F, (side, side), normalize=False)
    total = cv2.boxFilter(cv2.patchNaNs(departure.copy(), 0.0), -1, (side, side), normalize=False)
    residual = departure[rows, cols] - total[rows, cols] / np.maximum(weight[rows, cols], np.float32(1.0))
    keep = np.abs(residual) < _MAX_LOCKING_PX
    residual, values = residual[keep], disp[rows[keep], cols[keep]]
    classes = _fraction_class(values, np.ones(values.shape, dtype=bool), bins)
    if len(residual) == 0:
        return bias
    order = np.lexsort((residual, classes))
    counts = np.bincount(classes, minlength=bins)
    lower = np.cumsum(counts) - counts + np.maximum(counts - 1, 0) // 2  # lower median of each class
    medians = residual[order][np.minimum(lower, len(order) - 1)]
    measured = counts >= _MIN_LOCKING_POINTS
    bias[measured] = np.clip(medians[measured], -_MAX_LOCKING_PX, _MAX_LOCKING_PX)
    return bias


def _no_locking(params: CurbParams) -> np.ndarray:
    return np.zeros(params.pixel_locking_bins, dtype=np.float32)


def _bias_map(disp: np.ndarray, valid: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """The bias of each pixel's class, float32 (that of class 0 where invalid: the departure stays NaN there)."""
    table = np.zeros((1, 256), dtype=np.float32)
    table[0, : len(bias)] = bias
    return cv2.LUT(_fraction_class(disp, valid, len(bias)), table)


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
        near_ground_px=math.nan,
        median_quantum_px=math.nan,
        pixel_locking=_no_locking(params),
    )


_DEFAULT_PARAMS = CurbParams()

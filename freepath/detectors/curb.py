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
        a fraction of the full-size median's time at 375 and 480 rows; the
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
    gradient : (H, W) float32 ndarray, px per px; NaN = invalid or not filtered
        Gradient magnitude of the filtered departure, per pixel of the
        disparity map (that of the reduced map's block with
        `paper_resolution`); NaN above the first row where the ground
        reaches `min_disparity_px`, where no edge can be and nothing is
        filtered.
    departure : (H, W) float32 ndarray, pixels; NaN = invalid
        Measured disparity, less its sub-pixel bias (`pixel_locking`),
        minus the ground plane's.
    filtered_departure : (H, W) float32 ndarray, pixels; NaN = invalid or not filtered
        The median-filtered departure, at `median_quantum_px` resolution
        (that of the reduced map's block with `paper_resolution`); NaN
        above the first row where the ground reaches `min_disparity_px`,
        like `gradient`.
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
    ``k x k`` window (:func:`median_filter`: one median run whatever the
    share of invalid pixels, the lower median in most windows and within a
    few ranks of it in the others) at a resolution of
    `median_quantum_paper_rows` ground rows. The paper filters ``d``
    itself; on the plane both agree, and filtering ``r`` lets the median
    run on 8-bit codes. With `paper_resolution` a map of more than 240 rows
    is first reduced to 240 rows (the paper's maps were 240 x 320),
    bilinear over its valid pixels, ``k`` is the paper's 21, and ``f``, its
    gradient (per pixel of the full map) and tests 1 and 2 are computed
    there and spread back over each reduced pixel's block (nearest
    neighbour). Test 3 fails in every row above the first where the
    ground reaches `min_disparity_px` in some column, so ``f`` and the
    tests are computed only from that row on (the window still reads the
    rows above it). With the ground row ``u = |(a, b)| H / 240`` px and the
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
    disp = _as_disparity(disparity)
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
    # One block for every full-size map (huge pages: far fewer page faults); certainty's is a work map until the end.
    departure, filtered, gradient, certainty, edges, blocked, free, valid = _carve(
        [(shape, np.float32)] * 4 + [(shape, bool)] * 4
    )
    _departure(disp, fit.plane, out=departure)
    locking = _no_locking(params)
    if params.pixel_locking:
        locking = _locking_bias(departure, disp, fit, params.pixel_locking_bins, ground_gradient)
        departure -= _bias_map(disp, locking)
    np.isfinite(departure, out=valid)
    all_valid = np.count_nonzero(valid) == valid.size
    # Per column, the first row where the ground reaches the near-camera test (3): no edge above; the filter
    # runs only from the first of them on.
    near_rows = _rows_reaching(fit.plane, shape, params.min_disparity_px)
    first = int(near_rows.min())
    strong = _filtered_maps(
        departure, valid, all_valid, small_shape, first, window, quantum,
        edge_floor=params.edge_threshold * ground_gradient, near_ground=near_ground, out=(filtered, gradient),
        scratch=certainty,
    )
    _pixel_tests(valid, near_rows, grey, params, first, out=edges)
    edges &= strong
    lowest = _lowest(edges, first)
    np.less_equal(_row_index(shape[0]), lowest[None, :], out=blocked)
    # Certainty from the row below the horizon (the ground above 0 px), below the lowest edge and in the roi.
    start = np.maximum(_rows_reaching(fit.plane, shape, 0.0, strict=True), lowest + 1)
    np.maximum(start, first_roi_row(shape[0], params.roi), out=start)
    _certainty(departure, start, near_ground, out=certainty)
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
        Of the ``n`` valid quantised values of each window (windows cut at
        the map's border), the one of rank ``(n - 1 + e) / 2`` in sorted
        order (clipped to 0..n - 1), ``e`` the window's excess of fills
        (Notes): the lower median (rank ``floor((n - 1) / 2)``) where ``e``
        is 0 or -1, else at most ``(|e| + 1) / 2 <= window_px // 2 + 1``
        ranks from it. On a map without invalid pixels, larger than the
        window's half, that is everywhere but in the corners' windows, and
        there within one rank. With many invalid pixels the values near the
        median of a smooth map tie: on the reduced departure of a KITTI
        frame's plain SGBM map (13 % invalid) 99.7 % of the values are the
        lower median's. Against the median of the unquantised values, add
        at most ``quantum_px / 2`` within the range.

    Notes
    -----
    The values become 8-bit codes 2..254 and one ``cv2.medianBlur`` runs on
    the map padded by half a window, the invalid pixels and the pad filled
    with 0 and 255: its cost does not depend on how many pixels are
    invalid. With ``n0`` zeros and ``n255`` 255s in a window of ``n`` valid
    values it returns the valid value of rank ``(n - 1 + e) / 2``, ``e =
    n255 - n0``, or a fill when that rank is beyond them (then replaced by
    the window's largest or smallest valid value: a dilation or an erosion,
    when there is such a window). The fills alternate along each row over
    its invalid pixels and the pad (starting alternately from row to row),
    so that each row of a window holds at most one unmatched fill: ``|e| <=
    window_px``. A map
    without invalid pixels has only its pad filled, with periodic patterns
    (:func:`_filled_border`) that make ``e`` 0 or -1 in every window but the
    corners', where it is -3 to 1.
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


def _as_disparity(disparity) -> np.ndarray:
    """:func:`as_disparity`, without its copy when the map already is float32 without negative or infinite values."""
    array = check_disparity(disparity, min_shape=(3, 3))
    if array.dtype != np.float32:
        return as_disparity(array, min_shape=(3, 3))
    # fmin and fmax skip NaN (and give NaN when all are): the smallest value and the largest.
    if np.fmin.reduce(array, axis=None) >= 0 and np.fmax.reduce(array, axis=None) < math.inf:
        return array  # read only: nothing returned is a view of it
    return as_disparity(array, min_shape=(3, 3))


def _departure(disp: np.ndarray, plane, *, out: np.ndarray) -> np.ndarray:
    """``d - (b row + c) - a col`` into `out`, float32 (NaN where `disp` is)."""
    a, b, c = plane
    np.subtract(disp, (np.float32(b) * np.arange(disp.shape[0], dtype=np.float32) + np.float32(c))[:, None], out=out)
    return np.subtract(out, np.float32(a) * np.arange(disp.shape[1], dtype=np.float32)[None, :], out=out)


def _rows_reaching(plane, shape: tuple[int, int], level: float, *, strict: bool = False) -> np.ndarray:
    """Per column, the first row where the ground ``a col + b row + c`` is at least `level` (above it when `strict`).

    (W,) integers (:func:`_row_dtype`), the number of rows where it never is. The orientation
    prior keeps ``b > 0``, so that every row below it also is.
    """
    a, b, c = (float(v) for v in plane)
    bound = (level - c - a * np.arange(shape[1])) / b
    rows = np.floor(bound) + 1 if strict else np.ceil(bound)
    return np.clip(rows, 0, shape[0]).astype(_row_dtype(shape[0]))


def _row_dtype(n_rows: int) -> type:
    return np.int16 if n_rows < 2**15 - 1 else np.int32  # int16: compares twice as fast


def _row_index(n_rows: int) -> np.ndarray:
    """(n_rows, 1) row numbers (:func:`_row_dtype`), to compare with per-column rows."""
    return np.arange(n_rows, dtype=_row_dtype(n_rows))[:, None]


def _median_nan(values: np.ndarray, window: int, quantum: float, *, first_row: int = 0) -> np.ndarray:
    """Rows from `first_row` on of the NaN-aware median of `values` (float32, NaN = invalid) at `quantum` resolution.

    The windows still read the rows above `first_row`.
    """
    valid = np.isfinite(values)
    codes = _codes(values, valid, quantum)
    if window == 1:
        return _decode(codes[first_row:], valid[first_row:], quantum)
    pad = window // 2
    # The periodic pad needs a map wider and taller than the window's half: in a narrower one a row of a window
    # reaches both sides' pads.
    if min(codes.shape) > 2 * pad and valid.all():
        filled = _filled_border(codes, pad)
    else:
        filled = _filled(codes, valid, pad)
    # Padded rows from `first_row` on hold the windows of the map's rows from `first_row` on.
    low = cv2.medianBlur(filled[first_row:], window)[pad:-pad, pad:-pad]
    _clamp_to_values(low, valid[first_row:], filled[first_row:], window)
    return _decode(low, valid[first_row:], quantum)


_FILLS_LOW = np.arange(256, dtype=np.uint8)[None, :].copy()
_FILLS_LOW[0, 255] = 0  # both fills below every value code
_FILLS_HIGH = np.arange(256, dtype=np.uint8)[None, :].copy()
_FILLS_HIGH[0, 0] = 255  # both fills above every value code


def _clamp_to_values(low: np.ndarray, valid: np.ndarray, filled: np.ndarray, window: int) -> None:
    """Where the run returned a fill at a valid pixel, the window's largest (for 255) or smallest (for 0) valid code.

    In place. A window of few valid values and a large excess asks for a
    rank beyond them: the nearest valid rank instead.
    """
    pad = window // 2
    kernel = np.ones((window, window), dtype=np.uint8)
    for fill, table, extreme in ((255, _FILLS_LOW, cv2.dilate), (0, _FILLS_HIGH, cv2.erode)):
        where = np.equal(low, fill)
        where &= valid
        if where.any():
            np.copyto(low, extreme(cv2.LUT(filled, table), kernel)[pad:-pad, pad:-pad], where=where)


def _decode(codes: np.ndarray, valid: np.ndarray, quantum: float) -> np.ndarray:
    out = (codes.astype(np.float32) - np.float32(128)) * np.float32(quantum)
    out[~valid] = np.nan
    return out


def _codes(values: np.ndarray, valid: np.ndarray, quantum: float) -> np.ndarray:
    """uint8 codes ``128 + round(v / quantum)`` clipped to 2..254; 128 at invalid pixels."""
    scaled = np.multiply(values, np.float32(1.0 / quantum), dtype=np.float32)
    cv2.patchNaNs(scaled, 0.0)
    np.clip(np.rint(scaled, out=scaled), -_MAX_CODE, _MAX_CODE, out=scaled)
    scaled += np.float32(128)
    return scaled.astype(np.uint8)


def _filled(codes: np.ndarray, valid: np.ndarray, pad: int) -> np.ndarray:
    """The codes padded by `pad`, invalid pixels and pad filled with 0 and 255.

    The fills alternate along each row over its invalid pixels and pad (and
    start alternately from row to row), so that any run of a row holds
    as many of each, or one more of either.
    """
    invalid = np.ones((codes.shape[0] + 2 * pad, codes.shape[1] + 2 * pad), dtype=bool)
    invalid[pad:-pad, pad:-pad] = ~valid
    order = np.cumsum(invalid, axis=1, dtype=np.int32)
    order += np.arange(invalid.shape[0], dtype=np.int32)[:, None]
    order &= 1
    filled = order.astype(np.uint8)
    filled *= 255
    np.copyto(filled[pad:-pad, pad:-pad], codes, where=valid)
    return filled


def _filled_border(codes: np.ndarray, pad: int) -> np.ndarray:
    """:func:`_filled` for a map without invalid pixels, larger than `pad`: only the pad is filled.

    The pad's row (column) at distance ``i`` from the map repeats along it
    a pattern of period ``w = 2 pad + 1`` holding one more 0 than 255 for
    odd ``i`` and one more 255 for even ``i``. A window beyond one side of
    the map then holds, per row (column) of the pad it covers, a whole
    period, which sum to one 0 more or to as many: the run is exact there.
    In the corners' windows the excess is -3 to 1.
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
    return first


def _filtered_maps(departure, valid, all_valid: bool, small_shape, first: int, window: int, quantum: float, *,
                   edge_floor: float, near_ground: float, out, scratch) -> np.ndarray:
    """Tests 1 and 2 on the filtered departure, at full size; the filtered map and its gradient into `out`.

    Only the full map's rows from `first` on are filtered and tested
    (with a reduced `small_shape`: the reduced rows that cover them, then
    spread back over their blocks); above them both maps are NaN and
    nothing passes. `scratch` is a full-size float32 work map.
    """
    filtered_out, gradient_out = out
    n_rows, n_cols = departure.shape
    strong = np.zeros(departure.shape, dtype=bool)
    filtered_out[:first] = np.nan
    gradient_out[:first] = np.nan
    if first >= n_rows:
        return strong
    reduced = small_shape != departure.shape
    small = _reduce(departure, valid, all_valid, small_shape, scratch) if reduced else departure
    source = _source_rows(first, n_rows, small_shape[0])  # the reduced row of each full row from `first` on
    top = int(source[0])
    start = max(0, top - 1)  # one row more for the 3 x 3 tests
    filtered = _median_nan(small, window, quantum, first_row=start)
    gradient = _gradient(filtered, n_rows / small_shape[0], n_cols / small_shape[1])
    passed = _filtered_tests(filtered, gradient, edge_floor, near_ground, quantum)
    if not reduced:
        np.copyto(filtered_out[first:], filtered[first - start :])
        np.copyto(gradient_out[first:], gradient[first - start :])
        np.copyto(strong[first:], passed[first - start :])
        return strong
    _spread(filtered, source - start, out=filtered_out[first:])
    _spread(gradient, source - start, out=gradient_out[first:])
    _spread(passed.view(np.uint8), source - start, out=strong[first:].view(np.uint8))
    if not all_valid:  # NaN where the full map is invalid: adding 0 or NaN
        zero_or_nan = np.multiply(departure[first:], np.float32(0.0), out=scratch[first:])
        filtered_out[first:] += zero_or_nan
        gradient_out[first:] += zero_or_nan
    return strong


def _source_rows(first: int, n_rows: int, n_small: int) -> np.ndarray:
    """The reduced row (of `n_small`) spread over each full row from `first` on (``cv2.INTER_NEAREST_EXACT``'s)."""
    index = np.arange(n_small, dtype=np.float32)[:, None]
    return cv2.resize(index, (1, n_rows), interpolation=cv2.INTER_NEAREST_EXACT)[first:, 0].astype(np.intp)


def _reduce(values: np.ndarray, valid: np.ndarray, all_valid: bool, shape: tuple[int, int], scratch) -> np.ndarray:
    """`values` resampled to `shape`, bilinear over the valid pixels only; NaN where none is valid.

    Each reduced pixel is the weighted mean of the (up to) 2 x 2 valid
    pixels around its centre: at a factor of 2 the mean of its block.
    (``cv2.INTER_AREA`` averages whole blocks but is 7 times slower at
    non-integer factors.) `scratch` is a float32 work map of `values`' shape.
    """
    size = (shape[1], shape[0])
    if all_valid:
        return cv2.resize(values, size, interpolation=cv2.INTER_LINEAR)
    np.copyto(scratch, values)
    total = cv2.resize(cv2.patchNaNs(scratch, 0.0), size, interpolation=cv2.INTER_LINEAR)
    np.copyto(scratch, valid)
    weight = cv2.resize(scratch, size, interpolation=cv2.INTER_LINEAR)
    return np.divide(total, weight, out=np.full(shape, np.nan, dtype=np.float32), where=weight > 0)


def _spread(small: np.ndarray, rows: np.ndarray, *, out: np.ndarray) -> np.ndarray:
    """The `rows` of `small` spread over `out`'s rows, the columns in proportion (nearest): its blocks, into `out`."""
    lo = int(rows[0])
    wide = cv2.resize(small[lo : int(rows[-1]) + 1], (out.shape[1], int(rows[-1]) + 1 - lo),
                      interpolation=cv2.INTER_NEAREST_EXACT)  # columns only
    return np.take(wide, rows - lo, axis=0, out=out)


def _gradient(filtered: np.ndarray, row_scale: float, col_scale: float) -> np.ndarray:
    """Gradient magnitude of the filtered departure by 3 x 3 Sobel (NaN where invalid).

    In px per pixel of the full map: one pixel of `filtered` spans
    `row_scale` rows and `col_scale` columns of it.
    """
    zeroed = cv2.patchNaNs(filtered.copy(), 0.0)
    grad_col = cv2.Sobel(zeroed, cv2.CV_32F, 1, 0, ksize=3, scale=0.125 / col_scale, borderType=cv2.BORDER_REPLICATE)
    grad_row = cv2.Sobel(zeroed, cv2.CV_32F, 0, 1, ksize=3, scale=0.125 / row_scale, borderType=cv2.BORDER_REPLICATE)
    magnitude = cv2.magnitude(grad_col, grad_row)
    magnitude += filtered * np.float32(0.0)  # NaN where invalid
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


def _pixel_tests(valid, near_rows, grey, params: CurbParams, first: int, *, out: np.ndarray) -> np.ndarray:
    """Tests on the full map, into `out`: no invalid neighbour, near the camera, not saturated.

    Near the camera: from the column's row `near_rows` on, all of them from `first` on (False above).
    """
    out[:first] = False
    band = out[first:]
    np.greater_equal(_row_index(out.shape[0])[first:], near_rows[None, :], out=band)
    above = max(0, first - 1)  # the row above the band is a neighbour, not the outside
    band &= _inner(valid[above:])[first - above :]
    if grey is not None:
        band &= grey[first:] < params.saturation_level
    return out


def _lowest(edges: np.ndarray, first: int) -> np.ndarray:
    """(W,) row of each column's lowest edge (:func:`_row_dtype`), -1 for none; `edges` has none above row `first`."""
    band = edges[first:]
    dtype = _row_dtype(edges.shape[0])
    if not band.size:
        return np.full(edges.shape[1], -1, dtype=dtype)
    # The largest (row + 1) of an edge, 0 for none: one product and one reduction, both along contiguous rows.
    numbered = np.multiply(band, np.arange(first + 1, edges.shape[0] + 1, dtype=dtype)[:, None])
    return numbered.max(axis=0) - dtype(1)


def _certainty(departure, start: np.ndarray, near_ground: float, *, out: np.ndarray) -> np.ndarray:
    """``max(0, 1 - |r| / 2 tol)`` where valid and from each column's row `start` on (0 elsewhere), into `out`."""
    top = int(start.min())
    out[:top] = 0.0
    if top >= out.shape[0]:
        return out
    certainty = np.abs(departure[top:], out=out[top:])
    cv2.patchNaNs(certainty, 4.0 * near_ground)  # invalid: certainty 0 below
    cv2.addWeighted(certainty, -0.5 / near_ground, certainty, 0.0, 1.0, dst=certainty)
    cv2.threshold(certainty, 0.0, 0.0, cv2.THRESH_TOZERO, dst=certainty)
    certainty *= np.greater_equal(_row_index(out.shape[0])[top:], start[None, :])
    return out


_MIN_LOCKING_POINTS = 10  # inliers a class of the fractional part needs for its bias to be measured
_MAX_LOCKING_PX = 0.5  # a sub-pixel bias is less than half a pixel


def _fraction_class(values: np.ndarray, bins: int) -> np.ndarray:
    """Class ``floor(frac(v) bins)`` of each value >= 0, uint8; some class in range for NaN.

    One rule for the plane's inliers and the map, so that both fall in the same classes.
    """
    whole = np.empty(values.shape, dtype=np.int32)
    with np.errstate(invalid="ignore"):  # NaN casts to some integer, reduced into range below
        np.multiply(values, np.float32(bins), out=whole, casting="unsafe")  # the cast truncates: the floor
    classes = np.empty(values.shape, dtype=np.uint8)
    if bins & (bins - 1) == 0:
        np.bitwise_and(whole, bins - 1, out=classes, casting="unsafe")
    else:
        np.remainder(whole, bins, out=classes, casting="unsafe")
    return classes


def _locking_bias(departure: np.ndarray, disp: np.ndarray, fit: PlaneFit, bins: int,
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
    half = max(1, min(127, round((1.0 / ground_gradient - 1) / 2)))
    residual = departure[rows, cols] - _box_means(departure, rows, cols, half)
    keep = np.abs(residual) < _MAX_LOCKING_PX
    residual, values = residual[keep], disp[rows[keep], cols[keep]]
    classes = _fraction_class(values, bins)
    if len(residual) == 0:
        return bias
    # One sort of class + residual / 2 orders by class, then by residual: |residual| < 1/2 keeps classes apart.
    key = np.sort(classes * 2.0 + residual.astype(np.float64))
    counts = np.bincount(classes, minlength=bins)
    lower = np.minimum(np.cumsum(counts) - counts + np.maximum(counts - 1, 0) // 2, len(key) - 1)  # lower medians
    medians = (key[lower] - 2.0 * np.arange(bins)).astype(np.float32)
    measured = counts >= _MIN_LOCKING_POINTS
    bias[measured] = np.clip(medians[measured], -_MAX_LOCKING_PX, _MAX_LOCKING_PX)
    return bias


def _box_means(values: np.ndarray, rows: np.ndarray, cols: np.ndarray, half: int) -> np.ndarray:
    """Mean of the valid `values` over the ``2 half + 1`` square around each (row, col); the map's border reflected.

    Box filters over the rows the points span only.
    """
    side = (2 * half + 1, 2 * half + 1)
    lo, hi = max(0, int(rows.min()) - half), min(values.shape[0], int(rows.max()) + half + 1)
    band = values[lo:hi]
    finite = np.isfinite(band)
    rows = rows - lo
    if finite.all():
        return cv2.boxFilter(band, -1, side)[rows, cols]
    weight = cv2.boxFilter(finite.view(np.uint8), cv2.CV_32F, side, normalize=False)[rows, cols]
    total = cv2.boxFilter(cv2.patchNaNs(band.copy(), 0.0), -1, side, normalize=False)[rows, cols]
    return total / np.maximum(weight, np.float32(1.0))


def _no_locking(params: CurbParams) -> np.ndarray:
    return np.zeros(params.pixel_locking_bins, dtype=np.float32)


def _bias_map(disp: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """The bias of each pixel's class, float32 (that of some class where invalid: the departure stays NaN there)."""
    table = np.zeros((1, 256), dtype=np.float32)
    table[0, : len(bias)] = bias
    return cv2.LUT(_fraction_class(disp, len(bias)), table)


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

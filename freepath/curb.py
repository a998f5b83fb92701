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

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ._checks import as_disparity, as_image, check_disparity, check_int, check_range, check_same_shape
from .errors import InvalidParameterError
from .ransac import PlaneFit, RansacParams, fit_ground_plane
from .result import DetectionResult
from .roi import RegionOfInterest, first_roi_row, roi_mask
from .units import PaperUnits

__all__ = ["CurbParams", "CurbResult", "detect_curb", "median_filter"]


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
        it becomes the nearest odd number of pixels at the map's size (33 at
        375 rows, 43 at 480).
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
        Settings of the robust ground plane fit (:func:`freepath.ransac.fit_ground_plane`).
    roi : RegionOfInterest
        Rows classified (the whole image).
    units : PaperUnits
        Gives the paper's 240 reference rows for the window.
    """

    window_paper_px: int = 21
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
        """Side of the median window for a map of `n_rows` rows: odd, at least 3."""
        side = self.window_paper_px * self.units.scale(n_rows)
        return 2 * max(1, math.floor((side - 1) / 2 + 0.5)) + 1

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
        Gradient magnitude of the filtered departure.
    departure : (H, W) float32 ndarray, pixels; NaN = invalid
        Measured disparity minus the ground plane's.
    filtered_departure : (H, W) float32 ndarray, pixels; NaN = invalid
        The median-filtered departure, at ``median_quantum_px`` resolution.
    plane : PlaneFit
        The robust ground plane.
    window_px : int
        Side of the median window used.
    """

    method: str = "curb"
    edges: np.ndarray
    blocked: np.ndarray
    gradient: np.ndarray
    departure: np.ndarray
    filtered_departure: np.ndarray
    plane: PlaneFit
    window_px: int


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
    ``r`` lets the median run on 8-bit codes at 1/16 px. A pixel is an edge
    when

    1. ``|grad f| >= edge_threshold |(a, b)|`` (3 x 3 Sobel) and none of its
       8 neighbours is invalid or outside the map;
    2. ``|f| <= near_ground_px``;
    3. ``g >= min_disparity_px``;
    4. its grey level is below ``saturation_level`` (with an image).

    The paper takes the gradient of the filtered disparity, whose ground
    value is the plane's own ``|(a, b)|``; the departure's gradient is 0
    there, so one relative threshold serves every rig. ``blocked`` is the
    running maximum of `edges` from the bottom row up each column.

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
    fit = fit_ground_plane(disp, params=params.plane, rng=params.plane.seed if rng is None else rng)
    window = params.window_px(disp.shape[0])
    if not fit.found:
        return _no_plane(disp, fit, params, window)
    a, b, c = fit.plane
    ground_row = np.float32(b) * np.arange(disp.shape[0], dtype=np.float32)[:, None] + np.float32(c)
    ground = ground_row + np.float32(a) * np.arange(disp.shape[1], dtype=np.float32)[None, :]
    departure = disp - ground
    filtered = _median_nan(departure, window, params.median_quantum_px)
    gradient = _gradient(filtered)
    edges = _edges(filtered, gradient, ground, grey, math.hypot(a, b), params)
    blocked = np.maximum.accumulate(edges[::-1], axis=0)[::-1]
    certainty = _certainty(departure, ground, blocked, params)
    return CurbResult(
        certainty=certainty,
        free=certainty >= 0.5,
        roi=roi_mask(disp.shape, params.roi),
        edges=edges,
        blocked=np.ascontiguousarray(blocked),
        gradient=gradient,
        departure=departure,
        filtered_departure=filtered,
        plane=fit,
        window_px=window,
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
    The values become 8-bit codes 2..254 and ``cv2.medianBlur`` runs twice
    on the map padded by half a window, the invalid pixels and the pad
    filled with 0 and 255 alternately along each row, then the other way
    round.
    With ``n0`` zeros and ``n255`` 255s in a window of ``n`` valid values,
    the two runs return the valid values of ranks ``(n - 1 +- (n255 -
    n0)) / 2``, which straddle the lower median's rank: where they agree
    (and are no fill) that is the median. The remaining pixels (where the
    invalid pixels of a window are unevenly split between the two fills)
    get theirs exactly from their sorted windows.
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
    high = cv2.medianBlur(second, window)[pad:-pad, pad:-pad]
    unsure = valid & ((low != high) | (low == 0) | (low == 255))
    if unsure.any():
        sentinel = np.full(first.shape, 255, dtype=np.uint8)  # above every value code
        np.copyto(sentinel[pad:-pad, pad:-pad], codes, where=valid)
        low[unsure] = _exact_medians(sentinel, np.nonzero(unsure), window)
    return _decode(low, valid, quantum)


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
    invalid = np.ones((codes.shape[0] + 2 * pad, codes.shape[1] + 2 * pad), dtype=bool)
    invalid[pad:-pad, pad:-pad] = ~valid
    order = np.cumsum(invalid, axis=1, dtype=np.int32)
    order += np.arange(invalid.shape[0], dtype=np.int32)[:, None]
    first = ((order & 1) * 255).astype(np.uint8)
    second = 255 - first
    np.copyto(first[pad:-pad, pad:-pad], codes, where=valid)
    np.copyto(second[pad:-pad, pad:-pad], codes, where=valid)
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


def _gradient(filtered: np.ndarray) -> np.ndarray:
    """Gradient magnitude, px per px, of the filtered departure by 3 x 3 Sobel (NaN where invalid)."""
    zeroed = np.nan_to_num(filtered, nan=0.0)
    grad_col = cv2.Sobel(zeroed, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    grad_row = cv2.Sobel(zeroed, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    magnitude = cv2.magnitude(grad_col, grad_row)
    magnitude[np.isnan(filtered)] = np.nan
    return magnitude


def _edges(filtered, gradient, ground, grey, ground_gradient: float, params: CurbParams) -> np.ndarray:
    """The paper's four tests (strength with no invalid neighbour, near ground, near camera, not saturated)."""
    valid = np.isfinite(filtered).view(np.uint8)
    # 3 x 3 erosion, the outside counting as invalid: no neighbour without disparity.
    inner = cv2.erode(valid, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
    edges = inner & (gradient >= params.edge_threshold * ground_gradient)
    edges &= np.abs(filtered) <= params.near_ground_px
    edges &= ground >= params.min_disparity_px
    if grey is not None:
        edges &= grey < params.saturation_level
    return edges


def _certainty(departure, ground, blocked, params: CurbParams) -> np.ndarray:
    """``max(0, 1 - |r| / 2 tol)`` where valid, below the horizon, in the roi and not blocked."""
    certainty = np.abs(departure)
    certainty *= np.float32(-0.5 / params.near_ground_px)
    certainty += np.float32(1.0)
    np.fmax(certainty, np.float32(0.0), out=certainty)  # fmax: NaN (invalid) becomes 0
    certainty *= (ground > 0) & ~blocked
    certainty[: first_roi_row(departure.shape[0], params.roi)] = 0.0
    return certainty


def _no_plane(disp: np.ndarray, fit: PlaneFit, params: CurbParams, window: int) -> CurbResult:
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
    )


_DEFAULT_PARAMS = CurbParams()

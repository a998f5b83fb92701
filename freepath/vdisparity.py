"""Free path from the ground profile of the v-disparity image (Labayrade et al. 2002).

The v-disparity image counts, for every image row, how many pixels of that
row have each disparity. A planar road shows up in it as an oblique line (its
disparity grows towards the bottom of the image), an upright obstacle as a
near-vertical line (constant disparity over the rows it covers). The lines are
found as the paper on vision/sonar fusion (section 3.3) describes: binarise,
Canny edges, Hough transform, merge near-collinear segments; the ground
profile is the strongest oblique line, extended piecewise by further oblique
lines that join it (Labayrade's non-flat road). A pixel is free where its
disparity lies within a tolerance of the ground profile at its row.
"""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from ._checks import as_disparity, check_int, check_range, warn_no_valid
from .errors import FreepathWarning, InvalidParameterError
from .result import DetectionResult
from .roi import RegionOfInterest, first_roi_row, roi_mask


class LineKind(enum.Enum):
    """What a line of the v-disparity image stands for.

    GROUND lines make up the ground profile; OBSTACLE lines are near-vertical
    (constant disparity over rows: an upright surface facing the camera);
    OTHER lines are everything else (oblique lines not joined to the ground
    profile, lines whose disparity falls downwards, near-horizontal lines).
    """

    GROUND = "ground"
    OBSTACLE = "obstacle"
    OTHER = "other"


class CertaintyShape(enum.Enum):
    """How certainty falls off with the residual ``r = |d - g(row)|``.

    Both are 1 at ``r = 0`` and exactly 0.5 at ``r = tolerance(row)``, so the
    default free threshold of 0.5 makes `free` the tolerance test itself.
    TRIANGULAR is ``max(0, 1 - r / (2 tol))``; GAUSSIAN is ``2 ** -(r / tol)^2``.
    """

    TRIANGULAR = "triangular"
    GAUSSIAN = "gaussian"


class GroundLine(NamedTuple):
    """Ground disparity ``g(row) = slope_px_per_row * row + intercept_px``, pixels.

    `row` is the image row index (0 at the top, growing downwards).
    """

    slope_px_per_row: float
    intercept_px: float

    @property
    def horizon_row(self) -> float:
        """The row where the line reaches zero disparity (NaN for a flat line)."""
        if self.slope_px_per_row == 0.0:
            return math.nan
        return -self.intercept_px / self.slope_px_per_row

    def __call__(self, rows):
        """Ground disparity at `rows`, pixels."""
        return self.slope_px_per_row * np.asarray(rows, dtype=np.float64) + self.intercept_px


@dataclass(frozen=True)
class VDisparityParams:
    """Settings of the v-disparity detector.

    The paper gives the steps but almost no numbers; every default below is
    our choice, tuned on analytic scenes and checked on KITTI SGBM maps.
    Lengths given as fractions of H scale with the map (a ground line spans
    a fixed share of the rows whatever the resolution).

    Parameters
    ----------
    max_disparity_px : float
        Disparity range, pixels: the histogram has ``max_disparity_px *
        bins_per_px`` columns, column ``c`` centred on ``c / bins_per_px``
        pixels (so integer disparities fall in the middle of a bin). Disparities
        at or above ``max_disparity_px - 0.5 / bins_per_px`` are not counted.
        Default 128, the matcher's range (``StereoParams.num_disparities``).
    bins_per_px : int
        Histogram columns per disparity pixel (default 1).
    roi : RegionOfInterest
        Rows classified (default the whole image). The histogram is always
        built from the whole map, since the ground line needs the far rows too.
    min_count_frac : float
        A cell of the histogram is kept by the binarisation when its count is
        at least ``max(1, min_count_frac * W)`` pixels... (default 0.02: 25 of
        the 1242 pixels of a KITTI row).
    row_max_frac : float
        ... and at least ``row_max_frac`` times the largest count of its row
        (default 0.05), which trims the matcher's sparse spread around a
        strong road line; 0.1 already drops an obstacle a twelfth of the
        row wide standing on the road.
    canny_low, canny_high : float
        Hysteresis thresholds of cv2.Canny on the 0/255 binary image (50,
        150; any pair below the step response of ~1000 behaves the same).
    hough_rho_bins : float
        Distance resolution of the Hough accumulator, histogram pixels (1).
    hough_theta_deg : float
        Angle resolution of the Hough accumulator, degrees (1).
    hough_votes_frac : float
        Accumulator threshold of cv2.HoughLinesP as a fraction of H (0.04;
        at least 2 votes).
    min_line_length_frac : float
        Shortest segment kept by cv2.HoughLinesP, fraction of H (0.04; at
        least 2 pixels).
    max_line_gap_frac : float
        Largest gap bridged by cv2.HoughLinesP, fraction of H (0.03).
    merge_angle_tol_deg : float
        Segments are merged when their directions in the histogram image
        differ by at most this (3 degrees)...
    merge_distance_tol_bins : float
        ... and both ends of one lie within this distance of the other's line,
        histogram pixels (2.5: the two Canny edges of a one-bin-wide line lie
        two pixels apart). The first refit collects the counts within this
        distance of each merged line.
    fit_band_bins : float
        Half-width of the band of the second, final refit, histogram pixels
        (1.5). Narrower than the merge band so that a parallel structure next
        to the road line (a raised sidewalk) neither shifts it nor adds to its
        support; on the 30 KITTI frames a single wide refit found the road in
        fewer frames (mean road recall 0.68 against 0.86).
    obstacle_max_angle_deg : float
        Lines within this angle of the row axis, measured with disparity in
        pixels (``atan |d disparity / d row|``), are obstacles (5 degrees:
        0.087 px per row; 3 degrees let slanted facades pass for ground in two
        of the 30 KITTI frames). Ground slopes are ``baseline / camera
        height`` px per row, 0.33 on KITTI, so rigs with a baseline below a
        tenth of the camera height need a smaller value.
    ground_max_angle_deg : float
        Oblique lines steeper than this from the row axis cannot be ground
        (60 degrees: 1.7 px per row, a baseline longer than the camera height).
    join_tol_px : float
        A further oblique line extends the ground profile when it meets the
        profile's end line within this disparity at the junction (2 px)...
    join_gap_frac : float
        ... across a gap of at most this fraction of H rows (0.1).
    piecewise : bool
        Join further oblique lines into a piecewise-linear profile (True); with
        False the profile is the single strongest ground line.
    tolerance_px, tolerance_rel : float
        The free test admits ``|d - g(row)| <= tolerance_px + tolerance_rel *
        g(row)`` (1 px, 0.05). The relative part is a constant obstacle height:
        a point ``dY`` above a flat road lies ``d dY / h`` px off the profile,
        ``h`` the camera height, so 0.05 admits 5 % of the camera height
        (8 cm on KITTI) at every distance; the absolute part absorbs matching
        noise.
    certainty_shape : CertaintyShape
        Fall-off of certainty with the residual (TRIANGULAR).
    free_threshold : float
        Certainty at or above which a pixel is free, in (0, 1] (0.5, which
        with either shape is exactly the tolerance test).
    """

    max_disparity_px: float = 128.0
    bins_per_px: int = 1
    roi: RegionOfInterest = RegionOfInterest.WHOLE_IMAGE
    min_count_frac: float = 0.02
    row_max_frac: float = 0.05
    canny_low: float = 50.0
    canny_high: float = 150.0
    hough_rho_bins: float = 1.0
    hough_theta_deg: float = 1.0
    hough_votes_frac: float = 0.04
    min_line_length_frac: float = 0.04
    max_line_gap_frac: float = 0.03
    merge_angle_tol_deg: float = 3.0
    merge_distance_tol_bins: float = 2.5
    fit_band_bins: float = 1.5
    obstacle_max_angle_deg: float = 5.0
    ground_max_angle_deg: float = 60.0
    join_tol_px: float = 2.0
    join_gap_frac: float = 0.1
    piecewise: bool = True
    tolerance_px: float = 1.0
    tolerance_rel: float = 0.05
    certainty_shape: CertaintyShape = CertaintyShape.TRIANGULAR
    free_threshold: float = 0.5

    def __post_init__(self) -> None:
        check_range("max_disparity_px", self.max_disparity_px, 0.0, low_open=True)
        check_int("bins_per_px", self.bins_per_px, 1, 64)
        if self.n_bins < 2:
            raise InvalidParameterError(
                "max_disparity_px", "at least 2 histogram bins (max_disparity_px * bins_per_px >= 2)", self.max_disparity_px
            )
        for name in ("min_count_frac", "row_max_frac"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        # 0 would make invalid pixels and rows outside the roi free
        check_range("free_threshold", self.free_threshold, 0.0, 1.0, low_open=True)
        check_range("canny_low", self.canny_low, 0.0)
        check_range("canny_high", self.canny_high, self.canny_low)
        check_range("hough_rho_bins", self.hough_rho_bins, 0.0, low_open=True)
        check_range("hough_theta_deg", self.hough_theta_deg, 0.0, 90.0, low_open=True)
        for name in ("hough_votes_frac", "min_line_length_frac", "max_line_gap_frac", "join_gap_frac"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        check_range("merge_angle_tol_deg", self.merge_angle_tol_deg, 0.0, 90.0)
        check_range("merge_distance_tol_bins", self.merge_distance_tol_bins, 0.0)
        check_range("fit_band_bins", self.fit_band_bins, 0.0, low_open=True)
        check_range("obstacle_max_angle_deg", self.obstacle_max_angle_deg, 0.0, 90.0, high_open=True)
        check_range("ground_max_angle_deg", self.ground_max_angle_deg, self.obstacle_max_angle_deg, 90.0, low_open=True)
        check_range("join_tol_px", self.join_tol_px, 0.0)
        check_range("tolerance_px", self.tolerance_px, 0.0, low_open=True)
        check_range("tolerance_rel", self.tolerance_rel, 0.0)
        if not isinstance(self.piecewise, bool):
            raise InvalidParameterError("piecewise", "True or False", self.piecewise)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if not isinstance(self.certainty_shape, CertaintyShape):
            allowed = f"one of {[s.value for s in CertaintyShape]}"
            raise InvalidParameterError("certainty_shape", allowed, self.certainty_shape)

    @property
    def n_bins(self) -> int:
        """Columns of the v-disparity image."""
        return int(round(self.max_disparity_px * self.bins_per_px))

    @classmethod
    def for_rig(cls, *, baseline_m: float, height_m: float, pitch_rad: float = 0.0, **overrides) -> VDisparityParams:
        """Settings whose obstacle/ground split suits a rig's expected ground slope.

        A flat ground seen by a camera at `height_m` with `baseline_m`, pitched
        down by `pitch_rad`, has ``d = (B cos(pitch) / h)(row - horizon)``: a
        slope of ``k = B cos(pitch) / h`` px per row in the v-disparity image.
        Small rigs (a head-mounted pair with a 6 to 12 cm baseline) have
        ``k`` of 0.04 to 0.08, below the default 5 degree obstacle angle, so
        their ground would be taken for an obstacle. This sets
        ``obstacle_max_angle_deg = atan(0.27 k)``: 0.27 reproduces the default
        5 degrees on KITTI's rig (B = 0.54 m, h = 1.65 m), where it was tuned.
        Any other field can be given in `overrides`.
        """
        check_range("baseline_m", baseline_m, 0.0, low_open=True)
        check_range("height_m", height_m, 0.0, low_open=True)
        check_range("pitch_rad", pitch_rad, -math.pi / 2, math.pi / 2, low_open=True, high_open=True)
        slope = baseline_m * math.cos(pitch_rad) / height_m
        overrides.setdefault("obstacle_max_angle_deg", math.degrees(math.atan(0.27 * slope)))
        return cls(**overrides)


_DEFAULT_PARAMS = VDisparityParams()  # frozen, so one shared instance is safe


@dataclass(frozen=True, kw_only=True)
class VDisparityResult(DetectionResult):
    """Result of :func:`detect_vdisparity`: the mask plus the v-disparity products.

    Attributes
    ----------
    vdisparity : (H, n_bins) float32 ndarray, pixel counts
        Row index = image row, column ``c`` = disparity ``c / bins_per_px`` px.
    binary : (H, n_bins) bool ndarray
        The binarised v-disparity image.
    lines : (n, 4) float32 ndarray
        Merged and refitted segments as ``(row0, col0, row1, col1)`` in
        v-disparity image coordinates (row = image row, col = histogram column,
        continuous, ``col = bins_per_px * disparity_px``), with ``row0 <= row1``.
    line_kinds : (n,) tuple of LineKind
    line_support : (n,) float32 ndarray, pixels
        Pixels of the binarised histogram within ``fit_band_bins`` of each
        line (the largest over the segments merged into it); `lines` are
        sorted by it, largest first.
    ground_profile : (H,) float32 ndarray, pixels; NaN = undefined
        Expected ground disparity at each row; NaN where no ground line was
        found or where the profile reaches zero (above the horizon).
    ground_line : GroundLine or None
        The strongest ground line (the one the profile starts from).
    """

    method: str = "vdisparity"
    vdisparity: np.ndarray
    binary: np.ndarray
    lines: np.ndarray
    line_kinds: tuple[LineKind, ...]
    line_support: np.ndarray
    ground_profile: np.ndarray
    ground_line: GroundLine | None


def detect_vdisparity(disparity, *, params: VDisparityParams | None = None) -> VDisparityResult:
    """Free path where disparity follows the ground profile of the v-disparity image.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map. Negative and non-finite values count as invalid and
        are neither counted in the histogram nor free; values at or above
        ``max_disparity_px - 0.5 / bins_per_px`` are not counted either.
    params : VDisparityParams, optional
        Settings; the defaults documented there when omitted.

    Returns
    -------
    VDisparityResult
        ``certainty`` (H, W) float32 in [0, 1], 0 outside the region of
        interest, on invalid pixels and on rows without ground profile;
        ``free = certainty >= free_threshold``; the v-disparity image, its
        binarisation, the lines, their kinds, the ground profile and line.
        Without a valid pixel in the region, or without a ground line, the
        certainty is 0 everywhere and a FreepathWarning is issued.

    Notes
    -----
    The v-disparity image (paper's section 3.2, after Labayrade et al.) is

    .. math:: V(v, c) = \\#\\{u : \\mathrm{round}(b\\,d(v, u)) = c\\}

    with ``v`` the row, ``u`` the column and ``b`` bins per pixel. For a flat
    road seen by a camera at height ``h`` with baseline ``B``, ``d = (B / h)
    (v - v_0)`` below the horizon row ``v_0``: an oblique line. A fronto-
    parallel obstacle at disparity ``d_o`` gives the vertical line ``c = b
    d_o``. Cells with ``V >= max(1, f_W W)`` and ``V >= f_r max_c V(v, c)`` are
    set; Canny edges of that binary image go to cv2.HoughLinesP; segments whose
    angles differ by at most ``merge_angle_tol_deg`` and whose ends lie within
    ``merge_distance_tol_bins`` of each other's line are merged (section 3.3),
    and each merged line is refitted by weighted least squares ``c = a v + e``
    to the binary cells within that band, then within ``fit_band_bins``
    (weights ``V``, capped near their median so that a crossing line cannot
    tilt the fit); a second merge joins the refitted duplicates. A line is an
    obstacle when ``atan |a / b| <= obstacle_max_angle_deg``; the ground
    profile ``g(v)`` starts from the oblique line with ``a > 0`` and the
    largest support, is extended by oblique lines that meet its ends (each
    piece then refitted over the rows it rules), and is linear between
    junctions and beyond its ends; ``g <= 0`` is undefined.
    With ``r = |d - g(v)|`` and ``t(v) = tolerance_px + tolerance_rel g(v)``,

    .. math:: c_{tri} = \\max(0, 1 - r / 2t), \\qquad c_{gauss} = 2^{-(r/t)^2}.

    References
    ----------
    R. Labayrade, D. Aubert, J.-P. Tarel, "Real time obstacle detection in
    stereovision on non flat road geometry through v-disparity
    representation", IEEE Intelligent Vehicle Symposium, 2002.
    "Mobile Robot Obstacle Avoidance Algorithms Based on Information Fusion of
    Vision and Sonar", sections 3.2 and 3.3 (V-disparity construction, improved
    line fitting based on Hough detection).
    """
    params = _DEFAULT_PARAMS if params is None else params
    if not isinstance(params, VDisparityParams):
        raise InvalidParameterError("params", "a VDisparityParams or None", params)
    disp = as_disparity(disparity)
    n_rows, n_cols = disp.shape
    top = first_roi_row(n_rows, params.roi)
    vdisp = _histogram(disp, params.n_bins, params.bins_per_px)
    binary = _binarise(vdisp, n_cols, params)
    lines, kinds, support = np.zeros((0, 4), np.float32), (), np.zeros(0, np.float32)
    profile = np.full(n_rows, np.nan, dtype=np.float32)
    ground: GroundLine | None = None
    if not vdisp[top:].any():
        warn_no_valid("vdisparity")
        certainty = np.zeros(disp.shape, dtype=np.float32)
    else:
        weights = np.where(binary, vdisp, np.float32(0))
        lines, support = _find_lines(weights, binary, params)
        kinds, profile, ground = _ground_profile(lines, weights, params)
        if ground is None:
            warnings.warn(
                "vdisparity: no ground line in the v-disparity image; certainty is 0 everywhere",
                FreepathWarning,
                stacklevel=2,
            )
            certainty = np.zeros(disp.shape, dtype=np.float32)
        else:
            certainty = _certainty(disp, profile, top, params)
    return VDisparityResult(
        certainty=certainty,
        free=certainty >= params.free_threshold,
        roi=roi_mask(disp.shape, params.roi),
        vdisparity=vdisp,
        binary=binary,
        lines=lines,
        line_kinds=kinds,
        line_support=support,
        ground_profile=profile,
        ground_line=ground,
    )


def _histogram(disp: np.ndarray, n_bins: int, bins_per_px: int) -> np.ndarray:
    """(H, n_bins) float32 v-disparity counts, one pass over the pixels, no loop.

    Each pixel gets the code ``row * (n_bins + 1) + floor(bins_per_px * d +
    0.5)``; the extra column of each row takes NaN (fmin ignores NaN) and
    out-of-range disparities, and is dropped afterwards. The bin is taken
    before the row offset is added, so the counts are exact. The codes are
    counted by cv2.calcHist on uint16 when they fit, by np.bincount
    otherwise. calcHist gets the codes transposed (column by column), so that
    consecutive increments hit different rows' bins: in row order most
    neighbours share a bin and each increment waits for the previous one
    (two to three times slower).
    """
    n_rows = disp.shape[0]
    stride = n_bins + 1
    size = n_rows * stride
    code = np.multiply(disp, np.float32(bins_per_px)) if bins_per_px != 1 else disp
    code = np.add(code, np.float32(0.5))
    np.fmin(code, np.float32(n_bins), out=code)
    small = size <= 65536
    index = code.astype(np.uint16 if small else np.intp)  # truncation = floor, codes are >= 0
    index += (np.arange(n_rows, dtype=index.dtype) * stride)[:, None]
    if small:
        counts = cv2.calcHist([cv2.transpose(index)], [0], None, [size], [0, size]).ravel()
    else:
        counts = np.bincount(index.ravel(), minlength=size).astype(np.float32)
    return np.ascontiguousarray(counts.reshape(n_rows, stride)[:, :n_bins])


def _binarise(vdisp: np.ndarray, n_cols: int, params: VDisparityParams) -> np.ndarray:
    """Cells with enough pixels, absolutely and relative to their row's peak."""
    floor = max(1.0, params.min_count_frac * n_cols)
    row_peak = vdisp.max(axis=1, keepdims=True)
    return (vdisp >= floor) & (vdisp >= params.row_max_frac * row_peak)


def _find_lines(weights: np.ndarray, binary: np.ndarray, params: VDisparityParams) -> tuple[np.ndarray, np.ndarray]:
    """Canny + HoughLinesP on the binary image, then merge, refit, merge.

    The second merge joins lines the first left apart because Hough's
    quantised angles put them just outside the tolerances; a merged line keeps
    the largest support of its members. Returns (n, 4) float32 lines sorted by
    support and their (n,) float32 support. `weights` is the v-disparity
    image masked by `binary`.
    """
    n_rows = weights.shape[0]
    edges = cv2.Canny(binary.astype(np.uint8) * np.uint8(255), params.canny_low, params.canny_high)
    found = cv2.HoughLinesP(
        edges,
        rho=params.hough_rho_bins,
        theta=math.radians(params.hough_theta_deg),
        threshold=max(2, int(round(params.hough_votes_frac * n_rows))),
        minLineLength=max(2.0, params.min_line_length_frac * n_rows),
        maxLineGap=params.max_line_gap_frac * n_rows,
    )
    if found is None:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    col0, row0, col1, row1 = found.reshape(-1, 4).astype(np.float64).T
    segments = np.stack([row0, col0, row1, col1], axis=1)
    segments, _ = _merge(segments, params, np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]))
    segments, support = _refit(segments, weights, params.merge_distance_tol_bins)
    segments, support = _refit(segments, weights, params.fit_band_bins)
    keep = support > 0
    if not keep.any():
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
    lines, labels = _merge(segments[keep], params, support[keep])
    merged_support = np.zeros(len(lines))
    np.maximum.at(merged_support, labels, support[keep])
    order = np.argsort(-merged_support, kind="stable")
    return lines[order].astype(np.float32), merged_support[order].astype(np.float32)


def _orient(segments: np.ndarray) -> np.ndarray:
    """Segments with row0 <= row1 (and col0 <= col1 for horizontal ones)."""
    flip = (segments[:, 2] < segments[:, 0]) | ((segments[:, 2] == segments[:, 0]) & (segments[:, 3] < segments[:, 1]))
    out = segments.copy()
    out[flip] = segments[flip][:, [2, 3, 0, 1]]
    return out


def _merge(segments: np.ndarray, params: VDisparityParams, priority: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy merge of near-collinear segments, highest `priority` first (section 3.3).

    Segment j joins seed i when their directions differ by at most
    ``merge_angle_tol_deg`` and both ends of j lie within
    ``merge_distance_tol_bins`` of the line of i. The pairwise test is
    vectorised; the loop runs once per seed. A merged line keeps its seed's
    direction, passes through the length-weighted centre of its members'
    ends and spans their projections. Returns the merged lines and the label
    of each input segment.
    """
    seg = _orient(segments)
    start, delta = seg[:, :2], seg[:, 2:] - seg[:, :2]
    length = np.hypot(delta[:, 0], delta[:, 1])
    unit = delta / np.maximum(length, 1e-9)[:, None]
    angle = np.degrees(np.arctan2(delta[:, 1], delta[:, 0]))
    diff = np.abs(angle[:, None] - angle[None, :]) % 180.0
    parallel = np.minimum(diff, 180.0 - diff) <= params.merge_angle_tol_deg
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    dist0 = np.abs(((start[None, :, :] - start[:, None, :]) * normal[:, None, :]).sum(-1))
    dist1 = np.abs(((seg[None, :, 2:] - start[:, None, :]) * normal[:, None, :]).sum(-1))
    close = parallel & (np.maximum(dist0, dist1) <= params.merge_distance_tol_bins)
    np.fill_diagonal(close, True)
    labels = np.full(len(seg), -1)
    seeds = []
    for seed in np.argsort(-priority, kind="stable"):
        if labels[seed] < 0:
            labels[close[seed] & (labels < 0)] = len(seeds)
            seeds.append(seed)
    n_groups = len(seeds)
    ends = np.concatenate([start, seg[:, 2:]])
    label2 = np.concatenate([labels, labels])
    w2 = np.concatenate([length, length]) + 1e-9
    total = np.bincount(label2, w2, n_groups)
    centre = np.stack([np.bincount(label2, w2 * ends[:, k], n_groups) for k in (0, 1)], axis=1) / total[:, None]
    direction = unit[seeds]
    t = ((ends - centre[label2]) * direction[label2]).sum(1)
    t_min, t_max = np.full(n_groups, np.inf), np.full(n_groups, -np.inf)
    np.minimum.at(t_min, label2, t)
    np.maximum.at(t_max, label2, t)
    merged = np.concatenate([centre + t_min[:, None] * direction, centre + t_max[:, None] * direction], axis=1)
    return _orient(merged), labels


def _refit(segments: np.ndarray, weights: np.ndarray, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Refit every line by weighted least squares to the counts in its band.

    Lines with at most three columns per row are fitted as ``col = a row + e``
    over their rows; flatter ones as ``row = a col + e`` over their columns
    (the transposed problem). Returns the refitted segments, trimmed to the
    rows (columns) with support, and the support (sum of counts in the band;
    0 when the band is empty, and the segment is then returned unchanged).
    """
    out = segments.copy()
    support = np.zeros(len(segments))
    steep = np.abs(segments[:, 3] - segments[:, 1]) <= 3.0 * np.abs(segments[:, 2] - segments[:, 0])
    if steep.any():
        out[steep], support[steep] = _band_fit(weights, segments[steep], band)
    if (~steep).any():
        swapped, support[~steep] = _band_fit(weights.T, _orient(segments[~steep][:, [1, 0, 3, 2]]), band)
        out[~steep] = swapped[:, [1, 0, 3, 2]]
    return _orient(out), support


def _band_fit(weights: np.ndarray, segments: np.ndarray, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Fit ``col = a row + e`` of each segment to ``weights`` within ``|col - a row - e| <= band``.

    All segments at once (see :func:`_band_cells`). Weights are capped at
    about the median positive count of their band (capped twice at the mean),
    so that a crossing line (the road at an obstacle's foot, many pixels per
    cell) cannot tilt the fit. Returns the refitted segments, trimmed to the
    rows with support, and the uncapped support; a segment with an empty band
    is returned unchanged with support 0.
    """
    n = len(segments)
    line, first, rows, cols, w, slope, intercept = _band_cells(weights, segments, band)
    support = np.bincount(line, w.sum(1), n)
    positive = np.maximum(np.bincount(line, np.count_nonzero(w, axis=1), n), 1)
    capped = w
    for total in (support, None):
        total = np.bincount(line, capped.sum(1), n) if total is None else total
        capped = np.minimum(w, (total / positive)[line][:, None])
    row_w = capped.sum(1)
    wc = np.einsum("ij,ij->i", capped, cols)
    moments = (row_w, row_w * rows, wc, row_w * rows * rows, rows * wc)
    s_w, s_r, s_c, s_rr, s_rc = (np.bincount(line, v, n) for v in moments)
    ok = s_w > 0
    s_w = np.where(ok, s_w, 1.0)
    var = s_rr - s_r * s_r / s_w
    fitted = ok & (var > 1e-9 * s_w)
    slope = np.where(fitted, (s_rc - s_r * s_c / s_w) / np.where(fitted, var, 1.0), slope)
    intercept = np.where(ok, (s_c - slope * s_r) / s_w, intercept)
    # first and last supported row of each segment (rows are laid out per segment)
    lo = np.minimum.reduceat(np.where(row_w > 0, rows, weights.shape[0]), first).astype(np.float64)
    hi = np.maximum.reduceat(np.where(row_w > 0, rows, -1), first).astype(np.float64)
    out = segments.copy()
    out[ok] = np.stack([lo, slope * lo + intercept, hi, slope * hi + intercept], axis=1)[ok]
    return out, np.where(ok, support, 0.0)


def _band_cells(weights: np.ndarray, segments: np.ndarray, band: float):
    """The cells of every segment's band, laid end to end.

    Returns ``line`` (N,) the segment of each band row, ``first`` (n,) where
    each segment's rows start, ``rows`` (N,), ``cols`` (N, S) float and the
    weights ``w`` (N, S) of the cells (0 outside the band or the image), plus
    the segments' slope and intercept (col per row).
    """
    n_rows, n_bins = weights.shape
    r0 = np.clip(np.floor(segments[:, 0]), 0, n_rows - 1).astype(np.intp)
    r1 = np.clip(np.ceil(segments[:, 2]), 0, n_rows - 1).astype(np.intp)
    d_row = segments[:, 2] - segments[:, 0]
    slope = np.where(d_row > 0, (segments[:, 3] - segments[:, 1]) / np.where(d_row > 0, d_row, 1.0), 0.0)
    intercept = segments[:, 1] - slope * segments[:, 0]
    count = r1 - r0 + 1
    line = np.repeat(np.arange(len(segments)), count)
    first = np.cumsum(count) - count
    rows = np.arange(line.size) - (first - r0)[line]
    centre = slope[line] * rows + intercept[line]
    span = int(math.ceil(band + 0.5))  # rint(centre) is within 0.5 of centre
    cols = np.rint(centre)[:, None] + np.arange(-span, span + 1, dtype=np.float64)[None, :]
    inside = (np.abs(cols - centre[:, None]) <= band) & (cols >= 0) & (cols < n_bins)
    flat = np.ascontiguousarray(weights).ravel()
    index = rows[:, None] * n_bins + np.clip(cols, 0, n_bins - 1).astype(np.intp)
    w = np.where(inside, flat[index], np.float32(0)).astype(np.float64)
    return line, first, rows, cols, w, slope, intercept


def _ground_profile(lines: np.ndarray, weights: np.ndarray, params: VDisparityParams):
    """Kinds of the lines, the (H,) ground profile in px and the main ground line.

    Candidates are oblique lines whose disparity grows downwards; the profile
    starts from the one with most support (lines come sorted by support).
    With several ground lines each is refitted over the rows where it rules
    the profile, so that the neighbouring piece does not tilt it; `lines` is
    updated in place with the refitted ground lines.
    """
    n_rows, bpp = weights.shape[0], params.bins_per_px
    d_row = lines[:, 2] - lines[:, 0]
    d_px = (lines[:, 3] - lines[:, 1]) / bpp
    angle = np.degrees(np.arctan2(np.abs(d_px), d_row))  # from the row axis; 90 for horizontal
    obstacle = angle <= params.obstacle_max_angle_deg
    candidate = ~obstacle & (d_px > 0) & (d_row > 0) & (angle <= params.ground_max_angle_deg)
    kinds = [LineKind.OBSTACLE if o else LineKind.OTHER for o in obstacle]
    profile = np.full(n_rows, np.nan, dtype=np.float32)
    if not candidate.any():
        return tuple(kinds), profile, None
    # (row0, row1, slope px/row, intercept px) of each line
    slope = d_px / np.where(d_row > 0, d_row, 1.0)
    intercept = lines[:, 1] / bpp - slope * lines[:, 0]
    geometry = np.stack([lines[:, 0], lines[:, 2], slope, intercept], axis=1).astype(np.float64)
    main = int(np.flatnonzero(candidate)[0])
    chain = _chain(geometry, candidate, main, n_rows, params) if params.piecewise else [main]
    chain = sorted(chain, key=lambda k: geometry[k, 0])
    for k in chain:
        kinds[k] = LineKind.GROUND
    if len(chain) > 1:
        geometry[chain] = _refit_pieces(geometry[chain], weights, params)
    ends = lines[chain][:, [0, 2]]
    a, e = geometry[chain, 2:3], geometry[chain, 3:4]
    cols = (a * ends + e) * bpp
    lines[chain] = np.stack([ends[:, 0], cols[:, 0], ends[:, 1], cols[:, 1]], axis=1)
    profile[:] = _profile_from_pieces(geometry[chain], _spans(geometry[chain]), n_rows)
    profile[~(profile > 0)] = np.nan
    return tuple(kinds), profile, GroundLine(float(geometry[main, 2]), float(geometry[main, 3]))


def _refit_pieces(pieces: np.ndarray, weights: np.ndarray, params: VDisparityParams) -> np.ndarray:
    """Ground pieces (row0, row1, slope px/row, intercept px) refitted over their spans."""
    spans = _spans(pieces)
    bpp = params.bins_per_px
    ok = spans[:, 1] - spans[:, 0] >= 3.0
    if not ok.any():
        return pieces
    cols = (pieces[:, 2:3] * spans + pieces[:, 3:4]) * bpp
    segments = np.stack([spans[:, 0], cols[:, 0], spans[:, 1], cols[:, 1]], axis=1)[ok]
    fitted, support = _band_fit(weights, segments, params.fit_band_bins)
    out = pieces.copy()
    good = (support > 0) & (fitted[:, 2] > fitted[:, 0])
    slope = (fitted[:, 3] - fitted[:, 1]) / np.where(good, fitted[:, 2] - fitted[:, 0], 1.0) / bpp
    index = np.flatnonzero(ok)[good]
    out[index, 2] = slope[good]
    out[index, 3] = fitted[good, 1] / bpp - slope[good] * fitted[good, 0]
    return out


def _chain(geometry: np.ndarray, candidate: np.ndarray, main: int, n_rows: int, params: VDisparityParams) -> list[int]:
    """Ground lines joined to `main` above and below (Labayrade's non-flat road).

    A candidate joins at the top (bottom) end of the chain when its middle row
    lies above (below) the chain, the gap is at most ``join_gap_frac * H``
    rows and at the junction the two lines are within ``join_tol_px``.
    """
    chain = [main]
    max_gap = params.join_gap_frac * n_rows
    added = True
    while added:
        added = False
        top = min(chain, key=lambda k: geometry[k, 0])
        bottom = max(chain, key=lambda k: geometry[k, 1])
        for k in np.flatnonzero(candidate):  # by support, strongest first
            if k in chain:
                continue
            r0, r1, a, e = geometry[k]
            middle = 0.5 * (r0 + r1)
            for end, above in ((top, True), (bottom, False)):
                er0, er1, ea, ee = geometry[end]
                if above and not (middle < er0 and er0 - r1 <= max_gap):
                    continue
                if not above and not (middle > er1 and r0 - er1 <= max_gap):
                    continue
                junction = 0.5 * (er0 + r1) if above else 0.5 * (er1 + r0)
                if abs((a - ea) * junction + (e - ee)) <= params.join_tol_px:
                    chain.append(int(k))
                    added = True
                    break
            if added:
                break
    return chain


def _spans(pieces: np.ndarray) -> np.ndarray:
    """(m, 2) rows from which to which each ground piece (sorted top to bottom) rules the profile.

    Adjacent pieces meet at their intersection when it lies between the
    upper piece's start and the lower piece's end; otherwise the upper piece
    rules to its end and the lower from its start, bridged linearly.
    """
    spans = pieces[:, :2].copy()
    for i in range(len(pieces) - 1):
        upper, lower = pieces[i], pieces[i + 1]
        crossing = math.nan
        if upper[2] != lower[2]:
            crossing = (lower[3] - upper[3]) / (upper[2] - lower[2])
        if spans[i, 0] < crossing < lower[1]:
            spans[i, 1] = spans[i + 1, 0] = crossing
        else:
            spans[i, 1] = max(upper[1], spans[i, 0])
            spans[i + 1, 0] = max(lower[0], spans[i, 1])
    spans[-1, 1] = max(spans[-1, 1], spans[-1, 0])
    return spans


def _profile_from_pieces(pieces: np.ndarray, spans: np.ndarray, n_rows: int) -> np.ndarray:
    """(H,) piecewise-linear profile: each piece over its span, linear between, extrapolated beyond."""
    rows = np.arange(n_rows, dtype=np.float64)
    knots_r = spans.ravel()
    knots_g = (pieces[:, 2:3] * spans + pieces[:, 3:4]).ravel()
    keep = np.concatenate([[True], np.diff(knots_r) > 0])  # np.interp needs increasing rows
    profile = np.interp(rows, knots_r[keep], knots_g[keep])
    first, last = pieces[0], pieces[-1]
    before, after = rows < knots_r[0], rows > knots_r[-1]
    profile[before] = first[2] * rows[before] + first[3]
    profile[after] = last[2] * rows[after] + last[3]
    return profile


def _certainty(disp: np.ndarray, profile: np.ndarray, top: int, params: VDisparityParams) -> np.ndarray:
    """(H, W) float32 certainty; only the roi rows where the profile is defined are computed."""
    certainty = np.zeros(disp.shape, dtype=np.float32)
    defined = np.flatnonzero(np.isfinite(profile[top:]))
    if defined.size == 0:
        return certainty
    start = top + int(defined[0])
    g = profile[start:]
    twice_tol = np.float32(2.0 * params.tolerance_px) + np.float32(2.0 * params.tolerance_rel) * g
    # NaN residuals (invalid pixels, undefined rows) become 0 through fmax
    ratio = np.subtract(disp[start:], g[:, None])
    np.abs(ratio, out=ratio)
    ratio /= twice_tol[:, None]  # a division, so that r == tol gives exactly 0.5
    block = certainty[start:]
    if params.certainty_shape is CertaintyShape.TRIANGULAR:
        np.subtract(np.float32(1.0), ratio, out=block)
    else:
        np.square(ratio, out=ratio)
        np.exp2(np.float32(-4.0) * ratio, out=block)  # 2 ** -(r / tol)^2
    np.fmax(block, np.float32(0.0), out=block)
    return certainty

"""Free path from the ground profile of the v-disparity image (Labayrade et al. 2002).

The v-disparity image counts, for every image row, how many pixels of that
row have each disparity. A planar road shows up in it as an oblique line (its
disparity grows towards the bottom of the image), an upright obstacle as a
near-vertical line (constant disparity over the rows it covers). The lines are
found as the paper on vision/sonar fusion (section 3.3) describes: binarise,
Canny edges, a Hough accumulator whose peaks are picked one by one with their
neighbourhood suppressed, each peak's line cut into segments by a median
filter along it and a re-binarisation, and near-collinear segments merged
(or, as a named setting, cv2.HoughLinesP's segments); the ground profile is
the strongest oblique line, extended piecewise by further oblique lines that
join it (Labayrade's non-flat road). A pixel is free where its disparity lies
within a tolerance of the ground profile at its row. The obstacle lines are
clustered into obstacles, each with its box in the image, its distance,
height and width (section 3, figure 8).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from freepath._checks import as_disparity, check_disparity, check_int, check_range, warn_no_valid
from freepath.errors import FreepathWarning, InvalidParameterError
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row, roi_mask

if TYPE_CHECKING:
    from freepath.detectors import Method
    from freepath.rig import Rig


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


class LineFinder(enum.Enum):
    """How the lines of the binarised v-disparity image are found.

    PEAKS is the paper's (section 3.3, steps 2 to 5): a Hough accumulator,
    its peaks picked one by one with their neighbourhood suppressed, each
    peak's line drawn over the image, median-filtered along its length and
    re-binarised into segments. HOUGH_P is ours: OpenCV's probabilistic
    Hough transform (cv2.HoughLinesP), which returns segments directly.
    """

    PEAKS = "peaks"
    HOUGH_P = "hough_p"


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


_KITTI_SLOPE_PX_PER_ROW = 0.54 / 1.65  # the ground's slope on the rig the defaults were tuned on
_MAX_BINS_PER_PX = 64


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
        Histogram columns per disparity pixel (default 1; :meth:`for_rig`
        sets it from the rig's ground slope).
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
    line_finder : LineFinder
        The paper's peak picking (PEAKS, the default) or cv2.HoughLinesP
        (HOUGH_P, ours; registered as ``vdisparity_houghp``).
    hough_rho_bins : float
        Distance resolution of the Hough accumulator, histogram pixels (1).
    hough_theta_deg : float
        Angle resolution of the Hough accumulator, degrees (1).
    hough_votes_frac : float
        Accumulator threshold as a fraction of H (0.04; at least 2 votes):
        PEAKS sets the cells below it to zero (section 3.3, step 3), HOUGH_P
        passes it to cv2.HoughLinesP.
    peak_rho_bins, peak_theta_deg : float
        PEAKS: half-widths of the neighbourhood taken out of the accumulator
        around each picked peak (step 4), histogram pixels and degrees (3,
        3: the two Canny edges of a one-bin-wide line, two bins apart, give
        one peak; the same tolerances as the merge).
    max_peaks : int
        PEAKS: at most this many peaks are picked (64); the paper goes on
        until the accumulator is zero, which a noisy map can take hundreds
        of peaks to reach.
    median_cells : int
        PEAKS: odd length, in cells along the line, of the median filter run
        along each peak's line before it is re-binarised into segments
        (step 5; 5: fills gaps and removes specks of up to 2 cells).
    min_line_length_frac : float
        Shortest segment kept, fraction of H (0.04; at least 2 pixels).
    max_line_gap_frac : float
        Largest gap bridged within a segment, fraction of H (0.03).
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
    ground_min_coverage : float
        An oblique line can be ground only when at least this share of its
        rows has a set cell within ``fit_band_bins`` of it (0.5): a merged
        line that bridges two structures (a diagonal between two walls) is
        not. On the 28 KITTI frames 0.5 changes neither line finder's result.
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
    obstacle_cluster_px : float
        Obstacle lines whose disparities differ by at most this, px, and whose
        rows overlap or lie at most ``join_gap_frac * H`` apart are clustered
        into one group (section 3.3, step 6; 1.5 px).
    obstacle_tolerance_px : float
        The "similar level search" (section 3): a pixel of a group's rows
        belongs to it when its disparity is within this of the group's,
        px, and it is not free (1 px).
    obstacle_min_fill : float
        A column belongs to an obstacle when at least this share of the
        group's rows belong to it; a row, when this share of the obstacle's
        columns do (0.5).
    obstacle_min_width_frac, obstacle_max_gap_frac : float
        Narrowest obstacle and widest gap between columns within one
        obstacle, fractions of W (0.01, 0.01); a group's columns split into
        obstacles at wider gaps (two cartons side by side).
    obstacle_min_disparity_px : float
        Obstacle lines at smaller disparities (the sky, the far background)
        make no obstacle (1 px).
    focal_px : float or None
        Focal length of the rectified cameras, px; with `baseline_m` it gives
        each obstacle's distance ``focal_px * baseline_m / d``. None (default):
        distances are NaN (the disparity is always given).
    baseline_m : float or None
        Stereo baseline, metres: gives the obstacles' height and width in
        metres (``size_px * baseline_m / d``); None (default): NaN.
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
    line_finder: LineFinder = LineFinder.PEAKS
    hough_votes_frac: float = 0.04
    peak_rho_bins: float = 3.0
    peak_theta_deg: float = 3.0
    max_peaks: int = 64
    median_cells: int = 5
    min_line_length_frac: float = 0.04
    max_line_gap_frac: float = 0.03
    merge_angle_tol_deg: float = 3.0
    merge_distance_tol_bins: float = 2.5
    fit_band_bins: float = 1.5
    obstacle_max_angle_deg: float = 5.0
    ground_max_angle_deg: float = 60.0
    ground_min_coverage: float = 0.5
    join_tol_px: float = 2.0
    join_gap_frac: float = 0.1
    piecewise: bool = True
    tolerance_px: float = 1.0
    tolerance_rel: float = 0.05
    certainty_shape: CertaintyShape = CertaintyShape.TRIANGULAR
    free_threshold: float = 0.5
    obstacle_cluster_px: float = 1.5
    obstacle_tolerance_px: float = 1.0
    obstacle_min_fill: float = 0.5
    obstacle_min_width_frac: float = 0.01
    obstacle_max_gap_frac: float = 0.01
    obstacle_min_disparity_px: float = 1.0
    focal_px: float | None = None
    baseline_m: float | None = None

    def __post_init__(self) -> None:
        check_range("max_disparity_px", self.max_disparity_px, 0.0, low_open=True)
        check_int("bins_per_px", self.bins_per_px, 1, _MAX_BINS_PER_PX)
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
        check_range("ground_min_coverage", self.ground_min_coverage, 0.0, 1.0)
        check_range("tolerance_px", self.tolerance_px, 0.0, low_open=True)
        check_range("tolerance_rel", self.tolerance_rel, 0.0)
        if not isinstance(self.piecewise, bool):
            raise InvalidParameterError("piecewise", "True or False", self.piecewise)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if not isinstance(self.certainty_shape, CertaintyShape):
            allowed = f"one of {[s.value for s in CertaintyShape]}"
            raise InvalidParameterError("certainty_shape", allowed, self.certainty_shape)
        if not isinstance(self.line_finder, LineFinder):
            raise InvalidParameterError("line_finder", f"one of {[f.value for f in LineFinder]}", self.line_finder)
        check_range("peak_rho_bins", self.peak_rho_bins, 0.0)
        check_range("peak_theta_deg", self.peak_theta_deg, 0.0, 90.0)
        check_int("max_peaks", self.max_peaks, 1, 4096)
        check_int("median_cells", self.median_cells, 1, 255)
        if self.median_cells % 2 == 0:
            raise InvalidParameterError("median_cells", "an odd number of cells", self.median_cells)
        for name in ("obstacle_cluster_px", "obstacle_tolerance_px", "obstacle_min_disparity_px"):
            check_range(name, getattr(self, name), 0.0)
        check_range("obstacle_min_fill", self.obstacle_min_fill, 0.0, 1.0, low_open=True)
        for name in ("obstacle_min_width_frac", "obstacle_max_gap_frac"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        for name in ("focal_px", "baseline_m"):
            if getattr(self, name) is not None:
                check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)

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
        5 degrees on KITTI's rig (B = 0.54 m, h = 1.65 m), where it was tuned;
        ``bins_per_px = round(k_KITTI / k)`` (at least 1), so that the
        ground line has about KITTI's 0.33 columns per row in the histogram
        image, whose angles, widths and distances the other settings (Hough,
        merge, refit) were tuned in: a head-mounted pair's 0.08 px per row
        gets 4 bins per px (with 1 the paper's peak picking finds a ground 8 %
        too shallow at 240 rows, and its free mask moves by 9 % between 240
        and 480 rows); and ``baseline_m`` (the obstacles' sizes in metres).
        Any other field (``focal_px`` for their distances) can be given in
        `overrides`.
        """
        check_range("baseline_m", baseline_m, 0.0, low_open=True)
        check_range("height_m", height_m, 0.0, low_open=True)
        check_range("pitch_rad", pitch_rad, -math.pi / 2, math.pi / 2, low_open=True, high_open=True)
        slope = baseline_m * math.cos(pitch_rad) / height_m
        overrides.setdefault("obstacle_max_angle_deg", math.degrees(math.atan(0.27 * slope)))
        overrides.setdefault("bins_per_px", int(min(_MAX_BINS_PER_PX, max(1, round(_KITTI_SLOPE_PX_PER_ROW / slope)))))
        overrides.setdefault("baseline_m", float(baseline_m))
        return cls(**overrides)


@dataclass(frozen=True)
class VDisparityHoughPParams(VDisparityParams):
    """:class:`VDisparityParams` whose line finder is cv2.HoughLinesP by default: the settings of ``vdisparity_houghp``.

    Every field means the same as in :class:`VDisparityParams`; only the
    default of `line_finder` differs (HOUGH_P, ours, instead of the
    paper's PEAKS), so that the two registrations can be compared side by
    side (``workbench compare --methods vdisparity,vdisparity_houghp``).
    """

    line_finder: LineFinder = LineFinder.HOUGH_P


_DEFAULT_PARAMS = VDisparityParams()  # frozen, so one shared instance is safe


def params_for_rig(rig: Rig) -> VDisparityParams:
    """The obstacle/ground split of the rig's expected ground slope, on its matcher range, with its
    focal length and baseline for the obstacles' distances and sizes (:meth:`VDisparityParams.for_rig`)."""
    return _for_rig(VDisparityParams, rig)


def params_for_rig_houghp(rig: Rig) -> VDisparityHoughPParams:
    """:func:`params_for_rig` for ``vdisparity_houghp`` (the HOUGH_P line finder)."""
    return _for_rig(VDisparityHoughPParams, rig)


def _for_rig(cls: type[VDisparityParams], rig: Rig):
    return cls.for_rig(
        baseline_m=rig.baseline_m, height_m=rig.height_m, pitch_rad=rig.pitch_rad,
        max_disparity_px=float(rig.num_disparities), focal_px=float(rig.focal_px),
    )


#: The registered name of the HOUGH_P variant (:func:`houghp_method`).
HOUGHP_NAME = "vdisparity_houghp"


def houghp_method(base: Method) -> Method:
    """The registration of ``vdisparity_houghp``: `base` (the ``vdisparity`` one) with the HOUGH_P line finder.

    The same detector, search space and paper, with
    :class:`VDisparityHoughPParams` as settings (its results are named
    ``vdisparity_houghp``), so that ``workbench compare --methods
    vdisparity,vdisparity_houghp`` scores the paper's peak picking against
    cv2.HoughLinesP. Registered after ``vdisparity`` by
    :mod:`freepath.detectors`.
    """
    return dataclasses.replace(
        base,
        name=HOUGHP_NAME,
        function=_detect_houghp,
        params_type=VDisparityHoughPParams,
        summary=base.summary + " (cv2.HoughLinesP instead of the paper's peak picking)",
        for_rig=params_for_rig_houghp,
    )


def _detect_houghp(disparity, *, params: VDisparityHoughPParams | None = None, image=None) -> VDisparityResult:
    """:func:`detect_vdisparity` with :class:`VDisparityHoughPParams` (the image is not used)."""
    params = VDisparityHoughPParams() if params is None else params
    if not isinstance(params, VDisparityHoughPParams):
        raise InvalidParameterError("params", "a VDisparityHoughPParams or None", params)
    return detect_vdisparity(disparity, params=params)


class LineClass(enum.IntEnum):
    """Class ids of the logged lines and ground profile (``/methods/vdisparity/lines``, ``.../ground_profile``)."""

    GROUND = 1
    OBSTACLE = 2
    OTHER = 3
    GROUND_PROFILE = 4


_LINE_CLASSES = {LineKind.GROUND: LineClass.GROUND, LineKind.OBSTACLE: LineClass.OBSTACLE, LineKind.OTHER: LineClass.OTHER}
#: The legend of the lines, shared at the method's root by the lines and the ground profile.
LINE_LEGEND = (
    ProductClass(LineClass.GROUND, "ground", (40, 200, 90, 255)),
    ProductClass(LineClass.OBSTACLE, "obstacle", (230, 60, 50, 255)),
    ProductClass(LineClass.OTHER, "other", (120, 140, 255, 255)),
    ProductClass(LineClass.GROUND_PROFILE, "ground profile", (255, 210, 0, 255)),
)
_VIEW = "v-disparity (row x disparity bin)"


def profile_pieces(profile: np.ndarray, bins_per_px: float) -> list[np.ndarray]:
    """The ground profile as polylines (x = bin column, y = row, at cell centres), split where it is NaN."""
    rows = np.flatnonzero(np.isfinite(profile))
    points = np.stack([profile[rows] * np.float32(bins_per_px) + 0.5, rows + 0.5], axis=1).astype(np.float32)
    pieces = np.split(points, np.flatnonzero(np.diff(rows) > 1) + 1)
    return [piece for piece in pieces if len(piece) > 1]  # a strip needs two points


@dataclass(frozen=True)
class Obstacle:
    """One obstacle: a cluster of obstacle lines and the pixels of its disparity (section 3, figure 8).

    Attributes
    ----------
    box_px : (float, float, float, float)
        ``(x_min, y_min, x_max, y_max)`` in disparity-map pixels, at pixel
        edges: it covers columns ``x_min .. x_max - 1`` and rows ``y_min ..
        y_max - 1``.
    disparity_px : float
        Mean disparity of its pixels, px.
    distance_m : float
        Depth along the optical axis, ``focal_px * baseline_m /
        disparity_px``, metres; NaN when the settings lack either.
    width_px, height_px : float
        Size of the box, pixels.
    width_m, height_m : float
        Its size facing the camera, ``size_px * baseline_m / disparity_px``
        (metres at the obstacle's depth); NaN without ``baseline_m``.
    pixels : int
        Pixels of the box within ``obstacle_tolerance_px`` of its disparity.
    """

    box_px: tuple[float, float, float, float]
    disparity_px: float
    distance_m: float
    width_px: float
    height_px: float
    width_m: float
    height_m: float
    pixels: int

    @property
    def label(self) -> str:
        """Its distance (``"4.50 m"``), or its disparity (``"d 23.1 px"``) without a rig."""
        if math.isfinite(self.distance_m):
            return f"{self.distance_m:.2f} m"
        return f"d {self.disparity_px:.1f} px"


class ObstacleClass(enum.IntEnum):
    """Class id of the logged obstacle boxes (``/stereo/left/image/vdisparity_obstacles``)."""

    OBSTACLE = 1


OBSTACLE_LEGEND = (ProductClass(ObstacleClass.OBSTACLE, "obstacle", (255, 120, 0, 255)),)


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
    obstacles : tuple of Obstacle
        The obstacles, nearest (largest disparity) first.
    """

    method: str = "vdisparity"
    vdisparity: np.ndarray
    binary: np.ndarray
    lines: np.ndarray
    line_kinds: tuple[LineKind, ...]
    line_support: np.ndarray
    ground_profile: np.ndarray
    ground_line: GroundLine | None
    obstacles: tuple[Obstacle, ...] = ()

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The v-disparity image (``vdisparity``), its lines (``lines``) and the ground profile
        (``ground_profile``) in its coordinates, placed with the settings' ``bins_per_px``; the
        obstacles' boxes over the left image (``obstacles``), labelled with their distance."""
        settings = params if isinstance(params, VDisparityParams) else _DEFAULT_PARAMS
        # (row0, col0, row1, col1) -> strips of (x, y) points, at the centres of the cells.
        strips = np.asarray(self.lines, dtype=np.float32).reshape(-1, 2, 2)[:, :, ::-1] + np.float32(0.5)
        kinds = np.array([_LINE_CLASSES[kind] for kind in self.line_kinds], dtype=np.uint16)
        pieces = profile_pieces(self.ground_profile, settings.bins_per_px)
        profile_ids = np.full(len(pieces), LineClass.GROUND_PROFILE, dtype=np.uint16)
        return (
            Product("vdisparity", ProductKind.COUNTS, self.vdisparity, label="v-disparity", group=_VIEW),
            Product("lines", ProductKind.LINE_STRIPS, strips, label="v-disparity lines", group=_VIEW,
                    class_ids=kinds, legend=LINE_LEGEND, legend_at=""),
            Product("ground_profile", ProductKind.LINE_STRIPS, pieces, label="ground profile", group=_VIEW,
                    class_ids=profile_ids, legend=LINE_LEGEND, legend_at=""),
            Product("obstacles", ProductKind.BOXES_2D, np.array([o.box_px for o in self.obstacles], np.float32),
                    label="obstacles", labels=tuple(o.label for o in self.obstacles),
                    class_ids=np.full(len(self.obstacles), ObstacleClass.OBSTACLE, np.uint16), legend=OBSTACLE_LEGEND),
        )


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
        binarisation, the lines, their kinds, the ground profile and line,
        and the obstacles (:func:`find_obstacles`). Its ``method`` is
        ``vdisparity_houghp`` with :class:`VDisparityHoughPParams`.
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
    set; the Canny edges of that binary image vote in a Hough accumulator
    whose peaks are picked with their neighbourhood suppressed
    (:func:`hough_accumulator`, :func:`pick_peaks`), each peak's line is
    median-filtered along its length over the binary image and re-binarised
    into segments (:func:`median_rebinarise`, :func:`line_runs`; section
    3.3, steps 2 to 5), or (``line_finder = HOUGH_P``) cv2.HoughLinesP gives
    the segments; segments whose
    angles differ by at most ``merge_angle_tol_deg`` and whose ends lie within
    ``merge_distance_tol_bins`` of each other's line are merged (section 3.3),
    and each merged line is refitted by weighted least squares ``c = a v + e``
    to the binary cells within that band, then within ``fit_band_bins``
    (weights ``V``, capped near their median so that a crossing line cannot
    tilt the fit); a second merge joins the refitted duplicates. A line is an
    obstacle when ``atan |a / b| <= obstacle_max_angle_deg``; the ground
    profile ``g(v)`` starts from the oblique line with ``a > 0``, a set cell
    near at least ``ground_min_coverage`` of its rows and the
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
    disp = check_disparity(disparity)  # not copied: only read
    vdisp = _histogram(disp, params.n_bins, params.bins_per_px) if disp.dtype == np.float32 else None
    if vdisp is None:  # another dtype, or negative values to be made invalid
        disp = as_disparity(disp)
        vdisp = _histogram(disp, params.n_bins, params.bins_per_px)
    n_rows, n_cols = disp.shape
    top = first_roi_row(n_rows, params.roi)
    binary = _binarise(vdisp, n_cols, params)
    lines, kinds, support = np.zeros((0, 4), np.float32), (), np.zeros(0, np.float32)
    profile = np.full(n_rows, np.nan, dtype=np.float32)
    ground: GroundLine | None = None
    if not vdisp[top:].any():
        warn_no_valid("vdisparity")
    else:
        weights = _Weights.build(vdisp, binary, params)
        lines, support = _find_lines(weights, binary, params)
        kinds, profile, ground = _ground_profile(lines, weights, params)
        if ground is None:
            warnings.warn(
                "vdisparity: no ground line in the v-disparity image; certainty is 0 everywhere",
                FreepathWarning,
                stacklevel=2,
            )
    certainty, free = _certainty(disp, profile if ground is not None else None, top, params)
    return VDisparityResult(
        method=HOUGHP_NAME if isinstance(params, VDisparityHoughPParams) else "vdisparity",
        certainty=certainty,
        free=free,
        roi=roi_mask(disp.shape, params.roi),
        vdisparity=vdisp,
        binary=binary,
        lines=lines,
        line_kinds=kinds,
        line_support=support,
        ground_profile=profile,
        ground_line=ground,
        obstacles=find_obstacles(disp, free, lines, kinds, support, profile, params=params),
    )


def _histogram(disp: np.ndarray, n_bins: int, bins_per_px: int) -> np.ndarray | None:
    """(H, n_bins) float32 v-disparity counts, or None when `disp` holds a negative value.

    `disp` is float32 with NaN or +inf = invalid: both fall in the overflow
    column, exactly as NaN alone does after as_disparity (which turns +inf
    into NaN). Negative values (-inf included) must be made NaN first; they
    are found on the way (:func:`_bins`). Each pixel's bin is ``floor(bins_per_px
    * d + 0.5)``, ``n_bins`` for the invalid and out-of-range disparities, which
    are not counted. The map is binned in blocks of rows, so that the
    temporaries stay small (full-size ones cost fresh memory pages on every
    call). With fewer than 256 bins (the usual case) each block is counted by
    one two-channel cv2.calcHist on uint8 (row in the block, bin), OpenCV's
    table-driven 8-bit path (:func:`_count_bins_u8`); otherwise by
    cv2.calcHist on uint16 codes ``row * (n_bins + 1) + bin``
    (:func:`_count_rows`), or by np.bincount over the whole map when a single
    row's codes do not fit in uint16.
    """
    n_rows, n_cols = disp.shape
    stride = n_bins + 1
    if stride > _UINT16_CODES:
        code = _bins(disp, n_bins, bins_per_px, np.empty(disp.shape, np.float32))
        if code is None:
            return None
        index = _codes(code, np.empty(disp.shape, np.intp))
        index += (np.arange(n_rows) * stride)[:, None]
        counts = np.bincount(index.ravel(), minlength=n_rows * stride).astype(np.float32)
        return np.ascontiguousarray(counts.reshape(n_rows, stride)[:, :n_bins])
    small = stride <= 256
    counts = np.empty((n_rows, n_bins), np.float32)
    block_rows = max(1, min(_BLOCK_PX // n_cols, 256 if small else _UINT16_CODES // stride))
    code = np.empty((min(block_rows, n_rows), n_cols), np.float32)
    index = np.empty(code.shape, np.uint8 if small else np.uint16)
    if small:  # the row channel of the 2-D histogram: each pixel's row in its block
        rows = np.empty(code.shape, np.uint8)
        rows[:] = np.arange(len(code), dtype=np.uint8)[:, None]
    for top in range(0, n_rows, block_rows):
        part = disp[top : top + block_rows]
        block = _bins(part, n_bins, bins_per_px, code[: len(part)])
        if block is None:
            return None
        if small:
            counts[top : top + len(part)] = _count_bins_u8(block, n_bins, rows[: len(part)], index[: len(part)])
        else:
            counts[top : top + len(part)] = _count_rows(block, stride, index[: len(part)])[:, :n_bins]
    return counts


def _count_bins_u8(code: np.ndarray, n_bins: int, rows: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(h, n_bins) float32 counts, per row of the (h, W) `code` of :func:`_bins`, of its bins below `n_bins` (< 256).

    `rows` (h, W) uint8 holds each pixel's row; `index` is uint8 scratch.
    """
    _codes(code, index)  # bins in [0, n_bins]: uint8
    h = len(code)
    return cv2.calcHist([rows, index], [0, 1], None, [h, n_bins], [0, h, 0, n_bins])


_UINT16_CODES = 65536
_BLOCK_PX = 1 << 17  # pixels per block of _histogram: 0.5 MB of float32 codes


def _bins(disp: np.ndarray, n_bins: int, bins_per_px: int, out: np.ndarray) -> np.ndarray | None:
    """``fmin(bins_per_px d, n_bins - 0.5)`` in `out` (float32; NaN gives n_bins - 0.5), or None if some d < 0.

    Adding 0.5 (in float32) and truncating gives the bin ``min(floor(b d +
    0.5), n_bins)``; the callers add it on the way to their integer codes
    (:func:`_codes`). fmin maps NaN to its bound, so that no NaN is left to
    hide a negative value from the minimum.
    """
    if bins_per_px != 1:
        np.multiply(disp, np.float32(bins_per_px), out=out)
        np.fmin(out, np.float32(n_bins - 0.5), out=out)
    else:
        np.fmin(disp, np.float32(n_bins - 0.5), out=out)
    if out.min() < 0:
        return None
    return out


def _codes(binned: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The integer bins ``floor(binned + 0.5)`` of :func:`_bins`'s output, written to the integer `out`.

    One pass: the float32 sum is cast (truncated: it is positive) as it is stored.
    """
    return np.add(binned, np.float32(0.5), out=out, casting="unsafe")


def _count_rows(code: np.ndarray, stride: int, index: np.ndarray) -> np.ndarray:
    """(h, stride) float32 counts, per row of the (h, W) `code` of :func:`_bins`, of its bins; `index` is scratch.

    cv2.calcHist gets the codes transposed, so that consecutive increments
    hit different rows' bins: in row order most neighbours share a bin and
    each increment waits for the previous one (two to three times slower).
    """
    n_rows = len(code)
    _codes(code, index)
    index += _row_offsets(n_rows, stride)
    size = n_rows * stride
    return cv2.calcHist([cv2.transpose(index)], [0], None, [size], [0, size]).reshape(n_rows, stride)


@functools.lru_cache(maxsize=32)
def _row_offsets(n_rows: int, stride: int) -> np.ndarray:
    """(n_rows, 1) uint16 code offsets ``row * stride``."""
    offsets = (np.arange(n_rows) * stride).astype(np.uint16)[:, None]
    offsets.flags.writeable = False  # cached and shared between calls
    return offsets


def _binarise(vdisp: np.ndarray, n_cols: int, params: VDisparityParams) -> np.ndarray:
    """Cells with enough pixels, absolutely and relative to their row's peak."""
    floor = max(1.0, params.min_count_frac * n_cols)
    row_peak = cv2.transpose(vdisp).max(axis=0)  # a column reduction, much faster than along the rows
    return vdisp >= np.maximum(params.row_max_frac * row_peak, floor)[:, None]


class _Weights(NamedTuple):
    """The v-disparity image masked by the binary image, float64, in a frame of zeros.

    ``framed[frame + row, frame + col]`` is the count of cell ``(row, col)``
    when it is set in the binary image, 0 otherwise and on the `frame` cells
    around the image, so that the band fits read cells beyond the image
    as 0 instead of testing the bounds.
    """

    framed: np.ndarray
    frame: int

    @classmethod
    def build(cls, vdisp: np.ndarray, binary: np.ndarray, params: VDisparityParams) -> _Weights:
        # wide enough for every band of the fits (see _band_cells)
        frame = 2 * _band_span(max(params.merge_distance_tol_bins, params.fit_band_bins)) + 1
        n_rows, n_bins = vdisp.shape
        framed = np.zeros((n_rows + 2 * frame, n_bins + 2 * frame))
        np.copyto(framed[frame:-frame, frame:-frame], vdisp, where=binary)
        return cls(framed, frame)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, n_bins) of the v-disparity image."""
        return self.framed.shape[0] - 2 * self.frame, self.framed.shape[1] - 2 * self.frame


def _find_lines(weights: _Weights, binary: np.ndarray, params: VDisparityParams) -> tuple[np.ndarray, np.ndarray]:
    """Canny, then segments by the chosen line finder, then merge, refit, merge.

    The second merge joins lines the first left apart because Hough's
    quantised angles put them just outside the tolerances; a merged line keeps
    the largest support of its members. Returns (n, 4) float32 lines sorted by
    support and their (n,) float32 support. `weights` is the v-disparity
    image masked by `binary`.
    """
    edges = cv2.Canny(binary.view(np.uint8) * np.uint8(255), params.canny_low, params.canny_high)
    if params.line_finder is LineFinder.HOUGH_P:
        segments = _segments_houghp(edges, params)
    else:
        segments = _segments_peaks(edges, binary, params)
    if len(segments) == 0:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.float32)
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


def _votes_threshold(n_rows: int, params: VDisparityParams) -> int:
    return max(2, round(params.hough_votes_frac * n_rows))


def _segments_houghp(edges: np.ndarray, params: VDisparityParams) -> np.ndarray:
    """(n, 4) float64 segments ``(row0, col0, row1, col1)`` of cv2.HoughLinesP on the edge image (ours)."""
    n_rows = edges.shape[0]
    found = cv2.HoughLinesP(
        edges,
        rho=params.hough_rho_bins,
        theta=math.radians(params.hough_theta_deg),
        threshold=_votes_threshold(n_rows, params),
        minLineLength=max(2.0, params.min_line_length_frac * n_rows),
        maxLineGap=params.max_line_gap_frac * n_rows,
    )
    if found is None or found.size == 0:
        return np.zeros((0, 4))
    return found.reshape(-1, 4)[:, [1, 0, 3, 2]].astype(np.float64)


def _segments_peaks(edges: np.ndarray, binary: np.ndarray, params: VDisparityParams) -> np.ndarray:
    """(n, 4) float64 segments of the paper's line finder (section 3.3, steps 2 to 5).

    The Hough accumulator of the edge image, its cells below the threshold
    set to zero, its peaks picked one by one with their neighbourhood taken
    out (:func:`pick_peaks`), each peak's line median-filtered along its
    length over the binary image and re-binarised (:func:`median_rebinarise`),
    its runs of set cells the segments (:func:`line_runs`).
    """
    n_rows = edges.shape[0]
    accumulator, rho_step, theta_step = hough_accumulator(
        edges, rho_step=params.hough_rho_bins, theta_step_rad=math.radians(params.hough_theta_deg)
    )
    peaks = pick_peaks(
        accumulator,
        threshold=_votes_threshold(n_rows, params),
        rho_radius=round(params.peak_rho_bins / rho_step),
        theta_radius=round(math.radians(params.peak_theta_deg) / theta_step),
        max_peaks=params.max_peaks,
    )
    if len(peaks) == 0:
        return np.zeros((0, 4))
    rho, theta = _peak_lines(peaks, accumulator.shape, rho_step, theta_step)
    on, x, y = median_rebinarise(binary, rho, theta, size=params.median_cells)
    return line_runs(
        on, x, y,
        min_length=max(2.0, params.min_line_length_frac * n_rows),
        max_gap=params.max_line_gap_frac * n_rows,
    )


def hough_accumulator(edges: np.ndarray, *, rho_step: float = 1.0, theta_step_rad: float = math.pi / 180):
    """The Hough accumulator of the set pixels of `edges` (section 3.3, steps 2 and 3), by vectorised voting.

    Parameters
    ----------
    edges : (H, W) ndarray
        Non-zero = an edge pixel, at ``x = column``, ``y = row``.
    rho_step : float
        Distance resolution, pixels.
    theta_step_rad : float
        Angle resolution, radians.

    Returns
    -------
    accumulator : (n_theta, n_rho) int32 ndarray
        Votes of the line ``x cos(theta) + y sin(theta) = rho`` with
        ``theta = -pi/2 + i theta_step`` (i < n_theta = round(pi / step),
        so theta in [-pi/2, pi/2): vertical lines, the obstacles, lie in
        the middle, away from the wrap-around) and ``rho = (j - c) rho_step``,
        ``c = (n_rho - 1) / 2``: the accumulator's size follows from the
        image's diagonal, as the paper's step 2 says.
    rho_step, theta_step : float
        The resolutions actually used (theta_step = pi / n_theta).
    """
    n_rows, n_cols = edges.shape
    n_theta = max(1, round(math.pi / theta_step_rad))
    theta_step = math.pi / n_theta
    half = math.ceil(math.hypot(n_rows - 1, n_cols - 1) / rho_step)
    n_rho = 2 * half + 1
    theta = -math.pi / 2 + theta_step * np.arange(n_theta)
    y, x = np.nonzero(edges)
    xs, ys = x.astype(np.float32), y.astype(np.float32)
    cos, sin = (np.cos(theta) / rho_step).astype(np.float32)[:, None], (np.sin(theta) / rho_step).astype(np.float32)[:, None]
    accumulator = np.empty((n_theta, n_rho), np.int32)
    # each angle's row of cells, and + 0.5 so that truncating the (positive) sum rounds it
    offsets = (np.arange(n_theta) * n_rho + half + 0.5).astype(np.float32)[:, None]
    # in blocks of angles, so that the (angles, points) votes stay in cache; cv2.calcHist counts
    # floor(cell - first cell of the block), the truncation of the positive cell, without an integer copy
    block = max(1, min(n_theta, _VOTES_PER_BLOCK // max(1, len(x))))
    buffers = np.empty((2, block, len(x)), np.float32)
    for start in range(0, n_theta, block):
        k = min(block, n_theta - start)
        cells, term = buffers[0, :k], buffers[1, :k]
        np.multiply(cos[start : start + k], xs, out=cells)
        cells += np.multiply(sin[start : start + k], ys, out=term)
        cells += offsets[start : start + k]
        first, size = start * n_rho, k * n_rho
        votes = cv2.calcHist([cells.reshape(1, -1)], [0], None, [size], [first, first + size])
        accumulator[start : start + k] = votes.reshape(k, n_rho)
    return accumulator, rho_step, theta_step


_VOTES_PER_BLOCK = 1 << 14  # votes cast at once by hough_accumulator


def pick_peaks(
    accumulator: np.ndarray, *, threshold: float, rho_radius: int, theta_radius: int, max_peaks: int = 64
) -> np.ndarray:
    """The paper's peak picking with neighbourhood suppression (section 3.3, steps 3 and 4).

    Cells below `threshold` are set to zero; then, repeatedly, the largest
    cell is recorded and the cells within `theta_radius` rows and
    `rho_radius` columns of it are set to zero, until the accumulator is
    zero or `max_peaks` are recorded.

    Parameters
    ----------
    accumulator : (n_theta, n_rho) ndarray
        As :func:`hough_accumulator` lays it out: theta from -pi/2, rho
        symmetric about the middle column. A neighbourhood that wraps past
        either end of theta continues at the other end with rho mirrored
        (the line ``(theta + pi, -rho)`` is the line ``(theta, rho)``).
    threshold : float
        Votes below it are no line.
    rho_radius, theta_radius : int
        Half-widths of the neighbourhood, cells.
    max_peaks : int

    Returns
    -------
    (n, 3) intp ndarray
        ``(theta index, rho index, votes)`` of each peak, in the order picked
        (most votes first; ties in row-major order).
    """
    acc = np.where(accumulator >= threshold, accumulator, 0)
    n_theta, n_rho = acc.shape
    # each row's largest cell, updated for the rows a suppression touches: the largest
    # cell of the accumulator is then found in two short argmax (first row, then first
    # column on ties, as a row-major argmax of the whole accumulator would)
    row_max = acc.max(axis=1)
    peaks = []
    while len(peaks) < max_peaks:
        t = int(row_max.argmax())
        votes = int(row_max[t])
        if votes <= 0:
            break
        r = int(acc[t].argmax())
        peaks.append((t, r, votes))
        _suppress(acc, row_max, t, r, rho_radius, theta_radius)
    return np.array(peaks, dtype=np.intp).reshape(-1, 3)


def _suppress(acc: np.ndarray, row_max: np.ndarray, t: int, r: int, rho_radius: int, theta_radius: int) -> None:
    """Zero the neighbourhood of peak (t, r) in `acc` and update `row_max` for its rows, in place.

    The rows within the accumulator are one block of cells, zeroed by one
    slice; rows past either end of theta continue at the other end with rho
    mirrored (``r -> n_rho - 1 - r``).
    """
    n_theta, n_rho = acc.shape
    lo, hi = t - theta_radius, t + theta_radius + 1
    if hi - lo > n_theta:  # the neighbourhood wraps onto itself: row by row
        for shifted in range(lo, hi):
            row, centre = shifted % n_theta, r if 0 <= shifted < n_theta else n_rho - 1 - r
            acc[row, max(0, centre - rho_radius) : centre + rho_radius + 1] = 0
            row_max[row] = acc[row].max()
        return
    blocks = [(max(0, lo), min(n_theta, hi), r)]
    mirrored = n_rho - 1 - r
    if lo < 0:
        blocks.append((n_theta + lo, n_theta, mirrored))
    if hi > n_theta:
        blocks.append((0, hi - n_theta, mirrored))
    for first, last, centre in blocks:
        acc[first:last, max(0, centre - rho_radius) : centre + rho_radius + 1] = 0
        row_max[first:last] = acc[first:last].max(axis=1)


def _peak_lines(peaks: np.ndarray, shape: tuple[int, int], rho_step: float, theta_step: float):
    """(rho px, theta rad) of each peak of an accumulator of `shape` laid out as :func:`hough_accumulator`'s."""
    half = (shape[1] - 1) // 2
    return (peaks[:, 1] - half) * rho_step, -math.pi / 2 + peaks[:, 0] * theta_step


def median_rebinarise(binary: np.ndarray, rho: np.ndarray, theta: np.ndarray, *, size: int = 5):
    """Each line drawn over the binary image, median-filtered along it and re-binarised (section 3.3, step 5).

    Every line ``x cos(theta) + y sin(theta) = rho`` is sampled at unit
    steps over the image, the lines in the order given (the peaks' order,
    most votes first); a sample is set when a set cell of `binary` lies
    within one cell of it across the line (the peak's line lies on one Canny
    edge of a line that may be a cell or two wide; along the line nothing
    is widened, so that the median sees specks and gaps at their size) and
    no earlier line has drawn that cell. A median of `size` samples along the line
    then removes specks and fills gaps of up to ``size // 2`` samples; on
    0/1 values the median is 0 or 1 itself, the re-binarised image.

    The paper gives neither the median's shape nor what the drawn lines
    share. A square median would erase a line one cell wide, hence the
    median along the line. Without the first-come rule the infinite line of
    a weaker peak, a few degrees off a stronger one, reads the stronger
    line's cells as its own and bridges it to a third structure (in the
    analytic scene with sky at zero disparity, the sky column and the
    road's far end became one false ground piece). Taking every set cell
    near a drawn line instead (not only the cells drawn) does worse on
    KITTI's thick road bands (mean IoU 0.455 against 0.520): a strong line
    across the band takes the road's cells.

    Parameters
    ----------
    binary : (H, W) bool ndarray
    rho : (n,) float ndarray, pixels
    theta : (n,) float ndarray, radians
    size : int
        Odd length of the median, samples.

    Returns
    -------
    on : (n, m) bool ndarray
        The re-binarised samples of each line (False outside the image).
    x, y : (n, m) float64 ndarray
        Where the samples lie (column, row).
    """
    n_rows, n_cols = binary.shape
    t = _line_steps(n_rows, n_cols, rho, theta)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x = rho[:, None] * cos - t * sin
    y = rho[:, None] * sin + t * cos
    col, row = np.rint(x).astype(np.int32), np.rint(y).astype(np.int32)
    inside = (col.view(np.uint32) < n_cols) & (row.view(np.uint32) < n_rows)  # negative: huge unsigned
    # the binary image in a frame of zeros, read at indices clipped to the frame: no bounds tests
    framed = np.zeros((n_rows + 2, n_cols + 2), np.uint8)
    framed[1:-1, 1:-1] = binary
    flat, stride = framed.ravel(), n_cols + 2
    samples = np.zeros(x.shape, np.uint8)
    for step in (-1.0, 0.0, 1.0):  # one cell either side, across the line (normal (cos, sin))
        c = col if step == 0 else np.rint(x + step * cos).astype(np.int32)
        r = row if step == 0 else np.rint(y + step * sin).astype(np.int32)
        index = np.clip(r, -1, n_rows)
        index += 1
        index *= stride
        index += np.clip(c, -1, n_cols)
        index += 1
        samples |= flat[index]
    samples &= inside
    _first_line_draws(samples, row * n_cols + col, n_rows * n_cols)
    # the median of 0/1 samples is their majority: a running sum
    pad = size // 2
    padded = np.zeros((len(samples), samples.shape[1] + size), np.uint8)
    padded[:, pad + 1 : pad + 1 + samples.shape[1]] = samples
    running = np.cumsum(padded, axis=1, dtype=np.int32)
    window = running[:, size:] - running[:, :-size]
    on = (2 * window > size) & inside
    return on, x, y


def _line_steps(n_rows: int, n_cols: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(n, m) float64 integer steps ``t`` along each line ``(rho cos - t sin, rho sin + t cos)`` that cover its cells.

    Each line's steps start at the last integer before it can enter the image
    (``x`` in ``[-1, W]`` and ``y`` in ``[-1, H]``, a cell of margin) and run
    for the longest line's count; steps off the image are sampled too (they
    read nothing). The same samples as a line's whole length would give.
    """
    half = math.ceil(math.hypot(n_rows, n_cols)) + 1
    if len(rho) == 0:
        return np.zeros((0, 1))
    cos, sin = np.cos(theta), np.sin(theta)
    lo, hi = np.full(len(rho), -float(half)), np.full(len(rho), float(half))
    for along, across, bound in ((-sin, rho * cos, n_cols), (cos, rho * sin, n_rows)):
        # along * t + across within [-1, bound]
        moving = along != 0
        ends = (np.array([[-1.0], [float(bound)]]) - across[moving]) / along[moving]
        lo[moving] = np.maximum(lo[moving], ends.min(axis=0))
        hi[moving] = np.minimum(hi[moving], ends.max(axis=0))
    lo, hi = np.clip(np.floor(lo) - 1, -half, half), np.clip(np.ceil(hi) + 1, -half, half)
    count = max(1, int((hi - lo).max()) + 1)
    return lo[:, None] + np.arange(count, dtype=np.float64)


def _first_line_draws(samples: np.ndarray, cells: np.ndarray, n_cells: int) -> None:
    """Clear, in place, the set samples of a cell that an earlier line (row of `samples`) has set too.

    `cells` (n, m) is each sample's flat cell index, below `n_cells`; each
    cell's owner is the smallest line that sets it.
    """
    line, position = np.nonzero(samples)
    cell = cells[line, position]
    # small owners (max_peaks <= 4096 lines), so that the per-cell array stays in cache
    kind = np.int16 if len(samples) < np.iinfo(np.int16).max else np.intp
    line = line.astype(kind)
    owner = np.full(n_cells, len(samples), kind)
    np.minimum.at(owner, cell, line)
    later = owner[cell] != line
    samples[line[later], position[later]] = 0


def line_runs(on: np.ndarray, x: np.ndarray, y: np.ndarray, *, min_length: float, max_gap: float) -> np.ndarray:
    """The runs of set samples along each line as segments: gaps up to `max_gap` bridged, shorter than `min_length` dropped.

    `on`, `x`, `y` are (n, m), as :func:`median_rebinarise` returns them
    (samples one unit apart). Returns (k, 4) float64 ``(row0, col0, row1,
    col1)`` at the runs' first and last samples.
    """
    line, start, stop = _runs(on, max_gap)
    keep = stop - start >= min_length
    line, start, stop = line[keep], start[keep], stop[keep]
    return np.stack([y[line, start], x[line, start], y[line, stop], x[line, stop]], axis=1).reshape(-1, 4)


def _runs(on: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, first, last) index of each run of True along the rows of the 2-D `on`, across gaps of at most `max_gap`."""
    padded = np.zeros((on.shape[0], on.shape[1] + 2), np.int8)  # a False either side of each row
    padded[:, 1:-1] = on
    edges = padded[:, 1:] - padded[:, :-1]
    line, start = np.nonzero(edges == 1)
    stop = np.nonzero(edges == -1)[1] - 1  # the last set sample; runs come in the same (row, start) order
    # a run continues the previous one on its row across a gap of at most max_gap
    joined = np.zeros(len(line), bool)
    joined[1:] = (line[1:] == line[:-1]) & (start[1:] - stop[:-1] - 1 <= max_gap)
    first = np.flatnonzero(~joined)
    last = np.append(first[1:], len(line))[: len(first)] - 1  # none without runs
    return line[first], start[first], stop[last]


def _runs_1d(on: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) index of each run of True in the 1-D `on`, across gaps of at most `max_gap` (as :func:`_runs`)."""
    index = np.flatnonzero(on)
    if len(index) == 0:
        return index, index
    ends = np.flatnonzero(np.diff(index) > max_gap + 1)  # where a run ends before the last one
    return index[np.concatenate([[0], ends + 1])], index[np.append(ends, len(index) - 1)]


_SWAP = [1, 0, 3, 2]  # (row0, col0, row1, col1) <-> (col0, row0, col1, row1)


def _orient(segments: np.ndarray) -> np.ndarray:
    """Segments with row0 <= row1 (and col0 <= col1 for horizontal ones)."""
    flip = (segments[:, 2] < segments[:, 0]) | ((segments[:, 2] == segments[:, 0]) & (segments[:, 3] < segments[:, 1]))
    return np.where(flip[:, None], segments[:, [2, 3, 0, 1]], segments)


def _merge(segments: np.ndarray, params: VDisparityParams, priority: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy merge of near-collinear segments, highest `priority` first (section 3.3).

    Segment j joins seed i when their directions differ by at most
    ``merge_angle_tol_deg`` and both ends of j lie within
    ``merge_distance_tol_bins`` of the line of i. The pairwise test is
    vectorised (:func:`_close_pairs`), the greedy choice of seeds runs on bit
    masks. A merged line keeps its seed's direction, passes through the
    length-weighted centre of its members' ends and spans their projections.
    Returns the merged lines and the label of each input segment.
    """
    seg = _orient(segments)
    delta = seg[:, 2:] - seg[:, :2]
    length = np.hypot(delta[:, 0], delta[:, 1])
    unit = delta / np.maximum(length, 1e-9)[:, None]
    ends = np.concatenate([seg[:, :2], seg[:, 2:]])  # (2n, 2): the starts, then the ends
    close = _close_pairs(ends, delta, unit, params)
    seeds = _seeds(close, np.argsort(-priority, kind="stable"))
    # a segment belongs to the first seed (in priority order) it is close to
    labels = np.argmax(close[seeds], axis=0)
    n_groups = len(seeds)
    label2 = np.concatenate([labels, labels])
    w2 = np.concatenate([length, length]) + 1e-9
    total = np.bincount(label2, w2, n_groups)
    centre = np.stack([np.bincount(label2, w2 * ends[:, k], n_groups) for k in (0, 1)], axis=1) / total[:, None]
    direction = unit[seeds]
    rel = ends - centre[label2]
    dir2 = direction[label2]
    t = rel[:, 0] * dir2[:, 0] + rel[:, 1] * dir2[:, 1]
    t_min, t_max = np.full(n_groups, np.inf), np.full(n_groups, -np.inf)
    np.minimum.at(t_min, label2, t)
    np.maximum.at(t_max, label2, t)
    merged = np.concatenate([centre + t_min[:, None] * direction, centre + t_max[:, None] * direction], axis=1)
    return _orient(merged), labels


def _close_pairs(ends: np.ndarray, delta: np.ndarray, unit: np.ndarray, params: VDisparityParams) -> np.ndarray:
    """(n, n) bool: segment j may join segment i (row i), the diagonal set.

    `ends` (2n, 2) holds the segments' starts then their ends, `delta` and
    `unit` (n, 2) their direction, unnormalised and normalised.
    """
    n = len(delta)
    angle = np.degrees(np.arctan2(delta[:, 1], delta[:, 0]))
    diff = np.abs(angle[:, None] - angle[None, :])  # in [0, 360]
    # diff % 180, exactly (diff - 180 is exact there), without the slow fmod;
    # 360 becomes 180 instead of 0, which the min below treats alike
    diff = np.where(diff >= 180.0, diff - 180.0, diff)
    parallel = np.minimum(diff, 180.0 - diff) <= params.merge_angle_tol_deg
    # distance of both ends of j to the line of i: (end_j - start_i) . normal_i
    normal_row, normal_col = -unit[:, 1:2], unit[:, 0:1]
    start_row, start_col = ends[:n, 0:1], ends[:n, 1:2]
    dist = np.abs((ends[:, 0] - start_row) * normal_row + (ends[:, 1] - start_col) * normal_col)
    close = parallel & (np.maximum(dist[:, :n], dist[:, n:]) <= params.merge_distance_tol_bins)
    np.fill_diagonal(close, True)
    return close


def _seeds(close: np.ndarray, order: np.ndarray) -> list[int]:
    """Seeds of the greedy merge: in `order`, every segment not close to an earlier seed.

    Each row of `close` becomes a Python int bit mask, so the loop over the
    segments costs a few bit operations each.
    """
    packed = np.packbits(close, axis=1, bitorder="little")
    row_bytes = packed.shape[1]
    rows = packed.tobytes()
    covered, seeds = 0, []
    for seed in order.tolist():
        if not (covered >> seed) & 1:
            seeds.append(seed)
            covered |= int.from_bytes(rows[seed * row_bytes : (seed + 1) * row_bytes], "little")
    return seeds


def _refit(segments: np.ndarray, weights: _Weights, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Refit every line by weighted least squares to the counts in its band.

    Lines with at most three columns per row are fitted as ``col = a row + e``
    over their rows; flatter ones as ``row = a col + e`` over their columns
    (the transposed problem). Returns the refitted segments, trimmed to the
    rows (columns) with support, and the support (sum of counts in the band;
    0 when the band is empty, and the segment is then returned unchanged).
    """
    steep = np.abs(segments[:, 3] - segments[:, 1]) <= 3.0 * np.abs(segments[:, 2] - segments[:, 0])
    if steep.all():  # the usual case: no segment to transpose
        fitted, support = _band_fit(weights, segments, band, transposed=~steep)
        return _orient(fitted), support
    flat = ~steep[:, None]
    local = np.where(flat, _orient(segments[:, _SWAP]), segments)
    fitted, support = _band_fit(weights, local, band, transposed=~steep)
    return _orient(np.where(flat, fitted[:, _SWAP], fitted)), support


def _band_fit(
    weights: _Weights, segments: np.ndarray, band: float, *, transposed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Fit ``col = a row + e`` of each segment to ``weights`` within ``|col - a row - e| <= band``.

    All segments at once (see :func:`_band_cells`); a `transposed` segment
    is given and fitted as ``(col0, row0, col1, row1)``, i.e. on the
    transposed image. Weights are capped at about the median positive count
    of their band (capped twice at the mean), so that a crossing line (the
    road at an obstacle's foot, many pixels per cell) cannot tilt the fit.
    Returns the refitted segments, trimmed to the rows with support, and the
    uncapped support; a segment with an empty band is returned unchanged
    with support 0.
    """
    n = len(segments)
    if n == 0:
        return segments.copy(), np.zeros(0)
    line, first, rows, cols, w, slope, intercept = _band_cells(weights, segments, band, transposed)
    support = np.bincount(line, _cell_sums(w), n)
    # cells with a count per band row: bools summed as bytes, 3 times faster than count_nonzero
    positive = (w > 0).view(np.uint8).sum(0, dtype=np.uint8 if len(w) < 256 else np.intp)
    positive = np.maximum(np.bincount(line, positive, n), 1)
    capped = np.minimum(w, (support / positive)[line])
    capped = np.minimum(w, (np.bincount(line, _cell_sums(capped), n) / positive)[line], out=capped)
    row_w = _cell_sums(capped)
    # summed over (N, S) rows like the other sums (einsum's order depends on the layout)
    wc = np.einsum("ij,ij->i", np.ascontiguousarray(capped.T), np.ascontiguousarray(cols.T))
    moments = (row_w, row_w * rows, wc, row_w * rows * rows, rows * wc)
    s_w, s_r, s_c, s_rr, s_rc = (np.bincount(line, v, n) for v in moments)
    ok = s_w > 0
    s_w = np.where(ok, s_w, 1.0)
    var = s_rr - s_r * s_r / s_w
    fitted = ok & (var > 1e-9 * s_w)
    slope = np.where(fitted, (s_rc - s_r * s_c / s_w) / np.where(fitted, var, 1.0), slope)
    intercept = np.where(ok, (s_c - slope * s_r) / s_w, intercept)
    # first and last supported row of each segment (rows are laid out per segment)
    supported = row_w > 0
    lo = np.minimum.reduceat(np.where(supported, rows, np.iinfo(np.intp).max), first)
    hi = np.maximum.reduceat(np.where(supported, rows, -1), first)
    ends = np.array([lo, hi], dtype=np.float64)
    cols_at_ends = slope * ends + intercept
    out = np.where(ok[:, None], np.stack([ends[0], cols_at_ends[0], ends[1], cols_at_ends[1]], axis=1), segments)
    return out, np.where(ok, support, 0.0)


def _cell_sums(cells: np.ndarray) -> np.ndarray:
    """(N,) sums of the (S, N) cells of each band row, summed as the rows of an (N, S) array would be.

    NumPy sums fewer than 8 numbers one after the other, which is what the
    (much faster) sum over the first axis of the (S, N) layout does; from 8
    on it sums pairwise, so wide bands are summed in the (N, S) layout. The
    sums (hence the fits) do not depend on the layout to the last bit.
    Segment sums use np.bincount, which adds in order too.
    """
    if len(cells) < 8:
        return cells.sum(0)
    return np.ascontiguousarray(cells.T).sum(1)


def _band_cells(weights: _Weights, segments: np.ndarray, band: float, transposed: np.ndarray):
    """The cells of every segment's band, laid end to end.

    Returns ``line`` (N,) the segment of each band row, ``first`` (n,) where
    each segment's rows start, ``rows`` (N,), ``cols`` (S, N) float and the
    weights ``w`` (S, N) of the cells (0 outside the band or the image), plus
    the segments' slope and intercept (col per row). For a `transposed`
    segment rows are image columns and columns image rows.
    """
    n_rows, n_bins = weights.shape
    frame, width = weights.frame, weights.framed.shape[1]
    # rows and columns of a segment's image, steps along them in the flat framed image:
    # the same for all segments unless some are transposed
    geometry = np.array([[n_rows, n_bins, width, 1], [n_bins, n_rows, 1, width]])
    mixed = transposed.any()
    n_along, n_across, step_along, step_across = geometry[transposed.astype(np.intp)].T if mixed else geometry[0]
    r0, r1 = np.minimum(np.maximum([np.floor(segments[:, 0]), np.ceil(segments[:, 2])], 0), n_along - 1).astype(np.intp)
    d_row = segments[:, 2] - segments[:, 0]
    down = d_row > 0
    slope = np.where(down, (segments[:, 3] - segments[:, 1]) / np.where(down, d_row, 1.0), 0.0)
    intercept = segments[:, 1] - slope * segments[:, 0]
    count = r1 - r0 + 1
    line = np.repeat(np.arange(len(segments)), count)
    first = np.cumsum(count) - count
    rows = np.arange(line.size) - (first - r0)[line]
    centre = slope[line] * rows + intercept[line]
    nearest = np.rint(centre)  # within 0.5 of centre
    span = _band_span(band)
    cols = nearest + _band_offsets(span, np.float64)
    distance = np.subtract(cols, centre)
    np.abs(distance, out=distance)  # in place: fewer fresh (S, N) temporaries
    inside = distance <= band
    # A band centred beyond the image by more than its span reads only the
    # frame (2 span + 1 wide), wherever it lies: clip its centre to there.
    if mixed:
        n_across, step_along, step_across = n_across[line], step_along[line], step_across[line]
    nearest = np.minimum(np.maximum(nearest, -span - 1), n_across + span).astype(np.intp)
    centre_index = ((rows + frame) * step_along + (nearest + frame) * step_across).astype(np.int32)
    # int32: the framed image has far fewer than 2**31 cells, and the (S, N) indices take half the memory
    index = centre_index + _band_offsets(span, np.int32) * np.asarray(step_across, np.int32)
    w = np.take(weights.framed.ravel(), index)
    np.multiply(w, inside, out=w)  # counts are >= 0: the same as np.where(inside, w, 0), twice as fast
    return line, first, rows, cols, w, slope, intercept


def _band_span(band: float) -> int:
    """Half-width ``s = ceil(band + 0.5)`` of the columns that may lie within `band` of a centre."""
    return int(math.ceil(band + 0.5))


@functools.lru_cache(maxsize=8)
def _band_offsets(span: int, dtype: type) -> np.ndarray:
    """(2 span + 1, 1) column offsets ``-span .. span`` around a band's centre."""
    offsets = np.arange(-span, span + 1, dtype=dtype)[:, None]
    offsets.flags.writeable = False  # cached and shared between calls
    return offsets


def _ground_profile(lines: np.ndarray, weights: _Weights, params: VDisparityParams):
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
    if candidate.any() and params.ground_min_coverage > 0:
        candidate[candidate] = _coverage(lines[candidate], weights, params.fit_band_bins) >= params.ground_min_coverage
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


def _coverage(lines: np.ndarray, weights: _Weights, band: float) -> np.ndarray:
    """(n,) share of each (steep) line's rows with a set cell within `band` of it."""
    line, _, _, _, w, _, _ = _band_cells(weights, lines.astype(np.float64), band, np.zeros(len(lines), bool))
    covered = (w > 0).any(axis=0)
    return np.bincount(line, covered, len(lines)) / np.maximum(np.bincount(line, minlength=len(lines)), 1)


def _refit_pieces(pieces: np.ndarray, weights: _Weights, params: VDisparityParams) -> np.ndarray:
    """Ground pieces (row0, row1, slope px/row, intercept px) refitted over their spans."""
    spans = _spans(pieces)
    bpp = params.bins_per_px
    ok = spans[:, 1] - spans[:, 0] >= 3.0
    if not ok.any():
        return pieces
    cols = (pieces[:, 2:3] * spans + pieces[:, 3:4]) * bpp
    segments = np.stack([spans[:, 0], cols[:, 0], spans[:, 1], cols[:, 1]], axis=1)[ok]
    fitted, support = _band_fit(weights, segments, params.fit_band_bins, transposed=np.zeros(len(segments), bool))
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
    pieces = geometry.tolist()  # Python floats: the same arithmetic, without NumPy scalars
    candidates = np.flatnonzero(candidate).tolist()  # by support, strongest first
    added = True
    while added:
        added = False
        top = min(chain, key=lambda k: pieces[k][0])
        bottom = max(chain, key=lambda k: pieces[k][1])
        for k in candidates:
            if k in chain:
                continue
            r0, r1, a, e = pieces[k]
            middle = 0.5 * (r0 + r1)
            for end, above in ((top, True), (bottom, False)):
                er0, er1, ea, ee = pieces[end]
                if above and not (middle < er0 and er0 - r1 <= max_gap):
                    continue
                if not above and not (middle > er1 and r0 - er1 <= max_gap):
                    continue
                junction = 0.5 * (er0 + r1) if above else 0.5 * (er1 + r0)
                if abs((a - ea) * junction + (e - ee)) <= params.join_tol_px:
                    chain.append(k)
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


def _certainty(disp: np.ndarray, profile: np.ndarray | None, top: int, params: VDisparityParams):
    """(H, W) float32 certainty and (H, W) bool free; only the roi rows where the profile is defined are computed.

    With `profile` None (no ground line) both are 0 everywhere. The rows
    computed are written in place, without temporaries. `disp` may hold
    +inf as well as NaN (a float32 map is read uncopied): both give
    certainty 0, as do the NaN of undefined profile rows.
    """
    defined = np.flatnonzero(np.isfinite(profile[top:])) if profile is not None else ()
    if len(defined) == 0:
        return np.zeros(disp.shape, dtype=np.float32), np.zeros(disp.shape, dtype=bool)
    start = top + int(defined[0])
    # zeros: the rows above start are never written, so that fresh pages of theirs are never touched
    certainty, free = np.zeros(disp.shape, dtype=np.float32), np.zeros(disp.shape, dtype=bool)
    g = profile[start:, None]
    twice_tol = np.float32(2.0 * params.tolerance_px) + np.float32(2.0 * params.tolerance_rel) * g
    # NaN residuals become 0 through fmax, infinite ones through 1 - inf (or 2 ** -inf)
    block = certainty[start:]
    np.subtract(disp[start:], g, out=block)
    np.abs(block, out=block)
    block /= twice_tol  # a division, so that r == tol gives exactly 0.5
    if params.certainty_shape is CertaintyShape.TRIANGULAR:
        np.subtract(np.float32(1.0), block, out=block)
    else:
        np.square(block, out=block)
        block *= np.float32(-4.0)
        np.exp2(block, out=block)  # 2 ** -(r / tol)^2
    np.fmax(block, np.float32(0.0), out=block)
    # rows above start have certainty 0, below any threshold in (0, 1]
    np.greater_equal(block, np.float32(params.free_threshold), out=free[start:])
    return certainty, free


def find_obstacles(
    disparity: np.ndarray,
    free: np.ndarray,
    lines: np.ndarray,
    kinds: tuple[LineKind, ...],
    support: np.ndarray,
    ground_profile: np.ndarray,
    *,
    params: VDisparityParams,
) -> tuple[Obstacle, ...]:
    """The obstacles of a v-disparity result: its obstacle lines clustered, each cluster's pixels found in the map.

    Section 3.3, step 6 ("the obstacle line segment group clustering get
    different obstacles") and section 3 (the obstacles' height from the
    v-disparity, their width by a "similar level search" of disparity,
    their distance from focal length and baseline).

    Parameters
    ----------
    disparity : (H, W) float32 ndarray, pixels; NaN = invalid
    free : (H, W) bool ndarray
        The free mask (its pixels belong to no obstacle's columns).
    lines, kinds, support, ground_profile
        As :class:`VDisparityResult` holds them.
    params : VDisparityParams

    Returns
    -------
    tuple of Obstacle
        Nearest (largest disparity) first.

    Notes
    -----
    Obstacle lines at disparity ``d_i`` (their mean column over
    ``bins_per_px``) over rows ``[a_i, b_i]`` join one cluster when
    ``|d_i - d_j| <= obstacle_cluster_px`` and their rows overlap or lie at
    most ``join_gap_frac H`` apart (transitively). A cluster has the
    support-weighted disparity ``d`` and the union of the rows, extended
    down to the point of contact with the ground, the last row where the
    ground profile is within ``obstacle_tolerance_px`` of ``d``. A pixel of
    those rows matches when ``|disparity - d| <= obstacle_tolerance_px``;
    the columns where at least ``obstacle_min_fill`` of the rows match (and
    are not free) are split at gaps wider than ``obstacle_max_gap_frac W``
    into obstacles at least ``obstacle_min_width_frac W`` wide; each keeps
    the rows where at least ``obstacle_min_fill`` of its columns match.
    Distance ``Z = f B / d`` (m), size ``s_px B / d`` (m).

    References
    ----------
    "Mobile Robot Obstacle Avoidance Algorithms Based on Information Fusion of
    Vision and Sonar", section 3 (obstacle height, width by disparity search,
    distance), section 3.3 step 6 (clustering of obstacle lines), figure 8.
    """
    clusters = _cluster_obstacle_lines(lines, kinds, support, ground_profile, params)
    if not clusters:
        return ()
    disparity = np.ascontiguousarray(disparity, dtype=np.float32)  # OpenCV reads it; a float32 map is not copied
    not_free = np.logical_not(free).view(np.uint8)  # 0/1: the pixels that may belong to an obstacle's columns
    found = [
        o
        for disp_px, top, bottom in clusters
        for o in _cluster_obstacles(disparity, not_free, disp_px, top, bottom, params)
    ]
    return tuple(sorted(found, key=lambda o: -o.disparity_px))


def _cluster_obstacle_lines(lines, kinds, support, profile, params: VDisparityParams) -> list[tuple[float, int, int]]:
    """(disparity px, top row, bottom row) of each cluster of obstacle lines, down to its ground contact."""
    n_rows = len(profile)
    chosen = np.array([kind is LineKind.OBSTACLE for kind in kinds], dtype=bool)
    if not chosen.any():
        return []
    obstacle = lines[chosen].astype(np.float64)
    d = 0.5 * (obstacle[:, 1] + obstacle[:, 3]) / params.bins_per_px
    far = d >= params.obstacle_min_disparity_px
    if not far.any():
        return []
    obstacle, d, weight = obstacle[far], d[far], np.maximum(support[chosen][far].astype(np.float64), 1e-9)
    top, bottom = obstacle[:, 0], obstacle[:, 2]
    gap = params.join_gap_frac * n_rows
    linked = (np.abs(d[:, None] - d[None, :]) <= params.obstacle_cluster_px) & (
        (top[:, None] <= bottom[None, :] + gap) & (top[None, :] <= bottom[:, None] + gap)
    )
    label = _components(linked)
    groups, label = np.unique(label, return_inverse=True)
    n = len(groups)
    mean_d = np.bincount(label, weight * d, n) / np.bincount(label, weight, n)
    first = np.full(n, np.inf)
    last = np.full(n, -np.inf)
    np.minimum.at(first, label, top)
    np.maximum.at(last, label, bottom)
    # the last row where the profile is within the tolerance of the cluster's disparity (NaN rows: none)
    with np.errstate(invalid="ignore"):
        near = np.abs(profile[None, :] - mean_d[:, None]) <= params.obstacle_tolerance_px
    contact = np.where(near.any(axis=1), n_rows - 1 - np.argmax(near[:, ::-1], axis=1), -1)
    low = np.maximum(last, contact)
    return [
        (float(m), max(0, math.floor(a)), min(n_rows - 1, math.ceil(b)))
        for m, a, b in zip(mean_d.tolist(), first.tolist(), low.tolist())
    ]


def _components(linked: np.ndarray) -> np.ndarray:
    """(n,) label of each node's connected component (its smallest member) in the symmetric bool adjacency `linked`."""
    reach = linked | np.eye(len(linked), dtype=bool)
    while True:  # squaring doubles the path length covered: log2(n) rounds
        wider = (reach.astype(np.float32) @ reach.astype(np.float32)) > 0
        if np.array_equal(wider, reach):
            return np.argmax(reach, axis=1)
        reach = wider


def _cluster_obstacles(disparity, not_free, disp_px: float, top: int, bottom: int, params: VDisparityParams) -> list[Obstacle]:
    """The obstacles of one cluster: its matching columns split into runs, each with its matching rows.

    `disparity` is C-contiguous float32, `not_free` the uint8 0/1 mask of its
    pixels that are not free. The per-pixel work is OpenCV's (cv2.inRange,
    cv2.bitwise_and, cv2.reduce, cv2.mean), which reads the band of the
    cluster's rows once and makes no float temporaries; each run's columns
    are read once more.
    """
    n_cols = disparity.shape[1]
    low, high = disp_px - params.obstacle_tolerance_px, disp_px + params.obstacle_tolerance_px
    match = cv2.inRange(disparity[top : bottom + 1], low, high)  # 255 where |d - disp_px| <= tol (NaN: 0)
    taken = cv2.reduce(cv2.bitwise_and(match, not_free[top : bottom + 1]), 0, cv2.REDUCE_SUM, dtype=cv2.CV_32S)[0]
    columns = taken >= params.obstacle_min_fill * (bottom + 1 - top)  # matching and not free
    first, last = _runs_1d(columns, params.obstacle_max_gap_frac * n_cols)
    wide = last - first + 1 >= max(1.0, params.obstacle_min_width_frac * n_cols)
    out = []
    for c0, c1 in zip(first[wide].tolist(), last[wide].tolist()):
        box, run = disparity[top : bottom + 1, c0 : c1 + 1], match[:, c0 : c1 + 1]  # strided views: not copied
        row_counts = cv2.reduce(run, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)[:, 0]  # free or not
        rows = np.flatnonzero(row_counts >= 255 * params.obstacle_min_fill * (c1 + 1 - c0))
        if len(rows) == 0:
            continue
        r0, r1 = int(rows[0]), int(rows[-1])
        inside = run[r0 : r1 + 1]
        mean_d = cv2.mean(box[r0 : r1 + 1], mask=inside)[0]
        out.append(_obstacle((c0, top + r0, c1 + 1, top + r1 + 1), mean_d, cv2.countNonZero(inside), params))
    return out


def _obstacle(box: tuple[int, int, int, int], disp_px: float, pixels: int, params: VDisparityParams) -> Obstacle:
    """An Obstacle of pixel-edge `box` at `disp_px`, sized in metres when the settings know the rig."""
    width_px, height_px = float(box[2] - box[0]), float(box[3] - box[1])
    baseline, focal = params.baseline_m, params.focal_px
    per_px_m = baseline / disp_px if baseline is not None else math.nan  # metres per pixel at that depth
    distance = focal * baseline / disp_px if baseline is not None and focal is not None else math.nan
    return Obstacle(
        box_px=tuple(float(v) for v in box), disparity_px=disp_px, distance_m=distance,
        width_px=width_px, height_px=height_px, width_m=width_px * per_px_m, height_m=height_px * per_px_m,
        pixels=pixels,
    )

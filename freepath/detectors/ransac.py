"""Ground plane by RANSAC with Kalman tracking, obstacles by departure from it (Se & Brady).

Each frame the ground plane ``d = a col + b row + c`` of the disparity map (in
left-image coordinates, equivalent to the paper's cyclopean ones) is fitted
by RANSAC under an orientation prior that keeps walls out; a Kalman filter
tracks ``(a, b, c)`` across frames (the paper's dynamic ground plane
recalibration); pixels that stand above the plane by more than a threshold
are obstacles (optionally those below it too: drop-offs), single-pixel
obstacles are discarded, and the detection and false-alarm probabilities of
the paper's normal model are exposed, the latter as the certainty, with the
detection probability of a whole vertical edge. The obstacles' side edges are
tracked across frames as features (nearest-neighbour Mahalanobis
association, track start and end; section 4.2) and optionally paired into
objects (section 5).

Units: everything is in disparity pixels of the map processed, as in the
paper; no conversion to grey levels (:mod:`.units`) is involved.
"""

from __future__ import annotations

import enum
import functools
import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from freepath._checks import (
    as_disparity,
    as_image,
    as_real_array,
    check_disparity,
    check_int,
    check_range,
    check_same_shape,
)
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row, roi_mask

if TYPE_CHECKING:
    from freepath.rig import Rig

__all__ = [
    "DepartureClass",
    "EdgeFeatures",
    "FeatureParams",
    "FeatureTracks",
    "ObstacleTest",
    "PairedObject",
    "PairingParams",
    "Plane",
    "PlaneFit",
    "PlaneState",
    "RansacParams",
    "RansacResult",
    "RansacState",
    "TrackClass",
    "departure_classes",
    "detect_ransac",
    "edge_features",
    "edge_string_probability",
    "fit_ground_plane",
    "initial_state",
    "normal_cdf",
    "params_for_rig",
    "predict",
    "track_ransac",
    "update",
    "update_tracks",
]


# ------------------------------------------------------------------ settings


class ObstacleTest(enum.Enum):
    """Which departures from the ground plane make an obstacle.

    With the plane ``g = a col + b row + c`` and the departure ``r = d - g``,
    a surface nearer than the ground behind it has the larger disparity, so
    ``r > 0`` stands above the plane and ``r < 0`` lies below it.

    ABOVE
        ``r > t``: obstacles stand above the plane, as in the paper, whose
        detection and false-alarm integrals run from the threshold to
        infinity (section 3, eq. 3). Pits and drop-offs are free.
    ABOVE_OR_BELOW
        ``|r| > t``: drop-offs, holes and steps down are obstacles too (our
        option for a mobility aid); the false-alarm probability counts both
        tails.
    """

    ABOVE = "above"
    ABOVE_OR_BELOW = "above_or_below"


@dataclass(frozen=True)
class PairingParams:
    """Settings of the pairing of obstacle edges into objects (paper, section 5).

    The weights are the paper's (section 5.3), for its 128 x 128 images:
    lengths and disparities are converted to that scale with ``s = 128 / H``
    (``reference_rows``) before scoring, intensities are grey levels.

    Parameters
    ----------
    k1 : float
        Weight of the disparity factor ``k1 |d1 - d2|`` (100).
    k2, k3 : float
        Position factor along the columns ``k2 / |u1 - u2| + k3 |u1 - u2|``
        (500, 10).
    k4 : float
        Position factor along the rows ``k4 |v1 - v2|`` between the edges'
        midpoints (10).
    k5 : float
        Length factor ``k5 |l1 - l2|`` (10).
    k6 : float
        Intensity factor ``k6 (|I_l1 - I_r2| + |I_r1 - I_l2|)`` (1), the left
        image's two terms counted twice since only the left image is given.
    k7 : float
        Background factor ``k7 / |G - I_av|`` (5000).
    threshold : float
        ``t``: pairs scoring above it are not declared (1000).
    min_edge_rows : int
        Edge strings shorter than this, in rows of the paper's images, are
        not paired (3; our choice).
    max_edges : int
        Only the longest this many edge strings are scored (200; our choice,
        bounds the pairwise score matrix).
    side_offset_px : int
        The intensities left and right of an edge are read this many pixels
        to either side (2; our choice).
    reference_rows : int
        Rows of the paper's images (128).
    """

    k1: float = 100.0
    k2: float = 500.0
    k3: float = 10.0
    k4: float = 10.0
    k5: float = 10.0
    k6: float = 1.0
    k7: float = 5000.0
    threshold: float = 1000.0
    min_edge_rows: int = 3
    max_edges: int = 200
    side_offset_px: int = 2
    reference_rows: int = 128

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3", "k4", "k5", "k6", "k7"):
            check_range(name, getattr(self, name), 0.0, math.inf, high_open=True)
        check_range("threshold", self.threshold, 0.0, math.inf, low_open=True, high_open=True)
        check_int("min_edge_rows", self.min_edge_rows, 1)
        check_int("max_edges", self.max_edges, 2)
        check_int("side_offset_px", self.side_offset_px, 1)
        check_int("reference_rows", self.reference_rows, 1)


@dataclass(frozen=True)
class FeatureParams:
    """Settings of the tracking of obstacle edge features across frames (paper, section 4.2).

    The features are the obstacle mask's vertical side edges (the strings
    that :class:`PairingParams` pairs), each measured as ``z = (col, row,
    d)``: its mean column, its middle row and its mean disparity, px. Each
    track is a Kalman filter on ``z`` with a random-walk model, measurements
    are associated by nearest neighbour under the Mahalanobis distance
    behind a gate, and tracks start and end as below. The paper names the
    technique but gives no numbers: every default is our choice. Positions
    are in fractions of the map's rows and disparities in fractions of the
    feature's own, so that a setting means the same on any rig and map size.

    Parameters
    ----------
    min_edge_rows : int
        Edge strings shorter than this, in rows of the paper's images, are
        no feature (3).
    max_features : int
        Only the longest this many strings of a frame are features (100).
    reference_rows : int
        Rows of the paper's images (128).
    position_sigma_frac : float
        Measurement standard deviation of a feature's column and row, as a
        fraction of the map's rows (0.01: 4.8 px at 480 rows).
    disparity_sigma_frac : float
        Measurement standard deviation of its disparity, as a fraction of it
        (0.05).
    motion_frac : float
        Process noise: standard deviation of a feature's image motion from
        one frame to the next, column and row, as a fraction of the rows
        (0.02: 9.6 px at 480 rows, a walk's sway and bob at 30 fps).
    disparity_motion_frac : float
        Process noise: standard deviation of its disparity's change per
        frame, as a fraction of it (0.05: walking at 1.5 m/s towards a
        feature 1 m away at 30 fps).
    gate_chi2 : float
        A measurement is a candidate for a track when their squared
        Mahalanobis distance is at most this (11.34, chi-square with 3
        degrees of freedom at 0.99).
    min_hits : int
        A track is confirmed (reported) once this many measurements have
        been associated with it (2); a track not yet confirmed ends at its
        first miss.
    max_misses : int
        A confirmed track ends at its `max_misses`-th frame in a row without
        a measurement (3); before that it coasts on its prediction (a
        temporary occlusion of up to 2 frames).
    """

    min_edge_rows: int = 3
    max_features: int = 100
    reference_rows: int = 128
    position_sigma_frac: float = 0.01
    disparity_sigma_frac: float = 0.05
    motion_frac: float = 0.02
    disparity_motion_frac: float = 0.05
    gate_chi2: float = 11.34
    min_hits: int = 2
    max_misses: int = 3

    def __post_init__(self) -> None:
        check_int("min_edge_rows", self.min_edge_rows, 1)
        check_int("max_features", self.max_features, 1, 100_000)
        check_int("reference_rows", self.reference_rows, 1)
        for name in ("position_sigma_frac", "disparity_sigma_frac", "motion_frac", "disparity_motion_frac"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)
        check_range("gate_chi2", self.gate_chi2, 0.0, math.inf, low_open=True)
        check_int("min_hits", self.min_hits, 1)
        check_int("max_misses", self.max_misses, 1)


@dataclass(frozen=True)
class RansacParams:
    """Settings of the ransac detector.

    The paper gives the obstacle threshold, the unit measurement variance and
    the pairing weights; the other defaults are our choices, stated below.
    All disparities are in pixels of the map processed.

    Parameters
    ----------
    threshold_px : float
        A pixel is an obstacle where its departure ``r = d - (a col + b row
        + c)`` exceeds this (paper: 1.7 px, a 10 cm object at 5 m on its 128
        x 128 rig; see :meth:`for_rig` for the same object on another rig).
    obstacle_test : ObstacleTest
        ``ABOVE`` (default, the paper's one-sided test): ``r > threshold_px``;
        ``ABOVE_OR_BELOW``: ``|r| > threshold_px``, drop-offs included.
    iterations : int
        RANSAC hypotheses drawn per frame (200: a 29 % inlier share is found
        with probability 0.99).
    inlier_tolerance_px : float
        A point supports a hypothesis when its residual is at most this (1.0,
        the paper's assumed measurement standard deviation).
    max_points : int
        Valid points, drawn at random, that score the hypotheses (1000).
    refit_points : int
        Valid points, drawn at random, for the least-squares refit on the
        inliers of the best hypothesis (5000).
    sample_rows_frac : (float, float)
        First and last fraction of the rows that the points are drawn from
        ((0.5, 1.0): the bottom half, where the ground is).
    seed : int or None
        Seed of the random generator when none is passed (0: reproducible
        through the registry); None = fresh entropy.
    min_row_gradient_px : float
        Orientation prior: an admissible ground has ``b`` (px per row) at
        least this (0.02). A flat ground has ``b = baseline cos(pitch) /
        height``: 0.078 on the synthetic rig, 0.33 on KITTI, 0.04 for a 6 cm
        baseline at 1.5 m; a wall facing the camera has ``b <= 0``.
    max_tilt_deg : float
        Orientation prior: the disparity gradient ``(b, a)`` must lie within
        this angle of the downward row axis, ``|a| <= b tan(max_tilt)`` (15
        degrees, three times the paper's 5 degree rotations of a walk); a wall
        beside the path has ``|a| >> b``.
    disparity_sigma_px : float or None
        Standard deviation of the measured disparity in the normal model; None
        (our default) = the residual standard deviation of this frame's fit,
        the paper assumes 1.0.
    coordinate_sigma_px : float
        Standard deviation of the image coordinates in the plane's uncertainty
        (paper: unit variance).
    obstacle_height_m, camera_height_m : float
        The obstacle whose detection probabilities ``p_detection`` and
        ``p_detection_edge`` map: its
        height over the camera height, ``S / H`` (0.10 m, the paper's
        example, over 1.5 m, the synthetic rig's height; only the ratio
        counts).
    process_a_px_per_col, process_b_px_per_row, process_c_px : float
        Kalman process noise: standard deviation of the change of a, b and c
        from one frame to the next (0.001, 0.002, 1.0: about three times a
        walk's bob, nod and sway at 30 fps on the synthetic rig).
    effective_points : int
        The inliers' errors are correlated (matching windows, smooth surface
        texture), so the refit's covariance ``s^2 (X^T X)^-1`` over ``n``
        points is scaled by ``n / min(n, effective_points)`` to serve as the
        measurement covariance (100).
    gate_chi2 : float
        A measurement whose innovation has a squared Mahalanobis distance
        above this is implausible (16.27, chi-square with 3 degrees of
        freedom at 0.999).
    max_misses : int
        After this many implausible measurements in a row the track is reset
        to the measurement (3); before that they are ignored.
    roi : RegionOfInterest
        Rows classified (the whole image); the plane is fitted on
        `sample_rows_frac` whatever the roi.
    pairing : PairingParams or None
        Pair obstacle edges into objects (section 5); None (default) = not.
    features : FeatureParams or None
        Track the obstacle edges across frames (section 4.2; the defaults);
        None = not.
    """

    threshold_px: float = 1.7
    obstacle_test: ObstacleTest = ObstacleTest.ABOVE
    iterations: int = 200
    inlier_tolerance_px: float = 1.0
    max_points: int = 1000
    refit_points: int = 5000
    sample_rows_frac: tuple[float, float] = (0.5, 1.0)
    seed: int | None = 0
    min_row_gradient_px: float = 0.02
    max_tilt_deg: float = 15.0
    disparity_sigma_px: float | None = None
    coordinate_sigma_px: float = 1.0
    obstacle_height_m: float = 0.10
    camera_height_m: float = 1.5
    process_a_px_per_col: float = 0.001
    process_b_px_per_row: float = 0.002
    process_c_px: float = 1.0
    effective_points: int = 100
    gate_chi2: float = 16.27
    max_misses: int = 3
    roi: RegionOfInterest = RegionOfInterest.WHOLE_IMAGE
    pairing: PairingParams | None = None
    features: FeatureParams | None = field(default_factory=FeatureParams)

    def __post_init__(self) -> None:
        check_range("threshold_px", self.threshold_px, 0.0, math.inf, low_open=True, high_open=True)
        if not isinstance(self.obstacle_test, ObstacleTest):
            raise InvalidParameterError("obstacle_test", f"one of {[t.value for t in ObstacleTest]}", self.obstacle_test)
        check_int("iterations", self.iterations, 1, 100_000)
        check_range("inlier_tolerance_px", self.inlier_tolerance_px, 0.0, math.inf, low_open=True, high_open=True)
        check_int("max_points", self.max_points, 3, 1_000_000)
        check_int("refit_points", self.refit_points, 3)
        rows = self.sample_rows_frac
        ok = isinstance(rows, (tuple, list)) and len(rows) == 2
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rows)
        if not ok or not 0.0 <= rows[0] < rows[1] <= 1.0:
            raise InvalidParameterError("sample_rows_frac", "(first, last) fractions with 0 <= first < last <= 1", rows)
        object.__setattr__(self, "sample_rows_frac", (float(rows[0]), float(rows[1])))
        if self.seed is not None:
            check_int("seed", self.seed, 0)
        check_range("min_row_gradient_px", self.min_row_gradient_px, 0.0, math.inf, low_open=True, high_open=True)
        check_range("max_tilt_deg", self.max_tilt_deg, 0.0, 90.0, high_open=True)
        if self.disparity_sigma_px is not None:
            check_range("disparity_sigma_px", self.disparity_sigma_px, 0.0, math.inf, high_open=True)
        check_range("coordinate_sigma_px", self.coordinate_sigma_px, 0.0, math.inf, high_open=True)
        check_range("camera_height_m", self.camera_height_m, 0.0, math.inf, low_open=True, high_open=True)
        check_range("obstacle_height_m", self.obstacle_height_m, 0.0, self.camera_height_m, low_open=True, high_open=True)
        for name in ("process_a_px_per_col", "process_b_px_per_row", "process_c_px"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)
        check_int("effective_points", self.effective_points, 3)
        check_range("gate_chi2", self.gate_chi2, 0.0, math.inf, low_open=True)
        check_int("max_misses", self.max_misses, 1)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if self.pairing is not None and not isinstance(self.pairing, PairingParams):
            raise InvalidParameterError("pairing", "a PairingParams or None", self.pairing)
        if self.features is not None and not isinstance(self.features, FeatureParams):
            raise InvalidParameterError("features", "a FeatureParams or None", self.features)

    @classmethod
    def for_rig(
        cls,
        *,
        focal_px: float,
        baseline_m: float,
        height_m: float,
        obstacle_m: float = 0.10,
        distance_m: float = 5.0,
        **overrides,
    ) -> RansacParams:
        """Settings for a rig: the paper's obstacle (10 cm at 5 m) in its pixels.

        An obstacle ``S`` high at distance ``Y`` departs from the ground
        behind it by ``f B S / (Y H)`` pixels (paper, eq. 2), which sets
        `threshold_px`; `inlier_tolerance_px` keeps its ratio to it (1 / 1.7),
        `camera_height_m` and `obstacle_height_m` follow, and
        `min_row_gradient_px` is a quarter of the flat ground's ``B / H``.
        Any other field can be given in `overrides`.
        """
        for name, value in (("focal_px", focal_px), ("baseline_m", baseline_m), ("height_m", height_m), ("distance_m", distance_m)):
            check_range(name, value, 0.0, math.inf, low_open=True, high_open=True)
        check_range("obstacle_m", obstacle_m, 0.0, height_m, low_open=True, high_open=True)
        threshold = focal_px * baseline_m * obstacle_m / (distance_m * height_m)
        overrides.setdefault("threshold_px", threshold)
        overrides.setdefault("inlier_tolerance_px", threshold / 1.7)
        overrides.setdefault("camera_height_m", height_m)
        overrides.setdefault("obstacle_height_m", obstacle_m)
        overrides.setdefault("min_row_gradient_px", 0.25 * baseline_m / height_m)
        return cls(**overrides)


# ------------------------------------------------------------------- results


class Plane(NamedTuple):
    """The plane ``d = a col + b row + c`` in disparity pixels, in left-image coordinates.

    `a` in px per column, `b` in px per row (row index growing downwards),
    `c` in px at pixel (row 0, col 0). The paper's eq. 1 has cyclopean
    coordinates instead; a plane in one is a plane in the other (see
    :func:`detect_ransac`, Notes), so the fit finds the same ground.
    """

    a: float
    b: float
    c: float

    def __call__(self, row, col) -> np.ndarray:
        """Plane disparity (float64, px) at pixel (row, col), broadcast together."""
        return self.a * np.asarray(col, dtype=np.float64) + self.b * np.asarray(row, dtype=np.float64) + self.c


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """One frame's robust plane fit (:func:`fit_ground_plane`).

    Attributes
    ----------
    plane : Plane
        The least-squares refit on the inliers; NaN coefficients when not
        `found`.
    covariance : (3, 3) float64 ndarray
        Covariance of (a, b, c) from the refit, ``s^2 (X^T X)^-1`` with ``X``
        the inliers' ``(col, row, 1)`` and ``s`` the residual standard
        deviation; NaN when not found.
    residual_std_px : float
        ``s``, over the refit's inliers (NaN when not found).
    n_inliers : int
        Refit points within ``inlier_tolerance_px`` of the refit plane.
    points : (n, 3) float32 ndarray
        The refit points as (row, col, disparity px).
    inliers : (n,) bool ndarray
        Which of `points` are inliers of the refit plane.
    found : bool
        Whether an admissible plane was found.
    """

    plane: Plane
    covariance: np.ndarray
    residual_std_px: float
    n_inliers: int
    points: np.ndarray
    inliers: np.ndarray
    found: bool

    def __post_init__(self) -> None:
        for name in ("covariance", "points", "inliers"):
            array = np.array(getattr(self, name))  # a copy: the caller's arrays stay writable
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    @property
    def n_points(self) -> int:
        """Number of refit points."""
        return len(self.points)


@dataclass(frozen=True, eq=False)
class PlaneState:
    """Kalman state of the tracked plane.

    Attributes
    ----------
    mean : (3,) float64 ndarray
        (a, b, c) as in :class:`Plane`.
    covariance : (3, 3) float64 ndarray
        Its covariance (symmetric, positive semi-definite).
    misses : int
        Consecutive measurements rejected by the gate so far.
    """

    mean: np.ndarray
    covariance: np.ndarray
    misses: int = 0

    def __post_init__(self) -> None:
        mean = as_real_array("state.mean", self.mean, (3,))
        covariance = as_real_array("state.covariance", self.covariance, (3, 3))
        check_int("misses", self.misses, 0)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "covariance", 0.5 * (covariance + covariance.T))
        self.covariance.setflags(write=False)

    @property
    def plane(self) -> Plane:
        """The mean as a :class:`Plane`."""
        return Plane(*(float(v) for v in self.mean))


class EdgeFeatures(NamedTuple):
    """One frame's obstacle edge features (section 4.2), each (n,), longest strings first.

    Attributes
    ----------
    side : int8 ndarray
        -1 a left side of an obstacle, +1 a right side.
    col, row, disparity : float64 ndarray, px
        The measurement ``z``: the string's mean column, middle row and mean
        disparity.
    top, bottom : int64 ndarray
        First and last row of the string.
    """

    side: np.ndarray
    col: np.ndarray
    row: np.ndarray
    disparity: np.ndarray
    top: np.ndarray
    bottom: np.ndarray

    @property
    def z(self) -> np.ndarray:
        """(n, 3) float64 ``(col, row, disparity)``."""
        return np.stack([self.col, self.row, self.disparity], axis=1).reshape(-1, 3)


@dataclass(frozen=True, eq=False)
class FeatureTracks:
    """The tracked edge features after a frame (section 4.2); arrays (n,) in increasing `ids`.

    Attributes
    ----------
    ids : int64 ndarray
        Track ids, unique, given in increasing order as tracks start.
    side : int8 ndarray
        -1 left, +1 right side of an obstacle (a track keeps its side).
    mean : (n, 3) float64 ndarray, px
        Filtered ``(col, row, disparity)``.
    variance : (n, 3) float64 ndarray, px^2
        Their variances (the three filters are independent: diagonal
        covariances throughout).
    hits : int64 ndarray
        Measurements associated with the track so far.
    misses : int64 ndarray
        Frames in a row without one, up to this frame.
    measurement : int64 ndarray
        Index into this frame's :class:`EdgeFeatures` of the measurement
        associated with the track, -1 = none (the track coasts).
    confirmed : bool ndarray
        At least ``min_hits`` hits: reported.
    next_id : int
        The id the next track to start will get.
    ended : int64 ndarray
        Ids of the tracks that ended at this frame.
    """

    ids: np.ndarray
    side: np.ndarray
    mean: np.ndarray
    variance: np.ndarray
    hits: np.ndarray
    misses: np.ndarray
    measurement: np.ndarray
    confirmed: np.ndarray
    next_id: int
    ended: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name, dtype, shape in (
            ("ids", np.int64, (n,)), ("side", np.int8, (n,)), ("mean", np.float64, (n, 3)),
            ("variance", np.float64, (n, 3)), ("hits", np.int64, (n,)), ("misses", np.int64, (n,)),
            ("measurement", np.int64, (n,)), ("confirmed", bool, (n,)), ("ended", np.int64, None),
        ):
            array = np.array(getattr(self, name), dtype=dtype)
            if shape is not None and array.shape != shape:
                raise InvalidInputError(f"tracks.{name}", f"shape {shape}", str(array.shape))
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        check_int("next_id", self.next_id, 0)
        if n and (np.any(np.diff(self.ids) <= 0) or self.ids[-1] >= self.next_id or self.ids[0] < 0):
            raise InvalidInputError("tracks.ids", "increasing ids in [0, next_id)", str(self.ids))

    @classmethod
    def empty(cls, next_id: int = 0) -> FeatureTracks:
        """No track; the next to start gets `next_id`."""
        none = np.zeros(0)
        return cls(none, none, np.zeros((0, 3)), np.zeros((0, 3)), none, none, none, none, next_id, none)


@dataclass(frozen=True, eq=False)
class RansacState(PlaneState):
    """What the ransac detector carries from a frame to the next: the plane's Kalman state and the feature tracks.

    A :class:`PlaneState` (``mean``, ``covariance``, ``misses`` of the
    plane) with `tracks`: the :class:`FeatureTracks` after the frame, None
    without feature tracking. :func:`detect_ransac` takes either as its
    `state`; a plain PlaneState starts the feature tracks afresh.
    """

    tracks: FeatureTracks | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.tracks is not None and not isinstance(self.tracks, FeatureTracks):
            raise InvalidInputError("state.tracks", "a FeatureTracks or None", type(self.tracks).__name__)


class PairedObject(NamedTuple):
    """Two obstacle edges paired as the sides of one object (section 5).

    Pixel rows and columns of the left image; the side columns are the
    edges' mean columns, the rows span both edges.
    """

    left_col: float
    right_col: float
    top_row: int
    bottom_row: int
    disparity_px: float
    score: float


@dataclass(frozen=True, kw_only=True)
class RansacResult(DetectionResult):
    """Result of :func:`detect_ransac`.

    Attributes
    ----------
    plane : Plane
        The plane used: the tracked state's mean after this frame (this
        frame's fit without tracking); NaN when there is none.
    fit : PlaneFit
        This frame's fit.
    state : RansacState or None
        The tracked state after this frame (the plane's and the feature
        tracks), to pass to the next frame.
    departure : (H, W) float32 ndarray, pixels; NaN = invalid
        Measured disparity minus the plane's.
    p_detection : (H, W) float32 ndarray; NaN above the horizon and outside the roi
        Probability that this pixel, the top of an obstacle of
        ``obstacle_height_m / camera_height_m``, is detected (eq. 3).
    p_detection_edge : (H, W) float32 ndarray; NaN above the horizon and outside the roi
        Probability that the vertical edge of an obstacle of that height
        standing with its foot at this pixel is detected: at least one of its
        pixels is, ``1 - prod(1 - p_i)`` (section 3,
        :func:`edge_string_probability`).
    p_false_alarm : (H, W) float32 ndarray; NaN where not classified
        Probability that this pixel is reported an obstacle, single-pixel
        obstacles excluded (section 3); NaN on invalid pixels, above the
        horizon and outside the roi.
    objects : tuple of PairedObject or None
        Paired obstacle edges when ``params.pairing`` is set, else None.
    features : EdgeFeatures or None
        This frame's obstacle edge features when ``params.features`` is set,
        else None.
    tracks : FeatureTracks or None
        The feature tracks after this frame (also in `state`), likewise.
    """

    method: str = "ransac"
    plane: Plane
    fit: PlaneFit
    state: RansacState | None
    departure: np.ndarray
    p_detection: np.ndarray
    p_detection_edge: np.ndarray
    p_false_alarm: np.ndarray
    objects: tuple[PairedObject, ...] | None
    features: EdgeFeatures | None = None
    tracks: FeatureTracks | None = None

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The departure from the plane as classes at the settings' ``threshold_px`` (``departure``), the
        plane's coefficients as series (``plane/a``, ``plane/b``, ``plane/c``; NaN, a gap, without a plane),
        and with feature tracking the confirmed tracks as points over the left image, labelled with their
        ids (``tracks``)."""
        settings = params if isinstance(params, RansacParams) else RansacParams()
        departure = Product(
            "departure", ProductKind.SEGMENTATION, departure_classes(self.departure, settings.threshold_px),
            label="ransac: departure from the plane", group="ransac plane", legend=DEPARTURE_LEGEND,
        )
        series = tuple(
            Product(f"plane/{name}", ProductKind.SCALAR, float(value), label=f"ransac plane {name}", group="ransac plane")
            for name, value in zip(Plane._fields, self.plane)
        )
        if self.tracks is None:
            return (departure, *series)
        return (departure, *series, _track_points(self.tracks))

    def ground_plane(self) -> tuple[float, float, float]:
        """The plane used (the tracked one when tracking)."""
        return tuple(float(v) for v in self.plane)


class DepartureClass(enum.IntEnum):
    """Class ids of the logged departure (``/methods/ransac/departure``): the measured disparity against the plane's."""

    INVALID = 0
    ON_PLANE = 1  # within threshold_px of the plane
    ABOVE = 2  # nearer than the plane: an obstacle standing on it
    BELOW = 3  # farther than the plane: a drop


DEPARTURE_LEGEND = (
    ProductClass(DepartureClass.INVALID, "invalid", (0, 0, 0, 0)),
    ProductClass(DepartureClass.ON_PLANE, "on the plane", (40, 200, 90, 150)),
    ProductClass(DepartureClass.ABOVE, "above the plane (obstacle)", (230, 60, 50, 200)),
    ProductClass(DepartureClass.BELOW, "below the plane (drop)", (60, 120, 255, 200)),
)


class TrackClass(enum.IntEnum):
    """Class ids of the logged feature tracks (``tracks``): measured at this frame or coasting on the prediction."""

    MEASURED = 1
    COASTING = 2


TRACK_LEGEND = (
    ProductClass(TrackClass.MEASURED, "edge track, measured", (255, 200, 0, 255)),
    ProductClass(TrackClass.COASTING, "edge track, predicted (not seen)", (160, 160, 160, 255)),
)


def _track_points(tracks: FeatureTracks) -> Product:
    """The confirmed tracks' filtered (col, row) as POINTS_2D, each labelled with its id."""
    keep = tracks.confirmed
    points = tracks.mean[keep][:, :2].astype(np.float32)  # (x, y) = (col, row)
    classes = np.where(tracks.measurement[keep] >= 0, TrackClass.MEASURED, TrackClass.COASTING).astype(np.uint8)
    return Product(
        "tracks", ProductKind.POINTS_2D, points, label="ransac: edge feature tracks",
        class_ids=classes, legend=TRACK_LEGEND, labels=tuple(str(i) for i in tracks.ids[keep]),
    )


def departure_classes(departure: np.ndarray, threshold_px: float) -> np.ndarray:
    """(H, W) uint8 :class:`DepartureClass` ids of a departure map (px, NaN = invalid) at `threshold_px`."""
    classes = np.full(departure.shape, DepartureClass.ON_PLANE, dtype=np.uint8)
    with np.errstate(invalid="ignore"):
        classes[departure > threshold_px] = DepartureClass.ABOVE
        classes[departure < -threshold_px] = DepartureClass.BELOW
    classes[np.isnan(departure)] = DepartureClass.INVALID
    return classes


def params_for_rig(rig: Rig) -> RansacParams:
    """The paper's obstacle (10 cm at 5 m) in the rig's pixels (:meth:`RansacParams.for_rig`)."""
    return RansacParams.for_rig(focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m)


def track_ransac(
    disparity, params: RansacParams, image, state: PlaneState | None
) -> tuple[RansacResult, RansacState | None]:
    """One frame of the Kalman plane track and the feature tracks (the registry's ``track`` hook).

    Returns the result and the state after it (a :class:`RansacState`, None
    without any plane).
    """
    result = detect_ransac(disparity, params=params, state=state, image=image)
    return result, result.state


# --------------------------------------------------------------- plane fit


def fit_ground_plane(
    disparity,
    *,
    params: RansacParams | None = None,
    rng=None,
    guess: Plane | None = None,
) -> PlaneFit:
    """Fit the ground plane ``d = a col + b row + c`` by RANSAC under an orientation prior.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map, at least 2 x 2. Negative and non-finite values count
        as invalid.
    params : RansacParams, optional
        Settings; the defaults when omitted.
    rng : None, int or numpy.random.Generator
        Source of the random draws; None = ``params.seed``.
    guess : Plane, optional
        A plane scored alongside the random hypotheses (the tracked
        prediction), as the paper's recalibration reuses the previous frame's
        plane.

    Returns
    -------
    PlaneFit
        With ``found = False`` (and a FreepathWarning) when the sampled rows
        hold fewer than 3 valid points or no admissible hypothesis.

    Notes
    -----
    Up to `refit_points` valid pixels are drawn at random from the rows of
    `sample_rows_frac`, the first `max_points` of them score the
    hypotheses. All `iterations` triples are drawn at once; the plane
    through each is the cross product of two of its edges in (col, row, d).
    A hypothesis is admissible when ``b >= min_row_gradient_px`` and ``|a|
    <= b tan(max_tilt_deg)`` (the orientation prior: the ground's disparity
    grows down the image, a wall's does not); each admissible one is scored
    by its number of points within ``inlier_tolerance_px``, all at once with
    one (K, 4) x (4, M) product. The best is refitted twice by least
    squares on the inliers among the refit points; a refit that leaves the
    admissible set (a hypothesis grazing a wall gathers the wall's points)
    is dropped for the next best hypothesis, up to 5.

    References
    ----------
    S. Se, M. Brady, "Stereo Vision-based Obstacle Detection for Partially
    Sighted People", sections 2 and 4.3; M. A. Fischler, R. C.
    Bolles, "Random sample consensus", Commun. ACM 24, 1981.
    """
    params = _check_params(params)
    disp = as_disparity(disparity, min_shape=(2, 2))
    generator = np.random.default_rng(params.seed if rng is None else rng)
    if guess is not None:
        guess = Plane(*(float(v) for v in as_real_array("guess", guess, (3,))))
    return _fit(disp, params, generator, guess)


def _fit(disp: np.ndarray, params: RansacParams, rng: np.random.Generator, guess: Plane | None) -> PlaneFit:
    points = _sample_points(disp, params, rng)
    if len(points) < 3:
        return _not_found(points, "ransac: fewer than 3 valid disparities in the sampled rows; no ground plane")
    hypotheses = _hypotheses(points[: params.max_points], params.iterations, rng)
    if guess is not None:
        hypotheses = np.concatenate([np.array([guess], dtype=np.float64), hypotheses])
    hypotheses = hypotheses[_admissible(hypotheses, params)]
    if len(hypotheses) == 0:
        return _not_found(points, "ransac: no admissible ground plane (orientation prior); no ground plane")
    support = _support(hypotheses, points[: params.max_points], params.inlier_tolerance_px)
    # The refit must obey the prior too: a hypothesis grazing a wall can gather the wall's points.
    for best in np.argsort(-support, kind="stable")[:_REFIT_CANDIDATES]:
        refit = _refit(Plane(*hypotheses[best]), points, params)
        if refit is not None and _admissible(np.array([refit.plane]), params)[0]:
            return refit
    return _not_found(points, "ransac: no admissible ground plane after the refit (orientation prior); no ground plane")


_REFIT_CANDIDATES = 5  # best-supported hypotheses tried in turn


def _refit(plane: Plane, points: np.ndarray, params: RansacParams) -> PlaneFit | None:
    """Least squares on the inliers of `plane`, then once more on the refit's; None when degenerate."""
    columns = np.ascontiguousarray(points.T, dtype=np.float64)  # once, for the three inlier tests and the two fits
    refit = None
    for _ in range(2):
        inliers = _inliers(plane, columns, params.inlier_tolerance_px)
        result = _fit_columns(np.compress(inliers, columns, axis=1)) if np.count_nonzero(inliers) >= 3 else None
        if result is None:
            break
        refit = result
        plane = refit[0]
    if refit is None:
        return None
    plane, covariance, sigma = refit
    inliers = _inliers(plane, columns, params.inlier_tolerance_px)
    return PlaneFit(plane, covariance, sigma, int(np.count_nonzero(inliers)), points, inliers, True)


def _sample_points(disp: np.ndarray, params: RansacParams, rng: np.random.Generator) -> np.ndarray:
    """Up to `refit_points` random valid pixels of the sampled rows as (n, 3) float32 (row, col, d).

    Pixels are drawn with replacement (a repeated pixel only weighs twice in
    the refit); a map with few valid pixels in the rows has them listed.
    """
    n_rows, n_cols = disp.shape
    first = min(int(params.sample_rows_frac[0] * n_rows), n_rows - 1)
    last = max(first + 1, int(round(params.sample_rows_frac[1] * n_rows)))
    region = disp[first:last].ravel()
    wanted = params.refit_points
    index = rng.integers(0, region.size, size=2 * wanted)
    index = index[_valid(region[index])]
    if len(index) < wanted // 2:
        listed = np.flatnonzero(_valid(region))
        index = listed[rng.integers(0, len(listed), size=wanted)] if len(listed) > wanted else rng.permutation(listed)
    index = index[:wanted]
    points = np.empty((len(index), 3), dtype=np.float32)
    rows = index // n_cols  # np.divmod is four times slower
    points[:, 0] = rows + first
    points[:, 1] = index - rows * n_cols
    points[:, 2] = region[index]
    return points


def _valid(values: np.ndarray) -> np.ndarray:
    """Finite and not negative (NaN compares False)."""
    return (values >= 0) & (values < np.inf)


def _hypotheses(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(K, 3) float64 planes (a, b, c) through `n` random triples; degenerate triples dropped."""
    triples = rng.integers(0, len(points), size=(n, 3))
    p = points.astype(np.float64)[triples]  # (n, 3 points, (row, col, d))
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    # Normal (n_col, n_row, n_d) of the triangle in (col, row, d); n_d is twice its image area.
    n_col = e1[:, 0] * e2[:, 2] - e1[:, 2] * e2[:, 0]
    n_row = e1[:, 2] * e2[:, 1] - e1[:, 1] * e2[:, 2]
    n_d = e1[:, 1] * e2[:, 0] - e1[:, 0] * e2[:, 1]
    keep = np.abs(n_d) >= 1.0  # at least half a square pixel of image area
    a, b = -n_col[keep] / n_d[keep], -n_row[keep] / n_d[keep]
    first = p[keep, 0]
    c = first[:, 2] - a * first[:, 1] - b * first[:, 0]
    return np.stack([a, b, c], axis=1)


def _admissible(hypotheses: np.ndarray, params: RansacParams) -> np.ndarray:
    """The orientation prior: the disparity gradient points down the image, steeply enough."""
    a, b = hypotheses[:, 0], hypotheses[:, 1]
    tilt = math.tan(math.radians(params.max_tilt_deg))
    return np.isfinite(hypotheses).all(axis=1) & (b >= params.min_row_gradient_px) & (np.abs(a) <= b * tilt)


def _support(hypotheses: np.ndarray, points: np.ndarray, tolerance: float) -> np.ndarray:
    """(K,) number of `points` within `tolerance` of each hypothesis: one (K, 4) x (4, M) product.

    Coordinates are centred on the points' mean so that float32 keeps the
    residuals exact to well below a pixel; the counts are taken by OpenCV
    (``|r| <= tolerance`` as 0 / 255, summed along each row).
    """
    x = np.empty((4, len(points)), dtype=np.float32)
    x[0] = points[:, 1]
    x[1] = points[:, 0]
    x[2] = 1.0
    x[3] = points[:, 2]
    centre = x.mean(axis=1, dtype=np.float64)  # (col, row, 1, d); contiguous rows, fast
    for k in (0, 1, 3):
        x[k] = x[k] - centre[k]  # in float64, then rounded
    h = np.empty((len(hypotheses), 4), dtype=np.float32)
    h[:, 0] = hypotheses[:, 0]
    h[:, 1] = hypotheses[:, 1]
    h[:, 2] = hypotheses[:, 2] + hypotheses[:, 0] * centre[0] + hypotheses[:, 1] * centre[1] - centre[3]
    h[:, 3] = -1.0
    residual = cv2.gemm(h, x, 1.0, None, 0.0)  # cv2.gemm: no BLAS threading overhead on this thin product
    close = cv2.compare(cv2.absdiff(residual, 0.0), tolerance, cv2.CMP_LE)
    return cv2.reduce(close, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)[:, 0] // 255


def _inliers(plane: Plane, columns: np.ndarray, tolerance: float) -> np.ndarray:
    """(n,) bool: the points of `columns` ((3, n) float64 rows, cols, d) within `tolerance` of `plane`."""
    residual = columns[1] * plane.a
    residual += columns[0] * plane.b
    residual += plane.c
    residual -= columns[2]
    return np.abs(residual, out=residual) <= tolerance


def _least_squares(points: np.ndarray) -> tuple[Plane, np.ndarray, float] | None:
    """Least-squares plane of (n, 3) points (row, col, d), covariance of (a, b, c) and residual std; None when degenerate.

    Solved in coordinates centred on the points' mean, then moved to the
    origin: ``c = d_mean - a col_mean - b row_mean``, ``Cov = J Cov' J^T``
    (:func:`_fit_columns`).
    """
    return _fit_columns(np.ascontiguousarray(np.asarray(points).T, dtype=np.float64))


def _fit_columns(columns: np.ndarray) -> tuple[Plane, np.ndarray, float] | None:
    """:func:`_least_squares` of the points as (3, n) float64 rows (row, col, d).

    Each coordinate contiguous: NumPy's reductions over an (n, 3) array's
    rows are ten times slower. The centred sums of products come from one
    ``cv2.mulTransposed`` (no BLAS threading, slow on a loaded machine),
    the residual sum of squares from them too: ``S_dd - a S_cd - b S_rd``
    at the solution.
    """
    n = columns.shape[1]
    mean = columns.mean(axis=1)
    sums = cv2.mulTransposed(columns - mean[:, None], False)  # centred (row, col, d) x (row, col, d)
    s_rr, s_cr, s_cc = sums[0, 0], sums[0, 1], sums[1, 1]
    s_rd, s_cd, s_dd = sums[0, 2], sums[1, 2], sums[2, 2]
    det = s_cc * s_rr - s_cr**2
    if not det > 1e-9 * max(s_cc * s_rr, 1e-12):
        return None
    a = (s_rr * s_cd - s_cr * s_rd) / det
    b = (s_cc * s_rd - s_cr * s_cd) / det
    sigma = math.sqrt(max(s_dd - a * s_cd - b * s_rd, 0.0) / max(1, n - 3))
    inverse = np.array([[s_rr / det, -s_cr / det, 0.0], [-s_cr / det, s_cc / det, 0.0], [0.0, 0.0, 1.0 / n]])
    jacobian = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-mean[1], -mean[0], 1.0]])
    covariance = jacobian @ (sigma**2 * inverse) @ jacobian.T
    c = mean[2] - a * mean[1] - b * mean[0]
    return Plane(float(a), float(b), float(c)), covariance, sigma


def _not_found(points: np.ndarray, message: str) -> PlaneFit:
    warnings.warn(message, FreepathWarning, stacklevel=4)
    nan = math.nan
    return PlaneFit(Plane(nan, nan, nan), np.full((3, 3), nan), nan, 0, points, np.zeros(len(points), bool), False)


# ------------------------------------------------------------------ tracking


def initial_state(measurement: PlaneFit, params: RansacParams | None = None) -> PlaneState:
    """A track started from `measurement`: its plane, its measurement covariance."""
    params = _check_params(params)
    _check_fit(measurement, found=True)
    return PlaneState(np.array(measurement.plane, dtype=np.float64), _measurement_covariance(measurement, params))


def predict(state: PlaneState, params: RansacParams | None = None) -> PlaneState:
    """Kalman prediction one frame ahead: a random walk, ``P' = P + Q``.

    ``Q = diag(process_a_px_per_col, process_b_px_per_row, process_c_px)^2``.
    """
    params = _check_params(params)
    if not isinstance(state, PlaneState):
        raise InvalidInputError("state", "a PlaneState", type(state).__name__)
    return PlaneState(state.mean, state.covariance + _process_noise(params), state.misses)


def update(state: PlaneState, measurement: PlaneFit, params: RansacParams | None = None) -> PlaneState:
    """Kalman update of the predicted `state` with this frame's fit, behind a Mahalanobis gate.

    Parameters
    ----------
    state : PlaneState
        The prediction for this frame (:func:`predict`).
    measurement : PlaneFit
        This frame's fit; one that was not found leaves `state` unchanged.
    params : RansacParams, optional
        Gate, misses and measurement-noise settings.

    Returns
    -------
    PlaneState

    Notes
    -----
    With measurement ``z = (a, b, c)`` of covariance ``R`` (the refit's
    covariance scaled by ``n / min(n, effective_points)``), innovation ``v =
    z - x`` and ``S = P + R``: when ``v^T S^-1 v <= gate_chi2`` the usual
    update ``K = P S^-1``, ``x += K v``, ``P = (I - K) P (I - K)^T + K R K^T``
    (Joseph form) applies and `misses` returns to 0. Otherwise the
    measurement is implausible for the motion model (a wrong fit, or the
    plane jumped, e.g. onto a new surface): it is ignored and `misses`
    grows; at `max_misses` in a row the track is reset to the measurement.
    """
    params = _check_params(params)
    if not isinstance(state, PlaneState):
        raise InvalidInputError("state", "a PlaneState", type(state).__name__)
    _check_fit(measurement, found=False)
    if not measurement.found:
        return state
    z = np.array(measurement.plane, dtype=np.float64)
    r = _measurement_covariance(measurement, params)
    innovation = z - state.mean
    s = state.covariance + r
    try:
        distance2 = float(innovation @ np.linalg.solve(s, innovation))
    except np.linalg.LinAlgError:
        distance2 = math.inf
    if not distance2 <= params.gate_chi2:
        if state.misses + 1 >= params.max_misses:
            return PlaneState(z, r, 0)
        return PlaneState(state.mean, state.covariance, state.misses + 1)
    gain = np.linalg.solve(s, state.covariance).T  # P S^-1, both symmetric
    keep = np.eye(3) - gain
    covariance = keep @ state.covariance @ keep.T + gain @ r @ gain.T
    return PlaneState(state.mean + gain @ innovation, covariance, 0)


def _process_noise(params: RansacParams) -> np.ndarray:
    return np.diag([params.process_a_px_per_col**2, params.process_b_px_per_row**2, params.process_c_px**2])


def _measurement_covariance(fit: PlaneFit, params: RansacParams) -> np.ndarray:
    n = max(fit.n_inliers, 1)
    return fit.covariance * (n / min(n, params.effective_points))


# ---------------------------------------------------------- feature tracking


def edge_features(obstacle, disparity, *, params: FeatureParams | None = None) -> EdgeFeatures:
    """The obstacle mask's vertical side edges as features (section 4.2).

    Parameters
    ----------
    obstacle : (H, W) bool ndarray
        The obstacle mask (``~free`` of the classified pixels, or the
        detector's own).
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        The disparity map the mask comes from.
    params : FeatureParams, optional
        String length and count limits; the defaults when omitted.

    Returns
    -------
    EdgeFeatures
        The 8-connected strings of left and right boundary pixels of the
        mask at least ``min_edge_rows`` rows of the paper's images long, the
        ``max_features`` longest.
    """
    params = FeatureParams() if params is None else params
    if not isinstance(params, FeatureParams):
        raise InvalidParameterError("params", "a FeatureParams or None", type(params).__name__)
    disp = as_disparity(disparity, min_shape=(2, 2))
    mask = np.asarray(obstacle)
    if mask.dtype != bool:
        raise InvalidInputError("obstacle", "a bool mask", str(mask.dtype))
    check_same_shape(disp, mask, names=("disparity", "obstacle"))
    return _edge_features(mask, disp, params)


def _edge_features(obstacle: np.ndarray, disp: np.ndarray, params: FeatureParams) -> EdgeFeatures:
    """Edge strings found at the paper's resolution: a map of more rows is sampled down to `reference_rows`.

    The paper's features came from 128 x 128 images; sampling the mask and
    the disparity (nearest pixel centres) to that many rows leaves the
    connected components 1/14 of the pixels at 480 rows, and the positions,
    mapped back to the map's pixels, are within half a block (``H / 128``
    px) of the full-size ones, under the features' measurement noise.
    """
    n_rows, n_cols = obstacle.shape
    small = (n_rows, n_cols)
    if n_rows > params.reference_rows:
        small = (params.reference_rows, max(2, round(n_cols * params.reference_rows / n_rows)))
        size = (small[1], small[0])
        obstacle = cv2.resize(obstacle.view(np.uint8), size, interpolation=cv2.INTER_NEAREST_EXACT).view(bool)
        disp = cv2.resize(disp, size, interpolation=cv2.INTER_NEAREST_EXACT)
    edges = _edge_strings(
        obstacle, disp, None, min_rows=params.min_edge_rows, max_edges=params.max_features,
        reference_rows=params.reference_rows, side_offset_px=1,
    )
    row_scale, col_scale = n_rows / small[0], n_cols / small[1]
    top = np.floor(edges.top * row_scale).astype(np.int64)
    bottom = np.ceil((edges.bottom + 1.0) * row_scale).astype(np.int64) - 1
    col = (edges.col + 0.5) * col_scale - 0.5
    return EdgeFeatures(edges.side.astype(np.int8), col, 0.5 * (top + bottom), edges.disparity, top, bottom)


def update_tracks(
    tracks: FeatureTracks | None, features: EdgeFeatures, *, n_rows: int, params: FeatureParams | None = None
) -> FeatureTracks:
    """One frame of the feature tracks: predict, associate, update, start and end (section 4.2).

    Parameters
    ----------
    tracks : FeatureTracks or None
        The tracks after the previous frame; None = none yet.
    features : EdgeFeatures
        This frame's measurements.
    n_rows : int
        Rows of the map, the scale of the positions' noise.
    params : FeatureParams, optional
        The defaults when omitted.

    Returns
    -------
    FeatureTracks
        Surviving tracks in id order, then the tracks started at this frame.

    Notes
    -----
    Each coordinate of a track is a Kalman filter with a random walk: the
    prediction adds ``q^2`` to the variance ``P`` (``q = motion_frac H`` for
    column and row, ``disparity_motion_frac d`` for the disparity), a
    measurement has variance ``r^2`` (``position_sigma_frac H``,
    ``disparity_sigma_frac d``). The squared Mahalanobis distance of
    measurement ``z`` to track ``x`` is ``sum (z - x)^2 / (P + r^2)``, over
    all pairs at once; pairs of different sides or beyond ``gate_chi2`` are
    no candidates. Association is nearest neighbour: the pair nearest of
    all is taken, then the nearest of the rest, and so on (as rounds of
    mutual nearest neighbours, each track and measurement used once). An
    associated track is updated, ``K = P / (P + r^2)``, ``x += K (z - x)``,
    ``P = (1 - K) P``; a track without a measurement coasts, and ends when
    not yet confirmed or at its ``max_misses``-th miss in a row; a
    measurement without a track starts one, ``x = z``, ``P = r^2``, with
    the next id. A track that coasts keeps its prediction's grown variance,
    so that its gate widens until it ends.

    References
    ----------
    S. Se, M. Brady, section 4.2; Y. Bar-Shalom, T. E. Fortmann, "Tracking
    and data association", Academic Press, 1988.
    """
    params = FeatureParams() if params is None else params
    if not isinstance(params, FeatureParams):
        raise InvalidParameterError("params", "a FeatureParams or None", type(params).__name__)
    check_int("n_rows", n_rows, 1)
    if tracks is None:
        tracks = FeatureTracks.empty()
    if not isinstance(tracks, FeatureTracks):
        raise InvalidInputError("tracks", "a FeatureTracks or None", type(tracks).__name__)
    if not isinstance(features, EdgeFeatures):
        raise InvalidInputError("features", "an EdgeFeatures", type(features).__name__)
    return _update_tracks(tracks, features, n_rows, params)


def _update_tracks(tracks: FeatureTracks, features: EdgeFeatures, n_rows: int, params: FeatureParams) -> FeatureTracks:
    z = features.z
    variance = tracks.variance + _feature_noise(tracks.mean, n_rows, params.motion_frac, params.disparity_motion_frac)
    noise = _feature_noise(tracks.mean, n_rows, params.position_sigma_frac, params.disparity_sigma_frac)
    innovation = variance + noise  # (T, 3) diagonal of S
    distance = np.sum((z[None, :, :] - tracks.mean[:, None, :]) ** 2 / innovation[:, None, :], axis=2)
    distance[(tracks.side[:, None] != features.side[None, :]) | ~(distance <= params.gate_chi2)] = np.inf
    measurement = _nearest_neighbours(distance)
    seen = measurement >= 0
    gain = variance[seen] / innovation[seen]
    mean = tracks.mean.copy()
    mean[seen] += gain * (z[measurement[seen]] - mean[seen])
    variance[seen] *= 1.0 - gain
    hits = tracks.hits + seen
    misses = np.where(seen, 0, tracks.misses + 1)
    confirmed = hits >= params.min_hits
    alive = seen | (confirmed & (misses < params.max_misses))
    unused = np.ones(len(z), dtype=bool)
    unused[measurement[seen]] = False
    new = np.flatnonzero(unused)  # in increasing order, as setdiff1d gives them
    first = _feature_noise(z[new], n_rows, params.position_sigma_frac, params.disparity_sigma_frac)
    ids = np.arange(tracks.next_id, tracks.next_id + len(new))
    return FeatureTracks(
        ids=np.concatenate([tracks.ids[alive], ids]),
        side=np.concatenate([tracks.side[alive], features.side[new]]),
        mean=np.concatenate([mean[alive], z[new]]),
        variance=np.concatenate([variance[alive], first]),
        hits=np.concatenate([hits[alive], np.ones(len(new), np.int64)]),
        misses=np.concatenate([misses[alive], np.zeros(len(new), np.int64)]),
        measurement=np.concatenate([measurement[alive], new]),
        confirmed=np.concatenate([confirmed[alive], np.full(len(new), params.min_hits <= 1)]),
        next_id=tracks.next_id + len(new),
        ended=tracks.ids[~alive],
    )


def _feature_noise(z: np.ndarray, n_rows: int, position_frac: float, disparity_frac: float) -> np.ndarray:
    """(n, 3) variances: ``(position_frac H)^2`` for column and row, ``(disparity_frac d)^2`` for the disparity."""
    noise = np.empty((len(z), 3))
    noise[:, :2] = (position_frac * n_rows) ** 2
    noise[:, 2] = (disparity_frac * z[:, 2]) ** 2 + 1e-12  # a feature at 0 px still has some noise
    return noise


def _nearest_neighbours(distance: np.ndarray) -> np.ndarray:
    """(T,) the measurement associated with each track (-1: none), nearest pairs first.

    Rounds of mutual nearest neighbours: a pair that is each other's nearest
    among the unused is taken. The nearest pair left is always mutual, so
    this is the greedy assignment, in at most ``min(T, M)`` rounds of one
    vectorised pass each.
    """
    n_tracks, n_measurements = distance.shape
    chosen = np.full(n_tracks, -1, dtype=np.int64)
    if n_tracks == 0 or n_measurements == 0:
        return chosen
    distance = distance.copy()
    tracks = np.arange(n_tracks)
    while True:
        best = np.argmin(distance, axis=1)  # each track's nearest measurement
        back = np.argmin(distance, axis=0)  # each measurement's nearest track
        mutual = np.isfinite(distance[tracks, best]) & (back[best] == tracks)
        if not mutual.any():
            return chosen
        chosen[mutual] = best[mutual]
        distance[mutual] = np.inf
        distance[:, best[mutual]] = np.inf


# ------------------------------------------------------------------ detector


def detect_ransac(
    disparity,
    *,
    params: RansacParams | None = None,
    state: PlaneState | None = None,
    rng=None,
    image=None,
) -> RansacResult:
    """Free path where disparity stays within a threshold of the tracked RANSAC ground plane.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map, at least 2 x 2. Negative and non-finite values count
        as invalid and are not free.
    params : RansacParams, optional
        Settings; the defaults when omitted.
    state : PlaneState, optional
        The state after the previous frame (``result.state``, a
        :class:`RansacState`: the plane's track and the feature tracks); None
        starts new tracks from this frame (a plain PlaneState: the plane's
        track goes on, the feature tracks start afresh).
    rng : None, int or numpy.random.Generator
        Source of RANSAC's draws; None = ``params.seed``.
    image : (H, W) or (H, W, 3) ndarray, optional
        The left image; only the object pairing reads it (intensity factors).

    Returns
    -------
    RansacResult
        ``certainty`` in [0, 1], 0 on invalid pixels, above the plane's
        horizon and outside the roi; ``free`` where the pixel is valid, below
        the horizon, in the roi and not an obstacle; the plane, fit, state,
        departure and probability maps, the edge features and their tracks.
        Without any plane (no fit, no track) a FreepathWarning is issued,
        nothing is free and the state is None.

    Notes
    -----
    The plane ``g = a col + b row + c`` is in the left image's pixel
    coordinates, origin at pixel (row 0, col 0), where the paper's eq. 1 uses
    cyclopean ones ``(u, v)``: with ``u = col - u0 - d / 2`` (the midpoint
    of the left and right columns, ``u_r = col - d``) and ``v = row - v0``,
    ``d = a u + b v + c`` becomes ``d = (a col + b row + c - a u0 - b v0) /
    (1 + a / 2)``, again a plane, so fitting the coefficients in left
    coordinates finds the same ground and the same departures; only the
    coefficients differ (by the factor ``1 + a / 2``, 1 without roll, and
    the origin).

    With the departure ``r = d - g`` (a surface nearer than the ground behind
    it has the larger disparity: ``r > 0`` is above the plane), a pixel is
    an obstacle when ``r > t`` (``t = threshold_px``; ``|r| > t`` with
    ``ObstacleTest.ABOVE_OR_BELOW``) and it or its upper or lower neighbour
    is one too (single-pixel obstacles along the column are discarded,
    section 3). The normal model of eq. 3 has, per pixel,

    .. math:: \\sigma^2 = \\sigma_d^2 + x^T \\Sigma x + \\sigma_u^2 (a^2 + b^2),
              \\qquad x = (col, row, 1)

    (``sigma_d`` the measurement noise, ``Sigma`` the plane's covariance,
    ``sigma_u`` the coordinate noise). The probability that the pixel is
    reported an obstacle is ``P = P(Δ > t)``, ``Δ ~ N(r, σ²)``, the paper's
    false-alarm integral with ``LSFE = r`` (``P(|Δ| > t)`` two-sided);
    excluding single-pixel obstacles ``P_FA = P_i - (1 - P_{i-1}) P_i (1 -
    P_{i+1})`` with the vertical neighbours, and ``certainty = 1 - P_FA``.
    An obstacle of relative height ``s = S / H`` whose top is at the pixel
    departs there by ``μ = g s / (1 - s)`` (eq. 2) and is detected with
    ``p_det = P(Δ > t)``, ``Δ ~ N(μ, σ²)`` (eq. 3); its vertical edge, from
    its foot, with ``1 - prod(1 - p_i)`` over the edge's pixels
    (``p_detection_edge``). ``Φ`` is evaluated with the logistic
    approximation of Bowling et al. (2009), absolute error below 1.5e-4.
    ``1 / σ``, smooth in (row, col), is exact on a grid of nodes (every
    8th row and 16th column) and bilinear in between; ``p_det`` and the
    edge's probability depend on (row, col) through ``g`` and ``σ`` only
    and are exact on nodes evenly spaced in ``g`` and in the column,
    bilinear in between. Invalid pixels (NaN, negative or infinite
    disparities) are carried as NaN through the arithmetic, never listed
    or masked, so that the cost does not depend on how many there are.

    The obstacle mask's side edges are the features tracked across frames
    (:func:`edge_features`, :func:`update_tracks`, section 4.2); they are
    reported, not used in the decision.

    References
    ----------
    S. Se, M. Brady, "Stereo Vision-based Obstacle Detection for Partially
    Sighted People", sections 2 to 5.
    """
    params = _check_params(params)
    disp = _as_map(disparity)
    grey = None
    if image is not None and params.pairing is not None:  # only the pairing reads it
        grey = as_image(image)
        check_same_shape(disp, grey, names=("disparity", "image"))
    elif image is not None:
        check_same_shape(disp, np.asarray(image), names=("disparity", "image"))
    if state is not None and not isinstance(state, PlaneState):
        raise InvalidInputError("state", "a PlaneState or None", type(state).__name__)
    generator = np.random.default_rng(params.seed if rng is None else rng)
    prior = None if state is None else predict(state, params)
    fit = _fit(disp, params, generator, None if prior is None else prior.plane)
    if prior is not None:
        posterior = update(prior, fit, params)
    else:
        posterior = initial_state(fit, params) if fit.found else None
    if posterior is None:
        return _empty_result(disp, params, fit)
    maps = _classify(disp, posterior.plane, posterior.covariance, fit, params)
    objects = None
    if params.pairing is not None:
        objects = _pair_objects(maps.obstacle, disp, grey, params.pairing)
    features = tracks = None
    if params.features is not None:
        features = _edge_features(maps.obstacle, disp, params.features)
        previous = state.tracks if isinstance(state, RansacState) else None
        previous = FeatureTracks.empty() if previous is None else previous
        tracks = _update_tracks(previous, features, disp.shape[0], params.features)
    posterior = RansacState(posterior.mean, posterior.covariance, posterior.misses, tracks=tracks)
    return RansacResult(
        certainty=maps.certainty,
        free=maps.free,
        roi=roi_mask(disp.shape, params.roi),
        plane=posterior.plane,
        fit=fit,
        state=posterior,
        departure=maps.departure,
        p_detection=maps.p_detection,
        p_detection_edge=maps.p_detection_edge,
        p_false_alarm=maps.p_false_alarm,
        objects=objects,
        features=features,
        tracks=tracks,
    )


def _as_map(disparity) -> np.ndarray:
    """The checked disparity as C-contiguous float32, uncopied when it is one; invalid values are left as they are.

    NaN, negative and infinite values are invalid: the sampling tests the
    pixels it draws (:func:`_sample_points`) and the departure turns them
    into NaN (:func:`_classify`), so that nothing costs more with more
    invalid pixels.
    """
    return np.ascontiguousarray(check_disparity(disparity, min_shape=(2, 2)), dtype=np.float32)


def _empty_result(disp: np.ndarray, params: RansacParams, fit: PlaneFit) -> RansacResult:
    """Nothing free: the fit has already warned."""
    nan_map = np.full(disp.shape, np.nan, dtype=np.float32)
    return RansacResult(
        certainty=np.zeros(disp.shape, dtype=np.float32),
        free=np.zeros(disp.shape, dtype=bool),
        roi=roi_mask(disp.shape, params.roi),
        plane=Plane(math.nan, math.nan, math.nan),
        fit=fit,
        state=None,
        departure=nan_map,
        p_detection=nan_map.copy(),
        p_detection_edge=nan_map.copy(),
        p_false_alarm=nan_map.copy(),
        objects=None if params.pairing is None else (),
    )


class _Maps(NamedTuple):
    departure: np.ndarray
    certainty: np.ndarray
    free: np.ndarray
    obstacle: np.ndarray
    p_detection: np.ndarray
    p_false_alarm: np.ndarray
    p_detection_edge: np.ndarray


def _classify(disp: np.ndarray, plane: Plane, covariance: np.ndarray, fit: PlaneFit, params: RansacParams) -> _Maps:
    """Departure everywhere; obstacles, probabilities and certainty from the first row that can be ground.

    `disp` is float32 and C-contiguous; NaN, negative and infinite values
    are invalid and leave NaN in the departure (``r + 0 sqrt(d)``: one
    arithmetic pass, whatever the share of invalid pixels). Invalid pixels
    are then carried as NaN through the probabilities, never listed or
    masked; the maps are carved from one block (:func:`_carve`).
    """
    n_rows, n_cols = disp.shape
    shape = (n_rows, n_cols)
    departure, certainty, p_detection, p_false_alarm, p_edge, free, obstacle, transposed = _carve(
        [(shape, np.float32)] * 5 + [(shape, bool)] * 2 + [((n_rows * n_cols,), np.float32)]
    )
    ground_row = np.float32(plane.b) * np.arange(n_rows, dtype=np.float32)[:, None] + np.float32(plane.c)
    ground_col = np.float32(plane.a) * np.arange(n_cols, dtype=np.float32)[None, :]
    np.subtract(disp, ground_col, out=departure)
    departure -= ground_row
    cv2.scaleAdd(cv2.sqrt(disp, dst=certainty), 0.0, departure, dst=departure)  # NaN where d < 0 or d = inf
    top = max(first_roi_row(n_rows, params.roi), _horizon_top(plane, n_rows, n_cols))
    maps = _Maps(departure, certainty, free, obstacle, p_detection, p_false_alarm, p_edge)
    for array, value in zip(maps[1:], (0.0, False, False, np.nan, np.nan, np.nan)):
        array[:top] = value
    if top < n_rows:
        scratch = transposed[: n_cols * (n_rows - top)].reshape(n_cols, n_rows - top)
        _classify_rows(maps, plane, covariance, fit, params, top, scratch)
    return maps


def _carve(specs: list[tuple[tuple[int, ...], type]]) -> list[np.ndarray]:
    """C-contiguous arrays of the given (shape, dtype) carved from one allocation of at least 4 MiB.

    NumPy asks the kernel to back allocations of 4 MiB and more with huge
    pages: a fresh full-size map then costs one page fault per 2 MiB
    instead of one per 4 KiB (up to 0.5 ms per fresh map otherwise).
    """
    sizes = [math.prod(shape) * np.dtype(dtype).itemsize for shape, dtype in specs]
    offsets = np.concatenate([[0], np.cumsum([-(-n // 64) * 64 for n in sizes])])  # 64-byte aligned
    buffer = np.empty(max(int(offsets[-1]), _HUGE_BLOCK_BYTES), dtype=np.uint8)
    return [buffer[o : o + n].view(dtype).reshape(shape) for (shape, dtype), o, n in zip(specs, offsets, sizes)]


_HUGE_BLOCK_BYTES = 1 << 22  # NumPy's threshold for huge pages


def _classify_rows(maps: _Maps, plane: Plane, covariance, fit: PlaneFit, params: RansacParams, top: int, scratch: np.ndarray) -> None:
    """Fill the maps' rows from `top` on.

    Work maps borrow the rows of outputs written later: `p_false_alarm`
    holds ``1 / σ``, `certainty` the Φ argument and then ``1 - P``,
    `p_detection` the flag probability P, `p_detection_edge` the second
    argument of the two-sided test, `free` the raw obstacle mask;
    `scratch` ((W, H - top) float32) serves :func:`_spread_ground`. P is
    NaN exactly on invalid pixels, P_FA also where ``g <= 0`` (the
    horizon's band), and the certainty is zeroed where P_FA is NaN: the
    invalid pixels are never listed, so that nothing costs more with more
    of them.
    """
    dep = maps.departure[top:]
    sigma_d = fit.residual_std_px if params.disparity_sigma_px is None else params.disparity_sigma_px
    if not math.isfinite(sigma_d):  # a track without this frame's fit: the paper's assumption
        sigma_d = 1.0
    grid = _SigmaGrid(plane, covariance, sigma_d, params.coordinate_sigma_px, maps.departure.shape, top)
    band, below = _below_horizon(plane, maps.departure.shape, top)
    inv_sigma = grid.spread(grid.nodes, grid.row_step, grid.col_step, out=maps.p_false_alarm[top:])
    work = (maps.certainty[top:], maps.p_detection_edge[top:])
    flagged = _flag_probability(dep, inv_sigma, params.threshold_px, params.obstacle_test, out=maps.p_detection[top:], work=work)
    p_fa = _exclude_single_pixels(flagged, out=maps.p_false_alarm[top:], scratch=maps.certainty[top:])
    p_fa[band] += _nan_unless(below)  # not classified where g <= 0 (a neighbour still, as in the crisp test)
    certainty = np.subtract(np.float32(1.0), p_fa, out=maps.certainty[top:])
    cv2.patchNaNs(certainty, 0.0)
    obstacle = _obstacles(dep, params.threshold_px, params.obstacle_test, out=maps.obstacle[top:], raw=maps.free[top:], work=work[1])
    free = np.isfinite(p_fa, out=maps.free[top:])  # classified
    np.greater(free, obstacle, out=free)  # and not an obstacle
    nodes = _ground_nodes(plane, grid, params, margin=_DETECTION_MARGIN)
    p_det = _detection_probability(nodes, grid, params, out=maps.p_detection[top:], scratch=scratch)
    p_det[band] += _nan_unless(below)
    nodes = _ground_nodes(plane, grid, params, margin=_EDGE_MARGIN)
    p_edge = _edge_detection_probability(plane, nodes, grid, params, out=maps.p_detection_edge[top:], scratch=scratch)
    p_edge[band] += _nan_unless(below)


_NAN_UNLESS = np.zeros((1, 256), dtype=np.float32)
_NAN_UNLESS[0, 0] = np.nan


def _nan_unless(mask: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """float32 0 where `mask`, NaN elsewhere (one table look-up, to be added), into `out` when given."""
    if mask.size == 0:
        return np.zeros(mask.shape, dtype=np.float32)
    return cv2.LUT(np.ascontiguousarray(mask).view(np.uint8), _NAN_UNLESS, dst=out)


def _horizon_top(plane: Plane, n_rows: int, n_cols: int) -> int:
    """First row where the plane's disparity can be positive (``b > 0`` by the prior)."""
    if not plane.b > 0:
        return n_rows
    rows = [(-plane.c - plane.a * col) / plane.b for col in (0.0, n_cols - 1.0)]
    return int(np.clip(math.floor(min(rows)), 0, n_rows))


def _below_horizon(plane: Plane, shape, top: int) -> tuple[slice, np.ndarray]:
    """The rows (from `top`) where ``g > 0`` fails somewhere, and ``g > 0`` on them (bool).

    ``g`` is linear, so only a band of rows below `top` is mixed; below it
    ``g > 0`` everywhere.
    """
    n_rows, n_cols = shape
    last_mixed = max((-plane.c - plane.a * col) / plane.b for col in (0.0, n_cols - 1.0))
    stop = int(np.clip(math.floor(last_mixed) + 1, top, n_rows))
    rows = np.arange(top, stop, dtype=np.float32)[:, None]
    ground = np.float32(plane.b) * rows + np.float32(plane.c) + np.float32(plane.a) * np.arange(n_cols, dtype=np.float32)
    return slice(0, stop - top), ground > 0


class _SigmaGrid:
    """``1 / σ`` of the normal model, exact on a grid of nodes, bilinear in between.

    ``σ^2 = σ_d^2 + x^T Σ x + σ_u^2 (a^2 + b^2)`` is a quadratic in (row,
    col) that varies by a few percent over a map; its inverse is evaluated
    at every `row_step`-th row from `top` and every `col_step`-th column
    (nodes beyond the map included) and interpolated by ``cv2.warpAffine``,
    whose 1/32 px sub-steps hold the node spacing exactly.
    """

    row_step = 8
    col_step = 16

    def __init__(self, plane: Plane, covariance, sigma_d: float, sigma_u: float, shape, top: int) -> None:
        self.shape = (shape[0] - top, shape[1])
        self.top = top
        self._cov = np.asarray(covariance, dtype=np.float64)
        self._base = sigma_d**2 + sigma_u**2 * (plane.a**2 + plane.b**2)
        self.nodes = self.at(self.node_rows(self.row_step), self.node_cols(self.col_step))
        self.high = float(self.nodes.max())  # bilinear stays within the nodes' range

    def node_rows(self, step: int) -> np.ndarray:
        return self.top + step * np.arange(-(-(self.shape[0] - 1) // step) + 1, dtype=np.float64)

    def node_cols(self, step: int) -> np.ndarray:
        return step * np.arange(-(-(self.shape[1] - 1) // step) + 1, dtype=np.float64)

    def at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(len(rows), len(cols)) float64 ``1 / σ`` at those rows and columns, exactly."""
        return self.inverse(rows[:, None], cols[None, :])

    def inverse(self, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """float64 ``1 / σ`` at rows `r` and columns `c` (broadcast together), exactly."""
        cov = self._cov
        variance = (cov[1, 1] * r + 2 * cov[1, 2]) * r + cov[2, 2] + self._base + (cov[0, 0] * c + 2 * cov[0, 2] + 2 * cov[0, 1] * r) * c
        return 1.0 / np.sqrt(np.maximum(variance, max(self._base, 1e-12)))  # x^T Σ x >= 0, whatever the rounding

    @functools.cached_property
    def gradient(self) -> tuple[float, float]:
        """Bounds of ``|d(1/σ)/d col|`` and ``|d(1/σ)/d row|`` from the nodes' differences (per px)."""
        nodes = self.nodes
        per_col = float(np.abs(np.diff(nodes, axis=1)).max()) / self.col_step if nodes.shape[1] > 1 else 0.0
        per_row = float(np.abs(np.diff(nodes, axis=0)).max()) / self.row_step if nodes.shape[0] > 1 else 0.0
        return per_col, per_row

    def spread(self, nodes: np.ndarray, row_step: int, col_step: int, *, out: np.ndarray | None = None) -> np.ndarray:
        """(H - top, W) float32 bilinear interpolation of values at nodes of that spacing, into `out` when given."""
        warp = np.float32([[1.0 / col_step, 0.0, 0.0], [0.0, 1.0 / row_step, 0.0]])
        size = (self.shape[1], self.shape[0])
        src = np.ascontiguousarray(nodes, dtype=np.float32)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return cv2.warpAffine(src, warp, size, dst=out, flags=flags, borderMode=cv2.BORDER_REPLICATE)


class _GroundNodes(NamedTuple):
    """Nodes evenly spaced in the plane's disparity ``g`` and in the column, (n_cols, n_g) float64 each.

    `warp` (2 x 3) takes a column node's (node index, row - top) to its
    coordinates (g index, column index) in the nodes; `col_step` is the
    spacing of the column nodes (every row is one) that
    :func:`_spread_ground` takes to the map. Without `warp` the nodes are
    those column nodes themselves, (H - top, n) on every row.
    """

    ground: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    warp: np.ndarray | None
    col_step: int


_DETECTION_ARGUMENT_STEP = 0.026
_DETECTION_MARGIN = 1.5  # on the argument's change between nodes along g, for the change of σ along g
_EDGE_MARGIN = 3.0  # the edge's product changes faster with g than its top's Φ
_MAX_GROUND_NODES = 4096
_MAX_COL_STEP = 32  # px; the curvature of 1 / σ along a row, which the spacing rule does not see


def _ground_nodes(plane: Plane, grid: _SigmaGrid, params: RansacParams, *, margin: float) -> _GroundNodes:
    """Nodes for ``p_detection`` and ``p_detection_edge``, which depend on (row, col) through ``g`` and ``σ`` only.

    Along ``g`` the nodes are spaced so that the detection's argument ``(g
    s / (1 - s) - t) / σ`` changes by at most ``0.026 / margin`` between
    two of them (1.5 for ``p_detection``, 3 for the edge, whose product
    changes faster with ``g`` than its top's Φ); along a line of constant
    ``g`` only ``σ`` changes, and the columns are spaced so that the
    argument changes by at most 0.026 there (with the bound of ``d(1/σ)``
    of :attr:`_SigmaGrid.gradient`), two columns at least. The values
    reach the map in two bilinear steps: onto every row at columns
    `col_step` apart (a power of 2 up to 32 over which ``g`` changes the
    argument by at most ``0.026 / margin``), then across the columns
    (:func:`_spread_ground`). Where the classified rows are fewer than the
    nodes along ``g`` (a small ``b``, few rows, or a small ``|a|``: the
    columns on every row would be fewer than the nodes), the nodes are
    those column nodes on every row instead (spaced as the columns of
    constant ``g`` need too), exact down the rows.
    """
    n_rows, n_cols = grid.shape
    a, b, c = plane
    ratio = params.obstacle_height_m / params.camera_height_m
    ratio = ratio / (1.0 - ratio)  # the detection's; the edge's top departs by g s, less
    argument_per_g = margin * ratio * grid.high
    col_step = _node_step(_DETECTION_ARGUMENT_STEP / (abs(a) * argument_per_g + 1e-12), min(n_cols - 1, _MAX_COL_STEP))
    span = col_step * -(-(n_cols - 1) // col_step)  # the last column node, at or beyond the map's
    corners = [a * col + b * row + c for col in (0.0, span) for row in (grid.top, grid.top + n_rows - 1.0)]
    low = max(min(corners), 0.0)
    high = max(max(corners), low)
    n_ground = min(max(math.ceil((high - low) * argument_per_g / _DETECTION_ARGUMENT_STEP) + 1, 2), _MAX_GROUND_NODES)
    per_col, per_row = grid.gradient
    reach = max(abs(low * ratio - params.threshold_px), abs(high * ratio - params.threshold_px))
    change = reach * (per_col + abs(a / b) * per_row) * span  # of the argument along a line of constant g
    n_node_cols = min(max(math.ceil(change / _DETECTION_ARGUMENT_STEP) + 1, 2), n_cols)
    sigma_step = span / (n_node_cols - 1)
    rows_step = _node_step(sigma_step, col_step)
    n_row_cols = -(-(n_cols - 1) // rows_step) + 1
    if n_rows * n_row_cols < (n_ground + 2) * (n_node_cols + 2):  # fewer nodes on every row: exact down the rows
        rows, cols = np.broadcast_arrays(
            grid.top + np.arange(n_rows, dtype=np.float64)[:, None], rows_step * np.arange(n_row_cols, dtype=np.float64)[None, :]
        )
        return _GroundNodes(a * cols + b * rows + c, rows, cols, None, rows_step)
    # One more node beyond each end, so that every point falls inside the nodes (the border extrapolates by rounding).
    g_step = (high - low) / (n_ground - 1) if high - low > 1e-9 else 1.0
    ground = low + g_step * np.arange(-1.0, n_ground + 1.0)[None, :]
    cols = sigma_step * np.arange(-1.0, n_node_cols + 1.0)[:, None]
    ground, cols = np.broadcast_arrays(ground, cols)
    rows = (ground - c - a * cols) / b
    warp = np.array(
        [[a * col_step / g_step, b / g_step, (c + b * grid.top - low) / g_step + 1.0], [col_step / sigma_step, 0.0, 1.0]]
    )
    return _GroundNodes(ground, rows, cols, warp, col_step)


def _spread_ground(values: np.ndarray, nodes: _GroundNodes, grid: _SigmaGrid, *, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """(H - top, W) float32 bilinear interpolation of values at :func:`_ground_nodes`, into `out`.

    ``cv2.warpAffine`` is ten times faster when each source coordinate
    follows one image axis, and five times faster again when it only
    blends whole rows: the oblique step is taken on the small grid of
    column nodes, transposed (a row per column node), the blend between
    column nodes on the transposed map (`scratch`, (W, H - top) float32),
    which ``cv2.transpose`` then writes into `out`.
    """
    n_rows, n_cols = grid.shape
    n_node_cols = -(-(n_cols - 1) // nodes.col_step) + 1
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if nodes.warp is None:  # on every row already
        columns = np.ascontiguousarray(values.T, dtype=np.float32)
    else:
        oblique = nodes.warp[:, [1, 0, 2]]  # (row - top, column node) -> node coordinates
        src = np.ascontiguousarray(values, dtype=np.float32)
        columns = cv2.warpAffine(src, oblique, (n_rows, n_node_cols), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    blend = np.float32([[1.0, 0.0, 0.0], [0.0, 1.0 / nodes.col_step, 0.0]])
    cv2.warpAffine(columns, blend, (n_rows, n_cols), dst=scratch, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return cv2.transpose(scratch, out)


def _detection_probability(nodes: _GroundNodes, grid: _SigmaGrid, params: RansacParams, *, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """``p_det = Φ((g s / (1 - s) - t) / σ)`` (eq. 2, 3): exact on the nodes (:func:`_ground_nodes`), bilinear between.

    The argument changes by less than 0.026 between two nodes, so that each
    interpolation errs by less than ``0.026^2 / 8 max|Φ''|``, 2e-5.
    """
    ratio = params.obstacle_height_m / params.camera_height_m
    z = (nodes.ground * (ratio / (1.0 - ratio)) - params.threshold_px) * grid.inverse(nodes.rows, nodes.cols)
    return _spread_ground(normal_cdf(z.astype(np.float32)), nodes, grid, out=out, scratch=scratch)


def _edge_detection_probability(
    plane: Plane, nodes: _GroundNodes, grid: _SigmaGrid, params: RansacParams, *, out: np.ndarray, scratch: np.ndarray
) -> np.ndarray:
    """Detection of an obstacle's vertical edge from its foot (section 3): exact on the nodes, bilinear between.

    An obstacle of relative height ``s`` with its foot at ground disparity
    ``g0`` keeps that disparity up its face, while the ground behind it
    loses ``b`` per row: its pixel ``k`` rows above the foot departs by ``b
    k``, up to the top's ``g0 s`` at ``m = g0 s / b`` rows (eq. 2). With
    ``p_k = Φ((min(b k, g0 s) - t) / σ)`` (eq. 3) the edge is detected with
    ``1 - prod_k (1 - p_k)^{w_k}``, ``k = 1 .. ceil(m)``, the top pixel
    weighted by the fraction ``w`` of it that the face covers (1 for the
    others), so that the probability grows continuously with ``g0``; pixels
    above the first row do not count (at the node's row). ``σ`` is the
    top's, whose term dominates (σ changes by a few percent over a whole
    map). The nodes are :func:`_ground_nodes`': every column of nodes has
    the same ``g0``, so the products are computed once per ``g0`` at a few
    levels of ``1 / σ`` (0.5 % apart, :func:`_edge_log_products`) and each
    node takes them linearly between levels; the rows where a face reaches
    above the first row are computed per pixel (:func:`_edge_rows_cut`). Measured
    against the exact product with ``math.erf`` on a KITTI and a synthetic
    frame: within 7e-4, Φ's own error included (as the (row, col) nodes
    before them).
    """
    ratio = params.obstacle_height_m / params.camera_height_m
    t = params.threshold_px
    if nodes.warp is None:  # nodes on every row: each its own g0, its pixel rows whole
        top = np.maximum(nodes.ground, 0.0) * ratio
        height = top / plane.b
        inv_sigma = grid.inverse(np.maximum(nodes.rows - height, 0.0), nodes.cols)
        values = _edge_product(top.ravel(), height.ravel(), nodes.rows.ravel(), inv_sigma.ravel(), plane.b, t)
        return _spread_ground(values.reshape(top.shape), nodes, grid, out=out, scratch=scratch)
    top = np.maximum(nodes.ground[0], 0.0) * ratio  # the top's departure g0 s, (n_g,): g is the same down the node columns
    height = top / plane.b  # m, rows (b > 0 by the prior)
    inv_sigma = grid.inverse(np.maximum(nodes.rows - height, 0.0), nodes.cols)
    low, high = float(inv_sigma.min()), float(inv_sigma.max())
    spread = math.log(high / low)
    n_levels = 1 if not spread > 0 else min(256, math.ceil(spread / _EDGE_SIGMA_STEP) + 1)
    levels = -np.expm1(_edge_log_products(top, height, np.linspace(low, high, n_levels), plane.b, t))  # (n_levels, n_g)
    if n_levels == 1:
        values = np.broadcast_to(levels, inv_sigma.shape)
    else:
        position = (inv_sigma - low) * ((n_levels - 1) / (high - low))
        level = np.minimum(position.astype(np.intp), n_levels - 2)
        index = level * levels.shape[1] + np.arange(levels.shape[1])
        flat = levels.ravel()
        below = flat.take(index)
        values = flat.take(index + levels.shape[1])  # the next level
        values -= below
        values *= position - level
        values += below
    _spread_ground(values, nodes, grid, out=out, scratch=scratch)
    _edge_rows_cut(plane, grid, ratio, t, out=out)
    return out


def _edge_rows_cut(plane: Plane, grid: _SigmaGrid, ratio: float, threshold: float, *, out: np.ndarray) -> None:
    """Overwrite the first rows of `out`, those where some edge's face reaches above the first row, exactly.

    There the product loses the pixels above the map, a step at each whole
    row that interpolation would blur; with the horizon on the map there
    are none. The rows form a band from `top`: ``r < floor(m) + 1`` with ``m
    = g s / b`` growing by ``s < 1`` per row.
    """
    n_rows, n_cols = grid.shape
    rows = grid.top + np.arange(n_rows, dtype=np.float64)
    highest = max(plane.a * (n_cols - 1.0), 0.0) + plane.b * rows + plane.c  # the largest g of each row
    cut = rows < np.floor(np.maximum(highest, 0.0) * ratio / plane.b) + 1
    n_cut = int(np.argmin(cut)) if not cut.all() else n_rows
    if n_cut == 0:
        return
    r, c = np.broadcast_arrays(rows[:n_cut, None], np.arange(n_cols, dtype=np.float64)[None, :])
    top = np.maximum(plane.a * c + plane.b * r + plane.c, 0.0) * ratio
    height = top / plane.b
    inv_sigma = grid.inverse(np.maximum(r - height, 0.0), c)
    values = _edge_product(top.ravel(), height.ravel(), r.ravel(), inv_sigma.ravel(), plane.b, threshold)
    out[:n_cut] = values.reshape(n_cut, n_cols)


def _edge_log_products(top: np.ndarray, height: np.ndarray, levels: np.ndarray, b: float, threshold: float) -> np.ndarray:
    """(n_levels, n) float64 ``log prod_k (1 - p_k)^{w_k}`` of whole edges (on the map) for (n,) tops, at levels of ``1 / σ``.

    The whole pixels' cumulative sums ``F(n)`` at each level (as in
    :func:`_edge_product`), and the partial top pixel's ``w log(1 -
    Φ((g0 s - t) / σ))``.
    """
    whole = np.floor(height).astype(np.intp)
    k = np.arange(1, int(whole.max()) + 1)
    z = ((b * k[None, :] - threshold) * levels[:, None]).astype(np.float32)
    sums = np.zeros((len(levels), len(k) + 1))
    sums[:, 1:] = np.cumsum(_log_missed(z), axis=1)
    total = sums[:, whole]
    top_z = ((top - threshold)[None, :] * levels[:, None]).astype(np.float32)
    total += (height - whole) * _log_missed(top_z)
    return total


_EDGE_SIGMA_STEP = 0.005  # relative spacing of the levels of 1 / σ the edge's sums are tabulated at


def _edge_product(top, height, foot_row, inv_sigma, b: float, threshold: float) -> np.ndarray:
    """``1 - prod_k (1 - p_k)^{w_k}`` for (n,) edges given by their top's departure, rows, foot row and ``1 / σ``.

    The whole pixels ``k = 1 .. floor(m)`` depart by ``b k`` whatever the
    edge: their sums ``F(n) = sum_{k <= n} log(1 - Φ((b k - t) / σ))`` are
    tabulated once per frame for a few levels of ``1 / σ`` (0.5 % apart,
    linear between them) and looked up; the partial top pixel adds ``w
    log(1 - Φ((g0 s - t) / σ))``. Pixels above the first row are left out
    (`foot_row` whole).
    """
    whole = np.minimum(np.floor(height), foot_row).astype(np.intp)  # whole pixels on the map
    low, high = float(inv_sigma.min()), float(inv_sigma.max())
    spread = math.log(high / low)
    n_levels = 1 if not spread > 0 else min(256, math.ceil(spread / _EDGE_SIGMA_STEP) + 1)
    k = np.arange(1, int(whole.max()) + 1)
    z = ((b * k[None, :] - threshold) * np.linspace(low, high, n_levels)[:, None]).astype(np.float32)
    table = np.zeros((n_levels, len(k) + 1))
    table[:, 1:] = np.cumsum(_log_missed(z), axis=1)
    if n_levels == 1:
        total = table[0, whole]
    else:
        position = (inv_sigma - low) * ((n_levels - 1) / (high - low))
        level = np.minimum(position.astype(np.intp), n_levels - 2)
        blend = position - level
        flat = table.ravel()
        index = level * table.shape[1] + whole
        below = flat.take(index)
        total = flat.take(index + table.shape[1])  # the next level
        total -= below
        total *= blend
        total += below
    fraction = height - np.floor(height)
    fraction *= foot_row - np.floor(height) >= 1  # the top pixel, if on the map
    total += fraction * _log_missed(((top - threshold) * inv_sigma).astype(np.float32))
    return -np.expm1(total)


def _log_missed(z: np.ndarray) -> np.ndarray:
    """float64 ``log(1 - Φ(z))`` (float32 ``z``), -69 where ``Φ(z)`` rounds to 1."""
    missed = np.subtract(np.float32(1.0), normal_cdf(z))
    return np.log(np.maximum(missed, np.float32(1e-30))).astype(np.float64)


def _node_step(limit: float, most: int) -> int:
    """The largest power of 2 that is at most `limit` and `most` (1 at least)."""
    step = 1
    while step * 2 <= min(limit, most):
        step *= 2
    return step


_PHI_CLIP = 9.0  # Φ(9) is 1 in float32, and exp's argument stays within +-66


def _phi_of(z: np.ndarray, *, out: np.ndarray) -> np.ndarray:
    """:func:`normal_cdf` of 2-D float32 `z` into `out` (not `z`), `z` clipped to +-9 in place; NaN gives a finite value.

    ``cv2.min`` and ``cv2.max`` clip ten times faster than NumPy's NaN-aware
    ``clip`` and leave no NaN: ``cv2.exp`` is ten times slower on NaN, and
    on results that overflow or are subnormal, so its cost would grow with
    the share of invalid pixels. The caller restores the NaN.
    """
    cv2.min(z, _PHI_CLIP, dst=z)
    cv2.max(z, -_PHI_CLIP, dst=z)
    y = cv2.multiply(z, z, dst=out, scale=float(_CDF_CUBIC))
    y += _CDF_LINEAR
    y *= z
    cv2.exp(y, y)
    y += np.float32(1.0)
    return cv2.divide(1.0, y, dst=y)


def _flag_probability(
    departure: np.ndarray, inv_sigma: np.ndarray, threshold: float, test: ObstacleTest, *,
    out: np.ndarray, work: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """Probability that the pixel is reported an obstacle, ``Δ ~ N(r, σ²)``, into `out`; NaN where r is NaN.

    ``ABOVE``: ``P(Δ > t) = Φ((r - t)/σ)`` (the paper's integral from the
    threshold to infinity); ``ABOVE_OR_BELOW``: ``P(|Δ| > t) = Φ((|r| -
    t)/σ) + Φ(-(|r| + t)/σ)``. The NaN of r come back as ``P + 0 r``
    (:func:`_phi_of` drops them). Both `work` maps are overwritten.
    """
    t = np.float32(threshold)
    z = work[0]
    magnitude = departure if test is ObstacleTest.ABOVE else np.abs(departure, out=work[1])
    np.subtract(magnitude, t, out=z)
    z *= inv_sigma
    flagged = _phi_of(z, out=out)
    if test is not ObstacleTest.ABOVE:
        far = np.add(magnitude, t, out=work[1])
        far *= inv_sigma
        np.negative(far, out=far)
        flagged += _phi_of(far, out=z)
    return cv2.scaleAdd(departure, 0.0, flagged, dst=flagged)


def _exclude_single_pixels(flagged: np.ndarray, *, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """``P_i - (1 - P_{i-1}) P_i (1 - P_{i+1})`` down each column into `out`; outside the map counts as 0.

    A NaN P (not classified) counts as 0 for its neighbours and stays NaN
    itself. `scratch` (float32, the shape of `flagged`) is overwritten.
    """
    clear = np.subtract(np.float32(1.0), flagged, out=scratch)
    cv2.patchNaNs(clear, 1.0)
    if len(flagged) == 1:
        out[:] = 1.0
    else:
        np.multiply(clear[:-2], clear[2:], out=out[1:-1])
        out[0] = clear[1]
        out[-1] = clear[-2]
    out *= flagged  # P_i (1 - P_{i-1}) (1 - P_{i+1})
    return np.subtract(flagged, out, out=out)


def _obstacles(departure: np.ndarray, threshold: float, test: ObstacleTest, *, out: np.ndarray, raw: np.ndarray, work: np.ndarray) -> np.ndarray:
    """``r > t`` (``|r| > t`` for ``ABOVE_OR_BELOW``) with single pixels along the column discarded, into `out`.

    The crisp counterpart of P_FA. `raw` (bool) and `work` (float32) are
    overwritten.
    """
    departs = departure if test is ObstacleTest.ABOVE else np.abs(departure, out=work)
    raw = np.greater(departs, np.float32(threshold), out=raw)  # NaN compares False
    out[0] = False
    out[1:] = raw[:-1]
    out[:-1] |= raw[1:]
    out &= raw
    return out


def edge_string_probability(p, *, axis: int = -1) -> np.ndarray:
    """Probability that a vertical edge string is detected: at least one of its pixels is (section 3).

    Parameters
    ----------
    p : float ndarray, probabilities in [0, 1]; NaN = a pixel without measurement
        The detection probability of each pixel of the string (eq. 3), the
        pixels along `axis`. A NaN pixel detects nothing (counts as 0).
    axis : int
        The axis along the string.

    Returns
    -------
    float64 ndarray
        ``1 - prod_i (1 - p_i)`` (the pixels taken as independent), `p`'s
        shape without `axis`; 0 for an empty string.

    Raises
    ------
    InvalidInputError
        A probability outside [0, 1] or an axis `p` does not have.

    References
    ----------
    S. Se, M. Brady, "Stereo Vision-based Obstacle Detection for Partially
    Sighted People", section 3.
    """
    values = np.asarray(p, dtype=np.float64)
    if values.ndim == 0 or not -values.ndim <= axis < values.ndim:
        raise InvalidInputError("axis", f"an axis of p's {values.ndim} dimensions", axis)
    values = np.nan_to_num(values, nan=0.0)
    if np.any((values < 0.0) | (values > 1.0)):
        raise InvalidInputError("p", "probabilities in [0, 1] (NaN: no measurement)", "values outside")
    return 1.0 - np.prod(1.0 - values, axis=axis)


_CDF_CUBIC = np.float32(-0.07056)
_CDF_LINEAR = np.float32(-1.5976)


def normal_cdf(z, *, out: np.ndarray | None = None) -> np.ndarray:
    """Standard normal CDF ``Φ(z)`` in float32, absolute error below 1.5e-4; NaN stays NaN.

    ``Φ(z) ≈ 1 / (1 + exp(-(0.07056 z^3 + 1.5976 z)))`` (S. R. Bowling, M. T.
    Khasawneh, S. Kaewkuekool, B. R. Cho, "A logistic approximation to the
    cumulative normal distribution", J. Industrial Engineering and
    Management 2(1), 2009). `out` (float32, the shape of `z`, may be `z`
    itself) receives the result; a new array otherwise.
    """
    z = np.asarray(z, dtype=np.float32)
    y = np.multiply(z, z) if out is None or out is z else np.multiply(z, z, out=out)
    y *= _CDF_CUBIC
    y += _CDF_LINEAR
    y *= z
    # exp stays a normal float32: subnormal results are 20 times slower and change Φ by < 1e-26.
    np.clip(y, np.float32(-60.0), np.float32(60.0), out=y)
    if y.ndim == 2 and y.flags.c_contiguous:
        cv2.exp(y, y)  # twice as fast as np.exp
    else:
        np.exp(y, out=y)
    y += np.float32(1.0)
    return np.divide(np.float32(1.0), y, out=y if out is None else out)


# ------------------------------------------------------------------- objects


class _Edges(NamedTuple):
    """Obstacle side edge strings, each (n,): side (-1 left, +1 right), mean col, row span, mean disparity."""

    side: np.ndarray
    col: np.ndarray
    top: np.ndarray
    bottom: np.ndarray
    disparity: np.ndarray
    left_grey: np.ndarray
    right_grey: np.ndarray


def _pair_objects(obstacle: np.ndarray, disp: np.ndarray, grey: np.ndarray | None, params: PairingParams) -> tuple[PairedObject, ...]:
    """Pair the obstacles' left and right side edges by mutual admiration (section 5.1)."""
    edges = _edge_strings(
        obstacle, disp, grey, min_rows=params.min_edge_rows, max_edges=params.max_edges,
        reference_rows=params.reference_rows, side_offset_px=params.side_offset_px,
    )
    if len(edges.col) < 2:
        return ()
    score = _pair_scores(edges, grey, obstacle.shape[0], params)
    return _mutual_admiration(edges, score, params.threshold)


def _edge_strings(
    obstacle: np.ndarray, disp: np.ndarray, grey: np.ndarray | None, *,
    min_rows: int, max_edges: int, reference_rows: int, side_offset_px: int,
) -> _Edges:
    """Connected strings of the obstacle mask's left and right boundary pixels, longest first.

    Strings shorter than `min_rows` rows of `reference_rows`-row images are
    dropped; the `max_edges` longest are kept (left sides before right ones
    among equal lengths, then in the order of their first pixel). Both
    sides are labelled in one image, left boundary | an empty column |
    right boundary, so that one ``cv2.connectedComponents`` serves both.
    """
    n_rows, n_cols = obstacle.shape
    scale = reference_rows / n_rows
    inside = np.zeros((n_rows, n_cols + 2), dtype=bool)
    inside[:, 1:-1] = obstacle
    both = np.zeros((n_rows, 2 * n_cols + 1), dtype=np.uint8)
    np.greater(inside[:, 1:-1], inside[:, :-2], out=both[:, :n_cols].view(bool))  # inside, its left neighbour not
    np.greater(inside[:, 1:-1], inside[:, 2:], out=both[:, n_cols + 1 :].view(bool))
    points = cv2.findNonZero(both)  # (col, row) pairs, row by row; 6 times faster than np.nonzero here
    if points is None or points.size == 0:
        return _Edges(*(np.zeros(0) for _ in range(7)))
    points = points.reshape(-1, 2)
    # Without stats: connectedComponentsWithStats is 10 times slower on these sparse masks.
    count, labels = cv2.connectedComponents(both, connectivity=8)
    cols, rows = points[:, 0], points[:, 1]
    label = labels[rows, cols]
    right = cols > n_cols
    cols = cols - right * (n_cols + 1)  # the map's column
    top = np.full(count, n_rows, dtype=np.int64)
    np.minimum.at(top, label, rows)
    bottom = np.full(count, -1, dtype=np.int64)
    np.maximum.at(bottom, label, rows)
    keep = np.flatnonzero((bottom[1:] - top[1:] + 1) * scale >= min_rows) + 1
    if len(keep) == 0:
        return _Edges(*(np.zeros(0) for _ in range(7)))
    side = np.zeros(count)
    side[label] = np.where(right, 1.0, -1.0)
    weight = np.maximum(np.bincount(label, minlength=count), 1).astype(np.float64)
    mean_col = np.bincount(label, cols, minlength=count) / weight
    values = disp[rows, cols]
    values[~_valid(values)] = 0.0  # a few boundary pixels; the map may hold negative or infinite invalid values
    mean_disp = np.bincount(label, values, minlength=count) / weight
    grey_l, grey_r = _side_intensities(grey, rows, cols, label, count, weight, side_offset_px)
    order = keep[np.lexsort((keep, side[keep], top[keep] - bottom[keep]))][:max_edges]
    return _Edges(side[order], mean_col[order], top[order], bottom[order], mean_disp[order], grey_l[order], grey_r[order])


def _side_intensities(grey, rows, cols, label, count, weight, offset):
    """Mean grey level `offset` px left and right of each string's pixels (zeros without an image)."""
    if grey is None:
        return np.zeros(count), np.zeros(count)
    n_cols = grey.shape[1]
    left = grey[rows, np.clip(cols - offset, 0, n_cols - 1)].astype(np.float64)
    right = grey[rows, np.clip(cols + offset, 0, n_cols - 1)].astype(np.float64)
    w = np.maximum(weight, 1)
    return np.bincount(label, left, minlength=count) / w, np.bincount(label, right, minlength=count) / w


def _pair_scores(edges: _Edges, grey: np.ndarray | None, n_rows: int, params: PairingParams) -> np.ndarray:
    """(n, n) pair scores (section 5.2), inf where edge j is not a right side right of left side i.

    Positions, lengths and disparities in the paper's 128-row scale; the
    intensity factors only with an image.
    """
    s = params.reference_rows / n_rows
    col, disp = edges.col * s, edges.disparity * s
    mid = 0.5 * (edges.top + edges.bottom) * s
    length = (edges.bottom - edges.top + 1) * s
    du = np.abs(col[:, None] - col[None, :])
    with np.errstate(divide="ignore"):
        score = params.k1 * np.abs(disp[:, None] - disp[None, :])
        score += params.k2 / du + params.k3 * du
    score += params.k4 * np.abs(mid[:, None] - mid[None, :]) + params.k5 * np.abs(length[:, None] - length[None, :])
    if grey is not None:
        cross = np.abs(edges.left_grey[:, None] - edges.right_grey[None, :])
        score += params.k6 * 2.0 * (cross + cross.T)
        score += _background_factor(edges, grey, params.k7)
    order = (edges.side[:, None] < 0) & (edges.side[None, :] > 0) & (edges.col[:, None] < edges.col[None, :])
    pair = order | order.T
    return np.where(pair, score, np.inf)


def _background_factor(edges: _Edges, grey: np.ndarray, k7: float) -> np.ndarray:
    """``k7 / |G - I_av|`` with ``I_av`` the mean of a 3 x 3 patch midway between the two edges."""
    n_rows, n_cols = grey.shape
    patch = cv2.blur(grey.astype(np.float32), (3, 3), borderType=cv2.BORDER_REPLICATE)
    mid_row = np.clip(np.rint(0.25 * (edges.top[:, None] + edges.bottom[:, None] + edges.top[None, :] + edges.bottom[None, :])), 0, n_rows - 1)
    mid_col = np.clip(np.rint(0.5 * (edges.col[:, None] + edges.col[None, :])), 0, n_cols - 1)
    contrast = np.abs(float(grey.mean()) - patch[mid_row.astype(np.intp), mid_col.astype(np.intp)])
    with np.errstate(divide="ignore"):
        return k7 / contrast


def _mutual_admiration(edges: _Edges, score: np.ndarray, threshold: float) -> tuple[PairedObject, ...]:
    """Pairs that choose each other as their lowest score below `threshold`, repeated until none is left."""
    score = np.where(score <= threshold, score, np.inf)
    alive = np.ones(len(score), dtype=bool)
    objects = []
    index = np.arange(len(score))
    while True:
        masked = np.where(alive[:, None] & alive[None, :], score, np.inf)
        choice = np.argmin(masked, axis=1)
        mutual = alive & np.isfinite(masked[index, choice]) & (choice[choice] == index) & (index < choice)
        if not mutual.any():
            break
        for i in np.flatnonzero(mutual):  # a handful of objects
            j = choice[i]
            left, right = (i, j) if edges.col[i] < edges.col[j] else (j, i)
            objects.append(
                PairedObject(
                    left_col=float(edges.col[left]),
                    right_col=float(edges.col[right]),
                    top_row=int(min(edges.top[i], edges.top[j])),
                    bottom_row=int(max(edges.bottom[i], edges.bottom[j])),
                    disparity_px=float(0.5 * (edges.disparity[i] + edges.disparity[j])),
                    score=float(score[i, j]),
                )
            )
            alive[[i, j]] = False
    return tuple(objects)


# --------------------------------------------------------------------- checks


def _check_params(params) -> RansacParams:
    if params is None:
        return _DEFAULT_PARAMS
    if not isinstance(params, RansacParams):
        raise InvalidParameterError("params", "a RansacParams or None", type(params).__name__)
    return params


def _check_fit(measurement, *, found: bool) -> None:
    if not isinstance(measurement, PlaneFit):
        raise InvalidInputError("measurement", "a PlaneFit", type(measurement).__name__)
    if found and not measurement.found:
        raise InvalidInputError("measurement", "a PlaneFit that found a plane", "found=False")


_DEFAULT_PARAMS = RansacParams()

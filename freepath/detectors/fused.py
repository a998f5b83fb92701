"""Free path from fused cues: the tracked ground plane, curb edges and an appearance model trained online.

Geometry alone cannot tell a level sidewalk or verge from the road; colour
and texture can, but need to be told which is which. Here the geometry
tells them, frame by frame (Sanberg et al. 2015): the pixels it is sure of
train a colour and texture classifier, carried along a session with
exponential forgetting, and the classifier decides where the geometry
cannot. Everything is computed on a map reduced by an integer factor
(`work_rows`) and the maps returned are at the disparity map's size.

1. The ground plane ``g = a col + b row + c`` is fitted by RANSAC under
   ransac's orientation prior and tracked by its Kalman filter
   (:func:`freepath.detectors.ransac.fit_ground_plane`, ``predict``,
   ``update``).
2. Curb and drop-off edges are where the median-filtered departure from the
   plane changes steeply near the ground (curb's strength and near-ground
   tests, on the reduced map).
3. The camera's own path is the part of the near-plane pixels connected to
   the bottom of the image without crossing a kerb, and not beyond the
   first kerb out from the path's centre along a row.
4. Pixels on the plane inside the path's core (the camera's own way) train
   the *free* class; pixels far off the plane, near it beyond a kerb, or
   above the horizon the *other* class, of a naive-Bayes model over
   quantised grey level, local contrast at two scales and, with a colour
   image, chroma.
5. ``certainty = on-plane score x appearance`` inside the path; ``free``
   is its part connected to the bottom of the image, closed, and the
   certainty returned leans towards it. docs/methods/fused.md has the
   details and the figures.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from freepath._checks import check_int, check_range, check_same_shape
from freepath.shared import SharedProducts, checked_map
from freepath.detectors import value_grid
from freepath.detectors.curb import EDGE_LEGEND
from freepath.detectors.ransac import (
    DEPARTURE_LEGEND,
    Plane,
    PlaneState,
    RansacParams,
    departure_classes,
    fit_ground_plane,
    initial_state,
    predict,
    update,
)
from freepath.detectors.ransac import params_for_rig as _ransac_params_for_rig
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row, roi_mask

if TYPE_CHECKING:
    from freepath.rig import Rig

__all__ = [
    "SEARCH_SPACE",
    "AppearanceModel",
    "FusedParams",
    "FusedResult",
    "FusedState",
    "PathClass",
    "WorkMaps",
    "detect_fused",
    "params_for_rig",
    "track_fused",
]


# ------------------------------------------------------------------ settings

#: The plane fit: ransac's, with a tighter inlier tolerance (the reduced map's disparities are means of
#: several, and the road alone should fit; `plane_tolerance_ground_rows` replaces it unless None) and the
#: points drawn from the bottom 30 % of the rows (the ground under the camera, not the level beyond a step
#: ahead), 600 of them scoring the hypotheses (OpenCV's product of 200 x 1000 is up to 10 times slower on a
#: busy machine); no feature tracks.
_PLANE = RansacParams(inlier_tolerance_px=0.5, sample_rows_frac=(0.7, 1.0), iterations=200, max_points=600, features=None)


@dataclass(frozen=True)
class FusedParams:
    """Settings of the fused detector.

    Departures from the plane are measured relative to the plane's own
    disparity ``g``: a level surface ``S`` above the ground seen by a
    camera at height ``h`` departs by ``r = g S / (h - S)`` wherever it is
    seen, so one relative tolerance means one height at every distance and
    on every rig.

    Parameters
    ----------
    work_rows : int
        Rows of the reduced map the cues are computed on, about (120: a
        factor of 3 at 375 rows, 4 at 480); the factor is the nearest
        integer ``>= 1``.
    tolerance_rel : float
        A pixel is on the plane when ``|r| <= t = max(tolerance_ground_rows u,
        tolerance_rel g)`` (0.06: a level surface ``0.057 h`` high, 9.3 cm at
        1.65 m, 8.5 cm at 1.5 m, below a 10 to 15 cm kerb; on KITTI's training
        frames 0.075 and 0.09 do 0.005 IoU better and call a 12 cm kerb seen
        from 1.5 m free, or nearly).
    tolerance_ground_rows : float
        Floor of that tolerance far away, in ground rows ``u = |(a, b)| H /
        240`` px, the disparity the plane gains over a row of a 240-row map
        (curb's unit: the same at any image size and rig; 0.6, 0.3 px on KITTI).
    sure_factor : float
        Geometry-sure pixels for training: the free class within ``tolerance /
        sure_factor``, the other beyond ``tolerance x sure_factor`` (2).
    edge_threshold : float
        Curb's strength test on the reduced map: the filtered departure's
        gradient at least this fraction of the plane's ``|(a, b)|`` (0.6).
    edge_near_rel : float
        Curb's near-ground test: ``|filtered departure| <= edge_near_rel g``
        (0.25).
    edge_min_disparity_px : float
        Edges only where the plane's disparity is at least this, px (10; see
        :func:`params_for_rig`: 20 m).
    path_centre_frac : float
        Column of the path's centre, as a fraction of the width (0.5); the
        lateral kerb test starts there, the core is centred on it.
    seed_rows_frac : float
        The bottom fraction of rows whose near-plane pixels seed the path (0.15).
    core_half_width_m : float
        Only path pixels within this lateral distance of the path's centre
        train the free class, metres (1.0; inf = the whole path): the ground
        under the camera's own way, not a level verge beside it. A pixel of
        plane disparity ``g`` at column offset ``u`` from the centre is
        ``u B / g`` metres aside.
    baseline_m : float
        The rig's baseline, metres, for that distance (0.12; see :func:`params_for_rig`).
    bins_grey : int
        Grey levels quantised in this many bins (32).
    bins_texture : int
        Each of the two local-contrast features in this many bins (8).
    bins_chroma : int
        With a colour image, each of Lab's a and b in this many bins (8).
    forgetting : float
        The model carried from the previous frame is weighted by this before
        the frame's counts are added, in [0, 1) (0.5; 0 = per frame only).
    carry_similarity : float
        The carried counts are weighted by ``forgetting x clip((b - s) / (1 -
        s), 0, 1)``, ``b`` the least Bhattacharyya coefficient over the
        feature groups between the carried and this frame's free-class
        histograms, ``s = carry_similarity`` (0.8): a walk's consecutive
        frames give 0.99 and more, unrelated scenes (KITTI's training frames
        in a row) 0.1 to 0.6, so a model is not carried into another scene.
    prior_counts : float
        Laplace smoothing of the histograms, counts per bin (2).
    appearance_weight : float
        Exponent of the appearance probability in the certainty, >= 0 (1; 0
        = geometry alone).
    smooth_px : int
        Side of the box filter of the appearance probability on the reduced
        map, odd (9).
    close_px : int
        Side of the elliptic closing of the decision on the reduced map, odd
        (15; 1 = none).
    decision_weight : float
        The certainty returned is ``(1 - v) c + v F``, ``F`` the decision
        (1 in ``free``), in [0, 1] (0.5): the region, connected and closed,
        is evidence the pixel-wise ``c`` lacks.
    free_threshold : float
        The decision keeps ``c >= free_threshold`` (0.2), then only the
        part connected to the seed rows.
    road_profile : bool
        Correct the plane row by row by the median departure of the path's
        pixels in the row (True): a road is no plane far ahead.
    kerb_walls_only : bool
        Only kerbs (edges along the way) cut the path's components (True);
        False: every edge, steps across the way and the matcher's bands too
        (0.007 IoU less on KITTI's training frames).
    plane_tolerance_ground_rows : float or None
        The plane fit's inlier tolerance in ground rows of the rig's flat
        ground, ``ground_px_per_row H / 240`` px each (1.0: 0.51 px on KITTI);
        None = ``plane.inlier_tolerance_px`` as it is.
    ground_px_per_row : float
        The rig's flat ground gains this disparity per pixel row, px (``B
        cos(pitch) / h``; 0.078, the synthetic rig's; see :func:`params_for_rig`).
    plane : RansacParams
        The ground plane fit and its Kalman track, for the full-size map
        (their rates per pixel are scaled to the reduced map); ransac's
        defaults but an inlier tolerance of 0.5 px (replaced by
        `plane_tolerance_ground_rows`), 600 scoring points, and the points
        drawn from the bottom 30 % of the rows (the ground under the camera,
        not the level beyond a step ahead).
    roi : RegionOfInterest
        Rows classified (the whole image).
    """

    work_rows: int = 120
    tolerance_rel: float = 0.06
    tolerance_ground_rows: float = 0.6
    sure_factor: float = 2.0
    edge_threshold: float = 0.6
    edge_near_rel: float = 0.25
    edge_min_disparity_px: float = 10.0
    path_centre_frac: float = 0.5
    seed_rows_frac: float = 0.15
    core_half_width_m: float = 1.0
    baseline_m: float = 0.12
    bins_grey: int = 32
    bins_texture: int = 8
    bins_chroma: int = 8
    forgetting: float = 0.5
    carry_similarity: float = 0.8
    prior_counts: float = 2.0
    appearance_weight: float = 1.0
    smooth_px: int = 9
    close_px: int = 15
    decision_weight: float = 0.5
    free_threshold: float = 0.2
    road_profile: bool = True
    kerb_walls_only: bool = True
    plane_tolerance_ground_rows: float | None = 1.0
    ground_px_per_row: float = 0.078
    plane: RansacParams = field(default_factory=lambda: _PLANE)
    roi: RegionOfInterest = RegionOfInterest.WHOLE_IMAGE

    def __post_init__(self) -> None:
        check_int("work_rows", self.work_rows, 8, 100_000)
        check_range("tolerance_rel", self.tolerance_rel, 0.0, 1.0, low_open=True)
        check_range("tolerance_ground_rows", self.tolerance_ground_rows, 0.0, math.inf, high_open=True)
        check_range("sure_factor", self.sure_factor, 1.0, math.inf, high_open=True)
        check_range("edge_threshold", self.edge_threshold, 0.0, math.inf, low_open=True, high_open=True)
        check_range("edge_near_rel", self.edge_near_rel, 0.0, math.inf, low_open=True, high_open=True)
        check_range("edge_min_disparity_px", self.edge_min_disparity_px, 0.0, math.inf, high_open=True)
        check_range("path_centre_frac", self.path_centre_frac, 0.0, 1.0)
        check_range("seed_rows_frac", self.seed_rows_frac, 0.0, 1.0, low_open=True)
        check_range("core_half_width_m", self.core_half_width_m, 0.0, math.inf, low_open=True)
        check_range("baseline_m", self.baseline_m, 0.0, math.inf, low_open=True, high_open=True)
        check_int("bins_grey", self.bins_grey, 1, 64)
        check_int("bins_texture", self.bins_texture, 1, 16)
        check_int("bins_chroma", self.bins_chroma, 1, 16)
        check_range("forgetting", self.forgetting, 0.0, 1.0, high_open=True)
        check_range("carry_similarity", self.carry_similarity, 0.0, 1.0, high_open=True)
        check_range("prior_counts", self.prior_counts, 0.0, math.inf, low_open=True, high_open=True)
        check_range("appearance_weight", self.appearance_weight, 0.0, 10.0)
        check_int("smooth_px", self.smooth_px, 1, 31)
        for name in ("smooth_px", "close_px"):
            check_int(name, getattr(self, name), 1, 31)
            if getattr(self, name) % 2 == 0:
                raise InvalidParameterError(name, "an odd integer in [1, 31]", getattr(self, name))
        check_range("free_threshold", self.free_threshold, 0.0, 1.0, low_open=True)
        check_range("decision_weight", self.decision_weight, 0.0, 1.0)
        for name in ("road_profile", "kerb_walls_only"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidParameterError(name, "True or False", getattr(self, name))
        if self.plane_tolerance_ground_rows is not None:
            check_range("plane_tolerance_ground_rows", self.plane_tolerance_ground_rows, 0.0, math.inf, low_open=True,
                        high_open=True)
        check_range("ground_px_per_row", self.ground_px_per_row, 0.0, math.inf, low_open=True, high_open=True)
        if not isinstance(self.plane, RansacParams):
            raise InvalidParameterError("plane", "a RansacParams", self.plane)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)

    def scale_for(self, n_rows: int) -> int:
        """The integer reduction factor for a map of `n_rows` rows."""
        return max(1, round(n_rows / self.work_rows))


#: What ``workbench tune`` tries: the tolerances, the edge tests, the model's weight and the decision.
SEARCH_SPACE = {
    "tolerance_rel": value_grid(0.015, 0.08, 0.005),
    "tolerance_ground_rows": value_grid(0.2, 2.0, 0.2),
    "edge_threshold": value_grid(0.2, 1.6, 0.1),
    "appearance_weight": value_grid(0.0, 3.0, 0.25),
    "forgetting": value_grid(0.0, 0.9, 0.1),
    "free_threshold": value_grid(0.1, 0.8, 0.05),
}




def params_for_rig(rig: Rig, **overrides) -> FusedParams:
    """The plane under ransac's orientation prior for the rig, edges up to 20 m (``edge_min_disparity_px = f B
    / 20 m``) and the rig's baseline; any field can be given in `overrides`."""
    overrides.setdefault("plane", replace(_PLANE, min_row_gradient_px=_ransac_params_for_rig(rig).min_row_gradient_px))
    overrides.setdefault("edge_min_disparity_px", rig.focal_px * rig.baseline_m / 20.0)
    overrides.setdefault("baseline_m", rig.baseline_m)
    overrides.setdefault("ground_px_per_row", rig.ground_px_per_row)
    return FusedParams(**overrides)


# -------------------------------------------------------------------- state


@dataclass(frozen=True, eq=False)
class AppearanceModel:
    """Counts of the free and the other class per bin of each group of quantised features.

    Attributes
    ----------
    free_counts, other_counts : (n_bins,) float64 ndarray
        Decayed counts of the geometry-sure pixels of each class per bin,
        the groups' bins one after the other.
    groups : tuple of int
        Bins of each group (their sum is ``n_bins``); a model of other
        groups (another image kind or setting) is not carried over.
    """

    free_counts: np.ndarray
    other_counts: np.ndarray
    groups: tuple[int, ...]

    def __post_init__(self) -> None:
        for name in ("free_counts", "other_counts"):
            array = np.array(getattr(self, name), dtype=np.float64)
            if array.ndim != 1 or not np.all(np.isfinite(array)) or np.any(array < 0):
                raise InvalidInputError(f"model.{name}", "a 1-D array of finite counts >= 0", str(array.shape))
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        groups = tuple(int(n) for n in self.groups)
        if not groups or min(groups) < 1 or sum(groups) != len(self.free_counts):
            raise InvalidInputError("model.groups", f"bins per group summing to {len(self.free_counts)}", str(groups))
        if self.free_counts.shape != self.other_counts.shape:
            raise InvalidInputError("model.other_counts", f"shape {self.free_counts.shape}", str(self.other_counts.shape))
        object.__setattr__(self, "groups", groups)

    def similarity(self, free_counts: np.ndarray) -> float:
        """The least Bhattacharyya coefficient ``sum sqrt(p q)`` over the groups between this model's free class
        and the free class of `free_counts` (one frame's), in [0, 1]; 0 where either is empty."""
        least, start = 1.0, 0
        for size in self.groups:
            mine, theirs = self.free_counts[start : start + size], free_counts[start : start + size]
            start += size
            if mine.sum() <= 0 or theirs.sum() <= 0:
                return 0.0
            least = min(least, float(np.sum(np.sqrt(mine / mine.sum() * theirs / theirs.sum()))))
        return least

    def log_ratio(self, prior_counts: float) -> np.ndarray:
        """(n_bins,) float32 ``log P(bin | free) - log P(bin | other)`` per bin, each group's Laplace smoothed.

        With ``k = prior_counts``, a group of ``K`` bins and ``N`` counts of a
        class in it: ``P(bin | class) = (n + k) / (N + k K)``.
        """
        out = np.empty(len(self.free_counts), dtype=np.float64)
        start = 0
        for size in self.groups:
            part = slice(start, start + size)
            free, other = self.free_counts[part] + prior_counts, self.other_counts[part] + prior_counts
            out[part] = np.log(free / free.sum()) - np.log(other / other.sum())
            start += size
        return out.astype(np.float32)

    def probability(self, bins: np.ndarray, prior_counts: float) -> np.ndarray:
        """P(free | features) under equal class priors (naive Bayes over the groups), float32.

        `bins` is (..., n_groups) of bin indices into the counts, one per
        group; ``p = 1 / (1 + exp(-sum_g log_ratio[bin_g]))``.
        """
        table = self.log_ratio(prior_counts)
        total = table[bins[..., 0]]
        for g in range(1, bins.shape[-1]):
            total += table[bins[..., g]]
        return (1.0 / (1.0 + np.exp(-np.clip(total, -30.0, 30.0)))).astype(np.float32)


@dataclass(frozen=True, eq=False)
class FusedState:
    """What the fused detector carries from a frame to the next.

    Attributes
    ----------
    plane : PlaneState or None
        The Kalman state of the plane in the reduced map's pixels (None: no
        plane yet).
    scale : int
        The reduction factor the plane state is in; another map size starts afresh.
    model : AppearanceModel or None
        The appearance model after the frame.
    frames : int
        Frames seen by the model.
    """

    plane: PlaneState | None
    scale: int
    model: AppearanceModel | None
    frames: int = 0

    def __post_init__(self) -> None:
        if self.plane is not None and not isinstance(self.plane, PlaneState):
            raise InvalidInputError("state.plane", "a PlaneState or None", type(self.plane).__name__)
        if self.model is not None and not isinstance(self.model, AppearanceModel):
            raise InvalidInputError("state.model", "an AppearanceModel or None", type(self.model).__name__)
        check_int("state.scale", self.scale, 1)
        check_int("state.frames", self.frames, 0)


# ------------------------------------------------------------------- result


class PathClass(enum.IntEnum):
    """Class ids of the logged path region (``path``)."""

    OUTSIDE = 0
    PATH = 1
    TRAIN_FREE = 2
    TRAIN_OTHER = 3


PATH_LEGEND = (
    ProductClass(PathClass.OUTSIDE, "outside the path", (0, 0, 0, 0)),
    ProductClass(PathClass.PATH, "camera's path (edges and plane)", (40, 200, 90, 90)),
    ProductClass(PathClass.TRAIN_FREE, "trains: free appearance", (40, 220, 90, 200)),
    ProductClass(PathClass.TRAIN_OTHER, "trains: other appearance", (230, 60, 50, 170)),
)


class WorkMaps(NamedTuple):
    """The cues on the reduced map, kept in a result to build its full-size maps when they are asked for.

    Attributes
    ----------
    disparity : (H, W) float32 ndarray, pixels; NaN = invalid
        The full-size disparity map detected on.
    scale : int
        The reduction factor.
    edges : (h, w) bool ndarray
    appearance : (h, w) float32 ndarray or None
        None without an image.
    path : (h, w) uint8 ndarray
        :class:`PathClass` ids.
    """

    disparity: np.ndarray
    scale: int
    edges: np.ndarray
    appearance: np.ndarray | None
    path: np.ndarray


@dataclass(frozen=True, kw_only=True)
class FusedResult(DetectionResult):
    """Result of :func:`detect_fused`; the maps at the disparity map's size, made when first read.

    Attributes
    ----------
    ground_departure_px : (H, W) float32 ndarray, pixels; NaN = invalid
        Disparity minus the tracked plane's (> 0 above the ground, < 0 below
        it); NaN where the disparity is invalid or without a plane.
    edges : (H, W) bool ndarray
        Curb and drop-off edges (where the surface changes level).
    appearance : (H, W) float32 ndarray in [0, 1]; NaN = not evaluated
        Probability of free-ground appearance from the online model; NaN
        everywhere without an image or a plane.
    plane : (3,) float64 ndarray or None
        ``(a, b, c)`` of ``d = a col + b row + c`` in the disparity map's
        pixels; None without a plane.
    path : (H, W) uint8 ndarray
        :class:`PathClass` ids: the camera's path and the pixels that trained each class.
    state : FusedState
        To pass with the next frame.
    work : WorkMaps or None
        The reduced maps the full-size ones are made from (None without a plane).
    """

    method: str = "fused"
    plane: np.ndarray | None
    state: FusedState
    work: WorkMaps | None = None

    @functools.cached_property
    def ground_departure_px(self) -> np.ndarray:
        if self.plane is None or self.work is None:
            return self._nan_map()
        return self.work.disparity - self._ground()

    @functools.cached_property
    def edges(self) -> np.ndarray:
        if self.work is None:
            return np.zeros(self.certainty.shape, dtype=bool)
        return self._full(self.work.edges.view(np.uint8), cv2.INTER_NEAREST).view(bool)

    @functools.cached_property
    def appearance(self) -> np.ndarray:
        if self.work is None or self.work.appearance is None:
            return self._nan_map()
        return self._full(self.work.appearance, cv2.INTER_LINEAR)

    @functools.cached_property
    def path(self) -> np.ndarray:
        if self.work is None:
            return np.zeros(self.certainty.shape, dtype=np.uint8)
        return self._full(self.work.path, cv2.INTER_NEAREST)

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The departure as classes at the on-plane tolerance (``departure``), the edges (``edges``), the
        appearance probability (``appearance``), the path and training pixels (``path``) and the plane's
        coefficients as series (``plane/a`` ...; NaN, a gap, without a plane)."""
        settings = params if isinstance(params, FusedParams) else FusedParams()
        rel = np.float32(settings.tolerance_rel)
        with np.errstate(invalid="ignore"):
            # the relative tolerance as a class boundary: r / max(g, floor / rel) against rel
            floor = settings.tolerance_ground_rows * self._ground_row_px()
            scaled = self.ground_departure_px / np.maximum(self._ground(), np.float32(floor) / rel)
        group = "fused cues"
        coefficients = (math.nan,) * 3 if self.plane is None else tuple(float(v) for v in self.plane)
        return (
            Product("departure", ProductKind.SEGMENTATION, departure_classes(scaled, float(rel)),
                    label="fused: departure from the tracked plane", group=group, active=True, legend=DEPARTURE_LEGEND),
            Product("edges", ProductKind.SEGMENTATION, self.edges.view(np.uint8), label="fused: curb and drop-off edges",
                    group=group, legend=EDGE_LEGEND),
            Product("appearance", ProductKind.TENSOR, np.nan_to_num(self.appearance, nan=0.0),
                    label="fused: free-ground appearance", group=group, dim_names=("height", "width"),
                    value_range=(0.0, 1.0)),
            Product("path", ProductKind.SEGMENTATION, self.path, label="fused: path and training pixels", group=group,
                    legend=PATH_LEGEND),
            *(Product(f"plane/{name}", ProductKind.SCALAR, value, label=f"fused plane {name}", group="fused plane")
              for name, value in zip(Plane._fields, coefficients)),
        )

    def ground_plane(self) -> tuple[float, float, float] | None:
        """The tracked plane in the disparity map's pixels, or None."""
        return None if self.plane is None else tuple(float(v) for v in self.plane)

    def _ground_row_px(self) -> float:
        if self.plane is None:
            return math.nan
        return math.hypot(self.plane[0], self.plane[1]) * self.certainty.shape[0] / _REFERENCE_ROWS

    def _nan_map(self) -> np.ndarray:
        return np.full(self.certainty.shape, np.nan, dtype=np.float32)

    def _ground(self) -> np.ndarray:
        n_rows, n_cols = self.certainty.shape
        if self.plane is None:
            return self._nan_map()
        a, b, c = (np.float32(v) for v in self.plane)
        return b * np.arange(n_rows, dtype=np.float32)[:, None] + c + a * np.arange(n_cols, dtype=np.float32)[None, :]

    def _full(self, small: np.ndarray, interpolation: int) -> np.ndarray:
        return np.ascontiguousarray(_upsample(small, self.certainty.shape, self.work.scale, interpolation))


# --------------------------------------------------------------- detection


def track_fused(
    disparity, params: FusedParams, image, state: FusedState | None, *, shared: SharedProducts | None = None,
) -> tuple[FusedResult, FusedState]:
    """One frame with the plane track and the appearance model carried (the registry's ``track`` hook)."""
    result = detect_fused(disparity, params=params, image=image, state=state, shared=shared)
    return result, result.state


def detect_fused(
    disparity,
    *,
    params: FusedParams | None = None,
    image=None,
    state: FusedState | None = None,
    rng=None,
    shared: SharedProducts | None = None,
) -> FusedResult:
    """Free path from the tracked ground plane, curb edges and an appearance model trained on the geometry.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map, at least 8 x 8. Negative and non-finite values count
        as invalid.
    params : FusedParams, optional
        Settings; the defaults when omitted.
    image : (H, W) grey or (H, W, 3) BGR ndarray, optional
        The rectified left image (uint8, uint16 or float in [0, 1]); without
        it the appearance model is left out (geometry alone).
    state : FusedState, optional
        What the previous frame returned (``result.state``); None starts afresh.
    rng : None, int or numpy.random.Generator
        Source of RANSAC's draws; None = ``params.plane.seed``.
    shared : freepath.shared.SharedProducts, optional
        This very map's shared products, holding ``CHECKED`` (the checked
        map, read, not copied); None: the map is converted here.

    Returns
    -------
    FusedResult
        ``certainty`` in [0, 1] (0 above the horizon, outside the path and
        the roi), ``free`` within the roi, the cues of the contract
        (``ground_departure_px``, ``edges``, ``appearance``, ``plane``) and
        the state. Without a plane (a FreepathWarning from the fit) nothing
        is free.

    Notes
    -----
    On the map reduced by ``s`` (area means of the valid disparities), with
    the plane ``g`` and the departure ``r = d - g`` (less the road profile's
    per-row offset with `road_profile`), the tolerance is ``t =
    max(tolerance_ground_rows u, tolerance_rel g)`` (``u = |(a, b)| H / 240``
    px, a ground row) and the on-plane score ``q = max(0, 1 - |r| / (2 t))``
    (1/2 at ``|r| = t``). Edges: the 5 x 5 median ``f`` of ``r`` passes
    ``|grad f| >= edge_threshold |(a, b)|`` (3 x 3 Sobel), ``|f| <=
    edge_near_rel g`` and ``g >= edge_min_disparity_px``, with no invalid
    neighbour, in runs of at least 6 pixels; kerbs are those with
    ``|df/dcol| >= 0.3 |df/drow|``. The path is the union of the
    4-connected components of ``{q >= 1/2}`` minus the dilated kerbs that
    touch the seed rows, less what lies beyond the first kerb out from the
    centre column along a row.

    Features per pixel, in three groups, each a joint histogram: grey level
    x fine contrast (the grey level's standard deviation over the block),
    coarse contrast (the reduced image's Sobel magnitude) x fine contrast,
    the contrasts on a log scale; and with a colour image Lab's a x b. The
    free class is trained on path pixels with ``|r| <= t / sure_factor``
    within `core_half_width_m` of the centre column (``|u| B / g``, ``u`` the
    column offset), the other on pixels with ``|r| >= t sure_factor``, on
    near-plane pixels outside the path and on pixels above the horizon. The
    counts carried over are weighted by `forgetting` first. With equal
    priors and Laplace smoothing ``k``, naive Bayes over the groups gives
    ``p`` (:meth:`AppearanceModel.probability`), box filtered over
    `smooth_px`. Then ``c = q p^w`` in the path (``w =
    appearance_weight``); the decision ``F`` is the component of ``c >=
    free_threshold`` that holds most seed pixels, closed over `close_px`,
    its holes filled (on the reduced map, bilinear at the full size), and
    the certainty returned is ``(1 - v) c + v F``, ``v = decision_weight``.

    References
    ----------
    C. J. Sanberg, G. Dubbelman, P. H. N. de With, "Free-Space Detection
    using Online Disparity-Supervised Color Modeling", IROS 2015 workshop
    (the geometry training a colour model per frame; here naive Bayes over
    grey, contrast and chroma bins, with forgetting); W. P. Sanberg et al.,
    "Free-space detection with self-supervised and online trained fully
    convolutional networks", Electronic Imaging 2017 (online training along
    a sequence). S. Se, M. Brady (the RANSAC plane and its Kalman track);
    J. Coughlan, H. Shen (the median-filtered departure's edges). Not among
    ../shared/papers: the Sanberg papers.
    """
    params = _DEFAULT_PARAMS if params is None else params
    if not isinstance(params, FusedParams):
        raise InvalidParameterError("params", "a FusedParams or None", type(params).__name__)
    disp = checked_map(disparity, shared, min_shape=(8, 8))
    colour = None if image is None else _as_colour(image)
    if colour is not None:
        check_same_shape(disp, colour, names=("disparity", "image"))
    if state is not None and not isinstance(state, FusedState):
        raise InvalidInputError("state", "a FusedState or None", type(state).__name__)
    scale = params.scale_for(disp.shape[0])
    if state is not None and state.scale != scale:
        state = None  # another map size: the plane's rates per pixel do not carry over
    generator = np.random.default_rng(params.plane.seed if rng is None else rng)
    work = _reduce(disp, scale)
    plane_params = _work_plane_params(params.plane, scale)
    if params.plane_tolerance_ground_rows is not None:
        inlier = params.plane_tolerance_ground_rows * params.ground_px_per_row * disp.shape[0] / _REFERENCE_ROWS
        plane_params = replace(plane_params, inlier_tolerance_px=inlier)
    plane_state, plane = _track_plane(work, plane_params, generator, state)
    if plane_state is None:
        return _no_plane(disp, params, scale, state)
    cues = _cues(work, scale, plane, params, disp.shape[0])
    features = None if colour is None else _features(colour, cues.work_shape, scale, params)
    model = None if state is None else state.model
    appearance_small, model = _appearance(features, cues, model, params)
    return _result(disp, params, scale, plane_state, cues, appearance_small, model, state)


# ------------------------------------------------------------ the helpers


def _as_colour(image) -> np.ndarray:
    """The image as uint8, (H, W) grey or (H, W, 3) BGR (as :func:`freepath._checks.as_image` reads it)."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3) or array.size == 0:
        raise InvalidInputError("image", "a (H, W) grey or (H, W, 3) BGR image", f"shape {array.shape}")
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    if array.dtype == np.uint16:
        return (array // 257).astype(np.uint8)
    if np.issubdtype(array.dtype, np.floating):
        if not np.all(np.isfinite(array)):
            raise InvalidInputError("image", "finite pixel values", "NaN or inf values")
        return np.clip(np.rint(array * 255.0), 0, 255).astype(np.uint8)
    raise InvalidInputError("image", "dtype uint8, uint16 or float in [0, 1]", f"dtype {array.dtype}")


def _work_shape(shape: tuple[int, int], scale: int) -> tuple[int, int]:
    return max(2, -(-shape[0] // scale)), max(2, -(-shape[1] // scale))


def _reduce(disp: np.ndarray, scale: int) -> np.ndarray:
    """Area means of the valid disparities over ``scale x scale`` blocks (the last ones cut); NaN where none."""
    if scale == 1:
        return disp
    n_rows, n_cols = _work_shape(disp.shape, scale)
    size = (n_cols, n_rows)
    valid = np.isfinite(disp)
    if valid.all():
        return cv2.resize(_padded(disp, scale), size, interpolation=cv2.INTER_AREA)
    total = cv2.resize(_padded(np.where(valid, disp, np.float32(0.0)), scale), size, interpolation=cv2.INTER_AREA)
    count = cv2.resize(_padded(valid.view(np.uint8).astype(np.float32), scale), size, interpolation=cv2.INTER_AREA)
    return np.divide(total, count, out=np.full((n_rows, n_cols), np.nan, np.float32), where=count > 0.2)


def _padded(values: np.ndarray, scale: int) -> np.ndarray:
    """`values` padded at the bottom and right (edge values) to whole ``scale x scale`` blocks."""
    extra_rows, extra_cols = (-values.shape[0]) % scale, (-values.shape[1]) % scale
    if extra_rows == 0 and extra_cols == 0:
        return values
    return cv2.copyMakeBorder(values, 0, extra_rows, 0, extra_cols, cv2.BORDER_REPLICATE)


def _work_plane_params(plane: RansacParams, scale: int) -> RansacParams:
    """The plane settings for the reduced map: rates per pixel and the process noise per pixel times `scale`."""
    if scale == 1:
        return replace(plane, features=None, pairing=None)
    return replace(
        plane, features=None, pairing=None,
        min_row_gradient_px=plane.min_row_gradient_px * scale,
        process_a_px_per_col=plane.process_a_px_per_col * scale,
        process_b_px_per_row=plane.process_b_px_per_row * scale,
        coordinate_sigma_px=plane.coordinate_sigma_px / scale,
    )


def _track_plane(work, plane_params: RansacParams, rng, state: FusedState | None) -> tuple[PlaneState | None, Plane | None]:
    """The plane track after this frame's RANSAC fit (through the Kalman filter when a track goes on), and the
    plane this frame uses: the track's, or this frame's fit where the gate rejected it (the track keeps its
    course for the next frames, as ransac's does, but a new scene is not seen through an old plane)."""
    prior = None if state is None or state.plane is None else predict(state.plane, plane_params)
    fit = fit_ground_plane(work, params=plane_params, rng=rng, guess=None if prior is None else prior.plane)
    if prior is None:
        track = initial_state(fit, plane_params) if fit.found else None
        return track, None if track is None else track.plane
    track = update(prior, fit, plane_params)
    rejected = fit.found and track.misses > 0
    return track, fit.plane if rejected else track.plane


class _Cues(NamedTuple):
    """The geometric cues on the reduced map."""

    work_shape: tuple[int, int]
    scale: int
    plane: Plane  # in reduced-map pixels
    ground: np.ndarray  # plane disparity, px
    departure: np.ndarray  # NaN = invalid
    tolerance: np.ndarray  # px
    score: np.ndarray  # on-plane score q in [0, 1], 0 where invalid
    below: np.ndarray  # below the horizon (g > 0)
    edges: np.ndarray
    path: np.ndarray
    seeds: np.ndarray
    offset: np.ndarray  # (h, 1) the road profile's offset per row, px


def _cues(work: np.ndarray, scale: int, plane: Plane, params: FusedParams, n_rows: int) -> _Cues:
    shape = work.shape
    rows = np.arange(shape[0], dtype=np.float32)[:, None]
    cols = np.arange(shape[1], dtype=np.float32)[None, :]
    ground = np.float32(plane.b) * rows + np.float32(plane.c) + np.float32(plane.a) * cols
    departure = work - ground
    below = ground > 0
    floor = params.tolerance_ground_rows * _ground_row_px(plane, scale, n_rows)
    tolerance = np.maximum(np.float32(max(floor, _MIN_TOLERANCE_PX)), np.float32(params.tolerance_rel) * ground)
    score = _score(departure, tolerance, below)
    edges, along = _edges(departure, ground, plane, params)
    path, seeds = _path(score >= 0.5, edges, along, params)
    offset = np.zeros((shape[0], 1), dtype=np.float32)
    if params.road_profile:
        # the road is no plane far ahead (crests, dips): each row's median departure on the path is its offset
        offset = _profile(departure, path & (score >= 0.5), ground)
        departure = departure - offset
        score = _score(departure, tolerance, below)
        path, seeds = _path(score >= 0.5, edges, along, params)
    return _Cues(shape, scale, plane, ground, departure, tolerance, score, below, edges, path, seeds, offset)


def _ground_row_px(plane: Plane, scale: int, n_rows: int) -> float:
    """One ground row, px: ``|(a, b)| H / 240`` with the full map's gradient (the reduced map's over `scale`)."""
    return math.hypot(plane.a, plane.b) / scale * n_rows / _REFERENCE_ROWS


_MIN_TOLERANCE_PX = 1e-3  # a floor of 0 ground rows on a flat plane: no division by 0
_REFERENCE_ROWS = 240  # the papers' map height, as in freepath.units and curb's ground rows


def _score(departure: np.ndarray, tolerance: np.ndarray, below: np.ndarray) -> np.ndarray:
    """On-plane score ``max(0, 1 - |r| / 2t)`` below the horizon, 0 elsewhere and where invalid."""
    score = np.fmax(np.float32(1.0) - np.abs(departure) / (2 * tolerance), np.float32(0.0))  # fmax: NaN -> 0
    score *= below
    return score


_MIN_PROFILE_PIXELS = 8  # path pixels a row needs for its offset to be measured


def _profile(departure: np.ndarray, support: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """(h, 1) float32 per-row offset: the median departure of the row's `support` pixels, interpolated between
    measured rows, 0 beyond them, smoothed over 5 rows."""
    n_rows = departure.shape[0]
    counts = support.sum(axis=1)
    measured = np.flatnonzero(counts >= _MIN_PROFILE_PIXELS)
    if len(measured) == 0:
        return np.zeros((n_rows, 1), dtype=np.float32)
    masked = np.where(support[measured], departure[measured], np.float32(np.inf))
    masked.sort(axis=1)  # the supported values first, in order
    medians = masked[np.arange(len(measured)), (counts[measured] - 1) // 2].astype(np.float64)
    offset = np.interp(np.arange(n_rows), measured, medians, left=0.0, right=medians[-1])
    kernel = np.ones(5) / 5.0
    offset = np.convolve(np.pad(offset, 2, mode="edge"), kernel, mode="valid")
    return offset.astype(np.float32)[:, None]


def _edges(departure: np.ndarray, ground: np.ndarray, plane: Plane, params: FusedParams) -> tuple[np.ndarray, np.ndarray]:
    """Curb's tests on the reduced map: a steep median-filtered departure near the ground, near the camera.

    Returns the edges and those that run along the direction of travel
    (``|df/dcol| >= 0.3 |df/drow|``: a kerb beside the path, not a step
    across it), which bound the path sideways.
    """
    valid = np.isfinite(departure)
    clipped = np.clip(np.where(valid, departure, 0.0), -1e4, 1e4).astype(np.float32)
    filtered = cv2.medianBlur(clipped, 5)
    grad_col = cv2.Sobel(filtered, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    grad_row = cv2.Sobel(filtered, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    strong = cv2.magnitude(grad_col, grad_row) >= np.float32(params.edge_threshold * math.hypot(plane.a, plane.b))
    inner = cv2.erode(valid.view(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    strong &= inner.view(bool)
    strong &= np.abs(filtered) <= np.float32(params.edge_near_rel) * ground
    strong &= ground >= np.float32(params.edge_min_disparity_px)
    along = strong & (np.abs(grad_col) >= np.float32(0.3) * np.abs(grad_row))
    return _long(strong, _MIN_EDGE_PIXELS), _long(along, _MIN_EDGE_PIXELS)


_MIN_EDGE_PIXELS = 6  # a shorter run of edge pixels is texture or noise, not a kerb


def _long(mask: np.ndarray, min_pixels: int) -> np.ndarray:
    """The 8-connected components of `mask` of at least `min_pixels` pixels."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_pixels
    keep[0] = False
    return keep[labels]


def _path(on_plane: np.ndarray, edges: np.ndarray, along: np.ndarray, params: FusedParams) -> tuple[np.ndarray, np.ndarray]:
    """The camera's path: near-plane components reached from the seed rows without crossing an edge, and not
    beyond the first kerb out from the centre column of a row."""
    n_rows = on_plane.shape[0]
    walls = cv2.dilate((along if params.kerb_walls_only else edges).view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    open_ground = on_plane & ~walls
    count, labels = cv2.connectedComponents(open_ground.view(np.uint8), connectivity=4)
    seed_top = n_rows - max(1, round(params.seed_rows_frac * n_rows))
    seeds = np.zeros_like(on_plane)
    seeds[seed_top:] = open_ground[seed_top:]
    reached = np.zeros(count, dtype=bool)
    reached[np.unique(labels[seeds])] = True
    reached[0] = False
    path = reached[labels]
    path &= ~_beyond_kerbs(along, params.path_centre_frac)
    return path, seeds


def _beyond_kerbs(along: np.ndarray, centre_frac: float) -> np.ndarray:
    """Beyond the first kerb out from the centre column, along each row (running maxima both ways)."""
    n_cols = along.shape[1]
    centre = min(n_cols - 1, round(centre_frac * (n_cols - 1)))
    out = np.zeros_like(along)
    out[:, centre:] = np.maximum.accumulate(along[:, centre:], axis=1)
    out[:, : centre + 1] |= np.maximum.accumulate(along[:, : centre + 1][:, ::-1], axis=1)[:, ::-1]
    return out


def _features(colour: np.ndarray, work_shape: tuple[int, int], scale: int, params: FusedParams) -> tuple[np.ndarray, tuple[int, ...]]:
    """(h, w, n_groups) int32 bin indices of each reduced pixel's feature groups into one count vector, and the
    groups' sizes.

    Groups: grey level x fine contrast, coarse x fine contrast, and with a
    colour image Lab's a x b. The fine contrast is the grey level's
    standard deviation over the block (area means of ``I`` and ``I^2``),
    the coarse one the Sobel gradient magnitude of the reduced image.
    """
    grey = colour if colour.ndim == 2 else cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    size = (work_shape[1], work_shape[0])
    padded = _padded(grey, scale).astype(np.float32)
    small = cv2.resize(padded, size, interpolation=cv2.INTER_AREA)
    fine = cv2.resize(cv2.multiply(padded, padded), size, interpolation=cv2.INTER_AREA)
    fine = np.sqrt(np.maximum(fine - small * small, np.float32(0.0)))
    coarse = cv2.magnitude(cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3))
    n_tex = params.bins_texture
    fine_bin = _quantise(fine, 128.0, n_tex, log=True)
    groups = [
        (_quantise(small, 256.0, params.bins_grey, log=False) * n_tex + fine_bin, params.bins_grey * n_tex),
        (_quantise(coarse, 512.0, n_tex, log=True) * n_tex + fine_bin, n_tex * n_tex),
    ]
    if colour.ndim == 3:
        lab = cv2.cvtColor(cv2.resize(_padded(colour, scale), size, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2LAB)
        # a, b: 128 is grey; most scenes stay within +-48
        chroma_a, chroma_b = (np.clip(lab[:, :, c].astype(np.float32) - 80.0, 0.0, 95.999) for c in (1, 2))
        n_chroma = params.bins_chroma
        index = _quantise(chroma_a, 96.0, n_chroma, log=False) * n_chroma + _quantise(chroma_b, 96.0, n_chroma, log=False)
        groups.append((index, n_chroma * n_chroma))
    offsets = np.cumsum([0] + [n for _, n in groups[:-1]])
    bins = np.stack([index + offset for (index, _), offset in zip(groups, offsets)], axis=-1).astype(np.int32)
    return bins, tuple(n for _, n in groups)


def _quantise(values: np.ndarray, top: float, bins: int, *, log: bool) -> np.ndarray:
    """Bins 0..bins-1 of `values` in [0, top): linear, or of ``log(1 + v)`` on a log scale."""
    if log:
        values = np.log1p(values) * np.float32(1.0 / math.log1p(top))
    else:
        values = values * np.float32(1.0 / top)
    return np.clip((values * bins).astype(np.int32), 0, bins - 1)


def _training_masks(cues: _Cues, params: FusedParams) -> tuple[np.ndarray, np.ndarray]:
    """Geometry-sure pixels: free (on the plane, in the path) and other (off it, beyond an edge, above the horizon)."""
    absolute = np.abs(cues.departure)
    with np.errstate(invalid="ignore"):
        sure_on = absolute <= cues.tolerance / np.float32(params.sure_factor)
        sure_off = absolute >= cues.tolerance * np.float32(params.sure_factor)
    inner_path = cv2.erode(cues.path.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    free = inner_path & sure_on & cues.below & _core(cues, params)
    other = (sure_off & cues.below) | ~cues.below | (sure_on & ~cues.path & cues.below)
    return free, other


def _core(cues: _Cues, params: FusedParams) -> np.ndarray:
    """Pixels within `core_half_width_m` of the path's centre column: ``|u| B / g <= w`` (the work map's ``u`` in
    full-map pixels, ``g`` the plane's disparity)."""
    n_cols = cues.work_shape[1]
    centre = params.path_centre_frac * (n_cols - 1)
    offset = np.abs(np.arange(n_cols, dtype=np.float32) - np.float32(centre))[None, :] * np.float32(cues.scale)
    return offset * np.float32(params.baseline_m) <= np.float32(params.core_half_width_m) * cues.ground


def _carry(similarity: float, floor: float) -> float:
    """Share of the carried model kept: 0 at or below `floor` (another scene), rising linearly to 1 at 1."""
    return min(1.0, max(0.0, (similarity - floor) / (1.0 - floor)))


def _appearance(features, cues: _Cues, model: AppearanceModel | None, params: FusedParams):
    """The appearance probability on the reduced map (None without an image) and the updated model."""
    if features is None:
        return None, model
    bins, groups = features
    n_bins = sum(groups)
    free, other = _training_masks(cues, params)
    free_counts = np.bincount(bins[free].ravel(), minlength=n_bins).astype(np.float64)
    other_counts = np.bincount(bins[other].ravel(), minlength=n_bins).astype(np.float64)
    if model is not None and model.groups == groups:
        weight = params.forgetting * _carry(model.similarity(free_counts), params.carry_similarity)
        free_counts += weight * model.free_counts
        other_counts += weight * model.other_counts
    model = AppearanceModel(free_counts, other_counts, groups)
    probability = model.probability(bins, params.prior_counts)
    if params.smooth_px > 1:
        probability = cv2.blur(probability, (params.smooth_px, params.smooth_px), borderType=cv2.BORDER_REPLICATE)
    return probability, model


def _decision(certainty: np.ndarray, seeds: np.ndarray, threshold: float, close_px: int) -> np.ndarray:
    """The component of ``certainty >= threshold`` with the most seed pixels, closed, its holes filled."""
    candidate = (certainty >= np.float32(threshold)).view(np.uint8)
    count, labels = cv2.connectedComponents(candidate, connectivity=4)
    if count <= 1:
        return np.zeros(certainty.shape, dtype=bool)
    hits = np.bincount(labels[seeds], minlength=count)
    hits[0] = 0
    if hits.max() == 0:
        return np.zeros(certainty.shape, dtype=bool)
    kept = (labels == int(np.argmax(hits))).view(np.uint8)
    if close_px > 1:  # the free ground's outline is smooth: bridge the notches of shadows and lane marks
        kept = cv2.morphologyEx(kept, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px)))
    # holes: the background components that do not touch the border
    count, background = cv2.connectedComponents(1 - kept, connectivity=4)
    border = np.unique(np.concatenate([background[0], background[-1], background[:, 0], background[:, -1]]))
    enclosed = np.ones(count, dtype=bool)
    enclosed[border] = False
    enclosed[0] = False
    return kept.view(bool) | enclosed[background]


def _upsample(small: np.ndarray, shape: tuple[int, int], scale: int, interpolation: int) -> np.ndarray:
    """A reduced map back at the full size (the blocks' centres aligned), cut to `shape`."""
    if scale == 1:
        return small
    n_rows, n_cols = small.shape
    full = cv2.resize(small, (n_cols * scale, n_rows * scale), interpolation=interpolation)
    return full[: shape[0], : shape[1]]


def _result(disp, params: FusedParams, scale: int, plane_state: PlaneState, cues: _Cues, appearance_small, model,
            state: FusedState | None) -> FusedResult:
    shape = disp.shape
    certainty_small = cues.score * cues.path
    if appearance_small is not None and params.appearance_weight > 0:
        certainty_small *= np.power(appearance_small, np.float32(params.appearance_weight))
    free_small = _decision(certainty_small, cues.seeds, params.free_threshold, params.close_px)
    if params.decision_weight > 0:
        # the decision's region (connected, closed) is itself evidence: blend it in
        certainty_small = (1 - params.decision_weight) * certainty_small + params.decision_weight * free_small
        certainty_small = certainty_small.astype(np.float32)
    top = first_roi_row(shape[0], params.roi)
    # bilinear: values stay in [0, 1]; the decision's border follows the reduced one, smoothly
    certainty = np.ascontiguousarray(_upsample(certainty_small, shape, scale, cv2.INTER_LINEAR))
    free = _upsample(free_small.view(np.uint8) * np.uint8(255), shape, scale, cv2.INTER_LINEAR) >= 128
    free[:top] = False
    certainty[:top] = 0.0
    train_free, train_other = _training_masks(cues, params)
    path_small = cues.path.view(np.uint8).copy()  # PathClass.PATH where True
    path_small[train_other] = PathClass.TRAIN_OTHER
    path_small[train_free] = PathClass.TRAIN_FREE
    frames = 1 if state is None else state.frames + 1
    return FusedResult(
        certainty=certainty,
        free=np.ascontiguousarray(free),
        roi=roi_mask(shape, params.roi),
        plane=np.array(_full_plane(cues.plane, scale), dtype=np.float64),
        state=FusedState(plane_state, scale, model, frames),
        work=WorkMaps(disp, scale, cues.edges, appearance_small, path_small),
    )


def _full_plane(plane: Plane, scale: int) -> tuple[float, float, float]:
    """The plane of the reduced map in full-map pixels: reduced pixel ``j`` is centred on full pixel ``s j + (s - 1) / 2``."""
    a, b, c = plane
    offset = (scale - 1) / 2.0
    return a / scale, b / scale, c - (a + b) * offset / scale


def _no_plane(disp: np.ndarray, params: FusedParams, scale: int, state: FusedState | None) -> FusedResult:
    """Nothing free, no edge, no appearance; the fit has already warned."""
    shape = disp.shape
    return FusedResult(
        certainty=np.zeros(shape, dtype=np.float32),
        free=np.zeros(shape, dtype=bool),
        roi=roi_mask(shape, params.roi),
        plane=None,
        state=FusedState(None, scale, None if state is None else state.model, 0 if state is None else state.frames),
    )


_DEFAULT_PARAMS = FusedParams()

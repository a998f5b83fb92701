"""Semi-automatic ground truth: a free-path mask proposed from the detectors, corrected by strokes.

The proposal runs in four steps on one rectified frame:

1. **Agreement.** Each detector votes, inside its region of interest, free
   (``free`` and certainty at least ``free_certainty``) or not free (not
   ``free`` and certainty at most ``not_free_certainty``). A pixel the
   majority of the voting detectors call free is *agreed free*; likewise
   *agreed not free*. Invalid disparity and ties stay unlabelled.
2. **The camera's own path.** The connected region of agreed-free pixels
   that covers most of the bottom-centre patch (where the camera stands) is
   the path seed. Its ground plane ``d = a*col + b*row + c`` is fitted by
   trimmed least squares and extended over the image: pixels near the plane
   and connected to the path are *probably free*; pixels far above or below
   it, or where the plane lies beyond the horizon, are *surely not free*.
   With a colour image, the path's colour histogram against the rest's
   demotes ground of another appearance (a sidewalk, grass) to *probably
   not free*.
3. **Previous frame and strokes.** The previous frame's mask, eroded, adds
   hard seeds where this frame's evidence does not contradict it; strokes
   are hard seeds that override everything.
4. **Refinement.** A graph cut (OpenCV's GrabCut, colour models learned
   from the seeds) or scikit-image's random walker labels every pixel, so
   that borders follow image edges. Both run at ``scale`` of the full size.

The simulated annotator of interactive-segmentation benchmarks
(:func:`simulated_click`, :func:`clicks_to_target`) plays the person in
tests, benchmarks and the demo.
"""

from __future__ import annotations

import enum
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from freepath._checks import as_disparity, check_bool, check_int, check_range, describe
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.result import DetectionResult

__all__ = [
    "Proposal",
    "ProposalParams",
    "Refiner",
    "SeedLabel",
    "Stroke",
    "clicks_to_target",
    "propose",
    "rasterise_strokes",
    "image_similarity",
    "simulated_click",
]


class Refiner(str, enum.Enum):
    """How the seeds are grown into a full mask."""

    GRAPH_CUT = "graph_cut"  # OpenCV GrabCut: colour GMMs + min cut, learned from the seeds
    RANDOM_WALKER = "random_walker"  # scikit-image: probabilities from the sure seeds on Lab colour


class SeedLabel(enum.IntEnum):
    """Seed classes, numbered as OpenCV's GrabCut mask (GC_BGD, GC_FGD, GC_PR_BGD, GC_PR_FGD)."""

    NOT_FREE = 0  # surely not free: a hard constraint
    FREE = 1  # surely free: a hard constraint
    PROBABLY_NOT_FREE = 2
    PROBABLY_FREE = 3


@dataclass(frozen=True)
class Stroke:
    """A correction drawn by a person: a polyline (or one point, a click) of one label.

    Parameters
    ----------
    label : int
        ``FREE`` (1) or ``NOT_FREE`` (0).
    points_rc : (N, 2) float ndarray, pixels, N >= 1
        Row and column of each point on the full-size rectified left image.
    radius_px : float
        Half the width of the stroke, pixels, > 0.
    """

    label: int
    points_rc: np.ndarray
    radius_px: float = 6.0

    def __post_init__(self) -> None:
        if self.label not in (FREE, NOT_FREE):
            raise InvalidParameterError("label", f"{FREE} (free) or {NOT_FREE} (not free)", self.label)
        points = np.asarray(self.points_rc, dtype=np.float64)
        if points.ndim != 2 or points.shape[0] < 1 or points.shape[1] != 2 or not np.isfinite(points).all():
            raise InvalidInputError("points_rc", "(N, 2) finite row, column pairs with N >= 1", describe(points))
        object.__setattr__(self, "points_rc", points)
        check_range("radius_px", self.radius_px, 0.0, low_open=True)


@dataclass(frozen=True)
class ProposalParams:
    """Settings of :func:`propose`.

    Attributes
    ----------
    free_certainty, not_free_certainty : float
        A detector votes free where it decides free with certainty >=
        `free_certainty`, not free where it decides not free with certainty
        <= `not_free_certainty`; both in [0, 1].
    seed_erosion_px : int
        Seeds are eroded by this radius, pixels, so that they keep away from
        the borders the refinement should find; >= 0.
    path_rows_fraction, path_cols_fraction : float
        The bottom-centre patch where the camera stands: that fraction of the
        rows at the bottom, of the columns at the centre; in (0, 1].
    ground_tolerance_px : float
        Disparity departure from the path's plane still counted as ground,
        pixels, > 0; the tolerance is the larger of this and
        `ground_tolerance_fraction` of the plane's disparity.
    ground_tolerance_fraction : float
        Relative tolerance, in [0, 1).
    obstacle_factor : float
        A departure beyond this many tolerances is surely not free, >= 1.
    min_plane_disparity_px : float
        Where the plane's disparity is below this (towards the horizon and
        beyond) nothing is ground, pixels, >= 0.
    min_path_px : int
        Fewest path pixels to fit a plane to; with fewer, the agreement alone
        gives the seeds.
    ground_erosion_px : int or None
        The ground near the path's plane (and, with `use_colour`, of the
        path's colour), eroded by this radius, pixels, becomes surely free;
        None = only the bottom-centre patch is surely free.
    use_colour : bool
        Demote ground whose colour is unlike the path's.
    colour_bins : int
        Histogram bins per Lab channel (or of grey levels, for a grey image), 2 ... 64.
    stroke_colour_tolerance : int
        A stroke also claims the 4-connected region around it, seeded the
        other way, whose colour is within this many levels (per channel) of
        the stroke's points; 0 = the stroke's own pixels only; 0 ... 255.
    stroke_reach_px : int
        How far beyond its radius a stroke's flood fill goes, pixels, >= 0.
    stroke_release_px : int
        How far beyond its radius hard seeds of the other label, of a colour
        like the stroke's, become probable ones, for the refinement to
        decide again, pixels, >= 0.
    previous_erosion_px : int
        Erosion of the previous frame's mask before it seeds this frame,
        pixels, >= 0.
    previous_min_overlap : float
        The previous mask is used only when at least this fraction of its
        eroded free region falls on this frame's free side (else the scene
        changed), in [0, 1].
    previous_min_similarity : float
        With the previous frame's image given, its mask is used only when
        the two images' :func:`image_similarity` is at least this, in [-1, 1].
    refiner : Refiner
    scale : float
        The refinement runs on the image resized by this factor, in (0, 1].
    iterations : int
        GrabCut iterations, >= 1.
    beta : float
        Random walker edge penalty, > 0.
    """

    free_certainty: float = 0.5
    not_free_certainty: float = 0.5
    seed_erosion_px: int = 4
    path_rows_fraction: float = 0.2
    path_cols_fraction: float = 1.0 / 3.0
    ground_tolerance_px: float = 1.0
    ground_tolerance_fraction: float = 0.04
    obstacle_factor: float = 3.0
    min_plane_disparity_px: float = 1.0
    min_path_px: int = 50
    ground_erosion_px: int | None = 16
    use_colour: bool = True
    colour_bins: int = 16
    previous_erosion_px: int = 10
    previous_min_overlap: float = 0.5
    previous_min_similarity: float = 0.85
    stroke_colour_tolerance: int = 12
    stroke_reach_px: int = 160
    stroke_release_px: int = 160
    refiner: Refiner = Refiner.GRAPH_CUT
    scale: float = 0.5
    iterations: int = 3
    beta: float = 130.0

    def __post_init__(self) -> None:
        check_range("free_certainty", self.free_certainty, 0.0, 1.0)
        check_range("not_free_certainty", self.not_free_certainty, 0.0, 1.0)
        check_int("seed_erosion_px", self.seed_erosion_px, 0, 100)
        check_range("path_rows_fraction", self.path_rows_fraction, 0.0, 1.0, low_open=True)
        check_range("path_cols_fraction", self.path_cols_fraction, 0.0, 1.0, low_open=True)
        check_range("ground_tolerance_px", self.ground_tolerance_px, 0.0, low_open=True)
        check_range("ground_tolerance_fraction", self.ground_tolerance_fraction, 0.0, 1.0, high_open=True)
        check_range("obstacle_factor", self.obstacle_factor, 1.0)
        check_range("min_plane_disparity_px", self.min_plane_disparity_px, 0.0)
        check_int("min_path_px", self.min_path_px, 3)
        if self.ground_erosion_px is not None:
            check_int("ground_erosion_px", self.ground_erosion_px, 0, 200)
        check_bool("use_colour", self.use_colour)
        check_int("colour_bins", self.colour_bins, 2, 64)
        check_int("previous_erosion_px", self.previous_erosion_px, 0, 200)
        check_range("previous_min_overlap", self.previous_min_overlap, 0.0, 1.0)
        check_range("previous_min_similarity", self.previous_min_similarity, -1.0, 1.0)
        check_int("stroke_colour_tolerance", self.stroke_colour_tolerance, 0, 255)
        check_int("stroke_reach_px", self.stroke_reach_px, 0, 10000)
        check_int("stroke_release_px", self.stroke_release_px, 0, 10000)
        if not isinstance(self.refiner, Refiner):
            raise InvalidParameterError("refiner", f"one of {[r.value for r in Refiner]}", self.refiner)
        check_range("scale", self.scale, 0.0, 1.0, low_open=True)
        check_int("iterations", self.iterations, 1, 20)
        check_range("beta", self.beta, 0.0, low_open=True)


@dataclass(frozen=True, eq=False)
class Proposal:
    """A proposed free-path mask and how it came about.

    Attributes
    ----------
    mask : (H, W) uint8 ndarray
        0 = not free, 1 = free (every pixel is labelled).
    seeds : (H, W) uint8 ndarray
        :class:`SeedLabel` of each pixel before the refinement (strokes and
        the previous frame included).
    strokes : (H, W) uint8 ndarray
        The rasterised strokes: 0 = not free, 1 = free, 255 = none.
    plane : (3,) float64 ndarray or None
        The path's ground plane ``(a, b, c)`` of ``d = a*col + b*row + c``,
        disparity pixels; None when too few path pixels were agreed.
    path : (H, W) bool ndarray
        The agreed-free region under the camera that seeded the plane.
    used_previous : bool
        Whether the previous frame's mask seeded this one.
    """

    mask: np.ndarray
    seeds: np.ndarray
    strokes: np.ndarray
    plane: np.ndarray | None
    path: np.ndarray = field(repr=False)
    used_previous: bool = False


# --------------------------------------------------------------------------
# The proposal
# --------------------------------------------------------------------------


def propose(
    image: np.ndarray,
    disparity: np.ndarray,
    results: Sequence[DetectionResult],
    *,
    params: ProposalParams | None = None,
    previous: np.ndarray | None = None,
    previous_image: np.ndarray | None = None,
    strokes: Sequence[Stroke] = (),
) -> Proposal:
    """Propose a frame's free-path mask from the detectors' output, the previous mask and strokes.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR or (H, W) uint8 grey ndarray
        The rectified left image.
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Its disparity.
    results : sequence of DetectionResult
        The detectors' output on `disparity` (at least one).
    params : ProposalParams, optional
    previous : (H, W) uint8 ndarray, optional
        The previous frame's mask (0 = not free, 1 = free, 255 = ignore).
    previous_image : (H, W) or (H, W, 3) uint8 ndarray, optional
        The previous frame's rectified left image: the previous mask is used
        only if it looks like this frame's (see
        ``ProposalParams.previous_min_similarity``).
    strokes : sequence of Stroke
        Corrections, in the order drawn (a later stroke wins where they overlap).

    Returns
    -------
    Proposal

    Raises
    ------
    InvalidInputError
        Shapes differ, no result is given, or a stroke lies outside the image.

    Notes
    -----
    The path's plane is the trimmed least-squares solution of
    ``d = a*col + b*row + c`` over the eroded path (three rounds, dropping
    residuals beyond 3 x 1.4826 x MAD). A pixel with disparity ``d`` and
    plane disparity ``p`` departs by ``d - p``; its tolerance is
    ``max(ground_tolerance_px, ground_tolerance_fraction * p)``.

    References
    ----------
    C. Rother, V. Kolmogorov, A. Blake, "GrabCut: interactive foreground
    extraction using iterated graph cuts", ACM TOG 23(3), 2004.
    L. Grady, "Random walks for image segmentation", IEEE TPAMI 28(11), 2006.
    """
    params = ProposalParams() if params is None else params
    disparity = as_disparity(disparity)
    image = _checked_image(image, disparity.shape)
    results = _checked_results(results, disparity.shape)
    stroke_map = rasterise_strokes(strokes, disparity.shape)
    seeds, plane, path = _seeds(image, disparity, results, params)
    used_previous = (
        previous is not None
        and (previous_image is None
             or image_similarity(_checked_image(previous_image, disparity.shape), image) >= params.previous_min_similarity)
        and _add_previous(seeds, _checked_previous(previous, disparity.shape), params.previous_erosion_px,
                          params.previous_min_overlap)
    )
    for stroke in strokes:
        _apply_stroke(image, seeds, stroke, params)
    seeds[stroke_map == FREE] = SeedLabel.FREE
    seeds[stroke_map == NOT_FREE] = SeedLabel.NOT_FREE
    mask = _refine(image, seeds, params, strokes)
    return Proposal(mask=mask, seeds=seeds, strokes=stroke_map, plane=plane, path=path, used_previous=used_previous)


def _checked_image(image: object, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise InvalidInputError("image", "(H, W) grey or (H, W, 3) BGR uint8", describe(array))
    if array.shape[:2] != shape:
        raise InvalidInputError("image", f"the disparity's shape {shape}", array.shape[:2])
    return np.ascontiguousarray(array)


def _checked_results(results: Sequence[DetectionResult], shape: tuple[int, int]) -> tuple[DetectionResult, ...]:
    results = tuple(results)
    if not results or not all(isinstance(r, DetectionResult) for r in results):
        raise InvalidInputError("results", "one or more DetectionResult", f"{len(results)} item(s)")
    for r in results:
        if r.certainty.shape != shape:
            raise InvalidInputError(f"results[{r.method!r}]", f"the disparity's shape {shape}", r.certainty.shape)
    return results


def _checked_previous(previous: object, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(previous)
    if array.dtype != np.uint8 or array.shape != shape:
        raise InvalidInputError("previous", f"a {shape} uint8 mask of 0/1/255", describe(array))
    return array


# --------------------------------------------------------------------------
# Seeds
# --------------------------------------------------------------------------


def agreement(results: Sequence[DetectionResult], *, params: ProposalParams) -> tuple[np.ndarray, np.ndarray]:
    """Pixels the majority of the voting detectors call free, and not free.

    Returns
    -------
    agreed_free, agreed_not_free : (H, W) bool ndarray
    """
    votes_free = np.zeros(results[0].certainty.shape, np.int16)
    votes_not = np.zeros_like(votes_free)
    voters = np.zeros_like(votes_free)
    for r in results:
        voters += r.roi
        votes_free += r.roi & r.free & (r.certainty >= params.free_certainty)
        votes_not += r.roi & ~r.free & (r.certainty <= params.not_free_certainty)
    return 2 * votes_free > voters, 2 * votes_not > voters


def _seeds(image, disparity, results, params: ProposalParams):
    """Seed classes of every pixel, the path's plane (or None) and the path."""
    valid = np.isfinite(disparity)
    agreed_free, agreed_not = agreement(results, params=params)
    agreed_free &= valid
    agreed_not &= valid
    path = _path_region(agreed_free, params)
    seeds = np.full(disparity.shape, SeedLabel.PROBABLY_NOT_FREE, np.uint8)
    plane = _fit_plane(disparity, _erode(path, 2)) if np.count_nonzero(path) >= params.min_path_px else None
    if plane is None:
        seeds[path] = SeedLabel.PROBABLY_FREE
        seeds[_erode(agreed_free, params.seed_erosion_px)] = SeedLabel.FREE
        seeds[_erode(agreed_not, params.seed_erosion_px)] = SeedLabel.NOT_FREE
        return seeds, None, path
    ground, obstacle = _plane_classes(disparity, valid, plane, params)
    ground = _component_touching(ground | path, path)
    seeds[ground] = SeedLabel.PROBABLY_FREE
    sure = _erode(path, params.seed_erosion_px) & _path_patch(path.shape, params)
    alike = ground
    if params.use_colour and sure.any():
        alike = ground & (_colour_log_ratio(image, sure, ~ground | obstacle, params.colour_bins) >= 0)
        seeds[ground & ~alike] = SeedLabel.PROBABLY_NOT_FREE
    if params.ground_erosion_px is not None:
        sure |= _erode(alike, params.ground_erosion_px)
    seeds[sure] = SeedLabel.FREE
    seeds[_erode(obstacle, params.seed_erosion_px)] = SeedLabel.NOT_FREE
    return seeds, plane, path


def _path_patch(shape: tuple[int, int], params: ProposalParams) -> np.ndarray:
    """The bottom-centre patch where the camera stands."""
    rows, cols = shape
    patch = np.zeros(shape, bool)
    top = min(rows - 1, int(round(rows * (1.0 - params.path_rows_fraction))))
    half = max(1, int(round(cols * params.path_cols_fraction / 2)))
    patch[top:, max(0, cols // 2 - half) : cols // 2 + half] = True
    return patch


def _path_region(agreed_free: np.ndarray, params: ProposalParams) -> np.ndarray:
    """The 4-connected agreed-free region covering most of the bottom-centre patch (may be empty)."""
    n, labels = cv2.connectedComponents(agreed_free.astype(np.uint8), connectivity=4)
    inside = labels[_path_patch(agreed_free.shape, params)]
    counts = np.bincount(inside, minlength=n)
    counts[0] = 0
    if n < 2 or counts.max() == 0:
        return np.zeros_like(agreed_free)
    return labels == int(np.argmax(counts))


def _component_touching(mask: np.ndarray, core: np.ndarray) -> np.ndarray:
    """The 4-connected parts of `mask` that overlap `core`."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    keep = np.zeros(n, bool)
    keep[np.unique(labels[core & mask])] = True
    keep[0] = False
    return keep[labels]


def _fit_plane(disparity: np.ndarray, support: np.ndarray, *, max_points: int = 20000) -> np.ndarray | None:
    """Trimmed least-squares plane ``d = a*col + b*row + c`` over `support`, or None if degenerate."""
    rows, cols = np.nonzero(support)
    if rows.size < 3:
        return None
    step = max(1, rows.size // max_points)  # a regular subsample keeps the fit deterministic
    rows, cols = rows[::step], cols[::step]
    values = disparity[rows, cols].astype(np.float64)
    design = np.stack([cols, rows, np.ones_like(rows)], axis=1).astype(np.float64)
    keep = np.ones(values.size, bool)
    plane = None
    for _ in range(3):
        a, z = design[keep], values[keep]
        if z.size < 3:
            break
        # normal equations through cv2.solve: BLAS on tiny products stalls under load
        ok, solution = cv2.solve(cv2.gemm(a, a, 1.0, None, 0.0, flags=cv2.GEMM_1_T),
                                 cv2.gemm(a, z[:, None], 1.0, None, 0.0, flags=cv2.GEMM_1_T), flags=cv2.DECOMP_SVD)
        if not ok:
            break
        plane = solution.ravel()
        residual = values - (design[:, 0] * plane[0] + design[:, 1] * plane[1] + plane[2])
        spread = 1.4826 * np.median(np.abs(residual[keep]))
        keep = np.abs(residual) <= 3.0 * max(spread, 1e-3)
    return plane


def _plane_classes(disparity, valid, plane, params: ProposalParams) -> tuple[np.ndarray, np.ndarray]:
    """Pixels near the plane (ground) and far from it or beyond its horizon (obstacle)."""
    rows, cols = disparity.shape
    expected = (plane[0] * np.arange(cols, dtype=np.float32)[None, :]
                + plane[1] * np.arange(rows, dtype=np.float32)[:, None] + np.float32(plane[2]))
    tolerance = np.maximum(np.float32(params.ground_tolerance_px), np.float32(params.ground_tolerance_fraction) * expected)
    departure = np.abs(np.where(valid, disparity, expected) - expected)
    below_horizon = expected > params.min_plane_disparity_px
    ground = valid & below_horizon & (departure <= tolerance)
    obstacle = valid & (~below_horizon | (departure > params.obstacle_factor * tolerance))
    return ground, obstacle


_PSEUDO_COUNT = 0.01


def _colour_log_ratio(image: np.ndarray, inside: np.ndarray, outside: np.ndarray, bins: int) -> np.ndarray:
    """log p(colour | inside) - log p(colour | outside) per pixel, from smoothed histograms."""
    if image.ndim == 3:
        q = (cv2.cvtColor(image, cv2.COLOR_BGR2Lab).astype(np.int32) * bins) >> 8
        index = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
        n_bins = bins**3
    else:
        index, n_bins = (image.astype(np.int32) * bins) >> 8, bins
    # a small pseudo-count: add-one over thousands of bins would flatten a small inside sample
    h_in = np.bincount(index[inside], minlength=n_bins) + _PSEUDO_COUNT
    h_out = np.bincount(index[outside], minlength=n_bins) + _PSEUDO_COUNT
    log_ratio = np.log(h_in / h_in.sum()) - np.log(h_out / h_out.sum())
    return log_ratio[index]


def _add_previous(seeds: np.ndarray, previous: np.ndarray, erosion_px: int, min_overlap: float) -> bool:
    """Eroded previous labels become hard seeds where this frame's hard seeds do not say otherwise.

    Returns False, and seeds nothing, when less than `min_overlap` of the
    eroded previous free region lies on this frame's free side: the scene
    changed (a cut, or frames of another place).
    """
    was_free = _erode(previous == FREE, erosion_px)
    was_not = _erode(previous == NOT_FREE, erosion_px)
    free_side = np.isin(seeds, (SeedLabel.FREE, SeedLabel.PROBABLY_FREE))
    if np.count_nonzero(was_free & free_side) < min_overlap * np.count_nonzero(was_free):
        return False
    seeds[was_free & (seeds != SeedLabel.NOT_FREE)] = SeedLabel.FREE
    seeds[was_not & (seeds != SeedLabel.FREE)] = SeedLabel.NOT_FREE
    return True


def image_similarity(first: np.ndarray, second: np.ndarray) -> float:
    """Normalised cross-correlation of two images at 1/8 of their size, in [-1, 1].

    Consecutive frames of a video score about 0.9 and more; frames of
    other places (the KITTI training frames, in sequence) 0.8 and less.
    """
    a, b = (_coarse_grey(image) for image in (first, second))
    norm = float(np.sqrt(cv2.norm(a, cv2.NORM_L2SQR) * cv2.norm(b, cv2.NORM_L2SQR)))
    return 0.0 if norm == 0.0 else float(cv2.sumElems(cv2.multiply(a, b))[0]) / norm


def _coarse_grey(image: np.ndarray) -> np.ndarray:
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    size = (max(1, grey.shape[1] // 8), max(1, grey.shape[0] // 8))
    coarse = cv2.resize(grey, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    return coarse - np.float32(coarse.mean())


def _erode(mask: np.ndarray, radius_px: int) -> np.ndarray:
    if radius_px <= 0:
        return mask.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.erode(mask.astype(np.uint8), kernel, borderValue=1).astype(bool)


# --------------------------------------------------------------------------
# Strokes
# --------------------------------------------------------------------------


def rasterise_strokes(strokes: Sequence[Stroke], shape: tuple[int, int], *, scale: float = 1.0) -> np.ndarray:
    """Draw strokes into a label map.

    Parameters
    ----------
    strokes : sequence of Stroke
        In full-size pixels; later strokes are drawn over earlier ones.
    shape : (rows, cols)
        Full-size image shape.
    scale : float, keyword-only
        Draw into the image resized by this factor (rows and columns rounded), in (0, 1].

    Returns
    -------
    labels : (round(rows*scale), round(cols*scale)) uint8 ndarray
        0 = not free, 1 = free, 255 = no stroke.

    Raises
    ------
    InvalidInputError
        A stroke point lies outside the image.
    """
    rows, cols = shape
    out_shape = (max(1, int(round(rows * scale))), max(1, int(round(cols * scale))))
    canvas = np.full(out_shape, IGNORE, np.uint8)
    for number, stroke in enumerate(strokes):
        points = stroke.points_rc
        if (points < -0.5).any() or (points[:, 0] > rows - 0.5).any() or (points[:, 1] > cols - 0.5).any():
            raise InvalidInputError(
                f"strokes[{number}]", f"points within the {cols}x{rows} image (row 0..{rows - 1}, column 0..{cols - 1})",
                points.round(1).tolist(),
            )
        # cv2 draws in (x, y) = (column, row) order, with 4 fractional bits
        xy = np.round(points[:, ::-1] * scale * 16).astype(np.int32).reshape(-1, 1, 2)
        thickness = max(1, int(round(2 * stroke.radius_px * scale)))
        if len(points) == 1:
            cv2.circle(canvas, tuple(int(v) for v in xy[0, 0]), max(1, int(round(stroke.radius_px * scale * 16))),
                       int(stroke.label), -1, cv2.LINE_8, 4)
        else:
            cv2.polylines(canvas, [xy], False, int(stroke.label), thickness, cv2.LINE_8, 4)
    return canvas


_SURE = {FREE: SeedLabel.FREE, NOT_FREE: SeedLabel.NOT_FREE}
_RELEASE_TOLERANCE_FACTOR = 3
_PROBABLE = {SeedLabel.FREE: SeedLabel.PROBABLY_FREE, SeedLabel.NOT_FREE: SeedLabel.PROBABLY_NOT_FREE}
_OTHER_SIDE = {
    FREE: (SeedLabel.NOT_FREE, SeedLabel.PROBABLY_NOT_FREE),
    NOT_FREE: (SeedLabel.FREE, SeedLabel.PROBABLY_FREE),
}


def _apply_stroke(image: np.ndarray, seeds: np.ndarray, stroke: Stroke, params: ProposalParams) -> None:
    """What a stroke means beyond its own pixels.

    Within ``stroke_release_px`` of the stroke, hard seeds of the other
    label whose colour is within twice ``stroke_colour_tolerance`` of a
    stroke point's become probable ones (the person says the evidence there
    is wrong, so the refinement decides again); within ``stroke_reach_px``, the
    4-connected region seeded the other way whose colour is within
    ``stroke_colour_tolerance`` of the stroke's points is claimed for the
    stroke's label.
    """
    sure_other = _SURE[FREE if stroke.label == NOT_FREE else NOT_FREE]
    release = _reach_mask(seeds.shape, stroke, params.stroke_release_px) & (seeds == sure_other)
    release &= _colour_alike(image, stroke, _RELEASE_TOLERANCE_FACTOR * params.stroke_colour_tolerance)
    seeds[release] = _PROBABLE[sure_other]
    reach = _reach_mask(seeds.shape, stroke, params.stroke_reach_px)
    if params.stroke_colour_tolerance == 0:
        return
    rows, cols = seeds.shape
    image = image if image.flags.writeable else image.copy()  # OpenCV's binding wants it writable
    blocked = np.ones((rows + 2, cols + 2), np.uint8)
    blocked[1:-1, 1:-1] = ~(reach & np.isin(seeds, _OTHER_SIDE[stroke.label]))
    tolerance = (params.stroke_colour_tolerance,) * 3
    flags = 4 | cv2.FLOODFILL_MASK_ONLY | cv2.FLOODFILL_FIXED_RANGE | (2 << 8)
    for row, col in np.clip(np.round(stroke.points_rc).astype(int), 0, [rows - 1, cols - 1]):
        if blocked[row + 1, col + 1] == 0:
            cv2.floodFill(image, blocked, (int(col), int(row)), 0, tolerance, tolerance, flags)
    seeds[blocked[1:-1, 1:-1] == 2] = _SURE[stroke.label]


def _colour_alike(image: np.ndarray, stroke: Stroke, tolerance: int) -> np.ndarray:
    """Pixels within `tolerance` levels, in every channel, of the colour at one of the stroke's points."""
    rows, cols = image.shape[:2]
    points = np.clip(np.round(stroke.points_rc).astype(int), 0, [rows - 1, cols - 1])
    alike = np.zeros((rows, cols), bool)
    for row, col in points:  # a loop over the stroke's few points, each a vectorised comparison
        colour = image[row, col].astype(np.int16)
        difference = np.abs(image.astype(np.int16) - colour)
        alike |= (difference <= tolerance) if image.ndim == 2 else (difference <= tolerance).all(axis=2)
    return alike


def _reach_mask(shape: tuple[int, int], stroke: Stroke, reach_px: int) -> np.ndarray:
    """Pixels within `reach_px` of the stroke's polyline."""
    reach = np.zeros(shape, np.uint8)
    xy = np.round(stroke.points_rc[:, ::-1]).astype(np.int32).reshape(-1, 1, 2)
    radius = max(1, int(round(stroke.radius_px + reach_px)))
    if len(xy) == 1:
        cv2.circle(reach, tuple(int(v) for v in xy[0, 0]), radius, 1, -1)
    else:
        cv2.polylines(reach, [xy], False, 1, 2 * radius + 1)
    return reach.astype(bool)


# --------------------------------------------------------------------------
# Refinement
# --------------------------------------------------------------------------


def _refine(image: np.ndarray, seeds: np.ndarray, params: ProposalParams, strokes: Sequence[Stroke]) -> np.ndarray:
    """Grow the seeds into a 0/1 mask at ``params.scale``, then back to full size."""
    shape = seeds.shape
    small_seeds = _resize(seeds, params.scale, cv2.INTER_NEAREST)
    # thin strokes vanish when the seed map is resized: draw them at the working size
    small_strokes = rasterise_strokes(strokes, shape, scale=params.scale) if strokes else None
    if small_strokes is not None and small_strokes.shape == small_seeds.shape:
        small_seeds[small_strokes == FREE] = SeedLabel.FREE
        small_seeds[small_strokes == NOT_FREE] = SeedLabel.NOT_FREE
    free_side = np.isin(small_seeds, (SeedLabel.FREE, SeedLabel.PROBABLY_FREE))
    if min(np.count_nonzero(free_side), np.count_nonzero(~free_side)) < _MIN_CLASS_PX:
        small = free_side  # (almost) one class only: nothing to cut, and too few samples for colour models
    elif params.refiner is Refiner.GRAPH_CUT:
        small = _graph_cut(_colour(_resize(image, params.scale, cv2.INTER_AREA)), small_seeds, params.iterations)
    else:
        small = _random_walker(_resize(image, params.scale, cv2.INTER_AREA), small_seeds, params.beta)
    mask = cv2.resize(small.astype(np.uint8), shape[::-1], interpolation=cv2.INTER_NEAREST)
    full_seeds = seeds  # hard seeds hold at full size too
    mask[full_seeds == SeedLabel.FREE] = FREE
    mask[full_seeds == SeedLabel.NOT_FREE] = NOT_FREE
    return mask


_MIN_CLASS_PX = 16
_GRABCUT_SEED = 0  # GrabCut fits 5-component GMMs to each side


def _resize(array: np.ndarray, scale: float, interpolation: int) -> np.ndarray:
    if scale == 1.0:
        return array.copy()
    size = (max(1, int(round(array.shape[1] * scale))), max(1, int(round(array.shape[0] * scale))))
    return cv2.resize(array, size, interpolation=interpolation)


def _colour(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


def _graph_cut(image: np.ndarray, seeds: np.ndarray, iterations: int) -> np.ndarray:
    """GrabCut from a full seed map; True = free."""
    labels = seeds.copy()
    background, foreground = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut seeds its k-means from OpenCV's global generator and takes no
    # other: seed it, so that a mask is rebuilt exactly from its inputs
    cv2.setRNGSeed(_GRABCUT_SEED)
    cv2.grabCut(image, labels, None, background, foreground, iterations, cv2.GC_INIT_WITH_MASK)
    return (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)


def _random_walker(image: np.ndarray, seeds: np.ndarray, beta: float) -> np.ndarray:
    """Random walker from the sure seeds on Lab colour; True = free."""
    from skimage.segmentation import random_walker  # imported here: it loads SciPy

    labels = np.zeros(seeds.shape, np.int32)
    labels[seeds == SeedLabel.FREE] = 1
    labels[seeds == SeedLabel.NOT_FREE] = 2
    if not (labels == 1).any() or not (labels == 2).any():
        # without both sure classes the walker has nothing to decide: keep the probable classes
        return np.isin(seeds, (SeedLabel.FREE, SeedLabel.PROBABLY_FREE))
    lab = cv2.cvtColor(_colour(image), cv2.COLOR_BGR2Lab).astype(np.float32) / 255.0
    with warnings.catch_warnings():
        # its loose-tolerance notice about probabilities slightly outside [0, 1]: only the 0.5 cut is used
        warnings.filterwarnings("ignore", message="The probability range is outside", category=UserWarning)
        probability = random_walker(lab, labels, beta=beta, mode="cg_j", tol=1e-3, channel_axis=-1,
                                    return_full_prob=True)
    return probability[0] >= 0.5


# --------------------------------------------------------------------------
# The simulated annotator
# --------------------------------------------------------------------------


def simulated_click(mask: np.ndarray, truth: np.ndarray, *, radius_px: float = 6.0) -> Stroke | None:
    """The click a simulated annotator makes to correct `mask` towards `truth`.

    It clicks the interior point of the largest wrong region, the one
    farthest from that region's border, with the true label there.

    Parameters
    ----------
    mask : (H, W) uint8 ndarray
        Current labels, 0 = not free, 1 = free.
    truth : (H, W) uint8 ndarray
        True labels, 0 / 1, 255 = ignore (never clicked, never wrong).
    radius_px : float, keyword-only
        Radius of the click, pixels.

    Returns
    -------
    Stroke or None
        None when no labelled pixel is wrong.

    References
    ----------
    N. Xu et al., "Deep interactive object selection", CVPR 2016 (the
    clicking protocol of NoC@90).
    """
    mask, truth = np.asarray(mask), np.asarray(truth)
    if mask.shape != truth.shape or mask.ndim != 2:
        raise InvalidInputError("mask", f"the truth's (H, W) shape {truth.shape}", mask.shape)
    wrong = (truth != IGNORE) & (mask != truth)
    if not wrong.any():
        return None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(wrong.astype(np.uint8), connectivity=4)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = np.pad(labels == largest, 1).astype(np.uint8)  # the image border counts as the region's border
    distance = cv2.distanceTransform(region, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    row, col = np.unravel_index(int(np.argmax(distance)), distance.shape)
    return Stroke(label=int(truth[row, col]), points_rc=np.array([[row, col]], float), radius_px=radius_px)


def clicks_to_target(
    segment: Callable[[tuple[Stroke, ...]], np.ndarray],
    truth: np.ndarray,
    *,
    target_iou: float = 0.9,
    max_clicks: int = 20,
    radius_px: float = 6.0,
) -> tuple[int | None, list[float], tuple[Stroke, ...]]:
    """Simulated clicks until the free-path IoU reaches `target_iou` (NoC@target).

    Parameters
    ----------
    segment : callable
        ``segment(strokes) -> (H, W) uint8 mask`` (0/1), e.g. a
        :func:`propose` with everything but the strokes fixed.
    truth : (H, W) uint8 ndarray
        0 / 1, 255 = ignore.
    target_iou : float, keyword-only
        In (0, 1].
    max_clicks : int, keyword-only
        Give up after this many clicks.
    radius_px : float, keyword-only

    Returns
    -------
    clicks : int or None
        Clicks needed (0 when the proposal already reaches the target), None
        when `max_clicks` did not suffice.
    ious : list of float
        IoU after 0, 1, ... clicks.
    strokes : tuple of Stroke
        The clicks made.
    """
    check_range("target_iou", target_iou, 0.0, 1.0, low_open=True)
    check_int("max_clicks", max_clicks, 0)
    strokes: tuple[Stroke, ...] = ()
    ious = []
    for _ in range(max_clicks + 1):
        mask = segment(strokes)
        ious.append(free_iou(mask, truth))
        if ious[-1] >= target_iou:
            return len(strokes), ious, strokes
        click = simulated_click(mask, truth, radius_px=radius_px)
        if click is None or len(strokes) == max_clicks:
            break
        strokes = strokes + (click,)
    return None, ious, strokes


def free_iou(mask: np.ndarray, truth: np.ndarray) -> float:
    """IoU of the free class over labelled pixels; 1.0 when neither has a free pixel."""
    labelled = truth != IGNORE
    predicted, actual = (mask == FREE) & labelled, (truth == FREE)
    union = np.count_nonzero(predicted | actual)
    return 1.0 if union == 0 else np.count_nonzero(predicted & actual) / union

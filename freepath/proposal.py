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
    "Interaction",
    "Proposal",
    "ProposalContext",
    "ProposalParams",
    "Refiner",
    "SeedLabel",
    "Stroke",
    "clicks_to_target",
    "image_similarity",
    "prepare",
    "propose",
    "rasterise_strokes",
    "simulated_click",
    "simulated_stroke",
]


class Refiner(str, enum.Enum):
    """How the seeds are grown into a full mask."""

    SUPERPIXEL = "superpixel"  # SLIC superpixels, a min cut weighing colour, height above the plane and curb edges
    GRAPH_CUT = "graph_cut"  # OpenCV GrabCut: colour GMMs + min cut, learned from the seeds
    RANDOM_WALKER = "random_walker"  # scikit-image: probabilities from the sure seeds on Lab colour


class Interaction(str, enum.Enum):
    """What the simulated annotator draws (:func:`clicks_to_target`)."""

    CLICK = "click"  # one point in the middle of the largest wrong region
    STROKE = "stroke"  # a polyline along that region's medial axis (one interaction, as in DAVIS)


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
    superpixel_side_px : float
        ``Refiner.SUPERPIXEL``: the mean side of a SLIC superpixel, full-size
        pixels, >= 2.
    superpixel_compactness : float
        SLIC's balance of colour against place, > 0 (10: its usual value on Lab).
    seed_weight, probable_weight : float
        Evidence (log-odds per pixel) of a superpixel all of sure, all of
        probable seeds; >= 0.
    geometry_weight : float
        Evidence of the height above the ground plane: a superpixel on the
        plane scores ``+geometry_weight``, one a tolerance above or below
        0, beyond that down to ``-2 * geometry_weight``; >= 0.
    appearance_weight : float
        Weight of the appearance log-odds (the fused detector's free-ground
        probability, else the path's colour against the rest's), >= 0.
    free_bias : float
        Evidence added to every superpixel, log-odds per pixel.
    pairwise_weight : float
        Weight of the cost of cutting between two alike superpixels, per
        pixel of their shared border, >= 0.
    colour_sigma : float
        Lab distance (0 ... 255 levels) at which the pairwise weight falls
        to exp(-1/2), > 0.
    height_sigma : float
        Difference of mean departure from the plane, in tolerances, at which
        the pairwise weight falls to exp(-1/2), > 0.
    edge_weight : float
        Fraction of the pairwise weight removed where the shared border lies
        on a curb or drop-off edge, in [0, 1].
    stroke_weight : float
        Evidence a stroke gives the superpixels it reaches (log-odds per
        pixel, decaying with geodesic distance), >= 0.
    stroke_geodesic_reach : float
        Geodesic distance on the superpixel graph (a step costing the
        square of its Lab distance over `reach_colour_sigma` plus the square
        of its departure step over `height_sigma`, plus 2 across a curb
        edge) at which a stroke's evidence falls to 1/e, > 0.
    reach_colour_sigma : float
        Lab distance (0 ... 255 levels) of a geodesic step of length 1, > 0.
    keep_connected : bool
        Keep only free superpixels connected to the path or to a free
        stroke (or to the previous frame's free region).
    boundary_radius_px : int
        Radius of the guided filter that snaps the superpixel mask to image
        edges at full size, pixels; 0 = off; 0 ... 64.
    band_px : int
        Half-width of the band around the superpixel mask's border, at the
        working size, where a pixel graph cut (GrabCut, `iterations`) decides
        again, the rest held; 0 = off; 0 ... 64.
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
    refiner: Refiner = Refiner.SUPERPIXEL
    scale: float = 0.5
    iterations: int = 3
    beta: float = 130.0
    superpixel_side_px: float = 12.0
    superpixel_compactness: float = 10.0
    # the superpixel cut's defaults: chosen on the training part of the seeded KITTI split (issue 15)
    seed_weight: float = 2.0
    probable_weight: float = 0.5
    geometry_weight: float = 1.0
    appearance_weight: float = 0.5
    free_bias: float = -0.25
    pairwise_weight: float = 2.0
    colour_sigma: float = 32.0
    height_sigma: float = 0.5
    edge_weight: float = 0.8
    stroke_weight: float = 8.0
    stroke_geodesic_reach: float = 3.0
    reach_colour_sigma: float = 16.0
    keep_connected: bool = True
    boundary_radius_px: int = 8
    band_px: int = 8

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
        check_range("superpixel_side_px", self.superpixel_side_px, 2.0, 1000.0)
        check_range("superpixel_compactness", self.superpixel_compactness, 0.0, low_open=True)
        for name in ("seed_weight", "probable_weight", "geometry_weight", "appearance_weight", "pairwise_weight",
                     "stroke_weight"):
            check_range(name, getattr(self, name), 0.0)
        check_range("free_bias", self.free_bias)
        check_range("colour_sigma", self.colour_sigma, 0.0, low_open=True)
        check_range("height_sigma", self.height_sigma, 0.0, low_open=True)
        check_range("edge_weight", self.edge_weight, 0.0, 1.0)
        check_range("stroke_geodesic_reach", self.stroke_geodesic_reach, 0.0, low_open=True)
        check_range("reach_colour_sigma", self.reach_colour_sigma, 0.0, low_open=True)
        check_bool("keep_connected", self.keep_connected)
        check_int("boundary_radius_px", self.boundary_radius_px, 0, 64)
        check_int("band_px", self.band_px, 0, 64)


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


@dataclass(frozen=True, eq=False)
class ProposalContext:
    """What a frame's proposal needs that does not depend on strokes or the previous mask (:func:`prepare`).

    Computed once per frame, it makes a recompute after a stroke cheap:
    ``propose(image, disparity, results, context=prepare(image, disparity, results))``.

    Attributes
    ----------
    params : ProposalParams
        The settings it was prepared with (a ``propose`` with other settings refuses it).
    shape : (int, int)
        The frame's (rows, cols).
    seeds : (H, W) uint8 ndarray
        :class:`SeedLabel` from the detectors' agreement and the path's plane.
    plane : (3,) float64 ndarray or None
        The path's plane (see :attr:`Proposal.plane`).
    path : (H, W) bool ndarray
        The agreed-free region under the camera.
    departure_px : (H, W) float32 ndarray, pixels; NaN = invalid
        The disparity minus the ground's: a result's ``ground_departure_px``
        (the fused detector's), else its ``departure`` (curb's), else from
        the path's plane; positive = above the ground.
    tolerance_px : (H, W) float32 ndarray, pixels; NaN = no plane
        The ground tolerance ``max(ground_tolerance_px, ground_tolerance_fraction * p)``.
    edges : (H, W) bool ndarray
        Curb and drop-off edges (the results', else steps of the departure).
    appearance : (H, W) float32 ndarray in [0, 1]; NaN = not evaluated
        Probability of free-ground appearance (a fused result's, else the
        path's colour model).
    cue_sources : dict of str to str
        Which result gave each cue (``"own"``: computed here).
    graph : object or None
        The superpixel graph of ``Refiner.SUPERPIXEL`` (None for the other refiners).
    """

    params: ProposalParams
    shape: tuple[int, int]
    seeds: np.ndarray = field(repr=False)
    plane: np.ndarray | None
    path: np.ndarray = field(repr=False)
    departure_px: np.ndarray = field(repr=False)
    tolerance_px: np.ndarray = field(repr=False)
    edges: np.ndarray = field(repr=False)
    appearance: np.ndarray = field(repr=False)
    cue_sources: dict = field(default_factory=dict)
    graph: object | None = field(default=None, repr=False)


# --------------------------------------------------------------------------
# The proposal
# --------------------------------------------------------------------------


def prepare(
    image: np.ndarray,
    disparity: np.ndarray,
    results: Sequence[DetectionResult],
    *,
    params: ProposalParams | None = None,
) -> ProposalContext:
    """Everything of a frame's proposal that strokes and the previous mask do not change.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR or (H, W) uint8 grey ndarray
        The rectified left image.
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Its disparity.
    results : sequence of DetectionResult
        The detectors' output on `disparity` (at least one). A result with
        the fused detector's cues (``ground_departure_px``, ``edges``,
        ``appearance``, ``plane``; found by their names) gives them.
    params : ProposalParams, optional

    Returns
    -------
    ProposalContext
        To pass to :func:`propose` (``context=``) for the same frame and settings.

    Raises
    ------
    InvalidInputError
        Shapes differ or no result is given.
    """
    params = ProposalParams() if params is None else params
    disparity = as_disparity(disparity)
    image = _checked_image(image, disparity.shape)
    results = _checked_results(results, disparity.shape)
    return _prepare(image, disparity, results, params)


def _prepare(image, disparity, results, params: ProposalParams) -> ProposalContext:
    seeds, plane, path = _seeds(image, disparity, results, params)
    departure, tolerance, edges, appearance, sources = _cues(image, disparity, results, seeds, plane, params)
    if sources["departure"] not in ("own", "none"):
        _demote_off_ground(seeds, departure, tolerance, params)
    graph = None
    if params.refiner is Refiner.SUPERPIXEL:
        graph = _superpixel_graph(image, departure, tolerance, edges, appearance, params)
    return ProposalContext(params=params, shape=disparity.shape, seeds=seeds, plane=plane, path=path,
                           departure_px=departure, tolerance_px=tolerance, edges=edges, appearance=appearance,
                           cue_sources=sources, graph=graph)


def propose(
    image: np.ndarray,
    disparity: np.ndarray,
    results: Sequence[DetectionResult],
    *,
    params: ProposalParams | None = None,
    previous: np.ndarray | None = None,
    previous_image: np.ndarray | None = None,
    strokes: Sequence[Stroke] = (),
    context: ProposalContext | None = None,
) -> Proposal:
    """Propose a frame's free-path mask from the detectors' output, the previous mask and strokes.

    Parameters
    ----------
    image : (H, W, 3) uint8 BGR or (H, W) uint8 grey ndarray
        The rectified left image.
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Its disparity.
    results : sequence of DetectionResult
        The detectors' output on `disparity` (at least one); see :func:`prepare`
        for the fused detector's cues.
    params : ProposalParams, optional
        Default: the context's, else ``ProposalParams()``.
    previous : (H, W) uint8 ndarray, optional
        The previous frame's mask (0 = not free, 1 = free, 255 = ignore),
        e.g. warped onto this frame.
    previous_image : (H, W) or (H, W, 3) uint8 ndarray, optional
        The previous frame's rectified left image: the previous mask is used
        only if it looks like this frame's (see
        ``ProposalParams.previous_min_similarity``).
    strokes : sequence of Stroke
        Corrections, in the order drawn (a later stroke wins where they overlap).
    context : ProposalContext, optional
        :func:`prepare` of this frame with these settings: then `disparity`
        and `results` are not read again, and a recompute after a stroke
        costs only the cut.

    Returns
    -------
    Proposal

    Raises
    ------
    InvalidInputError
        Shapes differ, no result is given, a stroke lies outside the image,
        or the context is of another shape or other settings.

    Notes
    -----
    The path's plane is the trimmed least-squares solution of
    ``d = a*col + b*row + c`` over the eroded path (three rounds, dropping
    residuals beyond 3 x 1.4826 x MAD). A pixel with disparity ``d`` and
    plane disparity ``p`` departs by ``d - p``; its tolerance is
    ``t = max(ground_tolerance_px, ground_tolerance_fraction * p)``.

    ``Refiner.SUPERPIXEL`` labels SLIC superpixels by a minimum cut of

    .. math:: E = \\sum_i A_i \\, [x_i \\ne \\mathrm{sign}(e_i)] \\, |e_i|
              + \\sum_{ij} w_{ij} [x_i \\ne x_j]

    with ``A_i`` the area, ``e_i`` the evidence (log-odds per pixel: seeds,
    height above the plane, appearance, strokes' geodesic reach) and
    ``w_ij = pairwise_weight * L_ij * exp(-dc^2 / 2 colour_sigma^2 - dh^2 / 2 height_sigma^2)
    * (1 - edge_weight * f_ij)``: ``L_ij`` the shared border, ``dc`` the Lab
    distance of the means, ``dh`` the difference of mean departure in
    tolerances, ``f_ij`` the fraction of the border on a curb edge.

    References
    ----------
    C. Rother, V. Kolmogorov, A. Blake, "GrabCut: interactive foreground
    extraction using iterated graph cuts", ACM TOG 23(3), 2004.
    L. Grady, "Random walks for image segmentation", IEEE TPAMI 28(11), 2006.
    R. Achanta et al., "SLIC superpixels compared to state-of-the-art
    superpixel methods", IEEE TPAMI 34(11), 2012.
    Y. Boykov, M.-P. Jolly, "Interactive graph cuts for optimal boundary and
    region segmentation of objects in N-D images", ICCV 2001.
    K. He, J. Sun, X. Tang, "Guided image filtering", IEEE TPAMI 35(6), 2013.
    """
    if context is None:
        params = ProposalParams() if params is None else params
        disparity = as_disparity(disparity)
        image = _checked_image(image, disparity.shape)
        context = _prepare(image, disparity, _checked_results(results, disparity.shape), params)
    else:
        params = _context_params(context, params)
        image = _checked_image(image, context.shape)
    shape = context.shape
    stroke_map = rasterise_strokes(strokes, shape)
    seeds = context.seeds.copy()
    used_previous = (
        previous is not None
        and (previous_image is None
             or image_similarity(_checked_image(previous_image, shape), image) >= params.previous_min_similarity)
        and _add_previous(seeds, _checked_previous(previous, shape), params.previous_erosion_px,
                          params.previous_min_overlap)
    )
    if params.refiner is Refiner.SUPERPIXEL:
        mask = _superpixel_mask(image, context, seeds, strokes, params)
    else:
        for stroke in strokes:
            _apply_stroke(image, seeds, stroke, params)
    seeds[stroke_map == FREE] = SeedLabel.FREE
    seeds[stroke_map == NOT_FREE] = SeedLabel.NOT_FREE
    if params.refiner is Refiner.SUPERPIXEL:
        mask[stroke_map == FREE] = FREE  # every stroke pixel keeps its label at full size
        mask[stroke_map == NOT_FREE] = NOT_FREE
    else:
        mask = _refine(image, seeds, params, strokes)
    return Proposal(mask=mask, seeds=seeds, strokes=stroke_map, plane=context.plane, path=context.path,
                    used_previous=used_previous)


def _context_params(context: object, params: ProposalParams | None) -> ProposalParams:
    if not isinstance(context, ProposalContext):
        raise InvalidInputError("context", "a ProposalContext from prepare()", type(context).__name__)
    if params is not None and params != context.params:
        raise InvalidInputError("context", "one prepared with the same ProposalParams as `params`",
                                "one prepared with other settings")
    return context.params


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
    wide = image.astype(np.int16)
    colours = np.unique(wide[points[:, 0], points[:, 1]].reshape(len(points), -1), axis=0)
    for colour in colours:  # a loop over the stroke's few distinct colours, each a vectorised comparison
        difference = np.abs(wide - (colour[0] if image.ndim == 2 else colour))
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
# Cues: height above the ground plane, curb edges, appearance
# --------------------------------------------------------------------------

_OWN_EDGE_STEP = 0.5  # tolerances of departure per pixel: a step of the surface (own edges)
_APPEARANCE_CLIP = 0.05  # probabilities clipped to [0.05, 0.95]: log-odds within +-2.9
_COLOUR_LOG_RATIO_CLIP = 3.0


def _cue(results: Sequence[DetectionResult], name: str, shape: tuple[int, int], kind: str):
    """The first result's attribute `name` that is an (H, W) array of `kind` (``"f"`` float, ``"b"`` bool)."""
    for r in results:
        value = getattr(r, name, None)
        if isinstance(value, np.ndarray) and value.shape == shape and value.dtype.kind == kind:
            return r, value
    return None, None


def _cues(image, disparity, results, seeds, plane, params: ProposalParams):
    """Departure and tolerance, edges, appearance, from a fused result where it has them, else our own."""
    shape = disparity.shape
    sources = {}
    owner, departure = _cue(results, "ground_departure_px", shape, "f")
    if departure is None:  # a detector's departure from its own robust plane (curb's)
        owner, departure = _cue(results, "departure", shape, "f")
    cue_plane = getattr(owner, "plane", None)
    cue_plane = cue_plane if isinstance(cue_plane, np.ndarray) and cue_plane.shape == (3,) else plane
    expected = (np.full(shape, np.nan, np.float32) if cue_plane is None
                else _plane_disparity(np.asarray(cue_plane, np.float64), shape))
    if departure is not None:
        sources["departure"] = owner.method
        departure = departure.astype(np.float32)
        known = np.isfinite(departure)
        expected = np.where(known, disparity - departure, expected)  # the cue's own ground where it has one
    else:
        sources["departure"] = "own" if plane is not None else "none"
        departure = disparity - expected
    with np.errstate(invalid="ignore"):
        tolerance = np.maximum(np.float32(params.ground_tolerance_px),
                               np.float32(params.ground_tolerance_fraction) * expected)
        tolerance[~(expected > params.min_plane_disparity_px)] = np.nan  # at and beyond the horizon: no ground
    givers = [r for r in results
              if isinstance(getattr(r, "edges", None), np.ndarray) and r.edges.shape == shape and r.edges.dtype == bool]
    if givers:  # every result's curb edges count
        sources["edges"] = ",".join(r.method for r in givers)
        edges = np.logical_or.reduce([r.edges for r in givers])
    else:
        sources["edges"] = "own"
        edges = _own_edges(departure, tolerance)
    owner, appearance = _cue(results, "appearance", shape, "f")
    if appearance is not None:
        sources["appearance"] = owner.method
        appearance = appearance.astype(np.float32)
    else:
        sources["appearance"] = "own"
        appearance = _own_appearance(image, seeds, params)
    return departure.astype(np.float32), tolerance, edges, appearance, sources


def _demote_off_ground(seeds: np.ndarray, departure: np.ndarray, tolerance: np.ndarray, params: ProposalParams) -> None:
    """Free seeds where a result's departure says off the ground: beyond a tolerance probably not free, beyond
    `obstacle_factor` tolerances surely not free."""
    with np.errstate(invalid="ignore"):
        ratio = np.abs(departure / tolerance)
    free_side = np.isin(seeds, (SeedLabel.FREE, SeedLabel.PROBABLY_FREE))
    seeds[free_side & (ratio > 1.0)] = SeedLabel.PROBABLY_NOT_FREE
    seeds[free_side & (ratio > params.obstacle_factor)] = SeedLabel.NOT_FREE


def _plane_disparity(plane: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    return (np.float32(plane[0]) * np.arange(cols, dtype=np.float32)[None, :]
            + np.float32(plane[1]) * np.arange(rows, dtype=np.float32)[:, None] + np.float32(plane[2]))


def _own_edges(departure: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """Steps of the departure, in tolerances, larger than _OWN_EDGE_STEP per pixel (both sides valid)."""
    ratio = departure / tolerance
    valid = np.isfinite(ratio)
    filled = np.where(valid, ratio, 0.0).astype(np.float32)
    step = np.maximum(np.abs(cv2.Sobel(filled, cv2.CV_32F, 1, 0, ksize=3)),
                      np.abs(cv2.Sobel(filled, cv2.CV_32F, 0, 1, ksize=3))) / 8.0
    return (step > _OWN_EDGE_STEP) & _erode(valid, 1)


def _own_appearance(image: np.ndarray, seeds: np.ndarray, params: ProposalParams) -> np.ndarray:
    """Free-ground probability from the colour of the sure-free seeds against everything else's."""
    inside = seeds == SeedLabel.FREE
    outside = ~inside
    if not inside.any() or not outside.any():
        return np.full(seeds.shape, np.nan, np.float32)
    ratio = np.clip(_colour_log_ratio(image, inside, outside, params.colour_bins), -_COLOUR_LOG_RATIO_CLIP,
                    _COLOUR_LOG_RATIO_CLIP)
    return (1.0 / (1.0 + np.exp(-ratio))).astype(np.float32)


# --------------------------------------------------------------------------
# Superpixel refinement
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _SuperpixelGraph:
    """SLIC superpixels at the working size and the cues of each, and of each pair of neighbours."""

    labels: np.ndarray  # (h, w) int32, 0 ... n-1
    area: np.ndarray  # (n,) float64, working-size pixels
    geometry: np.ndarray  # (n,) float64: v * (1 - mean |r|), -2 beyond the horizon (see _geometry_evidence)
    log_odds: np.ndarray  # (n,) float64: mean appearance log-odds
    pairs: np.ndarray  # (m, 2) int64, i < j, neighbours
    border: np.ndarray  # (m,) float64: shared border, pixel pairs
    colour: np.ndarray  # (m,) float64: Lab distance of the means
    step: np.ndarray  # (m,) float64: difference of mean signed departure, tolerances
    on_edge: np.ndarray  # (m,) float64: fraction of the border on a curb edge

    def evidence(self, params: ProposalParams) -> np.ndarray:
        """Geometry and appearance evidence, log-odds per pixel."""
        return params.geometry_weight * self.geometry + params.appearance_weight * self.log_odds

    def weights(self, params: ProposalParams) -> np.ndarray:
        """Cost of cutting between neighbours."""
        return (params.pairwise_weight * self.border * (1.0 - params.edge_weight * self.on_edge)
                * np.exp(-0.5 * (self.colour / params.colour_sigma) ** 2 - 0.5 * (self.step / params.height_sigma) ** 2))

    def lengths(self, params: ProposalParams) -> np.ndarray:
        """Geodesic length between neighbours: squared steps, so that small differences cost little and an
        image or height edge much (a curb edge along the whole border costs 2 more)."""
        return (self.colour / params.reach_colour_sigma) ** 2 + (self.step / params.height_sigma) ** 2 + 2.0 * self.on_edge


def _superpixel_graph(image, departure, tolerance, edges, appearance, params: ProposalParams) -> _SuperpixelGraph:
    from skimage.segmentation import slic  # imported here: it loads SciPy

    small = _resize(_colour(image), params.scale, cv2.INTER_AREA)
    lab = cv2.cvtColor(small, cv2.COLOR_BGR2Lab).astype(np.float32)
    h, w = lab.shape[:2]
    count = max(2, round(h * w / (params.superpixel_side_px * params.scale) ** 2))
    # SLIC on the RGB image, converted to CIELAB by scikit-image (the scale its compactness is meant for)
    # smoothed first (sigma 1 px): on a plain, noisy surface unsmoothed segments fragment and its
    # connectivity pass merges them into a handful
    labels = slic(np.ascontiguousarray(small[..., ::-1]), n_segments=count, compactness=params.superpixel_compactness,
                  convert2lab=True, channel_axis=-1, start_label=0, max_num_iter=5, sigma=1.0).astype(np.int32)
    n = int(labels.max()) + 1
    flat = labels.ravel()
    area = np.bincount(flat, minlength=n).astype(np.float64)
    mean_lab = np.stack([np.bincount(flat, lab[..., k].ravel(), n) for k in range(3)], axis=1) / area[:, None]
    with np.errstate(invalid="ignore"):
        ratio = _resize(departure / tolerance, params.scale, cv2.INTER_NEAREST)
    beyond = np.isnan(tolerance) & np.isfinite(tolerance).any()  # no plane: no horizon either
    horizon = _resize(beyond.astype(np.uint8), params.scale, cv2.INTER_NEAREST).ravel()
    geometry, height = _geometry_evidence(flat, ratio.ravel(), horizon, area)
    small_edges = _resize(edges.astype(np.uint8), params.scale, cv2.INTER_AREA) > 0  # thin edges survive
    odds = _resize(appearance, params.scale, cv2.INTER_NEAREST).ravel()
    known = np.isfinite(odds)
    p = np.clip(np.where(known, odds, 0.5), _APPEARANCE_CLIP, 1.0 - _APPEARANCE_CLIP)
    log_odds = np.bincount(flat, np.where(known, np.log(p / (1.0 - p)), 0.0), n) / area
    pairs, border, on_edge = _neighbours(labels, small_edges, n)
    return _SuperpixelGraph(
        labels=labels, area=area, geometry=geometry, log_odds=log_odds, pairs=pairs, border=border,
        colour=np.linalg.norm(mean_lab[pairs[:, 0]] - mean_lab[pairs[:, 1]], axis=1),
        step=np.abs(height[pairs[:, 0]] - height[pairs[:, 1]]), on_edge=on_edge / border,
    )


_MAX_RATIO = 3.0  # departures beyond three tolerances all count alike
_MIN_VALID_FRACTION = 0.3  # a superpixel with less valid disparity has no height of its own


def _geometry_evidence(flat, ratio, horizon, area):
    """Per superpixel: ``v * (1 - mean |r|)`` (r clipped to 3), and the mean signed r.

    ``r`` is the departure in tolerances, ``v`` the valid fraction. A
    superpixel mostly at or beyond the plane's horizon scores -2, as far
    from the ground as any.
    """
    n = area.size
    valid = np.isfinite(ratio)
    clipped = np.clip(np.where(valid, ratio, 0.0), -_MAX_RATIO, _MAX_RATIO)
    count = np.bincount(flat, valid, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_abs = np.where(count > 0, np.bincount(flat, np.abs(clipped), n) / count, 0.0)
        signed = np.where(count >= _MIN_VALID_FRACTION * area, np.bincount(flat, clipped, n) / count, 0.0)
    evidence = (count / area) * (1.0 - mean_abs)
    evidence[np.bincount(flat, horizon, n) > 0.5 * area] = -2.0
    return evidence, signed


def _neighbours(labels: np.ndarray, edges: np.ndarray, n: int):
    """4-neighbour superpixel pairs (i < j), their shared border (pixel pairs) and how much of it is on an edge."""
    a = np.concatenate([labels[:, :-1].ravel(), labels[:-1, :].ravel()])
    b = np.concatenate([labels[:, 1:].ravel(), labels[1:, :].ravel()])
    e = np.concatenate([(edges[:, :-1] | edges[:, 1:]).ravel(), (edges[:-1, :] | edges[1:, :]).ravel()])
    differ = a != b
    low, high, e = np.minimum(a, b)[differ], np.maximum(a, b)[differ], e[differ]
    keys, inverse = np.unique(low.astype(np.int64) * n + high, return_inverse=True)
    border = np.bincount(inverse).astype(np.float64)
    on_edge = np.bincount(inverse, e.astype(np.float64), keys.size)
    return np.stack([keys // n, keys % n], axis=1), border, on_edge


def _superpixel_mask(image, context: ProposalContext, seeds, strokes, params: ProposalParams) -> np.ndarray:
    """The cut's 0/1 mask at full size, snapped to image edges."""
    graph: _SuperpixelGraph = context.graph
    flat = graph.labels.ravel()
    n = graph.area.size
    small_seeds = _resize(seeds, params.scale, cv2.INTER_NEAREST).ravel()
    fraction = [np.bincount(flat, small_seeds == label, n) / graph.area for label in SeedLabel]
    evidence = (graph.evidence(params) + params.free_bias
                + params.seed_weight * (fraction[SeedLabel.FREE] - fraction[SeedLabel.NOT_FREE])
                + params.probable_weight * (fraction[SeedLabel.PROBABLY_FREE] - fraction[SeedLabel.PROBABLY_NOT_FREE]))
    hard = _stroke_superpixels(graph.labels, strokes, context.shape, params.scale)
    reach_free, reach_not = _stroke_reach(graph, hard, params)
    # within a stroke's reach its word replaces the evidence that made the mask wrong there
    keep = np.clip(1.0 - reach_free - reach_not, 0.0, 1.0)
    evidence = keep * evidence + params.stroke_weight * (reach_free - reach_not)
    free = _min_cut(evidence * graph.area, graph.pairs, graph.weights(params), hard)
    if params.keep_connected:
        free = _connected_to(free, graph.pairs, (fraction[SeedLabel.FREE] > 0.5) | (hard == FREE))
    if graph.area[free].sum() < _MIN_CLASS_PX:
        free = np.zeros(n, bool)  # a speck: nothing to propose
    small_mask = free[graph.labels].astype(np.uint8)
    free_px = np.count_nonzero(small_mask)
    if params.band_px > 0 and min(free_px, small_mask.size - free_px) >= _MIN_CLASS_PX:
        small_mask = _band_cut(image, small_mask, _ambiguous(context, params.scale), strokes, context.shape, params)
    return _snap_to_edges(image, small_mask, context.shape, params.boundary_radius_px)


_BAND_MIN_APPEARANCE = 0.05  # pixels surely unlike free ground are not GrabCut's (colour's) to decide


def _ambiguous(context: ProposalContext, scale: float) -> np.ndarray:
    """Working-size pixels whose cues leave the label to colour: not surely off the ground (beyond
    `obstacle_factor` tolerances), not surely unlike free ground (unknown cues leave it)."""
    with np.errstate(invalid="ignore"):
        off = np.abs(context.departure_px / context.tolerance_px) > context.params.obstacle_factor
        unlike = context.appearance < _BAND_MIN_APPEARANCE
    return _resize((~(off | unlike)).astype(np.uint8), scale, cv2.INTER_NEAREST).astype(bool)


def _band_cut(image, small_mask: np.ndarray, ambiguous: np.ndarray, strokes, shape, params: ProposalParams) -> np.ndarray:
    """GrabCut at the working size in a band of ``band_px`` around the superpixel border, where the cues are
    ambiguous; the rest held."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * params.band_px + 1, 2 * params.band_px + 1))
    band = (cv2.dilate(small_mask, kernel) != cv2.erode(small_mask, kernel)) & ambiguous
    labels = np.where(small_mask == 1, SeedLabel.FREE, SeedLabel.NOT_FREE).astype(np.uint8)
    labels[band] = np.where(small_mask[band] == 1, SeedLabel.PROBABLY_FREE, SeedLabel.PROBABLY_NOT_FREE)
    drawn = rasterise_strokes(strokes, shape, scale=params.scale) if strokes else None
    if drawn is not None and drawn.shape == labels.shape:
        labels[drawn == FREE] = SeedLabel.FREE
        labels[drawn == NOT_FREE] = SeedLabel.NOT_FREE
    small = _resize(_colour(image), params.scale, cv2.INTER_AREA)
    return _graph_cut(small, labels, params.iterations).astype(np.uint8)


def _stroke_superpixels(labels: np.ndarray, strokes: Sequence[Stroke], shape, scale: float) -> np.ndarray:
    """(n,) int8: the label of the last stroke whose centre line crosses each superpixel, -1 = none."""
    n = int(labels.max()) + 1
    hard = np.full(n, -1, np.int8)
    for stroke in strokes:  # a loop over strokes; each a vectorised lookup
        centre = Stroke(label=stroke.label, points_rc=stroke.points_rc, radius_px=0.5 / scale)
        line = rasterise_strokes([centre], shape, scale=scale) != IGNORE
        if line.shape != labels.shape:
            continue
        hard[np.unique(labels[line])] = stroke.label
    return hard


def _stroke_reach(graph: _SuperpixelGraph, hard: np.ndarray, params: ProposalParams):
    """How far each superpixel is in the free strokes' and the not-free strokes' reach, in [0, 1].

    ``exp(-geodesic distance / stroke_geodesic_reach)`` from the strokes'
    superpixels over the superpixel graph (:meth:`_SuperpixelGraph.lengths`).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    n = hard.size
    reach = {FREE: np.zeros(n), NOT_FREE: np.zeros(n)}
    if not (hard >= 0).any():
        return reach[FREE], reach[NOT_FREE]
    i, j = graph.pairs[:, 0], graph.pairs[:, 1]
    lengths = np.maximum(graph.lengths(params), 1e-6)  # csgraph drops explicit zeros
    matrix = coo_matrix((np.concatenate([lengths, lengths]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n)).tocsr()
    for label in (FREE, NOT_FREE):
        sources = np.flatnonzero(hard == label)
        if sources.size:
            distance = dijkstra(matrix, directed=False, indices=sources, min_only=True,
                                limit=5.0 * params.stroke_geodesic_reach)
            reach[label] = np.exp(-distance / params.stroke_geodesic_reach)
    return reach[FREE], reach[NOT_FREE]


_CAPACITY_TOTAL = 2.0**30  # integer capacities of the flow, summed, stay below this


def _min_cut(unary: np.ndarray, pairs: np.ndarray, weights: np.ndarray, hard: np.ndarray) -> np.ndarray:
    """Minimum s-t cut of the superpixel graph; True = free (source side).

    ``unary`` > 0 costs that much if labelled not free, < 0 if labelled free.
    Superpixels with ``hard`` >= 0 are fixed: their edges fold into their
    neighbours' terminal capacities, so that no capacity is infinite.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    n = unary.size
    to_source, to_sink = np.maximum(unary, 0.0), np.maximum(-unary, 0.0)
    i, j = pairs[:, 0], pairs[:, 1]
    for a, b in ((i, j), (j, i)):  # an edge to a fixed superpixel pulls the free end its way
        fold = (hard[a] >= 0) & (hard[b] < 0)
        to_source += np.bincount(b[fold], weights[fold] * (hard[a][fold] == FREE), n)
        to_sink += np.bincount(b[fold], weights[fold] * (hard[a][fold] == NOT_FREE), n)
    loose = hard < 0
    index = np.cumsum(loose) - 1
    m = int(loose.sum())
    free = hard == FREE
    if m == 0:
        return free
    both = loose[i] & loose[j]
    source, sink = m, m + 1
    total = to_source[loose].sum() + to_sink[loose].sum() + 2.0 * weights[both].sum()
    factor = _CAPACITY_TOTAL / max(total, 1.0)
    nodes = np.flatnonzero(loose)
    rows = np.concatenate([np.full(m, source), index[nodes], index[i[both]], index[j[both]]])
    cols = np.concatenate([index[nodes], np.full(m, sink), index[j[both]], index[i[both]]])
    caps = np.concatenate([to_source[loose], to_sink[loose], weights[both], weights[both]])
    caps = np.round(caps * factor).astype(np.int32)
    keep = caps > 0
    graph = coo_matrix((caps[keep], (rows[keep], cols[keep])), shape=(m + 2, m + 2)).tocsr()
    flow = maximum_flow(graph, source, sink, method="dinic").flow
    residual = (graph - flow).tocsr()
    residual.data[residual.data < 0] = 0
    residual.eliminate_zeros()
    reached = breadth_first_order(residual, source, directed=True, return_predecessors=False)
    side = np.zeros(m + 2, bool)
    side[reached] = True
    free[nodes] = side[:m]
    return free


def _connected_to(free: np.ndarray, pairs: np.ndarray, roots: np.ndarray) -> np.ndarray:
    """The free superpixels connected through free neighbours to a root; all of them if no root is free."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not (free & roots).any():
        return free
    n = free.size
    both = free[pairs[:, 0]] & free[pairs[:, 1]]
    matrix = coo_matrix((np.ones(int(both.sum())), (pairs[both, 0], pairs[both, 1])), shape=(n, n))
    _, component = connected_components(matrix, directed=False)
    keep = np.zeros(n, bool)
    keep[np.unique(component[free & roots])] = True
    return free & keep[component]


_GUIDED_EPS = 1e-3  # guided filter regulariser, of grey levels scaled to [0, 1]


def _snap_to_edges(image: np.ndarray, small_mask: np.ndarray, shape, radius_px: int) -> np.ndarray:
    """The working-size mask at full size; with `radius_px`, a guided filter on the grey image moves its border to edges."""
    if radius_px == 0:
        return cv2.resize(small_mask, shape[::-1], interpolation=cv2.INTER_NEAREST)
    soft = cv2.resize(small_mask.astype(np.float32), shape[::-1], interpolation=cv2.INTER_LINEAR)
    grey = (image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)).astype(np.float32) / 255.0
    size = (2 * radius_px + 1, 2 * radius_px + 1)
    mean_i, mean_p = cv2.blur(grey, size), cv2.blur(soft, size)
    a = (cv2.blur(grey * soft, size) - mean_i * mean_p) / (cv2.blur(grey * grey, size) - mean_i * mean_i + _GUIDED_EPS)
    b = mean_p - a * mean_i
    return (cv2.blur(a, size) * grey + cv2.blur(b, size) >= 0.5).astype(np.uint8)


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
    truth = np.asarray(truth)
    region = _largest_wrong_region(mask, truth)
    if region is None:
        return None
    region = np.pad(region, 1).astype(np.uint8)  # the image border counts as the region's border
    distance = cv2.distanceTransform(region, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    row, col = np.unravel_index(int(np.argmax(distance)), distance.shape)
    return Stroke(label=int(truth[row, col]), points_rc=np.array([[row, col]], float), radius_px=radius_px)


def simulated_stroke(mask: np.ndarray, truth: np.ndarray, *, radius_px: float = 6.0,
                     max_points: int = 32) -> Stroke | None:
    """The brush stroke a simulated annotator draws to correct `mask` towards `truth`.

    It draws, with the true label, a polyline along the medial axis of the
    largest wrong region: the longest path through the skeleton of that
    region eroded by the brush's radius, so that the whole stroke lies in
    the region. A region too thin for the brush gets a click
    (:func:`simulated_click`).

    Parameters
    ----------
    mask : (H, W) uint8 ndarray
        Current labels, 0 = not free, 1 = free.
    truth : (H, W) uint8 ndarray
        True labels, 0 / 1, 255 = ignore.
    radius_px : float, keyword-only
        Half the brush's width, pixels, > 0.
    max_points : int, keyword-only
        The polyline keeps at most this many points, evenly spaced along it, >= 2.

    Returns
    -------
    Stroke or None
        None when no labelled pixel is wrong.

    References
    ----------
    S. Caelles et al., "The 2018 DAVIS challenge on video object
    segmentation" (interactive track: scribbles on the largest error,
    counted as one interaction each), arXiv:1803.00557, 2018.
    """
    check_range("radius_px", radius_px, 0.0, low_open=True)
    check_int("max_points", max_points, 2)
    region = _largest_wrong_region(mask, truth)
    if region is None:
        return None
    radius = int(np.ceil(radius_px))
    core = _erode(np.pad(region, 1), radius + 1)[1:-1, 1:-1]  # the image border counts as the region's border
    path = _longest_skeleton_path(core) if core.any() else None
    if path is None or len(path) < 2:
        return simulated_click(mask, truth, radius_px=radius_px)
    keep = np.unique(np.linspace(0, len(path) - 1, min(max_points, len(path))).round().astype(int))
    points = path[keep].astype(float)
    label = int(truth[int(points[0, 0]), int(points[0, 1])])
    return Stroke(label=label, points_rc=points, radius_px=radius_px)


def _largest_wrong_region(mask: np.ndarray, truth: np.ndarray) -> np.ndarray | None:
    mask, truth = np.asarray(mask), np.asarray(truth)
    if mask.shape != truth.shape or mask.ndim != 2:
        raise InvalidInputError("mask", f"the truth's (H, W) shape {truth.shape}", mask.shape)
    wrong = (truth != IGNORE) & (mask != truth)
    if not wrong.any():
        return None
    _, labels, stats, _ = cv2.connectedComponentsWithStats(wrong.astype(np.uint8), connectivity=4)
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _longest_skeleton_path(region: np.ndarray) -> np.ndarray | None:
    """(k, 2) row, col of the longest path through the skeleton of `region`'s largest part (two graph sweeps)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from skimage.morphology import skeletonize

    _, parts, stats, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    if stats.shape[0] < 2:
        return None
    skeleton = skeletonize(parts == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])))
    rows, cols = np.nonzero(skeleton)
    if rows.size < 2:
        return None
    index = np.full(skeleton.shape, -1, np.int64)
    index[rows, cols] = np.arange(rows.size)
    padded = np.pad(index, 1, constant_values=-1)
    sources, targets, lengths = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # the 8-neighbourhood, each pair once
        other = padded[rows + 1 + dr, cols + 1 + dc]
        linked = other >= 0
        sources.append(index[rows, cols][linked])
        targets.append(other[linked])
        lengths.append(np.full(int(linked.sum()), np.hypot(dr, dc)))
    n = rows.size
    graph = coo_matrix((np.concatenate(lengths), (np.concatenate(sources), np.concatenate(targets))), shape=(n, n))
    graph = graph.tocsr()
    first = dijkstra(graph, directed=False, indices=0)
    start = int(np.argmax(np.where(np.isfinite(first), first, -1.0)))
    distance, predecessors = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
    node = int(np.argmax(np.where(np.isfinite(distance), distance, -1.0)))
    order = [node]
    while predecessors[node] >= 0:
        node = int(predecessors[node])
        order.append(node)
    return np.stack([rows[order], cols[order]], axis=1)


def clicks_to_target(
    segment: Callable[[tuple[Stroke, ...]], np.ndarray],
    truth: np.ndarray,
    *,
    target_iou: float = 0.9,
    max_clicks: int = 20,
    radius_px: float = 6.0,
    interaction: Interaction = Interaction.CLICK,
) -> tuple[int | None, list[float], tuple[Stroke, ...]]:
    """Simulated interactions until the free-path IoU reaches `target_iou` (NoC@target).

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
        Give up after this many interactions.
    radius_px : float, keyword-only
    interaction : Interaction, keyword-only
        ``CLICK`` (:func:`simulated_click`) or ``STROKE`` (:func:`simulated_stroke`,
        one polyline counted as one interaction).

    Returns
    -------
    clicks : int or None
        Interactions needed (0 when the proposal already reaches the
        target), None when `max_clicks` did not suffice.
    ious : list of float
        IoU after 0, 1, ... interactions.
    strokes : tuple of Stroke
        The interactions made.
    """
    check_range("target_iou", target_iou, 0.0, 1.0, low_open=True)
    check_int("max_clicks", max_clicks, 0)
    if not isinstance(interaction, Interaction):
        raise InvalidParameterError("interaction", f"one of {[i.value for i in Interaction]}", interaction)
    annotate = simulated_click if interaction is Interaction.CLICK else simulated_stroke
    strokes: tuple[Stroke, ...] = ()
    ious = []
    for _ in range(max_clicks + 1):
        mask = segment(strokes)
        ious.append(free_iou(mask, truth))
        if ious[-1] >= target_iou:
            return len(strokes), ious, strokes
        click = annotate(mask, truth, radius_px=radius_px)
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

"""Propagation along a recorded walk: the previous frame's mask warped into the current frame.

A corrected mask of frame ``k`` seeds frame ``k + 1`` only where the scene
did not change; warped first, it also lands where the scene moved to. The
warp runs in three steps on the two rectified left images:

1. **Dense optical flow** both ways between the frames (OpenCV's DIS, or
   Farneback), at ``flow_scale`` of the full size: the backward flow ``b``
   says where each pixel of this frame was in the previous one, the forward
   flow ``f`` the reverse.
2. **The ground plane's homography.** The ground moves between two frames
   by a homography ``H`` (a plane seen by a moving pinhole camera). It is
   fitted by RANSAC to the backward flow of the pixels the flow carries
   from the previous mask's free region; free pixels are then taken from
   where ``H`` maps them, exact for the plane however smooth or noisy the
   flow is there.
3. **Confidence.** A label is trusted where the flow is forward-backward
   consistent (occluded and newly seen pixels are not) and, for a free
   label, where the pixel's flow agrees with the plane's motion (a pixel
   that moves otherwise is not on the ground any more: an obstacle that
   came into view). Where the flow is not consistent but stays in the
   view (no texture to follow: the sky, the far ground), a pixel keeps its
   previous label if that label holds over a disc as wide as the largest
   trusted motion: however it moved, it came from that label. Untrusted
   pixels get :data:`INVALID` and seed nothing.

Everything is deterministic for the same inputs (OpenCV's RANSAC draws from
a fixed seed), so a mask rebuilt later from the same frames is the same.
See docs/methods/propagation.md.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from freepath._checks import check_bool, check_int, check_range, describe
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.proposal import Refiner

__all__ = ["INVALID", "FlowMethod", "PropagationParams", "Warp", "optical_flow", "warp_mask"]

_MIN_SIDE_PX = 16  # DIS needs 12 pixels along a side; the flow runs at no less than this

#: Value of a warped pixel with no trustworthy label (the same value as "ignore" in a stored mask).
INVALID = IGNORE


class FlowMethod(str, enum.Enum):
    """Dense optical flow used by the warp."""

    DIS = "dis"  # Kroeger et al. 2016, OpenCV's DISOpticalFlow (preset MEDIUM)
    FARNEBACK = "farneback"  # Farneback 2003, OpenCV's calcOpticalFlowFarneback


@dataclass(frozen=True)
class PropagationParams:
    """Settings of :func:`warp_mask`.

    Attributes
    ----------
    flow : FlowMethod
        The dense optical flow.
    flow_scale : float
        The flow runs on the images resized by this factor, in (0, 1]; 0.5
        (our choice) costs a quarter and loses little on a walk's small
        motions.
    max_fb_error_px : float
        Forward-backward tolerance, full-size pixels, > 0: a pixel's
        confidence is ``exp(-e^2 / (2 s^2))`` with ``e`` the length of
        ``b(x) + f(x + b(x))`` and ``s`` this (1.0 px, our choice).
    ground_homography : bool
        Fit the ground's homography and take free pixels from it.
    ransac_threshold_px : float
        RANSAC inlier distance of the homography fit, full-size pixels, > 0.
    plane_tolerance_px : float
        ``s`` of the plane-agreement confidence ``exp(-e^2 / (2 s^2))``, ``e``
        the distance between a pixel's backward flow and the plane's
        motion, full-size pixels, > 0 (1.5 px, our choice).
    min_plane_inliers : int
        Fewest RANSAC inliers to accept the homography, >= 4; with fewer the
        flow alone carries every label.
    max_plane_points : int
        At most this many flow samples (taken on a regular stride, so the fit
        is deterministic) enter RANSAC, >= 4.
    min_confidence : float
        Pixels whose confidence is below this get :data:`INVALID`, in [0, 1].
    interior_fill : bool
        Keep the previous label of untrackable pixels deep inside a region
        (see the module's notes).
    interior_margin_px : float
        Added to the 99th percentile of the trusted motion to make the
        disc's radius, full-size pixels, >= 0.
    previous_erosion_px : int
        The erosion of the warped mask before it seeds the proposal (in place
        of ``ProposalParams.previous_erosion_px``, sized for an unwarped mask
        that the scene has moved under), pixels, 0 ... 200; 1 (our choice:
        on the synthetic walk a truth mask warped one frame and refined
        keeps IoU 0.99 at 1 px, 0.985 at 3 px, and a mask's error compounds
        over the frames).
    min_similarity : float
        The similarity gate on the warped previous image: a frame is seeded
        only when ``freepath.proposal.image_similarity`` of the previous
        image warped into this frame and this frame's image is at least
        this (in place of ``ProposalParams.previous_min_similarity``), in
        [-1, 1]. 0.97 (our choice): consecutive frames of the bobbing,
        turning synthetic walk score 0.999 warped (0.835 to 0.954 unwarped,
        a quarter of them under the unwarped gate's 0.85); consecutive KITTI
        training frames, other places, at most 0.90 warped (0.78 unwarped);
        frames of the walk 2 s apart at most 0.81.
    refiner : freepath.proposal.Refiner or None
        The proposal's refiner for a frame seeded by a warped mask; None =
        the proposal's own. Our choice, ``GRAPH_CUT``, holds the warped seeds as hard constraints and
        decides only the rest: a refiner that weighs the previous mask as
        evidence lets the detectors outvote a person's correction again in
        every frame.
    """

    flow: FlowMethod = FlowMethod.DIS
    flow_scale: float = 0.5
    max_fb_error_px: float = 1.0
    ground_homography: bool = True
    ransac_threshold_px: float = 1.0
    plane_tolerance_px: float = 1.5
    min_plane_inliers: int = 50
    max_plane_points: int = 4000
    min_confidence: float = 0.5
    interior_fill: bool = True
    interior_margin_px: float = 2.0
    previous_erosion_px: int = 1
    min_similarity: float = 0.97
    refiner: Refiner | None = Refiner.GRAPH_CUT

    def __post_init__(self) -> None:
        if not isinstance(self.flow, FlowMethod):
            raise InvalidParameterError("flow", f"one of {[m.value for m in FlowMethod]}", self.flow)
        check_range("flow_scale", self.flow_scale, 0.0, 1.0, low_open=True)
        check_range("max_fb_error_px", self.max_fb_error_px, 0.0, low_open=True)
        check_bool("ground_homography", self.ground_homography)
        check_range("ransac_threshold_px", self.ransac_threshold_px, 0.0, low_open=True)
        check_range("plane_tolerance_px", self.plane_tolerance_px, 0.0, low_open=True)
        check_int("min_plane_inliers", self.min_plane_inliers, 4)
        check_int("max_plane_points", self.max_plane_points, 4)
        check_range("min_confidence", self.min_confidence, 0.0, 1.0)
        check_bool("interior_fill", self.interior_fill)
        check_range("interior_margin_px", self.interior_margin_px, 0.0)
        check_int("previous_erosion_px", self.previous_erosion_px, 0, 200)
        check_range("min_similarity", self.min_similarity, -1.0, 1.0)
        if self.refiner is not None and not isinstance(self.refiner, Refiner):
            raise InvalidParameterError("refiner", f"None or one of {[r.value for r in Refiner]}", self.refiner)


@dataclass(frozen=True, eq=False)
class Warp:
    """The previous frame's mask carried into this frame.

    Attributes
    ----------
    mask : (H, W) uint8 ndarray
        0 = not free, 1 = free, :data:`INVALID` (255) = no trustworthy label
        (occluded, newly seen, out of the previous view, or ignore before).
    confidence : (H, W) float32 ndarray, in [0, 1]
        Trust in each pixel's label; 0 where the warp leaves the previous
        image.
    flow_px : (H, W, 2) float32 ndarray, pixels
        Backward flow ``(d_col, d_row)``: pixel ``(row, col)`` of this frame
        was at ``(row + d_row, col + d_col)`` in the previous one.
    homography : (3, 3) float64 ndarray or None
        The ground plane's motion, this frame's ``(col, row, 1)`` to the
        previous frame's; None when not fitted.
    image : (H, W) uint8 ndarray
        The previous grey image warped by the flow into this frame (the
        border replicated where the flow leaves it): what the similarity
        gate compares with this frame.
    plane_inliers : int
        RANSAC inliers of the homography (0 when not fitted).
    """

    mask: np.ndarray
    confidence: np.ndarray
    flow_px: np.ndarray
    homography: np.ndarray | None
    image: np.ndarray
    plane_inliers: int = 0


def warp_mask(
    previous_mask: np.ndarray,
    previous_image: np.ndarray,
    image: np.ndarray,
    *,
    params: PropagationParams | None = None,
) -> Warp:
    """Warp the previous frame's mask into this frame, with a per-pixel confidence.

    Parameters
    ----------
    previous_mask : (H, W) uint8 ndarray
        The previous frame's mask: 0 = not free, 1 = free, 255 = ignore;
        H, W >= 16.
    previous_image, image : (H, W) uint8 grey or (H, W, 3) uint8 BGR ndarray
        The previous and this frame's rectified left images.
    params : PropagationParams, optional, keyword-only

    Returns
    -------
    Warp

    Raises
    ------
    InvalidInputError
        A wrong dtype or shape, or the three arrays' (H, W) differ.

    Notes
    -----
    With ``x`` a pixel of this frame, ``b`` the backward and ``f`` the
    forward flow, the flow's label is ``M_prev(x + b(x))`` (nearest pixel)
    with confidence ``exp(-|b(x) + f(x + b(x))|^2 / (2 s_fb^2))``. The
    homography ``H`` (this frame to the previous) is fitted to the pairs
    ``(x, x + b(x))`` over confident pixels the flow labels free; a pixel
    ``x`` is free when ``M_prev(H x)`` is free, with confidence
    ``c_fb(x) * exp(-|x + b(x) - H x|^2 / (2 s_plane^2))``. A free label the
    flow gives but the plane does not confirm is not trusted; not-free
    labels come from the flow. Both confidences are computed at the flow's
    size and resized; the labels are looked up at full size. Untrackable
    pixels inside the view then keep a previous label that holds over a
    disc of the largest trusted motion (``interior_fill``).

    References
    ----------
    T. Kroeger, R. Timofte, D. Dai, L. Van Gool, "Fast optical flow using
    dense inverse search", ECCV 2016.
    G. Farneback, "Two-frame motion estimation based on polynomial
    expansion", SCIA 2003.
    R. Hartley, A. Zisserman, "Multiple view geometry in computer vision",
    2nd ed., 2004, section 13.1 (the homography a plane induces).
    """
    params = PropagationParams() if params is None else params
    previous_mask = _checked_mask(previous_mask)
    shape = previous_mask.shape
    previous_grey = _checked_grey("previous_image", previous_image, shape)
    grey = _checked_grey("image", image, shape)
    coarse = _coarse_flows(grey, previous_grey, params)
    backward = _upsampled(coarse.backward, shape, coarse.scale)
    map_x, map_y = _grid(shape)
    map_x += backward[..., 0]
    map_y += backward[..., 1]
    inside = _inside(map_x, map_y, shape)
    fb_conf = _upsampled(coarse.fb_conf, shape) * inside
    flow_label = cv2.remap(previous_mask, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=INVALID)
    homography, inliers, plane_conf = None, 0, None
    if params.ground_homography:
        homography, inliers = _ground_homography(map_x, map_y, flow_label == FREE, fb_conf, params)
    if homography is not None:
        plane_conf = _upsampled(_plane_confidence(coarse, homography, shape, params), shape) * inside
    mask, confidence, unconfirmed = _combine(previous_mask, flow_label, fb_conf, homography, plane_conf, params)
    if params.interior_fill:
        _fill_interior(mask, confidence, previous_mask, backward, inside > 0, unconfirmed, params)
    warped_image = cv2.remap(previous_grey, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return Warp(mask=mask, confidence=confidence, flow_px=backward, homography=homography, image=warped_image,
                plane_inliers=inliers)


def optical_flow(first: np.ndarray, second: np.ndarray, *, params: PropagationParams | None = None) -> np.ndarray:
    """Dense flow from `first` to `second`, at full size.

    Parameters
    ----------
    first, second : (H, W) uint8 ndarray
        Grey images of the same shape, H, W >= 16.
    params : PropagationParams, optional, keyword-only
        Its `flow` and `flow_scale` are used.

    Returns
    -------
    (H, W, 2) float32 ndarray, pixels
        ``(d_col, d_row)`` with ``first(x) ~ second(x + flow(x))``.
    """
    params = PropagationParams() if params is None else params
    first = _checked_grey("first", first, None)
    second = _checked_grey("second", second, first.shape)
    small, scale = _resized((first, second), params.flow_scale)
    return _upsampled(_flow(small[0], small[1], params.flow), first.shape, scale)


# --------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------


def _checked_mask(mask: object) -> np.ndarray:
    array = np.asarray(mask)
    if array.dtype != np.uint8 or array.ndim != 2 or min(array.shape) < _MIN_SIDE_PX:
        raise InvalidInputError("previous_mask", f"a (H, W) uint8 mask of 0/1/255, H, W >= {_MIN_SIDE_PX}",
                                describe(array))
    return np.ascontiguousarray(array)


def _checked_grey(name: str, image: object, shape: tuple[int, int] | None) -> np.ndarray:
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise InvalidInputError(name, "a (H, W) grey or (H, W, 3) BGR uint8 image", describe(array))
    if shape is not None and array.shape[:2] != shape:
        raise InvalidInputError(name, f"the previous mask's (H, W) {shape}", f"{array.shape[:2]}")
    if min(array.shape[:2]) < _MIN_SIDE_PX:
        raise InvalidInputError(name, f"at least {_MIN_SIDE_PX}x{_MIN_SIDE_PX} pixels", describe(array))
    grey = cv2.cvtColor(array, cv2.COLOR_BGR2GRAY) if array.ndim == 3 else array
    return np.ascontiguousarray(grey)


# --------------------------------------------------------------------------
# The flows, at the flow's size
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Coarse:
    """Both flows and their consistency at the flow's size; coordinates of its pixels at full size."""

    backward: np.ndarray  # (h, w, 2) float32, coarse pixels
    fb_conf: np.ndarray  # (h, w) float32 in [0, 1]
    scale: tuple[float, float]  # full-size pixels per coarse pixel, along columns and rows
    cols_px: np.ndarray  # (h, w) float32: full-size column of each coarse pixel's centre
    rows_px: np.ndarray


def _resized(images, flow_scale: float) -> tuple[tuple[np.ndarray, ...], tuple[float, float]]:
    rows, cols = images[0].shape[:2]
    size = tuple(min(n, max(_MIN_SIDE_PX, round(n * flow_scale))) for n in (cols, rows))
    if size == (cols, rows):
        return tuple(images), (1.0, 1.0)
    small = tuple(cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in images)
    return small, (cols / size[0], rows / size[1])


def _flow(first: np.ndarray, second: np.ndarray, method: FlowMethod) -> np.ndarray:
    if method is FlowMethod.DIS:
        return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(first, second, None)
    return cv2.calcOpticalFlowFarneback(first, second, None, 0.5, 4, 15, 3, 5, 1.1, 0)


def _upsampled(array: np.ndarray, shape: tuple[int, int], scale: tuple[float, float] | None = None) -> np.ndarray:
    """`array` resized to `shape`; a flow (`scale` given) also has its vectors scaled to full-size pixels."""
    rows, cols = shape
    out = array if array.shape[:2] == shape else cv2.resize(array, (cols, rows), interpolation=cv2.INTER_LINEAR)
    if scale is not None and scale != (1.0, 1.0):
        out = out * np.array(scale, np.float32)
    return np.ascontiguousarray(out, dtype=np.float32)


def _coarse_flows(grey: np.ndarray, previous_grey: np.ndarray, params: PropagationParams) -> _Coarse:
    """Backward and forward flow and exp(-|b(x) + f(x + b(x))|^2 / (2 s^2)), the error in full-size pixels."""
    (small, small_previous), scale = _resized((grey, previous_grey), params.flow_scale)
    backward = _flow(small, small_previous, params.flow)
    forward = _flow(small_previous, small, params.flow)
    map_x, map_y = _grid(small.shape)
    forward_there = cv2.remap(forward, map_x + backward[..., 0], map_y + backward[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    error = (backward + forward_there) * np.array(scale, np.float32)
    squared = error[..., 0] ** 2 + error[..., 1] ** 2
    fb_conf = np.exp(squared * np.float32(-0.5 / params.max_fb_error_px**2)).astype(np.float32)
    # centres of the coarse pixels in full-size pixels (INTER_AREA's and INTER_LINEAR's convention)
    cols_px = (map_x + 0.5) * np.float32(scale[0]) - 0.5
    rows_px = (map_y + 0.5) * np.float32(scale[1]) - 0.5
    return _Coarse(backward, fb_conf, scale, cols_px, rows_px)


# --------------------------------------------------------------------------
# The warp
# --------------------------------------------------------------------------


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 column and row coordinates of every pixel centre."""
    rows, cols = shape
    map_x = np.broadcast_to(np.arange(cols, dtype=np.float32)[None, :], shape).copy()
    map_y = np.broadcast_to(np.arange(rows, dtype=np.float32)[:, None], shape).copy()
    return map_x, map_y


def _inside(map_x: np.ndarray, map_y: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32: 1 where (map_x, map_y) falls within the image (half a pixel of margin), else 0."""
    rows, cols = shape
    inside = (map_x >= -0.5) & (map_x <= cols - 0.5) & (map_y >= -0.5) & (map_y <= rows - 0.5)
    return inside.astype(np.float32)


def _ground_homography(map_x, map_y, free, fb_conf, params: PropagationParams) -> tuple[np.ndarray | None, int]:
    """RANSAC homography of the flow on confidently free pixels; (None, inliers) when too few support it.

    The pairs are taken at full size, from the upsampled flow: fitted to the
    coarse pixels' centres, the homography came out biased by half a pixel.
    """
    support = np.flatnonzero(free & (fb_conf >= params.min_confidence))
    if support.size < params.min_plane_inliers:
        return None, 0
    picked = support[:: max(1, support.size // params.max_plane_points)]
    rows, cols = np.divmod(picked, map_x.shape[1])
    source = np.stack([cols, rows], axis=1).astype(np.float32)
    target = np.stack([map_x.ravel()[picked], map_y.ravel()[picked]], axis=1)
    homography, inlier_mask = cv2.findHomography(source, target, cv2.RANSAC, params.ransac_threshold_px,
                                                 maxIters=2000, confidence=0.995)
    inliers = 0 if inlier_mask is None else int(np.count_nonzero(inlier_mask))
    if homography is None or inliers < params.min_plane_inliers:
        return None, inliers
    return homography, inliers


def _plane_confidence(coarse: _Coarse, homography: np.ndarray, shape: tuple[int, int], params: PropagationParams):
    """Coarse c_fb * exp(-|x + b(x) - H x|^2 / (2 s^2)), 0 where H x is behind the camera or off the image."""
    h = homography.astype(np.float32)
    x, y = coarse.cols_px, coarse.rows_px
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    ahead = w > 1e-6
    w = np.where(ahead, w, np.float32(1.0))
    plane_x = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    plane_y = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    moved = coarse.backward * np.array(coarse.scale, np.float32)
    departure = (x + moved[..., 0] - plane_x) ** 2 + (y + moved[..., 1] - plane_y) ** 2
    confidence = coarse.fb_conf * np.exp(departure * np.float32(-0.5 / params.plane_tolerance_px**2))
    return (confidence * (ahead * _inside(plane_x, plane_y, shape))).astype(np.float32)


def _combine(previous_mask, flow_label, fb_conf, homography, plane_conf, params: PropagationParams):
    """The warped labels and their confidence: free from the plane where it fits, the rest from the flow."""
    shape = previous_mask.shape
    confidence = np.where(flow_label == INVALID, np.float32(0.0), fb_conf).astype(np.float32)
    label = flow_label.copy()
    unconfirmed = np.zeros(shape, bool)
    if homography is not None:
        plane_label = cv2.warpPerspective(previous_mask, homography, shape[::-1],
                                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                          borderMode=cv2.BORDER_CONSTANT, borderValue=INVALID)
        on_plane = (plane_label == FREE) & (plane_conf >= params.min_confidence)
        # the flow's free label without the plane's word is not trusted: the pixel does not move as ground does
        confidence[(flow_label == FREE) & ~on_plane] = 0.0
        unconfirmed = (flow_label == FREE) & ~on_plane & (fb_conf >= params.min_confidence)
        label[on_plane] = FREE
        confidence[on_plane] = plane_conf[on_plane]
    label[confidence < params.min_confidence] = INVALID
    label[(label != FREE) & (label != NOT_FREE)] = INVALID
    return label, confidence, unconfirmed


def _fill_interior(mask, confidence, previous_mask, backward, inside, unconfirmed, params: PropagationParams) -> None:
    """Untrackable pixels in the view keep a previous label that holds over a disc of the largest motion.

    The disc's radius is the 99th percentile of the trusted flow's length
    plus a margin; filled pixels get confidence `min_confidence`. A free
    pixel the plane did not confirm though its flow was consistent is left
    out: it moved, but not as ground.
    """
    trusted = mask != INVALID
    if not trusted.any():
        return
    moved = backward[::4, ::4][trusted[::4, ::4]]  # a sample is enough for a percentile, and far cheaper
    if moved.size == 0:
        return
    speed = np.hypot(moved[:, 0], moved[:, 1])
    radius = int(np.ceil(np.percentile(speed, 99) + params.interior_margin_px))
    untracked = ~trusted & inside & ~unconfirmed
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    for label in (FREE, NOT_FREE):
        held = cv2.erode((previous_mask == label).astype(np.uint8), kernel, borderValue=1).astype(bool)
        fill = untracked & held
        mask[fill] = label
        confidence[fill] = params.min_confidence

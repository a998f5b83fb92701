"""How annotate makes a frame's mask and writes it: one home for the batch runs and the labelling page.

A frame's mask is :func:`freepath.proposal.propose` on the pipeline's
products, seeded by

* the detectors' agreement;
* the previous frame's stored mask: the nearest earlier annotated frame at
  most :data:`PREVIOUS_MAX_GAP` frames back, if its image looks like this
  one's, warped into this frame first (:func:`seeded_proposal`,
  :mod:`freepath.propagation`: the ground's homography and optical flow,
  untrusted pixels left out), or, when a person chose "start from the
  previous frame's mask", the mask of the frame they started from as it is,
  whatever its image;
* the frame's strokes, in the order drawn.

The similarity gate that keeps unrelated frames apart stays, on the warped
previous image: :func:`freepath.proposal.image_similarity` of the previous
image warped into this frame and this one must reach the warp's
``min_similarity`` (0.97), in place of the proposal's
``previous_min_similarity`` (0.85) on the unwarped images. Unwarped, a
walk's bob and turn put a quarter of consecutive frames under 0.85; warped
they score 0.999, while other places score at most 0.90 warped (KITTI's
training frames), so the stricter threshold keeps them apart as before
(docs/methods/propagation.md). Everything the mask depends on, the warp's
settings included, goes into the record's settings
(:meth:`Annotator.settings`), so that the same inputs give the same mask
whether the batch or the page computes it.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from freepath.propagation import PropagationParams, Warp, warp_mask
from freepath.proposal import Proposal, ProposalContext, ProposalParams, image_similarity, prepare, propose

from workbench.pipeline import FrameProducts, MethodSpec, Pipeline
from workbench.store.annotations import AnnotationStore, FrameRecord, FrameStatus, MaskKind, write_conflict
from workbench.store.strokes import StrokeRecord, parse_strokes

#: The previous frame's mask seeds a frame only when it is at most this many frames back.
PREVIOUS_MAX_GAP = 3
#: The settings key of a frame started from an earlier frame's mask by a person's choice.
STARTED_FROM = "started_from_frame"
#: The settings key of the warp that carried the previous frame's mask into this one (None: not warped).
PROPAGATION = "propagation"


@dataclass(frozen=True, eq=False)
class Previous:
    """An earlier frame whose stored mask seeds this one.

    Attributes
    ----------
    index : int
        Its frame index.
    mask : (H, W) uint8 ndarray
        Its stored mask (0 = not free, 1 = free, 255 = ignore).
    image : (H, W, 3) uint8 ndarray or None
        Its rectified left image; None when a person chose to start from it
        (then neither the images' likeness nor the masks' overlap is checked).
    """

    index: int
    mask: np.ndarray
    image: np.ndarray | None

    @property
    def chosen(self) -> bool:
        return self.image is None


def seeded_proposal(
    image: np.ndarray,
    disparity: np.ndarray,
    results: Sequence,
    previous: Previous | None,
    strokes: Sequence,
    *,
    params: ProposalParams,
    propagation: PropagationParams | None,
    context: Callable[[ProposalParams], Any] | None = None,
    warp: Callable[[Previous, PropagationParams], Warp] | None = None,
) -> tuple[Proposal, ProposalParams]:
    """A frame's proposal seeded by `previous`, warped into it, and the settings it was made with.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8 ndarray
        The frame's rectified left image.
    disparity : (H, W) float32 ndarray, pixels; NaN = invalid
    results : sequence of freepath.DetectionResult
    previous : Previous or None
    strokes : sequence of freepath.proposal.Stroke
    params : ProposalParams, keyword-only
        The proposal's settings for a frame without a previous mask.
    propagation : PropagationParams or None, keyword-only
        The warp's settings; None = the previous mask as it is (the old way).
    context : callable, optional, keyword-only
        ``context(params)`` -> a ``freepath.proposal.prepare`` of this frame
        with those settings (benchmarks keep them; None = prepared in the call).
    warp : callable, optional, keyword-only
        ``warp(previous, propagation)`` -> the previous mask warped into this
        frame (:class:`Preparation` keeps them; None = warped in the call).

    Returns
    -------
    proposal : Proposal
    params : ProposalParams
        The settings it was made with (:func:`seed_params` when the warped
        mask seeded it, else `params` or a person's choice's).

    Notes
    -----
    A mask a person chose, or any mask with `propagation` None, seeds as it
    is, gated by the proposal's own tests. Otherwise it is warped
    (:func:`freepath.propagation.warp_mask`) and seeds only if the warped
    previous image passes the warp's similarity gate and the proposal's
    overlap test; if either refuses, the frame is proposed as one without a
    previous mask, with `params`. So ``proposal.used_previous`` tells which
    settings made it, and :meth:`Annotator.settings` can record them.
    """
    def run(settings: ProposalParams, prior, prior_image) -> Proposal:
        extra = {} if context is None else {"context": context(settings)}
        return propose(image, disparity, results, params=settings, previous=prior, previous_image=prior_image,
                       strokes=list(strokes), **extra)

    if previous is None or previous.chosen or propagation is None:
        settings = seed_params(params, previous, None)
        return run(settings, None if previous is None else previous.mask,
                   None if previous is None else previous.image), settings
    warped = (warp_mask(previous.mask, previous.image, image, params=propagation) if warp is None
              else warp(previous, propagation))
    if image_similarity(warped.image, image) >= propagation.min_similarity:
        settings = seed_params(params, previous, propagation)
        proposal = run(settings, warped.mask, warped.image)
        if proposal.used_previous:
            return proposal, settings
    return run(params, None, None), params


def seed_params(params: ProposalParams, previous: Previous | None,
                propagation: PropagationParams | None) -> ProposalParams:
    """The proposal's settings for a frame seeded by `previous` (warped when `propagation` is given).

    A person's choice of the previous mask is not second-guessed by the
    overlap test. A warped mask is gated by the warp's ``min_similarity``
    (its image is warped too), eroded by the warp's ``previous_erosion_px``,
    not the proposal's (sized for a mask the scene moved under), and refined
    by the warp's ``refiner`` (one that holds the warped seeds, so a
    person's correction stays corrected).
    """
    if previous is not None and previous.chosen:
        return dataclasses.replace(params, previous_min_overlap=0.0)
    if previous is not None and propagation is not None:
        refiner = params.refiner if propagation.refiner is None else propagation.refiner
        return dataclasses.replace(params, previous_erosion_px=propagation.previous_erosion_px, refiner=refiner,
                                   previous_min_similarity=propagation.min_similarity)
    return params


class Preparation:
    """What every proposal of one frame shares, whatever its strokes: computed once, kept for the next stroke.

    The proposal's :func:`freepath.proposal.prepare` context (superpixels, cues,
    seeds) per settings, and the previous mask warped into the frame
    (:func:`freepath.propagation.warp_mask`) per previous frame and mask. A
    recompute after a stroke then costs only the cut. The page keeps one per
    cached frame; a batch frame, proposed once or twice, keeps one too. Each
    store is bounded (the oldest entry out). Thread-safe: the page's prefetch
    thread and a request may share a frame.

    Parameters
    ----------
    products : FrameProducts
        The frame's rectified left image, disparity and detections.
    """

    _KEEP = 4  # settings or previous masks per frame: a page revisits at most a few

    def __init__(self, products: FrameProducts) -> None:
        self.products = products
        self._contexts: dict[ProposalParams, ProposalContext] = {}
        self._warps: dict[tuple, Warp] = {}
        self._lock = threading.Lock()

    def context(self, params: ProposalParams) -> ProposalContext:
        """The frame's prepared proposal with `params`."""
        return self._kept(self._contexts, params, lambda: prepare(
            self.products.left, self.products.disparity, self.products.results, params=params))

    def warp(self, previous: Previous, propagation: PropagationParams) -> Warp:
        """`previous`'s mask warped into this frame with `propagation`."""
        key = (previous.index, hashlib.blake2b(np.ascontiguousarray(previous.mask).data, digest_size=16).digest(),
               propagation)
        return self._kept(self._warps, key, lambda: warp_mask(previous.mask, previous.image, self.products.left,
                                                               params=propagation))

    def _kept(self, store: dict, key, compute: Callable[[], Any]) -> Any:
        with self._lock:
            found = store.get(key)
        if found is None:
            found = compute()  # outside the lock: two threads at worst compute the same thing twice
            with self._lock:
                while len(store) >= self._KEEP:
                    store.pop(next(iter(store)))
                store[key] = found
        return found


@dataclass(frozen=True)
class Annotator:
    """The fixed parts of annotating one session, for the batch and the page alike.

    `propagation` = None seeds a frame with the previous frame's mask as it
    is, not warped (the behaviour before propagation).
    """

    store: AnnotationStore
    pipeline: Pipeline
    methods: tuple[MethodSpec, ...]
    proposal: ProposalParams = ProposalParams()
    camera_height_m: float | None = None
    calibration: str | None = None
    propagation: PropagationParams | None = PropagationParams()

    def propose(self, products: FrameProducts, previous: Previous | None,
                strokes: Sequence[StrokeRecord], *, prepared: Preparation | None = None) -> Proposal:
        """The frame's mask from its products, the previous frame's mask (warped) and `strokes`.

        `prepared`, a :class:`Preparation` of the same `products`, keeps what
        the next stroke's recompute shares with this one; the mask is the same
        with or without it.
        """
        if prepared is None:
            prepared = Preparation(products)
        elif prepared.products is not products:
            raise ValueError("prepared: a Preparation of these products")
        return seeded_proposal(products.left, products.disparity, products.results, previous,
                               [s.to_stroke() for s in strokes], params=self.proposal,
                               propagation=self.propagation, context=prepared.context, warp=prepared.warp)[0]

    def warped(self, proposal: Proposal, previous: Previous | None) -> bool:
        """Whether `proposal` was seeded by `previous` warped (not a person's choice, propagation on)."""
        return (previous is not None and not previous.chosen and self.propagation is not None
                and proposal.used_previous)

    def params_for(self, proposal: Proposal, previous: Previous | None) -> ProposalParams:
        """The settings :meth:`propose` made `proposal` with."""
        if self.warped(proposal, previous):
            return seed_params(self.proposal, previous, self.propagation)
        return seed_params(self.proposal, previous if previous is not None and previous.chosen else None, None)

    def settings(self, proposal: Proposal, previous: Previous | None) -> dict[str, Any]:
        """Every setting the mask depends on, JSON-compatible, so that it can be rebuilt."""
        pipeline = self.pipeline
        return {
            "proposal": jsonable(self.params_for(proposal, previous)),
            "stereo": jsonable(pipeline.stereo),
            "detectors": {s.base: jsonable(pipeline.params.for_method(s.base)) for s in self.methods},
            "camera_height_m": self.camera_height_m,
            "calibration": self.calibration,
            "previous_frame": previous.index if previous is not None and proposal.used_previous else None,
            STARTED_FROM: previous.index if previous is not None and previous.chosen else None,
            PROPAGATION: jsonable(self.propagation) if self.warped(proposal, previous) else None,
        }

    def write(self, index: int, products_time_ns: int, source_name: str | None, proposal: Proposal,
              previous: Previous | None, strokes: Sequence[StrokeRecord], *, status: FrameStatus | None = None,
              expected_version: int | None, force: bool = False) -> FrameRecord:
        """Store `proposal` as frame `index`'s mask (edited with strokes, else proposed, unless `status`)."""
        if status is None:
            status = FrameStatus.EDITED if strokes else FrameStatus.PROPOSED
        return self.store.write(
            index, proposal.mask, status=status, capture_time_ns=products_time_ns, source_name=source_name,
            methods=[m.label for m in self.methods], params=self.settings(proposal, previous),
            strokes=[s.to_json() for s in strokes], force=force, expected_version=expected_version,
        )

    def previous_for(self, index: int, record: FrameRecord | None, *, annotated: Callable[[int], bool],
                     left_image: Callable[[int], np.ndarray | None]) -> Previous | None:
        """The earlier frame whose mask seeds frame `index`.

        A frame a person started from an earlier frame's mask keeps that
        frame (if it still has a mask); otherwise the nearest earlier
        annotated frame at most PREVIOUS_MAX_GAP back whose rectified left
        image `left_image` can give.
        """
        chosen = started_from(record)
        if chosen is not None and annotated(chosen):
            return Previous(chosen, self.store.read_mask(chosen), None)
        for earlier in range(index - 1, max(-1, index - PREVIOUS_MAX_GAP - 1), -1):
            if annotated(earlier):
                image = left_image(earlier)
                if image is not None:
                    return Previous(earlier, self.store.read_mask(earlier), image)
        return None

    def chosen_previous(self, index: int) -> Previous | None:
        """For "start from the previous frame's mask": the nearest earlier frame with a stored mask."""
        earlier = [r.index for r in self.store.frames() if r.index < index]
        if not earlier:
            return None
        return Previous(max(earlier), self.store.read_mask(max(earlier)), None)


def started_from(record: FrameRecord | None) -> int | None:
    """The earlier frame a person chose to start `record`'s mask from, or None."""
    if record is None:
        return None
    value = record.params.get(STARTED_FROM)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def stored_strokes(record: FrameRecord | None) -> list[StrokeRecord]:
    """A record's strokes, checked as a strokes file is."""
    if record is None or not record.strokes:
        return []
    return parse_strokes(list(record.strokes), where=f"the stored strokes of frame {record.index}")


def rebuild_conflict(record: FrameRecord | None) -> str | None:
    """Why strokes may not rebuild `record`'s mask without force (a mask made elsewhere), or None."""
    return write_conflict(record, status=FrameStatus.EDITED, kind=MaskKind.STROKES, mask_sha256="")


def jsonable(value: object) -> Any:
    """A settings object as JSON-compatible data: dataclasses as dicts, enums as values, NaN as None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.integer, np.floating)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value

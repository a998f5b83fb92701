"""How annotate makes a frame's mask and writes it: one home for the batch runs and the labelling page.

A frame's mask is :func:`freepath.proposal.propose` on the pipeline's
products, seeded by

* the detectors' agreement;
* the previous frame's stored mask: the nearest earlier annotated frame at
  most :data:`PREVIOUS_MAX_GAP` frames back, if its image looks like this
  one's, or, when a person chose "start from the previous frame's mask", the
  mask of the frame they started from, whatever its image;
* the frame's strokes, in the order drawn.

Everything the mask depends on goes into the record's settings
(:meth:`Annotator.settings`), so that the same inputs give the same mask
whether the batch or the page computes it.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from freepath.proposal import Proposal, ProposalParams, propose

from workbench.pipeline import FrameProducts, MethodSpec, Pipeline
from workbench.store.annotations import AnnotationStore, FrameRecord, FrameStatus, MaskKind, write_conflict
from workbench.store.strokes import StrokeRecord, parse_strokes

#: The previous frame's mask seeds a frame only when it is at most this many frames back.
PREVIOUS_MAX_GAP = 3
#: The settings key of a frame started from an earlier frame's mask by a person's choice.
STARTED_FROM = "started_from_frame"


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


@dataclass(frozen=True)
class Annotator:
    """The fixed parts of annotating one session, for the batch and the page alike."""

    store: AnnotationStore
    pipeline: Pipeline
    methods: tuple[MethodSpec, ...]
    proposal: ProposalParams = ProposalParams()
    camera_height_m: float | None = None
    calibration: str | None = None

    def propose(self, products: FrameProducts, previous: Previous | None,
                strokes: Sequence[StrokeRecord]) -> Proposal:
        """The frame's mask from its products, the previous frame's mask and `strokes`."""
        params = self.params_for(previous)
        prior, prior_image = (None, None) if previous is None else (previous.mask, previous.image)
        return propose(products.left, products.disparity, products.results, params=params,
                       previous=prior, previous_image=prior_image, strokes=[s.to_stroke() for s in strokes])

    def params_for(self, previous: Previous | None) -> ProposalParams:
        # a person's choice of the previous mask is not second-guessed by the overlap test
        if previous is not None and previous.chosen:
            return dataclasses.replace(self.proposal, previous_min_overlap=0.0)
        return self.proposal

    def settings(self, proposal: Proposal, previous: Previous | None) -> dict[str, Any]:
        """Every setting the mask depends on, JSON-compatible, so that it can be rebuilt."""
        pipeline = self.pipeline
        return {
            "proposal": jsonable(self.params_for(previous)),
            "stereo": jsonable(pipeline.stereo),
            "detectors": {s.base: jsonable(pipeline.params.for_method(s.base)) for s in self.methods},
            "camera_height_m": self.camera_height_m,
            "calibration": self.calibration,
            "previous_frame": previous.index if previous is not None and proposal.used_previous else None,
            STARTED_FROM: previous.index if previous is not None and previous.chosen else None,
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

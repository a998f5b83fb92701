"""The per-frame pipeline as a library: rectification, grey images, disparity, denoising and the detectors.

Every command that runs detectors (detect, annotate, compare, tune, exchange's images) goes through
:class:`Pipeline`; its :class:`FrameProducts` keep each stage's output, so nothing is recomputed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

import freepath
from freepath.rig import RigParams
from freepath.stereo import RectificationMaps, StereoParams, rectify
from freepath.tracking import Tracker
from workbench.errors import WorkbenchError
from workbench.store.session import StereoFrame

# The stages :meth:`Pipeline.process` times, besides each detector (timed under its own name).
STAGE_RECTIFY = "rectify"  # rectification and grey conversion
STAGE_DISPARITY = "disparity"
STAGE_DENOISE = "denoise"
STAGES = (STAGE_RECTIFY, STAGE_DISPARITY, STAGE_DENOISE)


class EmptySessionError(WorkbenchError):
    """The session has no frames to process."""

    exit_code = 3


#: ``NAME:denoise`` in ``--methods``: detector NAME on the denoised disparity.
DENOISE_SUFFIX = "denoise"


@dataclass(frozen=True)
class MethodSpec:
    """One method a run asks for: a registered detector, on the raw or on the denoised disparity.

    Attributes
    ----------
    label : str
        As given and reported: ``fuzzy`` or ``fuzzy:denoise``; the key of its
        timing, its carried state and its results.
    base : str
        The registered detector name.
    denoise : bool
        Run it on the denoised disparity (pixels the fuzzy paper's denoising
        removes are NaN), as in the fuzzy paper's Table 1.
    """

    label: str
    base: str
    denoise: bool = False

    @classmethod
    def of(cls, method: str | MethodSpec) -> MethodSpec:
        """A spec as it is, a plain detector name as the detector on the raw disparity."""
        return method if isinstance(method, MethodSpec) else cls(label=method, base=method)


def denoised_disparity(disparity: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """`disparity` with the pixels the denoising removes (not `kept`) set to NaN."""
    return np.where(kept, disparity, np.float32(np.nan))


@dataclass(frozen=True)
class Pipeline:
    """Everything fixed for a run: rectification maps and each stage's settings.

    Attributes
    ----------
    maps : RectificationMaps
        Computed once from the calibration.
    stereo : StereoParams
    methods : tuple of MethodSpec
        The methods, run in this order, each on the disparity its spec asks
        for (a plain detector name is taken as that detector on the raw
        disparity: :meth:`MethodSpec.of`).
    params : RigParams
    """

    maps: RectificationMaps
    stereo: StereoParams
    methods: tuple[MethodSpec, ...]
    params: RigParams

    def __post_init__(self) -> None:
        object.__setattr__(self, "methods", tuple(MethodSpec.of(m) for m in self.methods))

    def process(self, frame: StereoFrame, *, tracker: Tracker | None = None) -> FrameProducts:
        """Run every stage on one decoded pair, timing each (ms).

        With a `tracker`, what carries over from the previous frame (the
        ransac plane track, the smoothed certainties) is used and updated.
        """
        timings: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[stage] = (now - clock) * 1e3
            clock = now

        left, right = rectify(self.maps, frame.left, frame.right)
        left_grey, right_grey = grey_image(left), grey_image(right)
        lap(STAGE_RECTIFY)
        disparity = freepath.compute_disparity(left_grey, right_grey, params=self.stereo)
        lap(STAGE_DISPARITY)
        kept = freepath.denoise_mask(disparity, params=self.params.denoise)
        # the denoised map once, for every spec that asks for it
        denoised = denoised_disparity(disparity, kept) if any(s.denoise for s in self.methods) else None
        lap(STAGE_DENOISE)
        if tracker is not None:
            tracker.start_frame(frame.index)
        results = []
        for spec in self.methods:
            detected_on = denoised if spec.denoise else disparity
            results.append(
                run_detector(spec.base, detected_on, params=self.params, image=left_grey, tracker=tracker, label=spec.label)
            )
            lap(spec.label)
        return FrameProducts(
            left=left, right=right, disparity=disparity, kept=kept, results=tuple(results), timings_ms=timings,
            labels=tuple(s.label for s in self.methods),
        )


def run_detector(
    name: str,
    disparity: np.ndarray,
    *,
    params: RigParams,
    image: np.ndarray | None,
    tracker: Tracker | None = None,
    label: str | None = None,
) -> freepath.DetectionResult:
    """Detector `name` on one disparity map, with what `tracker` carries between frames.

    Parameters
    ----------
    name : str
        A registered detector.
    disparity : (H, W) float32 ndarray, px; NaN = invalid
    params : RigParams
        The settings (``params.for_method(name)``).
    image : (H, W) uint8 ndarray or None
        The rectified left grey image.
    tracker : Tracker, optional
        None = the registry's stateless call.
    label : str, optional
        Key of the carried state (default `name`): compare runs a detector on
        the raw and the denoised disparity, each with its own track.
    """
    settings = params.for_method(name)
    if tracker is None:
        return freepath.detect(name, disparity, params=settings, image=image)
    return tracker.detect(label or name, name, disparity, params=settings, image=image)


@dataclass(frozen=True, eq=False)
class FrameProducts:
    """What the pipeline made of one frame (see :meth:`Pipeline.process`)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    kept: np.ndarray
    results: tuple[freepath.DetectionResult, ...]  # in the order of the pipeline's methods
    timings_ms: dict[str, float]  # by stage and by method label
    labels: tuple[str, ...] = ()  # each result's method label (``fuzzy``, ``fuzzy:denoise``)


def grey_image(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image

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


@dataclass(frozen=True)
class Pipeline:
    """Everything fixed for a run: rectification maps and each stage's settings.

    Attributes
    ----------
    maps : RectificationMaps
        Computed once from the calibration.
    stereo : StereoParams
    methods : tuple of str
        Registered detector names, run in this order.
    params : RigParams
    apply_denoise : bool
        Give the detectors the denoised disparity (the mask is computed either way).
    """

    maps: RectificationMaps
    stereo: StereoParams
    methods: tuple[str, ...]
    params: RigParams
    apply_denoise: bool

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
        detected_on = np.where(kept, disparity, np.float32(np.nan)) if self.apply_denoise else disparity
        lap(STAGE_DENOISE)
        if tracker is not None:
            tracker.start_frame(frame.index)
        results = []
        for name in self.methods:
            results.append(run_detector(name, detected_on, params=self.params, image=left_grey, tracker=tracker))
            lap(name)
        return FrameProducts(
            left=left, right=right, disparity=disparity, kept=kept, results=tuple(results), timings_ms=timings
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
    results: tuple[freepath.DetectionResult, ...]
    timings_ms: dict[str, float]


def grey_image(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image

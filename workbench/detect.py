"""``workbench detect``: the pipeline over a session, every stage logged to one Rerun recording (.rrd).

Per frame: rectification with the calibration (maps computed once), grey
conversion, disparity, the denoising mask (applied with ``--denoise``,
logged either way), then each detector. Each stage is timed. The frames
are streamed: read, processed, logged and dropped one at a time.
"""

from __future__ import annotations

import dataclasses
import re
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import typer

import freepath
from freepath.curb import CurbParams
from freepath.denoise import DenoiseParams
from freepath.errors import FreepathWarning
from freepath.fuzzy import FuzzyParams
from freepath.linear import LinearParams
from freepath.ransac import PlaneState, RansacParams, RansacResult, detect_ransac
from freepath.temporal import TemporalParams, TemporalState, plane_change_px, smooth_certainty
from freepath.stereo import Matcher, RectificationMaps, StereoCalibration, StereoParams, rectification_maps, rectify
from freepath.units import PaperUnits
from freepath.vdisparity import VDisparityParams

from . import entities as ent
from .calibration_file import CalibrationMismatchError, read_calibration
from .errors import UsageError, WorkbenchError
from .options import (
    CAMERA_HEIGHT_OPTION,
    MATCHER_OPTION,
    NUM_DISPARITIES_OPTION,
    PARAMS_OPTION,
    TEMPORAL_OPTION,
    TRACKING_OPTION,
    check_camera_height,
    parse_methods,
    temporal_params,
)
from .progress import progress_bar
from .params_file import load_params
from .rerun_log import DetectLog, check_recording_path, recording_file
from .session import SessionReader, StereoFrame

DEFAULT_METHODS = "fuzzy,linear,vdisparity"


class NoCalibrationError(WorkbenchError):
    """The session has no calibration and none was given."""

    exit_code = 3


class EmptySessionError(WorkbenchError):
    """The session has no frames to process."""

    exit_code = 3


# --------------------------------------------------------------------------
# Detector settings for a rig (shared with ``workbench demo``)
# --------------------------------------------------------------------------


#: The settings class of each built-in detector that :class:`RigParams` sets for a rig.
METHOD_SETTINGS: dict[str, type] = {
    "fuzzy": FuzzyParams, "linear": LinearParams, "vdisparity": VDisparityParams,
    "ransac": RansacParams, "curb": CurbParams,
}


@dataclass(frozen=True)
class RigParams:
    """Settings of the denoising and the built-in detectors for one rig and matcher range.

    Attributes
    ----------
    units : PaperUnits
        The papers' grey levels on the matcher's disparity range.
    denoise : DenoiseParams
    fuzzy : FuzzyParams
    linear : LinearParams
    vdisparity : VDisparityParams
        With the obstacle/ground split of the rig's expected ground slope.
    ransac : RansacParams
        The paper's obstacle (10 cm at 5 m) in the rig's pixels
        (:meth:`RansacParams.for_rig`).
    curb : CurbParams
        Near-camera test at 5 m for the rig (:meth:`CurbParams.for_rig`), its
        ground plane fitted with the default RANSAC settings under the rig's
        orientation prior (`min_row_gradient_px` of `ransac`).
    """

    units: PaperUnits
    denoise: DenoiseParams
    fuzzy: FuzzyParams
    linear: LinearParams
    vdisparity: VDisparityParams
    ransac: RansacParams
    curb: CurbParams

    def for_method(self, name: str) -> object | None:
        """The settings of detector `name`; None (its defaults) for a detector this does not know."""
        return self.methods().get(name)

    def methods(self) -> dict[str, object]:
        """Each built-in detector's settings by registered name."""
        return {name: getattr(self, name) for name in METHOD_SETTINGS}

    def replaced(self, settings: dict[str, object]) -> RigParams:
        """A copy with the settings of the detectors named in `settings` replaced (e.g. from a params file)."""
        unknown = sorted(set(settings) - set(self.methods()))
        if unknown:
            raise ValueError(f"RigParams has no settings for {unknown}")
        return dataclasses.replace(self, **settings)


def rig_params(
    *, focal_px: float, baseline_m: float, height_m: float, num_disparities: int, pitch_rad: float = 0.0
) -> RigParams:
    """Each stage's settings for a rig: paper units on the matcher's range, the detectors set for the rig.

    Parameters
    ----------
    focal_px : float
        Focal length of the rectified cameras, px, > 0
        (``StereoCalibration.focal_px``).
    baseline_m : float
        Stereo baseline, metres, > 0.
    height_m : float
        Height of the cameras above the ground, metres, > 0.
    num_disparities : int
        The matcher's disparity range, px: the papers' 255 grey levels.
    pitch_rad : float
        Downward tilt of the cameras, radians.

    Raises
    ------
    InvalidParameterError
        A value the settings refuse (e.g. a height <= 0).
    """
    units = PaperUnits(max_disparity_px=float(num_disparities))
    ransac = RansacParams.for_rig(focal_px=focal_px, baseline_m=baseline_m, height_m=height_m)
    return RigParams(
        units=units,
        denoise=DenoiseParams(units=units),
        fuzzy=FuzzyParams(units=units),
        linear=LinearParams(units=units),
        vdisparity=VDisparityParams.for_rig(
            baseline_m=baseline_m, height_m=height_m, pitch_rad=pitch_rad, max_disparity_px=float(num_disparities)
        ),
        ransac=ransac,
        # the curb's robust plane keeps its 1 px tolerance; only the orientation prior follows the rig
        curb=CurbParams.for_rig(
            focal_px=focal_px, baseline_m=baseline_m, units=units,
            plane=RansacParams(min_row_gradient_px=ransac.min_row_gradient_px),
        ),
    )


def calibration_rig_params(calib: StereoCalibration, *, height_m: float, num_disparities: int) -> RigParams:
    """:func:`rig_params` for a calibrated rig: its rectified focal length and baseline."""
    return rig_params(
        focal_px=calib.focal_px, baseline_m=calib.baseline_m, height_m=height_m, num_disparities=num_disparities
    )


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


def detect(
    session: Path = typer.Argument(..., help="Session to process (.mcap), e.g. recordings/walk.mcap."),
    output: Path = typer.Option(..., "-o", "--output", help="Rerun recording to write, e.g. recordings/walk.rrd."),
    methods: str = typer.Option(DEFAULT_METHODS, "--methods", help="Detectors, comma-separated."),
    frames: str | None = typer.Option(
        None, "--frames", help="Frame indices START:STOP, STOP excluded, either optional, negative from the end."
    ),
    denoise: bool = typer.Option(
        False, "--denoise/--no-denoise", help="Give the detectors the denoised disparity (its mask is logged anyway)."
    ),
    matcher: Matcher = MATCHER_OPTION,
    calibration: Path | None = typer.Option(
        None, "--calibration", help="Stereo calibration file (OpenCV YAML); default: the session's own."
    ),
    num_disparities: int = NUM_DISPARITIES_OPTION,
    camera_height_m: float = CAMERA_HEIGHT_OPTION,
    tracking: bool = TRACKING_OPTION,
    temporal: float | None = TEMPORAL_OPTION,
    params_path: Path | None = PARAMS_OPTION,
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
) -> None:
    """Run the detectors over a session and log every stage to one Rerun recording (.rrd).

    The recording holds the rectified pair, the disparity, the denoising
    mask, each detector's certainty, free-path mask and fits, and the time of
    every stage, on the timelines `frame` and `capture_time`, with a default
    layout. Open it with `rerun OUTPUT.rrd`. See docs/rerun.md.

    ransac tracks its ground plane across consecutive frames (--no-tracking:
    a fresh fit per frame); --temporal ALPHA smooths every detector's
    certainty over the frames; --params FILE overrides detector settings
    (docs/tune.md).
    """
    names = parse_methods(methods)
    check_camera_height(camera_height_m)
    smoothing = temporal_params(temporal)
    stereo = StereoParams(matcher=matcher, num_disparities=num_disparities)
    selection = parse_frame_range(frames) if frames is not None else None
    reader = SessionReader(session)
    calib = session_calibration(reader, calibration)
    params = load_params(params_path, calibration_rig_params(calib, height_m=camera_height_m, num_disparities=num_disparities))
    start, stop, total = _frame_selection(reader, selection, text=frames)
    # the inputs checked first (cheap), then the output, before any frame is processed
    output = check_recording_path(output, overwrite=overwrite, inputs=(session, calibration, params_path))
    pipeline = Pipeline(
        maps=rectification_maps(calib), stereo=stereo, methods=names, params=params, apply_denoise=denoise
    )
    began = time.perf_counter()
    with recording_file(output, overwrite=overwrite, name=Path(session).stem) as rec:
        log = DetectLog(rec, methods=names, calibration=calib, num_disparities=num_disparities)
        tracker = Tracker(tracking=tracking, temporal=smoothing)
        tally = _run(reader.frames(start=start, stop=stop), pipeline, log, total=total, tracker=tracker)
    _summary(output, tally, names, time.perf_counter() - began)


def session_calibration(reader: SessionReader, path: Path | None) -> StereoCalibration:
    """The calibration file given, else the session's; it must be for the session's image size."""
    if path is not None:
        calib, source = read_calibration(path).calibration, str(path)
    elif reader.calibration is not None:
        calib, source = reader.calibration, f"the calibration of {reader.path}"
    elif reader.calibration_damaged:
        raise NoCalibrationError(
            f"the calibration attachment of {reader.path} is damaged (its CRC does not match), so it is not used; "
            "pass the rig's calibration with --calibration FILE (an OpenCV YAML file, e.g. from `workbench calibrate`)"
        )
    else:
        raise NoCalibrationError(
            f"{reader.path} has no stereo calibration; pass one with --calibration FILE "
            "(an OpenCV YAML file, e.g. from `workbench calibrate`)"
        )
    if reader.info is not None and calib.image_shape != reader.info.image_shape:
        (rows, cols), (s_rows, s_cols) = calib.image_shape, reader.info.image_shape
        raise CalibrationMismatchError(f"{source} is for {cols}x{rows} images; the session's are {s_cols}x{s_rows}")
    return calib


_RANGE = re.compile(r"\s*(-?\d+)?\s*:\s*(-?\d+)?\s*")


def parse_frame_range(text: str, *, option: str = "--frames") -> tuple[int | None, int | None]:
    """``"START:STOP"`` (either part may be empty) to ``(start, stop)``, None where left out."""
    match = _RANGE.fullmatch(text)
    if match is None:
        raise UsageError(option, "START:STOP frame indices, e.g. 0:100, 50: or :-10", text)
    return tuple(None if part is None else int(part) for part in match.groups())


def _frame_selection(
    reader: SessionReader, selection: tuple[int | None, int | None] | None, *, text: str | None
) -> tuple[int, int | None, int]:
    """``(start, stop, number of frames)`` of the frames to process (stop None = to the end).

    `selection` is :func:`parse_frame_range`'s of `text`, or None for every frame.
    """
    if selection is None:
        total = reader.frame_count
        if total == 0:
            raise EmptySessionError(f"{reader.path} has no frames")
        return 0, None, total
    start, stop = selection
    indices = np.array([frame.index for frame in reader.frames(decode=False)], dtype=np.int64)
    if indices.size == 0:
        raise EmptySessionError(f"{reader.path} has no frames")
    end = int(indices[-1]) + 1
    first = 0 if start is None else (start + end if start < 0 else start)
    last = end if stop is None else (stop + end if stop < 0 else stop)
    count = int(np.count_nonzero((indices >= first) & (indices < last)))
    if not (0 <= first < last <= end) or count == 0:
        raise UsageError(
            "--frames",
            f"START:STOP within the session's frames {int(indices[0])}:{end} "
            f"({indices.size} frames, indices {int(indices[0])} to {end - 1})",
            text,
        )
    return first, last, count


# --------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------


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
        lap(ent.STAGE_RECTIFY)
        disparity = freepath.compute_disparity(left_grey, right_grey, params=self.stereo)
        lap(ent.STAGE_DISPARITY)
        kept = freepath.denoise_mask(disparity, params=self.params.denoise)
        detected_on = np.where(kept, disparity, np.float32(np.nan)) if self.apply_denoise else disparity
        lap(ent.STAGE_DENOISE)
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


class Tracker:
    """What one run carries from a frame to the next: the ransac plane track and the smoothed certainties.

    The registry is stateless; a run keeps one Tracker, calls
    :meth:`start_frame` with each frame's index, in order, and runs the
    detectors through :meth:`detect`. Everything is dropped when a frame
    does not follow the previous one (a gap, a new chunk of frames).

    Parameters
    ----------
    tracking : bool
        Pass each ransac frame's Kalman state to the next (Se & Brady's
        dynamic recalibration); False = a fresh fit every frame.
    temporal : TemporalParams or None
        Smooth every detector's certainty along the frames
        (:func:`freepath.temporal.smooth_certainty`); None = not.
    """

    def __init__(self, *, tracking: bool = True, temporal: TemporalParams | None = None) -> None:
        self.tracking = tracking
        self.temporal = temporal
        self._last_index: int | None = None
        self._planes: dict[str, PlaneState | None] = {}
        self._smoothed: dict[str, TemporalState] = {}
        self._plane_seen: dict[str, tuple[float, float, float]] = {}
        #: Restarts of each track (ransac plane or certainty filter) so far, by label: for the summary.
        self.resets: Counter = Counter()

    def start_frame(self, index: int) -> None:
        """Announce frame `index`; a frame that is not the previous one's successor drops the carried state."""
        if self._last_index is not None and index != self._last_index + 1:
            self.reset()
        self._last_index = index

    def reset(self) -> None:
        """Drop everything carried (the next frame starts new tracks)."""
        self._planes.clear()
        self._smoothed.clear()
        self._plane_seen.clear()

    def plane_state(self, label: str = "ransac") -> PlaneState | None:
        """The ransac track after the last frame, or None."""
        return self._planes.get(label)

    def detect(
        self, label: str, name: str, disparity: np.ndarray, *, params: object, image: np.ndarray | None
    ) -> freepath.DetectionResult:
        """Run detector `name` under `label`'s carried state, and update it."""
        if name == "ransac" and self.tracking:
            settings = params if params is not None else RansacParams()
            result = detect_ransac(disparity, params=settings, state=self._planes.get(label), image=image)
            self._planes[label] = result.state
        else:
            result = freepath.detect(name, disparity, params=params, image=image)
        if self.temporal is None:
            return result
        return self._smooth(label, result)

    def _smooth(self, label: str, result: freepath.DetectionResult) -> freepath.DetectionResult:
        """The result with its certainty filtered over the frames and the decision taken on it."""
        plane = _result_plane(result)
        reset = False
        if plane is not None:
            previous = self._plane_seen.get(label)
            jump = previous is not None and plane_change_px(previous, plane, shape=result.certainty.shape) > (
                self.temporal.reset_plane_px
            )
            reset = jump or not all(np.isfinite(plane))
            self._plane_seen[label] = plane
        before = self._smoothed.get(label)
        smoothed, state = smooth_certainty(result.certainty, state=before, params=self.temporal, reset=reset)
        if state.frames == 1:
            self.resets[label] += 1
        self._smoothed[label] = state
        free = (smoothed >= np.float32(self.temporal.free_threshold)) & result.roi
        return dataclasses.replace(result, certainty=smoothed, free=free)


def _result_plane(result: freepath.DetectionResult) -> tuple[float, float, float] | None:
    """The ground plane a detector fitted (ransac: the tracked one; curb: its fit), else None."""
    if isinstance(result, RansacResult):
        return tuple(float(v) for v in result.plane)
    plane = getattr(result, "plane", None)
    inner = getattr(plane, "plane", None)  # the curb's PlaneFit
    return None if inner is None else tuple(float(v) for v in inner)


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


@dataclass(frozen=True)
class _Tally:
    frames: int
    first: int | None
    last: int | None
    warned: Counter


def _run(
    frames: Iterator[StereoFrame], pipeline: Pipeline, log: DetectLog, *, total: int, tracker: Tracker | None = None
) -> _Tally:
    """Process and log each frame as it is read; only `tracker` carries anything to the next frame."""
    count, first, last, warned = 0, None, None, Counter()
    with progress_bar("detecting", total) as (progress, task):
        clock = time.perf_counter()
        for frame in frames:
            read_ms = (time.perf_counter() - clock) * 1e3
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", FreepathWarning)
                products = pipeline.process(frame, tracker=tracker)
            # the stage that warned, from the message's "stage: ..." prefix
            warned.update(str(w.message).split(":")[0] for w in caught if issubclass(w.category, FreepathWarning))
            logged = time.perf_counter()
            _log_frame(log, frame, products, pipeline)
            log_ms = (time.perf_counter() - logged) * 1e3
            log.log_timings({ent.STAGE_READ: read_ms, **products.timings_ms, ent.STAGE_LOG: log_ms})
            count, first, last = count + 1, frame.index if first is None else first, frame.index
            progress.advance(task)
            clock = time.perf_counter()
    return _Tally(count, first, last, warned)


def _log_frame(log: DetectLog, frame: StereoFrame, products: FrameProducts, pipeline: Pipeline) -> None:
    log.set_frame(frame.index, capture_time_ns=frame.left_time_ns)
    log.log_stereo(products.left, products.right)
    log.log_disparity(products.disparity)
    log.log_denoise(products.kept)
    for result in products.results:
        log.log_detection(result, params=pipeline.params.for_method(result.method))


def _summary(output: Path, tally: _Tally, names: tuple[str, ...], seconds: float) -> None:
    rate = tally.frames / seconds if seconds > 0 else float("inf")
    typer.echo(
        f"wrote {output}: {tally.frames} frame(s) ({tally.first} to {tally.last}) with {', '.join(names)}, "
        f"{seconds:.1f} s ({rate:.2f} frames/s); open it with `rerun {output}`"
    )
    for stage, n in sorted(tally.warned.items()):
        typer.echo(f"note: {stage} found nothing usable in {n} frame(s) (see its warnings in docs/methods/)")

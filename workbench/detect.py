"""``workbench detect``: the pipeline over a session, every stage logged to one Rerun recording (.rrd).

Per frame: rectification with the calibration (maps computed once), grey
conversion, disparity, the denoising mask (applied with ``--denoise``,
logged either way), then each detector. Each stage is timed. The frames
are streamed: read, processed, logged and dropped one at a time.
"""

from __future__ import annotations

import contextlib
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
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

import freepath
from freepath.denoise import DenoiseParams
from freepath.errors import FreepathWarning
from freepath.fuzzy import FuzzyParams
from freepath.linear import LinearParams
from freepath.stereo import Matcher, RectificationMaps, StereoCalibration, StereoParams, rectification_maps, rectify
from freepath.units import PaperUnits
from freepath.vdisparity import VDisparityParams

from . import entities as ent
from .calibration_file import CalibrationMismatchError, read_calibration
from .errors import UsageError, WorkbenchError
from .options import CAMERA_HEIGHT_OPTION, MATCHER_OPTION, NUM_DISPARITIES_OPTION, check_camera_height, parse_methods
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
    """

    units: PaperUnits
    denoise: DenoiseParams
    fuzzy: FuzzyParams
    linear: LinearParams
    vdisparity: VDisparityParams

    def for_method(self, name: str) -> object | None:
        """The settings of detector `name`; None (its defaults) for a detector this does not know."""
        return {"fuzzy": self.fuzzy, "linear": self.linear, "vdisparity": self.vdisparity}.get(name)


def rig_params(*, baseline_m: float, height_m: float, num_disparities: int, pitch_rad: float = 0.0) -> RigParams:
    """Each stage's settings for a rig: paper units on the matcher's range, v-disparity split for the rig.

    Parameters
    ----------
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
    return RigParams(
        units=units,
        denoise=DenoiseParams(units=units),
        fuzzy=FuzzyParams(units=units),
        linear=LinearParams(units=units),
        vdisparity=VDisparityParams.for_rig(
            baseline_m=baseline_m, height_m=height_m, pitch_rad=pitch_rad, max_disparity_px=float(num_disparities)
        ),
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
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
) -> None:
    """Run the detectors over a session and log every stage to one Rerun recording (.rrd).

    The recording holds the rectified pair, the disparity, the denoising
    mask, each detector's certainty, free-path mask and fits, and the time of
    every stage, on the timelines `frame` and `capture_time`, with a default
    layout. Open it with `rerun OUTPUT.rrd`. See docs/rerun.md.
    """
    names = parse_methods(methods)
    check_camera_height(camera_height_m)
    stereo = StereoParams(matcher=matcher, num_disparities=num_disparities)
    selection = parse_frame_range(frames) if frames is not None else None
    output = check_recording_path(output, overwrite=overwrite)
    reader = SessionReader(session)
    calib = session_calibration(reader, calibration)
    params = rig_params(baseline_m=calib.baseline_m, height_m=camera_height_m, num_disparities=num_disparities)
    start, stop, total = _frame_selection(reader, selection, text=frames)
    pipeline = Pipeline(
        maps=rectification_maps(calib), stereo=stereo, methods=names, params=params, apply_denoise=denoise
    )
    began = time.perf_counter()
    with recording_file(output, overwrite=overwrite, name=Path(session).stem) as rec:
        log = DetectLog(rec, methods=names, calibration=calib, num_disparities=num_disparities)
        tally = _run(reader.frames(start=start, stop=stop), pipeline, log, total=total)
    _summary(output, tally, names, time.perf_counter() - began)


def session_calibration(reader: SessionReader, path: Path | None) -> StereoCalibration:
    """The calibration file given, else the session's; it must be for the session's image size."""
    if path is not None:
        calib, source = read_calibration(path).calibration, str(path)
    elif reader.calibration is not None:
        calib, source = reader.calibration, f"the calibration of {reader.path}"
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

    def process(self, frame: StereoFrame) -> FrameProducts:
        """Run every stage on one decoded pair, timing each (ms)."""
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
        results = []
        for name in self.methods:
            results.append(freepath.detect(name, detected_on, params=self.params.for_method(name), image=left_grey))
            lap(name)
        return FrameProducts(
            left=left, right=right, disparity=disparity, kept=kept, results=tuple(results), timings_ms=timings
        )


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


def _run(frames: Iterator[StereoFrame], pipeline: Pipeline, log: DetectLog, *, total: int) -> _Tally:
    """Process and log each frame as it is read; nothing is kept from one frame to the next."""
    count, first, last, warned = 0, None, None, Counter()
    with _progress(total) as (progress, task):
        clock = time.perf_counter()
        for frame in frames:
            read_ms = (time.perf_counter() - clock) * 1e3
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", FreepathWarning)
                products = pipeline.process(frame)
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


@contextlib.contextmanager
def _progress(total: int) -> Iterator[tuple[Progress, TaskID]]:
    """A rich progress bar on stderr, silent when stderr is not a terminal."""
    console = Console(stderr=True)
    columns = (TextColumn("detecting"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not console.is_terminal, transient=True) as progress:
        yield progress, progress.add_task("frames", total=total)


def _summary(output: Path, tally: _Tally, names: tuple[str, ...], seconds: float) -> None:
    rate = tally.frames / seconds if seconds > 0 else float("inf")
    typer.echo(
        f"wrote {output}: {tally.frames} frame(s) ({tally.first} to {tally.last}) with {', '.join(names)}, "
        f"{seconds:.1f} s ({rate:.2f} frames/s); open it with `rerun {output}`"
    )
    for stage, n in sorted(tally.warned.items()):
        typer.echo(f"note: {stage} found nothing usable in {n} frame(s) (see its warnings in docs/methods/)")

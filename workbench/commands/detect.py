"""``workbench detect``: the pipeline over a session, every stage logged to one Rerun recording (.rrd).

Per frame: rectification with the calibration (maps computed once), grey
conversion, disparity, the denoising mask (applied with ``--denoise``,
logged either way), then each detector. Each stage is timed. The frames
are streamed: read, processed, logged and dropped one at a time.
"""

from __future__ import annotations

import re
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer

from freepath.errors import FreepathWarning
from freepath.stereo import Matcher, StereoParams, rectification_maps

from workbench.errors import UsageError
from workbench.commands._options import CAMERA_HEIGHT_OPTION, MATCHER_OPTION, NUM_DISPARITIES_OPTION, PARAMS_OPTION, TEMPORAL_OPTION, TRACKING_OPTION, check_camera_height, parse_methods, temporal_params
from workbench.commands._progress import progress_bar
from freepath.rig import calibration_rig_params
from freepath.tracking import Tracker
from workbench.pipeline import STAGES as PIPELINE_STAGES
from workbench.pipeline import EmptySessionError, FrameProducts, Pipeline
from workbench.store.session import session_calibration
from workbench.store.params_file import load_params
from workbench.viz.rerun_log import DetectLog, check_recording_path, recording_file
from workbench.store.session import SessionReader, StereoFrame

DEFAULT_METHODS = "fuzzy,linear,vdisparity"
STAGE_READ = "read"  # reading and decoding the pair from the session
STAGE_LOG = "log"  # encoding and logging the frame to Rerun


# --------------------------------------------------------------------------
# Detector settings for a rig (shared with ``workbench demo``)
# --------------------------------------------------------------------------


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
        log = DetectLog(rec, methods=names, calibration=calib, num_disparities=num_disparities,
                        stages=(STAGE_READ, *PIPELINE_STAGES, STAGE_LOG))
        tracker = Tracker(tracking=tracking, temporal=smoothing)
        tally = _run(reader.frames(start=start, stop=stop), pipeline, log, total=total, tracker=tracker)
    _summary(output, tally, names, time.perf_counter() - began)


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
            log.log_timings({STAGE_READ: read_ms, **products.timings_ms, STAGE_LOG: log_ms})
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

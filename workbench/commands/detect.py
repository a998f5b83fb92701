"""``workbench detect``: the pipeline over a session, every stage logged to one Rerun recording (.rrd).

Per frame: rectification with the calibration (maps computed once), grey
conversion, disparity, the denoising mask (logged; the detectors named
``NAME:denoise`` in ``--methods`` run on the denoised disparity), then each
detector. Each stage is timed. The frames are streamed: read, processed,
logged and dropped in order, with the stages of consecutive frames overlapped
(:func:`workbench.pipeline.stream`).
"""

from __future__ import annotations

import time
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import typer

from freepath.errors import FreepathWarning

from workbench.commands._options import (
    FAST_OPTION, PipelineOptions, frames_option, methods_option, parse_frames, parse_methods, pipeline_options,
    session_frame_indices,
)
from workbench.commands._progress import progress_bar
from freepath.tracking import Tracker
from workbench.pipeline import STAGES as PIPELINE_STAGES
from workbench.pipeline import EmptySessionError, Pipeline, stream
from workbench.store.session import session_calibration
from workbench.viz.entities import entity_name
from workbench.viz.rerun_log import DetectLog, check_recording_path, recording_file
from workbench.store.session import SessionReader, StereoFrame

STAGE_READ = "read"  # reading and decoding the pair from the session
STAGE_LOG = "log"  # encoding and logging the frame to Rerun


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


@pipeline_options(carried=True)
def detect(
    session: Path = typer.Argument(..., help="Session to process (.mcap), e.g. recordings/walk.mcap."),
    output: Path = typer.Option(..., "-o", "--output", help="Rerun recording to write, e.g. recordings/walk.rrd."),
    methods: str = methods_option("Detectors"),
    frames: str | None = frames_option("Frame indices to process"),
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
    fast: bool = FAST_OPTION,
    overlap: bool = typer.Option(
        True, "--overlap/--serial",
        help="Overlap reading, disparity, the detectors and logging (the same recording); --serial: one stage at a "
             "time, for timing each stage alone.",
    ),
) -> None:
    """Run the detectors over a session and log every stage to one Rerun recording (.rrd).

    The recording holds the rectified pair, the disparity, the denoising
    mask, each detector's certainty, free-path mask and fits, and the time of
    every stage, on the timelines `frame` and `capture_time`, with a default
    layout. Open it with `rerun OUTPUT.rrd`. See docs/rerun.md.

    NAME:denoise in --methods runs NAME on the denoised disparity, logged
    under /methods/NAME-denoise. ransac tracks its ground plane across
    consecutive frames (--no-tracking: a fresh fit per frame); --temporal
    ALPHA smooths every detector's certainty over the frames; --params FILE
    overrides detector settings (docs/tune.md).
    """
    specs = parse_methods(methods)
    selection = None if frames is None else parse_frames(frames)
    reader = SessionReader(session)
    calib = session_calibration(reader, pipeline.calibration)
    indices = _frame_indices(reader, selection)
    # the inputs checked first (cheap), then the output, before any frame is processed
    output = check_recording_path(output, overwrite=overwrite, inputs=(session, *pipeline.inputs))
    per_frame, work_calib = pipeline.pipeline(calib, specs, fast=fast)
    labels = tuple(s.label for s in specs)
    began = time.perf_counter()
    with recording_file(output, overwrite=overwrite, name=Path(session).stem) as rec:
        log = DetectLog(rec, methods=[entity_name(label) for label in labels], calibration=work_calib,
                        num_disparities=per_frame.stereo.num_disparities, stages=(STAGE_READ, *PIPELINE_STAGES, STAGE_LOG))
        tracker = Tracker(tracking=pipeline.tracking, temporal=pipeline.smoothing)
        if indices is None:
            chosen, total = reader.frames(), reader.frame_count
        else:  # one pass that reads and decodes only those frames
            chosen, total = reader.frames(indices=indices), len(indices)
        tally = _run(chosen, per_frame, log, total=total, tracker=tracker, overlap=overlap)
    _summary(output, tally, labels, time.perf_counter() - began, shape=per_frame.work_shape)


def _frame_indices(reader: SessionReader, selection) -> tuple[int, ...] | None:
    """The frame indices `selection` (a :class:`~workbench.commands._options.FrameSelection`) picks, None = all.

    Raises
    ------
    EmptySessionError
        The session has no frames.
    """
    if selection is None:
        if reader.frame_count == 0:
            raise EmptySessionError(f"{reader.path} has no frames")
        return None
    indices = session_frame_indices(reader)
    if not indices:
        raise EmptySessionError(f"{reader.path} has no frames")
    return selection.resolve(indices)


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
    frames: Iterator[StereoFrame], pipeline: Pipeline, log: DetectLog, *, total: int, tracker: Tracker | None = None,
    overlap: bool = True,
) -> _Tally:
    """Process and log each frame in order, the stages overlapped (:func:`~workbench.pipeline.stream`)."""
    count, first, last, warned = 0, None, None, Counter()
    others: list[warnings.WarningMessage] = []
    # one record for the whole run: the stages warn from their own threads
    with progress_bar("detecting", total) as (progress, task), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FreepathWarning)
        for item in stream(frames, pipeline, tracker=tracker, overlap=overlap):
            frame, products = item.frame, item.products
            logged = time.perf_counter()
            log.log_frame(frame.index, products, capture_time_ns=frame.left_time_ns, pipeline=pipeline)
            log_ms = (time.perf_counter() - logged) * 1e3
            timings = {entity_name(stage): ms for stage, ms in products.timings_ms.items()}
            log.log_timings({STAGE_READ: item.read_ms, **timings, STAGE_LOG: log_ms})
            # the stage that warned, from the message's "stage: ..." prefix
            seen, caught[:] = list(caught), []
            warned.update(str(w.message).split(":")[0] for w in seen if issubclass(w.category, FreepathWarning))
            others += [w for w in seen if not issubclass(w.category, FreepathWarning)]
            count, first, last = count + 1, frame.index if first is None else first, frame.index
            progress.advance(task)
    for w in others:  # not ours to count: shown as they would have been
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return _Tally(count, first, last, warned)


def _summary(output: Path, tally: _Tally, names: tuple[str, ...], seconds: float, *, shape=None) -> None:
    rate = tally.frames / seconds if seconds > 0 else float("inf")
    size = "" if shape is None else f" at {shape[1]}x{shape[0]} (--fast)"
    typer.echo(
        f"wrote {output}: {tally.frames} frame(s) ({tally.first} to {tally.last}){size} with {', '.join(names)}, "
        f"{seconds:.1f} s ({rate:.2f} frames/s); open it with `rerun {output}`"
    )
    for stage, n in sorted(tally.warned.items()):
        typer.echo(f"note: {stage} found nothing usable in {n} frame(s) (see its warnings in docs/methods/)")

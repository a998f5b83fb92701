"""``workbench detect``: the pipeline over sessions, every stage logged to one Rerun recording (.rrd) per session.

Per frame: rectification with the calibration (maps computed once), grey
conversion, disparity, the denoising mask (logged; the detectors named
``NAME:denoise`` in ``--methods`` run on the denoised disparity), then each
detector. Each stage is timed. In this process the frames are streamed: read,
processed, logged and dropped in order, with the stages of consecutive frames
overlapped (:func:`workbench.pipeline.stream`). With ``--workers`` or
``--scheduler`` the frames are cut in chunks processed on a Dask cluster
(:mod:`workbench.engine`), the sessions in parallel; the client logs what comes
back, in frame order, and alone writes the recordings.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import typer

from freepath.errors import FreepathWarning

from workbench.commands._options import (
    FAST_OPTION, SCHEDULER_OPTION, WORKERS_OPTION, PipelineOptions, engine_choice, frames_option, methods_option,
    parse_frames, parse_methods, pipeline_options, session_frame_indices,
)
from workbench.engine import Chunk, EngineKind, chunk_size, cut_chunks, open_engine, worker_cached
from workbench.errors import UsageError
from workbench.pipeline import FrameProducts, MethodSpec, carries_state
from workbench.commands._progress import progress_bar
from freepath.tracking import Tracker
from workbench.pipeline import STAGES as PIPELINE_STAGES
from workbench.pipeline import EmptySessionError, Pipeline, stream
from workbench.store.session import session_calibration
from workbench.viz.entities import entity_name
from workbench.store import locations
from workbench.viz.rerun_log import DetectLog, check_recording_location, recording_location
from workbench.store.session import SessionReader, StereoFrame

STAGE_READ = "read"  # reading and decoding the pair from the session
STAGE_LOG = "log"  # encoding and logging the frame to Rerun


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


#: Most frames per chunk on a cluster: a chunk's products come back whole before they are logged.
CHUNK_FRAMES = 8


@pipeline_options(carried=True)
def detect(
    sessions: list[str] = typer.Argument(
        ..., help="Sessions to process (.mcap), e.g. recordings/walk.mcap or s3://bucket/walk.mcap."),
    output: str = typer.Option(
        ..., "-o", "--output",
        help="Rerun recording to write, e.g. recordings/walk.rrd; with several sessions a folder (DIR/), one "
             "STEM.rrd per session.",
    ),
    methods: str = methods_option("Detectors"),
    frames: str | None = frames_option("Frame indices to process (of each session)"),
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
    fast: bool = FAST_OPTION,
    overlap: bool = typer.Option(
        True, "--overlap/--serial",
        help="Overlap reading, disparity, the detectors and logging (the same recording); --serial: one stage at a "
             "time, for timing each stage alone.",
    ),
    workers: int | None = WORKERS_OPTION,
    scheduler: str | None = SCHEDULER_OPTION,
) -> None:
    """Run the detectors over sessions and log every stage to one Rerun recording (.rrd) per session.

    The recording holds the rectified pair, the disparity, the denoising
    mask, each detector's certainty, free-path mask and fits, and the time of
    every stage, on the timelines `frame` and `capture_time`, with a default
    layout. Open it with `rerun OUTPUT.rrd`. See docs/rerun.md.

    NAME:denoise in --methods runs NAME on the denoised disparity, logged
    under /methods/NAME-denoise. ransac tracks its ground plane across
    consecutive frames (--no-tracking: a fresh fit per frame); --temporal
    ALPHA smooths every detector's certainty over the frames; --params FILE
    overrides detector settings (docs/tune.md). Several sessions are written
    to the folder -o DIR/, DIR/STEM.rrd each; --workers N or --scheduler
    ADDRESS process them on a Dask cluster (docs/scaling.md).
    """
    sessions = [locations.as_location(session) for session in sessions]
    output = locations.as_location(output)
    specs = parse_methods(methods)
    selection = None if frames is None else parse_frames(frames)
    jobs = [_Job.plan(session, pipeline, selection) for session in sessions]
    # the inputs checked first (cheap), then the outputs, before any frame is processed
    inputs = (*sessions, *pipeline.inputs)
    paths = _output_paths(sessions, output, overwrite=overwrite, inputs=inputs)
    choice = engine_choice(workers, scheduler)
    with open_engine(choice, echo=lambda text: typer.echo(text, err=True)) as engine:  # serial: BLAS held alike
        if engine.kind is EngineKind.SERIAL:
            for job, path in zip(jobs, paths):
                _detect_here(job, path, specs, pipeline, fast=fast, overlap=overlap, overwrite=overwrite)
        else:
            _detect_on(engine, jobs, paths, specs, pipeline, fast=fast, overwrite=overwrite)


@dataclass(frozen=True)
class _Job:
    """One session to process: its reader, calibration and frames (None: every frame)."""

    session: Path
    reader: SessionReader
    calib: object
    indices: tuple[int, ...] | None

    @classmethod
    def plan(cls, session: Path, pipeline: PipelineOptions, selection) -> _Job:
        reader = SessionReader(session)
        calib = session_calibration(reader, pipeline.calibration)
        return cls(session, reader, calib, _frame_indices(reader, selection))

    @property
    def frame_indices(self) -> tuple[int, ...]:
        return self.indices if self.indices is not None else session_frame_indices(self.reader)


def _output_paths(sessions: list, output, *, overwrite: bool, inputs) -> list:
    """Each session's recording: -o itself for one session (unless a folder), else -o DIR/STEM.rrd (paths or URLs)."""
    # a folder: several sessions, a name without a suffix (DIR/), or an existing folder not named like a
    # recording (folder.rrd is refused)
    suffix = Path(locations.name(output)).suffix.lower()
    is_dir = not locations.is_url(output) and Path(output).is_dir()
    as_folder = len(sessions) > 1 or suffix == "" or (is_dir and suffix != ".rrd")
    if not as_folder:
        return [check_recording_location(output, overwrite=overwrite, inputs=inputs)]
    if suffix == ".rrd" and not is_dir:
        raise UsageError("-o/--output", f"a folder for the {len(sessions)} sessions' recordings (e.g. reports/), "
                         "each written as STEM.rrd", str(output))
    stems = [locations.stem(s) for s in sessions]
    twice = sorted({stem for stem in stems if stems.count(stem) > 1})
    if twice:
        raise UsageError("SESSIONS", "sessions with different file names (each gets DIR/STEM.rrd)",
                         ", ".join(str(s) for s in sessions if locations.stem(s) in twice))
    return [check_recording_location(locations.join(output, f"{stem}.rrd"), overwrite=overwrite, inputs=inputs)
            for stem in stems]


def _detect_here(job: _Job, output: Path, specs, pipeline: PipelineOptions, *, fast: bool, overlap: bool,
                 overwrite: bool) -> None:
    """One session in this process, its stages overlapped (:func:`~workbench.pipeline.stream`)."""
    per_frame, work_calib = pipeline.pipeline(job.calib, specs, fast=fast)
    labels = tuple(s.label for s in specs)
    began = time.perf_counter()
    with recording_location(output, overwrite=overwrite, name=locations.stem(job.session)) as rec:
        log = _detect_log(rec, labels, work_calib, per_frame)
        tracker = Tracker(tracking=pipeline.tracking, temporal=pipeline.smoothing)
        if job.indices is None:
            chosen, total = job.reader.frames(), job.reader.frame_count
        else:  # one pass that reads and decodes only those frames
            chosen, total = job.reader.frames(indices=job.indices), len(job.indices)
        tally = _run(chosen, per_frame, log, total=total, tracker=tracker, overlap=overlap)
    _summary(output, tally, labels, time.perf_counter() - began, shape=per_frame.work_shape)


def _detect_log(rec, labels, work_calib, per_frame: Pipeline) -> DetectLog:
    return DetectLog(rec, methods=[entity_name(label) for label in labels], calibration=work_calib,
                     num_disparities=per_frame.stereo.num_disparities, stages=(STAGE_READ, *PIPELINE_STAGES, STAGE_LOG))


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


# --------------------------------------------------------------------------
# On a cluster
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Settings:
    """What a worker needs to build a session's pipeline as the client does."""

    pipeline: PipelineOptions
    specs: tuple[MethodSpec, ...]
    fast: bool

    @property
    def carries_state(self) -> bool:
        """A frame's result depends on the previous frames (:func:`workbench.pipeline.carries_state`)."""
        return carries_state(self.specs, tracking=self.pipeline.tracking, temporal=self.pipeline.smoothing)


@dataclass(frozen=True, eq=False)
class _Detected:
    """One frame back from a worker: what :class:`DetectLog` logs, its read time and the stages that warned."""

    index: int
    capture_time_ns: int
    products: FrameProducts
    read_ms: float
    warned: tuple[str, ...]

    @property
    def nbytes(self) -> int:
        p = self.products
        arrays = [p.left, p.right, p.disparity, p.kept]
        for result in p.results:
            arrays += [v for v in vars(result).values() if hasattr(v, "nbytes")]
        return sum(a.nbytes for a in arrays)


def _detect_on(engine, jobs: list[_Job], paths: list[Path], specs, pipeline: PipelineOptions, *, fast: bool,
               overwrite: bool) -> None:
    """Every session's chunks on `engine`; the client logs each session's frames in order, one recording each."""
    settings = _Settings(pipeline, tuple(specs), fast)
    total = sum(len(job.frame_indices) for job in jobs)
    size = chunk_size(total, engine.workers, most=CHUNK_FRAMES)
    chunks: list[Chunk] = []
    for position, job in enumerate(jobs):
        run_start = chunks[-1].run + 1 if chunks else 0
        chunks += cut_chunks(str(job.session), position, job.frame_indices, size=size, run_start=run_start)
    with progress_bar("detecting", total) as (progress, task), contextlib.ExitStack() as open_files:
        results = engine.map(
            chunks, functools.partial(_prepare_chunk, settings), functools.partial(_finish_chunk, settings),
            chained=settings.carries_state, on_done=lambda chunk: progress.advance(task, len(chunk.frames)),
            size_of=lambda items: sum(item.nbytes for item in items),
        )
        sessions = _SessionLogs(jobs, paths, specs, pipeline, fast=fast, overwrite=overwrite, files=open_files)
        for chunk, items in zip(chunks, results):
            sessions.log(chunk.session_position, items)
        sessions.finish()
    typer.echo(f"{len(jobs)} session(s), {total} frame(s) on {engine.workers} Dask worker(s); "
               f"{engine.record.bytes_to_client / max(total, 1) / 1e6:.2f} MB per frame came back to this process")


class _SessionLogs:
    """The recordings of the sessions, each opened with its first frame and finished after its last."""

    def __init__(self, jobs, paths, specs, pipeline: PipelineOptions, *, fast: bool, overwrite: bool, files) -> None:
        self.jobs, self.paths, self.specs = jobs, paths, tuple(specs)
        self.labels = tuple(s.label for s in specs)
        self.pipeline, self.fast, self.overwrite, self.files = pipeline, fast, overwrite, files
        self.current: int | None = None
        self.log_: DetectLog | None = None
        self.began = time.perf_counter()  # a session's time: from the run's start to its recording written

    def log(self, position: int, items: list[_Detected]) -> None:
        if position != self.current:
            self.finish()
            self._open(position)
        for item in items:
            logged = time.perf_counter()
            self.log_.log_frame(item.index, item.products, capture_time_ns=item.capture_time_ns, pipeline=self.per_frame)
            log_ms = (time.perf_counter() - logged) * 1e3
            timings = {entity_name(stage): ms for stage, ms in item.products.timings_ms.items()}
            self.log_.log_timings({STAGE_READ: item.read_ms, **timings, STAGE_LOG: log_ms})
            self.count, self.first = self.count + 1, item.index if self.first is None else self.first
            self.last = item.index
            self.warned.update(item.warned)

    def _open(self, position: int) -> None:
        job = self.jobs[position]
        self.per_frame, work_calib = self.pipeline.pipeline(job.calib, self.specs, fast=self.fast)
        self.stack = contextlib.ExitStack()
        rec = self.stack.enter_context(recording_location(self.paths[position], overwrite=self.overwrite,
                                                          name=locations.stem(job.session)))
        self.log_ = _detect_log(rec, self.labels, work_calib, self.per_frame)
        self.current, self.count, self.first, self.last, self.warned = position, 0, None, None, Counter()
        self.files.push(self.stack.__exit__)  # an error later: the recording is not finished, its partial file removed

    def finish(self) -> None:
        if self.current is None:
            return
        self.stack.close()  # the recording renamed into place
        _summary(self.paths[self.current], _Tally(self.count, self.first, self.last, self.warned), self.labels,
                 time.perf_counter() - self.began, shape=self.per_frame.work_shape)
        self.current = None


def _session_pipeline(settings: _Settings, session: str) -> tuple[SessionReader, Pipeline]:
    """The session's reader and pipeline, built once per worker process (:func:`workbench.engine.worker_cached`)."""

    def build() -> tuple[SessionReader, Pipeline]:
        reader = SessionReader(session)
        calib = session_calibration(reader, settings.pipeline.calibration)
        return reader, settings.pipeline.pipeline(calib, settings.specs, fast=settings.fast)[0]

    return worker_cached(("detect", session, repr(settings)), build, source=session)


def _prepare_chunk(settings: _Settings, chunk: Chunk) -> list:
    """The chunk's frames read (an indexed read of theirs alone) and prepared up to the detectors."""
    reader, pipeline = _session_pipeline(settings, chunk.session)
    prepared = []
    began = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FreepathWarning)
        for frame in reader.frames(indices=chunk.frames):
            read_ms = (time.perf_counter() - began) * 1e3
            prepared.append((pipeline.prepare(frame), read_ms, _stages(caught)))
            began = time.perf_counter()
    if [p.frame.index for p, _, _ in prepared] != list(chunk.frames):
        raise EmptySessionError(f"{chunk.session} lacks some of frames {chunk.frames[0]} to {chunk.frames[-1]}")
    return prepared


def _finish_chunk(settings: _Settings, chunk: Chunk, prepared: list, tracker: Tracker | None):
    """The detectors on a prepared chunk, `tracker` being what its run carried so far."""
    pipeline = _session_pipeline(settings, chunk.session)[1]
    if tracker is None:
        tracker = Tracker(tracking=settings.pipeline.tracking, temporal=settings.pipeline.smoothing)
    out = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", FreepathWarning)
        for frame, read_ms, warned in prepared:
            products = pipeline.detect(frame, tracker=tracker)
            out.append(_Detected(frame.frame.index, frame.frame.left_time_ns, products, read_ms,
                                 warned + _stages(caught)))
    return out, tracker


def _stages(caught: list) -> tuple[str, ...]:
    """The stages that warned (from the messages' ``stage: ...`` prefix), and the record emptied."""
    seen, caught[:] = list(caught), []
    return tuple(str(w.message).split(":")[0] for w in seen if issubclass(w.category, FreepathWarning))

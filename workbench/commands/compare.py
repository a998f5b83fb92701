"""``workbench compare``: score detectors against the ground truth of one or more sessions.

Every frame with ground truth in ``ROOT/<session stem>/`` is run through the
pipeline of ``workbench detect`` (rectification, disparity, denoising mask)
and each method; its decision is scored with :mod:`freepath.metrics` over the
frame's labelled pixels (label 255 ignored). What carries over between frames
(ransac's Kalman plane track, ``--temporal`` smoothing) runs over each run of
consecutive scored frames, in order, in one worker call. The frames may run in parallel
processes (``--workers``); the results are put back in (session, frame)
order, so a parallel run gives the same numbers as a serial one. Only small
data comes back from a worker (metrics, the labels, each method's free mask
and certainty as uint8, the left image as JPEG) and the report (.rrd) is
written by the parent alone. See docs/compare.md.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import math
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import freepath
from freepath import metrics
from freepath.errors import FreepathWarning
from freepath.stereo import DisparitySetting, Matcher, StereoParams, rectification_maps
from freepath.temporal import TemporalParams

from workbench.store import files as _files
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.pipeline import EmptySessionError, MethodSpec, Pipeline, carries_state
from workbench.store.session import session_calibration
from workbench.scoring import (
    TRUTH_STATUSES,
    GroundTruthShapeError,
    MissingFrameError,
    NoAnnotationsError,
    annotation_root,
    frame_histograms,
    truth_pngs,
    no_ground_truth_message,
    pooled_curve,
)
from freepath.tracking import Tracker
from freepath.rig import RigParams, calibration_rig_params
from workbench.errors import UsageError
from workbench.commands._options import (
    SCHEDULER_OPTION, WORKERS_OPTION, FrameSelection, PipelineOptions, engine_choice, frames_option, methods_option,
    parse_frames, parse_methods, pipeline_options, session_frame_indices,
)
from workbench.store.params_file import ParamsFile, read_params_file
from workbench.engine import Chunk, Engine, chunk_size, cut_chunks, open_engine, png_array, png_bytes, worker_cached
from workbench.store import locations
from workbench.viz.rerun_log import CompareLog, FreeClass, check_recording_location, jpeg_bytes, recording_location
from workbench.store.session import SessionReader

METRIC_KEYS = metrics.METRIC_KEYS
LOWER_IS_BETTER = frozenset({"mse", "fpr", "fnr"})
#: The rows of each metric in the tables: the per-frame mean, min and max, and the pooled value.
SUMMARY_STATS = ("mean", "min", "max", "pooled")
#: Most frames per chunk of work (fewer when there are few frames for the workers).
CHUNK_FRAMES = 4


class OutputExistsError(_files.OutputExistsError):
    """An output file exists and --overwrite was not given (kept for importers: :func:`workbench.store.files.check_output` raises its base)."""


# --------------------------------------------------------------------------
# What is compared
# --------------------------------------------------------------------------


# The methods compared are --methods' specs (workbench.pipeline.MethodSpec, parsed by
# workbench.commands._options.parse_methods): NAME, or NAME:denoise on the denoised disparity.


@dataclass(frozen=True)
class Settings:
    """Everything a worker needs to process frames the same way as the parent would."""

    specs: tuple[MethodSpec, ...]
    matcher: Matcher
    num_disparities: int
    camera_height_m: float
    calibration_path: str | None
    annotations_root: str
    tracking: bool = True
    temporal: TemporalParams | None = None
    params: ParamsFile | None = None
    disparity: DisparitySetting = DisparitySetting.FILTERED

    @property
    def stereo(self) -> StereoParams:
        """The disparity stage: ``--disparity``'s setting of the matcher (as :attr:`PipelineOptions.stereo`)."""
        return StereoParams.of(self.disparity, matcher=self.matcher, num_disparities=self.num_disparities)

    def rig_params(self, calib) -> RigParams:
        """The detectors' settings for a session's rig, with the parameter file's overrides."""
        rig = calibration_rig_params(calib, height_m=self.camera_height_m, num_disparities=self.num_disparities)
        return rig if self.params is None else self.params.apply(rig)

    @property
    def carries_state(self) -> bool:
        """Whether a frame's result depends on the previous frames (:func:`workbench.pipeline.carries_state`)."""
        return carries_state(self.specs, tracking=self.tracking, temporal=self.temporal)


@dataclass(frozen=True)
class _Task:
    """A chunk of frames of one session, processed by one worker call."""

    session_path: str
    session_position: int
    frames: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class FrameOutcome:
    """What a worker returns for one frame: numbers and compressed images, a few tens of kB.

    Attributes
    ----------
    session_position : int
        Position of the session on the command line.
    frame : int
        Frame index in the session.
    shape : (int, int)
        ``(rows, cols)`` of the frame.
    labels_png : bytes
        The ground truth (:func:`workbench.engine.png_bytes`).
    left_jpeg : bytes
        The rectified left image.
    free_classes_png : dict of str to bytes
        Per method label, the (H, W) uint8 :class:`~workbench.viz.rerun_log.FreeClass` ids as PNG.
    histograms : dict of str to (2, 256) int64 ndarray
        Per method label, the frame's pixels labelled free (row 0) and not
        free (row 1) in each certainty bin of the KITTI curve; summed over
        frames they give the pooled curve exactly.
    metrics : dict of str to FrameMetrics
    """

    session_position: int
    frame: int
    shape: tuple[int, int]
    labels_png: bytes
    left_jpeg: bytes
    free_classes_png: dict[str, bytes]
    histograms: dict[str, np.ndarray]
    metrics: dict[str, metrics.FrameMetrics]

    @property
    def labels(self) -> np.ndarray:
        return png_array(self.labels_png, shape=self.shape)

    @property
    def free_classes(self) -> dict[str, np.ndarray]:
        return {label: png_array(data, shape=self.shape) for label, data in self.free_classes_png.items()}

    @property
    def nbytes(self) -> int:
        """The bytes that travel (images, histograms; the metrics' few numbers not counted)."""
        return (len(self.labels_png) + len(self.left_jpeg) + sum(map(len, self.free_classes_png.values()))
                + sum(h.nbytes for h in self.histograms.values()))


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


@pipeline_options(carried=True)
def compare(
    sessions: list[str] = typer.Argument(
        ..., help="Sessions to score (.mcap), e.g. recordings/kitti.mcap or s3://bucket/kitti.mcap."),
    output: str = typer.Option(..., "-o", "--output", help="Rerun report to write, e.g. reports/kitti.rrd (or a URL)."),
    methods: str = methods_option("Methods to score"),
    frames: str | None = frames_option("Frame indices of each session to score", default="every frame with ground truth"),
    annotations: str = typer.Option(
        "annotations", "--annotations", help="Root of the annotation store (a folder, or a URL read as a copy)."),
    json_path: str | None = typer.Option(None, "--json", help="Write the metrics as JSON (docs/compare.md)."),
    csv_path: str | None = typer.Option(None, "--csv", help="Write one row per frame and method as CSV."),
    workers: int | None = WORKERS_OPTION,
    scheduler: str | None = SCHEDULER_OPTION,
    include_proposals: bool = typer.Option(
        False, "--include-proposals", help="Also score frames whose mask is only a detector's proposal."
    ),
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the output files if they exist."),
) -> None:
    """Score detectors against the ground truth of sessions: tables, a Rerun report, JSON and CSV.

    Every frame with ground truth (imported, reviewed or edited) in
    ANNOTATIONS/<session stem>/ is scored over its labelled pixels. Open the
    report with `rerun OUTPUT.rrd`. See docs/compare.md.
    """
    sessions = [locations.as_location(session) for session in sessions]
    specs = parse_methods(methods)
    selection = None if frames is None else parse_frames(frames)
    with contextlib.ExitStack() as copies:
        root = annotation_root(annotations, sessions, copies)
        _compare(sessions, output, specs, selection, root, json_path, csv_path, workers, scheduler,
                 include_proposals, pipeline, overwrite, shown_root=annotations)


def _compare(sessions, output, specs, selection, annotations: Path, json_path, csv_path, workers, scheduler,
             include_proposals: bool, pipeline: PipelineOptions, overwrite: bool, *, shown_root: str) -> None:
    settings = Settings(
        specs=specs, matcher=pipeline.matcher, num_disparities=pipeline.num_disparities,
        disparity=pipeline.disparity, camera_height_m=pipeline.camera_height_m,
        calibration_path=None if pipeline.calibration is None else str(pipeline.calibration),
        annotations_root=str(annotations), tracking=pipeline.tracking, temporal=pipeline.smoothing,
        params=None if pipeline.params is None else read_params_file(pipeline.params),
    )
    statuses = TRUTH_STATUSES + ((FrameStatus.PROPOSED,) if include_proposals else ())
    planned, stems = _plan(sessions, settings, statuses, selection)
    # The inputs checked first (above, cheap), then every output, before any frame is scored: none may be
    # an input or lie in an annotation store, even with --overwrite; a missing folder of any output is made.
    inputs = (*sessions, *pipeline.inputs)
    output = check_recording_location(output, overwrite=overwrite, inputs=inputs)
    if json_path is not None:
        json_path = locations.check_output_location(json_path, overwrite=overwrite, option="--json",
                                                    suffixes=(".json",), inputs=inputs)
    if csv_path is not None:
        csv_path = locations.check_output_location(csv_path, overwrite=overwrite, option="--csv",
                                                   suffixes=(".csv",), inputs=inputs)
    choice = engine_choice(workers, scheduler)
    total = sum(len(task.frames) for task in planned)
    began = time.perf_counter()
    with open_engine(choice, echo=lambda text: typer.echo(text, err=True)) as engine:
        chunks = _chunks(planned, settings, workers=engine.workers)
        with recording_location(output, overwrite=overwrite, name="compare") as rec:
            log = CompareLog(rec, methods=[s.label for s in specs], metrics=METRIC_KEYS)
            with _progress(total) as advance:
                outcomes = _outcomes(engine, chunks, settings, on_done=lambda chunk: advance(len(chunk.frames)))
                results = _collect(outcomes, stems, specs, log)
            log.log_summary(results.means(), report_markdown=report_markdown(results, settings, sessions, annotations=shown_root))
        run = {**engine.record.to_json(), "wall_time_s": round(time.perf_counter() - began, 3)}
    document = {**results.to_json(), "run": run}
    if json_path is not None:
        locations.write_bytes(json_path, (json.dumps(document, indent=1, allow_nan=False) + "\n").encode("utf-8"))
    if csv_path is not None:
        locations.write_bytes(csv_path, _csv_text(document).encode("utf-8"))
    _print_tables(results)
    seconds = time.perf_counter() - began
    typer.echo(
        f"wrote {output}: {total} frame(s) of {len(stems)} session(s), {len(specs)} method(s), {seconds:.1f} s"
        + ("" if run["engine"] == "serial" else f" on {run['workers']} Dask worker(s)")
        + "".join(f"; {p}" for p in (json_path, csv_path) if p is not None)
    )


# --------------------------------------------------------------------------
# Planning: sessions, calibrations and ground truth checked before any work
# --------------------------------------------------------------------------


def _plan(
    sessions: Sequence[Path], settings: Settings, statuses: tuple[FrameStatus, ...],
    selection: FrameSelection | None = None,
) -> tuple[list[_Task], list[str]]:
    """Every session's frames to score (one task per session, in order), and each session's stem.

    The frames are those with ground truth, of the frames `selection` (``--frames``) picks in each session.
    """
    tasks, stems = [], []
    calibration = None if settings.calibration_path is None else Path(settings.calibration_path)
    for position, path in enumerate(sessions):
        reader = SessionReader(path)
        calib = session_calibration(reader, calibration)
        settings.rig_params(calib)  # a parameter file's values refused for this rig stop us here
        listed = session_frame_indices(reader)
        if not listed:
            raise EmptySessionError(f"{reader.path} has no frames")
        indices = set(listed)
        chosen = None if selection is None else set(selection.resolve(listed))
        store = AnnotationStore.for_session(settings.annotations_root, path)
        frames = [r.index for r in store.frames() if r.status in statuses]
        if not frames:
            raise NoAnnotationsError(no_ground_truth_message(path, store, statuses))
        missing = sorted(set(frames) - indices)
        if missing:
            raise MissingFrameError(f"{store.folder} has ground truth of frame {missing[0]}, which {path} does not have")
        if chosen is not None:
            frames = [index for index in frames if index in chosen]
            if not frames:
                raise NoAnnotationsError(
                    f"--frames {selection.text} picks no frame of {path} with ground truth in {store.folder}"
                )
        for index in frames:
            shape = store.read_mask(index).shape
            if shape != calib.image_shape:
                raise GroundTruthShapeError(
                    f"{store.mask_path(index)} is {shape[1]}x{shape[0]}; the frames of {path} are "
                    f"{calib.image_shape[1]}x{calib.image_shape[0]}"
                )
        stems.append(store.session_stem)
        tasks.append(_Task(str(path), position, tuple(frames)))
    if len(set(stems)) != len(stems):
        raise UsageError("SESSIONS", "sessions with different stems (their annotation folders)", ", ".join(stems))
    return tasks, stems


def _chunks(sessions: list[_Task], settings: Settings, *, workers: int) -> list[Chunk]:
    """Each session's frames cut in chunks of consecutive frames (:func:`workbench.engine.cut_chunks`).

    At most CHUNK_FRAMES frames each, fewer when there are few frames so that every worker gets
    some. A chunk carries its frames' ground truth as PNG bytes, read here through the store's checks,
    so that a worker needs only the session. Runs are numbered over all sessions: what carries
    over from frame to frame is handed along a run's chunks (:meth:`workbench.engine.Engine.map`).
    """
    total = sum(len(task.frames) for task in sessions)
    size = chunk_size(total, workers, most=CHUNK_FRAMES)
    chunks: list[Chunk] = []
    for task in sessions:
        store = AnnotationStore.for_session(settings.annotations_root, task.session_path)
        truth = functools.partial(truth_pngs, store)
        run_start = chunks[-1].run + 1 if chunks else 0
        chunks += cut_chunks(task.session_path, task.session_position, task.frames, size=size, run_start=run_start,
                             payload=truth)
    return chunks


# --------------------------------------------------------------------------
# Scoring frames (on the workers, or in this process)
# --------------------------------------------------------------------------


def _outcomes(engine: Engine, chunks: list[Chunk], settings: Settings, *, on_done) -> Iterator[FrameOutcome]:
    """Every frame's outcome, in chunk order, from `engine`."""
    prepare = functools.partial(_prepare_chunk, settings)
    finish = functools.partial(_finish_chunk, settings)
    for outcomes in engine.map(chunks, prepare, finish, chained=settings.carries_state, on_done=on_done,
                               size_of=lambda items: sum(o.nbytes for o in items)):
        yield from outcomes


def _session_pipeline(settings: Settings, session: str) -> tuple[SessionReader, Pipeline]:
    """The session's reader and pipeline, built once per worker process (:func:`workbench.engine.worker_cached`)."""

    def build() -> tuple[SessionReader, Pipeline]:
        reader = SessionReader(session)
        calibration = None if settings.calibration_path is None else Path(settings.calibration_path)
        calib = session_calibration(reader, calibration)
        return reader, Pipeline(maps=rectification_maps(calib), stereo=settings.stereo, methods=settings.specs,
                                params=settings.rig_params(calib))

    return worker_cached(("compare", session, repr(settings)), build, source=session)


def _prepare_chunk(settings: Settings, chunk: Chunk) -> list:
    """The chunk's frames read (only theirs: an indexed read) and prepared up to the detectors."""
    reader, pipeline = _session_pipeline(settings, chunk.session)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        prepared = [pipeline.prepare(frame) for frame in reader.frames(indices=chunk.frames)]
    found = [p.frame.index for p in prepared]
    if found != list(chunk.frames):
        missing = sorted(set(chunk.frames) - set(found))
        raise MissingFrameError(f"frame {missing[0]} cannot be read from {chunk.session}")
    return prepared


def _finish_chunk(settings: Settings, chunk: Chunk, prepared: list, tracker: Tracker | None):
    """The detectors and the scores of a prepared chunk; `tracker` is what the run carried so far."""
    pipeline = _session_pipeline(settings, chunk.session)[1]
    if tracker is None:
        tracker = Tracker(tracking=settings.tracking, temporal=settings.temporal)
    outcomes = [_score_frame(pipeline, frame, chunk, tracker) for frame in prepared]
    return outcomes, tracker


def _score_frame(pipeline: Pipeline, prepared, chunk: Chunk, tracker: Tracker) -> FrameOutcome:
    labels_png = chunk.payload[prepared.frame.index][1]
    labels = png_array(labels_png, shape=prepared.kept.shape)
    with warnings.catch_warnings():
        # a detector that finds nothing, a frame without labelled pixels: their NaNs are the answer
        warnings.simplefilter("ignore", FreepathWarning)
        products = pipeline.detect(prepared, tracker=tracker)  # each spec on its disparity, raw or denoised
        free_classes, histograms, scores = {}, {}, {}
        for spec, result in zip(pipeline.methods, products.results):
            free = result.free & result.roi  # outside its roi a method says nothing is free
            scores[spec.label] = metrics.frame_metrics(result.certainty, labels, free=free)
            free_classes[spec.label] = png_bytes(
                np.where(result.roi, free.view(np.uint8), np.uint8(FreeClass.OUTSIDE_ROI)))
            histograms[spec.label] = frame_histograms(result.certainty, labels)
    return FrameOutcome(
        session_position=chunk.session_position, frame=prepared.frame.index, shape=labels.shape, labels_png=labels_png,
        left_jpeg=jpeg_bytes(products.left), free_classes_png=free_classes, histograms=histograms, metrics=scores,
    )


# --------------------------------------------------------------------------
# Collecting results
# --------------------------------------------------------------------------


@dataclass
class Results:
    """The per-frame scores of every method, and the pooled curves (see :meth:`to_json`)."""

    stems: list[str]
    labels: list[str]
    rows: list[tuple[str, int, dict[str, metrics.FrameMetrics]]]
    curves: dict[str, metrics.CurveResult]

    def frames(self, label: str, stem: str | None = None) -> list[metrics.FrameMetrics]:
        """Method `label`'s scores of every frame, or of one session's, in order."""
        return [scores[label] for s, _, scores in self.rows if stem is None or s == stem]

    def per_method(self, stem: str | None = None) -> dict[str, metrics.MetricSummary]:
        """Mean/min/max and the pooled measures per method over every frame, or over one session's."""
        return {label: metrics.summarize(self.frames(label, stem)) for label in self.labels}

    def means(self) -> dict[str, dict[str, float]]:
        return {label: summary.mean for label, summary in self.per_method().items()}

    def to_json(self) -> dict:
        """The JSON document of docs/compare.md (NaN as null)."""
        overall = self.per_method()
        methods = {}
        for label in self.labels:
            summary, curve = overall[label], self.curves[label]
            methods[label] = {
                **_summary_dict(summary, metrics.pool(self.frames(label))),
                "maxf": curve.max_f, "ap": curve.average_precision,
                "per_frame": [
                    {"session": stem, "frame": frame, **_frame_dict(scores[label])} for stem, frame, scores in self.rows
                ],
            }
        per_session = {
            stem: {
                label: {"frames": s.n_frames, **_summary_dict(s, metrics.pool(self.frames(label, stem)))}
                for label, s in self.per_method(stem).items()
            }
            for stem in self.stems
        }
        return _nulls({"sessions": self.stems, "frames": len(self.rows), "methods": methods, "per_session": per_session})


def _summary_dict(summary: metrics.MetricSummary, pooled: metrics.FrameMetrics) -> dict:
    """The per-frame mean/min/max, the pooled counts and measures, and how many frames each mean averages."""
    return {"mean": summary.mean, "min": summary.min, "max": summary.max, "pooled": _frame_dict(pooled),
            "frames_in_mean": summary.n_contributing}


def _frame_dict(scores: metrics.FrameMetrics) -> dict:
    """A frame's counts (int) and measures (float)."""
    counts = {key: int(getattr(scores, key)) for key in ("tp", "tn", "fp", "fn", "n_labelled")}
    return {**counts, **{key: float(getattr(scores, key)) for key in METRIC_KEYS}}


def _nulls(value):
    """`value` with every NaN float replaced by None (JSON null), counts as ints."""
    if isinstance(value, dict):
        return {key: _nulls(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_nulls(item) for item in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _collect(outcomes: Iterator[FrameOutcome], stems: list[str], specs: tuple[MethodSpec, ...], log: CompareLog) -> Results:
    """Log each outcome as it arrives and keep only its numbers (and the curves' histograms)."""
    labels = [s.label for s in specs]
    histograms = {label: np.zeros((2, metrics.KITTI_N_THRESHOLDS), dtype=np.int64) for label in labels}
    rows = []
    for position, outcome in enumerate(outcomes):
        stem = stems[outcome.session_position]
        for label in labels:
            histograms[label] += outcome.histograms[label]
        log.log_frame(
            position, session=stem, frame=outcome.frame, left_jpeg=outcome.left_jpeg, labels=outcome.labels,
            free_classes=outcome.free_classes,
            values={label: outcome.metrics[label].as_dict() for label in labels},
        )
        rows.append((stem, outcome.frame, outcome.metrics))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # no free pixel at all: MaxF and AP are NaN, shown as such
        curves = {label: pooled_curve(counts) for label, counts in histograms.items()}
    return Results(stems=list(stems), labels=labels, rows=rows, curves=curves)


@contextlib.contextmanager
def _progress(total: int) -> Iterator:
    """A rich progress bar on stderr, silent when stderr is not a terminal; yields `advance(frames)`, fed as chunks finish."""
    console = Console(stderr=True)
    columns = (TextColumn("comparing"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not console.is_terminal, transient=True) as progress:
        task = progress.add_task("frames", total=total)
        yield lambda frames: progress.advance(task, frames)


# --------------------------------------------------------------------------
# Tables, report, CSV
# --------------------------------------------------------------------------


def _rows(summaries: dict[str, metrics.MetricSummary], curves: dict[str, metrics.CurveResult] | None):
    """(metric, statistic, values, lower is better) rows of the papers' tables, each metric's per-frame
    mean, min and max and its pooled value (counts summed over the frames), MaxF and AP (pooled) last."""
    labels = list(summaries)
    for key in METRIC_KEYS:
        for stat in SUMMARY_STATS:
            yield key, stat, [getattr(summaries[m], stat)[key] for m in labels], key in LOWER_IS_BETTER
    if curves is not None:
        yield "maxf", "pooled", [curves[m].max_f for m in labels], False
        yield "ap", "pooled", [curves[m].average_precision for m in labels], False


def _formatted(values: list[float], lower_is_better: bool, mark: tuple[str, str]) -> list[str]:
    """Values to 4 decimals, the best of the row wrapped in `mark`; n/a for NaN."""
    finite = [v for v in values if np.isfinite(v)]
    best = (min if lower_is_better else max)(finite) if finite else None
    return [
        "n/a" if not np.isfinite(v) else (f"{mark[0]}{v:.4f}{mark[1]}" if v == best and len(values) > 1 else f"{v:.4f}")
        for v in values
    ]


def _print_tables(results: Results) -> None:
    console = Console()
    blocks = [(f"all {len(results.rows)} frame(s)", results.per_method(), results.curves)]
    if len(results.stems) > 1:
        blocks += [(f"session {stem}", results.per_method(stem), None) for stem in results.stems]
    for title, summaries, curves in blocks:
        table = Table(title=f"{title}: metrics over the labelled pixels (best of each row in bold)")
        table.add_column("metric")
        table.add_column("")
        for label in results.labels:
            table.add_column(label, justify="right")
        previous = None
        for key, stat, values, lower in _rows(summaries, curves):
            if previous is not None and key != previous:
                table.add_section()
            shown = key if key != previous else ""
            table.add_row(shown, stat, *_formatted(values, lower, ("[bold]", "[/bold]")))
            previous = key
        console.print(table)


def report_markdown(results: Results, settings: Settings, sessions: Sequence[Path], *, annotations: str | None = None) -> str:
    """The report's TextDocument: the tables (best of each row in bold) and every parameter used.

    `annotations` is ``--annotations`` as given (default: the settings' root, which for a URL is a local copy).
    """
    lines = ["# workbench compare", ""]
    blocks = [(f"All {len(results.rows)} frames", results.per_method(), results.curves)]
    blocks += [(f"Session `{stem}`", results.per_method(stem), None) for stem in results.stems] if len(results.stems) > 1 else []
    for title, summaries, curves in blocks:
        lines += [f"## {title}", "", "| metric | | " + " | ".join(results.labels) + " |",
                  "|---|---|" + "---:|" * len(results.labels)]
        previous = None
        for key, stat, values, lower in _rows(summaries, curves):
            shown = key if key != previous else ""
            lines.append(f"| {shown} | {stat} | " + " | ".join(_formatted(values, lower, ("**", "**"))) + " |")
            previous = key
        lines.append("")
    specs = ", ".join(f"`{s.label}`" + (" (denoised disparity)" if s.denoise else "") for s in settings.specs)
    lines += [
        "## Parameters", "",
        "- sessions: " + ", ".join(f"`{p}`" for p in sessions),
        f"- annotations: `{annotations or settings.annotations_root}`", f"- methods: {specs}",
        f"- matcher: {settings.matcher.value}, {settings.num_disparities} disparities; disparity "
        + ("raw: the matcher alone, no filter (the papers' noisy maps)" if settings.disparity is DisparitySetting.RAW
           else "filtered: left-right check, hole filling, 5x5 median"),
        f"- camera height: {settings.camera_height_m} m",
        f"- tracking (the state of {_stateful(settings)} carried over consecutive scored frames): "
        f"{'on' if settings.tracking else 'off'}",
        "- temporal smoothing of the certainty: "
        + ("off" if settings.temporal is None else f"alpha {settings.temporal.alpha} ({settings.temporal})"),
        f"- calibration: {settings.calibration_path or 'each session' + chr(39) + 's own'}",
        "- scored region: every labelled pixel of the frame (label 255 ignored); outside a method's roi "
        "a pixel counts as not free",
        "- decision: the method's free mask; MaxF and AP pooled over all frames, 256 thresholds (KITTI devkit)",
        "- mean, min, max: over frames, each frame weighing the same; pooled: the measure of the counts summed "
        "over the frames (each labelled pixel weighing the same, as the KITTI devkit). A frame with free path "
        "and nothing detected free has precision 0 (PACC half its accuracy); a frame without a pixel labelled "
        "free is left out of the means of precision, pacc, fnr, iou and f1 whatever is detected (it counts "
        "in accuracy, fpr, mse and in every pooled value)",
        "- detector settings: `rig_params` of workbench detect (paper units on the matcher's range)"
        + ("" if settings.params is None else f", overridden by `{settings.params.source}`: {settings.params.to_json()['methods']}"),
    ]
    return "\n".join(lines) + "\n"


def _stateful(settings: Settings) -> str:
    """The compared detectors that keep state across frames (a registered ``track`` hook), for the report."""
    names = dict.fromkeys(s.base for s in settings.specs if freepath.get_method(s.base).track is not None)
    return ", ".join(f"`{name}`" for name in names) or "no compared detector"


CSV_FIELDS = ("session", "frame", "method", "row", "tp", "tn", "fp", "fn", "n_labelled", *METRIC_KEYS, "maxf", "ap")


def _csv_text(document: dict) -> str:
    """One row per frame and method, frames in (session, frame) order; then per method its mean, min, max
    and pooled rows over all frames (session and frame empty), and with several sessions over each
    session's; empty cells for null and for what a row does not have (counts of a mean, MaxF of a frame)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator="\n", restval="")
    writer.writeheader()
    rows = []
    for label, block in document["methods"].items():
        rows += [{"row": "frame", "method": label, **entry} for entry in block["per_frame"]]
    order = {stem: i for i, stem in enumerate(document["sessions"])}
    methods = list(document["methods"])
    rows.sort(key=lambda r: (order[r["session"]], r["frame"], methods.index(r["method"])))
    rows += _csv_summary_rows("", document["methods"])
    if len(document["sessions"]) > 1:
        for stem in document["sessions"]:
            rows += _csv_summary_rows(stem, document["per_session"][stem])
    for row in rows:
        writer.writerow({key: ("" if row.get(key) is None else row[key]) for key in CSV_FIELDS})
    return buffer.getvalue()


def _csv_summary_rows(session: str, blocks: dict) -> list[dict]:
    """The mean, min, max and pooled rows of each method of `blocks` (the JSON's), for `session` ("" = all)."""
    rows = []
    for label, block in blocks.items():
        for stat in SUMMARY_STATS:
            row = {"row": stat, "session": session, "frame": "", "method": label, **block[stat]}
            if stat == "pooled" and not session:  # the KITTI curve is pooled over every frame
                row.update(maxf=block["maxf"], ap=block["ap"])
            rows.append(row)
    return rows

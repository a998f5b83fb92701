"""``workbench annotate``: free-path ground truth proposed by the detectors, corrected by strokes.

Per selected frame: the detect pipeline (rectification, disparity, each
detector), then :func:`freepath.proposal.propose` seeded by the detectors'
agreement, the previous frame's mask and the frame's strokes, refined on the
rectified image. The mask and its record (status, methods, settings,
strokes, history) go to the annotation store (:mod:`workbench.store.annotations`).

Who decided what:

* a new mask without strokes is ``proposed``; with strokes it is ``edited``;
* ``--accept`` marks frames ``reviewed`` (a person looked and agreed);
* an ``edited``, ``reviewed`` or ``imported`` frame is kept as it is unless
  strokes are added to it (then it is recomputed from all its strokes and
  becomes ``edited``) or ``--force`` is given. A mask made outside annotate
  (imported ground truth, a mask corrected in CVAT) cannot be rebuilt from
  strokes, so adding strokes to it needs ``--force`` too.
"""

from __future__ import annotations

import dataclasses
import contextlib
import enum
import threading
import time
import warnings
import webbrowser
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from freepath.errors import FreepathWarning
from freepath.propagation import PropagationParams
from freepath.proposal import ProposalParams, Refiner
from freepath.stereo import rectification_maps, rectify

from workbench.annotating.core import PREVIOUS_MAX_GAP, Annotator, Preparation, Previous, rebuild_conflict, stored_strokes
from workbench.annotating.labelling import FrameWork, LabellingSession
from workbench.annotating.server import bind, create_app, is_loopback, new_token, serve, url_host
from workbench.store.annotations import (
    PROTECTED_STATUSES, AnnotationConflictError, AnnotationStore, FrameRecord, FrameStatus, StaleRecordError, session_stem,
)
from workbench.pipeline import MethodSpec, Pipeline
from workbench.store.session import session_calibration
from workbench.errors import UsageError, WorkbenchError
from workbench.commands._options import (
    ANNOTATE_METHODS, FrameSelection, PipelineOptions, frames_option, methods_option, parse_frames, parse_methods,
    pipeline_options,
)
from workbench.commands._progress import progress_bar
from workbench.viz.rerun_log import AnnotateLog, check_recording_path, recording_file
from workbench.store.session import SessionReader, StereoFrame
from workbench.store.strokes import StrokeRecord, check_point_count, check_strokes_fit, read_strokes

#: How often a frame changed by another run meanwhile is recomputed with the strokes merged before giving up.
MERGE_ATTEMPTS = 8


class AnnotateError(WorkbenchError):
    """A request ``workbench annotate`` cannot carry out as asked."""

    exit_code = 1


class Action(str, enum.Enum):
    """What annotate did with a frame."""

    PROPOSED = "proposed"  # a new proposal, no strokes
    EDITED = "edited"  # recomputed from its strokes
    KEPT = "kept"  # a person's or imported mask, left as it was
    ACCEPTED = "accepted"  # its mask left as it was, marked reviewed


@dataclass(frozen=True)
class AnnotatedFrame:
    """One frame's result: what was done, its status now, its strokes and free fraction."""

    index: int
    action: Action
    status: FrameStatus
    strokes: int
    free_fraction: float
    seconds: float


@dataclass(frozen=True)
class PageOptions:
    """Where the labelling page is served."""

    open_browser: bool = True
    port: int = 0
    host: str = "127.0.0.1"


@dataclass(frozen=True)
class AnnotateRequest:
    """Everything an annotate run needs (the command's options, checked)."""

    session: Path
    annotations: Path
    methods: tuple[MethodSpec, ...]
    frames: FrameSelection | None = None  # --frames (--every N is ::N); None: see the strokes
    strokes: tuple[StrokeRecord, ...] = ()
    strokes_file: Path | None = None  # where `strokes` came from, an input no output may replace
    accept: FrameSelection | str | None = None  # --accept: frames, or "all"
    report: Path | None = None  # checked by run_annotate, after the inputs
    force: bool = False
    overwrite: bool = False
    proposal: ProposalParams = ProposalParams()
    pipeline: PipelineOptions = PipelineOptions()
    propagation: PropagationParams | None = PropagationParams()  # None: the previous mask seeds as it is


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


@pipeline_options()
def annotate(
    session: Path = typer.Argument(..., help="Session to annotate (.mcap), e.g. recordings/walk.mcap."),
    annotations: Path = typer.Option(Path("annotations"), "--annotations", help="Annotation root folder."),
    frames: str | None = frames_option("Frame indices to annotate", default="every frame, or with --strokes the strokes' frames"),
    every: int | None = typer.Option(None, "--every", min=1, help="Every N-th frame of the session, as --frames ::N."),
    methods: str = methods_option("Detectors whose agreement and cues seed the proposal", default=ANNOTATE_METHODS),
    strokes: Path | None = typer.Option(None, "--strokes", help="Correction strokes, a JSON file (docs/annotate.md)."),
    accept: str | None = typer.Option(None, "--accept", help="Frames to mark reviewed: as --frames, or 'all'."),
    report: Path | None = typer.Option(None, "--report", help="Rerun review recording to write (.rrd)."),
    refiner: Refiner = typer.Option(ProposalParams().refiner, "--refiner", help="How seeds grow into a mask."),
    propagation: bool = typer.Option(True, "--propagation/--no-propagation",
                                     help="Warp the previous frame's mask into the next before it seeds it (docs/methods/propagation.md)."),
    force: bool = typer.Option(False, "--force", help="Recompute edited, reviewed and imported frames too."),
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the --report file if it exists."),
    batch: bool = typer.Option(False, "--batch", help="Propose every frame without the page (as --frames ::1)."),
    no_browser: bool = typer.Option(False, "--no-browser", help="Print the page's URL; do not open a browser."),
    port: int = typer.Option(0, "--port", min=0, max=65535, help="The page's port (0: a free one)."),
    host: str = typer.Option("127.0.0.1", "--host", help="The page's address; another than 127.0.0.1 is reachable from other machines."),
) -> None:
    """Propose free-path masks from the detectors and correct them with strokes, on a labelling page or in batch.

    Without --frames, --every, --strokes, --accept or --batch, a local
    labelling page opens: correct each frame with brush strokes, accept it,
    go on. It stops on Ctrl-C and writes the work session to --report
    (default: beside the session). With one of them, annotate runs in batch.

    Masks go to ANNOTATIONS/<session stem>/<frame>.png with their record in
    the store's index (status, methods, settings, strokes, history). Strokes
    are added to those stored for their frame, and the frame is recomputed
    from all of them. Frames a person edited or reviewed, and imported
    ones, are kept unless strokes are added or --force is given.
    """
    if frames is not None and every is not None:
        raise UsageError("--frames/--every", "one of them, not both", f"--frames {frames} --every {every}")
    on_page = not (batch or frames is not None or every is not None or strokes is not None or accept is not None)
    page = PageOptions(open_browser=not no_browser, port=port, host=host)
    _check_mode(on_page, page, force=force)
    request = AnnotateRequest(
        session=session,
        annotations=annotations,
        methods=parse_methods(methods),
        frames=parse_frames(frames) if frames is not None else None if every is None else parse_frames(f"::{every}"),
        strokes=tuple(read_strokes(strokes)) if strokes is not None else (),
        strokes_file=strokes,
        accept=None if accept is None else ("all" if accept.strip() == "all" else parse_frames(accept, option="--accept")),
        report=report,
        force=force,
        overwrite=overwrite,
        proposal=ProposalParams(refiner=refiner),
        pipeline=pipeline,
        propagation=PropagationParams() if propagation else None,
    )
    if on_page:
        run_page(request, page)
        return
    began = time.perf_counter()
    outcomes = run_annotate(request)
    _print_summary(request, outcomes, time.perf_counter() - began)


def _check_mode(on_page: bool, page: PageOptions, *, force: bool) -> None:
    """The page's options only with the page, --force only in batch."""
    if on_page and force:
        raise UsageError("--force", "a batch option (--batch, --frames, --every, --strokes, --accept); on the page, "
                         "replacing a reviewed or imported mask is confirmed frame by frame", "--force")
    if not on_page:
        given = [name for name, differs in (("--no-browser", not page.open_browser), ("--port", page.port != 0),
                                            ("--host", page.host != "127.0.0.1")) if differs]
        if given:
            raise UsageError(given[0], "the labelling page only: leave out --batch, --frames, --every, --strokes "
                             "and --accept", given[0])


# --------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------


def run_annotate(request: AnnotateRequest) -> list[AnnotatedFrame]:
    """Carry out `request`; everything is checked before the first mask is written.

    Returns
    -------
    list of AnnotatedFrame
        One per frame processed or accepted, by increasing index.
    """
    reader, times, calib, store, records = _open_inputs(request)
    selected = _selection(request, times)
    accepted = _accepted(request, selected, records, known=times)
    new_strokes = _by_frame(request.strokes)
    _check_rebuildable(new_strokes, records, force=request.force)
    # the inputs checked first (above), then the output, before any frame is processed
    inputs = (request.session, request.strokes_file, *request.pipeline.inputs)
    report = None if request.report is None else check_recording_path(
        request.report, overwrite=request.overwrite, option="--report", inputs=inputs)
    pipeline = _pipeline(request, calib)
    context = _Context(request, store, pipeline, new_strokes, accepted, times, annotated=set(records))
    if report is None:
        return context.run(reader, selected, log=None)
    with recording_file(report, overwrite=request.overwrite, name=f"annotate {store.session_stem}") as rec:
        return context.run(reader, selected, log=AnnotateLog(rec))


# --------------------------------------------------------------------------
# The labelling page
# --------------------------------------------------------------------------


def run_page(request: AnnotateRequest, page: PageOptions) -> list[FrameWork]:
    """Serve the labelling page until Ctrl-C or SIGTERM, then write the work session's report.

    Everything is checked, and the port bound, before the URL is printed.
    Every change on the page is in the store when it is answered; the report
    is written when the server stops (a server killed loses the report, never
    a change).
    """
    labelling, report = open_labelling(request)
    try:
        sock = bind(page.host, page.port)
    except BaseException:
        labelling.close()
        raise
    port = sock.getsockname()[1]
    token = new_token()
    app = create_app(labelling, token=token, host=page.host, port=port)
    url = f"http://{url_host(page.host)}:{port}/?token={token}"
    if not is_loopback(page.host):
        typer.echo(f"warning: --host {page.host} is reachable from other machines: anyone who has the URL can "
                   "change this session's annotations", err=True)
    typer.echo(f"labelling page: {url}")
    typer.echo(f"store: {labelling.store.folder}; stop with Ctrl-C")
    if page.open_browser:
        threading.Thread(target=_open_browser, args=(url,), daemon=True).start()
    try:
        serve(app, sock)
    finally:
        labelling.close()
        sock.close()
    work = labelling.work_log()
    _write_work_report(report, work, labelling, request, name=f"labelling {labelling.store.session_stem}")
    return work


def open_labelling(request: AnnotateRequest) -> tuple[LabellingSession, Path]:
    """The page's session, every input checked, and the report's path, checked too."""
    _, _, calib, store, _ = _open_inputs(request)
    report = check_recording_path(request.report or _default_report(request.session), overwrite=request.overwrite,
                                  option="--report", inputs=(request.session, *request.pipeline.inputs))
    return LabellingSession(request.session, _annotator(request, store, _pipeline(request, calib))), report


def _open_inputs(request: AnnotateRequest):
    """The session (with frames), its calibration, the strokes checked against them, the store and its records.

    The batch and the page check their inputs alike, in this order, before any output.
    """
    reader = SessionReader(request.session)
    times = {index: pair.left_time_ns for index, pair in reader.frame_times().items()}  # no image read
    if not times:
        raise AnnotateError(f"{reader.path} has no frames to annotate")
    calib = session_calibration(reader, request.pipeline.calibration)
    check_strokes_fit(request.strokes, frames=times, shape=calib.image_shape)
    store = AnnotationStore.for_session(request.annotations, request.session)
    records = {record.index: record for record in store.frames()}  # an unreadable index stops us here
    return reader, times, calib, store, records


def _pipeline(request: AnnotateRequest, calib) -> Pipeline:
    return Pipeline(maps=rectification_maps(calib), stereo=request.pipeline.stereo, methods=request.methods,
                    params=request.pipeline.rig_params(calib))


def _annotator(request: AnnotateRequest, store: AnnotationStore, pipeline: Pipeline) -> Annotator:
    calibration = request.pipeline.calibration
    return Annotator(store=store, pipeline=pipeline, methods=request.methods, proposal=request.proposal,
                     propagation=request.propagation, camera_height_m=request.pipeline.camera_height_m,
                     calibration=None if calibration is None else str(calibration))


def _default_report(session: Path) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return session.with_name(f"{session_stem(session)}.labelling-{stamp}.rrd")


def _open_browser(url: str) -> None:
    with contextlib.suppress(Exception):  # no browser here: the printed URL is enough
        webbrowser.open(url)


def _write_work_report(report: Path, work: list[FrameWork], labelling: LabellingSession, request: AnnotateRequest,
                       *, name: str) -> None:
    if not work:
        typer.echo("no frame was changed; no report written")
        return
    with recording_file(report, overwrite=request.overwrite, name=name) as rec:
        log = AnnotateLog(rec)
        for frame in work:
            log.log_work(frame.index, capture_time_ns=frame.time_ns, left=labelling.left_image(frame.index),
                         before=frame.before, status=frame.status, seconds=frame.seconds,
                         touches=[(t.time_ns, t.action, t.mask, t.strokes) for t in frame.touches])
    changes = sum(len(frame.touches) for frame in work)
    typer.echo(f"{len(work)} frame(s) changed ({changes} change(s)); replay the work: rerun {report}")


def _selection(request: AnnotateRequest, times: dict[int, int]) -> tuple[int, ...]:
    """Frames to process: --frames (or --every), else the strokes' frames, else all; strokes' frames always."""
    known = sorted(times)
    if request.frames is not None:
        chosen = set(request.frames.resolve(known))
    elif request.strokes:
        chosen = set()
    elif request.accept:
        chosen = set()  # accepting alone recomputes nothing
    else:
        chosen = set(known)
    return tuple(sorted(chosen | {s.frame for s in request.strokes}))


def _accepted(
    request: AnnotateRequest, selected: Sequence[int], records: dict[int, FrameRecord], *, known: Iterable[int]
) -> set[int]:
    """Frames to mark reviewed (`known`: the session's indices); each must have a mask already or be processed in this run."""
    if request.accept is None:
        return set()
    if request.accept == "all":
        return set(records) | set(selected)
    chosen = request.accept.resolve(sorted(set(records) | set(selected) | set(known)), option="--accept")
    missing = [i for i in chosen if i not in records and i not in selected]
    if missing:
        raise UsageError(
            "--accept", "frames that have a mask or are annotated in this run", ",".join(map(str, missing))
        )
    return set(chosen)


def _by_frame(strokes: Iterable[StrokeRecord]) -> dict[int, list[StrokeRecord]]:
    grouped: dict[int, list[StrokeRecord]] = defaultdict(list)
    for stroke in strokes:
        grouped[stroke.frame].append(stroke)
    return dict(grouped)


def _check_rebuildable(new_strokes: dict[int, list[StrokeRecord]], records: dict[int, FrameRecord], *, force: bool) -> None:
    """Strokes recompute a frame from the detectors: refuse that early, without --force, where the store would.

    The store checks the same rule (:func:`workbench.store.annotations.write_conflict`)
    again inside the transaction that writes, so a mask imported while this
    run is under way is not replaced either.
    """
    foreign = [i for i in new_strokes if i in records and rebuild_conflict(records[i]) is not None]
    if foreign and not force:
        raise AnnotateError(
            f"frame(s) {', '.join(map(str, sorted(foreign)))} hold masks made outside annotate (imported or corrected "
            "in another tool), which strokes cannot rebuild: adding strokes would replace them by a corrected "
            "proposal. Nothing was written; pass --force to do so"
        )


class _Context:
    """The fixed parts of one run, and the frame loop."""

    def __init__(self, request, store, pipeline, new_strokes, accepted, times, *, annotated: set[int]) -> None:
        self.request, self.store, self.pipeline = request, store, pipeline
        self.new_strokes, self.accepted, self.times = new_strokes, accepted, times
        self.annotated = annotated  # frames with a stored mask: the index read once, then this run's writes
        self.annotator = _annotator(request, store, pipeline)

    def run(self, reader: SessionReader, selected: Sequence[int], *, log: AnnotateLog | None) -> list[AnnotatedFrame]:
        outcomes: dict[int, AnnotatedFrame] = {}
        wanted = set(selected)
        images: dict[int, StereoFrame] = {}  # the last few frames read, for the previous frame's image
        if selected:
            with progress_bar("annotating", len(selected)) as (progress, task):
                for frame in reader.frames(start=max(0, selected[0] - PREVIOUS_MAX_GAP), stop=selected[-1] + 1):
                    if frame.index in wanted:
                        outcomes[frame.index] = self._frame(frame, images, log)
                        progress.advance(task)
                    images = {i: f for i, f in images.items() if i >= frame.index - PREVIOUS_MAX_GAP} | {
                        frame.index: frame}
        outcomes.update(self._accept(outcomes))
        return [outcomes[i] for i in sorted(outcomes)]

    def _previous(self, index: int, record: FrameRecord | None, images: dict[int, StereoFrame]) -> Previous | None:
        """The earlier frame that seeds `index` (frames go in order, so one recomputed in this run is stored)."""
        def left_image(earlier: int) -> np.ndarray | None:
            frame = images.get(earlier)
            return None if frame is None else rectify(self.pipeline.maps, frame.left, frame.right)[0]

        return self.annotator.previous_for(index, record, annotated=self.annotated.__contains__, left_image=left_image)

    def _frame(self, frame: StereoFrame, images: dict[int, StereoFrame], log) -> AnnotatedFrame:
        """Keep, or recompute and write, one frame; a write that another run overtook is redone on its record."""
        began = time.perf_counter()
        added = self.new_strokes.get(frame.index, [])
        if not added:
            return self._frame_attempts(frame, images, log, added, began)
        with self.store.frame_lock(frame.index):  # concurrent stroke runs on this frame take turns
            return self._frame_attempts(frame, images, log, added, began)

    def _frame_attempts(self, frame: StereoFrame, images, log, added: list[StrokeRecord], began: float) -> AnnotatedFrame:
        products = prepared = None
        for _ in range(MERGE_ATTEMPTS):
            record = self.store.get(frame.index)
            if record is not None and record.status in PROTECTED_STATUSES and not added and not self.request.force:
                mask = self.store.read_mask(frame.index)
                if log is not None:
                    log.log_kept(frame, self.pipeline.maps, mask, status=record.status.value)
                return _outcome(frame.index, Action.KEPT, record, mask, began)
            if added and not self.request.force and rebuild_conflict(record) is not None:
                raise AnnotationConflictError(rebuild_conflict(record) + " (it changed while this run was under way)",
                                              index=frame.index)
            if products is None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", FreepathWarning)  # a detector that sees nothing just seeds nothing
                    products = self.pipeline.process(frame)
                prepared = Preparation(products)  # kept across merges, shared with the report's proposal without strokes
            # Strokes accumulate: this run's go after whatever the store holds now, another run's included.
            strokes = stored_strokes(record) + list(added)
            check_point_count(sum(len(s.points_xy) for s in strokes), f"frame {frame.index}'s strokes, stored and new")
            previous = self._previous(frame.index, record, images)
            proposal = self.annotator.propose(products, previous, strokes, prepared=prepared)
            try:
                record = self.annotator.write(
                    frame.index, frame.left_time_ns, frame.source_name, proposal, previous, strokes,
                    force=self.request.force, expected_version=None if record is None else record.version)
            except StaleRecordError:
                continue  # another run wrote this frame meanwhile: merge with its record and recompute
            self.annotated.add(frame.index)
            if log is not None:
                unstroked = self.annotator.propose(products, previous, [], prepared=prepared) if strokes else proposal
                log.log_frame(frame, products.left, unstroked, proposal, strokes, status=record.status.value)
            action = Action.EDITED if strokes else Action.PROPOSED
            return _outcome(frame.index, action, record, proposal.mask, began)
        raise AnnotateError(
            f"frame {frame.index} of {self.store.folder} was changed by other runs {MERGE_ATTEMPTS} times while this "
            "run recomputed it; its strokes were not written. Run the command again"
        )

    def _accept(self, outcomes: dict[int, AnnotatedFrame]) -> dict[int, AnnotatedFrame]:
        """Mark the accepted frames reviewed, all in one transaction or none.

        Each must still be at the version this run wrote or read, and its mask
        file must be there; otherwise nothing is accepted.
        """
        if not self.accepted:
            return {}
        began = time.perf_counter()
        records = {index: self.store.get(index) for index in sorted(self.accepted)}
        missing = [i for i, r in records.items() if r is None]
        if missing:
            raise AnnotateError(f"--accept: frames {missing[:10]} have no mask in {self.store.folder}; nothing was accepted")
        masks = {index: self.store.read_mask(index) for index in records}  # a missing or broken mask stops it here
        with self.store.transaction() as txn:
            for index, record in records.items():
                if record.status is not FrameStatus.REVIEWED:
                    txn.set_status(index, FrameStatus.REVIEWED, expected_version=record.version)
        done = {**records, **txn.records}
        seconds = (time.perf_counter() - began) / max(1, len(records))
        accepted = {}
        for index, record in done.items():
            earlier = outcomes.get(index)
            action = Action.ACCEPTED  # what the frame is now: its summary counts it as accepted
            outcome = _outcome(index, action, record, masks[index], time.perf_counter() - seconds)
            accepted[index] = outcome if earlier is None else dataclasses.replace(
                outcome, seconds=earlier.seconds + seconds)
        return accepted


def _outcome(index: int, action: Action, record: FrameRecord, mask: np.ndarray, began: float) -> AnnotatedFrame:
    labelled = mask != 255
    free = float(np.count_nonzero(mask == 1) / max(1, np.count_nonzero(labelled)))
    return AnnotatedFrame(index=index, action=action, status=record.status, strokes=len(record.strokes),
                        free_fraction=free, seconds=time.perf_counter() - began)



# --------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------


def _print_summary(request: AnnotateRequest, outcomes: list[AnnotatedFrame], seconds: float) -> None:
    console = Console()
    table = Table(title=f"annotate {request.session.name}")
    for column in ("frame", "done", "status", "strokes", "free %", "s"):
        table.add_column(column, justify="right" if column != "done" and column != "status" else "left")
    for o in outcomes:
        table.add_row(str(o.index), o.action.value, o.status.value, str(o.strokes), f"{100 * o.free_fraction:.1f}",
                      f"{o.seconds:.2f}")
    console.print(table)
    counts = {action: sum(o.action is action for o in outcomes) for action in Action}
    store = AnnotationStore.for_session(request.annotations, request.session)
    typer.echo(
        f"{len(outcomes)} frame(s) in {store.folder} ({', '.join(f'{n} {a.value}' for a, n in counts.items() if n)}), "
        f"{seconds:.1f} s"
    )
    if request.report is not None:
        typer.echo(f"review: rerun {request.report}")

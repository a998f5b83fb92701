"""``workbench tune``: adjust detector settings to a session's ground truth (the fuzzy paper's section 5.1).

Ortigosa & Morillas adjusted their parameters by hand in an iterative way:
each parameter starts from an initial value; then, one parameter at a time,
its values are tried and the best one (the lowest mean square error over the
training images) is kept; the global performance is evaluated and the round
is repeated until it converges. ``workbench tune`` does exactly that,
automatically, over the search space each detector was registered with
(``freepath.get_method(name).search_space``; :func:`search_space`):

* the session's annotated frames are split, by a seeded random draw, into
  training frames and frames held apart (``--holdout``, 30 %);
* the disparity of every frame is computed once, with the pipeline of
  ``workbench detect``; only the detectors run again for each trial;
* for each method, coordinate descent: for each of its tunable fields in
  turn, every value of the field's grid is tried with the others fixed and
  the best is kept if it improves the objective (mean MSE over the training
  frames, or mean PACC, by the definitions of :mod:`freepath.metrics`, which
  an empty detection cannot win: :func:`objective_value`); rounds repeat
  until a whole round changes nothing (or ``--max-rounds``);
* the objective on the held-apart frames is reported before and after, and
  the settings are written as a parameter file (:mod:`workbench.store.params_file`)
  that detect, compare and annotate accept with ``--params``.

Each frame is scored on its own (no plane tracking, no temporal
smoothing): the training frames are not consecutive. See docs/tune.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import freepath
from freepath import metrics
from freepath.errors import FreepathWarning, InvalidParameterError
from freepath.stereo import StereoParams, rectification_maps

from workbench.store.files import check_output
from workbench.store.annotations import AnnotationStore
from workbench.scoring import TRUTH_STATUSES, NoAnnotationsError, no_ground_truth_message
from freepath.detectors import value_grid
from freepath.rig import RigParams
from workbench.pipeline import DENOISE_SUFFIX, MethodSpec, Pipeline, denoised_disparity, grey_image
from workbench.store.session import session_calibration
from workbench.errors import UsageError, WorkbenchError
from workbench.commands._options import (
    PipelineOptions, frames_option, methods_option, parse_frames, parse_methods, pipeline_options, session_frame_indices,
)
from workbench.store.params_file import ParamsFile, write_params_file
from workbench.store.session import SessionReader


class Objective(str, enum.Enum):
    """What tuning optimises, over the training frames."""

    MSE = "mse"  # mean square error of the certainty, minimised (the fuzzy paper's)
    PACC = "pacc"  # (precision + accuracy) / 2 of the decision, maximised (the linear paper's)

    @property
    def minimise(self) -> bool:
        """Lower is better (MSE), or higher is (PACC)."""
        return self is Objective.MSE


class TooFewFramesError(WorkbenchError):
    """Too few annotated frames to split into training and held-apart frames."""

    exit_code = 3


# --------------------------------------------------------------------------
# The search space
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Tunable:
    """One tunable field of a method's settings and an even grid of values tried.

    Attributes
    ----------
    field : str
        A top-level scalar field of the method's settings dataclass.
    low, high, step : float
        The grid ``low, low + step, ..., high`` (ints for an int field).
    """

    field: str
    low: float
    high: float
    step: float

    def grid(self, kind: type) -> list[float | int]:
        """The values tried, of the field's type (:func:`freepath.value_grid`)."""
        return list(value_grid(self.low, self.high, self.step, integer=kind is int))


@dataclass(frozen=True)
class Candidates:
    """One field of a registered search space and the values tried, in order."""

    field: str
    values: tuple[object, ...]

    def grid(self, kind: type | None = None) -> list[object]:
        """The values tried (as registered, whatever the field's type)."""
        return list(self.values)


def search_space(name: str) -> tuple[Candidates, ...]:
    """The fields tuned of detector `name`, with their values: its registered ``search_space`` (empty: not tunable)."""
    return tuple(Candidates(field, tuple(values)) for field, values in freepath.get_method(name).search_space.items())


def tunable_methods() -> tuple[str, ...]:
    """The registered detectors with a search space, in registration order."""
    return tuple(name for name in freepath.method_names() if freepath.get_method(name).tunable)


# --------------------------------------------------------------------------
# The frames
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TuningFrame:
    """One annotated frame, computed once: the detectors' inputs and the ground truth."""

    index: int
    disparity: np.ndarray  # (H, W) float32, px, NaN = invalid
    grey: np.ndarray  # (H, W) uint8, the rectified left image
    labels: np.ndarray  # (H, W) uint8, 0 not free, 1 free, 255 ignore
    denoised: np.ndarray | None = None  # `disparity` denoised, for NAME:denoise methods (None: not asked for)


def split_frames(indices: Sequence[int], *, holdout: float, seed: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(training, held apart)`` frame indices, each sorted, by a seeded random permutation.

    ``round(holdout * n)`` frames are held apart, at least 1 and leaving at least 1 for training.
    """
    ordered = sorted(indices)
    if len(ordered) < 2:
        raise TooFewFramesError(
            f"tuning needs at least 2 annotated frames (training and held apart); found {len(ordered)}"
        )
    n_held = min(len(ordered) - 1, max(1, int(round(holdout * len(ordered)))))
    permuted = np.random.default_rng(seed).permutation(len(ordered))
    held = sorted(ordered[i] for i in permuted[:n_held])
    train = sorted(ordered[i] for i in permuted[n_held:])
    return tuple(train), tuple(held)


def objective_value(scores: Sequence[metrics.FrameMetrics], objective: Objective) -> float:
    """The objective over frames: the mean of its per-frame measure (:func:`freepath.metrics.summarize`).

    Parameters
    ----------
    scores : sequence of FrameMetrics
        One per frame, at least one.
    objective : Objective

    Returns
    -------
    float
        The mean MSE or the mean PACC over the frames where it is defined; NaN when it is defined in
        none.

    Notes
    -----
    Which frames a measure is defined on depends on their ground truth alone (no labelled pixel;
    for PACC, no pixel labelled free), never on the detection: a frame with free path where nothing
    is detected free has precision 0 and PACC half its accuracy, so it lowers the mean instead of
    dropping out of it, and an empty detection cannot beat one that finds free path (Ortigosa et
    al. 2010, Sect. 4.1: the mean PACC over the training images; Ortigosa & Morillas 2014,
    Sect. 5.1: the mean square error).
    """
    return metrics.summarize(scores).mean[objective.value]


def score(
    name: str, settings: object, frames: Sequence[TuningFrame], objective: Objective, *, denoise: bool = False
) -> float:
    """:func:`objective_value` over `frames` for detector `name` with `settings`.

    The decision is the method's ``free & roi``, as ``workbench compare`` scores it; with `denoise`
    the detector sees each frame's denoised disparity (``NAME:denoise``). Returns NaN when no
    frame has a value (e.g. no labelled pixel).
    """
    scores = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in frames:
            disparity = frame.denoised if denoise else frame.disparity
            result = freepath.detect(name, disparity, params=settings, image=frame.grey)
            scores.append(metrics.frame_metrics(result.certainty, frame.labels, free=result.free & result.roi))
    return objective_value(scores, objective)


# --------------------------------------------------------------------------
# Coordinate descent
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundReport:
    """What one round of coordinate descent did.

    Attributes
    ----------
    round : int
        1 for the first round.
    before, after : float
        The objective on the training frames at the start and at the end of the round (NaN: no value).
    changed : dict
        ``{field: (value before the round, value after)}`` of the fields the round changed; empty when
        it changed nothing (the descent has converged).
    evaluations : int
        Settings scored in the round.
    """

    round: int
    before: float
    after: float
    changed: dict[str, tuple[object, object]]
    evaluations: int


@dataclass(frozen=True)
class MethodTuning:
    """The outcome of tuning one method.

    Attributes
    ----------
    method : str
    before, after : object
        Its settings at the start and at the end.
    train_before, train_after, held_before, held_after : float
        The objective on the training and the held-apart frames.
    rounds : int
        Rounds of coordinate descent run (the last changed nothing, unless stopped by the limit).
    evaluations : int
        Settings scored on the training frames.
    denoise : bool
        Tuned on the denoised disparity (``NAME:denoise``).
    """

    method: str
    before: object
    after: object
    train_before: float
    train_after: float
    held_before: float
    held_after: float
    rounds: int
    evaluations: int
    denoise: bool = False

    @property
    def label(self) -> str:
        """As ``--methods`` named it: ``fuzzy`` or ``fuzzy:denoise``."""
        return f"{self.method}:{DENOISE_SUFFIX}" if self.denoise else self.method

    def changed(self) -> dict[str, tuple[object, object]]:
        """The tuned fields whose value changed: ``{field: (before, after)}``."""
        return {
            t.field: (getattr(self.before, t.field), getattr(self.after, t.field))
            for t in search_space(self.method)
            if getattr(self.before, t.field) != getattr(self.after, t.field)
        }


def coordinate_descent(
    start: object,
    space: Sequence[Tunable],
    evaluate: Callable[[object], float],
    *,
    minimise: bool,
    max_rounds: int,
    on_round: Callable[[RoundReport], None] | None = None,
    on_candidate: Callable[[], None] | None = None,
) -> tuple[object, float, int, int]:
    """Tune `start`'s fields in `space` one at a time over their grids, round after round.

    Parameters
    ----------
    start : frozen dataclass
        The initial settings.
    space : sequence of Tunable
    evaluate : callable
        Settings -> objective (NaN counts as the worst).
    minimise : bool
        Lower is better (MSE) or higher is (PACC).
    max_rounds : int
        Stop after this many rounds even if the last changed something.
    on_round : callable, optional
        Called with a :class:`RoundReport` at the end of every round.
    on_candidate : callable, optional
        Called once per grid value of every round, scored or skipped (the current value, a value the
        settings refuse), so that a progress bar over ``rounds x sum(grid sizes)`` moves evenly.

    Returns
    -------
    (best settings, best objective, rounds run, evaluations)

    Notes
    -----
    A candidate replaces the current value only when strictly better, so
    that ties keep the initial value and the descent ends. Candidates the
    settings class refuses (e.g. a combination out of range) are skipped.
    """
    sign = 1.0 if minimise else -1.0

    def cost(settings) -> float:
        value = evaluate(settings)
        return sign * value if math.isfinite(value) else math.inf

    def objective(c: float) -> float:
        return sign * c if math.isfinite(c) else math.nan

    hints = {t.field: _field_kind(type(start), t.field) for t in space}
    best, best_cost, evaluations, rounds = start, cost(start), 1, 0
    while rounds < max_rounds:
        rounds += 1
        improved = False
        round_start, round_cost, round_evaluations = best, best_cost, evaluations
        for tunable in space:
            for value in tunable.grid(hints[tunable.field]):
                if on_candidate is not None:
                    on_candidate()
                if value == getattr(best, tunable.field):
                    continue
                try:
                    candidate = dataclasses.replace(best, **{tunable.field: value})
                except InvalidParameterError:
                    continue
                candidate_cost = cost(candidate)
                evaluations += 1
                if candidate_cost < best_cost:
                    best, best_cost, improved = candidate, candidate_cost, True
        if on_round is not None:
            changed = {
                t.field: (getattr(round_start, t.field), getattr(best, t.field))
                for t in space
                if getattr(round_start, t.field) != getattr(best, t.field)
            }
            on_round(RoundReport(rounds, objective(round_cost), objective(best_cost), changed, evaluations - round_evaluations))
        if not improved:
            break
    return best, objective(best_cost), rounds, evaluations


def tune_method(
    name: str,
    start: object,
    train: Sequence[TuningFrame],
    held: Sequence[TuningFrame],
    *,
    objective: Objective,
    max_rounds: int,
    on_round: Callable[[RoundReport], None] | None = None,
    on_candidate: Callable[[], None] | None = None,
    denoise: bool = False,
) -> MethodTuning:
    """Coordinate descent of method `name` from `start` on `train`, evaluated on `held` before and after.

    `on_round` and `on_candidate` are passed to :func:`coordinate_descent` (a line per round, a progress bar);
    with `denoise` the detector runs on the denoised disparity.
    """
    train_before: list[float] = []

    def evaluate(settings: object) -> float:
        value = score(name, settings, train, objective, denoise=denoise)
        if settings is start and not train_before:
            train_before.append(value)  # the descent scores the start first: not scored again for the report
        return value

    best, train_after, rounds, evaluations = coordinate_descent(
        start, search_space(name), evaluate, minimise=objective.minimise, max_rounds=max_rounds,
        on_round=on_round, on_candidate=on_candidate,
    )
    return MethodTuning(
        method=name, before=start, after=best,
        train_before=train_before[0] if train_before else evaluate(start), train_after=train_after,
        held_before=score(name, start, held, objective, denoise=denoise),
        held_after=score(name, best, held, objective, denoise=denoise),
        rounds=rounds, evaluations=evaluations, denoise=denoise,
    )


def _field_kind(settings_type: type, field: str) -> type:
    import typing

    hint = typing.get_type_hints(settings_type)[field]
    return int if hint is int else float


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


@pipeline_options()
def tune(
    session: Path = typer.Argument(..., help="Session with ground truth (.mcap), e.g. recordings/walk.mcap."),
    output: Path = typer.Option(..., "-o", "--output", help="Parameter file to write (.json), e.g. params/walk.json."),
    methods: str = methods_option(
        f"Detectors to tune, each once (those with a search space: {', '.join(tunable_methods())})", default=None
    ),
    frames: str | None = frames_option("Frame indices whose ground truth tuning uses", default="every frame with ground truth"),
    annotations: Path = typer.Option(Path("annotations"), "--annotations", help="Root of the annotation store."),
    objective: Objective = typer.Option(
        Objective.MSE, "--objective", case_sensitive=False, help="Minimise mean MSE or maximise mean PACC."
    ),
    holdout: float = typer.Option(0.3, "--holdout", help="Share of the annotated frames held apart from the training."),
    seed: int = typer.Option(0, "--seed", help="Seed of the training / held-apart split."),
    max_rounds: int = typer.Option(10, "--max-rounds", min=1, help="Most rounds of coordinate descent per method."),
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
) -> None:
    """Adjust detector settings to a session's ground truth by coordinate descent (fuzzy paper, section 5.1).

    The annotated frames (imported, reviewed or edited) in
    ANNOTATIONS/<session stem>/ are split into training and held-apart
    frames; each method's tunable settings are improved one at a time on the
    training frames until a round changes nothing; the objective on the
    held-apart frames is reported before and after, and the settings are
    written to OUTPUT for `--params`. A line per round says what it changed;
    a progress bar on stderr (in a terminal) counts the detector runs.
    --params FILE is the settings to start from (default: the rig's);
    NAME:denoise tunes NAME on the denoised disparity. See docs/tune.md.
    """
    specs = _tunable_methods(methods)
    selection = None if frames is None else parse_frames(frames)
    if not (math.isfinite(holdout) and 0.0 < holdout < 1.0):
        raise UsageError("--holdout", "a share of the frames in (0, 1), e.g. 0.3", holdout)
    if output.suffix.lower() != ".json":
        raise UsageError("-o/--output", "a parameter file name ending in .json, e.g. params/walk.json", str(output))
    start = pipeline.params
    reader = SessionReader(session)
    calib = session_calibration(reader, pipeline.calibration)
    rig = pipeline.rig_params(calib)
    store = AnnotationStore.for_session(annotations, session)
    indices = [record.index for record in store.frames() if record.status in TRUTH_STATUSES]
    if not indices:
        raise NoAnnotationsError(no_ground_truth_message(session, store, TRUTH_STATUSES))
    if selection is not None:
        chosen = set(selection.resolve(session_frame_indices(reader)))
        indices = [index for index in indices if index in chosen]
        if not indices:
            raise NoAnnotationsError(f"--frames {selection.text} picks no frame of {session} with ground truth in {store.folder}")
    train_indices, held_indices = split_frames(indices, holdout=holdout, seed=seed)
    # the inputs checked first, then the output: never one of them (e.g. --params FILE -o FILE
    # --overwrite) nor a file of an annotation store; a missing folder is made
    check_output(output, overwrite=overwrite, suffixes=(".json",), inputs=(session, *pipeline.inputs))
    began = time.perf_counter()
    with _progress() as bar:
        frames = _load_frames(reader, store, calib, rig, indices, pipeline.stereo, bar=bar,
                              denoise=any(s.denoise for s in specs))
        train = [frames[i] for i in train_indices]
        held = [frames[i] for i in held_indices]
        outcomes = [
            _tune_with_progress(s.base, rig.for_method(s.base), train, held, objective=objective,
                                max_rounds=max_rounds, bar=bar, denoise=s.denoise)
            for s in specs
        ]
    tuned = ParamsFile(methods=_overrides(rig, outcomes, start), source=str(output))
    write_params_file(output, tuned, overwrite=overwrite)
    _print_report(outcomes, objective, train_indices, held_indices)
    typer.echo(
        f"wrote {output}: {', '.join(s.label for s in specs)} tuned on {len(train)} frame(s), {len(held)} held apart, "
        f"{time.perf_counter() - began:.1f} s; use it with `--params {output}`"
    )


def _tunable_methods(text: str) -> tuple[MethodSpec, ...]:
    """--methods' specs, each a detector with a search space, each detector once (a parameter file holds one
    set of settings per detector)."""
    specs = parse_methods(text)  # unknown names list the registered detectors
    if len({s.base for s in specs}) != len(specs):
        raise UsageError("--methods", "each detector once (a parameter file holds one set of settings per detector)", text)
    for name in (s.base for s in specs):
        if not freepath.get_method(name).tunable:
            raise UsageError(
                "--methods",
                f"detectors with a search space ({name} was registered without one, so it cannot be tuned): "
                f"{', '.join(tunable_methods())}",
                text,
            )
    return specs


def _load_frames(
    reader, store, calib, rig: RigParams, indices, stereo: StereoParams, *, bar: _Bar | None = None,
    denoise: bool = False,
) -> dict[int, TuningFrame]:
    """Each annotated frame's disparity (computed once; with `denoise` also denoised), grey image and labels;
    `bar` counts the frames."""
    pipeline = Pipeline(maps=rectification_maps(calib), stereo=stereo, methods=(), params=rig)
    wanted, frames = set(indices), {}
    task = None if bar is None else bar.progress.add_task("disparity of the annotated frames", total=len(wanted))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames(start=min(indices), stop=max(indices) + 1):
            if frame.index not in wanted:
                continue
            products = pipeline.process(frame)
            labels = store.read_mask(frame.index)
            if labels.shape != products.disparity.shape:
                raise UsageError("--annotations", f"masks of the session's frame size {products.disparity.shape}", labels.shape)
            denoised = denoised_disparity(products.disparity, products.kept) if denoise else None
            frames[frame.index] = TuningFrame(frame.index, products.disparity, grey_image(products.left), labels, denoised)
            if bar is not None:
                bar.progress.advance(task)
    if bar is not None:
        bar.progress.remove_task(task)
    missing = sorted(wanted - set(frames))
    if missing:
        raise NoAnnotationsError(f"{store.folder} has ground truth of frame {missing[0]}, which {reader.path} does not have")
    return frames


class _Bar:
    """A rich progress bar on stderr (silent when stderr is not a terminal), and lines printed beside it."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self._live = progress.console.is_terminal

    def line(self, text: str) -> None:
        """`text` on stdout; above the bar when it is shown and stdout is the same terminal (no torn bar)."""
        if self._live and sys.stdout.isatty():
            self.progress.console.print(text, markup=False, highlight=False, soft_wrap=True)
        else:
            typer.echo(text)


@contextlib.contextmanager
def _progress() -> Iterator[_Bar]:
    """As ``workbench detect``'s bar; stdout is not redirected through it, so that lines stay on stdout."""
    console = Console(stderr=True)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not console.is_terminal, transient=True,
                  redirect_stdout=False) as progress:
        yield _Bar(progress)


def _tune_with_progress(
    name: str, start: object, train: Sequence[TuningFrame], held: Sequence[TuningFrame], *,
    objective: Objective, max_rounds: int, bar: _Bar, denoise: bool = False,
) -> MethodTuning:
    """:func:`tune_method` with a progress bar over its detector runs and a line per round.

    The bar counts training frames x grid values x rounds, up to ``--max-rounds`` (the descent's
    worst case; it is removed when a round changes nothing, short of its end).
    """
    per_round = sum(len(t.grid(_field_kind(type(start), t.field))) for t in search_space(name))
    total = len(train) * per_round * max_rounds
    label = f"{name}:{DENOISE_SUFFIX}" if denoise else name
    task = bar.progress.add_task(f"tuning {label}, round 1 of at most {max_rounds}", total=total)

    def report(done: RoundReport) -> None:
        if done.changed:
            changes = ", ".join(f"{k} {_short(a)} -> {_short(b)}" for k, (a, b) in done.changed.items())
            what = f"changed {changes}" + ("; stopped at --max-rounds" if done.round == max_rounds else "")
        else:
            what = "nothing changed: converged"
        bar.line(
            f"{label} round {done.round}: training {objective.value} {done.before:.4f} -> {done.after:.4f}; "
            f"{what} ({done.evaluations} setting(s) tried)"
        )
        bar.progress.update(task, description=f"tuning {label}, round {done.round + 1} of at most {max_rounds}")

    outcome = tune_method(
        name, start, train, held, objective=objective, max_rounds=max_rounds, on_round=report,
        on_candidate=lambda: bar.progress.advance(task, len(train)), denoise=denoise,
    )
    bar.progress.remove_task(task)  # done: its lines above say how it went
    return outcome


def _overrides(rig: RigParams, outcomes: Sequence[MethodTuning], start: Path | None) -> dict[str, dict[str, object]]:
    """The parameter file: the starting file's overrides, then every tuned field of each tuned method."""
    methods: dict[str, dict[str, object]] = {}
    if start is not None:
        from workbench.store.params_file import read_params_file

        methods = {name: dict(fields) for name, fields in read_params_file(start).methods.items()}
    for outcome in outcomes:
        fields = methods.setdefault(outcome.method, {})
        fields.update({t.field: getattr(outcome.after, t.field) for t in search_space(outcome.method)})
    return methods


def _print_report(outcomes: Sequence[MethodTuning], objective: Objective, train, held) -> None:
    better = "lower" if objective.minimise else "higher"
    table = Table(title=f"mean {objective.value} ({better} is better): {len(train)} training, {len(held)} held-apart frame(s)")
    for column in ("method", "train before", "train after", "held apart before", "held apart after", "rounds", "changed"):
        table.add_column(column, justify="left" if column in ("method", "changed") else "right")
    for o in outcomes:
        changed = ", ".join(f"{k} {_short(a)} -> {_short(b)}" for k, (a, b) in o.changed().items()) or "nothing"
        table.add_row(
            o.label, f"{o.train_before:.4f}", f"{o.train_after:.4f}", f"{o.held_before:.4f}", f"{o.held_after:.4f}",
            str(o.rounds), changed,
        )
    Console(width=160).print(table)


def _short(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)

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
* a numeric field whose best value is the first or last of its grid has the
  grid widened beyond that edge by the grid's own step, while that improves
  the objective, the settings accept the value and ``--widen-steps`` allows
  (:func:`descend`, :class:`GridEdge`); the report says which fields were
  widened and which still sit on an edge or on a validity bound;
* the objective, MaxF and mean IoU on the training and the held-apart frames
  are reported before and after, with a verdict per method: its gain *holds*
  when the tuned settings are better on both; the settings are written as a
  parameter file (:mod:`workbench.store.params_file`) that detect, compare and
  annotate accept with ``--params`` (with ``--require-held-gain``, a method
  whose gain does not hold keeps its starting settings there).

Each frame is scored on its own (no plane tracking, no temporal
smoothing): the training frames are not consecutive. With ``--workers`` or
``--scheduler`` (:mod:`workbench.engine`) each chunk of annotated frames is
computed on a Dask worker and stays there (:class:`FrameSet`); all the values
of a field's grid are scored at once where the frames are, and only per-frame
scores come back, reduced in frame order here: the parameter file is byte for
byte a serial run's. See docs/tune.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import json
import math
import sys
import time
import types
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
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.stereo import StereoParams, rectification_maps

from workbench.store import locations
from workbench.store.annotations import AnnotationStore
from workbench.scoring import (
    TRUTH_STATUSES, MissingFrameError, NoAnnotationsError, annotation_root, frame_histograms, no_ground_truth_message,
    pooled_curve, truth_pngs,
)
from freepath.detectors import value_grid
from freepath.rig import RigParams
from workbench.pipeline import DENOISE_SUFFIX, MethodSpec, Pipeline, denoised_disparity, grey_image
from workbench.store.session import session_calibration
from workbench.errors import UsageError, WorkbenchError
from workbench.commands._options import (
    SCHEDULER_OPTION, WORKERS_OPTION, PipelineOptions, engine_choice, frames_option, methods_option, parse_frames,
    parse_methods, pipeline_options, session_frame_indices,
)
from workbench.engine import Chunk, Engine, chunk_size, cut_chunks, open_engine, png_array, worker_cached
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
    rows = trial_scores(Trial(name, settings, denoise=denoise), frames)
    return objective_value([row.scores for row in rows], objective)


@dataclass(frozen=True)
class Assessment:
    """How one method's settings do on a set of frames, as ``workbench compare`` scores them.

    Attributes
    ----------
    objective : float
        :func:`objective_value` of the tuning objective (NaN: defined on no frame).
    max_f : float
        KITTI MaxF of the certainty, pooled over the frames' labelled pixels, 256 thresholds
        (:class:`freepath.metrics.CurveAccumulator`); NaN when no pixel is labelled free.
    iou, fpr : float
        Mean over the frames of the decision's IoU and false-positive rate (NaN frames left out).
    """

    objective: float
    max_f: float
    iou: float
    fpr: float

    def as_json(self) -> dict[str, float | None]:
        """The four figures, NaN as None (JSON has no NaN)."""
        return {k: (v if math.isfinite(v) else None) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def of(cls, rows: Sequence[FrameScore], objective: Objective) -> Assessment:
        """The figures of per-frame scores taken with ``curve`` (:class:`Trial`), reduced in frame order."""
        histograms = np.zeros((2, metrics.KITTI_N_THRESHOLDS), dtype=np.int64)
        for row in rows:
            histograms += row.histograms  # integer counts: the pooled curve of any split of the frames
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FreepathWarning)  # no pixel labelled free: MaxF NaN, shown as such
            max_f = pooled_curve(histograms).max_f
        mean = metrics.summarize([row.scores for row in rows]).mean
        return cls(objective=mean[objective.value], max_f=float(max_f), iou=mean["iou"], fpr=mean["fpr"])


def assess(
    name: str, settings: object, frames: Sequence[TuningFrame], objective: Objective, *, denoise: bool = False
) -> Assessment:
    """The objective (as :func:`score`), MaxF, mean IoU and mean FPR of `settings` on `frames`."""
    return Assessment.of(trial_scores(Trial(name, settings, denoise=denoise, curve=True), frames), objective)


@dataclass(frozen=True)
class Trial:
    """One setting of a detector to score on frames: what a worker is sent, a few hundred bytes.

    Attributes
    ----------
    name : str
        A registered detector.
    settings : frozen dataclass
        Its settings.
    denoise : bool
        On each frame's denoised disparity (``NAME:denoise``).
    curve : bool
        Also each frame's histograms of the KITTI curve (MaxF, :class:`Assessment`).
    """

    name: str
    settings: object
    denoise: bool = False
    curve: bool = False


@dataclass(frozen=True, eq=False)
class FrameScore:
    """One frame's scores under one :class:`Trial`; small, so that it travels from a worker.

    Attributes
    ----------
    scores : FrameMetrics
        :func:`freepath.metrics.frame_metrics` of the decision ``free & roi``.
    histograms : (2, 256) int64 ndarray or None
        With ``curve``: the labelled-free (row 0) and not-free (row 1) pixels in each certainty bin
        (:func:`workbench.scoring.frame_histograms`); else None.
    """

    scores: metrics.FrameMetrics
    histograms: np.ndarray | None = None


def trial_scores(trial: Trial, frames: Sequence[TuningFrame]) -> list[FrameScore]:
    """`trial` scored on each of `frames`, in order, as ``workbench compare`` scores a frame."""
    rows = []
    for frame, result in _detections(trial.name, trial.settings, frames, denoise=trial.denoise):
        scores = metrics.frame_metrics(result.certainty, frame.labels, free=result.free & result.roi)
        rows.append(FrameScore(scores, frame_histograms(result.certainty, frame.labels) if trial.curve else None))
    return rows


def _detections(name: str, settings: object, frames: Sequence[TuningFrame], *, denoise: bool):
    """``(frame, detection)`` of each frame, the detectors' warnings silenced (a frame's own business here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in frames:
            disparity = frame.denoised if denoise else frame.disparity
            yield frame, freepath.detect(name, disparity, params=settings, image=frame.grey)


# --------------------------------------------------------------------------
# Where the frames live: in this process, or kept on the Dask workers
# --------------------------------------------------------------------------


#: Most annotated frames per chunk (fewer when there are few frames for the workers).
CHUNK_FRAMES = 4


class FrameSet:
    """The annotated frames of a tuning run, in chunks, wherever they were computed.

    In this process (a serial run, or frames given as a list: :meth:`in_memory`), each chunk's
    :class:`TuningFrame` list is held here. On a Dask cluster (:meth:`load`), each chunk's list
    stays on the worker that computed it, a future per chunk (their disparities are the bulk of
    the data); only :class:`FrameScore` lists come back, and a worker lost has its chunks
    recomputed from their task. :meth:`scores` gives the same numbers either way, in frame order.
    """

    def __init__(self, chunks: Sequence[Chunk], parts: Sequence, *, engine: Engine | None = None,
                 wanted: frozenset[int] | None = None) -> None:
        # what travels with each scoring task: the chunk without its ground truth (the part holds it)
        self._chunks = tuple(dataclasses.replace(c, payload=None) for c in chunks)
        self._parts = tuple(parts)
        self._engine = engine
        self._wanted = wanted

    @classmethod
    def in_memory(cls, frames: Sequence[TuningFrame]) -> FrameSet:
        """`frames`, in their order, held in this process."""
        frames = list(frames)
        chunks = [Chunk("frames in memory", 0, tuple(f.index for f in frames))] if frames else []
        return cls(chunks, [frames] if frames else [])

    @classmethod
    def load(cls, engine: Engine, chunks: Sequence[Chunk], loading: Loading, *,
             on_done: Callable[[Chunk], None] | None = None) -> FrameSet:
        """Each chunk's :func:`load_chunk` on `engine`, kept where it was computed; `on_done` told of each chunk.

        Raises
        ------
        ChunkFailedError
            A chunk could not be loaded; it is named (session and frames), and nothing more is computed.
        """
        return cls(chunks, engine.keep(chunks, functools.partial(load_chunk, loading), on_done=on_done),
                   engine=engine)

    @property
    def indices(self) -> tuple[int, ...]:
        """The frame indices of the set, in order."""
        return tuple(i for chunk in self._chunks for i in chunk.frames if self._wanted is None or i in self._wanted)

    def __len__(self) -> int:
        return len(self.indices)

    def subset(self, indices: Sequence[int]) -> FrameSet:
        """The frames of the set whose index is in `indices` (their data not copied, nor moved)."""
        wanted = frozenset(int(i) for i in indices)
        return FrameSet(self._chunks, self._parts, engine=self._engine,
                        wanted=wanted if self._wanted is None else wanted & self._wanted)

    def scores(self, trials: Sequence[Trial]) -> list[list[FrameScore]]:
        """Per trial, the :class:`FrameScore` of every frame of the set in frame order.

        Every chunk scores all `trials` in one task, on the worker that holds its frames: the trials
        are independent, so that they run in parallel over the chunks.
        """
        trials = tuple(trials)
        picked = [(c, p) for c, p in zip(self._chunks, self._parts)
                  if self._wanted is None or not self._wanted.isdisjoint(c.frames)]
        if not picked:
            return [[] for _ in trials]
        chunks, parts = zip(*picked)
        if self._engine is None:  # frames given in memory: scored here, as score() and assess() do
            per_chunk = [_chunk_scores(chunk, part, trials, self._wanted) for chunk, part in picked]
        else:
            per_chunk = self._engine.each(chunks, parts, _chunk_scores, trials, self._wanted)
        return [[row for rows in per_chunk for row in rows[t]] for t in range(len(trials))]

    def objectives(self, name: str, settings: Sequence[object], objective: Objective, *,
                   denoise: bool = False) -> list[float]:
        """:func:`score` of each of `settings` on the set, all at once."""
        per_trial = self.scores([Trial(name, s, denoise=denoise) for s in settings])
        return [objective_value([row.scores for row in rows], objective) for rows in per_trial]

    def assessments(self, name: str, settings: Sequence[object], objective: Objective, *,
                    denoise: bool = False) -> list[Assessment]:
        """:func:`assess` of each of `settings` on the set, all at once."""
        per_trial = self.scores([Trial(name, s, denoise=denoise, curve=True) for s in settings])
        return [Assessment.of(rows, objective) for rows in per_trial]


def _chunk_scores(chunk: Chunk, frames: Sequence[TuningFrame], trials: Sequence[Trial],
                  wanted: frozenset[int] | None) -> list[list[FrameScore]]:
    """Per trial, its scores of the chunk's `frames` whose index is `wanted` (all with None), in order."""
    picked = [f for f in frames if wanted is None or f.index in wanted]
    return [trial_scores(trial, picked) for trial in trials]


@dataclass(frozen=True)
class Loading:
    """How the annotated frames of a session are computed, the same way on any worker.

    Attributes
    ----------
    stereo : StereoParams
        The disparity stage.
    rig : RigParams
        The detectors' settings of the session's rig (the denoising's among them).
    calibration_path : str or None
        ``--calibration``; None: the session's own.
    denoise : bool
        Also each frame's denoised disparity (a ``NAME:denoise`` method is tuned).
    """

    stereo: StereoParams
    rig: RigParams
    calibration_path: str | None = None
    denoise: bool = False


def _loading_pipeline(loading: Loading, session: str) -> tuple[SessionReader, Pipeline]:
    """The session's reader and pipeline, built once per process (:func:`workbench.engine.worker_cached`)."""

    def build() -> tuple[SessionReader, Pipeline]:
        reader = SessionReader(session)
        path = None if loading.calibration_path is None else Path(loading.calibration_path)
        calib = session_calibration(reader, path)
        return reader, Pipeline(maps=rectification_maps(calib), stereo=loading.stereo, methods=(), params=loading.rig)

    return worker_cached(("tune", session, repr(loading)), build, source=session)


def load_chunk(loading: Loading, chunk: Chunk) -> list[TuningFrame]:
    """The chunk's frames read (only theirs), their disparity computed, their ground truth from the payload.

    Parameters
    ----------
    loading : Loading
    chunk : Chunk
        Its payload maps each frame index to ``(shape, PNG bytes)`` of its labels (:func:`workbench.scoring.truth_pngs`).

    Returns
    -------
    list of TuningFrame
        In frame order.

    Raises
    ------
    UsageError
        A mask is not of the frame's size.
    MissingFrameError
        A frame of the chunk cannot be read from the session.
    """
    reader, pipeline = _loading_pipeline(loading, chunk.session)
    frames = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames(indices=chunk.frames):
            products = pipeline.process(frame)
            shape, png = chunk.payload[frame.index]
            if shape != products.disparity.shape:
                raise UsageError("--annotations", f"masks of the session's frame size {products.disparity.shape}", shape)
            denoised = denoised_disparity(products.disparity, products.kept) if loading.denoise else None
            frames.append(TuningFrame(frame.index, products.disparity, grey_image(products.left),
                                      png_array(png, shape=shape), denoised))
    found = [f.index for f in frames]
    if found != list(chunk.frames):
        missing = sorted(set(chunk.frames) - set(found))
        raise MissingFrameError(f"frame {missing[0]} cannot be read from {chunk.session}")
    return frames


# --------------------------------------------------------------------------
# Coordinate descent
# --------------------------------------------------------------------------


#: Most steps a grid is widened beyond one of its edges, per field and edge (``--widen-steps``).
WIDEN_STEPS = 10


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
    widened : dict
        ``{field: (edge the round started from, farthest value it added)}`` of the grids the round widened.
    """

    round: int
    before: float
    after: float
    changed: dict[str, tuple[object, object]]
    evaluations: int
    widened: dict[str, tuple[object, object]] = dataclasses.field(default_factory=dict)


class EdgeStatus(str, enum.Enum):
    """Where a field's best value ends, against the edges of its (widened) grid."""

    INSIDE = "inside"  # inside the widened grid: the optimum was found beyond the registered edge
    EDGE = "edge"  # on the widened grid's edge: --widen-steps ran out (or widening is off)
    BOUND = "bound"  # on a validity bound: the settings refuse the next step


@dataclass(frozen=True)
class GridEdge:
    """A field whose grid was widened, or whose best value sits on an edge of its grid.

    Attributes
    ----------
    field : str
    side : str
        ``"low"`` (before the grid's first value) or ``"high"`` (after its last).
    edge : int or float
        The registered grid's value at that edge.
    reached : int or float
        The widened grid's value at that edge (`edge` when not widened).
    steps, step : int, int or float
        How many values were added beyond `edge`, each `step` from the last (signed: negative
        on the low side of an increasing grid).
    best : int or float
        The field's value in the tuned settings.
    status : EdgeStatus
    refused : str or None
        With ``BOUND``: the next value and why the settings refuse it.
    """

    field: str
    side: str
    edge: float
    reached: float
    steps: int
    step: float
    best: float
    status: EdgeStatus
    refused: str | None = None

    def describe(self) -> str:
        """One line: what was widened, from what edge to what value, and where the best value sits."""
        if self.steps:
            what = (f"{self.field}: widened beyond its {self.side} edge {_short(self.edge)} to {_short(self.reached)} "
                    f"({self.steps} step(s) of {_short(abs(self.step))}); best {_short(self.best)}")
        else:
            what = f"{self.field}: best {_short(self.best)} on its grid's {self.side} edge"
        if self.status is EdgeStatus.INSIDE:
            return f"{what}, inside the widened grid"
        if self.status is EdgeStatus.BOUND:
            return f"{what}, on a validity bound ({self.refused})"
        if not self.steps:
            return f"{what}, not widened (--widen-steps 0)"
        return f"{what}, still on the edge of the widened grid (--widen-steps reached)"

    def as_json(self) -> dict[str, object]:
        """The record's fields, the status by value."""
        return {**dataclasses.asdict(self), "status": self.status.value}


@dataclass(frozen=True)
class Descent:
    """The outcome of :func:`descend`.

    Attributes
    ----------
    best : frozen dataclass
        The best settings found.
    objective : float
        Their objective (NaN: none had a value).
    rounds, evaluations : int
        Rounds run; settings scored (the start included).
    edges : tuple of GridEdge
        The fields whose grids were widened or whose best value sits on an edge, in the order of the space.
    """

    best: object
    objective: float
    rounds: int
    evaluations: int
    edges: tuple[GridEdge, ...] = ()


def coordinate_descent(
    start: object,
    space: Sequence[Tunable | Candidates],
    evaluate: Callable[[object], float],
    *,
    minimise: bool,
    max_rounds: int,
    widen_steps: int = WIDEN_STEPS,
    on_round: Callable[[RoundReport], None] | None = None,
    on_candidate: Callable[[], None] | None = None,
    evaluate_many: Callable[[Sequence[object]], Sequence[float]] | None = None,
) -> tuple[object, float, int, int]:
    """``(best settings, best objective, rounds run, evaluations)`` of :func:`descend` (same parameters)."""
    done = descend(start, space, evaluate, minimise=minimise, max_rounds=max_rounds, widen_steps=widen_steps,
                   on_round=on_round, on_candidate=on_candidate, evaluate_many=evaluate_many)
    return done.best, done.objective, done.rounds, done.evaluations


def descend(
    start: object,
    space: Sequence[Tunable | Candidates],
    evaluate: Callable[[object], float],
    *,
    minimise: bool,
    max_rounds: int,
    widen_steps: int = WIDEN_STEPS,
    on_round: Callable[[RoundReport], None] | None = None,
    on_candidate: Callable[[], None] | None = None,
    evaluate_many: Callable[[Sequence[object]], Sequence[float]] | None = None,
) -> Descent:
    """Tune `start`'s fields in `space` one at a time over their grids, round after round, widening grids at their edges.

    Parameters
    ----------
    start : frozen dataclass
        The initial settings.
    space : sequence of Tunable or Candidates
    evaluate : callable
        Settings -> objective (NaN counts as the worst).
    minimise : bool
        Lower is better (MSE) or higher is (PACC).
    max_rounds : int
        Stop after this many rounds even if the last changed something.
    widen_steps : int
        Most values added beyond each edge of each field's grid, over the whole descent; 0: no widening.
    on_round : callable, optional
        Called with a :class:`RoundReport` at the end of every round.
    on_candidate : callable, optional
        Called once per grid value of every round, scored or skipped (the current value, a value the
        settings refuse), and once per value added by widening, so that a progress bar over
        ``rounds x sum(grid sizes)`` moves evenly.
    evaluate_many : callable, optional
        Several settings -> their objectives, in order (e.g. scored in parallel on a cluster). Given,
        each field's grid is scored at once (every candidate differs from the current best in that
        field alone, so that none depends on another's outcome), then the best is picked in grid
        order by the same rule: the same result, rounds and evaluations as with `evaluate` alone,
        which still scores the start and each widening step.

    Returns
    -------
    Descent

    Notes
    -----
    A candidate replaces the current value only when strictly better, so
    that ties keep the initial value and the descent ends. Candidates the
    settings class refuses (e.g. a combination out of range) are skipped.

    Widening: after a field's grid is tried, if its best value is the grid's
    first or last and the field is an int or a float, the value one step
    beyond (the step between the two values at that edge) is tried; it joins
    the grid (for later rounds too) and, if strictly better, is kept and the
    next step is tried. It stops at the first step that does not improve, at
    a value the settings refuse (:class:`InvalidParameterError` or
    :class:`InvalidInputError` from their ``__post_init__``: a validity
    bound) or after `widen_steps` values beyond that edge. Bools and enums
    have no edge.
    """
    check_widen_steps(widen_steps)
    sign = 1.0 if minimise else -1.0

    def cost(settings) -> float:
        value = evaluate(settings)
        return sign * value if math.isfinite(value) else math.inf

    def objective(c: float) -> float:
        return sign * c if math.isfinite(c) else math.nan

    kinds = {t.field: _field_kind(type(start), t.field) for t in space}
    grids = {t.field: list(t.grid(kinds[t.field] or float)) for t in space}
    steps: dict[tuple[str, str], int] = {}
    best, best_cost, evaluations, rounds = start, cost(start), 1, 0
    while rounds < max_rounds:
        rounds += 1
        improved = False
        round_start, round_cost, round_evaluations = best, best_cost, evaluations
        widened: dict[str, tuple[object, object]] = {}
        for tunable in space:
            field = tunable.field
            if evaluate_many is not None:  # the whole grid scored at once, then walked as below
                best, best_cost, tried, better = _grid_at_once(best, best_cost, field, grids[field], sign=sign,
                                                               evaluate_many=evaluate_many, on_candidate=on_candidate)
                evaluations += tried
                improved = improved or better
            else:
                for value in grids[field]:
                    if on_candidate is not None:
                        on_candidate()
                    if value == getattr(best, field):
                        continue
                    try:
                        candidate = dataclasses.replace(best, **{field: value})
                    except (InvalidParameterError, InvalidInputError):
                        continue
                    candidate_cost = cost(candidate)
                    evaluations += 1
                    if candidate_cost < best_cost:
                        best, best_cost, improved = candidate, candidate_cost, True
            if kinds[field] is not None and widen_steps > 0:
                field_cost = best_cost
                wider, best, best_cost, tried = _widen(best, best_cost, field, kinds[field], grids[field], steps,
                                                       widen_steps=widen_steps, cost=cost, on_candidate=on_candidate)
                evaluations += tried
                improved = improved or best_cost < field_cost
                if wider is not None:
                    widened[field] = (widened.get(field, wider)[0], wider[1])
        if on_round is not None:
            changed = {
                t.field: (getattr(round_start, t.field), getattr(best, t.field))
                for t in space
                if getattr(round_start, t.field) != getattr(best, t.field)
            }
            on_round(RoundReport(rounds, objective(round_cost), objective(best_cost), changed,
                                 evaluations - round_evaluations, widened))
        if not improved:
            break
    edges = _grid_edges(best, space, kinds, grids, steps)
    return Descent(best, objective(best_cost), rounds, evaluations, edges)


def _grid_at_once(best, best_cost: float, field: str, grid: Sequence[object], *, sign: float,
                  evaluate_many: Callable[[Sequence[object]], Sequence[float]],
                  on_candidate: Callable[[], None] | None):
    """One field's grid scored in one call, then walked in order as :func:`descend`'s loop walks it.

    Returns ``(best, best_cost, evaluations, improved)``. The walk counts what the loop would score:
    after the best has moved, the field's starting value is scored again there (its settings are
    the ones the field started from: their cost is known, not asked again).
    """
    start, start_cost = best, best_cost
    candidates = {}
    for position, value in enumerate(grid):
        if value != getattr(start, field):
            with contextlib.suppress(InvalidParameterError, InvalidInputError):
                candidates[position] = dataclasses.replace(start, **{field: value})
    values = list(evaluate_many(list(candidates.values()))) if candidates else []
    costs = {p: (sign * v if math.isfinite(v) else math.inf) for p, v in zip(candidates, values)}
    evaluations, improved = 0, False
    for position, value in enumerate(grid):
        if on_candidate is not None:
            on_candidate()
        if value == getattr(best, field):
            continue
        if position in costs:
            candidate, candidate_cost = candidates[position], costs[position]
        elif value == getattr(start, field):
            candidate, candidate_cost = start, start_cost
        else:
            continue  # refused by the settings
        evaluations += 1
        if candidate_cost < best_cost:
            best, best_cost, improved = candidate, candidate_cost, True
    return best, best_cost, evaluations, improved


def _widen(best, best_cost: float, field: str, kind: type, grid: list, steps: dict, *, widen_steps: int,
           cost: Callable[[object], float], on_candidate: Callable[[], None] | None):
    """Widen `grid` (in place) beyond the edge `best`'s value sits on, step by step, while it improves.

    Returns ``(widened, best, best_cost, evaluations)``: `widened` is ``(the edge it started from, the last
    value added)`` or None when nothing was added; `steps` counts the values added per ``(field, side)``.
    """
    edge, widened, evaluations = _edge_of(grid, getattr(best, field)), None, 0
    while edge is not None and steps.get((field, edge), 0) < widen_steps:
        value = _beyond(grid, edge, kind)
        try:
            candidate = dataclasses.replace(best, **{field: value})
        except (InvalidParameterError, InvalidInputError):
            break  # a validity bound
        if on_candidate is not None:
            on_candidate()
        widened = ((_grid_end(grid, edge, 1) if widened is None else widened[0]), value)
        grid.insert(0 if edge == "low" else len(grid), value)
        steps[(field, edge)] = steps.get((field, edge), 0) + 1
        candidate_cost = cost(candidate)
        evaluations += 1
        if not candidate_cost < best_cost:
            break  # the best value is now inside the widened grid
        best, best_cost = candidate, candidate_cost
    return widened, best, best_cost, evaluations


def check_widen_steps(widen_steps: int) -> int:
    """`widen_steps`, an int >= 0 (``--widen-steps``)."""
    if isinstance(widen_steps, bool) or not isinstance(widen_steps, int) or widen_steps < 0:
        raise InvalidParameterError("widen_steps", "an int >= 0", widen_steps)
    return widen_steps


def _edge_of(grid: Sequence[object], value: object) -> str | None:
    """``"low"`` / ``"high"`` when `value` is the grid's first / last value (a grid of 2 values at least)."""
    if len(grid) < 2 or grid[0] == grid[1] or grid[-1] == grid[-2]:
        return None
    return "high" if value == grid[-1] else "low" if value == grid[0] else None


def _grid_end(grid: Sequence[object], side: str, added: int) -> object:
    """The grid's value `added` places in from the `side` end (1: the end itself)."""
    return grid[added - 1] if side == "low" else grid[-added]


def _edge_step(grid: Sequence[float], side: str, kind: type) -> float:
    """The grid's own step at `side`, signed outwards: the last two values' difference (ints: at least 1)."""
    step = grid[-1] - grid[-2] if side == "high" else grid[0] - grid[1]
    return int(step) if kind is int else round(step, 10)


def _beyond(grid: Sequence[float], side: str, kind: type) -> float:
    """The value one step beyond the grid's `side` end, of the field's kind (floats rounded as value_grid's)."""
    value = _grid_end(grid, side, 1) + _edge_step(grid, side, kind)
    return int(value) if kind is int else round(float(value), 10)


def _grid_edges(best, space, kinds, grids, steps) -> tuple[GridEdge, ...]:
    """A :class:`GridEdge` per field and side widened, or where the best value sits on the grid's edge."""
    edges = []
    for tunable in space:
        field, kind, grid = tunable.field, kinds[tunable.field], grids[tunable.field]
        if kind is None or len(grid) < 2:
            continue
        value, at = getattr(best, field), _edge_of(grid, getattr(best, field))
        for side in ("low", "high"):
            added = steps.get((field, side), 0)
            if not added and at != side:
                continue
            refused = None
            if at == side:
                beyond = _beyond(grid, side, kind)
                try:
                    dataclasses.replace(best, **{field: beyond})
                except (InvalidParameterError, InvalidInputError) as error:
                    refused = f"{_short(beyond)} refused: {error}"
            status = EdgeStatus.INSIDE if at != side else EdgeStatus.BOUND if refused else EdgeStatus.EDGE
            edges.append(GridEdge(field, side, _grid_end(grid, side, added + 1), _grid_end(grid, side, 1), added,
                                  _edge_step(grid, side, kind), value, status, refused))
    return tuple(edges)


@dataclass(frozen=True)
class MethodTuning:
    """The outcome of tuning one method.

    Attributes
    ----------
    method : str
    before, after : object
        Its settings at the start and at the end.
    objective : Objective
    train_start, train_tuned, held_start, held_tuned : Assessment
        How the starting and the tuned settings do on the training and on the held-apart frames.
    rounds : int
        Rounds of coordinate descent run (the last changed nothing, unless stopped by the limit).
    evaluations : int
        Settings scored on the training frames.
    denoise : bool
        Tuned on the denoised disparity (``NAME:denoise``).
    edges : tuple of GridEdge
        The fields whose grids were widened or whose best value sits on an edge (:class:`Descent`).
    """

    method: str
    before: object
    after: object
    objective: Objective
    train_start: Assessment
    train_tuned: Assessment
    held_start: Assessment
    held_tuned: Assessment
    rounds: int
    evaluations: int
    denoise: bool = False
    edges: tuple[GridEdge, ...] = ()

    @property
    def label(self) -> str:
        """As ``--methods`` named it: ``fuzzy`` or ``fuzzy:denoise``."""
        return f"{self.method}:{DENOISE_SUFFIX}" if self.denoise else self.method

    @property
    def train_before(self) -> float:
        """The objective of the starting settings on the training frames."""
        return self.train_start.objective

    @property
    def train_after(self) -> float:
        """The objective of the tuned settings on the training frames."""
        return self.train_tuned.objective

    @property
    def held_before(self) -> float:
        """The objective of the starting settings on the held-apart frames."""
        return self.held_start.objective

    @property
    def held_after(self) -> float:
        """The objective of the tuned settings on the held-apart frames."""
        return self.held_tuned.objective

    def gain(self, before: float, after: float) -> float:
        """How much better `after` is than `before` in the objective's direction (> 0: better; NaN: unknown)."""
        return before - after if self.objective.minimise else after - before

    @property
    def holds(self) -> bool:
        """The settings changed and are strictly better on the training frames *and* on the held-apart frames."""
        return bool(self.changed()) and self.gain(self.train_before, self.train_after) > 0 \
            and self.gain(self.held_before, self.held_after) > 0

    @property
    def verdict(self) -> str:
        """``"holds"``, or ``"does not hold"`` with the reason."""
        if self.holds:
            return "holds"
        if not self.changed():
            return "does not hold (nothing changed)"
        if not self.gain(self.train_before, self.train_after) > 0:
            return "does not hold (no gain on training)"
        return "does not hold (worse on held apart)" if self.gain(self.held_before, self.held_after) < 0 \
            else "does not hold (no gain on held apart)"

    def changed(self) -> dict[str, tuple[object, object]]:
        """The tuned fields whose value changed: ``{field: (before, after)}``."""
        return {
            t.field: (getattr(self.before, t.field), getattr(self.after, t.field))
            for t in search_space(self.method)
            if getattr(self.before, t.field) != getattr(self.after, t.field)
        }


def tune_method(
    name: str,
    start: object,
    train: Sequence[TuningFrame] | FrameSet,
    held: Sequence[TuningFrame] | FrameSet,
    *,
    objective: Objective,
    max_rounds: int,
    widen_steps: int = WIDEN_STEPS,
    on_round: Callable[[RoundReport], None] | None = None,
    on_candidate: Callable[[], None] | None = None,
    denoise: bool = False,
) -> MethodTuning:
    """Coordinate descent of method `name` from `start` on `train`, assessed on `train` and `held` before and after.

    `train` and `held` are frames in memory or :class:`FrameSet` s (e.g. kept on a cluster's workers):
    each field's grid is scored at once over them (``evaluate_many`` of :func:`descend`), the same
    numbers and the same outcome either way. `widen_steps`, `on_round` and `on_candidate` are passed
    to :func:`descend` (a line per round, a progress bar); with `denoise` the detector runs on the
    denoised disparity.
    """
    train = train if isinstance(train, FrameSet) else FrameSet.in_memory(train)
    held = held if isinstance(held, FrameSet) else FrameSet.in_memory(held)

    def evaluate_many(settings: Sequence[object]) -> list[float]:
        return train.objectives(name, settings, objective, denoise=denoise)

    done = descend(
        start, search_space(name), lambda settings: evaluate_many([settings])[0],
        minimise=objective.minimise, max_rounds=max_rounds, widen_steps=widen_steps,
        on_round=on_round, on_candidate=on_candidate, evaluate_many=evaluate_many,
    )
    train_start, train_tuned = train.assessments(name, (start, done.best), objective, denoise=denoise)
    held_start, held_tuned = held.assessments(name, (start, done.best), objective, denoise=denoise)
    return MethodTuning(
        method=name, before=start, after=done.best, objective=objective,
        train_start=train_start, train_tuned=train_tuned, held_start=held_start, held_tuned=held_tuned,
        rounds=done.rounds, evaluations=done.evaluations, denoise=denoise, edges=done.edges,
    )


def _field_kind(settings_type: type, field: str) -> type | None:
    """int or float for a numeric field (``| None`` allowed), None for any other (bool, str, an Enum): no edge."""
    import typing

    hint = typing.get_type_hints(settings_type)[field]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    return hint if hint in (int, float) else None


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


@pipeline_options()
def tune(
    session: str = typer.Argument(
        ..., help="Session with ground truth (.mcap), e.g. recordings/walk.mcap or s3://bucket/walk.mcap."),
    output: str = typer.Option(
        ..., "-o", "--output", help="Parameter file to write (.json), e.g. params/walk.json (or a URL)."),
    methods: str = methods_option(
        f"Detectors to tune, each once (those with a search space: {', '.join(tunable_methods())})", default=None
    ),
    frames: str | None = frames_option("Frame indices whose ground truth tuning uses", default="every frame with ground truth"),
    annotations: str = typer.Option(
        "annotations", "--annotations", help="Root of the annotation store (a folder, or a URL read as a copy)."),
    objective: Objective = typer.Option(
        Objective.MSE, "--objective", case_sensitive=False, help="Minimise mean MSE or maximise mean PACC."
    ),
    holdout: float = typer.Option(0.3, "--holdout", help="Share of the annotated frames held apart from the training."),
    seed: int = typer.Option(0, "--seed", help="Seed of the training / held-apart split."),
    max_rounds: int = typer.Option(10, "--max-rounds", min=1, help="Most rounds of coordinate descent per method."),
    widen_steps: int = typer.Option(
        WIDEN_STEPS, "--widen-steps", min=0,
        help="Most values added beyond an edge of a field's grid when its best value sits there, per field and edge "
        "(0: grids as registered).",
    ),
    require_held_gain: bool = typer.Option(
        False, "--require-held-gain",
        help="Write a method's tuned settings only when its gain holds on the held-apart frames (better there and on "
        "training); otherwise it keeps its starting settings in OUTPUT.",
    ),
    report: str | None = typer.Option(
        None, "--report", help="Also write the tuning record (.json): figures, verdicts, widened grids, what was written."
    ),
    workers: int | None = WORKERS_OPTION,
    scheduler: str | None = SCHEDULER_OPTION,
    pipeline: PipelineOptions = PipelineOptions(),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT (and --report's file) if it exists."),
) -> None:
    """Adjust detector settings to a session's ground truth by coordinate descent (fuzzy paper, section 5.1).

    The annotated frames (imported, reviewed or edited) in
    ANNOTATIONS/<session stem>/ are split into training and held-apart
    frames; each method's tunable settings are improved one at a time on the
    training frames until a round changes nothing; a numeric field whose best
    value is an edge of its grid has the grid widened beyond it by the grid's
    step (--widen-steps), and the report names it. The objective, MaxF and
    mean IoU on the training and held-apart frames are reported before and
    after, with a verdict per method (its gain holds: better on both), and
    the settings are written to OUTPUT for `--params` (with
    --require-held-gain, only those whose gain holds). A line per round says
    what it changed; a progress bar on stderr (in a terminal) counts the
    detector runs.
    --params FILE is the settings to start from (default: the rig's);
    NAME:denoise tunes NAME on the denoised disparity. --workers N or
    --scheduler ADDRESS run the frames and the trials on a Dask cluster, with
    the same outcome as a serial run. See docs/tune.md.
    """
    session, output = locations.as_location(session), locations.as_location(output)
    report = None if report is None else locations.as_location(report)
    specs = _tunable_methods(methods)
    selection = None if frames is None else parse_frames(frames)
    if not (math.isfinite(holdout) and 0.0 < holdout < 1.0):
        raise UsageError("--holdout", "a share of the frames in (0, 1), e.g. 0.3", holdout)
    if not locations.name(output).lower().endswith(".json"):
        raise UsageError("-o/--output", "a parameter file name ending in .json, e.g. params/walk.json", str(output))
    if report is not None and not locations.name(report).lower().endswith(".json"):
        raise UsageError("--report", "a file name ending in .json, e.g. params/walk-tuning.json", str(report))
    if report is not None and _same_location(report, output):
        raise UsageError("--report", "a file other than -o/--output's", str(report))
    choice = engine_choice(workers, scheduler)
    start = pipeline.params
    reader = SessionReader(session)
    calib = session_calibration(reader, pipeline.calibration)
    rig = pipeline.rig_params(calib)
    with contextlib.ExitStack() as copies:  # a URL root's copy of the store lives as long as the run
        store = AnnotationStore.for_session(annotation_root(annotations, [session], copies), session)
        indices = [record.index for record in store.frames() if record.status in TRUTH_STATUSES]
        if not indices:
            raise NoAnnotationsError(no_ground_truth_message(session, store, TRUTH_STATUSES))
        if selection is not None:
            chosen = set(selection.resolve(session_frame_indices(reader)))
            indices = [index for index in indices if index in chosen]
            if not indices:
                raise NoAnnotationsError(f"--frames {selection.text} picks no frame of {session} with ground truth in {store.folder}")
        missing = sorted(set(indices) - set(session_frame_indices(reader)))
        if missing:
            raise NoAnnotationsError(f"{store.folder} has ground truth of frame {missing[0]}, which {reader.path} does not have")
        train_indices, held_indices = split_frames(indices, holdout=holdout, seed=seed)
        # the inputs checked first, then the output: never one of them (e.g. --params FILE -o FILE
        # --overwrite) nor a file of an annotation store; a missing folder is made
        locations.check_output_location(output, overwrite=overwrite, suffixes=(".json",),
                                        inputs=(session, *pipeline.inputs))
        if report is not None:
            locations.check_output_location(report, overwrite=overwrite, option="--report", suffixes=(".json",),
                                            inputs=(session, *pipeline.inputs))
        loading = Loading(pipeline.stereo, rig, None if pipeline.calibration is None else str(pipeline.calibration),
                          denoise=any(s.denoise for s in specs))
        began = time.perf_counter()
        with open_engine(choice, echo=lambda text: typer.echo(text, err=True)) as engine:
            chunks = _chunks(session, store, (train_indices, held_indices), workers=engine.workers)
            with _progress() as bar:
                frames = _load_frames(engine, chunks, loading, bar=bar)
                train, held = frames.subset(train_indices), frames.subset(held_indices)
                outcomes = [
                    _tune_with_progress(s.base, rig.for_method(s.base), train, held, objective=objective,
                                        max_rounds=max_rounds, widen_steps=widen_steps, bar=bar, denoise=s.denoise)
                    for s in specs
                ]
            run = {**engine.record.to_json(), "wall_time_s": round(time.perf_counter() - began, 3)}
        written = {o.method: o.holds or not require_held_gain for o in outcomes}
        tuned = ParamsFile(methods=_overrides(outcomes, start, written), source=str(output))
        write_params_file(output, tuned, overwrite=overwrite)
        _print_report(outcomes, objective, train_indices, held_indices)
        kept = [o.label for o in outcomes if not written[o.method]]
        if kept:
            typer.echo(
                f"--require-held-gain: {', '.join(kept)} kept {'its' if len(kept) == 1 else 'their'} starting settings in "
                f"{output} (the gain does not hold on the held-apart frames)"
            )
        if report is not None:
            _write_report(report, outcomes, written, objective=objective, train=train_indices, held=held_indices,
                          widen_steps=widen_steps, output=output, run=run)
        tuned_labels = [o.label for o in outcomes if written[o.method]]
        typer.echo(
            f"wrote {output}: {', '.join(tuned_labels) or 'no method'} tuned on {len(train)} frame(s), {len(held)} held apart, "
            f"{time.perf_counter() - began:.1f} s"
            + ("" if run["engine"] == "serial" else f" on {run['workers']} Dask worker(s)")
            + f"; use it with `--params {output}`"
            + (f"; the tuning record in {report}" if report is not None else "")
        )


def _same_location(a, b) -> bool:
    if locations.is_url(a) or locations.is_url(b):
        return str(a) == str(b)
    return Path(a).resolve() == Path(b).resolve()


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


def _chunks(session: Path, store: AnnotationStore, groups: Sequence[Sequence[int]], *, workers: int) -> list[Chunk]:
    """The frames of each group (the training frames, the held-apart ones) cut in chunks apart.

    Nothing is carried from frame to frame here, so a chunk may hold any frames; keeping the groups
    apart spreads each group over the workers, as every trial scores one group. A chunk carries its
    frames' ground truth (:func:`workbench.scoring.truth_pngs`), read here through the store's checks.
    """
    truth = functools.partial(truth_pngs, store)
    chunks: list[Chunk] = []
    for frames in groups:
        size = chunk_size(len(frames), workers, most=CHUNK_FRAMES)
        chunks += cut_chunks(str(session), 0, frames, size=size, run_start=chunks[-1].run + 1 if chunks else 0,
                             payload=truth)
    return chunks


def _load_frames(engine: Engine, chunks: Sequence[Chunk], loading: Loading, *, bar: _Bar | None = None) -> FrameSet:
    """Each annotated frame's disparity (computed once; with ``loading.denoise`` also denoised), grey image and
    labels, kept where `engine` computed them (:meth:`FrameSet.load`); `bar` counts the frames."""
    total = sum(len(chunk.frames) for chunk in chunks)
    task = None if bar is None else bar.progress.add_task("disparity of the annotated frames", total=total)
    on_done = None if bar is None else (lambda chunk: bar.progress.advance(task, len(chunk.frames)))
    frames = FrameSet.load(engine, chunks, loading, on_done=on_done)
    if bar is not None:
        bar.progress.remove_task(task)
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
    name: str, start: object, train: Sequence[TuningFrame] | FrameSet, held: Sequence[TuningFrame] | FrameSet, *,
    objective: Objective, max_rounds: int, bar: _Bar, widen_steps: int = WIDEN_STEPS, denoise: bool = False,
) -> MethodTuning:
    """:func:`tune_method` with a progress bar over its detector runs and a line per round.

    The bar counts training frames x grid values x rounds, up to ``--max-rounds`` (the descent's
    worst case; it is removed when a round changes nothing, short of its end); values added by
    widening a grid add to the count.
    """
    per_round = sum(len(t.grid(_field_kind(type(start), t.field) or float)) for t in search_space(name))
    total = len(train) * per_round * max_rounds
    label = f"{name}:{DENOISE_SUFFIX}" if denoise else name
    task = bar.progress.add_task(f"tuning {label}, round 1 of at most {max_rounds}", total=total)

    def report(done: RoundReport) -> None:
        if done.changed:
            changes = ", ".join(f"{k} {_short(a)} -> {_short(b)}" for k, (a, b) in done.changed.items())
            what = f"changed {changes}" + ("; stopped at --max-rounds" if done.round == max_rounds else "")
        else:
            what = "nothing changed: converged"
        if done.widened:
            what += "; widened " + ", ".join(f"{k} beyond {_short(a)} to {_short(b)}" for k, (a, b) in done.widened.items())
        bar.line(
            f"{label} round {done.round}: training {objective.value} {done.before:.4f} -> {done.after:.4f}; "
            f"{what} ({done.evaluations} setting(s) tried)"
        )
        bar.progress.update(task, description=f"tuning {label}, round {done.round + 1} of at most {max_rounds}")

    outcome = tune_method(
        name, start, train, held, objective=objective, max_rounds=max_rounds, widen_steps=widen_steps, on_round=report,
        on_candidate=lambda: bar.progress.advance(task, len(train)), denoise=denoise,
    )
    bar.progress.remove_task(task)  # done: its lines above say how it went
    return outcome


def _overrides(
    outcomes: Sequence[MethodTuning], start: Path | None, written: dict[str, bool]
) -> dict[str, dict[str, object]]:
    """The parameter file: the starting file's overrides, then every tuned field of each method `written` names.

    A method not written keeps its starting settings: the starting file's overrides of it, if any
    (the rig's settings for the rest, as the file is applied on the rig's).
    """
    methods: dict[str, dict[str, object]] = {}
    if start is not None:
        from workbench.store.params_file import read_params_file

        methods = {name: dict(fields) for name, fields in read_params_file(start).methods.items()}
    for outcome in outcomes:
        if written[outcome.method]:
            fields = methods.setdefault(outcome.method, {})
            fields.update({t.field: getattr(outcome.after, t.field) for t in search_space(outcome.method)})
    return methods


def _print_report(outcomes: Sequence[MethodTuning], objective: Objective, train, held) -> None:
    """The objective and the verdict per method; MaxF and mean IoU before -> after; the grid edges, a line each."""
    better = "lower" if objective.minimise else "higher"
    console = Console(width=160)
    table = Table(title=f"mean {objective.value} ({better} is better): {len(train)} training, {len(held)} held-apart frame(s)")
    for column in ("method", "train before", "train after", "held apart before", "held apart after", "verdict", "rounds",
                   "changed"):
        table.add_column(column, justify="left" if column in ("method", "verdict", "changed") else "right")
    for o in outcomes:
        changed = ", ".join(f"{k} {_short(a)} -> {_short(b)}" for k, (a, b) in o.changed().items()) or "nothing"
        table.add_row(
            o.label, f"{o.train_before:.4f}", f"{o.train_after:.4f}", f"{o.held_before:.4f}", f"{o.held_after:.4f}",
            o.verdict, str(o.rounds), changed,
        )
    console.print(table)
    figures = Table(title="MaxF (pooled) and mean IoU of the decision, starting -> tuned settings")
    for column in ("method", "train MaxF", "train IoU", "held apart MaxF", "held apart IoU"):
        figures.add_column(column, justify="left" if column == "method" else "right")
    for o in outcomes:
        figures.add_row(o.label, *(f"{getattr(a, k):.3f} -> {getattr(b, k):.3f}"
                                   for a, b in ((o.train_start, o.train_tuned), (o.held_start, o.held_tuned))
                                   for k in ("max_f", "iou")))
    console.print(figures)
    for o in outcomes:
        for edge in o.edges:
            typer.echo(f"grid edge, {o.label} {edge.describe()}")


def _write_report(
    path: Path, outcomes: Sequence[MethodTuning], written: dict[str, bool], *, objective: Objective,
    train: Sequence[int], held: Sequence[int], widen_steps: int, output: Path, run: dict | None = None,
) -> None:
    """``--report``: the tuning record as JSON (NaN as null), written atomically; `run` is the run's own facts
    (engine, workers, wall time: :class:`workbench.engine.RunRecord`), a record apart from the figures."""

    def values(settings: object, method: str) -> dict[str, object]:
        return {t.field: _json_value(getattr(settings, t.field)) for t in search_space(method)}

    document = {
        "objective": objective.value, "training_frames": list(train), "held_apart_frames": list(held),
        "widen_steps": widen_steps, "params_file": str(output),
        "methods": {
            o.label: {
                "verdict": o.verdict, "holds": o.holds, "written": "tuned" if written[o.method] else "starting",
                "rounds": o.rounds, "evaluations": o.evaluations,
                "start": values(o.before, o.method), "tuned": values(o.after, o.method),
                "train": {"start": o.train_start.as_json(), "tuned": o.train_tuned.as_json()},
                "held_apart": {"start": o.held_start.as_json(), "tuned": o.held_tuned.as_json()},
                "grid_edges": [edge.as_json() for edge in o.edges],
            }
            for o in outcomes
        },
    }
    if run is not None:
        document["run"] = run
    locations.write_bytes(path, (json.dumps(document, indent=1, allow_nan=False) + "\n").encode("utf-8"))


def _json_value(value: object) -> object:
    return value.value if isinstance(value, enum.Enum) else value


def _short(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)

"""Options shared by several commands, each declared and parsed here once.

* ``--methods``: ``NAME`` or ``NAME:denoise``, comma-separated (:func:`parse_methods`), for every
  command that runs detectors (detect, compare, annotate, tune, demo);
* ``--frames``: ``A:B``, ``A:B:STEP`` or ``0,30,60``, negative indices from the end
  (:func:`parse_frames`), for every command that selects frames of a session (detect, compare,
  annotate, tune), resolved against the session's frame indices once (:meth:`FrameSelection.resolve`);
* the per-frame pipeline's options (``--matcher``, ``--disparity``, ``--calibration``,
  ``--num-disparities``, ``--camera-height-m``, ``--params``, and ``--tracking``, ``--temporal`` where
  frames carry state),
  declared on a command by :func:`pipeline_options` and handed to it as one :class:`PipelineOptions`;
* ``--size``;
* ``--workers N`` and ``--scheduler ADDRESS`` (or ``DASK_SCHEDULER_ADDRESS``): where the chunks run
  (:func:`engine_choice`, for compare, tune and detect).
"""

from __future__ import annotations

import functools
import inspect
import math
import re
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import typer

from freepath import get_method, method_names
from freepath.errors import InvalidParameterError
from freepath.rig import RigParams, calibration_rig_params
from freepath.stereo import (
    DisparitySetting, Matcher, StereoCalibration, StereoParams, StereoPreset, preset_params, rectification_maps, reduced_shape,
)
from freepath.temporal import TemporalParams

from workbench.errors import UsageError
from workbench.pipeline import DENOISE_SUFFIX, EmptySessionError, MethodSpec, Pipeline, working_calibration
from workbench.store.limits import check_pixels
from workbench.store.params_file import load_params


#: The longest image side a session can store: JPEG's (and OpenCV's encoders') limit.
MAX_SIDE_PX = 65500


def parse_size(text: str, *, option: str = "--size") -> tuple[int, int]:
    """``"640x480"`` (columns x rows, as cameras state it) to ``(rows, cols)``.

    Raises
    ------
    UsageError
        Not COLSxROWS of positive integers.
    workbench.store.limits.LimitExceededError
        More pixels than :func:`workbench.store.limits.max_pixels` (64 megapixels
        unless ``WORKBENCH_MAX_MEGAPIXELS`` says more).
    """
    match = re.fullmatch(r"\s*(\d{1,18})\s*[xX]\s*(\d{1,18})\s*", text)  # 18 digits: no int() of thousands
    if not match or int(match[1]) == 0 or int(match[2]) == 0:
        raise UsageError(option, "COLSxROWS in pixels, e.g. 640x480", text)
    rows, cols = int(match[2]), int(match[1])
    check_pixels(rows, cols, what=option)
    if max(rows, cols) > MAX_SIDE_PX:
        raise UsageError(option, f"COLSxROWS with each side at most {MAX_SIDE_PX} px (JPEG's limit)", text)
    return rows, cols


# --------------------------------------------------------------------------
# --methods
# --------------------------------------------------------------------------

DEFAULT_METHODS = "fuzzy,linear,vdisparity"
#: annotate's: the proposal reads the fused detector's and curb's cues (height, edges, appearance) besides the votes
ANNOTATE_METHODS = "fuzzy,linear,vdisparity,curb,fused"
METHODS_GRAMMAR = f"comma-separated, each NAME or NAME:{DENOISE_SUFFIX} (the detector on the denoised disparity)"


def methods_option(what: str, *, default: str | None = DEFAULT_METHODS):
    """The ``--methods`` option of a command, `what` saying what they are for; None `default`: required."""
    return typer.Option(... if default is None else default, "--methods", help=f"{what}, {METHODS_GRAMMAR}.")


def parse_methods(text: str, *, option: str = "--methods") -> tuple[MethodSpec, ...]:
    """``"fuzzy,fuzzy:denoise"`` to method specs, in order; unknown detectors list the known ones.

    Raises
    ------
    UsageError
        Nothing named, a variant other than ``:denoise``, a method named twice.
    freepath.errors.UnknownMethodError
        A detector that is not registered.
    """
    specs = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        base, colon, variant = (piece.strip() for piece in part.partition(":"))
        if colon and variant != DENOISE_SUFFIX:
            raise UsageError(option, f"NAME or NAME:{DENOISE_SUFFIX} for each method", part)
        get_method(base)  # raises UnknownMethodError naming the known detectors
        label = f"{base}:{DENOISE_SUFFIX}" if colon else base
        specs.append(MethodSpec(label=label, base=base, denoise=bool(colon)))
    if not specs:
        raise UsageError(option, f"a comma-separated list of {', '.join(method_names())}", text)
    if len({s.label for s in specs}) != len(specs):
        raise UsageError(option, "each method once", text)
    return tuple(specs)


# --------------------------------------------------------------------------
# --frames
# --------------------------------------------------------------------------

FRAMES_GRAMMAR = (
    "START:STOP or START:STOP:STEP (STOP excluded, START and STOP optional) or a list 0,30,60; "
    "negative indices count from the end"
)
_INDEX = r"\s*(-?\d{1,18})\s*"  # 18 digits: no int() of thousands
_SLICE = re.compile(rf"\s*(?:{_INDEX})?:\s*(?:{_INDEX})?\s*(?::\s*(?:{_INDEX})?)?\s*")
_LIST = re.compile(rf"{_INDEX}(?:,{_INDEX})*")


def frames_option(what: str, *, default: str = "every frame"):
    """The ``--frames`` option of a command, `what` saying what the frames are for, `default` which frames
    the command takes without it."""
    return typer.Option(None, "--frames", help=f"{what}: {FRAMES_GRAMMAR}; default: {default}.")


@dataclass(frozen=True)
class FrameSelection:
    """A ``--frames`` value: a slice of frame indices, or a list of them; negative ones count from the end.

    The end is one past the session's last frame index, as in Python: ``-2:`` is the last two
    frames, ``-1`` the last one. A slice ``START:STOP:STEP`` takes the indices from START (default
    the first frame) below STOP (default the end), every STEP-th index; indices missing from the
    session are skipped. Build it with :func:`parse_frames`.
    """

    text: str
    start: int | None = None
    stop: int | None = None
    step: int = 1
    listed: tuple[int, ...] | None = None

    def resolve(self, indices: Sequence[int], *, option: str = "--frames") -> tuple[int, ...]:
        """The frame indices of the session (`indices`, increasing) that this selects, increasing.

        Raises
        ------
        EmptySessionError
            The session has no frames.
        UsageError
            A slice outside the session's indices or selecting none of them; a listed index the session lacks.
        """
        if not len(indices):
            raise EmptySessionError("the session has no frames")
        first_index, end = int(indices[0]), int(indices[-1]) + 1
        known = f"{len(indices)} frames, indices {first_index} to {end - 1}"
        if self.listed is not None:
            present = set(int(i) for i in indices)
            wanted = {given: given + end if given < 0 else given for given in self.listed}
            missing = sorted({given for given, index in wanted.items() if index not in present})
            if missing:  # named as given
                raise UsageError(option, f"frames of the session ({known})", ",".join(map(str, missing)))
            return tuple(sorted(set(wanted.values())))
        first = first_index if self.start is None else (self.start + end if self.start < 0 else self.start)
        last = end if self.stop is None else (self.stop + end if self.stop < 0 else self.stop)
        chosen = tuple(int(i) for i in indices if first <= i < last and (i - first) % self.step == 0)
        if not (0 <= first < last <= end) or not chosen:
            raise UsageError(option, f"START:STOP within the session's frames {first_index}:{end} ({known})", self.text)
        return chosen


def parse_frames(text: str, *, option: str = "--frames") -> FrameSelection:
    """``"2:10"``, ``"::5"``, ``"-3:"`` or ``"0,30,60"`` to a :class:`FrameSelection`.

    Raises
    ------
    UsageError
        None of those forms, or a STEP below 1.
    """
    if (match := _SLICE.fullmatch(text)) is not None:
        start, stop, step = (None if part is None else int(part) for part in match.groups())
        if step is not None and step < 1:
            raise UsageError(option, "a STEP of 1 or more in START:STOP:STEP", text)
        return FrameSelection(text=text, start=start, stop=stop, step=1 if step is None else step)
    if _LIST.fullmatch(text) is not None:
        return FrameSelection(text=text, listed=tuple(int(part) for part in text.split(",")))
    raise UsageError(option, f"frame indices, {FRAMES_GRAMMAR}", text)


def session_frame_indices(reader) -> tuple[int, ...]:
    """The frame indices of a session (a :class:`~workbench.store.session.SessionReader`), increasing.

    From the session's indexes, without reading an image (``SessionReader.frame_indices``).
    """
    return tuple(reader.frame_indices())


# --------------------------------------------------------------------------
# The per-frame pipeline's options, declared once for every command that runs it
# --------------------------------------------------------------------------

MATCHER_OPTION = typer.Option(Matcher.SGBM, "--matcher", case_sensitive=False, help="Disparity matcher.")
DISPARITY_OPTION = typer.Option(
    DisparitySetting.FILTERED, "--disparity", case_sensitive=False,
    help="filtered: the matcher, a left-right check, hole filling and a 5x5 median; raw: the matcher alone, "
    "no filter (the papers' noisy maps, e.g. for fuzzy against fuzzy:denoise). See docs/methods/stereo.md.",
)
NUM_DISPARITIES_OPTION = typer.Option(
    128, "--num-disparities", min=16, help="Disparity range of the matcher, px, a multiple of 16."
)
FAST_OPTION = typer.Option(
    False, "--fast",
    help="The fast preset: the rectified pair reduced to the papers' 240 rows (block 3, the disparity range and the "
         "rig scaled); the detectors run, and everything is logged, at that size. Quality beside the default in "
         "docs/benchmarks.md. A --params file's pixel values are taken at that size.",
)
WORKERS_OPTION = typer.Option(
    None, "--workers", min=1,
    help="Run on a Dask cluster of N single-threaded worker processes started on this machine (127.0.0.1); "
         "default: serial in this process. See docs/scaling.md.",
)
SCHEDULER_OPTION = typer.Option(
    None, "--scheduler",
    help="Run on the existing Dask cluster whose scheduler is at ADDRESS, e.g. tcp://10.0.0.5:8786 (default: "
         "$DASK_SCHEDULER_ADDRESS when --workers is not given). Sessions, annotations and outputs must then be paths "
         "every worker sees, or URLs such as s3://bucket/walk.mcap.",
)


def engine_choice(workers: int | None, scheduler: str | None):
    """``--workers``/``--scheduler`` as a :class:`workbench.engine.EngineChoice`.

    Without either, the scheduler of ``DASK_SCHEDULER_ADDRESS`` if set (Dask's own variable), else serial;
    ``--workers`` wins over the variable, both flags at once are refused.
    """
    import os

    from workbench.engine import SCHEDULER_ENV, EngineChoice

    if scheduler is None and workers is None:
        scheduler = os.environ.get(SCHEDULER_ENV) or None
    return EngineChoice(workers=workers, scheduler=scheduler)


CAMERA_HEIGHT_OPTION = typer.Option(
    1.5, "--camera-height-m", help="Height of the cameras above the ground, m (the v-disparity ground slope)."
)


def check_camera_height(height_m: float, *, option: str = "--camera-height-m") -> float:
    """A camera height in metres, finite and > 0."""
    if not (math.isfinite(height_m) and height_m > 0):
        raise UsageError(option, "a height in metres > 0", height_m)
    return height_m


# Options of what a run carries from frame to frame (detect, compare).
TRACKING_OPTION = typer.Option(
    True, "--tracking/--no-tracking",
    help="ransac: track the ground plane across consecutive frames with its Kalman filter (else a fresh fit per frame).",
)
TEMPORAL_OPTION = typer.Option(
    None, "--temporal", metavar="ALPHA",
    help="Smooth every detector's certainty over consecutive frames, c = ALPHA new + (1 - ALPHA) previous, "
    "ALPHA in (0, 1]; off by default. See docs/methods/temporal.md.",
)


def temporal_params(alpha: float | None, *, option: str = "--temporal") -> TemporalParams | None:
    """The certainty filter of ``--temporal ALPHA`` (its other settings the defaults); None when not given."""
    if alpha is None:
        return None
    try:
        return TemporalParams(alpha=alpha)
    except InvalidParameterError:
        raise UsageError(option, "a weight of the new frame in (0, 1], e.g. 0.5", alpha) from None


PARAMS_OPTION = typer.Option(
    None, "--params",
    help="Detector settings file (JSON, e.g. from `workbench tune`) over the rig's (tune: its starting point); see docs/tune.md.",
)
CALIBRATION_OPTION = typer.Option(
    None, "--calibration", help="Stereo calibration file (OpenCV YAML); default: each session's own."
)


@dataclass(frozen=True)
class PipelineOptions:
    """The per-frame pipeline's options of a command, checked (see :func:`pipeline_options`).

    Attributes
    ----------
    matcher : Matcher
    disparity : DisparitySetting
        ``--disparity``: the matcher's output filtered (default) or raw (:meth:`StereoParams.raw`).
    calibration : Path or None
        ``--calibration``: a calibration file for every session; None = each session's own.
    num_disparities : int
    camera_height_m : float
    params : Path or None
        ``--params``: a detector settings file over the rig's (tune: the settings it starts from).
    tracking : bool
        ``--tracking/--no-tracking`` (commands whose frames carry state).
    temporal : float or None
        ``--temporal ALPHA``; None = off.
    """

    matcher: Matcher = Matcher.SGBM
    disparity: DisparitySetting = DisparitySetting.FILTERED
    calibration: Path | None = None
    num_disparities: int = NUM_DISPARITIES_OPTION.default
    camera_height_m: float = CAMERA_HEIGHT_OPTION.default
    params: Path | None = None
    tracking: bool = True
    temporal: float | None = None

    def __post_init__(self) -> None:
        check_camera_height(self.camera_height_m)
        temporal_params(self.temporal)
        _ = self.stereo  # the matcher's settings (a range not a multiple of 16) checked now

    @property
    def stereo(self) -> StereoParams:
        """The disparity stage's settings: ``--disparity``'s named setting of ``--matcher`` and ``--num-disparities``."""
        return StereoParams.of(self.disparity, matcher=self.matcher, num_disparities=self.num_disparities)

    @property
    def smoothing(self) -> TemporalParams | None:
        """The ``--temporal`` certainty filter, or None."""
        return temporal_params(self.temporal)

    @property
    def inputs(self) -> tuple[Path | None, ...]:
        """The files these options read, which no output may replace."""
        return (self.calibration, self.params)

    def rig_params(self, calib: StereoCalibration, *, num_disparities: int | None = None) -> RigParams:
        """The detectors' settings for a session's rig, with the ``--params`` file's overrides (checked).

        `num_disparities`: the matcher's range on `calib`'s images when it is
        not ``--num-disparities`` (a reduced working size).
        """
        nd = self.num_disparities if num_disparities is None else num_disparities
        rig = calibration_rig_params(calib, height_m=self.camera_height_m, num_disparities=nd)
        return load_params(self.params, rig)

    def pipeline(self, calib: StereoCalibration, methods: Sequence[MethodSpec], *, fast: bool = False):
        """The run's :class:`~workbench.pipeline.Pipeline` for a session's rig, and the rig at its working size.

        With `fast` (``--fast``), the :data:`~freepath.stereo.StereoPreset.FAST`
        preset: the rectified pair reduced to :data:`~freepath.stereo.FAST_ROWS`
        rows, the matcher's range and the rig scaled, and every later stage
        (and what is logged) at that size. Returns ``(pipeline, calibration)``,
        the calibration of the working size (for the logged cameras).
        """
        maps = rectification_maps(calib)
        if not fast:
            return Pipeline(maps=maps, stereo=self.stereo, methods=methods, params=self.rig_params(calib)), calib
        stereo, rows = preset_params(
            StereoPreset.FAST, image_rows=calib.image_shape[0], num_disparities=self.num_disparities,
            setting=self.disparity, matcher=self.matcher,
        )
        shape = reduced_shape(calib.image_shape, rows=rows)
        work = working_calibration(calib, shape)
        params = self.rig_params(work, num_disparities=stereo.num_disparities)
        return Pipeline(maps=maps, stereo=stereo, methods=methods, params=params, work_shape=shape), work


#: The parameters :func:`pipeline_options` declares: (name, type, option); the last two only with `carried`.
_PIPELINE_PARAMETERS = (
    ("matcher", Matcher, MATCHER_OPTION),
    ("disparity", DisparitySetting, DISPARITY_OPTION),
    ("calibration", Path | None, CALIBRATION_OPTION),
    ("num_disparities", int, NUM_DISPARITIES_OPTION),
    ("camera_height_m", float, CAMERA_HEIGHT_OPTION),
    ("params", Path | None, PARAMS_OPTION),
    ("tracking", bool, TRACKING_OPTION),
    ("temporal", float | None, TEMPORAL_OPTION),
)
_CARRIED = ("tracking", "temporal")


def pipeline_options(*, carried: bool = False) -> Callable[[Callable], Callable]:
    """Declare the pipeline's options on a command, in place of its parameter ``pipeline: PipelineOptions``.

    Typer reads a command's options from its signature: the decorated
    command's signature has ``--matcher``, ``--disparity``, ``--calibration``,
    ``--num-disparities``, ``--camera-height-m`` and ``--params`` (with
    `carried`, for runs whose frames carry state, also
    ``--tracking/--no-tracking`` and ``--temporal``) where ``pipeline`` stood,
    and the command is called with them gathered into one checked
    :class:`PipelineOptions`.
    """
    declared = [(name, kind, option) for name, kind, option in _PIPELINE_PARAMETERS if carried or name not in _CARRIED]

    def decorate(command: Callable) -> Callable:
        signature = inspect.signature(command)
        hints = typing.get_type_hints(command)
        parameters = []
        for parameter in signature.parameters.values():
            if parameter.name == "pipeline":
                parameters += [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=option,
                                                 annotation=kind) for name, kind, option in declared]
            else:
                parameters.append(parameter.replace(annotation=hints.get(parameter.name, parameter.annotation)))

        @functools.wraps(command)
        def run(**values):
            options = PipelineOptions(**{name: values.pop(name) for name, _, _ in declared})
            return command(**values, pipeline=options)

        run.__signature__ = signature.replace(parameters=parameters, return_annotation=None)
        run.__annotations__ = {p.name: p.annotation for p in parameters}
        return run

    return decorate


# Options of the exchange commands, shared by export and import (coco, cvat).
ANNOTATIONS_OPTION = typer.Option(Path("annotations"), "--annotations", help="Annotation root.")

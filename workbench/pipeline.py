"""The per-frame pipeline as a library: rectification, grey images, disparity, denoising and the detectors.

Every command that runs detectors (detect, annotate, compare, tune, exchange's images) goes through
:class:`Pipeline`; its :class:`FrameProducts` keep each stage's output, so nothing is recomputed.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

import freepath
from freepath.rig import RigParams
from freepath.stereo import RectificationMaps, StereoCalibration, StereoParams, rectify, reduce_pair
from freepath.tracking import Tracker
from workbench.errors import WorkbenchError
from workbench.store.session import StereoFrame

# The stages :meth:`Pipeline.process` times, besides each detector (timed under its own name).
STAGE_RECTIFY = "rectify"  # rectification and grey conversion
STAGE_DISPARITY = "disparity"
STAGE_DENOISE = "denoise"
STAGE_SHARED = "shared"  # the per-frame products the detectors declared (freepath.shared), each computed once
STAGES = (STAGE_RECTIFY, STAGE_DISPARITY, STAGE_DENOISE, STAGE_SHARED)


class EmptySessionError(WorkbenchError):
    """The session has no frames to process."""

    exit_code = 3


#: ``NAME:denoise`` in ``--methods``: detector NAME on the denoised disparity.
DENOISE_SUFFIX = "denoise"


@dataclass(frozen=True)
class MethodSpec:
    """One method a run asks for: a registered detector, on the raw or on the denoised disparity.

    Attributes
    ----------
    label : str
        As given and reported: ``fuzzy`` or ``fuzzy:denoise``; the key of its
        timing, its carried state and its results.
    base : str
        The registered detector name.
    denoise : bool
        Run it on the denoised disparity (pixels the fuzzy paper's denoising
        removes are NaN), as in the fuzzy paper's Table 1.
    """

    label: str
    base: str
    denoise: bool = False

    @classmethod
    def of(cls, method: str | MethodSpec) -> MethodSpec:
        """A spec as it is, a plain detector name as the detector on the raw disparity."""
        return method if isinstance(method, MethodSpec) else cls(label=method, base=method)


def denoised_disparity(disparity: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """`disparity` with the pixels the denoising removes (not `kept`) set to NaN."""
    return np.where(kept, disparity, np.float32(np.nan))


@dataclass(frozen=True)
class Pipeline:
    """Everything fixed for a run: rectification maps and each stage's settings.

    Attributes
    ----------
    maps : RectificationMaps
        Computed once from the calibration.
    stereo : StereoParams
    methods : tuple of MethodSpec
        The methods, run in this order, each on the disparity its spec asks
        for (a plain detector name is taken as that detector on the raw
        disparity: :meth:`MethodSpec.of`).
    params : RigParams
        For the rig at the working size (:func:`working_calibration`).
    work_shape : (int, int) or None
        ``(rows, cols)`` the rectified pair is reduced to
        (:func:`freepath.stereo.reduce_pair`, of :func:`~freepath.stereo.reduced_shape`) before the disparity: every later stage, and what is logged, is at
        that size (``--fast``). None: the rectified size.

    Notes
    -----
    What several detectors compute alike on one map (:mod:`freepath.shared`)
    is declared by their registered methods; the pipeline gathers the needs
    of its methods per map (raw and denoised) once, at construction
    (:attr:`needs`), and computes them once per frame in the stage
    ``shared``, before the detectors.
    """

    maps: RectificationMaps
    stereo: StereoParams
    methods: tuple[MethodSpec, ...]
    params: RigParams
    work_shape: tuple[int, int] | None = None
    needs: dict[bool, tuple[freepath.Need, ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "methods", tuple(MethodSpec.of(m) for m in self.methods))
        object.__setattr__(self, "needs", shared_needs(self.methods, self.params))

    def process(self, frame: StereoFrame, *, tracker: Tracker | None = None) -> FrameProducts:
        """Run every stage on one decoded pair, timing each (ms).

        With a `tracker`, what carries over from the previous frame (the
        ransac plane track, the smoothed certainties) is used and updated.
        """
        return self.detect(self.prepare(frame), tracker=tracker)

    def prepare(self, frame: StereoFrame) -> PreparedFrame:
        """The stages before the detectors: rectification, grey images, disparity, denoising, shared products.

        They carry nothing between frames, so frames can be prepared ahead of
        the detectors (:func:`stream`).
        """
        timings: dict[str, float] = {}
        lap = _Laps(timings)
        left, right = rectify(self.maps, frame.left, frame.right)
        if self.work_shape is not None:
            left, right, _ = reduce_pair(left, right, rows=self.work_shape[0])
        left_grey, right_grey = grey_image(left), grey_image(right)
        lap(STAGE_RECTIFY)
        disparity = freepath.compute_disparity(left_grey, right_grey, params=self.stereo)
        lap(STAGE_DISPARITY)
        kept = freepath.denoise_mask(disparity, params=self.params.denoise)
        # the denoised map once, for every spec that asks for it
        denoised = denoised_disparity(disparity, kept) if any(s.denoise for s in self.methods) else None
        lap(STAGE_DENOISE)
        maps = {False: disparity, True: denoised}
        shared = {on: freepath.compute_shared(maps[on], needs) if needs else None for on, needs in self.needs.items()}
        lap(STAGE_SHARED)
        return PreparedFrame(frame, left, right, left_grey, maps, kept, shared, timings)

    def detect(self, prepared: PreparedFrame, *, tracker: Tracker | None = None) -> FrameProducts:
        """The detectors on a prepared frame, in the order of :attr:`methods`, each timed under its label."""
        timings = dict(prepared.timings_ms)
        lap = _Laps(timings)
        if tracker is not None:
            tracker.start_frame(prepared.frame.index)
        results = []
        for spec in self.methods:
            results.append(run_detector(
                spec.base, prepared.maps[spec.denoise], params=self.params, image=prepared.left_grey, tracker=tracker,
                label=spec.label, shared=prepared.shared[spec.denoise],
            ))
            lap(spec.label)
        return FrameProducts(
            left=prepared.left, right=prepared.right, disparity=prepared.maps[False], kept=prepared.kept,
            results=tuple(results), timings_ms=timings, labels=tuple(s.label for s in self.methods),
        )


class _Laps:
    """Writes the milliseconds since the last lap (or its creation) into `timings` under each stage's name."""

    def __init__(self, timings: dict[str, float]) -> None:
        self.timings = timings
        self.clock = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = (now - self.clock) * 1e3
        self.clock = now


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """A frame after :meth:`Pipeline.prepare`: everything the detectors read."""

    frame: StereoFrame
    left: np.ndarray
    right: np.ndarray
    left_grey: np.ndarray
    maps: dict[bool, np.ndarray | None]  # the raw (False) and the denoised (True, None unless asked for) disparity
    kept: np.ndarray
    shared: dict[bool, freepath.SharedProducts | None]  # per map, None when no method declared needs
    timings_ms: dict[str, float]


def run_detector(
    name: str,
    disparity: np.ndarray,
    *,
    params: RigParams,
    image: np.ndarray | None,
    tracker: Tracker | None = None,
    label: str | None = None,
    shared: freepath.SharedProducts | None = None,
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
    shared : freepath.SharedProducts, optional
        The products of this very map the run's methods declared (:func:`shared_needs`).
    """
    settings = params.for_method(name)
    if tracker is None:
        return freepath.detect(name, disparity, params=settings, image=image, shared=shared)
    return tracker.detect(label or name, name, disparity, params=settings, image=image, shared=shared)


def carries_state(methods, *, tracking: bool, temporal) -> bool:
    """Whether a frame's results depend on the previous frames: `temporal` smoothing, or a stateful detector
    (a registered ``track`` hook, ransac's Kalman plane) among `methods` (MethodSpecs or names) with `tracking`.

    Such a run's frames go through one :class:`~freepath.tracking.Tracker` in order (the engine hands it
    along a run's chunks).
    """
    return temporal is not None or (
        tracking and any(freepath.get_method(MethodSpec.of(m).base).track is not None for m in methods))


def shared_needs(methods, params: RigParams) -> dict[bool, tuple[freepath.Need, ...]]:
    """The shared products `methods` (MethodSpecs or names) declare with `params`, per map (False raw, True denoised).

    Each distinct need once, in the order first declared.
    """
    out: dict[bool, dict[freepath.Need, None]] = {False: {}, True: {}}
    for spec in (MethodSpec.of(m) for m in methods):
        for need in freepath.get_method(spec.base).needs_for(params.for_method(spec.base)):
            out[spec.denoise].setdefault(need)
    return {on: tuple(needs) for on, needs in out.items()}





@dataclass(frozen=True, eq=False)
class FrameProducts:
    """What the pipeline made of one frame (see :meth:`Pipeline.process`)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    kept: np.ndarray
    results: tuple[freepath.DetectionResult, ...]  # in the order of the pipeline's methods
    timings_ms: dict[str, float]  # by stage and by method label
    labels: tuple[str, ...] = ()  # each result's method label (``fuzzy``, ``fuzzy:denoise``)


def grey_image(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


# --------------------------------------------------------------------------
# The working size
# --------------------------------------------------------------------------


def working_calibration(calib: StereoCalibration, shape: tuple[int, int]) -> StereoCalibration:
    """The rectified rig as seen in its images reduced to `shape` by area averaging.

    Parameters
    ----------
    calib : StereoCalibration
        The rig at its own image size.
    shape : (int, int)
        ``(rows, cols)`` of the reduced images.

    Returns
    -------
    StereoCalibration
        At `shape`, with the same rectifying rotations and the projections
        and camera matrices scaled. Not for rectifying: the pipeline rectifies
        at full size with `calib`'s maps and then reduces.

    Notes
    -----
    Reducing by ``s_x = cols' / cols`` (``s_y`` alike) moves a pixel centre
    ``x`` to ``x' = (x + 1/2) s_x - 1/2``, so ``f' = s f`` and ``c' = (c +
    1/2) s - 1/2``; a disparity becomes ``d' = s_x d``, and
    ``Q' = s_x Q A`` with ``A`` taking ``(x', y', d', 1)`` back to ``(x, y, d, 1)``.
    """
    rows, cols = calib.image_shape
    if tuple(shape) == (rows, cols):
        return calib
    sx, sy = shape[1] / cols, shape[0] / rows
    to_small = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    back = np.array([
        [1 / sx, 0.0, 0.0, 0.5 / sx - 0.5], [0.0, 1 / sy, 0.0, 0.5 / sy - 0.5], [0.0, 0.0, 1 / sx, 0.0], [0.0, 0.0, 0.0, 1.0],
    ])
    return StereoCalibration(
        K1=to_small @ calib.K1, D1=calib.D1, K2=to_small @ calib.K2, D2=calib.D2, R=calib.R, T=calib.T,
        image_shape=tuple(shape), R1=calib.R1, R2=calib.R2, P1=to_small @ calib.P1, P2=to_small @ calib.P2,
        Q=(calib.Q @ back) * sx,  # homogeneous: scaled back to OpenCV's form, Q[0, 0] = 1
    )


# --------------------------------------------------------------------------
# Overlapping stages
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StreamedFrame:
    """One frame out of :func:`stream`: the pair as read, what the pipeline made of it, and its read time."""

    frame: StereoFrame
    products: FrameProducts
    read_ms: float


#: Frames each stage may hold ready for the next: enough to ride out one slow frame, little memory.
STREAM_DEPTH = 2
_POLL_S = 0.1  # how often a blocked stage looks whether the run was stopped


def stream(
    frames: Iterable[StereoFrame], pipeline: Pipeline, *, tracker: Tracker | None = None, overlap: bool = True,
) -> Iterator[StreamedFrame]:
    """The pipeline over `frames`, in their order, with reading, preparing and detecting overlapped.

    Parameters
    ----------
    frames : iterable of StereoFrame
        Decoded pairs; consumed in a thread of its own when `overlap`.
    pipeline : Pipeline
    tracker : Tracker, optional
        Carried from frame to frame by the detector stage alone, in frame order.
    overlap : bool
        False: one frame at a time in the caller's thread (the same products).

    Yields
    ------
    StreamedFrame
        In the order of `frames`; the caller's own work on each (logging)
        overlaps with the next frames' reading, preparing and detecting.

    Notes
    -----
    Three threads, one per stage (read and decode; rectify, disparity,
    denoise and the shared products; the detectors), linked by queues of
    :data:`STREAM_DEPTH` frames, and the caller's thread as the fourth stage.
    Threads suffice: OpenCV (decoding, remapping, matching, filtering) and
    NumPy's array operations release the GIL. Each stage handles one frame
    at a time in order and the only state carried between frames (the
    tracker) lives in one stage, so the products are those of the serial
    run. An error in any stage stops the others and is raised here, after
    the frames before it; closing the generator stops the threads.
    """
    if not overlap:
        yield from _serial(frames, pipeline, tracker)
        return
    stop = threading.Event()
    read_q: queue.Queue = queue.Queue(STREAM_DEPTH)
    prepared_q: queue.Queue = queue.Queue(STREAM_DEPTH)
    done_q: queue.Queue = queue.Queue(STREAM_DEPTH)
    workers = [
        threading.Thread(target=_read_stage, args=(frames, read_q, stop), name="pipeline-read", daemon=True),
        threading.Thread(target=_map_stage, args=(read_q, prepared_q, stop, _preparer(pipeline)),
                         name="pipeline-prepare", daemon=True),
        threading.Thread(target=_map_stage, args=(prepared_q, done_q, stop, _detector(pipeline, tracker)),
                         name="pipeline-detect", daemon=True),
    ]
    for worker in workers:
        worker.start()
    try:
        while True:
            item = _take(done_q, stop, workers)
            if item is _END:
                return
            yield StreamedFrame(*item)
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=30.0)


def _serial(frames: Iterable[StereoFrame], pipeline: Pipeline, tracker: Tracker | None) -> Iterator[StreamedFrame]:
    clock = time.perf_counter()
    for frame in frames:
        read_ms = (time.perf_counter() - clock) * 1e3
        products = pipeline.process(frame, tracker=tracker)
        yield StreamedFrame(frame, products, read_ms)
        clock = time.perf_counter()


def _preparer(pipeline: Pipeline):
    def prepare(item: tuple[StereoFrame, float]) -> tuple[PreparedFrame, float]:
        frame, read_ms = item
        return pipeline.prepare(frame), read_ms

    return prepare


def _detector(pipeline: Pipeline, tracker: Tracker | None):
    def detect(item: tuple[PreparedFrame, float]) -> tuple[StereoFrame, FrameProducts, float]:
        prepared, read_ms = item
        return prepared.frame, pipeline.detect(prepared, tracker=tracker), read_ms

    return detect


class _Failure:
    """An exception raised in a stage, passed down to be raised in the caller's thread."""

    def __init__(self, error: BaseException) -> None:
        self.error = error


_END = object()  # after the last frame


def _read_stage(frames: Iterable[StereoFrame], out: queue.Queue, stop: threading.Event) -> None:
    iterator = iter(frames)
    try:
        while not stop.is_set():
            clock = time.perf_counter()
            try:
                frame = next(iterator)
            except StopIteration:
                break
            # each item is a 1-tuple of its payload, so that a payload is never taken for _END or a _Failure
            if not _put(out, ((frame, (time.perf_counter() - clock) * 1e3),), stop):
                return
        _put(out, _END, stop)
    except BaseException as error:  # noqa: BLE001 - raised again in the caller's thread
        _put(out, _Failure(error), stop)
    finally:
        close = getattr(iterator, "close", None)
        if close is not None:
            close()


def _map_stage(source: queue.Queue, out: queue.Queue, stop: threading.Event, work) -> None:
    try:
        while not stop.is_set():
            item = _get(source, stop)
            if item is None:
                return
            if item is _END or isinstance(item, _Failure):
                _put(out, item, stop)
                return
            if not _put(out, (work(item[0]),), stop):
                return
    except BaseException as error:  # noqa: BLE001 - raised again in the caller's thread
        _put(out, _Failure(error), stop)


def _put(out: queue.Queue, item, stop: threading.Event) -> bool:
    """Put `item`, waiting while the next stage is busy; False when the run was stopped meanwhile."""
    while not stop.is_set():
        try:
            out.put(item, timeout=_POLL_S)
            return True
        except queue.Full:
            continue
    return False


def _get(source: queue.Queue, stop: threading.Event):
    """The next item, or None when the run was stopped while waiting."""
    while not stop.is_set():
        try:
            return source.get(timeout=_POLL_S)
        except queue.Empty:
            continue
    return None


def _take(done: queue.Queue, stop: threading.Event, workers: list[threading.Thread]):
    """The next finished frame as ``(frame, products, read_ms)``, or _END; a stage's error is raised here."""
    while True:
        try:
            item = done.get(timeout=_POLL_S)
        except queue.Empty:
            if not any(w.is_alive() for w in workers) and done.empty():
                raise RuntimeError("pipeline stages ended without finishing the run") from None
            continue
        if isinstance(item, _Failure):
            raise item.error
        return item if item is _END else item[0]

"""A labelling page's frames: computed once, cached, computed ahead, and changed only through the store.

:class:`LabellingSession` is what the page's server asks of a session. It
keeps, per frame seen, the pipeline's products and what was drawn from them
(a bounded cache, least recently used out), computes the next frames'
products in a background thread that yields to the frame a person is
working on, and writes every change through :class:`Annotator` to the
annotation store with its rules: the version a change is based on, the
protection of reviewed and imported masks, the history with the strokes.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from freepath.errors import FreepathWarning
from freepath.metrics import FREE, IGNORE
from freepath.proposal import Proposal, SeedLabel
from freepath.stereo import rectify

from workbench.annotating.core import Annotator, Preparation, Previous, rebuild_conflict, started_from, stored_strokes
from workbench.errors import WorkbenchError
from workbench.pipeline import FrameProducts
from workbench.store.annotations import FrameRecord, FrameStatus, StaleRecordError
from workbench.store.session import SessionReader, StereoFrame
from workbench.store.strokes import StrokeRecord

#: Frames whose products are kept (disparity, detections, proposal): about 12 MB each at 1242 x 375.
CACHE_FRAMES = 12
#: Frames computed ahead of the one shown.
AHEAD_FRAMES = 3
#: A pause longer than this on one frame counts as this much work on it (the person went away).
MAX_ACTIVE_GAP_S = 60.0

_LOOK_UP = object()  # a caller that has not found the previous frame already: find it
_LAYER_DISPARITY = "disparity"
_LAYER_SEEDS = "seeds"
_CERTAINTY = "certainty:"


class LabellingError(WorkbenchError):
    """A page's request the session cannot carry out; `kind` tells the page which."""

    exit_code = 1
    kind = "bad_request"


class FrameUnknownError(LabellingError):
    kind = "not_found"


class StaleWriteError(LabellingError):
    """The change was based on a version of the frame that is no longer current."""

    kind = "stale"

    def __init__(self, message: str, *, current: FrameRecord | None) -> None:
        super().__init__(message)
        self.current = current


class ProtectedFrameError(LabellingError):
    """The change would replace a reviewed or imported mask, and the page did not say so."""

    kind = "protected"


class NoPreviousError(LabellingError):
    kind = "no_previous"


@dataclass(frozen=True)
class Touch:
    """One change made on the page: what, when, and the frame's mask and strokes after it."""

    action: str  # strokes, accept, previous
    time_ns: int  # wall clock, ns since the Unix epoch
    mask_png: bytes  # kept encoded: a few kB instead of rows x cols bytes
    strokes: tuple[StrokeRecord, ...]

    @property
    def mask(self) -> np.ndarray:
        return _decode_png(self.mask_png)


@dataclass
class FrameWork:
    """What a person did to one frame in this work session, for the report."""

    index: int
    time_ns: int  # the frame's capture time
    before_png: bytes  # the mask shown when first changed (stored or proposed)
    status: str = ""
    touches: list[Touch] = field(default_factory=list)
    seconds: float = 0.0  # time the page showed it, pauses capped at MAX_ACTIVE_GAP_S

    @property
    def before(self) -> np.ndarray:
        return _decode_png(self.before_png)


@dataclass(eq=False)
class _Frame:
    """A frame's cached products and what was drawn from them."""

    index: int
    time_ns: int
    source_name: str | None
    products: FrameProducts
    image_jpeg: bytes
    proposals: dict[tuple, Proposal] = field(default_factory=dict)  # by what seeded them
    pngs: dict[tuple, bytes] = field(default_factory=dict)  # rendered layers, by name and version
    prepared: Preparation | None = None  # what the frame's proposals share (superpixels, cues, the warp)

    def __post_init__(self) -> None:
        if self.prepared is None:
            self.prepared = Preparation(self.products)


class LabellingSession:
    """The frames of one session as a labelling page sees them.

    Parameters
    ----------
    session : path-like
        The session (.mcap).
    annotator : Annotator
        The store, pipeline and proposal settings.
    cache_frames : int
        Frames whose products are kept, >= 1.
    ahead : int
        Frames computed ahead of the one last shown, >= 0.
    """

    def __init__(self, session, annotator: Annotator, *, cache_frames: int = CACHE_FRAMES,
                 ahead: int = AHEAD_FRAMES) -> None:
        self.annotator = annotator
        self.store = annotator.store
        self.session_path = Path(session)
        self._reader = SessionReader(session)
        self._reader_lock = threading.Lock()
        self.times = {i: t.left_time_ns for i, t in self._reader.frame_times().items()}
        self.indices = sorted(self.times)
        #: (rows, cols) of the rectified images, px
        self.image_shape: tuple[int, int] = tuple(np.asarray(annotator.pipeline.maps.left_map1).shape[:2])
        self._cache: collections.OrderedDict[int, _Frame] = collections.OrderedDict()
        self._cache_frames, self._ahead = max(1, cache_frames), max(0, ahead)
        self._lock = threading.RLock()  # the cache and the work log
        self._computing: dict[int, threading.Event] = {}
        self._frame_locks: dict[int, threading.Lock] = collections.defaultdict(threading.Lock)
        self._foreground = 0  # requests a person waits for: the prefetcher yields to them
        self._wake = threading.Condition(self._lock)
        self._wanted: list[int] = self._first_frames()  # the page opens on the first frame not reviewed
        self._stopping = False
        self.work: dict[int, FrameWork] = {}
        self.seconds: dict[int, float] = {}  # time each frame was shown, by index
        self._shown: tuple[int, float] | None = None
        self._prefetcher = threading.Thread(target=self._prefetch_loop, name="labelling-prefetch", daemon=True)
        self._prefetcher.start()

    # -- life ----------------------------------------------------------------------

    def _first_frames(self) -> list[int]:
        done = {r.index for r in self.store.frames() if r.status in (FrameStatus.REVIEWED, FrameStatus.IMPORTED)}
        first = next((i for i in self.indices if i not in done), self.indices[0] if self.indices else None)
        return [] if first is None else [i for i in self.indices if i >= first][: 1 + self._ahead]

    def close(self) -> None:
        """Stop computing ahead; the work log is kept."""
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        self._prefetcher.join(timeout=30)

    @property
    def layers(self) -> list[str]:
        return [_LAYER_DISPARITY, _LAYER_SEEDS, *(_CERTAINTY + m.label for m in self.annotator.methods)]

    # -- what the page reads ---------------------------------------------------------

    def frame_items(self) -> list[dict]:
        """Every frame of the session with its stored status and version (one read of the index)."""
        records = {r.index: r for r in self.store.frames()}
        return [_item(i, self.times[i], records.get(i)) for i in self.indices]

    def show(self, index: int) -> dict:
        """The state of frame `index` as the page shows it; the frames after it are computed ahead."""
        self._check_index(index)
        with self._wake:
            self._note_time(index)
            self._wanted = [i for i in self.indices if index < i][: self._ahead]
            self._wake.notify_all()
        with self._working():
            return self._state(index)

    def image_jpeg(self, index: int) -> bytes:
        with self._working():
            return self._frame(index).image_jpeg

    def mask_png(self, index: int, *, outline: bool = False) -> bytes:
        with self._working():
            return self._mask_png(index, outline=outline)

    def _mask_png(self, index: int, *, outline: bool) -> bytes:
        mask, key = self._shown_mask(index, self.store.get(index))
        return self._png(index, ("outline" if outline else "mask", key),
                         lambda: _outline_rgba(mask) if outline else _mask_rgba(mask))

    def layer_png(self, index: int, name: str) -> bytes:
        if name not in self.layers:
            raise FrameUnknownError(f"no layer {name!r}; the layers are {', '.join(self.layers)}")
        with self._working():
            frame = self._frame(index)
            if name == _LAYER_DISPARITY:
                return self._png(index, (name,), lambda: _disparity_rgba(frame.products.disparity))
            if name == _LAYER_SEEDS:
                proposal, key = self._current_proposal(index, self.store.get(index))
                return self._png(index, (name, key), lambda: _seeds_rgba(proposal.seeds))
            label = name[len(_CERTAINTY):]
            result = frame.products.results[list(frame.products.labels).index(label)]
            return self._png(index, (name,), lambda: _certainty_rgba(result.certainty))

    # -- what the page changes ---------------------------------------------------------

    def set_strokes(self, index: int, strokes: Sequence[StrokeRecord], *, expected_version: int | None,
                    replace: bool = False) -> dict:
        """Frame `index`'s mask recomputed from exactly `strokes` (none: the plain proposal), and written."""
        self._check_index(index)
        with self._working(), self._frame_lock(index):
            record = self._checked_base(index, expected_version, replace=replace, action="correct")
            if strokes and not replace and rebuild_conflict(record) is not None:
                raise ProtectedFrameError(rebuild_conflict(record))
            previous = self._previous(index, record)
            before = self._shown_mask(index, record, previous)[0]
            frame = self._frame(index)
            proposal = self._proposal(frame, previous, strokes)
            # removing every stroke is an explicit action: the proposal may replace the frame's edits
            written = self._write(index, frame, proposal, previous, strokes, record, force=replace or not strokes)
            self._log_work(index, before, written, proposal.mask, "strokes")
            return self._state(index)

    def accept(self, index: int, *, expected_version: int | None) -> dict:
        """Mark frame `index` reviewed; an unsaved proposal is written as reviewed."""
        self._check_index(index)
        with self._working(), self._frame_lock(index):
            record = self._checked_base(index, expected_version, replace=True, action="accept")
            previous = self._previous(index, None) if record is None else None
            mask = self._shown_mask(index, record, previous)[0]
            if record is None:
                frame = self._frame(index)
                proposal = self._proposal(frame, previous, ())
                written = self._write(index, frame, proposal, previous, (), None, status=FrameStatus.REVIEWED)
            elif record.status is FrameStatus.REVIEWED:
                written = record
            else:
                written = self._guarded(index, lambda: self.store.set_status(
                    index, FrameStatus.REVIEWED, expected_version=record.version))
            self._log_work(index, mask, written, mask, "accept")
            return self._state(index)

    def start_from_previous(self, index: int, *, expected_version: int | None, replace: bool = False) -> dict:
        """Frame `index` recomputed from the nearest earlier stored mask, its strokes kept."""
        self._check_index(index)
        with self._working(), self._frame_lock(index):
            record = self._checked_base(index, expected_version, replace=replace, action="restart")
            previous = self.annotator.chosen_previous(index)
            if previous is None:
                raise NoPreviousError(f"no frame before {index} has a mask in {self.store.folder} to start from")
            before = self._shown_mask(index, record)[0]
            frame = self._frame(index)
            strokes = stored_strokes(record)
            proposal = self._proposal(frame, previous, strokes)
            written = self._write(index, frame, proposal, previous, strokes, record, status=FrameStatus.EDITED,
                                  force=True)
            self._log_work(index, before, written, proposal.mask, "previous")
            return self._state(index)

    # -- the frame's data ---------------------------------------------------------------

    def _frame(self, index: int) -> _Frame:
        """The cached frame, computed here if nobody is computing it; waits only for this frame."""
        self._check_index(index)
        while True:
            with self._lock:
                if index in self._cache:
                    self._cache.move_to_end(index)
                    return self._cache[index]
                event = self._computing.get(index)
                if event is None:
                    event = self._computing[index] = threading.Event()
                    break
            event.wait()
        try:
            frame = self._compute(index)
            with self._lock:
                self._cache[index] = frame
                while len(self._cache) > self._cache_frames:
                    self._cache.popitem(last=False)
            return frame
        finally:
            with self._lock:
                self._computing.pop(index).set()

    def _compute(self, index: int) -> _Frame:
        stereo = self._read(index)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FreepathWarning)  # a detector that sees nothing just seeds nothing
            products = self.annotator.pipeline.process(stereo)
        ok, jpeg = cv2.imencode(".jpg", products.left, [cv2.IMWRITE_JPEG_QUALITY, 92])
        # the right image is not shown: keep the products small
        products = FrameProducts(left=products.left, right=products.left[:0], disparity=products.disparity,
                                 kept=products.kept, results=products.results, timings_ms=products.timings_ms,
                                 labels=products.labels)
        return _Frame(index, stereo.left_time_ns, stereo.source_name, products, jpeg.tobytes())

    def _read(self, index: int) -> StereoFrame:
        with self._reader_lock:
            for stereo in self._reader.frames(indices=[index]):
                return stereo
        raise FrameUnknownError(f"frame {index} cannot be read from {self._reader.path}")

    def left_image(self, index: int) -> np.ndarray | None:
        """Frame `index`'s rectified left image (cached or read), None if the session lacks it."""
        with self._lock:
            cached = self._cache.get(index)
        if cached is not None:
            return cached.products.left
        if index not in self.times:
            return None
        stereo = self._read(index)
        return rectify(self.annotator.pipeline.maps, stereo.left, stereo.right)[0]

    def _previous(self, index: int, record: FrameRecord | None) -> Previous | None:
        annotated = {r.index for r in self.store.frames() if r.index < index}
        return self.annotator.previous_for(index, record, annotated=annotated.__contains__,
                                           left_image=self.left_image)

    def _proposal(self, frame: _Frame, previous: Previous | None, strokes: Sequence[StrokeRecord]) -> Proposal:
        """The proposal from these inputs, computed once per frame and inputs."""
        key = (None if previous is None else (previous.index, previous.chosen, _digest(previous.mask)),
               tuple(_stroke_key(s) for s in strokes))
        with self._lock:
            found = frame.proposals.get(key)
        if found is None:
            found = self.annotator.propose(frame.products, previous, list(strokes), prepared=frame.prepared)
            with self._lock:
                if len(frame.proposals) >= 8:  # undo and redo revisit a few; more are not kept
                    frame.proposals.pop(next(iter(frame.proposals)))
                frame.proposals[key] = found
        return found

    def _current_proposal(self, index: int, record: FrameRecord | None,
                          previous: Previous | None | object = _LOOK_UP) -> tuple[Proposal, str]:
        """The proposal behind what is shown: its inputs as `record` (the store's now) holds them."""
        if previous is _LOOK_UP:
            previous = self._previous(index, record)
        proposal = self._proposal(self._frame(index), previous, stored_strokes(record))
        return proposal, _version_key(record) + "-" + _digest(proposal.seeds)

    def _shown_mask(self, index: int, record: FrameRecord | None,
                    previous: Previous | None | object = _LOOK_UP) -> tuple[np.ndarray, str]:
        """The stored mask, or the unsaved proposal where nothing is stored; with a key that changes with it.

        `previous`, where the caller has it, saves looking the previous frame up again.
        """
        if record is not None:
            return self.store.read_mask(index), _version_key(record)
        proposal, key = self._current_proposal(index, None, previous)
        return proposal.mask, key

    def _png(self, index: int, key: tuple, render: Callable[[], np.ndarray]) -> bytes:
        frame = self._frame(index)
        with self._lock:
            found = frame.pngs.get(key)
        if found is None:
            ok, data = cv2.imencode(".png", render(), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            found = data.tobytes()
            with self._lock:
                if len(frame.pngs) >= 16:
                    frame.pngs.pop(next(iter(frame.pngs)))
                frame.pngs[key] = found
        return found

    # -- writing ----------------------------------------------------------------------

    def _checked_base(self, index: int, expected_version: int | None, *, replace: bool, action: str) -> FrameRecord | None:
        """The current record, if the page's change is based on it and may replace it."""
        record = self.store.get(index)
        current = None if record is None else record.version
        if current != expected_version:
            raise StaleWriteError(
                f"frame {index} was changed elsewhere (another tab or server) since this page read it "
                f"(version {expected_version}, now {current}); nothing was written. Reload the frame, then "
                f"{action} again", current=record)
        if record is not None and record.status in (FrameStatus.REVIEWED, FrameStatus.IMPORTED) and not replace:
            raise ProtectedFrameError(
                f"frame {index} is {record.status.value}; confirm to replace its mask. Nothing was written")
        return record

    def _write(self, index, frame: _Frame, proposal: Proposal, previous, strokes, record, *,
               status: FrameStatus | None = None, force: bool = False) -> FrameRecord:
        with self.store.frame_lock(index):  # batch stroke runs on this frame take turns with the page
            return self._guarded(index, lambda: self.annotator.write(
                index, frame.time_ns, frame.source_name, proposal, previous, list(strokes), status=status,
                expected_version=None if record is None else record.version, force=force))

    def _guarded(self, index: int, write: Callable[[], FrameRecord]) -> FrameRecord:
        try:
            return write()
        except StaleRecordError:
            current = self.store.get(index)
            raise StaleWriteError(
                f"frame {index} was changed elsewhere (another tab or server) while this change was computed; "
                "nothing was written. Reload the frame, then make the change again", current=current) from None

    # -- the work log -------------------------------------------------------------------

    def _log_work(self, index: int, before: np.ndarray, record: FrameRecord, after: np.ndarray, action: str) -> None:
        with self._lock:
            work = self.work.get(index)
            if work is None:
                work = self.work[index] = FrameWork(index, self.times[index], _encode_png(before))
            work.status = record.status.value
            work.touches.append(Touch(action, time.time_ns(), _encode_png(after), tuple(stored_strokes(record))))

    def _note_time(self, index: int | None) -> None:
        """The time since the last request goes to the frame shown (pauses capped); `index` is shown from now on."""
        now = time.monotonic()
        if self._shown is not None:
            shown, since = self._shown
            self.seconds[shown] = self.seconds.get(shown, 0.0) + min(now - since, MAX_ACTIVE_GAP_S)
            self._shown = (shown, now)
        if index is not None:
            self._shown = (index, now)

    def work_log(self) -> list[FrameWork]:
        """What was done to each frame changed in this work session, by index, with the time it was shown."""
        with self._lock:
            self._note_time(None)
            for index, work in self.work.items():
                work.seconds = self.seconds.get(index, 0.0)
            return [self.work[i] for i in sorted(self.work)]

    # -- computing ahead -----------------------------------------------------------------

    @contextlib.contextmanager
    def _working(self) -> Iterator[None]:
        """A request a person waits for: computing ahead pauses between frames meanwhile."""
        with self._wake:
            self._foreground += 1
            self._note_time(None)
        try:
            yield
        finally:
            with self._wake:
                self._foreground -= 1
                self._wake.notify_all()

    def _prefetch_loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping and (self._foreground or not self._next_wanted()):
                    self._wake.wait(timeout=1.0)
                if self._stopping:
                    return
                index = self._next_wanted()
            with contextlib.suppress(Exception):  # a frame that fails is reported when it is shown
                self._frame(index)
                self._mask_png(index, outline=False)  # and its proposal, with the previous frame's mask as it is now

    def _next_wanted(self) -> int | None:
        for index in self._wanted:
            if index not in self._cache and index not in self._computing:
                return index
        return None

    def _frame_lock(self, index: int) -> threading.Lock:
        with self._lock:
            return self._frame_locks[index]

    def _check_index(self, index: int) -> None:
        if index not in self.times:
            raise FrameUnknownError(f"the session has no frame {index}; its frames are "
                                    f"{self.indices[0]} ... {self.indices[-1]}")

    def _state(self, index: int) -> dict:
        record = self.store.get(index)
        previous = self._previous(index, record)
        mask, key = self._shown_mask(index, record, previous)
        labelled = mask != IGNORE
        item = _item(index, self.times[index], record)
        base = f"/api/frames/{index}"
        return {
            **item,
            "time_utc": _iso_utc(self.times[index]),
            "saved": record is not None,
            "decided_by": _decided_by(record, self.annotator),
            "strokes": [_stroke_json(s) for s in stored_strokes(record)],
            "free_fraction": float(np.count_nonzero(mask == FREE) / max(1, np.count_nonzero(labelled))),
            "shape": list(mask.shape),
            "previous_frame": None if previous is None else previous.index,
            "started_from_frame": started_from(record),
            "mask_url": f"{base}/mask?v={key}",
            "outline_url": f"{base}/outline?v={key}",
            "image_url": f"{base}/image",
            "layers": {name: f"{base}/layers/{name}?v={key}" for name in self.layers},
            "history": [] if record is None else [
                {"status": h.status.value, "time_utc": h.time_utc, "strokes": h.strokes} for h in record.history],
        }


def _item(index: int, time_ns: int, record: FrameRecord | None) -> dict:
    return {"index": index, "time_ns": time_ns, "status": "none" if record is None else record.status.value,
            "version": None if record is None else record.version}


def _decided_by(record: FrameRecord | None, annotator: Annotator) -> str:
    methods = ", ".join(m.label for m in annotator.methods)
    if record is None:
        return f"the proposal of {methods} (not saved)"
    what = {"proposal": f"the proposal of {', '.join(record.methods) or methods}",
            "strokes": f"{len(record.strokes)} stroke(s) on the proposal of {', '.join(record.methods) or methods}",
            "external": "a mask made outside annotate (imported or another tool)"}[record.kind.value]
    last = record.history[-1] if record.history else None
    when = "" if last is None else f", {last.status.value} {last.time_utc}"
    return what + when


def _stroke_json(stroke: StrokeRecord) -> dict:
    data = stroke.to_json()
    data.pop("frame", None)
    return data


def _stroke_key(stroke: StrokeRecord) -> tuple:
    return stroke.label, stroke.points_xy, stroke.radius_px


def _version_key(record: FrameRecord | None) -> str:
    return "0" if record is None else f"{record.version}.{record.mask_sha256[:12]}"


def _digest(array: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(array).tobytes(), digest_size=8).hexdigest()


def _encode_png(labels: np.ndarray) -> bytes:
    return cv2.imencode(".png", labels, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()


def _decode_png(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def _iso_utc(time_ns: int) -> str:
    seconds, ns = divmod(int(time_ns), 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(seconds)) + f".{ns // 1000:06d}Z"


# -- layers as RGBA (OpenCV's BGRA order) -----------------------------------------------------


def _mask_rgba(mask: np.ndarray) -> np.ndarray:
    out = np.zeros((*mask.shape, 4), np.uint8)
    out[mask == FREE] = (80, 200, 40, 255)  # green
    out[mask == IGNORE] = (128, 128, 128, 140)
    return out


def _outline_rgba(mask: np.ndarray) -> np.ndarray:
    free = (mask == FREE).astype(np.uint8)
    border = cv2.morphologyEx(free, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    border = cv2.dilate(border, np.ones((2, 2), np.uint8))
    out = np.zeros((*mask.shape, 4), np.uint8)
    out[border > 0] = (0, 230, 255, 255)  # yellow
    return out


def _disparity_rgba(disparity: np.ndarray) -> np.ndarray:
    valid = np.isfinite(disparity)
    top = float(np.percentile(disparity[valid], 99)) if valid.any() else 1.0
    scaled = np.zeros(disparity.shape, np.uint8)
    scaled[valid] = np.clip(disparity[valid] / max(top, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2BGRA)
    out[~valid, 3] = 0
    return out


def _certainty_rgba(certainty: np.ndarray) -> np.ndarray:
    valid = np.isfinite(certainty)
    scaled = np.zeros(certainty.shape, np.uint8)
    scaled[valid] = np.clip(certainty[valid] * 255.0, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2BGRA)
    out[~valid, 3] = 0
    return out


_SEED_COLOURS = {SeedLabel.NOT_FREE: (40, 40, 230, 255), SeedLabel.FREE: (40, 200, 40, 255),
                 SeedLabel.PROBABLY_NOT_FREE: (120, 120, 240, 110), SeedLabel.PROBABLY_FREE: (130, 230, 130, 110)}


def _seeds_rgba(seeds: np.ndarray) -> np.ndarray:
    out = np.zeros((*seeds.shape, 4), np.uint8)
    for label, colour in _SEED_COLOURS.items():
        out[seeds == label] = colour
    return out

"""The live view of ``workbench record --live``: the detectors on the incoming pairs, streamed to a Rerun viewer.

The capture loop hands each pair to :meth:`LiveView.offer`, which never
waits: the pair goes into a one-place slot (:class:`LatestPair`), replacing
one that detection has not taken yet (counted as not shown). A thread takes
the newest pair from the slot and sends it to a detection process, which
runs the :class:`~workbench.pipeline.Pipeline` on it and logs it with
:class:`~workbench.viz.rerun_log.DetectLog` (the layout and blueprint of
``workbench detect``) to an explicit :class:`rerun.RecordingStream`
connected over gRPC to a viewer, spawned or given (:func:`find_viewer`).
When detection falls behind, stale pairs are dropped instead of queued, so
the view lags by about one frame's processing, and the recording is never
held up by it. Detection runs in a process of its own, not a thread: the
detectors hold Python's interpreter lock for long stretches, which made the
capture thread miss the 30 fps slots of a paced source.

Per shown frame, the latency runs from the moment the capture loop got the
pair (the machine's monotonic clock) to the end of the frame's logging, the
stream's flush to the gRPC server included.

A viewer that cannot be spawned or reached is a :class:`ViewerError` when
the live view starts, before anything is recorded. A viewer lost during the
run, or a detector that fails, stops the live view only;
:attr:`LiveSummary.error` says why.
"""

from __future__ import annotations

import array
import contextlib
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import uuid
import warnings
from collections import Counter
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import cv2
import numpy as np
import rerun as rr

from freepath.errors import FreepathWarning
from freepath.stereo import StereoCalibration
from freepath.tracking import Tracker
from workbench.errors import UsageError, WorkbenchError, exit_code_for
from workbench.pipeline import STAGES as PIPELINE_STAGES
from workbench.pipeline import Pipeline
from workbench.store.session import EncodedImage, StereoFrame
from workbench.viz.entities import entity_name
from workbench.viz.rerun_log import APPLICATION_ID, DetectLog

#: The port a spawned viewer listens on (Rerun's own default); a viewer already there is used instead.
DEFAULT_VIEWER_PORT = 9876
#: Seconds a spawned viewer has to accept connections.
SPAWN_TIMEOUT_S = 20.0
#: Seconds to reach a viewer (TCP, then the first flush of the stream).
CONNECT_TIMEOUT_S = 5.0
#: Seconds one frame's flush to the viewer may take before the viewer counts as lost.
FRAME_FLUSH_TIMEOUT_S = 10.0
#: Seconds :meth:`LiveView.finish` waits for the frame being shown, then for the last flush.
FINISH_TIMEOUT_S = 30.0

#: How much lower the detection process's scheduling priority is (``nice``): on a busy machine the
#: capture gets the processor first, so that a paced source misses no slot because of the live view.
DETECTION_NICENESS = 10

# The timed stages of a live frame, as detect names them: "read" is the decoding here.
STAGE_READ = "read"
STAGE_LOG = "log"
_SCHEMES = ("rerun", "rerun+http", "rerun+https")
URL_GRAMMAR = "rerun+http://HOST:PORT/proxy (or rerun://, rerun+https://), or a PORT of this machine"


class ViewerError(WorkbenchError):
    """The Rerun viewer of the live view cannot be spawned or reached, or was lost."""

    exit_code = 4


# --------------------------------------------------------------------------
# The viewer
# --------------------------------------------------------------------------


def viewer_url(text: str, *, option: str = "--connect") -> tuple[str, str, int]:
    """``rerun+http://HOST:PORT/proxy`` (or a bare PORT, on 127.0.0.1) to ``(url, host, port)``.

    Raises
    ------
    UsageError
        Another scheme or path, or no host or port.
    """
    text = text.strip()
    if text.isdigit():
        text = f"rerun+http://127.0.0.1:{text}/proxy"
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError:  # a port that is not a number or out of range
        raise UsageError(option, URL_GRAMMAR, text) from None
    if parts.scheme not in _SCHEMES or parts.path != "/proxy" or not parts.hostname or port is None or port == 0:
        raise UsageError(option, URL_GRAMMAR, text)
    return text, parts.hostname, port


@dataclass
class Viewer:
    """A live stream connected to a viewer: :func:`connect_viewer` makes it, :meth:`close` ends it.

    Attributes
    ----------
    rec : rerun.RecordingStream
        The stream (its own, never Rerun's global one), log time off.
    url : str
        Where it streams to.
    spawned : bool
        The viewer was started for this run (it stays open afterwards).
    """

    rec: rr.RecordingStream
    url: str
    spawned: bool = False
    _closed: bool = field(default=False, repr=False)

    def flush(self, *, timeout_s: float) -> None:
        """Send everything logged so far; ViewerError when it cannot be sent within `timeout_s`."""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as error:  # Rerun's gRPC sink: not connected, connection severed, timed out
            raise ViewerError(f"lost the Rerun viewer at {self.url}: {error}") from None

    def close(self, *, timeout_s: float = FINISH_TIMEOUT_S) -> ViewerError | None:
        """Flush (at most `timeout_s`) and disconnect, once; the flush's failure, returned rather than raised."""
        if self._closed:
            return None
        self._closed = True
        problem = None
        try:
            self.flush(timeout_s=timeout_s)
        except ViewerError as error:
            problem = error
        finally:
            self.rec.disconnect()
        return problem


def find_viewer(connect: str | None) -> tuple[str, bool]:
    """The URL of the viewer at `connect`, checked to listen, or of one spawned when None; and whether it was.

    Spawning, like :meth:`rerun.RecordingStream.spawn`, uses a viewer that
    already listens on :data:`DEFAULT_VIEWER_PORT` of this machine, else
    starts ``rerun`` there, bound to 127.0.0.1 (``rerun.spawn`` would bind to
    every interface), detached: it stays open after the command.

    Raises
    ------
    UsageError
        A malformed URL.
    ViewerError
        Nothing listens at the URL; no ``rerun`` program, no display, or a
        viewer that exits or does not listen in time.
    """
    if connect is not None:
        url, host, port = viewer_url(connect)
        _reach(url, host, port)
        return url, False
    url, host, port = viewer_url(str(DEFAULT_VIEWER_PORT))
    if _listening(host, port):
        return url, False
    _spawn_viewer(port)
    return url, True


def connect_viewer(url: str, *, name: str, spawned: bool = False) -> Viewer:
    """A recording stream of its own connected to the viewer at `url`, checked by a first flush.

    Raises
    ------
    ViewerError
        The first flush fails: no Rerun viewer answers there.
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4().hex)
    rec.set_log_time_enabled(False)
    rec.connect_grpc(url)
    rec.send_recording_name(name)
    viewer = Viewer(rec, url, spawned=spawned)
    try:
        viewer.flush(timeout_s=CONNECT_TIMEOUT_S)
    except ViewerError:
        rec.disconnect()
        raise ViewerError(f"cannot stream to the Rerun viewer at {url}: it does not answer as a Rerun viewer") from None
    return viewer


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            return True
    except OSError:
        return False


def _reach(url: str, host: str, port: int) -> None:
    """Refuse at once a URL where nothing listens (Rerun itself would retry for seconds, then only log it)."""
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            return
    except OSError as error:
        reason = error.strerror or str(error) or type(error).__name__
    raise ViewerError(
        f"cannot reach the Rerun viewer at {url} ({reason}): start one there (`rerun --bind 127.0.0.1 --port {port}`) "
        "or leave out --connect to spawn one"
    )


def _spawn_viewer(port: int) -> None:
    """Start ``rerun`` listening on 127.0.0.1:`port`, detached (it outlives the command), and wait until it listens."""
    executable = shutil.which("rerun")
    if executable is None:
        raise ViewerError(
            "cannot spawn a Rerun viewer: there is no `rerun` program on PATH (it comes with the rerun-sdk "
            "package); or give --connect URL of a running viewer"
        )
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerError(
            "cannot spawn a Rerun viewer: there is no display (neither DISPLAY nor WAYLAND_DISPLAY is set); start "
            "one where there is (`rerun --bind 127.0.0.1`) and give --connect rerun+http://HOST:9876/proxy"
        )
    command = [executable, "--port", str(port), "--bind", "127.0.0.1", "--expect-data-soon"]
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log, start_new_session=True,
            env={**os.environ, "RERUN_APP_ONLY": "true"},
        )
        deadline = time.monotonic() + SPAWN_TIMEOUT_S
        while time.monotonic() < deadline:
            if process.poll() is not None:
                log.seek(0)
                said = log.read().decode(errors="replace").strip().splitlines()
                raise ViewerError(f"cannot spawn a Rerun viewer: `rerun` exited ({said[-1] if said else process.returncode})")
            if _listening("127.0.0.1", port):
                return
            time.sleep(0.1)
    process.terminate()
    raise ViewerError(f"cannot spawn a Rerun viewer: `rerun` did not listen on port {port} within {SPAWN_TIMEOUT_S:g} s")


# --------------------------------------------------------------------------
# The hand-off
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LivePair:
    """A pair offered to the live view.

    Attributes
    ----------
    index : int
        Its frame index in the recording.
    left, right : ndarray or EncodedImage
        As the source delivered them (decoded in the detection thread).
    left_time_ns, right_time_ns : int
        Capture times, ns since the Unix epoch (the ``capture_time`` timeline).
    received_ns : int
        :func:`time.monotonic_ns` when the capture loop got it: the start of its latency.
    """

    index: int
    left: np.ndarray | EncodedImage
    right: np.ndarray | EncodedImage
    left_time_ns: int
    right_time_ns: int
    received_ns: int


class LatestPair:
    """A one-place hand-off: :meth:`put` never waits and replaces a pair not yet taken.

    The lock is held only to swap a reference, never while a pair is
    processed, so the capture loop is never held up by detection.
    """

    def __init__(self) -> None:
        self._ready = threading.Condition()
        self._pair: LivePair | None = None
        self._closed = False
        self.replaced = 0  # pairs put over one not yet taken: stale, never shown

    def put(self, pair: LivePair) -> bool:
        """Leave `pair` for :meth:`take`; False (and nothing kept) once closed."""
        with self._ready:
            if self._closed:
                return False
            if self._pair is not None:
                self.replaced += 1
            self._pair = pair
            self._ready.notify()
            return True

    def take(self) -> LivePair | None:
        """The newest pair, waiting for one; None once closed and empty."""
        with self._ready:
            while self._pair is None and not self._closed:
                self._ready.wait()
            pair, self._pair = self._pair, None
            return pair

    def close(self, *, discard: bool = False) -> None:
        """No more pairs; with `discard`, the one waiting is dropped too."""
        with self._ready:
            self._closed = True
            if discard:
                self._pair = None
            self._ready.notify_all()


# --------------------------------------------------------------------------
# The live view
# --------------------------------------------------------------------------



@dataclass(frozen=True)
class LiveSummary:
    """What the live view showed.

    Attributes
    ----------
    offered : int
        Pairs the capture loop offered (every recorded frame).
    shown : int
        Frames detected and logged to the viewer.
    latencies_ms : (shown,) float64 ndarray
        Each shown frame's latency, ms: from the capture loop's receipt to the end of its logging.
    error : BaseException or None
        What stopped the live view early (a lost viewer, a failing detector); None when it ran to the end.
    warned : Counter
        FreepathWarnings per stage (the message's ``stage:`` prefix).
    """

    offered: int
    shown: int
    latencies_ms: np.ndarray
    error: BaseException | None = None
    warned: Counter = field(default_factory=Counter)

    @property
    def not_shown(self) -> int:
        return self.offered - self.shown

    @property
    def shown_share(self) -> float:
        """Shown frames over offered ones, in [0, 1]; 0 when none was offered."""
        return self.shown / self.offered if self.offered else 0.0

    def latency_ms(self, percent: float) -> float | None:
        """The `percent`-th percentile of the latencies, ms; None when nothing was shown."""
        return float(np.percentile(self.latencies_ms, percent)) if len(self.latencies_ms) else None


@dataclass(frozen=True)
class LiveSettings:
    """The live view's pipeline, as ``workbench detect`` builds it (sent to the detection process).

    Attributes
    ----------
    calibration : StereoCalibration
        The rig at the pipeline's working size (the logged cameras).
    pipeline : Pipeline
        Built by :meth:`workbench.commands._options.PipelineOptions.pipeline`, as detect builds it
        (a ``--params`` file applied; ``--live-fast``: detect's ``--fast`` preset).
    tracking : bool
        ransac's plane tracked across consecutive shown frames (a gap starts a new track).
    temporal : TemporalParams or None
        The certainty filter over consecutive shown frames; None = off.
    """

    calibration: StereoCalibration
    pipeline: Pipeline
    tracking: bool = True
    temporal: object = None


class LiveViewError(WorkbenchError):
    """The live view's detection failed (a detector's error, a frame it cannot decode); carries that error's exit code."""

    def __init__(self, message: str, *, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class LiveView:
    """Detection and logging of the newest pair, in a process of its own (see the module's description).

    On entry (``with``), the viewer is found or spawned (:func:`find_viewer`)
    and the detection process forked, before the source is opened: it holds
    none of the capture's devices or files, has its own interpreter lock and
    the detectors registered so far (a plugin's too). It lowers its priority
    (:data:`DETECTION_NICENESS`), connects to the viewer
    (:func:`connect_viewer`) and ignores Ctrl-C, which the command handles. A thread of the recording
    process feeds it the newest pair of a :class:`LatestPair` and waits for
    its answer; the capture loop only puts pairs in that slot.

    Parameters
    ----------
    connect : str or None
        ``--connect``'s URL, or None to spawn a viewer.
    name : str
        The recording's name in the viewer.

    Raises
    ------
    ViewerError
        On entry: the viewer cannot be spawned or reached.
    """

    def __init__(self, connect: str | None, *, name: str) -> None:
        self._connect, self._name = connect, name
        self._slot = LatestPair()
        self._offered = 0
        self._shown = 0
        self._latencies = array.array("d")
        self._error: BaseException | None = None
        self._conn = None
        self._process = None
        self._feeder: threading.Thread | None = None
        self._summary: LiveSummary | None = None
        self.url: str | None = None
        self.spawned = False

    # -- lifetime -------------------------------------------------------------------

    def __enter__(self) -> LiveView:
        url, spawned = find_viewer(self._connect)  # here: a spawned viewer keeps this process's priority
        # forked: it has every detector registered so far; where there is no fork (Windows), a spawned process
        # has only those registered on import
        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
        ours, theirs = context.Pipe()
        self._process = context.Process(
            target=_detection_process, args=(theirs, url, spawned, self._name), name="workbench-live", daemon=True
        )
        self._process.start()
        theirs.close()
        self._conn = ours
        try:
            reply = self._reply(timeout_s=SPAWN_TIMEOUT_S + 3 * CONNECT_TIMEOUT_S)
        except (EOFError, OSError) as error:
            self._end(timeout_s=1.0, ask=False)
            raise _lost_process(self._process, error) from None
        except BaseException:
            self._end(timeout_s=1.0, ask=False)
            raise
        if reply[0] != "ready":
            self._end(timeout_s=CONNECT_TIMEOUT_S)
            raise _error_of(reply[1])
        _, self.url, self.spawned = reply
        return self

    def __exit__(self, kind, error, trace) -> None:
        if self._summary is None:  # an error (Ctrl-C included) on its way up, or nothing was recorded
            self._slot.close(discard=True)
            # a feeding thread may be waiting for an answer: then the pipe is its own, and the process is ended
            feeding = self._feeder is not None and self._feeder.is_alive()
            self._end(timeout_s=1.0 if kind is not None else FINISH_TIMEOUT_S, ask=not feeding)

    def begin(self, settings: LiveSettings) -> None:
        """Start showing the pairs offered, with `settings` (the first message to the detection process)."""
        self._feeder = threading.Thread(target=self._feed, args=(settings,), name="workbench-live-feed", daemon=True)
        self._feeder.start()

    def finish(self, *, timeout_s: float = FINISH_TIMEOUT_S) -> LiveSummary:
        """Show the pair still waiting, then close the stream and end the process; what was shown."""
        self._slot.close()
        stuck = False
        if self._feeder is not None:
            self._feeder.join(timeout_s)
            stuck = self._feeder.is_alive()  # still waiting for the process's answer: the pipe is the thread's
            if stuck and self._error is None:
                self._error = ViewerError(f"the live view did not finish its last frame within {timeout_s:g} s")
        warned, problem = self._end(timeout_s=timeout_s, ask=not stuck)
        self._summary = LiveSummary(
            offered=self._offered, shown=self._shown, latencies_ms=np.frombuffer(self._latencies, np.float64).copy(),
            error=self._error or problem, warned=warned,
        )
        return self._summary

    # -- the capture loop's side ------------------------------------------------------

    @property
    def shown(self) -> int:
        """Frames shown so far."""
        return self._shown

    def offer(self, index: int, pair, *, received_ns: int) -> None:
        """Hand the capture loop's pair over (never waits); `pair` has ``left``, ``right`` and their times."""
        self._offered += 1
        self._slot.put(LivePair(index, pair.left, pair.right, int(pair.left_time_ns), int(pair.right_time_ns),
                                int(received_ns)))

    # -- the feeding thread ---------------------------------------------------------

    def _feed(self, settings: LiveSettings) -> None:
        try:
            self._conn.send(("settings", settings))
            reply = self._reply()
            while reply[0] != "error" and (pair := self._slot.take()) is not None:
                self._conn.send(("pair", pair))
                reply = self._reply()
                if reply[0] == "shown":
                    self._latencies.append(reply[1])
                    self._shown += 1
            if reply[0] == "error":
                self._error = _error_of(reply[1])
        except (EOFError, OSError) as error:
            self._error = self._error or _lost_process(self._process, error)
        finally:
            self._slot.close(discard=True)  # later pairs are offered to no one: counted as not shown

    def _reply(self, *, timeout_s: float | None = None):
        """The detection process's next message; EOFError when it is gone or silent for `timeout_s`."""
        if timeout_s is not None and not self._conn.poll(timeout_s):
            raise EOFError(f"no answer within {timeout_s:g} s")
        return self._conn.recv()

    def _end(self, *, timeout_s: float, ask: bool = True) -> tuple[Counter, BaseException | None]:
        """Ask the detection process to close its stream and stop (without `ask`, or when it does not
        answer within `timeout_s`, end it); its warning counts and closing problem."""
        warned, problem = Counter(), None
        if self._conn is None:
            return warned, problem
        if ask:
            try:
                self._conn.send(("stop",))
                reply = self._reply(timeout_s=timeout_s)
                if reply[0] == "done":
                    warned = Counter(reply[1])
                    problem = None if reply[2] is None else _error_of(reply[2])
            except (EOFError, OSError):
                pass  # gone already: whatever it had is lost with it, the recording is not
            self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(CONNECT_TIMEOUT_S)
        self._conn.close()  # after the process is gone: a feeding thread still waiting gets EOFError
        self._conn = None
        return warned, problem


def _lost_process(process, error: BaseException) -> ViewerError:
    code = None if process is None else process.exitcode
    return ViewerError(f"the live view's process ended unexpectedly (exit code {code}, {error or type(error).__name__})")


def _describe(error: BaseException) -> tuple[str, str, int | None, str]:
    """An error of the detection process as plain data for the recording process (:func:`_error_of`)."""
    trace = "".join(traceback.format_exception(type(error), error, error.__traceback__))
    return type(error).__name__, str(error), exit_code_for(error), trace


def _error_of(described: tuple[str, str, int | None, str]) -> BaseException:
    """The recording process's error for one the detection process described: expected ones keep their
    message and exit code; a bug becomes a RuntimeError carrying its traceback."""
    name, message, code, trace = described
    if name == ViewerError.__name__:
        return ViewerError(message)
    if code is None:
        return RuntimeError(f"the live view failed:\n{trace}")
    return LiveViewError(f"the live view stopped: {message}", exit_code=code)


# --------------------------------------------------------------------------
# The detection process
# --------------------------------------------------------------------------


def _detection_process(conn, url: str, spawned: bool, name: str) -> None:
    """Connect to the viewer at `url`, then answer the recording process's messages until ``stop`` or its end."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the command decides
    if hasattr(os, "nice"):  # first: Linux sets it per thread, and Rerun's and OpenCV's threads inherit it
        with contextlib.suppress(OSError):
            os.nice(DETECTION_NICENESS)
    try:
        viewer = connect_viewer(url, name=name, spawned=spawned)
    except BaseException as error:  # noqa: BLE001 - sent to the recording process, which raises it
        conn.send(("error", _describe(error)))
        return
    shower = None
    try:
        conn.send(("ready", viewer.url, viewer.spawned))
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the recording process is gone
                break
            if message[0] == "stop":
                break
            try:
                if message[0] == "settings":
                    shower = _Shower(viewer, message[1])
                    conn.send(("ok",))
                else:
                    conn.send(("shown", shower.show(message[1])))
            except Exception as error:  # noqa: BLE001 - the live view stops, the recording goes on
                conn.send(("error", _describe(error)))
    finally:
        problem = viewer.close(timeout_s=FINISH_TIMEOUT_S)
        with contextlib.suppress(OSError):
            conn.send(("done", dict(shower.warned) if shower else {}, None if problem is None else _describe(problem)))
        conn.close()


class _Shower:
    """The detection process's pipeline, logger and tracker (built from :class:`LiveSettings`)."""

    def __init__(self, viewer: Viewer, settings: LiveSettings) -> None:
        self.viewer = viewer
        self.pipeline = settings.pipeline
        labels = tuple(spec.label for spec in self.pipeline.methods)
        self.log = DetectLog(
            viewer.rec, methods=[entity_name(label) for label in labels], calibration=settings.calibration,
            num_disparities=settings.pipeline.stereo.num_disparities, stages=(STAGE_READ, *PIPELINE_STAGES, STAGE_LOG),
        )
        self.tracker = Tracker(tracking=settings.tracking, temporal=settings.temporal)
        self.warned: Counter = Counter()

    def show(self, pair: LivePair) -> float:
        """Detect, log and flush one pair; its latency, ms."""
        clock = time.perf_counter()
        frame = StereoFrame(
            index=pair.index, left_time_ns=pair.left_time_ns, right_time_ns=pair.right_time_ns,
            left=_decoded(pair.left, "left", pair.index), right=_decoded(pair.right, "right", pair.index),
        )
        read_ms = (time.perf_counter() - clock) * 1e3
        with warnings.catch_warnings(record=True) as caught:  # counted, not printed over the progress line
            warnings.simplefilter("always", FreepathWarning)
            products = self.pipeline.process(frame, tracker=self.tracker)
        self.warned.update(str(w.message).split(":")[0] for w in caught if issubclass(w.category, FreepathWarning))
        logged = time.perf_counter()
        self.log.log_frame(frame.index, products, capture_time_ns=frame.left_time_ns, pipeline=self.pipeline)
        log_ms = (time.perf_counter() - logged) * 1e3
        timings = {entity_name(stage): ms for stage, ms in products.timings_ms.items()}
        self.log.log_timings({STAGE_READ: read_ms, **timings, STAGE_LOG: log_ms})
        self.viewer.flush(timeout_s=FRAME_FLUSH_TIMEOUT_S)  # sent, not only queued; a lost viewer raises here
        # CLOCK_MONOTONIC is the machine's: the capture loop's receipt time is comparable here
        return (time.monotonic_ns() - pair.received_ns) / 1e6


def _decoded(image: np.ndarray | EncodedImage, side: str, index: int) -> np.ndarray:
    if not isinstance(image, EncodedImage):
        return image
    decoded = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if decoded is None:
        raise LiveViewError(f"cannot decode the {side} image of frame {index} ({image.format.value})", exit_code=3)
    return decoded

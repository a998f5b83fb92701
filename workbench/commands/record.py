"""``workbench record``: capture a stereo source into a session file.

The source (two cameras, a side-by-side camera, two videos, two image
folders or the synthetic walk, see :mod:`workbench.capture.sources`) is read pair by
pair into a :class:`~workbench.store.session.SessionWriter`, which writes
``NAME.mcap.partial`` and renames it to ``NAME.mcap`` when the recording
ends. Compressed images (MJPEG packets, JPEG and PNG files) are stored as
delivered; pixels are encoded with ``--format``.

A recording ends after ``--duration`` seconds or ``--count`` pairs, at the
end of a file source, on Ctrl-C or SIGTERM (both only set a flag, so the
frame being written is finished and the file closed properly), or when a
stream stops (a camera unplugged): then the frames so far are kept in a
complete file and the command exits with 4.

With ``--live``, the detectors run on the incoming pairs in a process of
their own and stream to a Rerun viewer (:mod:`workbench.viz.live`): the
capture loop only hands each pair over, never waits for detection, and
stale pairs are left unshown rather than queued. The viewer is reached
before the source is opened; one that cannot be reached ends the command
before anything is recorded. A viewer lost, or a detector failing, during
the recording stops the live view only: the recording goes on, is kept
complete, and the command then exits with the live view's error.
"""

from __future__ import annotations

import collections
import enum
import math
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import typer
from rich.console import Console
from rich.live import Live
from rich.text import Text

from freepath.stereo import DisparitySetting, Matcher
from workbench.capture.sources import DEFAULT_FPS, SourceError, StereoSource, open_source
from workbench.commands._options import (
    CAMERA_HEIGHT_OPTION, DEFAULT_METHODS, DISPARITY_OPTION, MATCHER_OPTION, METHODS_GRAMMAR, NUM_DISPARITIES_OPTION,
    PARAMS_OPTION, PipelineOptions, parse_methods, parse_size,
)
from workbench.errors import UsageError
from workbench.store.calibration_file import CalibrationMismatchError, check_calibration, read_calibration
from workbench.store.files import check_output
from workbench.store.session import (
    SOFTWARE_VERSION, ImageFormat, NoCalibrationError, SessionInfo, SessionWriter, duration_s, format_duration,
    prepare_output,
)
from workbench.viz.live import URL_GRAMMAR, LiveSettings, LiveSummary, LiveView, viewer_url

# Seconds between two updates of the live progress line.
_REFRESH_S = 0.25
# The live line's rate is measured over the frames of this many seconds: long enough to
# smooth the jitter of single intervals, short enough to show a camera slowing down.
_RATE_WINDOW_S = 2.0


class OutputFormat(str, enum.Enum):
    """Encoding of images that a source delivers as pixels."""

    JPEG = "jpeg"
    PNG = "png"


_IMAGE_FORMATS = {OutputFormat.JPEG: ImageFormat.JPEG, OutputFormat.PNG: ImageFormat.PNG}


def record(
    output: Path = typer.Option(..., "-o", "--output", help="Session to write, e.g. recordings/walk.mcap."),
    source: str = typer.Option(
        ..., "--source", help="v4l2:DEV,DEV | sbs:DEV_OR_FILE | video:FILE,FILE | images:DIR,DIR | synthetic."
    ),
    calibration: Path | None = typer.Option(None, "--calibration", help="Stereo calibration file to store with it."),
    fps: float | None = typer.Option(
        None, "--fps", min=0.001, help="Frame rate; default: the camera's or file's own, 30 for folders and synthetic."
    ),
    size: str | None = typer.Option(
        None, "--size", help="Image size COLSxROWS (sbs: the whole frame); default: the camera's or file's own."
    ),
    duration: float | None = typer.Option(None, "--duration", help="Stop after this many seconds of capture time."),
    count: int | None = typer.Option(None, "--count", min=1, help="Stop after this many pairs."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it exists."),
    image_format: OutputFormat = typer.Option(
        OutputFormat.JPEG, "--format", case_sensitive=False,
        help="Encoding of pixel images (compressed images are stored as delivered).",
    ),
    jpeg_quality: int = typer.Option(95, "--jpeg-quality", min=1, max=100, help="JPEG quality of encoded images."),
    realtime: bool = typer.Option(
        False, "--realtime/--fast", help="Deliver files, folders and the synthetic walk at their frame rate."
    ),
    live: bool = typer.Option(
        False, "--live",
        help="Run the detectors on the incoming pairs and show them in a Rerun viewer (spawned, or --connect's), "
        "with detect's layout; pairs detection has no time for are not shown, the recording keeps every one. "
        "Needs the rig's calibration (--calibration, or the synthetic walk's own).",
    ),
    connect: str | None = typer.Option(
        None, "--connect", metavar="URL",
        help=f"With --live: stream to the Rerun viewer at URL, {URL_GRAMMAR}; default: spawn one "
        "(or use the one on port 9876).",
    ),
    methods: str | None = typer.Option(
        None, "--methods", help=f"With --live: the detectors shown, {METHODS_GRAMMAR}; default: {DEFAULT_METHODS}."
    ),
    live_fast: bool = typer.Option(
        False, "--live-fast",
        help="With --live: detect's --fast preset for the live view (the pair reduced to 240 rows); the recording "
             "keeps the full-size pairs.",
    ),
    # the live view's pipeline, declared as detect declares them (_options)
    matcher: Matcher = MATCHER_OPTION,
    disparity: DisparitySetting = DISPARITY_OPTION,
    num_disparities: int = NUM_DISPARITIES_OPTION,
    camera_height_m: float = CAMERA_HEIGHT_OPTION,
    params: Path | None = PARAMS_OPTION,
) -> None:
    """Record a stereo source into a session file (MCAP), until --duration, --count, the source's end or Ctrl-C.

    Sources: two UVC cameras (v4l2:/dev/video0,/dev/video2), a side-by-side
    camera or video (sbs:/dev/video0), two video files (video:left.avi,right.avi),
    two image folders paired in file-name order (images:left/,right/) or
    freepath's synthetic walk (synthetic). MJPEG packets and JPEG/PNG files are
    stored without re-encoding. The file is written as OUTPUT.partial and
    renamed when the recording ends; Ctrl-C or SIGTERM end it cleanly.

    --live shows the detectors' results in a Rerun viewer while recording,
    with the pipeline options of detect (--matcher, --disparity,
    --num-disparities, --camera-height-m, --params; ransac's plane tracked
    across consecutive shown frames); the summary adds the frames shown live
    and their latency from capture to the viewer. A viewer that cannot
    be spawned or reached ends the command before anything is recorded (exit
    4); one lost, or a detector failing, during the recording stops the live
    view only: the recording is kept complete, then the command exits with
    that error (4 for a lost viewer).
    """
    pipeline = PipelineOptions(
        matcher=matcher, disparity=disparity, num_disparities=num_disparities, camera_height_m=camera_height_m,
        params=params,
    )  # checked now, used with --live only
    if not live:
        _refuse_live_options(connect=connect, methods=methods, pipeline=pipeline, fast=live_fast)
    if duration is not None and count is not None:
        raise UsageError("--duration/--count", "one of them, not both", f"--duration {duration} --count {count}")
    if duration is not None and not duration > 0:
        raise UsageError("--duration", "a positive number of seconds", duration)
    shape = parse_size(size) if size is not None else None
    calib = read_calibration(calibration) if calibration is not None else None  # checked (check_calibration)
    expected = count if count is not None else (None if duration is None else math.ceil(duration * (fps or DEFAULT_FPS)))
    stream = open_source(source, size=shape, fps=fps, realtime=realtime, expected_frames=expected)
    limits = _Limits(frames=count, duration_ns=None if duration is None else round(duration * 1e9))
    specs = parse_methods(methods or DEFAULT_METHODS) if live else ()
    if connect is not None:
        viewer_url(connect)  # a malformed URL is a usage error, before anything is reached
    # The viewer before the source: reaching or spawning it takes a while, and a paced source's clock
    # starts when it is opened. Then the inputs (the source opened, its first pair read, the calibration
    # matched), then the output: a wrong source is reported as such, not as an existing output; a
    # failure leaves nothing behind.
    view = LiveView(connect, name=output.stem) if live else None
    with view or _nothing():  # the detection process started and the viewer reached, or ViewerError
        if view is not None:
            typer.echo(f"live view: {view.url}{' (a viewer spawned for it)' if view.spawned else ''}", err=True)
        tally, ended, shown = _record(
            output, source=source, stream=stream, calib=calib, calibration=calibration, limits=limits,
            overwrite=overwrite, image_format=image_format, jpeg_quality=jpeg_quality, view=view,
            live=(specs, pipeline, live_fast),
        )
    if tally is None:
        return
    _summary(output, tally, stream.fps, ended, shown=shown)
    skipped = getattr(stream, "skipped", [])  # pairs a source left out (an image folder's other sizes)
    for line in skipped:
        typer.echo(line)
    if skipped:
        typer.echo(f"{_plural(len(skipped), 'pair')} skipped: a session holds one image size")
    if shown is not None and shown.error is not None:
        if isinstance(ended, SourceError):
            typer.echo(f"the live view stopped early: {shown.error}", err=True)
        else:
            raise shown.error
    if isinstance(ended, SourceError):
        raise ended


def _refuse_live_options(*, connect: str | None, methods: str | None, pipeline: PipelineOptions, fast: bool) -> None:
    """The live view's options without --live: a usage error naming the first one given."""
    defaults = PipelineOptions()
    given = [("--connect", connect), ("--methods", methods), ("--live-fast", fast or None)] + [
        (f"--{name.replace('_', '-')}", getattr(pipeline, name))
        for name in ("matcher", "disparity", "num_disparities", "camera_height_m", "params")
        if getattr(pipeline, name) != getattr(defaults, name)
    ]
    for option, value in given:
        if value is not None:
            raise UsageError(option, "to be used with --live", getattr(value, "value", value))


def _record(output: Path, *, source: str, stream: StereoSource, calib, calibration: Path | None, limits: _Limits,
            overwrite: bool, image_format, jpeg_quality: int, view: LiveView | None, live):
    """Open `stream`, check it and the output, and record (with the live view `view` when given).

    Returns the tally (None when stopped before the first frame), how it
    ended (see :func:`_run`) and the live view's summary (None without).
    """
    with stream, _stop_on_signals() as stop, _closing(stream.pairs()) as pairs:
        if calib is not None and calib.calibration.image_shape != stream.image_shape:
            rows, cols = calib.calibration.image_shape
            raise CalibrationMismatchError(
                f"{calibration} is for {cols}x{rows} images, the source delivers "
                f"{stream.image_shape[1]}x{stream.image_shape[0]}"
            )
        first = next(pairs, None)
        first_ns = time.monotonic_ns()
        if first is None:
            raise SourceError(f"{source} delivered no frames")
        if calib is None and stream.calibration is not None:  # the source's own, checked as a file's would be
            check_calibration(stream.calibration, source=f"the calibration of --source {source}")
        rig = calib.calibration if calib is not None else stream.calibration
        if view is not None and rig is None:
            raise NoCalibrationError(
                f"--live runs the detectors, which need the rig's calibration, and {source} has none; "
                "pass one with --calibration FILE (an OpenCV YAML file, e.g. from `workbench calibrate`)"
            )
        if stop.reason is not None:
            typer.echo(f"stopped by {stop.reason} before the first frame: nothing written")
            return None, None, None
        specs, pipeline, fast = live
        _check_output(output, overwrite=overwrite, inputs=(*_source_files(source), calibration, pipeline.params))
        # --params read and checked before anything is written
        settings = None if view is None else _live_settings(rig, specs, pipeline, fast=fast)
        writer = SessionWriter(
            output,
            info=_session_info(stream),
            calibration=calib.calibration if calib is not None else stream.calibration,
            calibration_rms_px=calib.rms_px if calib is not None else None,
            image_format=_IMAGE_FORMATS[OutputFormat(image_format)],
            jpeg_quality=jpeg_quality,
            overwrite=overwrite,
        )
        stamped = _stamped(first, first_ns, pairs)
        if view is None:
            tally, ended = _run(stamped, stream, writer, limits, stop)
            return tally, ended, None
        view.begin(settings)
        tally, ended = _run(stamped, stream, writer, limits, stop, live=view)
        return tally, ended, view.finish()  # the recording is closed already


def _live_settings(rig, specs, options: PipelineOptions, *, fast: bool) -> LiveSettings:
    """The live view's pipeline on `rig` (a StereoCalibration), built as detect builds it (`fast`: its --fast).

    The detectors' settings (the --params file) are read and checked here.
    """
    built, work = options.pipeline(rig, tuple(specs), fast=fast)
    return LiveSettings(calibration=work, pipeline=built, tracking=options.tracking, temporal=options.smoothing)


def _stamped(first, first_ns: int, pairs):
    """``(pair, monotonic ns when the capture loop got it)``: `first` (got at `first_ns`), then `pairs`."""
    yield first, first_ns
    for pair in pairs:
        yield pair, time.monotonic_ns()


@dataclass(frozen=True)
class _Limits:
    frames: int | None
    duration_ns: int | None


class _RateWindow:
    """Frames per second measured over the arrivals of the last `window_s` seconds.

    Parameters
    ----------
    window_s : float
        Span of arrival times the rate is measured over, s.
    """

    def __init__(self, window_s: float = _RATE_WINDOW_S) -> None:
        self.window_s = float(window_s)
        self._times: collections.deque[float] = collections.deque()

    def add(self, time_s: float) -> None:
        """Note a frame that arrived at `time_s` (monotonic seconds)."""
        self._times.append(float(time_s))
        # Keep two arrivals at least: a rate needs one interval, however slow the source.
        while len(self._times) > 2 and self._times[-1] - self._times[0] > self.window_s:
            self._times.popleft()

    def fps(self) -> float | None:
        """Intervals per second between the first and last arrival kept; None before two frames."""
        if len(self._times) < 2 or self._times[-1] <= self._times[0]:
            return None
        return (len(self._times) - 1) / (self._times[-1] - self._times[0])


@dataclass
class _RecordCounts:
    """What has been written so far."""

    frames: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    dropped: int = 0
    started_s: float = field(default_factory=time.monotonic)
    rate: _RateWindow = field(default_factory=_RateWindow)


class _Stop:
    """Set by SIGTERM or Ctrl-C; the loop finishes the frame in hand and closes the file."""

    def __init__(self) -> None:
        self.reason: str | None = None


@contextmanager
def _stop_on_signals():
    """SIGTERM and a first Ctrl-C request a clean stop; a second Ctrl-C interrupts at once."""
    stop = _Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signal handlers can only be installed in the main thread
        return

    def on_term(signum, frame) -> None:
        stop.reason = "SIGTERM"

    def on_int(signum, frame) -> None:
        if stop.reason is not None:
            raise KeyboardInterrupt
        stop.reason = "Ctrl-C"

    previous = {
        signal.SIGTERM: signal.signal(signal.SIGTERM, on_term),
        signal.SIGINT: signal.signal(signal.SIGINT, on_int),
    }
    try:
        yield stop
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run(pairs, stream: StereoSource, writer: SessionWriter, limits: _Limits, stop: _Stop, *,
         live: LiveView | None = None):
    """Copy `pairs` (``(pair, received_ns)``, see :func:`_stamped`) of `stream` to `writer` until a limit, the
    end, a stop request or a disconnect; each pair is offered to `live` too, which never holds the loop up.

    Returns the tally and how it ended: None (limit or end of the source), a
    stop reason ("SIGTERM", "Ctrl-C") or the SourceError (a disconnect, a
    broken file) that stopped it; the frames before it are kept.
    """
    tally = _RecordCounts()
    ended: str | SourceError | None = None
    console = Console(stderr=True)
    live_line = Live(Text(""), console=console, refresh_per_second=4, transient=True) if console.is_terminal else None
    next_refresh_s = 0.0
    with writer, (live_line or _nothing()):
        try:
            for pair, received_ns in pairs:
                if stop.reason is not None:
                    break
                if limits.duration_ns is not None and tally.first_ns is not None:
                    if pair.left_time_ns - tally.first_ns >= limits.duration_ns:
                        break
                if live is not None:  # first: detection starts while the pair is encoded and written
                    live.offer(tally.frames, pair, received_ns=received_ns)
                writer.write_frame(
                    tally.frames, pair.left, pair.right, left_time_ns=pair.left_time_ns,
                    right_time_ns=pair.right_time_ns, source_name=pair.source_name,
                )
                _count(tally, pair, stream, writer)
                if live_line is not None and time.monotonic() >= next_refresh_s:
                    live_line.update(_progress(tally, writer, stream.fps, shown=None if live is None else live.shown))
                    next_refresh_s = time.monotonic() + _REFRESH_S
                if (limits.frames is not None and tally.frames >= limits.frames) or stop.reason is not None:
                    break
        except SourceError as error:
            ended = error
        except KeyboardInterrupt:  # a second Ctrl-C, or one outside the main thread: still close the file
            stop.reason = "Ctrl-C"
        _count_drops(tally, stream, writer)
    return tally, ended if ended is not None else stop.reason


@contextmanager
def _nothing():
    yield


@contextmanager
def _closing(pairs):
    """Close a generator of pairs when done (it releases what it holds); any other iterator as it is."""
    iterator = iter(pairs)
    try:
        yield iterator
    finally:
        close = getattr(iterator, "close", None)
        if close is not None:
            close()


def _count(tally: _RecordCounts, pair, stream: StereoSource, writer: SessionWriter) -> None:
    now_s = time.monotonic()
    tally.frames += 1
    if tally.first_ns is None:
        tally.first_ns = pair.left_time_ns
        tally.started_s = now_s
    tally.last_ns = pair.left_time_ns
    tally.rate.add(now_s)
    _count_drops(tally, stream, writer)


def _count_drops(tally: _RecordCounts, stream: StereoSource, writer: SessionWriter) -> None:
    """Pass the pairs the source lost since the last call on to the session."""
    new = stream.dropped - tally.dropped
    if new > 0:
        writer.add_dropped(new)
        tally.dropped = stream.dropped


def _progress(tally: _RecordCounts, writer: SessionWriter, nominal_fps: float, *, shown: int | None = None) -> Text:
    # The writer's count, not the file's size: the file grows only when a chunk closes.
    return Text(
        _live_line(
            frames=tally.frames, measured_fps=tally.rate.fps(), nominal_fps=nominal_fps, dropped=tally.dropped,
            size_bytes=writer.bytes_written, elapsed_s=time.monotonic() - tally.started_s, shown=shown,
        )
    )


def _live_line(
    *, frames: int, measured_fps: float | None, nominal_fps: float, dropped: int, size_bytes: int, elapsed_s: float,
    shown: int | None = None,
) -> str:
    """The live progress line of ``record``, e.g. ``12 frames  29.8 fps (nominal 30)  0 dropped  1.2 MB  0.4 s``.

    Parameters
    ----------
    frames : int
        Stereo frames written so far.
    measured_fps : float or None
        Arrival rate over the last seconds (:class:`_RateWindow`); None, and
        left out, until two frames have arrived.
    nominal_fps : float
        The source's own frame rate.
    dropped : int
        Frames the source dropped.
    size_bytes : int
        Size of the session so far.
    elapsed_s : float
        Seconds since the first frame.
    shown : int or None
        With ``--live``: frames shown in the live view so far; None, and left out, without.
    """
    rate = "" if measured_fps is None else f"{measured_fps:.1f} fps (nominal {nominal_fps:g})  "
    live = "" if shown is None else f"{shown} shown live  "
    return (
        f"{_plural(frames, 'frame')}  {rate}{dropped} dropped  {live}{_megabytes(size_bytes)}  "
        f"{max(elapsed_s, 0.0):.1f} s  Ctrl-C stops"
    )


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _megabytes(size_bytes: int) -> str:
    return f"{size_bytes / 1e6:.1f} MB"


def _session_info(stream: StereoSource) -> SessionInfo:
    return SessionInfo(
        rig=stream.rig,
        devices=tuple(stream.devices),
        pixel_format=stream.pixel_format,
        image_shape=tuple(stream.image_shape),
        fps=float(stream.fps),
        software_version=SOFTWARE_VERSION,
        start_time_ns=int(stream.start_time_ns),
    )


def _check_output(output: Path, *, overwrite: bool, inputs: tuple[Path | None, ...] = ()) -> None:
    """Refuse, before any capture, a name that is not .mcap, an existing session, one of the `inputs` (even
    with --overwrite), a file inside an annotation store and a folder that cannot be written."""
    if output.suffix.lower() != ".mcap":
        raise UsageError("-o/--output", "a session file name ending in .mcap, e.g. recordings/walk.mcap", str(output))
    prepare_output(output, overwrite=overwrite)  # an existing session or .partial, the folder made and probed
    check_output(output, overwrite=overwrite, suffixes=(".mcap",), inputs=inputs)


def _source_files(source: str) -> tuple[Path, ...]:
    """The files and folders a ``--source`` reads (``video:``, ``images:``, ``sbs:`` of a file), for the output check."""
    scheme, _, argument = source.partition(":")
    if scheme.strip().lower() not in ("video", "images", "sbs"):
        return ()
    return tuple(Path(part.strip()) for part in argument.split(",") if part.strip())


def _summary(output: Path, tally: _RecordCounts, fps: float, ended, *, shown: LiveSummary | None = None) -> None:
    how = "" if ended is None else f" (stopped by {ended})" if isinstance(ended, str) else " (the source stopped)"
    length = format_duration(duration_s(tally.frames, fps))  # as `workbench info` prints it
    size_bytes = output.stat().st_size if output.exists() else 0
    typer.echo(
        f"{output}: {_plural(tally.frames, 'frame')}, {length}, {tally.dropped} dropped, "
        f"{_megabytes(size_bytes)}{how}{'' if shown is None else '; ' + _live_summary(shown)}"
    )
    if shown is not None:
        for stage, n in sorted(shown.warned.items()):
            typer.echo(f"note: {stage} found nothing usable in {n} live frame(s) (see its warnings in docs/methods/)")


def _live_summary(shown: LiveSummary) -> str:
    """``live view: 38 shown (25.3 %), 112 not shown, latency p50 95 ms, p95 140 ms``."""
    p50, p95 = shown.latency_ms(50), shown.latency_ms(95)
    latency = "" if p50 is None else f", latency from capture p50 {p50:.0f} ms, p95 {p95:.0f} ms"
    return (
        f"live view: {shown.shown} shown ({100 * shown.shown_share:.1f} %), {shown.not_shown} not shown{latency}"
    )

"""All Rerun logging of the workbench: recording streams, the blueprint, and each pipeline stage.

The entity paths are in :mod:`workbench.viz.entities`; ``docs/rerun.md``
describes the layout, archetypes, encodings and sizes. Everything goes
through an explicit :class:`rerun.RecordingStream` saved to one .rrd file
(never Rerun's global recording), and each frame is logged as soon as it is
computed: nothing is held across frames, so memory does not grow with the
length of a session.

Encodings, chosen to keep files small and to display well:

* camera images: JPEG (quality :data:`JPEG_QUALITY`) as ``EncodedImage``;
* disparity: ``DepthImage`` of uint16 in 1/16 px (:data:`DISPARITY_SCALE`,
  the matcher's own resolution), ``meter = 16`` so that the viewer's depth
  read-out is the disparity in pixels; 0 = invalid;
* certainty: ``DepthImage`` of uint8, 255 = certainty 1 (``meter = 255``, so
  the read-out is the certainty in [0, 1]), Viridis colour map;
* masks: ``SegmentationImage`` of uint8 class ids with a static
  ``AnnotationContext`` naming and colouring the classes; those of
  ``workbench detect`` also with a static ``CoordinateFrame`` that puts
  them in the left image's transform frame, so that the left camera's
  views draw them over the image.

What a detector logs besides its certainty and free mask is described by its
result (:meth:`freepath.result.DetectionResult.products`) and logged here by
kind (:class:`freepath.result.ProductKind`), the same way for every
detector, built-in or registered by a plugin: nothing here names a detector.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import errno
import math
import os
import shutil
import tempfile
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

# the built-ins' class ids, re-exported for readers of their recordings (defined with their detectors)
from freepath.detectors.curb import EdgeClass  # noqa: F401
from freepath.detectors.ransac import DepartureClass, departure_classes  # noqa: F401
from freepath.detectors.vdisparity import LineClass  # noqa: F401
from freepath.proposal import Proposal, SeedLabel
from freepath.result import OVERLAY_KINDS, DetectionResult, Product, ProductClass, ProductKind
from freepath.stereo import RectificationMaps, StereoCalibration, rectify

from workbench.store import locations
from workbench.viz import entities as ent
from workbench.store.files import OutputExistsError, check_output
from workbench.errors import UsageError, WorkbenchError

APPLICATION_ID = "workbench"
#: JPEG quality of the logged camera images.
JPEG_QUALITY = 85
#: Units of the logged disparity per pixel of disparity (1/16 px, as OpenCV's matchers compute it).
DISPARITY_SCALE = 16
#: Logged certainty value of certainty 1.
CERTAINTY_SCALE = 255


class FreeClass(enum.IntEnum):
    """Class ids of ``/methods/<name>/free``."""

    NOT_FREE = 0
    FREE = 1
    OUTSIDE_ROI = 2


class KeptClass(enum.IntEnum):
    """Class ids of ``/denoise/kept``."""

    REMOVED = 0  # invalid, zero, or removed by the denoising
    KEPT = 1


# Colours are RGBA; the masks are half transparent so that they can lie over other images,
# and what is outside a detector's region of interest is not drawn at all.
_FREE_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=FreeClass.NOT_FREE, label="not free", color=(230, 60, 50, 150)),
        rr.AnnotationInfo(id=FreeClass.FREE, label="free", color=(40, 200, 90, 150)),
        rr.AnnotationInfo(id=FreeClass.OUTSIDE_ROI, label="outside roi", color=(0, 0, 0, 0)),
    ]
)
#: Static on every mask at ``/methods``: it lies in the left image's frame, so views of the left camera draw it.
_IN_LEFT_IMAGE = rr.CoordinateFrame(ent.LEFT_IMAGE_FRAME)
_KEPT_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=KeptClass.REMOVED, label="removed", color=(230, 60, 50, 255)),
        rr.AnnotationInfo(id=KeptClass.KEPT, label="kept", color=(60, 60, 60, 255)),
    ]
)


def _context(legend: tuple[ProductClass, ...]) -> rr.AnnotationContext:
    """A product's legend as an AnnotationContext."""
    return rr.AnnotationContext([rr.AnnotationInfo(id=int(c.id), label=c.label, color=tuple(c.color)) for c in legend])


# --------------------------------------------------------------------------
# Recording streams and files
# --------------------------------------------------------------------------


class RecordingFileError(WorkbenchError):
    """A recording (.rrd) that cannot be written as asked."""

    exit_code = 4


class RecordingExistsError(OutputExistsError, RecordingFileError):
    """The recording to write exists, and overwriting was not asked for (an :class:`~workbench.store.files.OutputExistsError`)."""


class RecordingWriteError(RecordingFileError):
    """The recording cannot be written: its folder is missing or not writable, or Rerun's file sink failed
    (a full disk, the folder removed while it was written)."""


#: Seconds :func:`recording_file` waits, once Rerun has closed the recording, for the copy of its last bytes.
COPY_TIMEOUT_S = 60.0
# Timeout of the flush of :func:`close_recording`: in effect none, but finite, because Rerun 0.41 waits
# forever with its default (1e38 s) when its file-writer thread has already died, and raises with a finite one.
_FLUSH_TIMEOUT_S = 1e9


def check_recording_path(
    path: str | os.PathLike,
    *,
    overwrite: bool,
    option: str = "-o/--output",
    inputs: tuple[str | os.PathLike | None, ...] = (),
) -> Path:
    """Refuse, before any work, a recording that cannot or may not be written.

    Refused: a name without .rrd, a path that is a folder, a "folder" that is
    a file, and everything :func:`workbench.store.files.check_output` refuses (an
    existing file unless `overwrite`, one of the command's `inputs` even with
    `overwrite`, a path inside an annotation store); a missing folder is made.

    Parameters
    ----------
    path : path-like
        The .rrd file to write.
    overwrite : bool
        Whether an existing file may be replaced.
    option : str
        The option that names it, for messages.
    inputs : tuple of path-like
        The command's inputs (sessions, calibration and parameter files).

    Returns
    -------
    Path
        `path` as a Path.
    """
    path = Path(path)
    if path.suffix.lower() != ".rrd":
        raise UsageError(option, "a Rerun recording file name ending in .rrd, e.g. recordings/walk.rrd", str(path))
    if path.is_dir():
        raise RecordingWriteError(f"cannot write {path}: it is a folder")
    folder = path.parent
    if folder.exists() and not folder.is_dir():  # a missing folder is made (check_output)
        raise RecordingWriteError(f"cannot write {path}: the folder {folder} is not a folder")
    try:
        return check_output(path, overwrite=overwrite, option=option, suffixes=(".rrd",), inputs=inputs)
    except OutputExistsError:
        raise RecordingExistsError(path, option=option) from None


@contextlib.contextmanager
def recording_location(
    location, *, overwrite: bool = False, name: str | None = None
) -> Iterator[rr.RecordingStream]:
    """:func:`recording_file` at a local path, or at an fsspec URL (``s3://bucket/report.rrd``).

    A URL's recording is written to a local temporary file and put in one request when the block ends
    normally (an object store has no rename; one PUT appears whole or not at all); on an exception
    nothing is put. `location` is checked first (:func:`check_recording_location`).
    """
    if not locations.is_url(location):
        with recording_file(location, overwrite=overwrite, name=name) as rec:
            yield rec
        return
    location = check_recording_location(location, overwrite=overwrite)
    with tempfile.TemporaryDirectory(prefix="workbench-rrd-") as folder:
        local = Path(folder) / locations.name(location)
        with recording_file(local, overwrite=True, name=name) as rec:
            yield rec
        locations.upload_file(local, location)


def check_recording_location(location, *, overwrite: bool, option: str = "-o/--output", inputs=()):
    """:func:`check_recording_path` for a local path; the same checks by :mod:`workbench.store.locations` for a URL."""
    if not locations.is_url(location):
        return check_recording_path(location, overwrite=overwrite, option=option, inputs=inputs)
    return locations.check_output_location(location, overwrite=overwrite, option=option, suffixes=(".rrd",),
                                           inputs=inputs)


@contextlib.contextmanager
def recording_file(
    path: str | os.PathLike, *, overwrite: bool = False, name: str | None = None
) -> Iterator[rr.RecordingStream]:
    """A recording stream written atomically to `path`.

    The data goes to a temporary file in the same folder, which is renamed to
    `path` when the block ends normally; if it ends with an exception (or
    Ctrl-C) the temporary file is deleted and `path` is left as it was.

    Parameters
    ----------
    path : path-like
        The .rrd file to write.
    overwrite : bool
        Replace an existing `path`.
    name : str, optional
        The recording's name in the viewer.

    Raises
    ------
    UsageError, RecordingExistsError, RecordingWriteError, workbench.store.files.OutputError
        See :func:`check_recording_path`; RecordingWriteError also when the
        temporary file cannot be created (a read-only folder, a full disk),
        and when Rerun's file sink fails while the recording is written or
        finished (a full disk, the folder removed meanwhile): then the
        partial file is removed and an existing `path` is left as it was.
    """
    path = check_recording_path(path, overwrite=overwrite)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")
    try:
        temporary.open("xb").close()  # fails now, with a clear reason, where the folder is not writable
    except OSError as error:
        raise RecordingWriteError(f"cannot write {path}: {_write_problem(error, path.parent)}") from None
    pipe = None
    try:
        pipe = _Pipe.open(temporary, shown=path)
        rec = open_recording(temporary if pipe is None else pipe.fifo, name=name)
    except (RuntimeError, OSError) as error:  # the copy or Rerun's file sink could not start
        if pipe is not None:
            pipe.finish(timeout_s=1.0)
        temporary.unlink(missing_ok=True)
        raise RecordingWriteError(f"cannot write {path}: {_sink_problem(error, temporary)}") from None
    except BaseException:
        if pipe is not None:
            pipe.finish(timeout_s=1.0)
        temporary.unlink(missing_ok=True)
        raise
    if pipe is not None:
        _PIPES[id(rec)] = pipe
    try:
        yield rec
    except BaseException:
        with contextlib.suppress(Exception):
            close_recording(rec)
        if pipe is not None:
            _PIPES.pop(id(rec), None)
            pipe.finish(timeout_s=COPY_TIMEOUT_S)
        temporary.unlink(missing_ok=True)
        raise
    try:
        try:
            close_recording(rec)
        except (RuntimeError, OSError) as error:  # the file-writer thread died: a full disk, a vanished file
            raise RecordingWriteError(f"cannot write {path}: {_sink_problem(error, temporary)}") from None
        finally:
            if pipe is not None:
                _PIPES.pop(id(rec), None)
                copied = pipe.finish(timeout_s=COPY_TIMEOUT_S)
        if pipe is not None and copied is not None:
            raise RecordingWriteError(f"cannot write {path}: {_sink_problem(copied, temporary)}")
        if not temporary.is_file():  # the folder (or the file) was removed while it was written
            raise RecordingWriteError(f"cannot write {path}: {_sink_problem(None, temporary)}")
        if path.exists() and not overwrite:  # created by someone else meanwhile
            raise RecordingExistsError(path)
        os.replace(temporary, path)
    except OSError as error:
        raise RecordingWriteError(f"cannot write {path}: {_write_problem(error, path.parent)}") from None
    finally:
        temporary.unlink(missing_ok=True)  # gone already once renamed


def check_recording(rec: rr.RecordingStream) -> None:
    """Raise RecordingWriteError at once when the file of a :func:`recording_file` stream can no longer be
    written (a full disk), rather than after the whole run; called once per logged frame."""
    pipe = _PIPES.get(id(rec))
    if pipe is not None and pipe.error is not None:
        raise RecordingWriteError(f"cannot write {pipe.shown}: {_sink_problem(pipe.error, pipe.target)}")


#: The copies of the streams of :func:`recording_file` now open, by ``id`` of the stream.
_PIPES: dict[int, _Pipe] = {}


class _Pipe:
    """Rerun's file sink writing into a FIFO, whose bytes a thread copies to the real file.

    Rerun 0.41's file sink cannot fail cleanly: when a write fails (a full
    disk) its writer thread ends, and a flush waiting for it then waits
    forever, as does every later flush, disconnect and the interpreter's exit.
    A pipe that is always read never fails; the copy is written by Python,
    whose errors (``OSError``, with its errno) are kept in :attr:`error` while
    the pipe goes on being drained, so Rerun finishes normally. Where FIFOs
    are not available (Windows), Rerun writes the file itself, and a full
    disk can still hang the close.
    """

    def __init__(self, target: Path, shown: Path, folder: Path) -> None:
        self.target, self.shown, self._folder = target, shown, folder
        self.fifo = folder / "sink.rrd"
        self.error: OSError | None = None
        self._read = self._keep = -1
        self._thread: threading.Thread | None = None

    @classmethod
    def open(cls, target: Path, *, shown: Path) -> _Pipe | None:
        """The pipe ready for :func:`open_recording`, or None where FIFOs are not available (Windows).

        Raises
        ------
        OSError
            `target` cannot be opened for writing.
        """
        if not hasattr(os, "mkfifo"):
            return None
        try:
            folder = Path(tempfile.mkdtemp(prefix="workbench-rrd-"))
        except OSError:
            return None  # no temporary folder: Rerun writes the file itself
        pipe = cls(target, shown, folder)
        try:
            os.mkfifo(pipe.fifo, 0o600)
            # Opened for reading without blocking, then kept open for writing by us too, so that the
            # reader sees the end of the stream only once Rerun and we have both closed it.
            pipe._read = os.open(pipe.fifo, os.O_RDONLY | os.O_NONBLOCK)
            os.set_blocking(pipe._read, True)
            pipe._keep = os.open(pipe.fifo, os.O_WRONLY)
        except OSError:  # no FIFOs in the temporary folder: Rerun writes the file itself
            pipe.finish(timeout_s=0.0)
            return None
        try:
            out = open(target, "wb")  # noqa: SIM115 - closed by the copying thread
        except OSError:
            pipe.finish(timeout_s=0.0)
            raise
        pipe._thread = threading.Thread(target=pipe._copy, args=(out,), name="workbench-rrd-copy", daemon=True)
        pipe._thread.start()
        return pipe

    def _copy(self, out) -> None:
        """Copy the pipe to the file until the end of the stream; after an error, drain it only."""
        while True:
            try:
                chunk = os.read(self._read, 1 << 20)
            except OSError as error:
                self.error = self.error or error
                break
            if not chunk:
                break
            if self.error is None:
                try:
                    out.write(chunk)
                except OSError as error:
                    self.error = error
        try:
            out.close()
        except OSError as error:
            self.error = self.error or error

    def finish(self, *, timeout_s: float) -> OSError | None:
        """After Rerun has closed its end: wait for the copy to end, remove the FIFO; the copy's first error."""
        if self._keep >= 0:
            os.close(self._keep)
            self._keep = -1
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive() and self.error is None:
                self.error = OSError(errno.EIO, "Rerun did not finish writing the recording")
        if self._read >= 0 and (self._thread is None or not self._thread.is_alive()):
            os.close(self._read)
            self._read = -1
        shutil.rmtree(self._folder, ignore_errors=True)
        return self.error


def _write_problem(error: OSError, folder: Path) -> str:
    if error.errno == errno.ENOSPC:
        return "the disk is full"
    if error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"the folder {folder} cannot be written ({error.strerror})"
    if error.errno == errno.ENOENT and not folder.is_dir():
        return f"the folder {folder} was removed while it was written"
    return error.strerror or str(error)


def _sink_problem(error: BaseException | None, temporary: Path) -> str:
    """Why Rerun's file sink failed, in words: Rerun itself says only that its writer thread stopped."""
    folder = temporary.parent
    if not folder.is_dir():
        return f"the folder {folder} was removed while it was written"
    if not temporary.is_file():
        return f"its temporary file {temporary.name} was removed while it was written"
    if isinstance(error, OSError) and error.errno is not None:
        return _write_problem(error, folder)
    if _disk_full(folder):
        return f"the disk is full (no space left in {folder})"
    return f"Rerun's file sink failed ({error})" if error is not None else "Rerun's file sink failed"


# Free space below which a failed write is put down to a full disk (Rerun writes in chunks of about this size).
_FULL_DISK_BYTES = 1 << 20


def open_recording(
    path: str | os.PathLike, *, recording_id: str | None = None, name: str | None = None
) -> rr.RecordingStream:
    """A recording stream of the workbench that writes to the .rrd file at `path`.

    Parameters
    ----------
    path : path-like
        The file written (created or truncated); call :func:`close_recording` to finish it.
    recording_id : str, optional
        Rerun's recording id; a fresh UUID when omitted (files opened
        together stay apart).
    name : str, optional
        The recording's name shown by the viewer (e.g. the session's stem).

    Notes
    -----
    Only the timelines the workbench sets are kept: Rerun's automatic
    ``log_time`` is switched off.
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or uuid.uuid4().hex)
    rec.set_log_time_enabled(False)
    rec.save(Path(path))
    if name is not None:
        rec.send_recording_name(name)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush everything logged to the file (blocking) and close it, footer included.

    Raises
    ------
    RuntimeError
        Rerun's file sink failed (``File-writer thread shut down
        prematurely``, e.g. on a full disk, where Rerun writes the file
        itself); :func:`recording_file` turns it into a
        :class:`RecordingWriteError`.
    """
    try:
        rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
    finally:
        rec.disconnect()


def _disk_full(folder: Path) -> bool:
    """Less than _FULL_DISK_BYTES free in `folder` (for this user; root may write reserved blocks too)."""
    try:
        stats = os.statvfs(folder)
    except (OSError, AttributeError):  # no statvfs (Windows), or the folder is gone
        return False
    blocks = stats.f_bfree if hasattr(os, "geteuid") and os.geteuid() == 0 else stats.f_bavail
    return blocks * stats.f_frsize < _FULL_DISK_BYTES


def set_frame(rec: rr.RecordingStream, index: int, *, capture_time_ns: int) -> None:
    """Put what is logged next on frame `index` and at the left camera's capture time.

    Raises
    ------
    RecordingWriteError
        The recording's file can no longer be written (see :func:`check_recording`).
    """
    check_recording(rec)
    rec.set_time(ent.FRAME_TIMELINE, sequence=int(index))
    rec.set_time(ent.CAPTURE_TIME_TIMELINE, timestamp=np.datetime64(int(capture_time_ns), "ns"))


# --------------------------------------------------------------------------
# The blueprint
# --------------------------------------------------------------------------


def detect_blueprint(
    methods: Iterable[str], products: Mapping[str, Sequence[Product]] | None = None, *, stages: Sequence[str] = ()
) -> rrb.Blueprint:
    """The default layout of a ``workbench detect`` recording.

    Left: the rectified cameras (tabs), the disparity and the denoising
    mask. Right, as tabs: every method's free-path mask over the left image
    (shown first, a grid); one tab per method with its mask over the left
    image (and its overlays: GRID, BOXES_2D and POINTS_2D products, e.g. the
    fuzzy block grid and the v-disparity obstacles), its certainty and the
    views of its products (:func:`product_views`); and the timings, all
    stages in one plot and each in a panel of its own. The blueprint and
    selection panels start collapsed, so the views get the window.

    Parameters
    ----------
    methods : iterable of str
        The detectors, in order.
    products : mapping of method to sequence of Product, optional
        What each method's results log (one frame's
        :meth:`~freepath.result.DetectionResult.products`); a method without
        gets its certainty and free mask only.
    stages : sequence of str
        The timed stages under ``/timing`` (the methods' included), in order: a panel each.

    Notes
    -----
    The masks at ``/methods`` are put in the left image's transform frame
    (:data:`~workbench.viz.entities.LEFT_IMAGE_FRAME`, a static
    ``CoordinateFrame`` logged with their legends), so that a view of the
    left camera draws them over its image.
    """
    methods = tuple(methods)
    products = products or {}
    stereo = rrb.Vertical(
        rrb.Tabs(
            rrb.Spatial2DView(name="left (rectified)", origin=ent.LEFT_CAMERA, contents=[ent.LEFT_IMAGE]),
            rrb.Spatial2DView(name="right (rectified)", origin=ent.RIGHT_CAMERA),
        ),
        rrb.Spatial2DView(name="disparity (px)", origin=ent.DISPARITY),
        rrb.Spatial2DView(name="denoising: kept", origin=ent.DENOISE_KEPT),
        name="stereo",
    )
    overview = rrb.Grid(
        *(_over_left(f"{m}: free", [ent.free(m)]) for m in methods),
        grid_columns=min(3, max(1, len(methods))), name="all methods",
    )
    tabs = [overview, *(_method_tab(m, products.get(m, ())) for m in methods), _timing_tab(stages)]
    return rrb.Blueprint(
        rrb.Horizontal(stereo, rrb.Tabs(*tabs, active_tab=0, name="methods"), column_shares=[1, 2.4]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=ent.FRAME_TIMELINE, state="collapsed"),
    )


def _over_left(name: str, paths: Sequence[str]) -> rrb.View:
    """A view of the left camera: its rectified image with `paths` (in its frame, or under it) drawn over it."""
    return rrb.Spatial2DView(name=name, origin=ent.LEFT_CAMERA, contents=[ent.LEFT_IMAGE, *paths])


def _method_tab(method: str, products: Sequence[Product]) -> rrb.Container:
    """One method's tab: its mask over the left image with its overlays, its certainty, its products' views."""
    overlays = [ent.product_overlay(method, p.name) for p in products if p.kind in OVERLAY_KINDS]
    free = _over_left(f"{method}: free over the left image", [ent.free(method), *overlays])
    certainty = rrb.Spatial2DView(name=f"{method}: certainty", origin=ent.certainty(method))
    details = product_views(method, products)
    if not details:
        return rrb.Horizontal(free, certainty, name=method)
    return rrb.Horizontal(
        rrb.Vertical(free, certainty, name=f"{method}: decision"),
        rrb.Vertical(*details, name=f"{method}: products"),
        column_shares=[1.3, 1], name=method,
    )


def _timing_tab(stages: Sequence[str]) -> rrb.Container:
    """The timings: every stage in one plot, full height (so that its legend lists every stage), and beside
    it one small plot per stage, each scaled to its own values."""
    every = rrb.TimeSeriesView(
        name="timing (ms), every stage", origin=ent.TIMING,
        plot_legend=rrb.PlotLegend(rrb.components.Corner2D.LeftTop, visible=True),
    )
    if not stages:
        return rrb.Vertical(every, name="timing")
    panels = [
        rrb.TimeSeriesView(name=f"{stage} (ms)", origin=ent.timing(stage), plot_legend=rrb.PlotLegend(visible=False))
        for stage in stages
    ]
    return rrb.Horizontal(every, rrb.Grid(*panels, grid_columns=3), column_shares=[1, 1.6], name="timing")


# Products drawn in a 2-D space of their own (one view per group, at the method's root).
_OWN_SPACE = (ProductKind.COUNTS, ProductKind.LINE_STRIPS)
#: Width of the LINE_STRIPS products' lines in their views, UI points (the viewer's default is a hairline).
LINE_WIDTH_PT = 2.0
#: Radius of the dots of a line key (:func:`workbench.viz.entities.line_key`), UI points.
KEY_DOT_PT = 6.0
# Draw order of a group's first LINE_STRIPS product: above its COUNTS image (the viewer's default for
# images is lower, for lines 30) and above the later LINE_STRIPS products.
_LINES_DRAW_ORDER = 40.0


def product_views(method: str, products: Sequence[Product]) -> list[rrb.Container | rrb.View]:
    """The views of one method's products, in their order, by kind.

    TENSOR: a TensorView; BAR_CHART: a BarChartView; SCALAR: a
    TimeSeriesView; SEGMENTATION: a view of the left camera, it over the
    image; COUNTS and LINE_STRIPS: one 2-D view per group (named after the
    group) at the method's root, the lines drawn without per-line labels
    and their colours keyed by the method's line key; GRID, BOXES_2D and
    POINTS_2D: none (they are drawn over the left image, in the method's
    mask view). The views of one group are tabs named after it (its
    ``active`` product's tab shown first); a group of one view, or a
    product without a group, stands alone.
    """
    groups: dict[object, list] = {}  # a group's name, or (None, product name) for a product on its own
    for product in products:
        if product.kind in OVERLAY_KINDS:
            continue
        path = ent.product(method, product.name)
        label = product.label or f"{method}: {product.name}"
        views = groups.setdefault(product.group or (None, product.name), [])
        if product.kind in _OWN_SPACE:
            shared = next((v for v in views if isinstance(v, _SharedSpace)), None)
            if shared is None:
                shared = _SharedSpace(label, [], [])
                views.append(shared)
            shared.paths.append(path)
            if product.kind is ProductKind.LINE_STRIPS:
                shared.lines.append(path)
        else:
            views.append((_product_view(product.kind, label, path), product.active))
    out: list[rrb.Container | rrb.View] = []
    for group, views in groups.items():
        named = isinstance(group, str)
        built = [
            (view.view(method, group if named and len(view.paths) > 1 else view.label), False)
            if isinstance(view, _SharedSpace) else view
            for view in views
        ]
        if len(built) == 1:
            out.append(built[0][0])
        else:
            active = next((i for i, (_, flag) in enumerate(built) if flag), None)
            out.append(rrb.Tabs(*(view for view, _ in built), active_tab=active, name=group))
    return out


@dataclass
class _SharedSpace:
    """COUNTS and LINE_STRIPS products of one group: one 2-D view of their own space, at the method's root."""

    label: str
    paths: list[str]
    lines: list[str]  # the LINE_STRIPS among them

    def view(self, method: str, name: str) -> rrb.View:
        # Per-line labels pile up where many lines meet: the key names the classes once each instead.
        # The first LINE_STRIPS product is drawn on top; each later one wider, beneath it, so that one
        # lying along another (the v-disparity's ground profile under its ground line) shows as a band.
        overrides = {
            path: [rr.LineStrips2D.from_fields(
                show_labels=False, radii=rr.Radius.ui_points(LINE_WIDTH_PT * (1 + order)),
                draw_order=_LINES_DRAW_ORDER - order,
            )]
            for order, path in enumerate(self.lines)
        }
        key = [f"{ent.line_key(method)}/**"] if self.lines else []
        return rrb.Spatial2DView(
            name=name, origin=ent.method_root(method), contents=[*self.paths, *key], overrides=overrides or None
        )


def _product_view(kind: ProductKind, name: str, path: str) -> rrb.View:
    if kind is ProductKind.TENSOR:
        return rrb.TensorView(name=name, origin=path)
    if kind is ProductKind.BAR_CHART:
        return rrb.BarChartView(name=name, origin=path)
    if kind is ProductKind.SCALAR:
        return rrb.TimeSeriesView(name=name, origin=path)
    return _over_left(name, [path])  # SEGMENTATION, in the left image's frame


# --------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------


class DetectLog:
    """The logging of ``workbench detect``: static rig and legends once, then each frame's stages.

    The layout (blueprint) is sent once every method has logged its first
    result, whose products say which views it needs.

    Parameters
    ----------
    rec : rerun.RecordingStream
        From :func:`open_recording`.
    methods : sequence of str
        The detectors that will be logged (for the blueprint and legends).
    calibration : StereoCalibration
        The rig; its rectified cameras are logged as Pinholes.
    num_disparities : int
        The matcher's disparity range, px: the colour range of the disparity.
    """

    def __init__(
        self, rec: rr.RecordingStream, *, methods: Iterable[str], calibration: StereoCalibration, num_disparities: int,
        stages: Iterable[str] = (),
    ) -> None:
        self.rec = rec
        self.methods = tuple(methods)
        self.stages = tuple(stages)  # the timed stages besides the methods, in the caller's order
        self._disparity_range = (0.0, float(num_disparities * DISPARITY_SCALE))
        self._products: dict[str, tuple[Product, ...]] = {}  # each method's first products: for the blueprint
        self._static: set[str] = set()  # entities whose static parts (legend, series name) are logged
        self._grids: dict[str, tuple[bytes, bytes]] = {}  # each GRID's last logged edges
        self._spaces: dict[tuple[str, str], tuple[int, int]] = {}  # (method, group): its COUNTS' shape
        self._blueprint_sent = False
        self._log_static(calibration)

    def _log_static(self, calibration: StereoCalibration) -> None:
        rec = self.rec
        rows, cols = calibration.image_shape
        left = rr.Pinhole(image_from_camera=calibration.P1[:, :3], resolution=[cols, rows])
        rec.log(ent.LEFT_CAMERA, left, static=True)
        # The rectified right camera sits at -P2[0, 3] / fx along the left one's x axis.
        baseline = -float(calibration.P2[0, 3]) / float(calibration.P2[0, 0])
        rec.log(
            ent.RIGHT_CAMERA,
            rr.Pinhole(image_from_camera=calibration.P2[:, :3], resolution=[cols, rows]),
            rr.Transform3D(translation=[baseline, 0.0, 0.0]),
            static=True,
        )
        rec.log(ent.DENOISE_KEPT, _KEPT_CONTEXT, static=True)
        for method in self.methods:
            rec.log(ent.free(method), _FREE_CONTEXT, _IN_LEFT_IMAGE, static=True)
        for stage in (*self.stages, *self.methods):
            rec.log(ent.timing(stage), rr.SeriesLines(names=[stage]), static=True)

    def send_blueprint(self) -> None:
        """Send the default layout now, with the products seen so far (done once, by itself, after the first frame)."""
        if not self._blueprint_sent:
            self.rec.send_blueprint(
                detect_blueprint(self.methods, self._products, stages=(*self.stages, *self.methods))
            )
            self._blueprint_sent = True

    # -- per frame ---------------------------------------------------------------

    def set_frame(self, index: int, *, capture_time_ns: int) -> None:
        """Put what follows on frame `index` at `capture_time_ns` (see :func:`set_frame`)."""
        set_frame(self.rec, index, capture_time_ns=capture_time_ns)

    def log_stereo(self, left: np.ndarray, right: np.ndarray) -> None:
        """The rectified pair, uint8 (H, W) grey or (H, W, 3) BGR, as JPEG."""
        self.rec.log(ent.LEFT_IMAGE, _jpeg(left))
        self.rec.log(ent.RIGHT_IMAGE, _jpeg(right))

    def log_disparity(self, disparity: np.ndarray) -> None:
        """(H, W) float32 disparity, px, NaN = invalid: uint16 in 1/16 px, 0 = invalid."""
        scaled = np.multiply(disparity, np.float32(DISPARITY_SCALE), dtype=np.float32)
        cv2.patchNaNs(scaled, 0.0)
        np.clip(np.rint(scaled, out=scaled), 0, np.iinfo(np.uint16).max, out=scaled)
        fixed = scaled.astype(np.uint16)
        self.rec.log(
            ent.DISPARITY,
            rr.DepthImage(
                fixed, meter=float(DISPARITY_SCALE), colormap=rr.components.Colormap.Turbo,
                depth_range=self._disparity_range,
            ),
        )

    def log_denoise(self, kept: np.ndarray) -> None:
        """(H, W) bool mask of the pixels the denoising keeps."""
        self.rec.log(ent.DENOISE_KEPT, rr.SegmentationImage(kept.view(np.uint8)))

    def log_detection(self, result: DetectionResult, *, params: object = None) -> None:
        """Certainty and free mask of any detector, and the products its result describes.

        Parameters
        ----------
        result : DetectionResult
            What the detector returned.
        params : optional
            The settings it ran with (None = its defaults), passed to
            ``result.products(params)`` (e.g. the v-disparity lines are placed
            with its ``bins_per_px``).
        """
        method = result.method
        certainty = cv2.convertScaleAbs(result.certainty, alpha=CERTAINTY_SCALE)  # rounded, saturated uint8
        self.rec.log(
            ent.certainty(method),
            rr.DepthImage(
                certainty, meter=float(CERTAINTY_SCALE), colormap=rr.components.Colormap.Viridis,
                depth_range=(0.0, float(CERTAINTY_SCALE)),
            ),
        )
        classes = np.where(result.roi, result.free.view(np.uint8), np.uint8(FreeClass.OUTSIDE_ROI))
        self.rec.log(ent.free(method), rr.SegmentationImage(classes))
        products = tuple(result.products(params))
        for product in products:
            self._log_product(method, product)
        self._products.setdefault(method, products)
        if not self._blueprint_sent and all(m in self._products for m in self.methods):
            self.send_blueprint()

    def log_frame(self, index: int, products, *, capture_time_ns: int, pipeline) -> None:
        """Everything the pipeline made of one frame, as ``workbench detect`` and ``record --live`` log it.

        Parameters
        ----------
        index : int
            The frame's index (the ``frame`` timeline).
        products : workbench.pipeline.FrameProducts
            What :meth:`workbench.pipeline.Pipeline.process` returned.
        capture_time_ns : int
            The left image's capture time (the ``capture_time`` timeline).
        pipeline : workbench.pipeline.Pipeline
            The run's methods and settings; each result's products are placed with its method's.
        """
        self.set_frame(index, capture_time_ns=capture_time_ns)
        self.log_stereo(products.left, products.right)
        self.log_disparity(products.disparity)
        self.log_denoise(products.kept)
        for spec, result in zip(pipeline.methods, products.results):
            # under its label's entity name: fuzzy at /methods/fuzzy, fuzzy:denoise at /methods/fuzzy-denoise
            name = ent.entity_name(spec.label)
            shown = result if result.method == name else dataclasses.replace(result, method=name)
            self.log_detection(shown, params=pipeline.params.for_method(spec.base))

    def log_timings(self, timings_ms: Mapping[str, float]) -> None:
        """Milliseconds per stage of the current frame."""
        for stage, ms in timings_ms.items():
            self.rec.log(ent.timing(stage), rr.Scalars(float(ms)))
        self.send_blueprint()  # the frame is complete: whatever it logged is in the layout

    # -- the detectors' products ----------------------------------------------------

    def _log_product(self, method: str, product: Product) -> None:
        """One product, by its kind; its static parts (legend, series name) the first time its entity is seen."""
        rec, kind, data = self.rec, product.kind, product.data
        if kind is ProductKind.GRID:
            path = ent.product_overlay(method, product.name)
            rows, cols = data
            grid = (np.asarray(rows).tobytes(), np.asarray(cols).tobytes())
            if self._grids.get(path) != grid:  # fixed by the image size and settings: static, logged on change
                rec.log(path, _grid_strips(rows, cols), static=True)
                self._grids[path] = grid
            return
        if kind in OVERLAY_KINDS:  # BOXES_2D, POINTS_2D: over the left image, every frame (none clears the last)
            path = ent.product_overlay(method, product.name)
            if path not in self._static:
                self._static.add(path)
                if product.legend:
                    rec.log(path, _context(product.legend), static=True)
            rec.log(path, _overlay(product))
            return
        path = ent.product(method, product.name)
        if path not in self._static:
            self._static.add(path)
            if product.legend:
                at = path if product.legend_at is None else ent.product(method, product.legend_at)
                if at not in self._static or at == path:
                    rec.log(at, _context(product.legend), static=True)
                    self._static.add(at)
            if kind is ProductKind.SCALAR:
                rec.log(path, rr.SeriesLines(names=[product.name.rsplit("/", 1)[-1]]), static=True)
            elif kind is ProductKind.SEGMENTATION:  # drawn over the left image: in its frame
                rec.log(path, _IN_LEFT_IMAGE, static=True)
            elif kind is ProductKind.COUNTS:
                self._spaces.setdefault((method, product.group), np.shape(data)[:2])
            elif kind is ProductKind.LINE_STRIPS and product.legend:
                self._log_line_key(method, product)
        if kind is ProductKind.TENSOR:
            rec.log(path, rr.Tensor(data, dim_names=product.dim_names or None, value_range=product.value_range))
        elif kind is ProductKind.BAR_CHART:
            rec.log(path, rr.BarChart(data, abscissa=product.abscissa, widths=product.widths))
        elif kind is ProductKind.SCALAR:
            rec.log(path, rr.Scalars(float(data)))
        elif kind is ProductKind.SEGMENTATION:
            rec.log(path, rr.SegmentationImage(data))
        elif kind is ProductKind.COUNTS:
            rec.log(path, rr.Image(_log_counts(np.asarray(data))))
        elif kind is ProductKind.LINE_STRIPS:
            rec.log(path, rr.LineStrips2D(data, class_ids=product.class_ids))

    def _log_line_key(self, method: str, product: Product) -> None:
        """The key to a LINE_STRIPS product's colours, once per method: a labelled dot per class of its legend,
        stacked in the upper right of its group's COUNTS image (the v-disparity's empty corner: near rows
        far up in the image are rare), so that the view names each class once however many lines it has."""
        key = ent.line_key(method)
        shape = self._spaces.get((method, product.group))
        if key in self._static or shape is None:
            return
        self._static.add(key)
        rows, cols = shape
        count = len(product.legend)
        dots = np.stack([np.full(count, 0.55 * cols), rows * (0.05 + 0.06 * np.arange(count))], axis=1)
        self.rec.log(key, rr.Points2D(
            dots.astype(np.float32), colors=[tuple(c.color) for c in product.legend],
            radii=rr.Radius.ui_points(KEY_DOT_PT), draw_order=_LINES_DRAW_ORDER + 1,
        ), static=True)
        # The names in white beside the dots: the viewer writes a label in its point's colour, which a
        # dark red, say, makes hard to read on the label's grey.
        names = dots + np.array([0.14 * cols, -0.01 * rows])
        self.rec.log(f"{key}/names", rr.Points2D(
            names.astype(np.float32), colors=(255, 255, 255, 255), radii=rr.Radius.ui_points(0.5),
            labels=[c.label for c in product.legend], show_labels=True, draw_order=_LINES_DRAW_ORDER + 1,
        ), static=True)


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


def _jpeg(image: np.ndarray) -> rr.EncodedImage:
    done, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not done:
        raise ValueError(f"OpenCV could not JPEG-encode a {image.dtype} image of shape {image.shape}")
    return rr.EncodedImage(contents=buffer.tobytes(), media_type="image/jpeg")


def _grid_strips(row_edges: np.ndarray, col_edges: np.ndarray) -> rr.LineStrips2D:
    """The block boundaries as lines in Rerun's image coordinates (x = column, y = row, at pixel edges)."""
    rows = np.asarray(row_edges, dtype=np.float32)
    cols = np.asarray(col_edges, dtype=np.float32)
    # one two-point strip per boundary: (x0, y0) -> (x1, y1)
    horizontal = np.stack([np.full_like(rows, cols[0]), rows, np.full_like(rows, cols[-1]), rows], axis=1)
    vertical = np.stack([cols, np.full_like(cols, rows[0]), cols, np.full_like(cols, rows[-1])], axis=1)
    strips = np.concatenate([horizontal, vertical]).reshape(-1, 2, 2)
    return rr.LineStrips2D(strips, colors=(255, 210, 0, 160), radii=rr.Radius.ui_points(1.0))


def _overlay(product: Product) -> rr.Boxes2D | rr.Points2D:
    """A BOXES_2D or POINTS_2D product as Rerun's archetype, in the left image's pixel coordinates."""
    labels = list(product.labels) or None
    class_ids = None if product.class_ids is None else np.asarray(product.class_ids)
    if product.kind is ProductKind.BOXES_2D:
        return rr.Boxes2D(array=product.data, array_format=rr.Box2DFormat.XYXY, labels=labels, class_ids=class_ids)
    return rr.Points2D(product.data, labels=labels, class_ids=class_ids)


def _log_counts(counts: np.ndarray) -> np.ndarray:
    """Counts (e.g. the v-disparity histogram) as uint8, log-scaled to the frame's largest count (255)."""
    top = float(counts.max(initial=0.0))
    if top <= 0:
        return np.zeros(counts.shape, np.uint8)
    # OpenCV's vectorised log and rounding conversion: a tenth of NumPy's float64 log1p
    shifted = cv2.add(np.asarray(counts, dtype=np.float32), 1.0)
    return cv2.convertScaleAbs(cv2.log(shifted), alpha=255.0 / math.log1p(top))


# --------------------------------------------------------------------------
# ``workbench compare`` reports
# --------------------------------------------------------------------------


class ErrorClass(enum.IntEnum):
    """Class ids of ``/compare/methods/<name>/errors`` (positive = free)."""

    IGNORE = 0  # labelled 255: scored by no measure
    TP = 1  # detected free, labelled free
    FP = 2  # detected free, labelled not free
    FN = 3  # not detected free, labelled free
    TN = 4  # not detected free, labelled not free


_ERROR_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=ErrorClass.IGNORE, label="ignore", color=(0, 0, 0, 0)),
        rr.AnnotationInfo(id=ErrorClass.TP, label="TP", color=(40, 200, 90, 170)),
        rr.AnnotationInfo(id=ErrorClass.FP, label="FP", color=(230, 60, 50, 200)),
        rr.AnnotationInfo(id=ErrorClass.FN, label="FN", color=(255, 170, 0, 200)),
        rr.AnnotationInfo(id=ErrorClass.TN, label="TN", color=(70, 70, 160, 120)),
    ]
)
_TRUTH_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=0, label="not free", color=(230, 60, 50, 150)),
        rr.AnnotationInfo(id=1, label="free", color=(40, 200, 90, 150)),
        rr.AnnotationInfo(id=255, label="ignore", color=(0, 0, 0, 0)),
    ]
)


def error_classes(free: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(H, W) uint8 :class:`ErrorClass` ids of a decision against labels.

    Parameters
    ----------
    free : (H, W) bool ndarray
        The detector's decision (True = free).
    labels : (H, W) uint8 ndarray
        0 = not free, 1 = free, 255 = ignore.
    """
    # TP 1, FN 3 for free labels; FP 2, TN 4 for not free: 1 + 2 * (not detected) + (label is not free)
    classes = (1 + 2 * (~free).view(np.uint8) + (labels == 0).view(np.uint8)).astype(np.uint8)
    classes[labels == 255] = ErrorClass.IGNORE
    return classes


#: Colours of the compared methods, in order (RGB; cycled past the tenth): the same in the bar charts
#: and the per-frame series, so that a method keeps its colour across the report.
METHOD_COLORS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)


def method_color(position: int) -> tuple[int, int, int]:
    """The colour of the method at `position` in the compared order (:data:`METHOD_COLORS`)."""
    return METHOD_COLORS[position % len(METHOD_COLORS)]


def compare_blueprint(methods: Iterable[str], metrics: Iterable[str]) -> rrb.Blueprint:
    """The default layout of a ``workbench compare`` report.

    Left: the left image and the ground truth over it. Middle, as tabs:
    every method's error map over the left image (a grid, shown first),
    every method's free mask likewise, and one tab per method with both
    side by side. Right: the means, one bar chart per metric with one
    named, coloured bar per method (tabs); the per-frame series of each
    metric (tabs); and the markdown report. The blueprint and selection
    panels start collapsed, so the views get the window.
    """
    methods, metrics = tuple(methods), tuple(metrics)
    inputs = rrb.Vertical(
        rrb.Spatial2DView(name="left", origin=ent.COMPARE_LEFT_IMAGE),
        rrb.Spatial2DView(
            name="ground truth", origin="/", contents=[ent.COMPARE_LEFT_IMAGE, ent.COMPARE_GROUND_TRUTH]
        ),
        rrb.TextDocumentView(name="frame", origin=ent.COMPARE_FRAME_INFO),
        row_shares=[2, 2, 1],
        name="frame",
    )
    over = lambda name, path: rrb.Spatial2DView(  # noqa: E731 - one-line helper
        name=name, origin="/", contents=[ent.COMPARE_LEFT_IMAGE, path])
    columns = min(3, max(1, len(methods)))
    # in the grids a view is named by its method alone (the tab says what it shows): it fits at 1280 px
    tabs = rrb.Tabs(
        rrb.Grid(*(over(m, ent.compare_errors(m)) for m in methods), grid_columns=columns,
                 name="errors, every method"),
        rrb.Grid(*(over(m, ent.compare_free(m)) for m in methods), grid_columns=columns,
                 name="free, every method"),
        *(rrb.Vertical(over(f"{m}: free", ent.compare_free(m)), over(f"{m}: TP/FP/FN/TN", ent.compare_errors(m)),
                       name=m) for m in methods),
        active_tab=0, name="methods",
    )
    legend = rrb.PlotLegend(rrb.components.Corner2D.RightTop, visible=True)
    bars = rrb.Tabs(
        *(rrb.BarChartView(name=f"mean {k}", origin=ent.compare_summary(k), plot_legend=legend,
                           contents=[ent.compare_summary_bar(k, m) for m in methods]) for k in metrics),
        name="means",
    )
    series = rrb.Tabs(
        *(rrb.TimeSeriesView(name=k, origin=f"{ent.METRICS}/{k}", plot_legend=legend) for k in metrics),
        name="per frame",
    )
    right = rrb.Vertical(bars, series, rrb.TextDocumentView(name="report", origin=ent.COMPARE_REPORT),
                         row_shares=[1.5, 1, 1], name="results")  # the bars' legend covers less of a taller chart
    return rrb.Blueprint(
        rrb.Horizontal(inputs, tabs, right, column_shares=[1, 2, 1.5]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=ent.FRAME_TIMELINE, state="collapsed"),
    )


class CompareLog:
    """The logging of ``workbench compare``: legends once, each scored frame, then the summary.

    Parameters
    ----------
    rec : rerun.RecordingStream
        From :func:`recording_file`.
    methods : sequence of str
        Method labels as compared (``fuzzy``, ``fuzzy:denoise``...).
    metrics : sequence of str
        The per-frame measures logged as series and bar charts.
    """

    def __init__(self, rec: rr.RecordingStream, *, methods: Iterable[str], metrics: Iterable[str]) -> None:
        self.rec = rec
        self.methods = tuple(methods)
        self.metrics = tuple(metrics)
        rec.send_blueprint(compare_blueprint(self.methods, self.metrics))
        rec.log(ent.COMPARE_GROUND_TRUTH, _TRUTH_CONTEXT, static=True)
        for method in self.methods:
            rec.log(ent.compare_free(method), _FREE_CONTEXT, static=True)
            rec.log(ent.compare_errors(method), _ERROR_CONTEXT, static=True)
        for position, method in enumerate(self.methods):
            for key in self.metrics:
                rec.log(ent.metric_series(key, method),
                        rr.SeriesLines(names=[method], colors=[method_color(position)]), static=True)

    def log_frame(
        self,
        position: int,
        *,
        session: str,
        frame: int,
        left_jpeg: bytes,
        labels: np.ndarray,
        free_classes: Mapping[str, np.ndarray],
        values: Mapping[str, Mapping[str, float]],
    ) -> None:
        """One scored frame.

        Parameters
        ----------
        position : int
            Running index over all compared frames (the ``frame`` timeline).
        session : str
            The session's stem; `frame` is the index in it (``session_frame``).
        left_jpeg : bytes
            The rectified left image, JPEG.
        labels : (H, W) uint8 ndarray
            Ground truth, 0 / 1 / 255.
        free_classes : mapping of method to (H, W) uint8 ndarray
            :class:`FreeClass` ids of each method's decision.
        values : mapping of method to mapping of metric to float
            The frame's measures; NaN ones are not logged (a gap in the series).
        """
        rec = self.rec
        check_recording(rec)  # a full disk ends the comparison now, not after it
        rec.set_time(ent.FRAME_TIMELINE, sequence=int(position))
        rec.set_time(ent.SESSION_FRAME_TIMELINE, sequence=int(frame))
        rec.log(ent.COMPARE_FRAME_INFO, rr.TextDocument(f"session **{session}**, frame {frame}", media_type="text/markdown"))
        rec.log(ent.COMPARE_LEFT_IMAGE, rr.EncodedImage(contents=left_jpeg, media_type="image/jpeg"))
        rec.log(ent.COMPARE_GROUND_TRUTH, rr.SegmentationImage(labels))
        for method in self.methods:
            classes = free_classes[method]
            rec.log(ent.compare_free(method), rr.SegmentationImage(classes))
            rec.log(ent.compare_errors(method), rr.SegmentationImage(error_classes(classes == FreeClass.FREE, labels)))
            for key in self.metrics:
                value = float(values[method][key])
                if np.isfinite(value):
                    rec.log(ent.metric_series(key, method), rr.Scalars(value))

    def log_summary(self, means: Mapping[str, Mapping[str, float]], *, report_markdown: str) -> None:
        """Static bar charts and the markdown report.

        Per metric: one chart of a bar per method, in order, at
        ``/compare/summary/<metric>``; and each method's bar on its own at
        ``/compare/summary/<metric>/<method>`` (at its position, in its
        colour), which the default layout shows, its legend naming the
        methods. A NaN mean is drawn as 0.
        """
        for key in self.metrics:
            bars = np.nan_to_num(np.array([means[m][key] for m in self.methods], dtype=np.float64), nan=0.0)
            self.rec.log(ent.compare_summary(key), rr.BarChart(bars), static=True)
            for position, (method, value) in enumerate(zip(self.methods, bars)):
                self.rec.log(ent.compare_summary_bar(key, method), rr.BarChart(
                    [value], abscissa=[float(position)], color=method_color(position)), static=True)
        self.rec.log(ent.COMPARE_REPORT, rr.TextDocument(report_markdown, media_type="text/markdown"), static=True)


def jpeg_bytes(image: np.ndarray) -> bytes:
    """uint8 (H, W) grey or (H, W, 3) BGR image as JPEG bytes (quality :data:`JPEG_QUALITY`)."""
    done, buffer = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not done:
        raise ValueError(f"OpenCV could not JPEG-encode a {image.dtype} image of shape {image.shape}")
    return buffer.tobytes()


# --------------------------------------------------------------------------
# ``workbench annotate`` review recordings
# --------------------------------------------------------------------------

_SEED_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=SeedLabel.NOT_FREE, label="sure not free", color=(230, 60, 50, 170)),
        rr.AnnotationInfo(id=SeedLabel.FREE, label="sure free", color=(40, 200, 90, 170)),
        rr.AnnotationInfo(id=SeedLabel.PROBABLY_NOT_FREE, label="probably not free", color=(230, 60, 50, 60)),
        rr.AnnotationInfo(id=SeedLabel.PROBABLY_FREE, label="probably free", color=(40, 200, 90, 60)),
    ]
)
_STROKE_CONTEXT = rr.AnnotationContext(
    [
        rr.AnnotationInfo(id=0, label="not free", color=(255, 40, 40, 255)),
        rr.AnnotationInfo(id=1, label="free", color=(40, 255, 120, 255)),
    ]
)


def annotate_blueprint(*, work: bool = False) -> rrb.Blueprint:
    """The default layout of a ``workbench annotate`` recording, its masks and strokes over the image.

    A review (``--report``): the image, the seeds, the proposal without
    strokes, and the strokes with the stored mask, in a grid. A labelling
    page's work report (`work`): the image, the mask before the work
    (logged at ``/annotate/image/proposal``) and the mask after it with
    the strokes. The blueprint and selection panels start collapsed.
    """
    over = lambda *paths: [ent.ANNOTATE_IMAGE, *paths]  # noqa: E731 - one-line helper
    after = rrb.Spatial2DView(
        name="mask after the work, and strokes" if work else "strokes and mask", origin=ent.ANNOTATE_IMAGE,
        contents=over(ent.ANNOTATE_MASK, ent.ANNOTATE_STROKES, ent.ANNOTATE_CLICKS),
    )
    if work:  # three side by side: nothing is left empty
        grid = rrb.Horizontal(
            rrb.Spatial2DView(name="image", origin=ent.ANNOTATE_IMAGE, contents=over()),
            rrb.Spatial2DView(name="mask before the work", origin=ent.ANNOTATE_IMAGE, contents=over(ent.ANNOTATE_PROPOSAL)),
            after,
        )
    else:
        grid = rrb.Grid(
            rrb.Spatial2DView(name="image", origin=ent.ANNOTATE_IMAGE, contents=over()),
            rrb.Spatial2DView(name="seeds", origin=ent.ANNOTATE_IMAGE, contents=over(ent.ANNOTATE_SEEDS)),
            rrb.Spatial2DView(name="proposal (no strokes)", origin=ent.ANNOTATE_IMAGE,
                              contents=over(ent.ANNOTATE_PROPOSAL)),
            after,
            grid_columns=2,
        )
    return rrb.Blueprint(
        rrb.Vertical(grid, rrb.TextDocumentView(name="frame", origin=ent.ANNOTATE_FRAME_INFO), row_shares=[8, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=ent.FRAME_TIMELINE, state="collapsed"),
    )


class AnnotateLog:
    """The logging of ``workbench annotate``: per frame the image, seeds, proposal, strokes and mask
    (``--report``), or the labelling page's changes (:meth:`log_work`).

    The layout (:func:`annotate_blueprint`) is sent with the first frame
    logged: a work report's when that is :meth:`log_work`'s.
    """

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._blueprint_sent = False
        rec.log(ent.ANNOTATE_SEEDS, _SEED_CONTEXT, static=True)
        rec.log(ent.ANNOTATE_PROPOSAL, _TRUTH_CONTEXT, static=True)
        rec.log(ent.ANNOTATE_MASK, _TRUTH_CONTEXT, static=True)
        rec.log(ent.ANNOTATE_STROKES, _STROKE_CONTEXT, static=True)
        rec.log(ent.ANNOTATE_CLICKS, _STROKE_CONTEXT, static=True)

    def log_frame(self, frame, left: np.ndarray, unstroked: Proposal, final: Proposal, strokes, *, status: str) -> None:
        """A recomputed frame: `unstroked` is the proposal without strokes, `final` the stored one."""
        rec = self.rec
        self._send_blueprint(work=False)
        set_frame(rec, frame.index, capture_time_ns=frame.left_time_ns)
        rec.log(ent.ANNOTATE_IMAGE, _jpeg(left))
        rec.log(ent.ANNOTATE_SEEDS, rr.SegmentationImage(final.seeds))
        rec.log(ent.ANNOTATE_PROPOSAL, rr.SegmentationImage(unstroked.mask))
        rec.log(ent.ANNOTATE_MASK, rr.SegmentationImage(final.mask))
        self._log_strokes(strokes)
        self._log_info(frame.index, status, len(strokes))

    def log_kept(self, frame, maps: RectificationMaps, mask: np.ndarray, *, status: str) -> None:
        """A frame kept as stored: its image and mask only."""
        rec = self.rec
        self._send_blueprint(work=False)
        set_frame(rec, frame.index, capture_time_ns=frame.left_time_ns)
        left, _ = rectify(maps, frame.left, frame.right)
        rec.log(ent.ANNOTATE_IMAGE, _jpeg(left))
        rec.log(ent.ANNOTATE_MASK, rr.SegmentationImage(mask))
        for path in (ent.ANNOTATE_SEEDS, ent.ANNOTATE_PROPOSAL, ent.ANNOTATE_STROKES, ent.ANNOTATE_CLICKS):
            rec.log(path, rr.Clear(recursive=False))
        self._log_info(frame.index, status, None)

    def log_work(self, index: int, *, capture_time_ns: int, left: np.ndarray, before: np.ndarray,
                 touches: Sequence[tuple[int, str, np.ndarray, Sequence]], status: str, seconds: float) -> None:
        """A frame changed on the labelling page: the mask before, then each change at the wall time it was made.

        `touches` are ``(time_ns, action, mask after, strokes after)``, in
        order; each is logged on the ``work_time`` timeline too, so that
        scrubbing it replays the labelling. On the frame timeline the last
        one is what the frame holds.
        """
        rec = self.rec
        self._send_blueprint(work=True)
        rec.reset_time()  # the frame's image and starting mask belong to no moment of the work session
        set_frame(rec, index, capture_time_ns=capture_time_ns)
        rec.log(ent.ANNOTATE_IMAGE, _jpeg(left))
        rec.log(ent.ANNOTATE_PROPOSAL, rr.SegmentationImage(before))
        for number, (time_ns, action, mask, strokes) in enumerate(touches, start=1):
            rec.set_time(ent.WORK_TIME_TIMELINE, timestamp=np.datetime64(int(time_ns), "ns"))
            rec.log(ent.ANNOTATE_MASK, rr.SegmentationImage(mask))
            self._log_strokes(strokes)
            rec.log(ent.ANNOTATE_FRAME_INFO, rr.TextDocument(
                f"frame **{index}**, change {number} of {len(touches)}: {action}, {len(strokes)} stroke(s); "
                f"now {status if number == len(touches) else 'in progress'}; {seconds:.1f} s on this frame",
                media_type="text/markdown"))
        rec.reset_time()

    def _send_blueprint(self, *, work: bool) -> None:
        if not self._blueprint_sent:
            self.rec.send_blueprint(annotate_blueprint(work=work))
            self._blueprint_sent = True

    def _log_strokes(self, strokes) -> None:
        lines = [s for s in strokes if len(s.points_xy) > 1]
        clicks = [s for s in strokes if len(s.points_xy) == 1]
        label = {"free": 1, "not_free": 0}
        if lines:
            self.rec.log(ent.ANNOTATE_STROKES, rr.LineStrips2D(
                [np.array(s.points_xy, np.float32) for s in lines], radii=[s.radius_px for s in lines],
                class_ids=[label[s.label] for s in lines]))
        else:
            self.rec.log(ent.ANNOTATE_STROKES, rr.Clear(recursive=False))
        if clicks:
            self.rec.log(ent.ANNOTATE_CLICKS, rr.Points2D(
                np.array([s.points_xy[0] for s in clicks], np.float32), radii=[s.radius_px for s in clicks],
                class_ids=[label[s.label] for s in clicks]))
        else:
            self.rec.log(ent.ANNOTATE_CLICKS, rr.Clear(recursive=False))

    def _log_info(self, index: int, status: str, n_strokes: int | None) -> None:
        text = f"frame **{index}**: {status}" + ("" if n_strokes is None else f", {n_strokes} stroke(s)")
        self.rec.log(ent.ANNOTATE_FRAME_INFO, rr.TextDocument(text, media_type="text/markdown"))

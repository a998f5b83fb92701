"""Capture sources: stereo cameras, video files, image folders and the synthetic world, behind one interface.

Every source is a :class:`StereoSource`: a context manager that states its
image shape, frame rate, pixel format and devices once opened, and yields
:class:`SourcePair` s from :meth:`StereoSource.pairs`. :func:`open_source`
builds one from a ``--source`` text:

=================================  ==========================================================
``v4l2:/dev/video0,/dev/video2``   two UVC cameras, MJPEG packets stored as delivered
``sbs:/dev/video0``                one side-by-side camera (or video file), split in halves
``video:LEFT.avi,RIGHT.avi``       two video files; MJPEG packets stored as delivered
``images:LEFT_DIR,RIGHT_DIR``      two image folders, paired in file-name order
``synthetic``                      freepath's synthetic walk
=================================  ==========================================================

Two cameras and two video files go through the same class,
:class:`CaptureSource`, which differs only in how each ``cv2.VideoCapture``
is opened: a device with ``CAP_V4L2`` (MJPG, size and rate set, then read
back and checked; ``CAP_PROP_CONVERT_RGB = 0`` makes ``retrieve`` return
the driver's buffer, one JPEG packet as a 1 x N uint8 array), a file with
``CAP_FFMPEG`` and ``CAP_PROP_FORMAT = -1``. With OpenCV 5.1's FFmpeg
backend, ``CONVERT_RGB = 0`` alone does not give packets: ``retrieve``
returns the decoded luma plane, (rows, cols) uint8, with a warning about
``yuvj420p``; ``CAP_PROP_FORMAT = -1`` (raw stream) returns every AVI
``00dc`` chunk byte for byte. So an MJPG AVI tests the capture code that a
camera runs, packets included.
"""

from __future__ import annotations

import abc
import glob
import itertools
import math
import os
import re
import stat
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from freepath import synthetic
from freepath.stereo import StereoCalibration

from workbench.errors import UsageError, WorkbenchError
from workbench.store.limits import check_image_bytes, check_pixels
from workbench.store.session import EncodedImage, ImageFormat

__all__ = [
    "DEFAULT_FPS",
    "DEFAULT_SHAPE",
    "SCHEMES",
    "CaptureSource",
    "ImageFolderSource",
    "SideBySideSource",
    "SourceDisconnected",
    "SourceError",
    "SourcePair",
    "StereoSource",
    "SyntheticSource",
    "open_source",
]

#: Frame rate of sources that have none of their own (image folders, the synthetic walk), frames per second.
DEFAULT_FPS = 30.0
#: Image shape (rows, cols) of the synthetic walk when no --size is given.
DEFAULT_SHAPE = (480, 640)

SCHEMES = {
    "v4l2": "v4l2:/dev/videoL,/dev/videoR (two UVC cameras)",
    "sbs": "sbs:/dev/videoN or sbs:FILE (one side-by-side camera or video)",
    "video": "video:LEFT_FILE,RIGHT_FILE (two video files)",
    "images": "images:LEFT_DIR,RIGHT_DIR (two image folders)",
    "synthetic": "synthetic (freepath's synthetic walk)",
}

# Relative difference between a requested and a delivered frame rate that still counts as the same
# (UVC cameras report 30000/1001 for "30").
_FPS_TOLERANCE = 0.01
_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".pnm", ".tif", ".tiff", ".webp"}
_JPEG_SOI = b"\xff\xd8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, ...), which carry the image size.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# Length of the synthetic walk: endless for a recording (the walk renders lazily).
_SYNTHETIC_FRAMES = 2**62
SYNTHETIC_PRERENDER_MAX = 900  # 30 s at 30 fps; 640x480 grey pairs take 0.6 MB each


class SourceError(WorkbenchError):
    """A source cannot be opened or read: missing or busy device, missing or unreadable file, unsupported mode."""

    exit_code = 4


class SourceDisconnected(SourceError):
    """A stream ended while the other still delivered frames (a camera unplugged, one video shorter)."""


@dataclass(frozen=True, eq=False)
class SourcePair:
    """One stereo pair as a source delivered it.

    Attributes
    ----------
    left, right : EncodedImage or ndarray
        A compressed image stored as it is (MJPEG passthrough, JPEG/PNG files),
        or pixels, (rows, cols) or (rows, cols, 3) BGR uint8, that the session
        writer encodes.
    left_time_ns, right_time_ns : int
        Capture times, nanoseconds since the Unix epoch.
    source_name : str or None
        Name of the frame in the source (an image file's stem), if any.
    """

    left: EncodedImage | np.ndarray
    right: EncodedImage | np.ndarray
    left_time_ns: int
    right_time_ns: int
    source_name: str | None = None


class StereoSource(abc.ABC):
    """A source of stereo pairs; open it (``with source:``) before reading its properties or pairs.

    Attributes
    ----------
    image_shape : (int, int)
        (rows, cols) of each image of a pair.
    fps : float
        Frame rate, frames per second (the device's, the file's, or the one stamped on the frames).
    pixel_format : str
        What the camera or file delivers: its fourcc (``"MJPG"``, ...), ``"JPEG"``, ``"PNG"`` or ``"mixed"``
        for image folders, ``"MONO8"`` for the synthetic walk.
    devices : tuple of str
        Devices or files read, left first.
    rig : str
        Name of the rig (``"unknown"`` for cameras and files, ``"synthetic"``).
    live : bool
        True for cameras: they run in real time and cannot be replayed.
    dropped : int
        Frames lost so far: unmatched frames of a camera pair, missed slots of a paced renderer.
    start_time_ns : int
        Time the source was opened, nanoseconds since the Unix epoch; file and
        synthetic time stamps count from it.
    calibration : StereoCalibration or None
        The rig's calibration when the source knows it exactly (the
        synthetic walk); None for cameras and files.
    """

    image_shape: tuple[int, int]
    fps: float
    pixel_format: str
    devices: tuple[str, ...]
    rig: str = "unknown"
    live: bool = False
    calibration: StereoCalibration | None = None

    def __init__(self) -> None:
        self.dropped = 0
        self.start_time_ns = 0

    @abc.abstractmethod
    def open(self) -> None:
        """Open the devices or files; raises :class:`SourceError` with what is wrong."""

    def close(self) -> None:
        """Release the devices or files (idempotent)."""

    @abc.abstractmethod
    def pairs(self) -> Iterator[SourcePair]:
        """Stereo pairs in capture order, until the source ends.

        Raises
        ------
        SourceDisconnected
            One stream ended while the other went on.
        """

    def __enter__(self) -> StereoSource:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- parsing


def open_source(
    spec: str,
    *,
    size: tuple[int, int] | None = None,
    fps: float | None = None,
    realtime: bool = False,
    expected_frames: int | None = None,
) -> StereoSource:
    """Build the source a ``--source`` text names (not yet opened).

    Parameters
    ----------
    spec : str
        ``SCHEME:ARGUMENTS``, see :data:`SCHEMES`; paths are separated by a comma.
    size : (int, int) or None
        Requested (rows, cols) of each image (for ``sbs``, of the whole
        side-by-side frame); None = the device's or file's own.
    fps : float or None
        Requested frame rate, frames per second; None = the device's or
        file's own, :data:`DEFAULT_FPS` for image folders and the synthetic walk.
    realtime : bool
        Deliver the frames of files, folders and the synthetic walk at `fps`
        (sleeping between them) instead of as fast as possible. Cameras always run in real time.
    expected_frames : int or None
        How many pairs the caller will take, when known. The paced synthetic
        walk renders that many (up to :data:`SYNTHETIC_PRERENDER_MAX`) before
        its clock starts, so that it drops none.

    Raises
    ------
    UsageError
        Unknown scheme or the wrong number of paths.
    """
    scheme, _, argument = spec.partition(":")
    scheme = scheme.strip().lower()
    if scheme not in SCHEMES:
        raise UsageError("--source", "one of " + "; ".join(SCHEMES.values()), spec)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise UsageError("--fps", "a positive frame rate in frames per second", fps)
    if scheme == "synthetic":
        if argument.strip():
            raise UsageError("--source", "synthetic, with nothing after it", spec)
        prerender = min(expected_frames or 0, SYNTHETIC_PRERENDER_MAX) if realtime else 0
        return SyntheticSource(shape=size or DEFAULT_SHAPE, fps=fps or DEFAULT_FPS, realtime=realtime, prerender=prerender)
    paths = [part.strip() for part in argument.split(",")]
    expected = 1 if scheme == "sbs" else 2
    if len(paths) != expected or not all(paths):
        raise UsageError("--source", SCHEMES[scheme], spec)
    if scheme == "v4l2":
        return CaptureSource.cameras(paths[0], paths[1], size=size, fps=fps)
    if scheme == "video":
        return CaptureSource.files(paths[0], paths[1], size=size, fps=fps, realtime=realtime)
    if scheme == "sbs":
        return SideBySideSource(paths[0], size=size, fps=fps, realtime=realtime)
    return ImageFolderSource(Path(paths[0]), Path(paths[1]), size=size, fps=fps or DEFAULT_FPS, realtime=realtime)


# --------------------------------------------------------------------------- one VideoCapture


def _fourcc_text(code: float) -> str:
    value = int(code)
    text = value.to_bytes(4, "little", signed=False).decode("ascii", "replace") if value > 0 else ""
    return text.strip("\x00 ") or "unknown"


def _video_devices() -> str:
    found = sorted(glob.glob("/dev/video*"))
    return ", ".join(found) if found else "none"


@contextmanager
def _quiet_opencv():
    """OpenCV's own warnings (a failed open, a raw format) go to stderr; our message says it better."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


class _Capture:
    """One ``cv2.VideoCapture``, a camera or a file, grabbed and retrieved separately.

    In raw mode ``retrieve`` gives the JPEG packet as delivered; otherwise the
    decoded BGR image. Capture times are nanoseconds since the epoch.
    """

    def __init__(self, capture: cv2.VideoCapture, path: str, *, device: bool, raw: bool, start_time_ns: int):
        self.capture = capture
        self.path = path
        self.device = device
        self.raw = raw
        self.start_time_ns = start_time_ns
        self.frames = 0
        self.shape = (int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)))
        self.fps = float(capture.get(cv2.CAP_PROP_FPS))
        self.fourcc = _fourcc_text(capture.get(cv2.CAP_PROP_FOURCC))

    @classmethod
    def open_device(cls, path: str, *, size: tuple[int, int] | None, fps: float | None, raw: bool) -> _Capture:
        """Open a V4L2 camera in MJPG; set, read back and check its size and rate."""
        _check_device_path(path)
        with _quiet_opencv():
            capture = cv2.VideoCapture(path, cv2.CAP_V4L2)
        if not capture.isOpened():
            raise SourceError(
                f"cannot open {path}: busy (in use by another program?) or not a V4L2 capture device"
            )
        capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        if size is not None:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, size[1])
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, size[0])
        if fps is not None:
            capture.set(cv2.CAP_PROP_FPS, fps)
        if raw:
            # Last: the V4L2 backend then hands out the driver's buffer, one JPEG packet, 1 x N uint8.
            capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        this = cls(capture, path, device=True, raw=raw, start_time_ns=time.time_ns())
        this._check_mode(size, fps, what="the device", hint=f"`v4l2-ctl -d {path} --list-formats-ext` lists its modes")
        if raw and this.fourcc != "MJPG":  # a side-by-side camera is decoded: any format will do
            capture.release()
            raise SourceError(f"{path} does not deliver MJPG (it gives {this.fourcc}); the recorder needs MJPG cameras")
        return this

    @classmethod
    def open_file(cls, path: str, *, size: tuple[int, int] | None, fps: float | None, raw: bool) -> _Capture:
        """Open a video file; with `raw`, an MJPEG file is read as packets (other codecs are decoded)."""
        if not os.path.isfile(path):
            raise SourceError(f"no such video file: {path}")
        with _quiet_opencv():
            capture = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
        if not capture.isOpened():
            raise SourceError(f"cannot read {path}: not a video file FFmpeg can open")
        raw = raw and _fourcc_text(capture.get(cv2.CAP_PROP_FOURCC)) == "MJPG"
        if raw:
            capture.set(cv2.CAP_PROP_FORMAT, -1)  # raw stream: retrieve gives the packets
        this = cls(capture, path, device=False, raw=raw, start_time_ns=time.time_ns())
        if not this.fps > 0:
            this.fps = fps or DEFAULT_FPS  # a stream without a rate: stamp it with the asked one
        this._check_mode(size, fps, what="the file", hint="leave out --size and --fps to record at the file's own")
        return this

    def _check_mode(self, size, fps, *, what: str, hint: str) -> None:
        """Refuse a delivered size or rate other than the requested one, saying what the source gives."""
        size_ok = size is None or tuple(size) == self.shape
        fps_ok = fps is None or abs(self.fps - fps) <= _FPS_TOLERANCE * fps
        if size_ok and fps_ok and min(self.shape) > 0:
            return
        self.capture.release()
        asked = []
        if size is not None:
            asked.append(f"{size[1]}x{size[0]}")
        if fps is not None:
            asked.append(f"{fps:g} fps")
        raise SourceError(
            f"{self.path}: asked for {' at '.join(asked) or 'a frame size'}, {what} gives "
            f"{self.shape[1]}x{self.shape[0]} at {self.fps:g} fps ({self.fourcc}); {hint}"
        )

    def grab(self) -> int | None:
        """Grab the next frame; its capture time in ns, or None when the stream has ended."""
        grab_time_ns = time.time_ns()
        if not self.capture.grab():
            return None
        self.frames += 1
        position_ms = self.capture.get(cv2.CAP_PROP_POS_MSEC)
        if not self.device:
            return self.start_time_ns + round(position_ms * 1e6)
        return _device_time_ns(position_ms, grab_time_ns)

    def retrieve(self) -> EncodedImage | np.ndarray:
        ok, image = self.capture.retrieve()
        if not ok or image is None or image.size == 0:
            raise SourceDisconnected(f"{self.path}: a grabbed frame could not be retrieved (stream broken)")
        if not self.raw:
            return image
        packet = image.tobytes()
        if not packet.startswith(_JPEG_SOI):
            raise SourceError(f"{self.path}: delivered a packet that is not a JPEG image (starts {packet[:4].hex()})")
        return EncodedImage(packet, ImageFormat.JPEG)

    def release(self) -> None:
        self.capture.release()


def _check_device_path(path: str) -> None:
    if not os.path.exists(path):
        raise SourceError(f"no such device: {path} (video devices here: {_video_devices()})")
    if not stat.S_ISCHR(os.stat(path).st_mode):
        raise SourceError(f"{path} is not a device (a camera is a /dev/videoN character device)")


def _device_time_ns(position_ms: float, grab_time_ns: int) -> int:
    """A camera frame's capture time: the driver's buffer time stamp when it is plausible, else the grab time.

    UVC drivers stamp buffers with CLOCK_MONOTONIC (``time.monotonic``), which
    OpenCV returns as ``CAP_PROP_POS_MSEC``; shifted to the epoch it is the
    exposure time, better than the grab time (which includes queueing). A
    stamp that is not within a second before now (another clock, none) is ignored.
    """
    if position_ms > 0:
        now_mono_ns, now_ns = time.monotonic_ns(), time.time_ns()
        age_ns = now_mono_ns - round(position_ms * 1e6)
        if 0 <= age_ns < 1_000_000_000:
            return now_ns - age_ns
    return grab_time_ns


# --------------------------------------------------------------------------- pacing


def _sleep_until(time_ns: int) -> None:
    delay_ns = time_ns - time.time_ns()
    if delay_ns > 0:
        time.sleep(delay_ns / 1e9)


# --------------------------------------------------------------------------- two captures


class CaptureSource(StereoSource):
    """Two ``cv2.VideoCapture`` s, left and right: two cameras or two video files.

    Both are grabbed back to back, then both retrieved, so that the two
    exposures are as close as the devices allow. Pairs are matched by capture
    time: two frames less than half a frame period apart are a pair;
    otherwise the older one is dropped (counted in :attr:`dropped`) and its
    side grabbed again.

    Build it with :meth:`cameras` or :meth:`files`.
    """

    def __init__(self, left: str, right: str, *, device: bool, size, fps, realtime: bool = False) -> None:
        super().__init__()
        self._paths = (left, right)
        self._device = device
        self._size = size
        self._asked_fps = fps
        self._realtime = realtime and not device
        self._captures: tuple[_Capture, _Capture] | None = None
        self.devices = (left, right)
        self.live = device

    @classmethod
    def cameras(cls, left: str, right: str, *, size=None, fps=None) -> CaptureSource:
        """Two V4L2 cameras, e.g. ``/dev/video0`` and ``/dev/video2``."""
        return cls(left, right, device=True, size=size, fps=fps)

    @classmethod
    def files(cls, left: str, right: str, *, size=None, fps=None, realtime: bool = False) -> CaptureSource:
        """Two video files of the same size and rate."""
        return cls(left, right, device=False, size=size, fps=fps, realtime=realtime)

    def open(self) -> None:
        if self._device:
            missing = [path for path in self._paths if not os.path.exists(path)]
            if missing:
                raise SourceError(f"no such device: {', '.join(missing)} (video devices here: {_video_devices()})")
        opened: list[_Capture] = []
        try:
            for path in self._paths:
                if self._device:
                    opened.append(_Capture.open_device(path, size=self._size, fps=self._asked_fps, raw=True))
                else:
                    opened.append(_Capture.open_file(path, size=self._size, fps=self._asked_fps, raw=True))
        except BaseException:
            for capture in opened:
                capture.release()
            raise
        left, right = opened
        self._captures = (left, right)
        self._check_alike(left, right)
        self.image_shape, self.fps = left.shape, left.fps
        self.pixel_format = left.fourcc
        self.start_time_ns = left.start_time_ns
        right.start_time_ns = left.start_time_ns  # both files count from one start

    def _check_alike(self, left: _Capture, right: _Capture) -> None:
        differ = left.shape != right.shape or abs(left.fps - right.fps) > _FPS_TOLERANCE * left.fps
        if differ or left.raw != right.raw:
            self.close()
            describe = lambda c: f"{c.path} is {c.shape[1]}x{c.shape[0]} at {c.fps:g} fps ({c.fourcc})"  # noqa: E731
            raise SourceError(f"the two streams differ: {describe(left)}, {describe(right)}; both must match")

    def close(self) -> None:
        if self._captures is not None:
            for capture in self._captures:
                capture.release()
            self._captures = None

    def pairs(self) -> Iterator[SourcePair]:
        if self._captures is None:
            raise RuntimeError("open the source first")
        half_period_ns = 0.5e9 / self.fps
        pending: list[tuple[int, object] | None] = [None, None]
        while True:
            needed = [side for side in (0, 1) if pending[side] is None]
            times = {side: self._captures[side].grab() for side in needed}  # grab both, then retrieve both
            if any(t is None for t in times.values()):
                self._end_of_stream([side for side, t in times.items() if t is None], pending)
                return
            for side in needed:
                pending[side] = (times[side], self._captures[side].retrieve())
            (left_ns, left), (right_ns, right) = pending
            if abs(left_ns - right_ns) < half_period_ns:
                pending = [None, None]
                if self._realtime:
                    _sleep_until(min(left_ns, right_ns))
                yield SourcePair(left, right, left_ns, right_ns)
            else:
                pending[0 if left_ns < right_ns else 1] = None  # the older frame has no partner: drop it
                self.dropped += 1

    def _end_of_stream(self, ended: list[int], pending) -> None:
        """Both files at their end: a normal end. Otherwise raise SourceDisconnected naming the stream."""
        names = ("left", "right")
        side = ended[0]
        capture = self._captures[side]
        if not self._device:
            other = 1 - side
            if len(ended) == 2 or self._captures[other].grab() is None:
                self.dropped += sum(p is not None for p in pending)  # a last frame without partner
                return
        if capture.frames == 0 and self._device:
            raise SourceError(
                f"{capture.path} opened but delivers no frames: busy (in use by another program?), or not "
                "enough USB bandwidth for two cameras (try a smaller --size or a lower --fps)"
            )
        kind = "camera" if self._device else "video"
        raise SourceDisconnected(
            f"{names[side]} {kind} {capture.path} stopped delivering frames after {capture.frames} "
            f"while the {names[1 - side]} went on" + ("" if self._device else " (the files differ in length)")
        )


# --------------------------------------------------------------------------- side by side


class SideBySideSource(StereoSource):
    """One camera or video whose frames hold the left image in their left half, the right in their right half.

    The frames are decoded and split; the halves are delivered as BGR arrays
    (re-encoded by the session writer). `size` is that of the whole frame.
    """

    def __init__(self, path: str, *, size=None, fps=None, realtime: bool = False) -> None:
        super().__init__()
        self._path = path
        self._device = path.startswith("/dev/")
        self._size = size
        self._asked_fps = fps
        self._realtime = realtime and not self._device
        self._capture: _Capture | None = None
        self.devices = (path,)
        self.live = self._device

    def open(self) -> None:
        if self._device:
            capture = _Capture.open_device(self._path, size=self._size, fps=self._asked_fps, raw=False)
        else:
            capture = _Capture.open_file(self._path, size=self._size, fps=self._asked_fps, raw=False)
        rows, cols = capture.shape
        if cols % 2:
            capture.release()
            raise SourceError(f"{self._path} is {cols}x{rows}: a side-by-side frame needs an even width")
        self._capture = capture
        self.image_shape, self.fps = (rows, cols // 2), capture.fps
        self.pixel_format = capture.fourcc
        self.start_time_ns = capture.start_time_ns

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def pairs(self) -> Iterator[SourcePair]:
        if self._capture is None:
            raise RuntimeError("open the source first")
        cols = self.image_shape[1]
        while True:
            time_ns = self._capture.grab()
            if time_ns is None:
                if self._device:
                    raise SourceDisconnected(
                        f"camera {self._path} stopped delivering frames after {self._capture.frames}"
                    )
                return
            image = self._capture.retrieve()
            if self._realtime:
                _sleep_until(time_ns)
            yield SourcePair(image[:, :cols], image[:, cols:], time_ns, time_ns)


# --------------------------------------------------------------------------- image folders


def _natural_key(path: Path) -> list:
    """File-name order with runs of digits compared as numbers (frame2 before frame10)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _encoded_shape(data: bytes) -> tuple[ImageFormat, tuple[int, int]] | None:
    """Format and (rows, cols) from a JPEG or PNG header, or None for anything else."""
    if data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR" and len(data) >= 24:
        cols, rows = struct.unpack(">II", data[16:24])
        return ImageFormat.PNG, (rows, cols)
    if not data.startswith(_JPEG_SOI):
        return None
    offset = 2
    while offset + 9 <= len(data):
        if data[offset] != 0xFF:
            return None
        marker = data[offset + 1]
        if marker == 0xFF:  # fill byte
            offset += 1
            continue
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            offset += 2
            continue
        if marker in _JPEG_SOF:
            rows, cols = struct.unpack(">HH", data[offset + 5 : offset + 9])
            return ImageFormat.JPEG, (rows, cols)
        offset += 2 + struct.unpack(">H", data[offset + 2 : offset + 4])[0]
    return None


class ImageFolderSource(StereoSource):
    """Two folders of images, paired in file-name order.

    JPEG and PNG files are stored as they are (their bytes); other formats
    OpenCV reads (BMP, PPM, TIFF, ...) are decoded. Frame ``i`` is stamped
    ``start_time_ns + i / fps`` and named by the left file's stem.
    """

    def __init__(self, left: Path, right: Path, *, size=None, fps: float = DEFAULT_FPS, realtime=False) -> None:
        super().__init__()
        self._folders = (Path(left), Path(right))
        self._size = size
        self._realtime = realtime
        self._files: list[tuple[Path, Path]] = []
        self.fps = float(fps)
        self.devices = (str(left), str(right))
        #: A message for each pair skipped because its size is not the first pair's.
        self.skipped: list[str] = []

    def open(self) -> None:
        listings = [self._listing(folder) for folder in self._folders]
        if len(listings[0]) != len(listings[1]):
            raise SourceError(
                f"the folders hold different numbers of images: {self._folders[0]} {len(listings[0])}, "
                f"{self._folders[1]} {len(listings[1])}; a pair needs one image in each"
            )
        self._files = list(zip(*listings))
        _, shape = self._read(self._files[0][0], None)
        self.image_shape = (int(shape[0]), int(shape[1]))
        if self._size is not None and tuple(self._size) != self.image_shape:
            rows, cols = self.image_shape
            raise SourceError(
                f"{self._files[0][0]} is {cols}x{rows}, --size asked {self._size[1]}x{self._size[0]}; "
                "leave out --size to record the images at their own size"
            )
        kinds = {path.suffix.lower() for pair in self._files for path in pair}
        self.pixel_format = "JPEG" if kinds <= {".jpg", ".jpeg"} else "PNG" if kinds == {".png"} else "mixed"
        self.start_time_ns = time.time_ns()

    @staticmethod
    def _listing(folder: Path) -> list[Path]:
        if not folder.is_dir():
            raise SourceError(f"no such folder: {folder}")
        files = sorted((p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES), key=_natural_key)
        if not files:
            raise SourceError(f"{folder} holds no images ({', '.join(sorted(_IMAGE_SUFFIXES))})")
        return files

    def _read(self, path: Path, shape: tuple[int, int] | None):
        """The file as an EncodedImage (JPEG, PNG) or decoded array; checks its size against `shape`.

        The size its header states is held to :func:`workbench.store.limits.max_pixels`
        before anything is decoded (or stored, for JPEG and PNG).
        """
        data = path.read_bytes()
        header = _encoded_shape(data)
        if header is not None:
            image_format, image_shape = header
            check_pixels(*image_shape, what=str(path))
            image = EncodedImage(data, image_format)
        elif path.suffix.lower() in {".jpg", ".jpeg", ".png"}:
            raise SourceError(f"{path} is not a {path.suffix[1:].upper()} image (its header does not parse)")
        else:
            check_image_bytes(data, what=str(path))
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYCOLOR)
            if image is None:
                raise SourceError(f"{path} is not an image OpenCV can read")
            image_shape = image.shape[:2]
        if shape is not None and tuple(image_shape) != tuple(shape):
            raise SourceError(
                f"{path} is {image_shape[1]}x{image_shape[0]}, the first image is {shape[1]}x{shape[0]}; "
                "all images must have one size"
            )
        return image, tuple(image_shape)

    def pairs(self) -> Iterator[SourcePair]:
        """The pairs in file-name order; a pair of another size than the first is skipped (see :attr:`skipped`)."""
        if not self._files:
            raise RuntimeError("open the source first")
        index = 0
        for left_path, right_path in self._files:
            left, left_shape = self._read(left_path, None)
            right, right_shape = self._read(right_path, None)
            other = next((s for s in (left_shape, right_shape) if tuple(s) != self.image_shape), None)
            if other is not None:  # a session holds one image size: the rule import kitti follows too
                rows, cols = self.image_shape
                self.skipped.append(f"skipped {left_path.name} / {right_path.name}: {other[1]}x{other[0]}, "
                                    f"not the session's {cols}x{rows}")
                continue
            time_ns = self.start_time_ns + round(index * 1e9 / self.fps)
            index += 1
            if self._realtime:
                _sleep_until(time_ns)
            yield SourcePair(left, right, time_ns, time_ns, source_name=left_path.stem)


# --------------------------------------------------------------------------- synthetic


def rig_calibration(rig: synthetic.Rig) -> StereoCalibration:
    """The exact calibration of a synthetic rig: ideal pinholes, the right one `baseline_m` along +x.

    OpenCV's ``x_right = R x_left + T`` gives ``R = I`` and ``T = (-b, 0, 0)``.
    """
    camera = rig.camera_matrix()
    return StereoCalibration(
        K1=camera, D1=np.zeros(5), K2=camera, D2=np.zeros(5), R=np.eye(3),
        T=np.array([-rig.baseline_m, 0.0, 0.0]), image_shape=rig.shape,
    )


def synthetic_walk(
    shape: tuple[int, int], *, fps: float = DEFAULT_FPS, n_frames: int = _SYNTHETIC_FRAMES
) -> Iterator[synthetic.Frame]:
    """The frames the ``synthetic`` source delivers, with their exact disparity and labels.

    Rendering is deterministic, so frame ``i`` here is the pair a synthetic
    recording holds as frame ``i`` (before its image encoding).
    """
    return synthetic.walk(synthetic.default_world(), synthetic.Rig(shape=shape), n_frames, fps=fps, supersample=1)


class SyntheticSource(StereoSource):
    """freepath's synthetic walk (``walk(default_world(), Rig(shape=...))``), grey images.

    As fast as possible, frame ``i`` is stamped ``start_time_ns + i / fps``.
    Paced at real time (`realtime`), it behaves like a camera: frame slots
    tick at `fps` from the start, a frame is released at its slot and
    stamped with it; a renderer slower than real time misses slots, which
    are counted in :attr:`dropped` (the walk itself goes on frame by frame,
    so it then moves slower than its stamps). Rendering is one ray per pixel
    (``supersample=1``), about 11 ms for 160x96 and 190 ms for 640x480 on
    one core: only small images keep up with 30 fps. With `prerender` frames
    rendered in :meth:`open`, before the clock starts, those are released on
    time and none is dropped; frames after them are rendered live.
    """

    rig = "synthetic"

    def __init__(
        self, *, shape: tuple[int, int] = DEFAULT_SHAPE, fps: float = DEFAULT_FPS, realtime=False, prerender: int = 0
    ) -> None:
        super().__init__()
        self._prerender = int(prerender)
        self.image_shape = (int(shape[0]), int(shape[1]))
        self.fps = float(fps)
        self._realtime = realtime
        self.pixel_format = "MONO8"
        self.devices = ()
        self._frames: Iterator[synthetic.Frame] | None = None

    def open(self) -> None:
        rig = synthetic.Rig(shape=self.image_shape)  # FreepathError on a shape the rig refuses
        self.calibration = rig_calibration(rig)
        walk = synthetic_walk(self.image_shape, fps=self.fps)
        ready = list(itertools.islice(walk, self._prerender))  # rendered before the clock starts
        self._frames = itertools.chain(ready, walk)
        self.start_time_ns = time.time_ns()

    def close(self) -> None:
        self._frames = None

    def pairs(self) -> Iterator[SourcePair]:
        if self._frames is None:
            raise RuntimeError("open the source first")
        period_ns = 1e9 / self.fps
        slot = 0
        for frame in self._frames:
            if self._realtime:
                late_slot = math.floor((time.time_ns() - self.start_time_ns) / period_ns)
                if late_slot > slot:  # rendering took longer than the slots that passed: they are lost
                    self.dropped += late_slot - slot
                    slot = late_slot
                time_ns = self.start_time_ns + round(slot * period_ns)
                _sleep_until(time_ns)
            else:
                time_ns = self.start_time_ns + round(slot * period_ns)
            slot += 1
            yield SourcePair(frame.left, frame.right, time_ns, time_ns)

"""Sessions: one MCAP file per stereo recording, and the one place that reads and writes them.

A session holds the left and right images of every frame as Foxglove
``foxglove.CompressedImage`` protobuf messages, the rig's calibration as
``foxglove.CameraCalibration`` messages and as an OpenCV YAML attachment, and
the recording's description as MCAP metadata. ``docs/format.md`` describes the
format; in short:

* topics :data:`LEFT_IMAGE_TOPIC`, :data:`RIGHT_IMAGE_TOPIC` (one message per
  camera and frame; the MCAP ``sequence`` is the frame index, ``log_time`` =
  ``publish_time`` = capture time in ns) and :data:`LEFT_CALIBRATION_TOPIC`,
  :data:`RIGHT_CALIBRATION_TOPIC` (once, at the start time);
* metadata ``session`` (:class:`SessionInfo`, with the session's
  ``session_id``), written when the session is closed, and ``session_start``
  (the same keys at the start, for files cut short); metadata ``sources``
  maps frame indices to source names;
* attachment ``calibration.yml`` (:mod:`workbench.calibration_file`).

The writer closes a chunk at least every second of capture time and flushes
it to disk, so a crash loses at most about the last second: it writes to
``<path>.partial`` and renames to ``<path>`` when closed; :class:`SessionReader`
reads a file cut short and :func:`recover` rewrites it as a complete one
(also around a damaged chunk, keeping the session's identity).
"""

from __future__ import annotations

import bisect
import enum
import errno
import hashlib
import io
import itertools
import json
import math
import os
import re
import struct
import tempfile
import uuid
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp
from mcap import records as mcap_records
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.stereo import StereoCalibration

from . import __version__
from ._files import check_output
from .calibration_file import calibration_from_yaml, calibration_to_yaml
from .errors import WorkbenchError

__all__ = [
    "CALIBRATION_ATTACHMENT",
    "LEFT_CALIBRATION_TOPIC",
    "LEFT_IMAGE_TOPIC",
    "PARTIAL_SUFFIX",
    "RIGHT_CALIBRATION_TOPIC",
    "RIGHT_IMAGE_TOPIC",
    "SESSION_METADATA",
    "SESSION_START_METADATA",
    "SOFTWARE_VERSION",
    "SOURCES_METADATA",
    "EncodedImage",
    "ImageFormat",
    "NotASessionError",
    "NothingToRecoverError",
    "RecoveryReport",
    "SessionError",
    "SessionExistsError",
    "SessionFormatError",
    "SessionInfo",
    "SessionReader",
    "SessionWriteError",
    "SessionWriter",
    "StereoFrame",
    "duration_s",
    "format_duration",
    "recover",
    "software_name",
]

LEFT_IMAGE_TOPIC = "/stereo/left/image"
RIGHT_IMAGE_TOPIC = "/stereo/right/image"
LEFT_CALIBRATION_TOPIC = "/stereo/left/calibration"
RIGHT_CALIBRATION_TOPIC = "/stereo/right/calibration"
SESSION_METADATA = "session"
SESSION_START_METADATA = "session_start"
SOURCES_METADATA = "sources"
CALIBRATION_ATTACHMENT = "calibration.yml"
CALIBRATION_MEDIA_TYPE = "application/x-yaml"
PARTIAL_SUFFIX = ".partial"
FORMAT_VERSION = "1"

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LENGTH = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, summary_offset_start, summary_crc
_MAX_SEQUENCE = 2**32 - 1  # MCAP's message sequence is a uint32
_MAX_TIME_NS = 2**63 - 1
_NOT_A_SESSION = f"expected an MCAP file with {LEFT_IMAGE_TOPIC} and {RIGHT_IMAGE_TOPIC}"
_SESSION_ID = re.compile(r"[0-9A-Za-z_-]{1,64}")
_CONTENT_ID_PREFIX = "content-"
# The software field's one form, whichever command writes the session.
SOFTWARE_VERSION = f"workbench {__version__}"
_BARE_VERSION = re.compile(r"\d+(\.\d+)*\S*")  # "0.1.0", as imports wrote it before the one form


def software_name(software_version: str) -> str:
    """The software field in its one form: ``"workbench 0.1.0"``.

    Files written before that form by ``import`` carry the bare version
    (``"0.1.0"``); it is shown with the program's name. Anything else
    (``"workbench 0.1.0"``, ``"unknown"``, another program) is kept as it is.
    """
    if _BARE_VERSION.fullmatch(software_version):
        return f"workbench {software_version}"
    return software_version


def duration_s(frame_count: int, fps: float | None, *, first_ns: int = 0, last_ns: int = 0) -> float:
    """A session's duration, s: its frames times the frame period (``frame_count / fps``).

    The one definition that ``record`` and ``info`` print: 6 frames at
    30 fps last 0.2 s (each frame stands for one period, the last one
    included). Without a rate (a file without metadata) it is the capture
    span from the first frame's time `first_ns` to the last's, `last_ns`.
    """
    if not frame_count:
        return 0.0
    if fps is not None:
        return frame_count / fps
    return (last_ns - first_ns) / 1e9


def format_duration(seconds: float) -> str:
    """A duration as ``record`` and ``info`` print it: ``"0.20 s"``."""
    return f"{seconds:.2f} s"


# --------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------


class SessionError(WorkbenchError):
    """A session file that cannot be read or written as asked."""

    exit_code = 4


class NotASessionError(SessionError):
    """The file is not an MCAP file, or an MCAP file without both stereo image topics."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = Path(path)
        super().__init__(f"{path} is not a workbench session: {problem}")


class SessionExistsError(SessionError):
    """The session to write exists, and overwriting was not asked for."""

    def __init__(self, path: str | os.PathLike, *, hint: str = "pass --overwrite to replace it") -> None:
        self.path = Path(path)
        super().__init__(f"{path} exists; {hint}")


class SessionWriteError(SessionError):
    """The session cannot be written: an unwritable folder, a full disk."""


class SessionFormatError(SessionError):
    """A session whose content is damaged or malformed (bad metadata, a corrupt chunk)."""


class NothingToRecoverError(SessionError):
    """:func:`recover` found no complete, undamaged frame in the source: nothing is written."""


# --------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------


class ImageFormat(str, enum.Enum):
    """Encoding of the stored images (``foxglove.CompressedImage.format``)."""

    JPEG = "jpeg"
    PNG = "png"


_SIGNATURES = {ImageFormat.JPEG: b"\xff\xd8", ImageFormat.PNG: b"\x89PNG\r\n\x1a\n"}
_EXTENSIONS = {ImageFormat.JPEG: ".jpg", ImageFormat.PNG: ".png"}


@dataclass(frozen=True)
class EncodedImage:
    """An image as its encoded bytes, stored without re-encoding.

    Parameters
    ----------
    data : bytes
        The encoded image (e.g. a camera's own MJPEG frame).
    format : ImageFormat
        Its encoding; the bytes must start with that format's signature.
    """

    data: bytes
    format: ImageFormat

    def __post_init__(self) -> None:
        if not isinstance(self.data, (bytes, bytearray, memoryview)):
            raise InvalidInputError("data", "the bytes of an encoded image", type(self.data).__name__)
        try:
            image_format = ImageFormat(self.format)
        except ValueError:
            raise InvalidParameterError("format", f"one of {[f.value for f in ImageFormat]}", self.format) from None
        data = bytes(self.data)
        if not data.startswith(_SIGNATURES[image_format]):
            expected = f"{image_format.value} bytes (starting {_SIGNATURES[image_format]!r})"
            raise InvalidInputError("data", expected, repr(data[:8]))
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "format", image_format)


@dataclass(frozen=True, kw_only=True)
class SessionInfo:
    """What a session is: rig, cameras, image size, rate, when, how many frames.

    Parameters
    ----------
    rig : str
        Name of the stereo rig.
    devices : tuple of str
        The capture devices (e.g. ``("/dev/video0", "/dev/video2")``) or the
        imported data set.
    pixel_format : str
        The cameras' pixel format (e.g. ``"MJPG"``), empty if unknown.
    image_shape : (int, int)
        ``(rows, cols)`` of every image, px.
    fps : float
        Nominal frame rate, frames per second, > 0.
    software_version : str
        The program that wrote the session, ``"workbench 0.1.0"``
        (:data:`SOFTWARE_VERSION`); older imports wrote the bare version
        (see :func:`software_name`).
    start_time_ns : int
        Start of the recording, ns since the Unix epoch.
    frame_count : int
        Stereo frames in the session (the writer sets it when closing).
    dropped_frames : int
        Frames the capture dropped (not in the session).
    session_id : str or None
        The session's identity: 1 to 64 characters of ``[0-9A-Za-z_-]``.
        :class:`SessionWriter` gives a new session a random one (a UUID4 in
        hex) when it is None; None in files written before ids (see
        :attr:`SessionReader.session_id`).
    """

    rig: str = "unknown"
    devices: tuple[str, ...] = ()
    pixel_format: str = ""
    image_shape: tuple[int, int]
    fps: float
    software_version: str = SOFTWARE_VERSION
    start_time_ns: int
    frame_count: int = 0
    dropped_frames: int = 0
    session_id: str | None = None

    def __post_init__(self) -> None:
        for name in ("rig", "pixel_format", "software_version"):
            if not isinstance(getattr(self, name), str):
                raise InvalidParameterError(name, "a string", getattr(self, name))
        devices = self.devices
        if isinstance(devices, str) or not all(isinstance(d, str) for d in devices):
            raise InvalidParameterError("devices", "a tuple of strings", devices)
        object.__setattr__(self, "devices", tuple(devices))
        shape = self.image_shape
        ok = isinstance(shape, (tuple, list)) and len(shape) == 2 and all(_is_count(v) and v > 0 for v in shape)
        if not ok:
            raise InvalidParameterError("image_shape", "(rows, cols), two positive integers", shape)
        object.__setattr__(self, "image_shape", (int(shape[0]), int(shape[1])))
        fps_ok = isinstance(self.fps, (int, float)) and not isinstance(self.fps, bool)
        if not (fps_ok and math.isfinite(self.fps) and self.fps > 0):
            raise InvalidParameterError("fps", "a finite number of frames per second > 0", self.fps)
        object.__setattr__(self, "fps", float(self.fps))
        for name in ("start_time_ns", "frame_count", "dropped_frames"):
            value = getattr(self, name)
            if not (_is_count(value) and 0 <= value <= _MAX_TIME_NS):
                raise InvalidParameterError(name, "an integer >= 0", value)
            object.__setattr__(self, name, int(value))
        if self.session_id is not None and not (
            isinstance(self.session_id, str) and _SESSION_ID.fullmatch(self.session_id)
        ):
            raise InvalidParameterError("session_id", "None or 1 to 64 characters of [0-9A-Za-z_-]", self.session_id)

    def to_metadata(self) -> dict[str, str]:
        """The MCAP metadata map (every value a string; ``devices`` a JSON list; no ``session_id`` if None)."""
        rows, cols = self.image_shape
        identity = {} if self.session_id is None else {"session_id": self.session_id}
        return {
            "format_version": FORMAT_VERSION,
            "rig": self.rig,
            "devices": json.dumps(list(self.devices)),
            "pixel_format": self.pixel_format,
            "width": str(cols),
            "height": str(rows),
            "fps": repr(self.fps),
            "software_version": self.software_version,
            "start_time_ns": str(self.start_time_ns),
            "frame_count": str(self.frame_count),
            "dropped_frames": str(self.dropped_frames),
            **identity,
        }

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> SessionInfo:
        """Parse :meth:`to_metadata`'s map; unknown keys are ignored.

        Raises
        ------
        SessionFormatError
            A required key (width, height, fps, start_time_ns) is missing, or a
            value does not parse; the message names the key.
        """
        version = metadata.get("format_version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise SessionFormatError(
                f"session format version {version!r}: this workbench reads version {FORMAT_VERSION}"
            )
        parse = _MetadataParser(metadata)
        try:
            return cls(
                rig=metadata.get("rig", "unknown"),
                devices=parse.json_strings("devices"),
                pixel_format=metadata.get("pixel_format", ""),
                image_shape=(parse.integer("height"), parse.integer("width")),
                fps=parse.real("fps"),
                software_version=metadata.get("software_version", "unknown"),
                start_time_ns=parse.integer("start_time_ns"),
                frame_count=parse.integer("frame_count", default=0),
                dropped_frames=parse.integer("dropped_frames", default=0),
                session_id=metadata.get("session_id"),
            )
        except InvalidParameterError as error:
            raise SessionFormatError(f"session metadata: {error}") from None


def _is_count(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


class _MetadataParser:
    """Typed values out of a string map, each failure naming its key."""

    def __init__(self, metadata: dict[str, str]) -> None:
        self.metadata = metadata

    def _text(self, key: str, default: object) -> str | None:
        if key not in self.metadata:
            if default is None:
                raise SessionFormatError(f"session metadata: missing key {key!r}")
            return None
        return self.metadata[key]

    def integer(self, key: str, *, default: int | None = None) -> int:
        text = self._text(key, default)
        if text is None:
            return default
        try:
            return int(text)
        except ValueError:
            raise SessionFormatError(f"session metadata: key {key!r}: expected an integer, got {text!r}") from None

    def real(self, key: str) -> float:
        text = self._text(key, None)
        try:
            return float(text)
        except ValueError:
            raise SessionFormatError(f"session metadata: key {key!r}: expected a number, got {text!r}") from None

    def json_strings(self, key: str) -> tuple[str, ...]:
        text = self._text(key, ())
        if text is None:
            return ()
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = None
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise SessionFormatError(f"session metadata: key {key!r}: expected a JSON list of strings, got {text!r}")
        return tuple(value)


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """One stereo pair of a session.

    Parameters
    ----------
    index : int
        Frame index (the MCAP ``sequence`` of both messages).
    left_time_ns, right_time_ns : int
        Capture times of the two images, ns since the Unix epoch.
    left, right : ndarray or EncodedImage
        Decoded images, uint8 ``(H, W)`` grey or ``(H, W, 3)`` BGR as stored;
        with ``frames(decode=False)`` the stored bytes as :class:`EncodedImage`.
    source_name : str or None
        Name of the frame's source (e.g. the imported file), if recorded.
    """

    index: int
    left_time_ns: int
    right_time_ns: int
    left: np.ndarray | EncodedImage
    right: np.ndarray | EncodedImage
    source_name: str | None = None


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` wrote.

    Parameters
    ----------
    frames : int
        Stereo frames in the recovered session.
    first_time_ns, last_time_ns : int or None
        Capture times (left camera) of the first and last frame; None if no
        frame was recovered.
    complete_source : bool
        The source was a complete session (it had a summary and footer).
    destination : Path
        The session written.
    damaged_chunks : int
        Chunks of the source that failed their CRC or did not parse, skipped.
    lost_frames : tuple of int
        Indices of the frames lost with those chunks: the indices missing
        between the frames recovered before and after each damaged chunk
        (from index 0 before the first frame recovered, and for a damaged
        last chunk of a complete source up to its ``frame_count``). Empty
        where nothing is known to be lost (e.g. a damaged last chunk of a file
        cut short).
    """

    frames: int
    first_time_ns: int | None
    last_time_ns: int | None
    complete_source: bool
    destination: Path | None = None
    damaged_chunks: int = 0
    lost_frames: tuple[int, ...] = ()


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------


class SessionWriter:
    """Write a session, chunk by chunk, to ``<path>.partial``; rename to `path` on close.

    Parameters
    ----------
    path : path-like
        The session file to write (conventionally ``*.mcap``).
    info : SessionInfo
        The session's description; its ``frame_count`` is replaced by the
        frames written, its ``dropped_frames`` increased by :meth:`add_dropped`;
        a ``session_id`` of None is replaced by a new random id
        (``uuid.uuid4().hex``).
    calibration : StereoCalibration, optional
        The rig's calibration, stored as attachment and calibration topics.
    calibration_rms_px : float, optional
        RMS reprojection error of the calibration, px, stored with it.
    image_format : ImageFormat
        Encoding of images given as arrays (EncodedImage bytes are stored as
        they are, whatever this is).
    jpeg_quality : int
        JPEG quality in [1, 100] for arrays encoded as JPEG.
    overwrite : bool
        Replace an existing `path` (and a stale ``<path>.partial``).
    max_chunk_duration_ns : int
        A chunk is closed and flushed to disk before it would span this much
        capture time: the most a crash can lose.
    chunk_size_bytes : int
        A chunk is also closed before its images exceed this many bytes.
    partial_path : path-like, optional
        The file written until closing; default ``<path>.partial``.

    Raises
    ------
    SessionExistsError
        `path` or the partial file exists and `overwrite` is False.
    SessionWriteError
        The folder does not exist or cannot be written, the disk is full.

    Notes
    -----
    Chunks are closed with ``mcap.writer.Writer.flush()`` (mcap >= 1.6),
    which finishes the open chunk and writes it out; the writer then fsyncs
    the file. The mcap writer's own size limit is disabled so that a chunk
    always ends between frames.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        info: SessionInfo,
        calibration: StereoCalibration | None = None,
        calibration_rms_px: float | None = None,
        image_format: ImageFormat = ImageFormat.JPEG,
        jpeg_quality: int = 95,
        overwrite: bool = False,
        max_chunk_duration_ns: int = 1_000_000_000,
        chunk_size_bytes: int = 8 * 2**20,
        partial_path: str | os.PathLike | None = None,
    ) -> None:
        self._check_arguments(
            info, calibration, calibration_rms_px, jpeg_quality, max_chunk_duration_ns, chunk_size_bytes
        )
        self.path = Path(path)
        self.partial_path = Path(partial_path) if partial_path is not None else Path(f"{self.path}{PARTIAL_SUFFIX}")
        self._info = info if info.session_id is not None else replace(info, session_id=uuid.uuid4().hex)
        self._calibration = calibration
        self._image_format = ImageFormat(image_format)
        is_jpeg = self._image_format is ImageFormat.JPEG
        self._encode_params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if is_jpeg else []
        self._max_chunk_duration_ns = int(max_chunk_duration_ns)
        self._chunk_size_bytes = int(chunk_size_bytes)
        self._frame_count = 0
        self._dropped = info.dropped_frames
        self._last_index = -1
        self._chunk_bytes = 0
        self._chunk_times: tuple[int, int] | None = None  # (first, last) log time of the open chunk
        self._chunk_sources: dict[str, str] = {}
        self._closed = False
        self._broken = False
        self._file = self._open(overwrite)
        try:
            self._mcap, self._channels = self._start(calibration, calibration_rms_px)
        except OSError as error:
            _close_quietly(self._file)
            self.partial_path.unlink(missing_ok=True)
            raise self._write_error(error) from None

    @staticmethod
    def _check_arguments(info, calibration, rms_px, jpeg_quality, max_duration_ns, chunk_size_bytes) -> None:
        if not isinstance(info, SessionInfo):
            raise InvalidParameterError("info", "a SessionInfo", type(info).__name__)
        if calibration is not None and not isinstance(calibration, StereoCalibration):
            raise InvalidParameterError("calibration", "a StereoCalibration or None", type(calibration).__name__)
        if rms_px is not None and not (isinstance(rms_px, (int, float)) and math.isfinite(rms_px) and rms_px >= 0):
            raise InvalidParameterError("calibration_rms_px", "a number of pixels >= 0 or None", rms_px)
        if not (_is_count(jpeg_quality) and 1 <= jpeg_quality <= 100):
            raise InvalidParameterError("jpeg_quality", "an integer in [1, 100]", jpeg_quality)
        if not (_is_count(max_duration_ns) and max_duration_ns > 0):
            raise InvalidParameterError("max_chunk_duration_ns", "an integer number of ns > 0", max_duration_ns)
        if not (_is_count(chunk_size_bytes) and chunk_size_bytes > 0):
            raise InvalidParameterError("chunk_size_bytes", "an integer number of bytes > 0", chunk_size_bytes)

    # -- opening -----------------------------------------------------------

    def _open(self, overwrite: bool) -> io.BufferedWriter:
        prepare_output(self.path, overwrite=overwrite, partial=self.partial_path)
        try:
            return open(self.partial_path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise SessionExistsError(self.partial_path) from None
        except OSError as error:
            raise self._write_error(error) from None

    def _start(self, calibration, rms_px) -> tuple[McapWriter, dict[str, int]]:
        """Header, schemas, channels, attachment, start metadata and calibration messages."""
        writer = McapWriter(self._file, chunk_size=2**62, compression=CompressionType.NONE)
        writer.start(profile="", library=f"workbench/{__version__} {LIBRARY_IDENTIFIER}")
        image_schema = register_schema(writer, CompressedImage)
        calibration_schema = register_schema(writer, CameraCalibration)
        channels = {
            topic: writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema)
            for topic, schema in (
                (LEFT_IMAGE_TOPIC, image_schema),
                (RIGHT_IMAGE_TOPIC, image_schema),
                (LEFT_CALIBRATION_TOPIC, calibration_schema),
                (RIGHT_CALIBRATION_TOPIC, calibration_schema),
            )
        }
        start_ns = self._info.start_time_ns
        # Attachment and start metadata go first, outside any chunk, so that a
        # file cut short still has them.
        if calibration is not None:
            text = calibration_to_yaml(calibration, rms_px=rms_px)
            writer.add_attachment(start_ns, start_ns, CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, text.encode())
        writer.add_metadata(SESSION_START_METADATA, self._info.to_metadata())
        if calibration is not None:
            messages = _camera_calibrations(calibration, start_ns)
            for topic, message in zip((LEFT_CALIBRATION_TOPIC, RIGHT_CALIBRATION_TOPIC), messages):
                writer.add_message(channels[topic], start_ns, message.SerializeToString(), start_ns, 0)
            self._chunk_times = (start_ns, start_ns)
        self._file.flush()
        return writer, channels

    # -- frames --------------------------------------------------------------

    @property
    def frame_count(self) -> int:
        """Stereo frames written so far."""
        return self._frame_count

    @property
    def dropped_frames(self) -> int:
        return self._dropped

    @property
    def bytes_written(self) -> int:
        """Size of the session so far, bytes: the file plus the images of the open chunk.

        The open chunk reaches the file only when it is closed (about once a
        second), so the file's size alone stands still between chunks.
        """
        if self._file.closed:
            done = self.path if self._closed and self.path.exists() else self.partial_path
            return done.stat().st_size if done.exists() else 0
        return self._file.tell() + self._chunk_bytes

    @property
    def closed(self) -> bool:
        return self._closed

    def add_dropped(self, n: int = 1) -> None:
        """Count `n` frames the capture dropped (recorded in the metadata)."""
        if not (_is_count(n) and n >= 0):
            raise InvalidParameterError("n", "an integer >= 0", n)
        self._dropped += int(n)

    def write_frame(
        self,
        index: int,
        left: np.ndarray | EncodedImage,
        right: np.ndarray | EncodedImage,
        *,
        left_time_ns: int,
        right_time_ns: int,
        source_name: str | None = None,
    ) -> None:
        """Append one stereo pair.

        Parameters
        ----------
        index : int
            Frame index, larger than the previous frame's (gaps allowed), < 2**32.
        left, right : ndarray or EncodedImage
            uint8 ``(H, W)`` grey or ``(H, W, 3)`` BGR images of the session's
            `image_shape`, encoded as the writer's `image_format`; or encoded
            bytes, stored unchanged.
        left_time_ns, right_time_ns : int
            Capture times, ns since the Unix epoch.
        source_name : str, optional
            Name of the pair's source (an imported file), kept in ``sources``.

        Raises
        ------
        InvalidInputError, InvalidParameterError
            A bad image, index or time.
        SessionWriteError
            The file cannot be written (e.g. the disk is full).
        """
        self._check_open()
        if not (_is_count(index) and self._last_index < index <= _MAX_SEQUENCE):
            raise InvalidParameterError("index", f"an integer in ({self._last_index}, {_MAX_SEQUENCE}]", index)
        for name, value in (("left_time_ns", left_time_ns), ("right_time_ns", right_time_ns)):
            if not (_is_count(value) and 0 <= value <= _MAX_TIME_NS):
                raise InvalidParameterError(name, "an integer number of ns >= 0", value)
        if source_name is not None and not isinstance(source_name, str):
            raise InvalidParameterError("source_name", "a string or None", source_name)
        messages = [
            (LEFT_IMAGE_TOPIC, int(left_time_ns), self._encode("left", left, int(left_time_ns))),
            (RIGHT_IMAGE_TOPIC, int(right_time_ns), self._encode("right", right, int(right_time_ns))),
        ]
        size = sum(len(data) for _, _, data in messages)
        try:
            if self._chunk_is_due(min(left_time_ns, right_time_ns), max(left_time_ns, right_time_ns), size):
                self._finish_chunk()
            for topic, time_ns, data in messages:
                self._mcap.add_message(self._channels[topic], time_ns, data, time_ns, int(index))
        except OSError as error:
            self._broken = True
            raise self._write_error(error) from None
        self._note_in_chunk(int(left_time_ns), int(right_time_ns), size)
        if source_name is not None:
            self._chunk_sources[str(int(index))] = source_name
        self._last_index = int(index)
        self._frame_count += 1

    def _encode(self, side: str, image: np.ndarray | EncodedImage, time_ns: int) -> bytes:
        """The serialised CompressedImage of one camera's image; `side` is also its frame_id."""
        if isinstance(image, EncodedImage):
            data, image_format = image.data, image.format
        else:
            data, image_format = self._encode_array(side, image), self._image_format
        message = CompressedImage(timestamp=_timestamp(time_ns), frame_id=side, data=data, format=image_format.value)
        return message.SerializeToString()

    def _encode_array(self, name: str, image: object) -> bytes:
        array = np.asarray(image)
        rows, cols = self._info.image_shape
        expected = f"a uint8 ({rows}, {cols}) grey or ({rows}, {cols}, 3) BGR image (the session's image_shape)"
        ok = array.dtype == np.uint8 and array.shape[:2] == (rows, cols)
        ok = ok and (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3))
        if not ok:
            raise InvalidInputError(name, expected, f"{array.dtype} array of shape {array.shape}")
        done, buffer = cv2.imencode(_EXTENSIONS[self._image_format], array, self._encode_params)
        if not done:
            expected = f"an image OpenCV can encode as {self._image_format.value}"
            raise InvalidInputError(name, expected, "a failed encoding")
        return buffer.tobytes()

    # -- chunks ----------------------------------------------------------------

    def _chunk_is_due(self, first_ns: int, last_ns: int, size: int) -> bool:
        """Would the pair make the open chunk span `max_chunk_duration_ns` or exceed the size?"""
        if self._chunk_times is None:
            return False
        start, end = min(self._chunk_times[0], first_ns), max(self._chunk_times[1], last_ns)
        too_long = end - start >= self._max_chunk_duration_ns
        return too_long or self._chunk_bytes + size > self._chunk_size_bytes

    def _note_in_chunk(self, left_ns: int, right_ns: int, size: int) -> None:
        first, last = min(left_ns, right_ns), max(left_ns, right_ns)
        if self._chunk_times is not None:
            first, last = min(first, self._chunk_times[0]), max(last, self._chunk_times[1])
        self._chunk_times = (first, last)
        self._chunk_bytes += size

    def _finish_chunk(self) -> None:
        """Write the open chunk (preceded by its frames' source names) and push it to disk."""
        if self._chunk_sources:
            # Metadata records are written outside chunks, at once: this one
            # lands just before the chunk whose frames it names.
            self._mcap.add_metadata(SOURCES_METADATA, self._chunk_sources)
            self._chunk_sources = {}
        self._mcap.flush()
        os.fsync(self._file.fileno())
        self._chunk_times = None
        self._chunk_bytes = 0

    # -- closing ---------------------------------------------------------------

    @property
    def info(self) -> SessionInfo:
        """The session's description as it will be (or was) written at close."""
        return replace(self._info, frame_count=self._frame_count, dropped_frames=self._dropped)

    def close(self) -> Path:
        """Finish the file (metadata, summary, footer), fsync it and rename it to `path`.

        Returns
        -------
        Path
            The session written.

        Raises
        ------
        SessionWriteError
            The file cannot be finished (e.g. the disk is full); what was
            written stays in the partial file, for :func:`recover`.
        """
        if self._closed:
            return self.path
        self._closed = True
        if self._broken:
            _close_quietly(self._file)
            raise SessionWriteError(
                f"{self.path} was not finished after a write error; the frames written so far are in "
                f"{self.partial_path} (recover them with `workbench recover`)"
            )
        try:
            self._finish_chunk()
            self._mcap.add_metadata(SESSION_METADATA, self.info.to_metadata())
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.partial_path, self.path)
            _fsync_folder(self.path.parent)
        except OSError as error:
            _close_quietly(self._file)
            raise self._write_error(error) from None
        return self.path

    def _discard(self) -> None:
        """Close and delete the partial file (for :func:`recover`, which must not leave half a copy)."""
        self._closed = True
        _close_quietly(self._file)
        self.partial_path.unlink(missing_ok=True)

    def _check_open(self) -> None:
        if self._closed:
            raise SessionWriteError(f"{self.path}: the session is closed; no frame can be added")
        if self._broken:
            raise SessionWriteError(f"{self.path}: an earlier write failed; no frame can be added")

    def _write_error(self, error: OSError) -> SessionWriteError:
        if error.errno == errno.ENOSPC:
            problem = "the disk is full"
        elif error.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            problem = f"the folder {self.partial_path.parent} cannot be written ({error.strerror})"
        else:
            problem = error.strerror or str(error)
        kept = f"; the frames written so far are in {self.partial_path}" if self._frame_count else ""
        return SessionWriteError(f"cannot write {self.path}: {problem}{kept}")

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> bool:
        if exc is None:
            self.close()
            return False
        # Finish what was written (e.g. a recording stopped by Ctrl-C), then let
        # the original exception go on. With no frame written there is nothing to
        # keep: the file is discarded, so an existing session it would replace stays.
        if self.frame_count == 0:
            self._discard()
            return False
        try:
            self.close()
        except Exception as close_error:  # noqa: BLE001 - reported on the original exception
            exc.add_note(f"the session could not be finished: {close_error}")
        return False


def prepare_output(path: str | os.PathLike, *, overwrite: bool, partial: str | os.PathLike | None = None) -> None:
    """Check that a session can be written at `path` before any work is done.

    Refuses an existing session, or a ``.partial`` left by an unfinished
    recording, unless `overwrite`; creates the folder (with its parents) when
    it is missing; and proves it writable with a real temporary file, since
    root passes ``os.access`` checks that the file system then refuses.
    """
    path = Path(path)
    partial = Path(str(path) + PARTIAL_SUFFIX) if partial is None else Path(partial)
    if path.exists() and not overwrite:
        raise SessionExistsError(path)
    if partial.exists() and not overwrite:
        hint = "it may hold an unfinished recording: recover it with `workbench recover`, or pass --overwrite"
        raise SessionExistsError(partial, hint=hint)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".session-probe-"):
            pass
    except OSError as error:
        raise SessionWriteError(f"cannot write {path}: the folder {folder} cannot be created or written ({error.strerror or error})") from None


def _close_quietly(file) -> None:
    """Close after a write error: flushing the rest of the buffer may fail the same way."""
    try:
        file.close()
    except OSError:
        pass


def _timestamp(time_ns: int) -> Timestamp:
    seconds, nanos = divmod(int(time_ns), 1_000_000_000)
    return Timestamp(seconds=seconds, nanos=nanos)


def _fsync_folder(folder: Path) -> None:
    """Persist a rename (POSIX); folders cannot be opened for this on Windows."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def _camera_calibrations(calibration: StereoCalibration, time_ns: int) -> tuple[CameraCalibration, CameraCalibration]:
    """``foxglove.CameraCalibration`` of both cameras, as ROS ``CameraInfo`` states a stereo pair.

    K and D are the raw camera's, R its rectifying rotation, P the rectified
    projection (the right one with ``P[0, 3] = -fx * baseline``). For an
    already rectified pair (D = 0, R = I) K = P[:, :3]: the rectified cameras.
    """
    rows, cols = calibration.image_shape
    out = []
    for frame_id, k, d, r, p in (
        ("left", calibration.K1, calibration.D1, calibration.R1, calibration.P1),
        ("right", calibration.K2, calibration.D2, calibration.R2, calibration.P2),
    ):
        model, coefficients = _distortion_model(d)
        out.append(
            CameraCalibration(
                timestamp=_timestamp(time_ns), frame_id=frame_id, width=cols, height=rows,
                distortion_model=model, D=coefficients,
                K=k.ravel().tolist(), R=r.ravel().tolist(), P=p.ravel().tolist(),
            )
        )
    return out[0], out[1]


def _distortion_model(d: np.ndarray) -> tuple[str, list[float]]:
    """OpenCV coefficients as a Foxglove model: plumb_bob (5) or rational_polynomial (8).

    OpenCV's thin-prism and tilt terms (12, 14 coefficients) have no Foxglove
    model; they are dropped here and kept in the calibration attachment.
    """
    values = [float(v) for v in np.asarray(d).ravel()]
    if len(values) <= 5:
        return "plumb_bob", values + [0.0] * (5 - len(values))
    return "rational_polynomial", values[:8]


# --------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------


class _Damaged(Exception):
    """A record cannot be read: the file ends inside it, or its content is corrupt."""


def _read_records(file, start: int, end: int, *, wanted=None) -> Iterator[tuple[int, int, bytes | None]]:
    """``(offset, opcode, body)`` of the records in ``[start, end)``.

    Bodies of opcodes for which ``wanted(opcode)`` is false are skipped, not
    read (body None). Raises :class:`_Damaged` where a record runs past `end`
    (a file cut short): no length is trusted beyond what the file holds.
    """
    offset = start
    while offset < end:
        file.seek(offset)
        prefix = file.read(9)
        if len(prefix) < 9:
            raise _Damaged(f"a record header at byte {offset} is cut")
        opcode, length = struct.unpack("<BQ", prefix)
        if offset + 9 + length > end:
            raise _Damaged(f"the record at byte {offset} runs past byte {end}")
        body = None
        if wanted is None or wanted(opcode):
            body = file.read(length)
            if len(body) < length:
                raise _Damaged(f"the record at byte {offset} is cut")
        yield offset, opcode, body
        offset += 9 + length


_RECORD_TYPES = {
    Opcode.CHANNEL: mcap_records.Channel,
    Opcode.CHUNK: mcap_records.Chunk,
    Opcode.CHUNK_INDEX: mcap_records.ChunkIndex,
    Opcode.METADATA: mcap_records.Metadata,
    Opcode.METADATA_INDEX: mcap_records.MetadataIndex,
    Opcode.ATTACHMENT: mcap_records.Attachment,
    Opcode.ATTACHMENT_INDEX: mcap_records.AttachmentIndex,
    Opcode.STATISTICS: mcap_records.Statistics,
    Opcode.FOOTER: mcap_records.Footer,
}


def _parse(opcode: int, body: bytes):
    """The mcap record of a body, or None for record types not used here."""
    kind = _RECORD_TYPES.get(opcode)
    if kind is None:
        return None
    try:
        return kind.read(ReadDataStream(io.BytesIO(body)))
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as error:
        raise _Damaged(f"a {kind.__name__} record is corrupt ({error})") from None


def _attachment_intact(body: bytes) -> bool:
    """The attachment's CRC (over the record but the CRC itself) matches, or is not set."""
    (crc,) = struct.unpack("<I", body[-4:])
    return crc == 0 or crc == zlib.crc32(body[:-4])


def _chunk_records(chunk: mcap_records.Chunk) -> list:
    try:
        return breakup_chunk(chunk, validate_crc=True)
    except Exception as error:  # noqa: BLE001 - zstd/lz4, CRC and parse errors all mean a damaged chunk
        raise _Damaged(f"its content is corrupt ({type(error).__name__}: {error})") from None


@dataclass
class _Summary:
    """What the summary section (or, for a file cut short, its head) says."""

    channels: dict[int, str] = field(default_factory=dict)  # channel id -> topic
    chunk_indexes: list = field(default_factory=list)
    metadata: list = field(default_factory=list)  # mcap Metadata records in file order
    attachments: list = field(default_factory=list)  # mcap Attachment records
    damaged_attachments: int = 0  # attachments whose CRC does not match (left out of `attachments`)
    summary_start: int | None = None  # where the summary section starts: the end of the data section
    metadata_offsets: list = field(default_factory=list)  # where the metadata indexes put metadata records


@dataclass(frozen=True)
class _Skipped:
    """A damaged chunk that a walk with ``skip_damaged`` went around."""

    offset: int  # byte offset of the chunk record
    problem: str
    after_index: int | None  # the last frame yielded before it; None if none was


_DAMAGED = "<damaged chunk>"  # the topic of the items by which _stream reports a skipped chunk


class SessionReader:
    """Read a session, complete or cut short, lazily.

    Parameters
    ----------
    path : path-like
        The session file (also a ``.partial`` file of an unfinished recording).

    Attributes
    ----------
    path : Path
    info : SessionInfo or None
        From the ``session`` metadata; for a file cut short before it, from
        ``session_start``, whose ``frame_count`` is 0 (use :attr:`frame_count`).
        None if the file has neither.
    calibration : StereoCalibration or None
        From the ``calibration.yml`` attachment; None if there is none.
    calibration_rms_px : float or None
    complete : bool
        The summary and footer are present and intact.
    session_id : str
        The session's identity (see :attr:`session_id`).

    Raises
    ------
    FileNotFoundError
        `path` does not exist.
    NotASessionError
        An empty, non-MCAP or garbage file, or an MCAP file without both
        stereo image topics.
    SessionFormatError
        Malformed session metadata.
    workbench.calibration_file.CalibrationFileError
        A malformed calibration attachment.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._count: int | None = None
        self._recovered: int | None = None
        self._session_id: str | None = None
        self._skipped: list[_Skipped] = []
        with open(self.path, "rb") as file:
            size = os.fstat(file.fileno()).st_size
            if size == 0:
                raise NotASessionError(self.path, f"the file is empty; {_NOT_A_SESSION}")
            if file.read(len(_MAGIC)) != _MAGIC:
                raise NotASessionError(self.path, f"not an MCAP file; {_NOT_A_SESSION}")
            self._size = size
            summary = _read_summary(file, size)
            self.complete = summary is not None
            self._summary = summary if summary is not None else _read_head(file, size)
        self._check_topics()
        self.info = self._read_info()
        self.calibration, self.calibration_rms_px = self._read_calibration()

    def _check_topics(self) -> None:
        topics = set(self._summary.channels.values())
        present = [t for t in (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC) if t in topics]
        if len(present) == 1:
            raise NotASessionError(self.path, f"it has only {present[0]}; {_NOT_A_SESSION}")
        if present:
            return
        names = {m.name for m in self._summary.metadata}
        if not self.complete and names & {SESSION_METADATA, SESSION_START_METADATA}:
            return  # a recording cut before its first chunk reached the disk: a session with no frames
        found = ", ".join(sorted(topics)) or "no topics"
        cut = "" if self.complete else f" (and it ends early, after {self._size} bytes)"
        raise NotASessionError(self.path, f"it has {found}{cut}; {_NOT_A_SESSION}")

    def _read_info(self) -> SessionInfo | None:
        by_name = {m.name: m.metadata for m in self._summary.metadata}  # the last record of each name wins
        metadata = by_name.get(SESSION_METADATA, by_name.get(SESSION_START_METADATA))
        if metadata is None:
            return None
        try:
            return SessionInfo.from_metadata(metadata)
        except SessionFormatError as error:
            raise SessionFormatError(f"{self.path}: {error}") from None

    def _read_calibration(self) -> tuple[StereoCalibration | None, float | None]:
        for attachment in self._summary.attachments:
            if attachment.name == CALIBRATION_ATTACHMENT:
                try:
                    text = attachment.data.decode("utf-8")
                except UnicodeDecodeError:
                    problem = f"the {CALIBRATION_ATTACHMENT} attachment is not text"
                    raise SessionFormatError(f"{self.path}: {problem}") from None
                loaded = calibration_from_yaml(text, source=f"{self.path}:{CALIBRATION_ATTACHMENT}")
                return loaded.calibration, loaded.rms_px
        return None, None

    @property
    def calibration_damaged(self) -> bool:
        """The file holds an attachment whose CRC does not match (the only one it writes is the calibration):
        :attr:`calibration` is then None because it could not be trusted, not because there was none."""
        return self.calibration is None and self._summary.damaged_attachments > 0

    # -- counts ------------------------------------------------------------------

    @property
    def frame_count(self) -> int:
        """Stereo frames: from the metadata of a complete file, else counted (once) by a scan."""
        final = any(m.name == SESSION_METADATA for m in self._summary.metadata)
        if self.complete and self.info is not None and final:
            return self.info.frame_count
        if self._count is None:
            self._count = sum(1 for _ in self._pairs(start=0, stop=None))
        return self._count

    @property
    def recovered_frames(self) -> int | None:
        """For a file cut short, the complete frames it holds (counted once); None for a complete file."""
        if self.complete:
            return None
        if self._recovered is None:
            self._recovered = self.frame_count
        return self._recovered

    @property
    def session_id(self) -> str:
        """The session's identity: the same for a session and every :func:`recover` of it (computed once).

        The ``session_id`` of its metadata (``session``, else ``session_start``)
        when it has one, as every session the workbench writes has. A file
        written before ids has a fingerprint of what recovery keeps:
        ``"content-"`` and the first 32 hex digits of the SHA-256 of the line
        ``"workbench-session-content-v1 {rows}x{cols} {index} {left_time_ns}
        {right_time_ns} {left_bytes} {right_bytes}\\n"`` (the image shape of
        the metadata, ``unknown`` without it; the first complete frame's index,
        capture times and stored image sizes), followed by that frame's left
        and right stored image bytes. Only that first frame is read (damaged
        chunks before it are skipped).

        Raises
        ------
        SessionFormatError
            The file has no ``session_id`` and no frame to derive one from.
        """
        if self._session_id is None:
            if self.info is not None and self.info.session_id is not None:
                self._session_id = self.info.session_id
            else:
                self._session_id = self._content_id()
        return self._session_id

    def _content_id(self) -> str:
        frames = self._frames(start=0, stop=None, decode=False, skipped=[])
        try:
            first = next(frames, None)
        finally:
            frames.close()
        if first is None:
            raise SessionFormatError(
                f"{self.path}: the session has no frames and no session id, so it has no identity; "
                "expected a session_id in its metadata or at least one complete frame"
            )
        shape = "x".join(map(str, self.info.image_shape)) if self.info is not None else "unknown"
        left, right = first.left.data, first.right.data
        line = f"workbench-session-content-v1 {shape} {first.index} {first.left_time_ns} {first.right_time_ns}"
        digest = hashlib.sha256(f"{line} {len(left)} {len(right)}\n".encode("ascii"))
        digest.update(left)
        digest.update(right)
        return _CONTENT_ID_PREFIX + digest.hexdigest()[:32]

    @property
    def damaged_chunks(self) -> tuple[int, ...]:
        """Byte offsets of the damaged chunks the latest ``frames(skip_damaged=True)`` went around so far."""
        return tuple(skipped.offset for skipped in self._skipped)

    # -- frames ------------------------------------------------------------------

    def frames(
        self, *, start: int = 0, stop: int | None = None, decode: bool = True, skip_damaged: bool = False
    ) -> Iterator[StereoFrame]:
        """The stereo pairs with ``start <= index < stop``, in index order, read lazily.

        Parameters
        ----------
        start, stop : int
            Range of frame indices (the MCAP ``sequence``); `stop` None = to the end.
        decode : bool
            Decode the images to arrays; False gives the stored bytes as
            :class:`EncodedImage`.
        skip_damaged : bool
            Go around damaged chunks (a failed CRC, content that does not
            parse) instead of raising (a complete file) or ending (a file cut
            short): the walk goes on with the next record, or, where the
            record framing itself is broken in a complete file, at the next
            chunk of the summary's chunk index. The offsets of the chunks
            skipped are in :attr:`damaged_chunks`.

        Yields
        ------
        StereoFrame
            Only pairs with both images: a pair cut in half at the end of a
            file cut short is left out.

        Raises
        ------
        SessionFormatError
            A chunk of a complete file is damaged (the message names its byte
            offset and ``workbench recover``; not with `skip_damaged`), or an
            image cannot be decoded.
        """
        if not (_is_count(start) and start >= 0):
            raise InvalidParameterError("start", "a frame index >= 0", start)
        if stop is not None and not (_is_count(stop) and stop >= 0):
            raise InvalidParameterError("stop", "a frame index >= 0 or None", stop)
        skipped = None
        if skip_damaged:
            skipped = self._skipped = []
        yield from self._frames(start=start, stop=stop, decode=decode, skipped=skipped)

    def _frames(self, *, start: int, stop: int | None, decode: bool, skipped: list | None) -> Iterator[StereoFrame]:
        """:meth:`frames`; with `skipped` a list, damaged chunks are gone around and noted in it."""
        count = 0
        for index, left, right, name in self._pairs(start=start, stop=stop, skipped=skipped):
            count += 1
            yield StereoFrame(
                index=index,
                left_time_ns=left.log_time,
                right_time_ns=right.log_time,
                left=self._image(left, index, "left", decode),
                right=self._image(right, index, "right", decode),
                source_name=name,
            )
        if start == 0 and stop is None and self._count is None and skipped is None:
            self._count = count

    def _image(self, message, index: int, side: str, decode: bool) -> np.ndarray | EncodedImage:
        try:
            image = CompressedImage.FromString(message.data)
            encoded = EncodedImage(image.data, ImageFormat(image.format))
        except (DecodeError, ValueError) as error:
            raise SessionFormatError(f"{self.path}: the {side} image of frame {index} is malformed ({error})") from None
        if not decode:
            return encoded
        array = cv2.imdecode(np.frombuffer(encoded.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if array is None:
            problem = f"the {side} image of frame {index} cannot be decoded as {encoded.format.value}"
            raise SessionFormatError(f"{self.path}: {problem}")
        return array

    def _pairs(
        self, *, start: int, stop: int | None, skipped: list | None = None
    ) -> Iterator[tuple[int, object, object, str | None]]:
        """``(index, left message, right message, source name)`` of every complete pair.

        With `skipped` a list, damaged chunks are gone around and noted in it
        (as :class:`_Skipped`, with the index of the last pair yielded before).
        """
        pending: dict[int, dict[str, object]] = {}
        names: dict[int, str] = {}
        last = None
        for channel_topic, message, offset, sources in self._stream(skip_damaged=skipped is not None):
            if channel_topic == _DAMAGED:
                skipped.append(_Skipped(offset=offset, problem=message, after_index=last))
                continue
            names.update(sources)
            if message is None:
                continue
            index = message.sequence
            if index < start:
                continue
            if stop is not None and index >= stop:
                return  # frames are written in increasing index order
            sides = pending.setdefault(index, {})
            sides[channel_topic] = message
            if len(sides) == 2:
                for older in [i for i in pending if i <= index]:
                    del pending[older]  # a lone half of an older pair never completes
                last = index
                yield index, sides[LEFT_IMAGE_TOPIC], sides[RIGHT_IMAGE_TOPIC], names.pop(index, None)

    def _stream(self, *, skip_damaged: bool = False) -> Iterator[tuple[str | None, object, int, dict[int, str]]]:
        """``(topic, image message or None, offset, new source names)`` through the data section.

        Reads chunk by chunk from the start; a file cut short ends at its
        first incomplete or damaged record, a damaged record of a complete
        file raises :class:`SessionFormatError`. With `skip_damaged` a damaged
        chunk gives ``(_DAMAGED, problem, its offset, {})`` instead, and the
        walk goes on with the next record; in a complete file, where the
        framing is broken, with the next chunk or metadata record that the
        summary indexes (:meth:`_sections`).
        """
        topics = dict(self._summary.channels)
        wanted = lambda opcode: opcode in (Opcode.METADATA, Opcode.CHUNK)  # noqa: E731 - indexes are skipped
        with open(self.path, "rb") as file:
            for start, end, expected in self._sections():
                indexed = expected == Opcode.CHUNK
                chunk_read = False
                try:
                    for offset, opcode, body in _read_records(file, start, end, wanted=wanted):
                        if expected is not None and offset == start and opcode != expected:
                            what = "a chunk's" if indexed else "a metadata record's"
                            raise _Damaged(f"its record has opcode {opcode:#04x}, not {what}")
                        if opcode == Opcode.DATA_END or opcode == Opcode.FOOTER:
                            break
                        if opcode not in (Opcode.METADATA, Opcode.CHUNK):
                            continue
                        kind = "chunk" if opcode == Opcode.CHUNK else "metadata record"
                        try:
                            record = _parse(opcode, body)
                            records = _chunk_records(record) if opcode == Opcode.CHUNK else []
                        except _Damaged as damage:
                            problem = f"the {kind} at byte {offset}: {damage}"
                            if skip_damaged:
                                if opcode == Opcode.CHUNK:
                                    yield _DAMAGED, problem, offset, {}
                                continue  # a damaged record whose framing holds: on with the next one
                            if self.complete:
                                raise self._damaged_error(problem) from None
                            return  # the end of a file cut short
                        if opcode == Opcode.METADATA:
                            if record.name == SOURCES_METADATA:
                                yield None, None, offset, _source_names(record.metadata)
                            continue
                        chunk_read = True
                        for record in records:
                            if isinstance(record, mcap_records.Channel):
                                topics[record.id] = record.topic
                            elif isinstance(record, mcap_records.Message):
                                topic = topics.get(record.channel_id)
                                if topic in (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC):
                                    yield topic, record, offset, {}
                except _Damaged as damage:  # the record framing is broken
                    if not self.complete:
                        return  # the end of a file cut short
                    problem = f"the {'chunk' if indexed else 'record'} at byte {start}: {damage}"
                    if not skip_damaged:
                        raise self._damaged_error(problem) from None
                    if indexed and not chunk_read:
                        yield _DAMAGED, problem, start, {}
                    # else the damage lies outside a chunk (its message indexes, metadata): no frame is lost

    def _damaged_error(self, problem: str) -> SessionFormatError:
        return SessionFormatError(
            f"{self.path} is damaged: {problem}; `workbench recover {self.path} -o FIXED.mcap` "
            "rewrites every other frame into a complete file"
        )

    def _sections(self) -> list[tuple[int, int, int | None]]:
        """The spans of the data section, walked one by one: ``(start, end, opcode indexed at start or None)``.

        A complete file is cut where its summary indexes a chunk or a
        metadata record, so that a record whose framing is broken costs only
        its own span; a file cut short is one span, to its end.
        """
        if not self.complete or self._summary.summary_start is None:
            return [(len(_MAGIC), self._size, None)]
        end = self._summary.summary_start
        starts = {c.chunk_start_offset: Opcode.CHUNK for c in self._summary.chunk_indexes}
        starts.update({offset: Opcode.METADATA for offset in self._summary.metadata_offsets if offset not in starts})
        bounds = [len(_MAGIC), *sorted(o for o in starts if len(_MAGIC) < o < end), end]
        return [(a, b, starts.get(a) if i else None) for i, (a, b) in enumerate(itertools.pairwise(bounds))]

    def close(self) -> None:
        """Nothing stays open between calls; kept for the context manager."""

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(self, *exc_info) -> bool:
        self.close()
        return False


def _source_names(metadata: dict[str, str]) -> dict[int, str]:
    out = {}
    for key, value in metadata.items():
        try:
            out[int(key)] = value
        except ValueError:
            continue  # not a frame index: ignored
    return out


def _read_summary(file, size: int) -> _Summary | None:
    """The summary section of a complete file; None if the footer or summary is missing or damaged."""
    if size < 2 * len(_MAGIC) + _FOOTER_LENGTH:
        return None
    file.seek(size - len(_MAGIC))
    if file.read(len(_MAGIC)) != _MAGIC:
        return None
    footer_offset = size - len(_MAGIC) - _FOOTER_LENGTH
    file.seek(footer_offset)
    raw = file.read(_FOOTER_LENGTH)
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", raw)
    if opcode != Opcode.FOOTER or length != _FOOTER_LENGTH - 9 or not (len(_MAGIC) <= summary_start <= footer_offset):
        return None
    if summary_start == 0:
        return None  # no summary: the file is not one the writer finished
    file.seek(summary_start)
    covered = file.read(footer_offset + _FOOTER_LENGTH - 4 - summary_start)  # summary and footer up to its CRC
    if crc != 0 and zlib.crc32(covered) != crc:
        return None
    summary = _Summary(summary_start=summary_start)
    try:
        for _, opcode, body in _read_records(file, summary_start, footer_offset):
            record = _parse(opcode, body)
            if isinstance(record, mcap_records.Channel):
                summary.channels[record.id] = record.topic
            elif isinstance(record, mcap_records.ChunkIndex):
                summary.chunk_indexes.append(record)
            elif isinstance(record, (mcap_records.MetadataIndex, mcap_records.AttachmentIndex)):
                if isinstance(record, mcap_records.MetadataIndex):
                    summary.metadata_offsets.append(record.offset)
                _read_indexed(file, record, summary, size)
    except _Damaged:
        return None
    return summary


def _read_indexed(file, index, summary: _Summary, size: int) -> None:
    """Read the metadata or attachment record an index points to into `summary`."""
    for offset, opcode, body in _read_records(file, index.offset, min(size, index.offset + index.length)):
        if isinstance(index, mcap_records.MetadataIndex) and opcode == Opcode.METADATA:
            summary.metadata.append(_parse(opcode, body))
        elif opcode == Opcode.ATTACHMENT:
            if _attachment_intact(body):
                summary.attachments.append(_parse(opcode, body))
            else:
                summary.damaged_attachments += 1
        return


def _read_head(file, size: int) -> _Summary:
    """For a file cut short: its attachments and metadata, and the channels of its first chunk.

    Only the bodies of those records and of the first chunk are read; the
    other chunks are skipped by their lengths.
    """
    head = _Summary()
    first_chunk = [True]
    def wanted(opcode: int) -> bool:
        return opcode in (Opcode.METADATA, Opcode.ATTACHMENT) or (opcode == Opcode.CHUNK and first_chunk[0])

    try:
        for _, opcode, body in _read_records(file, len(_MAGIC), size, wanted=wanted):
            if opcode == Opcode.METADATA:
                head.metadata.append(_parse(opcode, body))
            elif opcode == Opcode.ATTACHMENT:
                if _attachment_intact(body):
                    head.attachments.append(_parse(opcode, body))
                else:
                    head.damaged_attachments += 1
            elif opcode == Opcode.CHUNK and body is not None:
                first_chunk[0] = False
                for record in _chunk_records(_parse(opcode, body)):
                    if isinstance(record, mcap_records.Channel):
                        head.channels[record.id] = record.topic
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                break
    except _Damaged:
        pass  # the end of the file
    return head


# --------------------------------------------------------------------------
# Recovery
# --------------------------------------------------------------------------


def recover(source: str | os.PathLike, destination: str | os.PathLike, *, overwrite: bool = False) -> RecoveryReport:
    """Rewrite every complete frame of a session (e.g. a ``.partial`` file cut short) as a complete session.

    The images are copied as they are stored (no re-encoding); the session
    info (with the recovered ``frame_count``), its identity
    (:attr:`SessionReader.session_id`, also where the source has it only as
    a content fingerprint), calibration and source names are kept. Damaged
    chunks (a failed CRC, content that does not parse) are gone around:
    every other frame is kept, and the report names the frames lost. The
    destination is written atomically: nothing is left of it if recovery
    fails.

    Parameters
    ----------
    source : path-like
        The session to recover; it is only read.
    destination : path-like
        The complete session to write.
    overwrite : bool
        Replace an existing `destination`.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    NotASessionError
        `source` is not a session.
    SessionFormatError
        `source` has no session metadata (its image size and rate are unknown).
    NothingToRecoverError
        `source` holds no complete, undamaged frame; nothing is written.
    SessionExistsError
        `destination` exists and `overwrite` is False.
    workbench.errors.UsageError
        `destination` does not end in ``.mcap``.
    workbench._files.OutputIsInputError
        `destination` is `source` itself (even with `overwrite`), or lies
        inside an annotation store.
    SessionWriteError
        `destination` cannot be written.
    """
    source, destination = Path(source), Path(destination)
    if not destination.parent.is_dir():
        raise SessionWriteError(f"cannot write {destination}: the folder {destination.parent} does not exist")
    check_output(destination, overwrite=True, suffixes=(".mcap",), inputs=(source,))  # not the source itself
    if destination.exists() and not overwrite:
        raise SessionExistsError(destination)
    reader = SessionReader(source)
    if reader.info is None:
        raise SessionFormatError(f"{source} has no session metadata; its image size and frame rate are unknown")
    skipped: list[_Skipped] = []
    frames = reader._frames(start=0, stop=None, decode=False, skipped=skipped)
    try:
        return _recover_frames(reader, frames, skipped, destination, overwrite)
    finally:
        frames.close()


def _recover_frames(reader: SessionReader, frames, skipped: list, destination: Path, overwrite: bool) -> RecoveryReport:
    """:func:`recover` once the checks are done: `frames` walks the source around its damaged chunks."""
    first_frame = next(frames, None)
    if first_frame is None:
        raise NothingToRecoverError(_nothing_to_recover(reader, skipped, destination))
    info = replace(reader.info, session_id=reader.session_id)
    # A temporary name of its own: the source may be the very `<destination>.partial`.
    descriptor, temporary = tempfile.mkstemp(
        dir=destination.parent, prefix=f".{destination.name}.", suffix=f".recovering{PARTIAL_SUFFIX}"
    )
    os.close(descriptor)
    os.unlink(temporary)
    writer = SessionWriter(
        destination, info=info, calibration=reader.calibration, calibration_rms_px=reader.calibration_rms_px,
        overwrite=overwrite, partial_path=temporary,
    )
    first = last = None
    indices = []
    try:
        for frame in itertools.chain([first_frame], frames):
            writer.write_frame(
                frame.index, frame.left, frame.right,
                left_time_ns=frame.left_time_ns, right_time_ns=frame.right_time_ns, source_name=frame.source_name,
            )
            first = frame.left_time_ns if first is None else first
            last = frame.left_time_ns
            indices.append(frame.index)
    except BaseException:
        writer._discard()
        raise
    writer.close()
    final = reader.complete and any(m.name == SESSION_METADATA for m in reader._summary.metadata)
    return RecoveryReport(
        frames=writer.frame_count, first_time_ns=first, last_time_ns=last,
        complete_source=reader.complete, destination=destination, damaged_chunks=len(skipped),
        lost_frames=_lost_frames(skipped, indices, reader.info.frame_count if final else None),
    )


def _lost_frames(skipped: list, indices: list[int], frame_count: int | None) -> tuple[int, ...]:
    """The frame indices missing around each damaged chunk, given the indices recovered (increasing).

    Sessions the workbench writes number their frames 0, 1, 2...: the frames
    lost are those between the last frame recovered before a damaged chunk
    (or -1) and the first one after it; after the last frame recovered, as
    many as the source's final `frame_count` (None: unknown) says are missing.
    """
    lost: list[int] = []
    for after in sorted({-1 if s.after_index is None else s.after_index for s in skipped}):
        following = bisect.bisect_right(indices, after)
        if following < len(indices):
            lost.extend(range(after + 1, indices[following]))
        elif frame_count is not None:
            lost.extend(range(after + 1, after + 1 + max(frame_count - len(indices) - len(lost), 0)))
    return tuple(lost)


def _nothing_to_recover(reader: SessionReader, skipped: list, destination: Path) -> str:
    why = []
    if skipped:
        why.append(f"{len(skipped)} damaged chunk{'s' if len(skipped) != 1 else ''} skipped")
    if not reader.complete:
        why.append(f"it ends after {reader._size} bytes, before a whole chunk of frames")
    elif not skipped:
        why.append("the session has no frames")
    return (
        f"no complete frame can be recovered from {reader.path} ({'; '.join(why)}); expected a session with at "
        f"least one whole, undamaged chunk of frames; nothing was written to {destination}"
    )

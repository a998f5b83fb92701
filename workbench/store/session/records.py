"""The session format's values, names and errors: what a session holds, and what can go wrong.

:class:`SessionInfo` (the ``session`` metadata), :class:`EncodedImage` and
:class:`ImageFormat` (the stored images), :class:`StereoFrame` (one pair as
read), :class:`FrameTime` (a pair's capture times, read without its images),
:class:`RecoveryReport`, the topic, metadata and attachment names of
``docs/format.md``, and the errors of reading and writing sessions.
"""

from __future__ import annotations

import enum
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from freepath.errors import InvalidInputError, InvalidParameterError

from workbench import __version__
from workbench.errors import WorkbenchError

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


class FrameTime(NamedTuple):
    """The capture times of one stereo pair, ns since the Unix epoch (:meth:`SessionReader.frame_times`)."""

    left_time_ns: int
    right_time_ns: int


class NoCalibrationError(WorkbenchError):
    """The session has no calibration and none was given."""

    exit_code = 3


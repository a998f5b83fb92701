"""Writing sessions: :class:`SessionWriter`, chunk by chunk to ``<path>.partial``, renamed when closed.

The writer closes a chunk at least every second of capture time and flushes
it to disk, so a crash loses at most about the last second (``docs/format.md``,
"Chunks, the loss bound, and recovery").
"""

from __future__ import annotations

import errno
import io
import math
import os
import tempfile
import uuid
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.stereo import StereoCalibration

from workbench import __version__
from workbench.store.calibration_file import calibration_to_yaml
from workbench.store.session.records import (
    _EXTENSIONS, _MAX_SEQUENCE, _MAX_TIME_NS, CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, LEFT_CALIBRATION_TOPIC,
    LEFT_IMAGE_TOPIC, PARTIAL_SUFFIX, RIGHT_CALIBRATION_TOPIC, RIGHT_IMAGE_TOPIC, SESSION_METADATA,
    SESSION_START_METADATA, SOURCES_METADATA, EncodedImage, ImageFormat, SessionExistsError, SessionInfo,
    SessionWriteError, _is_count,
)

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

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
* attachment ``calibration.yml`` (:mod:`workbench.store.calibration_file`).

The writer closes a chunk at least every second of capture time and flushes
it to disk, so a crash loses at most about the last second: it writes to
``<path>.partial`` and renames to ``<path>`` when closed; :class:`SessionReader`
reads a file cut short and :func:`recover` rewrites it as a complete one
(also around a damaged chunk, keeping the session's identity). A complete
file is read through its chunk index: a read touches only the chunks of the
frames asked for (:meth:`SessionReader.frames`, :meth:`SessionReader.frame_times`).

The package: :mod:`~workbench.store.session.records` (the values, names and
errors), :mod:`~workbench.store.session.writer`,
:mod:`~workbench.store.session.reader` and
:mod:`~workbench.store.session.recover`; every public name is exported here.
"""

from workbench.store.session.reader import SessionReader, session_calibration
from workbench.store.session.records import (
    CALIBRATION_ATTACHMENT,
    CALIBRATION_MEDIA_TYPE,
    FORMAT_VERSION,
    LEFT_CALIBRATION_TOPIC,
    LEFT_IMAGE_TOPIC,
    PARTIAL_SUFFIX,
    RIGHT_CALIBRATION_TOPIC,
    RIGHT_IMAGE_TOPIC,
    SESSION_METADATA,
    SESSION_START_METADATA,
    SOFTWARE_VERSION,
    SOURCES_METADATA,
    EncodedImage,
    FrameTime,
    ImageFormat,
    NoCalibrationError,
    NotASessionError,
    NothingToRecoverError,
    RecoveryReport,
    SessionError,
    SessionExistsError,
    SessionFormatError,
    SessionInfo,
    SessionWriteError,
    StereoFrame,
    duration_s,
    format_duration,
    software_name,
)
from workbench.store.session.recover import recover
from workbench.store.session.writer import SessionWriter, prepare_output

__all__ = [
    "CALIBRATION_ATTACHMENT",
    "CALIBRATION_MEDIA_TYPE",
    "FORMAT_VERSION",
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
    "FrameTime",
    "ImageFormat",
    "NoCalibrationError",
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
    "prepare_output",
    "recover",
    "session_calibration",
    "software_name",
]

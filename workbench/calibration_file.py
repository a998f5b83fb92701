"""The stereo calibration as an OpenCV YAML file, on disk and as text.

The file is written and read with ``cv2.FileStorage``, so OpenCV programs in
any language read it as well. Its keys:

========================  ==========================================================
key                       content
========================  ==========================================================
``K1``, ``K2``            (3, 3) camera matrices of the left and right camera, px
``D1``, ``D2``            (1, n) distortion coefficients in OpenCV's order, n in {0, 4, 5, 8, 12, 14}
``R``, ``T``              (3, 3) rotation and (3, 1) translation, left to right camera, metres
``R1``, ``R2``            (3, 3) rectifying rotations
``P1``, ``P2``            (3, 4) projections of the rectified cameras, px
``Q``                     (4, 4) disparity-to-depth matrix
``image_width``           columns of the calibrated images (int, px)
``image_height``          rows of the calibrated images (int, px)
``rms``                   RMS reprojection error of the calibration, px (optional)
========================  ==========================================================

``R1, R2, P1, P2, Q`` are written always; when a file has none of them they
are computed from the rest (``cv2.stereoRectify``, see
:class:`freepath.stereo.StereoCalibration`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from freepath.errors import FreepathError, InvalidInputError
from freepath.stereo import StereoCalibration

from ._files import write_atomic
from .errors import WorkbenchError

__all__ = [
    "CalibrationFile",
    "CalibrationFileError",
    "CalibrationFileExistsError",
    "calibration_from_projections",
    "calibration_from_yaml",
    "calibration_to_yaml",
    "read_calibration",
    "write_calibration",
]

MATRIX_KEYS = ("K1", "D1", "K2", "D2", "R", "T")
RECTIFICATION_KEYS = ("R1", "R2", "P1", "P2", "Q")
_EXPECTED = (
    "an OpenCV YAML stereo calibration with the matrices K1, D1, K2, D2, R, T (and R1, R2, P1, P2, Q), "
    "image_width, image_height and optionally rms"
)


class CalibrationFileError(WorkbenchError):
    """A calibration file (or text) that is not a readable stereo calibration.

    The message names the file and the missing or bad key.
    """

    exit_code = 3

    def __init__(self, source: str | os.PathLike, problem: str | None = None) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}" if problem is not None else self.source)


class CalibrationFileExistsError(CalibrationFileError):
    """The calibration file to write exists and overwriting was not asked for."""

    exit_code = 4

    def __init__(self, path: str | os.PathLike) -> None:
        super().__init__(path, "exists; pass --overwrite to replace it")


class CalibrationMismatchError(WorkbenchError):
    """A calibration is for another image size than the images it is used with."""

    exit_code = 3


@dataclass(frozen=True)
class CalibrationFile:
    """A stereo calibration read from a file.

    Parameters
    ----------
    calibration : StereoCalibration
        The rig, with the file's rectification.
    rms_px : float or None
        RMS reprojection error of the calibration, pixels; None when the file
        does not state it.
    """

    calibration: StereoCalibration
    rms_px: float | None


def calibration_to_yaml(calibration: StereoCalibration, *, rms_px: float | None = None) -> str:
    """The calibration as OpenCV YAML text.

    Parameters
    ----------
    calibration : StereoCalibration
        The rig to write.
    rms_px : float, optional
        RMS reprojection error in pixels, written as ``rms`` when given.

    Returns
    -------
    str
        The text of an OpenCV ``FileStorage`` YAML file.
    """
    if not isinstance(calibration, StereoCalibration):
        raise TypeError(f"calibration: expected a StereoCalibration, got {type(calibration).__name__}")
    storage = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    storage.writeComment("workbench stereo calibration: K, P in px, T in metres, image size in px")
    rows, cols = calibration.image_shape
    for key in MATRIX_KEYS + RECTIFICATION_KEYS:
        storage.write(key, _as_file_matrix(key, getattr(calibration, key)))
    storage.write("image_width", int(cols))
    storage.write("image_height", int(rows))
    if rms_px is not None:
        storage.write("rms", float(rms_px))
    return storage.releaseAndGetString()


def _as_file_matrix(key: str, value: np.ndarray) -> np.ndarray:
    """Vectors as OpenCV stores them: D as a (1, n) row, T as a (3, 1) column."""
    array = np.asarray(value, dtype=np.float64)
    if key in ("D1", "D2"):
        return array.reshape(1, -1)
    if key == "T":
        return array.reshape(3, 1)
    return array


def calibration_from_yaml(text: str, *, source: str = "<text>") -> CalibrationFile:
    """Parse OpenCV YAML (or XML) text written by :func:`calibration_to_yaml` or OpenCV.

    Parameters
    ----------
    text : str
        The file's content.
    source : str
        Name of the file or attachment, for error messages.

    Returns
    -------
    CalibrationFile

    Raises
    ------
    CalibrationFileError
        The text is not OpenCV FileStorage, a key is missing or its value is
        not a valid matrix or size.
    """
    storage = _open_storage(text, source)
    try:
        matrices = {key: _read_matrix(storage, key, source) for key in MATRIX_KEYS}
        present = [key for key in RECTIFICATION_KEYS if not storage.getNode(key).empty()]
        if present and len(present) != len(RECTIFICATION_KEYS):
            missing = [key for key in RECTIFICATION_KEYS if key not in present]
            problem = f"missing key {missing[0]!r} (R1, R2, P1, P2, Q go together): expected {_EXPECTED}"
            raise CalibrationFileError(source, problem)
        for key in present:
            matrices[key] = _read_matrix(storage, key, source)
        shape = (_read_size(storage, "image_height", source), _read_size(storage, "image_width", source))
        rms_px = _read_rms(storage, source)
    finally:
        storage.release()
    try:
        calibration = StereoCalibration(image_shape=shape, **matrices)
    except FreepathError as error:
        key = getattr(error, "argument", None) or getattr(error, "name", "calibration")
        raise CalibrationFileError(source, f"bad key {key!r}: {error}") from None
    return CalibrationFile(calibration=calibration, rms_px=rms_px)


def _open_storage(text: str, source: str) -> cv2.FileStorage:
    if not isinstance(text, str) or not text.strip():
        raise CalibrationFileError(source, f"is empty: expected {_EXPECTED}")
    try:
        storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError):  # OpenCV's parser raises SystemError from Python for malformed text
        storage = None
    if storage is None or not storage.isOpened() or not storage.root().isMap():
        raise CalibrationFileError(source, f"is not an OpenCV YAML/XML file: expected {_EXPECTED}")
    return storage


def _node(storage: cv2.FileStorage, key: str, source: str) -> cv2.FileNode:
    node = storage.getNode(key)
    if node.empty() or node.isNone():
        raise CalibrationFileError(source, f"missing key {key!r}: expected {_EXPECTED}")
    return node


def _read_matrix(storage: cv2.FileStorage, key: str, source: str) -> np.ndarray:
    node = _node(storage, key, source)
    try:
        matrix = node.mat() if node.isMap() else None
    except cv2.error:
        matrix = None
    if matrix is None and node.isMap() and node.getNode("rows").real() * node.getNode("cols").real() == 0:
        return np.zeros((1, 0))  # an empty distortion vector: OpenCV reads an empty matrix as None
    if matrix is None:
        raise CalibrationFileError(source, f"bad key {key!r}: expected an !!opencv-matrix with rows, cols, dt and data")
    return np.asarray(matrix, dtype=np.float64)


def _read_size(storage: cv2.FileStorage, key: str, source: str) -> int:
    node = _node(storage, key, source)
    value = node.real() if (node.isInt() or node.isReal()) else None
    if value is None or value != int(value) or value < 1:
        raise CalibrationFileError(source, f"bad key {key!r}: expected a positive integer number of pixels")
    return int(value)


def _read_rms(storage: cv2.FileStorage, source: str) -> float | None:
    node = storage.getNode("rms")
    if node.empty() or node.isNone():
        return None
    if not (node.isInt() or node.isReal()) or not np.isfinite(node.real()) or node.real() < 0:
        raise CalibrationFileError(source, "bad key 'rms': expected a non-negative number of pixels")
    return float(node.real())


def write_calibration(
    path: str | os.PathLike,
    calibration: StereoCalibration,
    *,
    rms_px: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the calibration to an OpenCV YAML file, atomically.

    The text goes to a temporary file in the same folder, which is then renamed
    over `path`, so a crash never leaves a half-written calibration.

    Parameters
    ----------
    path : path-like
        The file to write, conventionally ``*.yml``.
    calibration : StereoCalibration
        The rig.
    rms_px : float, optional
        RMS reprojection error in pixels, written as ``rms``.
    overwrite : bool
        Replace an existing file; otherwise an existing file is refused.

    Returns
    -------
    Path
        The path written.

    Raises
    ------
    CalibrationFileExistsError
        `path` exists and `overwrite` is False.
    OSError
        The folder cannot be written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise CalibrationFileExistsError(path)
    text = calibration_to_yaml(calibration, rms_px=rms_px)
    write_atomic(path, text.encode("utf-8"))
    return path


def read_calibration(path: str | os.PathLike) -> CalibrationFile:
    """Read a stereo calibration from an OpenCV YAML or XML file.

    Raises
    ------
    FileNotFoundError
        `path` does not exist.
    CalibrationFileError
        The file is not a stereo calibration (message names the key).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise CalibrationFileError(path, f"is not a text file: expected {_EXPECTED}") from None
    return calibration_from_yaml(text, source=str(path))


def calibration_from_projections(
    P2: np.ndarray,
    P3: np.ndarray,
    *,
    image_shape: tuple[int, int],
) -> StereoCalibration:
    """The calibration of an already rectified pair from its two projection matrices.

    For data sets such as KITTI, whose images are rectified and whose
    calibration gives the left and right projection matrices (KITTI's ``P2``
    and ``P3`` for the colour cameras). The rig has no distortion and no
    rotation between the cameras; the baseline is
    ``(P2[0, 3] - P3[0, 3]) / fx``. Offsets of both projections along y and z
    (KITTI's cameras relative to its reference camera 0) are dropped: only the
    pair's own geometry matters for disparity.

    Parameters
    ----------
    P2, P3 : (3, 4) float ndarray
        Projections of the left and right rectified cameras, pixels.
    image_shape : (int, int)
        ``(rows, cols)`` of the images.

    Returns
    -------
    StereoCalibration
        K1 = P2[:, :3], K2 = P3[:, :3], D1 = D2 = 0 (5 coefficients),
        R = R1 = R2 = I, T = (-baseline, 0, 0), the rectified projections
        ``[K1 | 0]`` and ``[K2 | (-fx * baseline, 0, 0)]`` and the matching Q.

    Raises
    ------
    InvalidInputError
        A matrix is not (3, 4) and finite, the two do not share a focal length
        and row centre (so are not a rectified pair), or the baseline is not
        positive (left and right swapped).
    """
    left = _projection("P2", P2)
    right = _projection("P3", P3)
    fx, fy, cy = left[0, 0], left[1, 1], left[1, 2]
    if not (fx > 0 and fy > 0):
        raise InvalidInputError("P2", "a projection with positive focal lengths", f"{left.tolist()}")
    if not np.allclose([right[0, 0], right[1, 1], right[1, 2]], [fx, fy, cy], rtol=1e-6, atol=1e-9):
        raise InvalidInputError("P3", "the same fx, fy and cy as P2 (a rectified pair)", f"{right.tolist()}")
    baseline_m = float((left[0, 3] - right[0, 3]) / fx)
    if not baseline_m > 0:
        expected = "the left and right projection, baseline (P2[0,3] - P3[0,3]) / fx > 0"
        raise InvalidInputError("P2, P3", expected, f"{baseline_m!r} m")
    k1, k2 = left[:, :3].copy(), right[:, :3].copy()
    p1 = np.hstack([k1, np.zeros((3, 1))])
    p2 = np.hstack([k2, [[-fx * baseline_m], [0.0], [0.0]]])
    cx1, cx2 = k1[0, 2], k2[0, 2]
    # OpenCV's Q with Tx = P2[0, 3] / fx = -baseline: (x, y, d) -> (X, Y, Z, W)
    q = np.array(
        [
            [1.0, 0.0, 0.0, -cx1],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, fx],
            [0.0, 0.0, 1.0 / baseline_m, (cx2 - cx1) / baseline_m],
        ]
    )
    return StereoCalibration(
        K1=k1, D1=np.zeros(5), K2=k2, D2=np.zeros(5), R=np.eye(3), T=np.array([-baseline_m, 0.0, 0.0]),
        image_shape=image_shape, R1=np.eye(3), R2=np.eye(3), P1=p1, P2=p2, Q=q,
    )


def _projection(name: str, value: object) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(name, "a finite (3, 4) projection matrix", type(value).__name__) from None
    if array.shape != (3, 4) or not np.all(np.isfinite(array)):
        raise InvalidInputError(name, "a finite (3, 4) projection matrix", f"an array of shape {array.shape}")
    return array

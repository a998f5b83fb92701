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

Every calibration that is read (a file, a session's attachment) or written is
checked by :func:`check_calibration`: finite matrices, positive focal
lengths, proper rotations, a non-zero baseline, distortion coefficients
within :data:`MAX_DISTORTION`, and a rectification that OpenCV computes and
that keeps a reasonable part of each image (:data:`MIN_RECTIFIED_SHARE`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from freepath.errors import FreepathError, InvalidInputError
from freepath.stereo import StereoCalibration

from workbench.store.files import write_atomic
from workbench.errors import WorkbenchError

__all__ = [
    "CalibrationFile",
    "CalibrationFileError",
    "CalibrationFileExistsError",
    "calibration_from_projections",
    "calibration_from_yaml",
    "calibration_to_yaml",
    "check_calibration",
    "read_calibration",
    "write_calibration",
]

MATRIX_KEYS = ("K1", "D1", "K2", "D2", "R", "T")
RECTIFICATION_KEYS = ("R1", "R2", "P1", "P2", "Q")
_EXPECTED = (
    "an OpenCV YAML stereo calibration with the matrices K1, D1, K2, D2, R, T (and R1, R2, P1, P2, Q), "
    "image_width, image_height and optionally rms"
)

#: Largest magnitude accepted for a distortion coefficient. OpenCV's models are polynomials (and, in the
#: rational model, a ratio of polynomials) in the normalised image radius r^2, which is at most a few units
#: inside a camera's field of view: fits of real lenses, wide-angle rational-model fits with cancelling
#: numerator and denominator included, stay within a few tens. 1e3 leaves a wide margin; a larger
#: coefficient only comes from a broken file or fit (1e300 overflows the maps, making every mask 0 % free).
#: What stays within the bound is still judged by the rectification it gives (MIN_RECTIFIED_SHARE).
MAX_DISTORTION = 1e3
#: Tolerance of a rotation: max |R^T R - I| and |det R - 1|. Loose enough for matrices written with 6
#: significant digits (errors ~1e-6), tight enough to refuse any shear or scale that matters (~0.006 deg).
ROTATION_TOLERANCE = 1e-4
#: Share of each rectified image that must come from inside its camera's image, and share of the camera's
#: image that the rectified one must span (bounding box). OpenCV's own rectification (alpha = 0) keeps all
#: of the first and nearly all of the second, alpha = 1 still most of both; below a tenth the detectors
#: would see mostly border, or a zoom into a few pixels of the camera's image.
MIN_RECTIFIED_SHARE = 0.1
# The rectification maps are checked on a grid of at most this many points along the longer side
# (exactly the full maps' values at those pixels), so that a large image costs no more than a small one.
_CHECK_GRID = 640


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
        not a valid matrix or size, or the calibration fails
        :func:`check_calibration`.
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
    for key in ("D1", "D2"):  # before cv2.stereoRectify sees them (a file without R1, R2, P1, P2, Q)
        _check_distortion(key, matrices[key], source)
    try:
        calibration = StereoCalibration(image_shape=shape, **matrices)
    except FreepathError as error:
        key = getattr(error, "argument", None) or getattr(error, "name", "calibration")
        raise CalibrationFileError(source, f"bad key {key!r}: {error}") from None
    except cv2.error as error:
        problem = f"the rectification (cv2.stereoRectify) of K1, D1, K2, D2, R, T failed: {_cv_message(error)}"
        raise CalibrationFileError(source, problem) from None
    return CalibrationFile(calibration=check_calibration(calibration, source=source), rms_px=rms_px)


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


# --------------------------------------------------------------------------
# The check every calibration passes where it enters
# --------------------------------------------------------------------------


def check_calibration(calibration: StereoCalibration, *, source: str) -> StereoCalibration:
    """Check that a stereo calibration is one the pipeline can use, before any work; return it unchanged.

    Applied wherever a calibration enters: a file read (:func:`read_calibration`,
    every ``--calibration``), a session's calibration attachment
    (:func:`calibration_from_yaml`), :func:`write_calibration`, and by the
    commands that put a calibration into a session (``record``, ``import``).

    Parameters
    ----------
    calibration : StereoCalibration
        The rig, with its rectification (R1, R2, P1, P2, Q).
    source : str
        Where it came from (a file, a session's attachment), for messages.

    Returns
    -------
    StereoCalibration
        `calibration` itself.

    Raises
    ------
    CalibrationFileError
        Naming the field, what was expected and the value received (exit 3):
        a matrix that is not finite; a camera matrix K1, K2 or the camera part
        of P1, P2 without positive focal lengths; a distortion coefficient
        beyond ``±MAX_DISTORTION``; R, R1 or R2 not a proper rotation within
        :data:`ROTATION_TOLERANCE`; a zero baseline T; a rectification that
        ``cv2.initUndistortRectifyMap`` refuses, or whose maps keep less than
        :data:`MIN_RECTIFIED_SHARE` of an image.
    TypeError
        `calibration` is not a StereoCalibration.

    Notes
    -----
    The maps are computed as :func:`freepath.stereo.rectification_maps`
    computes them (the same K, D, R1/R2, P1/P2), as float maps on a grid of
    at most ``_CHECK_GRID`` points along the longer side: their values are
    exactly those of the full maps at the grid's pixels.
    """
    if not isinstance(calibration, StereoCalibration):
        raise TypeError(f"calibration: expected a StereoCalibration, got {type(calibration).__name__}")
    for key in MATRIX_KEYS + RECTIFICATION_KEYS:
        _check_finite(key, np.asarray(getattr(calibration, key), dtype=np.float64), source)
    for key in ("K1", "K2"):
        _check_camera(key, getattr(calibration, key), source)
    for key in ("D1", "D2"):
        _check_distortion(key, getattr(calibration, key), source)
    for key in ("R", "R1", "R2"):
        _check_rotation(key, getattr(calibration, key), source)
    baseline = float(np.linalg.norm(calibration.T))
    if not (math.isfinite(baseline) and baseline > 0):
        raise CalibrationFileError(
            source, f"bad key 'T': expected a non-zero translation (the baseline), got {_shown(calibration.T)}"
        )
    for key in ("P1", "P2"):
        _check_camera(key, getattr(calibration, key), source)
    _check_rectification(calibration, "left", ("K1", "D1", "R1", "P1"), source)
    _check_rectification(calibration, "right", ("K2", "D2", "R2", "P2"), source)
    return calibration


def _shown(value: np.ndarray) -> str:
    """A matrix on one line, 6 significant digits."""
    text = np.array2string(np.asarray(value, dtype=np.float64), precision=6, separator=", ", max_line_width=10_000)
    return " ".join(text.split())


def _check_finite(key: str, matrix: np.ndarray, source: str) -> None:
    bad = int(np.count_nonzero(~np.isfinite(matrix)))
    if bad:
        raise CalibrationFileError(
            source, f"bad key {key!r}: expected finite values, got {bad} NaN or infinite value(s): {_shown(matrix)}"
        )


def _check_camera(key: str, matrix: np.ndarray, source: str) -> None:
    """K (3, 3) or P (3, 4): positive focal lengths and the last row (0, 0, 1) of a pinhole camera."""
    matrix = np.asarray(matrix, dtype=np.float64)
    fx, fy = matrix[0, 0], matrix[1, 1]
    if not (fx > 0 and fy > 0 and np.allclose(matrix[2, :3], (0.0, 0.0, 1.0), rtol=0.0, atol=1e-9)):
        form = "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]" if matrix.shape[1] == 3 else "[[fx, 0, cx, tx], [0, fy, cy, ty], [0, 0, 1, 0]]"
        raise CalibrationFileError(
            source, f"bad key {key!r}: expected a camera matrix {form} with focal lengths fx, fy > 0 px, "
            f"got fx = {fx:.6g}, fy = {fy:.6g}: {_shown(matrix)}"
        )


def _check_distortion(key: str, coefficients: np.ndarray, source: str) -> None:
    values = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    _check_finite(key, values, source)
    beyond = np.flatnonzero(np.abs(values) > MAX_DISTORTION)
    if beyond.size:
        first = int(beyond[0])
        raise CalibrationFileError(
            source, f"bad key {key!r}: expected distortion coefficients within ±{MAX_DISTORTION:g} (OpenCV's order "
            f"k1, k2, p1, p2, k3, ...), got coefficient {first} = {values[first]:.6g}: {_shown(values)}"
        )


def _check_rotation(key: str, matrix: np.ndarray, source: str) -> None:
    matrix = np.asarray(matrix, dtype=np.float64)
    error = float(np.max(np.abs(matrix.T @ matrix - np.eye(3))))
    det = float(np.linalg.det(matrix))
    if not (error <= ROTATION_TOLERANCE and abs(det - 1.0) <= ROTATION_TOLERANCE):
        raise CalibrationFileError(
            source, f"bad key {key!r}: expected a proper rotation (R^T R = I and det = +1, within "
            f"{ROTATION_TOLERANCE:g}), got det {det:.6g} and max |R^T R - I| = {error:.3g}: {_shown(matrix)}"
        )


def _check_rectification(calibration: StereoCalibration, side: str, keys: tuple[str, ...], source: str) -> None:
    """The rectification maps of one camera: OpenCV computes them, and they keep a reasonable part of its image."""
    camera, distortion, rotation, projection = (np.asarray(getattr(calibration, k), dtype=np.float64) for k in keys)
    rows, cols = calibration.image_shape
    step = max(1, math.ceil(max(rows, cols) / _CHECK_GRID))
    grid = (-(-cols // step), -(-rows // step))  # (width, height)
    scaled = np.diag([1.0 / step, 1.0 / step, 1.0]) @ projection[:, :3]  # grid point (j, i) = pixel (j*step, i*step)
    named = ", ".join(keys)
    try:
        with np.errstate(all="ignore"):
            map_x, map_y = cv2.initUndistortRectifyMap(camera, distortion, rotation, scaled, grid, cv2.CV_32FC1)
    except cv2.error as error:
        raise CalibrationFileError(
            source, f"the rectification of the {side} camera ({named}) cannot be computed: {_cv_message(error)}"
        ) from None
    inside = np.isfinite(map_x) & np.isfinite(map_y)
    inside &= (map_x >= 0) & (map_x <= cols - 1) & (map_y >= 0) & (map_y <= rows - 1)
    kept = float(np.count_nonzero(inside)) / inside.size
    if kept < MIN_RECTIFIED_SHARE:
        raise CalibrationFileError(
            source, f"bad rectification of the {side} camera ({named}): expected at least {MIN_RECTIFIED_SHARE:.0%} "
            f"of the rectified image to come from inside the camera's {cols}x{rows} image, got {kept * 100:.2g}%; "
            f"check {keys[1]} = {_shown(distortion)} and {keys[3]} = {_shown(projection)}"
        )
    xs, ys = map_x[inside], map_y[inside]
    spanned = float((xs.max() - xs.min() + 1.0) * (ys.max() - ys.min() + 1.0)) / (cols * rows)
    if spanned < MIN_RECTIFIED_SHARE:
        raise CalibrationFileError(
            source, f"bad rectification of the {side} camera ({named}): expected the rectified image to span at "
            f"least {MIN_RECTIFIED_SHARE:.0%} of the camera's {cols}x{rows} image, got {spanned * 100:.2g}% (a zoom into a "
            f"few of its pixels); check {keys[1]} = {_shown(distortion)} and {keys[3]} = {_shown(projection)}"
        )


def _cv_message(error: cv2.error) -> str:
    """OpenCV's own reason, without its file and line."""
    text = str(error).strip()
    reason = text.rsplit("error: ", 1)[-1]
    return " ".join(reason.split())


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
    CalibrationFileError
        The calibration fails :func:`check_calibration`.
    OSError
        The folder cannot be written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise CalibrationFileExistsError(path)
    check_calibration(calibration, source=str(path))  # what is written can be read back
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

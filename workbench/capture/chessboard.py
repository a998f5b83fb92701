"""Chessboard detection and stereo calibration with OpenCV: the numeric steps of ``workbench calibrate``.

Private to the workbench: :mod:`workbench.commands.calibrate` gathers the images and
reports; this module finds the corners and fits the cameras.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from workbench.errors import WorkbenchError

# Corner search: adaptive threshold and normalisation cope with uneven light;
# FAST_CHECK gives up quickly on frames without a board (most of a session).
_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
_STEREO_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
_MAX_SUBPIX_HALF_WINDOW_PX = 11  # OpenCV's stereo_calib sample uses 11 for every image


class CalibrationError(WorkbenchError):
    """OpenCV could not fit the cameras to the corners found (degenerate or inconsistent views)."""

    exit_code = 3


@dataclass(frozen=True)
class Board:
    """A chessboard calibration target.

    Parameters
    ----------
    cols, rows : int
        Inner corners along a row and along a column of the board, >= 3 each.
    square : float
        Edge length of one square, > 0, in the unit the translation T is to
        be in (metres by convention).
    """

    cols: int
    rows: int
    square: float

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(cols, rows)`` as OpenCV's ``patternSize``."""
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """Corners on the board plane, in OpenCV's detection order (along rows first).

        Returns
        -------
        (rows * cols, 3) float32 ndarray
            ``(col * square, row * square, 0)``.
        """
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        points = np.zeros((self.cols * self.rows, 3), np.float32)
        points[:, :2] = grid * np.float32(self.square)
        return points


@dataclass(frozen=True, eq=False)
class MonoFit:
    """One camera's calibration.

    Parameters
    ----------
    camera_matrix : (3, 3) float64 ndarray
        ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels.
    distortion : (5,) float64 ndarray
        ``k1, k2, p1, p2, k3``.
    rms_px : float
        RMS reprojection error, pixels.
    """

    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float


@dataclass(frozen=True, eq=False)
class StereoFit:
    """Both cameras and their relative pose from ``cv2.stereoCalibrate``.

    Parameters
    ----------
    K1, D1, K2, D2 : ndarray
        Refined camera matrices (3, 3), pixels, and distortions (5,).
    R : (3, 3) float64 ndarray
        Rotation from the left to the right camera frame.
    T : (3,) float64 ndarray
        Translation from the left to the right camera frame, unit of the board's square.
    rms_px : float
        RMS reprojection error over both cameras, pixels.
    left, right : MonoFit
        The single-camera calibrations the stereo fit started from.
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    rms_px: float
    left: MonoFit
    right: MonoFit


def find_corners(grey: np.ndarray, board: Board, *, subpix_half_window_px: int | None = None) -> np.ndarray | None:
    """The board's inner corners in one image, refined to sub-pixel accuracy.

    Parameters
    ----------
    grey : (H, W) uint8 ndarray
        The image.
    board : Board
        The target to look for.
    subpix_half_window_px : int, optional
        Half side of ``cv2.cornerSubPix``'s search window, pixels. None (the
        default) takes a third of the smallest corner spacing in the image,
        2 ... 11 px; OpenCV's stereo sample uses a fixed 11.

    Returns
    -------
    (rows * cols, 1, 2) float32 ndarray or None
        Corner positions ``(x = column, y = row)`` in pixels, OpenCV's order;
        None when the whole board is not found.
    """
    found, corners = cv2.findChessboardCorners(grey, board.pattern_size, flags=_FIND_FLAGS)
    if not found:
        return None
    half = _subpix_half_window(corners, board) if subpix_half_window_px is None else int(subpix_half_window_px)
    return cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)


def larger_board(grey: np.ndarray, board: Board) -> Board | None:
    """A board one inner corner wider or taller than `board` that `grey` shows, or None.

    ``cv2.findChessboardCorners`` also finds a part of a larger board (8x6
    inner corners on a 9x6 board), so a wrong ``--board`` can calibrate
    without a word; worse, the two images of a pair may then find different
    parts of it, which shifts the baseline by a square. This looks for the
    next larger patterns (corners only, no sub-pixel refinement).

    Parameters
    ----------
    grey : (H, W) uint8 ndarray
        An image in which `board` was found.
    board : Board
        The target as given.

    Returns
    -------
    Board or None
        The first of ``(cols + 1) x rows`` and ``cols x (rows + 1)`` found, with `board`'s square.
    """
    for cols, rows in ((board.cols + 1, board.rows), (board.cols, board.rows + 1)):
        found, _ = cv2.findChessboardCorners(grey, (cols, rows), flags=_FIND_FLAGS)
        if found:
            return Board(cols, rows, board.square)
    return None


def _subpix_half_window(corners: np.ndarray, board: Board) -> int:
    """Half side of cornerSubPix's window: a third of the smallest corner spacing, 2 ... 11 px.

    The refinement assumes straight edges through the corner within the
    window; where the window nears the next corners (small or foreshortened
    squares) the corner is pulled off. On OpenCV's 640x480 sample (spacing
    25-33 px) a third of the spacing (8-11 px windows) halves the RMS
    reprojection error against the sample's fixed 11 px half side
    (0.196 px against 0.445 px, stereo).
    """
    grid = corners.reshape(board.rows, board.cols, 2)
    spacing_px = min(
        float(np.linalg.norm(np.diff(grid, axis=0), axis=2).min()),
        float(np.linalg.norm(np.diff(grid, axis=1), axis=2).min()),
    )
    return int(np.clip(round(spacing_px / 3), 2, _MAX_SUBPIX_HALF_WINDOW_PX))


def same_order(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """`right`'s corners in the order of `left`'s.

    OpenCV may list a non-square board's corners from either end; in a
    stereo pair both views see the board alike, so the first-to-last corner
    direction must agree, else the right list is reversed.
    """
    left_span = left[-1, 0] - left[0, 0]
    right_span = right[-1, 0] - right[0, 0]
    return right[::-1].copy() if float(np.dot(left_span, right_span)) < 0 else right


def calibrate_mono(
    image_points: Sequence[np.ndarray], *, board: Board, image_shape: tuple[int, int], fix_aspect_ratio: bool
) -> MonoFit:
    """One camera's intrinsics by ``cv2.calibrateCamera``.

    Parameters
    ----------
    image_points : sequence of (N, 1, 2) float32 ndarray
        Corners of each view, pixels.
    board : Board
    image_shape : (int, int)
        ``(rows, cols)`` of the images.
    fix_aspect_ratio : bool
        Fit one focal length (``fx = fy``, square pixels).

    Raises
    ------
    CalibrationError
        OpenCV fails or gives non-finite values.
    """
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0
    objects = [board.object_points()] * len(image_points)
    rows, cols = image_shape
    # With FIX_ASPECT_RATIO OpenCV keeps fx / fy of the given matrix: the identity's 1.
    rms, matrix, distortion, _, _ = _opencv(
        "calibrateCamera", cv2.calibrateCamera, objects, list(image_points), (cols, rows), np.eye(3), None, flags=flags
    )
    return MonoFit(camera_matrix=matrix, distortion=distortion.reshape(-1), rms_px=float(rms))


def calibrate_stereo(
    left_points: Sequence[np.ndarray],
    right_points: Sequence[np.ndarray],
    *,
    board: Board,
    image_shape: tuple[int, int],
    fix_aspect_ratio: bool,
) -> StereoFit:
    """Both cameras and their pose: mono calibrations, then a joint ``cv2.stereoCalibrate``.

    The stereo fit starts from the mono intrinsics and refines everything
    together (``CALIB_USE_INTRINSIC_GUESS``, plus ``CALIB_FIX_ASPECT_RATIO``
    when asked). On OpenCV's 13-pair sample this gives RMS 0.196 px,
    T = (-3.326, 0.038, 0.002) squares, a rotation of 0.009 rad (0.197 px
    with the mono intrinsics fixed; 0.258 px and a 0.03 rad rotation when
    both cameras are forced to one focal length, ``CALIB_SAME_FOCAL_LENGTH``).

    Parameters
    ----------
    left_points, right_points : sequence of (N, 1, 2) float32 ndarray
        Corners of each pair, pixels, in the same order in both images.
    board : Board
    image_shape : (int, int)
        ``(rows, cols)`` of the images.
    fix_aspect_ratio : bool
        One focal length per camera (``fx = fy``).

    Raises
    ------
    CalibrationError
        OpenCV fails or gives non-finite values.
    """
    left = calibrate_mono(left_points, board=board, image_shape=image_shape, fix_aspect_ratio=fix_aspect_ratio)
    right = calibrate_mono(right_points, board=board, image_shape=image_shape, fix_aspect_ratio=fix_aspect_ratio)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0)
    rows, cols = image_shape
    rms, k1, d1, k2, d2, rotation, translation, *_ = _opencv(
        "stereoCalibrate", cv2.stereoCalibrate,
        [board.object_points()] * len(left_points), list(left_points), list(right_points),
        left.camera_matrix.copy(), left.distortion.copy(), right.camera_matrix.copy(), right.distortion.copy(),
        (cols, rows), flags=flags, criteria=_STEREO_CRITERIA,
    )
    return StereoFit(
        K1=k1, D1=d1.reshape(-1), K2=k2, D2=d2.reshape(-1), R=rotation, T=translation.reshape(3),
        rms_px=float(rms), left=left, right=right,
    )


def _opencv(name: str, function, *args, **kwargs) -> tuple:
    """Call an OpenCV calibration function; its failures and non-finite results as CalibrationError."""
    try:
        result = function(*args, **kwargs)
    except cv2.error as error:
        detail = str(error).strip().splitlines()[-1] if str(error).strip() else "no detail"
        raise CalibrationError(f"cv2.{name} failed on the corners found ({detail}); use views of the board "
                               "from more varied angles and distances") from None
    # The rms and the matrices; the per-view rotation and translation lists are not checked.
    values = [value for value in result if isinstance(value, (float, np.ndarray))]
    if not all(np.all(np.isfinite(value)) for value in values):
        raise CalibrationError(f"cv2.{name} gave non-finite values; use views of the board from more varied angles")
    return result

"""``workbench calibrate``: a stereo calibration file from views of a chessboard.

INPUT is a folder of left/right image pairs, paired by the number in their
names (``left01.jpg`` with ``right01.jpg``), or a session ``.mcap`` recorded
while the board was moved in front of the rig. In each pair the board's inner
corners are found in both images (pairs where one image lacks the board are
skipped, with a message naming them, and counted: a warning says when over a
quarter are, or when the images show a larger board than ``--board``, which
also calibrates, on part of the board), each camera is calibrated on its own,
then both are refined together by ``cv2.stereoCalibrate`` and the
rectification follows from :class:`freepath.stereo.StereoCalibration`. The
file is written with :func:`workbench.store.calibration_file.write_calibration`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import typer
from rich.console import Console

from freepath.stereo import StereoCalibration

from workbench.capture.chessboard import Board, StereoFit, calibrate_stereo, find_corners, larger_board, same_order
from workbench.store.files import check_output
from workbench.store.calibration_file import CalibrationFileExistsError, check_calibration, write_calibration
from workbench.errors import UsageError, WorkbenchError
from workbench.store.limits import check_image_bytes
from workbench.store.session import SessionReader

__all__ = [
    "IMAGE_SUFFIXES",
    "MIN_PAIRS",
    "CalibrationInputError",
    "ImageSizeError",
    "NotEnoughPairsError",
    "calibrate",
    "find_image_pairs",
    "parse_board",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
MIN_PAIRS = 3  # fewer leave the stereo fit under-determined; 10-20 varied views are advisable
_RECOMMENDED_PAIRS = 10
#: Above this share of rejected pairs, --board is the likelier cause than the odd view out of frame.
_WARN_REJECTED_SHARE = 0.25
_NAMED_REJECTED = 3  # rejected pairs named in the usage line; every one has its own "skipped" line above
_LARGER_BOARD_CHECKS = 3  # views in which a larger board is looked for: a wrong --board shows in any of them


class CalibrationInputError(WorkbenchError):
    """INPUT is missing, holds no image pairs, or an image cannot be read."""

    exit_code = 4


class ImageSizeError(WorkbenchError):
    """The images of a calibration differ in size."""

    exit_code = 3


class NotEnoughPairsError(WorkbenchError):
    """Too few pairs show the whole board in both images."""

    exit_code = 3


@dataclass(frozen=True)
class _View:
    """One stereo view: grey images and how to name them in messages."""

    name: str
    left_name: str
    right_name: str
    left: np.ndarray
    right: np.ndarray


def calibrate(
    input_path: Path = typer.Argument(
        ..., metavar="INPUT", help="Folder of left/right image pairs, or a session .mcap of the chessboard."
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Calibration file to write, e.g. calib.yml."),
    board: str = typer.Option(..., "--board", help="Inner corners of the chessboard, COLSxROWS, e.g. 9x6."),
    square: float = typer.Option(
        ..., "--square", help="Edge of one square, in the unit T is to have (metres, e.g. 0.025)."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing calibration file."),
    left_glob: str = typer.Option("left*", "--left-glob", help="Left images in a folder (image files only)."),
    right_glob: str = typer.Option("right*", "--right-glob", help="Right images in a folder (image files only)."),
    every: int = typer.Option(1, "--every", min=1, help="Use every N-th pair or session frame (e.g. 15 at 30 fps)."),
    fix_aspect_ratio: bool = typer.Option(
        True, "--fix-aspect-ratio/--no-fix-aspect-ratio", help="One focal length per camera (square pixels)."
    ),
) -> None:
    """Calibrate a stereo rig from views of a chessboard and write an OpenCV YAML calibration file.

    Pairs are matched by the number in their file names (left01.jpg with
    right01.jpg). Pairs where the board is not found in both images are
    skipped with a message; the pairs used and rejected are counted, with a
    warning when over a quarter are rejected or a larger board than --board
    is seen. Prints the RMS reprojection error, the baseline and the focal
    lengths.
    """
    target = Board(*parse_board(board), square=_checked_square(square))
    # INPUT checked first (its pairs found, or the session opened), then the output, before any board is sought
    views = _views(input_path, left_glob=left_glob, right_glob=right_glob, every=every)
    _check_output(output, overwrite=overwrite, inputs=_input_files(input_path, left_glob, right_glob))
    found = _find_boards(views, target)
    used = len(found.left_points)
    if used < MIN_PAIRS:
        raise NotEnoughPairsError(
            f"{input_path}: only {used} of {used + found.skipped} pairs show the whole {target.cols}x{target.rows} "
            f"board in both images; a calibration needs at least {MIN_PAIRS} ({_RECOMMENDED_PAIRS} or more "
            "advisable). Check --board (inner corners, COLSxROWS) and that the board is fully in view of both cameras"
        )
    # Said before the fit, which may fail or take a while: a fit on the wrong board succeeds without a word.
    typer.echo(_usage_line(found, used, target))
    for line in _board_warnings(found, target):
        typer.echo(line, err=True)
    fit = calibrate_stereo(
        found.left_points, found.right_points, board=target, image_shape=found.image_shape,
        fix_aspect_ratio=fix_aspect_ratio,
    )
    calibration = StereoCalibration(
        K1=fit.K1, D1=fit.D1, K2=fit.K2, D2=fit.D2, R=fit.R, T=fit.T, image_shape=found.image_shape
    )
    check_calibration(calibration, source=f"the calibration of {input_path}")  # a fit the pipeline cannot use
    written = write_calibration(output, calibration, rms_px=fit.rms_px, overwrite=overwrite)
    for line in _summary(fit, calibration, target, used=used, skipped=found.skipped):
        typer.echo(line)
    typer.echo(f"wrote {written}")


@dataclass(frozen=True)
class _Found:
    """Corners of the pairs that show the board in both images, and what was left out."""

    left_points: list[np.ndarray]
    right_points: list[np.ndarray]
    image_shape: tuple[int, int] | None
    skipped: int
    rejected: tuple[tuple[str, str], ...] = ()  # (view, images without the board), in input order
    larger: tuple[str, Board] | None = None  # an image showing a larger board than --board, and that board


def _find_boards(views: Iterator[_View], board: Board) -> _Found:
    """The board's corners in every view; a view where an image lacks it is skipped with a message.

    In the first few views with the board, a board one corner larger is looked for too
    (:func:`workbench.capture.chessboard.larger_board`): a --board smaller than the board still finds it.
    """
    left_points, right_points, shape, rejected, larger = [], [], None, [], None
    with Console(stderr=True).status("finding the chessboard...") as status:
        for view in views:
            status.update(f"finding the chessboard: {view.name}")
            shape = _checked_shape(view, shape)
            left, right = find_corners(view.left, board), find_corners(view.right, board)
            if left is None or right is None:
                missing = " and ".join(n for n, c in ((view.left_name, left), (view.right_name, right)) if c is None)
                rejected.append((view.name, missing))
                typer.echo(f"skipped {view.name}: no {board.cols}x{board.rows} board found in {missing}", err=True)
                continue
            if larger is None and len(left_points) < _LARGER_BOARD_CHECKS:
                bigger = larger_board(view.left, board)
                larger = None if bigger is None else (view.left_name, bigger)
            left_points.append(left)
            right_points.append(same_order(left, right))
    return _Found(left_points, right_points, shape, len(rejected), tuple(rejected), larger)


def _usage_line(found: _Found, used: int, board: Board) -> str:
    """``used N of M pairs (K rejected: ...)``, naming the first few rejected pairs and why."""
    total = used + found.skipped
    if not found.rejected:
        return f"used {used} of {total} pairs (0 rejected)"
    pattern = f"{board.cols}x{board.rows}"
    named = "; ".join(f"{view}, no {pattern} board in {missing}" for view, missing in found.rejected[:_NAMED_REJECTED])
    more = len(found.rejected) - _NAMED_REJECTED
    tail = f"; and {more} more" if more > 0 else ""
    return f"used {used} of {total} pairs ({found.skipped} rejected: {named}{tail})"


def _board_warnings(found: _Found, board: Board) -> list[str]:
    """``warning:`` lines when --board looks wrong: over a quarter of the pairs rejected, or a larger board seen."""
    lines = []
    given = f"--board {board.cols}x{board.rows}"
    total = len(found.left_points) + found.skipped
    if total and found.skipped > _WARN_REJECTED_SHARE * total:
        lines.append(
            f"warning: {found.skipped} of {total} pairs ({100 * found.skipped / total:.0f} %) were rejected, more than "
            f"a quarter: check {given} (the inner corners, where four squares meet, COLSxROWS: a board of 10x7 "
            "squares is 9x6) and that the whole board is in view of both cameras"
        )
    if found.larger is not None:
        name, bigger = found.larger
        lines.append(
            f"warning: {name} shows a board of at least {bigger.cols}x{bigger.rows} inner corners, larger than "
            f"{given}: only a part of it was used, and the two images of a pair may use different parts (a baseline "
            f"off by a square); pass the board's inner corners, COLSxROWS, e.g. --board {bigger.cols}x{bigger.rows}"
        )
    return lines


# --------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------


def parse_board(text: str, *, option: str = "--board") -> tuple[int, int]:
    """``"9x6"`` (inner corners, columns x rows) to ``(cols, rows)``.

    Raises
    ------
    UsageError
        Not two integers >= 3, or as many columns as rows (such a board looks
        the same turned by 90 degrees, so its corners could be listed in
        different orders in the two images).
    """
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    expected = "inner corners COLSxROWS, each at least 3, e.g. 9x6"
    if not match or int(match[1]) < 3 or int(match[2]) < 3:
        raise UsageError(option, expected, text)
    cols, rows = int(match[1]), int(match[2])
    if cols == rows:
        ambiguous = f"{expected}, with different numbers of columns and rows (a square board is ambiguous)"
        raise UsageError(option, ambiguous, text)
    return cols, rows


def _checked_square(square: float) -> float:
    if not (math.isfinite(square) and square > 0):
        raise UsageError("--square", "the edge length of one square, > 0 (e.g. 0.025 for 25 mm in metres)", square)
    return float(square)


def _check_output(output: Path, *, overwrite: bool, inputs: tuple[Path, ...] = ()) -> None:
    """Refuse before any work, not after it, when the file cannot be written: it exists (unless
    `overwrite`), is a folder, is one of the `inputs` (even with `overwrite`) or lies inside an
    annotation store; a missing folder is made."""
    if output.exists() and not overwrite:
        raise CalibrationFileExistsError(output)
    if output.is_dir():
        raise CalibrationInputError(f"-o {output}: is a folder; expected the calibration file to write, e.g. calib.yml")
    check_output(output, overwrite=overwrite, inputs=inputs)


def _input_files(input_path: Path, left_glob: str, right_glob: str) -> tuple[Path, ...]:
    """INPUT and, for a folder, the files its globs name: what the output must not replace."""
    if not input_path.is_dir():
        return (input_path,)
    try:
        return (input_path, *input_path.glob(left_glob), *input_path.glob(right_glob))
    except ValueError:  # a pattern glob refuses: find_image_pairs says so
        return (input_path,)


# --------------------------------------------------------------------------
# Views: image folders and sessions
# --------------------------------------------------------------------------


def _views(input_path: Path, *, left_glob: str, right_glob: str, every: int) -> Iterator[_View]:
    """The views of INPUT, read lazily; INPUT itself is checked now (its pairs found, or the session opened)."""
    if input_path.is_dir():
        pairs, notes = find_image_pairs(input_path, left_glob=left_glob, right_glob=right_glob)
        for note in notes:
            typer.echo(note, err=True)
        return (_View(f"{left.name} / {right.name}", left.name, right.name, _read_grey(left), _read_grey(right))
                for left, right in pairs[::every])
    if input_path.is_file():
        return _session_views(SessionReader(input_path), every=every)
    raise CalibrationInputError(f"{input_path}: no such folder or session file; expected a folder of left/right "
                                "image pairs or a session .mcap")


def _session_views(reader: SessionReader, *, every: int) -> Iterator[_View]:
    with reader:
        for position, frame in enumerate(reader.frames(decode=True)):
            if position % every == 0:
                name = f"frame {frame.index}"
                yield _View(name, f"the left image of {name}", f"the right image of {name}",
                            _grey(frame.left), _grey(frame.right))


def find_image_pairs(
    folder: Path, *, left_glob: str = "left*", right_glob: str = "right*"
) -> tuple[list[tuple[Path, Path]], list[str]]:
    """Left and right images of a folder, paired by the number in their names.

    Parameters
    ----------
    folder : Path
        The folder to search.
    left_glob, right_glob : str
        Glob patterns, relative to `folder`; only files with an image suffix
        (:data:`IMAGE_SUFFIXES`, any case) count.

    Returns
    -------
    pairs : list of (Path, Path)
        ``(left, right)`` by increasing number; ``left01.jpg`` pairs with
        ``right1.png`` (the number's value counts, the last number in the name).
    notes : list of str
        One message per image left out (no number in its name, no partner).

    Raises
    ------
    CalibrationInputError
        No pair at all, or two images of one side share a number.
    """
    lefts, notes = _numbered(folder, left_glob)
    rights, right_notes = _numbered(folder, right_glob)
    notes += right_notes
    for number in sorted(lefts.keys() - rights.keys()):
        notes.append(f"skipped {lefts[number].name}: no right image numbered {number} (matching {right_glob!r})")
    for number in sorted(rights.keys() - lefts.keys()):
        notes.append(f"skipped {rights[number].name}: no left image numbered {number} (matching {left_glob!r})")
    pairs = [(lefts[n], rights[n]) for n in sorted(lefts.keys() & rights.keys())]
    if not pairs:
        raise CalibrationInputError(
            f"{folder}: no left/right image pairs; expected image files matching {left_glob!r} and {right_glob!r} "
            f"({', '.join(IMAGE_SUFFIXES)}) with the same number in their names, e.g. left01.jpg and right01.jpg; "
            f"found {len(lefts)} numbered left and {len(rights)} numbered right images"
        )
    return pairs, notes


def _numbered(folder: Path, pattern: str) -> tuple[dict[int, Path], list[str]]:
    """The image files matching `pattern`, by the last number in their names."""
    numbered: dict[int, Path] = {}
    notes = []
    files = sorted(p for p in folder.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    for path in files:
        digits = re.findall(r"\d+", path.stem)
        if not digits or len(digits[-1]) > 18:  # 18 digits: int() of any longer run is no frame number
            notes.append(f"skipped {path.name}: no number in its name to pair it by")
            continue
        number = int(digits[-1])
        if number in numbered:
            raise CalibrationInputError(
                f"{folder}: {numbered[number].name} and {path.name} both have the number {number}; "
                "keep one image per number and side (or narrow --left-glob/--right-glob)"
            )
        numbered[number] = path
    return numbered, notes


def _read_grey(path: Path) -> np.ndarray:
    check_image_bytes(path, what=str(path))  # the header's size, before a decoder allocates it
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationInputError(f"{path}: not a readable image")
    return image


def _grey(image: np.ndarray) -> np.ndarray:
    """A session's grey or BGR uint8 frame as grey."""
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _checked_shape(view: _View, shape: tuple[int, int] | None) -> tuple[int, int]:
    """The common (rows, cols) of all images so far; ImageSizeError when `view` differs."""
    expected = view.left.shape[:2] if shape is None else shape
    for name, image in ((view.left_name, view.left), (view.right_name, view.right)):
        if image.shape[:2] != expected:
            raise ImageSizeError(
                f"{name} is {image.shape[1]}x{image.shape[0]}, the images before it are {expected[1]}x{expected[0]}; "
                "all images of a calibration must have one size"
            )
    return expected


# --------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------


def _summary(fit: StereoFit, calibration: StereoCalibration, board: Board, *, used: int, skipped: int) -> list[str]:
    rotation_deg = math.degrees(float(np.linalg.norm(cv2.Rodrigues(fit.R)[0])))
    baseline = calibration.baseline_m
    # Fixed-point with 5 significant digits of the baseline, whatever the unit of --square.
    decimals = max(0, 4 - math.floor(math.log10(baseline)))
    t = ", ".join(f"{v:.{decimals}f}" for v in fit.T)
    few = f" (fewer than {_RECOMMENDED_PAIRS}: add views at varied angles for a reliable fit)"
    return [
        f"pairs: {used} used, {skipped} skipped{few if used < _RECOMMENDED_PAIRS else ''}",
        _camera_line("left", fit.K1, fit.left.rms_px),
        _camera_line("right", fit.K2, fit.right.rms_px),
        f"RMS reprojection error: {fit.rms_px:.3f} px (both cameras, stereo fit)",
        f"baseline |T|: {baseline:.{decimals}f} (unit of --square; {baseline / board.square:.3f} squares), "
        f"T = [{t}] (left to right camera)",
        f"rotation between the cameras: {rotation_deg:.2f} deg",
        f"rectified focal length: {calibration.focal_px:.1f} px",
    ]


def _camera_line(side: str, matrix: np.ndarray, mono_rms_px: float) -> str:
    return (
        f"{side} camera: focal length fx {matrix[0, 0]:.1f} px, fy {matrix[1, 1]:.1f} px, "
        f"centre cx {matrix[0, 2]:.1f} px, cy {matrix[1, 2]:.1f} px (alone: RMS {mono_rms_px:.3f} px)"
    )

"""``workbench calibrate``: the stereo calibration of OpenCV's chessboard sample, and how bad input ends."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from tests.conftest import data_path
from workbench.capture.chessboard import Board, calibrate_mono, find_corners, same_order
from workbench.commands.calibrate import CalibrationInputError, calibrate, find_image_pairs, parse_board
from workbench.store.calibration_file import read_calibration
from workbench.errors import UsageError, guard
from workbench.store.session import EncodedImage, ImageFormat, SessionInfo, SessionWriter

SQUARE_M = 0.025
SAMPLE = "opencv_stereo_chessboard"

app = typer.Typer()
app.command("calibrate")(guard(calibrate))


@app.callback()
def _group() -> None:
    """A group, so that the command is called by name as in the real CLI."""


runner = CliRunner()


def _run(*args: object):
    return runner.invoke(app, ["calibrate", *map(str, args)])


def _blank(path: Path, shape=(480, 640)) -> None:
    assert cv2.imwrite(str(path), np.full(shape, 128, np.uint8))


def _sample_copy(tmp_path: Path, numbers: list[str]) -> Path:
    folder = tmp_path / "pairs"
    folder.mkdir()
    for number in numbers:
        for side in ("left", "right"):
            shutil.copy(data_path(SAMPLE, f"{side}{number}.jpg"), folder / f"{side}{number}.jpg")
    return folder


def _assert_near(actual, expected, tolerance) -> None:
    """Each element within its own tolerance."""
    actual = np.asarray(actual, dtype=float)
    assert np.all(np.abs(actual - expected) <= tolerance), f"{actual.tolist()} not within {tolerance} of {expected}"


def _rotation_rad(matrix: np.ndarray) -> float:
    return float(np.linalg.norm(cv2.Rodrigues(np.asarray(matrix))[0]))


# --------------------------------------------------------------------------
# The reference: OpenCV's 13 sample pairs
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    """The command on the 13 sample pairs, once for the module: (result, calibration file)."""
    folder = data_path(SAMPLE)
    output = tmp_path_factory.mktemp("calib") / "calib.yml"
    output.write_text("an older calibration\n")
    result = _run(folder, "-o", output, "--board", "9x6", "--square", SQUARE_M, "--overwrite")
    return result, output


def test_the_sample_calibrates_to_the_reference_rig(sample_run):
    result, output = sample_run
    assert result.exit_code == 0, result.output
    stored = read_calibration(output)
    rig = stored.calibration
    assert rig.image_shape == (480, 640)
    # Reference (SOURCE.txt): T ~ (-3.326, 0.038, -0.058) squares; T_z is weakly determined.
    _assert_near(rig.T / SQUARE_M, [-3.326, 0.038, -0.058], [0.03, 0.01, 0.1])
    assert rig.baseline_m == pytest.approx(3.326 * SQUARE_M, rel=0.01)
    # Reference rotation ~0.017-0.02 rad; R close to the identity.
    assert _rotation_rad(rig.R) < 0.025
    # The reference's 0.47-0.5 px is OpenCV's sample with its 11 px corner window; ours is no worse.
    assert 0.05 < stored.rms_px < 0.5
    # Square pixels (--fix-aspect-ratio is the default), focal length near the mono reference's 536 px.
    for matrix in (rig.K1, rig.K2):
        assert matrix[0, 0] == pytest.approx(matrix[1, 1], rel=1e-9)
        assert matrix[0, 0] == pytest.approx(536.0, rel=0.01)
    np.testing.assert_allclose(rig.K1[:2, 2], [342.3, 235.6], atol=3.0)


def test_the_summary_gives_the_rms_the_baseline_and_the_focal_length(sample_run):
    result, output = sample_run
    stored = read_calibration(output)
    assert "pairs: 13 used, 0 skipped\n" in result.output
    assert f"RMS reprojection error: {stored.rms_px:.3f} px" in result.output
    assert f"{stored.calibration.baseline_m / SQUARE_M:.3f} squares" in result.output
    assert f"T = [{stored.calibration.T[0]:.6f}," in result.output
    assert f"fx {stored.calibration.K1[0, 0]:.1f} px" in result.output
    assert f"rectified focal length: {stored.calibration.focal_px:.1f} px" in result.output
    assert f"wrote {output}" in result.output
    assert "older calibration" not in output.read_text()  # --overwrite replaced it


def _sample_corners(side: str, **kwargs) -> list[np.ndarray]:
    board = Board(9, 6, SQUARE_M)
    pairs, _ = find_image_pairs(data_path(SAMPLE))
    images = [cv2.imread(str(pair[0 if side == "left" else 1]), cv2.IMREAD_GRAYSCALE) for pair in pairs]
    return [find_corners(image, board, **kwargs) for image in images]


def test_the_mono_step_reproduces_opencvs_reference_with_its_corner_window():
    """left_intrinsics.yml: fx = fy = 535.92, cx 342.28, cy 235.57, RMS 0.393 (11 px half window)."""
    corners = _sample_corners("left", subpix_half_window_px=11)
    fit = calibrate_mono(corners, board=Board(9, 6, SQUARE_M), image_shape=(480, 640), fix_aspect_ratio=True)
    k = fit.camera_matrix
    assert k[0, 0] == pytest.approx(k[1, 1], rel=1e-9)
    _assert_near([k[0, 0], k[0, 2], k[1, 2]], [535.92, 342.28, 235.57], [1.0, 1.0, 1.0])
    assert fit.rms_px == pytest.approx(0.393, abs=0.03)


def test_the_adaptive_corner_window_fits_the_sample_better_than_opencvs_fixed_one():
    board = Board(9, 6, SQUARE_M)
    fixed = calibrate_mono(_sample_corners("left", subpix_half_window_px=11), board=board,
                           image_shape=(480, 640), fix_aspect_ratio=True)
    adaptive = calibrate_mono(_sample_corners("left"), board=board, image_shape=(480, 640), fix_aspect_ratio=True)
    assert adaptive.rms_px < 0.75 * fixed.rms_px
    assert adaptive.camera_matrix[0, 0] == pytest.approx(fixed.camera_matrix[0, 0], rel=0.01)


def test_every_second_pair_and_a_free_aspect_ratio(tmp_path):
    output = tmp_path / "calib.yml"
    result = _run(data_path(SAMPLE), "-o", output, "--board", "9x6", "--square", SQUARE_M, "--every", "2",
                  "--no-fix-aspect-ratio")
    assert result.exit_code == 0, result.output
    assert "pairs: 7 used, 0 skipped (fewer than 10: add views" in result.output
    rig = read_calibration(output).calibration
    assert rig.K1[0, 0] != rig.K1[1, 1]
    assert rig.K1[0, 0] == pytest.approx(rig.K1[1, 1], rel=0.01)
    _assert_near(rig.T / SQUARE_M, [-3.326, 0.038, -0.058], [0.05, 0.02, 0.15])


def test_a_pair_without_the_board_is_skipped_by_name(tmp_path):
    folder = _sample_copy(tmp_path, ["01", "02", "03", "04", "05"])
    _blank(folder / "right03.jpg")
    result = _run(folder, "-o", tmp_path / "calib.yml", "--board", "9x6", "--square", SQUARE_M)
    assert result.exit_code == 0, result.output
    assert "skipped left03.jpg / right03.jpg: no 9x6 board found in right03.jpg" in result.output
    assert "left01.jpg" not in result.output  # only the skipped pair is named
    assert "pairs: 4 used, 1 skipped" in result.output
    assert (tmp_path / "calib.yml").is_file()


def test_a_chessboard_session_calibrates_from_every_nth_frame(tmp_path):
    numbers = ["01", "02", "03", "04", "05", "06", "07", "08"]
    session = tmp_path / "board.mcap"
    info = SessionInfo(image_shape=(480, 640), fps=10.0, start_time_ns=0)
    with SessionWriter(session, info=info) as writer:
        for index, number in enumerate(numbers):
            left, right = (EncodedImage(data_path(SAMPLE, f"{side}{number}.jpg").read_bytes(), ImageFormat.JPEG)
                           for side in ("left", "right"))
            writer.write_frame(index, left, right, left_time_ns=index * 100_000_000, right_time_ns=index * 100_000_000)
        blank = np.full((480, 640), 128, np.uint8)
        writer.write_frame(8, blank, blank, left_time_ns=800_000_000, right_time_ns=800_000_000)
    output = tmp_path / "calib.yml"
    result = _run(session, "-o", output, "--board", "9x6", "--square", SQUARE_M, "--every", "2")
    assert result.exit_code == 0, result.output
    # Frames 0, 2, 4, 6 and the blank 8.
    both = "the left image of frame 8 and the right image of frame 8"
    assert f"skipped frame 8: no 9x6 board found in {both}" in result.output
    assert "pairs: 4 used, 1 skipped" in result.output
    rig = read_calibration(output).calibration
    _assert_near(rig.T / SQUARE_M, [-3.326, 0.038, -0.058], [0.1, 0.03, 0.3])


def test_same_order_reverses_a_right_list_read_from_the_other_end():
    left = np.array([[[0.0, 0.0]], [[10.0, 0.0]], [[20.0, 5.0]]], np.float32)
    shifted = left - np.float32([30.0, 0.0])
    np.testing.assert_array_equal(same_order(left, shifted), shifted)
    np.testing.assert_array_equal(same_order(left, shifted[::-1]), shifted)


# --------------------------------------------------------------------------
# Bad input: one message, an exit code, no traceback, nothing overwritten
# --------------------------------------------------------------------------


def _fails(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    assert result.output.count("error:") == 1
    for word in words:
        assert word in result.output


def test_a_missing_folder(tmp_path):
    result = _run(tmp_path / "nowhere", "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "nowhere: no such folder or session file", "left/right image pairs or a session .mcap")
    assert not (tmp_path / "c.yml").exists()


def test_a_folder_without_pairs(tmp_path):
    (tmp_path / "in").mkdir()
    _blank(tmp_path / "in" / "left01.png")
    _blank(tmp_path / "in" / "right02.png")
    (tmp_path / "in" / "right01.txt").write_text("not an image")
    result = _run(tmp_path / "in", "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "no left/right image pairs", "'left*'", "'right*'", "left01.jpg and right01.jpg")
    assert "found 1 numbered left and 1 numbered right images" in result.output


def test_a_file_that_is_not_a_session(tmp_path):
    (tmp_path / "notes.mcap").write_text("hello")
    result = _run(tmp_path / "notes.mcap", "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "not a workbench session")


@pytest.mark.parametrize("board", ["9by6", "9x", "2x6", "6x6", "0x0"])
def test_a_malformed_board(tmp_path, board):
    result = _run(tmp_path, "-o", tmp_path / "c.yml", "--board", board, "--square", SQUARE_M)
    _fails(result, 2, "--board", "COLSxROWS", repr(board))


@pytest.mark.parametrize("square", ["0", "-0.025", "nan", "inf"])
def test_a_square_that_is_not_a_positive_length(tmp_path, square):
    result = _run(tmp_path, "-o", tmp_path / "c.yml", "--board", "9x6", "--square", square)
    _fails(result, 2, "--square", "> 0")


def test_an_existing_output_is_left_alone(tmp_path):
    (tmp_path / "in").mkdir()
    for side in ("left", "right"):
        _blank(tmp_path / "in" / f"{side}01.png")  # a valid input: INPUT is checked before the output
    output = tmp_path / "calib.yml"
    output.write_text("my calibration\n")
    result = _run(tmp_path / "in", "-o", output, "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "calib.yml: exists; pass --overwrite to replace it")
    assert output.read_text() == "my calibration\n"


def test_a_wrong_input_is_reported_before_an_existing_output(tmp_path):
    (tmp_path / "in").mkdir()
    output = tmp_path / "calib.yml"
    output.write_text("my calibration\n")
    result = _run(tmp_path / "in", "-o", output, "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "no left/right image pairs")
    assert "exists" not in result.output and output.read_text() == "my calibration\n"


def test_an_output_in_a_missing_folder_is_written_there(tmp_path):
    folder = _sample_copy(tmp_path, ["01", "02", "03", "04"])
    output = tmp_path / "no" / "deeper" / "c.yml"
    result = _run(folder, "-o", output, "--board", "9x6", "--square", SQUARE_M)
    assert result.exit_code == 0, result.output
    assert read_calibration(output).calibration.image_shape == (480, 640)


def test_too_few_pairs_with_the_board(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    for number in ("1", "2", "3", "4"):
        _blank(folder / f"left{number}.png")
        _blank(folder / f"right{number}.png")
    result = _run(folder, "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 3, "only 0 of 4 pairs show the whole 9x6 board", "at least 3")
    for number in ("1", "2", "3", "4"):
        left, right = f"left{number}.png", f"right{number}.png"
        assert f"skipped {left} / {right}: no 9x6 board found in {left} and {right}" in result.output
    assert not (tmp_path / "c.yml").exists()


def test_images_of_different_sizes(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    _blank(folder / "left1.png")
    _blank(folder / "right1.png")
    _blank(folder / "left2.png")
    _blank(folder / "right2.png", shape=(240, 320))
    result = _run(folder, "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 3, "right2.png is 320x240, the images before it are 640x480", "one size")


def test_an_unreadable_image(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "left1.jpg").write_bytes(b"garbage")
    _blank(folder / "right1.png")
    result = _run(folder, "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "left1.jpg: not a readable image")


def test_two_images_with_one_number(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("left01.png", "left1.jpg", "right01.png"):
        _blank(folder / name)
    result = _run(folder, "-o", tmp_path / "c.yml", "--board", "9x6", "--square", SQUARE_M)
    _fails(result, 4, "left01.png and left1.jpg both have the number 1")


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


def test_find_image_pairs_by_number(tmp_path):
    for name in ("left1.png", "left02.JPG", "left03.png", "right01.png", "right2.jpg", "right04.png", "leftover.png"):
        _blank(tmp_path / name)
    (tmp_path / "left05.txt").write_text("")
    pairs, notes = find_image_pairs(tmp_path)
    assert [(a.name, b.name) for a, b in pairs] == [("left1.png", "right01.png"), ("left02.JPG", "right2.jpg")]
    assert notes == [
        "skipped leftover.png: no number in its name to pair it by",
        "skipped left03.png: no right image numbered 3 (matching 'right*')",
        "skipped right04.png: no left image numbered 4 (matching 'left*')",
    ]
    pairs, _ = find_image_pairs(tmp_path, left_glob="left0*", right_glob="right[02]*")
    assert [(a.name, b.name) for a, b in pairs] == [("left02.JPG", "right2.jpg")]
    with pytest.raises(CalibrationInputError, match="no left/right image pairs"):
        find_image_pairs(tmp_path, left_glob="left0*", right_glob="right0*")


def test_parse_board_is_columns_by_rows():
    assert parse_board("9x6") == (9, 6)
    assert parse_board(" 7X10 ") == (7, 10)
    with pytest.raises(UsageError, match="square board is ambiguous"):
        parse_board("7x7")

"""What a new user sees: tune's progress and per-round lines, where "no ground truth" looked, calibrate's pair count."""

from __future__ import annotations

import dataclasses
import io
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from tests.conftest import data_path
from tests.workbench.commands.test_compare import COMMON, write_session
from workbench import cli
from workbench.commands import tune
from workbench.capture.chessboard import Board, larger_board
from workbench.store.calibration_file import read_calibration
from workbench.commands.tune import RoundReport, Tunable, coordinate_descent

runner = CliRunner()


def invoke(*args: object):
    return runner.invoke(cli.app, [*map(str, args)])


# --------------------------------------------------------------------------
# tune: a line per round and a progress bar
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tune_run(tmp_path_factory):
    """A small tune run (ransac from a poor start, 2 rounds at most), its bar drawn into a forced terminal."""
    folder = tmp_path_factory.mktemp("tune_progress")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=6)
    (folder / "poor.json").write_text(json.dumps({"version": 1, "methods": {"ransac": {"threshold_px": 5.0}}}))
    screen = io.StringIO()
    with pytest.MonkeyPatch.context() as patch:
        # stderr of CliRunner is no terminal, so the bar would be silent: draw it into a terminal of our own
        def console(*args, stderr=False, **kwargs):
            return Console(file=screen, force_terminal=True, width=120) if stderr else Console(*args, **kwargs)

        patch.setattr(tune, "Console", console)
        result = invoke("tune", folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "ransac",
                        "--objective", "pacc", "--params", folder / "poor.json", "--max-rounds", 2,
                        "-o", folder / "tuned.json", *COMMON)
    assert result.exit_code == 0, result.output
    return result, screen.getvalue()


def test_tune_prints_a_line_per_round_with_the_objective_and_what_changed(tune_run):
    result, _ = tune_run
    lines = [line for line in result.output.splitlines() if line.startswith("ransac round ")]
    assert len(lines) == 2, result.output
    first = re.fullmatch(r"ransac round 1: training pacc (\d\.\d{4}) -> (\d\.\d{4}); changed (.*) \((\d+) setting\(s\) tried\)",
                         lines[0])
    assert first is not None, lines[0]
    assert float(first[2]) > float(first[1]) and "threshold_px 5 -> " in first[3]
    # the second round starts where the first ended; converged, or stopped by --max-rounds
    assert lines[1].startswith(f"ransac round 2: training pacc {first[2]} -> ")
    assert "nothing changed: converged" in lines[1] or "stopped at --max-rounds" in lines[1]
    # the lines come before the report table
    assert result.output.index("ransac round 1") < result.output.index("held apart before")


def test_tune_draws_a_progress_bar_over_the_disparities_and_the_rounds(tune_run):
    _, screen = tune_run
    assert "disparity of the annotated frames" in screen
    assert "tuning ransac, round 1 of at most 2" in screen and "tuning ransac, round 2 of at most 2" in screen
    # total = training frames x grid values x rounds: 4 x (49 + 29 + 9) x 2
    assert "/696" in screen, screen[-2000:]


def test_the_bar_stays_on_stderr_and_the_round_lines_on_stdout(tune_run):
    """stdout not a terminal (a pipe, a file), the bar on one: the lines go to stdout, not through the bar."""
    result, screen = tune_run
    assert "tuning ransac" not in result.output and "disparity of the annotated frames" not in result.output
    assert "ransac round 1" not in screen


def test_coordinate_descent_reports_every_round_and_ticks_every_grid_value():
    @dataclasses.dataclass(frozen=True)
    class Settings:
        x: float = 0.0
        y: int = 0

    space = (Tunable("x", -1.0, 1.0, 0.2), Tunable("y", 0, 5, 1))
    evaluate = lambda s: (s.x - 0.6) ** 2 + (s.y - 3) ** 2  # noqa: E731
    reports: list[RoundReport] = []
    ticks = []
    best, value, rounds, evaluations = coordinate_descent(
        Settings(), space, evaluate, minimise=True, max_rounds=10, on_round=reports.append,
        on_candidate=lambda: ticks.append(1),
    )
    assert [r.round for r in reports] == list(range(1, rounds + 1))
    assert reports[0].before == pytest.approx(evaluate(Settings())) and reports[-1].after == pytest.approx(value)
    assert set(reports[0].changed) == {"x", "y"} and reports[0].changed["y"] == (0, 3)
    assert reports[-1].changed == {}  # the round that converged
    assert all(a.after == b.before for a, b in zip(reports, reports[1:]))
    assert sum(r.evaluations for r in reports) == evaluations - 1  # the start is scored before the first round
    assert len(ticks) == rounds * (11 + 6)  # every grid value of every round, scored or skipped


# --------------------------------------------------------------------------
# "no ground truth": the folder searched, and --annotations when the default root was used
# --------------------------------------------------------------------------


def _no_truth(command: str, session: Path, out: Path, *extra: object):
    if command == "compare":
        return invoke("compare", session, "-o", out / "r.rrd", *extra, *COMMON)
    return invoke("tune", session, "--methods", "ransac", "-o", out / "p.json", *extra, *COMMON)


def _refused(result) -> str:
    assert result.exit_code == 3, result.output
    assert "Traceback" not in result.output and "no ground truth" in result.output
    return " ".join(result.output.split())  # rich-free, but long lines: compare words, not line breaks


@pytest.fixture(scope="module")
def elsewhere(tmp_path_factory):
    """A session in rec/ with its annotations in rec/annotations/ (the demo's layout), and a bare session."""
    folder = tmp_path_factory.mktemp("elsewhere")
    (folder / "rec").mkdir()
    write_session(folder / "rec" / "walk.mcap", folder / "rec" / "annotations", n_frames=2)
    write_session(folder / "bare.mcap", folder / "unused", n_frames=2)
    shutil.rmtree(folder / "unused")  # its annotations gone: nothing to find anywhere
    return folder


@pytest.mark.parametrize("command", ["compare", "tune"])
def test_the_default_root_names_the_folder_searched_and_points_to_the_annotations(elsewhere, tmp_path, monkeypatch, command):
    monkeypatch.chdir(elsewhere)
    text = _refused(_no_truth(command, Path("rec/walk.mcap"), tmp_path))
    assert f"in annotations/walk (that is, {elsewhere / 'annotations' / 'walk'})" in text, text
    assert f"--annotations defaults to `annotations` in the current folder ({elsewhere})" in text
    assert "rec/annotations/walk holds 2 such frame(s) of this session: pass `--annotations rec/annotations`" in text
    assert "workbench import kitti" not in text and "workbench annotate" not in text  # not a re-import
    assert not (tmp_path / "r.rrd").exists() and not (tmp_path / "p.json").exists()


@pytest.mark.parametrize("command", ["compare", "tune"])
def test_the_default_root_with_no_annotations_anywhere_suggests_both(elsewhere, tmp_path, monkeypatch, command):
    monkeypatch.chdir(elsewhere)
    text = _refused(_no_truth(command, Path("bare.mcap"), tmp_path))
    assert f"in annotations/bare (that is, {elsewhere / 'annotations' / 'bare'})" in text, text
    assert "pass `--annotations ROOT` (the folder holding bare/)" in text
    assert "`workbench annotate bare.mcap`" in text and "workbench import kitti DATASET -o bare.mcap" in text


@pytest.mark.parametrize("command", ["compare", "tune"])
def test_a_given_root_suggests_making_ground_truth_and_names_a_store_found(elsewhere, tmp_path, command):
    session = elsewhere / "rec" / "walk.mcap"
    text = _refused(_no_truth(command, session, tmp_path, "--annotations", tmp_path / "empty"))
    assert f"in {tmp_path / 'empty' / 'walk'};" in text, text  # absolute as given: not repeated
    assert "defaults to" not in text
    assert f"pass `--annotations {elsewhere / 'rec' / 'annotations'}`" in text
    assert f"`workbench annotate {session}`" in text and "workbench import kitti" in text


# --------------------------------------------------------------------------
# calibrate: pairs used and rejected, and a warning when --board looks wrong
# --------------------------------------------------------------------------

_K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
_SHAPE = (480, 640)
_PX = 40  # pixels per square of the board's picture
_SQUARE_M = 0.03
_BASELINE_M = 0.1
#: Board poses (Rodrigues vector, lateral offset in m, distance in m) that spread the corners over the image.
_POSES = [((0.4, 0, 0), (-0.06, -0.05), 0.6), ((0, 0.45, 0), (0.06, 0.05), 0.6), ((-0.35, 0.3, 0.1), (0.0, 0.06), 0.65),
          ((0.25, -0.4, -0.1), (-0.06, 0.05), 0.55), ((0.3, 0.35, 0.05), (0.06, -0.05), 0.65),
          ((-0.4, -0.2, 0.0), (0.0, -0.05), 0.6)]


def render_pair(cols: int, rows: int, rvec, offset, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A chessboard of `cols` x `rows` inner corners seen by a rectified pinhole pair (f 500 px, 0.1 m baseline)."""
    squares = np.indices((rows + 1, cols + 1)).sum(axis=0) % 2
    picture = np.kron(np.where(squares == 0, 0, 255), np.ones((_PX, _PX))).astype(np.uint8)
    picture = cv2.copyMakeBorder(picture, _PX, _PX, _PX, _PX, cv2.BORDER_CONSTANT, value=255)  # the white margin
    # picture pixels to board metres, the first inner corner at the origin
    to_board = np.array([[_SQUARE_M / _PX, 0, -2 * _SQUARE_M], [0, _SQUARE_M / _PX, -2 * _SQUARE_M], [0, 0, 1]])
    rotation = cv2.Rodrigues(np.asarray(rvec, float))[0]
    centre = np.array([(cols - 1) * _SQUARE_M / 2, (rows - 1) * _SQUARE_M / 2, 0.0])
    t = -rotation @ centre + np.array([_BASELINE_M / 2 + offset[0], offset[1], z])
    views = []
    for shift in (0.0, -_BASELINE_M):  # the right camera sits the baseline to the left camera's right
        homography = _K @ np.column_stack([rotation[:, 0], rotation[:, 1], t + [shift, 0.0, 0.0]]) @ to_board
        view = cv2.warpPerspective(picture, homography, _SHAPE[::-1], flags=cv2.INTER_AREA, borderValue=128)
        views.append(cv2.GaussianBlur(view, (3, 3), 0))
    return views[0], views[1]


def _board_folder(folder: Path, *, blank: int, right_blank: int = 0) -> Path:
    """The six posed pairs of a 9x6 board, then `blank` pairs without it and `right_blank` with it only on the left."""
    folder.mkdir()
    grey = np.full(_SHAPE, 128, np.uint8)
    pairs = [render_pair(9, 6, *pose) for pose in _POSES]
    pairs += [(grey, grey)] * blank + [(pairs[0][0], grey)] * right_blank
    for number, (left, right) in enumerate(pairs, start=1):
        assert cv2.imwrite(str(folder / f"left{number:02d}.png"), left)
        assert cv2.imwrite(str(folder / f"right{number:02d}.png"), right)
    return folder


def _calibrate(folder: Path, output: Path, board: str, square: float = _SQUARE_M):
    return invoke("calibrate", folder, "-o", output, "--board", board, "--square", square)


def test_synthetic_boards_calibrate_to_the_rendering_rig(tmp_path):
    result = _calibrate(_board_folder(tmp_path / "in", blank=0), tmp_path / "c.yml", "9x6")
    assert result.exit_code == 0, result.output
    assert "used 6 of 6 pairs (0 rejected)" in result.output and "warning:" not in result.output
    rig = read_calibration(tmp_path / "c.yml").calibration
    assert rig.baseline_m == pytest.approx(_BASELINE_M, rel=0.02)
    assert rig.K1[0, 0] == pytest.approx(500.0, rel=0.02)


def test_over_a_quarter_rejected_warns_to_check_the_board(tmp_path):
    result = _calibrate(_board_folder(tmp_path / "in", blank=2, right_blank=1), tmp_path / "c.yml", "9x6")
    assert result.exit_code == 0, result.output
    assert ("used 6 of 9 pairs (3 rejected: left07.png / right07.png, no 9x6 board in left07.png and right07.png; "
            "left08.png / right08.png, no 9x6 board in left08.png and right08.png; "
            "left09.png / right09.png, no 9x6 board in right09.png)") in result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, result.output
    assert "3 of 9 pairs (33 %) were rejected, more than a quarter: check --board 9x6" in warnings[0]
    assert "inner corners" in warnings[0] and "COLSxROWS" in warnings[0]


def test_a_quarter_rejected_is_counted_without_a_warning(tmp_path):
    result = _calibrate(_board_folder(tmp_path / "in", blank=2), tmp_path / "c.yml", "9x6")
    assert result.exit_code == 0, result.output
    assert "used 6 of 8 pairs (2 rejected: left07.png / right07.png" in result.output
    assert "warning:" not in result.output  # 2 of 8 is a quarter, not more


def test_many_rejected_pairs_are_named_up_to_three(tmp_path):
    result = _calibrate(_board_folder(tmp_path / "in", blank=5), tmp_path / "c.yml", "9x6")
    assert result.exit_code == 0, result.output
    assert "used 6 of 11 pairs (5 rejected: left07.png" in result.output
    assert "left09.png / right09.png, no 9x6 board in left09.png and right09.png; and 2 more)" in result.output
    assert "left10.png / right10.png, no" not in result.output.split("used 6 of 11")[1]


def test_larger_board_finds_the_board_a_smaller_pattern_is_part_of():
    left, _ = render_pair(9, 6, *_POSES[0])
    assert larger_board(left, Board(8, 6, _SQUARE_M)) == Board(9, 6, _SQUARE_M)
    assert larger_board(left, Board(9, 5, _SQUARE_M)) == Board(9, 6, _SQUARE_M)
    assert larger_board(left, Board(9, 6, _SQUARE_M)) is None


def test_a_smaller_board_than_the_samples_is_counted_and_warned(tmp_path):
    """OpenCV's 9x6 sample with --board 8x6: 12 of its 13 pairs show an 8x6 part of the board."""
    result = _calibrate(data_path("opencv_stereo_chessboard"), tmp_path / "c.yml", "8x6", 0.025)
    assert result.exit_code == 0, result.output
    assert "used 12 of 13 pairs (1 rejected: left01.jpg / right01.jpg, no 8x6 board in left01.jpg)" in result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, result.output
    assert "shows a board of at least 9x6 inner corners, larger than --board 8x6" in warnings[0]
    assert "--board 9x6" in warnings[0]


def test_the_right_board_on_the_samples_gives_no_warning(tmp_path):
    result = _calibrate(data_path("opencv_stereo_chessboard"), tmp_path / "c.yml", "9x6", 0.025)
    assert result.exit_code == 0, result.output
    assert "used 13 of 13 pairs (0 rejected)" in result.output and "warning:" not in result.output

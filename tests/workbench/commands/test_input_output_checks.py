"""Outputs never replace inputs or a store's files; calibrations are checked where they enter; Rerun sink failures.

Every refusal is one ``error:`` line, a non-zero exit, no traceback, and the
inputs are left byte for byte as they were.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
from typer.testing import CliRunner

from freepath import synthetic
from freepath.stereo import StereoCalibration
from tests.conftest import data_path
from tests.workbench.commands.test_compare import COMMON, SHAPE, write_session
from tests.workbench.commands.test_detect import rig_calibration
from workbench import cli
from workbench.viz import rerun_log
from workbench.store.files import STORE_MARKERS
from workbench.store.calibration_file import MAX_DISTORTION, CalibrationFileError, calibration_from_projections, calibration_from_yaml, calibration_to_yaml, check_calibration, read_calibration
from workbench.errors import exit_code_for
from workbench.viz.rerun_log import RecordingWriteError, recording_file, set_frame
from workbench.store.session import SessionInfo, SessionWriter

runner = CliRunner()
KEYS = ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")
RIG = synthetic.Rig(shape=SHAPE)


def invoke(*args: object):
    return runner.invoke(cli.app, [*map(str, args)])


def assert_refused(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    assert "error: " in result.output, result.output
    assert "Traceback" not in result.output, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    for word in words:
        assert word in result.output, result.output


def snapshot(*paths: Path) -> dict[str, bytes]:
    """Every file at or under `paths`, with its bytes."""
    files = {}
    for path in paths:
        for file in ([path] if path.is_file() else sorted(path.rglob("*"))):
            if file.is_file() and not file.name.endswith(("-wal", "-shm")):  # SQLite's own journal files
                files[str(file)] = file.read_bytes()
    return files


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 2-frame synthetic session with its ground truth in ``ann/walk/``, and a parameter file."""
    folder = tmp_path_factory.mktemp("walk")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=2)
    (folder / "params.json").write_text(json.dumps({"version": 1, "methods": {"fuzzy": {"free_threshold": 0.5}}}))
    return folder


def store_file(walk: Path) -> Path:
    """A file that marks ``ann/walk`` as an annotation store (the index, or a version-1 manifest)."""
    store = walk / "ann" / "walk"
    return next(store / name for name in STORE_MARKERS if (store / name).is_file())


def compare(walk: Path, *args: object):
    return invoke("compare", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "linear", *COMMON, *args)


# -- outputs that are inputs, or in the store --------------------------------------------------------------


def test_compare_json_onto_the_session_is_refused_even_with_overwrite(walk, tmp_path):
    before = snapshot(walk)
    result = compare(walk, "-o", tmp_path / "r.rrd", "--json", walk / "walk.mcap", "--overwrite")
    assert_refused(result, 2, "--json", ".json", "walk.mcap")
    assert snapshot(walk) == before and not (tmp_path / "r.rrd").exists()


@pytest.mark.parametrize(("option", "name", "wanted"), [("--json", "m.csv", ".json"), ("--csv", "m.json", ".csv"),
                                                         ("--json", "m", ".json"), ("--csv", "m.txt", ".csv")])
def test_json_and_csv_refuse_suffixes_they_do_not_write(walk, tmp_path, option, name, wanted):
    result = compare(walk, "-o", tmp_path / "r.rrd", option, tmp_path / name)
    assert_refused(result, 2, option, wanted)
    assert list(tmp_path.iterdir()) == []


def test_csv_at_the_store_manifest_is_refused(walk, tmp_path):
    before = snapshot(walk)
    result = compare(walk, "-o", tmp_path / "r.rrd", "--csv", walk / "ann" / "walk" / "manifest.json", "--overwrite")
    assert_refused(result, 2, "--csv", ".csv")
    assert snapshot(walk) == before and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("target", ["manifest.json", "marker", "new.json"])
def test_json_inside_the_annotation_store_is_refused_even_with_overwrite(walk, tmp_path, target):
    path = store_file(walk) if target == "marker" else walk / "ann" / "walk" / target
    path = path if path.suffix == ".json" else path.with_name(path.name + ".json")
    before = snapshot(walk)
    result = compare(walk, "-o", tmp_path / "r.rrd", "--json", path, "--overwrite")
    assert_refused(result, 4, "--json", "annotation store", "nothing was written")
    assert snapshot(walk) == before and list(tmp_path.iterdir()) == []


def test_json_onto_the_parameter_file_read_is_refused_even_with_overwrite(walk, tmp_path):
    before = snapshot(walk)
    result = compare(walk, "-o", tmp_path / "r.rrd", "--params", walk / "params.json", "--json", walk / "params.json",
                     "--overwrite")
    assert_refused(result, 4, "--json", "also an input", "params.json")
    assert snapshot(walk) == before and list(tmp_path.iterdir()) == []


def test_compare_rrd_inside_the_store_is_refused(walk, tmp_path):
    before = snapshot(walk)
    result = compare(walk, "-o", walk / "ann" / "walk" / "report.rrd")
    assert_refused(result, 4, "annotation store")
    assert snapshot(walk) == before


def test_json_and_csv_into_a_missing_folder_are_written_with_the_table(walk, tmp_path):
    """Issue 12: the comparison ran, then failed with exit 4, no table and a leaked temporary name."""
    deep = tmp_path / "new" / "deeper"
    result = compare(walk, "-o", tmp_path / "r.rrd", "--json", deep / "m.json", "--csv", tmp_path / "other" / "m.csv")
    assert result.exit_code == 0, result.output
    assert "metrics over the labelled pixels" in " ".join(result.output.split())  # the table
    assert json.loads((deep / "m.json").read_text())["frames"] == 2
    assert (tmp_path / "other" / "m.csv").read_text().startswith("session,frame,method")
    assert sorted(p.name for p in deep.iterdir()) == ["m.json"]  # no temporary file left
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["m.csv"]


def test_detect_output_inside_the_store_is_refused(walk):
    before = snapshot(walk)
    result = invoke("detect", walk / "walk.mcap", "-o", walk / "ann" / "walk" / "walk.rrd", "--methods", "linear")
    assert_refused(result, 4, "-o/--output", "annotation store", "nothing was written")
    assert snapshot(walk) == before


def test_detect_output_in_the_store_root_folder_is_allowed(walk, tmp_path):
    """Only a session's store folder is the store's; beside the folders, in the root, reports may go."""
    root = tmp_path / "ann"
    shutil.copytree(walk / "ann", root)
    result = invoke("detect", walk / "walk.mcap", "-o", root / "walk.rrd", "--methods", "linear", "--frames", "0:1")
    assert result.exit_code == 0, result.output
    assert (root / "walk.rrd").is_file()


def test_tune_output_onto_its_starting_parameters_is_refused_even_with_overwrite(walk):
    before = snapshot(walk)
    result = invoke("tune", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac",
                    "--params", walk / "params.json", "-o", walk / "params.json", "--overwrite", *COMMON)
    assert_refused(result, 4, "also an input", "params.json")
    assert snapshot(walk) == before


def test_tune_output_inside_the_store_is_refused(walk):
    before = snapshot(walk)
    result = invoke("tune", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac",
                    "-o", walk / "ann" / "walk" / "p.json", *COMMON)
    assert_refused(result, 4, "annotation store")
    assert snapshot(walk) == before


def test_record_output_inside_the_store_is_refused(walk):
    before = snapshot(walk)
    result = invoke("record", "-o", walk / "ann" / "walk" / "x.mcap", "--source", "synthetic", "--size", "160x96",
                    "--count", "1")
    assert_refused(result, 4, "annotation store")
    assert snapshot(walk) == before


def test_record_output_onto_a_source_video_is_refused_even_with_overwrite(tmp_path):
    from tests.workbench.capture.test_sources import mjpg_pair

    avi, right = mjpg_pair(tmp_path)
    left = avi.rename(tmp_path / "left.mcap")  # a real video (inputs are checked first) with an unlucky name
    videos = left.read_bytes(), right.read_bytes()
    result = invoke("record", "-o", left, "--source", f"video:{left},{right}", "--overwrite")
    assert_refused(result, 4, "also an input", "left.mcap")
    assert (left.read_bytes(), right.read_bytes()) == videos


def test_calibrate_output_onto_one_of_its_images_is_refused_even_with_overwrite(tmp_path):
    folder = tmp_path / "board"
    folder.mkdir()
    for name in ("left1.png", "right1.png"):
        (folder / name).write_bytes(b"an image " + name.encode())
    before = snapshot(folder)
    result = invoke("calibrate", folder, "-o", folder / "left1.png", "--board", "9x6", "--square", "0.025",
                    "--overwrite")
    assert_refused(result, 4, "also an input", "left1.png")
    assert snapshot(folder) == before


def test_calibrate_output_onto_its_session_is_refused_even_with_overwrite(walk):
    before = snapshot(walk)
    result = invoke("calibrate", walk / "walk.mcap", "-o", walk / "walk.mcap", "--board", "9x6", "--square", "0.025",
                    "--overwrite")
    assert_refused(result, 4, "also an input", "walk.mcap")
    assert snapshot(walk) == before


# -- calibrations checked where they enter --------------------------------------------------------------


def calibration_text(*, rectification: bool = True, **changes: object) -> str:
    """OpenCV YAML of the synthetic rig with some matrices replaced, written without any check."""
    good = rig_calibration(RIG)
    storage = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML)
    for key in KEYS if rectification else KEYS[:6]:
        value = np.array(changes.get(key, getattr(good, key)), dtype=np.float64)
        storage.write(key, value.reshape(1, -1) if key in ("D1", "D2") else value.reshape(3, 1) if key == "T" else value)
    storage.write("image_width", SHAPE[1])
    storage.write("image_height", SHAPE[0])
    return storage.releaseAndGetString()


def _with(key: str, row: int, col: int, value: float) -> np.ndarray:
    matrix = np.array(getattr(rig_calibration(RIG), key), dtype=np.float64)
    matrix[row, col] = value
    return matrix


BAD = {
    "singular R1": ({"R1": np.zeros((3, 3))}, ["'R1'", "proper rotation", "det 0"]),
    "singular R2": ({"R2": np.diag([1.0, 1.0, 0.0])}, ["'R2'", "proper rotation"]),
    "reflection R2": ({"R2": np.diag([1.0, 1.0, -1.0])}, ["'R2'", "det -1"]),
    "R not a rotation": ({"R": 2 * np.eye(3)}, ["'R'", "rotation"]),
    "fx = 0": ({"K1": _with("K1", 0, 0, 0.0)}, ["'K1'", "fx, fy > 0"]),
    "fy < 0": ({"K2": _with("K2", 1, 1, -500.0)}, ["'K2'", "fx, fy > 0"]),
    "rectified fx < 0": ({"P1": _with("P1", 0, 0, -300.0)}, ["'P1'", "fx, fy > 0", "-300"]),
    "NaN principal point": ({"K1": _with("K1", 0, 2, np.nan)}, ["'K1'", "finite"]),
    "NaN in P2": ({"P2": _with("P2", 1, 2, np.nan)}, ["'P2'", "finite"]),
    "distortion 1e300": ({"D1": [1e300, 0, 0, 0, 0]}, ["'D1'", f"±{MAX_DISTORTION:g}", "1e+300"]),
    "distortion -1e300 (right)": ({"D2": [0, -1e300, 0, 0, 0]}, ["'D2'", "-1e+300"]),
    "distortion mapping outside": ({"D1": [900.0, 0, 0, 0, 0]}, ["bad rectification of the left camera", "D1"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_calibration_is_refused_at_read_naming_what_is_wrong(tmp_path, case):
    changes, words = BAD[case]
    path = tmp_path / "rig.yml"
    path.write_text(calibration_text(**changes))
    with pytest.raises(CalibrationFileError) as raised:
        read_calibration(path)
    message = str(raised.value)
    assert message.startswith(f"{path}: ") and exit_code_for(raised.value) == 3
    for word in words:
        assert word in message, message


@pytest.mark.parametrize("distortion", [1e300, 900.0])
def test_a_bad_distortion_without_rectification_keys_is_refused(distortion):
    """Then cv2.stereoRectify computes R1 ... Q: 1e300 would give infinite P; 900 a zoom into a few pixels."""
    text = calibration_text(rectification=False, D1=[distortion, 0, 0, 0, 0])
    with pytest.raises(CalibrationFileError, match="rig.yml: .*D1"):
        calibration_from_yaml(text, source="rig.yml")


@pytest.mark.parametrize("case", list(BAD))
def test_record_refuses_a_bad_calibration_before_capturing(tmp_path, case):
    changes, words = BAD[case]
    (tmp_path / "rig.yml").write_text(calibration_text(**changes))
    out = tmp_path / "out" / "x.mcap"
    result = invoke("record", "-o", out, "--source", "synthetic", "--size", f"{SHAPE[1]}x{SHAPE[0]}", "--count", "1",
                    "--calibration", tmp_path / "rig.yml")
    assert_refused(result, 3, "rig.yml", *words)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("case", ["singular R1", "singular R2", "R not a rotation", "fx = 0", "NaN principal point",
                                  "distortion 1e300", "distortion mapping outside"])
def test_detect_refuses_a_bad_calibration_file(walk, tmp_path, case):
    changes, words = BAD[case]
    (tmp_path / "rig.yml").write_text(calibration_text(**changes))
    result = invoke("detect", walk / "walk.mcap", "-o", tmp_path / "x.rrd", "--calibration", tmp_path / "rig.yml")
    assert_refused(result, 3, "rig.yml", *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.yml"]


@pytest.mark.parametrize("case", ["singular R1", "distortion mapping outside"])
def test_a_session_whose_calibration_is_bad_is_refused_when_read(tmp_path, case):
    changes, words = BAD[case]
    good = rig_calibration(RIG)
    matrices = {key: changes.get(key, getattr(good, key)) for key in KEYS}
    bad = StereoCalibration(image_shape=SHAPE, **{k: np.asarray(v, dtype=np.float64) for k, v in matrices.items()})
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=0)
    frame = np.zeros((*SHAPE, 3), np.uint8)
    with SessionWriter(tmp_path / "bad.mcap", info=info, calibration=bad) as writer:
        writer.write_frame(0, frame, frame, left_time_ns=0, right_time_ns=0)
    result = invoke("detect", tmp_path / "bad.mcap", "-o", tmp_path / "x.rrd", "--methods", "linear")
    assert_refused(result, 3, "bad.mcap", *words)
    assert not (tmp_path / "x.rrd").exists()


def test_the_synthetic_rig_and_the_kitti_calibrations_pass():
    assert check_calibration(rig_calibration(RIG), source="synthetic") is not None
    for path in sorted(data_path("kitti_road_train", "training", "calib").glob("*.txt")):
        values = {}
        for line in path.read_text().splitlines():
            key, _, numbers = line.partition(":")
            if numbers.strip():
                values[key.strip()] = np.array(numbers.split(), dtype=np.float64)
        calibration = calibration_from_projections(values["P2"].reshape(3, 4), values["P3"].reshape(3, 4),
                                                   image_shape=(375, 1242))
        check_calibration(calibration, source=str(path))
        calibration_from_yaml(calibration_to_yaml(calibration), source=str(path))


def test_the_calibration_of_the_shared_chessboard_pairs_passes_and_records(tmp_path):
    folder = data_path("opencv_stereo_chessboard")
    result = invoke("calibrate", folder, "-o", tmp_path / "calib.yml", "--board", "9x6", "--square", "0.025")
    assert result.exit_code == 0, result.output
    loaded = read_calibration(tmp_path / "calib.yml").calibration
    assert loaded.image_shape == (480, 640)
    recorded = invoke("record", "-o", tmp_path / "s.mcap", "--source", "synthetic", "--size", "640x480",
                      "--count", "1", "--calibration", tmp_path / "calib.yml")
    assert recorded.exit_code == 0, recorded.output


def test_record_stores_a_good_calibration(tmp_path):
    (tmp_path / "rig.yml").write_text(calibration_text())
    result = invoke("record", "-o", tmp_path / "x.mcap", "--source", "synthetic", "--size", f"{SHAPE[1]}x{SHAPE[0]}",
                    "--count", "1", "--calibration", tmp_path / "rig.yml")
    assert result.exit_code == 0, result.output


def test_check_calibration_names_the_source_and_refuses_other_types():
    good = rig_calibration(RIG)
    bad = StereoCalibration(K1=good.K1, D1=good.D1, K2=good.K2, D2=good.D2, R=good.R, T=good.T, image_shape=SHAPE,
                            R1=np.zeros((3, 3)), R2=good.R2, P1=good.P1, P2=good.P2, Q=good.Q)
    with pytest.raises(CalibrationFileError, match=r"^kitti/calib/000000\.txt: bad key 'R1'"):
        check_calibration(bad, source="kitti/calib/000000.txt")
    with pytest.raises(TypeError):
        check_calibration("rig.yml", source="x")  # type: ignore[arg-type]


# -- Rerun file-sink failures ----------------------------------------------------------------------------


def log_images(rec, count: int, *, size: int = 200) -> int:
    """Log `count` frames of noise (incompressible); returns how many were logged before a failure."""
    rng = np.random.default_rng(0)
    for index in range(count):
        set_frame(rec, index, capture_time_ns=index)
        rec.log("noise", rr.Image(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)))
    return count


def test_a_folder_removed_while_writing_is_an_error_and_leaves_nothing(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    with (pytest.raises(RecordingWriteError, match=f"{folder / 'x.rrd'}: the folder {folder} was removed"),
          recording_file(folder / "x.rrd") as rec):
        log_images(rec, 2)
        shutil.rmtree(folder)
        log_images(rec, 2)
    assert not folder.exists() and rerun_log._PIPES == {}


def test_detect_with_its_output_folder_removed_midway_says_so(walk, tmp_path, monkeypatch):
    folder = tmp_path / "out"
    folder.mkdir()
    original = rerun_log.DetectLog.set_frame

    def removing(self, index, **kwargs):
        if index == 1:
            shutil.rmtree(folder)
        return original(self, index, **kwargs)

    monkeypatch.setattr(rerun_log.DetectLog, "set_frame", removing)
    result = invoke("detect", walk / "walk.mcap", "-o", folder / "walk.rrd", "--methods", "linear")
    assert_refused(result, 4, "walk.rrd", "was removed while it was written")
    assert not folder.exists()


@pytest.fixture
def full_disk(tmp_path):
    """A tmpfs of 64 KiB mounted at ``tmp_path/full`` (root only); unmounted afterwards."""
    folder = tmp_path / "full"
    folder.mkdir()
    if not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a full disk needs root to mount a small tmpfs")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)],
                             capture_output=True, text=True, check=False)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip() or mounted.returncode}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], capture_output=True, check=False)


def test_a_full_disk_is_an_error_the_partial_file_is_removed_and_the_old_file_kept(full_disk):
    target = full_disk / "x.rrd"
    target.write_bytes(b"the previous report")
    logged = 0
    with (pytest.raises(RecordingWriteError, match=f"cannot write {target}: the disk is full"),
          recording_file(target, overwrite=True) as rec):
        for index in range(400):  # 120 kB of noise a frame: a few fill the 64 KiB disk
            log_images(rec, 1)
            logged = index + 1
            time.sleep(0.01)  # Rerun flushes on its own clock; give the copy thread its turn
    assert logged < 400  # the failure was seen while logging, not only at the end
    assert sorted(os.listdir(full_disk)) == ["x.rrd"] and target.read_bytes() == b"the previous report"
    assert rerun_log._PIPES == {}


@pytest.mark.parametrize("command", ["detect", "compare"])
def test_detect_and_compare_on_a_full_disk_end_with_an_error_line(walk, full_disk, command):
    out = full_disk / "report.rrd"
    if command == "detect":
        result = invoke("detect", walk / "walk.mcap", "-o", out, "--methods", "linear")
    else:
        result = compare(walk, "-o", out)
    assert_refused(result, 4, str(out), "the disk is full")
    assert os.listdir(full_disk) == []

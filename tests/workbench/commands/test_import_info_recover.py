"""workbench import kitti, info and recover."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from tests.conftest import data_path
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.cli import app
from workbench.store.session import SessionReader

from tests.workbench.kitti_layout import make_kitti

runner = CliRunner()


def _import(tmp_path, *extra):
    return runner.invoke(
        app,
        ["import", "kitti", str(tmp_path / "kitti"), "-o", str(tmp_path / "k.mcap"), "--annotations", str(tmp_path / "ann"), *extra],
    )


def test_import_writes_the_session_and_its_ground_truth(tmp_path):
    make_kitti(tmp_path / "kitti")
    result = _import(tmp_path)
    assert result.exit_code == 0, result.output
    assert "3 frames of 100x48" in result.output and "3 ground-truth masks imported" in result.output
    with SessionReader(tmp_path / "k.mcap") as reader:
        assert reader.complete
        frames = list(reader.frames())
        assert [f.index for f in frames] == [0, 1, 2]
        assert [f.source_name for f in frames] == ["um_000000", "um_000001", "umm_000000"]  # file-name order
        assert frames[0].left.shape[:2] == (48, 100)
        assert reader.calibration.focal_px == pytest.approx(721.5377)
        assert reader.calibration.baseline_m == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-6)
    store = AnnotationStore(tmp_path / "ann", "k")
    records = store.frames()
    assert [r.status for r in records] == [FrameStatus.IMPORTED] * 3
    assert [r.source_name for r in records] == ["um_000000", "um_000001", "umm_000000"]
    mask = store.read_mask(1)
    assert mask.shape == (48, 100)
    assert np.all(mask[30:] == 1) and np.all(mask[5:20, 10:] == 0) and np.all(mask[:4, :4] == 255)


def test_import_keeps_the_files_bytes(tmp_path):
    make_kitti(tmp_path / "kitti")
    assert _import(tmp_path).exit_code == 0
    with SessionReader(tmp_path / "k.mcap") as reader:
        first = next(reader.frames(decode=False))
    assert first.left.data == (tmp_path / "kitti/training/image_2/um_000000.jpg").read_bytes()
    assert first.right.data == (tmp_path / "kitti/training/image_3/um_000000.jpg").read_bytes()


def test_import_without_ground_truth_or_calibration(tmp_path):
    make_kitti(tmp_path / "kitti", truth=False)
    shutil.rmtree(tmp_path / "kitti/training/calib")
    result = _import(tmp_path)
    assert result.exit_code == 0, result.output
    assert "no calibration" in result.output and "ground-truth" not in result.output
    with SessionReader(tmp_path / "k.mcap") as reader:
        assert reader.calibration is None


def test_import_refuses_an_existing_output_and_a_wrong_layout(tmp_path):
    make_kitti(tmp_path / "kitti")
    assert _import(tmp_path).exit_code == 0
    before = (tmp_path / "k.mcap").read_bytes()
    again = _import(tmp_path)
    assert again.exit_code != 0 and "--overwrite" in again.output and "Traceback" not in again.output
    assert (tmp_path / "k.mcap").read_bytes() == before
    assert _import(tmp_path, "--overwrite").exit_code == 0
    wrong = runner.invoke(app, ["import", "kitti", str(tmp_path), "-o", str(tmp_path / "x.mcap")])
    assert wrong.exit_code == 3 and "image_2" in wrong.output


def test_import_refuses_a_mismatched_ground_truth(tmp_path):
    make_kitti(tmp_path / "kitti")
    import cv2

    cv2.imwrite(str(tmp_path / "kitti/training/gt_image_2/um_road_000001.png"), np.zeros((10, 10, 3), np.uint8))
    result = _import(tmp_path)
    assert result.exit_code == 3 and "um_road_000001.png" in result.output
    assert not (tmp_path / "k.mcap").exists()


def test_info_reports_frames_calibration_and_completeness(tmp_path):
    make_kitti(tmp_path / "kitti")
    assert _import(tmp_path).exit_code == 0
    result = runner.invoke(app, ["info", str(tmp_path / "k.mcap")])
    assert result.exit_code == 0, result.output
    for text in ("frames", "3", "100x48", "721.54", "baseline", "complete"):
        assert text in result.output


def test_info_and_recover_on_a_truncated_file(tmp_path):
    make_kitti(tmp_path / "kitti", names=tuple(f"um_{i:06d}" for i in range(40)))
    assert _import(tmp_path, "--fps", "10").exit_code == 0
    data = (tmp_path / "k.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    info = runner.invoke(app, ["info", str(cut)])
    assert info.exit_code == 0 and "INCOMPLETE" in info.output
    result = runner.invoke(app, ["recover", str(cut), "-o", str(tmp_path / "fixed.mcap")])
    assert result.exit_code == 0, result.output
    with SessionReader(tmp_path / "fixed.mcap") as reader:
        assert reader.complete
        n = sum(1 for _ in reader.frames(decode=False))
    assert 0 < n < 40 and f"recovered {n} frames" in result.output


def _kitti_session(tmp_path, n_frames: int):
    """An imported session of `n_frames` at 10 fps: chunks of a second, 10 frames each."""
    make_kitti(tmp_path / "kitti", names=tuple(f"um_{i:06d}" for i in range(n_frames)))
    assert _import(tmp_path, "--fps", "10").exit_code == 0
    return tmp_path / "k.mcap"


def _chunks(path):
    with open(path, "rb") as file:
        return sorted(make_reader(file).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def test_recover_goes_around_a_damaged_chunk_and_names_the_frames_lost(tmp_path):
    path = _kitti_session(tmp_path, 40)
    chunks = _chunks(path)
    assert len(chunks) >= 3
    middle = chunks[1]
    data = bytearray(path.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length // 2] ^= 0x10  # one flipped bit in an image
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with SessionReader(path) as reader:
        originals = {f.index: f for f in reader.frames(decode=False)}
        source_id = reader.session_id
    lost = [i for i, f in originals.items() if middle.message_start_time <= f.left_time_ns <= middle.message_end_time]
    assert lost == list(range(lost[0], lost[-1] + 1)) and 0 < lost[0] and lost[-1] < 39

    info = runner.invoke(app, ["info", str(damaged)])
    assert info.exit_code == 4 and "Traceback" not in info.output
    assert f"is damaged: the chunk at byte {middle.chunk_start_offset}" in info.output
    assert "workbench recover" in info.output
    result = runner.invoke(app, ["recover", str(damaged), "-o", str(tmp_path / "fixed.mcap")])
    assert result.exit_code == 0, result.output
    assert "(damaged)" in result.output and f"recovered {40 - len(lost)} frames" in result.output
    assert f"lost frames {lost[0]}-{lost[-1]} (1 damaged chunk)" in result.output
    with SessionReader(tmp_path / "fixed.mcap") as fixed:
        assert fixed.complete and fixed.session_id == source_id
        frames = list(fixed.frames(decode=False))
    assert [f.index for f in frames] == [i for i in range(40) if i not in lost]
    for frame in frames:
        original = originals[frame.index]
        assert (frame.left, frame.right, frame.source_name) == (original.left, original.right, original.source_name)


def test_recover_of_a_partial_without_a_whole_chunk_fails_and_writes_nothing(tmp_path):
    path = _kitti_session(tmp_path, 3)
    first = _chunks(path)[0]
    crash = tmp_path / "crash"
    crash.mkdir()
    partial = crash / "k.mcap.partial"
    partial.write_bytes(path.read_bytes()[: first.chunk_start_offset + first.chunk_length - 1])
    result = runner.invoke(app, ["recover", str(partial), "-o", str(crash / "k.mcap")])
    assert result.exit_code == 4, result.output
    assert "error: no complete frame can be recovered" in result.output and "nothing was written" in result.output
    assert "Traceback" not in result.output
    assert sorted(p.name for p in crash.iterdir()) == ["k.mcap.partial"]


def test_recover_refuses_to_write_onto_its_source(tmp_path):
    path = _kitti_session(tmp_path, 3)
    before = path.read_bytes()
    result = runner.invoke(app, ["recover", str(path), "-o", str(path), "--overwrite"])
    assert result.exit_code == 4 and "is also an input" in result.output and "Traceback" not in result.output
    assert path.read_bytes() == before
    partial = tmp_path / "k.mcap.partial"  # a file cut short onto its own session name: allowed
    partial.write_bytes(before[: _chunks(path)[0].chunk_start_offset + _chunks(path)[0].chunk_length + 10])
    result = runner.invoke(app, ["recover", str(partial), "-o", str(path), "--overwrite"])
    assert result.exit_code == 0, result.output
    assert "recovered 3 frames" in result.output


def test_info_on_garbage_is_one_clear_message(tmp_path):
    garbage = tmp_path / "g.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    result = runner.invoke(app, ["info", str(garbage)])
    assert result.exit_code != 0 and "not a workbench session" in result.output and "Traceback" not in result.output
    missing = runner.invoke(app, ["info", str(tmp_path / "none.mcap")])
    assert missing.exit_code != 0 and "none.mcap" in missing.output


def test_every_rig_of_a_mixed_folder_becomes_a_session_of_its_own(tmp_path):
    make_kitti(tmp_path / "kitti", names=("um_000000", "um_000001"))
    make_kitti(tmp_path / "kitti", names=("umm_000000",), shape=(40, 90))  # a second rig, another size
    result = _import(tmp_path)
    assert result.exit_code == 0, result.output
    second = tmp_path / "k-90x40.mcap"
    assert f"{tmp_path / 'k.mcap'}: 2 frames of 100x48" in result.output
    assert f"{second}: 1 frames of 90x40" in result.output or f"{second}: 1 frame of 90x40" in result.output
    assert SessionReader(second).info.image_shape == (40, 90)
    assert [r.index for r in AnnotationStore.for_session(tmp_path / "ann", second).frames()] == [0]
    assert [r.index for r in AnnotationStore.for_session(tmp_path / "ann", tmp_path / "k.mcap").frames()] == [0, 1]
    again = _import(tmp_path)  # both sessions exist now: refused before anything is written
    assert again.exit_code == 4 and "exists" in again.output and "Traceback" not in again.output


def test_import_the_real_kitti_training_frames(tmp_path):
    root = data_path("kitti_road_train")
    result = runner.invoke(app, ["import", "kitti", str(root), "-o", str(tmp_path / "kitti.mcap"), "--annotations", str(tmp_path / "ann")])
    assert result.exit_code == 0, result.output
    # um_000087 and um_000092 are 1226x370 from another rig: a session of their own, masks alongside.
    assert "28 frames of 1242x375" in result.output and "28 ground-truth masks imported" in result.output
    second = tmp_path / "kitti-1226x370.mcap"
    assert f"{second}: 2 frames of 1226x370" in result.output and "2 ground-truth masks imported" in result.output
    assert "2 rigs, one session each" in result.output
    assert [f.source_name for f in SessionReader(second).frames(decode=False)] == ["um_000087", "um_000092"]
    assert SessionReader(second).calibration.focal_px == pytest.approx(707.0912, abs=1e-3)
    for path in (tmp_path / "kitti.mcap", second):
        store = AnnotationStore.for_session(tmp_path / "ann", path)
        road = np.mean([np.mean(store.read_mask(r.index) == 1) for r in store.frames()])
        assert 0.1 < road < 0.5  # road covers a plausible part of the image

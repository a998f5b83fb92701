"""``workbench record``: sessions from videos, folders and the synthetic walk; bad input; stops, kills, full disks."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from freepath import synthetic
from freepath.stereo import StereoCalibration
from tests.workbench.capture.test_sources import SHAPE, avi_packets, jpeg_folders, mjpg_pair, textures, write_mjpg
from workbench import cli
from workbench.commands import record as record_module
from workbench.store.calibration_file import write_calibration
from workbench.store.session import PARTIAL_SUFFIX, SessionReader, recover
from workbench.capture.sources import SourcePair, StereoSource

REPO = Path(__file__).resolve().parents[3]


# A child process that runs the command line it is given.
_CHILD = """
from workbench import cli
cli.app()
"""

runner = CliRunner()


def run(*args: str):
    return runner.invoke(cli.app, ["record", *map(str, args)])


def frames_of(path: Path, *, decode: bool = False) -> list:
    with SessionReader(path) as reader:
        return list(reader.frames(decode=decode))


def _clean_failure(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    for word in words:
        assert word in result.output, result.output
    assert "Traceback" not in result.output


# --------------------------------------------------------------------------- what gets recorded


def test_mjpg_videos_are_recorded_byte_for_byte(tmp_path):
    left, right = mjpg_pair(tmp_path)
    out = tmp_path / "walk.mcap"
    result = run("-o", out, "--source", f"video:{left},{right}")
    assert result.exit_code == 0, result.output
    assert f"{out}: 6 frames" in result.output and "0 dropped" in result.output and "MB" in result.output
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 6
        assert reader.info.image_shape == SHAPE and reader.info.fps == 30.0 and reader.info.pixel_format == "MJPG"
        assert reader.info.devices == (str(left), str(right))
    frames = frames_of(out)
    assert [f.left.data for f in frames] == avi_packets(left)
    assert [f.right.data for f in frames] == avi_packets(right)
    times = [f.left_time_ns for f in frames]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert not Path(str(out) + PARTIAL_SUFFIX).exists()


def test_jpeg_folders_are_recorded_with_their_names(tmp_path):
    left, right = jpeg_folders(tmp_path, n=3)
    out = tmp_path / "folders.mcap"
    result = run("-o", out, "--source", f"images:{left},{right}", "--fps", "5")
    assert result.exit_code == 0, result.output
    frames = frames_of(out)
    assert [f.source_name for f in frames] == ["frame1", "frame2", "frame3"]
    assert frames[2].left.data == (left / "frame3.jpg").read_bytes()
    assert frames[2].right.data == (right / "frame3.jpg").read_bytes()
    assert frames[1].left_time_ns - frames[0].left_time_ns == 200_000_000


def test_synthetic_is_recorded_losslessly_the_right_way_round(tmp_path):
    out = tmp_path / "synthetic.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "3", "--format", "png")
    assert result.exit_code == 0, result.output
    frames = frames_of(out, decode=True)
    walk = synthetic.walk(synthetic.default_world(), synthetic.Rig(shape=SHAPE), 3, supersample=1)
    for frame, truth in zip(frames, walk):
        np.testing.assert_array_equal(frame.left, truth.left)
        np.testing.assert_array_equal(frame.right, truth.right)
    with SessionReader(out) as reader:
        assert reader.info.rig == "synthetic" and reader.info.image_shape == SHAPE


def test_side_by_side_video_is_split(tmp_path):
    path = write_mjpg(tmp_path / "sbs.avi", textures(2, seed=7, shape=(96, 320)))
    out = tmp_path / "sbs.mcap"
    result = run("-o", out, "--source", f"sbs:{path}", "--format", "png")
    assert result.exit_code == 0, result.output
    frames = frames_of(out, decode=True)
    decoded = cv2.VideoCapture(str(path)).read()[1]
    assert len(frames) == 2 and frames[0].left.shape == (96, 160, 3)
    np.testing.assert_array_equal(frames[0].left, decoded[:, :160])
    np.testing.assert_array_equal(frames[0].right, decoded[:, 160:])


def test_duration_is_counted_in_capture_time(tmp_path):
    out = tmp_path / "half.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--fps", "10", "--duration", "0.5")
    assert result.exit_code == 0, result.output
    assert len(frames_of(out)) == 5 and "0.50 s" in result.output


def test_frames_limit(tmp_path):
    left, right = mjpg_pair(tmp_path)
    out = tmp_path / "two.mcap"
    assert run("-o", out, "--source", f"video:{left},{right}", "--count", "2").exit_code == 0
    assert len(frames_of(out)) == 2


def test_the_calibration_is_stored(tmp_path):
    calibration = StereoCalibration(
        K1=[[100, 0, 80], [0, 100, 48], [0, 0, 1]], D1=np.zeros(5), K2=[[100, 0, 80], [0, 100, 48], [0, 0, 1]],
        D2=np.zeros(5), R=np.eye(3), T=[-0.12, 0, 0], image_shape=SHAPE,
    )
    calib = write_calibration(tmp_path / "rig.yml", calibration, rms_px=0.3)
    out = tmp_path / "calibrated.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "1", "--calibration", calib)
    assert result.exit_code == 0, result.output
    with SessionReader(out) as reader:
        assert reader.calibration.baseline_m == pytest.approx(0.12) and reader.calibration_rms_px == pytest.approx(0.3)
    result = run("-o", tmp_path / "other.mcap", "--source", "synthetic", "--size", "320x240", "--calibration", calib)
    _clean_failure(result, 3, "is for 160x96 images, the source delivers 320x240")
    assert not (tmp_path / "other.mcap").exists() and not (tmp_path / f"other.mcap{PARTIAL_SUFFIX}").exists()


# --------------------------------------------------------------------------- bad input


def test_duration_and_frames_together_is_a_usage_error(tmp_path):
    result = run("-o", tmp_path / "x.mcap", "--source", "synthetic", "--duration", "1", "--count", "3")
    _clean_failure(result, 2, "--duration/--count", "not both")


def test_unknown_scheme_lists_the_schemes(tmp_path):
    result = run("-o", tmp_path / "x.mcap", "--source", "webcam:0")
    _clean_failure(result, 2, "--source", "v4l2:", "sbs:", "video:", "images:", "synthetic")
    assert list(tmp_path.iterdir()) == []


def test_missing_devices_are_one_clear_message_and_no_file(tmp_path):
    result = run("-o", tmp_path / "cam.mcap", "--source", "v4l2:/dev/video98,/dev/video99")
    _clean_failure(result, 4, "no such device: /dev/video98, /dev/video99")
    assert list(tmp_path.iterdir()) == []


def test_a_missing_video_file_is_named(tmp_path):
    left, _ = mjpg_pair(tmp_path)
    result = run("-o", tmp_path / "x.mcap", "--source", f"video:{left},{tmp_path / 'gone.avi'}")
    _clean_failure(result, 4, "no such video file", "gone.avi")
    assert not (tmp_path / "x.mcap").exists()


def test_a_malformed_size_is_a_usage_error(tmp_path):
    _clean_failure(run("-o", tmp_path / "x.mcap", "--source", "synthetic", "--size", "640by480"), 2, "COLSxROWS")


def test_an_existing_session_is_refused_after_the_source_is_checked(tmp_path):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"precious")
    result = run("-o", out, "--source", "v4l2:/dev/video98,/dev/video99")  # a wrong input is reported as such
    _clean_failure(result, 4, "no such device", "/dev/video98")
    assert out.read_bytes() == b"precious"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "2")
    _clean_failure(result, 4, "keep.mcap exists", "--overwrite")
    assert out.read_bytes() == b"precious"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "2", "--overwrite")
    assert result.exit_code == 0, result.output
    assert len(frames_of(out)) == 2


def test_an_unfinished_recording_is_not_overwritten(tmp_path):
    out = tmp_path / "crashed.mcap"
    partial = Path(str(out) + PARTIAL_SUFFIX)
    partial.write_bytes(b"frames of a crash")
    result = run("-o", out, "--source", "synthetic", "--count", "1")
    _clean_failure(result, 4, "crashed.mcap.partial exists", "workbench recover")
    assert partial.read_bytes() == b"frames of a crash"


def test_a_missing_output_folder_is_created(tmp_path):
    out = tmp_path / "new" / "deeper" / "x.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "1")
    assert result.exit_code == 0, result.output
    assert out.is_file()


@pytest.mark.parametrize("where", ["file as folder", "read-only folder"])
def test_an_unwritable_destination_is_named(tmp_path, where):
    if where == "file as folder":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "x.mcap"
    else:
        out = Path("/sys/workbench-test.mcap")
        if not Path("/sys").is_dir():
            pytest.skip("needs /sys, a folder that refuses new files even to root")
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "1")
    _clean_failure(result, 4, "cannot write", "cannot be created or written")
    assert not out.exists()


def test_a_shorter_right_video_stops_with_a_message_and_a_complete_file(tmp_path):
    left, right = mjpg_pair(tmp_path, n_left=6, n_right=4)
    out = tmp_path / "cut.mcap"
    result = run("-o", out, "--source", f"video:{left},{right}")
    _clean_failure(result, 4, "right video", "stopped delivering frames after 4", f"{out}: 4 frames")
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 4
    assert [f.right.data for f in frames_of(out)] == avi_packets(right)


def test_a_source_failing_at_its_first_pair_leaves_no_file(tmp_path):
    left, right = jpeg_folders(tmp_path, n=3)
    (right / "frame1.jpg").write_bytes(b"garbage")
    out = tmp_path / "never.mcap"
    _clean_failure(run("-o", out, "--source", f"images:{left},{right}"), 4, "frame1.jpg is not a JPG image")
    assert not out.exists() and not Path(str(out) + PARTIAL_SUFFIX).exists()


def test_a_broken_image_midway_keeps_the_frames_before_it(tmp_path):
    left, right = jpeg_folders(tmp_path, n=3)
    (left / "frame3.jpg").write_bytes(b"garbage")
    out = tmp_path / "midway.mcap"
    _clean_failure(run("-o", out, "--source", f"images:{left},{right}"), 4, "frame3.jpg is not a JPG image", "2 frames")
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 2


class _InterruptedSource(StereoSource):
    """Three synthetic-like pairs, then a KeyboardInterrupt from inside the source (as from a blocking grab)."""

    image_shape, fps, pixel_format, devices = SHAPE, 30.0, "MONO8", ()

    def open(self) -> None:
        self.start_time_ns = 1_000_000_000

    def pairs(self):
        for index in range(3):
            image = np.full(SHAPE, 40 * index, np.uint8)
            time_ns = self.start_time_ns + index * 33_000_000
            yield SourcePair(image, image, time_ns, time_ns)
        raise KeyboardInterrupt


class _EmptySource(_InterruptedSource):
    def pairs(self):
        return iter(())


def test_a_source_without_frames_is_an_error_and_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(record_module, "open_source", lambda *args, **kwargs: _EmptySource())
    out = tmp_path / "empty.mcap"
    _clean_failure(run("-o", out, "--source", "synthetic"), 4, "delivered no frames")
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_inside_the_source_still_finishes_the_file(tmp_path, monkeypatch):
    monkeypatch.setattr(record_module, "open_source", lambda *args, **kwargs: _InterruptedSource())
    out = tmp_path / "interrupted.mcap"
    result = run("-o", out, "--source", "synthetic")
    assert result.exit_code == 0, result.output
    assert "3 frames" in result.output and "stopped by Ctrl-C" in result.output
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 3


# --------------------------------------------------------------------------- signals, kills and a full disk, in a child


@contextmanager
def _child(out: Path, *extra: str, preexec_fn=None):
    """``workbench record -o OUT EXTRA...`` in a child process, killed on the way out if still running."""
    command = [sys.executable, "-c", _CHILD, "record", "-o", str(out), *extra]
    process = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn
    )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def _wait_for_frames(process: subprocess.Popen, partial: Path) -> None:
    """Until the child has written its first chunk (the partial file grows past its head); fails if it died."""
    deadline = time.monotonic() + 60
    while not (partial.exists() and partial.stat().st_size > 20_000):
        if process.poll() is not None:
            pytest.fail(f"the recorder ended early ({process.returncode}): {process.communicate()}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("the recorder wrote no chunk within 60 s")
        time.sleep(0.05)


def _finish(process: subprocess.Popen, timeout_s: float = 60) -> tuple[str, str]:
    """The child's output once it has ended; a child that does not end is killed and the test fails."""
    try:
        return process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        stdout, stderr = process.communicate()
        pytest.fail(f"the recorder did not end within {timeout_s} s: {stdout} {stderr}")


LIVE_SYNTHETIC = ("--source", "synthetic", "--size", "160x96", "--fps", "30", "--realtime")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_ctrl_c_finish_the_file(tmp_path, signum):
    out = tmp_path / "live.mcap"
    with _child(out, *LIVE_SYNTHETIC) as process:
        _wait_for_frames(process, Path(str(out) + PARTIAL_SUFFIX))
        time.sleep(1.0)  # about 2 s of recording in all
        process.send_signal(signum)
        stdout, stderr = _finish(process)
    assert process.returncode == 0, stderr
    name = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
    assert f"stopped by {name}" in stdout and "Traceback" not in stderr
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count >= 2
        frames = list(reader.frames(decode=False))
    assert [f.index for f in frames] == list(range(reader.info.frame_count))
    assert all(b.left_time_ns > a.left_time_ns for a, b in zip(frames, frames[1:]))
    assert not Path(str(out) + PARTIAL_SUFFIX).exists()


def test_sigkill_leaves_a_partial_file_that_recovers_all_but_the_last_second(tmp_path):
    out = tmp_path / "killed.mcap"
    partial = Path(str(out) + PARTIAL_SUFFIX)
    with _child(out, *LIVE_SYNTHETIC) as process:
        _wait_for_frames(process, partial)
        time.sleep(1.8)  # the open chunk is then about 0.8 s old: most of the loss bound is used
        assert process.poll() is None, _finish(process)
        kill_ns = time.time_ns()
        process.kill()
        _finish(process)
    assert partial.exists() and not out.exists()
    report = recover(partial, tmp_path / "recovered.mcap")
    assert not report.complete_source and report.frames > 0
    # Every frame stamped more than 1 s before the kill is back. Margin 250 ms: the open chunk
    # spans < 1 s and ends at the last frame written, which trails the kill by the frame being
    # rendered and encoded (one 33 ms period), plus scheduling and fsync on a loaded machine.
    assert report.last_time_ns >= kill_ns - 1_000_000_000 - 250_000_000
    frames = frames_of(tmp_path / "recovered.mcap")
    assert [f.index for f in frames] == list(range(report.frames))  # no frame missing before the last one


def test_a_full_disk_is_one_clear_message_and_keeps_the_frames_written(tmp_path):
    import resource

    def small_file_limit() -> None:
        # A file system that refuses to grow the file (EFBIG) stands in for a full disk (ENOSPC).
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1_000_000, 1_000_000))  # about three 1-s chunks

    out = tmp_path / "full.mcap"
    with _child(out, "--source", "synthetic", "--size", "160x96", preexec_fn=small_file_limit) as process:
        stdout, stderr = _finish(process, timeout_s=120)
    assert process.returncode == 4, (stdout, stderr)
    assert "error: cannot write" in stderr and "Traceback" not in stderr
    assert "frames written so far are in" in stderr
    assert not out.exists()
    report = recover(Path(str(out) + PARTIAL_SUFFIX), tmp_path / "saved.mcap")
    assert report.frames > 0


def test_a_synthetic_recording_carries_the_rigs_exact_calibration(tmp_path):
    out = tmp_path / "walk.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "160x96", "--count", "2")
    assert result.exit_code == 0, result.output
    rig = synthetic.Rig(shape=(96, 160))
    with SessionReader(out) as reader:
        calib = reader.calibration
    assert calib.image_shape == (96, 160)
    assert calib.baseline_m == pytest.approx(rig.baseline_m)
    assert calib.focal_px == pytest.approx(rig.focal_px)
    # Rectifying an ideal rig changes nothing: its projection is the rig's own.
    np.testing.assert_allclose(calib.P1[:, :3], rig.camera_matrix(), atol=1e-9)
    assert calib.P2[0, 3] == pytest.approx(-rig.focal_px * rig.baseline_m)

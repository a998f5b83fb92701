"""The overlapped pipeline: the products and the recording of the serial run, in order; errors and early stops."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

import freepath
from freepath import detectors as registry
from freepath.result import DetectionResult
from freepath.rig import calibration_rig_params
from freepath.stereo import StereoParams, rectification_maps
from freepath.tracking import Tracker
from tests.workbench.commands.test_detect import rig_calibration, write_walk
from workbench import cli
from workbench.pipeline import MethodSpec, Pipeline, stream
from workbench.store.session import SessionReader
from freepath import synthetic

METHODS = ("fuzzy", "linear", "vdisparity", "ransac", MethodSpec("fuzzy:denoise", "fuzzy", denoise=True))
SHAPE = (120, 168)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return write_walk(tmp_path_factory.mktemp("stream") / "walk.mcap", n_frames=7, shape=SHAPE)


def pipeline_for(methods=METHODS) -> Pipeline:
    calib = rig_calibration(synthetic.Rig(shape=SHAPE))
    return Pipeline(maps=rectification_maps(calib), stereo=StereoParams(num_disparities=32), methods=methods,
                    params=calibration_rig_params(calib, height_m=synthetic.Rig(shape=SHAPE).height_m, num_disparities=32))


def _same_products(a, b) -> None:
    for field in ("left", "right", "disparity", "kept"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.labels == b.labels
    for ra, rb in zip(a.results, b.results):
        np.testing.assert_array_equal(ra.certainty, rb.certainty)
        np.testing.assert_array_equal(ra.free, rb.free)


def test_overlapped_products_are_the_serial_ones_in_order(session):
    pipeline = pipeline_for()
    serial = list(stream(SessionReader(session).frames(), pipeline, tracker=Tracker(), overlap=False))
    overlapped = list(stream(SessionReader(session).frames(), pipeline, tracker=Tracker(), overlap=True))
    assert [s.frame.index for s in overlapped] == [s.frame.index for s in serial] == list(range(7))
    for a, b in zip(serial, overlapped):
        _same_products(a.products, b.products)
        assert b.read_ms >= 0.0


class _Uneven:
    """A detector whose time varies from frame to frame and which counts its calls, to shake the order."""

    def __init__(self) -> None:
        self.calls = 0
        self.rng = np.random.default_rng(3)

    def __call__(self, disparity, *, params=None, image=None) -> DetectionResult:
        self.calls += 1
        time.sleep(float(self.rng.uniform(0.0, 0.02)))
        # the frame's own value, so that a reordering shows in the certainty
        value = np.float32(np.nanmean(disparity) % 1.0)
        certainty = np.full(disparity.shape, value, dtype=np.float32)
        return DetectionResult(method="uneven", certainty=certainty, free=certainty > 0.5, roi=np.ones(disparity.shape, bool))


@pytest.fixture
def uneven():
    function = _Uneven()
    registry.register(registry.Method("uneven", function, freepath.DenoiseParams, "test", "test"))
    yield function
    registry.unregister("uneven")


def test_uneven_stage_times_keep_the_frame_order(session, uneven):
    pipeline = pipeline_for(("uneven",))
    out = list(stream(SessionReader(session).frames(), pipeline))
    serial = list(stream(SessionReader(session).frames(), pipeline, overlap=False))
    assert [s.frame.index for s in out] == list(range(7))
    for a, b in zip(serial, out):
        _same_products(a.products, b.products)


class _FailsOn:
    def __init__(self, frame_value_calls: int) -> None:
        self.calls, self.fail_at = 0, frame_value_calls

    def __call__(self, disparity, *, params=None, image=None):
        self.calls += 1
        if self.calls == self.fail_at:
            raise freepath.InvalidInputError("disparity", "a map this test accepts", "frame 3")
        return DetectionResult(method="failing", certainty=np.zeros(disparity.shape, np.float32), free=np.zeros(disparity.shape, bool),
                               roi=np.ones(disparity.shape, bool))


def test_a_stage_s_error_is_raised_in_the_caller_after_the_frames_before_it(session):
    failing = _FailsOn(3)
    registry.register(registry.Method("failing", failing, freepath.DenoiseParams, "test", "test"))
    try:
        seen = []
        with pytest.raises(freepath.InvalidInputError, match="frame 3"):
            for item in stream(SessionReader(session).frames(), pipeline_for(("failing",))):
                seen.append(item.frame.index)
        assert seen == [0, 1]
    finally:
        registry.unregister("failing")
    _no_stage_threads_left()


def test_a_reading_error_is_raised_in_the_caller(session):
    def frames():
        reader = SessionReader(session).frames()
        yield next(reader)
        raise OSError("the disk went away")

    with pytest.raises(OSError, match="disk went away"):
        list(stream(frames(), pipeline_for(("fuzzy",))))
    _no_stage_threads_left()


def test_stopping_early_stops_every_stage(session, uneven):
    items = stream(SessionReader(session).frames(), pipeline_for(("uneven",)))
    first = next(items)
    assert first.frame.index == 0
    items.close()
    _no_stage_threads_left()
    assert uneven.calls < 7  # the stages did not run on to the end


def _no_stage_threads_left() -> None:
    deadline = time.monotonic() + 10.0
    while any(t.name.startswith("pipeline-") for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("pipeline-")]


# -- the command -------------------------------------------------------------------------------------


def _contents(path):
    """Every temporal cell of the recording but the stage timings, by (entity, component, frame), as bytes."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static or chunk.entity_path.startswith("/timing"):
            continue
        batch = chunk.to_record_batch()
        frames = batch.column("frame").to_pylist()
        for name in batch.schema.names:
            if ":" not in name or name.startswith("rerun.") or name in ("frame", "capture_time", "log_time"):
                continue
            for frame, cell in zip(frames, batch.column(name).to_pylist()):
                out[(chunk.entity_path, name, frame)] = repr(cell)
    return out


def test_detect_overlapped_writes_what_serial_writes(session, tmp_path):
    runner = CliRunner()
    methods = "fuzzy,linear,vdisparity,ransac"
    serial, overlapped = tmp_path / "serial.rrd", tmp_path / "overlapped.rrd"
    done = runner.invoke(cli.app, ["detect", str(session), "-o", str(serial), "--methods", methods, "--serial"])
    assert done.exit_code == 0, done.output
    done = runner.invoke(cli.app, ["detect", str(session), "-o", str(overlapped), "--methods", methods])
    assert done.exit_code == 0, done.output
    a, b = _contents(serial), _contents(overlapped)
    assert len(a) > 7 * 8 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_ctrl_c_during_an_overlapped_detect_keeps_the_existing_output_and_leaves_nothing(tmp_path):
    """A real SIGINT to the command while its stage threads run: exit 130, one message, the old output as it was."""
    import os
    import signal
    import subprocess
    import sys

    session = write_walk(tmp_path / "long.mcap", n_frames=40, shape=(240, 330))
    folder = tmp_path / "out"
    folder.mkdir()
    out = folder / "walk.rrd"
    out.write_bytes(b"the reviewed recording")
    script = "import sys; from workbench.cli import main; sys.argv[0] = 'workbench'; main()"
    process = subprocess.Popen(
        [sys.executable, "-c", script, "detect", str(session), "-o", str(out), "--overwrite",
         "--methods", "fuzzy,linear,vdisparity,ransac"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )
    try:
        for _ in range(1200):  # up to about 60 s for the run to start writing its temporary file
            if process.poll() is not None or len(list(folder.iterdir())) > 1:
                break
            time.sleep(0.05)
        assert process.poll() is None, "the run ended before it could be interrupted"
        time.sleep(0.5)  # frames in flight in every stage
        os.kill(process.pid, signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    assert process.returncode == 130, stdout + stderr
    assert "interrupted" in stdout + stderr and "Traceback" not in stdout + stderr
    assert out.read_bytes() == b"the reviewed recording"
    assert [p.name for p in folder.iterdir()] == ["walk.rrd"]

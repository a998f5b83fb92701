"""``workbench tune --workers N``: the same parameter file and figures as a serial run; a chunk that fails on bad
data is named and nothing is written; the engine flags checked before any work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from freepath import synthetic
from tests.workbench.commands.test_compare import COMMON, SHAPE, START_NS
from tests.workbench.commands.test_detect import rig_calibration
from tests.workbench.commands.test_tune import N_FRAMES, POOR, run, walk  # noqa: F401 - walk: the fixture
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.store.session import EncodedImage, ImageFormat, SessionInfo, SessionWriter

METHODS = "ransac,linear:denoise"




def tune_on(folder: Path, name: str, *engine: object):
    """A short tune of two methods (one on the denoised disparity) into `folder`/`name`/."""
    out = folder / name
    out.mkdir()
    result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", METHODS, "--objective", "pacc",
                 "--params", folder / "poor.json", "--max-rounds", 1, "--widen-steps", 2,
                 "-o", out / "tuned.json", "--report", out / "record.json", *engine, *COMMON)
    assert result.exit_code == 0, result.output
    return result, out


@pytest.fixture(scope="module")
def runs(walk):
    return {"serial": tune_on(walk, "serial"), "local": tune_on(walk, "local", "--workers", 2)}


def figures(out: Path) -> tuple[dict, dict]:
    """The report without its run record and the file name it names; and the run record."""
    document = json.loads((out / "record.json").read_text())
    run_record = document.pop("run")
    document.pop("params_file")
    return document, run_record


def test_two_workers_write_the_serial_parameter_file_byte_for_byte(runs):
    (_, serial), (_, local) = runs["serial"], runs["local"]
    assert (local / "tuned.json").read_bytes() == (serial / "tuned.json").read_bytes()
    written = json.loads((serial / "tuned.json").read_text())["methods"]
    assert set(written) == {"ransac", "linear"} and written["ransac"]["threshold_px"] < 5.0  # the descent moved


def test_two_workers_give_the_serial_figures_and_a_run_record_apart(runs):
    (serial_result, serial), (local_result, local) = runs["serial"], runs["local"]
    serial_figures, serial_run = figures(serial)
    local_figures, local_run = figures(local)
    assert local_figures == serial_figures
    assert set(serial_figures["methods"]) == {"ransac", "linear:denoise"}
    assert serial_figures["methods"]["ransac"]["evaluations"] > 1
    assert (serial_run["engine"], serial_run["workers"]) == ("serial", 1)
    assert (local_run["engine"], local_run["workers"]) == ("local", 2) and local_run["chunks"] >= 2
    assert all(r["wall_time_s"] > 0 for r in (serial_run, local_run))
    assert "on 2 Dask worker(s)" in local_result.output and "Dask worker" not in serial_result.output
    # the per-round lines and the tables are the same too
    lines = lambda text: [line for line in text.splitlines() if " round " in line]  # noqa: E731
    assert lines(local_result.output) == lines(serial_result.output) and lines(serial_result.output)


# -- a chunk that fails on bad data --------------------------------------------------------------


BAD_FRAME = 3


@pytest.fixture(scope="module")
def damaged(tmp_path_factory):
    """A session whose frame BAD_FRAME's left image is JPEG bytes that do not decode, all frames annotated."""
    folder = tmp_path_factory.mktemp("tune_damaged")
    rig = synthetic.Rig(shape=SHAPE)
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=START_NS)
    walk = list(synthetic.walk(synthetic.default_world(), rig, N_FRAMES, supersample=1, noise_grey=1.0, rng=0))
    with SessionWriter(folder / "walk.mcap", info=info, calibration=rig_calibration(rig)) as writer:
        for frame in walk:
            time_ns = START_NS + frame.time_ns
            left = EncodedImage(b"\xff\xd8" + bytes(64), ImageFormat.JPEG) if frame.index == BAD_FRAME else frame.left
            writer.write_frame(frame.index, left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns + 1000)
    store = AnnotationStore.for_session(folder / "ann", folder / "walk.mcap")
    for frame in walk:
        store.write(frame.index, frame.labels, status=FrameStatus.IMPORTED, capture_time_ns=START_NS + frame.time_ns)
    return folder


@pytest.mark.parametrize("engine", [(), ("--workers", 2)], ids=["serial", "local"])
def test_a_frame_that_cannot_be_decoded_names_its_session_and_frames_and_nothing_is_written(damaged, tmp_path, engine):
    result = run(damaged / "walk.mcap", "--annotations", damaged / "ann", "--methods", "ransac", "--max-rounds", 1,
                 "-o", tmp_path / "p.json", "--report", tmp_path / "r.json", *engine, *COMMON)
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output
    text = " ".join(result.output.split())
    failures = [line for line in result.output.splitlines() if "nothing was written" in line]
    assert len(failures) == 1, result.output  # one message
    assert f"session {damaged / 'walk.mcap'}, frame" in text and str(BAD_FRAME) in failures[0].split("frame", 1)[1], text
    assert not (tmp_path / "p.json").exists() and not (tmp_path / "r.json").exists()


def test_both_engine_flags_are_refused_before_any_work(walk, tmp_path):
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "-o", tmp_path / "p.json",
                 "--workers", 2, "--scheduler", "tcp://127.0.0.1:1", *COMMON)
    assert result.exit_code == 2, result.output
    assert "--workers" in result.output and "--scheduler" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "p.json").exists()


def test_a_lost_frame_of_the_session_is_refused_before_the_engine_starts(walk, tmp_path):
    """Ground truth of a frame the session lacks: the store's folder named, as before, whatever the engine."""
    root = tmp_path / "ann"
    labels = np.zeros(SHAPE, dtype=np.uint8)
    store = AnnotationStore.for_session(root, walk / "walk.mcap")
    for index in (0, 1, N_FRAMES + 4):
        store.write(index, labels, status=FrameStatus.IMPORTED, capture_time_ns=START_NS + index)
    result = run(walk / "walk.mcap", "--annotations", root, "--methods", "ransac", "-o", tmp_path / "p.json",
                 "--workers", 2, *COMMON)
    assert result.exit_code == 3, result.output
    assert f"ground truth of frame {N_FRAMES + 4}" in result.output and "Dask" not in result.output
    assert not (tmp_path / "p.json").exists()

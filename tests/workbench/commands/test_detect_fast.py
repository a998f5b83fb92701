"""``workbench detect --fast``: the pair, the disparity and the detectors at the papers' 240 rows, logged at that size."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from freepath import synthetic
from freepath.stereo import FAST_ROWS
from tests.workbench.commands.test_detect import read_rrd, write_walk
from workbench import cli
from workbench.viz import entities as ent
from workbench.viz.rerun_log import FreeClass

SHAPE = (480, 656)  # reduced to 240 x 328
WORK = (FAST_ROWS, 328)
N_FRAMES = 3
METHODS = ("fuzzy", "linear", "vdisparity")
KEPT = ("SegmentationImage:buffer", "DepthImage:buffer", "Pinhole:resolution")


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return write_walk(tmp_path_factory.mktemp("fast") / "walk.mcap", n_frames=N_FRAMES, shape=SHAPE)


def _detect(walk, out, *extra):
    result = CliRunner().invoke(cli.app, ["detect", str(walk), "-o", str(out), "--methods", ",".join(METHODS), *extra])
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def runs(walk, tmp_path_factory):
    folder = tmp_path_factory.mktemp("fast-out")
    fast = _detect(walk, folder / "fast.rrd", "--fast")
    _detect(walk, folder / "full.rrd")
    return {"fast": (read_rrd(folder / "fast.rrd", keep=KEPT), fast.output), "full": (read_rrd(folder / "full.rrd", keep=KEPT), None)}


def _image(contents, entity, archetype, frame, dtype, shape):
    cells = contents.cells[(entity, f"{archetype}:buffer")]
    buffer = cells[contents.frames[entity].index(frame)][0]
    return np.frombuffer(bytes(buffer), dtype=dtype).reshape(shape)


def test_everything_is_logged_at_the_working_size(runs):
    contents, output = runs["fast"]
    assert "at 328x240 (--fast)" in output
    assert _image(contents, ent.free("fuzzy"), "SegmentationImage", 0, np.uint8, WORK).shape == WORK
    assert _image(contents, ent.DISPARITY, "DepthImage", 0, np.uint16, WORK).shape == WORK
    resolution = contents.cells[(ent.LEFT_CAMERA, "static Pinhole:resolution")][0][0]
    assert [round(v) for v in resolution] == [WORK[1], WORK[0]]
    assert sorted(set(contents.frames[ent.free("fuzzy")])) == list(range(N_FRAMES))


def _truth(frame: int) -> np.ndarray:
    rig = synthetic.Rig(shape=SHAPE)
    walk = synthetic.walk(synthetic.default_world(), rig, N_FRAMES, supersample=1, noise_grey=1.0, rng=0)
    labels = [f.labels for f in walk][frame]
    return labels == synthetic.Label.FREE


@pytest.mark.parametrize("method", METHODS)
def test_the_fast_masks_find_the_path_about_as_well_as_the_full_size_ones(runs, method):
    truth = _truth(1)
    iou = {}
    for name, (contents, _) in runs.items():
        shape = WORK if name == "fast" else SHAPE
        classes = _image(contents, ent.free(method), "SegmentationImage", 1, np.uint8, shape)
        free = cv2.resize((classes == FreeClass.FREE).view(np.uint8), (SHAPE[1], SHAPE[0]),
                          interpolation=cv2.INTER_NEAREST).astype(bool)
        iou[name] = np.count_nonzero(free & truth) / np.count_nonzero(free | truth)
    print(method, iou)
    assert iou["fast"] >= iou["full"] - 0.08, iou

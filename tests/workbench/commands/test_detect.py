"""``workbench detect``: the recording's entities, archetypes and timelines; frame ranges; denoising; bad input."""

from __future__ import annotations

import collections
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import freepath
from freepath import detectors as registry, synthetic
from freepath.errors import InvalidInputError
from freepath.detectors.curb import CurbParams
from freepath.detectors.fuzzy import FuzzyParams
from freepath.detectors.ransac import RansacParams
from freepath.detectors.linear import LinearParams
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.stereo import StereoCalibration, rectification_maps
from freepath.detectors.vdisparity import VDisparityParams
from tests.conftest import data_path
from workbench import cli
from workbench.commands._options import parse_methods
from workbench.viz import entities as ent
from workbench.store.calibration_file import write_calibration
from workbench.viz.rerun_log import CERTAINTY_SCALE, DISPARITY_SCALE, DetectLog, FreeClass, KeptClass, LineClass
from workbench.store.session import SessionInfo, SessionReader, SessionWriter
from freepath.rig import calibration_rig_params, rig_params
from freepath.tracking import Tracker
from workbench.pipeline import Pipeline

SHAPE = (240, 320)
N_FRAMES = 6
START_NS = 1_700_000_000_000_000_000
METHODS = ("fuzzy", "linear", "vdisparity")

runner = CliRunner()


def run(*args: object):
    return runner.invoke(cli.app, ["detect", *map(str, args)])


# -- sessions ------------------------------------------------------------------------------------


def rig_calibration(rig: synthetic.Rig) -> StereoCalibration:
    """The synthetic rig's (already rectified) calibration: K1 = K2, no distortion, R = I."""
    K = rig.camera_matrix()
    return StereoCalibration(
        K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3), T=np.array([-rig.baseline_m, 0.0, 0.0]),
        image_shape=rig.shape,
    )


def write_walk(path: Path, *, n_frames: int = N_FRAMES, calibration: bool = True, shape=SHAPE,
               rig: synthetic.Rig | None = None) -> Path:
    """A synthetic walk as a session, with the rig's calibration (default: the default rig at `shape`)."""
    rig = synthetic.Rig(shape=shape) if rig is None else rig
    shape = rig.shape
    info = SessionInfo(rig="synthetic", image_shape=shape, fps=30.0, start_time_ns=START_NS)
    walk = synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=0)
    with SessionWriter(path, info=info, calibration=rig_calibration(rig) if calibration else None) as writer:
        for frame in walk:
            time_ns = START_NS + frame.time_ns
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns + 1000)
    return path


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_walk(tmp_path_factory.mktemp("session") / "walk.mcap")


@pytest.fixture(scope="module")
def uncalibrated(tmp_path_factory) -> Path:
    return write_walk(tmp_path_factory.mktemp("uncalibrated") / "bare.mcap", n_frames=3, calibration=False)


# -- reading a recording back --------------------------------------------------------------------


@dataclass
class Contents:
    """What an .rrd holds, per entity: temporal components, static components, timelines, rows, cells."""

    temporal: dict[str, set[str]] = field(default_factory=lambda: collections.defaultdict(set))
    static: dict[str, set[str]] = field(default_factory=lambda: collections.defaultdict(set))
    timelines: dict[str, set[str]] = field(default_factory=lambda: collections.defaultdict(set))
    frames: dict[str, list[int]] = field(default_factory=lambda: collections.defaultdict(list))
    times_ns: dict[str, list[int]] = field(default_factory=lambda: collections.defaultdict(list))
    cells: dict[tuple[str, str], list] = field(default_factory=lambda: collections.defaultdict(list))
    blueprints: int = 0
    origins: set[str] = field(default_factory=set)


KEPT_CELLS = ("DepthImage:buffer", "SegmentationImage:buffer", "LineStrips2D:strips", "LineStrips2D:class_ids")


def read_rrd(path: Path, *, keep=KEPT_CELLS) -> Contents:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out = Contents(blueprints=len(reader.blueprints()))
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        components = {name for name in batch.schema.names if ":" in name and not name.startswith("rerun.")}
        if chunk.is_static:
            out.static[chunk.entity_path] |= components
            for name in keep:
                if name in components:
                    out.cells[(chunk.entity_path, f"static {name}")] += batch.column(name).to_pylist()
            continue
        out.temporal[chunk.entity_path] |= components
        out.timelines[chunk.entity_path] |= set(chunk.timeline_names)
        out.frames[chunk.entity_path] += batch.column(ent.FRAME_TIMELINE).to_pylist()
        times = batch.column(ent.CAPTURE_TIME_TIMELINE).cast("int64").to_pylist()
        out.times_ns[chunk.entity_path] += times
        for name in keep:
            if name in components:
                out.cells[(chunk.entity_path, name)] += batch.column(name).to_pylist()
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:space_origin" in batch.schema.names:
                out.origins |= {cell[0] for cell in batch.column("ViewBlueprint:space_origin").to_pylist() if cell}
    return out


def cell_of(contents: Contents, entity: str, component: str, frame: int):
    """The cell of `component` logged on `frame`."""
    return contents.cells[(entity, component)][contents.frames[entity].index(frame)]


def image_of(contents: Contents, entity: str, archetype: str, frame: int, dtype) -> np.ndarray:
    """One logged image (DepthImage or SegmentationImage) of `frame` as an array."""
    buffer = cell_of(contents, entity, f"{archetype}:buffer", frame)[0]
    rows, cols = SHAPE
    return np.frombuffer(bytes(buffer), dtype=dtype).reshape(rows, cols)


def left_times_ns(path: Path) -> dict[int, int]:
    return {frame.index: frame.left_time_ns for frame in SessionReader(path).frames(decode=False)}


TEMPORAL = {
    ent.LEFT_IMAGE: "EncodedImage:blob",
    ent.RIGHT_IMAGE: "EncodedImage:blob",
    ent.DISPARITY: "DepthImage:buffer",
    ent.DENOISE_KEPT: "SegmentationImage:buffer",
    **{ent.certainty(m): "DepthImage:buffer" for m in METHODS},
    **{ent.free(m): "SegmentationImage:buffer" for m in METHODS},
    **{ent.fits("fuzzy", f): "Tensor:data" for f in ("a1", "a2", "r2")},
    **{ent.fits("linear", f): "BarChart:values" for f in ("gradient", "r2")},
    ent.VDISPARITY_IMAGE: "Image:buffer",
    ent.VDISPARITY_LINES: "LineStrips2D:strips",
    ent.VDISPARITY_GROUND_PROFILE: "LineStrips2D:strips",
    **{ent.timing(s): "Scalars:scalars" for s in ("rectify", "disparity", "denoise", *METHODS)},
}
STATIC = {
    ent.LEFT_CAMERA: {"Pinhole:image_from_camera", "Pinhole:resolution"},
    ent.RIGHT_CAMERA: {"Pinhole:image_from_camera", "Transform3D:translation"},
    ent.DENOISE_KEPT: {"AnnotationContext:context"},
    **{ent.free(m): {"AnnotationContext:context"} for m in METHODS},
    ent.method_root("vdisparity"): {"AnnotationContext:context"},
    ent.FUZZY_GRID: {"LineStrips2D:strips"},
}


@pytest.fixture(scope="module")
def recorded(session, tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "walk.rrd"
    result = run(session, "-o", out)
    assert result.exit_code == 0, result.output
    return out, result, read_rrd(out)


# -- the recording -------------------------------------------------------------------------------


def test_detect_writes_one_recording_and_nothing_else(recorded):
    out, result, _ = recorded
    assert f"wrote {out}: {N_FRAMES} frame(s) (0 to {N_FRAMES - 1})" in result.output
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]  # no temporary file left


def test_rerun_verifies_the_recording(recorded):
    executable = shutil.which("rerun")
    if executable is None:
        pytest.skip("the rerun CLI (rerun-sdk) is not on PATH")
    done = subprocess.run([executable, "rrd", "verify", str(recorded[0])], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize("entity", sorted(TEMPORAL))
def test_every_stage_is_logged_per_frame_on_both_timelines(recorded, session, entity):
    contents = recorded[2]
    assert TEMPORAL[entity] in contents.temporal[entity], sorted(contents.temporal)
    assert {ent.FRAME_TIMELINE, ent.CAPTURE_TIME_TIMELINE} <= contents.timelines[entity]
    assert sorted(contents.frames[entity]) == list(range(N_FRAMES))
    times = left_times_ns(session)
    assert sorted(contents.times_ns[entity]) == [times[i] for i in range(N_FRAMES)]


@pytest.mark.parametrize("entity", sorted(STATIC))
def test_the_rig_and_the_legends_are_static(recorded, entity):
    assert STATIC[entity] <= recorded[2].static[entity], dict(recorded[2].static)


def test_only_the_workbench_timelines_are_kept(recorded):
    assert set().union(*recorded[2].timelines.values()) == {ent.FRAME_TIMELINE, ent.CAPTURE_TIME_TIMELINE}


def test_the_default_blueprint_is_stored_in_the_file(recorded):
    contents = recorded[2]
    assert contents.blueprints == 1
    expected = {ent.LEFT_CAMERA, ent.DISPARITY, ent.TIMING, ent.certainty("fuzzy"), ent.fits("fuzzy", "a1")}
    assert expected <= contents.origins


def _expected_products(session: Path, index: int, *, denoise: bool):
    """The pipeline run directly on one frame, as the command runs it (`denoise`: every method as NAME:denoise)."""
    reader = SessionReader(session)
    calibration = reader.calibration
    params = calibration_rig_params(calibration, height_m=1.5, num_disparities=128)
    pipeline = Pipeline(
        maps=rectification_maps(calibration), stereo=freepath.StereoParams(num_disparities=128),
        methods=parse_methods(",".join(f"{m}:denoise" if denoise else m for m in METHODS)), params=params,
    )
    frame = next(reader.frames(start=index, stop=index + 1))
    return pipeline.process(frame)


def test_logged_images_hold_the_pipeline_s_values(recorded, session):
    contents = recorded[2]
    products = _expected_products(session, 2, denoise=False)
    disparity = image_of(contents, ent.DISPARITY, "DepthImage", 2, np.uint16) / DISPARITY_SCALE
    valid = np.isfinite(products.disparity)
    assert np.array_equal(disparity > 0, valid & (products.disparity > 0))
    np.testing.assert_allclose(disparity[valid], products.disparity[valid], atol=0.5 / DISPARITY_SCALE)
    kept = image_of(contents, ent.DENOISE_KEPT, "SegmentationImage", 2, np.uint8)
    assert np.array_equal(kept == KeptClass.KEPT, products.kept)
    for result in products.results:
        certainty = image_of(contents, ent.certainty(result.method), "DepthImage", 2, np.uint8) / CERTAINTY_SCALE
        np.testing.assert_allclose(certainty, result.certainty, atol=0.5 / CERTAINTY_SCALE + 1e-6)
        free = image_of(contents, ent.free(result.method), "SegmentationImage", 2, np.uint8)
        assert np.array_equal(free == FreeClass.FREE, result.free & result.roi)
        assert np.array_equal(free == FreeClass.OUTSIDE_ROI, ~result.roi)


def test_v_disparity_lines_and_profile_are_in_image_coordinates_of_the_v_disparity(recorded, session):
    contents = recorded[2]
    result = {r.method: r for r in _expected_products(session, 2, denoise=False).results}["vdisparity"]
    strips = np.array(cell_of(contents, ent.VDISPARITY_LINES, "LineStrips2D:strips", 2), dtype=np.float32)
    expected = result.lines.reshape(-1, 2, 2)[:, :, ::-1] + 0.5  # (row, col) -> (x = col, y = row), cell centres
    np.testing.assert_allclose(strips.reshape(expected.shape), expected, atol=1e-4)
    kinds = cell_of(contents, ent.VDISPARITY_LINES, "LineStrips2D:class_ids", 2)
    assert kinds == [LineClass[kind.name] for kind in result.line_kinds]
    assert len(result.lines) > 0 and np.isfinite(result.ground_profile).any()  # the walk has a ground
    pieces = cell_of(contents, ent.VDISPARITY_GROUND_PROFILE, "LineStrips2D:strips", 2)
    points = np.concatenate([np.array(piece, dtype=np.float32) for piece in pieces])
    rows = (points[:, 1] - 0.5).astype(int)
    params = calibration_rig_params(SessionReader(session).calibration, height_m=1.5, num_disparities=128)
    bins_per_px = params.vdisparity.bins_per_px
    assert bins_per_px == 4  # the rig's shallow ground (0.08 px per row): 4 bins per px
    np.testing.assert_allclose(points[:, 0], result.ground_profile[rows] * bins_per_px + 0.5, atol=1e-4)


def test_the_fuzzy_grid_lies_on_the_block_edges(recorded, session):
    result = {r.method: r for r in _expected_products(session, 0, denoise=False).results}["fuzzy"]
    strips = np.array(recorded[2].cells[(ent.FUZZY_GRID, "static LineStrips2D:strips")][0], dtype=np.float32)
    rows, cols = result.fits.row_edges, result.fits.col_edges
    assert len(strips) == len(rows) + len(cols)
    np.testing.assert_array_equal(strips[: len(rows), 0, 1], rows)  # horizontal lines at the row edges
    np.testing.assert_array_equal(strips[len(rows) :, 0, 0], cols)  # vertical lines at the column edges


OVERLAY_CELLS = ("Boxes2D:centers", "Boxes2D:half_sizes", "Boxes2D:labels", "Boxes2D:class_ids",
                 "Points2D:positions", "Points2D:labels", "Points2D:class_ids")


def test_the_v_disparity_obstacles_are_boxes_over_the_left_image(recorded, session):
    out, _, contents = recorded
    overlays = read_rrd(out, keep=OVERLAY_CELLS)
    path = ent.product_overlay("vdisparity", "obstacles")
    assert path.startswith(ent.LEFT_IMAGE + "/")  # drawn over the left image, in the camera's view
    assert sorted(overlays.frames[path]) == list(range(N_FRAMES))  # every frame: none clears the last
    assert "AnnotationContext:context" in overlays.static[path]
    assert path not in contents.origins  # no view of its own: it is in the left camera's
    found = 0
    for index in (0, 2, 4):
        result = {r.method: r for r in _expected_products(session, index, denoise=False).results}["vdisparity"]
        boxes = np.array([o.box_px for o in result.obstacles], np.float32).reshape(-1, 4)
        centers = np.array(cell_of(overlays, path, "Boxes2D:centers", index), np.float32).reshape(-1, 2)
        half = np.array(cell_of(overlays, path, "Boxes2D:half_sizes", index), np.float32).reshape(-1, 2)
        np.testing.assert_allclose(np.concatenate([centers - half, centers + half], axis=1), boxes, atol=1e-3)
        assert cell_of(overlays, path, "Boxes2D:labels", index) == [o.label for o in result.obstacles]
        found += len(boxes)
    assert found > 0  # the walk's boxes are found


class _Marks(DetectionResult):
    """A result of a detector of this test's own, with points and boxes to draw over the left image."""

    def products(self, params=None):
        legend = (ProductClass(1, "marked", (255, 0, 0, 255)), ProductClass(2, "other", (0, 0, 255, 255)))
        points = np.array([[10.5, 20.0], [30.0, 40.25]], np.float32)
        return (
            Product("tracks", ProductKind.POINTS_2D, points, labels=("id 7", "id 9"), class_ids=np.array([1, 2]),
                    legend=legend),
            Product("boxes", ProductKind.BOXES_2D, [[1.0, 2.0, 11.0, 32.0]], labels=("3.00 m",)),
        )


def test_points_and_boxes_products_are_logged_over_the_left_image(tmp_path):
    from workbench.viz.rerun_log import product_views, recording_file

    result = _Marks(method="marks", certainty=np.zeros(SHAPE, np.float32), free=np.zeros(SHAPE, bool),
                    roi=np.ones(SHAPE, bool))
    assert product_views("marks", result.products()) == []  # both are drawn in the camera's view
    out = tmp_path / "marks.rrd"
    with recording_file(out) as rec:
        calibration = rig_calibration(synthetic.Rig(shape=SHAPE))
        log = DetectLog(rec, methods=["marks"], calibration=calibration, num_disparities=64)
        for index in range(2):
            log.set_frame(index, capture_time_ns=START_NS + index)
            log.log_detection(result)
    contents = read_rrd(out, keep=OVERLAY_CELLS)
    points, boxes = ent.product_overlay("marks", "tracks"), ent.product_overlay("marks", "boxes")
    assert sorted(contents.frames[points]) == [0, 1] and sorted(contents.frames[boxes]) == [0, 1]
    np.testing.assert_allclose(cell_of(contents, points, "Points2D:positions", 1), [[10.5, 20.0], [30.0, 40.25]])
    assert cell_of(contents, points, "Points2D:labels", 1) == ["id 7", "id 9"]
    assert cell_of(contents, points, "Points2D:class_ids", 1) == [1, 2]
    assert contents.static[points] == {"AnnotationContext:context"}  # its legend, once
    assert boxes not in contents.static  # no legend, nothing static
    np.testing.assert_allclose(cell_of(contents, boxes, "Boxes2D:centers", 0), [[6.0, 17.0]])
    np.testing.assert_allclose(cell_of(contents, boxes, "Boxes2D:half_sizes", 0), [[5.0, 15.0]])
    assert cell_of(contents, boxes, "Boxes2D:labels", 0) == ["3.00 m"]


# -- options -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [("2:5", [2, 3, 4]), ("-2:", [4, 5]), (":1", [0]), ("3:", [3, 4, 5])])
def test_frames_selects_a_range_of_indices(session, tmp_path, text, expected):
    out = tmp_path / "part.rrd"
    result = run(session, "-o", out, "--frames", text, "--methods", "fuzzy")
    assert result.exit_code == 0, result.output
    contents = read_rrd(out)
    assert sorted(contents.frames[ent.certainty("fuzzy")]) == expected
    assert sorted(contents.frames[ent.LEFT_IMAGE]) == expected
    assert ent.certainty("linear") not in contents.temporal


def _valid_pixels(disparity, *, params=None, image=None) -> DetectionResult:
    """A probe detector: certainty 1 exactly where it was given valid disparity."""
    valid = np.isfinite(disparity)
    return DetectionResult(method="probe", certainty=valid.astype(np.float32), free=valid, roi=np.ones_like(valid))


@pytest.fixture
def probe(monkeypatch):
    method = registry.Method("probe", _valid_pixels, FuzzyParams, "test probe", "none")
    monkeypatch.setitem(registry._REGISTRY, "probe", method)
    return method


@pytest.mark.parametrize("denoise", [True, False])
def test_denoise_decides_what_the_detectors_see_and_the_mask_is_logged_either_way(session, tmp_path, probe, denoise):
    out = tmp_path / "probe.rrd"
    method, entity = ("probe:denoise", "probe-denoise") if denoise else ("probe", "probe")
    result = run(session, "-o", out, "--methods", method, "--frames", "0:2")
    assert result.exit_code == 0, result.output
    contents = read_rrd(out)
    for row in range(2):
        seen = image_of(contents, ent.certainty(entity), "DepthImage", row, np.uint8) == CERTAINTY_SCALE
        kept = image_of(contents, ent.DENOISE_KEPT, "SegmentationImage", row, np.uint8) == KeptClass.KEPT
        valid = np.isfinite(_expected_products(session, row, denoise=False).disparity)
        assert np.array_equal(seen, kept if denoise else valid)
        # the walk's disparity has valid pixels the denoising removes, so the two cases differ
        assert np.count_nonzero(valid & ~kept) > 0


def test_a_session_without_calibration_takes_one_from_a_file(uncalibrated, tmp_path):
    calibration = write_calibration(tmp_path / "rig.yml", rig_calibration(synthetic.Rig(shape=SHAPE)))
    out = tmp_path / "bare.rrd"
    result = run(uncalibrated, "-o", out, "--calibration", calibration, "--methods", "linear", "--matcher", "bm")
    assert result.exit_code == 0, result.output
    assert sorted(read_rrd(out).frames[ent.free("linear")]) == [0, 1, 2]


def test_overwrite_replaces_an_existing_recording(session, tmp_path):
    out = tmp_path / "again.rrd"
    out.write_bytes(b"old")
    result = run(session, "-o", out, "--frames", "0:1", "--methods", "linear", "--overwrite")
    assert result.exit_code == 0, result.output
    assert out.read_bytes() != b"old" and sorted(read_rrd(out).frames[ent.free("linear")]) == [0]


def test_rig_params_scale_the_papers_units_and_split_the_v_disparity_for_the_rig():
    params = rig_params(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
    assert params.units.max_disparity_px == 64.0 and params.denoise.units == params.units
    assert isinstance(params.for_method("fuzzy"), FuzzyParams) and params.fuzzy.units == params.units
    assert isinstance(params.for_method("linear"), LinearParams) and params.linear.units == params.units
    expected = VDisparityParams.for_rig(baseline_m=0.12, height_m=1.5, max_disparity_px=64.0, focal_px=525.0)
    assert params.for_method("vdisparity") == expected
    assert params.for_method("ransac") == RansacParams.for_rig(focal_px=525.0, baseline_m=0.12, height_m=1.5)
    assert params.ransac.threshold_px == pytest.approx(525.0 * 0.12 * 0.10 / (5.0 * 1.5))  # 10 cm at 5 m
    curb = params.for_method("curb")
    assert isinstance(curb, CurbParams) and curb.min_disparity_px == pytest.approx(525.0 * 0.12 / 5.0)
    assert curb.plane.min_row_gradient_px == params.ransac.min_row_gradient_px
    assert params.for_method("someone_elses") is None


# the --frames grammar itself: tests/workbench/test_option_grammars.py


# -- bad input -----------------------------------------------------------------------------------


def check_refused(result, folder: Path, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    for word in words:
        assert word in result.output, result.output
    assert "Traceback" not in result.output
    assert not [p for p in folder.iterdir() if p.suffix in (".rrd", ".partial")], list(folder.iterdir())


def test_an_unknown_method_lists_the_known_ones(session, tmp_path):
    result = run(session, "-o", tmp_path / "x.rrd", "--methods", "fuzzy,nope")
    check_refused(result, tmp_path, 3, "nope", *METHODS)


@pytest.mark.parametrize("text", ["3:99", "6:", "4:2", "-9:", "7:8"])
def test_frames_out_of_range_states_the_session_s_range(session, tmp_path, text):
    result = run(session, "-o", tmp_path / "x.rrd", "--frames", text)
    check_refused(result, tmp_path, 2, "--frames", "0:6", "indices 0 to 5", text)


def test_a_malformed_frame_range_says_what_is_expected(session, tmp_path):
    check_refused(run(session, "-o", tmp_path / "x.rrd", "--frames", "ten"), tmp_path, 2, "START:STOP", "ten")


def test_a_session_without_calibration_points_to_the_option(uncalibrated, tmp_path):
    result = run(uncalibrated, "-o", tmp_path / "x.rrd")
    check_refused(result, tmp_path, 3, "no stereo calibration", "--calibration")


def test_a_calibration_for_another_image_size_is_refused(uncalibrated, tmp_path):
    calibration = write_calibration(tmp_path / "big.yml", rig_calibration(synthetic.Rig(shape=(480, 640))))
    result = run(uncalibrated, "-o", tmp_path / "x.rrd", "--calibration", calibration)
    check_refused(result, tmp_path, 3, "640x480", "320x240")


def test_an_existing_output_is_kept_without_overwrite(session, tmp_path):
    out = tmp_path / "kept.rrd"
    out.write_bytes(b"mine")
    result = run(session, "-o", out)
    assert result.exit_code == 4 and "exists" in result.output and "--overwrite" in result.output, result.output
    assert out.read_bytes() == b"mine" and sorted(p.name for p in tmp_path.iterdir()) == ["kept.rrd"]


@pytest.mark.parametrize("where", ["folder is a file", "output is a folder", "not rrd"])
def test_an_output_that_cannot_be_written_is_refused(session, tmp_path, where):
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "folder.rrd").mkdir()
    out, code, word = {
        "folder is a file": (tmp_path / "file.txt" / "x.rrd", 4, "is not a folder"),
        "output is a folder": (tmp_path / "folder.rrd", 4, "is a folder"),
        "not rrd": (tmp_path / "x.mcap", 2, ".rrd"),
    }[where]
    result = run(session, "-o", out)
    assert result.exit_code == code and word in result.output and "Traceback" not in result.output, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder.rrd"]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes to read-only folders")
def test_a_read_only_folder_is_refused(session, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        result = run(session, "-o", folder / "x.rrd")
        assert result.exit_code == 4 and "cannot be written" in result.output, result.output
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o700)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + bytes(100)])
def test_a_garbage_session_is_refused(tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    check_refused(run(bad, "-o", tmp_path / "x.rrd"), tmp_path, 4, "bad.mcap", "not a workbench session")


def test_a_missing_session_is_refused(tmp_path):
    check_refused(run(tmp_path / "none.mcap", "-o", tmp_path / "x.rrd"), tmp_path, 4, "none.mcap")


def test_help_lists_the_options():
    result = runner.invoke(cli.app, ["detect", "--help"], env={"COLUMNS": "200"})  # no option name cut short
    assert result.exit_code == 0, result.output
    options = ("--methods", "--frames", "--matcher", "--calibration", "--num-disparities", "--overwrite")
    for option in options:
        assert option in result.output
    assert "--denoise" not in result.output  # NAME:denoise in --methods


def test_a_camera_height_that_is_not_positive(session, tmp_path):
    check_refused(run(session, "-o", tmp_path / "x.rrd", "--camera-height-m", "0"), tmp_path, 2, "--camera-height-m")


def test_a_disparity_range_the_matcher_refuses(session, tmp_path):
    check_refused(run(session, "-o", tmp_path / "x.rrd", "--num-disparities", "100"), tmp_path, 3, "num_disparities")


def test_a_failure_midway_leaves_no_file_behind(session, tmp_path, monkeypatch):
    calls = {"n": 0}

    def fails_on_the_third(disparity, *, params=None, image=None):
        calls["n"] += 1
        if calls["n"] == 3:
            raise InvalidInputError("disparity", "a disparity the probe likes", "frame 3")
        return _valid_pixels(disparity)

    monkeypatch.setitem(registry._REGISTRY, "probe", registry.Method("probe", fails_on_the_third, FuzzyParams, "", ""))
    result = run(session, "-o", tmp_path / "x.rrd", "--methods", "probe")
    check_refused(result, tmp_path, 3, "the probe likes")
    assert calls["n"] == 3


def test_ctrl_c_midway_leaves_no_file_behind(session, tmp_path, monkeypatch):
    def interrupted(disparity, *, params=None, image=None):
        raise KeyboardInterrupt

    monkeypatch.setitem(registry._REGISTRY, "probe", registry.Method("probe", interrupted, FuzzyParams, "", ""))
    check_refused(run(session, "-o", tmp_path / "x.rrd", "--methods", "probe"), tmp_path, 130, "interrupted")


# -- real data -----------------------------------------------------------------------------------


def test_detect_on_imported_kitti_frames(tmp_path):
    root = data_path("kitti_road_train")
    session = tmp_path / "kitti.mcap"
    command = ["import", "kitti", str(root), "-o", str(session), "--annotations", str(tmp_path / "ann")]
    imported = runner.invoke(cli.app, command)
    assert imported.exit_code == 0, imported.output
    out = tmp_path / "kitti.rrd"
    result = run(session, "-o", out, "--frames", "0:2", "--camera-height-m", "1.65")
    assert result.exit_code == 0, result.output
    contents = read_rrd(out, keep=("LineStrips2D:class_ids",))
    assert sorted(contents.frames[ent.LEFT_IMAGE]) == [0, 1] and sorted(contents.frames[ent.free("fuzzy")]) == [0, 1]
    # KITTI's road: the v-disparity finds a ground line in both frames
    kinds = contents.cells[(ent.VDISPARITY_LINES, "LineStrips2D:class_ids")]
    assert len(kinds) == 2 and all(LineClass.GROUND in frame_kinds for frame_kinds in kinds), kinds


# -- ransac and curb, tracking, temporal smoothing -----------------------------------------------

PLANE_CELLS = (*KEPT_CELLS, "Scalars:scalars")


@pytest.fixture(scope="module")
def seed_recorded(session, tmp_path_factory):
    """ransac and curb with tracking (the default), and ransac without, on the same session."""
    folder = tmp_path_factory.mktemp("seed")
    out = {}
    for name, extra in (("tracked", ()), ("untracked", ("--no-tracking",))):
        result = run(session, "-o", folder / f"{name}.rrd", "--methods", "ransac,curb", *extra)
        assert result.exit_code == 0, result.output
        out[name] = read_rrd(folder / f"{name}.rrd", keep=PLANE_CELLS)
    out["path"] = folder / "tracked.rrd"
    return out


def _seed_products(session: Path, *, tracker):
    """Every frame through the pipeline with ransac and curb, one tracker (or None) across them."""
    reader = SessionReader(session)
    params = calibration_rig_params(reader.calibration, height_m=1.5, num_disparities=128)
    pipeline = Pipeline(
        maps=rectification_maps(reader.calibration), stereo=freepath.StereoParams(num_disparities=128),
        methods=("ransac", "curb"), params=params,
    )
    return [pipeline.process(frame, tracker=tracker) for frame in reader.frames()], params


def _logged_plane(contents: Contents, frame: int) -> tuple[float, ...]:
    return tuple(cell_of(contents, ent.ransac_plane(f), "Scalars:scalars", frame)[0] for f in ("a", "b", "c"))


def test_ransac_and_curb_are_logged_with_their_legends_and_views(seed_recorded):
    contents = seed_recorded["tracked"]
    for entity, component in ((ent.RANSAC_DEPARTURE, "SegmentationImage:buffer"), (ent.CURB_EDGES, "SegmentationImage:buffer"),
                              *((ent.ransac_plane(f), "Scalars:scalars") for f in ent.RANSAC_PLANE_FIELDS),
                              *((ent.certainty(m), "DepthImage:buffer") for m in ("ransac", "curb"))):
        assert component in contents.temporal[entity], sorted(contents.temporal)
        assert sorted(contents.frames[entity]) == list(range(N_FRAMES))
    for entity in (ent.RANSAC_DEPARTURE, ent.CURB_EDGES, ent.free("ransac"), ent.free("curb")):
        assert "AnnotationContext:context" in contents.static[entity]
    assert {ent.ransac_plane("a"), ent.certainty("ransac"), ent.certainty("curb")} <= contents.origins


def test_rerun_verifies_the_ransac_and_curb_recording(seed_recorded):
    executable = shutil.which("rerun")
    if executable is None:
        pytest.skip("the rerun CLI (rerun-sdk) is not on PATH")
    done = subprocess.run([executable, "rrd", "verify", str(seed_recorded["path"])], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_logged_plane_departure_and_edges_are_the_detectors(seed_recorded, session):
    from workbench.viz.rerun_log import DepartureClass, departure_classes

    contents = seed_recorded["tracked"]
    products, params = _seed_products(session, tracker=Tracker())
    for index in (0, N_FRAMES - 1):
        ransac, curb = products[index].results
        assert _logged_plane(contents, index) == pytest.approx(tuple(ransac.plane), rel=1e-6)
        logged = image_of(contents, ent.RANSAC_DEPARTURE, "SegmentationImage", index, np.uint8)
        assert np.array_equal(logged, departure_classes(ransac.departure, params.ransac.threshold_px))
        assert np.count_nonzero(logged == DepartureClass.ON_PLANE) > 0.3 * logged.size  # the ground, below the horizon
        edges = image_of(contents, ent.CURB_EDGES, "SegmentationImage", index, np.uint8)
        assert np.array_equal(edges == 1, curb.edges)
    b = [_logged_plane(contents, i)[1] for i in range(N_FRAMES)]
    rig = synthetic.Rig(shape=SHAPE)
    expected_b = rig.baseline_m * np.cos(rig.pitch_rad) / rig.height_m  # a flat ground's px per row
    assert np.allclose(b, expected_b, rtol=0.25), b  # the ground, not a wall (b <= 0); the matcher's bias aside


def test_tracking_passes_each_frame_s_plane_state_to_the_next(seed_recorded, session):
    from freepath.detectors.ransac import detect_ransac

    tracked, untracked = seed_recorded["tracked"], seed_recorded["untracked"]
    products, params = _seed_products(session, tracker=None)
    for index, frame_products in enumerate(products):  # without tracking: a fresh fit per frame
        assert _logged_plane(untracked, index) == pytest.approx(tuple(frame_products.results[0].plane), rel=1e-6)
    # with it: frame k is detected with frame k-1's state
    state = None
    for index, frame_products in enumerate(products):
        disparity = frame_products.disparity
        result = detect_ransac(disparity, params=params.ransac, state=state)
        state = result.state
        assert _logged_plane(tracked, index) == pytest.approx(tuple(result.plane), rel=1e-6)
    assert _logged_plane(tracked, N_FRAMES - 1) != pytest.approx(_logged_plane(untracked, N_FRAMES - 1), rel=1e-6)


def test_the_tracker_drops_its_state_when_frames_are_not_consecutive(session):
    reader = SessionReader(session)
    params = calibration_rig_params(reader.calibration, height_m=1.5, num_disparities=128)
    pipeline = Pipeline(
        maps=rectification_maps(reader.calibration), stereo=freepath.StereoParams(num_disparities=128),
        methods=("ransac",), params=params,
    )
    frames = {frame.index: frame for frame in reader.frames()}
    tracker = Tracker()
    pipeline.process(frames[0], tracker=tracker)
    after_first = tracker.plane_state()
    assert after_first is not None
    pipeline.process(frames[1], tracker=tracker)
    assert tracker.plane_state() is not after_first
    skipped = pipeline.process(frames[3], tracker=tracker)  # frame 2 skipped: a new track
    fresh = pipeline.process(frames[3], tracker=None)
    assert tuple(skipped.results[0].plane) == tuple(fresh.results[0].plane)
    untracked = Tracker(tracking=False)
    pipeline.process(frames[0], tracker=untracked)
    assert untracked.plane_state() is None


def test_temporal_smoothing_filters_the_logged_certainty(session, tmp_path):
    out = tmp_path / "smooth.rrd"
    result = run(session, "-o", out, "--methods", "fuzzy,ransac", "--temporal", "0.5", "--frames", "0:3")
    assert result.exit_code == 0, result.output
    contents = read_rrd(out)
    products, _ = _seed_products(session, tracker=Tracker())  # raw certainties, ransac tracked
    raw = [p.results[0].certainty for p in products[:3]]
    smoothed = raw[0]
    for index in range(3):
        if index:
            smoothed = 0.5 * raw[index] + 0.5 * smoothed
        logged = image_of(contents, ent.certainty("ransac"), "DepthImage", index, np.uint8) / CERTAINTY_SCALE
        np.testing.assert_allclose(logged, smoothed, atol=0.5 / CERTAINTY_SCALE + 1e-6)


@pytest.mark.parametrize("alpha", ["0", "1.5", "-0.2", "nan"])
def test_a_temporal_weight_outside_0_1_is_refused(session, tmp_path, alpha):
    check_refused(run(session, "-o", tmp_path / "t.rrd", "--temporal", alpha), tmp_path, 2, "--temporal", "(0, 1]")


def test_temporal_smoothing_restarts_when_the_plane_jumps(session, monkeypatch):
    import dataclasses

    from freepath.detectors.ransac import Plane, detect_ransac
    from freepath.temporal import TemporalParams

    products, params = _seed_products(session, tracker=None)
    real = detect_ransac(products[0].disparity, params=params.ransac)
    dimmer = dataclasses.replace(real, certainty=real.certainty * np.float32(0.9))
    moved = dataclasses.replace(dimmer, plane=Plane(real.plane.a, real.plane.b, real.plane.c + 3.0))
    for second, restarted in ((dimmer, False), (moved, True)):
        queue = [real, second]
        tracked = dataclasses.replace(registry.get_method("ransac"), track=lambda *args: (queue.pop(0), None))
        monkeypatch.setitem(registry._REGISTRY, "ransac", tracked)  # the registered track hook, replaced
        tracker = Tracker(temporal=TemporalParams(alpha=0.5, reset_plane_px=2.0))
        tracker.start_frame(0)
        tracker.detect("ransac", "ransac", products[0].disparity, params=params.ransac, image=None)
        tracker.start_frame(1)
        out = tracker.detect("ransac", "ransac", products[0].disparity, params=params.ransac, image=None)
        expected = second.certainty if restarted else 0.5 * second.certainty + 0.5 * real.certainty
        np.testing.assert_allclose(out.certainty, expected, atol=1e-6)
        assert np.array_equal(out.free, (out.certainty >= 0.5) & out.roi)
        assert tracker.resets["ransac"] == (2 if restarted else 1)

"""``workbench compare``: metrics against a hand count, parallel = serial, outputs, the report, bad input."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import freepath
from freepath import metrics, synthetic
from freepath.stereo import StereoParams, rectification_maps, rectify
from tests.conftest import data_path
from tests.workbench.commands.test_detect import rig_calibration
from workbench import cli
from workbench.viz import entities as ent
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.commands.compare import CSV_FIELDS, SUMMARY_STATS
from freepath.rig import calibration_rig_params
from workbench.viz.rerun_log import ErrorClass
from workbench.store.session import SessionInfo, SessionReader, SessionWriter

SHAPE = (240, 320)
N_FRAMES = 3
START_NS = 1_700_000_000_000_000_000
NUM_DISPARITIES = 64
HEIGHT_M = synthetic.Rig(shape=SHAPE).height_m
COMMON = ("--num-disparities", NUM_DISPARITIES, "--camera-height-m", HEIGHT_M)

runner = CliRunner()


def run(*args: object):
    return runner.invoke(cli.app, ["compare", *map(str, args)])


def write_session(path: Path, root: Path, *, n_frames: int = N_FRAMES, rng: int = 0, calibration: bool = True,
                  status: FrameStatus = FrameStatus.IMPORTED) -> list[np.ndarray]:
    """A synthetic walk as a session, its exact labels in the store; returns the labels."""
    rig = synthetic.Rig(shape=SHAPE)
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=START_NS)
    walk = list(synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=rng))
    with SessionWriter(path, info=info, calibration=rig_calibration(rig) if calibration else None) as writer:
        for frame in walk:
            time_ns = START_NS + frame.time_ns
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns + 1000)
    store = AnnotationStore.for_session(root, path)
    for frame in walk:
        store.write(frame.index, frame.labels, status=status, capture_time_ns=START_NS + frame.time_ns)
    return [frame.labels for frame in walk]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    folder = tmp_path_factory.mktemp("compare")
    labels = write_session(folder / "walk.mcap", folder / "ann")
    return folder, labels


@pytest.fixture(scope="module")
def serial(world):
    """A serial and a two-worker run of four methods, shared by the tests that read them."""
    folder, _ = world
    out = {}
    for workers in (1, 2):  # 1: serial in this process; 2: a local Dask cluster of two worker processes
        engine = () if workers == 1 else ("--workers", workers)
        result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "fuzzy,linear,vdisparity,fuzzy:denoise",
                     "-o", folder / f"w{workers}.rrd", "--json", folder / f"w{workers}.json", "--csv", folder / f"w{workers}.csv",
                     *engine, *COMMON)
        assert result.exit_code == 0, result.output
        out[workers] = result
    return folder


def expected_counts(session: Path, labels: list[np.ndarray], *, stereo: StereoParams | None = None):
    """TP, FP, FN, TN per frame of each method, by freepath on the same disparity (`stereo`, default the
    filtered one), counted with numpy; and each method's KITTI curve over the frames' float certainties
    (freepath.metrics.curve)."""
    reader = SessionReader(session)
    params = calibration_rig_params(reader.calibration, height_m=HEIGHT_M, num_disparities=NUM_DISPARITIES)
    maps = rectification_maps(reader.calibration)
    stereo = StereoParams(num_disparities=NUM_DISPARITIES) if stereo is None else stereo
    counts = {"fuzzy": [], "linear": [], "vdisparity": [], "fuzzy:denoise": []}
    certainties = {label: [] for label in counts}
    for frame, truth in zip(reader.frames(), labels):
        left, right = rectify(maps, frame.left, frame.right)
        disparity = freepath.compute_disparity(left, right, params=stereo)
        denoised = freepath.remove_noise(disparity, params=params.denoise)
        for label, name, disp in (("fuzzy", "fuzzy", disparity), ("linear", "linear", disparity),
                                  ("vdisparity", "vdisparity", disparity), ("fuzzy:denoise", "fuzzy", denoised)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", freepath.FreepathWarning)
                result = freepath.detect(name, disp, params=params.for_method(name), image=left)
            free = result.free & result.roi
            certainties[label].append(result.certainty)
            counts[label].append((
                int(np.sum(free & (truth == 1))), int(np.sum(free & (truth == 0))),
                int(np.sum(~free & (truth == 1))), int(np.sum(~free & (truth == 0))),
            ))
    curves = {label: metrics.curve(maps_, labels) for label, maps_ in certainties.items()}
    return counts, curves


# -- metrics -------------------------------------------------------------------------------------


def test_metrics_equal_a_direct_count_on_the_same_disparity(world, serial):
    folder, labels = world
    document = json.loads((folder / "w1.json").read_text())
    assert document["sessions"] == ["walk"] and document["frames"] == N_FRAMES
    counts, curves = expected_counts(folder / "walk.mcap", labels)
    for label, frames in counts.items():
        per_frame = document["methods"][label]["per_frame"]
        assert [(f["session"], f["frame"]) for f in per_frame] == [("walk", i) for i in range(N_FRAMES)]
        assert [(f["tp"], f["fp"], f["fn"], f["tn"]) for f in per_frame] == frames
        for f, (tp, fp, fn, tn) in zip(per_frame, frames):
            assert f["accuracy"] == pytest.approx((tp + tn) / (tp + fp + fn + tn))
            assert f["iou"] == pytest.approx(tp / (tp + fp + fn))
        ious = [f["iou"] for f in per_frame]
        block = document["methods"][label]
        assert block["mean"]["iou"] == pytest.approx(np.mean(ious))
        assert block["min"]["iou"] == min(ious) and block["max"]["iou"] == max(ious)
        assert block["maxf"] == curves[label].max_f and block["ap"] == curves[label].average_precision
        # pooled: the ratios of the counts summed over the frames, beside the per-frame means
        tp, fp, fn, tn = np.sum(frames, axis=0)
        pooled = block["pooled"]
        assert (pooled["tp"], pooled["fp"], pooled["fn"], pooled["tn"]) == (tp, fp, fn, tn)
        assert pooled["iou"] == pytest.approx(tp / (tp + fp + fn)) and pooled["fpr"] == pytest.approx(fp / (fp + tn))
        assert pooled["precision"] == pytest.approx(tp / (tp + fp) if tp + fp else 0.0)
        assert pooled["mse"] == pytest.approx(np.mean([f["mse"] for f in per_frame]))  # frames of one size
        assert block["frames_in_mean"] == {key: N_FRAMES for key in metrics.METRIC_KEYS}


def test_two_workers_give_the_same_json_as_one(serial):
    documents = [json.loads((serial / f"w{n}.json").read_text()) for n in (1, 2)]
    runs = [document.pop("run") for document in documents]
    assert json.dumps(documents[0]) == json.dumps(documents[1])  # every metric, to the last bit
    assert (serial / "w1.csv").read_bytes() == (serial / "w2.csv").read_bytes()
    assert [(r["engine"], r["workers"]) for r in runs] == [("serial", 1), ("local", 2)]
    assert runs[1]["chunks"] >= 2 and runs[1]["bytes_to_client"] > 0 and all(r["wall_time_s"] > 0 for r in runs)


def test_csv_has_a_row_per_frame_and_method(serial):
    with open(serial / "w1.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert tuple(rows[0]) == CSV_FIELDS
    methods = ("fuzzy", "linear", "vdisparity", "fuzzy:denoise")
    frames = [r for r in rows if r["row"] == "frame"]
    assert len(frames) == N_FRAMES * 4 and rows[: len(frames)] == frames
    assert {(r["frame"], r["method"]) for r in frames} == {(str(i), m) for i in range(N_FRAMES) for m in methods}
    # then each method's mean, min, max and pooled rows over all frames, as in the JSON
    summaries = rows[len(frames):]
    assert [(r["row"], r["method"]) for r in summaries] == [(stat, m) for m in methods for stat in SUMMARY_STATS]
    document = json.loads((serial / "w1.json").read_text())
    for row in summaries:
        block = document["methods"][row["method"]]
        assert float(row["iou"]) == block[row["row"]]["iou"] and row["session"] == row["frame"] == ""
        assert (row["maxf"] != "") == (row["row"] == "pooled") and (row["tp"] != "") == (row["row"] == "pooled")
    pooled = [r for r in summaries if r["row"] == "pooled"]
    assert [float(r["ap"]) for r in pooled] == [document["methods"][m]["ap"] for m in methods]


def test_the_terminal_table_has_the_papers_rows(world):
    folder, _ = world
    result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "linear,vdisparity",
                 "-o", folder / "table.rrd", *COMMON)
    assert result.exit_code == 0, result.output
    for word in ("iou", "mean", "min", "max", "pooled", "maxf", "ap", "linear", "vdisparity"):
        assert word in result.output


def test_several_sessions_aggregate_per_session_and_overall(tmp_path):
    root = tmp_path / "ann"
    write_session(tmp_path / "a.mcap", root, n_frames=2, rng=1)
    write_session(tmp_path / "b.mcap", root, n_frames=3, rng=2)
    result = run(tmp_path / "a.mcap", tmp_path / "b.mcap", "--annotations", root, "--methods", "linear",
                 "-o", tmp_path / "r.rrd", "--json", tmp_path / "m.json", "--csv", tmp_path / "m.csv", *COMMON)
    assert result.exit_code == 0, result.output
    document = json.loads((tmp_path / "m.json").read_text())
    assert document["sessions"] == ["a", "b"] and document["frames"] == 5
    per_frame = document["methods"]["linear"]["per_frame"]
    assert [(f["session"], f["frame"]) for f in per_frame] == [("a", 0), ("a", 1), ("b", 0), ("b", 1), ("b", 2)]
    for stem in ("a", "b"):
        values = [f["accuracy"] for f in per_frame if f["session"] == stem]
        block = document["per_session"][stem]["linear"]
        assert block["frames"] == len(values) and block["mean"]["accuracy"] == pytest.approx(np.mean(values))
        assert block["max"]["accuracy"] == max(values)
    every = [f["accuracy"] for f in per_frame]
    assert document["methods"]["linear"]["mean"]["accuracy"] == pytest.approx(np.mean(every))
    for stem in ("a", "b"):
        pooled = document["per_session"][stem]["linear"]["pooled"]
        assert pooled["tp"] == sum(f["tp"] for f in per_frame if f["session"] == stem)
    assert document["methods"]["linear"]["pooled"]["tp"] == sum(f["tp"] for f in per_frame)
    with open(tmp_path / "m.csv", newline="") as file:
        summaries = [(r["row"], r["session"]) for r in csv.DictReader(file) if r["row"] != "frame"]
    assert summaries == [(stat, stem) for stem in ("", "a", "b") for stat in SUMMARY_STATS]


def test_proposals_count_only_when_asked(tmp_path):
    write_session(tmp_path / "p.mcap", tmp_path / "ann", n_frames=2, status=FrameStatus.PROPOSED)
    refused = run(tmp_path / "p.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "r.rrd", *COMMON)
    assert_refused(refused, 3, "no ground truth", "workbench import kitti")
    taken = run(tmp_path / "p.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "r.rrd", "--methods", "linear",
                "--include-proposals", "--json", tmp_path / "m.json", *COMMON)
    assert taken.exit_code == 0, taken.output
    assert json.loads((tmp_path / "m.json").read_text())["frames"] == 2


def test_the_raw_disparity_is_the_matcher_alone(world, serial, tmp_path):
    """--disparity raw: every method on one unfiltered matcher run (the papers' noisy maps), and the report says so."""
    folder, labels = world
    result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "fuzzy,linear,vdisparity,fuzzy:denoise",
                 "--disparity", "raw", "-o", tmp_path / "raw.rrd", "--json", tmp_path / "raw.json", *COMMON)
    assert result.exit_code == 0, result.output
    document = json.loads((tmp_path / "raw.json").read_text())
    counts, _ = expected_counts(folder / "walk.mcap", labels, stereo=StereoParams.raw(num_disparities=NUM_DISPARITIES))
    for label, frames in counts.items():
        assert [(f["tp"], f["fp"], f["fn"], f["tn"]) for f in document["methods"][label]["per_frame"]] == frames
    filtered = json.loads((serial / "w1.json").read_text())
    assert document["methods"]["fuzzy"]["per_frame"] != filtered["methods"]["fuzzy"]["per_frame"]
    from rerun.chunk import RrdReader

    texts = [str(chunk.to_record_batch().column("TextDocument:text").to_pylist())
             for chunk in RrdReader(tmp_path / "raw.rrd").stream() if chunk.entity_path == ent.COMPARE_REPORT]
    assert any("disparity raw: the matcher alone" in text for text in texts), texts


# -- the report ----------------------------------------------------------------------------------


def test_the_report_verifies_and_holds_every_part(world, serial):
    folder, labels = world
    rerun = shutil.which("rerun")
    if rerun is not None:
        verified = subprocess.run([rerun, "rrd", "verify", str(serial / "w1.rrd")], capture_output=True, text=True)
        assert verified.returncode == 0, verified.stderr
    from rerun.chunk import RrdReader

    temporal, static, errors = set(), set(), {}
    reader = RrdReader(serial / "w1.rrd")
    assert len(reader.blueprints()) == 1
    for chunk in reader.stream():
        (static if chunk.is_static else temporal).add(chunk.entity_path)
        batch = chunk.to_record_batch()
        if chunk.entity_path == ent.compare_errors("linear") and not chunk.is_static:
            frames = batch.column(ent.FRAME_TIMELINE).to_pylist()
            for frame, cell in zip(frames, batch.column("SegmentationImage:buffer").to_pylist()):
                errors[frame] = np.frombuffer(bytes(cell[0]), np.uint8).reshape(SHAPE)
    for method in ("fuzzy", "linear", "vdisparity", "fuzzy:denoise"):
        assert {ent.compare_free(method), ent.compare_errors(method)} <= temporal
        assert ent.metric_series("iou", method) in temporal
    assert {ent.COMPARE_LEFT_IMAGE, ent.COMPARE_GROUND_TRUTH} <= temporal
    assert ent.COMPARE_REPORT in static and {ent.compare_summary(k) for k in metrics.METRIC_KEYS} <= static
    assert "/compare/methods/fuzzy-denoise/errors" in temporal
    # the logged error maps hold the JSON's counts, and ignore exactly where the labels do
    document = json.loads((serial / "w1.json").read_text())
    assert sorted(errors) == list(range(N_FRAMES))
    for entry, truth in zip(document["methods"]["linear"]["per_frame"], labels):
        classes = errors[entry["frame"]]
        assert np.array_equal(classes == ErrorClass.IGNORE, truth == 255)
        assert [int(np.sum(classes == c)) for c in (ErrorClass.TP, ErrorClass.FP, ErrorClass.FN, ErrorClass.TN)] == [
            entry["tp"], entry["fp"], entry["fn"], entry["tn"]
        ]


# -- bad input -----------------------------------------------------------------------------------


def assert_refused(result, code: int, *words: str) -> None:
    """Exit `code` through the command's guard: one line ``error: ...`` on stderr naming `words`, no traceback."""
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output, result.output
    for word in words:
        assert word in result.output, result.output


def test_no_annotations_says_where_it_looked_and_how_to_make_them(world, tmp_path):
    folder, _ = world
    result = run(folder / "walk.mcap", "--annotations", tmp_path / "empty", "-o", tmp_path / "r.rrd", *COMMON)
    assert_refused(result, 3, "no ground truth", str(tmp_path / "empty" / "walk"), "workbench import kitti", "workbench annotate")
    assert not (tmp_path / "r.rrd").exists()


def test_unknown_method_lists_the_known(world, tmp_path):
    folder, _ = world
    result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "fuzzy,nope", "-o", tmp_path / "r.rrd")
    assert_refused(result, 3, "nope", "fuzzy", "linear", "vdisparity")
    bad_variant = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "fuzzy:blur", "-o", tmp_path / "r.rrd")
    assert_refused(bad_variant, 2, "fuzzy:blur", "denoise")


def test_ground_truth_of_another_size_is_refused(tmp_path):
    write_session(tmp_path / "s.mcap", tmp_path / "ann", n_frames=1)
    store = AnnotationStore(tmp_path / "ann", "s")
    # a different mask over the imported ground truth: the store asks for force
    store.write(0, np.zeros((10, 12), np.uint8), status="edited", capture_time_ns=0, force=True)
    assert store.get(0).shape == (10, 12)
    result = run(tmp_path / "s.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "r.rrd", *COMMON)
    assert_refused(result, 3, store.mask_path(0).name, "12x10", "320x240")
    assert store.mask_path(0).name.startswith("000000.")


def test_a_session_without_calibration_points_to_the_option(tmp_path):
    write_session(tmp_path / "bare.mcap", tmp_path / "ann", n_frames=1, calibration=False)
    result = run(tmp_path / "bare.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "r.rrd", *COMMON)
    assert_refused(result, 3, "no stereo calibration", "--calibration")


def test_an_empty_session_is_refused(tmp_path):
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=START_NS)
    with SessionWriter(tmp_path / "empty.mcap", info=info, calibration=rig_calibration(synthetic.Rig(shape=SHAPE))):
        pass
    result = run(tmp_path / "empty.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "r.rrd", *COMMON)
    assert_refused(result, 3, "no frames")


def test_existing_outputs_are_kept_without_overwrite(world, serial, tmp_path):
    folder, _ = world
    (tmp_path / "m.json").write_text("keep")
    result = run(folder / "walk.mcap", "--annotations", folder / "ann", "-o", tmp_path / "r.rrd",
                 "--json", tmp_path / "m.json", *COMMON)
    assert_refused(result, 4, "m.json", "--overwrite")
    assert (tmp_path / "m.json").read_text() == "keep" and not (tmp_path / "r.rrd").exists()
    again = run(folder / "walk.mcap", "--annotations", folder / "ann", "-o", serial / "w1.rrd", *COMMON)
    assert_refused(again, 4, "w1.rrd", "--overwrite")


# -- real data -----------------------------------------------------------------------------------


#: The KITTI table's headline values (docs/compare.md), measured with the default methods and pipeline:
#: method -> (mean IoU over the frames, AP, MaxF). Re-measure and update them when a detector changes.
KITTI_HEADLINE = {  # mean IoU, AP, MaxF of docs/compare.md's KITTI table (issue 14's settings and metrics)
    "fuzzy": (0.4473, 0.4400, 0.6268),
    "linear": (0.4412, 0.4292, 0.6175),
    "vdisparity": (0.5019, 0.5833, 0.6633),
}
KITTI_TOLERANCE = 0.005


def test_kitti_training_frames_give_the_tables_headline_values(tmp_path):
    root = data_path("kitti_road_train")
    imported = runner.invoke(cli.app, ["import", "kitti", str(root), "-o", str(tmp_path / "kitti.mcap"),
                                       "--annotations", str(tmp_path / "ann")])
    assert imported.exit_code == 0, imported.output
    result = run(tmp_path / "kitti.mcap", "--annotations", tmp_path / "ann", "-o", tmp_path / "k.rrd",
                 "--json", tmp_path / "k.json", "--camera-height-m", 1.65, "--workers", 2)
    assert result.exit_code == 0, result.output
    document = json.loads((tmp_path / "k.json").read_text())
    assert document["frames"] == 28
    measured = {name: (block["mean"]["iou"], block["ap"], block["maxf"]) for name, block in document["methods"].items()}
    assert set(measured) == set(KITTI_HEADLINE)
    for name, values in measured.items():
        assert values == pytest.approx(KITTI_HEADLINE[name], abs=KITTI_TOLERANCE), (name, values)


# -- ransac and curb, tracking and temporal smoothing ---------------------------------------------


def test_ransac_and_curb_are_compared_tracked_in_order_whatever_the_workers(world, tmp_path):
    from freepath.detectors.ransac import detect_ransac

    folder, labels = world
    documents = {}
    for workers in (1, 2):  # serial, and two Dask workers: the chunks of the run hand the track along
        engine = () if workers == 1 else ("--workers", workers)
        result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "ransac,curb",
                     "-o", tmp_path / f"s{workers}.rrd", "--json", tmp_path / f"s{workers}.json", *engine, *COMMON)
        assert result.exit_code == 0, result.output
        document = json.loads((tmp_path / f"s{workers}.json").read_text())
        document.pop("run")
        documents[workers] = json.dumps(document)
    assert documents[1] == documents[2]
    per_frame = json.loads(documents[1])["methods"]["ransac"]["per_frame"]
    # the direct tracked chain over the session's consecutive frames
    reader = SessionReader(folder / "walk.mcap")
    params = calibration_rig_params(reader.calibration, height_m=HEIGHT_M, num_disparities=NUM_DISPARITIES)
    maps = rectification_maps(reader.calibration)
    state = None
    for frame, truth, scored in zip(reader.frames(), labels, per_frame):
        left, right = rectify(maps, frame.left, frame.right)
        disparity = freepath.compute_disparity(left, right, params=StereoParams(num_disparities=NUM_DISPARITIES))
        detected = detect_ransac(disparity, params=params.ransac, state=state)
        state = detected.state
        free = detected.free & detected.roi
        assert (scored["tp"], scored["fp"]) == (int(np.sum(free & (truth == 1))), int(np.sum(free & (truth == 0))))


def test_temporal_smoothing_changes_the_scores_and_is_reported(world, tmp_path):
    folder, _ = world
    scores = {}
    for name, extra in (("plain", ()), ("smooth", ("--temporal", "0.3"))):
        result = run(folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "fuzzy",
                     "-o", tmp_path / f"{name}.rrd", "--json", tmp_path / f"{name}.json", *extra, *COMMON)
        assert result.exit_code == 0, result.output
        scores[name] = json.loads((tmp_path / f"{name}.json").read_text())["methods"]["fuzzy"]["per_frame"]
    assert scores["plain"][0] == scores["smooth"][0]  # the first frame is its own
    assert scores["plain"][1:] != scores["smooth"][1:]

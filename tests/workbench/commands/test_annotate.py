"""``workbench annotate``: proposals, strokes, protection of people's work, acceptance, bad input, concurrency, report.

Proposals are tuned while the workbench grows: these tests check behaviour
(what is written, kept, accumulated and refused), never a proposal's exact
pixels. Where a stroke is drawn, its pixels must carry its label: strokes are
hard seeds.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from freepath import synthetic
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.proposal import rasterise_strokes, simulated_click
from tests.conftest import data_path
from tests.workbench.commands.test_detect import rig_calibration
from workbench import cli
from workbench.commands._options import ANNOTATE_METHODS
from workbench.viz import entities as ent
from workbench.store.annotations import AnnotationStore, FrameRecord, FrameStatus
from workbench.store.session import SessionInfo, SessionReader, SessionWriter
from workbench.store.strokes import StrokeRecord, parse_strokes

SHAPE = (96, 160)  # rows, cols: small and lopsided, so that a swapped x and y shows
N_FRAMES = 4
START_NS = 1_700_000_000_000_000_000
# the default rig's field of view (525 px at 640 columns) at this size, so that ground and obstacles show
RIG = synthetic.Rig(shape=SHAPE, focal_px=525.0 * SHAPE[1] / 640)
COMMON = ("--num-disparities", 32, "--camera-height-m", RIG.height_m)
METHODS = tuple(ANNOTATE_METHODS.split(","))  # annotate's default
CLICK_RADIUS_PX = 3

runner = CliRunner()


BATCH_OPTIONS = {"--batch", "--frames", "--every", "--strokes", "--accept"}


def annotate(*args: object):
    """annotate in batch: without a batch option, over every frame (--batch), not on the labelling page
    (tests/workbench/annotating tests the page, its refusals of bad input included)."""
    words = list(map(str, args))
    batch = [] if BATCH_OPTIONS & set(words) else ["--batch"]
    return runner.invoke(cli.app, ["annotate", *batch, *words])


def run_on(session: Path, root: Path, *args: object):
    return annotate(session, "--annotations", root, *args, *COMMON)


def ok(result) -> None:
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"


def assert_refused(result, code: int, *words: str) -> None:
    """A non-zero exit with one line `error: ...` on stderr naming `words`, no traceback."""
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.output
    for word in words:
        assert word in lines[0], lines[0]


# -- sessions and stores -------------------------------------------------------------------------


def walk_frames(n_frames: int = N_FRAMES) -> list[synthetic.Frame]:
    return list(synthetic.walk(synthetic.default_world(), RIG, n_frames, supersample=1, noise_grey=1.0, rng=0))


def write_session(path: Path, *, n_frames: int = N_FRAMES, calibration: bool = True) -> Path:
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=START_NS)
    with SessionWriter(path, info=info, calibration=rig_calibration(RIG) if calibration else None) as writer:
        for frame in walk_frames(n_frames):
            time_ns = START_NS + frame.time_ns
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns + 1000)
    return path


def capture_times(session: Path) -> dict[int, int]:
    return {frame.index: frame.left_time_ns for frame in SessionReader(session).frames(decode=False)}


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("session") / "walk.mcap")


@pytest.fixture(scope="module")
def proposed(session, tmp_path_factory):
    """One first run over every frame; tests work on copies of its store."""
    root = tmp_path_factory.mktemp("proposed") / "ann"
    result = run_on(session, root)
    ok(result)
    return root, result


@pytest.fixture
def root(proposed, tmp_path) -> Path:
    """A copy of the first run's store: every frame proposed."""
    copy = tmp_path / "ann"
    shutil.copytree(proposed[0], copy)
    return copy


def store(root: Path) -> AnnotationStore:
    return AnnotationStore(root, "walk")


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under `root` with its bytes (empty when `root` does not exist)."""
    if not root.exists():
        return {}
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def entries(root: Path) -> dict[int, FrameRecord]:
    """The store's frame records as read back from its index, by index."""
    return {record.index: record for record in store(root).frames()}


def png(root: Path, index: int) -> tuple[str, bytes]:
    """Name and bytes of the file that holds frame `index`'s mask."""
    path = store(root).mask_path(index)
    return path.name, path.read_bytes()


MASK_NAME = re.compile(r"(\d{6})\.[0-9a-f]{8}\.png")
LOCK_NAME = re.compile(r"\.([\w-]+\.)?lock")  # .lock, and any other lock file the store keeps (.<name>.lock)


def assert_layout(folder: Path, indices) -> None:
    """The index, the lock and exactly one mask file NNNNNN.<8 hex>.png per frame of `indices`: no temporary file.

    Besides ``.lock``, the store may keep other empty lock files (``.<name>.lock``); nothing else."""
    names = sorted(p.name for p in folder.iterdir())
    masks = [name for name in names if MASK_NAME.fullmatch(name)]
    locks = [name for name in names if LOCK_NAME.fullmatch(name)]
    assert sorted(set(names) - set(masks) - set(locks)) == ["index.sqlite3"], names
    assert ".lock" in locks and all((folder / name).stat().st_size == 0 for name in locks), names
    assert sorted(int(MASK_NAME.fullmatch(name).group(1)) for name in masks) == sorted(indices), names
    records = AnnotationStore(folder.parent, folder.name).frames()
    assert sorted(r.mask_name for r in records) == masks  # each the mask its record points to


def fields_but(record: FrameRecord, *names: str) -> dict:
    return {f.name: getattr(record, f.name) for f in dataclasses.fields(record) if f.name not in names}


def write_strokes(path: Path, strokes: list[dict]) -> Path:
    path.write_text(json.dumps(strokes))
    return path


def interior_point(mask: np.ndarray, label: int, *, margin_px: float) -> list[int]:
    """``[x, y]`` of the pixel labelled `label` farthest from any other label (or the border)."""
    region = np.pad(mask == label, 1).astype(np.uint8)
    distance = cv2.distanceTransform(region, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    row, col = np.unravel_index(int(np.argmax(distance)), distance.shape)
    assert distance[row, col] > margin_px, f"no region of label {label} wider than {2 * margin_px} px"
    return [int(col), int(row)]


def corrections(mask: np.ndarray, frame: int) -> list[dict]:
    """A free click where the mask says not free, and a not-free click where it says free."""
    return [
        {"frame": frame, "label": "free", "points_xy": [interior_point(mask, NOT_FREE, margin_px=CLICK_RADIUS_PX + 1)],
         "radius_px": CLICK_RADIUS_PX},
        {"frame": frame, "label": "not_free", "points_xy": [interior_point(mask, FREE, margin_px=CLICK_RADIUS_PX + 1)],
         "radius_px": CLICK_RADIUS_PX},
    ]


def assert_strokes_hold(mask: np.ndarray, strokes: list) -> None:
    """Every pixel a stroke covers (later strokes over earlier) carries that stroke's label."""
    drawn = rasterise_strokes([s.to_stroke() for s in parse_strokes(list(strokes))], mask.shape)
    assert (drawn != IGNORE).any()
    covered = drawn != IGNORE
    wrong = np.count_nonzero(mask[covered] != drawn[covered])
    assert wrong == 0, f"{wrong} stroke pixel(s) of {np.count_nonzero(covered)} lost their label"


# -- a first run ---------------------------------------------------------------------------------


def test_a_first_run_proposes_every_frame(session, proposed):
    root, result = proposed
    assert f"{N_FRAMES} frame(s) in {root / 'walk'} ({N_FRAMES} proposed)" in result.output
    times = capture_times(session)
    records = store(root).frames()
    assert [r.index for r in records] == list(range(N_FRAMES))
    for record in records:
        assert record.status is FrameStatus.PROPOSED
        assert record.capture_time_ns == times[record.index]
        assert record.methods == METHODS
        assert {"proposal", "stereo", "detectors"} <= set(record.params)
        assert set(record.params["detectors"]) == set(METHODS)
        assert record.params["stereo"]["num_disparities"] == 32
        assert record.params["camera_height_m"] == RIG.height_m
        assert record.params["previous_frame"] == (None if record.index == 0 else record.index - 1)
        assert record.strokes == ()
        assert [h.status for h in record.history] == [FrameStatus.PROPOSED]
        assert record.history[0].time_ns > 0
        mask = store(root).read_mask(record.index)
        assert mask.shape == SHAPE and mask.dtype == np.uint8
        assert set(np.unique(mask).tolist()) == {NOT_FREE, FREE}  # the walk has ground and obstacles
    with Image.open(store(root).mask_path(0)) as image:
        assert image.mode == "P" and image.size == (SHAPE[1], SHAPE[0])
    assert store(root).session_path() == str(session)
    assert_layout(root / "walk", range(N_FRAMES))


def test_the_summary_lists_each_frame(proposed):
    _, result = proposed
    for column in ("frame", "done", "status", "strokes", "free %"):
        assert column in result.output
    assert result.output.count("proposed") >= 2 * N_FRAMES


def test_methods_choose_the_detectors_and_their_settings(session, tmp_path):
    ok(run_on(session, tmp_path / "ann", "--methods", "linear,vdisparity", "--frames", "1"))
    (record,) = store(tmp_path / "ann").frames()
    assert record.methods == ("linear", "vdisparity") and set(record.params["detectors"]) == {"linear", "vdisparity"}


def test_an_unknown_method_lists_the_known(session, tmp_path):
    result = run_on(session, tmp_path / "ann", "--methods", "fuzzy,nope")
    assert_refused(result, 3, "nope", "linear", "vdisparity")
    assert not (tmp_path / "ann").exists()


# -- which frames --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("--frames", "0,2"), [0, 2]),
        (("--frames", "2, 0,2"), [0, 2]),
        (("--every", 2), [0, 2]),
        (("--every", 3), [0, 3]),
        (("--every", 9), [0]),
    ],
)
def test_frames_and_every_choose_the_frames(session, tmp_path, args, expected):
    ok(run_on(session, tmp_path / "ann", *args))
    assert [r.index for r in store(tmp_path / "ann").frames()] == expected
    assert_layout(tmp_path / "ann" / "walk", expected)


def test_frames_with_every_is_a_usage_error(session, tmp_path):
    result = run_on(session, tmp_path / "ann", "--frames", "0,2", "--every", 2)
    assert_refused(result, 2, "--frames", "--every", "not both")
    assert not (tmp_path / "ann").exists()


def test_unknown_frames_are_named(session, root):
    before = snapshot(root)
    result = run_on(session, root, "--frames", "1,7,9")
    assert_refused(result, 2, "--frames", "'7,9'", "0 to 3")  # the unknown ones only
    assert snapshot(root) == before


@pytest.mark.parametrize("text", ["a", "1,,2", "1.5", "", "0:2:x"])
def test_malformed_frame_lists_are_usage_errors(session, tmp_path, text):
    result = run_on(session, tmp_path / "ann", "--frames", text)
    assert_refused(result, 2, "--frames", "frame indices", "START:STOP")
    assert not (tmp_path / "ann").exists()


def test_every_below_one_is_refused_by_the_option(session, tmp_path):
    result = run_on(session, tmp_path / "ann", "--every", 0)
    assert result.exit_code == 2 and "--every" in result.output
    assert not (tmp_path / "ann").exists()


# -- strokes -------------------------------------------------------------------------------------


def test_strokes_edit_their_frame_and_their_pixels_carry_their_label(session, root, tmp_path):
    before = {i: (png(root, i), entries(root)[i]) for i in range(N_FRAMES)}
    strokes = corrections(store(root).read_mask(1), 1)
    result = run_on(session, root, "--strokes", write_strokes(tmp_path / "s.json", strokes))
    ok(result)
    assert "1 edited" in result.output
    record = store(root).get(1)
    assert record.status is FrameStatus.EDITED
    assert list(record.strokes) == [{**s, "points_xy": [[float(v) for v in p] for p in s["points_xy"]],
                                     "radius_px": float(s["radius_px"])} for s in strokes]
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.EDITED]
    assert record.capture_time_ns == capture_times(session)[1] and record.methods == METHODS
    mask = store(root).read_mask(1)
    (x_free, y_free), (x_not, y_not) = strokes[0]["points_xy"][0], strokes[1]["points_xy"][0]
    assert mask[y_free, x_free] == FREE and mask[y_not, x_not] == NOT_FREE
    assert_strokes_hold(mask, list(record.strokes))
    # strokes alone recompute only their frames: the others are untouched
    for i in (0, 2, 3):
        assert (png(root, i), entries(root)[i]) == before[i]


def test_a_second_strokes_file_accumulates_without_force(session, root, tmp_path):
    first = corrections(store(root).read_mask(2), 2)
    ok(run_on(session, root, "--strokes", write_strokes(tmp_path / "a.json", first)))
    mask = store(root).read_mask(2)
    row = int(np.argmax(np.count_nonzero(mask == FREE, axis=1)))  # the row with most free pixels
    cols = np.flatnonzero(mask[row] == FREE)
    line = {"frame": 2, "label": "not_free", "points_xy": [[int(cols[0]), row], [int(cols[-1]), row]], "radius_px": 1.5}
    result = run_on(session, root, "--strokes", write_strokes(tmp_path / "b.json", [line]))
    ok(result)
    record = store(root).get(2)
    assert record.status is FrameStatus.EDITED
    assert [s["label"] for s in record.strokes] == ["free", "not_free", "not_free"]
    assert record.strokes[:2] == tuple(parse_strokes(first)[i].to_json() for i in range(2))
    assert record.strokes[2] == parse_strokes([line])[0].to_json()
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.EDITED, FrameStatus.EDITED]
    final = store(root).read_mask(2)
    assert_strokes_hold(final, list(record.strokes))
    assert np.all(final[row, cols[0]:cols[-1] + 1] == NOT_FREE)


def test_strokes_on_several_frames_edit_each_of_them(session, root, tmp_path):
    strokes = corrections(store(root).read_mask(0), 0) + corrections(store(root).read_mask(3), 3)
    ok(run_on(session, root, "--strokes", write_strokes(tmp_path / "s.json", strokes)))
    for frame in (0, 3):
        record = store(root).get(frame)
        assert record.status is FrameStatus.EDITED
        assert [s["frame"] for s in record.strokes] == [frame, frame]
        assert_strokes_hold(store(root).read_mask(frame), list(record.strokes))
    assert store(root).get(1).status is FrameStatus.PROPOSED and len(store(root).get(1).history) == 1


@pytest.mark.parametrize(("args", "recomputed"), [(("--frames", "0"), {0, 2}), (("--every", 3), {0, 2, 3})])
def test_strokes_with_frames_or_every_recompute_those_frames_too(session, root, tmp_path, args, recomputed):
    before = {i: (png(root, i), entries(root)[i]) for i in range(N_FRAMES)}
    strokes = corrections(store(root).read_mask(2), 2)
    ok(run_on(session, root, *args, "--strokes", write_strokes(tmp_path / "s.json", strokes)))
    for i in range(N_FRAMES):
        if i in recomputed:
            assert len(store(root).get(i).history) == 2, i
        else:
            assert (png(root, i), entries(root)[i]) == before[i], i
    assert store(root).get(2).status is FrameStatus.EDITED
    assert_strokes_hold(store(root).read_mask(2), list(store(root).get(2).strokes))
    assert store(root).get(0).status is FrameStatus.PROPOSED


def test_strokes_on_a_fresh_store_make_an_edited_frame(session, proposed, tmp_path):
    strokes = corrections(store(proposed[0]).read_mask(1), 1)
    ok(run_on(session, tmp_path / "ann", "--strokes", write_strokes(tmp_path / "s.json", strokes)))
    (record,) = store(tmp_path / "ann").frames()
    assert record.index == 1 and record.status is FrameStatus.EDITED and len(record.strokes) == 2
    assert [h.status for h in record.history] == [FrameStatus.EDITED]
    assert_strokes_hold(store(tmp_path / "ann").read_mask(1), list(record.strokes))


# -- people's work is kept -----------------------------------------------------------------------


def imported_labels() -> np.ndarray:
    """Frame 2's exact labels with a don't-care band on top, as a data set's ground truth has (no proposal has 255)."""
    labels = walk_frames()[2].labels.copy()
    labels[:10] = IGNORE
    return labels


def protect(session: Path, root: Path, tmp_path: Path) -> list[dict]:
    """Frame 0 edited (strokes), 1 reviewed (--accept), 2 imported (the walk's exact labels); 3 stays proposed."""
    strokes = corrections(store(root).read_mask(0), 0)
    ok(run_on(session, root, "--strokes", write_strokes(tmp_path / "protect.json", strokes)))
    ok(run_on(session, root, "--accept", "1"))
    labels = imported_labels()
    store(root).write(2, labels, status=FrameStatus.IMPORTED, capture_time_ns=capture_times(session)[2])
    assert [r.status for r in store(root).frames()] == [
        FrameStatus.EDITED, FrameStatus.REVIEWED, FrameStatus.IMPORTED, FrameStatus.PROPOSED]
    return strokes


def test_a_rerun_keeps_edited_reviewed_and_imported_frames(session, root, tmp_path):
    protect(session, root, tmp_path)
    before = {i: (png(root, i), entries(root)[i]) for i in range(N_FRAMES)}
    result = run_on(session, root)
    ok(result)
    assert "3 kept" in result.output and "1 proposed" in result.output
    for i in (0, 1, 2):
        assert (png(root, i), entries(root)[i]) == before[i], i
    assert len(store(root).get(3).history) == 2  # the proposal alone is recomputed
    assert store(root).get(3).status is FrameStatus.PROPOSED


def test_force_recomputes_edited_reviewed_and_imported_frames(session, root, tmp_path):
    strokes = protect(session, root, tmp_path)
    before = {i: entries(root)[i] for i in range(N_FRAMES)}
    ok(run_on(session, root, "--force"))
    after = {r.index: r for r in store(root).frames()}
    for i in range(N_FRAMES):
        assert len(after[i].history) == len(before[i].history) + 1, i
        assert after[i].history[:-1] == before[i].history and after[i].version == before[i].version + 1, i
    # the edited frame is rebuilt from its strokes and stays edited
    assert after[0].status is FrameStatus.EDITED and after[0].strokes == before[0].strokes
    assert len(after[0].strokes) == len(strokes)
    assert_strokes_hold(store(root).read_mask(0), list(after[0].strokes))
    # the reviewed and the imported frame are proposals again
    assert after[1].status is FrameStatus.PROPOSED and after[2].status is FrameStatus.PROPOSED
    assert after[2].methods == METHODS
    assert set(np.unique(store(root).read_mask(2)).tolist()) <= {NOT_FREE, FREE}


def test_strokes_on_an_imported_frame_need_force(session, root, tmp_path):
    proposed_2 = store(root).read_mask(2)
    labels = imported_labels()
    store(root).write(2, labels, status=FrameStatus.IMPORTED, capture_time_ns=capture_times(session)[2])
    on_1_and_2 = corrections(store(root).read_mask(1), 1)[:1] + corrections(proposed_2, 2)
    strokes = write_strokes(tmp_path / "s.json", on_1_and_2)
    before = snapshot(root)
    refused = run_on(session, root, "--strokes", strokes, "--report", tmp_path / "r.rrd")
    assert_refused(refused, 1, "frame(s) 2", "imported", "--force", "Nothing was written")
    assert snapshot(root) == before and not (tmp_path / "r.rrd").exists()
    np.testing.assert_array_equal(store(root).read_mask(2), labels)

    ok(run_on(session, root, "--strokes", strokes, "--force"))
    record = store(root).get(2)
    assert record.status is FrameStatus.EDITED and len(record.strokes) == 2
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.IMPORTED, FrameStatus.EDITED]
    mask = store(root).read_mask(2)
    assert IGNORE not in mask
    assert_strokes_hold(mask, list(record.strokes))


def test_strokes_on_a_mask_corrected_in_another_tool_do_not_discard_it(session, root, tmp_path):
    # what `workbench import cvat` stores: a person's mask, status edited, no strokes, its origin in params
    painted = np.full(SHAPE, NOT_FREE, np.uint8)
    painted[60:, 20:140] = FREE
    store(root).write(1, painted, status=FrameStatus.EDITED, capture_time_ns=capture_times(session)[1],
                      params={"imported_from": {"format": "cvat", "file": "walk.zip"}})
    before = snapshot(root)
    strokes = [{"frame": 1, "label": "not_free", "points_xy": [[80, 80]], "radius_px": 3}]
    result = run_on(session, root, "--strokes", write_strokes(tmp_path / "s.json", strokes))
    if result.exit_code == 0:  # accepted: the painted mask must survive outside the stroke
        drawn = rasterise_strokes([s.to_stroke() for s in parse_strokes(strokes)], SHAPE)
        np.testing.assert_array_equal(store(root).read_mask(1)[drawn == IGNORE], painted[drawn == IGNORE])
    else:  # or refused like imported ground truth, with nothing written
        assert_refused(result, 1, "--force")
        assert snapshot(root) == before


# -- accepting -----------------------------------------------------------------------------------


def test_accept_marks_a_frame_reviewed_and_keeps_its_mask(session, root):
    before = {i: (png(root, i), entries(root)[i]) for i in range(N_FRAMES)}
    result = run_on(session, root, "--accept", "1")
    ok(result)
    assert "1 accepted" in result.output
    record = store(root).get(1)
    assert record.status is FrameStatus.REVIEWED
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.REVIEWED]
    assert png(root, 1) == before[1][0]  # the same mask file
    assert fields_but(record, "status", "history", "version") == fields_but(before[1][1], "status", "history", "version")
    assert record.history[:-1] == before[1][1].history and record.version == before[1][1].version + 1
    for i in (0, 2, 3):
        assert (png(root, i), entries(root)[i]) == before[i]
    # accepting again changes nothing
    again = snapshot(root)
    ok(run_on(session, root, "--accept", "1"))
    assert snapshot(root) == again


def test_accept_all_marks_every_stored_frame_reviewed(session, root):
    masks = {i: png(root, i) for i in range(N_FRAMES)}
    result = run_on(session, root, "--accept", "all")
    ok(result)
    assert f"{N_FRAMES} accepted" in result.output
    assert [r.status for r in store(root).frames()] == [FrameStatus.REVIEWED] * N_FRAMES
    assert {i: png(root, i) for i in range(N_FRAMES)} == masks


def test_accept_of_a_frame_without_a_mask_outside_the_run_is_a_usage_error(session, tmp_path):
    root = tmp_path / "ann"
    ok(run_on(session, root, "--frames", "0"))
    before = snapshot(root)
    result = run_on(session, root, "--accept", "0,2")
    assert_refused(result, 2, "--accept", "frames that have a mask or are annotated in this run", "'2'")
    assert snapshot(root) == before
    # the same frame annotated in this run can be accepted: written as proposed, then marked reviewed
    ok(run_on(session, root, "--frames", "2", "--accept", "2"))
    record = store(root).get(2)
    assert record.status is FrameStatus.REVIEWED
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.REVIEWED]
    assert store(root).get(0).status is FrameStatus.PROPOSED


def test_a_malformed_accept_is_a_usage_error(session, root):
    before = snapshot(root)
    assert_refused(run_on(session, root, "--accept", "one"), 2, "--accept")
    assert snapshot(root) == before


# -- bad input -----------------------------------------------------------------------------------

GOOD = {"frame": 0, "label": "free", "points_xy": [[80, 90]], "radius_px": 3}
BAD_STROKES = {
    "missing": (None, ["no such file"]),
    "invalid-json": ('[{"frame": 0, "label": "free",', ["not valid JSON", "line 1"]),
    "not-a-list": (json.dumps(GOOD), ["expected a JSON list", "dict"]),
    "unknown-label": ([GOOD, {**GOOD, "label": "grass"}], ["stroke 1", "label", "'grass'"]),
    "unknown-field": ([GOOD, {**GOOD, "colour": "red"}], ["stroke 1", "unknown field", "colour"]),
    "negative-frame": ([GOOD, {**GOOD, "frame": -1}], ["stroke 1", "frame", "-1"]),
    "x-outside": ([GOOD, {**GOOD, "points_xy": [[10, 10], [160, 10]]}], ["[160, 10]", "outside the 160x96 image"]),
    "y-outside": ([GOOD, {**GOOD, "points_xy": [[10, 96]]}], ["[10, 96]", "outside the 160x96 image"]),
    "negative-point": ([GOOD, {**GOOD, "points_xy": [[-3, 10]]}], ["[-3, 10]", "outside"]),
    "unknown-frame": ([GOOD, {**GOOD, "frame": 4}], ["frame 4", "no such frame", "0 to 3"]),
    "zero-radius": ([GOOD, {**GOOD, "radius_px": 0}], ["radius_px", "(0, 500]"]),
    "negative-radius": ([GOOD, {**GOOD, "radius_px": -2}], ["radius_px", "-2"]),
    "no-points": ([GOOD, {**GOOD, "points_xy": []}], ["points_xy", "non-empty"]),
}


@pytest.mark.parametrize("case", sorted(BAD_STROKES))
def test_bad_strokes_are_refused_and_nothing_is_written(session, root, tmp_path, case):
    content, words = BAD_STROKES[case]
    path = tmp_path / "s.json"
    if content is not None:
        path.write_text(content if isinstance(content, str) else json.dumps(content))
    before = snapshot(root)
    result = run_on(session, root, "--strokes", path, "--report", tmp_path / "r.rrd")
    assert_refused(result, 2, *words)
    assert snapshot(root) == before
    assert not (tmp_path / "r.rrd").exists()


def test_a_huge_integer_in_the_strokes_is_refused_with_a_message(session, root, tmp_path):
    path = tmp_path / "s.json"
    path.write_text('[{"frame": 0, "label": "free", "points_xy": [[1' + "0" * 400 + ', 10]]}]')
    before = snapshot(root)
    assert_refused(run_on(session, root, "--strokes", path), 2, "points_xy")
    assert snapshot(root) == before


def test_strokes_broken_by_hand_in_the_store_are_named(session, root, tmp_path):
    ok(run_on(session, root, "--strokes", write_strokes(tmp_path / "a.json", corrections(store(root).read_mask(1), 1))))
    record = store(root).get(1)
    broken = [dict(stroke) for stroke in record.strokes]
    broken[0]["label"] = "grass"  # another tool, or a person, wrote strokes annotate cannot read: the mask kept
    store(root).write(1, store(root).read_mask(1), status=record.status, capture_time_ns=record.capture_time_ns,
                      source_name=record.source_name, methods=record.methods, params=record.params, strokes=broken,
                      expected_version=record.version)
    before = snapshot(root)
    more = write_strokes(tmp_path / "b.json", [{"frame": 1, "label": "free", "points_xy": [[5, 90]]}])
    assert_refused(run_on(session, root, "--strokes", more), 2, "strokes of frame 1", "label", "'grass'")
    assert snapshot(root) == before


V1_STORE = Path(__file__).parents[1] / "data" / "store_v1"


def v1_store(root: Path) -> Path:
    """A version-1 store of the session 'walk' (manifest.json, no index yet), as the code of version 1 left it
    (with the lock file it took around every write); returns its manifest."""
    shutil.copytree(V1_STORE, root)
    (root / "walk" / ".lock").touch()
    assert not (root / "walk" / "index.sqlite3").exists()
    return root / "walk" / "manifest.json"


RUNS = pytest.mark.parametrize("args", [(), ("--accept", "all"), ("--force",), ("--strokes", "STROKES")],
                               ids=["plain", "accept", "force", "strokes"])


@RUNS
def test_a_version_1_manifest_edited_into_invalid_json_is_reported_and_left_as_it_was(session, tmp_path, args):
    root = tmp_path / "ann"
    manifest = v1_store(root)
    manifest.write_text(manifest.read_text()[:-40])  # cut off: no longer JSON
    strokes = write_strokes(tmp_path / "s.json", [GOOD])
    args = [strokes if a == "STROKES" else a for a in args]
    before = snapshot(root)
    result = run_on(session, root, *args, "--report", tmp_path / "r.rrd")
    assert_refused(result, 4, str(manifest), "not valid JSON", "nothing was changed")
    assert snapshot(root) == before  # not migrated: no index, the manifest as it was
    assert not (tmp_path / "r.rrd").exists()


@RUNS
def test_a_garbage_index_is_reported_and_left_as_it_was(session, root, tmp_path, args):
    index = root / "walk" / "index.sqlite3"
    index.write_bytes(b"not an SQLite database\n" * 100)
    strokes = write_strokes(tmp_path / "s.json", [GOOD])
    args = [strokes if a == "STROKES" else a for a in args]
    before = snapshot(root)
    result = run_on(session, root, *args, "--report", tmp_path / "r.rrd")
    assert_refused(result, 4, str(index), "cannot be read", "nothing was changed")
    assert snapshot(root) == before
    assert not (tmp_path / "r.rrd").exists()


def test_a_manifest_that_is_json_but_not_a_manifest_is_reported(session, tmp_path):
    root = tmp_path / "ann"
    manifest = v1_store(root)
    manifest.write_text('{"version": 1, "frames": []}')
    before = snapshot(root)
    assert_refused(run_on(session, root), 4, "not a workbench annotation manifest", "'session'")
    assert snapshot(root) == before


def test_a_manifest_json_cannot_decode_is_reported(session, tmp_path):
    root = tmp_path / "ann"
    manifest = v1_store(root)
    text = manifest.read_text()
    assert '"index": 1,' in text
    manifest.write_text(text.replace('"index": 1,', '"index": 1' + "0" * 5000 + ",", 1))
    before = snapshot(root)
    assert_refused(run_on(session, root), 4, str(manifest))
    assert snapshot(root) == before


@pytest.mark.parametrize("name", ["..mcap", "...mcap"])
def test_a_session_stem_that_leads_outside_the_store_is_refused(tmp_path, name):
    session = write_session(tmp_path / name, n_frames=1)
    root = tmp_path / "data" / "ann"
    result = run_on(session, root)
    assert_refused(result, 2, "session stem", "plain folder name")
    assert not (tmp_path / "data").exists()


def test_a_session_folder_linked_outside_the_store_is_refused(session, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    root = tmp_path / "ann"
    root.mkdir()
    (root / "walk").symlink_to(outside, target_is_directory=True)
    result = run_on(session, root)
    assert_refused(result, 2, "'walk'", "resolves outside")
    assert list(outside.iterdir()) == [] and [p.name for p in root.iterdir()] == ["walk"]


def test_a_report_that_is_not_rrd_is_a_usage_error(session, root, tmp_path):
    before = snapshot(root)
    assert_refused(run_on(session, root, "--report", tmp_path / "r.txt"), 2, "--report", ".rrd")
    assert snapshot(root) == before and not (tmp_path / "r.txt").exists()


def test_an_existing_report_is_kept_without_overwrite(session, root, tmp_path):
    report = tmp_path / "r.rrd"
    report.write_bytes(b"keep")
    before = snapshot(root)
    result = run_on(session, root, "--report", report)
    assert result.exit_code != 0
    assert_refused(result, result.exit_code, str(report), "--overwrite")
    assert report.read_bytes() == b"keep" and snapshot(root) == before
    ok(run_on(session, root, "--report", report, "--overwrite", "--frames", "0"))
    assert report.read_bytes() != b"keep" and report.stat().st_size > 1000


def test_a_report_in_a_missing_folder_is_written_there(session, root, tmp_path):
    report = tmp_path / "no" / "deeper" / "r.rrd"
    ok(run_on(session, root, "--report", report, "--frames", "0"))
    assert report.is_file() and report.stat().st_size > 1000


@pytest.mark.parametrize(("content", "words"), [(b"not an mcap file at all\n" * 20, ["not a workbench session"]),
                                                (b"", ["empty"])], ids=["garbage", "empty"])
def test_a_garbage_session_is_refused(tmp_path, content, words):
    (tmp_path / "bad.mcap").write_bytes(content)
    assert_refused(run_on(tmp_path / "bad.mcap", tmp_path / "ann"), 4, str(tmp_path / "bad.mcap"), *words)
    assert not (tmp_path / "ann").exists()


def test_a_missing_session_is_refused(tmp_path):
    assert_refused(run_on(tmp_path / "absent.mcap", tmp_path / "ann"), 4, "absent.mcap")
    assert not (tmp_path / "ann").exists()


def test_a_session_without_frames_is_refused(tmp_path):
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=30.0, start_time_ns=START_NS)
    with SessionWriter(tmp_path / "empty.mcap", info=info, calibration=rig_calibration(RIG)):
        pass
    assert_refused(run_on(tmp_path / "empty.mcap", tmp_path / "ann"), 1, "no frames")
    assert not (tmp_path / "ann").exists()


def test_a_session_without_calibration_points_to_the_option(tmp_path):
    bare = write_session(tmp_path / "bare.mcap", n_frames=1, calibration=False)
    result = run_on(bare, tmp_path / "ann")
    assert result.exit_code != 0
    assert_refused(result, result.exit_code, "--calibration")
    assert not (tmp_path / "ann").exists()


# -- two runs at once ----------------------------------------------------------------------------


def test_two_runs_at_once_on_one_folder_keep_both_frames(session, tmp_path):
    root = tmp_path / "ann"
    command = [sys.executable, "-m", "workbench.cli", "annotate", str(session), "--annotations", str(root),
               *map(str, COMMON)]
    runs = [subprocess.Popen([*command, "--frames", frames], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for frames in ("0,2", "1,3")]
    outputs = [run.communicate(timeout=300) for run in runs]
    for run, (out, err) in zip(runs, outputs):
        assert run.returncode == 0, out + err
    records = store(root).frames()  # a valid index
    assert [r.index for r in records] == list(range(N_FRAMES))
    assert all(r.status is FrameStatus.PROPOSED and len(r.history) == 1 and r.version == 1 for r in records)
    for i in range(N_FRAMES):
        assert store(root).read_mask(i).shape == SHAPE
    assert_layout(root / "walk", range(N_FRAMES))


# -- the review recording ------------------------------------------------------------------------


def rrd_cells(path: Path) -> tuple[dict, dict, dict, int]:
    """Temporal cells {(entity, component): {frame: cell}}, capture times {entity: {frame: ns}},
    static components {entity: set}, and the number of blueprints, read with rerun's RrdReader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    cells: dict = collections.defaultdict(dict)
    times: dict = collections.defaultdict(dict)
    static: dict = collections.defaultdict(set)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        components = [n for n in batch.schema.names if ":" in n and not n.startswith("rerun.")]
        if chunk.is_static:
            static[chunk.entity_path] |= set(components)
            continue
        frames = batch.column(ent.FRAME_TIMELINE).to_pylist()
        for frame, time_ns in zip(frames, batch.column(ent.CAPTURE_TIME_TIMELINE).cast("int64").to_pylist()):
            times[chunk.entity_path][frame] = time_ns
        for name in components:
            for frame, cell in zip(frames, batch.column(name).to_pylist()):
                if cell is not None:
                    cells[(chunk.entity_path, name)][frame] = cell
    return cells, times, static, len(reader.blueprints())


def logged_image(cells: dict, entity: str, frame: int) -> np.ndarray:
    buffer = cells[(entity, "SegmentationImage:buffer")][frame][0]
    return np.frombuffer(bytes(buffer), np.uint8).reshape(SHAPE)


REVIEW_STROKES = [
    {"frame": 1, "label": "free", "points_xy": [[80, 85]], "radius_px": 3},
    {"frame": 1, "label": "not_free", "points_xy": [[10, 10], [40, 12], [60, 30]], "radius_px": 2},
]


@pytest.fixture(scope="module")
def reviewed(session, tmp_path_factory):
    """A run with --report (frames 0 and 1, strokes on 1), then a second one where frame 1 is kept."""
    folder = tmp_path_factory.mktemp("review")
    root = folder / "ann"
    strokes = write_strokes(folder / "s.json", REVIEW_STROKES)
    first = run_on(session, root, "--frames", "0,1", "--strokes", strokes, "--report", folder / "a.rrd")
    ok(first)
    masks = {i: store(root).read_mask(i) for i in (0, 1)}
    second = run_on(session, root, "--frames", "1,2", "--report", folder / "b.rrd")
    ok(second)
    return folder, first, second, masks, root


def test_the_report_is_written_atomically_and_named(reviewed):
    folder, first, second, _, _ = reviewed
    assert f"review: rerun {folder / 'a.rrd'}" in first.output
    assert f"review: rerun {folder / 'b.rrd'}" in second.output
    assert sorted(p.name for p in folder.iterdir()) == ["a.rrd", "ann", "b.rrd", "s.json"]  # no temporary file


def test_rerun_verifies_the_report(reviewed):
    executable = shutil.which("rerun")
    if executable is None:
        pytest.skip("the rerun CLI (rerun-sdk) is not on PATH")
    for name in ("a.rrd", "b.rrd"):
        done = subprocess.run([executable, "rrd", "verify", str(reviewed[0] / name)], capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        # `rerun rrd verify` exits 0 on a file it cannot read too: it then counts "0 files verified"
        assert "1 file verified without error" in done.stdout + done.stderr, done.stdout + done.stderr


def test_the_report_holds_each_processed_frame(session, reviewed):
    folder, _, _, masks, _ = reviewed
    cells, times, static, blueprints = rrd_cells(folder / "a.rrd")
    assert blueprints == 1
    expected = {
        ent.ANNOTATE_IMAGE: "EncodedImage:blob",
        ent.ANNOTATE_SEEDS: "SegmentationImage:buffer",
        ent.ANNOTATE_PROPOSAL: "SegmentationImage:buffer",
        ent.ANNOTATE_MASK: "SegmentationImage:buffer",
        ent.ANNOTATE_FRAME_INFO: "TextDocument:text",
    }
    session_times = capture_times(session)
    for entity, component in expected.items():
        assert sorted(cells[(entity, component)]) == [0, 1], entity
        assert times[entity] == {i: session_times[i] for i in (0, 1)}, entity
    for entity in (ent.ANNOTATE_SEEDS, ent.ANNOTATE_PROPOSAL, ent.ANNOTATE_MASK):
        assert "AnnotationContext:context" in static[entity], entity
    for frame in (0, 1):
        np.testing.assert_array_equal(logged_image(cells, ent.ANNOTATE_MASK, frame), masks[frame])
        assert set(np.unique(logged_image(cells, ent.ANNOTATE_PROPOSAL, frame)).tolist()) <= {NOT_FREE, FREE}
        assert set(np.unique(logged_image(cells, ent.ANNOTATE_SEEDS, frame)).tolist()) <= {0, 1, 2, 3}
    info = {frame: str(cell) for frame, cell in cells[(ent.ANNOTATE_FRAME_INFO, "TextDocument:text")].items()}
    assert "proposed" in info[0] and "edited" in info[1] and "2 stroke(s)" in info[1]


def test_the_report_shows_the_strokes_where_they_were_drawn(reviewed):
    folder = reviewed[0]
    cells, _, _, _ = rrd_cells(folder / "a.rrd")
    clicks = cells[(ent.ANNOTATE_CLICKS, "Points2D:positions")]
    assert sorted(clicks) == [1]
    np.testing.assert_allclose(np.array(clicks[1], float), [[80, 85]])  # x, y as given
    assert cells[(ent.ANNOTATE_CLICKS, "Points2D:class_ids")][1] == [FREE]
    lines = cells[(ent.ANNOTATE_STROKES, "LineStrips2D:strips")]
    assert sorted(lines) == [1]
    np.testing.assert_allclose(np.array(lines[1][0], float), REVIEW_STROKES[1]["points_xy"])
    assert cells[(ent.ANNOTATE_STROKES, "LineStrips2D:class_ids")][1] == [NOT_FREE]
    # a frame without strokes clears them, so that the viewer does not show the last frame's
    assert 0 in cells[(ent.ANNOTATE_STROKES, "Clear:is_recursive")]
    assert 0 in cells[(ent.ANNOTATE_CLICKS, "Clear:is_recursive")]


def test_the_report_of_a_kept_frame_shows_its_stored_mask(reviewed):
    folder, _, second, masks, root = reviewed
    assert "1 kept" in second.output
    cells, _, _, _ = rrd_cells(folder / "b.rrd")
    assert sorted(cells[(ent.ANNOTATE_MASK, "SegmentationImage:buffer")]) == [1, 2]
    np.testing.assert_array_equal(logged_image(cells, ent.ANNOTATE_MASK, 1), masks[1])
    np.testing.assert_array_equal(logged_image(cells, ent.ANNOTATE_MASK, 2), store(root).read_mask(2))
    assert sorted(cells[(ent.ANNOTATE_IMAGE, "EncodedImage:blob")]) == [1, 2]
    assert sorted(cells[(ent.ANNOTATE_PROPOSAL, "SegmentationImage:buffer")]) == [2]  # a kept frame has none
    assert "edited" in str(cells[(ent.ANNOTATE_FRAME_INFO, "TextDocument:text")][1])


# -- real data -----------------------------------------------------------------------------------


def test_kitti_ground_truth_is_kept_until_forced_and_a_simulated_click_holds(tmp_path):
    source = data_path("kitti_road_train")
    root, session = tmp_path / "ann", tmp_path / "kitti.mcap"
    ok(runner.invoke(cli.app, ["import", "kitti", str(source), "-o", str(session), "--annotations", str(root)]))
    kitti = AnnotationStore(root, "kitti")
    truth = kitti.read_mask(0)
    before = snapshot(root)
    old = {r.index: r for r in kitti.frames()}
    click = {"frame": 0, "label": "free", "points_xy": [interior_point(truth, FREE, margin_px=10)], "radius_px": 6}
    refused = annotate(session, "--annotations", root, "--strokes", write_strokes(tmp_path / "a.json", [click]))
    assert_refused(refused, 1, "imported", "--force")
    kept = annotate(session, "--annotations", root, "--frames", "0")
    ok(kept)
    assert "1 kept" in kept.output
    assert snapshot(root) == before

    ok(annotate(session, "--annotations", root, "--frames", "0", "--force"))
    assert kitti.get(0).status is FrameStatus.PROPOSED
    proposal = kitti.read_mask(0)
    assert proposal.shape == truth.shape and set(np.unique(proposal).tolist()) <= {NOT_FREE, FREE}
    # the simulated annotator of NoC@90 clicks the middle of the largest wrong region
    stroke = simulated_click(proposal, truth, radius_px=6)
    if stroke is None:
        pytest.skip("the proposal of KITTI frame 0 is already exact: nothing to click")
    record = StrokeRecord.from_stroke(0, stroke).to_json()
    ok(annotate(session, "--annotations", root, "--strokes", write_strokes(tmp_path / "b.json", [record])))
    edited = kitti.get(0)
    assert edited.status is FrameStatus.EDITED and list(edited.strokes) == [record]
    mask = kitti.read_mask(0)
    col, row = (int(v) for v in record["points_xy"][0])
    assert proposal[row, col] != truth[row, col] and mask[row, col] == truth[row, col]
    assert_strokes_hold(mask, list(edited.strokes))
    after = snapshot(root)
    assert_layout(root / "kitti", range(28))
    # frame 0's mask is a new file, its old one is gone; the index changed; the other 27 masks are untouched
    new_locks = {name for name in set(after) - set(before) if LOCK_NAME.fullmatch(Path(name).name) and not after[name]}
    assert set(after) - set(before) - new_locks == {f"kitti/{edited.mask_name}"}
    assert set(before) - set(after) == {f"kitti/{old[0].mask_name}"}
    assert {name for name in before if name in after and before[name] != after[name]} == {"kitti/index.sqlite3"}
    new = {r.index: r for r in kitti.frames()}
    assert {i: r for i, r in new.items() if i != 0} == {i: r for i, r in old.items() if i != 0}

"""The annotation store: masks as palette PNGs, the index, conflicts, locking and bad input."""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import shutil
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from workbench.store.annotations import FREE, IGNORE, NOT_FREE, AnnotationConflictError, AnnotationPathError, AnnotationStore, FrameNotFoundError, FrameStatus, InvalidAnnotationError, ManifestError, MaskFileError, MaskKind, session_stem
from workbench.errors import WorkbenchError, exit_code_for


def _mask(rows: int = 6, cols: int = 9, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).choice(np.array([NOT_FREE, FREE, IGNORE], np.uint8), size=(rows, cols))


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


MASK_NAME = re.compile(r"(\d{6})\.[0-9a-f]{8}\.png")
V1_STORE = Path(__file__).parents[1] / "data" / "store_v1"


def _v1_store(root: Path) -> AnnotationStore:
    """A copy of a version-1 store (manifest.json, masks 000000.png ...) under `root`, as the code of version 1 left it:
    with the lock file it took around every write. No index yet."""
    shutil.copytree(V1_STORE, root)
    (root / "walk" / ".lock").touch()
    assert not (root / "walk" / "index.sqlite3").exists()
    return AnnotationStore(root, "walk")


@pytest.fixture
def store(tmp_path) -> AnnotationStore:
    return AnnotationStore(tmp_path / "annotations", "walk", session_path="recordings/walk.mcap")


# --------------------------------------------------------------------------
# Round trip and layout
# --------------------------------------------------------------------------


def test_write_then_read_gives_the_mask_and_the_record(store):
    mask = _mask()
    record = store.write(
        42, mask, status=FrameStatus.PROPOSED, capture_time_ns=1_700_000_000_123_456_789, source_name="left",
        methods=("fuzzy", "linear"), params={"fuzzy": {"alpha": 0.5}}, strokes=[{"label": 1, "points": [[1, 2]]}],
    )
    np.testing.assert_array_equal(store.read_mask(42), mask)
    assert store.read_mask(42).dtype == np.uint8
    assert store.get(42) == record
    assert record.index == 42 and record.status is FrameStatus.PROPOSED
    assert record.capture_time_ns == 1_700_000_000_123_456_789 and record.source_name == "left"
    assert record.methods == ("fuzzy", "linear") and dict(record.params) == {"fuzzy": {"alpha": 0.5}}
    assert record.strokes == ({"label": 1, "points": [[1, 2]]},)
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED]


def test_layout_is_one_palette_png_per_frame_and_an_index(store):
    record = store.write(7, _mask(), status="imported", capture_time_ns=5)
    assert store.folder == store.root / "walk"
    assert MASK_NAME.fullmatch(record.mask_name) and record.mask_name.startswith("000007.")
    assert store.mask_path(7) == store.folder / record.mask_name
    # the index, the lock and exactly one mask: no temporary file, no WAL left open
    assert sorted(p.name for p in store.folder.iterdir()) == [".lock", record.mask_name, "index.sqlite3"]
    header = (store.folder / "index.sqlite3").read_bytes()[:20]
    assert header[:16] == b"SQLite format 3\x00" and header[18:20] == b"\x02\x02"  # an SQLite file in WAL mode
    with Image.open(store.mask_path(7)) as image:
        assert image.mode == "P"
        palette = image.getpalette()
    assert palette[3 * NOT_FREE : 3 * NOT_FREE + 3] == [139, 0, 0]  # dark red
    assert palette[3 * FREE : 3 * FREE + 3] == [0, 200, 0]  # green
    assert palette[3 * IGNORE : 3 * IGNORE + 3] == [128, 128, 128]  # grey
    # what the index holds, read back by a new store
    again = AnnotationStore(store.root, "walk")
    assert again.session_stem == "walk" and again.session_path() == "recordings/walk.mcap"
    (frame,) = again.frames()
    assert frame == record
    assert frame.index == 7 and frame.status is FrameStatus.IMPORTED and frame.capture_time_ns == 5
    assert frame.source_name is None and frame.methods == () and dict(frame.params) == {} and frame.strokes == ()
    assert [h.status for h in frame.history] == [FrameStatus.IMPORTED] and frame.history[0].strokes == 0
    assert frame.version == 1 and frame.kind is MaskKind.EXTERNAL and frame.shape == (6, 9)
    assert re.fullmatch(r"[0-9a-f]{64}", frame.mask_sha256)


def test_frames_are_listed_by_index_and_unknown_frames_are_none(store):
    assert store.frames() == [] and store.get(3) is None
    assert not store.folder.exists()  # reading creates nothing
    for index in (30, 2, 11):
        store.write(index, _mask(seed=index), status="proposed", capture_time_ns=index * 1000)
    assert [r.index for r in store.frames()] == [2, 11, 30]
    assert store.get(3) is None
    with pytest.raises(FrameNotFoundError, match="frame 3"):
        store.read_mask(3)


def test_history_records_every_change_in_utc(store):
    store.write(1, _mask(), status="proposed", capture_time_ns=0)
    record = store.write(1, _mask(seed=1), status="edited", capture_time_ns=0, strokes=[{"label": 0}])
    record = store.write(1, _mask(seed=1), status="reviewed", capture_time_ns=0)
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.EDITED, FrameStatus.REVIEWED]
    times = [h.time_ns for h in record.history]
    assert times == sorted(times)
    for entry in record.history:
        assert entry.time_utc.endswith("Z")
        parsed = datetime.strptime(entry.time_utc, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc)
        assert abs(parsed.timestamp() - entry.time_ns / 1e9) < 1e-5
    assert store.get(1).history == record.history  # as read back from the index
    assert [h.strokes for h in record.history] == [0, 1, 0]  # strokes held after each change


def test_the_store_is_shared_through_the_files(tmp_path):
    first = AnnotationStore(tmp_path, "walk")
    second = AnnotationStore(tmp_path, "walk")
    first.write(0, _mask(), status="proposed", capture_time_ns=0)
    second.write(1, _mask(), status="proposed", capture_time_ns=1)
    assert [r.index for r in first.frames()] == [0, 1]


def test_for_session_takes_the_stem_and_notes_the_path(tmp_path):
    store = AnnotationStore.for_session(tmp_path / "ann", tmp_path / "rec" / "street.mcap.partial")
    assert store.session_stem == "street"
    store.write(0, _mask(), status="proposed", capture_time_ns=0)
    assert store.session_path() == str(tmp_path / "rec" / "street.mcap.partial")


def test_a_grey_label_png_written_by_opencv_is_read_too(store):
    mask = _mask(seed=9)
    store.write(3, mask, status="proposed", capture_time_ns=0)
    assert cv2.imwrite(str(store.mask_path(3)), mask)  # the same labels, re-encoded by hand as a grey PNG
    with Image.open(store.mask_path(3)) as image:
        assert image.mode == "L"
    np.testing.assert_array_equal(store.read_mask(3), mask)
    # a grey PNG of other labels is not the mask the record describes
    assert cv2.imwrite(str(store.mask_path(3)), _mask(seed=10))
    with pytest.raises(MaskFileError, match="not the mask frame 3's record describes"):
        store.read_mask(3)


@settings(max_examples=40, deadline=None)
@given(
    mask=st.tuples(st.integers(1, 3), st.integers(1, 400)).flatmap(
        lambda shape: arrays(np.uint8, shape if shape[0] % 2 else shape[::-1], elements=st.sampled_from([0, 1, 255]))
    ),
    index=st.integers(0, 999_999),
)
def test_random_masks_survive_write_and_read(tmp_path_factory, mask, index):
    store = AnnotationStore(tmp_path_factory.mktemp("hyp"), "s")
    store.write(index, mask, status="proposed", capture_time_ns=index)
    read = store.read_mask(index)
    assert read.dtype == np.uint8 and read.shape == mask.shape
    np.testing.assert_array_equal(read, mask)


# --------------------------------------------------------------------------
# Conflicts
# --------------------------------------------------------------------------


@pytest.mark.parametrize("status", ["edited", "reviewed", "imported"])
def test_a_proposal_does_not_replace_a_persons_or_imported_work(store, status):
    store.write(5, _mask(), status=status, capture_time_ns=0)
    before = _files(store.folder)
    with pytest.raises(AnnotationConflictError, match=f"frame 5 of session 'walk' is {status}"):
        store.write(5, _mask(seed=2), status="proposed", capture_time_ns=0)
    assert _files(store.folder) == before
    record = store.write(5, _mask(seed=2), status="proposed", capture_time_ns=0, force=True)
    assert record.status is FrameStatus.PROPOSED and len(record.history) == 2
    np.testing.assert_array_equal(store.read_mask(5), _mask(seed=2))


def test_proposals_replace_proposals_and_a_persons_work_only_its_own_mask_or_force(store):
    store.write(5, _mask(), status="proposed", capture_time_ns=0)
    store.write(5, _mask(seed=1), status="proposed", capture_time_ns=0)
    store.write(5, _mask(seed=2), status="imported", capture_time_ns=0)  # anything replaces a proposal
    before = _files(store.folder)
    with pytest.raises(AnnotationConflictError, match="frame 5 of session 'walk' is imported and holds a different mask"):
        store.write(5, _mask(seed=3), status="edited", capture_time_ns=0)
    assert _files(store.folder) == before and store.get(5).status is FrameStatus.IMPORTED
    # the same mask under another status (a person accepts it) needs no force
    record = store.write(5, _mask(seed=2), status="reviewed", capture_time_ns=0)
    assert record.status is FrameStatus.REVIEWED
    # a different mask does
    record = store.write(5, _mask(seed=3), status="edited", capture_time_ns=0, force=True)
    assert record.status is FrameStatus.EDITED and record.kind is MaskKind.EXTERNAL
    assert [h.status for h in record.history] == [FrameStatus.PROPOSED, FrameStatus.PROPOSED, FrameStatus.IMPORTED,
                                                  FrameStatus.REVIEWED, FrameStatus.EDITED]
    np.testing.assert_array_equal(store.read_mask(5), _mask(seed=3))
    # annotate's rebuild from strokes cannot replace a mask made elsewhere either
    rebuild = {"status": "edited", "capture_time_ns": 0, "params": {"proposal": {}}, "strokes": [{"label": 1}]}
    before = _files(store.folder)
    with pytest.raises(AnnotationConflictError, match="made outside annotate"):
        store.write(5, _mask(seed=4), **rebuild)
    assert _files(store.folder) == before


def test_a_rebuild_from_strokes_replaces_a_mask_annotate_made_and_nothing_else_does(store):
    rebuild = {"status": "edited", "capture_time_ns": 0, "params": {"proposal": {}}}
    record = store.write(6, _mask(), strokes=[{"label": 1}], **rebuild)
    assert record.kind is MaskKind.STROKES
    record = store.write(6, _mask(seed=1), strokes=[{"label": 1}, {"label": 0}], **rebuild)
    assert record.kind is MaskKind.STROKES and len(record.strokes) == 2
    before = _files(store.folder)
    with pytest.raises(AnnotationConflictError, match="a proposed mask would replace that work"):
        store.write(6, _mask(seed=2), status="proposed", capture_time_ns=0, params={"proposal": {}})
    with pytest.raises(AnnotationConflictError, match="is edited and holds a different mask, made by strokes"):
        store.write(6, _mask(seed=2), status="edited", capture_time_ns=0)
    assert _files(store.folder) == before
    np.testing.assert_array_equal(store.read_mask(6), _mask(seed=1))


# --------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mask", "words"),
    [
        (np.zeros((4, 5, 3), np.uint8), "shape (4, 5, 3)"),
        (np.zeros((4, 5), np.float32), "float32"),
        (np.zeros((0, 5), np.uint8), "shape (0, 5)"),
        (np.full((4, 5), 2, np.uint8), "values [2]"),
        ([[0, 1]], "list"),
    ],
)
def test_malformed_masks_are_refused_before_anything_is_written(store, mask, words):
    with pytest.raises(InvalidAnnotationError, match=r"0 \(not free\), 1 \(free\) and 255 \(ignore\)") as info:
        store.write(0, mask, status="proposed", capture_time_ns=0)
    assert words in str(info.value)
    assert not store.folder.exists()


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        ({"status": "done"}, "status: expected one of proposed, edited, reviewed, imported"),
        ({"capture_time_ns": -1}, "capture_time_ns"),
        ({"capture_time_ns": 1.5}, "capture_time_ns"),
        ({"params": {"x": float("nan")}}, "params: expected JSON-compatible"),
        ({"params": {"x": object()}}, "params: expected JSON-compatible"),
        ({"strokes": "abc"}, "strokes: expected a sequence"),
        ({"methods": "fuzzy"}, "methods"),
        ({"index": 1_000_000}, "frame index"),
        ({"index": -1}, "frame index"),
    ],
)
def test_malformed_fields_are_refused(store, fields, words):
    arguments = {"index": 0, "status": "proposed", "capture_time_ns": 0, **fields}
    with pytest.raises(InvalidAnnotationError, match=words.replace("(", r"\(")):
        store.write(arguments.pop("index"), _mask(), **arguments)
    assert not store.folder.exists()


def _every_call(store: AnnotationStore) -> list:
    return [store.frames, lambda: store.get(0), lambda: store.read_mask(0), lambda: store.mask_path(0),
            store.session_path, lambda: store.set_status(0, "reviewed"),
            lambda: store.write(1, _mask(), status="proposed", capture_time_ns=0)]


def test_a_version_1_manifest_broken_by_hand_is_one_clear_error_and_is_kept(tmp_path):
    store = _v1_store(tmp_path / "annotations")
    manifest = store.folder / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"frames": [', '"frames": [,', 1))
    before = _files(store.folder)
    for action in _every_call(store):
        with pytest.raises(ManifestError, match=r"manifest.json: not valid JSON \(.* at line \d+, column \d+\)"):
            action()
    assert _files(store.folder) == before  # not migrated: no index, the manifest kept, no new mask


def test_a_garbage_index_is_one_clear_error_and_is_kept(store):
    store.write(0, _mask(), status="reviewed", capture_time_ns=0)
    store.index_path.write_bytes(b"not an SQLite database, written over the index by hand\n" * 40)
    before = _files(store.folder)
    for action in _every_call(store):
        with pytest.raises(ManifestError, match=r"index.sqlite3: the annotation index cannot be read") as info:
            action()
        assert "nothing was changed" in str(info.value)
    assert _files(store.folder) == before  # nothing overwritten, no new mask
    assert exit_code_for(info.value) == 4


@pytest.mark.parametrize(
    ("document", "words"),
    [
        ([], "a JSON object"),
        ({"version": 2, "session": {}, "frames": []}, "version 2"),
        ({"version": 1, "session": {"stem": "walk", "path": None}}, "missing 'frames'"),
        ({"version": 1, "session": {"stem": "walk", "path": None}, "frames": [{"index": 0}]}, "frames[0]"),
    ],
)
def test_a_manifest_of_the_wrong_shape_is_a_manifest_error(store, document, words):
    store.folder.mkdir(parents=True)
    (store.folder / ".lock").touch()
    (store.folder / "manifest.json").write_text(json.dumps(document))
    before = _files(store.folder)
    with pytest.raises(ManifestError, match="not a workbench annotation manifest") as info:
        store.frames()
    assert words in str(info.value)
    assert _files(store.folder) == before  # not migrated: no index


def test_a_frame_listed_twice_or_with_an_unknown_status_is_a_manifest_error(tmp_path):
    store = _v1_store(tmp_path / "annotations")
    manifest = store.folder / "manifest.json"
    document = json.loads(manifest.read_text())
    document["frames"].append(dict(document["frames"][0]))
    manifest.write_text(json.dumps(document))
    before = _files(store.folder)
    with pytest.raises(ManifestError, match="frame 0 is listed twice"):
        store.frames()
    assert _files(store.folder) == before  # not migrated
    document["frames"] = [dict(document["frames"][0], status="accepted")]
    manifest.write_text(json.dumps(document))
    before = _files(store.folder)
    with pytest.raises(ManifestError, match="status 'accepted' is not one of"):
        store.frames()
    assert _files(store.folder) == before


def test_missing_or_foreign_mask_files_are_mask_file_errors(store):
    store.write(0, _mask(), status="proposed", capture_time_ns=0)
    store.write(1, _mask(), status="proposed", capture_time_ns=0)
    store.write(2, _mask(), status="proposed", capture_time_ns=0)
    store.mask_path(0).unlink()
    with pytest.raises(MaskFileError, match="mask file is missing"):
        store.read_mask(0)
    store.mask_path(1).write_bytes(b"not a png")
    with pytest.raises(MaskFileError, match="not a readable PNG"):
        store.read_mask(1)
    cv2.imwrite(str(store.mask_path(2)), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(MaskFileError, match="got mode 'RGB'"):
        store.read_mask(2)


def test_a_grey_png_with_other_values_is_a_mask_file_error(store):
    store.write(0, _mask(), status="proposed", capture_time_ns=0)
    cv2.imwrite(str(store.mask_path(0)), np.full((4, 4), 7, np.uint8))
    with pytest.raises(MaskFileError, match=r"got values \[7\]"):
        store.read_mask(0)


@pytest.mark.parametrize("stem", ["../x", "..", ".", "", "a/b", "/abs", "a\\b", "nul\0byte"])
def test_stems_that_leave_the_root_are_path_errors(tmp_path, stem):
    with pytest.raises(AnnotationPathError, match="plain folder name"):
        AnnotationStore(tmp_path, stem)
    assert list(tmp_path.iterdir()) == []


def test_a_session_folder_linked_outside_the_root_is_a_path_error(tmp_path):
    (tmp_path / "root").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "root" / "walk").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(AnnotationPathError, match="resolves outside"):
        AnnotationStore(tmp_path / "root", "walk")


def test_session_stem():
    assert session_stem("recordings/walk.mcap") == "walk"
    assert session_stem(Path("/x/walk.2024.mcap.partial")) == "walk.2024"
    assert session_stem("../shared/data/kitti_road_train") == "kitti_road_train"
    with pytest.raises(AnnotationPathError):
        session_stem("/")


def test_every_error_is_a_workbench_error_with_an_exit_code():
    for kind, code in [(AnnotationPathError, 2), (AnnotationConflictError, 1), (InvalidAnnotationError, 3),
                       (ManifestError, 4), (MaskFileError, 4), (FrameNotFoundError, 4)]:
        assert issubclass(kind, WorkbenchError)
        assert exit_code_for(kind("x")) == code


# --------------------------------------------------------------------------
# Concurrency
# --------------------------------------------------------------------------


def _write_frames(root: str, indices: list[int], barrier) -> None:
    store = AnnotationStore(root, "walk")
    mask = _mask(rows=3, cols=4)
    barrier.wait()  # start both writers together, so their read-modify-writes interleave
    for index in indices:
        store.write(index, mask, status="proposed", capture_time_ns=index)


def test_two_processes_writing_at_once_lose_no_frame(tmp_path):
    context = multiprocessing.get_context("fork")
    barrier = context.Barrier(2)
    evens, odds = list(range(0, 80, 2)), list(range(1, 80, 2))
    workers = [context.Process(target=_write_frames, args=(str(tmp_path), part, barrier)) for part in (evens, odds)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=120)
    assert [w.exitcode for w in workers] == [0, 0]
    store = AnnotationStore(tmp_path, "walk")
    records = store.frames()
    assert [r.index for r in records] == list(range(80))
    names = sorted(os.listdir(store.folder))
    assert names == sorted([".lock", "index.sqlite3", *(r.mask_name for r in records)])  # no temporary file
    assert sorted(int(MASK_NAME.fullmatch(r.mask_name).group(1)) for r in records) == list(range(80))

"""The annotation store's promises: old or new never a mix, no lost update, all or nothing, one session a folder.

Each promise is tested against what breaks it: a fault injected at every step
of a write, SIGKILL at random moments, a full disk (a real tmpfs), concurrent
writers, a version-1 store written by the code before the index, and a
session of the same name from another folder.
"""

from __future__ import annotations

import contextlib
import errno
import json
import multiprocessing
import os
import shutil
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from workbench.store import annotations as store_module
from workbench.store.annotations import AnnotationConflictError, AnnotationPathError, AnnotationStore, FrameStatus, ManifestError, MaskFileError, MaskKind, SessionMismatchError, StaleRecordError
from workbench.cli import app
from workbench.pipeline import Pipeline

V1_STORE = Path(__file__).parents[1] / "data" / "store_v1"
ANNOTATE_PARAMS = {"proposal": {"refiner": "graph_cut"}}  # what marks a mask as annotate's own


def _mask(seed: int, shape=(12, 20)) -> np.ndarray:
    return np.random.default_rng(seed).choice(np.array([0, 1, 255], np.uint8), size=shape)


def _png_names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix == ".png")


def _assert_consistent(store: AnnotationStore) -> None:
    """Every record's mask file is there and is the mask the record describes; nothing half-written is left."""
    assert store.verify() == []
    if not store.index_path.exists():
        assert store.frames() == []  # killed before its first commit: nothing was stored
        return
    referenced = {r.mask_name for r in store.frames()}
    leftovers = [n for n in os.listdir(store.folder) if n.endswith(".tmp") or n.endswith(".migrating")]
    assert not leftovers
    unreferenced = set(_png_names(store.folder)) - referenced
    with sqlite3.connect(store.index_path) as db:
        listed = {name for (name,) in db.execute("SELECT name FROM files")}
    assert unreferenced <= listed  # any file no record points at is listed for removal


@pytest.fixture
def store(tmp_path) -> AnnotationStore:
    return AnnotationStore(tmp_path / "ann", "walk", session_id="id-walk")


# --------------------------------------------------------------------------
# Versions and compare-and-swap
# --------------------------------------------------------------------------


def test_every_write_is_a_new_version_in_a_new_file_and_the_old_file_goes(store):
    first = store.write(3, _mask(0), status="proposed", capture_time_ns=1, params=ANNOTATE_PARAMS)
    second = store.write(3, _mask(1), status="edited", capture_time_ns=1, params=ANNOTATE_PARAMS,
                         strokes=[{"s": 1}], expected_version=first.version)
    assert (first.version, second.version) == (1, 2)
    assert first.mask_name != second.mask_name
    assert _png_names(store.folder) == [second.mask_name]
    assert second.kind is MaskKind.STROKES and first.kind is MaskKind.PROPOSAL
    assert [h.strokes for h in second.history] == [0, 1]
    np.testing.assert_array_equal(store.read_mask(3), _mask(1))
    _assert_consistent(store)


def test_a_write_based_on_an_old_version_is_refused_and_changes_nothing(store):
    store.write(3, _mask(0), status="proposed", capture_time_ns=1)
    store.write(3, _mask(1), status="proposed", capture_time_ns=1, expected_version=1)
    before = store.get(3)
    with pytest.raises(StaleRecordError, match=r"frame 3 .* based on version 1, the store now holds version 2") as info:
        store.write(3, _mask(2), status="proposed", capture_time_ns=1, expected_version=1)
    assert info.value.index == 3 and info.value.current == before
    with pytest.raises(StaleRecordError, match="based on no record"):
        store.write(3, _mask(2), status="proposed", capture_time_ns=1, expected_version=None)
    with pytest.raises(StaleRecordError):
        store.write(4, _mask(2), status="proposed", capture_time_ns=1, expected_version=1)
    assert store.get(3) == before and store.get(4) is None
    _assert_consistent(store)


def test_a_transaction_commits_every_frame_or_none(store):
    store.write(1, _mask(1), status="reviewed", capture_time_ns=0)
    before = {r.index: r for r in store.frames()}
    with pytest.raises(AnnotationConflictError, match="frame 1 .* is reviewed"):
        with store.transaction() as txn:
            txn.write(0, _mask(0), status="proposed", capture_time_ns=0)
            txn.write(1, _mask(9), status="proposed", capture_time_ns=0)  # would replace a person's work
            txn.write(2, _mask(2), status="proposed", capture_time_ns=0)
    assert {r.index: r for r in store.frames()} == before
    assert len(_png_names(store.folder)) == 1
    with store.transaction() as txn:
        for index in (0, 2, 5):
            txn.write(index, _mask(index), status="proposed", capture_time_ns=index)
        txn.set_status(1, "reviewed")
    assert sorted(txn.records) == [0, 1, 2, 5]
    assert [r.index for r in store.frames()] == [0, 1, 2, 5]
    _assert_consistent(store)


def test_accepting_changes_the_status_and_keeps_the_mask_file(store):
    written = store.write(2, _mask(2), status="proposed", capture_time_ns=0)
    accepted = store.set_status(2, "reviewed", expected_version=written.version)
    assert accepted.status is FrameStatus.REVIEWED and accepted.mask_name == written.mask_name
    assert [h.status for h in accepted.history] == [FrameStatus.PROPOSED, FrameStatus.REVIEWED]
    store.mask_path(2).unlink()
    store.write(3, _mask(3), status="proposed", capture_time_ns=0)
    with pytest.raises(MaskFileError, match="mask file is missing; nothing was written"):
        with store.transaction() as txn:
            txn.set_status(3, "reviewed")
            txn.set_status(2, "reviewed")
    assert store.get(3).status is FrameStatus.PROPOSED  # the whole accept was refused


@pytest.mark.parametrize(
    ("current", "incoming", "allowed"),
    [
        (("reviewed", ANNOTATE_PARAMS, []), ("proposed", ANNOTATE_PARAMS, []), False),  # a proposal over a person's work
        (("reviewed", ANNOTATE_PARAMS, []), ("edited", ANNOTATE_PARAMS, [{"s": 1}]), True),  # strokes rebuild annotate's
        (("imported", {}, []), ("edited", ANNOTATE_PARAMS, [{"s": 1}]), False),  # strokes cannot rebuild imported truth
        (("edited", {"imported_from": {}}, []), ("edited", {"imported_from": {}}, []), False),  # another tool's change
        (("proposed", ANNOTATE_PARAMS, []), ("edited", {"imported_from": {}}, []), True),  # anything over a proposal
    ],
)
def test_the_protection_rule_is_checked_by_the_store(store, current, incoming, allowed):
    status, params, strokes = current
    store.write(0, _mask(0), status=status, capture_time_ns=0, params=params, strokes=strokes)
    status, params, strokes = incoming
    write = lambda **force: store.write(0, _mask(1), status=status, capture_time_ns=0, params=params,
                                        strokes=strokes, **force)
    if allowed:
        write()
    else:
        with pytest.raises(AnnotationConflictError, match="Nothing was written; force the write"):
            write()
        write(force=True)
    np.testing.assert_array_equal(store.read_mask(0), _mask(1))
    # The same mask is never a conflict: a change of status or an identical import.
    store.write(0, _mask(1), status="reviewed", capture_time_ns=0)


def test_a_mask_file_changed_by_hand_is_reported(store):
    store.write(0, _mask(0), status="proposed", capture_time_ns=0)
    shutil.copyfile(store.folder / store.write(1, _mask(1), status="proposed", capture_time_ns=0).mask_name,
                    store.mask_path(0))
    with pytest.raises(MaskFileError, match="not the mask frame 0's record describes"):
        store.read_mask(0)
    assert len(store.verify()) == 1


# --------------------------------------------------------------------------
# Faults at every step of a write
# --------------------------------------------------------------------------


def _fail(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device (injected)")


class _FailingFile:
    def __init__(self, file):
        self._file = file

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._file.close()
        return False

    def write(self, data):
        self._file.write(data[: len(data) // 2])  # half of it reached the disk
        _fail()

    def __getattr__(self, name):
        return getattr(self._file, name)


def _commit_fails(db):
    raise sqlite3.OperationalError("database or disk is full (injected)")


_FDOPEN = os.fdopen

STEPS = {
    "png write": lambda mp: mp.setattr(store_module.os, "fdopen", lambda fd, mode: _FailingFile(_FDOPEN(fd, mode))),
    "file fsync": lambda mp: mp.setattr(store_module.os, "fsync", _fail),
    "folder fsync": lambda mp: mp.setattr(store_module, "_fsync_folder", _fail),
    "commit": lambda mp: mp.setattr(store_module, "_commit_point", _commit_fails),
}


@pytest.mark.parametrize("step", sorted(STEPS))
def test_a_fault_at_any_step_before_the_commit_leaves_the_old_state(store, step, monkeypatch):
    old = store.write(0, _mask(0), status="reviewed", capture_time_ns=0, params=ANNOTATE_PARAMS, strokes=[{"s": 0}])
    with monkeypatch.context() as patch:
        STEPS[step](patch)
        with pytest.raises((OSError, ManifestError)):
            store.write(0, _mask(1), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                        strokes=[{"s": 0}, {"s": 1}], expected_version=old.version)
    assert store.get(0) == old
    np.testing.assert_array_equal(store.read_mask(0), _mask(0))
    _assert_consistent(store)
    new = store.write(0, _mask(1), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                      strokes=[{"s": 0}, {"s": 1}], expected_version=old.version)  # the next write goes through
    assert _png_names(store.folder) == [new.mask_name]  # and cleans whatever the fault left


def test_a_fault_after_the_commit_keeps_the_new_state_and_the_next_write_cleans_up(store, monkeypatch):
    old = store.write(0, _mask(0), status="proposed", capture_time_ns=0)
    with monkeypatch.context() as patch:
        patch.setattr(store_module.os, "unlink", _fail)  # the superseded file cannot be removed
        new = store.write(0, _mask(1), status="proposed", capture_time_ns=0, expected_version=old.version)
    assert store.get(0) == new
    np.testing.assert_array_equal(store.read_mask(0), _mask(1))
    _assert_consistent(store)
    assert old.mask_name in _png_names(store.folder)  # left behind, but listed for removal
    store.write(1, _mask(2), status="proposed", capture_time_ns=0)
    assert old.mask_name not in _png_names(store.folder)


def _keep_writing(root: str, seed: int, started) -> None:
    """Writes for ever (until killed): frame k % 3 gets the mask of counter n, its strokes say n."""
    store = AnnotationStore(root, "walk")
    n = seed * 1000
    while True:
        index = n % 3
        record = store.get(index)
        with contextlib.suppress(StaleRecordError):
            store.write(index, _mask(n), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                        strokes=[{"n": n}], expected_version=None if record is None else record.version)
        started.set()  # one write done: the kill now lands among writes, however loaded the machine
        n += 1


def test_sigkill_at_random_moments_never_leaves_a_mask_that_is_not_its_records(tmp_path):
    """100 kills; after each the store reads back consistent and every mask is the one its strokes name."""
    context = multiprocessing.get_context("fork")
    rng = np.random.default_rng(11)
    store = AnnotationStore(tmp_path, "walk")
    committed = 0
    for trial in range(100):
        started = context.Event()
        child = context.Process(target=_keep_writing, args=(str(tmp_path), trial, started))
        child.start()
        assert started.wait(timeout=60), "the writer made no write in 60 s"
        time.sleep(float(rng.uniform(0.0, 0.03)))  # a random moment of a write: staging, fsync, commit, clean-up
        os.kill(child.pid, signal.SIGKILL)
        child.join(timeout=30)
        assert child.exitcode == -signal.SIGKILL
        for record in store.frames():
            np.testing.assert_array_equal(store.read_mask(record.index), _mask(record.strokes[0]["n"]))
        _assert_consistent(store)
        committed = sum(r.version for r in store.frames())
    assert committed >= 100  # at least one committed write a trial


# --------------------------------------------------------------------------
# A full disk (a real tmpfs)
# --------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs, where the test may mount one (root); skipped with the reason elsewhere."""
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs to fill needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount_point)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode(errors='replace').strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def _fill(folder: Path, leave_bytes: int) -> Path:
    """Fill the file system of `folder` until about `leave_bytes` remain."""
    filler = folder / "filler"
    free = shutil.disk_usage(folder).free
    with open(filler, "wb") as file, contextlib.suppress(OSError):
        file.write(b"\0" * max(0, free - leave_bytes))
        file.flush()
        os.fsync(file.fileno())
    return filler


def test_a_full_disk_at_any_fill_level_leaves_the_old_state_or_the_new(small_disk):
    store = AnnotationStore(small_disk / "ann", "walk")
    big = (480, 640)  # random labels: a PNG of some 100 KB, so the disk runs out at different steps
    record = store.write(0, _mask(0, big), status="reviewed", capture_time_ns=0, params=ANNOTATE_PARAMS,
                         strokes=[{"n": 0}])
    outcomes = set()
    for n, leave in enumerate([0, 4096, 16_384, 40_000, 70_000, 100_000, 140_000, 200_000, 400_000], start=1):
        filler = _fill(small_disk, leave)
        try:
            record = store.write(0, _mask(n, big), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                                 strokes=[{"n": n}], expected_version=record.version)
            outcomes.add("new")
        except (OSError, ManifestError) as error:
            outcomes.add("refused")
            assert "No space left" in str(error) or "full" in str(error)
        finally:
            filler.unlink()
        record = store.get(0)
        np.testing.assert_array_equal(store.read_mask(0), _mask(record.strokes[0]["n"], big))
        _assert_consistent(store)
    assert outcomes == {"new", "refused"}  # both paths were taken


# --------------------------------------------------------------------------
# Migration of a version-1 store
# --------------------------------------------------------------------------


def test_a_version_1_store_is_migrated_with_every_record_and_mask(tmp_path):
    shutil.copytree(V1_STORE, tmp_path / "ann")
    manifest = json.loads((tmp_path / "ann" / "walk" / "manifest.json").read_text())
    store = AnnotationStore(tmp_path / "ann", "walk")
    records = store.frames()
    assert [r.index for r in records] == [e["index"] for e in manifest["frames"]] == [0, 1, 4]
    for record, entry in zip(records, manifest["frames"]):
        assert record.status.value == entry["status"]
        assert list(record.strokes) == entry["strokes"] and dict(record.params) == entry["params"]
        assert [h.status.value for h in record.history] == [h["status"] for h in entry["history"]]
        assert [h.time_ns for h in record.history] == [h["time_ns"] for h in entry["history"]]
        assert record.version == len(entry["history"])
        assert record.mask_name == f"{entry['index']:06d}.png"
    assert [r.kind for r in records] == [MaskKind.PROPOSAL, MaskKind.STROKES, MaskKind.EXTERNAL]
    assert store.read_mask(1).shape == (24, 40)
    assert store.session_path() == "recordings/walk.mcap"
    assert not (store.folder / "manifest.json").exists() and (store.folder / "manifest.v1.json").exists()
    _assert_consistent(store)
    # Writing on goes on from the migrated versions; the protection rules hold for migrated records.
    with pytest.raises(AnnotationConflictError):
        store.write(4, _mask(0, (24, 40)), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                    strokes=[{"s": 1}])
    assert store.write(1, _mask(0, (24, 40)), status="edited", capture_time_ns=0, params=ANNOTATE_PARAMS,
                       strokes=[{"s": 1}], expected_version=2).version == 3


def test_a_broken_version_1_manifest_is_not_migrated_and_is_left_as_it_was(tmp_path):
    shutil.copytree(V1_STORE, tmp_path / "ann")
    manifest = tmp_path / "ann" / "walk" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"frames": [', '"frames": [,', 1))
    before = manifest.read_bytes()
    with pytest.raises(ManifestError, match=r"manifest.json: not valid JSON"):
        AnnotationStore(tmp_path / "ann", "walk").frames()
    assert manifest.read_bytes() == before
    assert not (tmp_path / "ann" / "walk" / "index.sqlite3").exists()


def test_a_garbage_index_is_one_clear_error_and_is_left_as_it_was(store):
    store.write(0, _mask(0), status="proposed", capture_time_ns=0)
    store.index_path.write_bytes(b"this is not a database" * 100)
    for action in (store.frames, lambda: store.write(1, _mask(1), status="proposed", capture_time_ns=0)):
        with pytest.raises(ManifestError, match="annotation index cannot be read or written"):
            action()
    assert store.index_path.read_bytes() == b"this is not a database" * 100


# --------------------------------------------------------------------------
# The lock and the session binding
# --------------------------------------------------------------------------


def test_a_lock_that_is_a_symlink_is_refused_and_creates_nothing_outside(tmp_path):
    store = AnnotationStore(tmp_path / "ann", "walk")
    store.folder.mkdir(parents=True)
    outside = tmp_path / "outside.txt"
    (store.folder / ".lock").symlink_to(outside)
    with pytest.raises(AnnotationPathError, match="is a symbolic link"):
        store.write(0, _mask(0), status="proposed", capture_time_ns=0)
    assert not outside.exists()


def test_a_folder_bound_to_one_session_refuses_another(tmp_path):
    first = AnnotationStore(tmp_path, "walk", session_path="a/walk.mcap", session_id="id-a")
    first.write(0, _mask(0), status="proposed", capture_time_ns=0)
    assert first.bound_session_id() == "id-a"
    other = AnnotationStore(tmp_path, "walk", session_path="b/walk.mcap", session_id="id-b")
    for action in (other.frames, lambda: other.get(0), lambda: other.read_mask(0),
                   lambda: other.write(1, _mask(1), status="proposed", capture_time_ns=0)):
        with pytest.raises(SessionMismatchError, match=r"another session with the same name .*--annotations"):
            action()
    assert [r.index for r in first.frames()] == [0]


def _record_session(folder: Path, runner: CliRunner) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "walk.mcap"
    result = runner.invoke(app, ["record", "-o", str(path), "--source", "synthetic", "--count", "4", "--size", "128x96"])
    assert result.exit_code == 0, result.output
    return path


def test_two_sessions_of_one_name_in_two_folders_do_not_share_annotations(tmp_path):
    runner = CliRunner()
    first, second = _record_session(tmp_path / "a", runner), _record_session(tmp_path / "b", runner)
    root = tmp_path / "ann"
    common = ["--annotations", str(root), "--methods", "vdisparity", "--num-disparities", "16"]
    assert runner.invoke(app, ["annotate", "--batch", str(first), *common]).exit_code == 0
    result = runner.invoke(app, ["annotate", "--batch", str(second), *common])
    assert result.exit_code == 3, result.output
    assert "another session with the same name" in result.output and "--annotations" in result.output
    assert "Traceback" not in result.output
    result = runner.invoke(app, ["compare", str(second), "--annotations", str(root), "--methods", "vdisparity",
                                 "-o", str(tmp_path / "c.rrd"), "--num-disparities", "16"])
    assert result.exit_code == 3 and "another session with the same name" in result.output
    other = ["--annotations", str(tmp_path / "ann-b"), "--methods", "vdisparity", "--num-disparities", "16"]
    assert runner.invoke(app, ["annotate", "--batch", str(second), *other]).exit_code == 0  # the way to keep both


def test_the_binding_survives_recover(tmp_path):
    runner = CliRunner()
    session = _record_session(tmp_path / "a", runner)
    root = tmp_path / "ann"
    common = ["--annotations", str(root), "--methods", "vdisparity", "--num-disparities", "16"]
    assert runner.invoke(app, ["annotate", str(session), *common, "--frames", "0"]).exit_code == 0
    fixed = tmp_path / "b" / "walk.mcap"
    fixed.parent.mkdir()
    assert runner.invoke(app, ["recover", str(session), "-o", str(fixed)]).exit_code == 0
    result = runner.invoke(app, ["annotate", str(fixed), *common, "--frames", "1"])
    assert result.exit_code == 0, result.output
    assert [r.index for r in AnnotationStore.for_session(root, fixed).frames()] == [0, 1]


# --------------------------------------------------------------------------
# Concurrent writers through the command
# --------------------------------------------------------------------------

N_WRITERS, WRITES_EACH, N_FRAMES = 8, 50, 4


def _stroke(writer: int, k: int) -> dict:
    return {"frame": k % N_FRAMES, "label": "free" if (writer + k) % 2 else "not_free",
            "points_xy": [[8 + 14 * writer, 10 + k]], "radius_px": 1}


def _stroke_writer(session: str, root: str, folder: str, writer: int, barrier) -> None:
    runner = CliRunner()
    refused = []
    barrier.wait()
    for k in range(WRITES_EACH):
        path = Path(folder) / f"s-{writer}-{k}.json"
        path.write_text(json.dumps([_stroke(writer, k)]))
        result = runner.invoke(app, ["annotate", session, "--annotations", root, "--strokes", str(path),
                                     "--methods", "vdisparity", "--num-disparities", "16"])
        if result.exit_code != 0:
            assert result.output.startswith("error:") or "error:" in result.output, result.output
            refused.append(k)
    Path(folder, f"refused-{writer}.json").write_text(json.dumps(refused))


def test_eight_processes_of_fifty_stroke_writes_lose_no_stroke(tmp_path):
    runner = CliRunner()
    session = _record_session(tmp_path / "rec", runner)
    root = tmp_path / "ann"
    assert runner.invoke(app, ["annotate", "--batch", str(session), "--annotations", str(root), "--methods", "vdisparity",
                               "--num-disparities", "16"]).exit_code == 0
    # spawned, not forked: a child forked from this process (which has run OpenCV's thread pool) can inherit
    # one of OpenCV's mutexes locked and hang in its first cv2 call (seen in CI)
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(N_WRITERS)
    writers = [context.Process(target=_stroke_writer, args=(str(session), str(root), str(tmp_path), w, barrier))
               for w in range(N_WRITERS)]
    for writer in writers:
        writer.start()
    for writer in writers:
        writer.join(timeout=600)
    assert [w.exitcode for w in writers] == [0] * N_WRITERS
    store = AnnotationStore.for_session(root, session)
    stored = {(r.index, s["points_xy"][0][0], s["points_xy"][0][1]) for r in store.frames() for s in r.strokes}
    refused = {w: json.loads((tmp_path / f"refused-{w}.json").read_text()) for w in range(N_WRITERS)}
    kept = lost = 0
    for w in range(N_WRITERS):
        for k in range(WRITES_EACH):
            point = _stroke(w, k)["points_xy"][0]
            if (k % N_FRAMES, point[0], point[1]) in stored:
                kept += 1
                assert k not in refused[w]
            else:
                assert k in refused[w], f"writer {w}'s stroke {k} is neither stored nor refused"
                lost += 1
    assert kept + lost == N_WRITERS * WRITES_EACH
    assert kept >= N_WRITERS * WRITES_EACH * 0.9  # merging, not refusing, is the normal outcome
    assert sum(len(r.strokes) for r in store.frames()) == kept  # no stroke twice
    _assert_consistent(store)
    print(f"{kept} strokes stored, {lost} refused with a non-zero exit")


# --------------------------------------------------------------------------
# The found cases, through the commands
# --------------------------------------------------------------------------


def _annotated(tmp_path: Path, runner: CliRunner) -> tuple[Path, Path, list[str]]:
    session = _record_session(tmp_path / "rec", runner)
    root = tmp_path / "ann"
    common = ["--annotations", str(root), "--methods", "vdisparity", "--num-disparities", "16"]
    assert runner.invoke(app, ["annotate", "--batch", str(session), *common]).exit_code == 0
    return session, root, common


def _strokes_file(tmp_path: Path, frame: int, name: str = "s.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps([{"frame": frame, "label": "free", "points_xy": [[60, 80]], "radius_px": 2}]))
    return path


def test_an_import_that_lands_while_annotate_runs_is_not_replaced(tmp_path, monkeypatch):
    """Found: the rule on masks made elsewhere was checked once, at the start of a run."""
    runner = CliRunner()
    session, root, common = _annotated(tmp_path, runner)
    store = AnnotationStore.for_session(root, session)
    imported = _mask(5, (96, 128))

    original = Pipeline.process

    def process_and_import_meanwhile(self, frame, **kwargs):
        if frame.index == 2:  # another process imports frame 3's mask while this run is on frame 2
            store.write(3, imported, status="edited", capture_time_ns=0, params={"imported_from": {"format": "cvat"}})
        return original(self, frame, **kwargs)

    monkeypatch.setattr(Pipeline, "process", process_and_import_meanwhile)
    strokes = tmp_path / "s.json"
    strokes.write_text(json.dumps([{"frame": 3, "label": "free", "points_xy": [[60, 80]], "radius_px": 2}]))
    result = runner.invoke(app, ["annotate", str(session), *common, "--frames", "0,1,2,3", "--strokes", str(strokes)])
    assert result.exit_code == 1, result.output
    assert "frame 3" in result.output and "made outside annotate" in result.output
    assert "Traceback" not in result.output
    record = store.get(3)
    assert record.params["imported_from"] == {"format": "cvat"} and record.strokes == ()
    np.testing.assert_array_equal(store.read_mask(3), imported)


def test_accept_all_with_one_mask_file_missing_accepts_nothing(tmp_path):
    runner = CliRunner()
    session, root, common = _annotated(tmp_path, runner)
    store = AnnotationStore.for_session(root, session)
    store.mask_path(2).unlink()
    result = runner.invoke(app, ["annotate", str(session), *common, "--accept", "all"])
    assert result.exit_code == 4 and "mask file is missing" in result.output, result.output
    assert {r.status for r in store.frames()} == {FrameStatus.PROPOSED}


def test_annotate_strokes_on_a_full_disk_leaves_the_reviewed_frame_as_it_was(tmp_path, small_disk):
    """Found: a full disk left the new mask under the old record."""
    runner = CliRunner()
    session = _record_session(tmp_path / "rec", runner)
    root = small_disk / "ann"
    common = ["--annotations", str(root), "--methods", "vdisparity", "--num-disparities", "16"]
    assert runner.invoke(app, ["annotate", "--batch", str(session), *common]).exit_code == 0
    assert runner.invoke(app, ["annotate", str(session), *common, "--accept", "all"]).exit_code == 0
    store = AnnotationStore.for_session(root, session)
    before, mask = store.get(1), store.read_mask(1)
    filler = _fill(small_disk, 0)
    try:
        result = runner.invoke(app, ["annotate", str(session), *common, "--strokes", str(_strokes_file(tmp_path, 1))])
    finally:
        filler.unlink()
    assert result.exit_code == 4, result.output
    assert result.output.startswith("error:") and "Traceback" not in result.output
    assert store.get(1) == before and before.status is FrameStatus.REVIEWED
    np.testing.assert_array_equal(store.read_mask(1), mask)
    _assert_consistent(store)


def test_info_describes_a_session_whose_folder_another_session_holds(tmp_path):
    runner = CliRunner()
    first, second = _record_session(tmp_path / "a", runner), _record_session(tmp_path / "b", runner)
    root = tmp_path / "ann"
    assert runner.invoke(app, ["annotate", "--batch", str(first), "--annotations", str(root), "--methods", "vdisparity",
                               "--num-disparities", "16"]).exit_code == 0
    result = runner.invoke(app, ["info", str(second), "--annotations", str(root), "--json"])
    assert result.exit_code == 0, result.output
    document = json.loads(result.output)
    assert document["session"]["frames"] == 4
    assert "another session with the same name" in document["annotations"]["error"]


def test_a_frame_proposed_and_accepted_in_one_run_is_counted_as_accepted(tmp_path):
    runner = CliRunner()
    session = _record_session(tmp_path / "a", runner)
    result = runner.invoke(app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"), "--frames", "1",
                                 "--accept", "1", "--methods", "vdisparity", "--num-disparities", "16"])
    assert result.exit_code == 0, result.output
    assert "(1 accepted)" in result.output
    assert AnnotationStore.for_session(tmp_path / "ann", session).get(1).status is FrameStatus.REVIEWED

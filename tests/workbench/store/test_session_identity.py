"""Session identity: every recorded or imported session has its own id, and recovery keeps it."""

from __future__ import annotations

import re

from mcap.reader import make_reader
from typer.testing import CliRunner

from workbench.cli import app
from workbench.store.session import SESSION_METADATA, SESSION_START_METADATA, SessionReader

from tests.workbench.kitti_layout import make_kitti

runner = CliRunner()


def _metadata_ids(path) -> dict[str, str | None]:
    with open(path, "rb") as file:
        return {record.name: record.metadata.get("session_id") for record in make_reader(file).iter_metadata()
                if record.name in (SESSION_METADATA, SESSION_START_METADATA)}


def _record(path):
    result = runner.invoke(app, ["record", "-o", str(path), "--source", "synthetic", "--size", "160x96", "--count", "2"])
    assert result.exit_code == 0, result.output
    return path


def test_two_recordings_with_the_same_stem_have_different_ids(tmp_path):
    first, second = _record(tmp_path / "a" / "walk.mcap"), _record(tmp_path / "b" / "walk.mcap")
    ids = [SessionReader(path).session_id for path in (first, second)]
    assert ids[0] != ids[1] and all(re.fullmatch("[0-9a-f]{32}", i) for i in ids)
    for path, session_id in zip((first, second), ids):
        assert _metadata_ids(path) == {SESSION_START_METADATA: session_id, SESSION_METADATA: session_id}


def test_a_recording_cut_short_and_recovered_keeps_its_id(tmp_path):
    path = _record(tmp_path / "walk.mcap")
    with open(path, "rb") as file:
        (chunk,) = make_reader(file).get_summary().chunk_indexes
    partial = tmp_path / "cut" / "walk.mcap.partial"
    partial.parent.mkdir()
    partial.write_bytes(path.read_bytes()[: chunk.chunk_start_offset + chunk.chunk_length + 10])
    result = runner.invoke(app, ["recover", str(partial), "-o", str(tmp_path / "cut" / "walk.mcap")])
    assert result.exit_code == 0, result.output
    assert SessionReader(tmp_path / "cut" / "walk.mcap").session_id == SessionReader(path).session_id


def test_an_imported_session_has_an_id(tmp_path):
    make_kitti(tmp_path / "kitti")
    ids = []
    for name in ("one.mcap", "two.mcap"):
        result = runner.invoke(app, ["import", "kitti", str(tmp_path / "kitti"), "-o", str(tmp_path / name),
                                     "--annotations", str(tmp_path / f"ann-{name}")])
        assert result.exit_code == 0, result.output
        ids.append(SessionReader(tmp_path / name).session_id)
        assert set(_metadata_ids(tmp_path / name).values()) == {ids[-1]}
    assert ids[0] != ids[1] and all(re.fullmatch("[0-9a-f]{32}", i) for i in ids)

"""The workbench command line: help, the demo, and how errors end."""

from __future__ import annotations

import json
import re

import pytest
import typer
from typer.testing import CliRunner

from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.cli import app
from workbench.errors import UsageError, guard
from workbench.commands._options import parse_methods, parse_size

runner = CliRunner()


def test_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "demo" in result.output


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("workbench ")


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    """One short demo run: 2 frames of 320x240, one round of clicks."""
    folder = tmp_path_factory.mktemp("demo") / "demo"
    result = runner.invoke(app, ["demo", "-o", str(folder), "--count", "2", "--size", "320x240", "--rounds", "1"])
    assert result.exit_code == 0, result.output
    return folder, result.output


def test_demo_runs_the_whole_chain(demo_folder):
    folder, output = demo_folder
    for step in ("workbench record --source synthetic", "workbench annotate", "--accept all", "workbench compare"):
        assert step in output
    assert ".partial" not in output  # the commands are shown for the finished folder
    names = {p.name for p in folder.iterdir()}
    assert {"demo.mcap", "annotations", "annotate.rrd", "compare.rrd", "compare.json"} <= names
    records = AnnotationStore(folder / "annotations", "demo").frames()
    assert [r.index for r in records] == [0, 1]
    names = {p.name for p in (folder / "annotations" / "demo").iterdir()}
    locks = {name for name in names if re.fullmatch(r"\.([\w-]+\.)?lock", name)}  # .lock, and any other lock file
    assert ".lock" in locks
    assert names - locks == {"index.sqlite3", *(r.mask_name for r in records)}  # one mask per frame, no temporary file
    assert [r.mask_name[:7] for r in records] == ["000000.", "000001."]
    assert all(r.status is FrameStatus.REVIEWED for r in records)  # every frame accepted at the end
    assert "index.sqlite3" in output and "manifest.json" not in output
    document = json.loads((folder / "compare.json").read_text())
    assert document["frames"] == 2 and set(document["methods"]) == {"fuzzy", "linear", "vdisparity"}
    assert f"rerun {folder / 'compare.rrd'}" in " ".join(output.split())


def test_demo_clicks_are_stored_as_strokes(demo_folder):
    folder, output = demo_folder
    clicked = [r for r in AnnotationStore(folder / "annotations", "demo").frames() if r.strokes]
    if (folder / "strokes-1.json").exists():
        clicks = json.loads((folder / "strokes-1.json").read_text())
        assert sorted(c["frame"] for c in clicks) == [r.index for r in clicked]
        assert all(r.history[-2].status is FrameStatus.EDITED for r in clicked)
        assert all(r.history[-2].strokes == len(r.strokes) for r in clicked)
    else:  # every proposal already reached the target IoU
        assert not clicked and "round" in output


def test_demo_refuses_a_folder_with_files_and_replaces_it_with_overwrite(tmp_path):
    folder = tmp_path / "demo"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep me")
    result = runner.invoke(app, ["demo", "-o", str(folder), "--count", "1", "--size", "160x96", "--rounds", "0"])
    assert result.exit_code == 1 and "--overwrite" in result.output and "Traceback" not in result.output
    assert (folder / "mine.txt").read_text() == "keep me"
    result = runner.invoke(
        app, ["demo", "-o", str(folder), "--count", "1", "--size", "160x96", "--rounds", "0", "--overwrite"]
    )
    assert result.exit_code == 0, result.output
    assert not (folder / "mine.txt").exists() and (folder / "demo.mcap").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]  # no staging folder left behind


def test_a_failing_step_leaves_the_old_folder_as_it_was(tmp_path):
    folder = tmp_path / "demo"
    folder.mkdir()
    (folder / "mine.txt").write_text("keep me")
    result = runner.invoke(
        app, ["demo", "-o", str(folder), "--count", "1", "--size", "160x96", "--num-disparities", "24", "--overwrite"]
    )
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "the demo stopped" in result.output
    assert [p.name for p in folder.iterdir()] == ["mine.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]


def test_unknown_method_is_one_clear_message():
    result = runner.invoke(app, ["demo", "--methods", "fuzzy,fuzy"])
    assert result.exit_code == 3
    assert "unknown detector 'fuzy'" in result.output and "fuzzy, linear, vdisparity" in result.output
    assert "Traceback" not in result.output


@pytest.mark.parametrize("size", ["640by480", "0x480", "-3x4"])
def test_malformed_size_is_a_usage_error(size):
    result = runner.invoke(app, ["demo", "--size", size])
    assert result.exit_code == 2
    assert "COLSxROWS" in result.output and "Traceback" not in result.output


def test_parse_size_is_columns_by_rows():
    assert parse_size("640x480") == (480, 640)
    assert parse_size(" 1242X375 ") == (375, 1242)


def test_parse_methods():
    assert [s.label for s in parse_methods("fuzzy, linear")] == ["fuzzy", "linear"]
    with pytest.raises(UsageError, match="each method once"):
        parse_methods("fuzzy,fuzzy")
    with pytest.raises(UsageError):
        parse_methods(" , ")


def test_guard_maps_os_errors_and_keeps_bugs():
    def missing():
        raise FileNotFoundError(2, "No such file or directory", "recordings/none.mcap")

    def bug():
        raise ZeroDivisionError("a bug")

    with pytest.raises(typer.Exit) as info:
        guard(missing)()
    assert info.value.exit_code == 4
    with pytest.raises(ZeroDivisionError):
        guard(bug)()

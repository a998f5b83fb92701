"""What a new user meets first: the demo's commands paste back, record and info agree, record's live line reads right."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from tests.workbench.kitti_layout import make_kitti
from tests.workbench.capture.test_sources import SHAPE
from workbench import __version__
from workbench.commands import record as record_module
from workbench.cli import app
from workbench.store.session import PARTIAL_SUFFIX, SOFTWARE_VERSION, SessionInfo, SessionReader, SessionWriter, duration_s, format_duration, software_name
from workbench.capture.sources import SourcePair, StereoSource

runner = CliRunner()
PROMPT = "$ workbench "


def _table_value(output: str, field: str) -> str:
    """The value of `field` in a rich table of two columns, as ``info`` prints it."""
    for line in output.splitlines():
        cells = [cell.strip() for cell in re.split(r"[│|┃]", line)]
        if field in cells:
            return cells[cells.index(field) + 1]
    raise AssertionError(f"no row {field!r} in:\n{output}")


# --------------------------------------------------------------------------- 1. the demo's commands paste back


def test_the_demos_commands_are_printed_on_one_line_each_and_parse_back(tmp_path, monkeypatch):
    # A narrow terminal and a long folder name with a space: rich would wrap these lines at 40 columns.
    monkeypatch.setenv("COLUMNS", "40")
    folder = tmp_path / ("a-rather-long-folder-name-for-the-demo-" * 2) / "demo output"
    ran: list[list[str]] = []
    real_main = typer.core.TyperGroup.main

    def recording_main(self, *args, **kwargs):  # every run of the command line, the demo's own included
        ran.append(list(kwargs.get("args") or args[0]))
        return real_main(self, *args, **kwargs)

    monkeypatch.setattr(typer.core.TyperGroup, "main", recording_main)
    result = runner.invoke(app, ["demo", "-o", str(folder), "--count", "1", "--size", "160x96", "--rounds", "0"])
    assert result.exit_code == 0, result.output
    commands = [args for args in ran if args[:1] != ["demo"]]  # the runner's own call to `demo` is not printed
    printed = [shlex.split(line[len(PROMPT):]) for line in result.output.splitlines() if line.startswith(PROMPT)]
    assert [c[0] for c in commands] == ["record", "annotate", "annotate", "compare"]
    assert printed == commands
    # The `rerun PATH` lines of the closing list paste too: each names a file that is there.
    reruns = [line.split("-> rerun ", 1)[1] for line in result.output.splitlines() if "-> rerun " in line]
    assert len(reruns) == 3
    for rest in reruns:
        assert Path(shlex.split(rest)[0]).is_file(), rest


# --------------------------------------------------------------------------- 2. one duration, one software form


class _UnevenSource(StereoSource):
    """Three pairs at a nominal 30 fps whose capture times are uneven (0, 10 and 500 ms)."""

    image_shape, fps, pixel_format, devices = SHAPE, 30.0, "MONO8", ()

    def open(self) -> None:
        self.start_time_ns = 1_000_000_000

    def pairs(self):
        for index, offset_ms in enumerate((0, 10, 500)):
            image = np.full(SHAPE, 40 * index, np.uint8)
            time_ns = self.start_time_ns + offset_ms * 1_000_000
            yield SourcePair(image, image, time_ns, time_ns)


def _record_and_info(out: Path, *record_args: str) -> tuple[str, str, dict]:
    recorded = runner.invoke(app, ["record", "-o", str(out), *record_args])
    assert recorded.exit_code == 0, recorded.output
    shown = runner.invoke(app, ["info", str(out), "--annotations", str(out.parent / "ann")])
    assert shown.exit_code == 0, shown.output
    as_json = runner.invoke(app, ["info", str(out), "--annotations", str(out.parent / "ann"), "--json"])
    assert as_json.exit_code == 0, as_json.output
    return recorded.output, shown.output, json.loads(as_json.output)["session"]


def test_record_and_info_print_the_same_duration_frames_times_the_period(tmp_path):
    recorded, shown, document = _record_and_info(
        tmp_path / "six.mcap", "--source", "synthetic", "--size", "160x96", "--fps", "30", "--count", "6"
    )
    assert format_duration(6 / 30) == "0.20 s"
    assert ", 0.20 s," in recorded and _table_value(shown, "duration") == "0.20 s"
    assert document["duration_s"] == pytest.approx(0.2)


def test_record_and_info_agree_on_uneven_capture_times(tmp_path, monkeypatch):
    # The capture span (0.5 s + one period) is not the duration: 3 frames at 30 fps are 0.1 s, in both commands.
    monkeypatch.setattr(record_module, "open_source", lambda *args, **kwargs: _UnevenSource())
    recorded, shown, document = _record_and_info(tmp_path / "uneven.mcap", "--source", "synthetic")
    assert "3 frames, 0.10 s," in recorded
    assert _table_value(shown, "duration") == "0.10 s"
    assert document["duration_s"] == pytest.approx(0.1)


def test_the_duration_rule():
    assert duration_s(6, 30.0) == pytest.approx(0.2)
    assert duration_s(0, 30.0) == 0.0
    assert duration_s(3, None, first_ns=1_000, last_ns=1_000 + 500_000_000) == pytest.approx(0.5)  # no rate known


def test_import_and_record_write_the_same_software_form(tmp_path):
    make_kitti(tmp_path / "kitti")
    imported = runner.invoke(
        app, ["import", "kitti", str(tmp_path / "kitti"), "-o", str(tmp_path / "k.mcap"),
              "--annotations", str(tmp_path / "ann")],
    )
    assert imported.exit_code == 0, imported.output
    recorded = runner.invoke(
        app, ["record", "-o", str(tmp_path / "r.mcap"), "--source", "synthetic", "--size", "160x96", "--count", "2"]
    )
    assert recorded.exit_code == 0, recorded.output
    forms = set()
    for name in ("k.mcap", "r.mcap"):
        with SessionReader(tmp_path / name) as reader:
            forms.add(reader.info.software_version)
        shown = runner.invoke(app, ["info", str(tmp_path / name), "--annotations", str(tmp_path / "ann")])
        assert shown.exit_code == 0, shown.output
        forms.add(_table_value(shown.output, "software"))
    assert forms == {f"workbench {__version__}"} and SOFTWARE_VERSION == f"workbench {__version__}"


def test_info_shows_an_older_imports_bare_version_in_the_one_form(tmp_path):
    info = SessionInfo(image_shape=SHAPE, fps=10.0, start_time_ns=0, software_version="0.1.0")
    with SessionWriter(tmp_path / "old.mcap", info=info) as writer:
        image = np.zeros(SHAPE, np.uint8)
        writer.write_frame(0, image, image, left_time_ns=0, right_time_ns=0)
    shown = runner.invoke(app, ["info", str(tmp_path / "old.mcap"), "--annotations", str(tmp_path / "ann")])
    assert shown.exit_code == 0, shown.output
    assert _table_value(shown.output, "software") == "workbench 0.1.0"
    assert software_name("workbench 0.1.0") == "workbench 0.1.0" and software_name("unknown") == "unknown"


# --------------------------------------------------------------------------- 3. record's live line and summary


def test_the_live_line_of_one_frame_has_no_rate_and_a_singular():
    line = record_module._live_line(
        frames=1, measured_fps=None, nominal_fps=30.0, dropped=0, size_bytes=2_500_000, elapsed_s=0.0
    )
    assert line.startswith("1 frame  0 dropped  2.5 MB  0.0 s") and "fps" not in line and "frames" not in line


def test_the_live_line_of_several_frames():
    line = record_module._live_line(
        frames=12, measured_fps=29.84, nominal_fps=30.0, dropped=1, size_bytes=1_234_567, elapsed_s=0.4
    )
    assert line == "12 frames  29.8 fps (nominal 30)  1 dropped  1.2 MB  0.4 s  Ctrl-C stops"


def test_the_rate_needs_two_frames_and_follows_the_last_seconds():
    window = record_module._RateWindow(window_s=2.0)
    assert window.fps() is None
    window.add(100.0)
    assert window.fps() is None  # one frame: no interval to measure, not 1 / (a tiny time)
    for k in range(1, 90):  # 3 s at 30 fps
        window.add(100.0 + k / 30)
    assert window.fps() == pytest.approx(30.0)
    last = 100.0 + 89 / 30
    for k in range(1, 31):  # then 3 s at 10 fps: the rate of the last 2 s, not the average since the start
        window.add(last + k / 10)
    assert window.fps() == pytest.approx(10.0)


def test_the_rate_of_a_source_slower_than_the_window():
    window = record_module._RateWindow(window_s=2.0)
    window.add(0.0)
    window.add(5.0)
    assert window.fps() == pytest.approx(0.2)  # two frames 5 s apart still give a rate


def test_the_size_grows_with_every_frame_before_a_chunk_reaches_the_file(tmp_path):
    info = SessionInfo(image_shape=SHAPE, fps=30.0, start_time_ns=0)
    rng = np.random.default_rng(0)
    with SessionWriter(tmp_path / "grow.mcap", info=info) as writer:
        partial = Path(str(tmp_path / "grow.mcap") + PARTIAL_SUFFIX)
        on_disk = partial.stat().st_size
        sizes = [writer.bytes_written]
        for index in range(5):  # 5 frames in 0.13 s: all in the open chunk
            image = rng.integers(0, 256, SHAPE, dtype=np.uint8)
            writer.write_frame(index, image, image, left_time_ns=index * 33_333_333, right_time_ns=index * 33_333_333)
            sizes.append(writer.bytes_written)
        assert partial.stat().st_size == on_disk  # the file itself has not grown: the live line would read 0.0 MB
        assert all(b > a for a, b in zip(sizes, sizes[1:]))
        tally = record_module._RecordCounts(frames=5, dropped=0)
        assert record_module._megabytes(writer.bytes_written) in record_module._progress(tally, writer, 30.0).plain
    assert writer.bytes_written == (tmp_path / "grow.mcap").stat().st_size


def test_the_summary_of_one_frame_is_singular(tmp_path):
    out = tmp_path / "one.mcap"
    result = runner.invoke(app, ["record", "-o", str(out), "--source", "synthetic", "--size", "160x96", "--count", "1"])
    assert result.exit_code == 0, result.output
    assert f"{out}: 1 frame, 0.03 s, 0 dropped" in result.output and "1 frames" not in result.output


def test_record_from_image_folders_skips_a_pair_of_another_size_and_counts_it(tmp_path):
    """Found: record stopped at the first image of another size."""
    left, right = tmp_path / "L", tmp_path / "R"
    for folder in (left, right):
        folder.mkdir()
        for k in range(3):
            shape = (96, 128) if k == 1 else (90, 160)
            cv2.imwrite(str(folder / f"f{k}.png"), np.full(shape, 40 * k, np.uint8))
    out = tmp_path / "s.mcap"
    result = CliRunner().invoke(app, ["record", "-o", str(out), "--source", f"images:{left},{right}"])
    assert result.exit_code == 0, result.output
    assert "skipped f1.png / f1.png: 128x96, not the session's 160x90" in result.output
    assert "1 pair skipped" in result.output and "2 frames" in result.output
    assert [f.source_name for f in SessionReader(out).frames(decode=False)] == ["f0", "f2"]

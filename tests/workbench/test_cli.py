"""The workbench command line: help, the demo, and how errors end."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from workbench.cli import app
from workbench.errors import UsageError, guard
from workbench.options import parse_methods, parse_size

runner = CliRunner()


def test_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "demo" in result.output


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("workbench ")


def test_demo_scores_every_method_on_the_synthetic_world():
    result = runner.invoke(app, ["demo", "--frames", "2", "--size", "400x300"])
    assert result.exit_code == 0, result.output
    for word in ("fuzzy", "linear", "vdisparity", "iou", "pacc", "mean", "min", "max", "disparity stage"):
        assert word in result.output
    assert "n/a" not in result.output.split("iou")[1].split("\n")[0]  # every method scored its IoU


def test_demo_with_denoising_and_one_method():
    result = runner.invoke(app, ["demo", "--frames", "1", "--size", "320x240", "--methods", "fuzzy", "--denoise"])
    assert result.exit_code == 0, result.output
    assert "denoised" in result.output and "linear" not in result.output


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
    assert parse_methods("fuzzy, linear") == ("fuzzy", "linear")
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

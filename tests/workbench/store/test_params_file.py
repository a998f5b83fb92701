"""Parameter files: reading, checking against the settings classes, applying, atomic writing; --params in detect and compare."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from freepath.roi import RegionOfInterest
from freepath.detectors.vdisparity import CertaintyShape
from tests.workbench.commands.test_compare import COMMON, write_session
from workbench import cli
from freepath.rig import rig_params
from workbench.store.params_file import ParamsFile, ParamsFileError, ParamsFileExistsError, load_params, read_params_file, tunable_fields, write_params_file

RIG = rig_params(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
runner = CliRunner()


def write(path: Path, methods: dict, *, version=1) -> Path:
    path.write_text(json.dumps({"version": version, "methods": methods}))
    return path


def test_overrides_replace_only_the_fields_named(tmp_path):
    path = write(tmp_path / "p.json", {"ransac": {"threshold_px": 1, "max_tilt_deg": 20.5, "seed": None},
                                        "fuzzy": {"roi": "whole_image", "free_threshold": 0.4},
                                        "vdisparity": {"certainty_shape": CertaintyShape.TRIANGULAR.value, "piecewise": False}})
    params = read_params_file(path, rig=RIG).apply(RIG)
    assert params.ransac.threshold_px == 1.0 and isinstance(params.ransac.threshold_px, float)
    assert params.ransac.max_tilt_deg == 20.5 and params.ransac.seed is None
    assert params.ransac.inlier_tolerance_px == RIG.ransac.inlier_tolerance_px  # the rig's own value kept
    assert params.fuzzy.roi is RegionOfInterest.WHOLE_IMAGE and params.fuzzy.units == RIG.fuzzy.units
    assert params.vdisparity.piecewise is False
    assert params.linear == RIG.linear and params.curb == RIG.curb


def test_a_written_file_reads_back_the_same(tmp_path):
    original = ParamsFile({"curb": {"edge_threshold": 0.7, "roi": RegionOfInterest.BOTTOM_QUARTER}, "linear": {}})
    path = write_params_file(tmp_path / "p.json", original)
    again = read_params_file(path)
    assert again.methods == original.methods
    assert json.loads(path.read_text())["methods"]["curb"]["roi"] == "bottom_quarter"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]  # no temporary file left


def test_an_existing_file_is_kept_without_overwrite(tmp_path):
    path = tmp_path / "p.json"
    path.write_text("mine")
    with pytest.raises(ParamsFileExistsError, match="--overwrite"):
        write_params_file(path, ParamsFile({}))
    assert path.read_text() == "mine"
    write_params_file(path, ParamsFile({}), overwrite=True)
    assert json.loads(path.read_text()) == {"version": 1, "methods": {}}


def test_only_top_level_scalar_and_enum_fields_are_tunable():
    fields = tunable_fields(type(RIG.fuzzy))
    assert {"free_threshold", "roi", "sigma_paper_px"} <= set(fields)
    assert not {"large", "units"} & set(fields)  # trapezoids and paper units are nested settings
    assert "plane" not in tunable_fields(type(RIG.curb)) and "pairing" not in tunable_fields(type(RIG.ransac))


@pytest.mark.parametrize(("methods", "words"), [
    ({"nosuch": {}}, ["unknown method 'nosuch'", "fuzzy", "ransac", "curb"]),
    ({"fuzzy": {"nosuch": 1}}, ["methods.fuzzy", "'nosuch'", "free_threshold", "sigma_paper_px"]),
    ({"fuzzy": {"units": 1}}, ["'units'", "valid:"]),
    ({"fuzzy": {"free_threshold": "high"}}, ["methods.fuzzy.free_threshold", "expected a float"]),
    ({"fuzzy": {"block_paper_px": 2.5}}, ["methods.fuzzy.block_paper_px", "expected a int"]),
    ({"fuzzy": {"roi": "top"}}, ["methods.fuzzy.roi", "'top'", "bottom_quarter"]),
    ({"fuzzy": {"free_threshold": None}}, ["null is not allowed"]),
    ({"ransac": {"threshold_px": -1.0}}, ["methods.ransac", "threshold_px"]),
    ({"fuzzy": []}, ["methods.fuzzy must be an object"]),
])
def test_a_bad_file_gets_one_message_naming_what_is_wrong(tmp_path, methods, words):
    path = write(tmp_path / "p.json", methods)
    with pytest.raises(ParamsFileError) as caught:
        load_params(path, RIG)
    message = str(caught.value)
    assert str(path) in message and all(word in message for word in words), message


@pytest.mark.parametrize("text", ["not json", '{"methods": {}}', '{"version": 2, "methods": {}}', "[]",
                                  '{"version": 1, "methods": {}, "extra": 1}'])
def test_a_file_that_is_not_a_version_1_parameter_file_is_refused(tmp_path, text):
    path = tmp_path / "p.json"
    path.write_text(text)
    with pytest.raises(ParamsFileError, match="p.json"):
        read_params_file(path)


def test_no_file_leaves_the_rig_s_settings():
    assert load_params(None, RIG) is RIG


# -- --params in the commands ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("params")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=2)
    return folder


def test_compare_scores_with_the_file_s_settings(walk, tmp_path):
    strict = write(tmp_path / "strict_params.json", {"fuzzy": {"free_threshold": 1.0}})
    documents = {}
    for name, extra in (("plain", ()), ("strict", ("--params", strict))):
        result = runner.invoke(cli.app, ["compare", str(walk / "walk.mcap"), "--annotations", str(walk / "ann"),
                                         "--methods", "fuzzy", "-o", str(tmp_path / f"{name}.rrd"),
                                         "--json", str(tmp_path / f"{name}.json"), *extra, *map(str, COMMON)])
        assert result.exit_code == 0, result.output
        documents[name] = json.loads((tmp_path / f"{name}.json").read_text())["methods"]["fuzzy"]["per_frame"]
    assert sum(f["tp"] + f["fp"] for f in documents["strict"]) < sum(f["tp"] + f["fp"] for f in documents["plain"])


@pytest.mark.parametrize("command", ["detect", "compare"])
def test_a_bad_file_stops_the_command_before_any_work(walk, tmp_path, command):
    bad = write(tmp_path / "bad.json", {"fuzzy": {"nosuch": 1}})
    args = [command, str(walk / "walk.mcap"), "-o", str(tmp_path / "out.rrd"), "--params", str(bad)]
    if command == "compare":
        args += ["--annotations", str(walk / "ann"), *map(str, COMMON)]
    result = runner.invoke(cli.app, args)
    assert result.exit_code == 3, result.output
    assert "unknown or non-scalar field 'nosuch'" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out.rrd").exists()

"""One rule each, in one place: the ``--methods`` and ``--frames`` grammars, the pipeline's options,
record's and demo's ``--count``, and the order and folders of every command's output checks.

The grammars are parsed by :mod:`workbench.commands._options` alone; every command that runs
detectors or selects frames is run here with each form.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st
from typer.testing import CliRunner

import freepath
from freepath.errors import UnknownMethodError
from freepath.rig import calibration_rig_params
from freepath.stereo import StereoParams, rectification_maps
from tests.workbench.commands.test_compare import COMMON, HEIGHT_M, NUM_DISPARITIES, write_session
from tests.workbench.commands.test_detect import CERTAINTY_SCALE, read_rrd
from workbench import cli
from workbench.commands import _options
from workbench.commands._options import DEFAULT_METHODS, FrameSelection, parse_frames, parse_methods
from workbench.errors import UsageError
from workbench.pipeline import MethodSpec, Pipeline, grey_image
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.store.session import SessionReader
from workbench.viz import entities as ent

runner = CliRunner()
N_FRAMES = 5
ROWS, COLS = 240, 320  # test_compare's walk


def invoke(*args: object):
    return runner.invoke(cli.app, [str(a) for a in args])


def ok(result) -> None:
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"


def refused(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    assert "error: " in result.output and "Traceback" not in result.output, result.output
    for word in words:
        assert word in result.output, result.output


def no_such_option(result, option: str) -> None:
    assert result.exit_code == 2 and "No such option" in result.output and option in result.output, result.output


@pytest.fixture(scope="module")
def walk(tmp_path_factory) -> Path:
    """A 5-frame synthetic walk with its exact labels as ground truth in walk/ann."""
    folder = tmp_path_factory.mktemp("grammars")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=N_FRAMES)
    return folder


# --------------------------------------------------------------------------
# --methods: NAME or NAME:denoise
# --------------------------------------------------------------------------

NAMES = tuple(freepath.method_names())
methods_lists = st.lists(st.tuples(st.sampled_from(NAMES), st.booleans()), min_size=1, max_size=6, unique=True)
spaces = st.sampled_from(["", " ", "  "])


@given(methods_lists, spaces, spaces)
def test_methods_parse_names_and_denoise_variants_in_order(methods, before, after):
    text = ",".join(f"{before}{name}{f'{after}:{after}denoise' if denoise else ''}{after}" for name, denoise in methods)
    specs = parse_methods(text)
    assert [(s.base, s.denoise) for s in specs] == methods
    assert [s.label for s in specs] == [f"{name}:denoise" if denoise else name for name, denoise in methods]
    assert parse_methods(",".join(s.label for s in specs)) == specs  # a label parses back to itself


@given(methods_lists)
def test_a_method_named_twice_is_refused(methods):
    text = ",".join(f"{name}:denoise" if denoise else name for name, denoise in methods + methods[:1])
    with pytest.raises(UsageError, match="each method once"):
        parse_methods(text)


@pytest.mark.parametrize("text", ["fuzzy:raw", "fuzzy:", "fuzzy:denoise:denoise", ":denoise"])
def test_a_variant_other_than_denoise_is_refused(text):
    with pytest.raises((UsageError, UnknownMethodError)):
        parse_methods(text)


def test_unknown_detectors_list_the_known_ones():
    with pytest.raises(UnknownMethodError, match="fuzzy"):
        parse_methods("nope:denoise")
    with pytest.raises(UsageError, match="comma-separated"):
        parse_methods(" , ")


def test_one_default_for_every_command():
    assert DEFAULT_METHODS == "fuzzy,linear,vdisparity"
    for command in ("detect", "compare", "annotate", "demo"):
        result = runner.invoke(cli.app, [command, "--help"], env={"COLUMNS": "250"})
        assert "NAME:denoise" in result.output and DEFAULT_METHODS in result.output, (command, result.output)
    assert "NAME:denoise" in runner.invoke(cli.app, ["tune", "--help"], env={"COLUMNS": "250"}).output
    assert "--denoise " not in runner.invoke(cli.app, ["detect", "--help"], env={"COLUMNS": "250"}).output


def test_the_pipeline_takes_plain_names_as_raw_disparity_specs():
    assert MethodSpec.of("fuzzy") == MethodSpec("fuzzy", "fuzzy", False)
    spec = parse_methods("fuzzy:denoise")[0]
    assert MethodSpec.of(spec) is spec


# --------------------------------------------------------------------------
# --frames: START:STOP, START:STOP:STEP, or a list; negative from the end
# --------------------------------------------------------------------------

bounds = st.one_of(st.none(), st.integers(-12, 12))


@given(st.integers(1, 10), bounds, bounds, st.one_of(st.none(), st.integers(1, 4)))
def test_a_slice_selects_as_python_slices_a_session_of_consecutive_indices(n, start, stop, step):
    text = f"{'' if start is None else start}:{'' if stop is None else stop}" + ("" if step is None else f":{step}")
    expected = tuple(range(n)[slice(start, stop, step)])
    inside = all(b is None or -n <= b <= n for b in (start, stop))
    selection = parse_frames(text)
    if expected and inside:
        assert selection.resolve(range(n)) == expected
    elif not expected:
        with pytest.raises(UsageError, match="START:STOP within the session's frames"):
            selection.resolve(range(n))


@given(st.lists(st.integers(0, 40), min_size=1, max_size=12, unique=True).map(sorted), st.data())
def test_a_list_selects_those_frames_negative_ones_from_the_end(indices, data):
    end = indices[-1] + 1
    chosen = data.draw(st.lists(st.sampled_from(indices), min_size=1, max_size=6))
    written = [i - end if data.draw(st.booleans()) else i for i in chosen]
    text = ", ".join(map(str, written))
    assert parse_frames(text).resolve(indices) == tuple(sorted(set(chosen)))


@given(st.lists(st.integers(0, 40), min_size=1, max_size=12, unique=True).map(sorted), st.integers(0, 60))
def test_a_listed_frame_the_session_lacks_is_named(indices, missing):
    if missing in indices:
        return
    with pytest.raises(UsageError, match=rf"frames of the session .*'{missing}'"):
        parse_frames(f"{indices[0]},{missing}").resolve(indices)


@given(st.lists(st.integers(0, 40), min_size=1, max_size=12, unique=True).map(sorted), st.integers(1, 5))
def test_a_step_counts_from_the_first_frame_and_skips_gaps(indices, step):
    chosen = parse_frames(f"::{step}").resolve(indices)
    assert chosen == tuple(i for i in indices if (i - indices[0]) % step == 0)


@pytest.mark.parametrize("text", ["", "a", "1.5", "1,,2", "1:2:3:4", "a:b", "1;2", "0x3", "--1"])
def test_what_is_not_the_grammar_is_refused(text):
    with pytest.raises(UsageError, match="START:STOP"):
        parse_frames(text)


@pytest.mark.parametrize("text", ["::0", "1:5:-1"])
def test_a_step_below_one_is_refused(text):
    with pytest.raises(UsageError, match="STEP of 1 or more"):
        parse_frames(text)


def test_a_session_without_frames_is_refused():
    from workbench.pipeline import EmptySessionError

    with pytest.raises(EmptySessionError):
        FrameSelection(":").resolve(())


def test_the_session_s_indices_come_from_its_index(walk):
    assert _options.session_frame_indices(SessionReader(walk / "walk.mcap")) == tuple(range(N_FRAMES))


# --------------------------------------------------------------------------
# detect: each form, and NAME:denoise beside NAME
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [("1:5:2", [1, 3]), ("0,3,-1", [0, 3, 4]), ("-2:", [3, 4]), ("2", [2])])
def test_detect_frames_in_each_form(walk, tmp_path, text, expected):
    out = tmp_path / "d.rrd"
    ok(invoke("detect", walk / "walk.mcap", "-o", out, "--methods", "linear", "--frames", text, *COMMON))
    contents = read_rrd(out)
    assert sorted(contents.frames[ent.certainty("linear")]) == expected
    assert sorted(contents.frames[ent.LEFT_IMAGE]) == expected


def _certainty(contents, entity: str, frame: int) -> np.ndarray:
    cells = contents.cells[(entity, "DepthImage:buffer")][contents.frames[entity].index(frame)]
    return np.frombuffer(bytes(cells[0]), dtype=np.uint8).reshape(ROWS, COLS) / CERTAINTY_SCALE


def test_detect_runs_a_method_on_the_raw_and_the_denoised_disparity_each_under_its_label(walk, tmp_path):
    out = tmp_path / "both.rrd"
    result = invoke("detect", walk / "walk.mcap", "-o", out, "--methods", "vdisparity,vdisparity:denoise", "--frames", "0:2", *COMMON)
    ok(result)
    assert "with vdisparity, vdisparity:denoise" in result.output
    contents = read_rrd(out)
    # the plain name's entities are where they always were; the variant's under an entity-safe name
    for entity in (ent.certainty("vdisparity"), ent.free("vdisparity"), "/methods/vdisparity-denoise/certainty",
                   "/methods/vdisparity-denoise/free", ent.timing("vdisparity"), ent.timing("vdisparity-denoise")):
        assert sorted(contents.frames[entity]) == [0, 1], (entity, sorted(contents.temporal))
    assert not [e for e in (*contents.temporal, *contents.static) if ":" in e]
    # each is what the pipeline gives its spec: the denoised map computed once, given to the variant
    reader = SessionReader(walk / "walk.mcap")
    params = calibration_rig_params(reader.calibration, height_m=HEIGHT_M, num_disparities=NUM_DISPARITIES)
    pipeline = Pipeline(maps=rectification_maps(reader.calibration), stereo=StereoParams(num_disparities=NUM_DISPARITIES),
                        methods=parse_methods("vdisparity,vdisparity:denoise"), params=params)
    products = pipeline.process(next(reader.frames(indices=[1])))
    assert products.labels == ("vdisparity", "vdisparity:denoise") and set(products.timings_ms) >= {"vdisparity", "vdisparity:denoise"}
    direct = freepath.detect("vdisparity", freepath.remove_noise(products.disparity, params=params.denoise),
                             params=params.vdisparity, image=grey_image(products.left))
    np.testing.assert_allclose(products.results[1].certainty, direct.certainty, atol=1e-6)
    raw, denoised = (_certainty(contents, e, 1) for e in (ent.certainty("vdisparity"), "/methods/vdisparity-denoise/certainty"))
    tolerance = 0.5 / CERTAINTY_SCALE + 1e-6
    np.testing.assert_allclose(raw, products.results[0].certainty, atol=tolerance)
    np.testing.assert_allclose(denoised, products.results[1].certainty, atol=tolerance)
    assert not np.allclose(raw, denoised, atol=tolerance)  # the two disparities differ


def test_detect_has_no_denoise_flag_any_more(walk, tmp_path):
    no_such_option(invoke("detect", walk / "walk.mcap", "-o", tmp_path / "x.rrd", "--denoise"), "--denoise")
    assert not (tmp_path / "x.rrd").exists()


# --------------------------------------------------------------------------
# compare: --frames (new) in each form
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [("1:4:2", [1, 3]), ("0,-1", [0, 4]), ("-2:", [3, 4])])
def test_compare_scores_the_frames_selected(walk, tmp_path, text, expected):
    result = invoke("compare", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "linear,linear:denoise",
                    "--frames", text, "-o", tmp_path / "c.rrd", "--json", tmp_path / "c.json", *COMMON)
    ok(result)
    document = json.loads((tmp_path / "c.json").read_text())
    assert document["frames"] == len(expected) and set(document["methods"]) == {"linear", "linear:denoise"}
    for block in document["methods"].values():
        assert [f["frame"] for f in block["per_frame"]] == expected


def test_compare_frames_outside_the_session_are_refused_before_any_output(walk, tmp_path):
    result = invoke("compare", walk / "walk.mcap", "--annotations", walk / "ann", "--frames", "3:9",
                    "-o", tmp_path / "c.rrd", *COMMON)
    refused(result, 2, "--frames", "0:5", "indices 0 to 4", "3:9")
    assert list(tmp_path.iterdir()) == []


def test_compare_frames_without_ground_truth_are_named(walk, tmp_path):
    store = AnnotationStore.for_session(tmp_path / "ann", walk / "walk.mcap")
    store.write(0, AnnotationStore.for_session(walk / "ann", walk / "walk.mcap").read_mask(0),
                status=FrameStatus.IMPORTED, capture_time_ns=0)
    result = invoke("compare", walk / "walk.mcap", "--annotations", tmp_path / "ann", "--frames", "1:3",
                    "-o", tmp_path / "out" / "c.rrd", *COMMON)
    refused(result, 3, "--frames 1:3", "ground truth")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------
# annotate, tune: each form; demo and record: --count
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("args", "expected"), [(("--frames", "0:5:2"), [0, 2, 4]), (("--frames", "-1"), [4]),
                                                (("--every", "3"), [0, 3]), (("--frames", "1,3"), [1, 3])])
def test_annotate_frames_in_each_form(walk, tmp_path, args, expected):
    ok(invoke("annotate", walk / "walk.mcap", "--annotations", tmp_path / "ann", "--methods", "linear,linear:denoise",
              *args, *COMMON))
    records = AnnotationStore.for_session(tmp_path / "ann", walk / "walk.mcap").frames()
    assert [r.index for r in records] == expected
    assert all(r.methods == ("linear", "linear:denoise") for r in records)


def test_annotate_accepts_frames_in_the_same_grammar(walk, tmp_path):
    root = tmp_path / "ann"
    ok(invoke("annotate", walk / "walk.mcap", "--annotations", root, "--methods", "linear", "--frames", "0:3", *COMMON))
    ok(invoke("annotate", walk / "walk.mcap", "--annotations", root, "--accept", "1:3", *COMMON))
    statuses = {r.index: r.status for r in AnnotationStore.for_session(root, walk / "walk.mcap").frames()}
    assert statuses == {0: FrameStatus.PROPOSED, 1: FrameStatus.REVIEWED, 2: FrameStatus.REVIEWED}
    refused(invoke("annotate", walk / "walk.mcap", "--annotations", root, "--accept", "3:5", *COMMON), 2,
            "--accept", "frames that have a mask")


def test_tune_uses_the_selected_frames_and_a_denoise_variant(walk, tmp_path):
    out = tmp_path / "p.json"
    result = invoke("tune", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "linear:denoise",
                    "--frames", "0:4", "--max-rounds", 1, "-o", out, *COMMON)
    ok(result)
    assert "3 training, 1 held-apart" in result.output and "linear:denoise" in result.output
    assert set(json.loads(out.read_text())["methods"]) == {"linear"}


def test_tune_takes_each_detector_once(walk, tmp_path):
    result = invoke("tune", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "linear,linear:denoise",
                    "-o", tmp_path / "p.json", *COMMON)
    refused(result, 2, "--methods", "each detector once")


def test_record_stops_after_count_pairs(tmp_path):
    out = tmp_path / "r.mcap"
    ok(invoke("record", "-o", out, "--source", "synthetic", "--size", "160x96", "--count", 3))
    assert [f.index for f in SessionReader(out).frames(decode=False)] == [0, 1, 2]
    no_such_option(invoke("record", "-o", tmp_path / "s.mcap", "--source", "synthetic", "--frames", 3), "--frames")
    refused(invoke("record", "-o", tmp_path / "s.mcap", "--source", "synthetic", "--count", 3, "--duration", 1), 2,
            "--duration/--count", "not both")


def test_demo_records_count_frames_and_compares_the_methods_given(tmp_path):
    folder = tmp_path / "demo"
    result = invoke("demo", "-o", folder, "--count", 2, "--size", "160x96", "--rounds", 0, "--num-disparities", 32,
                    "--methods", "linear,linear:denoise")
    ok(result)
    assert "--count 2" in result.output
    assert [f.index for f in SessionReader(folder / "demo.mcap").frames(decode=False)] == [0, 1]
    assert set(json.loads((folder / "compare.json").read_text())["methods"]) == {"linear", "linear:denoise"}
    no_such_option(invoke("demo", "-o", tmp_path / "other", "--frames", 2), "--frames")


# --------------------------------------------------------------------------
# Outputs: a missing folder made for every one; the inputs checked first
# --------------------------------------------------------------------------


def test_every_output_in_a_missing_folder_is_written_there(walk, tmp_path):
    session, ann = walk / "walk.mcap", walk / "ann"
    ok(invoke("detect", session, "-o", tmp_path / "a" / "b" / "d.rrd", "--methods", "linear", "--frames", "0", *COMMON))
    ok(invoke("compare", session, "--annotations", ann, "--methods", "linear", "--frames", "0:2",
              "-o", tmp_path / "c" / "c.rrd", "--json", tmp_path / "j" / "m.json", "--csv", tmp_path / "v" / "m.csv",
              *COMMON))
    ok(invoke("annotate", session, "--annotations", tmp_path / "ann", "--methods", "linear", "--frames", "0",
              "--report", tmp_path / "r" / "a.rrd", *COMMON))
    ok(invoke("tune", session, "--annotations", ann, "--methods", "linear", "--max-rounds", 1,
              "-o", tmp_path / "t" / "p.json", *COMMON))
    ok(invoke("record", "-o", tmp_path / "s" / "x.mcap", "--source", "synthetic", "--size", "160x96", "--count", 1))
    for path in ("a/b/d.rrd", "c/c.rrd", "j/m.json", "v/m.csv", "r/a.rrd", "t/p.json", "s/x.mcap"):
        assert (tmp_path / path).is_file(), path


def test_compare_checks_every_output_before_any_work(walk, tmp_path):
    (tmp_path / "m.csv").write_text("mine")
    result = invoke("compare", walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "linear",
                    "-o", tmp_path / "c.rrd", "--json", tmp_path / "m.json", "--csv", tmp_path / "m.csv", *COMMON)
    refused(result, 4, "m.csv", "exists", "--overwrite")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv"] and (tmp_path / "m.csv").read_text() == "mine"


def _existing(path: Path) -> Path:
    path.write_bytes(b"mine")
    return path


@pytest.mark.parametrize("command", ["detect", "compare", "annotate", "tune", "record", "calibrate"])
def test_a_wrong_input_with_an_existing_output_reports_the_input(walk, tmp_path, command):
    missing = tmp_path / "absent.mcap"
    empty_root = tmp_path / "empty-ann"
    args, words = {
        "detect": (("detect", missing, "-o", _existing(tmp_path / "o.rrd")), ("absent.mcap",)),
        "compare": (("compare", walk / "walk.mcap", "--annotations", empty_root, "-o", _existing(tmp_path / "o.rrd"),
                     "--json", _existing(tmp_path / "o.json")), ("no ground truth",)),
        "annotate": (("annotate", walk / "walk.mcap", "--annotations", tmp_path / "ann", "--frames", "7",
                      "--report", _existing(tmp_path / "o.rrd")), ("--frames", "'7'")),
        "tune": (("tune", walk / "walk.mcap", "--annotations", empty_root, "--methods", "linear",
                  "-o", _existing(tmp_path / "o.json")), ("no ground truth",)),
        "record": (("record", "-o", _existing(tmp_path / "o.mcap"), "--source",
                    f"video:{tmp_path / 'l.avi'},{tmp_path / 'r.avi'}"), ("no such video file", "l.avi")),
        "calibrate": (("calibrate", tmp_path / "nowhere", "-o", _existing(tmp_path / "o.yml"), "--board", "9x6",
                       "--square", "0.025"), ("nowhere", "no such folder")),
    }[command]
    if command in ("detect", "compare", "annotate", "tune"):
        args = (*args, *COMMON)
    result = invoke(*args)
    assert result.exit_code != 0, result.output
    refused(result, result.exit_code, *words)
    assert "exists" not in result.output, result.output
    assert all(p.read_bytes() == b"mine" for p in tmp_path.iterdir() if p.is_file())


def test_the_pipeline_options_are_declared_once():
    """Each option of the pipeline, --methods and --frames has one declaration, in _options, for every command."""
    folder = Path(_options.__file__).parent
    source = "\n".join((folder / f"{name}.py").read_text() for name in ("detect", "compare", "annotate", "tune"))
    for option in ("--matcher", "--calibration", "--num-disparities", "--camera-height-m", "--tracking",
                   "--temporal", "--params", "--methods", "--frames"):
        declared = re.search(rf'typer\.Option\((?:[^()]|\([^()]*\))*?"{option}[/"]', source)
        assert declared is None, (option, declared and declared[0])
    assert "DEFAULT_METHODS =" not in source + (folder / "demo.py").read_text()
    helps = {c: runner.invoke(cli.app, [c, "--help"], env={"COLUMNS": "250"}).output for c in
             ("detect", "compare", "annotate", "tune")}
    for command, text in helps.items():
        for option in ("--matcher", "--calibration", "--num-disparities", "--camera-height-m", "--params", "--frames"):
            assert option in text, (command, option)
        assert ("--temporal" in text) == (command in ("detect", "compare")), command
    assert len({re.search(r"--calibration\s+\S+\s+(.*?)\s*│", t)[1] for t in helps.values()}) == 1

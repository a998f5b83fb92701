"""``workbench tune``: coordinate descent improves held-apart frames; grids widened at their edges; the held-apart
verdict and --require-held-gain; the split; the search space; bad input."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.workbench.commands.test_compare import COMMON, HEIGHT_M, NUM_DISPARITIES, write_session
from workbench import cli
import freepath
from freepath.rig import calibration_rig_params
from workbench.store.params_file import load_params, tunable_fields
from workbench.store.session import SessionReader
from freepath import metrics
from freepath._checks import check_int, check_range
from freepath.errors import InvalidParameterError
from workbench.commands.tune import (
    Candidates, EdgeStatus, Objective, TooFewFramesError, TuningFrame, Tunable, coordinate_descent, descend,
    objective_value, score, split_frames, tune_method, tunable_methods,
)

runner = CliRunner()
N_FRAMES = 6
#: Deliberately poor for the synthetic rig: a 5 px departure is 60 cm at 5 m, so obstacles pass as free.
POOR = {"ransac": {"threshold_px": 5.0}}


def run(*args: object):
    return runner.invoke(cli.app, ["tune", *map(str, args)])


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tune")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=N_FRAMES)
    (folder / "poor.json").write_text(json.dumps({"version": 1, "methods": POOR}))
    return folder


@pytest.fixture(scope="module")
def tuned(walk):
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "--objective", "pacc",
                 "--params", walk / "poor.json", "--max-rounds", 2, "-o", walk / "tuned.json", *COMMON)
    assert result.exit_code == 0, result.output
    return result


def _held_apart_pacc(walk: Path, params_path: Path) -> float:
    """Mean PACC of ransac over the held-apart frames (seed 0, 30 %), as compare scores them."""
    import freepath
    from freepath import metrics
    from freepath.stereo import StereoParams, rectification_maps, rectify
    from workbench.store.annotations import AnnotationStore

    reader = SessionReader(walk / "walk.mcap")
    rig = load_params(params_path, calibration_rig_params(reader.calibration, height_m=HEIGHT_M, num_disparities=NUM_DISPARITIES))
    _, held = split_frames(range(N_FRAMES), holdout=0.3, seed=0)
    store = AnnotationStore.for_session(walk / "ann", walk / "walk.mcap")
    maps = rectification_maps(reader.calibration)
    values = []
    for frame in reader.frames():
        if frame.index in held:
            left, right = rectify(maps, frame.left, frame.right)
            disparity = freepath.compute_disparity(left, right, params=StereoParams(num_disparities=NUM_DISPARITIES))
            result = freepath.detect("ransac", disparity, params=rig.ransac, image=left)
            values.append(metrics.frame_metrics(result.certainty, store.read_mask(frame.index), free=result.free & result.roi).pacc)
    return float(np.mean(values))


def test_tuning_improves_the_objective_on_held_apart_frames(walk, tuned):
    before = _held_apart_pacc(walk, walk / "poor.json")
    after = _held_apart_pacc(walk, walk / "tuned.json")
    assert after > before + 0.02, (before, after)
    document = json.loads((walk / "tuned.json").read_text())
    assert document["version"] == 1 and set(document["methods"]) == {"ransac"}
    assert set(document["methods"]["ransac"]) == set(freepath.get_method("ransac").search_space)
    assert document["methods"]["ransac"]["threshold_px"] < 5.0


def test_the_report_states_the_objective_before_and_after(tuned):
    for words in ("held apart before", "held apart after", "pacc", "threshold_px", "4 training, 2 held-apart", "--params"):
        assert words in tuned.output, tuned.output


def test_the_split_is_seeded_and_holds_apart_a_share():
    train, held = split_frames(range(10), holdout=0.3, seed=1)
    assert len(held) == 3 and sorted(train + held) == list(range(10)) and not set(train) & set(held)
    assert split_frames(range(10), holdout=0.3, seed=1) == (train, held)
    assert split_frames(range(10), holdout=0.3, seed=2) != (train, held)
    assert split_frames([4, 9], holdout=0.9, seed=0)[0] != ()  # one frame at least for training
    with pytest.raises(TooFewFramesError, match="at least 2"):
        split_frames([3], holdout=0.3, seed=0)


def test_coordinate_descent_reaches_the_grid_optimum_one_field_at_a_time():
    @dataclasses.dataclass(frozen=True)
    class Settings:
        x: float = 0.0
        y: int = 0

    target = (0.6, 3)
    evaluate = lambda s: (s.x - target[0]) ** 2 + (s.y - target[1]) ** 2 + 0.5 * (s.x - target[0]) * (s.y - target[1])  # noqa: E731
    space = (Tunable("x", -1.0, 1.0, 0.2), Tunable("y", 0, 5, 1))
    best, value, rounds, evaluations = coordinate_descent(Settings(), space, evaluate, minimise=True, max_rounds=20)
    assert (round(best.x, 6), best.y) == target and value == pytest.approx(0.0)
    assert rounds >= 2 and evaluations > len(space)  # the last round changed nothing
    worst, *_ = coordinate_descent(Settings(), space, evaluate, minimise=False, max_rounds=20)
    assert evaluate(worst) > evaluate(Settings())


def test_coordinate_descent_keeps_the_start_on_ties_and_counts_nan_as_worst():
    @dataclasses.dataclass(frozen=True)
    class Settings:
        x: float = 0.5

    best, _, rounds, _ = coordinate_descent(Settings(), (Tunable("x", 0.0, 1.0, 0.25),), lambda s: 1.0, minimise=True, max_rounds=5)
    assert best.x == 0.5 and rounds == 1
    nan_elsewhere = lambda s: 1.0 if s.x == 0.5 else math.nan  # noqa: E731
    assert coordinate_descent(Settings(), (Tunable("x", 0.0, 1.0, 0.25),), nan_elsewhere, minimise=False, max_rounds=5)[0].x == 0.5


# -- the objective cannot be won by detecting nothing -------------------------------------------


@dataclasses.dataclass(frozen=True)
class NearParams:
    min_disparity_px: float = 10.0


def detect_near(disparity, *, params: NearParams, image=None) -> freepath.DetectionResult:
    """Free where the disparity is at least `min_disparity_px`: a detector that finds nothing when set high."""
    free = np.isfinite(disparity) & (disparity >= params.min_disparity_px)
    return freepath.DetectionResult(method="tune_near", certainty=free.astype(np.float32), free=free,
                                    roi=np.ones(free.shape, dtype=bool))


NEAR = freepath.Method("tune_near", detect_near, NearParams, "free where near", "a test",
                       search_space={"min_disparity_px": (2.5, 5.0, 10.0)})


def near_frames() -> list[TuningFrame]:
    """An easy frame (free path at 20 px, the rest at 2 px) and a hard one, all 6 x 8 with the bottom half
    free: on the hard one the left half of the free path is at 6 px, its right half at 3 px, the top at 4 px."""
    labels = np.zeros((6, 8), dtype=np.uint8)
    labels[3:] = 1
    easy = np.where(labels == 1, 20.0, 2.0).astype(np.float32)
    hard = np.full((6, 8), 4.0, dtype=np.float32)
    hard[3:, :4], hard[3:, 4:] = 6.0, 3.0
    grey = np.zeros((6, 8), dtype=np.uint8)
    return [TuningFrame(0, easy, grey, labels), TuningFrame(1, hard, grey, labels)]


@pytest.fixture()
def near():
    freepath.register(NEAR)
    try:
        yield near_frames()
    finally:
        freepath.unregister(NEAR.name)


def test_detecting_nothing_on_the_hard_frame_does_not_win_the_pacc_objective(near):
    empty, real = NearParams(10.0), NearParams(5.0)  # 10 px: perfect on the easy frame, nothing on the hard one
    assert not detect_near(near[1].disparity, params=empty).free.any()
    # the hard frame, nothing detected: precision 0, accuracy 1/2; half its free path found: 1 and 3/4
    assert score("tune_near", empty, near, Objective.PACC) == (1.0 + 0.25) / 2
    assert score("tune_near", real, near, Objective.PACC) == (1.0 + 0.875) / 2
    assert score("tune_near", real, near, Objective.MSE) < score("tune_near", empty, near, Objective.MSE)
    tuned = tune_method("tune_near", empty, near, near, objective=Objective.PACC, max_rounds=3)
    assert tuned.after == real and tuned.train_after > tuned.train_before


def test_the_objective_is_the_mean_of_the_frames_measure():
    labels = np.ones((3, 4), dtype=np.uint8)
    labels[0] = 0
    perfect = metrics.frame_metrics(labels.astype(np.float64), labels)
    nothing = metrics.frame_metrics(np.zeros((3, 4)), labels)  # precision 0, accuracy 1/3
    assert objective_value([perfect, nothing], Objective.PACC) == pytest.approx((1.0 + 1 / 6) / 2, rel=1e-15)
    assert objective_value([perfect, nothing], Objective.MSE) == pytest.approx((0.0 + 8 / 12) / 2, rel=1e-15)
    assert Objective.MSE.minimise and not Objective.PACC.minimise


@pytest.mark.parametrize("method", ["fuzzy", "linear", "vdisparity", "ransac", "curb"])
def test_the_search_space_names_tunable_fields_with_valid_grids(method):
    registered = freepath.get_method(method)
    assert method in tunable_methods()
    settings_type = registered.params_type
    fields = tunable_fields(settings_type)
    for field, grid in registered.search_space.items():
        assert field in fields
        kind = int if fields[field] is int else float
        assert len(grid) >= 3 and list(grid) == sorted(set(grid)) and all(isinstance(v, kind) for v in grid)
        valid = 0
        for value in grid:
            try:
                settings_type(**{field: value})
                valid += 1
            except Exception:  # noqa: BLE001 - a combination the settings refuse is skipped by the descent
                pass
        assert valid >= 2


def test_tunable_grids_are_the_registered_value_grids():
    assert Tunable("x", 0.1, 0.9, 0.05).grid(float) == list(freepath.value_grid(0.1, 0.9, 0.05))
    assert freepath.get_method("ransac").search_space["threshold_px"] == freepath.value_grid(0.2, 5.0, 0.1)
    assert Tunable("y", 0, 5, 1.5).grid(int) == [0, 2, 3, 4]  # rounded, distinct


# -- bad input -----------------------------------------------------------------------------------


def assert_refused(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    for word in words:
        assert word in result.output, result.output


def test_no_annotated_frames_says_where_it_looked(walk, tmp_path):
    result = run(walk / "walk.mcap", "--annotations", tmp_path / "empty", "--methods", "ransac", "-o", tmp_path / "p.json")
    assert_refused(result, 3, "no ground truth", "workbench annotate")
    assert not (tmp_path / "p.json").exists()


def test_an_unknown_method_lists_the_known_ones(walk, tmp_path):
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac,nosuch", "-o", tmp_path / "p.json")
    assert_refused(result, 3, "nosuch", "fuzzy", "curb")


def test_a_bad_objective_lists_the_valid_ones(walk, tmp_path):
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "--objective", "iou",
                 "-o", tmp_path / "p.json")
    assert_refused(result, 2, "--objective", "mse", "pacc")


def test_an_existing_output_is_kept_without_overwrite(walk, tmp_path):
    out = tmp_path / "p.json"
    out.write_text("mine")
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "-o", out)
    assert_refused(result, 4, "exists", "--overwrite")
    assert out.read_text() == "mine"


@pytest.mark.parametrize(("option", "value", "expected"), [("--holdout", "0", "(0, 1)"), ("--holdout", "1.0", "(0, 1)"),
                                                             ("-o", "p.txt", ".json")])
def test_bad_option_values_say_what_is_expected(walk, tmp_path, option, value, expected):
    args = [walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "-o", tmp_path / "p.json"]
    if option == "-o":
        args[-1] = tmp_path / value
    else:
        args += [option, value]
    assert_refused(run(*args), 2, expected)


def test_the_objectives_are_the_papers():
    assert {o.value for o in Objective} == {"mse", "pacc"}


# -- grids widened beyond their edges ------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Bounded:
    """x a float at most `x_max`; y an int at least 0; z a bool (no edge)."""

    x: float = 0.5
    y: int = 5
    z: bool = False
    x_max: float = 10.0

    def __post_init__(self):
        check_range("x", self.x, 0.0, self.x_max)
        check_int("y", self.y, 0)


def bowl(x_best: float, y_best: int):
    return lambda s: (s.x - x_best) ** 2 + (s.y - y_best) ** 2 + (0.01 if s.z else 0.0)  # z: False is better


SPACE = (Tunable("x", 0.0, 1.0, 0.25), Tunable("y", 5, 10, 1), Candidates("z", (False, True)))


def test_a_grid_is_widened_by_its_own_step_until_the_optimum_lies_inside():
    done = descend(Bounded(), SPACE, bowl(1.6, 2), minimise=True, max_rounds=10)
    assert (done.best.x, done.best.y, done.best.z) == (1.5, 2, False) and done.objective == pytest.approx(0.01)
    x, y = done.edges  # z, a bool, has no edge
    assert (x.field, x.side, x.edge, x.reached, x.steps, x.step, x.best, x.status) == \
        ("x", "high", 1.0, 1.75, 3, 0.25, 1.5, EdgeStatus.INSIDE)  # 1.25, 1.5 better, 1.75 worse
    assert (y.field, y.side, y.edge, y.reached, y.steps, y.step, y.best, y.status) == \
        ("y", "low", 5, 1, 4, -1, 2, EdgeStatus.INSIDE)
    assert isinstance(y.best, int) and "widened beyond its high edge 1 to 1.75 (3 step(s) of 0.25); best 1.5, inside" \
        in x.describe()
    without = descend(Bounded(), SPACE, bowl(1.6, 2), minimise=True, max_rounds=10, widen_steps=0)
    assert (without.best.x, without.best.y) == (1.0, 5) and without.objective > done.objective
    assert [(e.field, e.steps, e.status) for e in without.edges] == [("x", 0, EdgeStatus.EDGE), ("y", 0, EdgeStatus.EDGE)]
    assert "not widened (--widen-steps 0)" in without.edges[0].describe()


def test_widening_stops_at_a_value_the_settings_refuse():
    done = descend(Bounded(x_max=1.3), SPACE, bowl(3.0, 7), minimise=True, max_rounds=10)
    assert done.best.x == 1.25 and done.best.y == 7
    (x,) = done.edges  # y's optimum lies inside its grid
    assert (x.reached, x.steps, x.status) == (1.25, 1, EdgeStatus.BOUND)
    assert x.refused.startswith("1.5 refused: x: must be") and "validity bound" in x.describe()
    at_zero = descend(Bounded(), SPACE, bowl(-2.0, 7), minimise=True, max_rounds=10)
    (x,) = at_zero.edges  # x >= 0: refused at the grid's own low edge, nothing added
    assert (at_zero.best.x, x.side, x.steps, x.status) == (0.0, "low", 0, EdgeStatus.BOUND) and "-0.25 refused" in x.refused


def test_widening_is_bounded_by_widen_steps_and_ticks_every_added_value():
    ticks, reports = [], []
    done = descend(Bounded(), SPACE, bowl(100.0, 7), minimise=True, max_rounds=10, widen_steps=4,
                   on_candidate=lambda: ticks.append(1), on_round=reports.append)
    (x,) = done.edges
    assert (done.best.x, x.reached, x.steps, x.status) == (2.0, 2.0, 4, EdgeStatus.EDGE)
    assert "still on the edge of the widened grid" in x.describe()
    assert reports[0].widened == {"x": (1.0, 2.0)} and all(not r.widened for r in reports[1:])
    # round 1: the registered grids and the 4 values added; round 2 (nothing changes): the widened grids
    assert len(reports) == 2 and len(ticks) == 2 * (5 + 6 + 2 + 4)
    assert coordinate_descent(Bounded(), SPACE, bowl(100.0, 7), minimise=True, max_rounds=10, widen_steps=4)[0] == done.best
    with pytest.raises(InvalidParameterError, match="widen_steps"):
        descend(Bounded(), SPACE, bowl(1.0, 7), minimise=True, max_rounds=3, widen_steps=-1)


# -- the command: widened grids, the verdict and --require-held-gain -----------------------------


@dataclasses.dataclass(frozen=True)
class LevelParams:
    """One certainty everywhere, at most `max_level`; `flag` changes nothing."""

    level: float = 0.0
    max_level: float = 1.0
    flag: bool = False

    def __post_init__(self):
        check_range("max_level", self.max_level, 0.0, 1.0)
        check_range("level", self.level, 0.0, self.max_level)


def detect_level(disparity, *, params: LevelParams, image=None) -> freepath.DetectionResult:
    certainty = np.full(disparity.shape, params.level, dtype=np.float32)
    return freepath.DetectionResult(method="tune_level", certainty=certainty, free=certainty >= 0.5,
                                    roi=np.ones(disparity.shape, dtype=bool))


#: The MSE of a constant certainty c is least at c = the share of free pixels (about 0.15), well beyond this grid's 0.04.
LEVEL = freepath.Method("tune_level", detect_level, LevelParams, "one certainty everywhere", "a test",
                        search_space={"level": freepath.value_grid(0.0, 0.04, 0.02), "flag": (False, True)})


@pytest.fixture(scope="module")
def level_walk(walk):
    """`walk` with `tune_level` registered, and a second annotation root whose held-apart frames are labelled
    all not free (so a level tuned on the training frames is worse there: its gain does not hold)."""
    from workbench.store.annotations import AnnotationStore

    shifted = walk / "shifted"
    labels = write_session(walk / "walk2.mcap", shifted, n_frames=N_FRAMES)
    _, held = split_frames(range(N_FRAMES), holdout=0.3, seed=0)
    store = AnnotationStore.for_session(shifted, walk / "walk2.mcap")
    for index in held:
        store.write(index, np.zeros_like(labels[index]), status="imported",
                    capture_time_ns=store.get(index).capture_time_ns, force=True)
    train, _ = split_frames(range(N_FRAMES), holdout=0.3, seed=0)
    (walk / "start.json").write_text(json.dumps({"version": 1, "methods": {"tune_level": {"level": 0.0}}}))
    (walk / "capped.json").write_text(json.dumps({"version": 1, "methods": {"tune_level": {"max_level": 0.08}}}))
    freepath.register(LEVEL)
    try:
        yield walk, [labels[i] for i in train]
    finally:
        freepath.unregister(LEVEL.name)


def run_level(folder: Path, name: str, *args: object, session: str = "walk.mcap", annotations: str = "ann"):
    return run(folder / session, "--annotations", folder / annotations, "--methods", "tune_level",
               "--report", folder / f"{name}.report.json", "-o", folder / f"{name}.json", *args, *COMMON)


def best_level(labels: list[np.ndarray], grid: list[float]) -> float:
    """The grid value of least mean MSE over the frames, by numpy."""
    mse = [np.mean([np.mean((level - lab[lab != 255].astype(float)) ** 2) for lab in labels]) for level in grid]
    return grid[int(np.argmin(mse))]


def test_tune_widens_a_grid_whose_optimum_lies_beyond_its_edge_and_says_so(level_walk):
    folder, train_labels = level_walk
    result = run_level(folder, "wide", "--widen-steps", 20, "--require-held-gain")
    assert result.exit_code == 0, result.output
    expected = best_level(train_labels, list(freepath.value_grid(0.0, 1.0, 0.02)))
    assert expected > 0.08  # beyond the registered grid (0 to 0.04) by more than two steps
    written = json.loads((folder / "wide.json").read_text())["methods"]["tune_level"]
    assert written["level"] == pytest.approx(expected) and written["flag"] is False
    record = json.loads((folder / "wide.report.json").read_text())["methods"]["tune_level"]
    (edge,) = record["grid_edges"]  # the bool has no edge
    assert edge["field"] == "level" and edge["side"] == "high" and edge["edge"] == 0.04 and edge["status"] == "inside"
    assert edge["reached"] == pytest.approx(expected + 0.02) and edge["best"] == pytest.approx(expected)
    assert f"grid edge, tune_level level: widened beyond its high edge 0.04 to {edge['reached']:.4g}" in result.output
    assert "inside the widened grid" in result.output and "beyond 0.04 to" in result.output  # the round's line
    # the level's gain carries over to the held-apart frames of the same world: written as tuned
    assert record["verdict"] == "holds" and record["written"] == "tuned" and "holds" in result.output
    assert record["held_apart"]["tuned"]["objective"] < record["held_apart"]["start"]["objective"]
    assert "kept" not in result.output and "wrote" in result.output and "tuned on 4 frame(s)" in result.output


def test_widening_is_bounded_by_the_settings_and_by_widen_steps(level_walk):
    folder, _ = level_walk
    capped = run_level(folder, "capped_out", "--params", folder / "capped.json")
    assert capped.exit_code == 0, capped.output
    written = json.loads((folder / "capped_out.json").read_text())["methods"]["tune_level"]
    assert written == {"max_level": 0.08, "level": 0.08, "flag": False}
    (edge,) = json.loads((folder / "capped_out.report.json").read_text())["methods"]["tune_level"]["grid_edges"]
    assert (edge["reached"], edge["steps"], edge["status"]) == (0.08, 2, "bound")
    assert edge["refused"].startswith("0.1 refused: level: must be")
    assert "on a validity bound (0.1 refused" in " ".join(capped.output.split())
    short = run_level(folder, "short", "--widen-steps", 1)
    assert short.exit_code == 0, short.output
    (edge,) = json.loads((folder / "short.report.json").read_text())["methods"]["tune_level"]["grid_edges"]
    assert (edge["reached"], edge["steps"], edge["status"]) == (0.06, 1, "edge")
    assert "still on the edge of the widened grid (--widen-steps reached)" in short.output
    off = run_level(folder, "off", "--widen-steps", 0)
    assert off.exit_code == 0 and "level: best 0.04 on its grid's high edge, not widened" in off.output, off.output


def test_a_gain_that_does_not_hold_on_held_apart_frames_keeps_the_start_with_require_held_gain(level_walk):
    folder, _ = level_walk
    args = ("--params", folder / "start.json")
    plain = run_level(folder, "plain", *args, session="walk2.mcap", annotations="shifted")
    assert plain.exit_code == 0, plain.output
    record = json.loads((folder / "plain.report.json").read_text())["methods"]["tune_level"]
    assert record["verdict"] == "does not hold (worse on held apart)" and record["written"] == "tuned"
    assert record["train"]["tuned"]["objective"] < record["train"]["start"]["objective"]
    assert record["held_apart"]["start"]["objective"] == 0.0 < record["held_apart"]["tuned"]["objective"]
    assert json.loads((folder / "plain.json").read_text())["methods"]["tune_level"]["level"] > 0.04
    assert "does not hold (worse on held apart)" in " ".join(plain.output.split())
    kept = run_level(folder, "kept", *args, "--require-held-gain", session="walk2.mcap", annotations="shifted")
    assert kept.exit_code == 0, kept.output
    assert json.loads((folder / "kept.json").read_text()) == {"version": 1, "methods": {"tune_level": {"level": 0.0}}}
    assert json.loads((folder / "kept.report.json").read_text())["methods"]["tune_level"]["written"] == "starting"
    words = " ".join(kept.output.split())
    assert "--require-held-gain: tune_level kept its starting settings" in words and "no method tuned" in words
    # the file written is a parameter file as before: compare reads it
    compare = runner.invoke(cli.app, ["compare", str(folder / "walk2.mcap"), "--annotations", str(folder / "shifted"),
                                      "--methods", "tune_level", "--params", str(folder / "kept.json"),
                                      "-o", str(folder / "kept.rrd"), *map(str, COMMON)])
    assert compare.exit_code == 0, compare.output


def test_the_verdict_needs_a_gain_on_both_sets_of_frames(near):
    real = NearParams(5.0)
    same = tune_method("tune_near", real, near, near, objective=Objective.PACC, max_rounds=3)
    assert same.after == real and not same.holds and same.verdict == "does not hold (nothing changed)"
    gained = tune_method("tune_near", NearParams(10.0), near, near, objective=Objective.PACC, max_rounds=3)
    assert gained.holds and gained.verdict == "holds" and gained.held_tuned.iou > gained.held_start.iou
    easy_only = tune_method("tune_near", NearParams(10.0), near, near[:1], objective=Objective.PACC, max_rounds=3)
    assert not easy_only.holds and easy_only.verdict == "does not hold (no gain on held apart)"  # perfect either way


@pytest.mark.parametrize(("option", "value", "code", "expected"), [
    ("--widen-steps", "-1", 2, "--widen-steps"), ("--report", "r.txt", 2, ".json"), ("--report", "p.json", 2, "other than"),
])
def test_bad_widening_and_report_options_say_what_is_expected(walk, tmp_path, option, value, code, expected):
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "-o", tmp_path / "p.json",
                 option, tmp_path / value if option == "--report" else value)
    assert_refused(result, code, expected)
    assert not (tmp_path / "p.json").exists()


def test_an_existing_report_is_kept_without_overwrite(walk, tmp_path):
    (tmp_path / "r.json").write_text("mine")
    result = run(walk / "walk.mcap", "--annotations", walk / "ann", "--methods", "ransac", "-o", tmp_path / "p.json",
                 "--report", tmp_path / "r.json")
    assert_refused(result, 4, "exists", "--overwrite")
    assert (tmp_path / "r.json").read_text() == "mine" and not (tmp_path / "p.json").exists()


# -- a field's grid scored at once (evaluate_many: the trials of a cluster) ---------------------


def descents(start, space, evaluate, **options):
    """descend one value at a time and with evaluate_many: each Descent, its round reports and ticks, and
    the batches evaluate_many was given."""
    outcomes, batches = [], []

    def evaluate_many(settings):
        batches.append(list(settings))
        return [evaluate(s) for s in settings]

    for many in (None, evaluate_many):
        reports, ticks = [], []
        done = descend(start, space, evaluate, on_round=reports.append, on_candidate=lambda: ticks.append(1),
                       evaluate_many=many, **options)
        outcomes.append((done, reports, len(ticks)))
    return outcomes, batches


@pytest.mark.parametrize(("start", "target", "widen_steps"), [
    (Bounded(), (1.6, 2), 10), (Bounded(), (1.6, 2), 0), (Bounded(x_max=1.3), (3.0, 7), 10), (Bounded(), (-2.0, 7), 10),
    (Bounded(x=0.75, y=8), (0.3, 6), 10),
])
def test_a_grid_scored_at_once_gives_the_same_descent_rounds_and_evaluations(start, target, widen_steps):
    (one, many), batches = descents(start, SPACE, bowl(*target), minimise=True, max_rounds=10, widen_steps=widen_steps)
    assert many == one  # best, objective, rounds, evaluations, edges; every round's report; the ticks
    # a batch is one field's grid, less the current value and the values the settings refuse
    for batch in batches:  # the candidates of one field: they differ in that field alone, each value once
        varying = [f for f in ("x", "y", "z") if len({getattr(s, f) for s in batch}) > 1]
        assert len(varying) <= 1 and len({getattr(s, f) for s in batch for f in varying}) == len(batch) * bool(varying)
    assert len(batches[0]) == len(SPACE[0].grid(float)) - 1  # x's whole grid but the current value, at once


def test_a_grid_scored_at_once_keeps_ties_and_nan_as_the_one_at_a_time_descent():
    @dataclasses.dataclass(frozen=True)
    class Settings:
        x: float = 0.5

    space = (Tunable("x", 0.0, 1.0, 0.25),)
    for evaluate in (lambda s: 1.0, lambda s: 1.0 if s.x == 0.5 else math.nan, lambda s: -abs(s.x - 0.25)):
        for minimise in (True, False):
            (one, many), _ = descents(Settings(), space, evaluate, minimise=minimise, max_rounds=5)
            assert many[0] == one[0] and many[1:] == one[1:]


def test_tuning_frames_held_in_a_frame_set_scores_as_the_frames_do(near):
    from workbench.commands.tune import FrameSet, assess

    frames = FrameSet.in_memory(near)
    settings = [NearParams(2.5), NearParams(5.0), NearParams(10.0)]
    assert frames.objectives("tune_near", settings, Objective.PACC) == \
        [score("tune_near", s, near, Objective.PACC) for s in settings]
    assert frames.subset([1]).objectives("tune_near", settings, Objective.MSE) == \
        [score("tune_near", s, near[1:], Objective.MSE) for s in settings]
    assert frames.assessments("tune_near", settings, Objective.PACC) == \
        [assess("tune_near", s, near, Objective.PACC) for s in settings]
    assert len(frames) == 2 and frames.subset([1]).indices == (1,) and frames.subset([7]).scores([]) == []

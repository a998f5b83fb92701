"""``workbench tune``: coordinate descent improves held-apart frames; the split; the search space; bad input."""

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
from workbench.commands.tune import (
    Objective, TooFewFramesError, TuningFrame, Tunable, coordinate_descent, objective_value, score, split_frames,
    tune_method, tunable_methods,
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

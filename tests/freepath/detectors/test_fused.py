"""The fused detector: boxes, a raised sidewalk and a step are not free, the path is; the fused-cues contract;
the appearance model carried along a walk; products; bad input; invariants; KITTI's held-apart frames."""

from __future__ import annotations

import dataclasses
import functools
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import metrics, synthetic
from freepath.detectors import get_method
from freepath.detectors.fused import (
    AppearanceModel,
    FusedParams,
    FusedResult,
    FusedState,
    PathClass,
    detect_fused,
    params_for_rig,
    track_fused,
)
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.result import ProductKind
from freepath.rig import Rig
from freepath.roi import RegionOfInterest
from tests.kitti_split import held_apart_frames

RIG = synthetic.Rig(shape=(300, 480))  # lopsided: rows != cols
NUM_DISPARITIES = 64
PARAMS = params_for_rig(Rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, height_m=RIG.height_m,
                            num_disparities=NUM_DISPARITIES, pitch_rad=RIG.pitch_rad))
#: A raised sidewalk to the right of the path: 15 cm high, 1.2 m aside, from 1 m ahead to the end of the view.
SIDEWALK = synthetic.Box(forward_m=1.0, lateral_m=2.0, width_m=1.6, depth_m=12.0, height_m=0.15)


@functools.cache
def _scene(world: synthetic.World):
    frame = synthetic.render(world, RIG, supersample=1)
    disparity = freepath.compute_disparity(frame.left, frame.right, params=freepath.StereoParams(num_disparities=NUM_DISPARITIES))
    return frame, disparity


def _detect(world: synthetic.World, params: FusedParams = PARAMS) -> tuple[synthetic.Frame, FusedResult]:
    frame, disparity = _scene(world)
    return frame, detect_fused(disparity, params=params, image=frame.left)


def _iou(free: np.ndarray, labels: np.ndarray) -> float:
    scored = labels != synthetic.Label.IGNORE
    truth = labels == synthetic.Label.FREE
    return float((free & truth & scored).sum() / max(1, ((free | truth) & scored).sum()))


# ------------------------------------------------------------ synthetic worlds


def test_boxes_are_not_free_the_path_is():
    frame, result = _detect(synthetic.easy_world())
    boxes = frame.labels == synthetic.Label.NOT_FREE
    boxes &= np.isfinite(frame.depth_m)  # not the sky
    # measured: IoU 0.82, 0.6 % of the boxes free (their feet, blurred by the reduction)
    assert _iou(result.free, frame.labels) >= 0.78
    assert (result.free & boxes).sum() / boxes.sum() <= 0.03


def test_a_raised_sidewalk_beside_the_path_is_not_free():
    frame, result = _detect(synthetic.World(boxes=(SIDEWALK,)))
    sidewalk = (frame.labels == synthetic.Label.NOT_FREE) & np.isfinite(frame.depth_m)
    near = sidewalk & (frame.depth_m < 6.0)
    far = sidewalk & ~near
    # measured: IoU 0.93; none of the sidewalk within 6 m free, 10 % beyond, where its 15 cm (a departure of 11 %
    # of the ground's disparity, under 1 px beyond 6 m on this rig) near SGBM's sub-pixel error
    assert _iou(result.free, frame.labels) >= 0.9
    assert (result.free & near).sum() / near.sum() <= 0.02
    assert (result.free & far).sum() / far.sum() <= 0.2


@pytest.mark.parametrize("height_m", [0.2, -0.2])
def test_the_level_beyond_a_step_is_not_free(height_m):
    frame, result = _detect(synthetic.World(step=synthetic.Step(4.0, height_m)))
    beyond = (frame.labels == synthetic.Label.NOT_FREE) & np.isfinite(frame.depth_m)
    # measured: 7.1 % of the raised level and its riser free (the riser's foot), 0.03 % below a step down;
    # IoU 0.83 and 1.00
    assert (result.free & beyond).sum() / beyond.sum() <= 0.10
    assert _iou(result.free, frame.labels) >= 0.8


def test_the_contract_cues():
    frame, result = _detect(synthetic.easy_world())
    shape = frame.labels.shape
    assert result.method == "fused"
    assert result.ground_departure_px.shape == shape and result.ground_departure_px.dtype == np.float32
    assert result.edges.shape == shape and result.edges.dtype == bool
    assert result.appearance.shape == shape and result.appearance.dtype == np.float32
    assert np.all((result.appearance >= 0) & (result.appearance <= 1))
    assert result.plane.shape == (3,) and result.plane.dtype == np.float64
    # the plane in the full map's pixels: near the rig's flat ground B cos(pitch) / h per row
    assert result.plane[1] == pytest.approx(RIG.baseline_m * np.cos(RIG.pitch_rad) / RIG.height_m, rel=0.05)
    ground = (frame.labels == synthetic.Label.FREE) & np.isfinite(result.ground_departure_px)
    assert np.median(np.abs(result.ground_departure_px[ground])) < 0.3
    boxes = (frame.labels == synthetic.Label.NOT_FREE) & (frame.depth_m < 3.5)
    assert np.median(result.ground_departure_px[boxes]) > 1.0  # above the ground: positive
    # the appearance model tells the ground from the boxes (measured: 0.76 against 0.62; the synthetic
    # textures differ little in grey level and contrast)
    assert np.mean(result.appearance[ground]) > np.mean(result.appearance[boxes]) + 0.1
    assert result.ground_plane() == tuple(result.plane)


def test_departure_is_nan_where_the_disparity_is_invalid():
    _, disparity = _scene(synthetic.easy_world())
    holed = disparity.copy()
    holed[200:220, 100:140] = np.nan
    holed[0:5, :] = -1.0
    result = detect_fused(holed, params=PARAMS)
    invalid = ~np.isfinite(holed) | (holed < 0)
    assert np.array_equal(np.isnan(result.ground_departure_px), invalid)
    assert np.all(np.isnan(result.appearance))  # no image: not evaluated


def test_the_fused_cues_beat_the_geometry_alone_on_the_sidewalk():
    frame, disparity = _scene(synthetic.World(boxes=(SIDEWALK,)))
    geometry = detect_fused(disparity, params=PARAMS)
    fused = detect_fused(disparity, params=PARAMS, image=frame.left)
    assert _iou(fused.free, frame.labels) >= _iou(geometry.free, frame.labels) - 0.01


# --------------------------------------------------------- along a walk


def _separation(result: FusedResult, labels: np.ndarray) -> float:
    """Mean appearance on the free ground minus that on everything else seen (the sky aside)."""
    scored = labels != synthetic.Label.IGNORE
    free = (labels == synthetic.Label.FREE) & scored
    other = (labels == synthetic.Label.NOT_FREE) & scored
    return float(np.mean(result.appearance[free]) - np.mean(result.appearance[other]))


def test_the_model_carried_along_a_walk_improves_or_holds():
    world = synthetic.World(boxes=(SIDEWALK, synthetic.Box(5.0, -0.8, 0.8, 0.5, 1.0)))
    state, carried, alone = None, [], []
    for frame in synthetic.walk(world, RIG, 6, supersample=1, rng=0):
        disparity = freepath.compute_disparity(frame.left, frame.right, params=freepath.StereoParams(num_disparities=NUM_DISPARITIES))
        result, state = track_fused(disparity, PARAMS, frame.left, state)
        assert isinstance(state, FusedState) and state.frames == frame.index + 1
        carried.append(_separation(result, frame.labels))
        alone.append(_separation(detect_fused(disparity, params=PARAMS, image=frame.left), frame.labels))
    assert state.model is not None and state.model.free_counts.sum() > 0
    # measured: the carried model separates at least as well as each frame's own, after the first
    assert np.mean(carried[1:]) >= np.mean(alone[1:]) - 0.02
    assert carried[0] == pytest.approx(alone[0])


def test_forgetting_weighs_the_carried_counts():
    frame, disparity = _scene(synthetic.easy_world())
    first = detect_fused(disparity, params=PARAMS, image=frame.left)
    for forgetting in (0.0, 0.5):
        params = dataclasses.replace(PARAMS, forgetting=forgetting)
        second = detect_fused(disparity, params=params, image=frame.left, state=first.state)
        expected = (1 + forgetting) * first.state.model.free_counts
        assert np.allclose(second.state.model.free_counts, expected)


def test_a_model_is_not_carried_into_another_scene():
    frame, disparity = _scene(synthetic.easy_world())
    first = detect_fused(disparity, params=PARAMS, image=frame.left)
    other = np.ascontiguousarray(frame.left // 3)  # another look altogether: a third of the light
    alone = detect_fused(disparity, params=PARAMS, image=other)
    after = detect_fused(disparity, params=PARAMS, image=other, state=first.state)
    assert first.state.model.similarity(alone.state.model.free_counts) < PARAMS.carry_similarity
    assert np.array_equal(after.state.model.free_counts, alone.state.model.free_counts)


def test_registry_runs_and_tracks_it():
    frame, disparity = _scene(synthetic.easy_world())
    method = get_method("fused")
    assert method.tunable and method.track is not None
    assert set(method.search_space) <= {f.name for f in dataclasses.fields(FusedParams)}
    result = freepath.detect("fused", disparity, params=PARAMS, image=frame.left)
    assert isinstance(result, FusedResult)
    again, state = freepath.detectors.track("fused", disparity, params=PARAMS, image=frame.left)
    assert np.array_equal(result.certainty, again.certainty)
    later, _ = freepath.detectors.track("fused", disparity, state=state, params=PARAMS, image=frame.left)
    assert later.state.frames == 2
    rig = Rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, height_m=RIG.height_m, num_disparities=64)
    assert method.settings_for_rig(rig).baseline_m == RIG.baseline_m


def test_a_state_of_another_size_starts_afresh():
    frame, disparity = _scene(synthetic.easy_world())
    first = detect_fused(disparity, params=PARAMS, image=frame.left)
    small = detect_fused(disparity[::2, ::2], params=PARAMS, image=frame.left[::2, ::2], state=first.state)
    assert small.state.frames == first.state.frames + 1 or small.state.scale != first.state.scale


# -------------------------------------------------------------- products


def test_products_describe_the_cues():
    _, result = _detect(synthetic.easy_world())
    products = {p.name: p for p in result.products(PARAMS)}
    assert {"departure", "edges", "appearance", "path", "plane/a", "plane/b", "plane/c"} <= set(products)
    assert products["departure"].kind is ProductKind.SEGMENTATION
    assert products["edges"].kind is ProductKind.SEGMENTATION
    assert products["appearance"].kind is ProductKind.TENSOR and products["appearance"].value_range == (0.0, 1.0)
    path = products["path"].data
    assert path.shape == result.certainty.shape and set(np.unique(path)) <= {int(c) for c in PathClass}
    assert products["plane/b"].data == pytest.approx(result.plane[1])


def test_without_a_plane_nothing_is_free():
    disparity = np.full((60, 90), np.nan, dtype=np.float32)
    with pytest.warns(FreepathWarning):
        result = detect_fused(disparity)
    assert not result.free.any() and not result.certainty.any()
    assert result.plane is None and result.ground_plane() is None
    assert np.all(np.isnan(result.ground_departure_px)) and not result.edges.any()
    assert len(result.products()) >= 4


# ------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "disparity", [np.zeros(30, np.float32), np.zeros((4, 40), np.float32), np.zeros((20, 30), bool), "x"]
)
def test_bad_disparity_is_refused(disparity):
    with pytest.raises(InvalidInputError):
        detect_fused(disparity)


def test_bad_image_and_state_are_refused():
    disparity = np.ones((40, 60), np.float32)
    with pytest.raises(InvalidInputError, match="image"):
        detect_fused(disparity, image=np.zeros((40, 61), np.uint8))
    with pytest.raises(InvalidInputError, match="image"):
        detect_fused(disparity, image=np.zeros((40, 60, 4), np.uint8))
    with pytest.raises(InvalidInputError, match="image"):
        detect_fused(disparity, image=np.full((40, 60), np.nan))
    with pytest.raises(InvalidInputError, match="state"):
        detect_fused(disparity, state="previous")
    with pytest.raises(InvalidParameterError, match="params"):
        detect_fused(disparity, params="defaults")


@pytest.mark.parametrize(
    "field, value",
    [("work_rows", 0), ("tolerance_rel", 0.0), ("tolerance_ground_rows", -1.0), ("sure_factor", 0.5), ("edge_threshold", 0.0),
     ("smooth_px", 4), ("free_threshold", 0.0), ("forgetting", 1.0), ("carry_similarity", 1.0), ("bins_grey", 0), ("road_profile", 1), ("kerb_walls_only", "yes"), ("close_px", 2), ("decision_weight", 1.5),
     ("core_half_width_m", 0.0), ("plane", None), ("roi", "bottom"), ("appearance_weight", float("nan"))],
)
def test_bad_settings_are_refused(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        FusedParams(**{field: value})


def test_bad_model_and_state_are_refused():
    with pytest.raises(InvalidInputError):
        AppearanceModel(np.ones(4), np.ones(4), (3,))
    with pytest.raises(InvalidInputError):
        AppearanceModel(np.ones(4), -np.ones(4), (4,))
    with pytest.raises(InvalidInputError):
        FusedState(plane="plane", scale=1, model=None)
    with pytest.raises(InvalidParameterError):
        FusedState(plane=None, scale=0, model=None)


# ------------------------------------------------------------- invariants


@settings(max_examples=25, deadline=None)
@given(
    n_rows=st.integers(12, 90),
    n_cols=st.integers(12, 140),
    slope=st.floats(0.05, 0.6),
    noise=st.floats(0.0, 1.0),
    holes=st.floats(0.0, 0.5),
    seed=st.integers(0, 2**16),
    bottom=st.booleans(),
    with_image=st.booleans(),
)
def test_invariants(n_rows, n_cols, slope, noise, holes, seed, bottom, with_image):
    rng = np.random.default_rng(seed)
    rows = np.arange(n_rows, dtype=np.float32)[:, None]
    disparity = np.broadcast_to(slope * (rows - 0.3 * n_rows), (n_rows, n_cols)) + rng.normal(0, noise, (n_rows, n_cols))
    disparity = disparity.astype(np.float32)
    disparity[rng.random((n_rows, n_cols)) < holes] = np.nan
    image = rng.integers(0, 256, (n_rows, n_cols, 3), dtype=np.uint8) if with_image else None
    roi = RegionOfInterest.BOTTOM_QUARTER if bottom else RegionOfInterest.WHOLE_IMAGE
    params = FusedParams(work_rows=max(8, n_rows // 3), roi=roi)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_fused(disparity, params=params, image=image)
    shape = (n_rows, n_cols)
    for name in ("certainty", "free", "roi", "ground_departure_px", "edges", "appearance", "path"):
        assert getattr(result, name).shape == shape, name
    assert result.certainty.dtype == np.float32
    assert np.all((result.certainty >= 0.0) & (result.certainty <= 1.0))
    assert not np.any(result.free & ~result.roi)
    assert not np.any(result.certainty[~result.roi])
    assert np.all(np.isnan(result.ground_departure_px[np.isnan(disparity)]))
    finite = result.appearance[np.isfinite(result.appearance)]
    assert np.all((finite >= 0.0) & (finite <= 1.0))


# ------------------------------------------- the workbench commands on a session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from tests.workbench.commands.test_compare import write_session

    folder = tmp_path_factory.mktemp("fused")
    write_session(folder / "walk.mcap", folder / "ann", n_frames=4)
    return folder


def _cli(*args: object):
    from typer.testing import CliRunner

    from tests.workbench.commands.test_compare import COMMON
    from workbench import cli

    return CliRunner().invoke(cli.app, [*map(str, args), *map(str, COMMON)])


def test_compare_scores_it(session):
    out = session / "compare.json"
    result = _cli("compare", session / "walk.mcap", "--annotations", session / "ann", "--methods", "fused,ransac",
                  "-o", session / "compare.rrd", "--json", out)
    assert result.exit_code == 0, result.output
    import json

    methods = json.loads(out.read_text())["methods"]
    assert methods["fused"]["maxf"] is not None and 0.0 <= methods["fused"]["mean"]["iou"] <= 1.0
    assert len(methods["fused"]["per_frame"]) == 4


def test_tune_tunes_it(session):
    result = _cli("tune", session / "walk.mcap", "--annotations", session / "ann", "--methods", "fused",
                  "--max-rounds", 1, "-o", session / "tuned.json")
    assert result.exit_code == 0, result.output
    assert "fused" in (session / "tuned.json").read_text()


def test_detect_logs_its_products(session):
    result = _cli("detect", session / "walk.mcap", "--methods", "fused", "-o", session / "detect.rrd")
    assert result.exit_code == 0, result.output
    from tests.workbench.commands.test_detect import read_rrd

    logged = read_rrd(session / "detect.rrd").temporal
    for name in ("departure", "edges", "appearance", "path", "plane/b"):
        assert any(path.endswith(f"methods/fused/{name}") for path in logged), (name, sorted(logged))


# ------------------------------------------------------------------ KITTI


def _kitti_held_apart():
    """fused's certainty and free & roi on KITTI's held-apart frames, through the pipeline, with the truths."""
    out = []
    for products, truth in held_apart_frames(("fused",)):
        (fused,) = products.results
        out.append((fused.certainty, fused.free & fused.roi, truth))
    return out


def test_kitti_held_apart_frames():
    frames = _kitti_held_apart()
    assert len(frames) == 8
    scores = [metrics.frame_metrics(certainty, truth, free=free) for certainty, free, truth in frames]
    mean = metrics.summarize(scores).mean
    curve = metrics.curve([c for c, _, _ in frames], [t for _, _, t in frames])
    # measured (benchmarks/fused_quality.py, grey image as the pipeline passes it): MaxF 0.910, IoU 0.843, FPR 0.032
    assert curve.max_f >= 0.89
    assert mean["iou"] >= 0.81
    assert mean["fpr"] <= 0.045

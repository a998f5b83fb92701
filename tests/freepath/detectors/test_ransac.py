"""The ransac detector: plane fit, orientation prior, Kalman tracking, one- and two-sided tests, probabilities, edge strings, feature tracks, objects, bad input."""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import synthetic
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.result import ProductKind
from freepath.detectors.ransac import (
    EdgeFeatures,
    FeatureParams,
    FeatureTracks,
    ObstacleTest,
    PairingParams,
    Plane,
    PlaneFit,
    PlaneState,
    RansacParams,
    RansacState,
    TrackClass,
    detect_ransac,
    edge_features,
    edge_string_probability,
    fit_ground_plane,
    initial_state,
    normal_cdf,
    predict,
    update,
    update_tracks,
)
from freepath.roi import RegionOfInterest

from tests.freepath.scenes import easy_world_scene, ground_with_boxes, iou

# Lopsided (rows != cols) and small, so that axis swaps show and tests stay fast.
RIG = synthetic.Rig(shape=(240, 320), focal_px=262.5)
PARAMS = RansacParams.for_rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, height_m=RIG.height_m)


def _disparity(frame: synthetic.Frame) -> np.ndarray:
    """The frame's exact disparity with the sky invalid."""
    disparity = frame.disparity.copy()
    disparity[~np.isfinite(frame.depth_m)] = np.nan
    return disparity


def _plane_error(plane: Plane, rig: synthetic.Rig, mask: np.ndarray) -> np.ndarray:
    """|fitted - true ground disparity| over `mask`, px."""
    rows, cols = np.nonzero(mask)
    return np.abs(plane(rows, cols) - rig.ground_disparity_px(rows, cols))


@functools.lru_cache(maxsize=None)
def _walk(n_frames: int, shape: tuple[int, int], focal_px: float, bob_m: float = 0.03, sway_rad: float = 0.02) -> tuple[synthetic.Frame, ...]:
    rig = synthetic.Rig(shape=shape, focal_px=focal_px)
    motion = {"bob_amplitude_m": bob_m, "sway_rad": sway_rad}
    return tuple(synthetic.walk(synthetic.easy_world(), rig, n_frames, supersample=1, **motion))


# ------------------------------------------------------------------- the fit


def test_plane_is_recovered_under_walking_bob():
    frames = _walk(6, RIG.shape, RIG.focal_px)
    state = None
    for frame in frames:
        disparity = _disparity(frame)
        per_frame = fit_ground_plane(disparity, params=PARAMS)
        tracked = detect_ransac(disparity, params=PARAMS, state=state)
        state = tracked.state
        for plane in (per_frame.plane, tracked.plane):
            error = _plane_error(plane, frame.rig, frame.free)
            # Stated tolerance on exact disparity: 0.05 px mean, 0.15 px worst over the free ground.
            assert error.mean() <= 0.05 and error.max() <= 0.15, (frame.index, error.mean(), error.max())
        true_b = frame.rig.ground_disparity_px(1.0, 0.0) - frame.rig.ground_disparity_px(0.0, 0.0)
        assert per_frame.plane.b == pytest.approx(true_b, rel=0.02)
        assert per_frame.found and per_frame.n_inliers > 0.5 * per_frame.n_points


def test_fit_on_a_noiseless_plane_with_boxes():
    scene = ground_with_boxes(shape=(150, 400), horizon_row=40.0, boxes=((60, 100, 150, 160), (70, 250, 140, 330)))
    fit = fit_ground_plane(scene.disparity)
    # The boxes' bottom rows lie within the inlier tolerance of the ground and pull the refit a little.
    rows, cols = np.nonzero(scene.free)
    error = np.abs(fit.plane(rows, cols) - 0.327 * (rows - 40.0))
    assert error.mean() < 0.1 and error.max() < 0.3
    assert fit.residual_std_px < 0.2
    assert fit.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(fit.covariance) >= -1e-18)
    rows, cols = fit.points[:, 0].astype(int), fit.points[:, 1].astype(int)
    true_departure = fit.points[:, 2] - 0.327 * (rows - 40.0)
    assert fit.inliers[scene.free[rows, cols]].all()
    assert not fit.inliers[true_departure > 1.5].any()
    np.testing.assert_array_equal(fit.inliers, np.abs(fit.points[:, 2] - fit.plane(rows, cols)) <= 1.0)
    assert fit.n_inliers == fit.inliers.sum() and fit.n_points == len(fit.points) <= 5000


def test_the_easy_world_is_free_through_the_whole_chain():
    frame, disparity, params, region = easy_world_scene("ransac")
    one = freepath.detect("ransac", disparity, params=params, image=frame.left)
    two = freepath.detect("ransac", disparity, params=dataclasses.replace(params, obstacle_test=ObstacleTest.ABOVE_OR_BELOW))
    # IoU over the bottom quarter, measured: 0.990 one-sided (the default), 0.989 two-sided.
    assert iou(one.free, frame.free, region) >= 0.96 and iou(two.free, frame.free, region) >= 0.96
    # No pit in this world: the drops the two-sided test adds are false alarms (measured: 1.04 % of the free ground, 0.79 %).
    assert np.all(one.free >= two.free) and np.count_nonzero(one.free & ~two.free & frame.free) > 0
    box_face = (frame.labels == synthetic.Label.NOT_FREE) & (frame.depth_m < 3.2) & region
    box_face[-15:] = False  # its foot is within the threshold of the ground
    assert one.free[box_face].mean() < 0.05


def test_a_plane_in_cyclopean_coordinates_is_one_in_left_image_coordinates():
    # The paper's eq. 1 is in cyclopean coordinates u = col - u0 - d / 2, v = row - v0 (the midpoint of the left and
    # right columns); solved for d it is d = (a col + b row + c - a u0 - b v0) / (1 + a / 2), a plane in (col, row).
    a, b, c, u0, v0 = 0.05, 0.3, 8.0, 150.0, 60.0
    rows, cols = np.mgrid[0:130, 0:300].astype(np.float64)
    disparity = (a * (cols - u0) + b * (rows - v0) + c) / (1.0 + a / 2.0)
    np.testing.assert_allclose(a * (cols - u0 - disparity / 2.0) + b * (rows - v0) + c, disparity, atol=1e-12)  # eq. 1
    disparity[disparity <= 0] = np.nan
    result = detect_ransac(disparity.astype(np.float32), params=RansacParams(max_tilt_deg=20.0))
    expected = Plane(a / (1 + a / 2), b / (1 + a / 2), (c - a * u0 - b * v0) / (1 + a / 2))
    np.testing.assert_allclose(tuple(result.plane), tuple(expected), rtol=1e-4, atol=1e-3)
    valid = np.isfinite(disparity)
    assert np.nanmax(np.abs(result.departure[valid])) < 1e-3 and result.free[valid].mean() > 0.99


def test_a_wall_covering_more_pixels_is_not_taken_for_the_ground():
    wall = synthetic.Box(forward_m=3.0, lateral_m=0.0, width_m=40.0, depth_m=1.0, height_m=4.0)
    frame = synthetic.render(synthetic.World(boxes=(wall,)), RIG, supersample=1)
    disparity = _disparity(frame)
    sampled = np.zeros(RIG.shape, dtype=bool)
    sampled[RIG.shape[0] // 2 :] = True
    on_wall = (frame.labels == synthetic.Label.NOT_FREE) & np.isfinite(frame.depth_m)
    assert (on_wall & sampled).sum() > 1.2 * (frame.free & sampled).sum()  # the premise: the wall is the larger plane
    result = detect_ransac(disparity, params=PARAMS)
    assert _plane_error(result.plane, RIG, frame.free).max() < 0.05
    assert result.fit.plane.b > 0.05
    rows, cols = np.nonzero(on_wall)
    off_ground = np.abs(disparity[rows, cols] - RIG.ground_disparity_px(rows, cols)) > PARAMS.threshold_px + 0.05
    assert off_ground.mean() > 0.9 and not result.free[rows[off_ground], cols[off_ground]].any()
    assert result.free[frame.free].mean() > 0.99


def test_no_admissible_plane_on_a_wall_only_map_warns():
    rows = np.arange(90, dtype=np.float32)[:, None]
    wall = np.broadcast_to(12.0 - 0.01 * rows, (90, 130)).copy()  # disparity grows upwards: a wall facing a pitched camera
    with pytest.warns(FreepathWarning, match="admissible"):
        fit = fit_ground_plane(wall)
    assert not fit.found and math.isnan(fit.plane.a)
    with pytest.warns(FreepathWarning):
        result = detect_ransac(wall)
    assert not result.free.any() and result.state is None and np.all(result.certainty == 0)


def test_the_tilt_prior_rejects_a_side_slope():
    scene = ground_with_boxes(shape=(120, 300), boxes=(), horizon_row=20.0)
    cols = np.arange(300, dtype=np.float32)[None, :]
    tilted = scene.disparity + 0.327 * np.tan(np.radians(30.0)) * (cols - 150.0) / 1.0  # gradient 30 degrees off the rows
    with pytest.warns(FreepathWarning):
        assert not fit_ground_plane(tilted, params=RansacParams(max_tilt_deg=15.0)).found
    assert fit_ground_plane(tilted, params=RansacParams(max_tilt_deg=40.0)).found


def test_the_guess_is_scored_with_the_hypotheses():
    scene = ground_with_boxes(shape=(100, 160), boxes=(), horizon_row=10.0)
    truth = Plane(0.0, 0.327, -3.27)
    fit = fit_ground_plane(scene.disparity, params=RansacParams(iterations=1), guess=truth)
    assert fit.plane.b == pytest.approx(0.327, rel=1e-5)


def test_the_fit_is_reproducible_with_a_seed_and_varies_without():
    scene = ground_with_boxes(shape=(120, 300), horizon_row=20.0, noise_px=0.4, rng=3)
    first = detect_ransac(scene.disparity, rng=11)
    second = detect_ransac(scene.disparity, rng=np.random.default_rng(11))
    assert first.plane == second.plane
    np.testing.assert_array_equal(first.certainty, second.certainty)
    np.testing.assert_array_equal(first.fit.points, second.fit.points)
    # The default comes from params.seed, so the registry's calls are reproducible too.
    assert detect_ransac(scene.disparity).plane == detect_ransac(scene.disparity).plane
    assert detect_ransac(scene.disparity, rng=12).fit.points.tobytes() != first.fit.points.tobytes()


# ----------------------------------------------------------------- tracking


def _noisy_walk(n_frames: int, seed: int):
    """A gentle walk's exact disparities with 1 px noise and 20 % outliers."""
    rng = np.random.default_rng(seed)
    for frame in _walk(n_frames, (120, 200), 131.25, bob_m=0.01, sway_rad=0.005):
        disparity = _disparity(frame)
        disparity = disparity + rng.normal(0.0, 1.0, disparity.shape).astype(np.float32)
        outliers = rng.random(disparity.shape) < 0.2
        disparity[outliers] = rng.uniform(0.0, 15.0, outliers.sum())
        yield frame, disparity


def test_kalman_tracking_lowers_the_plane_error_on_a_noisy_walk():
    params = RansacParams.for_rig(
        focal_px=131.25,
        baseline_m=0.12,
        height_m=1.5,
        iterations=40,
        max_points=150,
        refit_points=300,
        process_a_px_per_col=2.5e-4,  # about the walk's own changes per frame
        process_b_px_per_row=5e-4,
        process_c_px=0.1,
        inlier_tolerance_px=1.0,
    )
    state, per_frame, tracked = None, [], []
    for frame, disparity in _noisy_walk(24, seed=2):
        alone = detect_ransac(disparity, params=params, rng=frame.index)
        result = detect_ransac(disparity, params=params, state=state, rng=frame.index)
        state = result.state
        if frame.index >= 4:  # once the track has settled
            per_frame.append(_plane_error(alone.plane, frame.rig, frame.free).mean())
            tracked.append(_plane_error(result.plane, frame.rig, frame.free).mean())
    assert np.mean(tracked) < 0.8 * np.mean(per_frame), (np.mean(tracked), np.mean(per_frame))


def _fit_at(plane: Plane, n_inliers: int = 400) -> PlaneFit:
    covariance = np.diag([1e-8, 1e-8, 1e-2])
    return PlaneFit(plane, covariance, 0.5, n_inliers, np.zeros((0, 3), np.float32), np.zeros(0, bool), True)


def test_predict_adds_the_process_noise():
    params = RansacParams(process_a_px_per_col=0.01, process_b_px_per_row=0.02, process_c_px=3.0)
    state = PlaneState(np.array([0.0, 0.3, -50.0]), np.eye(3) * 1e-6)
    predicted = predict(state, params)
    np.testing.assert_array_equal(predicted.mean, state.mean)
    np.testing.assert_allclose(np.diag(predicted.covariance) - 1e-6, [1e-4, 4e-4, 9.0])


def test_update_pulls_towards_the_measurement_by_the_gain():
    params = RansacParams(effective_points=400)
    state = PlaneState(np.array([0.0, 0.3, -50.0]), np.diag([1e-8, 1e-8, 1e-2]))
    updated = update(state, _fit_at(Plane(0.0, 0.3, -49.9)), params)
    # Equal covariances: the update lands half way, with half the variance.
    np.testing.assert_allclose(updated.mean, [0.0, 0.3, -49.95], atol=1e-9)
    np.testing.assert_allclose(updated.covariance, 0.5 * state.covariance, rtol=1e-9, atol=1e-15)
    assert updated.misses == 0


def test_the_gate_ignores_an_implausible_measurement_then_resets():
    params = RansacParams(effective_points=400, max_misses=2)
    state = PlaneState(np.array([0.0, 0.3, -50.0]), np.diag([1e-8, 1e-8, 1e-2]))
    far = _fit_at(Plane(0.0, 0.3, -40.0))  # 10 px off: 70 standard deviations
    ignored = update(state, far, params)
    np.testing.assert_array_equal(ignored.mean, state.mean)
    assert ignored.misses == 1
    reset = update(ignored, far, params)
    np.testing.assert_allclose(reset.mean, [0.0, 0.3, -40.0])
    assert reset.misses == 0
    not_found = PlaneFit(Plane(math.nan, math.nan, math.nan), np.full((3, 3), np.nan), math.nan, 0, np.zeros((0, 3), np.float32), np.zeros(0, bool), False)
    assert update(state, not_found, params) is state


def test_a_track_continues_on_a_frame_without_a_fit():
    scene = ground_with_boxes(shape=(120, 300), horizon_row=20.0, boxes=())
    first = detect_ransac(scene.disparity)
    with pytest.warns(FreepathWarning):
        blind = detect_ransac(np.full((120, 300), np.nan, np.float32), state=first.state)
    assert blind.state is not None and blind.plane.b == pytest.approx(first.plane.b)
    assert not blind.free.any()  # nothing valid, nothing free


def test_initial_state_needs_a_found_plane():
    with pytest.raises(InvalidInputError, match="measurement"):
        initial_state("not a fit")
    with pytest.raises(InvalidInputError, match="found"):
        initial_state(PlaneFit(Plane(0, 0, 0), np.eye(3), 0.0, 0, np.zeros((0, 3), np.float32), np.zeros(0, bool), False))


# ---------------------------------------------------------- classification


def test_obstacles_depart_by_more_than_the_threshold_and_single_pixels_do_not_count():
    scene = ground_with_boxes(shape=(150, 400), horizon_row=40.0, boxes=((60, 100, 150, 160),))
    disparity = scene.disparity.copy()
    disparity[100, 300] += 5.0  # one pixel: noise
    disparity[120:122, 250] += 5.0  # two pixels down a column: an obstacle
    disparity[130, 200:203] += 5.0  # three pixels along a row: single pixels of their columns
    result = detect_ransac(disparity)
    assert result.free[100, 300] and result.free[130, 200:203].all()
    assert not result.free[120:122, 250].any()
    box_far = scene.disparity[60:150, 100:160] - result.plane(np.arange(60, 150)[:, None], np.arange(100, 160)[None, :])
    np.testing.assert_array_equal(result.free[60:150, 100:160], box_far <= 1.7 + 1e-4)
    np.testing.assert_allclose(result.departure[100, 300], 5.0, atol=0.01)
    assert result.certainty[100, 300] > 0.99 and result.certainty[121, 250] < 0.01


def _phi(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def test_normal_cdf_is_accurate():
    z = np.linspace(-12, 12, 4801, dtype=np.float32)
    exact = np.array([_phi(float(v)) for v in z])
    assert np.max(np.abs(normal_cdf(z) - exact)) < 1.5e-4
    assert normal_cdf(np.float32([np.nan]))[0] != normal_cdf(np.float32([np.nan]))[0]  # NaN stays NaN


def _flag(departure: float, sigma: float, test: ObstacleTest, t: float = 1.7) -> float:
    """The exact probability that a pixel departing by `departure` is reported an obstacle."""
    above = 1.0 - _phi((t - departure) / sigma)  # the paper's integral from t to infinity
    if test is ObstacleTest.ABOVE:
        return above
    return above + _phi((-t - departure) / sigma)


@pytest.mark.parametrize("test", list(ObstacleTest))
def test_probabilities_follow_the_normal_model(test):
    scene = ground_with_boxes(shape=(150, 400), horizon_row=40.0, boxes=())
    disparity = scene.disparity.copy()
    disparity[100:104, 200] += np.float32([1.0, 1.5, 2.0, 2.5])  # above the plane
    disparity[120:124, 300] -= np.float32([1.0, 1.5, 2.0, 2.5])  # below it
    params = RansacParams(disparity_sigma_px=1.0, obstacle_test=test)
    result = detect_ransac(disparity, params=params)
    cov = result.state.covariance
    a, b, _ = result.plane
    for row, col in [(row, 200) for row in range(99, 105)] + [(row, 300) for row in range(119, 125)]:
        x = np.array([col, row, 1.0])
        sigma = math.sqrt(1.0 + x @ cov @ x + a * a + b * b)
        flagged = [_flag(float(result.departure[r, col]), sigma, test) for r in (row - 1, row, row + 1)]
        expected = flagged[1] - (1 - flagged[0]) * flagged[1] * (1 - flagged[2])
        assert result.p_false_alarm[row, col] == pytest.approx(expected, abs=3e-4)
        assert result.certainty[row, col] == pytest.approx(1.0 - expected, abs=3e-4)
        s = 0.10 / 1.5
        mean = result.plane(row, col) * s / (1 - s)
        assert result.p_detection[row, col] == pytest.approx(1.0 - _phi((1.7 - mean) / sigma), abs=3e-4)
    # The pit's pixels are reported only by the two-sided test.
    below = result.p_false_alarm[121:124, 300]
    assert np.all(below > 0.3) if test is ObstacleTest.ABOVE_OR_BELOW else np.all(below < 1e-3)


def test_the_roi_and_the_horizon_bound_the_classification():
    scene = ground_with_boxes(shape=(160, 240), horizon_row=50.0, boxes=())
    disparity = scene.disparity.copy()
    disparity[:50] = 3.0  # valid but above the horizon: not ground
    result = detect_ransac(disparity, params=RansacParams(roi=RegionOfInterest.BOTTOM_QUARTER))
    assert result.roi[120:].all() and not result.roi[:120].any()
    assert result.free[120:].all() and not result.free[:120].any()
    assert np.all(result.certainty[:120] == 0) and np.isnan(result.p_false_alarm[:120]).all()
    whole = detect_ransac(disparity)
    assert not whole.free[:50].any() and np.isnan(whole.p_detection[:50]).all()


def _pit_and_box() -> tuple[synthetic.Frame, np.ndarray, np.ndarray, np.ndarray]:
    """A box standing on the ground and a 30 cm pit; the frame, its disparity, and where each departs beyond t."""
    box = synthetic.Box(forward_m=3.0, lateral_m=0.8, width_m=0.5, depth_m=0.4, height_m=0.3)
    hole = synthetic.Hole(forward_m=2.6, lateral_m=-0.8, width_m=0.8, depth_m=0.8, depth_below_m=0.3)
    frame = synthetic.render(synthetic.World(boxes=(box,), hole=hole), RIG, supersample=1)
    disparity = _disparity(frame)
    departure = disparity - RIG.ground_disparity_px(*np.mgrid[0 : RIG.shape[0], 0 : RIG.shape[1]])
    margin = PARAMS.threshold_px + 0.05
    with np.errstate(invalid="ignore"):
        return frame, disparity, departure > margin, departure < -margin


def test_the_paper_s_test_is_one_sided_and_the_two_sided_one_finds_drops():
    frame, disparity, above, below = _pit_and_box()
    assert above.sum() > 500 and below.sum() > 500  # the premise: both stand out of the plane by more than t
    assert PARAMS.obstacle_test is ObstacleTest.ABOVE  # the paper's, by default
    one = detect_ransac(disparity, params=PARAMS)
    two = detect_ransac(disparity, params=dataclasses.replace(PARAMS, obstacle_test=ObstacleTest.ABOVE_OR_BELOW))
    for result in (one, two):
        assert not result.free[above].any()  # the box, nearer than the ground behind it: r > 0
        assert result.free[frame.free].all()
    assert one.free[below].all() and np.all(one.p_false_alarm[below] < 1e-3)  # the pit is farther: r < 0
    assert two.free[below].mean() < 0.01 and np.mean(two.p_false_alarm[below]) > 0.95


def test_the_one_sided_test_quarters_the_false_alarms_on_noisy_ground():
    scene = ground_with_boxes(shape=(150, 400), horizon_row=40.0, boxes=(), noise_px=0.8, rng=5)
    params = RansacParams(disparity_sigma_px=0.8)
    one = detect_ransac(scene.disparity, params=params)
    two = detect_ransac(scene.disparity, params=dataclasses.replace(params, obstacle_test=ObstacleTest.ABOVE_OR_BELOW))
    free = scene.free & np.isfinite(one.p_false_alarm)
    ratio = np.mean(one.p_false_alarm[free]) / np.mean(two.p_false_alarm[free])
    # One tail of two (the noise is symmetric about the plane) halves each pixel's P; two pixels in a row
    # must be flagged (single pixels excluded), so P_FA ~ P_i (P_{i-1} + P_{i+1}) falls to about a quarter.
    assert 0.15 < ratio < 0.35, ratio
    ground = scene.free.copy()
    ground[:50] = False  # clear of the horizon, where the fitted and the true plane disagree on g > 0
    assert np.count_nonzero(~one.free[ground]) < 0.4 * np.count_nonzero(~two.free[ground])


# ---------------------------------------------------------- edge strings


def test_the_edge_string_probability_on_hand_computed_values():
    assert edge_string_probability([0.1, 0.2, 0.5]) == pytest.approx(1.0 - 0.9 * 0.8 * 0.5)  # 0.64
    assert edge_string_probability([0.3]) == pytest.approx(0.3)
    assert edge_string_probability([0.0, 0.0]) == 0.0 and edge_string_probability([0.2, 1.0]) == 1.0
    assert edge_string_probability(np.zeros(0)) == 0.0  # an empty string detects nothing
    assert edge_string_probability([0.5, np.nan, 0.5]) == pytest.approx(0.75)  # no measurement: counts 0
    strings = np.array([[0.1, 0.5], [0.2, 0.5], [0.5, 0.0]])  # two strings down the rows
    np.testing.assert_allclose(edge_string_probability(strings, axis=0), [0.64, 0.75])
    with pytest.raises(InvalidInputError, match="p"):
        edge_string_probability([0.5, 1.5])
    with pytest.raises(InvalidInputError, match="axis"):
        edge_string_probability([0.5], axis=1)


def test_the_edge_probability_map_follows_its_pixels():
    # On a noisy plane with a side slope: the map against the product over the edge's pixels, each exact.
    rows, cols = np.mgrid[0:160, 0:300].astype(np.float64)
    truth = 0.3 * rows + 0.04 * cols - 12.0
    disparity = (truth + np.random.default_rng(4).normal(0.0, 0.3, truth.shape)).astype(np.float32)
    disparity[truth < 0] = np.nan
    params = RansacParams(disparity_sigma_px=0.5, threshold_px=1.0, obstacle_height_m=0.2)
    result = detect_ransac(disparity, params=params)
    (a, b, c), cov = result.plane, result.state.covariance
    s = 0.2 / 1.5
    rng = np.random.default_rng(8)
    checked = 0
    for row, col in zip(rng.integers(0, 160, 200), rng.integers(0, 300, 200)):
        foot = a * col + b * row + c
        if foot <= 0:
            assert np.isnan(result.p_detection_edge[row, col])
            continue
        height = foot * s / b  # rows of the obstacle's face
        p, w = [], []
        for k in range(1, math.ceil(height) + 1):
            x = np.array([col, row - k, 1.0])
            sigma = math.sqrt(0.25 + x @ cov @ x + a * a + b * b)
            p.append(1.0 - _phi((1.0 - min(b * k, foot * s)) / sigma))
            w.append(min(1.0, height - (k - 1)))
        expected = 1.0 - np.prod([(1.0 - pk) ** wk for pk, wk in zip(p, w)])
        assert result.p_detection_edge[row, col] == pytest.approx(expected, abs=1e-3), (row, col)
        # The edge is detected at least as often as any of its whole pixels.
        assert result.p_detection_edge[row, col] >= max([pk for pk, wk in zip(p, w) if wk == 1.0], default=0.0) - 1e-3
        checked += 1
    assert checked > 100


def test_the_edge_probability_leaves_out_the_pixels_above_the_first_row():
    # The horizon above the map (a camera pitched down): near the first row the obstacles' faces leave the map.
    rows, cols = np.mgrid[0:120, 0:260].astype(np.float64)
    truth = 0.3 * rows + 0.04 * cols + 5.0
    disparity = (truth + np.random.default_rng(4).normal(0.0, 0.3, truth.shape)).astype(np.float32)
    params = RansacParams(disparity_sigma_px=0.5, threshold_px=1.0, obstacle_height_m=0.2)
    result = detect_ransac(disparity, params=params)
    (a, b, c), cov = result.plane, result.state.covariance
    s = 0.2 / 1.5
    cut = 0
    for row in range(12):
        for col in (0, 77, 259):
            foot = a * col + b * row + c
            height = foot * s / b
            ks = [k for k in range(1, math.ceil(height) + 1) if row - k >= 0]  # pixels on the map only
            cut += len(ks) < math.ceil(height)
            x = np.array([col, row - height, 1.0])  # the top's sigma, as the model takes it
            sigma = math.sqrt(0.25 + x @ cov @ x + a * a + b * b)
            p = [1.0 - _phi((1.0 - min(b * k, foot * s)) / sigma) for k in ks]
            w = [min(1.0, height - (k - 1)) for k in ks]
            expected = 1.0 - np.prod([(1.0 - pk) ** wk for pk, wk in zip(p, w)])
            # Phi's approximation compounds over the face's pixels; blurring the cut rows errs by 0.1 or more.
            assert result.p_detection_edge[row, col] == pytest.approx(expected, abs=2e-3), (row, col)
    assert cut >= 6  # the premise: faces do leave the map


# -------------------------------------------------------------------- objects


def test_the_sides_of_a_box_are_paired_into_an_object():
    scene = ground_with_boxes(boxes=((250, 400, 375, 520), (280, 800, 340, 860)))
    result = detect_ransac(scene.disparity, params=RansacParams(pairing=PairingParams()))
    assert len(result.objects) == 2
    boxes = sorted(result.objects, key=lambda o: o.left_col)
    assert boxes[0].left_col == pytest.approx(400, abs=1) and boxes[0].right_col == pytest.approx(519, abs=1)
    assert boxes[1].left_col == pytest.approx(800, abs=1) and boxes[1].right_col == pytest.approx(859, abs=1)
    assert boxes[1].top_row == 280 and boxes[1].score < 1000
    assert detect_ransac(scene.disparity).objects is None


def test_pairing_reads_the_image_when_given():
    scene = ground_with_boxes(boxes=((250, 400, 375, 520),))
    image = np.full(scene.disparity.shape, 100, dtype=np.uint8)
    image[250:375, 400:520] = 200  # an object brighter than the ground
    params = RansacParams(pairing=PairingParams())
    assert len(detect_ransac(scene.disparity, params=params, image=image).objects) == 1
    # A patch between the edges as grey as the background makes k7 / |G - I_av| explode: no pair.
    assert detect_ransac(scene.disparity, params=params, image=np.full_like(image, 100)).objects == ()


# ------------------------------------------------------------ feature tracking

TRACK_SHAPE = (200, 330)  # more rows than the paper's 128: the features are found on the reduced map


def _boxes_scene(boxes, shape=TRACK_SHAPE):
    return ground_with_boxes(shape, horizon_row=40.0 * shape[0] / 200, slope_px_per_row=0.3 * 200 / shape[0], boxes=boxes)


def _run(frames_boxes, params: RansacParams | None = None, shape=TRACK_SHAPE):
    """Each frame's result, the state carried from one to the next."""
    state, results = None, []
    for boxes in frames_boxes:
        result = detect_ransac(_boxes_scene(boxes, shape).disparity, params=params, state=state)
        state = result.state
        results.append(result)
    return results


def test_the_features_are_the_obstacles_sides():
    scene = _boxes_scene(((120, 60, 200, 110), (130, 250, 190, 290)))
    result = detect_ransac(scene.disparity)
    features = result.features
    order = np.argsort(features.col)
    block = TRACK_SHAPE[0] / 128  # the reduced map's pixel, in rows and (about) columns
    np.testing.assert_array_equal(features.side[order], [-1, 1, -1, 1])
    np.testing.assert_allclose(features.col[order], [60, 109, 250, 289], atol=block)
    np.testing.assert_allclose(features.top[order], [120, 120, 130, 130], atol=block)
    # a box's lowest rows are within t = 1.7 px of the ground behind them (0.3 px per row): 6 rows are no obstacle
    np.testing.assert_allclose(features.bottom[order], [193, 193, 183, 183], atol=block)
    np.testing.assert_array_equal(features.row, 0.5 * (features.top + features.bottom))
    np.testing.assert_allclose(features.disparity[order], 0.3 * (np.array([199, 199, 189, 189]) - 40.0), atol=1e-4)
    # At most 128 rows the map's own pixels: exact.
    small = ground_with_boxes((100, 150), horizon_row=10.0, boxes=((50, 30, 90, 60),))
    exact = edge_features(~detect_ransac(small.disparity).free & np.isfinite(small.disparity), small.disparity)
    np.testing.assert_array_equal(np.sort(exact.col), [30, 59])
    np.testing.assert_array_equal(exact.top, [50, 50])
    np.testing.assert_array_equal(exact.bottom, [89 - 6, 89 - 6])  # 0.327 px per row: 6 rows within t of the ground


def test_tracks_follow_a_known_motion():
    shift = 4  # px per frame, to the right
    frames = [((120, 60 + shift * k, 200, 110 + shift * k), (130, 250 - shift * k, 190, 290 - shift * k)) for k in range(7)]
    results = _run(frames)
    truth = np.array([[60, 109, 250, 289]]) + shift * np.arange(7)[:, None] * np.array([[1, 1, -1, -1]])
    for k, result in enumerate(results):
        tracks = result.tracks
        np.testing.assert_array_equal(tracks.ids, [0, 1, 2, 3])  # every feature kept its track
        assert np.all(tracks.measurement >= 0) and np.all(tracks.misses == 0)
        # the measurement associated with each track is its own edge: same side, nearest to it
        np.testing.assert_array_equal(result.features.side[tracks.measurement], tracks.side)
        order = np.argsort(tracks.mean[:, 0])
        np.testing.assert_allclose(tracks.mean[order, 0], np.sort(truth[k]), atol=3.0)  # the random walk lags a little
        assert tracks.confirmed.all() == (k >= 1)  # confirmed at the second hit
    assert np.all(results[-1].tracks.hits == 7)


def test_a_new_feature_starts_a_track_confirmed_at_its_second_hit():
    first = (120, 60, 200, 110)
    later = (130, 250, 190, 290)
    results = _run([(first,), (first,), (first, later), (first, later)])
    np.testing.assert_array_equal(results[1].tracks.ids, [0, 1])
    started = results[2].tracks
    np.testing.assert_array_equal(started.ids, [0, 1, 2, 3])  # the next ids, in increasing order
    assert started.next_id == 4
    np.testing.assert_array_equal(started.confirmed, [True, True, False, False])
    np.testing.assert_array_equal(started.hits, [3, 3, 1, 1])
    # only confirmed tracks are reported
    assert {p.name: p for p in results[2].products()}["tracks"].labels == ("0", "1")
    assert {p.name: p for p in results[3].products()}["tracks"].labels == ("0", "1", "2", "3")


def test_a_track_ends_at_its_max_misses_th_miss_and_coasts_before():
    box, other = (120, 60, 200, 110), (130, 250, 190, 290)
    params = RansacParams(features=FeatureParams(max_misses=3))
    results = _run([(box, other), (box, other), (box,), (box,), (box,), (box,)], params=params)
    for k, misses in ((2, 1), (3, 2)):  # coasting: kept, not measured, reported as predicted
        tracks = results[k].tracks
        np.testing.assert_array_equal(tracks.ids, [0, 1, 2, 3])
        np.testing.assert_array_equal(tracks.misses, [0, 0, misses, misses])
        np.testing.assert_array_equal(tracks.measurement[2:], [-1, -1])
        classes = {p.name: p for p in results[k].products()}["tracks"].class_ids
        np.testing.assert_array_equal(classes, [TrackClass.MEASURED] * 2 + [TrackClass.COASTING] * 2)
        np.testing.assert_array_equal(tracks.mean[2:], results[1].tracks.mean[2:])  # a random walk predicts no motion
    ended = results[4].tracks
    np.testing.assert_array_equal(ended.ids, [0, 1])
    np.testing.assert_array_equal(ended.ended, [2, 3])
    assert results[5].tracks.ended.size == 0 and results[5].tracks.next_id == 4


def _features(*rows) -> EdgeFeatures:
    """Hand-made features from (side, col, row, disparity) rows."""
    table = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return EdgeFeatures(
        table[:, 0].astype(np.int8), table[:, 1], table[:, 2], table[:, 3],
        np.floor(table[:, 2]).astype(np.int64) - 5, np.floor(table[:, 2]).astype(np.int64) + 5,
    )


def test_a_far_feature_is_gated_out_and_starts_its_own_track():
    params = FeatureParams(position_sigma_frac=0.01, motion_frac=0.02, disparity_sigma_frac=0.05, disparity_motion_frac=0.05)
    n_rows = 100  # measurement sigma 1 px, motion sigma 2 px: S = 4 + 1 + 1 = 6 px^2 per position after a start
    tracks = update_tracks(None, _features((-1, 50.0, 60.0, 20.0)), n_rows=n_rows, params=params)
    sigma = math.sqrt(1.0 + 4.0 + 1.0)
    gate = math.sqrt(params.gate_chi2) * sigma  # along the columns alone
    near = update_tracks(tracks, _features((-1, 50.0 + 0.9 * gate, 60.0, 20.0)), n_rows=n_rows, params=params)
    np.testing.assert_array_equal(near.ids, [0])
    np.testing.assert_array_equal(near.measurement, [0])
    far = update_tracks(tracks, _features((-1, 50.0 + 1.1 * gate, 60.0, 20.0)), n_rows=n_rows, params=params)
    np.testing.assert_array_equal(far.ids, [1])  # the tentative track 0 missed and ended; 1 started
    np.testing.assert_array_equal(far.ended, [0])
    other_side = update_tracks(tracks, _features((1, 50.0, 60.0, 20.0)), n_rows=n_rows, params=params)
    np.testing.assert_array_equal(other_side.ids, [1])  # a right side is never a left side's measurement
    # the update: gain P / (P + r^2) = 5 / 6 of the innovation
    np.testing.assert_allclose(near.mean[0, 0], 50.0 + 5.0 / 6.0 * 0.9 * gate)
    np.testing.assert_allclose(near.variance[0, 0], 5.0 / 6.0)


def test_association_takes_the_nearest_pair_first():
    params = FeatureParams(gate_chi2=100.0)
    tracks = update_tracks(None, _features((-1, 100.0, 60.0, 20.0), (-1, 106.0, 60.0, 20.0)), n_rows=100, params=params)
    # Track 1 (at 106) is nearest of all to 103.5; track 0 takes what is left, 109, though 103.5 was nearer to it.
    paired = update_tracks(tracks, _features((-1, 103.5, 60.0, 20.0), (-1, 109.0, 60.0, 20.0)), n_rows=100, params=params)
    np.testing.assert_array_equal(paired.ids, [0, 1])
    np.testing.assert_array_equal(paired.measurement, [1, 0])


_FEATURE = st.tuples(st.sampled_from([-1, 1]), st.floats(0, 300), st.floats(0, 200), st.floats(0.5, 60))


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(st.lists(_FEATURE, max_size=6), min_size=1, max_size=8), min_hits=st.integers(1, 3),
       max_misses=st.integers(1, 3))
def test_track_ids_are_unique_and_monotone(frames, min_hits, max_misses):
    params = FeatureParams(min_hits=min_hits, max_misses=max_misses, motion_frac=0.1)
    tracks = None
    for rows in frames:
        features = _features(*rows)
        before = FeatureTracks.empty() if tracks is None else tracks
        tracks = update_tracks(tracks, features, n_rows=200, params=params)
        assert np.all(np.diff(tracks.ids) > 0)  # unique, increasing
        assert tracks.next_id >= before.next_id and (tracks.ids.size == 0 or tracks.ids[-1] < tracks.next_id)
        kept, started = tracks.ids[tracks.ids < before.next_id], tracks.ids[tracks.ids >= before.next_id]
        np.testing.assert_array_equal(started, np.arange(before.next_id, tracks.next_id))  # new ids follow on
        # every old track either goes on or ended; no id comes back
        np.testing.assert_array_equal(np.sort(np.concatenate([kept, tracks.ended])), before.ids)
        used = tracks.measurement[tracks.measurement >= 0]
        assert len(np.unique(used)) == len(used) == len(features.col)  # each feature once: a track or a new one
        np.testing.assert_array_equal(features.side[tracks.measurement[tracks.measurement >= 0]], tracks.side[tracks.measurement >= 0])


def test_the_registry_s_track_hook_carries_the_feature_tracks():
    import freepath
    from freepath.tracking import Tracker

    boxes = ((120, 60, 200, 110), (130, 250, 190, 290))
    scene = _boxes_scene(boxes)
    first, state = freepath.track("ransac", scene.disparity)
    assert isinstance(state, RansacState) and state.tracks is first.tracks
    second, state = freepath.track("ransac", scene.disparity, state=state)
    np.testing.assert_array_equal(second.tracks.ids, [0, 1, 2, 3])
    assert second.tracks.confirmed.all()
    tracker = Tracker()
    for index in range(3):
        tracker.start_frame(index)
        result = tracker.detect("ransac", "ransac", scene.disparity, params=None, image=None)
    np.testing.assert_array_equal(result.tracks.ids, [0, 1, 2, 3])
    np.testing.assert_array_equal(result.tracks.hits, 3)
    assert freepath.detect("ransac", scene.disparity).tracks.next_id == 4  # no state: every frame starts afresh


def test_the_tracks_product_is_the_confirmed_tracks_labelled_by_id():
    results = _run([((120, 60, 200, 110),)] * 2)
    product = {p.name: p for p in results[1].products()}["tracks"]
    assert product.kind is ProductKind.POINTS_2D and product.data.dtype == np.float32
    np.testing.assert_allclose(product.data, results[1].tracks.mean[:, :2])  # (x, y) = (col, row)
    assert product.labels == ("0", "1") and {c.id for c in product.legend} == {c.value for c in TrackClass}
    untracked = detect_ransac(_boxes_scene(((120, 60, 200, 110),)).disparity, params=RansacParams(features=None))
    assert untracked.features is None and untracked.tracks is None and untracked.state.tracks is None
    assert "tracks" not in {p.name for p in untracked.products()}


def test_the_features_mean_the_same_on_a_map_twice_the_size():
    boxes = ((120, 60, 200, 110), (130, 250, 190, 290))
    small = detect_ransac(_boxes_scene(boxes).disparity).features
    large = detect_ransac(_boxes_scene(tuple(tuple(2 * v for v in box) for box in boxes), shape=(400, 660)).disparity).features
    np.testing.assert_array_equal(np.sort(small.side), np.sort(large.side))
    np.testing.assert_allclose(np.sort(large.col), 2 * np.sort(small.col) + 0.5, atol=2 * 400 / 128)
    np.testing.assert_allclose(np.sort(large.disparity), np.sort(small.disparity), rtol=0.02)


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "disparity, match",
    [
        (np.zeros((0, 4), np.float32), "at least"),
        (np.zeros((1, 40), np.float32), "at least"),
        (np.zeros((3, 4, 5), np.float32), "2-D"),
        (np.array([["a", "b"], ["c", "d"]]), "dtype"),
    ],
)
def test_bad_input_names_the_argument(disparity, match):
    with pytest.raises(InvalidInputError, match=match):
        detect_ransac(disparity)
    with pytest.raises(InvalidInputError, match=match):
        fit_ground_plane(disparity)


def test_bad_companions_are_refused():
    scene = ground_with_boxes(shape=(60, 90), boxes=())
    with pytest.raises(InvalidInputError, match="image"):
        detect_ransac(scene.disparity, image=np.zeros((60, 91), np.uint8))
    with pytest.raises(InvalidInputError, match="state"):
        detect_ransac(scene.disparity, state=(0.0, 0.3, -10.0))
    with pytest.raises(InvalidParameterError, match="params"):
        detect_ransac(scene.disparity, params={"threshold_px": 2.0})
    with pytest.raises(InvalidInputError, match="guess"):
        fit_ground_plane(scene.disparity, guess=(0.0, 0.3))
    with pytest.raises(InvalidInputError, match="state.covariance"):
        PlaneState(np.zeros(3), np.full((3, 3), np.nan))


@pytest.mark.parametrize(
    "field, value",
    [
        ("threshold_px", 0.0),
        ("iterations", 0),
        ("inlier_tolerance_px", -1.0),
        ("sample_rows_frac", (0.6, 0.5)),
        ("sample_rows_frac", (0.5,)),
        ("seed", -1),
        ("min_row_gradient_px", 0.0),
        ("max_tilt_deg", 90.0),
        ("obstacle_height_m", 2.0),
        ("process_c_px", 0.0),
        ("gate_chi2", 0.0),
        ("max_misses", 0),
        ("roi", "bottom_quarter"),
        ("pairing", True),
        ("obstacle_test", "above"),
        ("features", True),
    ],
)
def test_params_are_checked(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        RansacParams(**{field: value})


@pytest.mark.parametrize(
    "field, value",
    [
        ("min_edge_rows", 0),
        ("max_features", 0),
        ("position_sigma_frac", 0.0),
        ("disparity_motion_frac", -0.1),
        ("gate_chi2", 0.0),
        ("min_hits", 0),
        ("max_misses", 0),
    ],
)
def test_feature_params_are_checked(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        FeatureParams(**{field: value})


def test_bad_feature_inputs_are_refused():
    with pytest.raises(InvalidInputError, match="obstacle"):
        edge_features(np.zeros((20, 30)), np.ones((20, 30), np.float32))
    with pytest.raises(InvalidInputError, match="obstacle"):
        edge_features(np.zeros((20, 31), bool), np.ones((20, 30), np.float32))
    with pytest.raises(InvalidInputError, match="tracks"):
        update_tracks("tracks", _features(), n_rows=10)
    with pytest.raises(InvalidInputError, match="state.tracks"):
        RansacState(np.zeros(3), np.eye(3), tracks="tracks")
    with pytest.raises(InvalidInputError, match="tracks.ids"):
        FeatureTracks([1, 0], [1, 1], np.zeros((2, 3)), np.ones((2, 3)), [1, 1], [0, 0], [0, 1], [True, True], 2, [])


def test_params_for_a_rig_scale_the_paper_obstacle():
    params = RansacParams.for_rig(focal_px=721.5, baseline_m=0.54, height_m=1.65)
    assert params.threshold_px == pytest.approx(721.5 * 0.54 * 0.10 / (5.0 * 1.65))
    assert params.camera_height_m == 1.65 and params.min_row_gradient_px == pytest.approx(0.25 * 0.54 / 1.65)


def test_all_invalid_gives_nothing_free_with_a_warning():
    with pytest.warns(FreepathWarning, match="fewer than 3"):
        result = detect_ransac(np.full((50, 70), np.nan, np.float32))
    assert not result.free.any() and not result.fit.found
    assert result.objects is None


@pytest.mark.parametrize("test", list(ObstacleTest))
def test_negative_and_infinite_disparities_are_invalid_as_nan_is(test):
    # The detector reads the map uncopied: negative and infinite values must give what NaN gives, pixel for pixel.
    scene = ground_with_boxes(shape=(130, 210), horizon_row=30.0, noise_px=0.3, rng=2)
    rng = np.random.default_rng(6)
    marked = scene.disparity.copy()
    picks = rng.random(marked.shape)
    marked[picks < 0.05] = -1.0
    marked[(picks >= 0.05) & (picks < 0.08)] = np.inf
    marked[(picks >= 0.08) & (picks < 0.1)] = -np.inf
    with_nan = np.where(picks < 0.1, np.nan, scene.disparity).astype(np.float32)
    params = RansacParams(obstacle_test=test)
    a, b = detect_ransac(marked, params=params), detect_ransac(with_nan, params=params)
    assert tuple(a.plane) == tuple(b.plane)
    for name in ("certainty", "free", "departure", "p_detection", "p_detection_edge", "p_false_alarm"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert np.isnan(a.departure[picks < 0.1]).all() and not a.free[picks < 0.1].any()
    np.testing.assert_array_equal(a.features.col, b.features.col)
    # An integer map with -1 for invalid is read the same way.
    invalid = (picks < 0.1) | ~np.isfinite(scene.disparity)
    as_int = np.where(invalid, -1, np.round(np.nan_to_num(scene.disparity) * 16)).astype(np.int16)
    as_float = np.where(invalid, np.nan, as_int).astype(np.float32)
    np.testing.assert_array_equal(detect_ransac(as_int, params=params).free, detect_ransac(as_float, params=params).free)


def test_the_least_squares_plane_is_numpy_s():
    from freepath.detectors.ransac import _least_squares

    rng = np.random.default_rng(11)
    rows, cols = rng.uniform(100, 375, 3000), rng.uniform(0, 1242, 3000)
    d = 0.33 * rows + 0.008 * cols - 66.0 + rng.normal(0.0, 0.5, rows.size)
    points = np.stack([rows, cols, d], axis=1).astype(np.float32)
    plane, covariance, sigma = _least_squares(points)
    x = np.stack([cols, rows, np.ones_like(rows)], axis=1).astype(np.float32).astype(np.float64)
    coefficients, residual, *_ = np.linalg.lstsq(x, points[:, 2].astype(np.float64), rcond=None)
    np.testing.assert_allclose(tuple(plane), coefficients, rtol=1e-9, atol=1e-9)
    assert sigma == pytest.approx(math.sqrt(residual[0] / (rows.size - 3)), rel=1e-9)
    np.testing.assert_allclose(covariance, sigma**2 * np.linalg.inv(x.T @ x), rtol=1e-6)
    assert _least_squares(np.zeros((5, 3), np.float32)) is None  # all in one point: degenerate


# ----------------------------------------------------------------- invariants


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(2, 60),
    cols=st.integers(2, 90),
    seed=st.integers(0, 2**16),
    nan_fraction=st.floats(0, 1),
    slope=st.floats(-0.5, 0.5),
    test=st.sampled_from(list(ObstacleTest)),
)
def test_result_shapes_and_ranges(rows, cols, seed, nan_fraction, slope, test):
    rng = np.random.default_rng(seed)
    grid = np.arange(rows, dtype=np.float32)[:, None]
    disparity = (slope * grid + 5.0 + rng.normal(0, 1.0, (rows, cols))).astype(np.float32)
    disparity[rng.random((rows, cols)) < nan_fraction] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_ransac(disparity, rng=seed, params=RansacParams(pairing=PairingParams(), obstacle_test=test))
    shape = (rows, cols)
    for name in ("certainty", "free", "roi", "departure", "p_detection", "p_detection_edge", "p_false_alarm"):
        assert getattr(result, name).shape == shape, name
    assert result.certainty.dtype == np.float32 and result.free.dtype == bool
    assert np.all((result.certainty >= 0) & (result.certainty <= 1))
    valid = np.isfinite(disparity)
    assert not result.free[~valid].any() and np.all(result.certainty[~valid] == 0)
    for name in ("p_detection", "p_detection_edge", "p_false_alarm"):
        p = getattr(result, name)
        finite = np.isfinite(p)
        assert np.all((p[finite] >= 0) & (p[finite] <= 1)), name
    assert np.isfinite(result.p_false_alarm[result.free]).all()
    np.testing.assert_array_equal(np.isnan(result.p_detection_edge), np.isnan(result.p_detection))  # the horizon
    assert isinstance(result.objects, tuple)
    if result.state is not None:
        assert np.all(np.linalg.eigvalsh(result.state.covariance) > -1e-12)
        assert result.state.tracks is result.tracks and len(result.tracks.ids) == len(result.features.col)


def test_probabilities_follow_the_normal_model_everywhere_on_a_tilted_plane():
    # sigma and p_detection are interpolated between exact nodes: check random pixels, a side slope and a wide covariance.
    rows, cols = np.mgrid[0:130, 0:410].astype(np.float64)
    truth = 0.3 * rows + 0.07 * cols - 15.0
    rng = np.random.default_rng(3)
    disparity = (truth + rng.normal(0.0, 0.4, truth.shape)).astype(np.float32)
    disparity[truth < 0] = np.nan
    params = RansacParams(disparity_sigma_px=1.0, max_tilt_deg=20.0)
    first = detect_ransac(disparity, params=params)
    wide = PlaneState(first.state.mean, first.state.covariance * 400.0)
    result = detect_ransac(disparity, params=params, state=wide)
    cov, (a, b, c) = result.state.covariance, result.plane
    phi = np.vectorize(_phi)
    sample_r, sample_c = rng.integers(1, 129, 300), rng.integers(0, 410, 300)
    ground = a * sample_c + b * sample_r + c
    keep = ground > 0
    sample_r, sample_c, ground = sample_r[keep], sample_c[keep], ground[keep]
    x = np.stack([sample_c, sample_r, np.ones_like(sample_r)], axis=1).astype(np.float64)
    sigma = np.sqrt(1.0 + np.einsum("ni,ij,nj->n", x, cov, x) + a * a + b * b)
    s = 0.10 / 1.5
    expected_det = 1.0 - phi((1.7 - ground * s / (1 - s)) / sigma)
    np.testing.assert_allclose(result.p_detection[sample_r, sample_c], expected_det, atol=3e-4)

    def flagged(r):
        dep = result.departure[r, sample_c].astype(np.float64)
        value = 1.0 - phi((1.7 - dep) / sigma)
        return np.where(np.isfinite(dep) & (a * sample_c + b * r + c > 0), value, 0.0)

    here, up, down = flagged(sample_r), flagged(sample_r - 1), flagged(sample_r + 1)
    expected_fa = here - (1 - up) * here * (1 - down)
    valid = np.isfinite(result.departure[sample_r, sample_c])
    np.testing.assert_allclose(result.p_false_alarm[sample_r, sample_c][valid], expected_fa[valid], atol=3e-4)


def test_the_horizon_crossing_the_rows_masks_per_pixel():
    # With a side slope the plane's horizon runs across several rows: NaN p_detection and nothing free exactly where g <= 0.
    rows, cols = np.mgrid[0:90, 0:300].astype(np.float64)
    plane = Plane(0.06, 0.3, -20.0)
    disparity = np.full(rows.shape, 1.0, dtype=np.float32)  # valid everywhere, also above the horizon
    ground = plane(rows, cols)
    disparity[ground > 0] = ground[ground > 0].astype(np.float32)
    result = detect_ransac(disparity, params=RansacParams(max_tilt_deg=20.0))
    g = result.plane(rows, cols)
    mixed = (g > 0).any(axis=1) & (g <= 0).any(axis=1)
    assert mixed.sum() > 10  # the band of mixed rows is exercised
    np.testing.assert_array_equal(np.isnan(result.p_detection), g <= 0)
    assert not result.free[g <= 0].any() and np.all(result.certainty[g <= 0] == 0)

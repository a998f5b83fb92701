"""The ransac detector: plane fit, orientation prior, Kalman tracking, probabilities, objects, bad input."""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath import synthetic
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.ransac import PairingParams, Plane, PlaneFit, PlaneState, RansacParams, detect_ransac, fit_ground_plane, initial_state, normal_cdf, predict, update
from freepath.roi import RegionOfInterest

from tests.freepath.scenes import ground_with_boxes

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


def test_probabilities_follow_the_normal_model():
    scene = ground_with_boxes(shape=(150, 400), horizon_row=40.0, boxes=())
    disparity = scene.disparity.copy()
    disparity[100:104, 200] += np.float32([1.0, 1.5, 2.0, 2.5])
    params = RansacParams(disparity_sigma_px=1.0)
    result = detect_ransac(disparity, params=params)
    cov = result.state.covariance
    a, b, _ = result.plane
    for row in range(99, 105):
        x = np.array([200.0, row, 1.0])
        sigma = math.sqrt(1.0 + x @ cov @ x + a * a + b * b)
        flagged = []
        for r in (row - 1, row, row + 1):
            dep = float(result.departure[r, 200])
            flagged.append(2.0 - _phi((1.7 - abs(dep)) / sigma) - _phi((1.7 + abs(dep)) / sigma))
        expected = flagged[1] - (1 - flagged[0]) * flagged[1] * (1 - flagged[2])
        assert result.p_false_alarm[row, 200] == pytest.approx(expected, abs=3e-4)
        assert result.certainty[row, 200] == pytest.approx(1.0 - expected, abs=3e-4)
        s = 0.10 / 1.5
        mean = result.plane(row, 200) * s / (1 - s)
        assert result.p_detection[row, 200] == pytest.approx(1.0 - _phi((1.7 - mean) / sigma), abs=3e-4)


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
    ],
)
def test_params_are_checked(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        RansacParams(**{field: value})


def test_params_for_a_rig_scale_the_paper_obstacle():
    params = RansacParams.for_rig(focal_px=721.5, baseline_m=0.54, height_m=1.65)
    assert params.threshold_px == pytest.approx(721.5 * 0.54 * 0.10 / (5.0 * 1.65))
    assert params.camera_height_m == 1.65 and params.min_row_gradient_px == pytest.approx(0.25 * 0.54 / 1.65)


def test_all_invalid_gives_nothing_free_with_a_warning():
    with pytest.warns(FreepathWarning, match="fewer than 3"):
        result = detect_ransac(np.full((50, 70), np.nan, np.float32))
    assert not result.free.any() and not result.fit.found
    assert result.objects is None


# ----------------------------------------------------------------- invariants


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(2, 60),
    cols=st.integers(2, 90),
    seed=st.integers(0, 2**16),
    nan_fraction=st.floats(0, 1),
    slope=st.floats(-0.5, 0.5),
)
def test_result_shapes_and_ranges(rows, cols, seed, nan_fraction, slope):
    rng = np.random.default_rng(seed)
    grid = np.arange(rows, dtype=np.float32)[:, None]
    disparity = (slope * grid + 5.0 + rng.normal(0, 1.0, (rows, cols))).astype(np.float32)
    disparity[rng.random((rows, cols)) < nan_fraction] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_ransac(disparity, rng=seed, params=RansacParams(pairing=PairingParams()))
    shape = (rows, cols)
    for name in ("certainty", "free", "roi", "departure", "p_detection", "p_false_alarm"):
        assert getattr(result, name).shape == shape, name
    assert result.certainty.dtype == np.float32 and result.free.dtype == bool
    assert np.all((result.certainty >= 0) & (result.certainty <= 1))
    valid = np.isfinite(disparity)
    assert not result.free[~valid].any() and np.all(result.certainty[~valid] == 0)
    for name in ("p_detection", "p_false_alarm"):
        p = getattr(result, name)
        finite = np.isfinite(p)
        assert np.all((p[finite] >= 0) & (p[finite] <= 1)), name
    assert np.isfinite(result.p_false_alarm[result.free]).all()
    assert isinstance(result.objects, tuple)
    if result.state is not None:
        assert np.all(np.linalg.eigvalsh(result.state.covariance) > -1e-12)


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
        value = 2.0 - phi((1.7 - np.abs(dep)) / sigma) - phi((1.7 + np.abs(dep)) / sigma)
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

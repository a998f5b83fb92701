"""The linear detector: line fits per column group, thresholds, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.linear import LinearParams, detect_linear
from freepath.rig import rig_params
from freepath.roi import RegionOfInterest
from freepath.units import PaperUnits

from tests.freepath.scenes import ground_with_boxes, iou


def test_line_fits_recover_the_ground_gradient():
    scene = ground_with_boxes(boxes=())
    result = detect_linear(scene.disparity)
    units = PaperUnits()
    expected = -0.327 * units.gradient_per_px(375)  # row axis up
    np.testing.assert_allclose(result.fits.gradient, expected, rtol=1e-4)
    np.testing.assert_allclose(result.fits.r2, 1.0, atol=1e-6)
    # Intercept: the bottom row's disparity in grey levels.
    np.testing.assert_allclose(result.fits.intercept, units.grey_per_px(375) * 0.327 * (374 - 173), rtol=1e-4)
    assert result.group_free.all()


def test_groups_are_six_columns_at_kitti_size():
    result = detect_linear(ground_with_boxes(boxes=()).disparity)
    assert result.fits.col_edges[1] == 6  # G = 4 paper columns x 375 / 240
    assert result.fits.col_edges[-1] == 1242 and len(result.fits.gradient) == 207


def test_ground_is_free_and_boxes_are_not():
    scene = ground_with_boxes(noise_px=0.3, rng=5)
    result = detect_linear(scene.disparity)
    score = iou(result.free, scene.free, result.roi)
    assert score >= 0.97, score  # measured 0.995: the groups straddling the box's borders
    assert not result.free[282:, 410:510].any()
    np.testing.assert_array_equal(result.certainty, result.free.astype(np.float32))


def test_thresholds_decide_as_in_algorithm_1():
    scene = ground_with_boxes(boxes=())
    assert not detect_linear(scene.disparity, params=LinearParams(gradient_threshold=-5.0)).free.any()
    rising = scene.disparity[::-1].copy()  # disparity growing upwards: a wall leaning over
    assert not detect_linear(rising, params=LinearParams(roi=RegionOfInterest.WHOLE_IMAGE)).free.any()


def test_partly_invalid_columns_average_their_valid_pixels():
    scene = ground_with_boxes(boxes=())
    holed = scene.disparity.copy()
    holed[:, ::3] = np.nan
    np.testing.assert_allclose(detect_linear(holed).fits.gradient, detect_linear(scene.disparity).fits.gradient, rtol=1e-4)


def test_all_nan_gives_zero_certainty_with_a_warning():
    with pytest.warns(FreepathWarning):
        result = detect_linear(np.full((50, 70), np.nan, np.float32))
    assert not result.free.any()


@pytest.mark.parametrize(
    "disparity, match",
    [
        (np.zeros((0, 4), np.float32), "at least"),
        (np.zeros((3, 4, 5), np.float32), "2-D"),
        (np.array([["a", "b"]]), "dtype"),
    ],
)
def test_bad_input_names_the_argument(disparity, match):
    with pytest.raises(InvalidInputError, match=match):
        detect_linear(disparity)


def test_params_are_checked():
    with pytest.raises(InvalidParameterError, match="correlation_threshold"):
        LinearParams(correlation_threshold=2.0)
    with pytest.raises(InvalidParameterError, match="group_paper_px"):
        LinearParams(group_paper_px=0)


@settings(max_examples=40, deadline=None)
@given(rows=st.integers(4, 80), cols=st.integers(4, 150), seed=st.integers(0, 2**16), nan_fraction=st.floats(0, 1))
def test_result_shapes_and_ranges(rows, cols, seed, nan_fraction):
    rng = np.random.default_rng(seed)
    disp = (rng.random((rows, cols)) * 50).astype(np.float32)
    disp[rng.random((rows, cols)) < nan_fraction] = np.nan
    params = LinearParams(units=PaperUnits(reference_rows=rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_linear(disp, params=params)
    assert result.free.shape == (rows, cols) and result.free.dtype == bool
    assert not result.free[~result.roi].any()
    finite = np.isfinite(result.fits.r2)
    assert np.all((result.fits.r2[finite] >= 0) & (result.fits.r2[finite] <= 1))


PAPER_GRID = PaperUnits(max_disparity_px=255.0)  # at 240 rows: 1 px = 1 grey level, 1 row = 1 paper row


def _columns(profile: np.ndarray, n_cols: int = 16) -> np.ndarray:
    """(240, n_cols) map whose bottom quarter holds `profile` (60 values, bottom row last) in every column."""
    disp = np.full((240, n_cols), np.nan, np.float32)
    disp[180:] = np.asarray(profile, np.float32)[:, None]
    return disp


def test_the_correlation_index_and_gradient_are_eq_2_and_3_by_hand():
    rows_up = np.arange(60)[::-1].astype(np.float64)  # paper rows, 0 at the region's bottom row
    wiggle = np.tile([1.5, -1.5, -1.5, 1.5], 15)  # no linear trend of its own
    profile = 50.0 - 0.5 * rows_up + wiggle
    slope, intercept = np.polyfit(rows_up, profile, 1)
    fitted = slope * rows_up + intercept
    index = np.sum((fitted - profile.mean()) ** 2) / np.sum((profile - profile.mean()) ** 2)  # eq. (3)
    result = detect_linear(_columns(profile), params=LinearParams(units=PAPER_GRID))
    np.testing.assert_allclose(result.fits.gradient, slope, rtol=1e-5)
    np.testing.assert_allclose(result.fits.intercept, intercept, rtol=1e-5)
    np.testing.assert_allclose(result.fits.r2, index, rtol=1e-5)
    assert 0.2 < index < 0.99 and result.group_free.all()


@pytest.mark.parametrize("gradient, free", [(-0.3, True), (-0.25, False), (-0.2, False)])
def test_a_group_is_free_only_below_the_gradient_threshold(gradient, free):
    # quarters of a grey level: the sums, and so the fitted slope, are exact
    rows_up = np.arange(60)[::-1].astype(np.float64)
    params = LinearParams(units=PAPER_GRID, gradient_threshold=-0.25)
    result = detect_linear(_columns(50.0 + gradient * rows_up), params=params)
    assert result.fits.gradient[0] == gradient
    assert result.group_free.tolist() == [free] * 4  # a_k < a_T, strictly (Algorithm 1, line 6)


def test_a_group_is_free_only_above_the_correlation_threshold():
    rows_up = np.arange(60)[::-1].astype(np.float64)
    disp = _columns(50.0 - 0.5 * rows_up + np.tile([1.0, -1.0, -1.0, 1.0], 15))
    index = float(detect_linear(disp, params=LinearParams(units=PAPER_GRID)).fits.r2[0])
    assert 0.3 < index < 0.99
    for threshold, free in ((index - 1e-4, True), (index + 1e-4, False)):
        result = detect_linear(disp, params=LinearParams(units=PAPER_GRID, correlation_threshold=threshold))
        assert result.group_free.tolist() == [free] * 4  # I(k) > I_T


@pytest.mark.parametrize("num_disparities", [64, 128, 256])
@pytest.mark.parametrize("rows", [240, 480])
def test_with_a_rig_s_units_its_ground_is_at_minus_one_grey_level_per_paper_row(num_disparities, rows):
    params = rig_params(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=num_disparities).linear
    ground = np.broadcast_to(0.08 * (np.arange(rows, dtype=np.float32)[:, None] - rows * 0.4), (rows, 400))
    result = detect_linear(ground, params=params)
    np.testing.assert_allclose(result.fits.gradient, -1.0, rtol=1e-4)
    assert result.group_free.all()
    # a column falling at a sixth of the ground's rate is not ground: a_T = -0.2 is a fifth
    assert not detect_linear(ground / 6, params=params).group_free.any()


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int16])
def test_group_average_is_each_group_s_mean_of_its_valid_pixels(dtype):
    from freepath.detectors.linear import _group_average

    rng = np.random.default_rng(5)
    disp = rng.uniform(-2.0, 60.0, (13, 47))
    disp[rng.random(disp.shape) < 0.2] = np.nan
    disp[0, :6] = np.inf
    disp = np.nan_to_num(disp, nan=-1.0, posinf=-1.0).astype(dtype) if dtype == np.int16 else disp.astype(dtype)
    got = _group_average(disp, 6)  # 47 columns: the last group has 5
    assert got.shape == (13, 8)
    for row in range(13):
        for k in range(8):
            values = disp[row, 6 * k : 6 * k + 6].astype(np.float32)  # the detector's working type
            values = values[np.isfinite(values) & (values >= 0)].astype(np.float64)
            if len(values):
                assert got[row, k] == pytest.approx(values.mean(), rel=1e-12)
            else:
                assert np.isnan(got[row, k])

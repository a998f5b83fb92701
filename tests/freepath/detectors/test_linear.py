"""The linear detector: line fits per column group, thresholds, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.linear import LinearParams, detect_linear
from freepath.roi import RegionOfInterest
from freepath.units import PaperUnits

from tests.freepath.scenes import ground_with_boxes, iou


def test_line_fits_recover_the_ground_gradient():
    scene = ground_with_boxes(boxes=())
    result = detect_linear(scene.disparity)
    units = PaperUnits()
    expected = -0.327 * units.grey_per_px * units.scale(375)  # row axis up
    np.testing.assert_allclose(result.fits.gradient, expected, rtol=1e-4)
    np.testing.assert_allclose(result.fits.r2, 1.0, atol=1e-6)
    # Intercept: the bottom row's disparity in grey levels.
    np.testing.assert_allclose(result.fits.intercept, units.grey_per_px * 0.327 * (374 - 173), rtol=1e-4)
    assert result.group_free.all()


def test_groups_are_six_columns_at_kitti_size():
    result = detect_linear(ground_with_boxes(boxes=()).disparity)
    assert result.fits.col_edges[1] == 6  # G = 4 paper columns x 375 / 240
    assert result.fits.col_edges[-1] == 1242 and len(result.fits.gradient) == 207


def test_ground_is_free_and_boxes_are_not():
    scene = ground_with_boxes(noise_px=0.3, rng=5)
    result = detect_linear(scene.disparity)
    score = iou(result.free, scene.free, result.roi)
    assert score >= 0.9, score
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

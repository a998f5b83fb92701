"""The fuzzy detector: plane fits, memberships, Fuzzy Rule 1, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.fuzzy import FuzzyParams, Trapezoid, detect_fuzzy
from freepath.roi import RegionOfInterest
from freepath.units import PaperUnits

from tests.freepath.scenes import ground_with_boxes, iou


def test_trapezoid_follows_equation_4():
    mu = Trapezoid(-5.5, -4.0, -0.4, 0.0)
    x = np.array([-6.0, -5.5, -4.75, -4.0, -2.0, -0.4, -0.2, 0.0, 1.0])
    np.testing.assert_allclose(mu(x), [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0])
    step = Trapezoid(0.0, 0.6, 1.0, 1.0)  # "large": flat top up to I = 1
    np.testing.assert_allclose(step(np.array([0.0, 0.3, 1.0, 1.2])), [0, 0.5, 1, 0])
    assert mu(np.array([np.nan]))[0] == 0.0


def test_trapezoid_rejects_unordered_corners():
    with pytest.raises(InvalidParameterError, match="g1 <= g2 <= g3 <= g4"):
        Trapezoid(0.0, 1.0, 0.5, 2.0)


def test_plane_fits_recover_the_true_plane_in_paper_units():
    # d = 40 + 0.327 (row - 300) + 0.05 (col - 600) px on 375 x 1242 with 128 px = 255 grey.
    rows, cols = np.mgrid[0:375, 0:1242].astype(np.float64)
    disp = (40 + 0.327 * (rows - 300) + 0.05 * (cols - 600)).astype(np.float32)
    result = detect_fuzzy(disp)
    units = PaperUnits()
    scale = units.grey_per_px * units.scale(375)
    np.testing.assert_allclose(result.fits.a1, -0.327 * scale, rtol=1e-4)  # row axis up
    np.testing.assert_allclose(result.fits.a2, 0.05 * scale, rtol=1e-4)
    np.testing.assert_allclose(result.fits.r2, 1.0, atol=1e-4)  # sums are float32
    # a0 is the fitted disparity at each block's centre, in grey levels.
    row_c = (result.fits.row_edges[:-1] + result.fits.row_edges[1:] - 1) / 2
    col_c = np.arange(result.fits.a0.shape[1]) * 16 + 7.5
    expected = units.grey_per_px * (40 + 0.327 * (row_c[:, None] - 300) + 0.05 * (col_c[None, :] - 600))
    np.testing.assert_allclose(result.fits.a0[1:, :-1], expected[1:, :-1], rtol=1e-4)


def test_ground_is_free_and_boxes_are_not():
    scene = ground_with_boxes(noise_px=0.2, rng=3)
    result = detect_fuzzy(scene.disparity)
    score = iou(result.free, scene.free, result.roi)
    assert score >= 0.9, score
    box = np.zeros_like(scene.free)
    box[300:375, 420:500] = True  # the box's interior, away from its borders
    assert not result.free[box].any()
    assert result.roi[282:].all() and not result.roi[:282].any()
    assert not result.free[:282].any() and np.all(result.certainty[:282] == 0)


def test_flat_fronto_parallel_wall_is_not_free():
    disp = np.full((240, 320), 30.0, dtype=np.float32)
    result = detect_fuzzy(disp)
    assert np.all(result.certainty == 0.0)
    assert np.all(result.fits.r2 == 0.0)  # no variance: the plane explains nothing


def test_whole_image_roi_covers_every_row():
    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=-10.0, boxes=((40, 100, 120, 180),))
    result = detect_fuzzy(scene.disparity, params=FuzzyParams(roi=RegionOfInterest.WHOLE_IMAGE))
    assert result.roi.all()
    assert iou(result.free, scene.free, result.roi) >= 0.85
    assert result.fits.a1.shape == (24, 40)


def test_invalid_pixels_take_no_part_in_the_fits():
    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=-10.0, boxes=())
    holed = scene.disparity.copy()
    rng = np.random.default_rng(0)
    holed[rng.random(holed.shape) < 0.3] = np.nan
    a = detect_fuzzy(scene.disparity).fits
    b = detect_fuzzy(holed).fits
    np.testing.assert_allclose(b.a1, a.a1, rtol=1e-4)
    np.testing.assert_allclose(b.r2, 1.0, atol=1e-5)


def test_sparse_blocks_get_no_fit():
    disp = np.full((240, 320), np.nan, dtype=np.float32)
    disp[-5:, :] = 10.0
    with pytest.warns(FreepathWarning, match="too little valid disparity"):
        result = detect_fuzzy(disp, params=FuzzyParams(min_valid_weight=0.5))
    assert np.isnan(result.fits.r2).all()
    assert np.all(result.certainty == 0)


def test_all_nan_gives_zero_certainty_with_a_warning():
    with pytest.warns(FreepathWarning, match="too little valid disparity"):
        result = detect_fuzzy(np.full((60, 90), np.nan, dtype=np.float32))
    assert result.certainty.shape == (60, 90) and np.all(result.certainty == 0)


@pytest.mark.parametrize(
    "disparity, match",
    [
        (np.zeros((0, 0), np.float32), "at least"),
        (np.zeros(50, np.float32), "2-D"),
        (np.zeros((40, 40), bool), "dtype"),
        (np.zeros((40, 40), complex), "dtype"),
        (np.zeros((240, 5), np.float32), "at least 10x10"),
    ],
)
def test_bad_input_names_the_argument(disparity, match):
    with pytest.raises(InvalidInputError, match=match) as info:
        detect_fuzzy(disparity)
    assert info.value.argument == "disparity"


def test_inf_and_zero_inputs_give_defined_results():
    disp = np.full((120, 200), np.inf, dtype=np.float32)
    with pytest.warns(FreepathWarning):
        assert np.all(detect_fuzzy(disp).certainty == 0)
    assert np.all(detect_fuzzy(np.zeros((120, 200), np.float32)).certainty == 0)


def test_params_are_checked():
    with pytest.raises(InvalidParameterError, match="window_paper_px"):
        FuzzyParams(block_paper_px=10, window_paper_px=5)
    with pytest.raises(InvalidParameterError, match="free_threshold"):
        FuzzyParams(free_threshold=1.5)
    with pytest.raises(InvalidParameterError, match="roi"):
        FuzzyParams(roi="bottom")


@settings(max_examples=40, deadline=None)
@given(
    rows=st.integers(10, 90),
    cols=st.integers(10, 130),
    nan_fraction=st.floats(0.0, 0.9),
    seed=st.integers(0, 2**16),
    whole=st.booleans(),
)
def test_certainty_is_a_float32_map_in_unit_range(rows, cols, nan_fraction, seed, whole):
    rng = np.random.default_rng(seed)
    disp = (rng.random((rows, cols)) * 60).astype(np.float32)
    disp[rng.random((rows, cols)) < nan_fraction] = np.nan
    roi = RegionOfInterest.WHOLE_IMAGE if whole else RegionOfInterest.BOTTOM_QUARTER
    params = FuzzyParams(roi=roi, units=PaperUnits(reference_rows=max(1, rows)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # all-invalid maps are a defined result here
        result = detect_fuzzy(disp, params=params)
    assert result.certainty.shape == (rows, cols) and result.certainty.dtype == np.float32
    assert np.all((result.certainty >= 0) & (result.certainty <= 1))
    assert not result.free[~result.roi].any()
    np.testing.assert_array_equal(result.free, result.certainty >= params.free_threshold)

"""Tests of the v-disparity detector on analytic scenes with exact ground truth."""

from __future__ import annotations

import dataclasses
import math
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.result import DetectionResult
from freepath.roi import RegionOfInterest, first_roi_row
from freepath.detectors.vdisparity import (
    HOUGHP_NAME, CertaintyShape, GroundLine, LineFinder, LineKind, Obstacle, VDisparityHoughPParams, VDisparityParams,
    VDisparityResult, detect_vdisparity, find_obstacles, hough_accumulator, houghp_method, line_runs,
    median_rebinarise, params_for_rig, params_for_rig_houghp, pick_peaks,
)
from tests.conftest import data_path


def _scene(
    n_rows,
    n_cols,
    *,
    horizon,
    slope,
    boxes=(),
    noise=0.15,
    holes=0.02,
    outliers=0.0,
    sky=np.nan,
    bend=None,
    slope_above=None,
    rng=0,
):
    """A road d(row) = slope * (row - horizon) with boxes standing on it.

    Each box is (col0, col1, base_row, height_rows): a constant-disparity
    rectangle over rows [base - height, base] with the road's disparity at
    its base. With `bend`, the road above that row has `slope_above`
    (continuous at the bend). Returns the disparity map, the exact free mask
    (road pixels not covered by a box) and the (H,) true road profile.
    """
    rng = np.random.default_rng(rng)
    rows = np.arange(n_rows, dtype=np.float64)
    profile = slope * (rows - horizon)
    if bend is not None:
        profile = np.where(rows >= bend, profile, slope * (bend - horizon) + slope_above * (rows - bend))
    road = profile > 0
    disp = np.where(road[:, None], profile[:, None], sky) * np.ones((1, n_cols))
    truth = np.repeat(road[:, None], n_cols, axis=1)
    for col0, col1, base, height in boxes:
        disp[base - height : base + 1, col0:col1] = profile[base]
        truth[base - height : base + 1, col0:col1] = False
    disp = disp + rng.normal(0.0, noise, disp.shape)
    if outliers:
        hit = rng.random(disp.shape) < outliers
        disp[hit] = rng.uniform(0.0, 100.0, int(hit.sum()))
    disp[rng.random(disp.shape) < holes] = np.nan
    return disp.astype(np.float32), truth, profile


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


# (n_rows, n_cols, horizon, slope, boxes): lopsided maps, KITTI-like slope
SCENES = {
    "240x400": (240, 400, 60, 0.3, [(50, 110, 200, 60), (250, 300, 150, 40)]),
    "375x1242": (375, 1242, 180, 0.33, [(100, 300, 330, 90), (700, 800, 250, 50), (1000, 1100, 220, 30)]),
}


FINDERS = {finder: VDisparityParams(line_finder=finder) for finder in LineFinder}


@pytest.fixture(scope="module", params=[(name, finder) for name in sorted(SCENES) for finder in LineFinder],
                ids=lambda p: f"{p[0]}-{p[1].value}")
def easy(request):
    name, finder = request.param
    n_rows, n_cols, horizon, slope, boxes = SCENES[name]
    disp, truth, profile = _scene(n_rows, n_cols, horizon=horizon, slope=slope, boxes=boxes)
    return disp, truth, profile, (horizon, slope, boxes), detect_vdisparity(disp, params=FINDERS[finder])


def test_easy_scene_free_matches_truth(easy):
    # measured: IoU 0.965 on both maps with either line finder; the misses are the 2 % holes
    # and the bottom rows of each box, which lie within the tolerance of the road
    disp, truth, _, _, result = easy
    assert _iou(result.free, truth) >= 0.94


def test_easy_scene_ground_line(easy):
    _, _, _, (horizon, slope, _), result = easy
    assert isinstance(result.ground_line, GroundLine)
    assert result.ground_line.slope_px_per_row == pytest.approx(slope, abs=0.005)
    assert result.ground_line.horizon_row == pytest.approx(horizon, abs=1.0)
    assert result.ground_line.intercept_px == pytest.approx(-slope * horizon, abs=0.5)
    assert result.line_kinds.count(LineKind.GROUND) == 1


def test_easy_scene_profile(easy):
    _, _, profile, (horizon, _, _), result = easy
    rows = np.arange(len(profile))
    below = rows > horizon + 2
    assert np.abs(result.ground_profile[below] - profile[below]).max() < 0.2
    assert np.isnan(result.ground_profile[rows < horizon - 1]).all()


def test_easy_scene_obstacle_lines_at_box_disparities(easy):
    _, _, profile, (_, _, boxes), result = easy
    obstacles = result.lines[[kind is LineKind.OBSTACLE for kind in result.line_kinds]]
    for col0, col1, base, height in boxes:
        box_d = profile[base]
        mean_d = 0.5 * (obstacles[:, 1] + obstacles[:, 3])  # bins_per_px = 1
        overlap = (obstacles[:, 0] <= base) & (obstacles[:, 2] >= base - height)
        assert np.any((np.abs(mean_d - box_d) < 1.0) & overlap), f"no obstacle line near d = {box_d}"


def test_easy_scene_box_pixels_not_free(easy):
    disp, truth, profile, (_, _, boxes), result = easy
    params = VDisparityParams()
    for col0, col1, base, height in boxes:
        rows = np.arange(base - height, base + 1)
        # a box pixel is off the road profile by profile[base] - profile[row];
        # above the tolerance (plus 4 sigma of noise) it must not be free
        tol = params.tolerance_px + params.tolerance_rel * profile[rows]
        far = (profile[base] - profile[rows]) > tol + 0.6
        assert not result.free[rows[far], col0:col1].any()
        assert result.free[rows, col0:col1].mean() < 0.3


def test_result_fields(easy):
    disp, _, _, _, result = easy
    n_rows, n_cols = disp.shape
    assert isinstance(result, VDisparityResult) and isinstance(result, DetectionResult)
    assert result.method == "vdisparity"
    assert result.vdisparity.shape == (n_rows, 128) and result.vdisparity.dtype == np.float32
    assert result.binary.shape == (n_rows, 128) and result.binary.dtype == bool
    assert result.lines.ndim == 2 and result.lines.shape[1] == 4 and result.lines.dtype == np.float32
    assert len(result.line_kinds) == len(result.lines) == len(result.line_support)
    assert np.all(result.lines[:, 0] <= result.lines[:, 2])
    assert np.all(np.diff(result.line_support) <= 0)
    assert result.ground_profile.shape == (n_rows,) and result.ground_profile.dtype == np.float32
    assert result.roi.all()
    # the histogram counts every valid (finite, non-negative) pixel below the last half bin
    assert result.vdisparity.sum() == np.count_nonzero((disp >= 0) & (disp < 127.5))


def test_certainty_is_the_documented_function_of_the_residual(easy):
    disp, _, _, _, result = easy
    g = result.ground_profile.astype(np.float64)[:, None]
    tol = 1.0 + 0.05 * g
    with np.errstate(invalid="ignore"):
        residual = np.abs(np.where(disp >= 0, disp, np.nan) - g)  # negative = invalid
        expected = np.nan_to_num(np.maximum(0.0, 1.0 - residual / (2.0 * tol)))
        inside = residual <= tol
    np.testing.assert_allclose(result.certainty, expected, atol=1e-5)
    # free is the tolerance test itself (up to float32 rounding at the edge)
    edge = np.abs(np.nan_to_num(residual) - tol) < 1e-4
    assert np.array_equal(result.free[~edge], inside[~edge])


def test_gaussian_certainty_shape():
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3)
    tri = detect_vdisparity(disp)
    gauss = detect_vdisparity(disp, params=VDisparityParams(certainty_shape=CertaintyShape.GAUSSIAN))
    g = gauss.ground_profile.astype(np.float64)[:, None]
    with np.errstate(invalid="ignore"):
        ratio = np.abs(np.where(disp >= 0, disp, np.nan) - g) / (1.0 + 0.05 * g)
    np.testing.assert_allclose(gauss.certainty, np.nan_to_num(2.0 ** -(ratio**2)), atol=1e-5)
    edge = np.abs(np.nan_to_num(ratio) - 1.0) < 1e-4
    assert np.array_equal(gauss.free[~edge], tri.free[~edge])


@pytest.mark.parametrize(
    ("n_rows", "n_cols", "bins_per_px", "max_px"), [(240, 400, 1, 128.0), (600, 90, 2, 64.0), (700, 50, 1, 128.0)]
)
def test_histogram_counts_each_row(n_rows, n_cols, bins_per_px, max_px):
    # (600, 90) and (700, 50) exceed the uint16 codes and take the bincount path
    disp, _, _ = _scene(n_rows, n_cols, horizon=n_rows // 3, slope=0.2, outliers=0.2)
    disp[0, 0] = np.inf
    params = VDisparityParams(max_disparity_px=max_px, bins_per_px=bins_per_px)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # the histogram is defined either way
        result = detect_vdisparity(disp, params=params)
    n_bins = params.n_bins
    expected = np.zeros((n_rows, n_bins))
    for row in range(n_rows):  # reference, row by row
        values = disp[row][np.isfinite(disp[row]) & (disp[row] >= 0)].astype(np.float64)
        bins = np.floor(values * bins_per_px + 0.5).astype(int)
        expected[row] = np.bincount(bins[bins < n_bins], minlength=n_bins)
    np.testing.assert_array_equal(result.vdisparity, expected)


@pytest.mark.parametrize("finder", list(LineFinder), ids=lambda f: f.value)
@pytest.mark.parametrize("name", sorted(SCENES))
def test_robust_to_outliers(name, finder):
    n_rows, n_cols, horizon, slope, boxes = SCENES[name]
    disp, truth, _ = _scene(n_rows, n_cols, horizon=horizon, slope=slope, boxes=boxes, outliers=0.05)
    result = detect_vdisparity(disp, params=FINDERS[finder])
    # measured IoU 0.919 / 0.920 with either finder: the 5 % outliers on the road are (rightly) not free
    assert _iou(result.free, truth) >= 0.9
    assert result.ground_line.slope_px_per_row == pytest.approx(slope, abs=0.005)
    assert result.ground_line.horizon_row == pytest.approx(horizon, abs=1.0)


def test_bins_per_px_scales_columns_not_pixels():
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    fine = detect_vdisparity(disp, params=VDisparityParams(bins_per_px=2))
    assert fine.vdisparity.shape == (240, 256)
    # the ground line stays in px per row; the lines' columns are 2 per px
    assert fine.ground_line.slope_px_per_row == pytest.approx(0.3, abs=0.005)
    assert fine.ground_line.horizon_row == pytest.approx(60, abs=1.0)
    ground = fine.lines[fine.line_kinds.index(LineKind.GROUND)]
    np.testing.assert_allclose(ground[[1, 3]] / 2.0, fine.ground_line(ground[[0, 2]]), atol=1e-3)
    assert _iou(fine.free, truth) >= 0.9


@pytest.mark.parametrize("finder", list(LineFinder), ids=lambda f: f.value)
def test_sky_at_zero_disparity_is_an_obstacle_line_not_ground(finder):
    # with PEAKS this needs the first-come rule of median_rebinarise (IoU 0.88 without: the sky
    # column and the road's far end made one false ground piece); measured 0.962 with either
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4], sky=0.0)
    result = detect_vdisparity(disp, params=FINDERS[finder])
    assert _iou(result.free, truth) >= 0.94
    assert result.ground_line.slope_px_per_row == pytest.approx(0.3, abs=0.005)


@pytest.mark.parametrize("finder", list(LineFinder), ids=lambda f: f.value)
@pytest.mark.parametrize("slope_above", [0.15, 0.5])
def test_piecewise_profile_on_non_flat_road(slope_above, finder):
    # the road's slope in v-disparity changes at row 260 (a change of grade)
    disp, truth, profile = _scene(
        375, 1242, horizon=150, slope=0.33, boxes=[(100, 300, 330, 60)], bend=260, slope_above=slope_above
    )
    piecewise = detect_vdisparity(disp, params=FINDERS[finder])
    single = detect_vdisparity(disp, params=VDisparityParams(piecewise=False, line_finder=finder))
    # measured with either finder: IoU 0.971 / 0.969 piecewise against 0.72 / 0.67 with a single line
    assert _iou(piecewise.free, truth) >= 0.94
    assert _iou(single.free, truth) < 0.85
    assert piecewise.line_kinds.count(LineKind.GROUND) == 2
    defined = profile > 1.0
    error = np.abs(piecewise.ground_profile[defined] - profile[defined])
    assert np.median(error) < 0.2 and error.max() < 1.5


def test_integer_disparity_map():
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=[(50, 110, 200, 60)], noise=0.0, holes=0.0, sky=0.0)
    result = detect_vdisparity(np.rint(disp).astype(np.uint8))
    assert result.ground_line.slope_px_per_row == pytest.approx(0.3, abs=0.005)
    assert _iou(result.free, truth) >= 0.9


def test_bottom_quarter_roi_classifies_only_its_rows():
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    whole = detect_vdisparity(disp)
    quarter = detect_vdisparity(disp, params=VDisparityParams(roi=RegionOfInterest.BOTTOM_QUARTER))
    top = first_roi_row(240, RegionOfInterest.BOTTOM_QUARTER)
    assert not quarter.roi[:top].any() and quarter.roi[top:].all()
    assert not quarter.certainty[:top].any() and not quarter.free[:top].any()
    # the histogram and the lines come from the whole map, so the roi rows agree
    np.testing.assert_array_equal(quarter.certainty[top:], whole.certainty[top:])
    np.testing.assert_array_equal(quarter.vdisparity, whole.vdisparity)


def test_input_is_not_modified_and_result_is_deterministic():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    copy = disp.copy()
    first, second = detect_vdisparity(disp), detect_vdisparity(disp)
    np.testing.assert_array_equal(disp, copy)
    np.testing.assert_array_equal(first.certainty, second.certainty)
    np.testing.assert_array_equal(first.lines, second.lines)


def test_inf_is_invalid_like_nan():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, holes=0.0)
    with_inf, with_nan = disp.copy(), disp.copy()
    with_inf[100:110, 20:60] = np.inf
    with_inf[150, :30] = -np.inf
    with_nan[100:110, 20:60] = np.nan
    with_nan[150, :30] = np.nan
    a, b = detect_vdisparity(with_inf), detect_vdisparity(with_nan)
    np.testing.assert_array_equal(a.certainty, b.certainty)
    assert not a.free[100:110, 20:60].any()


def _assert_same_result(a, b):
    for field in ("certainty", "free", "vdisparity", "binary", "lines", "line_support", "ground_profile"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.line_kinds == b.line_kinds and a.ground_line == b.ground_line


def test_negative_disparity_is_invalid_like_nan():
    # float32 maps without negative values are read in place; negative ones are converted first
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    negative, nan = disp.copy(), disp.copy()
    negative[100:140, 200:300] = -1.0  # SGBM's invalid value
    negative[200, :50] = -0.25  # would round into bin 0
    nan[100:140, 200:300] = np.nan
    nan[200, :50] = np.nan
    result = detect_vdisparity(negative)
    _assert_same_result(result, detect_vdisparity(nan))
    assert not result.free[100:140, 200:300].any() and not result.free[200, :50].any()


def test_result_does_not_depend_on_dtype_or_memory_layout():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    wide = np.repeat(disp, 2, axis=1)
    reference = detect_vdisparity(disp)
    for same in (disp.astype(np.float64), np.asfortranarray(disp), wide[:, ::2]):
        _assert_same_result(detect_vdisparity(same), reference)


def test_wide_bands_still_find_the_ground():
    # bands of 8 or more cells per row are summed another way (pairwise, as NumPy sums)
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    params = VDisparityParams(merge_distance_tol_bins=6.0, fit_band_bins=4.0)
    result = detect_vdisparity(disp, params=params)
    assert result.ground_line.slope_px_per_row == pytest.approx(0.3, abs=0.01)
    assert _iou(result.free, truth) >= 0.85


@pytest.mark.parametrize("max_px", [64.0, 1100.0])  # 1100 px at 64 bins per px: beyond uint16 codes
def test_histogram_counts_and_rejects_negative_values(max_px):
    from freepath.detectors.vdisparity import _histogram

    rng = np.random.default_rng(3)
    disp = rng.uniform(0.0, max_px + 5.0, (7, 11)).astype(np.float32)
    disp[rng.random(disp.shape) < 0.2] = np.nan
    disp[0, 0], disp[1, 1] = np.inf, max_px - 0.5 / 64  # the first value not counted
    n_bins = int(max_px * 64)
    counts = _histogram(disp, n_bins, 64)
    expected = np.zeros((7, n_bins))
    for row in range(7):
        values = disp[row][np.isfinite(disp[row])].astype(np.float64)
        bins = np.floor(values * 64 + 0.5).astype(int)
        expected[row] = np.bincount(bins[bins < n_bins], minlength=n_bins)
    np.testing.assert_array_equal(counts, expected)
    disp[6, 10] = -0.001
    assert _histogram(disp, n_bins, 64) is None  # negative values must be made NaN first


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((0, 0), np.float32),
        np.zeros((0, 7), np.float32),
        np.zeros(50, np.float32),
        np.zeros((4, 5, 6), np.float32),
        np.ones((20, 30), dtype=bool),
        np.full((20, 30), "a"),
        np.ones((20, 30), dtype=complex),
    ],
    ids=["0x0", "0x7", "1-D", "3-D", "bool", "str", "complex"],
)
def test_bad_input_raises_naming_disparity(bad):
    with pytest.raises(InvalidInputError) as info:
        detect_vdisparity(bad)
    assert info.value.argument == "disparity"
    assert "disparity" in str(info.value)


@pytest.mark.parametrize(
    "degenerate",
    [
        np.full((30, 50), np.nan, np.float32),
        np.full((30, 50), np.inf),
        np.full((30, 50), -1.0),
        np.zeros((30, 50)),
        np.full((30, 50), 17.0),
        np.full((1, 1), 5.0),
    ],
    ids=["all-nan", "all-inf", "all-negative", "all-zero", "constant", "1x1"],
)
def test_degenerate_input_gives_zero_certainty_with_warning(degenerate):
    with pytest.warns(FreepathWarning):
        result = detect_vdisparity(degenerate)
    assert result.certainty.shape == degenerate.shape and result.certainty.dtype == np.float32
    assert not result.certainty.any() and not result.free.any()
    assert result.ground_line is None and np.isnan(result.ground_profile).all()


def test_all_nan_in_roi_warns_even_when_rows_above_are_valid():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, holes=0.0)
    disp[first_roi_row(240, RegionOfInterest.BOTTOM_QUARTER) :] = np.nan
    with pytest.warns(FreepathWarning, match="region of interest"):
        result = detect_vdisparity(disp, params=VDisparityParams(roi=RegionOfInterest.BOTTOM_QUARTER))
    assert not result.free.any()


@pytest.mark.parametrize("finder", list(LineFinder), ids=lambda f: f.value)
def test_only_obstacles_gives_no_ground_line(finder):
    disp = np.full((120, 300), 20.0, np.float32)  # one fronto-parallel wall
    disp[:, 150:] = 35.0
    with pytest.warns(FreepathWarning, match="no ground line"):
        result = detect_vdisparity(disp, params=FINDERS[finder])
    assert not result.free.any()
    assert LineKind.OBSTACLE in result.line_kinds and LineKind.GROUND not in result.line_kinds


def test_a_line_bridging_two_walls_is_not_ground():
    # PEAKS finds the diagonal between the walls (two short runs, merged); it covers a third of
    # its rows, below ground_min_coverage, so that it cannot be ground
    disp = np.full((120, 300), 20.0, np.float32)
    disp[:, 150:] = 35.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        bridged = detect_vdisparity(disp, params=VDisparityParams(ground_min_coverage=0.0))
    assert bridged.ground_line is not None  # what the coverage test prevents
    assert LineKind.GROUND in bridged.line_kinds


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("max_disparity_px", 0.0),
        ("max_disparity_px", -5.0),
        ("max_disparity_px", 1.0),  # a single bin
        ("max_disparity_px", math.nan),
        ("bins_per_px", 0),
        ("bins_per_px", 1.5),
        ("bins_per_px", True),
        ("roi", "whole_image"),
        ("min_count_frac", 1.5),
        ("row_max_frac", -0.1),
        ("canny_low", -1.0),
        ("canny_high", 10.0),  # below canny_low
        ("hough_rho_bins", 0.0),
        ("hough_theta_deg", 0.0),
        ("hough_votes_frac", 2.0),
        ("min_line_length_frac", -0.5),
        ("max_line_gap_frac", 1.5),
        ("merge_angle_tol_deg", 95.0),
        ("merge_distance_tol_bins", -1.0),
        ("obstacle_max_angle_deg", 90.0),
        ("ground_max_angle_deg", 2.0),  # below obstacle_max_angle_deg
        ("join_tol_px", -1.0),
        ("join_gap_frac", 1.5),
        ("ground_min_coverage", 1.5),
        ("line_finder", "peaks"),
        ("peak_rho_bins", -1.0),
        ("peak_theta_deg", 91.0),
        ("max_peaks", 0),
        ("median_cells", 4),
        ("median_cells", 0),
        ("obstacle_cluster_px", -0.5),
        ("obstacle_tolerance_px", math.nan),
        ("obstacle_min_fill", 0.0),
        ("obstacle_min_width_frac", 1.5),
        ("obstacle_max_gap_frac", -0.1),
        ("obstacle_min_disparity_px", -1.0),
        ("focal_px", 0.0),
        ("baseline_m", -0.1),
        ("baseline_m", math.inf),
        ("piecewise", 1),
        ("tolerance_px", 0.0),
        ("tolerance_rel", -0.01),
        ("certainty_shape", "triangular"),
        ("free_threshold", 0.0),
        ("free_threshold", 1.5),
    ],
)
def test_params_are_validated(name, value):
    with pytest.raises(InvalidParameterError) as info:
        VDisparityParams(**{name: value})
    assert info.value.name == name


def test_params_must_be_a_vdisparity_params():
    with pytest.raises(InvalidParameterError) as info:
        detect_vdisparity(np.ones((10, 20)), params={"tolerance_px": 2.0})
    assert info.value.name == "params"


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        VDisparityParams().tolerance_px = 3.0


@st.composite
def _small_maps(draw):
    n_rows = draw(st.integers(4, 40))
    n_cols = draw(st.integers(4, 60).filter(lambda c: c != n_rows))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["road", "noise"]))
    if kind == "road":
        slope = draw(st.floats(0.1, 1.5))
        horizon = draw(st.integers(0, n_rows // 2))
        disp = np.maximum(slope * (np.arange(n_rows) - horizon), 0.0)[:, None] * np.ones((1, n_cols))
        disp = disp + rng.normal(0.0, 0.2, disp.shape)
    else:
        disp = rng.uniform(-5.0, 140.0, (n_rows, n_cols))
    disp[rng.random(disp.shape) < draw(st.floats(0.0, 0.5))] = np.nan
    roi = draw(st.sampled_from(list(RegionOfInterest)))
    return disp.astype(np.float32), roi


@settings(max_examples=60, deadline=None)
@given(_small_maps())
def test_properties_on_random_small_maps(case):
    disp, roi = case
    params = VDisparityParams(roi=roi)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # degenerate maps may warn
        result = detect_vdisparity(disp, params=params)
        again = detect_vdisparity(disp, params=params)
    assert result.certainty.dtype == np.float32 and result.certainty.shape == disp.shape
    assert result.free.dtype == bool and result.free.shape == disp.shape
    assert np.all((result.certainty >= 0.0) & (result.certainty <= 1.0))
    assert not np.any(result.free & ~result.roi)
    assert not np.any(result.free & np.isnan(disp))
    assert np.array_equal(result.free, result.certainty >= params.free_threshold)
    assert len(result.line_kinds) == len(result.lines)
    assert np.array_equal(result.certainty, again.certainty) and np.array_equal(result.lines, again.lines)


def test_kitti_frame_ground_is_found():
    """On a real KITTI frame (SGBM disparity), the road is found free."""
    root = data_path("kitti_road_train", "training")
    left = cv2.imread(str(root / "image_2" / "um_000002.jpg"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(root / "image_3" / "um_000002.jpg"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(root / "gt_image_2" / "um_road_000002.png"))
    sgbm = cv2.StereoSGBM_create(0, 128, 5, P1=8 * 25, P2=32 * 25, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0  # negative = invalid
    result = detect_vdisparity(disp)
    road = gt[..., 0] > 0
    # measured: 94 % of the road pixels free; KITTI's ratio baseline / camera
    # height is 0.54 / 1.65 = 0.33 px per row
    assert (result.free & road).sum() / road.sum() >= 0.85
    assert 0.25 <= result.ground_line.slope_px_per_row <= 0.4
    assert 150 <= result.ground_line.horizon_row <= 200


def test_for_rig_finds_the_shallow_ground_of_a_small_rig():
    # A head-mounted pair: B = 0.12 m, h = 1.5 m, pitch 0.2 rad gives 0.078 px per row,
    # below the default 5 degree obstacle angle (0.087 px per row).
    slope = 0.12 * np.cos(0.2) / 1.5
    rows = np.arange(240, dtype=np.float64)[:, None]
    disp = np.broadcast_to(slope * (rows - 40.0), (240, 360)).astype(np.float32).copy()
    disp[disp <= 0] = np.nan
    truth = np.isfinite(disp)
    disp[150:240, 100:160] = slope * (239 - 40.0)
    truth[150:240, 100:160] = False
    with pytest.warns(FreepathWarning, match="no ground line"):
        assert not detect_vdisparity(disp).free.any()
    params = VDisparityParams.for_rig(baseline_m=0.12, height_m=1.5, pitch_rad=0.2)
    assert params.obstacle_max_angle_deg == pytest.approx(np.degrees(np.arctan(0.27 * slope)))
    result = detect_vdisparity(disp, params=params)
    assert result.ground_line.slope_px_per_row == pytest.approx(slope, rel=0.02)
    inter = (result.free & truth).sum()
    assert inter / (result.free | truth).sum() >= 0.9
    with pytest.raises(InvalidParameterError, match="height_m"):
        VDisparityParams.for_rig(baseline_m=0.12, height_m=0.0)


def test_for_rig_gives_a_shallow_rig_more_bins_per_px():
    # the ground's slope in the histogram image, k * bins_per_px columns per row, stays near KITTI's 0.33
    small = VDisparityParams.for_rig(baseline_m=0.12, height_m=1.5)
    assert small.bins_per_px == round((0.54 / 1.65) / 0.08) == 4
    kitti = VDisparityParams.for_rig(baseline_m=0.54, height_m=1.65)
    assert kitti.bins_per_px == 1 and kitti.baseline_m == 0.54 and kitti.focal_px is None
    assert VDisparityParams.for_rig(baseline_m=0.12, height_m=1.5, bins_per_px=2).bins_per_px == 2


# -- the paper's line finder (section 3.3, steps 2 to 5) ----------------------------------------------


def test_hough_accumulator_counts_the_points_of_each_line():
    edges = np.zeros((50, 70), np.uint8)
    edges[5:45, 30] = 255  # the vertical line x = 30: theta 0, rho 30
    edges[48, 40:52] = 255  # the horizontal line y = 48: theta -90 degrees, rho -48
    acc, rho_step, theta_step = hough_accumulator(edges, rho_step=1.0, theta_step_rad=math.radians(1.0))
    n_theta, n_rho = acc.shape
    centre = (n_rho - 1) // 2
    assert (n_theta, rho_step, theta_step) == (180, 1.0, pytest.approx(math.pi / 180))
    assert n_rho == 2 * math.ceil(math.hypot(49, 69)) + 1  # from the image's size (step 2)
    assert acc.sum() == 52 * 180  # each point votes once per angle
    assert acc[90, centre + 30] == 40 and acc[0, centre - 48] == 12
    assert np.unravel_index(acc.argmax(), acc.shape) == (90, centre + 30)


def test_pick_peaks_takes_each_peak_s_neighbourhood_out():
    acc = np.zeros((180, 201), np.int32)
    acc[90, 100] = 50  # the strongest
    acc[92, 102] = 40  # within (3, 3) of it: taken out with it
    acc[90, 110] = 30  # 10 rho cells away: a peak of its own
    acc[120, 50] = 20
    acc[60, 60] = 5  # below the threshold: no line (step 3)
    peaks = pick_peaks(acc, threshold=10, rho_radius=3, theta_radius=3)
    assert peaks.tolist() == [[90, 100, 50], [90, 110, 30], [120, 50, 20]]
    assert acc[92, 102] == 40  # the input is not changed
    # without a neighbourhood the close one is a peak too; picked in order of votes until none is left
    assert pick_peaks(acc, threshold=10, rho_radius=0, theta_radius=0)[:, 2].tolist() == [50, 40, 30, 20]
    assert pick_peaks(acc, threshold=10, rho_radius=3, theta_radius=3, max_peaks=2)[:, 2].tolist() == [50, 30]
    assert pick_peaks(acc, threshold=60, rho_radius=3, theta_radius=3).shape == (0, 3)


def test_pick_peaks_neighbourhood_wraps_around_theta_with_rho_mirrored():
    acc = np.zeros((180, 201), np.int32)
    acc[1, 100 + 20] = 50  # theta -89 degrees, rho 20
    acc[178, 100 - 21] = 40  # theta 88 degrees, rho -21: theta -92, rho 21, next to it
    acc[178, 100 + 21] = 30  # theta 88 degrees, rho 21: another line
    assert pick_peaks(acc, threshold=1, rho_radius=2, theta_radius=3)[:, 2].tolist() == [50, 30]


def test_median_along_a_line_fills_gaps_removes_specks_and_keeps_a_thin_line():
    binary = np.zeros((60, 40), bool)
    binary[5:50, 20] = True  # an obstacle line one cell wide...
    binary[30:32, 20] = False  # ... with a gap of 2 cells
    binary[55, 20] = True  # a speck on its line
    binary[56:58, 20] = False
    # the peak's line lies on a Canny edge of the line, one cell beside it
    on, x, y = median_rebinarise(binary, np.array([21.0]), np.array([0.0]), size=5)
    assert np.all(np.rint(x[on]) == 21)
    assert np.array_equal(np.rint(y[on]).astype(int), np.arange(5, 50))  # gap filled, speck gone
    np.testing.assert_allclose(line_runs(on, x, y, min_length=5, max_gap=0), [[5, 21, 49, 21]], atol=1e-9)
    # a square median would erase a diagonal line one cell wide; along the line it stays
    diagonal = np.eye(40, dtype=bool)[:, ::-1][:, :40].copy()  # x + y = 39
    assert not cv2.medianBlur(diagonal.view(np.uint8) * np.uint8(255), 3)[1:-1, 1:-1].any()  # all but the corners
    on, x, y = median_rebinarise(diagonal, np.array([39.0 / math.sqrt(2)]), np.array([math.pi / 4]), size=5)
    assert on.sum() >= 36


def test_a_weaker_line_does_not_read_the_cells_a_stronger_one_drew():
    binary = np.zeros((40, 40), bool)
    binary[:, 10] = True
    # the same line twice: the second draws nothing, as it would read only the first one's cells
    on, _, _ = median_rebinarise(binary, np.array([10.0, 10.0]), np.array([0.0, 0.0]), size=3)
    assert on[0].sum() == 40 and not on[1].any()


def test_line_runs_bridge_short_gaps_and_drop_short_runs():
    on = np.zeros((2, 30), bool)
    on[0, 2:8], on[0, 10:20], on[0, 25:27] = True, True, True
    on[1, 5:7] = True
    x = np.broadcast_to(np.arange(30.0), on.shape)
    y = np.zeros(on.shape)
    segments = line_runs(on, x, y, min_length=4, max_gap=2)
    np.testing.assert_allclose(segments, [[0, 2, 0, 19]])  # 2:8 and 10:20 joined; 25:27 and 5:7 too short


# -- obstacles (sections 3 and 3.3, step 6) ---------------------------------------------------------------


def _two_boxes(*, noise_px: float = 0.1):
    """A rendered scene (pitch 0, so depth = forward distance) with two boxes of known size and distance."""
    from freepath import synthetic

    rig = synthetic.Rig(shape=(360, 600), focal_px=500.0, baseline_m=0.3, height_m=1.2, pitch_rad=0.0)
    boxes = (
        synthetic.Box(forward_m=4.0, lateral_m=-1.0, width_m=0.8, depth_m=0.5, height_m=0.9),
        synthetic.Box(forward_m=7.0, lateral_m=1.2, width_m=1.2, depth_m=0.5, height_m=1.5),
    )
    frame = synthetic.render(synthetic.World(boxes=boxes), rig, supersample=1)
    disp = np.where(frame.disparity > 0, frame.disparity, np.nan)
    disp = (disp + np.random.default_rng(0).normal(0.0, noise_px, disp.shape)).astype(np.float32)
    return disp, rig, boxes


@pytest.mark.parametrize("finder", list(LineFinder), ids=lambda f: f.value)
def test_two_boxes_give_two_obstacles_of_their_size_and_distance(finder):
    from freepath.rig import Rig

    disp, rig, boxes = _two_boxes()
    params = dataclasses.replace(
        params_for_rig(Rig(focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m, num_disparities=64)),
        line_finder=finder,
    )
    assert params.focal_px == 500.0 and params.baseline_m == 0.3
    result = detect_vdisparity(disp, params=params)
    assert len(result.obstacles) == 2 and all(isinstance(o, Obstacle) for o in result.obstacles)
    # measured: 4.00 and 7.00 m; 0.82 x 0.94 and 1.23 x 1.54 m (the box's top face and the road at its
    # foot lie within the tolerance of its disparity for a few rows)
    for obstacle, box in zip(result.obstacles, boxes):  # nearest first
        assert obstacle.distance_m == pytest.approx(box.forward_m, rel=0.01)
        assert obstacle.disparity_px == pytest.approx(500.0 * 0.3 / box.forward_m, abs=0.05)
        assert obstacle.width_m == pytest.approx(box.width_m, rel=0.06)
        assert obstacle.height_m == pytest.approx(box.height_m, rel=0.08)
        # the box in pixels: its near face projected
        x_min, y_min, x_max, y_max = obstacle.box_px
        left = rig.col_px + rig.focal_px * (box.lateral_m - box.width_m / 2) / box.forward_m
        top = rig.row_px + rig.focal_px * (rig.height_m - box.height_m) / box.forward_m
        foot = rig.row_px + rig.focal_px * rig.height_m / box.forward_m
        assert x_min == pytest.approx(left, abs=3) and x_max - x_min == pytest.approx(obstacle.width_px)
        assert y_min == pytest.approx(top, abs=3) and y_max == pytest.approx(foot, abs=6)
        assert obstacle.label == f"{obstacle.distance_m:.2f} m"


def test_obstacles_without_a_rig_are_in_pixels():
    disp, _, boxes = _two_boxes()
    result = detect_vdisparity(disp, params=VDisparityParams(max_disparity_px=64.0))
    assert len(result.obstacles) == 2
    for obstacle, box in zip(result.obstacles, boxes):
        assert math.isnan(obstacle.distance_m) and math.isnan(obstacle.width_m) and math.isnan(obstacle.height_m)
        assert obstacle.disparity_px == pytest.approx(150.0 / box.forward_m, abs=0.05)
        assert obstacle.label == f"d {obstacle.disparity_px:.1f} px"
        assert obstacle.width_px == pytest.approx(500.0 * box.width_m / box.forward_m, abs=4)


def test_a_cluster_splits_into_obstacles_side_by_side_and_lines_join_into_one_cluster():
    # two boxes at the same disparity with a gap between them: one v-disparity line, two obstacles
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=[(50, 110, 200, 60), (200, 260, 200, 60)])
    result = detect_vdisparity(disp)
    near = sorted((o for o in result.obstacles if abs(o.disparity_px - 42.0) < 1.0), key=lambda o: o.box_px[0])
    assert [o.box_px[0] for o in near] == [50.0, 200.0] and [o.box_px[2] for o in near] == [110.0, 260.0]
    # obstacle lines of close disparity and overlapping rows are one cluster
    lines = np.array([[140.0, 42.0, 200.0, 42.0], [150.0, 42.8, 190.0, 42.8]], np.float32)
    found = find_obstacles(disp, result.free, lines, (LineKind.OBSTACLE,) * 2, np.array([3.0, 1.0], np.float32),
                           result.ground_profile, params=VDisparityParams())
    assert len(found) == 2 and all(abs(o.disparity_px - 42.0) < 0.1 for o in found)
    apart = find_obstacles(disp, result.free, lines, (LineKind.OBSTACLE,) * 2, np.array([3.0, 1.0], np.float32),
                           result.ground_profile, params=VDisparityParams(obstacle_cluster_px=0.5))
    assert len(apart) == 4  # two clusters, each finding both boxes


def test_no_obstacle_lines_no_obstacles():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3)
    result = detect_vdisparity(disp)
    assert result.obstacles == ()
    assert find_obstacles(disp, result.free, np.zeros((0, 4), np.float32), (), np.zeros(0, np.float32),
                          result.ground_profile, params=VDisparityParams()) == ()


def test_obstacles_are_a_boxes_product_labelled_with_their_distance():
    from freepath.result import ProductKind

    disp, _, _ = _two_boxes()
    result = detect_vdisparity(disp, params=VDisparityParams(max_disparity_px=64.0, focal_px=500.0, baseline_m=0.3))
    (boxes,) = [p for p in result.products(None) if p.name == "obstacles"]
    assert boxes.kind is ProductKind.BOXES_2D and boxes.data.dtype == np.float32
    np.testing.assert_array_equal(boxes.data, [o.box_px for o in result.obstacles])
    assert boxes.labels == ("4.00 m", "7.00 m") and len(boxes.class_ids) == 2 and boxes.legend


# -- the HoughLinesP variant, registered as vdisparity_houghp ----------------------------------------------


@pytest.fixture
def houghp_registered():
    import freepath.detectors as registry

    added = HOUGHP_NAME not in registry.method_names()
    if added:  # until freepath.detectors registers it after vdisparity
        registry.register(houghp_method(registry.get_method("vdisparity")))
    yield registry.get_method(HOUGHP_NAME)
    if added:
        registry.unregister(HOUGHP_NAME)


def test_the_houghp_variant_is_vdisparity_with_the_other_line_finder(houghp_registered):
    import freepath
    from freepath.rig import Rig
    from workbench.commands._options import parse_methods

    entry, base = houghp_registered, freepath.get_method("vdisparity")
    assert entry.params_type is VDisparityHoughPParams and entry.params_type().line_finder is LineFinder.HOUGH_P
    assert base.params_type().line_finder is LineFinder.PEAKS  # the paper's, by default
    assert dict(entry.search_space) == dict(base.search_space) and entry.reference == base.reference
    rig = Rig(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
    settings = entry.settings_for_rig(rig)
    assert settings == params_for_rig_houghp(rig) and isinstance(settings, VDisparityHoughPParams)
    assert dataclasses.asdict(settings) == {**dataclasses.asdict(params_for_rig(rig)), "line_finder": LineFinder.HOUGH_P}
    disp, truth, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=SCENES["240x400"][4])
    result = freepath.detect(HOUGHP_NAME, disp)
    assert result.method == HOUGHP_NAME and _iou(result.free, truth) >= 0.94
    direct = detect_vdisparity(disp, params=VDisparityParams(line_finder=LineFinder.HOUGH_P))
    np.testing.assert_array_equal(result.lines, direct.lines)
    with pytest.raises(InvalidParameterError, match="VDisparityHoughPParams"):
        freepath.detect(HOUGHP_NAME, disp, params=VDisparityParams())
    specs = parse_methods(f"vdisparity,{HOUGHP_NAME},{HOUGHP_NAME}:denoise")
    assert [(s.base, s.denoise) for s in specs] == [("vdisparity", False), (HOUGHP_NAME, False), (HOUGHP_NAME, True)]


def test_obstacle_edges_on_odd_columns_and_widths_are_exact():
    disp, _, _ = _scene(240, 400, horizon=60, slope=0.3, boxes=[(51, 111, 200, 60), (201, 263, 200, 60)])
    result = detect_vdisparity(disp)
    near = sorted((o for o in result.obstacles if abs(o.disparity_px - 42.0) < 1.0), key=lambda o: o.box_px[0])
    assert [(o.box_px[0], o.box_px[2]) for o in near] == [(51.0, 111.0), (201.0, 263.0)]


@pytest.mark.parametrize("seed", range(5))
def test_runs_of_one_row_are_the_runs_of_a_two_d_row(seed):
    from freepath.detectors.vdisparity import _runs, _runs_1d

    rng = np.random.default_rng(seed)
    for _ in range(200):
        on = rng.random(int(rng.integers(0, 60))) < rng.random()
        gap = float(rng.integers(0, 6)) + float(rng.choice([0.0, 0.5]))
        _, first, last = _runs(on[None, :], gap)
        first_1d, last_1d = _runs_1d(on, gap)
        np.testing.assert_array_equal(first_1d, first)
        np.testing.assert_array_equal(last_1d, last)


def test_pick_peaks_matches_a_plain_greedy_argmax():
    # the reference: the largest cell left, its (wrapping, rho-mirrored) neighbourhood zeroed, repeatedly
    rng = np.random.default_rng(4)
    for _ in range(50):
        acc = rng.integers(0, 40, (int(rng.integers(5, 60)), int(rng.integers(5, 80))))
        threshold, rho_r, theta_r = int(rng.integers(1, 30)), int(rng.integers(0, 4)), int(rng.integers(0, 4))
        left, expected = np.where(acc >= threshold, acc, 0), []
        n_theta, n_rho = acc.shape
        while len(expected) < 64 and left.max() > 0:
            t, r = np.unravel_index(int(left.argmax()), left.shape)
            expected.append((t, r, left[t, r]))
            for shifted in range(t - theta_r, t + theta_r + 1):
                centre = r if 0 <= shifted < n_theta else n_rho - 1 - r
                left[shifted % n_theta, max(0, centre - rho_r) : centre + rho_r + 1] = 0
        peaks = pick_peaks(acc, threshold=threshold, rho_radius=rho_r, theta_radius=theta_r)
        assert peaks.tolist() == [list(map(int, p)) for p in expected]


def test_median_rebinarise_samples_only_where_a_line_crosses_the_image():
    # the samples cover each line's crossing of the image, whatever the line's angle
    binary = np.zeros((300, 60), bool)
    binary[:, 30] = True
    on, x, y = median_rebinarise(binary, np.array([30.0, 10.0]), np.array([0.0, math.radians(-80.0)]), size=3)
    assert on.shape[1] < 2 * math.hypot(300, 60)  # not the whole diagonal either side
    assert on[0].sum() == 300 and np.all(np.rint(x[0][on[0]]) == 30)

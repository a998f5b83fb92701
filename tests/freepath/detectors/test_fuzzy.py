"""The fuzzy detector: plane fits, memberships, Fuzzy Rule 1, bad input."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.fuzzy import FUZZY_SETS, SEARCH_SPACE, FuzzyParams, Memberships, Trapezoid, _fuzzy_rule, detect_fuzzy
from freepath.rig import rig_params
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
    scale = units.gradient_per_px(375)
    np.testing.assert_allclose(result.fits.a1, -0.327 * scale, rtol=1e-4)  # row axis up
    np.testing.assert_allclose(result.fits.a2, 0.05 * scale, rtol=1e-4)
    np.testing.assert_allclose(result.fits.r2, 1.0, atol=1e-4)  # sums are float32
    # a0 is the fitted disparity at each block's centre, in grey levels.
    row_c = (result.fits.row_edges[:-1] + result.fits.row_edges[1:] - 1) / 2
    col_c = np.arange(result.fits.a0.shape[1]) * 16 + 7.5
    expected = units.grey_per_px(375) * (40 + 0.327 * (row_c[:, None] - 300) + 0.05 * (col_c[None, :] - 600))
    np.testing.assert_allclose(result.fits.a0[1:, :-1], expected[1:, :-1], rtol=1e-4)


def test_ground_is_free_and_boxes_are_not():
    scene = ground_with_boxes(noise_px=0.2, rng=3)
    result = detect_fuzzy(scene.disparity)
    score = iou(result.free, scene.free, result.roi)
    assert score >= 0.95, score  # measured 0.977: the blocks straddling the box's borders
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
    assert iou(result.free, scene.free, result.roi) >= 0.94  # measured 0.965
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


# -- the paper's memberships, Fuzzy Rule 1 and its t-norm and co-norm, by hand ------------------------

#: Each default trapezoid of section 5.1 at its corners, between them and beyond: any corner moved changes
#: a value here (the midpoints of the sloping sides are 0.5 only for the paper's corners).
PAPER_MEMBERSHIPS = {
    "large": ([-0.1, 0.0, 0.3, 0.6, 0.8, 1.0, 1.01], [0, 0, 0.5, 1, 1, 1, 0]),  # 0, 0.6, 1, 1
    "medium": ([0.0, 0.15, 0.3, 0.6, 0.9, 0.95, 1.0], [0, 0.5, 1, 1, 1, 0.5, 0]),  # 0, 0.3, 0.9, 1
    "smooth": ([-6.0, -5.5, -4.75, -4.0, -2.0, -0.4, -0.2, 0.0, 0.5], [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0]),
    "very_smooth": ([-4.0, -3.5, -3.25, -3.0, -1.0, -0.2, -0.1, 0.0], [0, 0, 0.5, 1, 1, 1, 0.5, 0]),
    "small": ([-1.2, -1.1, -0.85, -0.6, 0.0, 0.6, 0.85, 1.1, 1.2], [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0]),
    "very_small": ([-0.9, -0.8, -0.55, -0.3, 0.0, 0.3, 0.55, 0.8, 0.9], [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0]),
}


@pytest.mark.parametrize("name", FUZZY_SETS)
def test_every_default_trapezoid_is_the_paper_s(name):
    x, expected = PAPER_MEMBERSHIPS[name]
    np.testing.assert_allclose(getattr(FuzzyParams(), name)(np.array(x)), expected, atol=1e-12)


def test_fuzzy_rule_1_is_three_products_joined_by_the_probabilistic_sum():
    # L M S VS Sm VSm, all different, so that every rule's three sets are pinned.
    mu = Memberships(*(np.array([v], np.float32) for v in (0.5, 0.8, 0.6, 1.0, 0.9, 0.4)))
    rules = (0.5 * 0.6 * 0.9, 0.8 * 0.6 * 0.4, 0.8 * 1.0 * 0.9)  # L S Sm, M S VSm, M VS Sm = 0.27, 0.192, 0.72
    expected = 1 - (1 - rules[0]) * (1 - rules[1]) * (1 - rules[2])  # 0.83485; max would give 0.72
    np.testing.assert_allclose(_fuzzy_rule(mu), [expected], rtol=1e-6)
    zero = Memberships(*(np.zeros(1, np.float32),) * 6)
    assert _fuzzy_rule(zero)[0] == 0.0


def _plane(row_grad: float, col_grad: float, shape=(240, 320)) -> np.ndarray:
    """A plane of `row_grad` grey levels per paper row (up) and `col_grad` per column, on the paper's grid."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    return (100.0 - row_grad * rows + col_grad * cols).astype(np.float32)


PAPER_GRID = PaperUnits(max_disparity_px=255.0)  # at 240 rows: 1 px = 1 grey level, 1 row = 1 paper row


def test_a_perfect_plane_gets_rule_1_s_first_product():
    # I = 1: large 1, medium 0; a1 = -0.1: smooth 0.25; a2 = 0.7: small 0.8. Certainty 1 x 0.25 x 0.8.
    result = detect_fuzzy(_plane(-0.1, 0.7), params=FuzzyParams(units=PAPER_GRID))
    inside = result.block_certainty[1:, :-1]  # away from the windows cut by the region's edges
    np.testing.assert_allclose(result.fits.a1[1:, :-1], -0.1, atol=1e-4)
    np.testing.assert_allclose(inside, 0.2, atol=1e-3)  # a min t-norm would give 0.25
    assert not result.free.any()  # 0.2 < 0.5


def test_all_three_rules_join_by_the_probabilistic_sum():
    # medium made 1 at I = 1, so that rules 2 and 3 fire: very smooth(-0.1) = 0.5, very small(0.7) = 0.2.
    params = FuzzyParams(units=PAPER_GRID, **Trapezoid(0.0, 0.3, 1.0, 1.0).as_fields("medium"))
    result = detect_fuzzy(_plane(-0.1, 0.7), params=params)
    rules = (0.25 * 0.8, 0.25 * 0.2, 0.5 * 0.8)  # L S Sm, M S VSm, M VS Sm
    expected = 1 - (1 - rules[0]) * (1 - rules[1]) * (1 - rules[2])  # 0.544: max 0.4, without rule 3 0.24
    np.testing.assert_allclose(result.block_certainty[1:, :-1], expected, atol=1e-3)
    assert result.free[-10:, :300].all()


def test_the_windows_read_only_the_region_of_interest():
    disp = _plane(-1.0, 0.0)
    garbage = disp.copy()
    garbage[:180] = np.random.default_rng(0).uniform(0, 300, (180, 320))  # rows above the bottom quarter
    a = detect_fuzzy(disp, params=FuzzyParams(units=PAPER_GRID))
    b = detect_fuzzy(garbage, params=FuzzyParams(units=PAPER_GRID))
    np.testing.assert_array_equal(a.block_certainty, b.block_certainty)
    np.testing.assert_array_equal(a.fits.a1, b.fits.a1)
    assert a.fits.row_edges[0] == 180 and b.certainty[180:].min() == 1.0


@pytest.mark.parametrize("num_disparities", [64, 128, 256])
@pytest.mark.parametrize("rows", [240, 480])
def test_with_a_rig_s_units_its_ground_is_at_minus_one_grey_level_per_paper_row(num_disparities, rows):
    params = rig_params(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=num_disparities).fuzzy
    ground = np.broadcast_to(0.08 * (np.arange(rows, dtype=np.float32)[:, None] - rows * 0.4), (rows, 400))
    result = detect_fuzzy(ground, params=params)
    np.testing.assert_allclose(result.fits.a1, -1.0, rtol=1e-3)
    assert result.free[result.roi].all() and np.all(result.certainty[result.roi] == 1.0)


# -- the search space tune reaches ---------------------------------------------------------------


def test_the_search_space_reaches_every_corner_the_paper_tuned():
    corners = {f"{name}_g{i}" for name in FUZZY_SETS for i in (1, 2, 3, 4)}
    fixed = {"large_g3", "large_g4", "smooth_g4", "very_smooth_g4"}  # ends of a domain, or the rule's sign
    assert corners - fixed <= set(SEARCH_SPACE)
    assert dict(freepath.get_method("fuzzy").search_space) == SEARCH_SPACE
    from workbench.commands.tune import search_space
    from workbench.store.params_file import tunable_fields

    tuned = {c.field for c in search_space("fuzzy")}
    assert corners - fixed <= tuned and tuned <= set(tunable_fields(FuzzyParams))


def test_every_combination_of_grid_values_keeps_each_trapezoid_ordered():
    defaults = FuzzyParams()
    for name in FUZZY_SETS:
        grids = [SEARCH_SPACE.get(f"{name}_g{i}", (getattr(defaults, f"{name}_g{i}"),)) for i in (1, 2, 3, 4)]
        assert all(max(low) <= min(high) for low, high in zip(grids, grids[1:])), name
        assert all(getattr(defaults, f"{name}_g{i}") in grid for i, grid in zip((1, 2, 3, 4), grids)), name
    for field, grid in SEARCH_SPACE.items():
        for value in grid:
            params = FuzzyParams(**{field: value})
            assert getattr(params, field) == value


def test_corners_out_of_order_are_refused_by_name():
    with pytest.raises(InvalidParameterError, match="smooth_g1 <= smooth_g2"):
        FuzzyParams(smooth_g2=-6.0)
    with pytest.raises(InvalidParameterError, match="small_g4"):
        FuzzyParams(small_g4=math.inf)
    assert FuzzyParams(**Trapezoid(-9, -8, -7, -6).as_fields("smooth")).smooth == Trapezoid(-9, -8, -7, -6)


def test_the_memberships_are_each_set_s_trapezoid():
    # the six sets are evaluated together; each must be its own trapezoid of its own input
    from freepath.detectors.fuzzy import PlaneFits, _memberships

    rng = np.random.default_rng(2)
    values = rng.uniform(-7.0, 2.0, (3, 6, 9)).astype(np.float32)
    values[:, 0, 0] = np.nan
    r2 = np.clip(values[0] / 7.0 + 0.8, 0.0, 1.0)
    fits = PlaneFits(a0=values[0], a1=values[1], a2=values[2] / 4.0, r2=r2, row_edges=np.arange(7), col_edges=np.arange(10))
    params = FuzzyParams(**Trapezoid(-6.0, -6.0, -1.0, 0.5).as_fields("smooth"))  # a step on one side
    mu = _memberships(fits, params)
    source = {"large": fits.r2, "medium": fits.r2, "smooth": fits.a1, "very_smooth": fits.a1,
              "small": fits.a2, "very_small": fits.a2}
    for name in FUZZY_SETS:
        expected = getattr(params, name)(source[name]).astype(np.float32)
        np.testing.assert_array_equal(getattr(mu, name), expected)
        assert getattr(mu, name).dtype == np.float32 and getattr(mu, name)[0, 0] == 0.0


@pytest.mark.parametrize("threshold", [0.0, 0.5])
def test_free_is_the_certainty_threshold_inside_and_outside_the_region(threshold):
    # free is computed over the region's rows only; above them the certainty is 0, free only at threshold 0
    scene = ground_with_boxes(boxes=())
    result = detect_fuzzy(scene.disparity, params=FuzzyParams(free_threshold=threshold))
    np.testing.assert_array_equal(result.free, result.certainty >= threshold)
    assert not result.roi.all() and result.free[~result.roi].all() == (threshold == 0.0)

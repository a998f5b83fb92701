"""The curb detector: NaN-aware median, step edges up and down, the ground beyond, the four tests, bad input,
the pixel-locking correction and settings in ground rows."""

from __future__ import annotations

import dataclasses
import functools
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import synthetic
from freepath.detectors.curb import CurbParams, detect_curb, median_filter
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.detectors.ransac import RansacParams
from freepath.roi import RegionOfInterest

from tests.freepath.scenes import easy_world_scene, ground_with_boxes, iou

# A wheelchair-height camera looking down (rows != cols so that axis swaps show); it sees the ground from 1 m.
RIG = synthetic.Rig(shape=(240, 320), focal_px=262.5, height_m=1.0, pitch_rad=0.35)
PARAMS = CurbParams.for_rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, max_distance_m=5.0)
INTERIOR = slice(2, -2)  # the outermost columns cannot hold an edge (their neighbours lie outside)


@functools.lru_cache(maxsize=None)
def _frame(forward_m: float | None, height_m: float) -> synthetic.Frame:
    world = synthetic.World() if forward_m is None else synthetic.World(step=synthetic.Step(forward_m, height_m))
    return synthetic.render(world, RIG, supersample=1)


def _disparity(frame: synthetic.Frame) -> np.ndarray:
    disparity = frame.disparity.copy()
    disparity[~np.isfinite(frame.depth_m)] = np.nan
    return disparity


def _first_from_bottom(mask: np.ndarray) -> np.ndarray:
    """Per column, the lowest row where `mask` is set (-1 where it never is)."""
    n_rows = mask.shape[0]
    return np.where(mask.any(axis=0), n_rows - 1 - np.argmax(mask[::-1], axis=0), -1)


# --------------------------------------------------------------- the median


def _brute_median(values: np.ndarray, window: int, quantum: float) -> np.ndarray:
    codes = np.clip(np.rint(values / quantum), -126, 126) * quantum
    half = window // 2
    out = np.full(values.shape, np.nan)
    for row, col in zip(*np.nonzero(np.isfinite(values))):  # reference only: a handful of pixels
        block = codes[max(0, row - half) : row + half + 1, max(0, col - half) : col + half + 1]
        block = np.sort(block[np.isfinite(block)])
        out[row, col] = block[(len(block) - 1) // 2]
    return out


def _rank_error(values: np.ndarray, filtered: np.ndarray, window: int, quantum: float) -> np.ndarray:
    """Per valid pixel, how many ranks `filtered` lies from the lower median of its window's quantised valid values.

    0 where it is the lower median's value (ties included); NaN where invalid. Asserts that it is one of the values.
    """
    codes = np.clip(np.rint(values / quantum), -126, 126) * quantum
    half = window // 2
    out = np.full(values.shape, np.nan)
    for row, col in zip(*np.nonzero(np.isfinite(values))):  # reference only
        block = codes[max(0, row - half) : row + half + 1, max(0, col - half) : col + half + 1]
        block = np.sort(block[np.isfinite(block)])
        middle = (len(block) - 1) // 2
        first = np.searchsorted(block, filtered[row, col], "left")
        last = np.searchsorted(block, filtered[row, col], "right") - 1
        assert first <= last, (row, col, filtered[row, col])  # a value of the window
        out[row, col] = max(0, first - middle) - max(0, middle - last)
    return out


@settings(max_examples=30, deadline=None)
@given(
    rows=st.integers(1, 24),
    cols=st.integers(1, 31),
    half=st.integers(0, 6),
    seed=st.integers(0, 2**16),
    nan_fraction=st.floats(0, 1),
    blob=st.booleans(),
)
def test_median_is_a_valid_value_within_its_rank_bound(rows, cols, half, seed, nan_fraction, blob):
    rng = np.random.default_rng(seed)
    values = rng.normal(0.0, 3.0, (rows, cols)).astype(np.float32)
    values[rng.random((rows, cols)) < nan_fraction] = np.nan
    if blob:  # an invalid region with a slanted edge splits the fills unevenly
        grid_r, grid_c = np.mgrid[0:rows, 0:cols]
        values[grid_r > 0.7 * grid_c + rows / 3] = np.nan
    window = 2 * half + 1
    filtered = median_filter(values, window_px=window, quantum_px=0.0625)
    np.testing.assert_array_equal(np.isnan(filtered), np.isnan(values))
    error = _rank_error(values.astype(np.float64), filtered, window, 0.0625)
    valid = np.isfinite(values)
    # Stated bound: at most (|e| + 1) / 2 ranks, |e| <= the window's side (one unmatched fill per row).
    assert np.all(np.abs(error[valid]) <= half + 1)
    # A window inside the map without invalid pixels holds no fill: exact.
    if rows > 2 * half and cols > 2 * half:
        inside = np.zeros_like(valid)
        inside[half : rows - half, half : cols - half] = True
        counts = np.lib.stride_tricks.sliding_window_view(valid, (window, window)).sum(axis=(2, 3))
        inside[half : rows - half, half : cols - half] &= counts == window * window
        assert np.all(error[inside] == 0)


def test_median_of_a_ground_with_many_invalid_pixels_is_nearly_exact():
    # A departure map as the detector filters it: noise, a step up and one down, 40 % invalid pixels and a blob.
    rng = np.random.default_rng(0)
    values = rng.normal(0.0, 0.05, (72, 96)).astype(np.float32)
    values[30:50, 20:60] += 0.5
    values[55:, 70:] -= 0.4
    values[rng.random(values.shape) < 0.4] = np.nan
    grid_r, grid_c = np.mgrid[0:72, 0:96]
    values[grid_r > 0.7 * grid_c + 30] = np.nan
    filtered = median_filter(values, window_px=21, quantum_px=0.0625)
    exact = _brute_median(values.astype(np.float64), 21, 0.0625)
    valid = np.isfinite(values)
    error = np.abs(filtered - exact)[valid]
    # Measured: 98.9 % exact, 0.23 % off by more than one quantum, at most 0.25 px (4 quanta; next to the steps).
    assert np.mean(error == 0) >= 0.97 and np.mean(error > 0.0625) <= 0.01
    assert np.all(np.abs(_rank_error(values.astype(np.float64), filtered, 21, 0.0625)[valid]) <= 11)


@pytest.mark.parametrize("nan_fraction", [0.0, 0.3, 0.9])
def test_one_median_run_whatever_the_share_of_invalid_pixels(nan_fraction, monkeypatch):
    # The cost must not grow with the invalid pixels: one cv2.medianBlur per detection, no fallback per window.
    scene = ground_with_boxes(shape=(150, 210), horizon_row=20.0, boxes=((60, 40, 110, 90),), rng=1)
    disparity = scene.disparity.copy()
    disparity[np.random.default_rng(2).random(disparity.shape) < nan_fraction] = np.nan
    calls = []
    median_blur = cv2.medianBlur
    monkeypatch.setattr(cv2, "medianBlur", lambda *args: calls.append(args[0].shape) or median_blur(*args))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_curb(disparity, params=CurbParams(min_disparity_px=0.0))
    assert result.plane.found and len(calls) == 1


def test_median_resolution_and_range():
    values = np.full((9, 11), 0.3, dtype=np.float32)
    values[4, 5] = 100.0  # beyond the range: clipped, and outvoted anyway
    filtered = median_filter(values, window_px=5, quantum_px=0.125)
    np.testing.assert_array_equal(filtered, np.float32(0.25))  # 0.3 to the nearest 1/8, error <= quantum / 2
    assert median_filter(values, window_px=1, quantum_px=0.125)[4, 5] == pytest.approx(126 * 0.125)


def test_window_scales_with_the_rows():
    params = CurbParams()
    assert [params.window_px(n) for n in (240, 375, 480, 24)] == [21, 33, 43, 3]


# ------------------------------------------------------------------ steps


@pytest.mark.parametrize("height_m", [0.10, 0.15, -0.10, -0.15])
@pytest.mark.parametrize("forward_m", [2.0, 3.0, 4.0])
def test_a_step_is_found_at_its_row(forward_m, height_m):
    frame = _frame(forward_m, height_m)
    result = detect_curb(_disparity(frame), params=PARAMS)
    not_free = ~frame.free & np.isfinite(frame.depth_m)
    true_row = _first_from_bottom(not_free)[INTERIOR]
    found_row = _first_from_bottom(result.edges)[INTERIOR]
    # Stated tolerance: the lowest edge of each column within 2 rows of the step's first row.
    assert np.all(np.abs(found_row - true_row) <= 2), (found_row.min(), found_row.max(), true_row.min(), true_row.max())
    # Beyond the step (past the tolerance) nothing is free; before it (likewise) everything is.
    rows = np.arange(RIG.shape[0])[:, None]
    beyond = not_free[:, INTERIOR] & (rows < true_row - 2)
    assert not result.free[:, INTERIOR][beyond].any() and result.blocked[:, INTERIOR][beyond].all()
    before = frame.free[:, INTERIOR] & (rows > true_row + 2)
    assert result.free[:, INTERIOR][before].all()


def test_flat_ground_has_no_edge_and_is_free():
    frame = _frame(None, 0.0)
    result = detect_curb(_disparity(frame), params=PARAMS)
    assert not result.edges.any() and not result.blocked.any()
    assert result.free[frame.free].all()
    assert np.nanmax(result.gradient) < 0.1 * np.hypot(result.plane.plane.a, result.plane.plane.b)


def test_a_distant_step_fails_the_near_camera_test():
    frame = _frame(3.0, 0.15)
    near = detect_curb(_disparity(frame), params=CurbParams.for_rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, max_distance_m=2.5))
    assert not near.edges.any()


def test_saturated_pixels_are_no_edge():
    frame = _frame(3.0, 0.12)
    disparity = _disparity(frame)
    image = np.full(RIG.shape, 120, dtype=np.uint8)
    image[:, :160] = 255  # the left half is saturated
    result = detect_curb(disparity, params=PARAMS, image=image)
    assert not result.edges[:, :160].any() and result.edges[:, 162:-2].any(axis=0).all()
    assert detect_curb(disparity, params=PARAMS).edges[:, 2:160].any(axis=0).all()
    dim = CurbParams.for_rig(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, saturation_level=100)
    assert not detect_curb(disparity, params=dim, image=image).edges.any()


def test_edges_next_to_invalid_pixels_are_dropped():
    frame = _frame(3.0, 0.12)
    disparity = _disparity(frame)
    clean = detect_curb(disparity, params=PARAMS)
    holed = disparity.copy()
    hole = (slice(None), slice(100, 104))
    holed[hole] = np.nan
    result = detect_curb(holed, params=PARAMS)
    assert not result.edges[:, 99:105].any() and clean.edges[:, 99:105].any()
    assert not result.free[hole].any() and np.all(result.certainty[hole] == 0)


def test_boxes_block_their_columns_above_their_foot():
    scene = ground_with_boxes(shape=(200, 300), horizon_row=30.0, boxes=((90, 120, 150, 180),))
    result = detect_curb(scene.disparity, params=CurbParams(min_disparity_px=0.0))
    foot = _first_from_bottom(result.edges)[130:170]
    assert np.all(np.abs(foot - 149) <= 2)
    assert not result.free[:147, 130:170].any() and result.free[152:, 130:170].all()


def test_the_easy_world_is_free_through_the_whole_chain():
    frame, disparity, params, region = easy_world_scene("curb")
    result = freepath.detect("curb", disparity, params=params, image=frame.left)
    # IoU over the bottom quarter, measured 0.970 (0.890 with a 1/16 px median and no pixel-locking correction):
    # the ground behind the near box is blocked by design (not free beyond the first edge of its column), which the
    # ground truth counts free.
    assert iou(result.free, frame.free, region) >= 0.94
    box_face = (frame.labels == synthetic.Label.NOT_FREE) & (frame.depth_m < 3.2) & region
    assert result.free[box_face].mean() < 0.05


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "disparity, match",
    [
        (np.zeros((0, 4), np.float32), "at least"),
        (np.zeros((2, 40), np.float32), "at least"),
        (np.zeros((3, 4, 5), np.float32), "2-D"),
        (np.array([["a", "b", "c"]] * 3), "dtype"),
    ],
)
def test_bad_input_names_the_argument(disparity, match):
    with pytest.raises(InvalidInputError, match=match):
        detect_curb(disparity)


def test_bad_companions_are_refused():
    scene = ground_with_boxes(shape=(60, 90), horizon_row=10.0, boxes=())
    with pytest.raises(InvalidInputError, match="image"):
        detect_curb(scene.disparity, image=np.zeros((61, 90), np.uint8))
    with pytest.raises(InvalidParameterError, match="params"):
        detect_curb(scene.disparity, params=RansacParams())
    with pytest.raises(InvalidParameterError, match="window_px"):
        median_filter(scene.disparity, window_px=4)
    with pytest.raises(InvalidInputError, match="values"):
        median_filter(np.zeros(5), window_px=3)


@pytest.mark.parametrize(
    "field, value",
    [
        ("window_paper_px", 0),
        ("median_quantum_paper_rows", 0.0),
        ("edge_threshold", 0.0),
        ("near_ground_paper_rows", -1.0),
        ("near_ground_px", 0.0),
        ("min_disparity_px", -1.0),
        ("saturation_level", 256),
        ("pixel_locking", 1),
        ("pixel_locking_bins", 0),
        ("plane", None),
        ("roi", "whole_image"),
    ],
)
def test_params_are_checked(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        CurbParams(**{field: value})


def test_all_invalid_gives_nothing_free_with_a_warning():
    with pytest.warns(FreepathWarning):
        result = detect_curb(np.full((50, 70), np.nan, np.float32))
    assert not result.free.any() and not result.edges.any() and not result.plane.found


def test_the_roi_bounds_the_free_path():
    scene = ground_with_boxes(shape=(160, 240), horizon_row=20.0, boxes=())
    result = detect_curb(scene.disparity, params=CurbParams(roi=RegionOfInterest.BOTTOM_QUARTER))
    assert result.free[120:].all() and not result.free[:120].any()


# ----------------------------------------------------------------- invariants


@settings(max_examples=30, deadline=None)
@given(
    rows=st.integers(3, 60),
    cols=st.integers(3, 90),
    seed=st.integers(0, 2**16),
    nan_fraction=st.floats(0, 1),
    slope=st.floats(-0.5, 0.5),
    with_image=st.booleans(),
)
def test_result_shapes_and_ranges(rows, cols, seed, nan_fraction, slope, with_image):
    rng = np.random.default_rng(seed)
    grid = np.arange(rows, dtype=np.float32)[:, None]
    disparity = (slope * grid + 5.0 + rng.normal(0, 1.0, (rows, cols))).astype(np.float32)
    disparity[rng.random((rows, cols)) < nan_fraction] = np.nan
    image = rng.integers(0, 256, (rows, cols), dtype=np.uint8) if with_image else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        result = detect_curb(disparity, image=image, rng=seed)
    for name in ("certainty", "free", "roi", "edges", "blocked", "gradient", "departure", "filtered_departure"):
        assert getattr(result, name).shape == (rows, cols), name
    assert result.certainty.dtype == np.float32 and result.edges.dtype == bool
    assert np.all((result.certainty >= 0) & (result.certainty <= 1))
    np.testing.assert_array_equal(result.free, result.certainty >= 0.5)
    valid = np.isfinite(disparity)
    assert not result.free[~valid].any() and not result.edges[~valid].any()
    assert not (result.free & result.blocked).any() and not (result.edges & ~result.blocked).any()
    # Blocked runs from each column's lowest edge to the top.
    assert not (result.blocked[1:] & ~result.blocked[:-1]).any()
    if image is not None:
        assert not result.edges[image == 255].any()


# ------------------------------------------------------- paper resolution


def test_median_is_exact_without_invalid_pixels_but_in_the_corners():
    # Without invalid pixels only the pad is filled, with periodic fills that balance every window but the corners'.
    rng = np.random.default_rng(7)
    values = rng.normal(0.0, 3.0, (47, 61)).astype(np.float32)
    for window in (3, 7, 13, 21):
        half = window // 2
        filtered = median_filter(values, window_px=window, quantum_px=0.0625)
        exact = _brute_median(values.astype(np.float64), window, 0.0625).astype(np.float32)
        corners = np.zeros(values.shape, dtype=bool)
        for rows in (slice(0, half), slice(47 - half, 47)):
            for cols in (slice(0, half), slice(61 - half, 61)):
                corners[rows, cols] = True
        np.testing.assert_array_equal(filtered[~corners], exact[~corners])
        error = _rank_error(values.astype(np.float64), filtered, window, 0.0625)
        assert np.all(np.abs(error[corners]) <= 1)  # measured: 33 of the 400 corner pixels one rank off at 21


RIG_480 = synthetic.Rig(shape=(480, 640), focal_px=525.0, height_m=1.0, pitch_rad=0.35)


@functools.lru_cache(maxsize=None)
def _frame_480(forward_m: float, height_m: float) -> synthetic.Frame:
    return synthetic.render(synthetic.World(step=synthetic.Step(forward_m, height_m)), RIG_480, supersample=1)


@pytest.mark.parametrize("paper_resolution", [True, False])
@pytest.mark.parametrize("forward_m, height_m", [(2.0, 0.10), (4.0, -0.15)])
def test_a_step_is_found_on_a_larger_map_at_paper_resolution(forward_m, height_m, paper_resolution):
    frame = _frame_480(forward_m, height_m)
    params = CurbParams.for_rig(focal_px=RIG_480.focal_px, baseline_m=RIG_480.baseline_m, paper_resolution=paper_resolution)
    result = detect_curb(_disparity(frame), params=params)
    assert result.filter_shape == ((240, 320) if paper_resolution else (480, 640))
    assert result.window_px == (21 if paper_resolution else 43)
    not_free = ~frame.free & np.isfinite(frame.depth_m)
    interior = slice(4, -4)
    true_row = _first_from_bottom(not_free)[interior]
    found_row = _first_from_bottom(result.edges)[interior]
    # Stated tolerance: 2 rows of the paper's 240-row map, 4 px here.
    assert np.all(np.abs(found_row - true_row) <= 4), (found_row.min(), found_row.max(), true_row.min(), true_row.max())
    rows = np.arange(RIG_480.shape[0])[:, None]
    beyond = not_free[:, interior] & (rows < true_row - 4)
    assert not result.free[:, interior][beyond].any()
    before = frame.free[:, interior] & (rows > true_row + 4)
    assert result.free[:, interior][before].all()
    # Filtered from the first row where the ground reaches the near-camera test: NaN above, and where invalid.
    first = _first_near_row(result, params)
    assert 0 < first < 480 - 100
    for name in ("filtered_departure", "gradient"):
        values = getattr(result, name)
        assert np.isnan(values[:first]).all()
        np.testing.assert_array_equal(np.isnan(values[first:]), np.isnan(result.departure[first:]))


def _first_near_row(result, params: CurbParams) -> int:
    """The first row where the fitted ground reaches `params.min_disparity_px` in some column."""
    a, b, c = result.plane.plane
    rows, cols = np.mgrid[0 : result.departure.shape[0], 0 : result.departure.shape[1]]
    return int(np.argmax((a * cols + b * rows + c >= params.min_disparity_px).any(axis=1)))


def test_the_filter_runs_from_the_first_row_that_can_hold_an_edge():
    # Above that row test 3 fails everywhere; below it, the filtered map is the whole map's filtered map.
    frame = _frame_480(2.0, 0.10)
    params = CurbParams.for_rig(focal_px=RIG_480.focal_px, baseline_m=RIG_480.baseline_m, paper_resolution=False)
    result = detect_curb(_disparity(frame), params=params)
    first = _first_near_row(result, params)
    whole = median_filter(result.departure, window_px=result.window_px, quantum_px=result.median_quantum_px)
    np.testing.assert_array_equal(result.filtered_departure[first:], whole[first:])
    assert not result.edges[:first].any() and result.edges[first:].any()
    assert np.isnan(result.filtered_departure[:first]).all()


def test_negative_and_infinite_disparities_count_as_invalid():
    frame = _frame(3.0, 0.12)
    disparity = _disparity(frame)
    marked = disparity.copy()
    marked[100:110, 50:60] = -1.0
    marked[120:125, 200:230] = np.inf
    holed = disparity.copy()
    holed[100:110, 50:60] = np.nan
    holed[120:125, 200:230] = np.nan
    result, expected = detect_curb(marked, params=PARAMS), detect_curb(holed, params=PARAMS)
    for name in ("certainty", "edges", "blocked", "departure", "filtered_departure"):
        np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), err_msg=name)
    assert marked[100, 50] == -1.0  # the input is left alone


def test_paper_resolution_is_checked_and_leaves_small_maps_alone():
    with pytest.raises(InvalidParameterError, match="paper_resolution"):
        CurbParams(paper_resolution=1)
    assert CurbParams().filter_shape((240, 320)) == (240, 320)
    assert CurbParams().filter_shape((375, 1242)) == (240, 795)
    assert CurbParams(paper_resolution=False).filter_shape((375, 1242)) == (375, 1242)


# ------------------------------------------------- pixel locking, ground rows


def _locked(true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`true` as a matcher biased towards whole pixels sees it: a sawtooth of the fractional part, 1/16 px steps."""
    frac = true - np.floor(true)
    bias = np.where(frac < 0.5, -0.4 * frac, 0.4 * (1.0 - frac))  # jumps 0.4 px at every half pixel
    return (np.round((true + bias + rng.normal(0.0, 0.05, true.shape)) * 16) / 16).astype(np.float32)


def test_the_pixel_locking_bias_is_measured_per_class_of_the_fraction():
    frame = _frame(3.0, 0.12)
    true = _disparity(frame)
    measured = _locked(true, np.random.default_rng(1))
    result = detect_curb(measured, params=PARAMS)
    plain = detect_curb(measured, params=dataclasses.replace(PARAMS, pixel_locking=False))
    assert result.pixel_locking.shape == (16,) and not plain.pixel_locking.any()
    # Against the matcher's actual error on the ground: the median of (measured - true) per class of the fraction.
    ground = frame.free & np.isfinite(true)
    classes = np.floor((measured[ground] % 1.0) * 16).astype(int)
    error = (measured - true)[ground]
    counts = np.bincount(classes, minlength=16)
    actual = np.array([np.median(error[classes == k]) if counts[k] >= 50 else np.nan for k in range(16)])
    well_sampled = np.isfinite(actual)
    assert well_sampled.sum() >= 8
    np.testing.assert_allclose(result.pixel_locking[well_sampled], actual[well_sampled], atol=0.03)
    corrected = measured[ground] - result.pixel_locking[classes]
    # RMS error against the truth, measured 0.083 px after, 0.126 before (what is left varies within a class)
    assert np.sqrt(np.mean((corrected - true[ground]) ** 2)) < 0.75 * np.sqrt(np.mean(error**2))
    assert np.nanstd(result.departure[ground]) < 0.75 * np.nanstd(plain.departure[ground])
    assert result.free[ground].all()


def test_flat_ground_through_the_matcher_is_free_at_the_papers_size():
    # At 240 rows the matcher's sawtooth jumps (about 0.3 px) are steps that the median keeps; the correction removes
    # them. Measured: 97 % free (11 % without the correction; 22 % before it and the settings in ground rows).
    rig = synthetic.Rig(shape=(240, 320), focal_px=262.5)
    frame = synthetic.render(synthetic.World(), rig)
    disparity = freepath.compute_disparity(frame.left, frame.right, params=freepath.StereoParams(num_disparities=64))
    params = freepath.rig_params(
        focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m, num_disparities=64
    ).curb
    result = detect_curb(disparity, params=params, image=frame.left)
    ground = frame.free & np.isfinite(disparity)
    assert result.free[ground].mean() >= 0.9


def test_the_median_resolves_a_fraction_of_the_grounds_gradient():
    # A flat ground of 0.026 px per row (a 4 cm baseline at 1.5 m): one step of 1/16 px in the filtered map is
    # 1.2 times the ground's gradient, above the edge threshold; the default quantum is a quarter of a ground row.
    rig = synthetic.Rig(shape=(240, 320), focal_px=262.5, baseline_m=0.04, height_m=1.5, pitch_rad=0.2)
    frame = synthetic.render(synthetic.World(), rig, supersample=1)
    true = frame.disparity.copy()
    true[~np.isfinite(frame.depth_m)] = np.nan
    measured = (np.round((true + np.random.default_rng(2).normal(0.0, 0.1, true.shape)) * 16) / 16).astype(np.float32)
    params = freepath.rig_params(
        focal_px=rig.focal_px, baseline_m=0.04, height_m=1.5, num_disparities=64, pitch_rad=0.2
    ).curb
    result = detect_curb(measured, params=params)
    assert not result.edges.any() and not result.blocked.any()
    ground_row = result.near_ground_px / params.near_ground_paper_rows
    assert result.median_quantum_px == pytest.approx(0.25 * ground_row)
    coarse = detect_curb(measured, params=dataclasses.replace(params, median_quantum_paper_rows=(1 / 16) / ground_row))
    assert coarse.median_quantum_px == pytest.approx(1 / 16) and coarse.edges.any()


def test_the_tolerance_is_in_ground_rows_at_any_size():
    # The same scene at 240 and 480 rows (same field of view): the ground gains the same disparity per pixel row, so
    # a ground row (that gain over one paper row, H / 240 pixel rows) doubles, and the tolerance with it.
    small = detect_curb(_disparity(_frame(3.0, 0.12)), params=PARAMS)
    params_480 = CurbParams.for_rig(focal_px=RIG_480.focal_px, baseline_m=RIG_480.baseline_m)
    large = detect_curb(_disparity(_frame_480(3.0, 0.12)), params=params_480)
    assert large.near_ground_px / small.near_ground_px == pytest.approx(2.0, rel=0.02)
    assert large.median_quantum_px / small.median_quantum_px == pytest.approx(2.0, rel=0.02)
    fixed = detect_curb(_disparity(_frame(3.0, 0.12)), params=dataclasses.replace(PARAMS, near_ground_px=2.5))
    assert fixed.near_ground_px == 2.5 and fixed.median_quantum_px >= 2.5 / 125


@settings(max_examples=20, deadline=None)
@given(slope=st.floats(0.05, 0.4), scale=st.floats(0.5, 4.0), seed=st.integers(0, 2**16))
def test_scaling_the_disparity_scales_the_tolerances_and_keeps_the_answer(slope, scale, seed):
    # A k times longer baseline multiplies every disparity by k: the tolerance and the quantum follow, the answer stays.
    # The plane fit's own pixel tolerances are scaled with it, so that both fits keep the same inliers.
    scene = ground_with_boxes(
        shape=(150, 210), slope_px_per_row=slope, horizon_row=20.0, boxes=((60, 40, 110, 90),), noise_px=0.05, rng=seed
    )
    plane = RansacParams()
    params = CurbParams(min_disparity_px=0.0, pixel_locking=False, plane=plane)
    scaled_plane = dataclasses.replace(
        plane,
        inlier_tolerance_px=plane.inlier_tolerance_px * scale,
        min_row_gradient_px=plane.min_row_gradient_px * scale,
    )
    base = detect_curb(scene.disparity, params=params)
    scaled = detect_curb(scene.disparity * np.float32(scale), params=dataclasses.replace(params, plane=scaled_plane))
    assert scaled.near_ground_px / base.near_ground_px == pytest.approx(scale, rel=1e-3)
    assert scaled.median_quantum_px / base.median_quantum_px == pytest.approx(scale, rel=1e-3)
    for result in (base, scaled):  # in ground rows, both the same
        gradient = np.hypot(result.plane.plane.a, result.plane.plane.b)
        assert result.near_ground_px / gradient == pytest.approx(params.near_ground_paper_rows * 150 / 240)
        assert result.median_quantum_px / gradient == pytest.approx(params.median_quantum_paper_rows * 150 / 240)
    assert np.mean(scaled.free == base.free) >= 0.999 and np.mean(scaled.edges == base.edges) >= 0.999

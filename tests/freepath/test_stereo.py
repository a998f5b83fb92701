"""Tests of freepath.stereo: rectification, disparity and its quality measure."""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.stereo import (
    FAST_ROWS, DisparitySetting, Matcher, RectificationMaps, SgbmMode, StereoCalibration, StereoParams, StereoPreset,
    bad_pixel_fraction, compute_disparity, plain_sgbm_disparity, preset_params, rectification_maps, rectify,
    reduce_pair, upsample_disparity,
)
from tests.conftest import data_path

# Bad-pixel fractions (> 2 px, invalid counted wrong) measured when the
# defaults were tuned; the bounds leave a small margin so that a regression shows.
ALOE_DEFAULT_MEASURED, ALOE_PLAIN_MEASURED, ALOE_RAW_MEASURED = 0.0620, 0.3175, 0.3201
MOTORCYCLE_DEFAULT_MEASURED, MOTORCYCLE_PLAIN_MEASURED, MOTORCYCLE_RAW_MEASURED = 0.0742, 0.1784, 0.1854
# The FAST preset's, its map upsampled to full size (nearest).
ALOE_FAST_MEASURED, MOTORCYCLE_FAST_MEASURED = 0.1708, 0.0979
MARGIN = 0.01


def _texture(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """Random grey texture, slightly blurred so that sub-pixel fits behave."""
    noise = rng.integers(0, 256, (rows, cols)).astype(np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 1.0)


def _shifted_pair(rows: int, cols: int, shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Left/right pair of a fronto-parallel plane at disparity `shift`:
    left(row, col) = right(row, col - shift)."""
    texture = _texture(np.random.default_rng(seed), rows, cols + shift)
    return texture[:, :cols].copy(), texture[:, shift : shift + cols].copy()


def _occlusion_scene(seed: int = 1):
    """A textured square at disparity 12 before a background at disparity 4.

    Returns left, right, the exact left disparity, and the mask of the left
    pixels the right camera cannot see (the background strip left of the square).
    """
    rows, cols, background, foreground = 96, 200, 4, 12
    top, bottom, first, last = 20, 70, 80, 130  # square in right-image columns [first, last)
    rng = np.random.default_rng(seed)
    back, front = _texture(rng, rows, cols + background), _texture(rng, rows, cols)
    row, col = np.mgrid[0:rows, 0:cols]
    in_rows = (row >= top) & (row < bottom)
    square_right = in_rows & (col >= first) & (col < last)
    square_left = in_rows & (col >= first + foreground) & (col < last + foreground)
    # back is indexed in left columns: left background col c is right col c - 4.
    right = np.where(square_right, front, back[:, background : background + cols])
    left = np.where(square_left, front[row, np.clip(col - foreground, 0, None)], back[row, col])
    truth = np.where(square_left, foreground, background).astype(np.float32)
    occluded = in_rows & (col >= first + background) & (col < first + foreground)
    return left, right, truth, occluded


# --------------------------------------------------------------------------
# Quality on real data
# --------------------------------------------------------------------------


def _both_fractions(left, right, truth, num_disparities):
    params = StereoParams(num_disparities=num_disparities)
    default = bad_pixel_fraction(compute_disparity(left, right, params=params), truth)
    plain = bad_pixel_fraction(plain_sgbm_disparity(left, right, num_disparities=num_disparities), truth)
    return default, plain


def _raw_fraction(left, right, truth, num_disparities):
    raw = compute_disparity(left, right, params=StereoParams.raw(num_disparities=num_disparities))
    return bad_pixel_fraction(raw, truth)


def _fast_fraction(left, right, truth, num_disparities):
    params, rows = preset_params(StereoPreset.FAST, image_rows=left.shape[0], num_disparities=num_disparities)
    small_left, small_right, _ = reduce_pair(left, right, rows=rows)
    small = compute_disparity(small_left, small_right, params=params)
    return bad_pixel_fraction(upsample_disparity(small, shape=truth.shape), truth)


def test_aloe_default_beats_plain_sgbm():
    folder = data_path("middlebury_aloe")
    left = cv2.imread(str(folder / "aloeL.jpg"))
    right = cv2.imread(str(folder / "aloeR.jpg"))
    truth = cv2.imread(str(folder / "aloeGT.png"), cv2.IMREAD_UNCHANGED)
    assert left.shape == (1110, 1282, 3) and truth.shape == (1110, 1282)
    # Ground truth reaches 211 px: 256 disparities cover it.
    default, plain = _both_fractions(left, right, truth, 256)
    raw = _raw_fraction(left, right, truth, 256)
    print(f"\nAloe bad>2px: default {default:.4f}, plain SGBM {plain:.4f}, raw {raw:.4f}")
    assert default < plain
    assert default <= ALOE_DEFAULT_MEASURED + MARGIN
    assert plain == pytest.approx(ALOE_PLAIN_MEASURED, abs=MARGIN)
    assert raw == pytest.approx(ALOE_RAW_MEASURED, abs=MARGIN)  # the papers' noisy setting: as bad as plain SGBM
    fast = _fast_fraction(left, right, truth, 256)
    print(f"Aloe bad>2px: FAST (240 rows, upsampled) {fast:.4f}")
    assert default < fast < plain
    assert fast == pytest.approx(ALOE_FAST_MEASURED, abs=MARGIN)


def test_motorcycle_default_beats_plain_sgbm():
    skimage_data = pytest.importorskip("skimage.data")
    left_rgb, right_rgb, truth = skimage_data.stereo_motorcycle()
    assert left_rgb.shape == (500, 741, 3) and truth.shape == (500, 741)
    assert np.nanmax(truth[np.isfinite(truth)]) < 64  # 64 disparities cover it
    left, right = left_rgb[..., ::-1], right_rgb[..., ::-1]  # RGB -> BGR
    default, plain = _both_fractions(left, right, truth, 64)
    raw = _raw_fraction(left, right, truth, 64)
    print(f"\nMotorcycle bad>2px: default {default:.4f}, plain SGBM {plain:.4f}, raw {raw:.4f}")
    assert default < plain
    assert default <= MOTORCYCLE_DEFAULT_MEASURED + MARGIN
    assert plain == pytest.approx(MOTORCYCLE_PLAIN_MEASURED, abs=MARGIN)
    assert raw == pytest.approx(MOTORCYCLE_RAW_MEASURED, abs=MARGIN)
    fast = _fast_fraction(left, right, truth, 64)
    print(f"Motorcycle bad>2px: FAST (240 rows, upsampled) {fast:.4f}")
    assert default < fast < plain
    assert fast == pytest.approx(MOTORCYCLE_FAST_MEASURED, abs=MARGIN)


# --------------------------------------------------------------------------
# Exactly known synthetic scenes
# --------------------------------------------------------------------------


@pytest.mark.parametrize("matcher", [Matcher.SGBM, Matcher.BM])
def test_constant_shift_gives_that_disparity(matcher):
    left, right = _shifted_pair(90, 170, 7)
    disparity = compute_disparity(left, right, params=StereoParams(matcher=matcher, num_disparities=32))
    assert disparity.shape == (90, 170) and disparity.dtype == np.float32
    assert np.mean(np.abs(disparity - 7) <= 0.25) >= 0.95


def test_plain_sgbm_constant_shift_and_blind_border():
    left, right = _shifted_pair(90, 170, 7)
    disparity = plain_sgbm_disparity(left, right, num_disparities=32)
    assert np.isnan(disparity[:, :32]).all()  # the matcher cannot see this border
    assert np.mean(np.abs(disparity[:, 40:] - 7) <= 0.25) >= 0.98


def test_unpadded_unfilled_border_is_nan():
    left, right = _shifted_pair(90, 170, 7)
    params = StereoParams(num_disparities=32, pad_border=False, fill_holes=False, median_size=1)
    disparity = compute_disparity(left, right, params=params)
    assert np.isnan(disparity[:, :32]).all()
    assert np.mean(np.abs(disparity[:, 40:] - 7) <= 0.25) >= 0.98
    # The right image's disparity is blind from column 170 - 32 = 138 on: left
    # pixels matching there (columns >= 145) are kept unchecked, not dropped.
    assert np.mean(np.abs(disparity[:, 146:] - 7) <= 0.5) >= 0.95


def test_padded_border_is_matched_without_filling():
    left, right = _shifted_pair(90, 170, 7)
    params = StereoParams(num_disparities=32, fill_holes=False, median_size=1)
    disparity = compute_disparity(left, right, params=params)
    # Columns 7..31 have their match inside the right image.
    assert np.mean(np.abs(disparity[:, 10:32] - 7) <= 0.25) >= 0.95


def test_occlusion_is_rejected_then_filled_with_background():
    left, right, truth, occluded = _occlusion_scene()
    params = StereoParams(num_disparities=32)
    disparity = compute_disparity(left, right, params=params)
    assert np.mean(np.abs(disparity - truth) <= 1) >= 0.97
    assert np.mean(np.abs(disparity - truth)[occluded] <= 1) >= 0.85
    checked = compute_disparity(left, right, params=dataclasses.replace(params, fill_holes=False, median_size=1))
    assert np.isnan(checked[occluded]).mean() >= 0.8  # the left-right check finds the occlusion
    unchecked = compute_disparity(
        left, right, params=dataclasses.replace(params, left_right_check=False, fill_holes=False, median_size=1)
    )
    assert np.isnan(unchecked[occluded]).mean() < np.isnan(checked[occluded]).mean()


@pytest.mark.parametrize("matcher", [Matcher.SGBM, Matcher.BM])
def test_raw_is_one_run_of_the_matcher_without_any_filter(matcher):
    left, right, _, _ = _occlusion_scene()
    params = StereoParams.raw(matcher=matcher, num_disparities=32, block_size=7)
    assert (params.matcher, params.num_disparities, params.block_size) == (matcher, 32, 7)
    if matcher is Matcher.BM:
        opencv = cv2.StereoBM_create(32, 7)
        opencv.setPreFilterCap(params.pre_filter_cap)
        opencv.setDisp12MaxDiff(-1)
    else:
        p1, p2 = params.penalties
        opencv = cv2.StereoSGBM_create(minDisparity=0, numDisparities=32, blockSize=7, P1=p1, P2=p2,
                                       preFilterCap=params.pre_filter_cap, mode=params.mode.value)
    opencv.setUniquenessRatio(0)
    opencv.setSpeckleWindowSize(0)
    fixed = opencv.compute(left, right)
    expected = np.where(fixed < 0, np.float32(np.nan), fixed.astype(np.float32) / 16)
    np.testing.assert_array_equal(compute_disparity(left, right, params=params), expected)


def test_raw_keeps_the_noise_the_filters_remove():
    left, right, truth, occluded = _occlusion_scene()
    raw = compute_disparity(left, right, params=StereoParams.raw(num_disparities=32))
    filtered = compute_disparity(left, right, params=StereoParams(num_disparities=32))
    assert np.isnan(raw[:, :32]).all()  # the border the matcher cannot see: not padded, not filled
    assert not np.isnan(filtered).any()
    assert np.mean(np.abs(raw - truth)[occluded] <= 1) < np.mean(np.abs(filtered - truth)[occluded] <= 1)


def test_the_named_settings():
    assert StereoParams.of(DisparitySetting.FILTERED, num_disparities=64) == StereoParams(num_disparities=64)
    raw = StereoParams.of(DisparitySetting.RAW, matcher=Matcher.BM)
    assert raw == StereoParams.raw(matcher=Matcher.BM)
    assert not (raw.pad_border or raw.left_right_check or raw.fill_holes)
    assert (raw.median_size, raw.guided_radius_px, raw.uniqueness_ratio, raw.speckle_window_size) == (1, 0, 0, 0)
    assert {s.value for s in DisparitySetting} == {"filtered", "raw"}
    with pytest.raises(InvalidParameterError, match="median_size") as info:
        StereoParams.raw(median_size=5)  # a filter cannot be switched back on
    assert info.value.name == "median_size"
    with pytest.raises(InvalidParameterError, match="setting"):
        StereoParams.of("raw")
    with pytest.raises(InvalidParameterError, match="num_disparities"):
        StereoParams.raw(num_disparities=20)


def test_guided_filter_keeps_a_plane_and_the_range():
    left, right = _shifted_pair(90, 170, 7)
    params = StereoParams(num_disparities=32, guided_radius_px=4)
    disparity = compute_disparity(left, right, params=params)
    assert np.mean(np.abs(disparity - 7) <= 0.25) >= 0.95
    assert np.nanmin(disparity) >= 0 and np.nanmax(disparity) < 32


def test_textureless_pair_warns_and_is_all_nan():
    # BM's texture threshold rejects every pixel of a flat pair (SGBM would
    # report disparity 0 there).
    flat = np.full((40, 120), 128, np.uint8)
    with pytest.warns(FreepathWarning, match="no pixel could be matched"):
        disparity = compute_disparity(flat, flat, params=StereoParams(matcher=Matcher.BM, num_disparities=32))
    assert np.isnan(disparity).all()


def test_bgr_and_grey_inputs_agree():
    left, right = _shifted_pair(60, 150, 5)
    grey = compute_disparity(left, right, params=StereoParams(num_disparities=16))
    bgr = compute_disparity(
        np.dstack([left] * 3), np.dstack([right] * 3), params=StereoParams(num_disparities=16)
    )
    np.testing.assert_array_equal(grey, bgr)


# --------------------------------------------------------------------------
# Presets, reduced pairs and their maps
# --------------------------------------------------------------------------


def test_full_preset_is_the_settings_as_given():
    params, rows = preset_params(StereoPreset.FULL, image_rows=375, num_disparities=96, matcher=Matcher.BM)
    assert (params, rows) == (StereoParams(num_disparities=96, matcher=Matcher.BM), 375)
    raw, _ = preset_params(StereoPreset.FULL, image_rows=375, setting=DisparitySetting.RAW)
    assert raw == StereoParams.raw()


@pytest.mark.parametrize(
    ("image_rows", "num_disparities", "min_disparity", "expected"),
    [
        (480, 128, 0, (240, 0, 64)),  # half size, half range
        (375, 128, 0, (240, 0, 96)),  # KITTI: ceil(128 * 0.64) = 82, rounded up to 96
        (1110, 256, 0, (240, 0, 64)),  # Aloe: 256 * 0.216 = 55.4
        (500, 64, 0, (240, 0, 32)),  # Motorcycle: 30.7
        (600, 16, 0, (240, 0, 16)),  # never below 16
        (960, 128, 10, (240, 2, 48)),  # [10, 138) * 0.25 = [2.5, 34.5) -> [2, 35): 33, rounded up to 48
        (200, 48, 4, (200, 4, 48)),  # not enlarged
    ],
)
def test_fast_preset_scales_the_range_to_its_rows(image_rows, num_disparities, min_disparity, expected):
    params, rows = preset_params(
        StereoPreset.FAST, image_rows=image_rows, num_disparities=num_disparities, min_disparity=min_disparity
    )
    assert (rows, params.min_disparity, params.num_disparities) == expected
    assert rows == min(FAST_ROWS, image_rows) and params.block_size == 3
    # The scaled full-size range is inside the searched one.
    scale = rows / image_rows
    assert params.min_disparity <= min_disparity * scale
    assert params.max_disparity >= (min_disparity + num_disparities) * scale
    assert dataclasses.replace(params, num_disparities=128, min_disparity=0, block_size=5) == StereoParams()


def test_fast_preset_takes_fields_and_the_raw_setting():
    params, _ = preset_params(StereoPreset.FAST, image_rows=480, setting=DisparitySetting.RAW, block_size=7)
    assert params == StereoParams.raw(num_disparities=64, block_size=7)
    with pytest.raises(InvalidParameterError, match="preset"):
        preset_params("fast", image_rows=480)
    with pytest.raises(InvalidParameterError, match="image_rows"):
        preset_params(StereoPreset.FAST, image_rows=0)
    with pytest.raises(InvalidParameterError, match="num_disparities"):
        preset_params(StereoPreset.FAST, image_rows=480, num_disparities=100)
    with pytest.raises(InvalidParameterError, match="min_disparity"):
        preset_params(StereoPreset.FAST, image_rows=480, min_disparity=-2)
    assert {p.value for p in StereoPreset} == {"full", "fast"}


def test_fast_preset_on_a_constant_shift_gives_the_full_size_disparity():
    # An even shift stays exact under 2 x 2 area averaging: 16 px -> 8 px.
    left, right = _shifted_pair(480, 700, 16)
    params, rows = preset_params(StereoPreset.FAST, image_rows=480, num_disparities=64)
    small_left, small_right, scale = reduce_pair(left, right, rows=rows)
    assert small_left.shape == (240, 350) and scale == 0.5 and params.num_disparities == 32
    small = compute_disparity(small_left, small_right, params=params)
    assert np.mean(np.abs(small - 8) <= 0.25) >= 0.95
    full = upsample_disparity(small, shape=left.shape)
    assert full.shape == (480, 700) and full.dtype == np.float32
    np.testing.assert_array_equal(full[::2, ::2], small * 2)
    assert np.mean(np.abs(full - 16) <= 0.5) >= 0.95


def test_reduce_pair_keeps_dtype_channels_and_aspect():
    rng = np.random.default_rng(3)
    left = rng.integers(0, 65535, (300, 430, 3)).astype(np.uint16)
    small_left, small_right, scale = reduce_pair(left, left[:, ::-1], rows=120)
    assert scale == pytest.approx(0.4)
    assert small_left.shape == (120, 172, 3) and small_left.dtype == np.uint16  # round(430 * 0.4) = 172
    assert small_right.shape == small_left.shape
    np.testing.assert_allclose(small_left.mean(), left.mean(), rtol=1e-3)  # area averaging keeps the mean
    one_channel, _, _ = reduce_pair(left[..., :1], left[..., :1], rows=150)
    assert one_channel.shape == (150, 215, 1)
    same_left, same_right, one = reduce_pair(left, left, rows=300)
    assert same_left is left and same_right is left and one == 1.0


def test_reduce_pair_rejects_bad_input():
    image = np.zeros((60, 90), np.uint8)
    with pytest.raises(InvalidInputError, match="right"):
        reduce_pair(image, image[:, :80], rows=30)
    with pytest.raises(InvalidInputError, match="left"):
        reduce_pair(image.astype(np.int64), image, rows=30)
    with pytest.raises(InvalidInputError, match="left"):
        reduce_pair(np.zeros((0, 90), np.uint8), image, rows=30)
    with pytest.raises(InvalidParameterError, match="rows"):
        reduce_pair(image, image, rows=0)


def test_upsample_disparity_keeps_invalid_pixels_and_scales_by_columns():
    small = np.array([[1.0, np.nan, 3.0], [4.0, 5.0, np.nan]], np.float32)
    full = upsample_disparity(small, shape=(4, 9))
    expected = np.repeat(np.repeat(small, 2, axis=0), 3, axis=1) * 3
    np.testing.assert_array_equal(full, expected)
    with pytest.raises(InvalidParameterError, match="shape"):
        upsample_disparity(small, shape=(1, 9))
    with pytest.raises(InvalidParameterError, match="shape"):
        upsample_disparity(small, shape=(4.0, 9))
    with pytest.raises(InvalidInputError, match="disparity"):
        upsample_disparity(np.ones(5), shape=(4, 9))


# --------------------------------------------------------------------------
# bad_pixel_fraction
# --------------------------------------------------------------------------


def test_bad_pixel_fraction_counts_invalid_and_skips_unknown():
    truth = np.array([[10.0, 10.0, 0.0], [np.inf, 20.0, 30.0]], np.float32)
    estimate = np.array([[11.9, 12.5, 99.0], [0.0, np.nan, 30.0]], np.float32)
    # known: 10, 10, 20, 30; wrong: 12.5 (> 2 px) and NaN.
    assert bad_pixel_fraction(estimate, truth) == pytest.approx(0.5)
    assert bad_pixel_fraction(estimate, truth, threshold_px=3.0) == pytest.approx(0.25)
    assert bad_pixel_fraction(truth, truth) == 0.0


def test_bad_pixel_fraction_rejects_bad_input():
    with pytest.raises(InvalidInputError, match="ground_truth") as info:
        bad_pixel_fraction(np.ones((3, 4)), np.zeros((3, 4)))
    assert info.value.argument == "ground_truth"
    with pytest.raises(InvalidInputError, match="ground_truth"):
        bad_pixel_fraction(np.ones((3, 4)), np.ones((4, 3)))
    with pytest.raises(InvalidParameterError, match="threshold_px"):
        bad_pixel_fraction(np.ones((3, 4)), np.ones((3, 4)), threshold_px=-1.0)


# --------------------------------------------------------------------------
# Rectification
# --------------------------------------------------------------------------

IDEAL_K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _ideal_calibration(**overrides) -> StereoCalibration:
    fields = dict(
        K1=IDEAL_K, D1=np.zeros(5), K2=IDEAL_K, D2=np.zeros(5),
        R=np.eye(3), T=np.array([-0.1, 0.0, 0.0]), image_shape=(480, 640),
    )
    fields.update(overrides)
    return StereoCalibration(**fields)


def _float_maps(map1: np.ndarray, map2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.convertMaps(map1, map2, cv2.CV_32FC1)


def test_ideal_calibration_gives_identity_maps():
    calibration = _ideal_calibration()
    assert calibration.baseline_m == pytest.approx(0.1)
    assert calibration.focal_px == pytest.approx(500.0)
    maps = rectification_maps(calibration)
    assert maps.image_shape == (480, 640)
    assert maps.left_map1.shape == (480, 640, 2) and maps.left_map1.dtype == np.int16
    assert maps.left_map2.shape == (480, 640) and maps.left_map2.dtype == np.uint16
    row, col = np.mgrid[0:480, 0:640]
    for map1, map2 in ((maps.left_map1, maps.left_map2), (maps.right_map1, maps.right_map2)):
        source_col, source_row = _float_maps(map1, map2)
        assert np.abs(source_col - col).max() < 0.05 and np.abs(source_row - row).max() < 0.05
    image = _texture(np.random.default_rng(3), 480, 640)
    left_rect, right_rect = rectify(maps, image, np.dstack([image] * 3))
    assert left_rect.shape == (480, 640) and right_rect.shape == (480, 640, 3)
    np.testing.assert_array_equal(left_rect, image)


def test_precomputed_rectification_is_used_as_given():
    computed = _ideal_calibration()
    shifted_p1 = computed.P1.copy()
    shifted_p1[0, 2] += 10.0  # principal point 10 px to the right
    given = _ideal_calibration(R1=computed.R1, R2=computed.R2, P1=shifted_p1, P2=computed.P2, Q=computed.Q)
    np.testing.assert_array_equal(given.P1, shifted_p1)
    maps = rectification_maps(given)
    source_col, _ = _float_maps(maps.left_map1, maps.left_map2)
    assert np.median(source_col - np.arange(640)[None, :]) == pytest.approx(-10.0, abs=0.05)
    with pytest.raises(InvalidParameterError, match="alpha"):
        rectification_maps(given, alpha=0.5)


def test_alpha_one_keeps_the_whole_distorted_image():
    barrel = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
    calibration = _ideal_calibration(D1=barrel, D2=barrel)
    zoomed = rectification_maps(calibration, alpha=0.0)
    whole = rectification_maps(calibration, alpha=1.0)
    col_zoomed, _ = _float_maps(zoomed.left_map1, zoomed.left_map2)
    col_whole, _ = _float_maps(whole.left_map1, whole.left_map2)
    # alpha = 0 samples only inside the source, alpha = 1 reaches beyond it.
    assert col_zoomed[240].min() >= -0.5 and col_zoomed[240].max() <= 639.5
    assert col_whole[240].min() < col_zoomed[240].min()


def _chessboard_corners(image: np.ndarray) -> np.ndarray | None:
    found, corners = cv2.findChessboardCorners(image, (9, 6))
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(image, corners, (11, 11), (-1, -1), criteria).reshape(-1, 2)


def test_real_calibration_aligns_chessboard_rows():
    folder = data_path("opencv_stereo_chessboard")
    intrinsics = cv2.FileStorage(str(folder / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    m1, d1, m2, d2 = (intrinsics.getNode(name).mat() for name in ("M1", "D1", "M2", "D2"))
    intrinsics.release()
    listing = cv2.FileStorage(str(folder / "stereo_calib.xml"), cv2.FILE_STORAGE_READ)
    node = listing.getNode("imagelist")
    names = [node.at(i).string() for i in range(node.size())]
    listing.release()
    read = lambda name: cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)  # noqa: E731
    pairs = [(read(a), read(b)) for a, b in zip(names[::2], names[1::2])]
    board = np.zeros((54, 3), np.float32)
    board[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 0.025
    objects, left_corners, right_corners = [], [], []
    for left, right in pairs:
        corners = (_chessboard_corners(left), _chessboard_corners(right))
        if corners[0] is not None and corners[1] is not None:
            objects.append(board)
            left_corners.append(corners[0])
            right_corners.append(corners[1])
    # The flags of OpenCV's samples/cpp/stereo_calib.cpp, intrinsics.yml as the guess.
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_SAME_FOCAL_LENGTH | cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5
    )
    rms, k1, dist1, k2, dist2, rotation, translation, _, _ = cv2.stereoCalibrate(
        objects, left_corners, right_corners, m1.copy(), d1.copy(), m2.copy(), d2.copy(), (640, 480), flags=flags
    )
    assert rms < 1.0
    # D as stored by OpenCV, (1, n); T as (3, 1): both accepted.
    calibration = StereoCalibration(k1, dist1, k2, dist2, rotation, translation, (480, 640))
    assert calibration.baseline_m == pytest.approx(3.3 * 0.025, rel=0.1)
    maps = rectification_maps(calibration)
    assert maps.left_map1.shape == (480, 640, 2) and maps.left_map1.dtype == np.int16
    assert maps.right_map2.shape == (480, 640) and maps.right_map2.dtype == np.uint16
    before, after = [], []
    for left, right in pairs:
        left_rect, right_rect = rectify(maps, left, right)
        assert left_rect.shape == left.shape and left_rect.dtype == np.uint8
        raw = (_chessboard_corners(left), _chessboard_corners(right))
        rectified = (_chessboard_corners(left_rect), _chessboard_corners(right_rect))
        if all(corners is not None for corners in raw + rectified):
            before.append(np.abs(raw[0][:, 1] - raw[1][:, 1]).mean())
            after.append(np.abs(rectified[0][:, 1] - rectified[1][:, 1]).mean())
    print(f"\nchessboard row offset left-right: raw {min(before):.2f}..{max(before):.2f} px, "
          f"rectified {min(after):.3f}..{max(after):.3f} px")
    assert len(after) >= 10
    assert min(before) > 5.0  # the raw pair is clearly not row-aligned
    assert max(after) < 0.5  # rectified corners lie on the same rows


# --------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------

GOOD_LEFT, GOOD_RIGHT = _shifted_pair(40, 200, 5)


@pytest.mark.parametrize(
    ("left", "right", "argument"),
    [
        (GOOD_LEFT, GOOD_RIGHT[:, :150], "right"),
        (np.zeros((0, 200), np.uint8), GOOD_RIGHT, "left"),
        (GOOD_LEFT.astype(np.complex64), GOOD_RIGHT, "left"),
        (GOOD_LEFT, GOOD_RIGHT > 100, "right"),
        (GOOD_LEFT[:, :, None, None], GOOD_RIGHT, "left"),
        (GOOD_LEFT[:, :130], GOOD_RIGHT[:, :130], "left"),  # narrower than 128 + 5 columns
        (GOOD_LEFT[:5], GOOD_RIGHT[:5], "left"),  # no more rows than the block
    ],
)
def test_compute_disparity_rejects_bad_images(left, right, argument):
    with pytest.raises(InvalidInputError, match=argument) as info:
        compute_disparity(left, right)
    assert info.value.argument == argument


def test_narrow_image_message_names_the_range():
    with pytest.raises(InvalidInputError, match="num_disparities"):
        plain_sgbm_disparity(GOOD_LEFT[:, :100], GOOD_RIGHT[:, :100], num_disparities=96)


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        (dict(num_disparities=100), "num_disparities"),
        (dict(num_disparities=0), "num_disparities"),
        (dict(block_size=4), "block_size"),
        (dict(matcher=Matcher.BM, block_size=3), "block_size"),
        (dict(min_disparity=-1), "min_disparity"),
        (dict(p1=100, p2=50), "p2"),
        (dict(p1=-1), "p1"),
        (dict(uniqueness_ratio=101), "uniqueness_ratio"),
        (dict(speckle_window_size=-1), "speckle_window_size"),
        (dict(disp12_max_diff=-2), "disp12_max_diff"),
        (dict(pre_filter_cap=0), "pre_filter_cap"),
        (dict(mode=2), "mode"),
        (dict(matcher="sgbm"), "matcher"),
        (dict(left_right_check="yes"), "left_right_check"),
        (dict(lr_tolerance_px=-0.5), "lr_tolerance_px"),
        (dict(median_size=4), "median_size"),
        (dict(median_size=7), "median_size"),
        (dict(guided_radius_px=-1), "guided_radius_px"),
        (dict(guided_eps=0.0), "guided_eps"),
    ],
)
def test_stereo_params_reject_bad_values(overrides, name):
    with pytest.raises(InvalidParameterError, match=name) as info:
        StereoParams(**overrides)
    assert info.value.name == name


def test_plain_sgbm_rejects_bad_parameters():
    with pytest.raises(InvalidParameterError, match="num_disparities"):
        plain_sgbm_disparity(GOOD_LEFT, GOOD_RIGHT, num_disparities=20)
    with pytest.raises(InvalidParameterError, match="block_size"):
        plain_sgbm_disparity(GOOD_LEFT, GOOD_RIGHT, block_size=6)
    with pytest.raises(InvalidParameterError, match="params"):
        compute_disparity(GOOD_LEFT, GOOD_RIGHT, params={"num_disparities": 16})


@pytest.mark.parametrize(
    ("overrides", "error", "argument"),
    [
        (dict(K1=np.eye(3)[:, :2]), InvalidInputError, "K1"),
        (dict(K2=np.diag([500.0, -500.0, 1.0])), InvalidInputError, "K2"),
        (dict(D1=np.zeros(3)), InvalidInputError, "D1"),
        (dict(D2=np.array([0.1, np.nan, 0.0, 0.0])), InvalidInputError, "D2"),
        (dict(R=2 * np.eye(3)), InvalidInputError, "R"),
        (dict(R=np.diag([1.0, 1.0, -1.0])), InvalidInputError, "R"),
        (dict(T=np.zeros(3)), InvalidInputError, "T"),
        (dict(T=np.zeros(4)), InvalidInputError, "T"),
        (dict(K1=np.eye(3).astype(bool)), InvalidInputError, "K1"),
        (dict(image_shape=(0, 640)), InvalidParameterError, "image_shape"),
        (dict(image_shape=(480,)), InvalidParameterError, "image_shape"),
        (dict(P1=np.zeros((3, 4))), InvalidParameterError, "R1, R2, P1, P2, Q"),
    ],
)
def test_calibration_rejects_bad_values(overrides, error, argument):
    with pytest.raises(error, match=argument.split(",")[0]) as info:
        _ideal_calibration(**overrides)
    assert getattr(info.value, "argument", getattr(info.value, "name", None)) == argument


def test_calibration_rejects_wrong_precomputed_shape():
    computed = _ideal_calibration()
    with pytest.raises(InvalidInputError, match="Q"):
        _ideal_calibration(R1=computed.R1, R2=computed.R2, P1=computed.P1, P2=computed.P2, Q=np.eye(3))


def test_rectify_and_maps_reject_bad_input():
    maps = rectification_maps(_ideal_calibration())
    image = np.zeros((480, 640), np.uint8)
    with pytest.raises(InvalidInputError, match="right") as info:
        rectify(maps, image, np.zeros((480, 641), np.uint8))
    assert "(480, 640)" in str(info.value)
    with pytest.raises(InvalidInputError, match="left"):
        rectify(maps, image.astype(bool), image)
    with pytest.raises(InvalidInputError, match="left"):
        rectify(maps, image.astype(np.complex64), image)
    with pytest.raises(InvalidParameterError, match="alpha"):
        rectification_maps(_ideal_calibration(), alpha=1.5)
    with pytest.raises(InvalidParameterError, match="calibration"):
        rectification_maps("calibration.yml")
    with pytest.raises(InvalidInputError, match="left_map2"):
        RectificationMaps(maps.left_map1, maps.left_map2.astype(np.int16), maps.right_map1, maps.right_map2)
    with pytest.raises(InvalidInputError, match="right_map1"):
        RectificationMaps(maps.left_map1, maps.left_map2, maps.right_map1[:-1], maps.right_map2)


# --------------------------------------------------------------------------
# Invariants
# --------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    rows=st.integers(6, 40),
    extra_cols=st.integers(0, 60),
    num_disparities=st.sampled_from([16, 32]),
    min_disparity=st.integers(0, 6),
    shift=st.integers(0, 20),
    matcher=st.sampled_from(list(Matcher)),
    mode=st.sampled_from(list(SgbmMode)),
    left_right_check=st.booleans(),
    fill_holes=st.booleans(),
    pad_border=st.booleans(),
    median_size=st.sampled_from([1, 3, 5]),
    guided_radius_px=st.sampled_from([0, 2]),
    seed=st.integers(0, 2**16),
)
# A row without any match once entered the median as 0, below min_disparity.
@example(rows=6, extra_cols=49, num_disparities=16, min_disparity=1, shift=1, matcher=Matcher.BM, mode=SgbmMode.SGBM,
         left_right_check=False, fill_holes=False, pad_border=False, median_size=5, guided_radius_px=0, seed=0)
def test_disparity_invariants(rows, extra_cols, num_disparities, min_disparity, shift, matcher, mode,
                              left_right_check, fill_holes, pad_border, median_size, guided_radius_px, seed):
    params = StereoParams(
        matcher=matcher, mode=mode, num_disparities=num_disparities, min_disparity=min_disparity, block_size=5,
        left_right_check=left_right_check, fill_holes=fill_holes, pad_border=pad_border,
        median_size=median_size, guided_radius_px=guided_radius_px,
    )
    cols = min_disparity + num_disparities + 5 + extra_cols
    left, right = _shifted_pair(rows, cols, shift, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # tiny or ambiguous pairs may have no match
        disparity = compute_disparity(left, right, params=params)
    assert disparity.shape == (rows, cols) and disparity.dtype == np.float32
    valid = ~np.isnan(disparity)
    assert np.isfinite(disparity[valid]).all()
    assert (disparity[valid] >= min_disparity).all()
    assert (disparity[valid] < min_disparity + num_disparities).all()

"""Denoising of section 5.2: zeros, invalid pixels and repeated abrupt jumps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.denoise import DenoiseParams, denoise_mask, remove_noise
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.units import PaperUnits

# 24-row maps, so one paper row is one pixel row; 128 px = 255 grey: 15 grey = 7.53 px.
UNITS = PaperUnits(reference_rows=24)


def ramp(rows=24, cols=7):
    return np.tile(np.linspace(10, 40, rows, dtype=np.float32)[:, None], (1, cols))


def removed(disp, **kw):
    return ~denoise_mask(disp, params=DenoiseParams(units=UNITS, **kw))


def test_a_smooth_ground_column_is_kept():
    assert not removed(ramp()).any()


def test_a_spike_is_removed_but_a_single_step_is_kept():
    disp = ramp()
    disp[10, 2] = 80.0  # jumps away and back
    disp[15:, 4] = 90.0  # one jump: an object's border
    out = removed(disp)
    assert out[10, 2] and out.sum() == 1


def test_short_runs_between_jumps_are_removed_long_ones_kept():
    disp = ramp()
    disp[5:8, 1] = 70.0  # 3 rows < 10: mismatch run
    disp[5:20, 3] = 70.0  # 15 rows >= 10: a pole
    out = removed(disp)
    assert out[5:8, 1].all() and out.sum() == 3


def test_jump_threshold_is_in_grey_levels():
    disp = ramp()
    disp[:, :2] = 20.0
    disp[10, 0] += 7.0  # 13.9 grey: below 15
    disp[10, 1] += 8.0  # 15.9 grey: above
    out = removed(disp)
    assert not out[10, 0] and out[10, 1]


def test_zeros_and_invalid_are_removed():
    disp = ramp()
    disp[0, 0] = 0.0
    disp[1, 1] = np.nan
    disp[2, 2] = -3.0
    out = removed(disp)
    assert out[0, 0] and out[1, 1] and out[2, 2] and out.sum() == 3
    assert not removed(disp, zero_is_invalid=False)[0, 0]


def test_min_jumps_one_removes_short_runs_next_to_any_jump():
    disp = ramp()
    disp[:4, 5] = 80.0  # a run at the top edge with one jump below it
    assert not removed(disp)[:4, 5].any()
    assert removed(disp, min_jumps=1)[:4, 5].all()


def test_remove_noise_sets_removed_pixels_to_nan():
    disp = ramp()
    disp[10, 2] = 80.0
    out = remove_noise(disp, params=DenoiseParams(units=UNITS))
    assert np.isnan(out[10, 2]) and np.isfinite(np.delete(out.ravel(), 10 * 7 + 2)).all()
    assert disp[10, 2] == 80.0  # input untouched


def test_bad_input_and_params():
    with pytest.raises(InvalidInputError, match="disparity"):
        denoise_mask(np.zeros(5))
    with pytest.raises(InvalidParameterError, match="jump_grey"):
        DenoiseParams(jump_grey=0)
    with pytest.raises(InvalidParameterError, match="min_jumps"):
        DenoiseParams(min_jumps=0)


@settings(max_examples=50, deadline=None)
@given(rows=st.integers(1, 60), cols=st.integers(1, 60), seed=st.integers(0, 2**16))
def test_kept_pixels_are_valid_and_transposing_columns_commutes(rows, cols, seed):
    rng = np.random.default_rng(seed)
    disp = (rng.random((rows, cols)) * 60).astype(np.float32)
    disp[rng.random((rows, cols)) < 0.2] = np.nan
    kept = denoise_mask(disp)
    assert kept.shape == (rows, cols) and kept.dtype == bool
    assert np.all(np.isfinite(disp[kept]) & (disp[kept] > 0))
    # Columns are independent: permuting them permutes the mask.
    order = rng.permutation(cols)
    np.testing.assert_array_equal(denoise_mask(disp[:, order]), kept[:, order])

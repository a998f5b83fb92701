"""freepath.temporal: the recursive certainty filter, its restarts, and the plane change."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.temporal import TemporalParams, TemporalState, plane_change_px, smooth_certainty


def test_the_first_frame_is_its_own_and_the_next_are_blended():
    first = np.full((4, 5), 0.2, np.float32)
    out, state = smooth_certainty(first, params=TemporalParams(alpha=0.25))
    assert np.array_equal(out, first) and state.frames == 1 and state.resets == 1
    second = np.full((4, 5), 0.4, np.float32)
    out, state = smooth_certainty(second, state=state, params=TemporalParams(alpha=0.25))
    np.testing.assert_allclose(out, 0.25 * 0.4 + 0.75 * 0.2, rtol=1e-6)
    assert state.frames == 2 and state.resets == 1 and out.dtype == np.float32


def test_a_large_mean_change_restarts_the_filter():
    params = TemporalParams(alpha=0.5, reset_change=0.25)
    _, state = smooth_certainty(np.zeros((3, 3), np.float32), params=params)
    out, state = smooth_certainty(np.ones((3, 3), np.float32), state=state, params=params)
    assert np.array_equal(out, np.ones((3, 3))) and state.frames == 1 and state.resets == 2
    out, state = smooth_certainty(np.full((3, 3), 0.8, np.float32), state=state, params=params)
    np.testing.assert_allclose(out, 0.9, rtol=1e-6)


def test_an_explicit_reset_and_a_new_size_restart_it():
    _, state = smooth_certainty(np.zeros((3, 3), np.float32))
    out, _ = smooth_certainty(np.full((3, 3), 0.1, np.float32), state=state, reset=True)
    np.testing.assert_allclose(out, 0.1)
    out, state = smooth_certainty(np.full((2, 2), 0.1, np.float32), state=state)
    assert out.shape == (2, 2) and state.frames == 1


def test_alpha_one_is_no_smoothing_and_nan_is_zero():
    params = TemporalParams(alpha=1.0)
    _, state = smooth_certainty(np.zeros((2, 2), np.float32), params=params)
    new = np.array([[0.1, np.nan], [0.2, 0.0]], np.float32)
    out, _ = smooth_certainty(new, state=state, params=params)
    np.testing.assert_allclose(out, np.nan_to_num(new))


def test_the_state_is_a_frozen_copy():
    certainty = np.zeros((2, 2), np.float32)
    _, state = smooth_certainty(certainty)
    certainty[0, 0] = 1.0
    assert state.certainty[0, 0] == 0.0 and not state.certainty.flags.writeable


@settings(max_examples=40, deadline=None)
@given(st.floats(0.01, 1.0), st.lists(st.floats(0.0, 1.0), min_size=2, max_size=8))
def test_smoothing_of_a_constant_image_is_the_exponential_average(alpha, values):
    params = TemporalParams(alpha=alpha, reset_change=1.0)
    state, expected = None, None
    for value in values:
        out, state = smooth_certainty(np.full((2, 3), value, np.float32), state=state, params=params)
        expected = value if expected is None else alpha * value + (1 - alpha) * expected
        assert 0.0 <= out.min() and out.max() <= 1.0
        np.testing.assert_allclose(out, expected, atol=1e-5)


def test_the_frame_to_frame_change_of_a_noisy_static_certainty_drops():
    rng = np.random.default_rng(0)
    truth = np.linspace(0, 1, 100, dtype=np.float32).reshape(10, 10)
    frames = [np.clip(truth + rng.normal(0, 0.05, truth.shape), 0, 1).astype(np.float32) for _ in range(40)]
    state, smoothed = None, []
    for frame in frames:
        out, state = smooth_certainty(frame, state=state, params=TemporalParams(alpha=0.25))
        smoothed.append(out)
    raw_change = np.mean([np.abs(b - a).mean() for a, b in zip(frames, frames[1:])])
    smooth_change = np.mean([np.abs(b - a).mean() for a, b in zip(smoothed[10:], smoothed[11:])])
    # alpha / (2 - alpha) of the variance of independent noise: sqrt(0.25 / 1.75) ~ 0.38 of the change
    assert smooth_change < 0.5 * raw_change


def test_plane_change_is_the_largest_over_the_image():
    assert plane_change_px((0.0, 0.1, -5.0), (0.0, 0.1, -5.0), shape=(10, 20)) == 0.0
    assert plane_change_px((0.0, 0.1, -5.0), (0.0, 0.2, -5.0), shape=(11, 20)) == pytest.approx(1.0)
    assert plane_change_px((0.0, 0.1, -5.0), (0.01, 0.1, -6.0), shape=(11, 21)) == pytest.approx(1.0)
    assert plane_change_px((0.0, 0.1, 0.0), (math.nan, math.nan, math.nan), shape=(4, 4)) == math.inf


@pytest.mark.parametrize("kwargs", [{"alpha": 0.0}, {"alpha": 1.2}, {"reset_change": 0.0}, {"reset_plane_px": -1.0},
                                    {"free_threshold": 2.0}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(InvalidParameterError):
        TemporalParams(**kwargs)


@pytest.mark.parametrize("certainty", [np.zeros(3, np.float32), np.full((2, 2), 1.5, np.float32), np.zeros((2, 2), np.uint8)])
def test_bad_certainty_is_refused(certainty):
    with pytest.raises(InvalidInputError):
        smooth_certainty(certainty)


def test_a_foreign_state_is_refused():
    with pytest.raises(InvalidInputError):
        smooth_certainty(np.zeros((2, 2), np.float32), state="previous")
    assert isinstance(smooth_certainty(np.zeros((2, 2), np.float32))[1], TemporalState)

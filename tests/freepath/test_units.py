"""Conversion between pixels and the papers' grey levels: from a disparity range, and from a rig's ground."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from freepath.errors import InvalidParameterError
from freepath.units import PaperUnits


def test_paper_resolution_is_the_identity_for_lengths():
    units = PaperUnits(max_disparity_px=255.0)
    assert not units.from_ground
    assert units.scale(240) == 1.0 and units.length_px(10, 240) == 10
    assert units.gradient_to_paper(2.0, 240) == pytest.approx(2.0)
    assert units.grey_to_px(15.0, 240) == pytest.approx(15.0)


def test_kitti_sized_maps_on_a_range():
    units = PaperUnits()  # no rig: 128 px = 255 grey
    assert units.length_px(10, 375) == 16
    assert units.grey_to_px(15.0, 375) == pytest.approx(15 * 128 / 255)
    # A ground slope of 0.327 px/row at 375 rows is about 1.02 grey per paper row.
    assert units.gradient_to_paper(0.327, 375) == pytest.approx(0.327 * 255 / 128 * 375 / 240)


def test_a_range_gives_one_ground_different_gradients():
    """The rule the rig's ground replaces: one ground, three ranges and two sizes give four gradients."""
    answers = {round(PaperUnits(max_disparity_px=r).gradient_to_paper(0.08, rows), 6)
               for r in (64.0, 128.0, 256.0) for rows in (240, 480)}
    assert len(answers) == 4  # only a range doubled with the rows gives the same answer


def test_the_rig_s_ground_is_the_papers_ground_gradient():
    # KITTI: B = 0.54 m, h = 1.65 m, level: 0.327 px/row at any focal length.
    units = PaperUnits(max_disparity_px=128.0, ground_px_per_row=0.54 / 1.65)
    assert units.from_ground
    assert units.gradient_to_paper(0.54 / 1.65, 375) == pytest.approx(1.0)
    # 15 grey levels are the disparity the ground gains over 15 paper rows: 7.7 px at 375 rows.
    assert units.grey_to_px(15.0, 375) == pytest.approx(15 * 375 / 240 * 0.54 / 1.65)
    # a disparity of d px is d / (ground px per paper row) grey levels
    assert units.grey_per_px(375) == pytest.approx(1.0 / (0.54 / 1.65 * 375 / 240))
    assert PaperUnits(ground_px_per_row=0.1, ground_grey_per_row=2.0).gradient_to_paper(0.05, 100) == pytest.approx(1.0)


@given(st.floats(1e-3, 10.0), st.floats(1.0, 1e3), st.floats(1.0, 1e3), st.integers(1, 5000), st.integers(1, 5000))
def test_from_the_ground_gradients_ignore_the_range_and_the_size(ground, range_a, range_b, rows_a, rows_b):
    a = PaperUnits(max_disparity_px=range_a, ground_px_per_row=ground)
    b = PaperUnits(max_disparity_px=range_b, ground_px_per_row=ground)
    assert a.gradient_to_paper(0.7 * ground, rows_a) == pytest.approx(b.gradient_to_paper(0.7 * ground, rows_b))
    assert a.gradient_to_paper(ground, rows_a) == pytest.approx(1.0)
    # a jump in grey levels is a fixed number of paper rows of ground: its pixels grow with the rows
    assert a.grey_to_px(15.0, 2 * rows_a) == pytest.approx(2 * b.grey_to_px(15.0, rows_a))


def test_lengths_are_at_least_one_pixel():
    assert PaperUnits().length_px(1, 10) == 1


@given(st.floats(1e-3, 1e3), st.integers(1, 5000), st.floats(-50, 50), st.one_of(st.none(), st.floats(1e-3, 10.0)))
def test_gradient_scales_linearly(max_disparity_px, rows, gradient, ground):
    units = PaperUnits(max_disparity_px=max_disparity_px, ground_px_per_row=ground)
    assert units.gradient_to_paper(2 * gradient, rows) == pytest.approx(2 * units.gradient_to_paper(gradient, rows))
    assert units.grey_to_px(units.grey_per_px(rows) * 7.0, rows) == pytest.approx(7.0)
    assert units.gradient_to_paper(gradient, rows) == pytest.approx(gradient * units.grey_per_px(rows) * units.scale(rows))


@pytest.mark.parametrize("kwargs", [
    {"max_disparity_px": 0}, {"reference_rows": 0}, {"max_disparity_px": float("nan")},
    {"ground_px_per_row": 0.0}, {"ground_px_per_row": -0.1}, {"ground_px_per_row": math.inf},
    {"ground_px_per_row": float("nan")}, {"ground_grey_per_row": 0.0},
])
def test_bad_units_are_refused(kwargs):
    with pytest.raises(InvalidParameterError, match=next(iter(kwargs))):
        PaperUnits(**kwargs)

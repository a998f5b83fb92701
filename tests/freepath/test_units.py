"""Conversion between pixels and the papers' grey levels."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from freepath.errors import InvalidParameterError
from freepath.units import PaperUnits


def test_paper_resolution_is_the_identity_for_lengths():
    units = PaperUnits(max_disparity_px=255.0)
    assert units.scale(240) == 1.0 and units.length_px(10, 240) == 10
    assert units.gradient_to_paper(2.0, 240) == pytest.approx(2.0)
    assert units.grey_to_px(15.0) == pytest.approx(15.0)


def test_kitti_sized_maps():
    units = PaperUnits()  # 128 px = 255 grey
    assert units.length_px(10, 375) == 16
    assert units.grey_to_px(15.0) == pytest.approx(15 * 128 / 255)
    # A ground slope of 0.327 px/row at 375 rows is about 1.02 grey per paper row.
    assert units.gradient_to_paper(0.327, 375) == pytest.approx(0.327 * 255 / 128 * 375 / 240)


def test_lengths_are_at_least_one_pixel():
    assert PaperUnits().length_px(1, 10) == 1


@given(st.floats(1e-3, 1e3), st.integers(1, 5000), st.floats(-50, 50))
def test_gradient_scales_linearly(max_disparity_px, rows, gradient):
    units = PaperUnits(max_disparity_px=max_disparity_px)
    assert units.gradient_to_paper(2 * gradient, rows) == pytest.approx(2 * units.gradient_to_paper(gradient, rows))
    assert units.grey_to_px(units.grey_per_px * 7.0) == pytest.approx(7.0)


@pytest.mark.parametrize("kwargs", [{"max_disparity_px": 0}, {"reference_rows": 0}, {"max_disparity_px": float("nan")}])
def test_bad_units_are_refused(kwargs):
    with pytest.raises(InvalidParameterError):
        PaperUnits(**kwargs)

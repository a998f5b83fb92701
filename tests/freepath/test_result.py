"""freepath.result: the products a result describes, here the boxes and points drawn over the left image."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from freepath.errors import InvalidParameterError
from freepath.result import OVERLAY_KINDS, Product, ProductKind


def test_the_overlay_kinds_are_the_grid_the_boxes_and_the_points():
    assert OVERLAY_KINDS == {ProductKind.GRID, ProductKind.BOXES_2D, ProductKind.POINTS_2D}


@pytest.mark.parametrize(("kind", "columns"), [(ProductKind.BOXES_2D, 4), (ProductKind.POINTS_2D, 2)])
def test_boxes_and_points_are_float32_rows_with_a_label_and_class_id_each(kind, columns):
    data = np.arange(3 * columns, dtype=np.float64).reshape(3, columns)
    product = Product("things", kind, data, labels=["a", "b", "c"], class_ids=np.array([1, 2, 1]))
    assert product.data.dtype == np.float32 and product.data.shape == (3, columns)
    np.testing.assert_array_equal(product.data, data)
    assert product.labels == ("a", "b", "c")  # a tuple, whatever sequence was given
    # none at all: (0, columns), so that the logger clears the previous frame's
    assert Product("things", kind, []).data.shape == (0, columns)
    assert Product("things", kind, np.zeros((0, columns))).labels == ()


@pytest.mark.parametrize(
    ("kind", "data", "extra", "field"),
    [
        (ProductKind.BOXES_2D, np.zeros((3, 2)), {}, "data"),
        (ProductKind.BOXES_2D, np.zeros(4), {}, "data"),
        (ProductKind.POINTS_2D, np.zeros((3, 4)), {}, "data"),
        (ProductKind.BOXES_2D, np.zeros((2, 4)), {"labels": ("only one",)}, "labels"),
        (ProductKind.POINTS_2D, np.zeros((2, 2)), {"labels": "ab"}, "labels"),
        (ProductKind.POINTS_2D, np.zeros((2, 2)), {"labels": (1, 2)}, "labels"),
        (ProductKind.BOXES_2D, np.zeros((2, 4)), {"class_ids": np.array([1, 2, 3])}, "class_ids"),
    ],
)
def test_malformed_boxes_and_points_are_refused_naming_the_field(kind, data, extra, field):
    with pytest.raises(InvalidParameterError) as info:
        Product("things", kind, data, **extra)
    assert info.value.name == field


def test_other_kinds_keep_their_data_as_given():
    edges = (np.array([0, 10]), np.array([0, 10, 20]))
    assert Product("grid", ProductKind.GRID, edges).data is edges


@given(st.integers(0, 20), st.sampled_from([ProductKind.BOXES_2D, ProductKind.POINTS_2D]))
def test_any_number_of_rows_is_accepted_with_as_many_labels(n, kind):
    columns = 4 if kind is ProductKind.BOXES_2D else 2
    product = Product("things", kind, np.ones((n, columns)), labels=[str(i) for i in range(n)])
    assert len(product.data) == len(product.labels) == n

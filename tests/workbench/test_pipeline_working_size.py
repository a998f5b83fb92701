"""The working size of the fast preset: the reduced rig sees what the full one sees, scaled."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from freepath import synthetic
from tests.workbench.commands.test_detect import rig_calibration
from freepath.stereo import reduced_shape
from workbench.pipeline import working_calibration


def test_working_shape_keeps_the_aspect_and_never_enlarges():
    assert reduced_shape((480, 640), rows=240) == (240, 320)
    assert reduced_shape((375, 1242), rows=240) == (240, 795)
    assert reduced_shape((200, 300), rows=240) == (200, 300)


def test_the_same_size_is_the_same_calibration():
    calib = rig_calibration(synthetic.Rig(shape=(300, 410)))
    assert working_calibration(calib, (300, 410)) is calib


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-1.5, 1.5), y=st.floats(-0.5, 1.5), z=st.floats(2.0, 30.0),
    rows=st.sampled_from([120, 200, 240]),
)
def test_a_point_projects_where_the_reduction_moves_it_and_its_depth_is_kept(x, y, z, rows):
    calib = rig_calibration(synthetic.Rig(shape=(480, 690)))
    shape = reduced_shape(calib.image_shape, rows=rows)
    small = working_calibration(calib, shape)
    sx, sy = shape[1] / 690, shape[0] / 480
    point = np.array([x, y, z, 1.0])
    full = calib.P1 @ point
    full = full[:2] / full[2]
    reduced = small.P1 @ point
    reduced = reduced[:2] / reduced[2]
    # pixel centres: x' = (x + 1/2) s - 1/2
    np.testing.assert_allclose(reduced, [(full[0] + 0.5) * sx - 0.5, (full[1] + 0.5) * sy - 0.5], atol=1e-9)
    disparity_small = small.focal_px * small.baseline_m / z
    np.testing.assert_allclose(disparity_small, calib.focal_px * calib.baseline_m / z * sx, rtol=1e-12)
    back = small.Q @ np.array([reduced[0], reduced[1], disparity_small, 1.0])
    np.testing.assert_allclose(back[:3] / back[3], point[:3], rtol=1e-9, atol=1e-9)
    assert small.image_shape == shape


@settings(max_examples=30, deadline=None)
@given(rows=st.integers(20, 400), cols=st.integers(20, 700), wanted=st.integers(8, 300))
def test_the_reduced_pair_has_the_shape_the_working_rig_is_scaled_for(rows, cols, wanted):
    from freepath.stereo import reduce_pair

    image = np.zeros((rows, cols), np.uint8)
    small, _, _ = reduce_pair(image, image, rows=wanted)
    assert small.shape == reduced_shape((rows, cols), rows=wanted)

"""The whole chain on the rendered synthetic world: pair -> disparity -> each detector."""

from __future__ import annotations

import numpy as np
import pytest

import freepath
from freepath import synthetic
from freepath.detectors.fuzzy import FuzzyParams
from freepath.detectors.linear import LinearParams
from freepath.roi import RegionOfInterest, roi_mask
from freepath.detectors.vdisparity import VDisparityParams

SHAPE = (300, 500)  # lopsided on purpose
NUM_DISPARITIES = 64


@pytest.fixture(scope="module")
def easy():
    rig = synthetic.Rig(shape=SHAPE)
    frame = synthetic.render(synthetic.easy_world(), rig)
    disparity = freepath.compute_disparity(
        frame.left, frame.right, params=freepath.StereoParams(num_disparities=NUM_DISPARITIES)
    )
    units = freepath.PaperUnits(max_disparity_px=NUM_DISPARITIES)
    params = {
        "fuzzy": FuzzyParams(units=units),
        "linear": LinearParams(units=units),
        "vdisparity": VDisparityParams.for_rig(baseline_m=rig.baseline_m, height_m=rig.height_m, pitch_rad=rig.pitch_rad),
    }
    return frame, disparity, params


def _iou(free, truth, region):
    return float((free & truth & region).sum() / ((free | truth) & region).sum())


# IoU over the bottom quarter, measured: fuzzy 0.961, linear 0.982, vdisparity 0.987.
@pytest.mark.parametrize("name", ["fuzzy", "linear", "vdisparity"])
def test_each_detector_finds_the_easy_world_free(easy, name):
    frame, disparity, params = easy
    region = roi_mask(SHAPE, RegionOfInterest.BOTTOM_QUARTER)
    result = freepath.detect(name, disparity, params=params[name], image=frame.left)
    assert _iou(result.free, frame.free, region) >= 0.9
    # The near box (0.6 to 1.2 m right, 2.6 to 3.1 m ahead) is not free: its face's pixels, off its foot.
    box_face = (frame.labels == 0) & (frame.depth_m < 3.2) & region
    box_face[-int(SHAPE[0] * 0.05):] = False
    assert result.free[box_face].mean() < 0.1  # measured: 0.0, 0.016, 0.010


def test_the_disparity_stage_is_close_to_the_exact_disparity(easy):
    frame, disparity, _ = easy
    known = frame.disparity > 0
    error = np.abs(disparity - frame.disparity)[known]
    assert np.mean(error > 1.0) < 0.03


def test_denoising_keeps_almost_all_of_a_clean_map(easy):
    frame, disparity, params = easy
    kept = freepath.denoise_mask(disparity, params=freepath.DenoiseParams(units=params["fuzzy"].units))
    assert kept[frame.free].mean() > 0.98

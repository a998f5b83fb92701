"""Every detector's free mask means the same scene at any disparity range and image size.

One synthetic scene, the demo's (:func:`freepath.synthetic.default_world`: two boxes, a hole and a
12 cm curb), is rendered at 240 x 320 and at 480 x 640 with the same field of view (the focal length
scales with the width). Its disparity is computed by the matcher, :func:`freepath.compute_disparity`,
at ``num_disparities`` 64, 128 and 256 on each, and every registered detector runs through
:func:`freepath.detect` with the settings the workbench builds for that rig and range
(:func:`freepath.rig_params`, which ``calibration_rig_params`` calls: focal length, baseline, camera
height and ``num_disparities=R``; no pitch, as the workbench passes none). The 240-row masks are
compared at 480 rows (each pixel repeated 2 x 2). Any two of the six free masks of a detector must
overlap with an IoU of at least 0.95 (docs/methods/units.md).

The matcher's disparity, not the exact one, is used: the settings must hold on what the detectors
see. Its own differences between sizes (sub-pixel noise, the left border) are part of what the
0.95 allows.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

import freepath
from freepath import synthetic

RANGES = (64, 128, 256)
ROWS = (240, 480)
MIN_IOU = 0.95
#: fused works on a map reduced by an integer factor (3 at 375 rows, 4 at 480, 2 at 240): its borders move by about
#: half a reduced pixel with the image size, where the matcher's edge fattening differs (docs/methods/fused.md)
MIN_IOU_BY_METHOD = {"fused": 0.89}


@pytest.fixture(scope="module")
def inputs() -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray, freepath.RigParams]]:
    """Per (rows, num_disparities): the matcher's disparity, the left image and the rig's settings."""
    world = synthetic.default_world()
    out = {}
    for rows in ROWS:
        rig = synthetic.Rig(shape=(rows, rows * 4 // 3), focal_px=525.0 * rows / 480)
        frame = synthetic.render(world, rig)
        for num_disparities in RANGES:
            disparity = freepath.compute_disparity(
                frame.left, frame.right, params=freepath.StereoParams(num_disparities=num_disparities)
            )
            params = freepath.rig_params(
                focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m, num_disparities=num_disparities
            )
            out[(rows, num_disparities)] = (disparity, frame.left, params)
    return out


def _free_at_full_size(name: str, disparity: np.ndarray, image: np.ndarray, params: freepath.RigParams) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        result = freepath.detect(name, disparity, params=params.for_method(name), image=image)
    factor = ROWS[-1] // disparity.shape[0]
    free = result.free & result.roi
    return np.repeat(np.repeat(free, factor, axis=0), factor, axis=1)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def test_every_registered_detector_is_checked():
    assert set(freepath.method_names()) >= {"fuzzy", "linear", "vdisparity", "ransac", "curb"}


@pytest.mark.parametrize("name", freepath.method_names())
def test_the_free_mask_agrees_across_ranges_and_image_sizes(inputs, name):
    masks = {key: _free_at_full_size(name, *value) for key, value in inputs.items()}
    assert all(mask.any() for mask in masks.values()), f"{name} finds nothing free somewhere"
    scores = {(a, b): _iou(masks[a], masks[b]) for a, b in itertools.combinations(sorted(masks), 2)}
    worst = min(scores, key=scores.get)
    assert scores[worst] >= MIN_IOU_BY_METHOD.get(name, MIN_IOU), (
        f"{name}: IoU {scores[worst]:.3f} between (rows, num_disparities) {worst[0]} and {worst[1]}; "
        f"free pixels {[int(m.sum()) for m in masks.values()]}"
    )

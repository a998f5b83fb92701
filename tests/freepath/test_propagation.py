"""The previous frame's mask warped into the next frame: against the synthetic walk's exact labels."""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import synthetic
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.propagation import (
    INVALID,
    FlowMethod,
    PropagationParams,
    optical_flow,
    warp_mask,
)
from freepath.proposal import ProposalParams, image_similarity, propose

SHAPE = (180, 300)  # rows, cols: lopsided, so that a swapped x and y shows
RIG = synthetic.Rig(shape=SHAPE, focal_px=525.0 * SHAPE[1] / 640)
FRAMES = (0, 1, 3)


@pytest.fixture(scope="module")
def walk() -> dict[int, synthetic.Frame]:
    """Frames 0, 1 and 3 of the obstacle walk (a right turn) at 180 x 300."""
    frames = synthetic.walk(synthetic.obstacle_world(), RIG, 4, yaw_rate_rad_s=synthetic.OBSTACLE_WALK["yaw_rate_rad_s"])
    return {f.index: f for f in frames if f.index in FRAMES}


def exact_mask(frame: synthetic.Frame) -> np.ndarray:
    """The frame's exact labels as a stored mask: 0 / 1, far ground 255."""
    return frame.labels.copy()


def iou_on(mask: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    """IoU of the free class over `where` and labelled truth."""
    region = where & (truth != IGNORE)
    predicted, actual = (mask == FREE) & region, (truth == FREE) & region
    return np.count_nonzero(predicted & actual) / max(1, np.count_nonzero(predicted | actual))


@pytest.mark.parametrize(("first", "second", "margin"), [(0, 1, 0.02), (0, 3, 0.08)])
@pytest.mark.parametrize("flow", list(FlowMethod))
def test_a_warped_mask_matches_the_next_frames_truth_better_than_the_unwarped_one(walk, first, second, margin, flow):
    before, after = walk[first], walk[second]
    warp = warp_mask(exact_mask(before), before.left, after.left, params=PropagationParams(flow=flow))
    trusted = warp.mask != INVALID
    # measured: 0.92 (DIS) to 0.99 (Farneback) of the pixels keep a label; IoU 0.99 warped, 0.96 / 0.86 unwarped
    assert trusted.mean() > 0.8
    warped = iou_on(warp.mask, after.labels, trusted)
    unwarped = iou_on(before.labels, after.labels, trusted)
    assert warped > 0.97
    assert warped > unwarped + margin
    assert warp.homography is not None and warp.plane_inliers >= PropagationParams().min_plane_inliers


@pytest.mark.parametrize(("flow_scale", "median_px", "p95_px"), [(0.5, 0.6, 1.6), (1.0, 0.2, 0.4)])
def test_the_ground_homography_maps_the_ground_where_the_world_moved_it(walk, flow_scale, median_px, p95_px):
    """Measured: median 0.40 px, p95 1.23 px with the flow at half size; 0.12 and 0.23 px at full size."""
    before, after = walk[0], walk[3]
    warp = warp_mask(exact_mask(before), before.left, after.left, params=PropagationParams(flow_scale=flow_scale))
    # ground pixels of frame 3, projected into frame 0 through the exact geometry
    rows, cols = np.nonzero(after.free)
    rows, cols = rows[::50], cols[::50]
    ray = np.linalg.inv(after.rig.camera_matrix()) @ np.stack([cols, rows, np.ones_like(cols)]).astype(float)
    depth = after.depth_m[rows, cols]
    world = after.rig.world_from_camera() @ np.vstack([ray * depth, np.ones_like(depth)])
    camera = (before.rig.camera_from_world() @ world)[:3]
    projected = before.rig.camera_matrix() @ camera
    exact = projected[:2] / projected[2]
    mapped = warp.homography @ np.stack([cols, rows, np.ones_like(cols)]).astype(float)
    error = np.hypot(*(mapped[:2] / mapped[2] - exact))
    assert np.median(error) < median_px and np.percentile(error, 95) < p95_px


def test_a_static_camera_gives_the_identity(walk):
    frame = walk[1]
    mask = exact_mask(frame)
    warp = warp_mask(mask, frame.left, frame.left)
    assert np.array_equal(warp.mask, mask)
    assert np.abs(warp.flow_px).max() < 0.05
    assert np.allclose(warp.homography, np.eye(3), atol=1e-6)


def test_pixels_that_leave_the_previous_view_are_invalid(walk):
    """The walk turns right: the right edge of frame 3 shows what frame 0 did not."""
    before, after = walk[0], walk[3]
    warp = warp_mask(exact_mask(before), before.left, after.left)
    source_col = np.arange(SHAPE[1])[None, :] + warp.flow_px[..., 0]
    outside = source_col > SHAPE[1] - 0.5
    assert outside[:, -1].mean() > 0.9
    assert np.all(warp.mask[outside] == INVALID) and np.all(warp.confidence[outside] == 0)


def test_an_unrelated_previous_frame_is_still_kept_apart_by_the_gate(walk):
    frame = walk[1]
    other = synthetic.render(synthetic.default_world(texture_seed=5), dataclasses.replace(RIG, pitch_rad=0.35))
    warp = warp_mask(exact_mask(other), other.left, frame.left)
    assert image_similarity(other.left, frame.left) < ProposalParams().previous_min_similarity
    disparity = freepath.compute_disparity(frame.left, frame.right, params=freepath.StereoParams(num_disparities=32))
    params = freepath.rig_params(focal_px=RIG.focal_px, baseline_m=RIG.baseline_m, height_m=RIG.height_m,
                                 num_disparities=32, pitch_rad=RIG.pitch_rad)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        results = [freepath.detect(m, disparity, params=params.for_method(m), image=frame.left) for m in ("fuzzy", "linear")]
    proposal = propose(frame.left, disparity, results, previous=warp.mask, previous_image=other.left)
    assert not proposal.used_previous
    alike = propose(frame.left, disparity, results, previous=warp.mask, previous_image=frame.left)
    assert alike.used_previous  # the same mask passes when the images are alike: the gate decided


def test_confidence_is_a_float32_probability_and_the_flow_has_the_image_shape(walk):
    before, after = walk[0], walk[1]
    warp = warp_mask(exact_mask(before), cv2.cvtColor(before.left, cv2.COLOR_GRAY2BGR), after.left)
    assert warp.confidence.dtype == np.float32 and warp.confidence.shape == SHAPE
    assert warp.confidence.min() >= 0 and warp.confidence.max() <= 1
    assert np.all(warp.confidence[warp.mask != INVALID] >= PropagationParams().min_confidence)
    assert warp.flow_px.shape == (*SHAPE, 2) and warp.flow_px.dtype == np.float32
    flow = optical_flow(after.left, before.left, params=PropagationParams(flow_scale=1.0))
    assert flow.shape == (*SHAPE, 2)


def test_without_the_homography_the_flow_carries_every_label(walk):
    before, after = walk[0], walk[1]
    warp = warp_mask(exact_mask(before), before.left, after.left, params=PropagationParams(ground_homography=False))
    trusted = warp.mask != INVALID
    assert warp.homography is None and warp.plane_inliers == 0
    assert iou_on(warp.mask, after.labels, trusted) > 0.97


def test_a_mask_with_no_free_pixel_fits_no_plane(walk):
    before, after = walk[0], walk[1]
    warp = warp_mask(np.zeros(SHAPE, np.uint8), before.left, after.left)
    assert warp.homography is None and not np.any(warp.mask == FREE)


@pytest.mark.parametrize(
    ("arguments", "name"),
    [
        ((np.zeros((SHAPE[0], SHAPE[1] + 1), np.uint8), "left", "left"), "previous_image"),
        ((np.zeros(SHAPE, np.uint8), "left", np.zeros((SHAPE[1], SHAPE[0]), np.uint8)), "image"),
        ((np.zeros(SHAPE, np.float32), "left", "left"), "previous_mask"),
        ((np.zeros(SHAPE, bool), "left", "left"), "previous_mask"),
        ((np.zeros(SHAPE, np.uint8), np.zeros(SHAPE, np.float32), "left"), "previous_image"),
        ((np.zeros(SHAPE, np.uint8), "left", np.zeros((*SHAPE, 4), np.uint8)), "image"),
        ((np.zeros((*SHAPE, 3), np.uint8), "left", "left"), "previous_mask"),
        ((np.zeros((15, 40), np.uint8), np.zeros((15, 40), np.uint8), np.zeros((15, 40), np.uint8)), "previous_mask"),
    ],
)
def test_wrong_inputs_raise_the_packages_error_naming_the_argument(walk, arguments, name):
    image = walk[0].left
    args = [image if isinstance(a, str) else a for a in arguments]
    with pytest.raises(InvalidInputError) as caught:
        warp_mask(*args)
    assert caught.value.argument == name


@pytest.mark.parametrize(
    ("change", "name"),
    [
        ({"flow": "dis"}, "flow"),
        ({"flow_scale": 0.0}, "flow_scale"),
        ({"flow_scale": 1.5}, "flow_scale"),
        ({"max_fb_error_px": 0.0}, "max_fb_error_px"),
        ({"ground_homography": 1}, "ground_homography"),
        ({"min_plane_inliers": 3}, "min_plane_inliers"),
        ({"min_confidence": 1.5}, "min_confidence"),
        ({"interior_margin_px": -1.0}, "interior_margin_px"),
        ({"previous_erosion_px": 201}, "previous_erosion_px"),
        ({"refiner": 3}, "refiner"),
    ],
)
def test_bad_settings_are_refused_naming_the_setting(change, name):
    with pytest.raises(InvalidParameterError) as caught:
        PropagationParams(**change)
    assert caught.value.name == name


@st.composite
def pairs(draw):
    """Two smooth random images (the second shifted), a random 0/1/255 mask, of a lopsided shape."""
    rows = draw(st.integers(16, 40))
    cols = draw(st.integers(16, 40).filter(lambda c: c != rows))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (rows + 8, cols + 8)).astype(np.float32), (0, 0), 1.5)
    shift = draw(st.integers(0, 4)), draw(st.integers(0, 4))
    first = np.clip(noise[4:4 + rows, 4:4 + cols] * 3 - 250, 0, 255).astype(np.uint8)
    second = np.clip(noise[shift[0]:shift[0] + rows, shift[1]:shift[1] + cols] * 3 - 250, 0, 255).astype(np.uint8)
    mask = rng.choice(np.array([NOT_FREE, FREE, IGNORE], np.uint8), size=(rows, cols), p=[0.4, 0.5, 0.1])
    return mask, first, second


@settings(max_examples=40, deadline=None)
@given(pairs(), st.sampled_from(list(FlowMethod)), st.booleans())
def test_the_warped_mask_keeps_the_shape_and_holds_only_labels_or_invalid(pair, flow, homography):
    mask, first, second = pair
    warp = warp_mask(mask, first, second, params=PropagationParams(flow=flow, ground_homography=homography,
                                                                    min_plane_inliers=4))
    assert warp.mask.shape == mask.shape and warp.mask.dtype == np.uint8
    assert set(np.unique(warp.mask)) <= {NOT_FREE, FREE, INVALID}
    assert warp.confidence.shape == mask.shape and np.all((warp.confidence >= 0) & (warp.confidence <= 1))
    assert warp.flow_px.shape == (*mask.shape, 2)
    assert np.all(warp.mask[warp.confidence < PropagationParams().min_confidence] == INVALID)


# -- the walk the propagation is measured on ---------------------------------------------------


def test_a_turned_rig_sees_the_ground_where_its_plane_says():
    rig = dataclasses.replace(RIG, yaw_rad=0.6, lateral_m=0.5, forward_m=1.0)
    frame = synthetic.render(synthetic.World(), rig, supersample=1)
    rows, cols = np.nonzero(frame.free)
    assert np.allclose(frame.disparity[rows, cols], rig.ground_disparity_px(rows, cols), atol=1e-3)
    straight = synthetic.Rig(shape=SHAPE, pitch_rad=0.3, roll_rad=0.1)
    ca, sa, cb, sb = np.cos(0.3), np.sin(0.3), np.cos(0.1), np.sin(0.1)
    x1, y1, z1 = np.array([1.0, 0, 0]), np.array([0, -sa, -ca]), np.array([0, ca, -sa])
    assert np.array_equal(straight.rotation_camera_from_world(), np.stack([cb * x1 + sb * y1, -sb * x1 + cb * y1, z1]))


def test_the_turning_walk_follows_its_heading_and_obstacles_enter_and_leave():
    rate, t_s = synthetic.OBSTACLE_WALK["yaw_rate_rad_s"], 99 / 30.0
    small = synthetic.Rig(shape=(60, 100), focal_px=525.0 * 100 / 640)
    # the first and the 100th frame of the walk at 30 fps: a walk of two frames 3.3 s apart
    first, last = (f.rig for f in synthetic.walk(synthetic.obstacle_world(), small, 2, fps=1 / t_s, yaw_rate_rad_s=rate,
                                                supersample=1, bob_amplitude_m=0.0, sway_rad=0.0))
    radius = synthetic.OBSTACLE_WALK["speed_mps"] / rate
    assert last.yaw_rad == pytest.approx(rate * t_s)
    assert last.lateral_m == pytest.approx(radius * (1 - np.cos(rate * t_s)))
    assert last.forward_m == pytest.approx(radius * np.sin(rate * t_s))
    boxes = synthetic.obstacle_world().boxes
    # box 5 (X 4.0, Y 4.5, on the right) is out of the first view and comes in; box 2 (X -0.9) leaves
    assert _box_visible(first, boxes[5]) == 0 and _box_visible(last, boxes[5]) > 0.005
    assert _box_visible(first, boxes[2]) > 0.005 and _box_visible(last, boxes[2]) == 0


def _box_visible(rig: synthetic.Rig, box: synthetic.Box) -> float:
    """Fraction of the image the box covers, rendered alone on empty ground."""
    frame = synthetic.render(synthetic.World(boxes=(box,)), rig, supersample=1)
    ground_or_sky = frame.free | (frame.labels == synthetic.Label.IGNORE) | ~np.isfinite(frame.depth_m)
    return float(np.mean(~ground_or_sky))


def test_a_walk_that_would_turn_past_backwards_is_refused():
    with pytest.raises(InvalidParameterError) as caught:
        next(iter(synthetic.walk(synthetic.World(), RIG, 100, yaw_rate_rad_s=2.0)))
    assert caught.value.name == "yaw_rate_rad_s"
    with pytest.raises(InvalidParameterError):
        synthetic.Rig(yaw_rad=4.0)


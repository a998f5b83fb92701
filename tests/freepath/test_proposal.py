"""Tests of freepath.proposal: seeds from agreement, refinement, strokes, the simulated annotator."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import synthetic
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.proposal import ProposalParams, Refiner, SeedLabel, Stroke, agreement, clicks_to_target, free_iou, image_similarity, propose, rasterise_strokes, simulated_click
from freepath.result import DetectionResult
from freepath.roi import RegionOfInterest, roi_mask
from freepath.units import PaperUnits
from freepath.detectors.vdisparity import VDisparityParams

SHAPE = (240, 400)  # lopsided: rows != cols


def _result(name: str, free: np.ndarray, roi: np.ndarray | None = None) -> DetectionResult:
    roi = np.ones(free.shape, bool) if roi is None else roi
    return DetectionResult(method=name, certainty=(free & roi).astype(np.float32), free=free & roi, roi=roi)


@pytest.fixture(scope="module")
def world_frame():
    """The easy synthetic world at 240x400: exact disparity (sky NaN), image and labels."""
    rig = synthetic.Rig(shape=SHAPE, focal_px=300.0)
    frame = synthetic.render(synthetic.easy_world(), rig, supersample=1)
    disparity = np.where(frame.disparity > 0, frame.disparity, np.nan).astype(np.float32)
    return rig, frame, disparity


@pytest.fixture(scope="module")
def detections(world_frame):
    rig, frame, disparity = world_frame
    units = PaperUnits(max_disparity_px=32.0)
    params = {
        "fuzzy": freepath.detectors.fuzzy.FuzzyParams(units=units),
        "linear": freepath.detectors.linear.LinearParams(units=units),
        "vdisparity": VDisparityParams.for_rig(baseline_m=rig.baseline_m, height_m=rig.height_m,
                                               pitch_rad=rig.pitch_rad, max_disparity_px=32.0),
    }
    return [freepath.detect(name, disparity, params=p) for name, p in params.items()]


# --------------------------------------------------------------------------
# Agreement and seeds
# --------------------------------------------------------------------------


def test_agreement_is_a_majority_of_the_methods_that_vote_there():
    free_a = np.zeros(SHAPE, bool)
    free_a[:, :200] = True
    free_b = np.zeros(SHAPE, bool)
    free_b[:, :100] = True
    bottom = roi_mask(SHAPE, RegionOfInterest.BOTTOM_QUARTER)
    results = [_result("a", free_a), _result("b", free_b), _result("c", free_a, roi=bottom)]
    agreed_free, agreed_not = agreement(results, params=ProposalParams())
    # above the bottom quarter two vote: a tie (cols 100..199) stays unlabelled
    assert agreed_free[0, 50] and not agreed_free[0, 150] and not agreed_not[0, 150] and agreed_not[0, 300]
    # in the bottom quarter three vote: 2 of 3 call cols 100..199 free
    assert agreed_free[-1, 150] and agreed_not[-1, 300]
    assert not (agreed_free & agreed_not).any()


def test_the_path_plane_is_recovered_from_exact_ground(world_frame, detections):
    rig, frame, disparity = world_frame
    proposal = propose(frame.left, disparity, detections)
    assert proposal.plane is not None
    ground = frame.labels == FREE
    rows, cols = np.nonzero(ground)
    predicted = proposal.plane[0] * cols + proposal.plane[1] * rows + proposal.plane[2]
    assert np.median(np.abs(predicted - disparity[rows, cols])) < 0.05  # px


def test_no_agreement_gives_no_plane_and_no_free_seeds(world_frame):
    _, frame, disparity = world_frame
    nothing = np.zeros(SHAPE, bool)
    proposal = propose(frame.left, disparity, [_result("a", nothing)])
    assert proposal.plane is None
    assert not (proposal.seeds == SeedLabel.FREE).any()
    assert (proposal.mask == NOT_FREE).all()


# --------------------------------------------------------------------------
# The proposal on the synthetic world
# --------------------------------------------------------------------------


@pytest.mark.parametrize("refiner", list(Refiner))
def test_proposal_matches_the_worlds_truth(world_frame, detections, refiner):
    _, frame, disparity = world_frame
    proposal = propose(frame.left, disparity, detections, params=ProposalParams(refiner=refiner))
    assert proposal.mask.shape == SHAPE and proposal.mask.dtype == np.uint8
    assert set(np.unique(proposal.mask)) <= {NOT_FREE, FREE}
    assert free_iou(proposal.mask, frame.labels) >= 0.85


def test_proposal_of_a_grey_and_a_colour_image_agree(world_frame, detections):
    _, frame, disparity = world_frame
    grey = propose(frame.left, disparity, detections).mask
    colour = propose(cv2.cvtColor(frame.left, cv2.COLOR_GRAY2BGR), disparity, detections).mask
    assert free_iou(grey, colour) > 0.95


def test_the_previous_mask_seeds_the_frame_unless_the_scene_changed(world_frame, detections):
    _, frame, disparity = world_frame
    truth = np.where(frame.labels == IGNORE, NOT_FREE, frame.labels).astype(np.uint8)
    same = propose(frame.left, disparity, detections, previous=truth)
    assert same.used_previous
    assert free_iou(same.mask, frame.labels) >= free_iou(propose(frame.left, disparity, detections).mask,
                                                         frame.labels) - 0.01
    unrelated = np.zeros(SHAPE, np.uint8)
    unrelated[:60] = FREE  # free sky: nothing like this frame
    assert not propose(frame.left, disparity, detections, previous=unrelated).used_previous


# --------------------------------------------------------------------------
# Strokes
# --------------------------------------------------------------------------


def test_a_click_disc_takes_its_label_even_against_hard_seeds(world_frame, detections):
    _, frame, disparity = world_frame
    before = propose(frame.left, disparity, detections)
    rows, cols = np.nonzero(before.seeds == SeedLabel.NOT_FREE)
    row, col = int(rows[len(rows) // 2]), int(cols[len(cols) // 2])
    click = Stroke(label=FREE, points_rc=np.array([[row, col]], float), radius_px=5.0)
    after = propose(frame.left, disparity, detections, strokes=[click])
    disc = rasterise_strokes([click], SHAPE) == FREE
    assert disc.sum() > 50 and (after.mask[disc] == FREE).all()
    assert (after.strokes[disc] == FREE).all()


def test_later_strokes_win_where_they_overlap():
    first = Stroke(label=FREE, points_rc=np.array([[50.0, 60.0], [50.0, 200.0]]), radius_px=4.0)
    second = Stroke(label=NOT_FREE, points_rc=np.array([[50.0, 100.0]]), radius_px=6.0)
    canvas = rasterise_strokes([first, second], SHAPE)
    assert canvas[50, 100] == NOT_FREE and canvas[50, 180] == FREE and canvas[0, 0] == IGNORE
    # the polyline runs along the row: the column axis is the long one
    assert canvas[50, 62:198].min() <= FREE and canvas[60, 150] == IGNORE


def test_rasterised_strokes_at_half_scale_keep_their_place():
    click = Stroke(label=FREE, points_rc=np.array([[100.0, 300.0]]), radius_px=8.0)
    half = rasterise_strokes([click], SHAPE, scale=0.5)
    assert half.shape == (120, 200)
    rows, cols = np.nonzero(half == FREE)
    assert abs(rows.mean() - 50) < 1 and abs(cols.mean() - 150) < 1


@pytest.mark.parametrize("point", [(-3.0, 10.0), (10.0, 400.0), (240.0, 5.0)])
def test_a_stroke_outside_the_image_is_refused(point):
    with pytest.raises(InvalidInputError, match="within the 400x240 image"):
        rasterise_strokes([Stroke(label=FREE, points_rc=np.array([point]))], SHAPE)


@pytest.mark.parametrize(
    "kwargs, name",
    [({"label": 2, "points_rc": [[1.0, 1.0]]}, "label"), ({"label": 1, "points_rc": []}, "points_rc"),
     ({"label": 1, "points_rc": [[1.0, np.nan]]}, "points_rc"), ({"label": 1, "points_rc": [[1.0, 1.0]], "radius_px": 0.0},
                                                              "radius_px")],
)
def test_malformed_strokes_are_refused(kwargs, name):
    with pytest.raises((InvalidInputError, InvalidParameterError), match=name):
        Stroke(**kwargs)


@settings(max_examples=25, deadline=None)
@given(
    clicks=st.lists(
        st.tuples(st.integers(0, SHAPE[0] - 1), st.integers(0, SHAPE[1] - 1), st.sampled_from([FREE, NOT_FREE]),
                  st.floats(1.0, 12.0)),
        min_size=1, max_size=4,
    )
)
def test_every_stroke_pixel_carries_its_label(world_frame, detections, clicks):
    _, frame, disparity = world_frame
    strokes = [Stroke(label=label, points_rc=np.array([[r, c]], float), radius_px=rad) for r, c, label, rad in clicks]
    proposal = propose(frame.left, disparity, detections, strokes=strokes)
    drawn = rasterise_strokes(strokes, SHAPE)
    assert proposal.mask.shape == SHAPE and set(np.unique(proposal.mask)) <= {NOT_FREE, FREE}
    labelled = drawn != IGNORE
    assert (proposal.mask[labelled] == drawn[labelled]).all()


# --------------------------------------------------------------------------
# The simulated annotator
# --------------------------------------------------------------------------


def test_the_click_is_the_middle_of_the_largest_wrong_region():
    truth = np.zeros(SHAPE, np.uint8)
    truth[100:200, 50:350] = FREE
    mask = truth.copy()
    mask[120:160, 60:180] = NOT_FREE  # 40x120 wrong, centre (139.5, 119.5)
    mask[10:20, 10:20] = FREE  # smaller wrong region
    click = simulated_click(mask, truth)
    assert click.label == FREE
    row, col = click.points_rc[0]
    assert abs(row - 139.5) <= 1 and 60 + 19 <= col <= 180 - 20  # interior, >= 20 px from the border


def test_the_image_border_counts_as_the_regions_border():
    truth = np.zeros(SHAPE, np.uint8)
    mask = truth.copy()
    mask[:, :30] = FREE  # a strip along the left edge
    row, col = simulated_click(mask, truth).points_rc[0]
    assert 13 <= col <= 16


def test_no_click_when_every_labelled_pixel_is_right():
    truth = np.full(SHAPE, IGNORE, np.uint8)
    truth[100:] = FREE
    mask = np.zeros(SHAPE, np.uint8)
    mask[100:] = FREE  # wrong only where ignored
    assert simulated_click(mask, truth) is None


def test_clicks_to_target_counts_the_clicks_of_a_segmenter():
    truth = np.zeros(SHAPE, np.uint8)
    truth[100:, :] = FREE
    holes = [(110, 20), (150, 200), (200, 350)]

    def segment(strokes):
        mask = truth.copy()
        for r, c in holes:
            mask[r - 8 : r + 8, c - 8 : c + 8] = NOT_FREE
        for s in strokes:  # a click repairs the hole it lands in
            r, c = s.points_rc[0].astype(int)
            mask[max(0, r - 8) : r + 9, max(0, c - 8) : c + 9] = truth[max(0, r - 8) : r + 9, max(0, c - 8) : c + 9]
        return mask

    clicks, ious, strokes = clicks_to_target(segment, truth, target_iou=1.0, max_clicks=10)
    assert clicks == 3 and len(strokes) == 3 and ious[-1] == 1.0 and ious[0] < ious[1] < ious[2] < 1.0
    assert clicks_to_target(segment, truth, target_iou=1.0, max_clicks=2)[0] is None


# --------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------


def test_bad_inputs_are_refused(world_frame, detections):
    _, frame, disparity = world_frame
    with pytest.raises(InvalidInputError, match="image"):
        propose(frame.left[:, :-1], disparity, detections)
    with pytest.raises(InvalidInputError, match="results"):
        propose(frame.left, disparity, [])
    with pytest.raises(InvalidInputError, match="previous"):
        propose(frame.left, disparity, detections, previous=np.zeros(SHAPE, np.float32))
    with pytest.raises(InvalidInputError, match="results"):
        propose(frame.left[:100], disparity[:100], detections)


@pytest.mark.parametrize(
    "field, value",
    [("scale", 0.0), ("scale", 1.5), ("seed_erosion_px", -1), ("colour_bins", 1), ("refiner", "graph_cut"),
     ("obstacle_factor", 0.5), ("iterations", 0), ("stroke_reach_px", -2), ("previous_min_overlap", 2.0)],
)
def test_bad_settings_are_refused(field, value):
    with pytest.raises(InvalidParameterError, match=field):
        dataclasses.replace(ProposalParams(), **{field: value})


def test_the_previous_mask_of_another_place_is_not_used(world_frame, detections):
    _, frame, disparity = world_frame
    truth = np.where(frame.labels == IGNORE, NOT_FREE, frame.labels).astype(np.uint8)
    other = np.ascontiguousarray(frame.left[::-1])  # another picture: the same frame upside down
    assert image_similarity(frame.left, frame.left) == pytest.approx(1.0)
    assert image_similarity(frame.left, other) < 0.85
    assert propose(frame.left, disparity, detections, previous=truth, previous_image=frame.left).used_previous
    assert not propose(frame.left, disparity, detections, previous=truth, previous_image=other).used_previous


def test_image_similarity_of_the_next_frame_of_a_walk_is_high():
    rig = synthetic.Rig(shape=SHAPE, focal_px=300.0)
    first, second = list(synthetic.walk(synthetic.easy_world(), rig, 2, supersample=1))
    assert image_similarity(first.left, second.left) >= 0.85

"""Tests of freepath.proposal: seeds from agreement, refinement, cues, strokes, the context, the simulated annotator."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import freepath
from freepath import synthetic
from freepath.detectors.vdisparity import VDisparityParams
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.metrics import FREE, IGNORE, NOT_FREE
from freepath.proposal import (
    Interaction,
    ProposalContext,
    ProposalParams,
    Refiner,
    SeedLabel,
    Stroke,
    agreement,
    clicks_to_target,
    free_iou,
    image_similarity,
    prepare,
    propose,
    rasterise_strokes,
    simulated_click,
    simulated_stroke,
)
from freepath.result import DetectionResult
from freepath.roi import RegionOfInterest, roi_mask
from freepath.units import PaperUnits
from tests.kitti_split import held_apart_frames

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
     ("obstacle_factor", 0.5), ("iterations", 0), ("stroke_reach_px", -2), ("previous_min_overlap", 2.0),
     ("superpixel_side_px", 1.0), ("superpixel_compactness", 0.0), ("geometry_weight", -1.0), ("colour_sigma", 0.0),
     ("height_sigma", -1.0), ("edge_weight", 1.5), ("stroke_geodesic_reach", 0.0), ("keep_connected", 1),
     ("boundary_radius_px", 65), ("band_px", -1), ("free_bias", float("nan")), ("reach_colour_sigma", 0.0)],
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


# --------------------------------------------------------------------------
# The superpixel cut: cues, clicks that flip their region, the context
# --------------------------------------------------------------------------

HORIZON_ROW = 40


@dataclasses.dataclass(frozen=True, eq=False)
class CueResult(DetectionResult):
    """A result carrying the fused detector's cues, as freepath/detectors/fused.py's FusedResult does."""

    ground_departure_px: np.ndarray | None = None
    edges: np.ndarray | None = None
    appearance: np.ndarray | None = None
    plane: np.ndarray | None = None


def _flat_scene(shape=SHAPE, *, patch=None, patch_colour=(60, 150, 60), seed=0):
    """Level ground ``d = 0.2 (row - 40)`` (NaN above), a grey image with noise and optionally a patch of another colour.

    Returns the image, the disparity and one result calling every valid pixel free.
    """
    rng = np.random.default_rng(seed)
    rows = np.arange(shape[0], dtype=np.float32)[:, None]
    disparity = np.broadcast_to(0.2 * (rows - HORIZON_ROW), shape).astype(np.float32).copy()
    disparity[disparity <= 0] = np.nan
    image = np.clip(120 + rng.normal(0, 3, shape + (3,)), 0, 255).astype(np.uint8)
    if patch is not None:
        image[patch] = np.clip(np.array(patch_colour) + rng.normal(0, 3, image[patch].shape), 0, 255).astype(np.uint8)
    free = np.isfinite(disparity)
    return image, disparity, _result("all", free)


def _cue_result(base: DetectionResult, **cues) -> CueResult:
    return CueResult(method="cues", certainty=base.certainty, free=base.free, roi=base.roi, **cues)


def test_a_click_flips_the_coherent_region_it_falls_in():
    patch = (slice(90, 170), slice(230, 340))  # a lawn at ground level, 80 x 110 px
    image, disparity, everything = _flat_scene(patch=patch)
    appearance = np.ones(SHAPE, np.float32)  # the cue calls the lawn free ground too: the proposal is wrong there
    cues = _cue_result(everything, appearance=appearance)
    params = ProposalParams()
    context = prepare(image, disparity, [everything, cues], params=params)
    before = propose(image, disparity, [everything, cues], context=context).mask
    lawn = np.zeros(SHAPE, bool)
    lawn[patch] = True
    assert (before[lawn] == FREE).mean() > 0.9
    click = Stroke(label=NOT_FREE, points_rc=np.array([[130.0, 285.0]]), radius_px=3.0)
    after = propose(image, disparity, [everything, cues], strokes=[click], context=context).mask
    disc = rasterise_strokes([click], SHAPE) == NOT_FREE
    assert disc.sum() < 50  # the disc alone is a tiny part of the lawn (8800 px)
    assert (after[lawn] == NOT_FREE).mean() >= 0.95
    ground = np.isfinite(disparity) & ~cv2.dilate(lawn.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert (after[ground] == FREE).mean() >= 0.95


def test_the_fused_cues_are_used_when_a_result_gives_them():
    image, disparity, everything = _flat_scene()
    box = np.zeros(SHAPE, bool)
    box[120:200, 60:160] = True
    departure = np.where(np.isfinite(disparity), 0.0, np.nan).astype(np.float32)
    departure[box] = 5.0  # 5 px above the ground: a raised kerb the flat disparity does not show
    plane = np.array([0.0, 0.2, -0.2 * HORIZON_ROW])
    edges = np.zeros(SHAPE, bool)
    edges[120, 60:160] = True
    cues = _cue_result(everything, ground_departure_px=departure, edges=edges, plane=plane)
    without = prepare(image, disparity, [everything])
    assert without.cue_sources == {"departure": "own", "edges": "own", "appearance": "own"}
    context = prepare(image, disparity, [everything, cues])
    assert context.cue_sources["departure"] == "cues" and context.cue_sources["edges"] == "cues"
    np.testing.assert_array_equal(context.edges, edges)
    np.testing.assert_allclose(context.departure_px[box], 5.0)
    plain = propose(image, disparity, [everything], context=without).mask
    cued = propose(image, disparity, [everything, cues], context=context).mask
    assert (plain[box] == FREE).mean() > 0.9  # geometry alone: level ground
    assert (cued[box] == NOT_FREE).mean() > 0.9
    rest = np.isfinite(disparity) & ~cv2.dilate(box.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert (cued[rest] == FREE).mean() > 0.9


def test_the_appearance_cue_demotes_ground_of_another_look():
    image, disparity, everything = _flat_scene()
    region = np.zeros(SHAPE, bool)
    region[100:170, 250:380] = True
    appearance = np.full(SHAPE, 0.9, np.float32)
    appearance[region] = 0.0
    cues = _cue_result(everything, appearance=appearance)
    params = ProposalParams(appearance_weight=2.0)
    mask = propose(image, disparity, [everything, cues], params=params).mask
    assert prepare(image, disparity, [everything, cues], params=params).cue_sources["appearance"] == "cues"
    # a border no image edge shows is found to a superpixel (12 px) only: 6 px of 70 x 130 may go either way
    assert (mask[region] == NOT_FREE).mean() > 0.85
    assert (propose(image, disparity, [everything], params=params).mask[region] == FREE).mean() > 0.9


def test_cues_of_the_wrong_shape_or_kind_are_not_taken():
    image, disparity, everything = _flat_scene()
    odd = _cue_result(everything, ground_departure_px=np.zeros((10, 10), np.float32),
                      edges=np.zeros(SHAPE, np.float32), appearance=np.zeros(SHAPE, np.uint8))
    assert prepare(image, disparity, [everything, odd]).cue_sources == {"departure": "own", "edges": "own",
                                                                       "appearance": "own"}


def test_the_context_gives_the_same_mask_as_a_full_proposal(world_frame, detections):
    _, frame, disparity = world_frame
    strokes = [Stroke(label=NOT_FREE, points_rc=np.array([[200.0, 30.0], [220.0, 90.0]]), radius_px=4.0),
               Stroke(label=FREE, points_rc=np.array([[150.0, 300.0]]), radius_px=5.0)]
    context = prepare(frame.left, disparity, detections)
    assert isinstance(context, ProposalContext) and context.shape == SHAPE
    with_context = propose(frame.left, disparity, detections, strokes=strokes, context=context)
    whole = propose(frame.left, disparity, detections, strokes=strokes)
    np.testing.assert_array_equal(with_context.mask, whole.mask)
    np.testing.assert_array_equal(with_context.seeds, whole.seeds)


def test_a_context_of_other_settings_or_shape_is_refused(world_frame, detections):
    _, frame, disparity = world_frame
    context = prepare(frame.left, disparity, detections)
    with pytest.raises(InvalidInputError, match="context"):
        propose(frame.left, disparity, detections, params=ProposalParams(band_px=2), context=context)
    with pytest.raises(InvalidInputError, match="context"):
        propose(frame.left, disparity, detections, context="a context")
    with pytest.raises(InvalidInputError, match="image"):
        propose(frame.left[:, :-2], disparity, detections, context=context)
    # the same settings, spelled again, are the context's
    assert propose(frame.left, disparity, detections, params=ProposalParams(), context=context).mask.shape == SHAPE


@settings(max_examples=15, deadline=None)
@given(
    lines=st.lists(
        st.tuples(st.lists(st.tuples(st.floats(0, SHAPE[0] - 1), st.floats(0, SHAPE[1] - 1)), min_size=1, max_size=5),
                  st.sampled_from([FREE, NOT_FREE]), st.floats(1.0, 10.0)),
        min_size=1, max_size=3,
    )
)
def test_every_polyline_pixel_carries_its_label_and_the_mask_is_binary(world_frame, detections, superpixel_context,
                                                                       lines):
    _, frame, disparity = world_frame
    strokes = [Stroke(label=label, points_rc=np.array(points), radius_px=rad) for points, label, rad in lines]
    proposal = propose(frame.left, disparity, detections, strokes=strokes, context=superpixel_context)
    drawn = rasterise_strokes(strokes, SHAPE)
    assert proposal.mask.shape == SHAPE and proposal.mask.dtype == np.uint8
    assert set(np.unique(proposal.mask)) <= {NOT_FREE, FREE}
    labelled = drawn != IGNORE
    assert (proposal.mask[labelled] == drawn[labelled]).all()
    free_drawn = drawn == FREE
    assert (proposal.seeds[free_drawn] == SeedLabel.FREE).all()


@pytest.fixture(scope="module")
def superpixel_context(world_frame, detections):
    _, frame, disparity = world_frame
    return prepare(frame.left, disparity, detections)


def test_the_superpixel_cut_of_a_lopsided_tall_frame():
    shape = (300, 180)  # taller than wide
    image, disparity, everything = _flat_scene(shape, patch=(slice(60, 140), slice(20, 100)), seed=3)
    proposal = propose(image, disparity, [everything])
    assert proposal.mask.shape == shape and set(np.unique(proposal.mask)) <= {NOT_FREE, FREE}
    # the grey ground under the camera is free; the sky (no disparity, beyond the horizon) is not
    assert (proposal.mask[-40:, 60:120] == FREE).all() and (proposal.mask[:HORIZON_ROW - 5] == NOT_FREE).all()


# --------------------------------------------------------------------------
# The simulated annotator's strokes
# --------------------------------------------------------------------------


def _strip_scene():
    truth = np.zeros(SHAPE, np.uint8)
    truth[100:, :] = FREE
    mask = truth.copy()
    mask[150:172, 20:380] = NOT_FREE  # one long wrong strip, 22 px tall
    return truth, mask


def test_the_stroke_runs_along_the_largest_wrong_region_inside_it():
    truth, mask = _strip_scene()
    mask[10:20, 10:20] = FREE  # a smaller wrong region elsewhere
    stroke = simulated_stroke(mask, truth, radius_px=4.0)
    assert stroke.label == FREE and len(stroke.points_rc) >= 2
    cols = stroke.points_rc[:, 1]
    assert cols.max() - cols.min() >= 300  # along the strip's long axis
    drawn = rasterise_strokes([stroke], SHAPE) == FREE
    wrong = mask != truth
    assert drawn.any() and wrong[drawn].all()  # the brush never paints a right pixel
    assert simulated_stroke(truth, truth) is None


def test_a_region_too_thin_for_the_brush_gets_a_click():
    truth = np.zeros(SHAPE, np.uint8)
    mask = truth.copy()
    mask[100:104, 50:300] = FREE  # 4 px tall: thinner than a 6 px brush
    stroke = simulated_stroke(mask, truth, radius_px=6.0)
    assert stroke.label == NOT_FREE and len(stroke.points_rc) == 1


def test_a_stroke_counts_as_one_interaction():
    truth, wrong_mask = _strip_scene()

    def segment(strokes):  # a segmenter that repairs what the brush covers, and 8 px beyond
        mask = wrong_mask.copy()
        for s in strokes:
            near = rasterise_strokes([dataclasses.replace(s, radius_px=s.radius_px + 8)], SHAPE) != IGNORE
            mask[near] = truth[near]
        return mask

    strokes_needed, ious, strokes = clicks_to_target(segment, truth, target_iou=0.999, max_clicks=10,
                                                     interaction=Interaction.STROKE)
    clicks_needed, _, _ = clicks_to_target(segment, truth, target_iou=0.999, max_clicks=10)
    assert strokes_needed == 1 and len(strokes) == 1 and ious[0] < 0.97 and ious[-1] >= 0.999
    assert clicks_needed is None  # 10 clicks of 10 px do not cover a 360 px strip
    with pytest.raises(InvalidParameterError, match="interaction"):
        clicks_to_target(segment, truth, interaction="stroke")


# --------------------------------------------------------------------------
# KITTI: the held-apart frames of the seeded split
# --------------------------------------------------------------------------


def _kitti_held_apart():
    """(image, disparity, results, truth) of KITTI's held-apart frames, with fused, curb and the default detectors."""
    return [(p.left, p.disparity, p.results, truth) for p, truth in held_apart_frames(KITTI_METHODS)]


KITTI_METHODS = ("fuzzy", "linear", "vdisparity", "curb", "fused")


def test_kitti_held_apart_frames():
    frames = _kitti_held_apart()
    assert len(frames) == 8
    ious, noc85, noc90 = [], [], []
    for image, disparity, results, truth in frames:
        context = prepare(image, disparity, results)
        assert context.cue_sources["departure"] == "fused" and context.cue_sources["appearance"] == "fused"

        def segment(strokes, image=image, disparity=disparity, results=results, context=context):
            return propose(image, disparity, results, strokes=strokes, context=context).mask

        clicks, curve, _ = clicks_to_target(segment, truth, target_iou=0.90, max_clicks=20)
        ious.append(curve[0])
        noc90.append(21 if clicks is None else clicks)
        noc85.append(next((k for k, value in enumerate(curve) if value >= 0.85), 21))
    measured = (np.mean(ious), np.mean(noc85), np.mean(noc90))
    # measured (benchmarks/annotate_quality.py, held apart, clicks): IoU 0.822, NoC@85 1.88, NoC@90 6.50
    assert measured[0] >= 0.79, measured
    assert measured[1] <= 2.6, measured
    assert measured[2] <= 8.0, measured

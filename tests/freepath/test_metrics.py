"""Tests of freepath.metrics: per-frame measures, aggregation, KITTI-style curve."""

from __future__ import annotations

import math
import warnings

import cv2
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError
from freepath.metrics import (
    KITTI_N_THRESHOLDS, METRIC_KEYS, CurveAccumulator, FrameMetrics, curve, frame_metrics, pool, summarize,
)
from tests.conftest import data_path

RATIO_KEYS = ("precision", "accuracy", "pacc", "fpr", "fnr", "iou", "f1")

# A 3x4 map: 5 pixels labelled free, 5 not free, 2 ignored (255).
# threshold 0.5 -> TP 3, FN 2, TN 4, FP 1.
GT_3X4 = np.array(
    [
        [1, 1, 0, 0],
        [1, 1, 0, 255],
        [1, 0, 0, 255],
    ],
    dtype=np.uint8,
)
CERTAINTY_3X4 = np.array(
    [
        [0.75, 0.75, 0.25, 0.75],
        [0.75, 0.25, 0.25, 0.00],
        [0.25, 0.25, 0.25, 1.00],
    ]
)


def _metrics_dict(certainty, ground_truth, **kwargs) -> dict[str, float]:
    return frame_metrics(certainty, ground_truth, **kwargs).as_dict()


# ---------------------------------------------------------------------------
# per frame, by hand
# ---------------------------------------------------------------------------


def test_hand_computed_3x4_frame():
    m = frame_metrics(CERTAINTY_3X4, GT_3X4)
    assert (m.tp, m.tn, m.fp, m.fn, m.n_labelled) == (3, 4, 1, 2, 10)
    # squared errors: 7 pixels off by 0.25, 3 off by 0.75 -> 2.125 / 10
    assert m.mse == 0.2125
    assert m.precision == 0.75
    assert m.accuracy == 0.7
    assert m.pacc == pytest.approx(0.725, rel=1e-15)
    assert m.fpr == 0.2
    assert m.fnr == 0.4
    assert m.iou == 0.5
    assert m.f1 == pytest.approx(2 / 3, rel=1e-15)


def test_as_dict_gives_floats_for_every_field():
    d = frame_metrics(CERTAINTY_3X4, GT_3X4).as_dict()
    assert list(d) == ["tp", "tn", "fp", "fn", "n_labelled", "squared_error", *METRIC_KEYS]
    assert all(type(v) is float for v in d.values())
    assert d["tp"] == 3.0 and d["n_labelled"] == 10.0 and d["squared_error"] == 2.125


def test_float32_certainty_gives_the_same_measures():
    np.testing.assert_equal(
        _metrics_dict(CERTAINTY_3X4.astype(np.float32), GT_3X4), _metrics_dict(CERTAINTY_3X4, GT_3X4)
    )


def test_free_overrides_threshold_but_not_mse():
    free = np.zeros(GT_3X4.shape, dtype=bool)
    free[0, :] = True  # (0,0),(0,1) free & labelled free; (0,2),(0,3) labelled not free
    m = frame_metrics(CERTAINTY_3X4, GT_3X4, free=free, threshold=0.9)
    assert (m.tp, m.tn, m.fp, m.fn) == (2, 3, 2, 3)
    assert m.mse == 0.2125


def test_threshold_is_inclusive():
    gt = np.array([[1, 0, 1, 0]], dtype=np.uint8)
    below = np.nextafter(0.5, 0.0)
    certainty = np.array([[0.5, 0.5, below, below]])
    m = frame_metrics(certainty, gt, threshold=0.5)
    assert (m.tp, m.fp, m.fn, m.tn) == (1, 1, 1, 1)
    m = frame_metrics(certainty, gt, threshold=below)
    assert (m.tp, m.fp, m.fn, m.tn) == (2, 2, 0, 0)


def test_threshold_zero_and_one():
    gt = np.array([[1, 0], [0, 1], [1, 1]], dtype=np.uint8)
    certainty = np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.999]])
    everything = frame_metrics(certainty, gt, threshold=0.0)
    assert (everything.tp, everything.fp) == (4, 2)
    only_ones = frame_metrics(certainty, gt, threshold=1.0)
    assert (only_ones.tp, only_ones.fp) == (1, 1)


def test_nothing_detected_where_there_is_free_path_gives_precision_zero():
    gt = np.array([[1, 0, 0], [1, 1, 0]], dtype=np.uint8)
    m = frame_metrics(np.zeros((2, 3)), gt)
    assert (m.tp, m.fp, m.tn, m.fn) == (0, 0, 3, 3)
    assert m.precision == 0.0 and m.pacc == 0.25  # half the accuracy, not NaN
    assert m.accuracy == 0.5 and m.fpr == 0.0 and m.fnr == 1.0 and m.iou == 0.0 and m.f1 == 0.0
    assert m.mse == 0.5  # P / N of certainty 0


@pytest.mark.parametrize("certainty", [0.25, 0.75])
def test_no_free_label_leaves_the_free_class_measures_undefined_whatever_is_detected(certainty):
    gt = np.zeros((2, 5), dtype=np.uint8)
    m = frame_metrics(np.full((2, 5), certainty), gt)
    assert m.fpr == (0.0 if certainty < 0.5 else 1.0) and m.accuracy == 1.0 - m.fpr
    assert m.mse == (certainty * certainty)
    for key in ("precision", "pacc", "fnr", "iou", "f1"):
        assert math.isnan(getattr(m, key)), key


def test_all_free_labels_give_nan_fpr():
    gt = np.ones((3, 2), dtype=np.uint8)
    m = frame_metrics(np.full((3, 2), 0.75), gt)
    assert math.isnan(m.fpr)
    assert m.precision == 1.0 and m.fnr == 0.0 and m.mse == 0.0625


def test_no_labelled_pixel_warns_and_gives_nan():
    gt = np.full((2, 3), 255, dtype=np.uint8)
    with pytest.warns(FreepathWarning, match="no labelled pixel"):
        m = frame_metrics(np.full((2, 3), 0.5), gt)
    assert (m.tp, m.tn, m.fp, m.fn, m.n_labelled) == (0, 0, 0, 0, 0)
    assert all(math.isnan(getattr(m, key)) for key in METRIC_KEYS)


def test_ignore_pixels_are_ignored():
    base = _metrics_dict(CERTAINTY_3X4, GT_3X4)
    changed = CERTAINTY_3X4.copy()
    changed[GT_3X4 == 255] = [0.5, 0.125]
    np.testing.assert_equal(_metrics_dict(changed, GT_3X4), base)
    free = CERTAINTY_3X4 >= 0.5
    free[GT_3X4 == 255] = ~free[GT_3X4 == 255]
    np.testing.assert_equal(_metrics_dict(CERTAINTY_3X4, GT_3X4, free=free), base)
    result = curve([CERTAINTY_3X4], [GT_3X4])
    other = curve([changed], [GT_3X4])
    np.testing.assert_equal(other.precision, result.precision)
    assert (other.max_f, other.average_precision) == (result.max_f, result.average_precision)


def test_perfect_detection():
    gt = GT_3X4
    certainty = np.where(gt == 1, 1.0, 0.0)
    certainty[gt == 255] = 0.6  # anything: ignored
    m = frame_metrics(certainty, gt)
    assert m.precision == m.accuracy == m.pacc == m.iou == m.f1 == 1.0
    assert m.mse == 0.0 and m.fpr == 0.0 and m.fnr == 0.0
    result = curve([certainty], [gt])
    assert result.max_f == 1.0
    assert result.average_precision == 1.0
    # the lowest threshold above 0 already separates the classes
    assert result.max_f_index == 1 and result.max_f_threshold == 1 / 255


# ---------------------------------------------------------------------------
# aggregation
# ---------------------------------------------------------------------------


def _three_frames() -> list[FrameMetrics]:
    hand = frame_metrics(CERTAINTY_3X4, GT_3X4)  # mse .2125, precision .75, accuracy .7, fpr .2
    perfect_gt = np.array([[1, 0, 0], [1, 0, 1]], dtype=np.uint8)
    perfect = frame_metrics(perfect_gt.astype(np.float64), perfect_gt)  # mse 0, all 1, fpr 0
    missed = frame_metrics(np.full((2, 3), 0.25), np.ones((2, 3), dtype=np.uint8))  # precision 0, fpr NaN
    return [hand, perfect, missed]


def test_summarize_by_hand():
    s = summarize(_three_frames())
    assert s.n_frames == 3
    assert s.mean["mse"] == pytest.approx((0.2125 + 0.0 + 0.5625) / 3, rel=1e-15)
    assert (s.min["mse"], s.max["mse"]) == (0.0, 0.5625)
    assert s.mean["precision"] == pytest.approx(1.75 / 3, rel=1e-15) and s.n_contributing["precision"] == 3
    assert (s.min["precision"], s.max["precision"]) == (0.0, 1.0)
    assert s.mean["pacc"] == pytest.approx((0.725 + 1.0 + 0.0) / 3, rel=1e-15)
    assert s.mean["accuracy"] == pytest.approx(1.7 / 3, rel=1e-15)
    assert (s.min["accuracy"], s.max["accuracy"]) == (0.0, 1.0)
    assert s.mean["fpr"] == pytest.approx(0.1, rel=1e-15) and s.n_contributing["fpr"] == 2
    assert s.mean["fnr"] == pytest.approx(1.4 / 3, rel=1e-15) and s.n_contributing["fnr"] == 3
    assert set(s.mean) == set(s.min) == set(s.max) == set(s.pooled) == set(s.n_contributing) == set(METRIC_KEYS)
    # pooled: TP 3+3+0, FP 1+0+0, FN 2+0+6, TN 4+3+0 over 10 + 6 + 6 pixels
    assert s.pooled["precision"] == 6 / 7 and s.pooled["accuracy"] == 13 / 22
    assert s.pooled["fpr"] == 1 / 8 and s.pooled["fnr"] == 8 / 14 and s.pooled["iou"] == 6 / 15
    assert s.pooled["mse"] == pytest.approx((2.125 + 0.0 + 6 * 0.5625) / 22, rel=1e-15)
    assert s.pooled["pacc"] == pytest.approx((6 / 7 + 13 / 22) / 2, rel=1e-15)


def test_detecting_nothing_on_a_hard_frame_does_not_raise_the_mean_pacc():
    """One perfect frame and one frame, all free path, where nothing is detected: mean PACC 0.5, not 1.0."""
    labels = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 0, 0], [1, 1, 1, 1, 0]], dtype=np.uint8)  # 3 x 5
    perfect = frame_metrics(labels.astype(np.float64), labels)
    hard = np.ones((3, 5), dtype=np.uint8)
    nothing = frame_metrics(np.zeros((3, 5)), hard)
    assert (perfect.pacc, nothing.precision, nothing.accuracy, nothing.pacc) == (1.0, 0.0, 0.0, 0.0)
    summary = summarize([perfect, nothing])
    assert summary.mean["pacc"] == 0.5 and summary.n_contributing["pacc"] == 2
    assert summary.mean["precision"] == 0.5 and summary.mean["iou"] == 0.5
    # a detector that finds half of the hard frame's free path beats detecting nothing there
    half = np.zeros((3, 5))
    half[:, :2] = 1.0
    some = frame_metrics(half, hard)
    assert summarize([perfect, some]).mean["pacc"] > summary.mean["pacc"]
    # pooled: TP 9 + 0, FP 0, FN 0 + 15, TN 6 over 30 pixels
    assert summary.pooled["precision"] == 1.0 and summary.pooled["accuracy"] == 15 / 30
    assert summary.pooled["pacc"] == 0.75 and summary.pooled["fnr"] == 15 / 24


def test_an_empty_detection_scores_the_floor_of_maxf_and_ap():
    """Certainty 0 everywhere is detected free only at threshold 0, where every pixel is."""
    labels = np.array([[1, 1, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0]], dtype=np.uint8)  # P = 6, N = 6
    empty = curve([np.zeros(labels.shape)], [labels])
    assert empty.max_f == 2 * 6 / (2 * 6 + 6) and empty.average_precision == 6 / 12
    np.testing.assert_array_equal(empty.precision[1:], 0.0)
    poor = np.where(labels == 1, 0.3, 0.6)  # worse than chance at every threshold above 0
    worse = curve([poor], [labels])
    assert worse.max_f >= empty.max_f and worse.average_precision >= empty.average_precision


def test_pool_sums_the_counts_before_any_ratio():
    frames = _three_frames()
    pooled = pool(frames)
    assert (pooled.tp, pooled.tn, pooled.fp, pooled.fn, pooled.n_labelled) == (6, 7, 1, 8, 22)
    assert pooled.squared_error == pytest.approx(2.125 + 6 * 0.0625 * 9, rel=1e-15)
    assert pooled.mse == pytest.approx(pooled.squared_error / 22, rel=1e-15)
    assert summarize(frames).pooled == {key: getattr(pooled, key) for key in METRIC_KEYS}
    with pytest.warns(FreepathWarning):
        unlabelled = frame_metrics(np.zeros((2, 2)), np.full((2, 2), 255, dtype=np.uint8))
    np.testing.assert_equal(pool([*frames, unlabelled]).as_dict(), pooled.as_dict())  # adds nothing
    assert all(math.isnan(v) for v in summarize([unlabelled]).pooled.values())
    with pytest.raises(InvalidInputError) as info:
        pool([])
    assert info.value.argument == "frames"


def test_summarize_all_nan_metric_gives_nan_without_numpy_warning():
    with pytest.warns(FreepathWarning):
        empty = frame_metrics(np.zeros((2, 2)), np.full((2, 2), 255, dtype=np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = summarize([empty, empty])
    assert s.n_frames == 2
    for key in METRIC_KEYS:
        assert s.n_contributing[key] == 0
        assert math.isnan(s.mean[key]) and math.isnan(s.min[key]) and math.isnan(s.max[key])


def test_summarize_single_frame_equals_the_frame():
    frame = frame_metrics(CERTAINTY_3X4, GT_3X4)
    s = summarize((frame,))
    for key in METRIC_KEYS:
        assert s.mean[key] == s.min[key] == s.max[key] == getattr(frame, key)


@pytest.mark.parametrize("frames", [[], (), iter([])])
def test_summarize_empty_is_an_error(frames):
    with pytest.raises(InvalidInputError) as info:
        summarize(frames)
    assert info.value.argument == "frames"


@pytest.mark.parametrize("frames", [[1.0], [{"mse": 0.1}], "ab"])
def test_summarize_wrong_items_is_an_error(frames):
    with pytest.raises(InvalidInputError) as info:
        summarize(frames)
    assert info.value.argument == "frames"


def test_summarize_single_frame_not_in_a_sequence_is_an_error():
    with pytest.raises(InvalidInputError) as info:
        summarize(frame_metrics(CERTAINTY_3X4, GT_3X4))
    assert info.value.argument == "frames"


# ---------------------------------------------------------------------------
# curve
# ---------------------------------------------------------------------------

# free pixels at certainty 0.9, 0.6, 0.3; not-free pixels at 0.4, 0.2, 0.1; with
# 5 thresholds (0, .25, .5, .75, 1): TP = 3, 3, 2, 1, 0 and FP = 3, 1, 0, 0, 0.
CURVE_FREE = [0.9, 0.6, 0.3]
CURVE_NOT_FREE = [0.4, 0.2, 0.1]


def _curve_frames():
    first_c = np.array([[0.9, 0.4], [0.7, 0.0]])
    first_g = np.array([[1, 0], [255, 255]], dtype=np.uint8)
    second_c = np.array([[0.6, 0.3, 0.2], [0.1, 0.5, 1.0], [0.0, 0.0, 0.0]])
    second_g = np.array([[1, 1, 0], [0, 255, 255], [255, 255, 255]], dtype=np.uint8)
    return [first_c, second_c], [first_g, second_g]


def test_curve_by_hand_five_thresholds():
    certainties, labels = _curve_frames()
    r = curve(certainties, labels, n_thresholds=5)
    np.testing.assert_array_equal(r.thresholds, [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(r.precision, [0.5, 0.75, 1.0, 1.0, 0.0])  # nothing detected at 1.0: 0, as frame_metrics
    np.testing.assert_array_equal(r.recall, [1.0, 1.0, 2 / 3, 1 / 3, 0.0])
    np.testing.assert_array_equal(r.fpr, [1.0, 1 / 3, 0.0, 0.0, 0.0])
    assert (r.n_positive, r.n_negative) == (3, 3)
    # F = 2TP / (2TP + FP + FN) = 6/9, 6/7, 4/5, 2/4
    assert r.max_f == 6 / 7 and r.max_f_threshold == 0.25 and r.max_f_index == 1
    # recall levels 0 .. 0.6 reach precision 1 (recall 2/3), levels 0.7 .. 1 only 0.75
    assert r.average_precision == pytest.approx((7 * 1.0 + 4 * 0.75) / 11, rel=1e-15)


def test_curve_by_hand_kitti_thresholds():
    certainties, labels = _curve_frames()
    r = curve(certainties, labels)
    assert r.thresholds.size == KITTI_N_THRESHOLDS
    np.testing.assert_array_equal(r.thresholds, np.arange(256) / 255.0)
    # best: detect 0.9, 0.6, 0.3 and 0.4 (F = 6/7), first reached just above 0.2 = 51/255
    assert r.max_f == 6 / 7
    assert r.max_f_index == 52 and r.max_f_threshold == 52 / 255
    # at 51/255 == 0.2 the pixel at 0.2 counts as detected (>=)
    assert r.precision[51] == 3 / 5 and r.precision[52] == 3 / 4
    assert r.average_precision == pytest.approx((7 * 1.0 + 4 * 0.75) / 11, rel=1e-15)


def test_accumulator_equals_one_call_on_concatenated_pixels():
    certainties, labels = _curve_frames()
    accumulator = CurveAccumulator()
    for c, g in zip(certainties, labels):
        accumulator.add(c, g)
    assert accumulator.n_frames == 2
    streamed = accumulator.result()
    row_c = np.concatenate([c.ravel() for c in certainties])[np.newaxis, :]
    row_g = np.concatenate([g.ravel() for g in labels])[np.newaxis, :]
    pooled = curve([row_c], [row_g])
    for name in ("thresholds", "precision", "recall", "fpr"):
        np.testing.assert_array_equal(getattr(streamed, name), getattr(pooled, name))
    assert (streamed.max_f, streamed.max_f_threshold, streamed.average_precision) == (
        pooled.max_f,
        pooled.max_f_threshold,
        pooled.average_precision,
    )


def test_curve_accepts_a_stack_and_generators():
    c = np.stack([CERTAINTY_3X4, CERTAINTY_3X4[::-1]])
    g = np.stack([GT_3X4, GT_3X4[::-1]])
    from_stack = curve(c, g)
    from_gen = curve((x for x in c), (y for y in g))
    np.testing.assert_array_equal(from_stack.precision, from_gen.precision)
    assert from_stack.n_positive == 10 and from_stack.n_negative == 10


def test_curve_precision_matches_frame_metrics_at_every_threshold():
    r = curve([CERTAINTY_3X4], [GT_3X4], n_thresholds=9)
    for k, t in enumerate(r.thresholds):
        m = frame_metrics(CERTAINTY_3X4, GT_3X4, threshold=float(t))
        np.testing.assert_equal(r.precision[k], m.precision)
        assert r.recall[k] == m.tp / (m.tp + m.fn)
        assert r.fpr[k] == m.fpr


def test_average_precision_uses_the_devkit_recall_levels():
    # recall 3/10 does not reach the devkit's level np.arange(0, 1.1, 0.1)[3],
    # which is 0.30000000000000004: that level takes precision 0.5, not 1.
    certainty = np.array([[0.9] * 3 + [0.1] * 7 + [0.3] * 10])
    labels = np.array([[1] * 10 + [0] * 10], dtype=np.uint8)
    r = curve([certainty], [labels], n_thresholds=5)
    np.testing.assert_array_equal(r.recall[:4], [1.0, 0.3, 0.3, 0.3])
    np.testing.assert_array_equal(r.precision[:4], [0.5, 3 / 13, 1.0, 1.0])
    assert r.average_precision == pytest.approx((3 * 1.0 + 8 * 0.5) / 11, rel=1e-15)


def test_curve_without_free_labels_warns_and_gives_nan():
    labels = np.zeros((2, 3), dtype=np.uint8)
    with pytest.warns(FreepathWarning, match="no pixel labelled free"):
        r = curve([np.full((2, 3), 0.5)], [labels])
    assert math.isnan(r.max_f) and math.isnan(r.max_f_threshold) and math.isnan(r.average_precision)
    assert r.max_f_index == -1
    assert np.isnan(r.recall).all() and np.isnan(r.precision).all()  # as frame_metrics: undefined whatever is detected
    assert r.fpr[0] == 1.0 and r.fpr[-1] == 0.0


def test_curve_without_not_free_labels_gives_nan_fpr():
    labels = np.ones((2, 3), dtype=np.uint8)
    r = curve([np.full((2, 3), 0.5)], [labels])
    assert np.isnan(r.fpr).all()
    assert r.max_f == 1.0 and r.average_precision == 1.0


def test_empty_accumulator_warns():
    with pytest.warns(FreepathWarning):
        r = CurveAccumulator().result()
    assert r.n_positive == 0 and r.n_negative == 0 and math.isnan(r.max_f)


def test_accumulator_thresholds_are_a_copy():
    accumulator = CurveAccumulator(n_thresholds=3)
    accumulator.thresholds[:] = 7.0
    np.testing.assert_array_equal(accumulator.thresholds, [0.0, 0.5, 1.0])


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------

GOOD_C = np.full((3, 4), 0.5)
GOOD_G = np.zeros((3, 4), dtype=np.uint8)


@pytest.mark.parametrize(
    "ground_truth",
    [
        np.full((3, 4), 2, dtype=np.uint8),
        np.full((3, 4), 254, dtype=np.uint8),
        np.zeros((3, 4), dtype=bool),
        np.zeros((3, 4), dtype=np.float32),
        np.zeros((3, 4), dtype=np.int64),
        np.zeros((3, 4, 1), dtype=np.uint8),
        np.zeros((4, 3), dtype=np.uint8),
        np.zeros((3, 5), dtype=np.uint8),
        np.zeros((0, 4), dtype=np.uint8),
        [[0, 1]],
    ],
    ids=["label2", "label254", "bool", "float", "int64", "3d", "transposed", "wider", "empty", "list"],
)
def test_bad_ground_truth(ground_truth):
    with pytest.raises(InvalidInputError) as info:
        frame_metrics(GOOD_C, ground_truth)
    assert info.value.argument == "ground_truth"
    with pytest.raises(InvalidInputError) as info:
        CurveAccumulator().add(GOOD_C, ground_truth)
    assert info.value.argument == "ground_truth"


def test_bad_label_message_names_the_values():
    gt = GOOD_G.copy()
    gt[0, :2] = [2, 7]
    with pytest.raises(InvalidInputError, match=r"\[2, 7\]"):
        frame_metrics(GOOD_C, gt)


@pytest.mark.parametrize(
    "certainty",
    [
        np.full((3, 4), 1.5),
        np.full((3, 4), -0.1),
        np.where(np.eye(3, 4, dtype=bool), np.nan, 0.5),
        np.full((3, 4), np.inf),
        np.full((3, 4), 1, dtype=np.uint8),
        np.full((3, 4), True),
        np.full((3, 4, 1), 0.5),
        np.full((0, 0), 0.5),
    ],
    ids=["above1", "negative", "nan", "inf", "uint8", "bool", "3d", "empty"],
)
def test_bad_certainty(certainty):
    with pytest.raises(InvalidInputError) as info:
        frame_metrics(certainty, GOOD_G)
    assert info.value.argument == "certainty"
    with pytest.raises(InvalidInputError) as info:
        CurveAccumulator().add(certainty, GOOD_G)
    assert info.value.argument == "certainty"


@pytest.mark.parametrize(
    "free", [np.zeros((3, 4), dtype=np.uint8), np.zeros((4, 3), dtype=bool), np.zeros((3, 4, 1), dtype=bool)]
)
def test_bad_free(free):
    with pytest.raises(InvalidInputError) as info:
        frame_metrics(GOOD_C, GOOD_G, free=free)
    assert info.value.argument == "free"


@pytest.mark.parametrize("threshold", [1.5, -0.01, math.nan, "0.5", True])
def test_bad_threshold(threshold):
    with pytest.raises(InvalidParameterError) as info:
        frame_metrics(GOOD_C, GOOD_G, threshold=threshold)
    assert info.value.name == "threshold"


@pytest.mark.parametrize("n_thresholds", [1, 0, 2.5, True])
def test_bad_n_thresholds(n_thresholds):
    with pytest.raises(InvalidParameterError) as info:
        CurveAccumulator(n_thresholds=n_thresholds)
    assert info.value.name == "n_thresholds"


def test_curve_bad_iterables():
    with pytest.raises(InvalidInputError) as info:
        curve([], [])
    assert info.value.argument == "certainties"
    with pytest.raises(InvalidInputError) as info:
        curve(GOOD_C, GOOD_G)  # one map, not a sequence of maps
    assert info.value.argument == "certainties"
    with pytest.raises(InvalidInputError) as info:
        curve([GOOD_C, GOOD_C], [GOOD_G])
    assert info.value.argument == "ground_truths"
    with pytest.raises(InvalidInputError) as info:
        curve([GOOD_C], [GOOD_G, GOOD_G])
    assert info.value.argument == "ground_truths"


def test_curve_bad_frame_names_its_index():
    with pytest.raises(InvalidInputError) as info:
        curve([GOOD_C, np.full((3, 4), 2.0)], [GOOD_G, GOOD_G])
    assert info.value.argument == "certainties[1]"
    with pytest.raises(InvalidInputError) as info:
        curve([GOOD_C, GOOD_C], [GOOD_G, GOOD_G.T])
    assert info.value.argument == "ground_truths[1]"


def test_failed_add_leaves_the_accumulator_unchanged():
    accumulator = CurveAccumulator()
    accumulator.add(CERTAINTY_3X4, GT_3X4)
    before = accumulator.result()
    bad = GT_3X4.copy()
    bad[0, 0] = 3
    with pytest.raises(InvalidInputError):
        accumulator.add(CERTAINTY_3X4, bad)
    after = accumulator.result()
    assert accumulator.n_frames == 1
    np.testing.assert_array_equal(after.precision, before.precision)


# ---------------------------------------------------------------------------
# properties
# ---------------------------------------------------------------------------


@st.composite
def labelled_frames(draw, max_side: int = 9):
    rows = draw(st.integers(1, max_side))
    cols = draw(st.integers(1, max_side))
    # k/8 and k/255 tie with thresholds; float32 maps round k/255 either way
    value = st.one_of(
        st.integers(0, 8).map(lambda k: k / 8), st.integers(0, 255).map(lambda k: k / 255), st.floats(0.0, 1.0)
    )
    certainty = draw(hnp.arrays(np.float64, (rows, cols), elements=value))
    certainty = certainty.astype(draw(st.sampled_from([np.float64, np.float32])))
    labels = draw(hnp.arrays(np.uint8, (rows, cols), elements=st.sampled_from([0, 1, 255])))
    labels[draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1))] = draw(st.sampled_from([0, 1]))
    return certainty, labels


@settings(max_examples=150, deadline=None)
@given(frame=labelled_frames(), threshold=st.floats(0.0, 1.0))
def test_property_ranges_and_counts(frame, threshold):
    certainty, labels = frame
    m = frame_metrics(certainty, labels, threshold=threshold)
    assert m.tp + m.tn + m.fp + m.fn == m.n_labelled == np.count_nonzero(labels != 255)
    assert min(m.tp, m.tn, m.fp, m.fn) >= 0
    assert 0.0 <= m.mse <= 1.0
    for key in RATIO_KEYS:
        value = getattr(m, key)
        assert math.isnan(value) or 0.0 <= value <= 1.0, key
    assert not math.isnan(m.accuracy)
    if not math.isnan(m.precision):
        low, high = sorted((m.precision, m.accuracy))
        assert low <= m.pacc <= high
    if not math.isnan(m.iou):
        assert m.iou <= m.f1  # F1 = 2 IoU / (1 + IoU)


@settings(max_examples=100, deadline=None)
@given(frame=labelled_frames(), threshold=st.floats(0.0, 1.0))
def test_property_geometric_invariance(frame, threshold):
    certainty, labels = frame
    base = _metrics_dict(certainty, labels, threshold=threshold)
    for transform in (np.transpose, np.fliplr, np.flipud, lambda a: np.rot90(a, 1)):
        moved = _metrics_dict(np.ascontiguousarray(transform(certainty)), transform(labels), threshold=threshold)
        for key, value in base.items():
            # the MSE sum may be added up in another order
            if key in ("mse", "squared_error"):
                assert moved[key] == pytest.approx(value, rel=1e-12, abs=1e-15)
            else:
                np.testing.assert_equal(moved[key], value)


@settings(max_examples=100, deadline=None)
@given(frame=labelled_frames(), n_thresholds=st.sampled_from([2, 5, 17, 256]))
def test_property_max_f_bounds_every_threshold(frame, n_thresholds):
    certainty, labels = frame
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)  # frames without free labels: NaN
        r = curve([certainty], [labels], n_thresholds=n_thresholds)
    if r.n_positive == 0:
        assert math.isnan(r.max_f) and math.isnan(r.average_precision)
        return
    assert 0.0 < r.max_f <= 1.0 and 0.0 < r.average_precision <= 1.0
    assert r.thresholds[r.max_f_index] == r.max_f_threshold
    assert r.recall[0] == 1.0
    # recall and FP fall as the threshold rises
    assert np.all(np.diff(r.recall) <= 0)
    for k, t in enumerate(r.thresholds):
        m = frame_metrics(certainty, labels, threshold=float(t))
        assert m.f1 <= r.max_f
        np.testing.assert_equal(r.precision[k], m.precision)
    best = frame_metrics(certainty, labels, threshold=r.max_f_threshold)
    assert best.f1 == r.max_f


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(labelled_frames(max_side=6), min_size=1, max_size=4))
def test_property_streaming_equals_pooled(frames):
    certainties = [c for c, _ in frames]
    labels = [g for _, g in frames]
    pooled_c = np.concatenate([c.ravel() for c in certainties])[np.newaxis, :]
    pooled_g = np.concatenate([g.ravel() for g in labels])[np.newaxis, :]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        streamed = curve(certainties, labels)
        pooled = curve([pooled_c], [pooled_g])
        reversed_order = curve(certainties[::-1], labels[::-1])
    for other in (pooled, reversed_order):
        np.testing.assert_array_equal(streamed.precision, other.precision)
        np.testing.assert_array_equal(streamed.recall, other.recall)
        np.testing.assert_array_equal(streamed.fpr, other.fpr)
        np.testing.assert_equal(
            (streamed.max_f, streamed.max_f_threshold, streamed.average_precision),
            (other.max_f, other.max_f_threshold, other.average_precision),
        )


@settings(max_examples=100, deadline=None)
@given(frame=labelled_frames(), threshold=st.floats(0.0, 1.0))
def test_property_which_measures_are_defined_depends_on_the_labels_alone(frame, threshold):
    """The same NaN pattern for the detection, for nothing detected and for everything detected."""
    certainty, labels = frame
    patterns = set()
    for free in (certainty >= threshold, np.zeros(labels.shape, bool), np.ones(labels.shape, bool)):
        m = frame_metrics(certainty, labels, free=free)
        patterns.add(tuple(math.isnan(getattr(m, key)) for key in METRIC_KEYS))
    assert len(patterns) == 1
    has_free, has_not_free = bool(np.any(labels == 1)), bool(np.any(labels == 0))
    expected = {"mse": False, "accuracy": False, "fpr": not has_not_free}
    expected.update({key: not has_free for key in ("precision", "pacc", "fnr", "iou", "f1")})
    assert patterns.pop() == tuple(expected[key] for key in METRIC_KEYS)


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(labelled_frames(max_side=6), min_size=1, max_size=4), threshold=st.floats(0.0, 1.0))
def test_property_pooled_equals_one_frame_of_all_pixels(frames, threshold):
    together_c = np.concatenate([c.astype(np.float64).ravel() for c, _ in frames])[np.newaxis, :]
    together_g = np.concatenate([g.ravel() for _, g in frames])[np.newaxis, :]
    pooled = pool([frame_metrics(c, g, threshold=threshold) for c, g in frames]).as_dict()
    one = frame_metrics(together_c, together_g, threshold=threshold).as_dict()
    for key, value in one.items():
        if key in ("mse", "squared_error", "pacc") and not math.isnan(value):  # sums in another order
            assert pooled[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key
        else:
            np.testing.assert_equal(pooled[key], value)


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(labelled_frames(max_side=5), min_size=1, max_size=5))
def test_property_summary_bounds(frames):
    metrics = [frame_metrics(c, g) for c, g in frames]
    s = summarize(metrics)
    assert s.n_frames == len(metrics)
    for key in METRIC_KEYS:
        values = np.array([getattr(m, key) for m in metrics])
        defined = values[~np.isnan(values)]
        assert s.n_contributing[key] == defined.size
        if defined.size:
            assert s.min[key] == defined.min() and s.max[key] == defined.max()
            assert s.min[key] <= s.mean[key] <= s.max[key] or s.mean[key] == pytest.approx(s.min[key])


# ---------------------------------------------------------------------------
# real data: KITTI road ground truth
# ---------------------------------------------------------------------------


def _kitti_labels(path) -> np.ndarray:
    """KITTI gt_image_2 PNG (BGR: road in blue, valid in red) -> 0/1/255 labels."""
    gt = cv2.imread(str(path), cv2.IMREAD_COLOR)
    labels = np.full(gt.shape[:2], 255, dtype=np.uint8)
    valid = gt[:, :, 2] > 0
    labels[valid] = (gt[:, :, 0] > 0)[valid]
    return labels


def test_kitti_ground_truth_blurred_certainty():
    folder = data_path("kitti_road_train", "training", "gt_image_2")
    paths = sorted(folder.glob("*.png"))[:6]
    assert paths, f"no ground truth PNG in {folder}"
    accumulator = CurveAccumulator()
    frames = []
    for path in paths:
        labels = _kitti_labels(path)
        # a plausible soft detection: the road mask, blurred
        certainty = cv2.GaussianBlur((labels == 1).astype(np.float32), (0, 0), 8.0)
        certainty = np.clip(certainty, 0.0, 1.0)
        accumulator.add(certainty, labels)
        frames.append(frame_metrics(certainty, labels))
        perfect = frame_metrics((labels == 1).astype(np.float32), labels)
        assert perfect.f1 == 1.0 and perfect.mse == 0.0
    result = accumulator.result()
    s = summarize(frames)
    # blurring only errs near the road border: high but not perfect scores
    assert 0.9 < result.max_f < 1.0
    assert 0.9 < result.average_precision <= 1.0
    assert 0.0 < s.mean["mse"] < 0.05
    assert s.min["f1"] <= s.mean["f1"] <= s.max["f1"] < 1.0
    assert result.n_positive + result.n_negative == sum(f.n_labelled for f in frames)


@pytest.mark.parametrize("n_thresholds", [2, 3, 5, 17, 256, 1001])
def test_threshold_bins_match_searchsorted_at_ties(n_thresholds):
    from freepath.metrics import _threshold_bins

    thresholds = np.arange(n_thresholds, dtype=np.float64) / (n_thresholds - 1)
    values = np.concatenate(
        [
            thresholds,
            np.nextafter(thresholds, -1.0)[1:],
            np.nextafter(thresholds, 2.0)[:-1],
            thresholds.astype(np.float32).astype(np.float64),  # float32 maps rounded either way
            np.random.default_rng(3).random(500),
        ]
    ).clip(0.0, 1.0)
    expected = np.searchsorted(thresholds, values, side="right") - 1
    np.testing.assert_array_equal(_threshold_bins(values, thresholds), expected)


def test_counts_added_from_elsewhere_give_the_pooled_curve():
    rng = np.random.default_rng(7)
    frames = [(rng.random((9, 14)), rng.choice(np.array([0, 1, 255], np.uint8), (9, 14))) for _ in range(3)]
    pooled = CurveAccumulator()
    for certainty, labels in frames:
        pooled.add(certainty, labels)
    merged = CurveAccumulator()
    for certainty, labels in frames:
        part = CurveAccumulator()
        part.add(certainty, labels)
        merged.add_counts(*part.counts())
    a, b = pooled.result(), merged.result()
    assert merged.n_frames == 3 and a.max_f == b.max_f and a.average_precision == b.average_precision
    np.testing.assert_array_equal(a.precision, b.precision)
    with pytest.raises(InvalidInputError, match="positive"):
        merged.add_counts(np.ones(5, np.int64), np.ones(256, np.int64))
    with pytest.raises(InvalidInputError, match="negative"):
        merged.add_counts(np.ones(256, np.int64), -np.ones(256, np.int64))

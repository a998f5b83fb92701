"""Evaluation of free-path detections against labelled ground truth.

Two families of measures, both counted over labelled pixels only:

* per frame (:func:`frame_metrics`), then aggregated over frames as mean,
  minimum and maximum (:func:`summarize`), the way the fuzzy and linear
  papers report their tables: MSE of the certainty, precision, accuracy,
  PACC, false-positive and false-negative rates, IoU and F1; and beside them
  the pooled form, every measure of the counts summed over the frames
  (:func:`pool`), as the KITTI road devkit pools its pixels;
* a KITTI-road style precision/recall curve over certainty thresholds,
  accumulated over all frames' pixels together (:class:`CurveAccumulator`,
  :func:`curve`), giving MaxF and the 11-point average precision.

Which frames a measure is defined on depends on the ground truth alone, never
on the detection, so that no detection can leave a hard frame out of a mean:
a frame with pixels labelled free and nothing detected free has precision 0
(and PACC half its accuracy), not NaN; the measures of the free class
(precision, PACC, FNR, IoU, F1) are NaN on a frame with no pixel labelled
free, whatever is detected. See :func:`frame_metrics`.

The positive class is *free*. A pixel is detected free when its certainty is
at least the threshold (``certainty >= threshold``), in :func:`frame_metrics`
and in the curve alike, as in the KITTI road devkit.

Ground truth labels are ``(H, W) uint8``: 0 = not free, 1 = free,
255 = ignore (unlabelled). To evaluate within a region of interest only, set
the labels outside it to 255.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields

import numpy as np

from freepath._checks import check_int, check_range, check_same_shape, describe
from freepath.errors import FreepathWarning, InvalidInputError

NOT_FREE: int = 0
"""Ground-truth label of a pixel that is not free path."""
FREE: int = 1
"""Ground-truth label of a free-path pixel."""
IGNORE: int = 255
"""Ground-truth label of a pixel left out of every measure."""

METRIC_KEYS: tuple[str, ...] = ("mse", "precision", "accuracy", "pacc", "fpr", "fnr", "iou", "f1")
"""The per-frame measures that :func:`summarize` aggregates."""

KITTI_N_THRESHOLDS: int = 256
"""Number of certainty thresholds of the KITTI road devkit (k / 255, k = 0..255)."""

# KITTI road devkit, devkit_road/python/helper.py, pxEval_maximizeFMeasure
# (line 135): ``for i in np.arange(0, 1.1, 0.1)``. Kept as the devkit builds
# it (0.3, 0.6 and 0.7 come out one ulp high) so that AP matches its numbers.
_AP_RECALL_LEVELS = np.arange(0, 1.1, 0.1)


# ---------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------


def _as_certainty(certainty: object, *, name: str = "certainty") -> np.ndarray:
    """(H, W) float64 copy of a floating certainty map with values in [0, 1]."""
    array = np.asarray(certainty)
    if array.ndim != 2 or array.size == 0:
        raise InvalidInputError(name, "a non-empty 2-D (H, W) array", describe(array))
    if not np.issubdtype(array.dtype, np.floating):
        raise InvalidInputError(name, "a floating dtype (certainty in [0, 1])", describe(array))
    # float64 so that comparisons with float64 thresholds are exact
    values = array.astype(np.float64)
    if np.isnan(values).any():
        raise InvalidInputError(name, "values in [0, 1]", f"{int(np.isnan(values).sum())} NaN values")
    low, high = float(values.min()), float(values.max())
    if low < 0.0 or high > 1.0:
        raise InvalidInputError(name, "values in [0, 1]", f"values in [{low}, {high}]")
    return values


def _as_labels(ground_truth: object, *, name: str = "ground_truth") -> np.ndarray:
    """The (H, W) uint8 label map, checked to hold only 0, 1 and 255."""
    array = np.asarray(ground_truth)
    if array.ndim != 2 or array.size == 0:
        raise InvalidInputError(name, "a non-empty 2-D (H, W) array", describe(array))
    if array.dtype != np.uint8:
        raise InvalidInputError(name, "dtype uint8 (0 = not free, 1 = free, 255 = ignore)", describe(array))
    counts = np.bincount(array.ravel(), minlength=256)
    counts[[NOT_FREE, FREE, IGNORE]] = 0
    bad = np.flatnonzero(counts)
    if bad.size:
        raise InvalidInputError(name, "labels 0 (not free), 1 (free) or 255 (ignore)", f"values {bad.tolist()}")
    return array


def _as_free(free: object, shape: tuple[int, int]) -> np.ndarray:
    """The (H, W) bool decision map."""
    array = np.asarray(free)
    if array.ndim != 2 or array.dtype != bool:
        raise InvalidInputError("free", "a 2-D (H, W) bool array", describe(array))
    if array.shape != shape:
        raise InvalidInputError("free", f"the same (H, W) as certainty {shape}", f"{array.shape}")
    return array


def _checked_pair(certainty: object, ground_truth: object) -> tuple[np.ndarray, np.ndarray]:
    values = _as_certainty(certainty)
    labels = _as_labels(ground_truth)
    check_same_shape(values, labels, names=("certainty", "ground_truth"))
    return values, labels


# ---------------------------------------------------------------------------
# per-frame measures
# ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class FrameMetrics:
    """Measures of one detection against its ground truth, over labelled pixels.

    Ratios whose denominator is zero are NaN (see :func:`frame_metrics`).

    Attributes
    ----------
    tp, tn, fp, fn : int
        Pixel counts; positive = free. ``tp``: detected free and labelled
        free; ``fp``: detected free, labelled not free; and so on.
    n_labelled : int
        Pixels labelled 0 or 1, ``tp + tn + fp + fn``.
    squared_error : float
        Sum over labelled pixels of ``(certainty - label)**2`` (the MSE's
        numerator, kept so that frames pool exactly); NaN when no pixel is
        labelled.
    mse : float
        Mean over labelled pixels of ``(certainty - label)**2``, in [0, 1].
    precision, accuracy, pacc, fpr, fnr, iou, f1 : float
        Ratios in [0, 1], or NaN when undefined (see :func:`frame_metrics`).
    """

    tp: int
    tn: int
    fp: int
    fn: int
    n_labelled: int
    squared_error: float
    mse: float
    precision: float
    accuracy: float
    pacc: float
    fpr: float
    fnr: float
    iou: float
    f1: float

    def as_dict(self) -> dict[str, float]:
        """Every field as a float, counts included, in declaration order."""
        return {field.name: float(getattr(self, field.name)) for field in fields(self)}


def frame_metrics(
    certainty: np.ndarray,
    ground_truth: np.ndarray,
    *,
    free: np.ndarray | None = None,
    threshold: float = 0.5,
) -> FrameMetrics:
    """Measure one detection against its labelled ground truth.

    Parameters
    ----------
    certainty : (H, W) floating ndarray, unitless in [0, 1]
        Certainty of each pixel being free path. NaN or values outside
        [0, 1] are an error (a detector gives 0, not NaN, where it knows
        nothing).
    ground_truth : (H, W) uint8 ndarray
        0 = not free, 1 = free, 255 = ignore; any other value is an error.
    free : (H, W) bool ndarray, optional
        The detector's decision (True = free). Default: ``certainty >=
        threshold``.
    threshold : float, keyword-only
        Certainty at and above which a pixel is free when `free` is not
        given, in [0, 1]. Default 0.5.

    Returns
    -------
    FrameMetrics
        Counts and measures over the labelled pixels (label 0 or 1).

    Raises
    ------
    InvalidInputError
        Naming `certainty`, `ground_truth` or `free` for a wrong shape,
        dtype or value.
    InvalidParameterError
        If `threshold` is not a number in [0, 1].

    Warns
    -----
    FreepathWarning
        When no pixel is labelled: all counts are 0 and every measure NaN,
        so that :func:`summarize` skips the frame.

    Notes
    -----
    With labels :math:`g_i \\in \\{0, 1\\}` and certainties :math:`c_i` over
    the :math:`N` labelled pixels, :math:`P = TP + FN` of them labelled free:

    .. math::

        MSE = \\frac{1}{N} \\sum_i (c_i - g_i)^2, \\quad
        Precision = \\frac{TP}{TP + FP}, \\quad
        Accuracy = \\frac{TP + TN}{TP + TN + FP + FN},

        PACC = \\frac{Precision + Accuracy}{2}, \\quad
        FPR = \\frac{FP}{FP + TN}, \\quad FNR = \\frac{FN}{FN + TP},

        IoU = \\frac{TP}{TP + FP + FN}, \\quad F_1 = \\frac{2 TP}{2 TP + FP + FN}.

    Whether a measure is defined depends on the ground truth only, so that
    the frames in each mean of :func:`summarize` are the same whatever the
    detector does:

    * with :math:`P > 0` and nothing detected free (:math:`TP + FP = 0`),
      precision is 0, not NaN: the detector found none of the free path
      there is (the 0 that F1 and IoU also give). PACC is then half the
      accuracy, so detecting nothing on a hard frame cannot raise a mean
      PACC (Ortigosa et al. 2010 optimise the mean PACC over their images);
    * with :math:`P = 0` (no pixel labelled free) precision, PACC, FNR, IoU
      and F1 are NaN whatever is detected: recall is 0/0, and a precision
      of 0 for any detection against an undefined one for none would let
      the detection decide whether the frame counts. Accuracy, FPR and MSE
      still count the frame, and so do all pooled measures (:func:`pool`),
      where false free pixels on it lower precision, IoU and F1;
    * FPR is NaN when no pixel is labelled not free; every measure is NaN
      when no pixel is labelled.

    The MSE uses the certainty, not the decision, so it does not depend on
    `free` or `threshold`; an empty detection (certainty 0) has MSE
    :math:`P / N`.

    References
    ----------
    N. Ortigosa, S. Morillas, G. Peris-Fajarnes, L. Dunai, "Disparity Maps
    for Free Path Detection", VISAPP 2010, Sect. 4, eq. (4)-(6) (precision,
    accuracy, PACC), Sect. 4.1 (the mean PACC over images). N. Ortigosa, S. Morillas, "Fuzzy Free Path Detection from
    Disparity Maps by Using Least-Squares Fitting to a Plane", J. Intell.
    Robot. Syst. 75(2), 2014, Sect. 5 and Tables 1-3 (per-pixel MSE,
    false-positive and false-negative rates).
    """
    values, labels = _checked_pair(certainty, ground_truth)
    check_range("threshold", threshold, 0.0, 1.0)
    if free is None:
        decision = values >= float(threshold)
    else:
        decision = _as_free(free, values.shape)
    counts = _confusion_counts(decision, labels)
    if counts[4] == 0:
        warnings.warn(
            "frame_metrics: ground_truth has no labelled pixel (all 255); every measure is NaN",
            FreepathWarning,
            stacklevel=2,
        )
        return _metrics_from_counts(*counts, squared_error=math.nan)
    return _metrics_from_counts(*counts, squared_error=_squared_error(values, labels))


def _confusion_counts(decision: np.ndarray, labels: np.ndarray) -> tuple[int, int, int, int, int]:
    """(tp, tn, fp, fn, n_labelled) over pixels labelled 0 or 1."""
    positive = labels == FREE
    negative = labels == NOT_FREE
    tp = int(np.count_nonzero(decision & positive))
    fp = int(np.count_nonzero(decision & negative))
    n_positive = int(np.count_nonzero(positive))
    n_negative = int(np.count_nonzero(negative))
    return tp, n_negative - fp, fp, n_positive - tp, n_positive + n_negative


def _squared_error(values: np.ndarray, labels: np.ndarray) -> float:
    labelled = labels != IGNORE
    error = values[labelled] - labels[labelled].astype(np.float64)
    # numpy's pairwise sum, not BLAS's dot: its order, and so the last bits, must not depend on the thread count
    return float(np.sum(np.square(error)))


def _ratio(numerator: float, denominator: int) -> float:
    """numerator / denominator, NaN for a zero denominator."""
    return numerator / denominator if denominator else math.nan


def _precision(tp: int, fp: int, n_positive: int) -> float:
    """TP / (TP + FP); 0 when nothing is detected free, NaN when no pixel is labelled free."""
    if n_positive == 0:
        return math.nan
    return tp / (tp + fp) if tp + fp else 0.0


def _metrics_from_counts(
    tp: int, tn: int, fp: int, fn: int, n_labelled: int, *, squared_error: float
) -> FrameMetrics:
    """Every measure from the counts, by the rules of :func:`frame_metrics` (also for pooled counts)."""
    n_positive = tp + fn
    free_class = n_positive > 0  # precision, PACC, FNR, IoU, F1 are defined
    precision = _precision(tp, fp, n_positive)
    accuracy = _ratio(tp + tn, n_labelled)
    return FrameMetrics(
        tp=tp,
        tn=tn,
        fp=fp,
        fn=fn,
        n_labelled=n_labelled,
        squared_error=squared_error if n_labelled else math.nan,
        mse=_ratio(squared_error, n_labelled),
        precision=precision,
        accuracy=accuracy,
        pacc=(precision + accuracy) / 2.0,
        fpr=_ratio(fp, fp + tn),
        fnr=_ratio(fn, n_positive),
        iou=tp / (tp + fp + fn) if free_class else math.nan,
        f1=2 * tp / (2 * tp + fp + fn) if free_class else math.nan,
    )


def pool(frames: Sequence[FrameMetrics]) -> FrameMetrics:
    """The measures of the frames' counts summed: the pooled (micro-averaged) form.

    Parameters
    ----------
    frames : sequence of FrameMetrics
        At least one.

    Returns
    -------
    FrameMetrics
        ``tp, tn, fp, fn, n_labelled`` and ``squared_error`` summed over the
        frames, and every measure of those sums by the rules of
        :func:`frame_metrics`: e.g. precision
        :math:`\\sum_f TP_f / \\sum_f (TP_f + FP_f)`, MSE the mean over every
        labelled pixel of every frame. A frame without labelled pixels adds
        nothing.

    Raises
    ------
    InvalidInputError
        Naming `frames` when it is empty or holds something other than
        FrameMetrics.

    Notes
    -----
    Each labelled pixel weighs the same, whatever its frame, as in the KITTI
    road devkit, which sums its per-image counts before taking any ratio
    (``evaluateRoad.py``); the per-frame means of :func:`summarize` weigh
    each frame the same. A measure is NaN pooled only when it is NaN in
    every frame (e.g. no pixel labelled free anywhere).
    """
    frames = _checked_frames(frames)
    counts = np.array([[f.tp, f.tn, f.fp, f.fn, f.n_labelled] for f in frames], dtype=np.int64).sum(axis=0)
    squared = sum(f.squared_error for f in frames if f.n_labelled)
    return _metrics_from_counts(*(int(c) for c in counts), squared_error=float(squared))


# ---------------------------------------------------------------------------
# aggregation over frames
# ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class MetricSummary:
    """Mean, minimum and maximum of each per-frame measure over frames, and its pooled value.

    Attributes
    ----------
    mean, min, max : dict of str to float
        Keyed by :data:`METRIC_KEYS`. Frames where the measure is NaN are
        left out (which frames those are depends on the ground truth alone:
        see :func:`frame_metrics`); a measure NaN in every frame gives NaN.
    pooled : dict of str to float
        Keyed by :data:`METRIC_KEYS`: each measure of the counts summed over
        all frames (:func:`pool`).
    n_frames : int
        Number of frames summarised.
    n_contributing : dict of str to int
        For each key, how many frames had a defined (non-NaN) value.
    """

    mean: dict[str, float]
    min: dict[str, float]
    max: dict[str, float]
    pooled: dict[str, float]
    n_frames: int
    n_contributing: dict[str, int]


def summarize(frames: Sequence[FrameMetrics]) -> MetricSummary:
    """Mean, minimum and maximum of each measure over frames, NaN ignored, and the pooled measures.

    The mean, minimum and maximum are the per-image aggregation of the
    papers' tables (Average, Minimum, Maximum in Ortigosa & Morillas 2014,
    Tables 1-2; the mean PACC over the images in Ortigosa et al. 2010,
    Sect. 4.1): every frame weighs the same, whatever its number of labelled
    pixels. The pooled measures (:func:`pool`) weigh every labelled pixel the
    same; for the pooled curve use :class:`CurveAccumulator`.

    Parameters
    ----------
    frames : sequence of FrameMetrics
        At least one.

    Returns
    -------
    MetricSummary

    Raises
    ------
    InvalidInputError
        Naming `frames` when it is empty or holds something other than
        FrameMetrics.
    """
    frames = _checked_frames(frames)
    table = np.array([[getattr(frame, key) for key in METRIC_KEYS] for frame in frames], dtype=np.float64)
    pooled = pool(frames)
    return _summarize_table(table, pooled={key: float(getattr(pooled, key)) for key in METRIC_KEYS})


def _checked_frames(frames: object) -> list[FrameMetrics]:
    """`frames` as a non-empty list of FrameMetrics."""
    if isinstance(frames, FrameMetrics):
        raise InvalidInputError("frames", "a sequence of FrameMetrics", "a single FrameMetrics")
    frames = list(frames)
    if not frames:
        raise InvalidInputError("frames", "a non-empty sequence of FrameMetrics", "an empty sequence")
    wrong = [type(frame).__name__ for frame in frames if not isinstance(frame, FrameMetrics)]
    if wrong:
        raise InvalidInputError("frames", "FrameMetrics items only", f"items of type {sorted(set(wrong))}")
    return frames


def _summarize_table(table: np.ndarray, *, pooled: dict[str, float]) -> MetricSummary:
    """Column-wise NaN-ignoring mean/min/max of a (frames, keys) table."""
    defined = ~np.isnan(table)
    n_contributing = defined.sum(axis=0)
    # fill NaN so that all-NaN columns need no nanmean (which warns)
    total = np.where(defined, table, 0.0).sum(axis=0)
    low = np.where(defined, table, np.inf).min(axis=0)
    high = np.where(defined, table, -np.inf).max(axis=0)
    empty = n_contributing == 0
    mean = np.where(empty, np.nan, total / np.maximum(n_contributing, 1))
    low[empty] = np.nan
    high[empty] = np.nan
    return MetricSummary(
        mean={key: float(v) for key, v in zip(METRIC_KEYS, mean)},
        min={key: float(v) for key, v in zip(METRIC_KEYS, low)},
        max={key: float(v) for key, v in zip(METRIC_KEYS, high)},
        pooled=pooled,
        n_frames=int(table.shape[0]),
        n_contributing={key: int(n) for key, n in zip(METRIC_KEYS, n_contributing)},
    )


# ---------------------------------------------------------------------------
# KITTI-road style curve over thresholds
# ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class CurveResult:
    """Precision/recall curve over certainty thresholds, pooled over frames.

    At threshold ``thresholds[k]`` a pixel is detected free when its
    certainty is ``>= thresholds[k]``.

    Attributes
    ----------
    thresholds : (K,) float64 ndarray
        ``k / (K - 1)`` for ``k = 0 .. K-1`` (KITTI: K = 256).
    precision : (K,) float64 ndarray
        TP / (TP + FP); 0 where nothing is detected free; NaN everywhere when
        no pixel is labelled free (as :func:`frame_metrics` at each threshold).
    recall : (K,) float64 ndarray
        TP / (TP + FN); NaN everywhere when no pixel is labelled free.
    fpr : (K,) float64 ndarray
        FP / (FP + TN); NaN everywhere when no pixel is labelled not free.
    max_f : float
        Largest F-measure (beta = 1) over the thresholds; NaN when no pixel
        is labelled free.
    max_f_threshold : float
        The lowest threshold reaching `max_f`; NaN with it.
    max_f_index : int
        Index of `max_f_threshold` in the arrays; -1 when undefined.
    average_precision : float
        11-point interpolated average precision (KITTI "AvgPrec"); NaN when
        no pixel is labelled free.
    n_positive, n_negative : int
        Pixels labelled free and not free, over all frames.
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    fpr: np.ndarray
    max_f: float
    max_f_threshold: float
    max_f_index: int
    average_precision: float
    n_positive: int
    n_negative: int


class CurveAccumulator:
    """Streaming KITTI-road style evaluation over any number of frames.

    Keeps two histograms of certainty, one for pixels labelled free and one
    for pixels labelled not free, binned at the thresholds; memory is
    ``O(n_thresholds)`` whatever the number of frames.

    Parameters
    ----------
    n_thresholds : int, keyword-only
        Number of thresholds ``k / (n_thresholds - 1)`` in [0, 1], at least
        2. Default 256, the KITTI road devkit's.

    Examples
    --------
    >>> accumulator = CurveAccumulator()
    >>> for certainty, labels in frames:  # doctest: +SKIP
    ...     accumulator.add(certainty, labels)
    >>> result = accumulator.result()  # doctest: +SKIP
    """

    def __init__(self, *, n_thresholds: int = KITTI_N_THRESHOLDS) -> None:
        check_int("n_thresholds", n_thresholds, low=2)
        # k / (K - 1) as the devkit builds it: np.array(range(0, 256)) / 255.0
        self._thresholds = np.arange(n_thresholds, dtype=np.float64) / (n_thresholds - 1)
        self._positive = np.zeros(n_thresholds, dtype=np.int64)
        self._negative = np.zeros(n_thresholds, dtype=np.int64)
        self._n_frames = 0

    @property
    def thresholds(self) -> np.ndarray:
        """(K,) float64 thresholds (a copy)."""
        return self._thresholds.copy()

    @property
    def n_frames(self) -> int:
        """Number of frames added so far."""
        return self._n_frames

    def add(self, certainty: np.ndarray, ground_truth: np.ndarray) -> None:
        """Add one frame's labelled pixels to the histograms.

        Parameters
        ----------
        certainty : (H, W) floating ndarray, unitless in [0, 1]
            Certainty of each pixel being free path; NaN is an error.
        ground_truth : (H, W) uint8 ndarray
            0 = not free, 1 = free, 255 = ignore.

        Raises
        ------
        InvalidInputError
            Naming `certainty` or `ground_truth`, as in :func:`frame_metrics`.
        """
        values, labels = _checked_pair(certainty, ground_truth)
        size = self._thresholds.size
        bins = _threshold_bins(values, self._thresholds)
        self._positive += np.bincount(bins[labels == FREE], minlength=size)
        self._negative += np.bincount(bins[labels == NOT_FREE], minlength=size)
        self._n_frames += 1

    def counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the (n_thresholds,) int64 histograms of labelled-free and labelled-not-free pixels.

        Bin ``k`` counts the pixels whose certainty lies in ``[t_k, t_k+1)``
        (the last bin: ``>= t_last``).
        """
        return self._positive.copy(), self._negative.copy()

    def add_counts(self, positive: np.ndarray, negative: np.ndarray, *, n_frames: int = 1) -> None:
        """Add histograms made by another accumulator (e.g. in a worker process) of the same thresholds.

        Raises
        ------
        InvalidInputError
            Naming `positive` or `negative` when they are not non-negative
            integer arrays of shape (n_thresholds,).
        """
        check_int("n_frames", n_frames, 0)
        for name, value in (("positive", positive), ("negative", negative)):
            array = np.asarray(value)
            if array.shape != self._thresholds.shape or not np.issubdtype(array.dtype, np.integer) or (array < 0).any():
                raise InvalidInputError(name, f"non-negative integer counts of shape {self._thresholds.shape}", describe(array))
        self._positive += np.asarray(positive, dtype=np.int64)
        self._negative += np.asarray(negative, dtype=np.int64)
        self._n_frames += n_frames

    def result(self) -> CurveResult:
        """The curve, MaxF and average precision of the frames added so far.

        Warns
        -----
        FreepathWarning
            When no pixel labelled free has been added: recall, MaxF and
            average precision are NaN.

        Notes
        -----
        With :math:`TP_k`, :math:`FP_k` the pixels labelled free and not free
        whose certainty is at least :math:`t_k`, and :math:`P`, :math:`N`
        the pixels labelled free and not free,

        .. math::

            Precision_k = \\frac{TP_k}{TP_k + FP_k}, \\quad
            Recall_k = \\frac{TP_k}{P}, \\quad FPR_k = \\frac{FP_k}{N},

            F_k = \\frac{2\\, Precision_k Recall_k}{Precision_k + Recall_k}
                = \\frac{2 TP_k}{2 TP_k + FP_k + (P - TP_k)},

            MaxF = \\max_k F_k, \\quad
            AP = \\frac{1}{11} \\sum_{r \\in \\{0, 0.1, \\ldots, 1\\}}
                 \\max_{k : Recall_k \\geq r} Precision_k.

        As the devkit, thresholds with :math:`TP_k = 0` are left out of MaxF
        and AP. The devkit adds 1e-10 to the denominators of precision and
        F; here the ratios are exact (a perfect detection gives exactly 1),
        and a threshold where nothing is detected has precision 0, as the
        devkit's padded ratio gives.

        An empty detection (certainty 0 everywhere) is detected free only at
        :math:`t_0 = 0`, where every pixel is: MaxF
        :math:`= 2P / (2P + N)` and AP :math:`= P / (P + N)`. Every
        detection's curve holds that point, so no detection scores lower.
        """
        return _curve_result(self._thresholds, self._positive, self._negative)


def _threshold_bins(values: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Index k of the largest threshold t_k <= value, for values in [0, 1].

    Same as ``np.searchsorted(thresholds, values, side="right") - 1`` for
    thresholds ``k / (K - 1)``, three times faster: the product
    ``value * (K - 1)`` is within one bin of the answer, then corrected with
    exact comparisons so that ``value >= t_k`` decides, as everywhere else.
    """
    last = thresholds.size - 1
    bins = np.minimum((values * last).astype(np.intp), last)
    bins -= thresholds[bins] > values
    above = np.minimum(bins + 1, last)
    bins += (thresholds[above] <= values) & (above > bins)
    return bins


def curve(
    certainties: Iterable[np.ndarray],
    ground_truths: Iterable[np.ndarray],
    *,
    n_thresholds: int = KITTI_N_THRESHOLDS,
) -> CurveResult:
    """KITTI-road style curve over frames, pooling all their labelled pixels.

    Parameters
    ----------
    certainties : iterable of (H, W) floating ndarrays, unitless in [0, 1]
        One certainty map per frame (a (N, H, W) array works too).
    ground_truths : iterable of (H, W) uint8 ndarrays
        The matching label maps: 0 = not free, 1 = free, 255 = ignore.
    n_thresholds : int, keyword-only
        Number of thresholds in [0, 1]; default 256 as the KITTI devkit.

    Returns
    -------
    CurveResult
        See :meth:`CurveAccumulator.result`.

    Raises
    ------
    InvalidInputError
        Naming `certainties` when there is no frame or it is a single 2-D
        map, `ground_truths` when the two differ in length, and
        ``certainties[i]`` / ``ground_truths[i]`` for a bad frame i.

    References
    ----------
    J. Fritsch, T. Kuehnl, A. Geiger, "A New Performance Measure and
    Evaluation Benchmark for Road Detection Algorithms", ITSC 2013; the
    KITTI road devkit, ``devkit_road/python/evaluateRoad.py`` and
    ``helper.py``.
    """
    for name, frames in (("certainties", certainties), ("ground_truths", ground_truths)):
        if isinstance(frames, np.ndarray) and frames.ndim != 3:
            raise InvalidInputError(name, "an iterable of (H, W) maps or a (N, H, W) array", describe(frames))
    accumulator = CurveAccumulator(n_thresholds=n_thresholds)
    for index, pair in enumerate(_zip_frames(certainties, ground_truths)):
        _add_frame(accumulator, index, *pair)
    if accumulator.n_frames == 0:
        raise InvalidInputError("certainties", "at least one frame", "no frame")
    return accumulator.result()


def _zip_frames(certainties: Iterable[np.ndarray], ground_truths: Iterable[np.ndarray]):
    """Pairs of frames; InvalidInputError when one iterable runs out first."""
    missing = object()
    label_iter = iter(ground_truths)
    count = 0
    for certainty in certainties:
        labels = next(label_iter, missing)
        if labels is missing:
            raise InvalidInputError("ground_truths", f"as many frames as certainties (more than {count})", f"{count}")
        yield certainty, labels
        count += 1
    if next(label_iter, missing) is not missing:
        raise InvalidInputError("ground_truths", f"as many frames as certainties ({count})", "more frames")


def _add_frame(accumulator: CurveAccumulator, index: int, certainty: np.ndarray, labels: np.ndarray) -> None:
    """accumulator.add, with the frame index in the error's argument name."""
    try:
        accumulator.add(certainty, labels)
    except InvalidInputError as error:
        plural = "certainties" if error.argument == "certainty" else "ground_truths"
        raise InvalidInputError(f"{plural}[{index}]", error.expected, error.received) from error


def _curve_result(thresholds: np.ndarray, positive: np.ndarray, negative: np.ndarray) -> CurveResult:
    """Curve arrays and KITTI scores from the two certainty histograms."""
    # counts with certainty >= t_k: reversed cumulative sums of the bins
    tp = np.cumsum(positive[::-1])[::-1]
    fp = np.cumsum(negative[::-1])[::-1]
    n_positive, n_negative = int(positive.sum()), int(negative.sum())
    # the rules of frame_metrics: 0 where nothing is detected free, NaN everywhere when nothing is labelled free
    if n_positive:
        precision = tp / np.maximum(tp + fp, 1)
    else:
        precision = np.full(thresholds.shape, np.nan)
    recall = tp / n_positive if n_positive else np.full(thresholds.shape, np.nan)
    fpr = fp / n_negative if n_negative else np.full(thresholds.shape, np.nan)
    common = dict(thresholds=thresholds, precision=precision, recall=recall, fpr=fpr,
                  n_positive=n_positive, n_negative=n_negative)
    if n_positive == 0:
        warnings.warn(
            "curve: no pixel labelled free (1); recall, MaxF and average precision are NaN",
            FreepathWarning,
            stacklevel=3,
        )
        return CurveResult(max_f=math.nan, max_f_threshold=math.nan, max_f_index=-1,
                           average_precision=math.nan, **common)
    index, max_f = _max_f(tp, fp, n_positive)
    return CurveResult(max_f=max_f, max_f_threshold=float(thresholds[index]), max_f_index=index,
                       average_precision=_average_precision(precision, recall, tp > 0), **common)


def _max_f(tp: np.ndarray, fp: np.ndarray, n_positive: int) -> tuple[int, float]:
    """Index and value of the largest F-measure over thresholds with TP > 0.

    KITTI devkit helper.py, pxEval_maximizeFMeasure (lines 126-150): drops the
    thresholds with recall == precision == 0 (TP = 0), then takes the first
    argmax of F. TP falls with the threshold, so the kept ones are a prefix
    and the index is the same in the full arrays.
    """
    kept = np.flatnonzero(tp > 0)
    tp_kept = tp[kept]
    f_measure = 2.0 * tp_kept / (2.0 * tp_kept + fp[kept] + (n_positive - tp_kept))
    best = int(np.argmax(f_measure))
    return int(kept[best]), float(f_measure[best])


def _average_precision(precision: np.ndarray, recall: np.ndarray, kept: np.ndarray) -> float:
    """11-point interpolated average precision, KITTI devkit style.

    helper.py, pxEval_maximizeFMeasure (lines 132-142): for each recall level
    r in np.arange(0, 1.1, 0.1), the largest precision among kept thresholds
    with recall >= r; the mean of the 11 values. Threshold 0 has recall 1, so
    no level is empty.
    """
    reached = recall[kept][np.newaxis, :] >= _AP_RECALL_LEVELS[:, np.newaxis]
    best = np.where(reached, precision[kept][np.newaxis, :], -np.inf).max(axis=1)
    return float(best.mean())

"""Crisp free-path detection by line fits to column groups (Ortigosa et al. 2010)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from freepath._checks import check_disparity, check_int, check_range, warn_no_valid
from freepath.errors import InvalidParameterError
from freepath.result import DetectionResult, Product, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row
from freepath.units import PaperUnits

if TYPE_CHECKING:
    from freepath.rig import Rig


@dataclass(frozen=True)
class LinearParams:
    """Settings of the linear detector; defaults are the paper's (section 4.1).

    Parameters
    ----------
    group_paper_px : int
        G, the number of columns averaged into one group, in columns of the
        paper's 240-row maps (paper: 4).
    correlation_threshold : float
        I_T: a group is free only where its coefficient of determination
        I(k) > I_T (paper: 0.4).
    gradient_threshold : float
        a_T, grey levels per paper row with the row axis up: a group is free
        only where its gradient a_k < a_T (paper: -0.2), i.e. disparity falls
        towards the top of the image as it does on the ground. With a rig's
        units the ground is at -1 grey level per paper row, so -0.2 asks for
        a fall of at least a fifth of the ground's, on any rig, image size
        and disparity range (see :mod:`freepath.units`).
    roi : RegionOfInterest
        Rows processed (paper: the bottom quarter).
    min_valid_rows : float
        Fraction of the region's rows that must have a valid averaged value for
        a group to be fitted; other groups are not free (our choice).
    units : PaperUnits
        Conversion between pixels and the paper's units (the rig's, from
        :func:`params_for_rig`).
    """

    group_paper_px: int = 4
    correlation_threshold: float = 0.4
    gradient_threshold: float = -0.2
    roi: RegionOfInterest = RegionOfInterest.BOTTOM_QUARTER
    min_valid_rows: float = 0.5
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        check_int("group_paper_px", self.group_paper_px, 1)
        check_range("correlation_threshold", self.correlation_threshold, 0.0, 1.0)
        check_range("gradient_threshold", self.gradient_threshold)
        check_range("min_valid_rows", self.min_valid_rows, 0.0, 1.0)
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if not isinstance(self.units, PaperUnits):
            raise InvalidParameterError("units", "a PaperUnits instance", self.units)


def params_for_rig(rig: Rig) -> LinearParams:
    """The paper's settings with its grey levels from the rig's flat ground (``rig.units``)."""
    return LinearParams(units=rig.units)


@dataclass(frozen=True)
class LineFits:
    """Per-group line fits, each (n_groups,); NaN where a group was not fitted.

    Attributes
    ----------
    gradient : float32, a_k in grey levels per paper row (row axis up).
    intercept : float32, b_k in grey levels at the bottom row of the region.
    r2 : float32, the correlation index I(k) in [0, 1].
    n_rows : int32, rows with a valid averaged value.
    col_edges : (n_groups + 1,) int, the pixel columns where groups start and end.
    """

    gradient: np.ndarray
    intercept: np.ndarray
    r2: np.ndarray
    n_rows: np.ndarray
    col_edges: np.ndarray


@dataclass(frozen=True, kw_only=True)
class LinearResult(DetectionResult):
    """Result of :func:`detect_linear`: the crisp mask plus the per-group fits."""

    fits: LineFits
    group_free: np.ndarray

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The line fits per column group (``fits/gradient``, ``fits/r2``), a bar per group at its centre column."""
        edges = np.asarray(self.fits.col_edges, dtype=np.float64)
        centres, widths = (edges[:-1] + edges[1:]) / 2, np.diff(edges)
        return tuple(
            Product(
                f"fits/{name}", ProductKind.BAR_CHART, np.asarray(getattr(self.fits, name), dtype=np.float32),
                label=f"linear {name} per column group", group="linear fits", abscissa=centres, widths=widths,
            )
            for name in ("gradient", "r2")
        )


def detect_linear(disparity, *, params: LinearParams | None = None) -> LinearResult:
    """Free path where averaged column groups fit a falling line.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map, at least one group wide. Negative and non-finite values
        count as invalid.
    params : LinearParams, optional
        Settings; the paper's defaults when omitted.

    Returns
    -------
    LinearResult
        ``free`` (H, W) bool, True over the region's rows of every free group;
        ``certainty`` the same as float32 (the method is crisp); ``fits`` and
        ``group_free`` per group.

    Notes
    -----
    Groups ``k`` of ``G`` columns are averaged over their valid pixels, row by
    row, into ``D~(i, k)`` (grey levels); over the region's rows a least-squares
    line (eq. 2) ``D^(i, k) = a_k i + b_k`` is fitted, ``i`` the row in paper
    units with the axis up and ``i = 0`` at the bottom row. The correlation
    index (eq. 3) is

    .. math:: I(k) = \\frac{\\sum_i (\\hat D(i,k) - \\bar D)^2}{\\sum_i (\\tilde D(i,k) - \\bar D)^2}

    and the group is free when ``I(k) > I_T`` and ``a_k < a_T``.

    References
    ----------
    N. Ortigosa, S. Morillas, G. Peris-Fajarnes, L. Dunai, "Disparity Maps for
    Free Path Detection", VISAPP 2010, section 3 and Algorithm 1.
    """
    params = LinearParams() if params is None else params
    shape = check_disparity(disparity).shape
    group = params.units.length_px(params.group_paper_px, shape[0])
    check_disparity(disparity, min_shape=(1, group))
    top = first_roi_row(shape[0], params.roi)
    averaged = _group_average(np.asarray(disparity)[top:], group)
    fits = _fit_lines(averaged, shape, group, params)
    group_free = (fits.r2 > params.correlation_threshold) & (fits.gradient < params.gradient_threshold)
    if not np.isfinite(fits.r2).any():
        warn_no_valid("linear")
    # zeros, written only from the region's first row on: the pages above are never touched
    free = np.zeros(shape, dtype=bool)
    free[top:] = np.repeat(group_free, group)[: shape[1]]
    certainty = np.zeros(shape, dtype=np.float32)
    certainty[top:] = free[top:]
    roi = np.zeros(shape, dtype=bool)
    roi[top:] = True
    return LinearResult(
        method="linear",
        certainty=certainty,
        free=free,
        roi=roi,
        fits=fits,
        group_free=group_free,
    )


def _group_average(disp: np.ndarray, group: int) -> np.ndarray:
    """(rows, n_groups) mean of the valid pixels of each row of each group; NaN if none.

    `disp` is the region's rows of the map, any real dtype, taken as float32
    (a float32 map is not copied); negative and non-finite values are
    invalid. The groups are summed in float64 by adding the ``group``
    strided column sets one after the other, without a padded copy of the
    map (a few float32 values sum exactly in float64, in any order).
    """
    disp = disp.astype(np.float32, copy=False)
    n_rows, n_cols = disp.shape
    n_groups = -(-n_cols // group)
    with np.errstate(invalid="ignore"):
        valid = disp >= 0  # NaN: False
    np.logical_and(valid, disp < np.inf, out=valid)
    values = np.where(valid, disp, np.float32(0.0))
    total = np.zeros((n_rows, n_groups))
    count = np.zeros((n_rows, n_groups), np.int32)
    for offset in range(group):  # one column of every group at a time, not one pixel
        columns = slice(offset, n_cols, group)
        width = len(range(offset, n_cols, group))  # the last group may be short
        total[:, :width] += values[:, columns]
        count[:, :width] += valid[:, columns]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def _fit_lines(averaged: np.ndarray, shape: tuple[int, int], group: int, params: LinearParams) -> LineFits:
    """Least-squares line and coefficient of determination for every group."""
    n_region_rows, n_groups = averaged.shape
    units = params.units
    # Paper coordinates: the row axis points up, 0 at the bottom row of the region.
    i = ((n_region_rows - 1 - np.arange(n_region_rows)) / units.scale(shape[0]))[:, None]
    y = averaged * units.grey_per_px(shape[0])
    valid = np.isfinite(y)
    w = valid.astype(np.float64)
    y0 = np.where(valid, y, 0.0)
    n = w.sum(0)
    si, sy = (w * i).sum(0), y0.sum(0)
    sii, siy, syy = (w * i * i).sum(0), (i * y0).sum(0), (y0 * y0).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        var_i = sii - si * si / n
        cov = siy - si * sy / n
        var_y = syy - sy * sy / n
        slope = cov / var_i
        intercept = (sy - slope * si) / n
        # For a line with intercept, I(k) of eq. (3) equals r^2.
        r2 = np.where(var_y > 1e-9 * np.maximum(syy, 1e-12), cov * cov / (var_i * var_y), 0.0)
    fitted = (n >= max(2, params.min_valid_rows * n_region_rows)) & (var_i > 0)
    nan = np.float32(np.nan)
    col_edges = np.minimum(group * np.arange(n_groups + 1), shape[1])
    return LineFits(
        gradient=np.where(fitted, slope, nan).astype(np.float32),
        intercept=np.where(fitted, intercept, nan).astype(np.float32),
        r2=np.where(fitted, np.clip(r2, 0.0, 1.0), nan).astype(np.float32),
        n_rows=n.astype(np.int32),
        col_edges=col_edges,
    )

"""Fuzzy free-path detection by least-squares plane fits (Ortigosa & Morillas 2014)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from freepath._checks import check_disparity, check_range, warn_no_valid
from freepath.shared import SharedProducts, checked_map
from freepath.detectors import value_grid
from freepath.errors import InvalidParameterError
from freepath.result import DetectionResult, Product, ProductKind
from freepath.roi import RegionOfInterest, first_roi_row
from freepath.units import PaperUnits

if TYPE_CHECKING:
    from freepath.rig import Rig


@dataclass(frozen=True)
class Trapezoid:
    """Trapezoidal membership function, eq. (4) of the paper.

    ``mu(x)`` is 0 up to `g1`, rises linearly to 1 at `g2`, stays 1 up to
    `g3`, falls linearly to 0 at `g4` and is 0 beyond. ``g1 == g2`` (or
    ``g3 == g4``) makes that side a step.
    """

    g1: float
    g2: float
    g3: float
    g4: float

    def __post_init__(self) -> None:
        for name in ("g1", "g2", "g3", "g4"):
            check_range(name, getattr(self, name))
        if not self.g1 <= self.g2 <= self.g3 <= self.g4:
            raise InvalidParameterError(
                "Trapezoid", "g1 <= g2 <= g3 <= g4", (self.g1, self.g2, self.g3, self.g4)
            )

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            rise = np.where(self.g2 > self.g1, (x - self.g1) / (self.g2 - self.g1), (x > self.g1) * 1.0)
            fall = np.where(self.g4 > self.g3, (self.g4 - x) / (self.g4 - self.g3), (x <= self.g4) * 1.0)
        mu = np.clip(np.minimum(rise, fall), 0.0, 1.0)
        return np.where(np.isnan(x), 0.0, mu)

    def as_fields(self, name: str) -> dict[str, float]:
        """The corners as :class:`FuzzyParams` fields of fuzzy set `name`: ``{"smooth_g1": g1, ...}``."""
        return {f"{name}_g{i}": float(getattr(self, f"g{i}")) for i in (1, 2, 3, 4)}


#: The six fuzzy sets of Fuzzy Rule 1: two of I(k), two of a1, two of a2.
FUZZY_SETS = ("large", "medium", "smooth", "very_smooth", "small", "very_small")


@dataclass(frozen=True)
class FuzzyParams:
    """Settings of the fuzzy detector; defaults are the paper's (section 5.1).

    Lengths are in pixels of the paper's 240-row maps, gradients in grey
    levels per paper pixel with the row axis pointing up; `units` converts
    them for maps of any size (see :mod:`freepath.units`). With a rig's units
    the flat ground's row gradient is -1 grey level per paper row on any
    rig, image size and disparity range.

    Parameters
    ----------
    block_paper_px : int
        Side of the disjoint blocks that receive one certainty (paper: 10).
    window_paper_px : int
        Side of the window fitted around each block (paper: 30).
    sigma_paper_px : float
        Standard deviation of the Gaussian fall-off of the weights outside the
        block. The weights are 1 over the block (paper); the fall-off is shown
        only in the paper's Fig. 3, so 5 is our choice (weight 0.14 at the
        window's edge).
    large_g1, large_g2, large_g3, large_g4 : float
        Corners of *large*, a membership of the coefficient of determination
        I(k) (paper: 0, 0.6, 1, 1).
    medium_g1, medium_g2, medium_g3, medium_g4 : float
        *medium*, of I(k) (paper: 0, 0.3, 0.9, 1).
    smooth_g1, smooth_g2, smooth_g3, smooth_g4 : float
        *smooth*, of the row gradient a1, grey levels per paper row, up
        (paper: -5.5, -4, -0.4, 0).
    very_smooth_g1, very_smooth_g2, very_smooth_g3, very_smooth_g4 : float
        *very smooth*, of a1 (paper: -3.5, -3, -0.2, 0).
    small_g1, small_g2, small_g3, small_g4 : float
        *small*, of the column gradient a2, grey levels per paper column
        (paper: -1.1, -0.6, 0.6, 1.1).
    very_small_g1, very_small_g2, very_small_g3, very_small_g4 : float
        *very small*, of a2 (paper: -0.8, -0.3, 0.3, 0.8).
    roi : RegionOfInterest
        Rows processed (paper: the bottom quarter); the windows read no row
        outside them.
    min_valid_weight : float
        Fraction of a window's weight that must fall on valid disparity for a
        fit; blocks with less get certainty 0 and NaN fits (our choice).
    free_threshold : float
        Certainty at or above which a pixel is called free (our addition:
        the paper's output is the certainty itself, with no decision; 0.5).
    units : PaperUnits
        Conversion between pixels and the paper's units (the rig's, from
        :func:`params_for_rig`).

    Attributes
    ----------
    large, medium, smooth, very_smooth, small, very_small : Trapezoid
        The memberships made of those corners. ``g1 <= g2 <= g3 <= g4`` is
        checked for each; ``Trapezoid(...).as_fields("smooth")`` gives the
        fields of a whole trapezoid.
    """

    block_paper_px: int = 10
    window_paper_px: int = 30
    sigma_paper_px: float = 5.0
    large_g1: float = 0.0
    large_g2: float = 0.6
    large_g3: float = 1.0
    large_g4: float = 1.0
    medium_g1: float = 0.0
    medium_g2: float = 0.3
    medium_g3: float = 0.9
    medium_g4: float = 1.0
    smooth_g1: float = -5.5
    smooth_g2: float = -4.0
    smooth_g3: float = -0.4
    smooth_g4: float = 0.0
    very_smooth_g1: float = -3.5
    very_smooth_g2: float = -3.0
    very_smooth_g3: float = -0.2
    very_smooth_g4: float = 0.0
    small_g1: float = -1.1
    small_g2: float = -0.6
    small_g3: float = 0.6
    small_g4: float = 1.1
    very_small_g1: float = -0.8
    very_small_g2: float = -0.3
    very_small_g3: float = 0.3
    very_small_g4: float = 0.8
    roi: RegionOfInterest = RegionOfInterest.BOTTOM_QUARTER
    min_valid_weight: float = 0.2
    free_threshold: float = 0.5
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        check_range("block_paper_px", self.block_paper_px, 1)
        check_range("window_paper_px", self.window_paper_px, self.block_paper_px)
        check_range("sigma_paper_px", self.sigma_paper_px, 0.0, low_open=True)
        check_range("min_valid_weight", self.min_valid_weight, 0.0, 1.0)
        check_range("free_threshold", self.free_threshold, 0.0, 1.0)
        for name in FUZZY_SETS:
            self._corners(name)  # finite corners, in order
        if not isinstance(self.roi, RegionOfInterest):
            raise InvalidParameterError("roi", f"one of {[r.value for r in RegionOfInterest]}", self.roi)
        if not isinstance(self.units, PaperUnits):
            raise InvalidParameterError("units", "a PaperUnits instance", self.units)

    def _corners(self, name: str) -> tuple[float, float, float, float]:
        """The checked corners ``(g1, g2, g3, g4)`` of fuzzy set `name`."""
        corners = tuple(getattr(self, f"{name}_g{i}") for i in (1, 2, 3, 4))
        for i, value in enumerate(corners, 1):
            check_range(f"{name}_g{i}", value, -math.inf, math.inf, low_open=True, high_open=True)
        if not corners[0] <= corners[1] <= corners[2] <= corners[3]:
            fields = ", ".join(f"{name}_g{i}" for i in (1, 2, 3, 4))
            raise InvalidParameterError(fields, f"{name}_g1 <= {name}_g2 <= {name}_g3 <= {name}_g4", corners)
        return corners

    def _trapezoid(self, name: str) -> Trapezoid:
        return Trapezoid(*self._corners(name))

    @property
    def large(self) -> Trapezoid:
        return self._trapezoid("large")

    @property
    def medium(self) -> Trapezoid:
        return self._trapezoid("medium")

    @property
    def smooth(self) -> Trapezoid:
        return self._trapezoid("smooth")

    @property
    def very_smooth(self) -> Trapezoid:
        return self._trapezoid("very_smooth")

    @property
    def small(self) -> Trapezoid:
        return self._trapezoid("small")

    @property
    def very_small(self) -> Trapezoid:
        return self._trapezoid("very_small")


def params_for_rig(rig: Rig) -> FuzzyParams:
    """The paper's settings with its grey levels from the rig's flat ground (``rig.units``)."""
    return FuzzyParams(units=rig.units)


#: What ``workbench tune`` tries, field by field (the paper's section 5.1 adjusts the settings one at a time
#: the same way). Each corner's grid lies between its neighbours' (``g1`` below ``g2``'s grid, and so on),
#: so any combination of grid values keeps every trapezoid ordered. Corners at the end of a domain stay:
#: *large* is 1 up to I = 1 (g3 = g4 = 1), and a1 >= 0 is never *smooth* or *very smooth* (g4 = 0, the
#: rule's "negative" gradient). Sizes the paper fixes (block, window) are left alone.
SEARCH_SPACE = {
    "sigma_paper_px": value_grid(1.0, 15.0, 1.0),  # Gaussian weighting of the 30 x 30 window
    "min_valid_weight": value_grid(0.05, 0.8, 0.05),  # share of valid weight a block needs
    "free_threshold": value_grid(0.1, 0.9, 0.05),  # certainty of the decision
    "large_g1": value_grid(0.0, 0.3, 0.1),
    "large_g2": value_grid(0.3, 0.9, 0.1),
    "medium_g1": value_grid(0.0, 0.2, 0.1),
    "medium_g2": value_grid(0.2, 0.5, 0.05),
    "medium_g3": value_grid(0.6, 0.9, 0.05),
    "medium_g4": value_grid(0.9, 1.0, 0.05),
    "smooth_g1": value_grid(-8.0, -4.5, 0.5),
    "smooth_g2": value_grid(-4.5, -1.5, 0.5),
    "smooth_g3": value_grid(-1.0, -0.1, 0.1),
    "very_smooth_g1": value_grid(-6.0, -3.0, 0.5),
    "very_smooth_g2": value_grid(-3.0, -1.0, 0.5),
    "very_smooth_g3": value_grid(-0.8, -0.1, 0.1),
    "small_g1": value_grid(-2.0, -0.8, 0.3),
    "small_g2": value_grid(-0.8, -0.2, 0.1),
    "small_g3": value_grid(0.2, 0.8, 0.1),
    "small_g4": value_grid(0.8, 2.0, 0.3),
    "very_small_g1": value_grid(-1.4, -0.5, 0.15),
    "very_small_g2": value_grid(-0.5, 0.0, 0.1),
    "very_small_g3": value_grid(0.0, 0.5, 0.1),
    "very_small_g4": value_grid(0.5, 1.4, 0.15),
}


@dataclass(frozen=True)
class PlaneFits:
    """Per-block plane fits, all (n_block_rows, n_block_cols) float32; NaN = no fit.

    Attributes
    ----------
    a0 : grey levels, the fitted disparity at the block's centre.
    a1 : grey levels per paper row, row axis up (the paper's a_1k).
    a2 : grey levels per paper column (the paper's a_2k).
    r2 : coefficient of determination I(k), in [0, 1].
    row_edges : (n_block_rows + 1,) int ndarray, pixel rows where blocks start
        and end (clipped to the map).
    col_edges : (n_block_cols + 1,) int ndarray, pixel columns likewise.
    """

    a0: np.ndarray
    a1: np.ndarray
    a2: np.ndarray
    r2: np.ndarray
    row_edges: np.ndarray
    col_edges: np.ndarray


@dataclass(frozen=True)
class Memberships:
    """The six membership degrees per block, (n_block_rows, n_block_cols) float32."""

    large: np.ndarray
    medium: np.ndarray
    smooth: np.ndarray
    very_smooth: np.ndarray
    small: np.ndarray
    very_small: np.ndarray


@dataclass(frozen=True, kw_only=True)
class FuzzyResult(DetectionResult):
    """Result of :func:`detect_fuzzy`: certainty plus the per-block fits and memberships."""

    fits: PlaneFits
    memberships: Memberships
    block_certainty: np.ndarray

    def products(self, params: object = None) -> tuple[Product, ...]:
        """The plane fit per block (a tensor per field, ``fits/a0`` ...) and the block grid over the left image."""
        fits = self.fits
        tensors = tuple(
            Product(
                f"fits/{name}", ProductKind.TENSOR, getattr(fits, name), label=f"fuzzy fit {name}",
                group="fuzzy fits per block", active=name == "a1", dim_names=("block_row", "block_col"),
                value_range=FIT_RANGES[name],
            )
            for name in FIT_RANGES
        )
        return (*tensors, Product("grid", ProductKind.GRID, (fits.row_edges, fits.col_edges), label="fuzzy block grid"))


#: Value ranges the fit tensors are coloured over (values outside are clamped in the display only):
#: around the memberships' supports, the paper's units.
FIT_RANGES = {"a0": (0.0, 255.0), "a1": (-6.0, 1.0), "a2": (-1.5, 1.5), "r2": (0.0, 1.0)}


def detect_fuzzy(disparity, *, params: FuzzyParams | None = None, shared: SharedProducts | None = None) -> FuzzyResult:
    """Certainty of free path from weighted plane fits to disparity blocks.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map; at least one block of rows and columns. Negative and
        non-finite values count as invalid and take no part in the fits.
    params : FuzzyParams, optional
        Settings; the paper's defaults when omitted.
    shared : freepath.shared.SharedProducts, optional
        This very map's shared products, holding ``CHECKED`` (the checked
        map, read, not copied); None: the map is converted here.

    Returns
    -------
    FuzzyResult
        ``certainty`` (H, W) float32 in [0, 1], constant over each block and
        0 outside the region of interest (the paper's output); ``free`` =
        certainty >= free_threshold (our addition: the paper makes no crisp
        decision); ``fits`` and ``memberships`` per block.

    Notes
    -----
    Each block ``k`` of ``b x b`` pixels is fitted over the ``w x w`` window
    around it (cut at the region of interest's first row and at the image's
    border) by weighted least squares to the plane (eq. 2)

    .. math:: \\hat D(i, j) = a_{0k} + a_{1k} i + a_{2k} j

    with ``i`` the row (up) and ``j`` the column in paper units, ``D`` in grey
    levels (:mod:`freepath.units`: with a rig's units the flat ground has
    ``a_1k = -1``), and weights ``W(i, j) = w_r(i) w_c(j)``, 1 over the block and
    ``exp(-t^2 / 2 sigma^2)`` at a distance ``t`` outside it. The coefficient
    of determination (eq. 3, weighted like the fit) is

    .. math:: I(k) = \\frac{\\sum W (\\hat D - \\bar D)^2}{\\sum W (D - \\bar D)^2},

    set to 0 where the window's disparity has no variance (a fronto-parallel
    surface, which the gradient memberships reject anyway). Fuzzy Rule 1 with
    the product t-norm and the probabilistic-sum t-conorm gives

    .. math:: c = 1 - (1 - L\\,S\\,Sm)(1 - M\\,S\\,VSm)(1 - M\\,VS\\,Sm)

    with L, M the memberships *large*, *medium* of I(k); S, VS *smooth*,
    *very smooth* of a1; Sm, VSm *small*, *very small* of a2.

    References
    ----------
    N. Ortigosa, S. Morillas, "Fuzzy Free Path Detection from Disparity Maps by
    Using Least-Squares Fitting to a Plane", J. Intell. Robot. Syst. 75(2):
    313-330, 2014, section 4 and Algorithm 1.
    """
    params = FuzzyParams() if params is None else params
    shape = check_disparity(disparity).shape
    block = params.units.length_px(params.block_paper_px, shape[0])
    check_disparity(disparity, min_shape=(block, block))
    geometry = _BlockGeometry.build(shape, params)
    # The paper processes the region's rows only: windows reaching above it are cut there, as at the
    # image's border, and the rows above are neither read nor copied.
    top = geometry.roi_row
    disp = checked_map(disparity, shared, first_row=top)
    fits = _fit_planes(disp, geometry, params, top)
    memberships = _memberships(fits, params)
    block_certainty = _fuzzy_rule(memberships)
    certainty = _expand(block_certainty, geometry, shape)
    if not np.isfinite(fits.r2).any():
        warn_no_valid("fuzzy")
    return FuzzyResult(
        method="fuzzy",
        certainty=certainty,
        free=_free(certainty, geometry.roi_row, params.free_threshold),
        roi=geometry.roi_mask(shape),
        fits=fits,
        memberships=memberships,
        block_certainty=block_certainty,
    )


@dataclass(frozen=True)
class _BlockGeometry:
    """Where the blocks and their windows lie, in pixels."""

    block_px: int
    margin_px: int
    sigma_px: float
    first_row: int  # top of the first block row (blocks are aligned to the bottom edge)
    roi_row: int  # first row of the region of interest
    n_block_rows: int
    n_block_cols: int

    @classmethod
    def build(cls, shape: tuple[int, int], params: FuzzyParams) -> _BlockGeometry:
        n_rows, n_cols = shape
        units = params.units
        block = units.length_px(params.block_paper_px, n_rows)
        margin = max(0, int(round((params.window_paper_px - params.block_paper_px) / 2 * units.scale(n_rows))))
        roi_row = first_roi_row(n_rows, params.roi)
        n_block_rows = -(-(n_rows - roi_row) // block)
        return cls(
            block_px=block,
            margin_px=margin,
            sigma_px=params.sigma_paper_px * units.scale(n_rows),
            first_row=n_rows - n_block_rows * block,
            roi_row=roi_row,
            n_block_rows=n_block_rows,
            n_block_cols=-(-n_cols // block),
        )

    def edges(self, n_rows: int, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
        rows = np.clip(self.first_row + self.block_px * np.arange(self.n_block_rows + 1), self.roi_row, n_rows)
        cols = np.clip(self.block_px * np.arange(self.n_block_cols + 1), 0, n_cols)
        return rows, cols

    def roi_mask(self, shape: tuple[int, int]) -> np.ndarray:
        mask = np.zeros(shape, dtype=bool)
        mask[self.roi_row:] = True
        return mask

    def profiles(self) -> np.ndarray:
        """(3, L) weight profiles w, w*t, w*t^2 along one axis, t from the block centre."""
        b, m = self.block_px, self.margin_px
        offset = np.arange(-m, b + m, dtype=np.float64)
        outside = np.maximum(np.maximum(-offset, offset - (b - 1)), 0.0)
        weight = np.exp(-0.5 * (outside / self.sigma_px) ** 2)
        centred = offset - (b - 1) / 2.0
        return np.stack([weight, weight * centred, weight * centred**2])


@functools.lru_cache(maxsize=32)
def _window_matrix(geometry: _BlockGeometry, start: int, n_windows: int, size: int) -> np.ndarray:
    """(3 * n_windows, size) matrix whose rows weigh one axis of each block's window.

    Row ``p * n_windows + k`` holds profile ``p`` (w, w*t, w*t^2) of block
    ``k``, placed from pixel ``start + k * b - margin``; pixels outside the map
    are dropped, so they weigh nothing.
    """
    index, inside = _window_index(geometry, start, n_windows, size)
    prof = geometry.profiles()  # (3, L)
    matrix = np.zeros((3, n_windows, size), dtype=np.float32)
    window, offset = np.nonzero(inside)
    matrix[:, window, index[window, offset]] = prof[:, offset]
    matrix = matrix.reshape(3 * n_windows, size)
    matrix.flags.writeable = False  # cached and shared between calls
    return matrix


def _window_moments(disp: np.ndarray, geometry: _BlockGeometry, top: int, offset_px: float) -> np.ndarray:
    """Weighted moments per block: (3 data, 3 row powers, 3 column powers, n_br, n_bc).

    Data are the validity mask, D*mask and D^2*mask, with D measured from
    `offset_px` so that float32 keeps the sums exact enough; powers 0, 1, 2 of the
    centred row and column coordinates. The weights are separable: rows are
    weighed by one product with a banded matrix, columns by
    :func:`_column_moments`.
    """
    n_sub_rows, n_cols = disp.shape  # disp holds the map's rows from `top` on
    valid = np.isfinite(disp)
    nbr = geometry.n_block_rows
    row_w = _window_matrix(geometry, geometry.first_row - top, nbr, n_sub_rows)
    data = np.empty((n_sub_rows, 3 * n_cols), dtype=np.float32)  # [mask | D | D^2], float32 halves the traffic
    mask, d, d2 = data[:, :n_cols], data[:, n_cols : 2 * n_cols], data[:, 2 * n_cols :]
    np.copyto(mask, valid)
    np.subtract(disp, np.float32(offset_px), out=d)
    np.copyto(d, 0.0, where=~valid)
    np.multiply(d, d, out=d2)
    # cv2.gemm, not numpy's matmul: multi-threaded BLAS on small products is
    # ~100x slower on a busy machine.
    by_rows = cv2.gemm(row_w, data, 1.0, None, 0.0)  # (3 powers x nbr, 3 data x W)
    by_rows = by_rows.reshape(3, nbr, 3, n_cols).transpose(2, 0, 1, 3)  # (data, power, nbr, W)
    return _column_moments(by_rows, geometry)


def _column_moments(by_rows: np.ndarray, geometry: _BlockGeometry) -> np.ndarray:
    """Weigh each block's window of columns by the 3 column profiles: (..., W) -> (..., 3, nbr, nbc).

    A window reaches ``n = ceil(margin / b)`` blocks either side, so with the
    columns cut into blocks of ``b`` the profile falls into ``2n + 1``
    segments, segment ``s`` weighing block ``k - n + s``. One product of all
    blocks with all segments, then 2n + 1 shifted sums, gives every window
    without copying a column twice.
    """
    lead = by_rows.shape[:-1]  # (data, row power, nbr)
    n_cols = by_rows.shape[-1]
    b, nbc = geometry.block_px, geometry.n_block_cols
    n = -(-geometry.margin_px // b)
    padded = np.zeros((*lead, (nbc + 2 * n) * b), dtype=np.float32)
    padded[..., n * b : n * b + n_cols] = by_rows  # columns past the map weigh nothing
    segments = _segment_matrix(geometry, n)  # (b, (2n + 1) * 3)
    products = cv2.gemm(padded.reshape(-1, b), segments, 1.0, None, 0.0)
    products = products.reshape(*lead, nbc + 2 * n, 2 * n + 1, 3)
    out = sum(products[..., s : s + nbc, s, :] for s in range(2 * n + 1))  # 2n + 1 terms, not pixels
    return np.moveaxis(out, -1, -3).astype(np.float64)  # (data, row power, column power, nbr, nbc)


@functools.lru_cache(maxsize=32)
def _segment_matrix(geometry: _BlockGeometry, n: int) -> np.ndarray:
    """(b, (2n + 1) * 3) float32: the column profiles cut into 2n + 1 block-long segments."""
    b, m = geometry.block_px, geometry.margin_px
    extended = np.zeros((3, (2 * n + 1) * b))
    extended[:, n * b - m : n * b + b + m] = geometry.profiles()
    segments = extended.reshape(3, 2 * n + 1, b).transpose(2, 1, 0).reshape(b, -1)
    matrix = np.ascontiguousarray(segments, dtype=np.float32)
    matrix.flags.writeable = False  # cached and shared between calls
    return matrix


@functools.lru_cache(maxsize=32)
def _window_index(geometry: _BlockGeometry, start: int, n_windows: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_windows, L) pixel index of each block's window along one axis, and whether it is inside."""
    b, m = geometry.block_px, geometry.margin_px
    index = start - m + b * np.arange(n_windows)[:, None] + np.arange(b + 2 * m)[None, :]
    inside = (index >= 0) & (index < size)
    index = np.clip(index, 0, size - 1)
    index.flags.writeable = inside.flags.writeable = False  # cached and shared between calls
    return index, inside


def _fit_planes(disp: np.ndarray, geometry: _BlockGeometry, params: FuzzyParams, top: int) -> PlaneFits:
    """Weighted least-squares plane per block and its coefficient of determination.

    `disp` holds the map's rows from `top` on.
    """
    n_valid = np.count_nonzero(np.isfinite(disp))
    offset_px = float(np.nansum(disp, dtype=np.float64) / n_valid) if n_valid else 0.0
    mom = _window_moments(disp, geometry, top, offset_px)
    m, dm, d2 = mom[0], mom[1], mom[2]
    full_weight = geometry.profiles()[0].sum() ** 2
    beta, det = _solve_symmetric3(m[0, 0], m[1, 0], m[0, 1], m[2, 0], m[1, 1], m[0, 2], dm[0, 0], dm[1, 0], dm[0, 1])
    ok = (m[0, 0] >= params.min_valid_weight * full_weight) & (np.abs(det) > 1e-9 * np.maximum(m[0, 0], 1.0) ** 3)
    beta[~ok] = 0.0
    rhs = np.stack([dm[0, 0], dm[1, 0], dm[0, 1]], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_term = dm[0, 0] ** 2 / m[0, 0]
        ss_tot = d2[0, 0] - mean_term
        ss_reg = np.einsum("...k,...k->...", beta, rhs) - mean_term
        # Below float32's resolution of the sums, the window has no variance.
        r2 = np.where(ss_tot > 1e-6 * np.maximum(d2[0, 0], 1e-12), ss_reg / ss_tot, 0.0)
    r2 = np.clip(r2, 0.0, 1.0)
    beta[..., 0] += offset_px
    return _paper_fits(beta, r2, ok, (disp.shape[0] + top, disp.shape[1]), geometry, params.units)


def _solve_symmetric3(a, b, c, d, e, f, r0, r1, r2):
    """Solve [[a, b, c], [b, d, e], [c, e, f]] x = r for every block, by the adjugate.

    Returns x (..., 3) and the determinant; x is inf or NaN where it is 0.
    """
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.stack(
            [c00 * r0 + c01 * r1 + c02 * r2, c01 * r0 + c11 * r1 + c12 * r2, c02 * r0 + c12 * r1 + c22 * r2], -1
        ) / det[..., None]
    return x, det


def _paper_fits(beta, r2, ok, shape, geometry: _BlockGeometry, units: PaperUnits) -> PlaneFits:
    """Convert pixel-unit plane coefficients to the paper's units (row axis up)."""
    n_rows = shape[0]
    nan = np.float32(np.nan)
    a0 = np.where(ok, units.grey_per_px(n_rows) * beta[..., 0], nan).astype(np.float32)
    a1 = np.where(ok, -units.gradient_to_paper(beta[..., 1], n_rows), nan).astype(np.float32)
    a2 = np.where(ok, units.gradient_to_paper(beta[..., 2], n_rows), nan).astype(np.float32)
    row_edges, col_edges = geometry.edges(*shape)
    return PlaneFits(a0, a1, a2, np.where(ok, r2, nan).astype(np.float32), row_edges, col_edges)


def _memberships(fits: PlaneFits, params: FuzzyParams) -> Memberships:
    """The six memberships, evaluated together as :meth:`Trapezoid.__call__` evaluates each.

    The corners are read straight from the (checked, frozen) settings, and
    the six sets are one stacked array: the same float64 arithmetic, a
    handful of NumPy calls instead of one chain per set.
    """
    inputs = {"large": fits.r2, "medium": fits.r2, "smooth": fits.a1, "very_smooth": fits.a1,
              "small": fits.a2, "very_small": fits.a2}
    x = np.stack([inputs[name] for name in FUZZY_SETS]).astype(np.float64)
    g1, g2, g3, g4 = (
        np.array([getattr(params, f"{name}_g{i}") for name in FUZZY_SETS], np.float64)[:, None, None] for i in (1, 2, 3, 4)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = np.where(g2 > g1, (x - g1) / (g2 - g1), (x > g1) * 1.0)
        fall = np.where(g4 > g3, (g4 - x) / (g4 - g3), (x <= g4) * 1.0)
    mu = np.clip(np.minimum(rise, fall), 0.0, 1.0)
    mu = np.where(np.isnan(x), 0.0, mu).astype(np.float32)
    return Memberships(**dict(zip(FUZZY_SETS, mu)))


def _fuzzy_rule(mu: Memberships) -> np.ndarray:
    """Fuzzy Rule 1: product t-norm, probabilistic-sum t-conorm."""
    rule1 = mu.large * mu.smooth * mu.small
    rule2 = mu.medium * mu.smooth * mu.very_small
    rule3 = mu.medium * mu.very_smooth * mu.small
    return (1.0 - (1.0 - rule1) * (1.0 - rule2) * (1.0 - rule3)).astype(np.float32)


def _free(certainty: np.ndarray, roi_row: int, threshold: float) -> np.ndarray:
    """``certainty >= threshold``, computed over the region's rows only (certainty is 0 above) when threshold > 0."""
    if threshold <= 0:
        return np.ones(certainty.shape, dtype=bool)
    free = np.zeros(certainty.shape, dtype=bool)  # the rows above the region are never touched
    np.greater_equal(certainty[roi_row:], np.float32(threshold), out=free[roi_row:])
    return free


def _expand(block_certainty: np.ndarray, geometry: _BlockGeometry, shape: tuple[int, int]) -> np.ndarray:
    """Block certainties at full resolution; 0 outside the region of interest."""
    b, roi_row = geometry.block_px, geometry.roi_row
    certainty = np.zeros(shape, dtype=np.float32)  # the rows above the region are never touched
    # each column's block, then each row's block row, gathered straight into the output
    by_columns = np.repeat(block_certainty, b, axis=1)[:, : shape[1]]
    block_row = (np.arange(roi_row, shape[0]) - geometry.first_row) // b
    np.take(by_columns, block_row, axis=0, out=certainty[roi_row:])
    return certainty

"""The result every detector returns, and the products it describes for logging."""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from freepath.errors import InvalidParameterError


class ProductKind(enum.Enum):
    """What a :class:`Product` holds, and so how it is shown.

    TENSOR
        ``data``: a 2-D array of values (e.g. one per block); ``dim_names``
        and ``value_range`` (the colour range) describe it.
    BAR_CHART
        ``data``: (n,) values, one bar each; ``abscissa`` (bar centres) and
        ``widths`` are optional.
    SCALAR
        ``data``: one float per frame, a point of a time series (NaN: a gap);
        the series is named after the last part of ``name``.
    SEGMENTATION
        ``data``: (H, W) uint8 class ids of the disparity map's pixels, shown
        over the rectified left image (which shares its pixel grid); ``legend``
        names and colours the classes.
    COUNTS
        ``data``: a 2-D array of non-negative counts in a space of its own
        (e.g. a histogram image), shown log-scaled as a grey image.
    LINE_STRIPS
        ``data``: polylines, a sequence of (n_i, 2) float32 ``(x, y)`` point
        arrays or an (n, k, 2) array, in the space of the COUNTS products of
        the same ``group``; ``class_ids`` (one per strip) with ``legend``.
    GRID
        ``data``: ``(row_edges, col_edges)``, block boundaries drawn over the
        left image; static (logged again only when it changes).
    BOXES_2D
        ``data``: (n, 4) float32 ``(x_min, y_min, x_max, y_max)`` in
        disparity-map pixels, drawn over the left image; ``class_ids``
        optional, one per box (with ``legend``); ``labels`` one text per box.
    POINTS_2D
        ``data``: (n, 2) float32 ``(x, y)`` in disparity-map pixels, drawn
        over the left image; ``class_ids`` optional, one per point (with
        ``legend``); ``labels`` one text per point (e.g. a track id).
    """

    TENSOR = "tensor"
    BAR_CHART = "bar_chart"
    SCALAR = "scalar"
    SEGMENTATION = "segmentation"
    COUNTS = "counts"
    LINE_STRIPS = "line_strips"
    GRID = "grid"
    BOXES_2D = "boxes_2d"
    POINTS_2D = "points_2d"


#: Kinds drawn over the left image, at ``/stereo/left/image/<method>_<name>``, with no view of their own.
OVERLAY_KINDS = frozenset({ProductKind.GRID, ProductKind.BOXES_2D, ProductKind.POINTS_2D})
_COLUMNS = {ProductKind.BOXES_2D: 4, ProductKind.POINTS_2D: 2}  # values per box or point


@dataclass(frozen=True)
class ProductClass:
    """One class of a product's legend: its id, its label and its colour (RGBA, 0 to 255)."""

    id: int
    label: str
    color: tuple[int, int, int, int]


_NAME = re.compile(r"[a-z0-9_]+(/[a-z0-9_]+)*")


@dataclass(frozen=True, eq=False)
class Product:
    """An intermediate product of a detector, described for logging (:meth:`DetectionResult.products`).

    The workbench logs every product of a result generically: at
    ``/methods/<method>/<name>`` (a GRID, BOXES_2D or POINTS_2D at
    ``/stereo/left/image/<method>_<name>``, over the left image), with the
    static parts (legends, series names) once.

    Attributes
    ----------
    name : str
        The entity path below the method's root, lower-case parts joined by
        ``/``, e.g. ``"fits/a0"`` or ``"departure"``.
    kind : ProductKind
    data : object
        The values, as `kind` describes.
    label : str
        The title of its view in the default layout; default ``"<method>: <name>"``.
    group : str
        Products of one group share one place in the layout: their views
        are tabs named `group`, and COUNTS and LINE_STRIPS products of a
        group are drawn in one view named `group`. Empty: a view of its own.
    active : bool
        The tab shown first in its group.
    dim_names : tuple of str
        TENSOR: the name of each dimension.
    value_range : (float, float) or None
        TENSOR: the values the colours span.
    abscissa, widths : ndarray or None
        BAR_CHART: each bar's centre and width.
    class_ids : ndarray or None
        LINE_STRIPS: one class id per strip; BOXES_2D, POINTS_2D: one per
        box or point (optional).
    legend : tuple of ProductClass
        SEGMENTATION, LINE_STRIPS, BOXES_2D and POINTS_2D: the classes.
    legend_at : str or None
        Where the legend is logged, a path below the method's root (``""``:
        the root itself, shared by the products under it); None: at the
        product's own path. The kinds drawn over the left image
        (:data:`OVERLAY_KINDS`) log theirs at their own path.
    labels : tuple of str
        BOXES_2D and POINTS_2D: one text per box or point (e.g. a distance or
        a track id); empty: none.

    Raises
    ------
    InvalidParameterError
        A malformed name or `legend_at`; BOXES_2D or POINTS_2D `data` that is
        not (n, 4) or (n, 2), or `labels` or `class_ids` of another length.
    """

    name: str
    kind: ProductKind
    data: Any
    label: str = ""
    group: str = ""
    active: bool = False
    dim_names: tuple[str, ...] = ()
    value_range: tuple[float, float] | None = None
    abscissa: np.ndarray | None = None
    widths: np.ndarray | None = None
    class_ids: np.ndarray | None = None
    legend: tuple[ProductClass, ...] = ()
    legend_at: str | None = None
    labels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise InvalidParameterError("name", "lower-case parts joined by '/', e.g. 'fits/a0'", self.name)
        if not isinstance(self.kind, ProductKind):
            raise InvalidParameterError("kind", "a ProductKind", self.kind)
        if self.legend_at not in (None, "") and not _NAME.fullmatch(str(self.legend_at)):
            raise InvalidParameterError("legend_at", "None, '' or a path below the method's root", self.legend_at)
        if isinstance(self.labels, str) or not all(isinstance(label, str) for label in self.labels):
            raise InvalidParameterError("labels", "a tuple of str, one per box or point", self.labels)
        object.__setattr__(self, "labels", tuple(self.labels))
        if self.kind in _COLUMNS:
            self._check_geometry(_COLUMNS[self.kind])

    def _check_geometry(self, columns: int) -> None:
        """BOXES_2D and POINTS_2D: `data` as an (n, `columns`) float32 array, one label and class id per row."""
        data = np.asarray(self.data, dtype=np.float32)
        if data.size == 0:
            data = data.reshape(0, columns)
        if data.ndim != 2 or data.shape[1] != columns:
            raise InvalidParameterError("data", f"an (n, {columns}) array for {self.kind.name}", data.shape)
        object.__setattr__(self, "data", data)
        n = len(data)
        if self.labels and len(self.labels) != n:
            raise InvalidParameterError("labels", f"{n} texts, one per row of data, or none", len(self.labels))
        if self.class_ids is not None and np.shape(self.class_ids) != (n,):
            raise InvalidParameterError("class_ids", f"{n} class ids, one per row of data, or None", np.shape(self.class_ids))


@dataclass(frozen=True, kw_only=True)
class DetectionResult:
    """What a free-path detector returns for one disparity map.

    Detectors subclass this and add their intermediate products (fits,
    memberships, histograms...) as further fields; :meth:`products` says
    which of them are logged and how.

    Attributes
    ----------
    method : str
        The registered name of the detector.
    certainty : (H, W) float32 ndarray
        Certainty of each pixel being free path, in [0, 1]; 0 outside `roi`.
    free : (H, W) bool ndarray
        The detector's decision: True = free path.
    roi : (H, W) bool ndarray
        The pixels the detector looked at (its region of interest).
    """

    method: str
    certainty: np.ndarray
    free: np.ndarray
    roi: np.ndarray

    def __post_init__(self) -> None:
        shape = self.certainty.shape
        if self.certainty.dtype != np.float32 or self.free.dtype != bool or self.roi.dtype != bool:
            raise TypeError("DetectionResult: certainty must be float32, free and roi bool")
        if self.free.shape != shape or self.roi.shape != shape:
            raise TypeError(f"DetectionResult: shapes differ: {shape}, {self.free.shape}, {self.roi.shape}")

    def products(self, params: object = None) -> tuple[Product, ...]:
        """What is logged of this result besides `certainty` and `free`; none by default.

        Parameters
        ----------
        params : optional
            The settings the detector ran with (None: its defaults), for
            products that depend on them (a threshold, a bin size).
        """
        return ()

    def ground_plane(self) -> tuple[float, float, float] | None:
        """The ground plane ``d = a col + b row + c`` (px) the detector fitted, or None (none by default).

        Smoothing over frames (:class:`freepath.tracking.Tracker` with
        ``temporal``) restarts when it jumps or is not finite.
        """
        return None

"""The detector registry: methods found by name, each with everything the code knows about it.

Each entry pairs a name with its detection function, its settings class, how
its settings follow from a rig, its tuning search space, its hook for state
carried across frames, and its paper. The CLI lists and selects detectors
through it (``--methods``, ``--params``, ``workbench tune``), and new
detectors join by calling :func:`register`; what a detector logs besides its
certainty and free mask is described by its result
(:meth:`freepath.result.DetectionResult.products`).
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from freepath.errors import InvalidParameterError, UnknownMethodError
from freepath.result import DetectionResult
from freepath.shared import NEEDS_CHECKED, Need, SharedProducts

if TYPE_CHECKING:
    from freepath.rig import Rig

#: ``track(disparity, params, image, state) -> (result, new_state)``: one frame of a detector that keeps
#: state across frames; `state` is None on the first frame of a run. A method with ``needs`` also takes
#: the keyword ``shared`` (:class:`freepath.shared.SharedProducts`).
TrackHook = Callable[[np.ndarray, Any, "np.ndarray | None", Any], "tuple[DetectionResult, Any]"]


@dataclass(frozen=True)
class Method:
    """A registered detector: the one place that says what the code knows about it.

    Attributes
    ----------
    name : str
        Registry key, e.g. ``"fuzzy"``.
    function : callable
        ``function(disparity, *, params, image) -> DetectionResult``.
    params_type : type
        The frozen dataclass of its settings; ``params_type()`` gives the
        paper's defaults.
    summary : str
        One line on what it does.
    reference : str
        The paper it implements.
    for_rig : callable or None
        ``for_rig(rig: freepath.rig.Rig) -> params``: its settings for a rig
        (focal length, baseline, camera height, the matcher's range and the
        paper units on it); None: ``params_type()``, the defaults. See
        :meth:`settings_for_rig`.
    search_space : mapping of str to sequence
        The values ``workbench tune`` tries per top-level scalar field of
        its settings, in order (:func:`value_grid` makes even grids); empty:
        not tunable.
    track : callable or None
        ``track(disparity, params, image, state) -> (result, new_state)``
        for a detector that keeps state across consecutive frames (ransac's
        Kalman plane track); `state` is None on a run's first frame. None:
        stateless. :class:`freepath.tracking.Tracker` calls it through
        :func:`track`.
    needs : callable or None
        ``needs(params) -> tuple of freepath.shared.Need``: the per-frame
        products it reads (:mod:`freepath.shared`), which a caller running
        several detectors on one map computes once
        (:func:`freepath.shared.compute_shared`) and passes to
        ``function``/``track`` as the keyword ``shared``. None: it takes none.
        Without them it computes the same values itself.
    """

    name: str
    function: Callable[..., DetectionResult]
    params_type: type
    summary: str
    reference: str
    for_rig: Callable[[Rig], Any] | None = None
    search_space: Mapping[str, Sequence[Any]] = field(default_factory=dict)
    track: TrackHook | None = None
    needs: Callable[[Any], tuple[Need, ...]] | None = None

    def __post_init__(self) -> None:
        space = self.search_space
        if not isinstance(space, Mapping):
            raise InvalidParameterError("search_space", "a mapping of field name to candidate values", space)
        # read-only, each field's candidates a tuple
        object.__setattr__(
            self, "search_space", types.MappingProxyType({str(k): tuple(v) for k, v in space.items()})
        )

    def settings_for_rig(self, rig: Rig) -> Any:
        """Its settings for `rig`: ``for_rig(rig)``, or the defaults without a hook."""
        return self.params_type() if self.for_rig is None else self.for_rig(rig)

    def needs_for(self, params: Any) -> tuple[Need, ...]:
        """The shared products it reads with settings `params` (empty without a ``needs`` hook)."""
        return () if self.needs is None else tuple(self.needs(params))

    @property
    def tunable(self) -> bool:
        """Whether ``workbench tune`` can tune it (its search space is not empty)."""
        return bool(self.search_space)


_REGISTRY: dict[str, Method] = {}


def register(method: Method, *, replace: bool = False) -> Method:
    """Add `method` to the registry; refuse a taken name unless `replace`.

    Raises
    ------
    InvalidParameterError
        A malformed or taken name, hooks that are not callable, a search
        space naming a field its settings type does not have or offering no value.
    """
    if not method.name or not method.name.replace("_", "").isalnum() or method.name != method.name.lower():
        raise InvalidParameterError("method.name", "a lower-case identifier such as 'fuzzy'", method.name)
    if method.name in _REGISTRY and not replace:
        raise InvalidParameterError("method.name", "a name not yet registered", method.name)
    for hook in ("function", "for_rig", "track", "needs"):
        value = getattr(method, hook)
        if value is not None and not callable(value):
            raise InvalidParameterError(f"method.{hook}", "a callable" + ("" if hook == "function" else " or None"), value)
    if method.search_space:
        fields = {f.name for f in dataclasses.fields(method.params_type)} if dataclasses.is_dataclass(method.params_type) else set()
        for name, values in method.search_space.items():
            if name not in fields:
                raise InvalidParameterError(
                    "method.search_space", f"fields of {method.params_type.__name__} ({', '.join(sorted(fields))})", name
                )
            if not values:
                raise InvalidParameterError(f"method.search_space[{name!r}]", "at least one value", values)
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> Method:
    """Remove the detector called `name` from the registry and return it (to restore it with :func:`register`)."""
    method = get_method(name)
    del _REGISTRY[name]
    return method


def method_names() -> tuple[str, ...]:
    """Names of the registered detectors, in registration order."""
    return tuple(_REGISTRY)


def get_method(name: str) -> Method:
    """The registered detector called `name`; UnknownMethodError lists the known ones."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownMethodError(str(name), method_names()) from None


def value_grid(low: float, high: float, step: float, *, integer: bool = False) -> tuple[float, ...] | tuple[int, ...]:
    """The candidates ``low, low + step, ..., high`` of a search space (ints with `integer`, distinct, sorted).

    Floats are rounded to 10 decimals, so that no 0.30000000000000004 reaches a parameter file.
    """
    count = int(math.floor((high - low) / step + 1e-9)) + 1
    values = [low + i * step for i in range(count)]
    if integer:
        return tuple(sorted({int(round(v)) for v in values}))
    return tuple(round(v, 10) for v in values)


def _settings(entry: Method, params: Any, method: str) -> Any:
    if params is None:
        return entry.params_type()
    if not isinstance(params, entry.params_type):
        raise InvalidParameterError("params", f"a {entry.params_type.__name__} for method {method!r}", type(params).__name__)
    return params


def detect(
    method: str, disparity: np.ndarray, *, params: Any = None, image: np.ndarray | None = None,
    shared: SharedProducts | None = None,
) -> DetectionResult:
    """Run the detector called `method` on one disparity map.

    Parameters
    ----------
    method : str
        A registered name (see :func:`method_names`).
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Rectified left-camera disparity.
    params : optional
        An instance of the method's settings class; its defaults when omitted.
    image : (H, W) or (H, W, 3) ndarray, optional
        The rectified left image, for detectors that use intensity (the
        disparity-only detectors ignore it).
    shared : SharedProducts, optional
        Products of this very map computed once for several detectors
        (:func:`freepath.shared.compute_shared` with :meth:`Method.needs_for`);
        a method reads those it declared, others ignore them. None: each
        computes its own.

    Returns
    -------
    DetectionResult
        At least ``certainty`` (float32 in [0, 1]), ``free`` (bool) and
        ``roi``, plus the method's intermediate products.
    """
    entry = get_method(method)
    settings = _settings(entry, params, method)
    return entry.function(disparity, params=settings, image=image, **_shared(entry, disparity, shared))


def _shared(entry: Method, disparity: np.ndarray, shared: SharedProducts | None) -> dict[str, SharedProducts]:
    """The ``shared`` keyword for `entry`'s function: only for a method that declares needs, checked against the map."""
    if shared is None or entry.needs is None:
        return {}
    if not isinstance(shared, SharedProducts):
        raise InvalidParameterError("shared", "SharedProducts (freepath.shared.compute_shared) or None", type(shared).__name__)
    return {"shared": shared.for_map(disparity)}


def track(
    method: str, disparity: np.ndarray, *, state: Any = None, params: Any = None, image: np.ndarray | None = None,
    shared: SharedProducts | None = None,
) -> tuple[DetectionResult, Any]:
    """One frame of detector `method` with the state carried from the previous frame.

    Parameters
    ----------
    method, disparity, params, image, shared
        As for :func:`detect`.
    state : optional
        What the previous frame returned; None on a run's first frame.

    Returns
    -------
    (DetectionResult, state)
        The result and the state to pass with the next frame; a stateless
        detector (no ``track`` hook) runs as :func:`detect` and carries None.
    """
    entry = get_method(method)
    settings = _settings(entry, params, method)
    extra = _shared(entry, disparity, shared)
    if entry.track is None:
        return entry.function(disparity, params=settings, image=image, **extra), None
    return entry.track(disparity, settings, image, state, **extra)


def _register_builtins() -> None:
    from freepath.detectors import curb, fused, fuzzy, linear, ransac, vdisparity

    def drop_image(fn: Callable[..., DetectionResult]) -> Callable[..., DetectionResult]:
        def run(disparity, *, params, image=None, **shared):
            return fn(disparity, params=params, **shared)

        run.__doc__ = fn.__doc__
        return run

    # The search spaces tune thresholds and tolerances that decide what is free; sizes that the papers fix
    # and the rig sets (block sizes, disparity ranges, seeds) are left alone.
    register(
        Method(
            "fuzzy",
            drop_image(fuzzy.detect_fuzzy),
            fuzzy.FuzzyParams,
            "fuzzy certainty from weighted least-squares plane fits of 10x10 blocks",
            "Ortigosa & Morillas, J. Intell. Robot. Syst. 75(2), 2014",
            for_rig=fuzzy.params_for_rig,
            search_space=fuzzy.SEARCH_SPACE,  # the weighting, the decision and the trapezoids' corners (fuzzy.py)
            needs=lambda params: NEEDS_CHECKED,  # the checked map, converted once for every detector reading it
        )
    )
    register(
        Method(
            "linear",
            drop_image(linear.detect_linear),
            linear.LinearParams,
            "crisp mask from line fits to averaged groups of 4 columns",
            "Ortigosa, Morillas, Peris-Fajarnes & Dunai, VISAPP 2010",
            for_rig=linear.params_for_rig,
            search_space={
                "correlation_threshold": value_grid(0.0, 0.95, 0.05),
                "gradient_threshold": value_grid(-1.0, 0.0, 0.05),
                "min_valid_rows": value_grid(0.1, 0.9, 0.1),
            },
        )
    )
    register(
        Method(
            "vdisparity",
            drop_image(vdisparity.detect_vdisparity),
            vdisparity.VDisparityParams,
            "ground profile from Hough lines in the v-disparity image",
            "Labayrade, Aubert & Tarel, IEEE IV 2002; improved Hough fitting (paper 003)",
            for_rig=vdisparity.params_for_rig,
            search_space={
                "tolerance_px": value_grid(0.25, 4.0, 0.25),  # distance to the ground profile still free
                "tolerance_rel": value_grid(0.0, 0.2, 0.01),
                "free_threshold": value_grid(0.1, 0.9, 0.05),
            },
        )
    )
    # the same detector with OpenCV's HoughLinesP for the paper's peak picking: both in compare
    register(vdisparity.houghp_method(get_method("vdisparity")))
    register(
        Method(
            "ransac",
            ransac.detect_ransac,
            ransac.RansacParams,
            "obstacles where disparity departs from a RANSAC ground plane (orientation prior, Kalman-trackable)",
            "Se & Brady, Stereo Vision-based Obstacle Detection for Partially Sighted People",
            for_rig=ransac.params_for_rig,
            search_space={
                "threshold_px": value_grid(0.2, 5.0, 0.1),  # departure from the plane that makes an obstacle
                "inlier_tolerance_px": value_grid(0.2, 3.0, 0.1),
                "max_tilt_deg": value_grid(5.0, 45.0, 5.0),
            },
            track=ransac.track_ransac,
        )
    )
    register(
        Method(
            "curb",
            curb.detect_curb,
            curb.CurbParams,
            "curb and drop-off edges of the median-filtered ground departure; not free beyond the first",
            "Coughlan & Shen, Terrain Analysis for Blind Wheelchair Users (curbs and negative obstacles)",
            for_rig=curb.params_for_rig,
            search_space={
                "edge_threshold": value_grid(0.1, 2.0, 0.1),
                "near_ground_paper_rows": value_grid(2.0, 24.0, 2.0),  # in ground rows: the same at any rig (curb.py)
                "min_disparity_px": value_grid(0.0, 40.0, 2.0),
            },
        )
    )
    register(
        Method(
            "fused",
            fused.detect_fused,
            fused.FusedParams,
            "tracked ground plane, curb edges and an appearance model trained online on the geometry",
            "beyond the papers: Se & Brady's plane, Coughlan & Shen's edges, Sanberg et al. 2015's online colour model",
            for_rig=fused.params_for_rig,
            search_space=fused.SEARCH_SPACE,  # tolerances, edges, the model's weight and the decision (fused.py)
            track=fused.track_fused,
            needs=lambda params: NEEDS_CHECKED,
        )
    )


_register_builtins()

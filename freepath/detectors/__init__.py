"""The detector registry: methods found by name.

Each entry pairs a name with its detection function, its settings class and
its paper. The CLI lists and selects detectors through it, and new detectors
join by calling :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from freepath.errors import InvalidParameterError, UnknownMethodError
from freepath.result import DetectionResult


@dataclass(frozen=True)
class Method:
    """A registered detector.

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
    """

    name: str
    function: Callable[..., DetectionResult]
    params_type: type
    summary: str
    reference: str


_REGISTRY: dict[str, Method] = {}


def register(method: Method, *, replace: bool = False) -> Method:
    """Add `method` to the registry; refuse a taken name unless `replace`."""
    if not method.name or not method.name.replace("_", "").isalnum() or method.name != method.name.lower():
        raise InvalidParameterError("method.name", "a lower-case identifier such as 'fuzzy'", method.name)
    if method.name in _REGISTRY and not replace:
        raise InvalidParameterError("method.name", "a name not yet registered", method.name)
    _REGISTRY[method.name] = method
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


def detect(method: str, disparity: np.ndarray, *, params: Any = None, image: np.ndarray | None = None) -> DetectionResult:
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

    Returns
    -------
    DetectionResult
        At least ``certainty`` (float32 in [0, 1]), ``free`` (bool) and
        ``roi``, plus the method's intermediate products.
    """
    entry = get_method(method)
    if params is None:
        params = entry.params_type()
    elif not isinstance(params, entry.params_type):
        raise InvalidParameterError("params", f"a {entry.params_type.__name__} for method {method!r}", type(params).__name__)
    return entry.function(disparity, params=params, image=image)


def _register_builtins() -> None:
    from freepath.detectors import curb, fuzzy, linear, ransac, vdisparity

    def drop_image(fn: Callable[..., DetectionResult]) -> Callable[..., DetectionResult]:
        def run(disparity, *, params, image=None):
            return fn(disparity, params=params)

        run.__doc__ = fn.__doc__
        return run

    register(
        Method(
            "fuzzy",
            drop_image(fuzzy.detect_fuzzy),
            fuzzy.FuzzyParams,
            "fuzzy certainty from weighted least-squares plane fits of 10x10 blocks",
            "Ortigosa & Morillas, J. Intell. Robot. Syst. 75(2), 2014",
        )
    )
    register(
        Method(
            "linear",
            drop_image(linear.detect_linear),
            linear.LinearParams,
            "crisp mask from line fits to averaged groups of 4 columns",
            "Ortigosa, Morillas, Peris-Fajarnes & Dunai, VISAPP 2010",
        )
    )
    register(
        Method(
            "vdisparity",
            drop_image(vdisparity.detect_vdisparity),
            vdisparity.VDisparityParams,
            "ground profile from Hough lines in the v-disparity image",
            "Labayrade, Aubert & Tarel, IEEE IV 2002; improved Hough fitting (paper 003)",
        )
    )

    register(
        Method(
            "ransac",
            ransac.detect_ransac,
            ransac.RansacParams,
            "obstacles where disparity departs from a RANSAC ground plane (orientation prior, Kalman-trackable)",
            "Se & Brady, Stereo Vision-based Obstacle Detection for Partially Sighted People",
        )
    )
    register(
        Method(
            "curb",
            curb.detect_curb,
            curb.CurbParams,
            "curb and drop-off edges of the median-filtered ground departure; not free beyond the first",
            "Coughlan & Shen, Terrain Analysis for Blind Wheelchair Users (curbs and negative obstacles)",
        )
    )


_register_builtins()

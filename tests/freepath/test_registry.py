"""The detector registry and freepath.detect."""

from __future__ import annotations

import numpy as np
import pytest

import freepath
from freepath.errors import InvalidParameterError, UnknownMethodError
from freepath.detectors.fuzzy import FuzzyParams
from freepath.detectors.linear import LinearParams
from freepath.detectors import Method, register
from freepath.result import DetectionResult

from .scenes import ground_with_boxes


def test_the_three_seed_detectors_are_registered():
    assert {"fuzzy", "linear", "vdisparity"} <= set(freepath.method_names())


@pytest.mark.parametrize("name", ["fuzzy", "linear", "vdisparity"])
def test_detect_runs_each_method_with_its_defaults(name):
    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=60.0, boxes=((150, 100, 240, 180),))
    result = freepath.detect(name, scene.disparity)
    assert isinstance(result, DetectionResult) and result.method == name
    assert result.certainty.shape == (240, 400) and result.certainty.dtype == np.float32
    assert result.free.dtype == bool and result.roi.dtype == bool
    assert 0.0 <= result.certainty.min() and result.certainty.max() <= 1.0
    assert not result.free[160:220, 110:170].any()  # inside the box, above its foot


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(UnknownMethodError, match="known detectors are fuzzy, linear, vdisparity") as info:
        freepath.detect("fuzy", np.zeros((40, 40), np.float32))
    assert info.value.name == "fuzy"


def test_params_of_another_method_are_refused():
    with pytest.raises(InvalidParameterError, match="FuzzyParams"):
        freepath.detect("fuzzy", np.zeros((40, 40), np.float32), params=LinearParams())


def test_params_reach_the_detector():
    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=60.0, boxes=())
    strict = FuzzyParams(free_threshold=1.0, smooth=freepath.detectors.fuzzy.Trapezoid(-9, -8, -7, -6))
    assert not freepath.detect("fuzzy", scene.disparity, params=strict).free.any()


def test_register_refuses_a_taken_or_malformed_name():
    entry = freepath.get_method("linear")
    with pytest.raises(InvalidParameterError, match="not yet registered"):
        register(entry)
    with pytest.raises(InvalidParameterError, match="lower-case identifier"):
        register(Method("Bad Name", entry.function, entry.params_type, "", ""))

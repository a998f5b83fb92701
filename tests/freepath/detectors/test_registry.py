"""The detector registry and freepath.detect."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import freepath
from freepath.errors import InvalidParameterError, UnknownMethodError
from freepath.detectors.fuzzy import FuzzyParams
from freepath.detectors.linear import LinearParams
from freepath.detectors import Method, register
from freepath.result import DetectionResult, Product, ProductKind

from tests.freepath.scenes import ground_with_boxes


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
    strict = FuzzyParams(free_threshold=1.0, **freepath.detectors.fuzzy.Trapezoid(-9, -8, -7, -6).as_fields("smooth"))
    assert not freepath.detect("fuzzy", scene.disparity, params=strict).free.any()


def test_register_refuses_a_taken_or_malformed_name():
    entry = freepath.get_method("linear")
    with pytest.raises(InvalidParameterError, match="not yet registered"):
        register(entry)
    with pytest.raises(InvalidParameterError, match="lower-case identifier"):
        register(Method("Bad Name", entry.function, entry.params_type, "", ""))


# -- what a registration carries -------------------------------------------------------------------


def test_unregister_removes_a_detector_and_register_puts_it_back():
    order = freepath.method_names()
    entry = freepath.unregister("linear")
    try:
        assert "linear" not in freepath.method_names()
        with pytest.raises(UnknownMethodError):
            freepath.get_method("linear")
        with pytest.raises(UnknownMethodError):
            freepath.unregister("linear")
    finally:
        register(entry)
    assert freepath.get_method("linear") is entry and freepath.method_names()[-1] == "linear"
    # registration order is listing order: put the built-ins back in theirs for the other tests
    saved = {name: freepath.unregister(name) for name in freepath.method_names()}
    for name in order:
        register(saved[name])
    assert freepath.method_names() == order


def test_replace_swaps_a_registration_and_restores():
    entry = freepath.get_method("fuzzy")
    other = dataclasses.replace(entry, summary="another")
    try:
        register(other, replace=True)
        assert freepath.get_method("fuzzy").summary == "another"
    finally:
        register(entry, replace=True)
    assert freepath.get_method("fuzzy") is entry and freepath.method_names().index("fuzzy") == 0


def test_every_built_in_is_tunable_and_derives_its_settings_for_a_rig():
    from freepath.rig import Rig

    rig = Rig(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
    for name in ("fuzzy", "linear", "vdisparity", "ransac", "curb", "fused"):
        entry = freepath.get_method(name)
        assert entry.tunable and entry.for_rig is not None
        assert isinstance(entry.settings_for_rig(rig), entry.params_type)
        fields = {f.name for f in dataclasses.fields(entry.params_type)}
        assert set(entry.search_space) <= fields and all(len(v) >= 3 for v in entry.search_space.values())
    assert [n for n in freepath.method_names() if freepath.get_method(n).track is not None] == ["ransac", "fused"]


def test_a_registration_s_search_space_is_read_only_and_checked():
    entry = freepath.get_method("ransac")
    with pytest.raises(TypeError):
        entry.search_space["threshold_px"] = (1.0,)
    with pytest.raises(InvalidParameterError, match="fields of RansacParams"):
        register(dataclasses.replace(entry, name="ransac_copy", search_space={"nosuch": (1.0, 2.0)}))
    with pytest.raises(InvalidParameterError, match="at least one value"):
        register(dataclasses.replace(entry, name="ransac_copy", search_space={"threshold_px": ()}))
    with pytest.raises(InvalidParameterError, match="callable"):
        register(dataclasses.replace(entry, name="ransac_copy", track="no"))
    assert "ransac_copy" not in freepath.method_names()


def test_a_method_without_hooks_has_its_defaults_and_no_search_space():
    entry = Method("plain_copy", freepath.get_method("linear").function, LinearParams, "", "")
    assert entry.settings_for_rig(None) == LinearParams() and not entry.tunable and entry.track is None


def test_value_grid_rounds_and_ends_at_high():
    assert freepath.value_grid(0.1, 0.3, 0.1) == (0.1, 0.2, 0.3)
    assert freepath.value_grid(0.05, 0.8, 0.05)[-1] == 0.8 and len(freepath.value_grid(0.05, 0.8, 0.05)) == 16
    assert freepath.value_grid(0, 5, 1.5, integer=True) == (0, 2, 3, 4)


def test_track_runs_a_stateless_detector_as_detect_and_carries_nothing():
    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=60.0, boxes=())
    result, state = freepath.track("linear", scene.disparity)
    assert state is None and np.array_equal(result.free, freepath.detect("linear", scene.disparity).free)
    with pytest.raises(InvalidParameterError, match="RansacParams"):
        freepath.track("ransac", scene.disparity, params=LinearParams())


def test_track_passes_ransac_s_plane_state_on():
    from freepath.detectors.ransac import PlaneState, detect_ransac

    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=60.0, boxes=())
    first, state = freepath.track("ransac", scene.disparity)
    assert isinstance(state, PlaneState) and state is first.state
    second, _ = freepath.track("ransac", scene.disparity, state=state)
    direct = detect_ransac(scene.disparity, state=state)
    assert tuple(second.plane) == tuple(direct.plane)


# -- what a result describes -----------------------------------------------------------------------


def test_the_built_ins_describe_their_products_and_planes():
    from freepath.detectors.ransac import DepartureClass, RansacParams

    scene = ground_with_boxes((240, 400), slope_px_per_row=0.5, horizon_row=60.0, boxes=((150, 100, 240, 180),))
    expected = {
        "fuzzy": {("fits/a0", ProductKind.TENSOR), ("fits/a1", ProductKind.TENSOR), ("fits/a2", ProductKind.TENSOR),
                  ("fits/r2", ProductKind.TENSOR), ("grid", ProductKind.GRID)},
        "linear": {("fits/gradient", ProductKind.BAR_CHART), ("fits/r2", ProductKind.BAR_CHART)},
        "vdisparity": {("vdisparity", ProductKind.COUNTS), ("lines", ProductKind.LINE_STRIPS),
                       ("ground_profile", ProductKind.LINE_STRIPS), ("obstacles", ProductKind.BOXES_2D)},
        "ransac": {("departure", ProductKind.SEGMENTATION), ("plane/a", ProductKind.SCALAR),
                   ("plane/b", ProductKind.SCALAR), ("plane/c", ProductKind.SCALAR), ("tracks", ProductKind.POINTS_2D)},
        "curb": {("edges", ProductKind.SEGMENTATION)},
    }
    for name, products in expected.items():
        result = freepath.detect(name, scene.disparity)
        described = result.products(None)
        assert {(p.name, p.kind) for p in described} == products, name
        for product in described:
            if product.kind in (ProductKind.SEGMENTATION, ProductKind.LINE_STRIPS):
                assert product.legend, product.name
        plane = result.ground_plane()
        assert (plane is None) == (name not in ("ransac", "curb")), name
    ransac = freepath.detect("ransac", scene.disparity)
    assert ransac.ground_plane() == tuple(float(v) for v in ransac.plane)
    strict = {p.name: p for p in ransac.products(RansacParams(threshold_px=0.01))}["departure"].data
    loose = {p.name: p for p in ransac.products(RansacParams(threshold_px=50.0))}["departure"].data
    assert np.count_nonzero(strict == DepartureClass.ON_PLANE) <= np.count_nonzero(loose == DepartureClass.ON_PLANE)
    curb = freepath.detect("curb", scene.disparity)
    assert curb.ground_plane() == tuple(float(v) for v in curb.plane.plane)


def test_a_product_s_name_is_a_path_below_the_method():
    Product("fits/a0", ProductKind.TENSOR, np.zeros((2, 2)))
    for bad in ("", "/abs", "Fits", "a//b", "a b"):
        with pytest.raises(InvalidParameterError):
            Product(bad, ProductKind.TENSOR, np.zeros((2, 2)))
    with pytest.raises(InvalidParameterError):
        Product("x", "tensor", np.zeros((2, 2)))
    assert DetectionResult(
        method="m", certainty=np.zeros((2, 2), np.float32), free=np.zeros((2, 2), bool), roi=np.ones((2, 2), bool)
    ).products() == ()

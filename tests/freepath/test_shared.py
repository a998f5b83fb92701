"""Shared per-frame products: declared by methods, each distinct one computed once, read-only, tied to its map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

import freepath
from freepath import detectors as registry
from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.result import DetectionResult
from freepath.shared import CHECKED, VALID, Need, SharedProduct, compute_shared


class _Counting:
    def __init__(self) -> None:
        self.calls: list[object] = []

    def __call__(self, disparity, settings):
        self.calls.append(settings)
        return np.nansum(disparity) + (0 if settings is None else settings)


def test_each_distinct_need_is_computed_once():
    counting = _Counting()
    product = SharedProduct("total", counting, "sum of the valid disparities")
    disparity = np.arange(12, dtype=np.float32).reshape(3, 4)
    shared = compute_shared(disparity, [Need(product), Need(product, 2), Need(product), Need(product, 2)])
    assert counting.calls == [None, 2]
    assert shared.get(Need(product)) == 66 and shared.get(Need(product, 2)) == 68
    assert len(shared) == 2


def test_array_products_are_read_only():
    disparity = np.ones((5, 7), np.float32)
    shared = compute_shared(disparity, [Need(CHECKED), Need(VALID)])
    with pytest.raises(ValueError):
        shared.get(Need(CHECKED))[0, 0] = 3.0
    with pytest.raises(ValueError):
        shared.get(Need(VALID))[0, 0] = False


def test_products_belong_to_their_own_map():
    disparity = np.ones((5, 7), np.float32)
    shared = compute_shared(disparity, [Need(VALID)])
    assert shared.for_map(disparity) is shared
    with pytest.raises(InvalidInputError, match="another array"):
        shared.for_map(disparity.copy())


def test_an_undeclared_need_names_the_declared_ones():
    shared = compute_shared(np.ones((2, 3), np.float32), [Need(VALID)])
    with pytest.raises(InvalidParameterError, match=r"declared needs \(valid\).*checked"):
        shared.get(Need(CHECKED))


def test_a_need_sent_to_another_process_is_the_same_need():
    import pickle

    shared = compute_shared(np.ones((2, 3), np.float32), [Need(VALID), Need(CHECKED)])
    copies = pickle.loads(pickle.dumps((Need(VALID), Need(CHECKED))))
    assert copies == (Need(VALID), Need(CHECKED))
    assert all(copy in shared for copy in copies)


def test_settings_must_be_hashable():
    with pytest.raises(InvalidParameterError, match="hashable"):
        Need(VALID, settings=[1, 2])
    with pytest.raises(InvalidParameterError, match="SharedProduct"):
        Need("valid")


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 9), st.integers(1, 11)),
              elements=st.one_of(st.floats(-5, 90), st.just(np.nan), st.just(np.inf), st.just(-np.inf))))
def test_checked_and_valid_agree_with_the_detectors_own_conversion(disparity):
    shared = compute_shared(disparity, [Need(CHECKED), Need(VALID)])
    checked, valid = shared.get(Need(CHECKED)), shared.get(Need(VALID))
    assert checked.dtype == np.float32 and checked.shape == disparity.shape
    np.testing.assert_array_equal(valid, np.isfinite(checked))
    as_read = disparity.astype(np.float32)
    np.testing.assert_array_equal(valid, np.isfinite(as_read) & (as_read >= 0))


# -- through the registry and the pipeline ---------------------------------------------------------


class _Reader:
    """A detector that declares the valid mask and records what it was handed."""

    def __init__(self) -> None:
        self.handed: list[object] = []

    def __call__(self, disparity, *, params=None, image=None, shared=None) -> DetectionResult:
        self.handed.append(shared)
        valid = np.isfinite(disparity) if shared is None else shared.get(Need(VALID))
        return DetectionResult(method="reader", certainty=valid.astype(np.float32), free=valid.copy(),
                               roi=np.ones(disparity.shape, bool))


@pytest.fixture
def reader():
    function = _Reader()
    registry.register(registry.Method("reader", function, freepath.DenoiseParams, "test", "test",
                                      needs=lambda params: (Need(VALID),)))
    yield function
    registry.unregister("reader")


def test_the_registry_hands_the_products_only_to_a_method_that_declares_needs(reader):
    disparity = np.full((4, 6), 3.0, np.float32)
    disparity[1, 2] = np.nan
    shared = compute_shared(disparity, [Need(VALID)])
    with_shared = freepath.detect("reader", disparity, shared=shared)
    without = freepath.detect("reader", disparity)
    assert reader.handed == [shared, None]
    np.testing.assert_array_equal(with_shared.free, without.free)
    freepath.detect("linear", np.full((40, 60), 3.0, np.float32), shared=compute_shared(np.ones((2, 2)), []))  # ignored
    with pytest.raises(InvalidInputError, match="another array"):
        freepath.detect("reader", disparity.copy(), shared=shared)


def test_a_method_s_needs_come_from_its_hook(reader):
    assert registry.get_method("reader").needs_for(freepath.DenoiseParams()) == (Need(VALID),)
    plain = registry.Method("plain", reader, freepath.DenoiseParams, "test", "test")
    assert plain.needs_for(freepath.DenoiseParams()) == ()


def test_the_pipeline_computes_each_need_once_per_frame_for_all_its_methods(reader):
    from freepath import synthetic
    from freepath.rig import calibration_rig_params
    from freepath.stereo import StereoParams, rectification_maps
    from tests.workbench.commands.test_detect import rig_calibration
    from workbench.pipeline import MethodSpec, Pipeline

    counting = _Counting()
    product = SharedProduct("total", counting, "test")
    registry.register(registry.Method("reader2", _Reader(), freepath.DenoiseParams, "test", "test",
                                      needs=lambda params: (Need(VALID), Need(product))))
    try:
        rig = synthetic.Rig(shape=(90, 130))
        calib = rig_calibration(rig)
        pipeline = Pipeline(
            maps=rectification_maps(calib), stereo=StereoParams(num_disparities=16),
            methods=("reader", "reader2", MethodSpec("reader:denoise", "reader", denoise=True)),
            params=calibration_rig_params(calib, height_m=rig.height_m, num_disparities=16),
        )
        assert pipeline.needs == {False: (Need(VALID), Need(product)), True: (Need(VALID),)}
        frame = synthetic.render(synthetic.default_world(), rig)

        class _Frame:
            index, left, right, left_time_ns = 0, frame.left, frame.right, 0

        products = pipeline.process(_Frame())
        assert counting.calls == [None]  # once, for the raw map only
        assert "shared" in products.timings_ms
        handed = reader.handed[-2:]
        assert handed[0].for_map(products.disparity) and handed[1] is not handed[0]
    finally:
        registry.unregister("reader2")


# -- the built-in detectors ------------------------------------------------------------------------


def _scene_map(seed: int, nan_share: float) -> tuple[np.ndarray, np.ndarray]:
    """A rendered synthetic frame's disparity (96 x 140) with `nan_share` of its pixels made invalid, and its image."""
    from freepath import synthetic

    frame = synthetic.render(synthetic.default_world(), synthetic.Rig(shape=(96, 140)))
    disparity = frame.disparity.astype(np.float32)
    rng = np.random.default_rng(seed)
    disparity[rng.random(disparity.shape) < nan_share] = np.nan
    disparity[rng.random(disparity.shape) < 0.01] = -1.0  # negative: invalid too
    return disparity, frame.left


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**16), nan_share=st.sampled_from([0.0, 0.1, 0.5]))
def test_every_builtin_that_declares_needs_gives_the_same_result_with_the_shared_products(seed, nan_share):
    import warnings

    disparity, image = _scene_map(seed, nan_share)
    declaring = [m for m in freepath.method_names() if registry.get_method(m).needs is not None]
    assert {"fuzzy", "fused"} <= set(declaring)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        for name in declaring:
            method = registry.get_method(name)
            params = method.params_type()
            shared = compute_shared(disparity, method.needs_for(params))
            alone = freepath.detect(name, disparity, params=params, image=image)
            with_shared = freepath.detect(name, disparity, params=params, image=image, shared=shared)
            np.testing.assert_array_equal(alone.certainty, with_shared.certainty, err_msg=name)
            np.testing.assert_array_equal(alone.free, with_shared.free, err_msg=name)

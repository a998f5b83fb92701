"""freepath.rig (a rig's settings for every registered detector) and freepath.tracking (what frames carry)."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

import freepath
from freepath.errors import InvalidParameterError
from freepath.rig import Rig, RigParams, calibration_rig_params, rig_params
from freepath.temporal import TemporalParams
from freepath.tracking import Tracker
from freepath.units import PaperUnits

from tests.freepath.scenes import ground_with_boxes

RIG = dict(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)


def test_the_rig_derives_its_paper_units_and_checks_its_geometry():
    rig = Rig(**RIG)
    assert rig.units == PaperUnits(max_disparity_px=64.0, ground_px_per_row=0.12 / 1.5) and rig.pitch_rad == 0.0
    assert rig.units.from_ground and rig.ground_px_per_row == pytest.approx(0.08)
    for name in ("focal_px", "baseline_m", "height_m"):
        with pytest.raises(InvalidParameterError, match=name):
            Rig(**{**RIG, name: 0.0})
    with pytest.raises(InvalidParameterError, match="max_disparity_px"):
        Rig(**{**RIG, "num_disparities": 0})
    with pytest.raises(InvalidParameterError, match="pitch_rad"):
        Rig(**RIG, pitch_rad=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.focal_px = 1.0


def test_the_rig_s_ground_is_the_synthetic_ground_and_its_units_ignore_range_and_focal_length():
    from freepath import synthetic

    world_rig = synthetic.Rig(shape=(300, 500), focal_px=400.0, pitch_rad=0.2)
    rows = np.array([250.0, 251.0])
    measured = float(np.diff(world_rig.ground_disparity_px(rows, np.array([250.0, 250.0])))[0])
    rig = Rig(focal_px=400.0, baseline_m=world_rig.baseline_m, height_m=world_rig.height_m, num_disparities=64,
              pitch_rad=0.2)
    assert rig.ground_px_per_row == pytest.approx(measured, rel=1e-9)
    assert rig.units.gradient_to_paper(measured, 300) == pytest.approx(1.0)
    others = [Rig(**{**RIG, "num_disparities": r, "focal_px": f}).units for r in (64, 128, 256) for f in (300.0, 900.0)]
    for units in others:
        assert units.gradient_to_paper(0.05, 480) == pytest.approx(others[0].gradient_to_paper(0.05, 480))
        assert units.grey_to_px(15.0, 480) == pytest.approx(others[0].grey_to_px(15.0, 480))


def test_rig_params_hold_each_registered_detector_s_hook_settings():
    params = rig_params(**RIG)
    rig = Rig(**RIG)
    assert list(params.methods()) == list(freepath.method_names())
    for name in freepath.method_names():
        assert params.for_method(name) == freepath.get_method(name).settings_for_rig(rig)
        assert getattr(params, name) is params.for_method(name)
    assert params.denoise.units is params.units and params.fuzzy.units is params.units
    assert params.for_method("someone_elses") is None
    with pytest.raises(AttributeError, match="someone_elses"):
        params.someone_elses  # noqa: B018


def test_freepath_exports_the_rig_settings():
    assert freepath.rig_params is rig_params and freepath.calibration_rig_params is calibration_rig_params
    assert freepath.RigParams is RigParams


def test_replaced_changes_named_detectors_only_and_refuses_unknown_names():
    params = rig_params(**RIG)
    stricter = dataclasses.replace(params.ransac, threshold_px=3.0)
    changed = params.replaced({"ransac": stricter})
    assert changed.ransac is stricter and changed.fuzzy is params.fuzzy and params.ransac.threshold_px != 3.0
    with pytest.raises(ValueError, match="nosuch"):
        params.replaced({"nosuch": stricter})


def test_rig_params_compare_hash_copy_and_pickle_by_value():
    params = rig_params(**RIG)
    again = rig_params(**RIG)
    assert params == again and hash(params) == hash(again)
    assert params != rig_params(**{**RIG, "height_m": 1.2})
    for clone in (pickle.loads(pickle.dumps(params)), copy.deepcopy(params)):
        assert clone == params and clone.ransac == params.ransac


def test_calibration_rig_params_take_the_calibration_s_focal_length_and_baseline():
    from freepath import synthetic
    from tests.workbench.commands.test_detect import rig_calibration

    calib = rig_calibration(synthetic.Rig(shape=(120, 160)))
    params = calibration_rig_params(calib, height_m=1.5, num_disparities=64)
    assert params == rig_params(focal_px=calib.focal_px, baseline_m=calib.baseline_m, height_m=1.5, num_disparities=64)


# -- the tracker ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Settings:
    pass


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Planar(freepath.DetectionResult):
    plane: tuple[float, float, float]

    def ground_plane(self):
        return self.plane


def test_the_tracker_uses_a_detector_s_track_hook_and_drops_its_state_on_a_gap():
    calls = []

    def detect(disparity, *, params, image=None):
        return freepath.detect("linear", disparity)

    def track(disparity, params, image, state):
        calls.append(state)
        return detect(disparity, params=params), (state or 0) + 1

    freepath.register(freepath.Method("counting", detect, _Settings, "", "", track=track))
    try:
        disparity = ground_with_boxes((60, 80), slope_px_per_row=0.5, horizon_row=10.0, boxes=()).disparity
        tracker = Tracker()
        for index in (0, 1, 2, 4):
            tracker.start_frame(index)
            tracker.detect("counting", "counting", disparity, params=None, image=None)
        assert calls == [None, 1, 2, None] and tracker.state("counting") == 1
        tracker.detect("counting:b", "counting", disparity, params=None, image=None)
        assert calls[-1] is None  # each label its own state
        untracked = Tracker(tracking=False)
        untracked.start_frame(0)
        untracked.detect("counting", "counting", disparity, params=None, image=None)
        assert len(calls) == 5 and untracked.state("counting") is None  # stateless: the hook is not called
    finally:
        freepath.unregister("counting")


def test_the_temporal_filter_restarts_on_the_ground_plane_a_result_gives():
    shape = (40, 50)
    planes = []

    def detect(disparity, *, params, image=None):
        plane, level = planes.pop(0)
        return _Planar(method="planar", certainty=np.full(shape, level, np.float32), free=np.ones(shape, bool),
                       roi=np.ones(shape, bool), plane=plane)

    freepath.register(freepath.Method("planar", detect, _Settings, "", ""))
    try:
        disparity = np.ones(shape, np.float32)
        for second, restarted in (((0.0, 0.1, 5.0), False), ((0.0, 0.1, 15.0), True)):
            planes[:] = [((0.0, 0.1, 5.0), 0.8), (second, 0.4)]
            tracker = Tracker(temporal=TemporalParams(alpha=0.5, reset_plane_px=2.0, reset_change=1.0))
            tracker.start_frame(0)
            tracker.detect("planar", "planar", disparity, params=None, image=None)
            tracker.start_frame(1)
            out = tracker.detect("planar", "planar", disparity, params=None, image=None)
            np.testing.assert_allclose(out.certainty, 0.4 if restarted else 0.6, rtol=1e-6)
            assert tracker.resets["planar"] == (2 if restarted else 1)
    finally:
        freepath.unregister("planar")

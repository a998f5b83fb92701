"""A detector registered by a plugin goes everywhere a built-in goes: its rig settings, ``--params``,
``workbench detect`` (its products logged and shown), ``workbench compare`` and ``workbench tune``.

The plugin below is registered with :func:`freepath.register` only; nothing else in the code knows it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import freepath
from freepath import Product, ProductClass, ProductKind
from freepath.errors import InvalidParameterError
from freepath.rig import Rig, calibration_rig_params, rig_params
from freepath.stereo import StereoParams, rectification_maps, rectify
from freepath.tracking import Tracker
from freepath.units import PaperUnits
from tests.workbench.commands.test_compare import COMMON, HEIGHT_M, NUM_DISPARITIES, SHAPE, write_session
from tests.workbench.commands.test_detect import KEPT_CELLS, cell_of, read_rrd
from workbench import cli
from workbench.store.session import SessionReader
from workbench.viz import entities as ent

NAME = "plugin_band"
N_FRAMES = 4
runner = CliRunner()


# -- the plugin ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BandParams:
    """Free where the disparity lies within `band_px` of its row's median (the row's dominant surface)."""

    band_px: float = 1.0
    free_threshold: float = 0.5
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        if not (isinstance(self.band_px, float) and self.band_px > 0):
            raise InvalidParameterError("band_px", "a number > 0", self.band_px)
        if not 0.0 <= self.free_threshold <= 1.0:
            raise InvalidParameterError("free_threshold", "a number in [0, 1]", self.free_threshold)


class BandClass:
    INVALID, IN_BAND, OUT_OF_BAND = 0, 1, 2


LEGEND = (
    ProductClass(BandClass.INVALID, "invalid", (0, 0, 0, 0)),
    ProductClass(BandClass.IN_BAND, "in the band", (40, 200, 90, 150)),
    ProductClass(BandClass.OUT_OF_BAND, "off the band", (230, 60, 50, 150)),
)


@dataclass(frozen=True, kw_only=True)
class BandResult(freepath.DetectionResult):
    method: str = NAME
    row_median: np.ndarray
    deviation: np.ndarray
    frames: int = 1  # consecutive frames tracked so far (1 = a run's first)

    def products(self, params: object = None) -> tuple[Product, ...]:
        settings = params if isinstance(params, BandParams) else BandParams()
        classes = np.full(self.deviation.shape, BandClass.OUT_OF_BAND, dtype=np.uint8)
        classes[self.deviation <= settings.band_px] = BandClass.IN_BAND
        classes[np.isnan(self.deviation)] = BandClass.INVALID
        return (
            Product("band", ProductKind.SEGMENTATION, classes, label="band: classes", legend=LEGEND),
            Product("row_median", ProductKind.BAR_CHART, self.row_median, group="band per row"),
            Product("track/frames", ProductKind.SCALAR, float(self.frames), group="band per row"),
        )


def detect_band(disparity, *, params: BandParams, image=None) -> BandResult:
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) & (disparity > 0)
    values = np.where(valid, disparity, np.float32(np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows without valid disparity
        median = np.nanmedian(values, axis=1).astype(np.float32)
    deviation = np.abs(values - median[:, None])
    certainty = np.where(valid, np.clip(1.0 - deviation / (2.0 * params.band_px), 0.0, 1.0), 0.0).astype(np.float32)
    roi = np.ones(disparity.shape, dtype=bool)
    return BandResult(
        certainty=certainty, free=certainty >= np.float32(params.free_threshold), roi=roi,
        row_median=median, deviation=deviation,
    )


def track_band(disparity, params: BandParams, image, state: int | None) -> tuple[BandResult, int]:
    frames = (state or 0) + 1
    return dataclasses.replace(detect_band(disparity, params=params), frames=frames), frames


def band_for_rig(rig: Rig) -> BandParams:
    return BandParams(band_px=round(rig.focal_px * rig.baseline_m / 40.0, 6), units=rig.units)


SEARCH_SPACE = {"band_px": freepath.value_grid(0.5, 3.0, 0.5), "free_threshold": (0.3, 0.5, 0.7)}
PLUGIN = freepath.Method(
    NAME, detect_band, BandParams, "free on each row's dominant surface", "a test",
    for_rig=band_for_rig, search_space=SEARCH_SPACE, track=track_band,
)


@dataclass(frozen=True)
class PlainParams:
    free_threshold: float = 0.5


def detect_plain(disparity, *, params: PlainParams, image=None) -> freepath.DetectionResult:
    valid = np.isfinite(disparity) & (disparity > 0)
    certainty = valid.astype(np.float32)
    return freepath.DetectionResult(method="plugin_plain", certainty=certainty, free=valid, roi=np.ones_like(valid))


PLAIN = freepath.Method("plugin_plain", detect_plain, PlainParams, "free where valid", "a test")


@pytest.fixture(scope="module", autouse=True)
def registered():
    freepath.register(PLUGIN)
    freepath.register(PLAIN)
    try:
        yield
    finally:
        freepath.unregister(PLAIN.name)
        freepath.unregister(NAME)
    assert NAME not in freepath.method_names() and "plugin_plain" not in freepath.method_names()


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plugin")
    labels = write_session(folder / "walk.mcap", folder / "ann", n_frames=N_FRAMES)
    return folder, labels


def invoke(*args: object):
    return runner.invoke(cli.app, [*map(str, args)])


def frame_disparities(session: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each frame's (disparity, left image), as the commands compute them."""
    reader = SessionReader(session)
    maps = rectification_maps(reader.calibration)
    out = []
    for frame in reader.frames():
        left, right = rectify(maps, frame.left, frame.right)
        out.append((freepath.compute_disparity(left, right, params=StereoParams(num_disparities=NUM_DISPARITIES)), left))
    return out


def series(contents, entity: str) -> list[float]:
    """A Scalars entity's values in frame order."""
    cells = contents.cells[(entity, "Scalars:scalars")]
    return [cell[0] for _, cell in sorted(zip(contents.frames[entity], cells))]


def session_settings(session: Path) -> BandParams:
    reader = SessionReader(session)
    return calibration_rig_params(reader.calibration, height_m=HEIGHT_M, num_disparities=NUM_DISPARITIES).for_method(NAME)


# -- settings --------------------------------------------------------------------------------------


def test_the_plugin_s_settings_follow_the_rig_through_its_hook():
    params = rig_params(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
    rig = Rig(focal_px=525.0, baseline_m=0.12, height_m=1.5, num_disparities=64)
    assert params.for_method(NAME) == band_for_rig(rig) == params.plugin_band
    assert params.for_method(NAME).band_px == pytest.approx(1.575) != BandParams().band_px
    assert params.for_method(NAME).units is params.units  # the rig's paper units, shared
    assert params.for_method("plugin_plain") == PlainParams()  # no hook: its defaults
    assert NAME in params.methods()


# -- workbench detect ------------------------------------------------------------------------------


def test_detect_runs_the_plugin_with_its_rig_settings_and_logs_its_products(walk, tmp_path):
    folder, _ = walk
    out = tmp_path / "band.rrd"
    result = invoke("detect", folder / "walk.mcap", "-o", out, "--methods", f"{NAME},fuzzy", *COMMON)
    assert result.exit_code == 0, result.output
    contents = read_rrd(out, keep=(*KEPT_CELLS, "Scalars:scalars", "BarChart:values"))
    settings = session_settings(folder / "walk.mcap")
    disparity, left = frame_disparities(folder / "walk.mcap")[1]
    expected = detect_band(disparity, params=settings)
    certainty = np.frombuffer(bytes(cell_of(contents, ent.certainty(NAME), "DepthImage:buffer", 1)[0]), np.uint8)
    np.testing.assert_allclose(certainty.reshape(SHAPE) / 255.0, expected.certainty, atol=0.5 / 255 + 1e-6)
    band = np.frombuffer(bytes(cell_of(contents, ent.product(NAME, "band"), "SegmentationImage:buffer", 1)[0]), np.uint8)
    assert np.array_equal(band.reshape(SHAPE), expected.products(settings)[0].data)
    assert "AnnotationContext:context" in contents.static[ent.product(NAME, "band")]  # its legend, static
    assert "BarChart:values" in contents.temporal[ent.product(NAME, "row_median")]
    assert series(contents, ent.product(NAME, "track/frames")) == [1.0, 2.0, 3.0, 4.0]  # the track hook's state
    assert "SeriesLines:names" in contents.static[ent.product(NAME, "track/frames")]
    views = {ent.certainty(NAME), ent.product(NAME, "row_median"), ent.product(NAME, "track/frames")}
    assert views <= contents.origins, contents.origins  # the default layout shows them
    assert ent.fits("fuzzy", "a1") in contents.origins  # and the built-ins' as before


def test_detect_without_tracking_gives_each_frame_a_fresh_state(walk, tmp_path):
    folder, _ = walk
    out = tmp_path / "fresh.rrd"
    result = invoke("detect", folder / "walk.mcap", "-o", out, "--methods", NAME, "--no-tracking", *COMMON)
    assert result.exit_code == 0, result.output
    contents = read_rrd(out, keep=("Scalars:scalars",))
    assert series(contents, ent.product(NAME, "track/frames")) == [1.0] * N_FRAMES


def test_a_params_file_sets_the_plugin_s_fields(walk, tmp_path):
    folder, _ = walk
    params = tmp_path / "band.json"
    params.write_text(json.dumps({"version": 1, "methods": {NAME: {"band_px": 3.0}}}))
    out = tmp_path / "wide.rrd"
    result = invoke("detect", folder / "walk.mcap", "-o", out, "--methods", NAME, "--params", params, "--frames", "0:1",
                    *COMMON)
    assert result.exit_code == 0, result.output
    disparity, _ = frame_disparities(folder / "walk.mcap")[0]
    wide = dataclasses.replace(session_settings(folder / "walk.mcap"), band_px=3.0)
    expected = detect_band(disparity, params=wide).certainty
    logged = np.frombuffer(bytes(cell_of(read_rrd(out), ent.certainty(NAME), "DepthImage:buffer", 0)[0]), np.uint8)
    np.testing.assert_allclose(logged.reshape(SHAPE) / 255.0, expected, atol=0.5 / 255 + 1e-6)


@pytest.mark.parametrize(("fields", "words"), [({"width": 2.0}, ("width", "band_px", "free_threshold")),
                                               ({"band_px": -1.0}, ("band_px", "> 0"))])
def test_a_params_file_s_bad_plugin_field_is_refused_with_what_is_valid(walk, tmp_path, fields, words):
    folder, _ = walk
    params = tmp_path / "bad.json"
    params.write_text(json.dumps({"version": 1, "methods": {NAME: fields}}))
    result = invoke("detect", folder / "walk.mcap", "-o", tmp_path / "x.rrd", "--methods", NAME, "--params", params,
                    *COMMON)
    assert result.exit_code == 3, result.output
    assert "Traceback" not in result.output
    for word in (NAME, *words):
        assert word in result.output, result.output
    assert not (tmp_path / "x.rrd").exists()


# -- workbench compare -----------------------------------------------------------------------------


def test_compare_scores_the_plugin_frame_by_frame(walk, tmp_path):
    folder, labels = walk
    result = invoke("compare", folder / "walk.mcap", "--annotations", folder / "ann", "--methods", f"{NAME},linear",
                    "-o", tmp_path / "r.rrd", "--json", tmp_path / "m.json", *COMMON)
    assert result.exit_code == 0, result.output
    assert NAME in result.output
    document = json.loads((tmp_path / "m.json").read_text())
    per_frame = document["methods"][NAME]["per_frame"]
    assert [entry["frame"] for entry in per_frame] == list(range(N_FRAMES))
    settings = session_settings(folder / "walk.mcap")
    for entry, (disparity, _), truth in zip(per_frame, frame_disparities(folder / "walk.mcap"), labels):
        free = detect_band(disparity, params=settings).free
        assert (entry["tp"], entry["fp"]) == (int(np.sum(free & (truth == 1))), int(np.sum(free & (truth == 0))))
    assert math.isfinite(document["methods"][NAME]["maxf"])
    from rerun.chunk import RrdReader

    assert ent.compare_free(NAME) in {chunk.entity_path for chunk in RrdReader(tmp_path / "r.rrd").stream()}


# -- workbench tune --------------------------------------------------------------------------------


def test_tune_tunes_the_plugin_over_its_search_space_and_detect_takes_the_file(walk, tmp_path):
    folder, _ = walk
    tuned = tmp_path / "tuned.json"
    result = invoke("tune", folder / "walk.mcap", "--annotations", folder / "ann", "--methods", NAME,
                    "--objective", "pacc", "--max-rounds", 2, "--widen-steps", 0, "-o", tuned, *COMMON)  # the grid as registered
    assert result.exit_code == 0, result.output
    document = json.loads(tuned.read_text())
    assert set(document["methods"]) == {NAME} and set(document["methods"][NAME]) == set(SEARCH_SPACE)
    for name, value in document["methods"][NAME].items():
        assert value in SEARCH_SPACE[name]
    result = invoke("detect", folder / "walk.mcap", "-o", tmp_path / "t.rrd", "--methods", NAME, "--params", tuned,
                    "--frames", "0:1", *COMMON)
    assert result.exit_code == 0, result.output


def test_tune_says_a_detector_without_a_search_space_cannot_be_tuned(walk, tmp_path):
    folder, _ = walk
    result = invoke("tune", folder / "walk.mcap", "--annotations", folder / "ann", "--methods", "plugin_plain",
                    "-o", tmp_path / "p.json", *COMMON)
    assert result.exit_code == 2, result.output
    for words in ("plugin_plain", "cannot be tuned", NAME, "ransac"):
        assert words in result.output, result.output
    assert not (tmp_path / "p.json").exists()


# -- the registry, directly ------------------------------------------------------------------------


def test_the_tracker_carries_the_plugin_s_state_and_drops_it_on_a_gap(walk):
    folder, _ = walk
    (disparity, left), *_ = frame_disparities(folder / "walk.mcap")
    tracker = Tracker()
    seen = []
    for index in (0, 1, 2, 5, 6):
        tracker.start_frame(index)
        seen.append(tracker.detect(NAME, NAME, disparity, params=None, image=left).frames)
    assert seen == [1, 2, 3, 1, 2] and tracker.state(NAME) == 2


def test_a_search_space_naming_another_field_is_refused():
    with pytest.raises(InvalidParameterError, match="fields of BandParams"):
        freepath.register(dataclasses.replace(PLUGIN, name="plugin_bad", search_space={"width": (1.0, 2.0)}))
    assert "plugin_bad" not in freepath.method_names()

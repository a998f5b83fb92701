"""The default layouts (blueprints) of the recordings, and the logging they rely on: fast, no viewer.

What a reviewer must find in each layout (issue 16): every free-path mask drawn over the rectified left
image, a tab per method, the v-disparity lines without piled-up labels and with a key, every timed stage
in a panel of its own, and bar charts whose legend names the methods.
"""

from __future__ import annotations

import collections

import numpy as np
import pytest
import rerun.blueprint as rrb

from freepath import synthetic
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from tests.workbench.commands.test_detect import rig_calibration
from workbench.viz import entities as ent
from workbench.viz.rerun_log import (
    METHOD_COLORS,
    AnnotateLog,
    CompareLog,
    DetectLog,
    annotate_blueprint,
    compare_blueprint,
    detect_blueprint,
    method_color,
    recording_file,
)

SHAPE = (90, 140)  # rows, cols
METHODS = ("fuzzy", "linear", "vdisparity", "ransac", "curb")
STAGES = ("read", "rectify", "disparity", "denoise", "log")
LEGEND = (ProductClass(1, "ground", (40, 200, 90, 255)), ProductClass(2, "obstacle", (230, 60, 50, 255)))


def walk(container) -> list:
    """Every container and view under `container` (itself included), depth first."""
    out = [container]
    for child in getattr(container, "contents", ()) or ():
        if isinstance(child, (rrb.Container, rrb.View)):
            out += walk(child)
    return out


def views(blueprint: rrb.Blueprint) -> list[rrb.View]:
    return [part for part in walk(blueprint.root_container) if isinstance(part, rrb.View)]


def contents_of(view: rrb.View) -> list[str]:
    return [view.contents] if isinstance(view.contents, str) else list(view.contents)


def over_left(view: rrb.View, path: str) -> bool:
    """The view is the left camera's and draws `path` over the rectified left image."""
    return view.origin == ent.LEFT_CAMERA and {ent.LEFT_IMAGE, path} <= set(contents_of(view))


class _Lines(DetectionResult):
    """A result with a histogram, two line products in its space, and a segmentation, like vdisparity's."""

    def products(self, params=None):
        strips = np.array([[[1.0, 2.0], [5.0, 9.0]]], np.float32)
        return (
            Product("hist", ProductKind.COUNTS, np.ones((30, 20), np.float32), label="histogram", group="space"),
            Product("lines", ProductKind.LINE_STRIPS, strips, group="space", class_ids=np.array([1]),
                    legend=LEGEND, legend_at=""),
            Product("profile", ProductKind.LINE_STRIPS, strips + 1, group="space", class_ids=np.array([1]),
                    legend=LEGEND, legend_at=""),
            Product("classes", ProductKind.SEGMENTATION, np.ones(SHAPE, np.uint8), legend=LEGEND),
            Product("boxes", ProductKind.BOXES_2D, [[1.0, 2.0, 11.0, 32.0]], labels=("3.00 m",)),
        )


def lines_result() -> _Lines:
    return _Lines(method="lines", certainty=np.zeros(SHAPE, np.float32), free=np.zeros(SHAPE, bool),
                  roi=np.ones(SHAPE, bool))


# -- detect ----------------------------------------------------------------------------------------


def test_the_detect_layout_has_the_overview_first_then_a_tab_per_method_then_the_timings():
    blueprint = detect_blueprint(METHODS, stages=(*STAGES, *METHODS))
    stereo, tabs = blueprint.root_container.contents
    assert isinstance(tabs, rrb.Tabs) and tabs.active_tab == 0
    assert [tab.name for tab in tabs.contents] == ["all methods", *METHODS, "timing"]
    overview = tabs.contents[0]
    assert [v.name for v in overview.contents] == [f"{m}: free" for m in METHODS]
    assert all(over_left(v, ent.free(m)) for v, m in zip(overview.contents, METHODS))
    assert {ent.LEFT_CAMERA, ent.RIGHT_CAMERA, ent.DISPARITY, ent.DENOISE_KEPT} <= {v.origin for v in walk(stereo)
                                                                                    if isinstance(v, rrb.View)}


@pytest.mark.parametrize("method", METHODS)
def test_each_method_s_tab_draws_its_mask_over_the_left_image_beside_its_certainty(method):
    tabs = detect_blueprint(METHODS).root_container.contents[1]
    tab = next(t for t in tabs.contents if t.name == method)
    inside = [v for v in walk(tab) if isinstance(v, rrb.View)]
    assert any(over_left(v, ent.free(method)) for v in inside)
    assert ent.certainty(method) in {v.origin for v in inside}
    # no mask of any method is drawn over the disparity any more
    assert not any(ent.DISPARITY in contents_of(v) for v in views(detect_blueprint(METHODS)) if v.origin == "/")


def test_a_method_s_overlays_and_segmentations_lie_over_the_left_image_in_its_tab():
    result = lines_result()
    blueprint = detect_blueprint(["lines"], {"lines": result.products()})
    tab = blueprint.root_container.contents[1].contents[1]
    inside = [v for v in walk(tab) if isinstance(v, rrb.View)]
    mask = next(v for v in inside if over_left(v, ent.free("lines")))
    assert ent.product_overlay("lines", "boxes") in contents_of(mask)  # the boxes over the mask
    assert any(over_left(v, ent.product("lines", "classes")) for v in inside)


def test_lines_in_their_own_space_are_drawn_without_labels_the_first_on_top_with_the_key():
    products = lines_result().products()
    blueprint = detect_blueprint(["lines"], {"lines": products})
    space = next(v for v in views(blueprint) if v.origin == ent.method_root("lines"))
    assert space.name == "space"
    assert set(contents_of(space)) == {ent.product("lines", n) for n in ("hist", "lines", "profile")} | {
        f"{ent.line_key('lines')}/**"}
    lines, profile = (space.visualizer_overrides[ent.product("lines", n)][0] for n in ("lines", "profile"))
    for override in (lines, profile):
        assert override.show_labels.as_arrow_array().to_pylist() == [False]
    radius = lambda o: o.radii.as_arrow_array().to_pylist()[0]  # noqa: E731 - negative: UI points
    order = lambda o: o.draw_order.as_arrow_array().to_pylist()[0]  # noqa: E731
    assert abs(radius(profile)) > abs(radius(lines)) and order(profile) < order(lines)  # a band beneath


def test_the_timing_tab_has_every_stage_in_one_plot_and_each_in_a_panel():
    stages = (*STAGES, *METHODS)
    timing = detect_blueprint(METHODS, stages=stages).root_container.contents[1].contents[-1]
    inside = [v for v in walk(timing) if isinstance(v, rrb.View)]
    assert [v.origin for v in inside] == [ent.TIMING, *(ent.timing(s) for s in stages)]
    assert [v.name for v in inside[1:]] == [f"{s} (ms)" for s in stages]


def read(path):
    """{(entity, component): [cells]} of the static data of a recording, and its blueprint count."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    cells = collections.defaultdict(list)
    for chunk in reader.stream():
        if chunk.is_static:
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                cells[(chunk.entity_path, name)] += batch.column(name).to_pylist()
    return cells, len(reader.blueprints())


def test_the_masks_are_logged_in_the_left_image_s_frame_and_the_key_names_each_class(tmp_path):
    out = tmp_path / "lines.rrd"
    result = lines_result()
    with recording_file(out) as rec:
        log = DetectLog(rec, methods=["lines"], calibration=rig_calibration(synthetic.Rig(shape=SHAPE)),
                        num_disparities=64)
        for index in range(2):
            log.set_frame(index, capture_time_ns=1 + index)
            log.log_detection(result)
    cells, blueprints = read(out)
    assert blueprints == 1
    for path in (ent.free("lines"), ent.product("lines", "classes")):
        assert cells[(path, "CoordinateFrame:frame")] == [[ent.LEFT_IMAGE_FRAME]]
    assert (ent.product("lines", "hist"), "CoordinateFrame:frame") not in cells  # its own space
    key = ent.line_key("lines")
    assert cells[(f"{key}/names", "Points2D:labels")] == [["ground", "obstacle"]]
    dots = np.array(cells[(key, "Points2D:positions")][0], np.float32)
    assert dots.shape == (2, 2) and np.all((dots >= 0) & (dots < [20, 30]))  # inside the 30 x 20 histogram


# -- compare ---------------------------------------------------------------------------------------


def test_the_compare_means_name_each_method_by_a_bar_entity_of_its_own():
    methods, metrics = ("fuzzy", "fuzzy:denoise", "linear"), ("iou", "f1")
    blueprint = compare_blueprint(methods, metrics)
    bars = [v for v in views(blueprint) if isinstance(v, rrb.BarChartView)]
    assert [v.origin for v in bars] == [ent.compare_summary(k) for k in metrics]
    for view, key in zip(bars, metrics):
        assert contents_of(view) == [ent.compare_summary_bar(key, m) for m in methods]
    assert ent.compare_summary_bar("iou", "fuzzy:denoise") == "/compare/summary/iou/fuzzy-denoise"
    tabs = blueprint.root_container.contents[1]
    assert [t.name for t in tabs.contents] == ["errors, every method", "free, every method", *methods]
    errors = tabs.contents[0].contents
    assert [v.name for v in errors] == list(methods)  # short titles: the tab names what they show
    assert all(contents_of(v) == [ent.COMPARE_LEFT_IMAGE, ent.compare_errors(m)] for v, m in zip(errors, methods))


def test_compare_logs_one_coloured_bar_per_method_beside_the_chart_of_all(tmp_path):
    methods, metrics = ("a", "b", "c"), ("iou",)
    out = tmp_path / "c.rrd"
    with recording_file(out) as rec:
        log = CompareLog(rec, methods=methods, metrics=metrics)
        log.log_summary({"a": {"iou": 0.5}, "b": {"iou": float("nan")}, "c": {"iou": 0.25}}, report_markdown="x")
    cells, _ = read(out)
    tensor = lambda path, field: cells[(path, f"BarChart:{field}")][0][0]["buffer"]  # noqa: E731
    assert np.allclose(tensor(ent.compare_summary("iou"), "values"), [0.5, 0.0, 0.25])
    for position, (method, value) in enumerate(zip(methods, (0.5, 0.0, 0.25))):
        path = ent.compare_summary_bar("iou", method)
        assert np.allclose(tensor(path, "values"), [value])
        assert np.allclose(tensor(path, "abscissa"), [position])
        red, green, blue = method_color(position)
        assert cells[(path, "BarChart:color")] == [[(red << 24) | (green << 16) | (blue << 8) | 255]]
    assert len(set(METHOD_COLORS)) == len(METHOD_COLORS) and method_color(len(METHOD_COLORS)) == method_color(0)


# -- annotate --------------------------------------------------------------------------------------


def test_the_annotate_layouts_name_their_masks_for_what_they_hold():
    review = [v.name for v in views(annotate_blueprint())]
    work = [v.name for v in views(annotate_blueprint(work=True))]
    assert review == ["image", "seeds", "proposal (no strokes)", "strokes and mask", "frame"]
    assert work == ["image", "mask before the work", "mask after the work, and strokes", "frame"]
    for name in ("mask before the work", "mask after the work, and strokes"):
        view = next(v for v in views(annotate_blueprint(work=True)) if v.name == name)
        assert view.origin == ent.ANNOTATE_IMAGE and ent.ANNOTATE_IMAGE in contents_of(view)


def test_an_annotate_recording_gets_its_layout_with_its_first_frame_once(tmp_path):
    out = tmp_path / "w.rrd"
    mask = np.zeros(SHAPE, np.uint8)
    with recording_file(out) as rec:
        log = AnnotateLog(rec)
        for index in range(2):
            log.log_work(index, capture_time_ns=10 + index, left=np.zeros((*SHAPE, 3), np.uint8), before=mask,
                         touches=[(1_000 + index, "accept", mask, [])], status="reviewed", seconds=1.0)
    _, blueprints = read(out)
    assert blueprints == 1

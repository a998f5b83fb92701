"""The labelling page in a real headless Chromium against a real ``workbench annotate`` server.

Each test starts the server on a fresh annotation root over one synthetic
session, drives the page with mouse and keyboard as a person would, and
checks what the page shows and what the store holds. Every wait is on a
condition (Playwright's ``wait_for_function``, bounded by its default
timeout), never on elapsed time.
"""

from __future__ import annotations

import io
import json
import shutil
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (a test dependency)")
CHROMIUM = shutil.which("chromium")
if CHROMIUM is None:
    pytest.skip("no `chromium` on PATH: the page's tests run Debian's chromium, never a downloaded browser",
                allow_module_level=True)

from freepath import synthetic  # noqa: E402
from freepath.metrics import FREE, IGNORE, NOT_FREE  # noqa: E402
from tests.workbench.annotating.serving import start_page  # noqa: E402
from tests.workbench.commands.test_annotate import interior_point  # noqa: E402
from tests.workbench.commands.test_detect import write_walk  # noqa: E402
from workbench.store.annotations import AnnotationStore, FrameStatus  # noqa: E402

SHAPE = (240, 400)  # rows, cols: lopsided, so that a swapped x and y shows
N_FRAMES = 5
START_NS = 1_700_000_000_000_000_000
RIG = synthetic.Rig(shape=SHAPE, focal_px=525.0 * SHAPE[1] / 640)
COMMON = ("--num-disparities", 32, "--camera-height-m", RIG.height_m)
RADIUS_PX = 5
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


# -- the session, the server and the browser -----------------------------------------------------


def write_session(path: Path, n_frames: int = N_FRAMES) -> Path:
    return write_walk(path, n_frames=n_frames, rig=RIG)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("session") / "walk.mcap")


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def root(tmp_path) -> Path:
    return tmp_path / "ann"


@pytest.fixture
def server(session, root):
    """The page's URL (with its token) on a fresh store."""
    with start_page(session, root, "--report", root.parent / "work.rrd", *COMMON) as (process, url):
        yield url


@pytest.fixture
def context(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    yield context
    context.close()


def store(root: Path) -> AnnotationStore:
    return AnnotationStore(root, "walk")


def watch_errors(page):
    """`page` with `page.errors`, the uncaught errors of its script (`settle` fails on any)."""
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.errors = errors
    return page


def open_page(context, url: str):
    """A page on `url`, once its first frame's mask is drawn."""
    page = watch_errors(context.new_page())
    page.goto(url)
    page.evaluate("() => window.workbench.ready.then(() => true)")
    return page


def state(page) -> dict:
    return page.evaluate("() => window.workbench.state()")


def settle(page) -> dict:
    """Wait until no request of the page is in flight; its state then."""
    page.wait_for_function("() => window.workbench.state().pending === 0")
    assert not page.errors, page.errors
    return state(page)


def wait_for(page, condition: str, arg=None) -> None:
    """Wait until `condition` (JS over `s`, the page's state, and `arg`) holds."""
    page.wait_for_function(f"(arg) => {{ const s = window.workbench.state(); return {condition}; }}", arg=arg)


def token_of(url: str) -> str:
    return urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)["token"][0]


def get(url: str, path: str, *, token: str | None) -> tuple[int, bytes]:
    """GET `path` on the page's server with a cookie-less client: (status, body)."""
    parts = urllib.parse.urlsplit(url)
    target = f"{parts.scheme}://{parts.netloc}{path}"
    if token is not None:
        target += ("&" if "?" in path else "?") + urllib.parse.urlencode({"token": token})
    try:
        with urllib.request.urlopen(target, timeout=60) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def shown_labels(page, url: str) -> np.ndarray:
    """The mask the page was given for its frame, as labels: transparent = not free, green = free, else ignore."""
    status, data = get(url, state(page)["maskUrl"], token=token_of(url))
    assert status == 200
    rgba = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA")).astype(int)
    assert rgba.shape[:2] == SHAPE
    labels = np.full(SHAPE, IGNORE, np.uint8)
    labels[rgba[..., 3] == 0] = NOT_FREE
    green = (rgba[..., 3] > 0) & (rgba[..., 1] > rgba[..., 0] + 40) & (rgba[..., 1] > rgba[..., 2] + 40)
    labels[green] = FREE
    return labels


def drag(page, points_xy, *, button: str = "left") -> None:
    """A brush stroke through image pixels `points_xy` (x = column, y = row), as the mouse draws it."""
    to_client = "([x, y]) => window.workbench.toClient(x, y)"
    first = page.evaluate(to_client, list(points_xy[0]))
    page.mouse.move(*first)
    page.mouse.down(button=button)
    for point in points_xy[1:]:
        page.mouse.move(*page.evaluate(to_client, list(point)), steps=6)
    page.mouse.up(button=button)


def segment(centre, half_length: int = 4) -> list[list[int]]:
    """A short horizontal drag through `centre`."""
    x, y = centre
    return [[x - half_length, y], [x, y], [x + half_length, y]]


def stroke_pixels_hold(mask: np.ndarray, points_xy, label: int) -> None:
    """The stroke's own points carry `label` in `mask`."""
    for x, y in points_xy:
        assert mask[int(round(y)), int(round(x))] == label, (x, y, mask[int(round(y)), int(round(x))])


def press(page, key: str) -> None:
    page.keyboard.press(key)


# -- the tests ------------------------------------------------------------------------------------


def test_the_page_shows_every_frame_the_image_and_the_status_line(server, context):
    page = open_page(context, server)
    items = page.locator("#frame-list li")
    assert items.count() == N_FRAMES
    assert [items.nth(k).get_attribute("data-index") for k in range(N_FRAMES)] == [str(i) for i in range(N_FRAMES)]
    assert {items.nth(k).get_attribute("data-status") for k in range(N_FRAMES)} == {"none"}  # a fresh store
    s = settle(page)
    assert s["index"] == 0 and s["status"] == "none" and s["version"] is None and s["maskVersion"] >= 1
    line = page.locator("#status-line").inner_text()
    assert "Frame 0" in line and "2023-11-14 22:13:20" in line and "none" in line and "decided by" in line
    assert page.locator("#canvas").is_visible()
    # the image is drawn: the canvas's middle is neither blank nor one flat colour
    spread = page.evaluate("""() => {
        const c = document.getElementById('canvas');
        const d = c.getContext('2d').getImageData(c.width / 4, c.height / 4, c.width / 2, c.height / 2).data;
        let lo = 255, hi = 0;
        for (let k = 0; k < d.length; k += 4) { lo = Math.min(lo, d[k + 1]); hi = Math.max(hi, d[k + 1]); }
        return hi - lo; }""")
    assert spread > 40
    assert page.locator("#session-name").inner_text() == "walk.mcap"


def test_a_brush_stroke_over_a_not_free_region_makes_it_free(server, context, root):
    page = open_page(context, server)
    before = shown_labels(page, server)
    target = interior_point(before, NOT_FREE, margin_px=RADIUS_PX + 6)
    page.evaluate(f"() => {{ const r = document.getElementById('radius'); r.value = {RADIUS_PX}; "
                  "r.dispatchEvent(new Event('input')); }")
    shown = settle(page)["maskVersion"]
    points = segment(target)
    drag(page, points)
    wait_for(page, "s.maskVersion > arg && s.pending === 0 && s.status === 'edited'", shown)
    after = shown_labels(page, server)
    stroke_pixels_hold(before, points, NOT_FREE)
    stroke_pixels_hold(after, points, FREE)
    assert np.count_nonzero(after != before) > len(points)
    record = store(root).get(0)
    assert record.status is FrameStatus.EDITED and record.version == state(page)["version"]
    assert len(record.strokes) == 1
    stroke = record.strokes[0]
    assert stroke["label"] == "free" and stroke["radius_px"] == RADIUS_PX
    drawn = np.array(stroke["points_xy"])
    assert 2 <= len(drawn) <= 300
    assert np.abs(drawn[0] - points[0]).max() <= 1.0 and np.abs(drawn[-1] - points[-1]).max() <= 1.0
    assert np.abs(drawn[:, 1] - target[1]).max() <= 1.0  # a horizontal drag: x is the column, y the row
    stroke_pixels_hold(store(root).read_mask(0), points, FREE)
    assert page.locator("#frame-list li[data-index='0']").get_attribute("data-status") == "edited"
    assert "edited" in page.locator("#status-line").inner_text()


def test_a_right_button_stroke_marks_not_free(server, context, root):
    page = open_page(context, server)
    before = shown_labels(page, server)
    target = interior_point(before, FREE, margin_px=RADIUS_PX + 8)
    shown = settle(page)["maskVersion"]
    points = segment(target)
    drag(page, points, button="right")
    wait_for(page, "s.maskVersion > arg && s.pending === 0 && s.status === 'edited'", shown)
    record = store(root).get(0)
    assert [s["label"] for s in record.strokes] == ["not_free"]
    stroke_pixels_hold(shown_labels(page, server), points, NOT_FREE)
    stroke_pixels_hold(store(root).read_mask(0), points, NOT_FREE)


def test_the_key_f_swaps_the_labels_of_the_buttons(server, context, root):
    page = open_page(context, server)
    target = interior_point(shown_labels(page, server), FREE, margin_px=RADIUS_PX + 8)
    press(page, "f")
    assert page.locator("#label-not-free").get_attribute("aria-checked") == "true"
    drag(page, segment(target))  # the left button now marks not free
    wait_for(page, "s.pending === 0 && s.status === 'edited'")
    assert [s["label"] for s in store(root).get(0).strokes] == ["not_free"]


def test_accept_is_stored_and_shown_after_a_reload(server, context, root):
    page = open_page(context, server)
    page.click("#accept")
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    record = store(root).get(0)
    assert record.status is FrameStatus.REVIEWED and [h.status for h in record.history][-1] is FrameStatus.REVIEWED
    page.reload()
    page.evaluate("() => window.workbench.ready.then(() => true)")
    s = settle(page)
    assert s["index"] == 0 and s["status"] == "reviewed" and s["version"] == record.version
    assert page.locator("#frame-list li[data-index='0']").get_attribute("data-status") == "reviewed"
    assert page.locator("#st-status").inner_text() == "reviewed"
    assert page.locator("#filters [data-status='reviewed'] .count").inner_text() == "1"


def test_keys_move_between_frames_accept_and_open_the_help(server, context, root):
    page = open_page(context, server)
    for key, index in (("n", 1), ("ArrowRight", 2), ("p", 1), ("ArrowLeft", 0), ("ArrowRight", 1)):
        press(page, key)
        wait_for(page, "s.index === arg && s.pending === 0", index)
    assert page.locator("#frame-list li.current").get_attribute("data-index") == "1"
    press(page, "a")  # frame 1 reviewed
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    press(page, "p")
    wait_for(page, "s.index === 0")
    press(page, "u")  # the next unreviewed skips frame 1
    wait_for(page, "s.index === 2 && s.pending === 0")
    press(page, "Shift+A")  # accept frame 2, then on to the next unreviewed
    wait_for(page, "s.index === 3 && s.pending === 0")
    assert {r.index: r.status for r in store(root).frames()} == {1: FrameStatus.REVIEWED, 2: FrameStatus.REVIEWED}
    assert page.locator("#frame-list li[data-index='2']").get_attribute("data-status") == "reviewed"
    press(page, "Enter")  # Enter accepts too
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    assert store(root).get(3).status is FrameStatus.REVIEWED

    help_box = page.locator("#help")
    assert help_box.is_hidden()
    press(page, "?")
    help_box.wait_for(state="visible")
    assert "next unreviewed" in help_box.inner_text()
    press(page, "n")  # keys do not act behind the open help
    press(page, "Escape")
    help_box.wait_for(state="hidden")
    assert state(page)["index"] == 3
    press(page, "h")
    help_box.wait_for(state="visible")
    press(page, "Escape")
    help_box.wait_for(state="hidden")


def test_the_filters_hide_frames_and_next_skips_them(server, context, root):
    page = open_page(context, server)
    press(page, "n")
    wait_for(page, "s.index === 1 && s.pending === 0")
    press(page, "a")
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    page.click("#filters [data-status='reviewed'] input")
    assert page.locator("#frame-list li[data-index='1']").is_hidden()
    assert page.locator("#frame-list li[data-index='2']").is_visible()
    press(page, "p")
    wait_for(page, "s.index === 0 && s.pending === 0")
    press(page, "n")  # frame 1 is filtered out
    wait_for(page, "s.index === 2 && s.pending === 0")


def test_undo_redo_and_clear_post_the_frames_stroke_list(server, context, root):
    page = watch_errors(context.new_page())
    # Count the page's stroke requests in flight at once: never more than one per frame.
    page.add_init_script("""(() => {
        const original = window.fetch;
        window.strokeRequests = { now: 0, most: 0, sent: 0 };
        window.fetch = async (...args) => {
            const url = String(args[0]);
            const counted = url.includes('/strokes');
            if (counted) { const r = window.strokeRequests; r.now += 1; r.sent += 1; r.most = Math.max(r.most, r.now); }
            try { return await original(...args); } finally { if (counted) window.strokeRequests.now -= 1; }
        };
    })()""")
    page.goto(server)
    page.evaluate("() => window.workbench.ready.then(() => true)")
    labels = shown_labels(page, server)
    first = interior_point(labels, NOT_FREE, margin_px=RADIUS_PX + 6)
    second = interior_point(labels, FREE, margin_px=RADIUS_PX + 6)
    # two strokes drawn at once: the second waits for the first's answer
    drag(page, segment(first))
    drag(page, segment(second), button="right")
    wait_for(page, "s.pending === 0 && s.queued === 0 && s.strokes === 2")

    def stored() -> list[str]:
        record = store(root).get(0)
        return [s["label"] for s in record.strokes]

    assert page.evaluate("() => window.strokeRequests.most") == 1
    assert not page.errors, page.errors
    assert stored() == ["free", "not_free"] and store(root).get(0).status is FrameStatus.EDITED
    for key, labels_after in (("z", ["free"]), ("y", ["free", "not_free"]), ("Control+z", ["free"]),
                              ("Control+Shift+Z", ["free", "not_free"]), ("Control+z", ["free"]), ("Control+y", ["free", "not_free"])):
        version = state(page)["version"]
        press(page, key)
        wait_for(page, "s.pending === 0 && s.version > arg", version)
        assert stored() == labels_after, key
        assert state(page)["strokes"] == len(labels_after)
    version = state(page)["version"]
    press(page, "c")
    wait_for(page, "s.pending === 0 && s.version > arg", version)
    record = store(root).get(0)
    assert list(record.strokes) == [] and record.status is FrameStatus.PROPOSED
    press(page, "z")  # a clear is undone like a stroke
    wait_for(page, "s.pending === 0 && s.version > arg", record.version)
    assert stored() == ["free", "not_free"]
    assert page.evaluate("() => window.strokeRequests.most") == 1


def test_a_stale_write_from_a_second_tab_is_refused_and_kept(server, context, root):
    tab_a = open_page(context, server)
    tab_b = open_page(context, server)
    labels = shown_labels(tab_a, server)
    a_target = interior_point(labels, NOT_FREE, margin_px=RADIUS_PX + 6)
    b_target = interior_point(labels, FREE, margin_px=RADIUS_PX + 6)
    assert state(tab_a)["index"] == state(tab_b)["index"] == 0

    drag(tab_a, segment(a_target))
    wait_for(tab_a, "s.pending === 0 && s.status === 'edited'")
    a_version = state(tab_a)["version"]
    assert state(tab_b)["version"] is None  # tab B still shows the unsaved proposal

    tab_b.bring_to_front()
    drag(tab_b, segment(b_target), button="right")
    banner = tab_b.locator("#banner")
    banner.wait_for(state="visible")
    assert "Frame 0 was changed elsewhere (another tab or server); reload it" in banner.inner_text()
    wait_for(tab_b, "s.pending === 0 && s.conflict === 'stale'")
    record = store(root).get(0)
    assert record.version == a_version and [s["label"] for s in record.strokes] == ["free"]
    assert state(tab_b)["strokes"] == 1  # B's stroke is kept on the page

    tab_b.click("#banner-reload")
    tab_b.locator("#banner-apply").wait_for(state="visible")
    wait_for(tab_b, "s.pending === 0 && s.version === arg && s.conflict === null", a_version)
    tab_b.click("#banner-apply")
    wait_for(tab_b, "s.pending === 0 && s.version > arg", a_version)
    banner.wait_for(state="hidden")
    record = store(root).get(0)
    assert [s["label"] for s in record.strokes] == ["free", "not_free"]
    stroke_pixels_hold(store(root).read_mask(0), segment(b_target), NOT_FREE)
    assert not tab_a.errors and not tab_b.errors


def test_a_reviewed_frame_is_replaced_only_when_the_person_confirms(server, context, root):
    page = open_page(context, server)
    target = interior_point(shown_labels(page, server), NOT_FREE, margin_px=RADIUS_PX + 6)
    press(page, "a")
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    reviewed = store(root).get(0)

    drag(page, segment(target))
    dialog = page.locator("#confirm")
    dialog.wait_for(state="visible")
    assert page.locator("#confirm-text").inner_text() == "Frame 0 is reviewed; replace its mask by your correction?"
    page.click("#confirm-no")
    dialog.wait_for(state="hidden")
    wait_for(page, "s.pending === 0 && s.strokes === 0")
    assert store(root).get(0).version == reviewed.version and store(root).get(0).status is FrameStatus.REVIEWED

    drag(page, segment(target))
    dialog.wait_for(state="visible")
    page.click("#confirm-yes")
    wait_for(page, "s.pending === 0 && s.status === 'edited'")
    record = store(root).get(0)
    assert record.status is FrameStatus.EDITED and len(record.strokes) == 1
    stroke_pixels_hold(store(root).read_mask(0), segment(target), FREE)


def test_start_from_the_previous_frames_mask(server, context, root):
    page = open_page(context, server)
    press(page, "s")  # frame 0 has no earlier frame
    page.locator("#message").filter(has_text="no earlier frame").wait_for()
    assert store(root).get(0) is None
    press(page, "a")
    wait_for(page, "s.status === 'reviewed' && s.pending === 0")
    press(page, "n")
    wait_for(page, "s.index === 1 && s.pending === 0")
    press(page, "s")
    wait_for(page, "s.status === 'edited' && s.pending === 0")
    record = store(root).get(1)
    assert record.params["started_from_frame"] == 0
    assert "1 stroke" not in page.locator("#st-decided").inner_text()


def test_zoom_and_pan_keep_strokes_in_image_pixels(server, context, root):
    page = open_page(context, server)
    target = interior_point(shown_labels(page, server), NOT_FREE, margin_px=RADIUS_PX + 6)
    fitted = page.evaluate("() => window.workbench.view().scale")
    page.mouse.move(*page.evaluate("([x, y]) => window.workbench.toClient(x, y)", target))
    page.mouse.wheel(0, -400)  # zoom in about the cursor
    page.wait_for_function("(s) => window.workbench.view().scale > 1.5 * s", arg=fitted)
    press(page, "+")
    zoomed = page.evaluate("() => window.workbench.view().scale")
    assert zoomed > 1.5 * fitted
    # pan with the space bar held, then with the middle button
    view = page.evaluate("() => window.workbench.view()")
    page.keyboard.down(" ")
    page.mouse.down()
    page.mouse.move(400, 300, steps=4)
    page.mouse.up()
    page.keyboard.up(" ")
    panned = page.evaluate("() => window.workbench.view()")
    assert (panned["tx"], panned["ty"]) != (view["tx"], view["ty"])
    assert store(root).get(0) is None  # panning drew nothing
    centre = page.evaluate("() => { const r = document.getElementById('canvas').getBoundingClientRect(); "
                           "return [r.left + r.width / 2, r.top + r.height / 2]; }")
    start = page.evaluate("([x, y]) => window.workbench.toClient(x, y)", target)
    page.mouse.move(*start)
    page.mouse.down(button="middle")
    page.mouse.move(*centre, steps=4)
    page.mouse.up(button="middle")
    moved = page.evaluate("([x, y]) => window.workbench.toClient(x, y)", target)
    assert abs(moved[0] - centre[0]) < 2 and abs(moved[1] - centre[1]) < 2  # the target followed the mouse
    drag(page, segment(target, half_length=3))
    wait_for(page, "s.pending === 0 && s.status === 'edited'")
    drawn = np.array(store(root).get(0).strokes[0]["points_xy"])
    assert np.abs(drawn - np.array(target)).max() <= 3.5  # within the drag, whatever the zoom
    press(page, "0")
    assert page.evaluate("() => window.workbench.view().scale") == pytest.approx(fitted)


def test_view_controls_change_what_is_drawn(server, context):
    page = open_page(context, server)
    settle(page)
    shown = page.evaluate("() => window.workbench.state()")
    assert "/mask" in page.evaluate("() => window.workbench.shown().overlay")
    press(page, "o")
    wait_for(page, "s.maskVersion > arg && s.pending === 0", shown["maskVersion"])
    assert "/outline" in page.evaluate("() => window.workbench.shown().overlay")
    layers = json.loads(get(server, "/api/session", token=token_of(server))[1])["layers"]
    assert layers[0] == "disparity"
    before = state(page)["maskVersion"]
    press(page, "l")
    wait_for(page, "s.maskVersion > arg && s.pending === 0", before)
    assert page.evaluate("() => window.workbench.shown().layer").startswith("/api/frames/0/layers/disparity")
    assert page.locator("#layer").input_value() == "disparity"
    press(page, "m")
    assert page.evaluate("() => window.workbench.shown().mask") is False
    assert page.locator("#show-mask").is_checked() is False


def test_requests_without_the_token_are_refused(server, browser):
    token = token_of(server)
    for path in ("/", "/api/session", "/api/frames/0", "/static/app.js"):
        status, body = get(server, path, token=None)
        assert status == 403, path
        assert json.loads(body)["kind"] == "auth"
        assert get(server, path, token="not-" + token)[0] == 403, path
    assert get(server, "/api/session", token=token)[0] == 200
    # a browser without the token (or its cookie) gets no page either
    fresh = browser.new_context()
    try:
        parts = urllib.parse.urlsplit(server)
        page = fresh.new_page()
        response = page.goto(f"{parts.scheme}://{parts.netloc}/")
        assert response.status == 403
        assert page.evaluate("() => typeof window.workbench") == "undefined"
    finally:
        fresh.close()

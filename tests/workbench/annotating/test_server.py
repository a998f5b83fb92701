"""The labelling page's server through the ASGI test client: the token, origins, bounds, the store's rules.

The same strokes give the page and ``annotate --strokes`` the same mask;
stale writes and reviewed masks are refused; nothing a client sends becomes
a path. The page in a real browser is tested in ``test_page.py``, the server
as a real process (SIGTERM, SIGKILL) in ``test_process.py``.
"""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from starlette.testclient import TestClient

from freepath.metrics import FREE, NOT_FREE
from tests.workbench.commands.test_annotate import COMMON, METHODS, annotate, interior_point, write_session
from workbench.annotating.server import MAX_BODY_BYTES, authorities_of, create_app, is_loopback, url_host
from workbench.commands.annotate import AnnotateRequest, open_labelling
from workbench.commands._options import PipelineOptions, parse_methods
from workbench.store.annotations import AnnotationStore, FrameStatus

PORT = 8765  # not bound: the test client calls the app directly, with this as the page's address
BASE = f"http://127.0.0.1:{PORT}"
TOKEN = "s3cret-token"
N_FRAMES = 5


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("session") / "walk.mcap", n_frames=N_FRAMES)


def request_for(session: Path, root: Path) -> AnnotateRequest:
    return AnnotateRequest(session=session, annotations=root, methods=parse_methods(",".join(METHODS)),
                           pipeline=PipelineOptions(num_disparities=int(COMMON[1]), camera_height_m=float(COMMON[3])))


@pytest.fixture
def page(session, tmp_path):
    """(client with the token, the labelling session, the annotation root)."""
    root = tmp_path / "ann"
    labelling, _ = open_labelling(request_for(session, root))
    app = create_app(labelling, token=TOKEN, host="127.0.0.1", port=PORT)
    with TestClient(app, base_url=BASE, headers={"X-Workbench-Token": TOKEN}) as client:
        yield client, labelling, root
    labelling.close()


def store(root: Path) -> AnnotationStore:
    return AnnotationStore(root, "walk")


def click(mask: np.ndarray, label: int, *, radius_px: float = 3) -> dict:
    """A click of the other label well inside a region `mask` labels `label`."""
    return {"label": "free" if label == NOT_FREE else "not_free",
            "points_xy": [interior_point(mask, label, margin_px=radius_px + 1)], "radius_px": radius_px}


def shown_mask(labelling, index: int) -> np.ndarray:
    return labelling._shown_mask(index, labelling.store.get(index))[0]


# -- the token, the origin, the host -------------------------------------------------------------


@pytest.mark.parametrize("path", ["/", "/static/app.js", "/api/session", "/api/frames/0", "/api/frames/0/image",
                                  "/api/frames/0/mask", "/api/frames/0/layers/disparity"])
def test_every_request_without_the_token_is_refused(page, path):
    client, _, _ = page
    for headers in ({"X-Workbench-Token": ""}, {"X-Workbench-Token": "wrong"}):
        response = client.get(path, headers=headers)
        assert response.status_code == 403, path
        assert response.json()["kind"] == "auth"


def test_a_post_without_the_token_writes_nothing(page):
    client, labelling, root = page
    response = client.post("/api/frames/0/accept", json={"expected_version": None}, headers={"X-Workbench-Token": ""})
    assert response.status_code == 403
    assert store(root).frames() == []


def test_the_page_sets_the_cookie_that_later_requests_carry(page):
    client, _, _ = page
    bare = TestClient(client.app, base_url=BASE)
    assert bare.get("/api/session").status_code == 403
    response = bare.get(f"/?token={TOKEN}")
    assert response.status_code == 200 and "text/html" in response.headers["content-type"]
    cookie = response.headers["set-cookie"]
    assert f"workbench-token-{PORT}={TOKEN}" in cookie and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert bare.get("/api/session").status_code == 200  # the cookie alone now


def test_a_request_from_another_origin_is_refused(page):
    client, _, root = page
    for origin in ("http://evil.example", f"http://127.0.0.1:{PORT + 1}", "null"):
        response = client.post("/api/frames/0/accept", json={"expected_version": None}, headers={"Origin": origin})
        assert response.status_code == 403 and response.json()["kind"] == "origin", origin
    assert store(root).frames() == []
    ok = client.post("/api/frames/0/accept", json={"expected_version": None}, headers={"Origin": BASE})
    assert ok.status_code == 200


def test_a_host_header_of_another_name_is_refused(page):
    client, _, _ = page
    response = client.get("/api/session", headers={"Host": f"rebound.example:{PORT}"})
    assert response.status_code == 403 and "Host" in response.json()["error"]
    assert client.get("/api/session", headers={"Host": f"localhost:{PORT}"}).status_code == 200


def test_addresses():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")
    assert url_host("0.0.0.0") == "127.0.0.1" and url_host("::1") == "[::1]"
    assert authorities_of("127.0.0.1", 80) == {"127.0.0.1:80", "localhost:80", "[::1]:80"}


# -- nothing a client sends becomes a path ---------------------------------------------------------


@pytest.mark.parametrize("path", ["/static/..%2Fserver.py", "/static/index.html.bak", "/static/%2e%2e%2fcore.py",
                                  "/api/frames/0/layers/..%2F..%2Findex.sqlite3", "/api/frames/0/layers/certainty:nope",
                                  "/api/frames/99", "/api/frames/-1", "/api/frames/0/image/../../etc/passwd"])
def test_unknown_names_are_not_found_and_no_file_is_read(page, path):
    client, _, _ = page
    assert client.get(path).status_code == 404


# -- bounds and checks of what is sent --------------------------------------------------------------


def test_a_body_beyond_the_bound_is_refused(page):
    client, _, root = page
    big = json.dumps({"strokes": [], "expected_version": None, "pad": "x" * MAX_BODY_BYTES})
    response = client.post("/api/frames/0/strokes", content=big, headers={"Content-Type": "application/json"})
    assert response.status_code == 413 and response.json()["kind"] == "too_large"

    def chunks():  # no Content-Length: the bound is counted as the body arrives
        for _ in range(MAX_BODY_BYTES // 65536 + 2):
            yield b" " * 65536

    response = client.post("/api/frames/0/strokes", content=chunks())
    assert response.status_code == 413
    assert store(root).frames() == []


@pytest.mark.parametrize("body, words", [
    ({"strokes": [{"label": "maybe", "points_xy": [[5, 5]]}], "expected_version": None}, "label"),
    ({"strokes": [{"label": "free", "points_xy": [[500, 5]]}], "expected_version": None}, "outside"),
    ({"strokes": [{"label": "free", "points_xy": []}], "expected_version": None}, "points_xy"),
    ({"strokes": "free", "expected_version": None}, "strokes"),
    ({"strokes": [], "expected_version": "1"}, "expected_version"),
    ({"strokes": [], "expected_version": None, "replace": "yes"}, "replace"),
    ([1, 2], "JSON object"),
])
def test_bad_strokes_are_refused_with_the_message_and_nothing_is_written(page, body, words):
    client, _, root = page
    response = client.post("/api/frames/0/strokes", json=body)
    assert response.status_code == 400, response.text
    assert words in response.json()["error"]
    assert store(root).frames() == []


def test_not_json_and_deep_json_are_refused(page):
    client, _, _ = page
    assert client.post("/api/frames/0/strokes", content=b"\xff\xfe").status_code == 400
    assert client.post("/api/frames/0/strokes", content=b"{not json").status_code == 400
    assert client.post("/api/frames/0/strokes", content=b"[" * 5000 + b"]" * 5000).status_code == 413


def test_more_stroke_points_than_the_limit_are_refused(page, monkeypatch):
    client, _, root = page
    monkeypatch.setenv("WORKBENCH_MAX_STROKE_POINTS", "10")
    stroke = {"label": "free", "points_xy": [[5, 5]] * 11, "radius_px": 3}
    response = client.post("/api/frames/0/strokes", json={"strokes": [stroke], "expected_version": None})
    assert response.status_code == 413 and "WORKBENCH_MAX_STROKE_POINTS" in response.json()["error"]
    assert store(root).frames() == []


# -- reading ------------------------------------------------------------------------------------------


def test_the_session_lists_every_frame_with_its_status(page):
    client, _, _ = page
    data = client.get("/api/session").json()
    assert data["session"] == "walk.mcap" and data["shape"] == [96, 160]
    assert [f["index"] for f in data["frames"]] == list(range(N_FRAMES))
    assert {f["status"] for f in data["frames"]} == {"none"}
    assert data["layers"] == ["disparity", "seeds", *(f"certainty:{m}" for m in METHODS)]


def test_a_frame_shown_is_an_unsaved_proposal_and_its_images_are_of_its_size(page):
    client, _, root = page
    state = client.get("/api/frames/1").json()
    assert state["status"] == "none" and state["saved"] is False and state["version"] is None
    assert "not saved" in state["decided_by"]
    assert store(root).frames() == []  # looking writes nothing
    for url in (state["image_url"], state["mask_url"], state["outline_url"], *state["layers"].values()):
        response = client.get(url)
        assert response.status_code == 200, url
        image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert image.shape[:2] == (96, 160), url
    mask = cv2.imdecode(np.frombuffer(client.get(state["mask_url"]).content, np.uint8), cv2.IMREAD_UNCHANGED)
    free = mask[..., 3] == 255
    assert 0 < np.count_nonzero(free) < free.size
    assert np.isclose(np.count_nonzero(free) / free.size, state["free_fraction"])


def test_frames_ahead_are_computed_and_the_cache_is_bounded(session, tmp_path):
    labelling, _ = open_labelling(request_for(session, tmp_path / "ann"))
    labelling._cache_frames, labelling._ahead = 2, 2
    try:
        labelling.show(0)
        for _ in range(100):  # bounded: each turn waits for one frame's computation at most
            with labelling._lock:
                if 2 in labelling._cache:
                    break
                event = labelling._computing.get(1) or labelling._computing.get(2)
            (event or threading.Event()).wait(timeout=30 if event else 0.05)
        assert {1, 2} <= set(labelling._cache), "frames 1 and 2 were not computed ahead of frame 0"
        for index in range(N_FRAMES):
            labelling.show(index)
        assert len(labelling._cache) <= 2
    finally:
        labelling.close()


# -- writing ------------------------------------------------------------------------------------------


def test_a_stroke_writes_the_mask_annotate_strokes_gives(page, session, tmp_path):
    client, labelling, root = page
    assert client.post("/api/frames/0/accept", json={"expected_version": None}).status_code == 200
    batch_root = tmp_path / "batch"
    shutil.copytree(root, batch_root)  # the store as the page's stroke finds it
    before = shown_mask(labelling, 1)
    strokes = [click(before, NOT_FREE), click(before, FREE)]
    state = client.post("/api/frames/1/strokes", json={"strokes": strokes, "expected_version": None}).json()
    assert state["status"] == "edited" and state["version"] == 1 and len(state["strokes"]) == 2
    assert state["previous_frame"] == 0  # frame 0's accepted mask seeded it
    record = store(root).get(1)
    assert record.status is FrameStatus.EDITED and [s["label"] for s in record.strokes] == ["free", "not_free"]
    page_mask = store(root).read_mask(1)
    x, y = strokes[0]["points_xy"][0]
    assert page_mask[y, x] == FREE
    path = tmp_path / "strokes.json"
    path.write_text(json.dumps([{**s, "frame": 1} for s in strokes]))
    result = annotate(session, "--annotations", batch_root, "--strokes", path, *COMMON)
    assert result.exit_code == 0, result.output
    assert np.array_equal(store(batch_root).read_mask(1), page_mask)
    assert dict(store(batch_root).get(1).params) == dict(record.params)


def test_undo_sends_fewer_strokes_and_the_store_follows(page):
    client, labelling, root = page
    mask = shown_mask(labelling, 2)
    first, second = click(mask, NOT_FREE), click(mask, FREE)
    state = client.post("/api/frames/2/strokes", json={"strokes": [first, second], "expected_version": None}).json()
    state = client.post("/api/frames/2/strokes", json={"strokes": [first], "expected_version": state["version"]}).json()
    assert len(store(root).get(2).strokes) == 1 and state["version"] == 2
    cleared = client.post("/api/frames/2/strokes", json={"strokes": [], "expected_version": 2}).json()
    record = store(root).get(2)
    assert cleared["status"] == "proposed" and record.status is FrameStatus.PROPOSED and record.strokes == ()
    assert [h.strokes for h in record.history] == [2, 1, 0]  # every step is in the history


def test_a_write_based_on_a_stale_version_is_refused_and_nothing_is_lost(page):
    client, labelling, root = page
    mask = shown_mask(labelling, 3)
    tab_a, tab_b = click(mask, NOT_FREE), click(mask, FREE)
    assert client.post("/api/frames/3/strokes", json={"strokes": [tab_a], "expected_version": None}).status_code == 200
    response = client.post("/api/frames/3/strokes", json={"strokes": [tab_b], "expected_version": None})
    assert response.status_code == 409
    body = response.json()
    assert body["kind"] == "stale" and "changed elsewhere" in body["error"] and body["current"]["version"] == 1
    assert [s["label"] for s in store(root).get(3).strokes] == [tab_a["label"]]
    # the second tab reloads, then its stroke goes after the first's
    response = client.post("/api/frames/3/strokes", json={"strokes": [tab_a, tab_b], "expected_version": 1})
    assert response.status_code == 200 and len(store(root).get(3).strokes) == 2


def test_a_reviewed_frame_is_replaced_only_when_the_page_says_so(page):
    client, labelling, root = page
    state = client.post("/api/frames/4/accept", json={"expected_version": None}).json()
    assert state["status"] == "reviewed" and store(root).get(4).status is FrameStatus.REVIEWED
    mask = store(root).read_mask(4)
    stroke = click(mask, FREE)
    for path, body in (("strokes", {"strokes": [stroke]}), ("strokes", {"strokes": []}), ("previous", {})):
        response = client.post(f"/api/frames/4/{path}", json={**body, "expected_version": state["version"]})
        assert response.status_code == 409 and response.json()["kind"] in ("protected", "no_previous"), path
    assert np.array_equal(store(root).read_mask(4), mask) and store(root).get(4).version == state["version"]
    response = client.post("/api/frames/4/strokes",
                           json={"strokes": [stroke], "expected_version": state["version"], "replace": True})
    assert response.status_code == 200 and store(root).get(4).status is FrameStatus.EDITED


def test_an_imported_mask_is_not_rebuilt_from_strokes_unless_replaced(page):
    client, labelling, root = page
    labels = np.full((96, 160), NOT_FREE, np.uint8)
    labels[60:, 40:120] = FREE
    record = store(root).write(0, labels, status="imported", capture_time_ns=labelling.times[0])
    stroke = {"label": "free", "points_xy": [[10, 10]], "radius_px": 3}
    response = client.post("/api/frames/0/strokes", json={"strokes": [stroke], "expected_version": record.version})
    assert response.status_code == 409 and response.json()["kind"] == "protected"
    assert np.array_equal(store(root).read_mask(0), labels)
    accepted = client.post("/api/frames/0/accept", json={"expected_version": record.version}).json()
    assert accepted["status"] == "reviewed" and np.array_equal(store(root).read_mask(0), labels)
    assert "outside annotate" in accepted["decided_by"]


def test_accept_writes_the_proposal_shown(page):
    client, labelling, root = page
    shown = shown_mask(labelling, 2)
    state = client.post("/api/frames/2/accept", json={"expected_version": None}).json()
    assert state["status"] == "reviewed" and state["saved"] is True
    assert np.array_equal(store(root).read_mask(2), shown)
    again = client.post("/api/frames/2/accept", json={"expected_version": None})
    assert again.status_code == 409 and again.json()["kind"] == "stale"


def test_start_from_the_previous_frame_and_the_batch_keeps_that_choice(page, session):
    client, labelling, root = page
    response = client.post("/api/frames/1/previous", json={"expected_version": None})
    assert response.status_code == 409 and response.json()["kind"] == "no_previous"
    client.post("/api/frames/0/accept", json={"expected_version": None})
    state = client.post("/api/frames/1/previous", json={"expected_version": None}).json()
    assert state["started_from_frame"] == 0 and state["status"] == "edited"
    record = store(root).get(1)
    assert record.params["started_from_frame"] == 0 and record.params["proposal"]["previous_min_overlap"] == 0.0
    # strokes added in batch recompute it from frame 0's mask too
    from workbench.annotating.core import started_from

    path = root.parent / "s.json"
    path.write_text(json.dumps([{**click(store(root).read_mask(1), FREE), "frame": 1}]))
    result = annotate(session, "--annotations", root, "--strokes", path, *COMMON)
    assert result.exit_code == 0, result.output
    assert started_from(store(root).get(1)) == 0


def test_a_changed_frame_is_listed_with_its_status(page):
    client, _, _ = page
    client.post("/api/frames/3/accept", json={"expected_version": None})
    statuses = {f["index"]: f["status"] for f in client.get("/api/frames").json()["frames"]}
    assert statuses == {0: "none", 1: "none", 2: "none", 3: "reviewed", 4: "none"}


def test_the_work_log_holds_each_change_with_the_mask_before_and_after(page):
    client, labelling, _ = page
    before = shown_mask(labelling, 1)
    client.get("/api/frames/1")
    stroke = click(before, NOT_FREE)
    state = client.post("/api/frames/1/strokes", json={"strokes": [stroke], "expected_version": None}).json()
    client.post("/api/frames/1/accept", json={"expected_version": state["version"]})
    (work,) = labelling.work_log()
    assert work.index == 1 and work.status == "reviewed" and [t.action for t in work.touches] == ["strokes", "accept"]
    assert np.array_equal(work.before, before)
    assert np.array_equal(work.touches[-1].mask, store_mask := labelling.store.read_mask(1)) and store_mask.shape == before.shape
    assert len(work.touches[-1].strokes) == 1 and work.seconds >= 0.0


# -- invariants over any sequence of page actions ---------------------------------------------------

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_ACTIONS = st.lists(st.tuples(
    st.sampled_from(["stroke", "undo", "clear", "accept", "stale", "replace"]),
    st.integers(0, 159), st.integers(0, 95), st.sampled_from(["free", "not_free"])), min_size=1, max_size=7)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(actions=_ACTIONS)
def test_any_sequence_of_actions_keeps_the_stores_promises(page, actions):
    """Each answered change adds one version; a refused one changes nothing; a reviewed mask
    changes only when replaced on purpose; the store stays consistent."""
    client, _, root = page
    index = 1
    strokes = [dict(s) for s in (store(root).get(index).strokes if store(root).get(index) else ())]
    for action, x, y, label in actions:
        before = store(root).get(index)
        version = None if before is None else before.version
        stroke = {"label": label, "points_xy": [[x, y]], "radius_px": 3}
        body = {"stroke": {"strokes": strokes + [stroke], "expected_version": version},
                "undo": {"strokes": strokes[:-1], "expected_version": version},
                "clear": {"strokes": [], "expected_version": version},
                "accept": {"expected_version": version},
                "stale": {"strokes": strokes + [stroke], "expected_version": (version or 0) + 5},
                "replace": {"strokes": strokes + [stroke], "expected_version": version, "replace": True}}[action]
        path = "accept" if action == "accept" else "strokes"
        response = client.post(f"/api/frames/{index}/{path}", json=body)
        after = store(root).get(index)
        if response.status_code == 200:
            grew = 0 if action == "accept" and before is not None and before.status is FrameStatus.REVIEWED else 1
            assert after.version == (version or 0) + grew
            if before is not None and before.status is FrameStatus.REVIEWED and action != "accept":
                assert action == "replace"  # a reviewed mask changed only on purpose
            strokes = [dict(s) for s in after.strokes]
        else:
            assert response.status_code == 409, response.text
            assert (after is None and before is None) or (after.version, after.mask_sha256) == (
                before.version, before.mask_sha256)
            if action == "stale":
                assert response.json()["kind"] == "stale"
    assert store(root).verify() == []


# -- a full disk ------------------------------------------------------------------------------------

from tests.workbench.store.test_store import _fill, small_disk  # noqa: E402,F401  (small_disk: a fixture)


def test_a_full_disk_refuses_the_change_with_a_message_and_keeps_the_store(session, small_disk):
    labelling, _ = open_labelling(request_for(session, small_disk / "ann"))
    app = create_app(labelling, token=TOKEN, host="127.0.0.1", port=PORT)
    try:
        with TestClient(app, base_url=BASE, headers={"X-Workbench-Token": TOKEN}) as client:
            assert client.post("/api/frames/0/accept", json={"expected_version": None}).status_code == 200
            kept, kept_mask = store(small_disk / "ann").get(0), store(small_disk / "ann").read_mask(0)
            stroke = click(shown_mask(labelling, 1), NOT_FREE)
            filler = _fill(small_disk, 0)
            try:
                response = client.post("/api/frames/1/strokes", json={"strokes": [stroke], "expected_version": None})
            finally:
                filler.unlink()
            assert response.status_code == 500 and response.json()["kind"] == "server"
            message = response.json()["error"]  # the store's: the file or folder, and that nothing was written
            assert str(small_disk) in message and "nothing" in message.lower()
            assert store(small_disk / "ann").get(1) is None
            assert store(small_disk / "ann").get(0) == kept
            assert np.array_equal(store(small_disk / "ann").read_mask(0), kept_mask)
            assert store(small_disk / "ann").verify() == []
            # with room again, the page's retry goes through
            again = client.post("/api/frames/1/strokes", json={"strokes": [stroke], "expected_version": None})
            assert again.status_code == 200 and store(small_disk / "ann").get(1).status is FrameStatus.EDITED
    finally:
        labelling.close()

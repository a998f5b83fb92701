"""``workbench annotate``'s labelling page as a real process: SIGKILL loses nothing, SIGTERM writes the report,
two servers on one session refuse each other's stale writes, and bad input is refused before serving."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from urllib.parse import urlsplit, parse_qs

import httpx2 as httpx
import numpy as np
import pytest
from typer.testing import CliRunner

from freepath.metrics import FREE, NOT_FREE
from tests.workbench.annotating.serving import start_page, stop
from tests.workbench.commands.test_annotate import COMMON, interior_point, logged_image, rrd_cells, write_session
from workbench import cli
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.viz import entities as ent

N_FRAMES = 5
runner = CliRunner()


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("session") / "walk.mcap", n_frames=N_FRAMES)


class Page:
    """An HTTP client of a running page, as the page's script talks to it."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.base = f"{parts.scheme}://{parts.netloc}"
        self.client = httpx.Client(base_url=self.base, timeout=120,
                                   headers={"X-Workbench-Token": parse_qs(parts.query)["token"][0]})

    def get(self, path: str) -> dict:
        response = self.client.get(path)
        assert response.status_code == 200, response.text
        return response.json()

    def post(self, path: str, body: dict) -> httpx.Response:
        return self.client.post(path, json=body, headers={"Origin": self.base})


def store(root: Path) -> AnnotationStore:
    return AnnotationStore(root, "walk")


def click_on(page: Page, index: int, label: int) -> dict:
    """A click of the other label inside a region frame `index`'s shown mask labels `label`."""
    import cv2

    state = page.get(f"/api/frames/{index}")
    rgba = cv2.imdecode(np.frombuffer(page.client.get(state["mask_url"]).content, np.uint8), cv2.IMREAD_UNCHANGED)
    mask = np.where(rgba[..., 3] == 255, FREE, NOT_FREE).astype(np.uint8)
    return {"label": "free" if label == NOT_FREE else "not_free",
            "points_xy": [interior_point(mask, label, margin_px=4)], "radius_px": 3}


def test_a_server_killed_with_sigkill_loses_nothing_it_answered(session, tmp_path):
    root = tmp_path / "ann"
    with start_page(session, root, *COMMON) as (process, url):
        page = Page(url)
        edited = page.post("/api/frames/0/strokes", {"strokes": [click_on(page, 0, NOT_FREE)], "expected_version": None})
        assert edited.status_code == 200
        accepted = page.post("/api/frames/1/accept", {"expected_version": None})
        assert accepted.status_code == 200
        stroke = click_on(page, 2, FREE)
        state = page.post("/api/frames/2/strokes", {"strokes": [stroke], "expected_version": None}).json()
        reviewed = page.post("/api/frames/2/accept", {"expected_version": state["version"]})
        assert reviewed.status_code == 200
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
    records = {r.index: r for r in store(root).frames()}
    assert records[0].status is FrameStatus.EDITED and len(records[0].strokes) == 1
    assert records[1].status is FrameStatus.REVIEWED
    assert records[2].status is FrameStatus.REVIEWED and records[2].strokes[0]["points_xy"] == [
        [float(v) for v in stroke["points_xy"][0]]]
    assert store(root).verify() == []


def test_a_kill_in_the_middle_of_a_write_leaves_the_store_whole(session, tmp_path):
    """A stroke is sent and the server killed at once, three times: each frame is as before or as after."""
    root = tmp_path / "ann"
    for attempt in range(3):  # bounded
        with start_page(session, root, *COMMON) as (process, url):
            page = Page(url)
            state = page.get("/api/frames/3")
            stroke = click_on(page, 3, NOT_FREE if attempt % 2 == 0 else FREE)
            sent = threading.Thread(target=lambda: _quietly(page.post, "/api/frames/3/strokes",
                                                            {"strokes": [stroke], "expected_version": state["version"]}))
            sent.start()
            threading.Event().wait(0.02 * attempt)  # kill at different points of the write
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=60)
            sent.join(timeout=60)
        assert store(root).verify() == []
        record = store(root).get(3)
        assert record is None or record.version in (state["version"] or 0, (state["version"] or 0) + 1)
    names = sorted(p.name for p in (root / "walk").iterdir()) if (root / "walk").exists() else []
    assert all(not name.startswith(".tmp") for name in names), names


def _quietly(post, *args):
    try:
        post(*args)
    except httpx.HTTPError:
        pass  # the server was killed under it


def test_sigterm_stops_cleanly_and_writes_the_work_report(session, tmp_path):
    root, report = tmp_path / "ann", tmp_path / "reports" / "work.rrd"
    with start_page(session, root, "--report", report, *COMMON) as (process, url):
        page = Page(url)
        stroke = click_on(page, 1, NOT_FREE)
        state = page.post("/api/frames/1/strokes", {"strokes": [stroke], "expected_version": None}).json()
        page.post("/api/frames/1/accept", {"expected_version": state["version"]})
        out, err = stop(process)
    assert process.returncode == 0, err
    assert "Traceback" not in err
    assert "1 frame(s) changed (2 change(s))" in out and str(report) in out
    cells, times, static, blueprints = rrd_cells(report)
    assert blueprints == 1
    assert set(cells[(ent.ANNOTATE_MASK, "SegmentationImage:buffer")]) == {1}
    assert np.array_equal(logged_image(cells, ent.ANNOTATE_MASK, 1), store(root).read_mask(1))
    assert (ent.ANNOTATE_PROPOSAL, "SegmentationImage:buffer") in cells  # the mask before
    assert (ent.ANNOTATE_CLICKS, "Points2D:positions") in cells


def test_the_default_report_goes_beside_the_session(session, tmp_path):
    copy = tmp_path / "rec" / "walk.mcap"
    copy.parent.mkdir()
    copy.write_bytes(session.read_bytes())
    with start_page(copy, tmp_path / "ann", *COMMON) as (process, url):
        page = Page(url)
        assert page.post("/api/frames/0/accept", {"expected_version": None}).status_code == 200
        out, err = stop(process)
    (report,) = copy.parent.glob("walk.labelling-*.rrd")
    assert str(report) in out


def test_a_server_stopped_without_changes_writes_no_report(session, tmp_path):
    with start_page(session, tmp_path / "ann", "--report", tmp_path / "r.rrd", *COMMON) as (process, url):
        Page(url).get("/api/frames/0")
        out, _ = stop(process)
    assert process.returncode == 0 and "no frame was changed" in out and not (tmp_path / "r.rrd").exists()


def test_two_servers_on_one_session_refuse_each_others_stale_writes(session, tmp_path):
    root = tmp_path / "ann"
    with start_page(session, root, *COMMON) as (_, first_url), start_page(session, root, *COMMON) as (_, second_url):
        first, second = Page(first_url), Page(second_url)
        assert first.get("/api/frames/2")["version"] is None and second.get("/api/frames/2")["version"] is None
        stroke = click_on(first, 2, NOT_FREE)
        assert first.post("/api/frames/2/strokes", {"strokes": [stroke], "expected_version": None}).status_code == 200
        refused = second.post("/api/frames/2/accept", {"expected_version": None})
        assert refused.status_code == 409 and refused.json()["kind"] == "stale"
        assert second.get("/api/frames/2")["status"] == "edited"  # the second server sees the first's write
    assert store(root).get(2).status is FrameStatus.EDITED


def test_a_port_in_use_is_refused_with_a_message(session, tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        result = runner.invoke(cli.app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"),
                                         "--no-browser", "--port", str(port), *map(str, COMMON)])
    assert result.exit_code == 1 and "--port" in result.stderr and "Traceback" not in result.output


@pytest.mark.parametrize("content, words", [(b"garbage", "not an MCAP"), (b"", "empty")])
def test_a_garbage_session_is_refused_before_the_page_starts(tmp_path, content, words):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    result = runner.invoke(cli.app, ["annotate", str(path), "--annotations", str(tmp_path / "ann"), "--no-browser"])
    assert result.exit_code != 0 and words in result.stderr and "labelling page" not in result.output


def test_an_unreadable_index_is_refused_before_the_page_starts(session, tmp_path):
    folder = tmp_path / "ann" / "walk"
    folder.mkdir(parents=True)
    (folder / "index.sqlite3").write_bytes(b"not a database at all" * 10)
    result = runner.invoke(cli.app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"), "--no-browser",
                                     *map(str, COMMON)])
    assert result.exit_code != 0 and "index.sqlite3" in result.stderr and "labelling page" not in result.output
    assert (folder / "index.sqlite3").read_bytes() == b"not a database at all" * 10


@pytest.mark.parametrize("args, words", [
    (("--batch", "--port", "8000"), "--port"), (("--frames", "0", "--no-browser"), "--no-browser"),
    (("--force",), "--force"), (("--accept", "all", "--host", "localhost"), "--host"),
])
def test_page_and_batch_options_do_not_mix(session, tmp_path, args, words):
    result = runner.invoke(cli.app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"), *args])
    assert result.exit_code == 2 and words in result.stderr and "Traceback" not in result.output


def _serve_nothing(monkeypatch, seen: dict):
    """The command with its server stopping at once (as at an immediate Ctrl-C), binding 127.0.0.1 only."""
    from workbench.annotating import server as server_module
    from workbench.commands import annotate as command

    real_bind = server_module.bind
    monkeypatch.setattr(command, "bind", lambda host, port: (seen.setdefault("host", host), real_bind("127.0.0.1", 0))[1])
    monkeypatch.setattr(command, "serve", lambda app, sock: seen.setdefault("served", True))
    monkeypatch.setattr(command.webbrowser, "open", lambda url: seen.setdefault("opened", url))


def test_another_address_than_loopback_prints_a_warning(session, tmp_path, monkeypatch):
    seen: dict = {}
    _serve_nothing(monkeypatch, seen)
    result = runner.invoke(cli.app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"), "--no-browser",
                                     "--host", "0.0.0.0", *map(str, COMMON)])
    assert result.exit_code == 0, result.output
    assert seen == {"host": "0.0.0.0", "served": True}
    assert "warning: --host 0.0.0.0 is reachable from other machines" in result.stderr
    assert "labelling page: http://127.0.0.1:" in result.stdout and "no frame was changed" in result.stdout


def test_the_browser_opens_on_the_page_unless_told_not_to(session, tmp_path, monkeypatch):
    seen: dict = {}
    _serve_nothing(monkeypatch, seen)
    result = runner.invoke(cli.app, ["annotate", str(session), "--annotations", str(tmp_path / "ann"),
                                     *map(str, COMMON)])
    assert result.exit_code == 0, result.output
    for _ in range(100):  # the browser is opened from a thread: bounded wait for it
        if "opened" in seen:
            break
        threading.Event().wait(0.05)
    assert seen["opened"].startswith("http://127.0.0.1:") and "token=" in seen["opened"]
    assert "warning" not in result.stderr

"""The labelling page worked by a scripted annotator in headless Chromium: clicks, latency, start-up, memory.

Run:  python benchmarks/labelling_page.py [--kitti ../shared/data/kitti_road_train] [--max-clicks 10]
                                          [--frames 100] [--json out.json]

Everything goes through the page as a person uses it (Playwright driving
Debian's ``chromium``), against ``workbench annotate SESSION --no-browser``
in its own process:

* **KITTI, 28 frames** (1242 x 375, 128 disparities, camera 1.65 m). Per
  frame the annotator reads the mask the page shows, and while its IoU with
  the ground truth is below 0.90 clicks where
  :func:`freepath.proposal.simulated_click` says (the interior of the
  largest wrong region; the right button for not free, brush radius 6 px),
  at most ``--max-clicks``; then it accepts (key ``a``) and goes on (key
  ``n``). Reported: clicks per frame to IoU 0.90 (a frame that does not
  get there counts max-clicks + 1, as NoC does), seconds per frame (machine
  time: no thinking time is modelled), and the latency from the mouse's
  release to the new mask drawn, p50 and p95 (target p95 <= 1 s), with
  the ratio to one plain SGBM of the same pair measured in the same run.
* **A 100-frame session** (synthetic, 1242 x 375): time from the command's
  start to the first frame shown on the page (target <= 3 s), then the
  server's resident memory as the page steps through every frame.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath.metrics import FREE, NOT_FREE  # noqa: E402
from freepath.proposal import free_iou, simulated_click  # noqa: E402
from freepath.stereo import plain_sgbm_disparity, rectification_maps, rectify  # noqa: E402
from workbench.store.annotations import AnnotationStore  # noqa: E402
from workbench.store.session import SessionReader, session_calibration  # noqa: E402
from workbench.pipeline import grey_image  # noqa: E402

KITTI_ARGS = ("--num-disparities", "128", "--camera-height-m", "1.65")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TARGET_IOU = 0.90
WAIT_MS = 120_000  # every wait is bounded


def workbench(*args: str) -> None:
    result = subprocess.run([sys.executable, "-m", "workbench.cli", *args], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    if result.returncode != 0:
        raise SystemExit(result.stdout + result.stderr)


class Server:
    """``workbench annotate --no-browser`` in a process; its URL, and its memory read from /proc."""

    def __init__(self, session: Path, root: Path, *args: str) -> None:
        self.started = time.perf_counter()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "workbench.cli", "annotate", str(session), "--annotations", str(root),
             "--no-browser", "--report", str(root / "work.rrd"), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"})
        for _ in range(100):  # bounded: the URL is the second line at most
            line = self.process.stdout.readline()
            if not line:
                raise SystemExit("the page did not start: " + self.process.stderr.read())
            if line.startswith("labelling page: "):
                self.url = line.split(": ", 1)[1].strip()
                break
        self.listening = time.perf_counter()

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self) -> str:
        self.process.send_signal(signal.SIGTERM)
        out, err = self.process.communicate(timeout=300)
        return out + err


def open_page(browser, url: str):
    page = browser.new_page(viewport={"width": 1700, "height": 900})
    page.goto(url)
    page.wait_for_function("() => window.workbench && window.workbench.state().maskVersion >= 1", timeout=WAIT_MS)
    return page


def shown(page, index: int) -> None:
    """Wait until frame `index` and its mask are on the page, nothing in flight."""
    page.wait_for_function(
        "i => { const s = window.workbench.state(); return s.index === i && s.pending === 0 && s.queued === 0; }",
        arg=index, timeout=WAIT_MS)


def shown_mask(page, base: str, token: str) -> np.ndarray:
    import httpx2 as httpx

    url = page.evaluate("() => window.workbench.state().maskUrl")
    data = httpx.get(base + url, headers={"X-Workbench-Token": token}, timeout=120).content
    rgba = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return np.where(rgba[..., 3] == 255, FREE, NOT_FREE).astype(np.uint8)


def click(page, stroke) -> float:
    """Click where `stroke` is (right button for not free); seconds from the release to the new mask drawn."""
    row, col = (float(v) for v in stroke.points_rc[0])
    x, y = col, row
    cx, cy = page.evaluate("([x, y]) => window.workbench.toClient(x, y)", [x + 0.5, y + 0.5])
    before = page.evaluate("() => window.workbench.state().maskVersion")
    button = "left" if stroke.label == FREE else "right"
    page.mouse.move(cx, cy)
    page.mouse.down(button=button)
    began = time.perf_counter()
    page.mouse.up(button=button)
    page.wait_for_function("v => window.workbench.state().maskVersion > v && window.workbench.state().pending === 0",
                           arg=before, timeout=WAIT_MS, polling="raf")
    return time.perf_counter() - began


def kitti_run(browser, kitti: Path, folder: Path, max_clicks: int) -> dict:
    session, truth_root, root = folder / "kitti.mcap", folder / "truth", folder / "page"
    workbench("import", "kitti", str(kitti), "-o", str(session), "--annotations", str(truth_root))
    truth = AnnotationStore.for_session(truth_root, session)
    reader = SessionReader(session)
    indices = sorted(reader.frame_times())
    server = Server(session, root, *KITTI_ARGS)
    parts = urlsplit(server.url)
    base, token = f"{parts.scheme}://{parts.netloc}", parse_qs(parts.query)["token"][0]
    try:
        page = open_page(browser, server.url)
        page.evaluate("() => document.getElementById('canvas').oncontextmenu = (e) => e.preventDefault()")
        clicks, seconds, latencies, reached = [], [], [], 0
        for number, index in enumerate(indices):
            began = time.perf_counter()
            if number:
                page.keyboard.press("n")
            shown(page, index)
            target, n = truth.read_mask(index), 0
            while True:
                mask = shown_mask(page, base, token)
                if free_iou(mask, target) >= TARGET_IOU or n >= max_clicks:
                    break
                stroke = simulated_click(mask, target, radius_px=6.0)
                if stroke is None:
                    break
                latencies.append(click(page, stroke))
                n += 1
            done = free_iou(shown_mask(page, base, token), target) >= TARGET_IOU
            reached += done
            clicks.append(n if done else max_clicks + 1)
            page.keyboard.press("a")
            page.wait_for_function("() => window.workbench.state().status === 'reviewed'", timeout=WAIT_MS)
            seconds.append(time.perf_counter() - began)
        stored = AnnotationStore.for_session(root, session)
        statuses = [r.status.value for r in stored.frames()]
    finally:
        server.stop()
    sgbm = sgbm_seconds(reader)
    lat = np.array(latencies) if latencies else np.array([np.nan])
    return {
        "frames": len(indices), "reached_0.90": int(reached), "reviewed_in_store": statuses.count("reviewed"),
        "clicks_per_frame_mean": float(np.mean(clicks)), "clicks_per_frame_median": float(np.median(clicks)),
        "clicks_total": int(sum(c for c in clicks if c <= max_clicks)),
        "seconds_per_frame_mean": float(np.mean(seconds)), "seconds_per_frame_median": float(np.median(seconds)),
        "latency_s_p50": float(np.percentile(lat, 50)), "latency_s_p95": float(np.percentile(lat, 95)),
        "latency_s_max": float(np.max(lat)), "strokes_timed": len(latencies), "sgbm_s": sgbm,
        "latency_p50_over_sgbm": float(np.percentile(lat, 50)) / sgbm,
        "latency_p95_over_sgbm": float(np.percentile(lat, 95)) / sgbm,
    }


def sgbm_seconds(reader: SessionReader, rounds: int = 5) -> float:
    """Median time of one plain SGBM (128 disparities) on the first KITTI pair."""
    maps = rectification_maps(session_calibration(reader, None))
    frame = next(iter(reader.frames(indices=[0])))
    left, right = (grey_image(image) for image in rectify(maps, frame.left, frame.right))
    times = []
    for _ in range(rounds):
        began = time.perf_counter()
        plain_sgbm_disparity(left, right, num_disparities=128)
        times.append(time.perf_counter() - began)
    return statistics.median(times)


def long_session_run(browser, folder: Path, n_frames: int) -> dict:
    session, root = folder / "long.mcap", folder / "long-ann"
    workbench("record", "--source", "synthetic", "--size", "1242x375", "--count", str(n_frames), "-o", str(session))
    server = Server(session, root, "--num-disparities", "64", "--camera-height-m", "1.5")
    try:
        page = open_page(browser, server.url)
        first_shown = time.perf_counter()
        memory = [(1, server.rss_mb())]
        for index in range(1, n_frames):
            page.keyboard.press("n")
            shown(page, index)
            if (index + 1) % 10 == 0:
                memory.append((index + 1, server.rss_mb()))
    finally:
        server.stop()
    return {
        "frames": n_frames, "command_to_listening_s": server.listening - server.started,
        "command_to_first_frame_s": first_shown - server.started,
        "rss_mb_by_frames_seen": memory, "rss_mb_max": max(m for _, m in memory),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--max-clicks", type=int, default=10)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("needs Debian's chromium on the PATH (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
        results = {"long_session": long_session_run(browser, Path(tmp), args.frames)}
        print(json.dumps(results), flush=True)
        if args.kitti.is_dir():
            results["kitti"] = kitti_run(browser, args.kitti, Path(tmp), args.max_clicks)
        else:
            print(f"no KITTI folder at {args.kitti}: the click and latency part is skipped")
        browser.close()
    text = json.dumps(results, indent=2, default=float)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()

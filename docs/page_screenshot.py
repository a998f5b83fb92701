"""A screenshot of the labelling page at work, for the documentation: ``docs/images/annotate-page.png``.

Makes a session (the KITTI road frames of ``../shared/data/kitti_road_train``
when present, else a synthetic walk), serves it with ``workbench annotate
--no-browser`` on a fresh annotation root, and in headless Chromium accepts
the first frame, draws a correction stroke on the second, and photographs
the page with the brush over the image::

    python docs/page_screenshot.py [-o docs/images/annotate-page.png] [--synthetic]

Needs Playwright's Python package and Debian's ``chromium`` (no browser is
downloaded).
"""

from __future__ import annotations

import argparse
import io
import re
import selectors
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_road_train"
URL_LINE = re.compile(r"labelling page: (http://\S+)")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
START_TIMEOUT_S = 180.0


def workbench(*args: object, **kwargs) -> subprocess.Popen | subprocess.CompletedProcess:
    """`workbench ARGS` from this checkout (not an installed copy)."""
    command = [sys.executable, "-m", "workbench.cli", *map(str, args)]
    if kwargs.pop("background", False):
        return subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(command, cwd=REPO, check=True, capture_output=True, text=True, **kwargs)


def make_session(folder: Path, *, synthetic: bool) -> tuple[Path, list[str]]:
    """A session to label and the pipeline options that suit it."""
    if not synthetic and KITTI.exists():
        # KITTI's own ground truth goes to a root of its own: the page starts from unlabelled frames
        workbench("import", "kitti", KITTI, "-o", folder / "kitti.mcap", "--annotations", folder / "ground-truth")
        return folder / "kitti.mcap", ["--camera-height-m", "1.65", "--num-disparities", "128"]
    workbench("record", "-o", folder / "walk.mcap", "--source", "synthetic", "--count", "8")
    return folder / "walk.mcap", ["--num-disparities", "64"]


def page_url(process: subprocess.Popen) -> str:
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline and selector.select(timeout=max(0.0, deadline - time.monotonic())):
        line = process.stdout.readline()
        if not line:
            break
        found = URL_LINE.search(line)
        if found:
            return found.group(1)
    process.kill()
    raise SystemExit(f"the page did not start: {process.communicate(timeout=30)[1]}")


def shown_mask(page, url: str) -> np.ndarray:
    """The page's current mask as booleans: True = not free (transparent in the server's RGBA PNG)."""
    parts = urllib.parse.urlsplit(url)
    token = urllib.parse.parse_qs(parts.query)["token"][0]
    path = page.evaluate("() => window.workbench.state().maskUrl")
    with urllib.request.urlopen(f"{parts.scheme}://{parts.netloc}{path}&token={token}", timeout=120) as response:
        rgba = np.asarray(Image.open(io.BytesIO(response.read())).convert("RGBA"))
    return rgba[..., 3] == 0


def correction_stroke(not_free: np.ndarray) -> list[tuple[float, float]]:
    """A short drag inside the widest not-free region of the lower half, where the path is (x = column, y = row)."""
    rows, cols = not_free.shape
    region = np.zeros_like(not_free, np.uint8)
    region[rows // 2:] = not_free[rows // 2:]
    distance = cv2.distanceTransform(np.pad(region, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    row, col = np.unravel_index(int(np.argmax(distance)), distance.shape)
    reach = max(4.0, min(float(distance[row, col]) * 0.6, cols * 0.05))
    col, row = float(col), float(row)
    return [(col - reach, row + reach * 0.3), (col, row), (col + reach, row - reach * 0.3)]


def wait_settled(page) -> None:
    page.wait_for_function("() => { const s = window.workbench.state(); return s.pending === 0 && s.queued === 0; }",
                           timeout=180_000)


def shoot(url: str, output: Path) -> None:
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("no `chromium` on PATH")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1440, "height": 860})
        page.set_default_timeout(180_000)
        page.goto(url)
        page.evaluate("() => window.workbench.ready.then(() => true)")
        page.keyboard.press("a")  # frame 0 reviewed
        wait_settled(page)
        page.keyboard.press("n")
        page.wait_for_function("() => window.workbench.state().index === 1")
        wait_settled(page)
        page.keyboard.press("a")  # frame 1 reviewed too; frame 2 gets the stroke (edited)
        wait_settled(page)
        page.keyboard.press("n")
        page.wait_for_function("() => window.workbench.state().index === 2")
        wait_settled(page)
        shown = page.evaluate("() => window.workbench.state().maskVersion")
        points = correction_stroke(shown_mask(page, url))
        to_client = "([x, y]) => window.workbench.toClient(x, y)"
        page.mouse.move(*page.evaluate(to_client, list(points[0])))
        page.mouse.down()
        for point in points[1:]:
            page.mouse.move(*page.evaluate(to_client, list(point)), steps=10)
        page.mouse.up()
        page.wait_for_function("(n) => window.workbench.state().maskVersion > n", arg=shown)
        wait_settled(page)
        # the brush circle beside the stroke, as a person would hold it
        end = page.evaluate(to_client, [points[-1][0] + 40, points[-1][1] - 10])
        page.mouse.move(*end)
        page.wait_for_timeout(300)  # the message and cursor settle; the picture, not a test
        output.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(output))
        browser.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path, default=REPO / "docs" / "images" / "annotate-page.png")
    parser.add_argument("--synthetic", action="store_true", help="the synthetic walk even where KITTI is present")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="page-shot-") as tmp:
        folder = Path(tmp)
        session, options = make_session(folder, synthetic=args.synthetic)
        process = workbench("annotate", session, "--annotations", folder / "annotations", "--no-browser",
                            "--report", folder / "work.rrd", *options, background=True)
        try:
            shoot(page_url(process), args.output)
        finally:
            process.terminate()
            try:
                process.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
                process.communicate(timeout=30)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

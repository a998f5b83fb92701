"""A screenshot of the labelling page at work, for the documentation: ``docs/img/annotate-page.png``.

Makes a session (the KITTI road frames of ``../shared/data/kitti_road_train``
when present, else a synthetic walk), serves it with ``workbench annotate
--no-browser`` on a fresh annotation root, and in headless Chromium accepts
the first frame, draws a correction stroke on the second, and photographs
the page with the brush over the image::

    python docs/page_screenshot.py [-o docs/img/annotate-page.png] [--synthetic]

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
sys.path.insert(0, str(REPO))  # this checkout's workbench, not an installed copy

from workbench.store.annotations import AnnotationStore  # noqa: E402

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


def make_session(folder: Path, *, synthetic: bool) -> tuple[Path, list[str], object]:
    """A session to label, the pipeline options that suit it, and its ground truth by frame (or None)."""
    if not synthetic and KITTI.exists():
        # KITTI's own ground truth goes to a root of its own: the page starts from unlabelled frames
        workbench("import", "kitti", KITTI, "-o", folder / "kitti.mcap", "--annotations", folder / "ground-truth")
        truth = AnnotationStore(folder / "ground-truth", "kitti")
        return (folder / "kitti.mcap", ["--camera-height-m", "1.65", "--num-disparities", "128"],
                lambda index: truth.read_mask(index) if truth.get(index) is not None else None)
    workbench("record", "-o", folder / "walk.mcap", "--source", "synthetic", "--count", "8")
    return folder / "walk.mcap", ["--num-disparities", "64"], lambda index: None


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


def shown_labels(page, url: str) -> np.ndarray:
    """The page's current mask from the server's RGBA PNG: 0 = not free (transparent), 1 = free (green), 255 = ignore."""
    parts = urllib.parse.urlsplit(url)
    token = urllib.parse.parse_qs(parts.query)["token"][0]
    path = page.evaluate("() => window.workbench.state().maskUrl")
    with urllib.request.urlopen(f"{parts.scheme}://{parts.netloc}{path}&token={token}", timeout=120) as response:
        rgba = np.asarray(Image.open(io.BytesIO(response.read())).convert("RGBA")).astype(int)
    labels = np.full(rgba.shape[:2], 255, np.uint8)
    labels[rgba[..., 3] == 0] = 0
    labels[(rgba[..., 3] > 0) & (rgba[..., 1] > rgba[..., 0] + 40) & (rgba[..., 1] > rgba[..., 2] + 40)] = 1
    return labels


def correction_stroke(labels: np.ndarray, truth: np.ndarray | None) -> tuple[list[tuple[float, float]], str]:
    """A short drag (x = column, y = row) and its mouse button, as a person would correct the mask.

    With ground truth: inside the widest region the mask has wrong, with the
    true label there (left button free, right not free). Without: a not-free
    mark inside the free region's widest part.
    """
    if truth is not None:
        wrong = (truth != 255) & (labels != 255) & (labels != truth)
    else:
        wrong = labels == 1
    distance = cv2.distanceTransform(np.pad(wrong.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    row, col = (float(v) for v in np.unravel_index(int(np.argmax(distance)), distance.shape))
    label = int(truth[int(row), int(col)]) if truth is not None else 0
    reach = max(3.0, float(distance.max()) * 0.7)
    points = [(col - reach, row + reach * 0.2), (col, row), (col + reach, row - reach * 0.2)]
    return points, "left" if label == 1 else "right"


def wait_settled(page) -> None:
    page.wait_for_function("() => { const s = window.workbench.state(); return s.pending === 0 && s.queued === 0; }",
                           timeout=180_000)


def shoot(url: str, output: Path, truth) -> None:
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
        for _ in range(4):
            page.keyboard.press("]")  # a brush for 1242-pixel-wide frames
        points, button = correction_stroke(shown_labels(page, url), truth(2))
        to_client = "([x, y]) => window.workbench.toClient(x, y)"
        page.mouse.move(*page.evaluate(to_client, list(points[0])))
        page.mouse.down(button=button)
        for point in points[1:]:
            page.mouse.move(*page.evaluate(to_client, list(point)), steps=10)
        page.mouse.up(button=button)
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
    parser.add_argument("-o", "--output", type=Path, default=REPO / "docs" / "img" / "annotate-page.png")
    parser.add_argument("--synthetic", action="store_true", help="the synthetic walk even where KITTI is present")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="page-shot-") as tmp:
        folder = Path(tmp)
        session, options, truth = make_session(folder, synthetic=args.synthetic)
        process = workbench("annotate", session, "--annotations", folder / "annotations", "--no-browser",
                            "--report", folder / "work.rrd", *options, background=True)
        try:
            shoot(page_url(process), args.output, truth)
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

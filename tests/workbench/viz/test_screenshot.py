"""A detect recording as Rerun's web viewer draws it: its image views are not blank (issue 16).

Renders the default layout of a two-frame synthetic detect recording with the shared tool
``../shared/tools/rrd_screenshot.py`` (Rerun's own web viewer in headless Chromium, software WebGL) and
checks pixel statistics in the regions where the layout puts its image views: each holds many colours,
none the view's empty background, and the free-path masks are drawn over the camera image. Not a golden
image: the viewer's fonts and anti-aliasing may change. Skipped where Chromium, Playwright, ``rerun`` or
the tool is absent. Slow (a minute or two of CPU).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from tests.workbench.commands.test_detect import write_walk
from workbench import cli

REPO = Path(__file__).resolve().parents[3]
TOOL = REPO.parent / "shared" / "tools" / "rrd_screenshot.py"
CHROMIUM = Path("/usr/bin/chromium")
WIDTH, HEIGHT = 1280, 800
SHAPE = (128, 192)  # rows, cols of the synthetic frames
METHODS = ("fuzzy", "vdisparity")
WAITS_S = (45.0, 120.0)  # the viewer's time to load and draw; the longer one if the first was not enough

pytestmark = [
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no Chromium at {CHROMIUM} (apt-get install -y chromium)"),
    pytest.mark.skipif(importlib.util.find_spec("playwright") is None,
                       reason="no Playwright (pip install playwright)"),
    pytest.mark.skipif(not TOOL.is_file(), reason=f"the shared screenshot tool is absent ({TOOL})"),
    pytest.mark.skipif(shutil.which("rerun") is None, reason="no `rerun` on PATH"),
]


def render(rrd: Path, png: Path, *, wait_s: float) -> str:
    """The shared tool in a process group of its own, ended afterwards (the viewer it started too).

    Returns what it printed when it failed ("" when it succeeded)."""
    process = subprocess.Popen(
        [sys.executable, str(TOOL), str(rrd), str(png), "--size", f"{WIDTH}x{HEIGHT}", "--wait", str(wait_s)],
        start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        out, err = process.communicate(timeout=600)
    finally:
        try:
            os.killpg(process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    return "" if process.returncode == 0 else out + err


def box(image: np.ndarray, x: float, y: float, half_w: float, half_h: float) -> np.ndarray:
    """The pixels of a box centred on (x, y), all in fractions of the window."""
    rows, cols = image.shape[:2]
    return image[int((y - half_h) * rows):int((y + half_h) * rows), int((x - half_w) * cols):int((x + half_w) * cols)]


def colour_stats(pixels: np.ndarray) -> tuple[int, float]:
    """(distinct colours, share of the commonest one) of (..., 3) uint8 pixels."""
    flat = pixels.reshape(-1, 3).astype(np.int32)
    _, counts = np.unique((flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2], return_counts=True)
    return len(counts), counts.max() / counts.sum()


# The default layout: the stereo column takes 1 / 3.4 of the width (the left image, the disparity and the
# denoising mask stacked), the tabs the rest, the first tab a grid of the methods' masks over the left image
# (one row of two here). Boxes sit well inside each view, where its image is whatever the view's shape.
STEREO_X = 0.5 / 3.4
VIEWS = {
    "left image": (STEREO_X, 0.22, 0.05, 0.05),
    "disparity": (STEREO_X, 0.52, 0.05, 0.05),
    **{f"{m}: free": ((1 + 2.4 * (0.25 + 0.5 * i)) / 3.4, 0.5, 0.06, 0.08) for i, m in enumerate(METHODS)},
}


def drawn(image: np.ndarray) -> bool:
    return all(colour_stats(box(image, *where))[1] < 0.5 for where in VIEWS.values())


@pytest.fixture(scope="module")
def screenshot(tmp_path_factory) -> np.ndarray:
    folder = tmp_path_factory.mktemp("screenshot")
    session = write_walk(folder / "walk.mcap", n_frames=2, shape=SHAPE)
    rrd = folder / "walk.rrd"
    result = CliRunner().invoke(cli.app, ["detect", str(session), "-o", str(rrd), "--methods", ",".join(METHODS),
                                          "--num-disparities", "64"])
    assert result.exit_code == 0, result.output
    for attempt, wait_s in enumerate(WAITS_S, start=1):
        failure = render(rrd, folder / "shot.png", wait_s=wait_s)
        # a busy machine can time Chromium's screenshot out: that, and a viewer still loading, get one more go
        if failure and ("TimeoutError" not in failure or attempt == len(WAITS_S)):
            pytest.fail(f"rrd_screenshot failed: {failure}")
        if not failure:
            image = np.asarray(Image.open(folder / "shot.png").convert("RGB"))
            if drawn(image):
                break
    return image


def test_the_screenshot_has_the_window_s_size(screenshot):
    assert screenshot.shape == (HEIGHT, WIDTH, 3)


@pytest.mark.parametrize("view", sorted(VIEWS))
def test_each_image_view_holds_many_colours_not_its_background(screenshot, view):
    count, commonest = colour_stats(box(screenshot, *VIEWS[view]))
    assert count > 16, f"{view}: {count} colour(s)"
    assert commonest < 0.5, f"{view}: one colour covers {commonest:.0%} of it"


def test_the_disparity_is_drawn_in_colour_and_the_camera_image_in_grey(screenshot):
    left = box(screenshot, *VIEWS["left image"]).astype(int)
    disparity = box(screenshot, *VIEWS["disparity"]).astype(int)
    chroma = lambda p: np.mean(p.max(axis=-1) - p.min(axis=-1))  # noqa: E731 - 0 for greys
    assert chroma(left) < 12  # the walk's frames are grey
    assert chroma(disparity) > 60  # the Turbo colour map


@pytest.mark.parametrize("method", METHODS)
def test_the_free_masks_tint_the_camera_image_green_where_free(screenshot, method):
    x, y, _, _ = VIEWS[f"{method}: free"]
    cell = box(screenshot, x, y, 0.12, 0.4).astype(int)  # the whole image, mask and all
    red, green, blue = cell[..., 0], cell[..., 1], cell[..., 2]
    greenish = (green > red + 20) & (green > blue + 20)
    # the frames are grey (no green at all without a mask); measured 2.2 % (fuzzy: its band near the camera)
    # and 3.4 % (vdisparity) of the box, which also holds the view's margins
    assert greenish.mean() > 0.005, f"{method}: {greenish.mean():.1%} green"

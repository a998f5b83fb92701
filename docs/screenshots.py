"""Pictures of what each ``.rrd`` kind shows in Rerun's viewer, for the README and the docs: ``docs/img/*.png``.

Makes its inputs with the workbench itself, in a temporary folder:

1. ``workbench demo`` with the detectors below (a synthetic walk, its
   masks annotated by simulated clicks, ``annotate.rrd`` and ``compare.rrd``);
2. ``workbench detect`` of the demo's session with the same detectors;
3. the labelling page (``workbench annotate`` in page mode) driven in
   headless Chromium by :mod:`page_screenshot` (a frame accepted, one
   reviewed, one corrected with a stroke), stopped with SIGTERM, so that it
   writes its work report ``demo.labelling-<UTC>.rrd``;

then renders the default layout of each with the shared tool
``../shared/tools/rrd_screenshot.py`` (Rerun's own web viewer in headless
Chromium), and detect's ``vdisparity`` and ``timing`` tabs (the same
recording made again with that tab shown first), and saves each picture
reduced and quantised to a small PNG::

    python docs/screenshots.py [-o docs/img] [--size 1600x1000] [--wait 90] [--only detect,compare,detect-vdisparity] [--keep DIR]

The detectors: fuzzy, linear, vdisparity, ransac and curb, and ``fused``
where it is registered. Needs the shared tool, ``rerun`` on PATH,
Playwright's Python package and Debian's ``chromium`` (no browser is
downloaded). Each render takes a minute or so of a 2-core machine's CPU.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's workbench, not an installed copy
sys.path.insert(0, str(REPO / "docs"))

import page_screenshot  # noqa: E402 - the labelling page's driver, beside this script

TOOL = REPO.parent / "shared" / "tools" / "rrd_screenshot.py"
BUILT_IN = ("fuzzy", "linear", "vdisparity", "ransac", "curb")
KINDS = ("detect", "compare", "annotate", "labelling")
#: Pictures of detect's other tabs: the same recording with that tab shown first.
TABS = {"detect-vdisparity": "vdisparity", "detect-timing": "timing"}
#: Width of the saved pictures, px (the screenshot is scaled down to it), and their palette size.
SAVED_WIDTH_PX = 1280
PALETTE_COLOURS = 192
#: A render in which less than this share of the picture differs from its commonest colour is taken
#: for a viewer that had not drawn its data yet, and made again with twice the wait (twice at most).
DRAWN_MIN = 0.25
RENDER_TIMEOUT_S = 900


def detectors() -> tuple[str, ...]:
    """The five built-in detectors, and ``fused`` where it is registered."""
    import freepath

    try:
        freepath.get_method("fused")
    except freepath.UnknownMethodError:
        return BUILT_IN
    return (*BUILT_IN, "fused")


def workbench(*args: object) -> None:
    """`workbench ARGS` from this checkout, its output shown only if it fails."""
    done = subprocess.run([sys.executable, "-m", "workbench.cli", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"workbench {' '.join(map(str, args))} failed:\n{done.stdout}{done.stderr}")


def make_inputs(folder: Path, methods: tuple[str, ...], kinds: tuple[str, ...]) -> dict[str, Path]:
    """The recordings to picture, by kind."""
    demo = folder / "demo"
    listed = ",".join(methods)
    # three frames: enough for the series, few enough for the viewer to load in software on 2 cores
    workbench("demo", "-o", demo, "--methods", listed, "--count", "3", "--rounds", "1")
    out = {"compare": demo / "compare.rrd", "annotate": demo / "annotate.rrd"}
    if "detect" in kinds:
        out["detect"] = folder / "detect.rrd"
        workbench("detect", demo / "demo.mcap", "-o", out["detect"], "--methods", listed, "--num-disparities", "64")
    for kind, tab in TABS.items():
        if kind in kinds:
            out[kind] = folder / f"{kind}.rrd"
            detect_with_tab(tab, demo / "demo.mcap", "-o", out[kind], "--methods", listed, "--num-disparities", "64")
    if "labelling" in kinds:
        out["labelling"] = labelling_report(demo / "demo.mcap", folder / "page-annotations")
    return {kind: path for kind, path in out.items() if kind in kinds}


def detect_with_tab(tab: str, *args: object) -> None:
    """`workbench detect ARGS` in this process, its layout's tab named `tab` shown first instead of the overview."""
    from typer.testing import CliRunner

    from workbench.cli import app
    from workbench.viz import rerun_log

    default = rerun_log.detect_blueprint

    def shown_first(*a, **k):
        blueprint = default(*a, **k)
        tabs = blueprint.root_container.contents[1]
        tabs.active_tab = [part.name for part in tabs.contents].index(tab)
        return blueprint

    rerun_log.detect_blueprint = shown_first
    try:
        result = CliRunner().invoke(app, ["detect", *map(str, args)])
    finally:
        rerun_log.detect_blueprint = default
    if result.exit_code != 0:
        raise SystemExit(f"workbench detect failed:\n{result.output}")


def labelling_report(session: Path, root: Path) -> Path:
    """Serve `session` on the labelling page, work on three frames in Chromium, stop it: its report."""
    before = set(session.parent.glob(f"{session.stem}.labelling-*.rrd"))
    process = page_screenshot.workbench("annotate", session, "--annotations", root, "--no-browser",
                                        "--num-disparities", "64", background=True)
    try:
        page_screenshot.shoot(page_screenshot.page_url(process), root / "page.png", lambda index: None)
    finally:
        process.terminate()  # SIGTERM: the page writes its work report, then exits
        try:
            process.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate(timeout=30)
    written = sorted(set(session.parent.glob(f"{session.stem}.labelling-*.rrd")) - before)
    if not written:
        raise SystemExit("the labelling page wrote no work report")
    return written[-1]


def render(rrd: Path, png: Path, *, size: str, wait_s: float) -> bool:
    """The shared tool on `rrd`, in a process group of its own, which is ended after it (its viewer too).

    Returns False when Chromium's screenshot timed out (a busy machine), after which it is worth a retry.
    """
    process = subprocess.Popen([sys.executable, str(TOOL), str(rrd), str(png), "--size", size, "--wait", str(wait_s)],
                               start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = process.communicate(timeout=RENDER_TIMEOUT_S)
    finally:
        try:  # the tool stops the `rerun` it started, but not always the viewer that one started
            os.killpg(process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    if process.returncode != 0 and "TimeoutError" in err:
        return False
    if process.returncode != 0:
        raise SystemExit(f"rrd_screenshot failed on {rrd}: {out}{err}")
    return True


def drawn_share(png: Path) -> float:
    """Share of the picture's pixels that differ from its commonest colour (the viewer's background)."""
    pixels = np.asarray(Image.open(png).convert("RGB")).reshape(-1, 3)
    packed = (pixels[:, 0].astype(np.int32) << 16) | (pixels[:, 1].astype(np.int32) << 8) | pixels[:, 2]
    return 1.0 - np.bincount(np.unique(packed, return_inverse=True)[1]).max() / len(packed)


def save_small(png: Path, out: Path) -> None:
    """`png` scaled to :data:`SAVED_WIDTH_PX` wide and quantised to :data:`PALETTE_COLOURS` colours."""
    image = Image.open(png).convert("RGB")
    if image.width > SAVED_WIDTH_PX:
        image = image.resize((SAVED_WIDTH_PX, round(image.height * SAVED_WIDTH_PX / image.width)), Image.LANCZOS)
    image.quantize(PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        out, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path, default=REPO / "docs" / "img")
    parser.add_argument("--size", default="1600x1000", help="the viewer's window, COLSxROWS")
    parser.add_argument("--wait", type=float, default=90.0, help="seconds the viewer gets to load and draw")
    everything = (*KINDS, *TABS)
    parser.add_argument("--only", default=",".join(everything), help=f"some of {','.join(everything)}")
    parser.add_argument("--keep", type=Path, help="also copy the recordings and full-size screenshots here")
    args = parser.parse_args()
    kinds = tuple(k for k in args.only.split(",") if k)
    if unknown := set(kinds) - {*KINDS, *TABS}:
        parser.error(f"--only: {', '.join(sorted(unknown))}; choose among {', '.join((*KINDS, *TABS))}")
    if not TOOL.is_file() or shutil.which("rerun") is None or shutil.which("chromium") is None:
        raise SystemExit(f"needs {TOOL}, `rerun` on PATH and `chromium`")
    methods = detectors()
    print(f"detectors: {', '.join(methods)}")
    args.output.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rrd-shots-") as tmp:
        folder = Path(tmp)
        recordings = make_inputs(folder, methods, kinds)
        for kind in kinds:
            shot = folder / f"{kind}.png"
            for wait_s in (args.wait, 2 * args.wait, 2 * args.wait):
                # a timed-out screenshot, or a viewer still loading: again, with longer
                if render(recordings[kind], shot, size=args.size, wait_s=wait_s) and drawn_share(shot) >= DRAWN_MIN:
                    break
            else:
                raise SystemExit(f"no picture of {kind}: the viewer did not draw it in time")
            out = args.output / f"{kind}.png"
            save_small(shot, out)
            print(f"wrote {out} ({out.stat().st_size // 1024} KiB, {drawn_share(shot):.0%} of it drawn) "
                  f"from {recordings[kind].name}")
            if args.keep is not None:
                args.keep.mkdir(parents=True, exist_ok=True)
                shutil.copy2(recordings[kind], args.keep / f"{kind}.rrd")
                shutil.copy2(shot, args.keep / f"{kind}-full.png")


if __name__ == "__main__":
    main()

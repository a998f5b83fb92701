"""``workbench detect`` against camera rate: wall time per frame over one plain SGBM of the same pair (issue 17).

Run:  python benchmarks/realtime.py [--frames 40] [--rounds 3] [--size 640x480] [--markdown]

A synthetic walk of distinct 640x480 frames (sensor noise on) is written as a
session once. Each round runs ``workbench detect`` in this process on it with
the three paper detectors (fuzzy, linear, vdisparity) at 128 disparities, in
each configuration below, and times plain OpenCV SGBMs (128 disparities,
block 5, 3-way) of the session's first full-size pair just before and after
each run. The figure is the wall time of the whole command (reading the
session to closing the .rrd, logging included) divided by the number of
frames, over the median of those SGBM times; the median over rounds is
reported. Ratios measured side by side, because these machines are shared
and their absolute speed swings.

Configurations: ``--serial`` (one stage at a time, as before issue 17), the
default (stages overlapped), and ``--fast`` (the fast preset) when the
command offers it. Targets: default <= 1.5 x SGBM per frame (15 frames/s),
``--fast`` <= 0.75 x (30 frames/s).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from detect_speed import walk_session  # noqa: E402
from freepath.stereo import plain_sgbm_disparity  # noqa: E402
from workbench.store.session import SessionReader  # noqa: E402

TARGETS = {"default": 1.5, "fast": 0.75}


def _detect(session: Path, out: Path, extra: list[str]) -> float:
    from typer.testing import CliRunner

    from workbench import cli

    start = time.perf_counter()
    result = CliRunner().invoke(cli.app, ["detect", str(session), "-o", str(out), "--overwrite",
                                          "--methods", "fuzzy,linear,vdisparity", *extra])
    seconds = time.perf_counter() - start
    if result.exit_code != 0:
        raise SystemExit(f"detect {' '.join(extra)} failed ({result.exit_code}): {result.output}")
    return seconds


def _sgbm_s(left, right, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        plain_sgbm_disparity(left, right, num_disparities=128, block_size=5)
        times.append(time.perf_counter() - start)
    return times


def _configurations() -> dict[str, list[str]]:
    from typer.testing import CliRunner

    from workbench import cli

    configs = {"serial": ["--serial"], "default": []}
    if "--fast" in CliRunner().invoke(cli.app, ["detect", "--help"], terminal_width=200).output:
        configs["fast"] = ["--fast"]
    return configs


def measure(session: Path, folder: Path, *, frames: int, rounds: int) -> dict[str, dict[str, float]]:
    """Per configuration: median per-frame ms, median SGBM ms of its rounds and the median ratio."""
    first = next(iter(SessionReader(session).frames()))
    import cv2

    left, right = (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image for image in (first.left, first.right))
    configs = _configurations()
    rows = {name: {"frame_ms": [], "sgbm_ms": [], "ratio": []} for name in configs}
    _detect(session, folder / "warm.rrd", [])  # imports, lazy initialisation
    for _ in range(rounds):
        for name, extra in configs.items():
            before = _sgbm_s(left, right, 3)
            per_frame = _detect(session, folder / f"{name}.rrd", extra) / frames
            sgbm = statistics.median(before + _sgbm_s(left, right, 3))
            rows[name]["frame_ms"].append(per_frame * 1e3)
            rows[name]["sgbm_ms"].append(sgbm * 1e3)
            rows[name]["ratio"].append(per_frame / sgbm)
    return {name: {k: statistics.median(v) for k, v in row.items()} for name, row in rows.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
    cols, rows = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        session = walk_session(folder / "walk.mcap", n_frames=args.frames, shape=(rows, cols))
        report = measure(session, folder, frames=args.frames, rounds=args.rounds)
    print(f"\n{args.size}, {args.frames} frames, fuzzy+linear+vdisparity, 128 disparities, rounds {args.rounds}\n")
    print("| configuration | ms per frame | frames/s | plain SGBM ms (same rounds) | per frame / SGBM | target |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, row in report.items():
        target = f"<= {TARGETS[name]}" if name in TARGETS else ""
        print(f"| {name} | {row['frame_ms']:.1f} | {1e3 / row['frame_ms']:.1f} | {row['sgbm_ms']:.1f} | "
              f"{row['ratio']:.2f} | {target} |")


if __name__ == "__main__":
    main()

"""Detector speed as a ratio to one plain SGBM computation of the same pair.

Run:  python benchmarks/detector_speed.py [--rounds 30] [--markdown]

The machines are shared and noisy, so every figure is a ratio measured side by
side: each round times one plain OpenCV SGBM (128 disparities, block 5,
3-way) of the pair and then each stage on that pair's disparity; the ratio
reported is the median over rounds of (stage time / SGBM time in the same
round). Frames: a real 1242x375 KITTI road pair from ../shared/data, and a
640x480 frame of freepath's synthetic world.

Targets (issue 2): the three detectors together at most 10 % of SGBM, the
fuzzy detector alone at most 5 %. Issue 7: ransac (a fresh fit, and tracked:
with the previous frame's Kalman state) and curb each at most 5 %, measured
side by side in the same rounds. Issue 17: the three detectors together at
most 10 %, ransac and curb each at most 5 %, at both sizes, on the default
map and on a plain SGBM map that keeps its invalid pixels (NaN; what
``--matcher bm`` or ``fill_holes=False`` give): the cost must not depend on
how many pixels are invalid (``--map plain`` times the detectors on it).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

import freepath
from freepath import synthetic
from freepath.detectors.ransac import detect_ransac
from freepath.stereo import plain_sgbm_disparity

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti_road_train" / "training"
DETECTORS = ("fuzzy", "linear", "vdisparity")
SEED_DETECTORS = ("ransac", "curb")  # issue 7


def frames() -> list[tuple[str, np.ndarray, np.ndarray]]:
    out = []
    left, right = KITTI / "image_2" / "um_000002.jpg", KITTI / "image_3" / "um_000002.jpg"
    if left.exists() and right.exists():
        out.append(("KITTI um_000002 1242x375", cv2.imread(str(left), cv2.IMREAD_GRAYSCALE), cv2.imread(str(right), cv2.IMREAD_GRAYSCALE)))
    else:
        print(f"skipping KITTI: {left} not found", file=sys.stderr)
    frame = synthetic.render(synthetic.default_world(), synthetic.Rig(shape=(480, 640)))
    out.append(("synthetic 640x480", frame.left, frame.right))
    return out


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(left: np.ndarray, right: np.ndarray, rounds: int, *, plain: bool = False) -> dict[str, dict[str, float]]:
    """Per stage: median time (ms) and median ratio to the same round's SGBM.

    `plain`: the detectors run on one plain SGBM map with its invalid pixels (NaN) kept.
    """
    if plain:
        disparity = plain_sgbm_disparity(left, right, num_disparities=128, block_size=5)
    else:
        disparity = freepath.compute_disparity(left, right)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        state = detect_ransac(disparity).state  # the previous frame's track
    stages = {
        "compute_disparity (default pipeline)": lambda: freepath.compute_disparity(left, right),
        "denoise": lambda: freepath.denoise_mask(disparity),
        **{name: (lambda n=name: freepath.detect(n, disparity)) for name in DETECTORS + SEED_DETECTORS},
        "ransac (tracked)": lambda: detect_ransac(disparity, state=state),
    }
    times: dict[str, list[float]] = {"sgbm": [], **{k: [] for k in stages}}
    ratios: dict[str, list[float]] = {k: [] for k in stages}
    ratios["three detectors"] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        for fn in stages.values():  # warm caches and lazy initialisation
            fn()
        for _ in range(rounds):
            sgbm = _timed(lambda: plain_sgbm_disparity(left, right, num_disparities=128, block_size=5))
            times["sgbm"].append(sgbm)
            for key, fn in stages.items():
                t = _timed(fn)
                times[key].append(t)
                ratios[key].append(t / sgbm)
            ratios["three detectors"].append(sum(times[n][-1] for n in DETECTORS) / sgbm)
    report = {"sgbm": {"ms": 1e3 * statistics.median(times["sgbm"]), "ratio": 1.0}}
    for key in ratios:
        ms = sum(statistics.median(times[n]) for n in DETECTORS) if key == "three detectors" else statistics.median(times[key])
        report[key] = {"ms": 1e3 * ms, "ratio": statistics.median(ratios[key])}
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table for docs/benchmarks.md")
    parser.add_argument("--map", choices=("default", "plain", "both"), default="both",
                        help="the detectors' input: the default pipeline's map, a plain SGBM map with NaN, or both")
    args = parser.parse_args()
    print(f"cv2 {cv2.__version__}, numpy {np.__version__}, cv2 threads {cv2.getNumThreads()}, rounds {args.rounds}")
    targets = {"fuzzy": 0.05, "three detectors": 0.10, "ransac": 0.05, "ransac (tracked)": 0.05, "curb": 0.05}
    maps = ("default", "plain") if args.map == "both" else (args.map,)
    for title, left, right in frames():
        for kind in maps:
            report = measure(left, right, args.rounds, plain=kind == "plain")
            heading = f"{title}, {'plain SGBM map with NaN' if kind == 'plain' else 'default map'}"
            if args.markdown:
                print(f"\n**{heading}** (plain SGBM: {report['sgbm']['ms']:.1f} ms median)")
            else:
                print(f"\n{heading}")
            print_report(report, targets, markdown=args.markdown)


def print_report(report: dict, targets: dict[str, float], *, markdown: bool) -> None:
    """Each stage's median ms and ratio to SGBM, as a Markdown table or plain lines."""
    if markdown:
        print("\n| stage | median ms | ratio to SGBM | target |")
        print("| --- | ---: | ---: | ---: |")
        for key, row in report.items():
            target = f"<= {targets[key]:.0%}" if key in targets else ""
            print(f"| {key} | {row['ms']:.2f} | {row['ratio']:.1%} | {target} |")
    else:
        for key, row in report.items():
            target = f"  (target <= {targets[key]:.0%})" if key in targets else ""
            print(f"  {key:40s} {row['ms']:8.2f} ms  {row['ratio']:7.1%}{target}")

if __name__ == "__main__":
    main()

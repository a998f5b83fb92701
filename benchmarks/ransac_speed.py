"""RANSAC ground plane against scikit-learn, and the ransac and curb detectors as a ratio of SGBM.

Run:  python benchmarks/ransac_speed.py [--rounds 20] [--seeds 15] [--markdown]

Part 1 (needs scikit-learn, a benchmark extra: ``pip install scikit-learn``)
fits the ground plane of the same points, the valid pixels of the bottom half
of a frame's disparity (``freepath.compute_disparity``), with
``freepath.detectors.ransac.fit_ground_plane`` and with scikit-learn's
``RANSACRegressor`` (``LinearRegression`` on (col, row), 3 points per trial,
the same 1 px inlier tolerance, its default stop probability 0.99) at
several ``max_trials``. The plane error is the mean ``|g_fit - g_ref|`` over
the reference plane's inlier pixels: on the synthetic frame the reference
is the rig's true ground, on KITTI a 2000-trial scikit-learn fit (neutral
to freepath). Reported: the median time and error over seeds, and the speed
ratio to the cheapest scikit-learn setting that is at least as accurate.
Target (issue 7): at least 5x faster at equal accuracy.

Part 2 times each round one plain OpenCV SGBM of the pair (as in
``detector_speed.py``) and then the ransac and curb detectors on that pair's
disparity (curb also with ``paper_resolution=False``, its median at the map's
own size); the ratio is the median over rounds of (detector / SGBM).
Target: each detector at most 5 % of SGBM.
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
from freepath.detectors.ransac import RansacParams, fit_ground_plane
from freepath.stereo import plain_sgbm_disparity

sys.path.insert(0, str(Path(__file__).resolve().parent))
from detector_speed import print_report  # noqa: E402 - the sibling script's table

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti_road_train" / "training"
SKLEARN_TRIALS = (10, 20, 50, 100, 200)


def frames() -> list[tuple[str, np.ndarray, np.ndarray, synthetic.Rig | None]]:
    out = []
    left, right = KITTI / "image_2" / "um_000002.jpg", KITTI / "image_3" / "um_000002.jpg"
    if left.exists() and right.exists():
        out.append(("KITTI um_000002 1242x375", cv2.imread(str(left), cv2.IMREAD_GRAYSCALE), cv2.imread(str(right), cv2.IMREAD_GRAYSCALE), None))
    else:
        print(f"skipping KITTI: {left} not found", file=sys.stderr)
    rig = synthetic.Rig(shape=(480, 640))
    frame = synthetic.render(synthetic.easy_world(), rig)
    out.append(("synthetic 640x480", frame.left, frame.right, rig))
    return out


def _timed(fn):
    start = time.perf_counter()
    value = fn()
    return time.perf_counter() - start, value


def _points(disparity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, cols and disparities of the valid pixels of the bottom half, as fit_ground_plane samples them."""
    first = disparity.shape[0] // 2
    rows, cols = np.nonzero(np.isfinite(disparity[first:]))
    rows = rows + first
    return rows, cols, disparity[rows, cols].astype(np.float64)


def _sklearn_fit(points, trials: int, seed: int, tolerance: float, stop: float = 0.99):
    from sklearn.linear_model import LinearRegression, RANSACRegressor

    rows, cols, d = points
    model = RANSACRegressor(
        LinearRegression(), min_samples=3, residual_threshold=tolerance, max_trials=trials, stop_probability=stop, random_state=seed
    )
    model.fit(np.stack([cols, rows], axis=1).astype(np.float64), d)
    a, b = model.estimator_.coef_
    return float(a), float(b), float(model.estimator_.intercept_)


def _error(plane, reference, points, tolerance: float) -> float:
    rows, cols, d = points
    ref = reference[0] * cols + reference[1] * rows + reference[2]
    inlier = np.abs(d - ref) <= tolerance
    fit = plane[0] * cols + plane[1] * rows + plane[2]
    return float(np.mean(np.abs(fit - ref)[inlier]))


def compare_sklearn(disparity: np.ndarray, rig: synthetic.Rig | None, seeds: int) -> list[tuple[str, float, float]]:
    """(setting, median ms, median plane error px) for freepath and each scikit-learn max_trials."""
    points = _points(disparity)
    params = RansacParams()
    tolerance = params.inlier_tolerance_px
    if rig is not None:
        rows = np.array([0.0, 1.0, 0.0])
        cols = np.array([0.0, 0.0, 1.0])
        g = rig.ground_disparity_px(rows, cols)
        reference = (g[2] - g[0], g[1] - g[0], g[0])
    else:
        reference = _sklearn_fit(points, 2000, 0, tolerance, stop=1.0)
    rows_out = []
    times, errors = [], []
    fit_ground_plane(disparity, params=params, rng=0)  # warm-up
    for seed in range(seeds):
        seconds, fit = _timed(lambda: fit_ground_plane(disparity, params=params, rng=seed))
        times.append(seconds)
        errors.append(_error(fit.plane, reference, points, tolerance))
    rows_out.append((f"freepath fit_ground_plane ({params.iterations} hypotheses)", 1e3 * statistics.median(times), statistics.median(errors)))
    for trials in SKLEARN_TRIALS:
        times, errors = [], []
        for seed in range(seeds):
            seconds, plane = _timed(lambda: _sklearn_fit(points, trials, seed, tolerance))
            times.append(seconds)
            errors.append(_error(plane, reference, points, tolerance))
        rows_out.append((f"sklearn RANSACRegressor max_trials={trials}", 1e3 * statistics.median(times), statistics.median(errors)))
    return rows_out


def measure_detectors(left: np.ndarray, right: np.ndarray, rounds: int) -> dict[str, dict[str, float]]:
    """Median ms and median ratio to the same round's SGBM, per detector."""
    disparity = freepath.compute_disparity(left, right)
    from freepath.detectors.curb import CurbParams, detect_curb
    from freepath.detectors.ransac import detect_ransac

    stages = {
        "ransac": lambda: detect_ransac(disparity),
        "ransac fit_ground_plane only": lambda: fit_ground_plane(disparity),
        "curb": lambda: detect_curb(disparity),
        "curb, median at full size": lambda: detect_curb(disparity, params=CurbParams(paper_resolution=False)),
    }
    times: dict[str, list[float]] = {"sgbm": [], **{k: [] for k in stages}}
    ratios: dict[str, list[float]] = {k: [] for k in stages}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        for fn in stages.values():
            fn()
        for _ in range(rounds):
            sgbm, _ = _timed(lambda: plain_sgbm_disparity(left, right, num_disparities=128, block_size=5))
            times["sgbm"].append(sgbm)
            for key, fn in stages.items():
                seconds, _ = _timed(fn)
                times[key].append(seconds)
                ratios[key].append(seconds / sgbm)
    report = {"sgbm": {"ms": 1e3 * statistics.median(times["sgbm"]), "ratio": 1.0}}
    for key in stages:
        report[key] = {"ms": 1e3 * statistics.median(times[key]), "ratio": statistics.median(ratios[key])}
    return report


def _print_sklearn(rows: list[tuple[str, float, float]], markdown: bool) -> None:
    ours_ms, ours_err = rows[0][1], rows[0][2]
    equal = [r for r in rows[1:] if r[2] <= ours_err * 1.05]
    if markdown:
        print("| fit | median ms | median plane error px |")
        print("| --- | ---: | ---: |")
        for name, ms, err in rows:
            print(f"| {name} | {ms:.2f} | {err:.4f} |")
    else:
        for name, ms, err in rows:
            print(f"  {name:50s} {ms:9.2f} ms  error {err:.4f} px")
    if equal:
        best = min(equal, key=lambda r: r[1])
        print(f"\n  speed-up at equal accuracy: {best[1] / ours_ms:.1f}x over {best[0]} (target >= 5x)")
    else:
        best = min(rows[1:], key=lambda r: r[2])
        print(f"\n  no scikit-learn setting reached freepath's error; the most accurate ({best[0]}, {best[2]:.4f} px) takes {best[1] / ours_ms:.1f}x its time")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=15)
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables for docs/benchmarks.md")
    args = parser.parse_args()
    try:
        import sklearn
    except ImportError:
        sklearn = None
        print("scikit-learn is missing: pip install scikit-learn (benchmark extra); skipping the comparison", file=sys.stderr)
    versions = f"cv2 {cv2.__version__}, numpy {np.__version__}" + (f", scikit-learn {sklearn.__version__}" if sklearn else "")
    print(f"{versions}, cv2 threads {cv2.getNumThreads()}, rounds {args.rounds}, seeds {args.seeds}")
    targets = {"ransac": 0.05, "curb": 0.05}
    for title, left, right, rig in frames():
        print(f"\n**{title}**" if args.markdown else f"\n{title}")
        if sklearn is not None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", freepath.FreepathWarning)
                _print_sklearn(compare_sklearn(freepath.compute_disparity(left, right), rig, args.seeds), args.markdown)
        report = measure_detectors(left, right, args.rounds)
        if args.markdown:
            print(f"\n(plain SGBM: {report['sgbm']['ms']:.1f} ms median)")
        print_report(report, targets, markdown=args.markdown)

if __name__ == "__main__":
    main()

"""What temporal coherence gains: certainty stability on a static scene, and the compare metrics on a walk.

Run:  python benchmarks/temporal_stability.py [--frames 20] [--walk-frames 30] [--markdown]

Static scene: freepath's default synthetic world seen by a fixed 320x240 rig;
every frame is rendered again with fresh sensor noise (Gaussian, 2 grey
levels), so all change of a detector's certainty from one frame to the next
is noise. The figure is the mean over consecutive frames of the mean
absolute change ``|c_t - c_{t-1}|`` over the image, without smoothing and
with ``--temporal ALPHA``; for ransac also without the Kalman tracking.

Walk: the same world walked through (1.2 m/s, head bob, 30 fps, noise 1
grey level), each frame scored against its exact ground truth as
``workbench compare`` scores it (the decision ``free & roi``; mean over frames
of IoU, accuracy, MSE and PACC).

Detectors run as ``workbench detect`` runs them: ``rig_params`` for the rig,
through the run's :class:`workbench.commands.detect.Tracker`.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import freepath  # noqa: E402
from freepath import metrics, synthetic  # noqa: E402
from freepath.stereo import StereoParams  # noqa: E402
from freepath.temporal import TemporalParams  # noqa: E402
from freepath.tracking import Tracker
from freepath.rig import rig_params
from workbench.pipeline import run_detector  # noqa: E402

SHAPE = (240, 320)
NUM_DISPARITIES = 64
DETECTORS = ("fuzzy", "linear", "vdisparity", "ransac", "curb")
ALPHAS = (0.5, 0.3)
WALK_METRICS = ("iou", "accuracy", "mse", "pacc")


def _settings(rig: synthetic.Rig):
    params = rig_params(
        focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m, pitch_rad=rig.pitch_rad,
        num_disparities=NUM_DISPARITIES,
    )
    return params, StereoParams(num_disparities=NUM_DISPARITIES)


def _disparities(frames) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(disparity, left grey, labels) of each frame, computed once."""
    rig = synthetic.Rig(shape=SHAPE)
    _, stereo = _settings(rig)
    return [(freepath.compute_disparity(f.left, f.right, params=stereo), f.left, f.labels) for f in frames]


def _variants() -> dict[str, Tracker]:
    variants = {"raw (tracked)": lambda: Tracker(), "ransac untracked": lambda: Tracker(tracking=False)}
    for alpha in ALPHAS:
        variants[f"temporal {alpha}"] = lambda a=alpha: Tracker(temporal=TemporalParams(alpha=a))
    return variants


def _certainties(data, params, tracker: Tracker) -> dict[str, list]:
    """Per detector, the results of every frame, in order, with one tracker across them."""
    out = {name: [] for name in DETECTORS}
    for index, (disparity, grey, _) in enumerate(data):
        tracker.start_frame(index)
        for name in DETECTORS:
            out[name].append(run_detector(name, disparity, params=params, image=grey, tracker=tracker))
    return out


def static_scene(n_frames: int) -> dict[str, dict[str, float]]:
    """Per variant and detector: mean frame-to-frame absolute change of the certainty."""
    rig = synthetic.Rig(shape=SHAPE)
    world = synthetic.default_world()
    frames = [synthetic.render(world, rig, supersample=1, noise_grey=2.0, rng=seed, index=seed) for seed in range(n_frames)]
    data = _disparities(frames)
    params, _ = _settings(rig)
    table = {}
    for variant, make in _variants().items():
        results = _certainties(data, params, make())
        table[variant] = {
            name: float(np.mean([np.mean(np.abs(b.certainty - a.certainty)) for a, b in zip(runs, runs[1:])]))
            for name, runs in results.items()
        }
    return table


def walk(n_frames: int) -> dict[str, dict[str, dict[str, float]]]:
    """Per variant and detector: the mean of each metric over the frames of a walk."""
    rig = synthetic.Rig(shape=SHAPE)
    frames = list(synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=0))
    data = _disparities(frames)
    params, _ = _settings(rig)
    table = {}
    for variant, make in _variants().items():
        results = _certainties(data, params, make())
        table[variant] = {}
        for name, runs in results.items():
            scores = [
                metrics.frame_metrics(r.certainty, labels, free=r.free & r.roi) for r, (_, _, labels) in zip(runs, data)
            ]
            table[variant][name] = {key: float(np.nanmean([getattr(s, key) for s in scores])) for key in WALK_METRICS}
    return table


def _print_static(table, markdown: bool) -> None:
    print("\nstatic scene: mean |c_t - c_(t-1)| (lower = steadier)")
    if markdown:
        print("\n| variant | " + " | ".join(DETECTORS) + " |")
        print("| --- |" + " ---: |" * len(DETECTORS))
    for variant, row in table.items():
        cells = [f"{row[name]:.4f}" for name in DETECTORS]
        print(f"| {variant} | " + " | ".join(cells) + " |" if markdown else f"  {variant:18s} " + " ".join(f"{c:>10s}" for c in cells))


def _print_walk(table, markdown: bool) -> None:
    print("\nwalk: mean over frames (IoU / accuracy / MSE / PACC)")
    if markdown:
        print("\n| variant | " + " | ".join(DETECTORS) + " |")
        print("| --- |" + " ---: |" * len(DETECTORS))
    for variant, row in table.items():
        cells = ["/".join(f"{row[name][key]:.3f}" for key in WALK_METRICS) for name in DETECTORS]
        print(f"| {variant} | " + " | ".join(cells) + " |" if markdown else f"  {variant:18s} " + " ".join(f"{c:>24s}" for c in cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames of the static scene")
    parser.add_argument("--walk-frames", type=int, default=30)
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        _print_static(static_scene(args.frames), args.markdown)
        _print_walk(walk(args.walk_frames), args.markdown)


if __name__ == "__main__":
    main()

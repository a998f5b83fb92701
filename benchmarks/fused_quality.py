"""The fused detector on KITTI: quality on the seeded split beside the other detectors, and its speed.

Run:  python benchmarks/fused_quality.py [--kitti ../shared/data/kitti_road_train] [--rounds 20]

Quality (issue 15). The 28 KITTI road training frames are imported once into
a temporary folder (``workbench import kitti``) and split as ``workbench
tune`` splits them (``split_frames(indices, holdout=0.3, seed=0)``): the
fused detector's defaults were chosen on the training part; the figures of
the held-apart part are the ones that count, the training ones stand beside
them. Every frame goes through the workbench pipeline (rectification, the
plain pipeline's disparity at 128 disparities, each detector with its
settings for the rig at a camera height of 1.65 m) with no tracker (the
frames are not consecutive), and is scored as ``workbench compare`` scores
it: over every labelled pixel, ``free & roi`` as the decision, MaxF from the
pooled certainty curve, the other measures the means over the frames.

The pipeline hands the detectors the grey left image, so ``fused`` is scored
on grey; ``fused (colour)`` is the same detector given the rectified colour
image (what it does when the pipeline passes the colour image); ``fused
(tracked)`` carries its state (plane track, appearance model) from frame to
frame in index order, as ``workbench compare`` does by default, although
these KITTI frames are unrelated scenes.

Speed: each round times one plain OpenCV SGBM (128 disparities, block 5) of
the pair and then fused on that pair's disparity (fresh, and tracked with
the previous frame's state), interleaved as in benchmarks/detector_speed.py;
the ratio reported is the median over rounds of (fused time / SGBM time in
the same round). Frames: the KITTI pair um_000002 (1242x375) and a 640x480
frame of the synthetic world. Target: at most 25 % of one SGBM.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import freepath
from freepath import metrics, synthetic
from freepath.detectors.fused import detect_fused
from freepath.errors import FreepathWarning
from freepath.rig import calibration_rig_params
from freepath.stereo import StereoParams, plain_sgbm_disparity, rectification_maps
from freepath.tracking import Tracker
from workbench import cli
from workbench.commands.tune import split_frames
from workbench.pipeline import Pipeline
from workbench.store.annotations import AnnotationStore
from workbench.store.session import SessionReader, session_calibration

METHODS = ("fused", "curb", "ransac", "fuzzy", "linear", "vdisparity")
COLOUR = "fused (colour)"
TRACKED = "fused (tracked)"
TARGETS = {"maxf": 0.90, "iou": 0.80, "fpr": 0.05}


def scored_frames(kitti: Path, folder: Path) -> tuple[dict[int, dict[str, tuple[np.ndarray, np.ndarray]]], dict]:
    """Per frame index: each method's (certainty, free & roi), and the truths."""
    session, root = folder / "kitti.mcap", folder / "annotations"
    result = CliRunner().invoke(cli.app, ["import", "kitti", str(kitti), "-o", str(session), "--annotations", str(root)])
    if result.exit_code != 0:
        raise SystemExit(result.output)
    reader = SessionReader(session)
    calib = session_calibration(reader, None)
    params = calibration_rig_params(calib, height_m=1.65, num_disparities=128)
    pipeline = Pipeline(maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=METHODS,
                        params=params)
    tracked = Pipeline(maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=("fused",),
                       params=params)
    tracker = Tracker()  # as compare runs by default: the state carried over consecutive frame indices
    store = AnnotationStore.for_session(root, session)
    out, truths = {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames():
            (carried,) = tracked.process(frame, tracker=tracker).results
            products = pipeline.process(frame)
            decisions = {label: (r.certainty, r.free & r.roi) for label, r in zip(products.labels, products.results)}
            colour = freepath.detect("fused", products.disparity, params=params.for_method("fused"), image=products.left)
            decisions[COLOUR] = (colour.certainty, colour.free & colour.roi)
            decisions[TRACKED] = (carried.certainty, carried.free & carried.roi)
            out[frame.index], truths[frame.index] = decisions, store.read_mask(frame.index)
    return out, truths


def quality(decisions: dict, truths: dict, indices) -> dict[str, dict[str, float]]:
    """MaxF (pooled curve), mean IoU, FPR, precision and recall of every method over the frames `indices`."""
    report = {}
    for label in (*METHODS[:1], COLOUR, TRACKED, *METHODS[1:]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FreepathWarning)
            scores = [metrics.frame_metrics(decisions[i][label][0], truths[i], free=decisions[i][label][1]) for i in indices]
            curve = metrics.curve([decisions[i][label][0] for i in indices], [truths[i] for i in indices])
        mean = metrics.summarize(scores).mean
        report[label] = {"maxf": curve.max_f, "iou": mean["iou"], "fpr": mean["fpr"], "precision": mean["precision"],
                         "recall": 1.0 - mean["fnr"]}
    return report


def speed_frames(kitti: Path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(title, grey left, grey right, colour or grey left) of the KITTI pair um_000002 and a synthetic frame."""
    out = []
    left, right = kitti / "training" / "image_2" / "um_000002.jpg", kitti / "training" / "image_3" / "um_000002.jpg"
    if left.exists() and right.exists():
        colour = cv2.imread(str(left), cv2.IMREAD_COLOR)
        out.append(("KITTI um_000002 1242x375", cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY),
                    cv2.imread(str(right), cv2.IMREAD_GRAYSCALE), colour))
    frame = synthetic.render(synthetic.default_world(), synthetic.Rig(shape=(480, 640)))
    out.append(("synthetic 640x480", frame.left, frame.right, frame.left))
    return out


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def speed(left: np.ndarray, right: np.ndarray, image: np.ndarray, rounds: int) -> dict[str, dict[str, float]]:
    """Per stage: median ms and the median ratio to the same round's plain SGBM."""
    disparity = freepath.compute_disparity(left, right)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        state = detect_fused(disparity, image=left).state  # the previous frame's plane track and model
    stages = {
        "fused (grey image)": lambda: freepath.detect("fused", disparity, image=left),
        "fused (tracked, grey image)": lambda: detect_fused(disparity, image=left, state=state),
        "fused (colour image)": lambda: freepath.detect("fused", disparity, image=image),
        "fused (no image: geometry only)": lambda: freepath.detect("fused", disparity),
    }
    times: dict[str, list[float]] = {"sgbm": [], **{key: [] for key in stages}}
    ratios: dict[str, list[float]] = {key: [] for key in stages}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for fn in stages.values():  # warm caches and lazy initialisation
            fn()
        for _ in range(rounds):
            sgbm = _timed(lambda: plain_sgbm_disparity(left, right, num_disparities=128, block_size=5))
            times["sgbm"].append(sgbm)
            for key, fn in stages.items():
                elapsed = _timed(fn)
                times[key].append(elapsed)
                ratios[key].append(elapsed / sgbm)
    report = {"plain SGBM": {"ms": 1e3 * statistics.median(times["sgbm"]), "ratio": 1.0}}
    for key in stages:
        report[key] = {"ms": 1e3 * statistics.median(times[key]), "ratio": statistics.median(ratios[key])}
    return report


def print_quality(train: dict, held: dict, n_train: int, n_held: int) -> None:
    print(f"\n**Quality on KITTI** (training: {n_train} frames, held apart: {n_held}; split_frames(holdout=0.3, seed=0))\n")
    print("| method | held-apart MaxF | IoU | FPR | precision | recall | training MaxF | IoU | FPR | precision | recall |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for label in held:
        cells = [f"{part[label][key]:.3f}" for part in (held, train) for key in ("maxf", "iou", "fpr", "precision", "recall")]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print(f"\nTargets (held apart): MaxF >= {TARGETS['maxf']}, IoU >= {TARGETS['iou']}, FPR <= {TARGETS['fpr']}.")


def print_speed(title: str, report: dict) -> None:
    print(f"\n**{title}** (plain SGBM: {report['plain SGBM']['ms']:.1f} ms median)\n")
    print("| stage | median ms | ratio to SGBM | target |")
    print("| --- | ---: | ---: | ---: |")
    for key, row in report.items():
        target = "<= 25%" if key.startswith("fused") else ""
        print(f"| {key} | {row['ms']:.2f} | {row['ratio']:.1%} | {target} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--no-quality", action="store_true", help="speed only")
    args = parser.parse_args()
    print(f"cv2 {cv2.__version__}, numpy {np.__version__}, cv2 threads {cv2.getNumThreads()}, rounds {args.rounds}")
    if not args.no_quality:
        if not args.kitti.is_dir():
            raise SystemExit(f"no KITTI folder at {args.kitti}; pass --kitti")
        with tempfile.TemporaryDirectory() as folder:
            decisions, truths = scored_frames(args.kitti, Path(folder))
        train, held = split_frames(sorted(decisions), holdout=0.3, seed=0)
        print_quality(quality(decisions, truths, train), quality(decisions, truths, held), len(train), len(held))
    for title, left, right, image in speed_frames(args.kitti):
        print_speed(title, speed(left, right, image, args.rounds))


if __name__ == "__main__":
    main()

"""The fast preset against the default on KITTI: each detector's quality on the 28 road frames (issue 17).

Run:  python benchmarks/fast_kitti.py [--kitti ../shared/data/kitti_road_train]

The 28 KITTI road training frames are imported once into a temporary folder
(``workbench import kitti``). Each goes through the pipeline as ``workbench
detect`` builds it (``PipelineOptions.pipeline``: 128 disparities, camera
height 1.65 m, no tracker, the frames being unrelated scenes), once at the
default full size and once with ``--fast`` (the pair reduced to 240 rows,
the range and the rig scaled). A fast result is brought back to full size
(certainty bilinear, ``free`` and ``roi`` nearest) and both are scored as
``workbench compare`` scores: over every labelled pixel, ``free & roi`` as
the decision, MaxF from the pooled certainty curve, the other measures the
means over the 28 frames. The disparity stage's own quality (bad-2 on Aloe
and Motorcycle) is in benchmarks/fast_quality.py.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath import metrics  # noqa: E402
from freepath.errors import FreepathWarning  # noqa: E402
from workbench import cli  # noqa: E402
from workbench.commands._options import PipelineOptions  # noqa: E402
from workbench.pipeline import MethodSpec  # noqa: E402
from workbench.store.annotations import AnnotationStore  # noqa: E402
from workbench.store.session import SessionReader, session_calibration  # noqa: E402

METHODS = ("fuzzy", "linear", "vdisparity", "ransac", "curb", "fused")


def _full_size(result, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(certainty, free & roi) of a result at `shape` (rows, cols)."""
    certainty, decision = result.certainty, result.free & result.roi
    if certainty.shape == shape:
        return certainty, decision
    size = (shape[1], shape[0])
    up = cv2.resize(certainty, size, interpolation=cv2.INTER_LINEAR)
    free = cv2.resize(decision.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).view(bool)
    return up, free


def scored(kitti: Path, folder: Path) -> dict[str, dict[str, dict[str, float]]]:
    """Per configuration ("default", "fast") and method: MaxF, IoU, FPR, precision, recall."""
    session, root = folder / "kitti.mcap", folder / "annotations"
    done = CliRunner().invoke(cli.app, ["import", "kitti", str(kitti), "-o", str(session), "--annotations", str(root)])
    if done.exit_code != 0:
        raise SystemExit(done.output)
    reader = SessionReader(session)
    calib = session_calibration(reader, None)
    options = PipelineOptions(camera_height_m=1.65)
    specs = tuple(MethodSpec.of(m) for m in METHODS)
    pipelines = {name: options.pipeline(calib, specs, fast=name == "fast")[0] for name in ("default", "fast")}
    store = AnnotationStore.for_session(root, session)
    decisions = {name: {m: [] for m in METHODS} for name in pipelines}
    truths = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames():
            truth = store.read_mask(frame.index)
            truths.append(truth)
            for name, pipeline in pipelines.items():
                products = pipeline.process(frame)
                for label, result in zip(products.labels, products.results):
                    decisions[name][label].append(_full_size(result, truth.shape))
    return {name: {m: _quality(decisions[name][m], truths) for m in METHODS} for name in pipelines}


def _quality(pairs: list[tuple[np.ndarray, np.ndarray]], truths: list[np.ndarray]) -> dict[str, float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        scores = [metrics.frame_metrics(c, t, free=f) for (c, f), t in zip(pairs, truths)]
        curve = metrics.curve([c for c, _ in pairs], truths)
    mean = metrics.summarize(scores).mean
    return {"maxf": curve.max_f, "iou": mean["iou"], "fpr": mean["fpr"], "precision": mean["precision"],
            "recall": 1.0 - mean["fnr"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    args = parser.parse_args()
    if not args.kitti.is_dir():
        raise SystemExit(f"no KITTI folder at {args.kitti}; pass --kitti")
    with tempfile.TemporaryDirectory() as folder:
        report = scored(args.kitti, Path(folder))
    print("\n**KITTI road, 28 frames: default against --fast** (1242x375; --fast works at 795x240)\n")
    print("| method | default MaxF | IoU | FPR | --fast MaxF | IoU | FPR | IoU change |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for method in METHODS:
        full, fast = report["default"][method], report["fast"][method]
        cells = [f"{row[k]:.3f}" for row in (full, fast) for k in ("maxf", "iou", "fpr")]
        print(f"| {method} | " + " | ".join(cells) + f" | {fast['iou'] - full['iou']:+.3f} |")


if __name__ == "__main__":
    main()

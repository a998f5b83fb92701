"""Semi-automatic ground truth on KITTI: proposal IoU with no strokes, NoC@90, and the time of a recompute.

Run:  python benchmarks/annotate_quality.py [--kitti ../shared/data/kitti_road_train] [--max-clicks 20]

The KITTI road training frames are imported once into a temporary folder
(``workbench import kitti``); their ground truth is read only to score and
to play the annotator, never by the proposer. For every frame, as
``workbench annotate`` does: rectification, the plain pipeline's disparity
(128 disparities), fuzzy, linear and vdisparity (camera height 1.65 m),
then :func:`freepath.proposal.propose` without the previous frame (the
frames are not consecutive).

* IoU of the proposal with no strokes (target >= 0.85).
* NoC@90 (target <= 2): clicks of the simulated annotator until IoU >= 0.90,
  each at the interior point of the largest wrong region farthest from its
  border (radius 6 px); a frame that does not get there in ``--max-clicks``
  counts as max-clicks + 1, as interactive-segmentation benchmarks do.
  NoC@85 too.
* Speed on 1242x375 (target: a recompute after a stroke <= 1 s): the time
  of ``propose`` with one more stroke (what a recompute costs once the
  frame's disparity and detections are kept), the time of the whole frame
  (rectification, disparity, detectors, proposal; what ``workbench annotate
  --strokes`` pays per frame), and one plain SGBM of the same pair, all
  interleaved, medians.

Both refiners (GrabCut, the default, and the random walker) are measured.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath.errors import FreepathWarning  # noqa: E402
from freepath.proposal import ProposalParams, Refiner, clicks_to_target, propose, simulated_click  # noqa: E402
from freepath.stereo import StereoParams, plain_sgbm_disparity, rectification_maps  # noqa: E402
from workbench import cli  # noqa: E402
from workbench.store.annotations import AnnotationStore  # noqa: E402
from workbench.pipeline import Pipeline, grey_image
from workbench.store.session import session_calibration
from freepath.rig import calibration_rig_params  # noqa: E402
from workbench.store.session import SessionReader  # noqa: E402

METHODS = ("fuzzy", "linear", "vdisparity")


def frames(kitti: Path, folder: Path):
    """(frame, products, truth) of every imported KITTI frame."""
    session, root = folder / "kitti.mcap", folder / "annotations"
    result = CliRunner().invoke(cli.app, ["import", "kitti", str(kitti), "-o", str(session), "--annotations", str(root)])
    if result.exit_code != 0:
        raise SystemExit(result.output)
    reader = SessionReader(session)
    calib = session_calibration(reader, None)
    pipeline = Pipeline(
        maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=METHODS,
        params=calibration_rig_params(calib, height_m=1.65, num_disparities=128),
    )
    store = AnnotationStore.for_session(root, session)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames():
            yield frame, pipeline, pipeline.process(frame), store.read_mask(frame.index)


def quality(data, params: ProposalParams, max_clicks: int) -> dict[str, float]:
    ious, noc90, noc85 = [], [], []
    for _, _, products, truth in data:
        def segment(strokes, products=products):
            return propose(products.left, products.disparity, products.results, params=params, strokes=strokes).mask

        clicks, curve, _ = clicks_to_target(segment, truth, target_iou=0.90, max_clicks=max_clicks)
        ious.append(curve[0])
        noc90.append(max_clicks + 1 if clicks is None else clicks)
        reached = [k for k, value in enumerate(curve) if value >= 0.85]
        noc85.append(reached[0] if reached else max_clicks + 1)
    noc90, noc85 = np.array(noc90), np.array(noc85)
    return {
        "iou": float(np.mean(ious)), "iou_min": float(np.min(ious)), "iou_max": float(np.max(ious)),
        "noc90_mean": float(noc90.mean()), "noc90_median": float(np.median(noc90)),
        "reached90": float(np.mean(noc90 <= max_clicks)), "noc85_mean": float(noc85.mean()),
        "noc85_median": float(np.median(noc85)),
    }


def speed(data, params: ProposalParams, rounds: int = 3) -> dict[str, float]:
    """Median seconds: propose after one more stroke, the whole frame, one plain SGBM (interleaved)."""
    stroke_s, frame_s, sgbm_s = [], [], []
    for _ in range(rounds):
        for frame, pipeline, products, truth in data[:10]:
            first = propose(products.left, products.disparity, products.results, params=params).mask
            click = simulated_click(first, truth)
            strokes = [] if click is None else [click]
            began = time.perf_counter()
            propose(products.left, products.disparity, products.results, params=params, strokes=strokes)
            stroke_s.append(time.perf_counter() - began)
            began = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FreepathWarning)
                again = pipeline.process(frame)
            propose(again.left, again.disparity, again.results, params=params, strokes=strokes)
            frame_s.append(time.perf_counter() - began)
            began = time.perf_counter()
            plain_sgbm_disparity(grey_image(products.left), grey_image(products.right), num_disparities=128)
            sgbm_s.append(time.perf_counter() - began)
    return {"stroke_s": float(np.median(stroke_s)), "frame_s": float(np.median(frame_s)),
            "sgbm_s": float(np.median(sgbm_s))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--max-clicks", type=int, default=20)
    args = parser.parse_args()
    if not args.kitti.is_dir():
        raise SystemExit(f"no KITTI folder at {args.kitti}; pass --kitti")
    with tempfile.TemporaryDirectory() as folder:
        data = list(frames(args.kitti, Path(folder)))
    print(f"{len(data)} KITTI frames of {data[0][2].left.shape[1]}x{data[0][2].left.shape[0]}, max {args.max_clicks} clicks")
    header = ("refiner", "IoU (0 strokes)", "min", "max", "NoC@90 mean", "median", "reach 0.90", "NoC@85 mean",
              "median", "stroke s", "frame s", "SGBM s", "stroke/SGBM")
    print(" | ".join(header))
    for refiner in Refiner:
        params = replace(ProposalParams(), refiner=refiner)
        q, s = quality(data, params, args.max_clicks), speed(data, params)
        print(" | ".join([
            refiner.value, f"{q['iou']:.3f}", f"{q['iou_min']:.3f}", f"{q['iou_max']:.3f}", f"{q['noc90_mean']:.2f}",
            f"{q['noc90_median']:.1f}", f"{100 * q['reached90']:.0f} %", f"{q['noc85_mean']:.2f}",
            f"{q['noc85_median']:.1f}", f"{s['stroke_s']:.3f}", f"{s['frame_s']:.3f}", f"{s['sgbm_s']:.3f}",
            f"{s['stroke_s'] / s['sgbm_s']:.2f}",
        ]), flush=True)


if __name__ == "__main__":
    main()

"""Semi-automatic ground truth on KITTI: proposal IoU with no strokes, NoC@85/90 in clicks and in strokes, recompute time.

Run:  python benchmarks/annotate_quality.py [--kitti ../shared/data/kitti_road_train] [--max-clicks 20]
      [--methods fuzzy,linear,vdisparity,curb] [--baseline]

The KITTI road training frames are imported once into a temporary folder
(``workbench import kitti``); their ground truth is read only to score and
to play the annotator, never by the proposer. For every frame, as
``workbench annotate`` does: rectification, the plain pipeline's disparity
(128 disparities), the detectors of ``--methods`` (camera height 1.65 m;
``fused`` is added when it is registered), then
:func:`freepath.proposal.prepare` once and :func:`freepath.proposal.propose`
without the previous frame (the frames are not consecutive).

The 28 frames are split as ``workbench tune`` splits them
(``split_frames(indices, holdout=0.3, seed=0)``): the defaults of
``ProposalParams`` were chosen on the training part only; the figures are
given for both parts, the held-apart one being the honest one.

* IoU of the proposal with no strokes (target >= 0.85).
* NoC@90 (target <= 3) and NoC@85 (target <= 1.5), in clicks: the simulated
  annotator clicks the interior point of the largest wrong region farthest
  from its border (radius 6 px) until IoU >= 0.90 (0.85); a frame that does
  not get there in ``--max-clicks`` counts as max-clicks + 1, as
  interactive-segmentation benchmarks do. "Reached" is the share of frames
  that got to 0.90 (target: all).
* The same in interactions with brush strokes (:func:`simulated_stroke`: a
  polyline along the medial axis of the largest wrong region, one
  interaction each, as in the DAVIS interactive protocol).
* Speed on 1242x375 (target: a recompute after a stroke <= 1 s, p95): the
  time of ``propose`` with one more click, with the frame's precomputed
  context (what the page pays) and without it (the whole proposal), beside
  one plain SGBM of the same pair, interleaved, p50 and p95.

``--baseline`` adds the previous proposal (``Refiner.GRAPH_CUT``: GrabCut on
pixels) for comparison.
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

import freepath
from freepath.errors import FreepathWarning, UnknownMethodError
from freepath.proposal import (
    Interaction,
    ProposalParams,
    Refiner,
    clicks_to_target,
    prepare,
    propose,
    simulated_click,
)
from freepath.rig import calibration_rig_params
from freepath.stereo import StereoParams, plain_sgbm_disparity, rectification_maps
from workbench import cli
from workbench.commands.tune import split_frames
from workbench.pipeline import Pipeline, grey_image
from workbench.store.annotations import AnnotationStore
from workbench.store.session import SessionReader, session_calibration

METHODS = ("fuzzy", "linear", "vdisparity", "curb")


def available_methods(names: tuple[str, ...]) -> tuple[str, ...]:
    """`names`, and ``fused`` when it is registered."""
    try:
        freepath.get_method("fused")
    except UnknownMethodError:
        return names
    return names if "fused" in names else names + ("fused",)


def frames(kitti: Path, folder: Path, methods: tuple[str, ...]):
    """(frame, pipeline, products, truth) of every imported KITTI frame."""
    session, root = folder / "kitti.mcap", folder / "annotations"
    result = CliRunner().invoke(cli.app, ["import", "kitti", str(kitti), "-o", str(session), "--annotations", str(root)])
    if result.exit_code != 0:
        raise SystemExit(result.output)
    reader = SessionReader(session)
    calib = session_calibration(reader, None)
    pipeline = Pipeline(
        maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=methods,
        params=calibration_rig_params(calib, height_m=1.65, num_disparities=128),
    )
    store = AnnotationStore.for_session(root, session)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreepathWarning)
        for frame in reader.frames():
            yield frame, pipeline, pipeline.process(frame), store.read_mask(frame.index)


def first_reaching(curve: list[float], target: float, never: int) -> int:
    return next((k for k, value in enumerate(curve) if value >= target), never)


def quality(data, params: ProposalParams, max_clicks: int) -> list[dict[str, float]]:
    """Per frame: IoU with no strokes, NoC@85/90 in clicks and in strokes."""
    rows = []
    for _, _, products, truth in data:
        context = prepare(products.left, products.disparity, products.results, params=params)

        def segment(strokes, products=products, context=context):
            return propose(products.left, products.disparity, products.results, strokes=strokes,
                           context=context).mask

        row = {}
        for interaction in Interaction:
            _, curve, _ = clicks_to_target(segment, truth, target_iou=0.90, max_clicks=max_clicks,
                                           interaction=interaction)
            row["iou"] = curve[0]
            row[f"{interaction.value}90"] = first_reaching(curve, 0.90, max_clicks + 1)
            row[f"{interaction.value}85"] = first_reaching(curve, 0.85, max_clicks + 1)
        rows.append(row)
    return rows


def summary(rows: list[dict[str, float]], max_clicks: int) -> dict[str, float]:
    column = {key: np.array([r[key] for r in rows], float) for key in rows[0]}
    return {
        "n": len(rows), "iou": column["iou"].mean(), "iou_min": column["iou"].min(),
        "click90": column["click90"].mean(), "click90_median": np.median(column["click90"]),
        "click85": column["click85"].mean(), "reached": np.mean(column["click90"] <= max_clicks),
        "stroke90": column["stroke90"].mean(), "stroke85": column["stroke85"].mean(),
        "stroke_reached": np.mean(column["stroke90"] <= max_clicks),
    }


def speed(data, params: ProposalParams, rounds: int = 3) -> dict[str, float]:
    """Seconds, p50 and p95: propose after one more click with and without the context; one plain SGBM."""
    with_context, without, sgbm = [], [], []
    for _ in range(rounds):
        for _, _, products, truth in data[:10]:
            context = prepare(products.left, products.disparity, products.results, params=params)
            first = propose(products.left, products.disparity, products.results, context=context).mask
            click = simulated_click(first, truth)
            strokes = [] if click is None else [click]
            began = time.perf_counter()
            propose(products.left, products.disparity, products.results, strokes=strokes, context=context)
            with_context.append(time.perf_counter() - began)
            began = time.perf_counter()
            propose(products.left, products.disparity, products.results, params=params, strokes=strokes)
            without.append(time.perf_counter() - began)
            began = time.perf_counter()
            plain_sgbm_disparity(grey_image(products.left), grey_image(products.right), num_disparities=128)
            sgbm.append(time.perf_counter() - began)
    out = {}
    for name, values in (("context", with_context), ("whole", without), ("sgbm", sgbm)):
        out[f"{name}_p50"], out[f"{name}_p95"] = (float(v) for v in np.percentile(values, [50, 95]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--max-clicks", type=int, default=20)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--baseline", action="store_true", help="also the previous proposal (GrabCut on pixels)")
    args = parser.parse_args()
    if not args.kitti.is_dir():
        raise SystemExit(f"no KITTI folder at {args.kitti}; pass --kitti")
    methods = available_methods(tuple(args.methods.split(",")))
    with tempfile.TemporaryDirectory() as folder:
        data = list(frames(args.kitti, Path(folder), methods))
    train, held = split_frames(range(len(data)), holdout=0.3, seed=0)
    left = data[0][2].left
    print(f"{len(data)} KITTI frames of {left.shape[1]}x{left.shape[0]}, methods {','.join(methods)}, "
          f"max {args.max_clicks} interactions; split seed 0: training {list(train)}, held apart {list(held)}")
    variants = [("superpixel cut (default)", ProposalParams())]
    if args.baseline:
        variants.append(("GrabCut on pixels (before)", replace(ProposalParams(), refiner=Refiner.GRAPH_CUT)))
    print("\n| proposal | frames | IoU, 0 strokes (min) | NoC@85 clicks | NoC@90 clicks (median) | reach 0.90 in "
          f"{args.max_clicks} clicks | NoC@85 strokes | NoC@90 strokes | reach 0.90 in {args.max_clicks} strokes |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    timings = []
    for name, params in variants:
        rows = quality(data, params, args.max_clicks)
        for part, indices in (("training", train), ("held apart", held)):
            q = summary([rows[i] for i in indices], args.max_clicks)
            print(f"| {name} | {part} ({q['n']}) | {q['iou']:.3f} ({q['iou_min']:.3f}) | {q['click85']:.2f} | "
                  f"{q['click90']:.2f} ({q['click90_median']:.0f}) | {100 * q['reached']:.0f} % | {q['stroke85']:.2f} | "
                  f"{q['stroke90']:.2f} | {100 * q['stroke_reached']:.0f} % |", flush=True)
        timings.append((name, speed(data, params)))
        s = timings[-1][1]
        print(f"  ({name}: recompute after a click with context p50/p95 {s['context_p50']:.3f}/{s['context_p95']:.3f} s, "
              f"without {s['whole_p50']:.3f}/{s['whole_p95']:.3f} s, one plain SGBM p50 {s['sgbm_p50']:.3f} s)", flush=True)
    print("\n| proposal | recompute after a click, with context, p50 / p95 s | without context (whole proposal), "
          "p50 / p95 s | one plain SGBM, p50 s | with context / SGBM (p95) |")
    print("| --- | --- | --- | --- | --- |")
    for name, s in timings:
        print(f"| {name} | {s['context_p50']:.3f} / {s['context_p95']:.3f} | {s['whole_p50']:.3f} / {s['whole_p95']:.3f} | "
              f"{s['sgbm_p50']:.3f} | {s['context_p95'] / s['sgbm_p50']:.2f} |")


if __name__ == "__main__":
    main()

"""Propagation along a recorded walk: interactions per frame with the previous mask warped, as it is, or not at all.

Run:  python benchmarks/walk_propagation.py [--frames 100] [--interaction click|stroke] [--methods fuzzy,linear,...]

The walk is :func:`freepath.synthetic.obstacle_world` seen by the default
640x480 rig along :data:`freepath.synthetic.OBSTACLE_WALK` (100 frames at
30 fps, a right turn: boxes on the left leave the view, boxes on the right
come into it). The frames are recorded into a temporary session and read
back, and every frame goes through what ``workbench annotate`` runs: the
:class:`workbench.pipeline.Pipeline` (rectification, SGBM with 128
disparities, the detectors: fuzzy, linear, vdisparity and ``fused`` when it
is registered), then :func:`freepath.proposal.propose`. A simulated person
corrects each frame (:func:`freepath.proposal.clicks_to_target`, at most 20
interactions) until its IoU against the world's exact labels (far ground
beyond the world's 20 m range ignored) reaches 0.90; the corrected mask
seeds the next frame, in three ways side by side:

* ``warped``: the previous mask warped by :func:`freepath.propagation.warp_mask`
  (what the annotate command does now, :func:`workbench.annotating.core.seeded_proposal`);
* ``unwarped``: the previous mask as it is (the old behaviour);
* ``none``: no previous mask at all.

Reported per way: interactions per frame (mean, max), frames reaching 0.90,
IoU of the uncorrected proposal (mean); and the time of one warp as a ratio
to one plain SGBM (``plain_sgbm_disparity``, 128 disparities) of the same
frame, measured interleaved, medians.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import freepath  # noqa: E402
from freepath import synthetic  # noqa: E402
from freepath.errors import FreepathWarning, UnknownMethodError  # noqa: E402
from freepath.propagation import FlowMethod, PropagationParams, warp_mask  # noqa: E402
from freepath.proposal import Interaction, ProposalParams, clicks_to_target, free_iou  # noqa: E402
from freepath.rig import calibration_rig_params  # noqa: E402
from freepath.stereo import StereoParams, plain_sgbm_disparity, rectification_maps  # noqa: E402
from workbench.annotating.core import Previous, seeded_proposal  # noqa: E402
from workbench.capture.sources import rig_calibration  # noqa: E402
from workbench.pipeline import Pipeline, grey_image  # noqa: E402
from workbench.store.session import SessionInfo, SessionReader, SessionWriter  # noqa: E402

BASE_METHODS = ("fuzzy", "linear", "vdisparity")
WAYS = ("warped", "unwarped", "none")


@dataclass
class Way:
    """One way of seeding a frame from the previous one, and its tally."""

    name: str
    previous: Previous | None = None
    interactions: list[int] = field(default_factory=list)
    reached: list[bool] = field(default_factory=list)
    first_iou: list[float] = field(default_factory=list)
    final_iou: list[float] = field(default_factory=list)
    last_mask: np.ndarray | None = None


def methods() -> tuple[str, ...]:
    try:
        freepath.get_method("fused")
    except UnknownMethodError:
        return BASE_METHODS
    return (*BASE_METHODS, "fused")


def record(folder: Path, n_frames: int) -> tuple[Path, list[np.ndarray]]:
    """The walk as a session; the frames' exact labels."""
    rig = synthetic.Rig()
    walk = dict(synthetic.OBSTACLE_WALK, n_frames=n_frames)
    path = folder / "walk.mcap"
    labels = []
    info = SessionInfo(rig="synthetic", image_shape=rig.shape, fps=30.0, start_time_ns=0)
    with SessionWriter(path, info=info, calibration=rig_calibration(rig)) as writer:
        for frame in synthetic.walk(synthetic.obstacle_world(), rig, **walk):
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=frame.time_ns,
                               right_time_ns=frame.time_ns + 1000)
            labels.append(frame.labels.copy())
    return path, labels


def correct(way: Way, index: int, products, truth, params: ProposalParams, propagation: PropagationParams | None,
            interaction: Interaction, max_clicks: int, context) -> None:
    """The simulated person on one frame; the corrected mask becomes the next frame's previous."""
    last = {}

    def segment(strokes):
        proposal, _ = seeded_proposal(products.left, products.disparity, products.results, way.previous, strokes,
                                      params=params, propagation=propagation, context=context)
        last["mask"] = proposal.mask
        return proposal.mask

    clicks, curve, _ = clicks_to_target(segment, truth, target_iou=0.90, max_clicks=max_clicks,
                                        interaction=interaction)
    way.interactions.append(max_clicks + 1 if clicks is None else clicks)
    way.reached.append(clicks is not None)
    way.first_iou.append(curve[0])
    way.final_iou.append(free_iou(last["mask"], truth))
    way.last_mask = last["mask"]
    if way.name != "none":  # the third way never seeds
        way.previous = Previous(index, last["mask"], products.left)


def dump_errors(folder: Path, index: int, image: np.ndarray, truth: np.ndarray, ways: dict[str, Way]) -> None:
    """Each way's corrected mask against the truth: red = false free, blue = missed free, grey = ignored."""
    folder.mkdir(parents=True, exist_ok=True)
    panels = []
    for way in ways.values():
        mask = way.last_mask
        panel = np.repeat((grey_image(image) // 2)[..., None], 3, axis=2)
        panel[(mask == 1) & (truth == 0)] = (0, 0, 255)
        panel[(mask == 0) & (truth == 1)] = (255, 0, 0)
        panel[truth == 255] = (90, 90, 90)
        panels.append(panel)
    cv2.imwrite(str(folder / f"frame{index:03d}.png"), np.hstack(panels))


def warp_ratio(products, previous_left: np.ndarray, mask: np.ndarray, propagation: PropagationParams) -> float:
    """Time of one warp over one plain SGBM of the same frame, back to back."""
    began = time.perf_counter()
    warp_mask(mask, previous_left, products.left, params=propagation)
    warp_s = time.perf_counter() - began
    left, right = grey_image(products.left), grey_image(products.right)
    began = time.perf_counter()
    plain_sgbm_disparity(left, right, num_disparities=128)
    return warp_s / (time.perf_counter() - began)


def _contexts(prepare, products):
    """Each frame's prepared proposal, once per settings (a warped seed is eroded less)."""
    made = {}

    def context(params: ProposalParams):
        if params not in made:
            made[params] = prepare(products.left, products.disparity, products.results, params=params)
        return made[params]

    return context


def run(n_frames: int, interaction: Interaction, max_clicks: int, names: tuple[str, ...], dump: Path | None,
        propagation: PropagationParams) -> None:
    params = ProposalParams()
    prepare = getattr(freepath.proposal, "prepare", None)
    with tempfile.TemporaryDirectory() as folder:
        began = time.perf_counter()
        path, labels = record(Path(folder), n_frames)
        print(f"rendered {n_frames} frames in {time.perf_counter() - began:.0f} s; detectors {', '.join(names)}",
              flush=True)
        reader = SessionReader(path)
        calib = rig_calibration(synthetic.Rig())
        pipeline = Pipeline(maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=names,
                            params=calibration_rig_params(calib, height_m=synthetic.Rig().height_m,
                                                          num_disparities=128))
        ways = {name: Way(name) for name in WAYS}
        ratios = []
        for frame in reader.frames():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FreepathWarning)
                products = pipeline.process(frame)
            truth = labels[frame.index]
            context = None if prepare is None else _contexts(prepare, products)
            if ways["warped"].previous is not None:
                previous = ways["warped"].previous
                ratios.append(warp_ratio(products, previous.image, previous.mask, propagation))
            for way in ways.values():
                correct(way, frame.index, products, truth, params, propagation if way.name == "warped" else None,
                        interaction, max_clicks, context)
            if dump is not None:
                dump_errors(dump, frame.index, products.left, truth, ways)
            print(f"frame {frame.index:3d}: " + "  ".join(
                f"{w.name} {w.interactions[-1]} ({w.first_iou[-1]:.3f}->{w.final_iou[-1]:.3f})"
                for w in ways.values()), flush=True)
    report(ways, ratios, interaction, n_frames, propagation)


def report(ways: dict[str, Way], ratios: list[float], interaction: Interaction, n_frames: int,
           propagation: PropagationParams) -> None:
    print()
    print(f"{n_frames}-frame synthetic walk, 640x480, {interaction.value}s, target IoU 0.90, {propagation}")
    print()
    print("| previous mask | interactions / frame (mean) | max | frames reaching 0.90 | IoU before correction (mean) "
          "| IoU after (min) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for way in ways.values():
        counts = np.array(way.interactions)
        print(f"| {way.name} | {counts.mean():.2f} | {counts.max()} | {sum(way.reached)}/{len(way.reached)} "
              f"| {np.mean(way.first_iou):.3f} | {np.min(way.final_iou):.3f} |")
    warped = np.mean(ways["warped"].interactions)
    for other in ("unwarped", "none"):
        value = np.mean(ways[other].interactions)
        print(f"\n{other} / warped interactions: {value / warped:.1f} x" if warped > 0 else
              f"\n{other}: {value:.2f} interactions per frame, warped: none")
    if ratios:
        print(f"\nwarp time / one plain SGBM (128 disparities), median over {len(ratios)} frames: "
              f"{np.median(ratios):.3f} (p95 {np.percentile(ratios, 95):.3f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--interaction", choices=[i.value for i in Interaction], default=Interaction.CLICK.value)
    parser.add_argument("--max-clicks", type=int, default=20)
    parser.add_argument("--flow", choices=[m.value for m in FlowMethod], default=None,
                        help="the warp's optical flow (default: PropagationParams' default)")
    parser.add_argument("--dump", type=Path, default=None, help="a folder for each frame's error map of each way (PNG)")
    parser.add_argument("--methods", default=None, help="comma-separated detectors (default: fuzzy, linear, "
                        "vdisparity and fused when registered)")
    args = parser.parse_args()
    names = methods() if args.methods is None else tuple(args.methods.split(","))
    propagation = PropagationParams() if args.flow is None else PropagationParams(flow=FlowMethod(args.flow))
    run(args.frames, Interaction(args.interaction), args.max_clicks, names, args.dump, propagation)


if __name__ == "__main__":
    main()

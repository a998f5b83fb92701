"""``workbench demo``: the detectors on freepath's synthetic world, scored against its exact truth."""

from __future__ import annotations

import warnings

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

import freepath
from freepath import metrics, synthetic
from freepath.roi import roi_mask
from freepath.stereo import bad_pixel_fraction

from .detect import rig_params
from .options import parse_methods, parse_size

METRICS = ("mse", "precision", "accuracy", "pacc", "fpr", "fnr", "iou", "f1")
LOWER_IS_BETTER = {"mse", "fpr", "fnr"}


def demo(
    frames: int = typer.Option(5, "--frames", min=1, max=1000, help="Frames of the synthetic walk."),
    size: str = typer.Option("640x480", "--size", help="Image size, COLSxROWS."),
    methods: str = typer.Option("fuzzy,linear,vdisparity", "--methods", help="Detectors, comma-separated."),
    denoise: bool = typer.Option(False, "--denoise/--no-denoise", help="Apply the fuzzy paper's denoising first."),
    num_disparities: int = typer.Option(
        64, "--num-disparities", min=16, help="Disparity range of the matcher, a multiple of 16."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the world's texture and sensor noise."),
) -> None:
    """Run the detectors on a synthetic stereo walk and score them against its exact ground truth.

    Each frame is rendered, matched by freepath's disparity stage and passed to
    every detector. All methods are scored on the same pixels, the bottom
    quarter of rows (the papers' region of interest), against the world's
    exact free-path mask.
    """
    shape = parse_size(size)
    names = parse_methods(methods)
    console = Console()
    rig = synthetic.Rig(shape=shape)
    stereo = freepath.StereoParams(num_disparities=num_disparities)
    params = rig_params(
        baseline_m=rig.baseline_m, height_m=rig.height_m, pitch_rad=rig.pitch_rad, num_disparities=num_disparities
    )
    region = roi_mask(shape, freepath.RegionOfInterest.BOTTOM_QUARTER)
    per_method: dict[str, list[metrics.FrameMetrics]] = {name: [] for name in names}
    bad_px = []
    rng = np.random.default_rng(seed)
    with console.status("rendering and detecting...") as status:
        for frame in synthetic.walk(synthetic.default_world(), rig, frames, rng=rng):
            status.update(f"frame {frame.index + 1}/{frames}")
            disparity = freepath.compute_disparity(frame.left, frame.right, params=stereo)
            bad_px.append(bad_pixel_fraction(disparity, np.where(frame.disparity > 0, frame.disparity, np.nan)))
            if denoise:
                disparity = freepath.remove_noise(disparity, params=params.denoise)
            for name in names:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", freepath.FreepathWarning)
                    result = freepath.detect(name, disparity, params=params.for_method(name), image=frame.left)
                labels = np.where(region, frame.labels, 255).astype(np.uint8)
                per_method[name].append(metrics.frame_metrics(result.certainty, labels, free=result.free))
    console.print(_table(names, per_method, frames, shape, denoise))
    console.print(
        f"disparity stage: {100 * float(np.mean(bad_px)):.1f} % of pixels off by more than 2 px "
        "(invalid counted as wrong), mean over frames"
    )


def _table(names, per_method, n_frames: int, shape: tuple[int, int], denoise: bool) -> Table:
    title = (
        f"synthetic walk, {n_frames} frame(s) of {shape[1]}x{shape[0]}"
        f"{', denoised' if denoise else ''}: metrics over the bottom quarter of rows"
    )
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("")
    for name in names:
        table.add_column(name, justify="right")
    summaries = {name: metrics.summarize(per_method[name]) for name in names}
    for key in METRICS:
        for stat in ("mean", "min", "max"):
            values = [getattr(summaries[name], stat)[key] for name in names]
            table.add_row(key if stat == "mean" else "", stat, *_marked(values, key in LOWER_IS_BETTER))
        table.add_section()
    return table


def _marked(values: list[float], lower_is_better: bool) -> list[str]:
    """Format values, the best of the row in bold."""
    finite = [v for v in values if np.isfinite(v)]
    best = (min if lower_is_better else max)(finite) if finite else None
    return [
        "n/a" if not np.isfinite(v) else (f"[bold]{v:.4f}[/bold]" if v == best and len(values) > 1 else f"{v:.4f}")
        for v in values
    ]

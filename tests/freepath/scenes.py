"""Analytic disparity scenes with exact ground truth, for detector tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scene:
    disparity: np.ndarray  # (H, W) float32 px, NaN above the horizon
    free: np.ndarray  # (H, W) bool: ground not covered by a box


def ground_with_boxes(
    shape: tuple[int, int] = (375, 1242),
    *,
    slope_px_per_row: float = 0.327,
    horizon_row: float = 173.0,
    boxes: tuple[tuple[int, int, int, int], ...] = ((250, 400, 375, 520),),
    noise_px: float = 0.0,
    rng=None,
) -> Scene:
    """Flat ground d = slope * (row - horizon) with fronto-parallel boxes.

    Each box is (top_row, left_col, bottom_row, right_col), exclusive ends; it
    stands on the ground at its bottom row and has that row's ground disparity.
    """
    rng = np.random.default_rng(rng)
    rows = np.arange(shape[0], dtype=np.float64)[:, None]
    disp = np.broadcast_to(slope_px_per_row * (rows - horizon_row), shape).copy()
    disp[disp <= 0] = np.nan
    free = np.isfinite(disp)
    for top, left, bottom, right in boxes:
        disp[top:bottom, left:right] = slope_px_per_row * (bottom - 1 - horizon_row)
        free[top:bottom, left:right] = False
    if noise_px:
        disp += rng.normal(0.0, noise_px, shape)
    return Scene(disp.astype(np.float32), free)


def iou(predicted: np.ndarray, truth: np.ndarray, region: np.ndarray) -> float:
    """Intersection over union of two masks within `region`."""
    p, t = predicted & region, truth & region
    return float((p & t).sum() / max(1, (p | t).sum()))


def easy_world_scene(method: str):
    """The pipeline's easy scene (tests/freepath/test_pipeline.py), rendered at 300 x 500, SGBM at 64 disparities.

    Returns (frame, disparity, the rig's settings of `method`, the bottom-quarter region).
    """
    import freepath
    from freepath import synthetic
    from freepath.roi import RegionOfInterest, roi_mask

    rig = synthetic.Rig(shape=(300, 500))
    frame = synthetic.render(synthetic.easy_world(), rig)
    disparity = freepath.compute_disparity(frame.left, frame.right, params=freepath.StereoParams(num_disparities=64))
    params = freepath.rig_params(focal_px=rig.focal_px, baseline_m=rig.baseline_m, height_m=rig.height_m,
                                 num_disparities=64, pitch_rad=rig.pitch_rad).for_method(method)
    return frame, disparity, params, roi_mask(rig.shape, RegionOfInterest.BOTTOM_QUARTER)

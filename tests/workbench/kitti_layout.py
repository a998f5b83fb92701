"""A small folder in the KITTI road layout, made in a test's tmp_path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

P2 = "7.215377e+02 0.0 6.095593e+02 4.485728e+01 0.0 7.215377e+02 1.728540e+02 2.163791e-01 0.0 0.0 1.0 2.745884e-03"
P3 = "7.215377e+02 0.0 6.095593e+02 -3.395242e+02 0.0 7.215377e+02 1.728540e+02 2.199936e+00 0.0 0.0 1.0 2.729905e-03"


def make_kitti(root: Path, names=("um_000000", "um_000001", "umm_000000"), shape=(48, 100), *, truth=True) -> Path:
    """KITTI-like training folder with random JPEG pairs, calib files and road masks."""
    rng = np.random.default_rng(0)
    training = root / "training"
    for sub in ("image_2", "image_3", "calib", "gt_image_2"):
        (training / sub).mkdir(parents=True, exist_ok=True)
    for name in names:
        for sub in ("image_2", "image_3"):
            image = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
            cv2.imwrite(str(training / sub / f"{name}.jpg"), image)
        (training / "calib" / f"{name}.txt").write_text(f"P0: {P2}\nP2: {P2}\nP3: {P3}\n")
        if truth:
            cat, num = name.split("_")
            gt = np.zeros((*shape, 3), np.uint8)
            gt[:, :, 2] = 255  # valid everywhere (red)
            gt[shape[0] // 2 :, :, 0] = 255  # bottom half road (magenta)
            gt[:4, :4] = 0  # don't care
            cv2.imwrite(str(training / "gt_image_2" / f"{cat}_road_{num}.png"), gt)
    return root

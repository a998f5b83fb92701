"""Disparity presets and candidates: time against one plain SGBM, and bad-2 px quality.

Run: python benchmarks/fast_quality.py [--repeats 7]

For each candidate disparity stage (the FULL default, the FAST preset of
``freepath.stereo.StereoPreset``, and the alternatives measured to choose it):

* time: wall time of the stage on a full-size pair divided by one plain SGBM
  (:func:`freepath.stereo.plain_sgbm_disparity`, 128 disparities, block 5,
  3-way) of the same pair, the two timed one after the other in each repeat;
  the median ratio over the repeats. Two pairs: a synthetic 640x480 frame (the
  scene of ``benchmarks/detect_speed.py``) and a KITTI road frame, 1242x375,
  both with 128 full-size disparities. A reduced stage's time includes
  :func:`~freepath.stereo.reduce_pair` and, where named, the upsampling.
* bad-2: percent of the pixels with known ground truth whose disparity is
  off by more than 2 px, invalid counted wrong (and, in brackets, over the
  valid pixels only), always at full resolution: a reduced map is upsampled
  (nearest unless the candidate says linear) with its values scaled by the
  column ratio. On Middlebury Aloe (1282x1110, 256 disparities, GT 0 =
  unknown), Motorcycle (741x500, 64 disparities, GT inf = unknown) and the
  synthetic frame (128 disparities, GT 0 = sky), as in tests/freepath/test_stereo.py.

Prints one Markdown table. OpenCV's fewest SGBM directions are the default's
3-way mode (5-path SGBM and 8-path HH are slower), so "fewer directions" is
not a candidate. The machine is shared: compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath import synthetic  # noqa: E402
from freepath.errors import FreepathWarning  # noqa: E402
from freepath.stereo import (  # noqa: E402
    Matcher,
    StereoPreset,
    bad_pixel_fraction,
    compute_disparity,
    plain_sgbm_disparity,
    preset_params,
    reduce_pair,
    upsample_disparity,
)

DATA = REPO.parent / "shared" / "data"
ALOE = DATA / "middlebury_aloe"
KITTI_FRAME = DATA / "kitti_road_train" / "training"
FULL_SIZE_DISPARITIES = 128


@dataclass(frozen=True)
class Pair:
    """A rectified pair, its ground truth (None for timing only) and its search range."""

    name: str
    left: np.ndarray
    right: np.ndarray
    truth: np.ndarray | None
    num_disparities: int


@dataclass(frozen=True)
class Candidate:
    """A disparity stage: a preset, fields over it, and what becomes of a reduced map."""

    name: str
    preset: StereoPreset | None  # None: one plain SGBM of the pair's range
    fields: dict = field(default_factory=dict)
    upsample: str | None = None  # None: the map stays at the working size; "nearest" or "linear"

    def run(self, left: np.ndarray, right: np.ndarray, *, num_disparities: int) -> np.ndarray:
        """The stage's disparity map: working size, or full size when `upsample` says so."""
        if self.preset is None:
            return plain_sgbm_disparity(left, right, num_disparities=num_disparities)
        params, rows = preset_params(self.preset, image_rows=left.shape[0], num_disparities=num_disparities,
                                     **self.fields)
        small_left, small_right, _ = reduce_pair(left, right, rows=rows)
        disparity = compute_disparity(small_left, small_right, params=params)
        if self.upsample is None or disparity.shape == left.shape[:2]:
            return disparity
        return expand(disparity, left.shape[:2], linear=self.upsample == "linear")


CANDIDATES = (
    Candidate("plain SGBM (one run, block 5, 3-way)", None),
    Candidate("FULL: default (SGBM, padded, left-right check, fill, median)", StereoPreset.FULL),
    Candidate("FULL, no left-right check", StereoPreset.FULL, {"left_right_check": False}),
    Candidate("FULL, BM block 9 + left-right check", StereoPreset.FULL, {"matcher": Matcher.BM, "block_size": 9}),
    Candidate("FULL, BM block 15 + left-right check", StereoPreset.FULL, {"matcher": Matcher.BM, "block_size": 15}),
    Candidate("240 rows, SGBM block 5, map kept", StereoPreset.FAST, {"block_size": 5}),
    Candidate("**FAST**: 240 rows, SGBM block 3, map kept", StereoPreset.FAST),
    Candidate("FAST + upsampled, nearest", StereoPreset.FAST, upsample="nearest"),
    Candidate("FAST + upsampled, linear", StereoPreset.FAST, upsample="linear"),
    Candidate("240 rows, SGBM block 3, unpadded", StereoPreset.FAST, {"pad_border": False}),
    Candidate("240 rows, SGBM block 3, no left-right check", StereoPreset.FAST, {"left_right_check": False}),
    Candidate("240 rows, BM block 9 + left-right check", StereoPreset.FAST, {"matcher": Matcher.BM, "block_size": 9}),
)


# -- data ------------------------------------------------------------------------------------------


def aloe() -> Pair:
    truth = cv2.imread(str(ALOE / "aloeGT.png"), cv2.IMREAD_UNCHANGED)
    return Pair("Aloe", cv2.imread(str(ALOE / "aloeL.jpg")), cv2.imread(str(ALOE / "aloeR.jpg")), truth, 256)


def motorcycle() -> Pair:
    from skimage import data as skimage_data

    left, right, truth = skimage_data.stereo_motorcycle()
    return Pair("Motorcycle", left[..., ::-1].copy(), right[..., ::-1].copy(), truth, 64)  # RGB -> BGR


def synthetic_frame() -> Pair:
    """Frame 0 of the synthetic walk of benchmarks/detect_speed.py, 640x480, sensor noise on."""
    rig = synthetic.Rig(shape=(480, 640))
    frame = synthetic.render(synthetic.default_world(), rig, supersample=1, noise_grey=1.0, rng=0)
    return Pair("synthetic 640x480", frame.left, frame.right, frame.disparity, FULL_SIZE_DISPARITIES)


def kitti_frame() -> Pair:
    left = cv2.imread(str(KITTI_FRAME / "image_2" / "um_000002.jpg"))
    right = cv2.imread(str(KITTI_FRAME / "image_3" / "um_000002.jpg"))
    return Pair("KITTI 1242x375", left, right, None, FULL_SIZE_DISPARITIES)


# -- measurements ----------------------------------------------------------------------------------


def expand(disparity: np.ndarray, shape: tuple[int, int], *, linear: bool) -> np.ndarray:
    """A reduced map at full size: nearest (upsample_disparity) or linear where all four neighbours are valid."""
    if not linear:
        return upsample_disparity(disparity, shape=shape)
    valid = np.isfinite(disparity)
    size = (shape[1], shape[0])
    total = cv2.resize(np.where(valid, disparity, 0.0).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    weight = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    nearest = upsample_disparity(disparity, shape=shape)
    scaled = total * np.float32(shape[1] / disparity.shape[1])
    return np.where(weight > 0.999, scaled, nearest)


def bad2(candidate: Candidate, pair: Pair) -> tuple[float, float]:
    """Percent bad-2 at full resolution: invalid counted wrong, and over the valid pixels only."""
    disparity = candidate.run(pair.left, pair.right, num_disparities=pair.num_disparities)
    if disparity.shape != pair.truth.shape:
        disparity = expand(disparity, pair.truth.shape, linear=False)
    with_invalid = 100.0 * bad_pixel_fraction(disparity, pair.truth)
    known = np.isfinite(disparity) & np.isfinite(pair.truth) & (pair.truth > 0)
    valid_only = 100.0 * bad_pixel_fraction(np.where(known, disparity, np.nan), np.where(known, pair.truth, 0))
    return with_invalid, valid_only


def seconds(run: Callable[[], object]) -> float:
    began = time.perf_counter()
    run()
    return time.perf_counter() - began


def time_ratio(candidate: Candidate, pair: Pair, *, repeats: int) -> float:
    """Median over `repeats` of the candidate's time over one plain SGBM (128, block 5) timed beside it."""
    plain = lambda: plain_sgbm_disparity(pair.left, pair.right, num_disparities=128, block_size=5)  # noqa: E731
    stage = lambda: candidate.run(pair.left, pair.right, num_disparities=pair.num_disparities)  # noqa: E731
    plain(), stage()  # warm up (first-call allocations)
    ratios = [seconds(stage) / seconds(plain) for _ in range(repeats)]
    return float(np.median(ratios))


# -- table -----------------------------------------------------------------------------------------


def table(repeats: int) -> str:
    timed = (synthetic_frame(), kitti_frame())
    scored = (aloe(), motorcycle(), timed[0])
    head = ["candidate"] + [f"time / SGBM, {p.name}" for p in timed] + [f"bad-2 % {p.name}" for p in scored]
    lines = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for candidate in CANDIDATES:
        cells = [candidate.name]
        cells += [f"{time_ratio(candidate, pair, repeats=repeats):.2f}" for pair in timed]
        cells += ["{:.1f} ({:.1f})".format(*bad2(candidate, pair)) for pair in scored]
        lines.append("| " + " | ".join(cells) + " |")
        print(lines[-1], file=sys.stderr, flush=True)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per candidate and pair (median)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", FreepathWarning)
    print(f"cv2 {cv2.__version__}, {cv2.getNumThreads()} threads; time: median of {args.repeats} side-by-side ratios\n")
    print("bad-2 %: invalid counted wrong (over valid pixels only)\n")
    print(table(args.repeats))


if __name__ == "__main__":
    main()

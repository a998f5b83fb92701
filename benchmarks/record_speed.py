"""Recording speed for 640x480 stereo at 30 fps, as a multiple of real time.

Run:  python benchmarks/record_speed.py [--seconds 6] [--rounds 3]

Three figures, each the median over rounds:

* MJPEG passthrough: ``workbench record --source video:L.avi,R.avi`` (the
  camera code path: packets read with ``CAP_PROP_FORMAT = -1`` and stored
  as they are) on two 640x480 MJPG AVI files made in a temporary folder,
  end to end through the command line. Ratio = recorded seconds / wall seconds.
* Raw frames: a :class:`~workbench.store.session.SessionWriter` fed 640x480 BGR
  arrays from memory, each JPEG-encoded (quality 95) by the writer, as for
  a camera that delivers pixels; the grey (synthetic) case beside it.
* The synthetic source paced at real time (``--realtime``): how many 30 fps
  slots it misses, at 640x480 and at 160x96.

The frames are crops of the real KITTI road images in ../shared/data,
resized to 640x480 with a little sensor noise (freepath's synthetic world
when they are absent). Target: at least 5x real time for both writing paths.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from freepath import synthetic
from workbench import cli
from workbench.store.session import SessionInfo, SessionReader, SessionWriter
from workbench.capture.sources import open_source

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti_road_train" / "training" / "image_2"
SHAPE = (480, 640)
FPS = 30.0
TARGET = 5.0


def stereo_frames(n: int, *, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """`n` left and right 640x480 BGR frames (distinct, noisy: JPEG sizes like a camera's)."""
    images = sorted(KITTI.glob("*.jpg"))[:15] if KITTI.is_dir() else []
    if images:
        bases = [cv2.imread(str(path)) for path in images]
        # A 4:3 window of the 1242x375 image, and the same window 24 px to the right as the other eye.
        views = [(cv2.resize(b[:, :500], SHAPE[::-1]), cv2.resize(b[:, 24:524], SHAPE[::-1])) for b in bases]
    else:
        walk = synthetic.walk(synthetic.default_world(), synthetic.Rig(shape=SHAPE), 8, supersample=1)
        views = [(cv2.cvtColor(f.left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(f.right, cv2.COLOR_GRAY2BGR)) for f in walk]
    left, right = [], []
    for index in range(n):
        base_left, base_right = views[index % len(views)]
        for out, base in ((left, base_left), (right, base_right)):
            noise = rng.normal(0.0, 2.0, base.shape)
            out.append(np.clip(base + noise, 0, 255).astype(np.uint8))
    return left, right


def write_avi(path: Path, frames: list[np.ndarray]) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, SHAPE[::-1])
    if not writer.isOpened():
        sys.exit("OpenCV cannot write MJPG AVI files here")
    for frame in frames:
        writer.write(frame)
    writer.release()


def passthrough_ratio(folder: Path, n: int) -> float:
    out = folder / "passthrough.mcap"
    args = ["record", "-o", str(out), "--source", f"video:{folder / 'left.avi'},{folder / 'right.avi'}", "--overwrite"]
    start = time.perf_counter()
    result = CliRunner().invoke(cli.app, args)
    elapsed = time.perf_counter() - start
    if result.exit_code != 0:
        sys.exit(f"record failed: {result.output}")
    with SessionReader(out) as reader:
        assert reader.info.frame_count == n, reader.info
    return (n / FPS) / elapsed


def encoding_ratio(folder: Path, left: list[np.ndarray], right: list[np.ndarray]) -> float:
    info = SessionInfo(image_shape=SHAPE, fps=FPS, start_time_ns=time.time_ns(), pixel_format="BGR8")
    start = time.perf_counter()
    with SessionWriter(folder / "encoded.mcap", info=info, jpeg_quality=95, overwrite=True) as writer:
        for index, (image_left, image_right) in enumerate(zip(left, right)):
            time_ns = info.start_time_ns + round(index * 1e9 / FPS)
            writer.write_frame(index, image_left, image_right, left_time_ns=time_ns, right_time_ns=time_ns)
    elapsed = time.perf_counter() - start
    return (len(left) / FPS) / elapsed


def synthetic_drops(shape: tuple[int, int], seconds: float, *, prerender: bool) -> tuple[int, int]:
    """(pairs delivered, slots missed) of the synthetic source paced at 30 fps for `seconds`.

    With `prerender`, the source is opened as ``record --realtime --duration``
    opens it: the frames it will deliver are rendered before its clock starts.
    """
    n = round(seconds * FPS)
    source = open_source("synthetic", size=shape, fps=FPS, realtime=True, expected_frames=n if prerender else None)
    delivered = 0
    with source:
        for _ in source.pairs():
            delivered += 1
            if delivered >= n:
                break
    return delivered, source.dropped


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="Recorded seconds per round (at 30 fps).")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    n = round(args.seconds * FPS)
    rng = np.random.default_rng(0)
    left, right = stereo_frames(n, rng=rng)
    source_note = "KITTI road crops" if KITTI.is_dir() else "synthetic renders"
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        write_avi(folder / "left.avi", left)
        write_avi(folder / "right.avi", right)
        grey = [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in left], [
            cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) for image in right
        ]
        passthrough = statistics.median(passthrough_ratio(folder, n) for _ in range(args.rounds))
        encoded = statistics.median(encoding_ratio(folder, left, right) for _ in range(args.rounds))
        encoded_grey = statistics.median(encoding_ratio(folder, *grey) for _ in range(args.rounds))
        packet_kb = (folder / "left.avi").stat().st_size / n / 1e3
    print(f"640x480 stereo at {FPS:g} fps, {n} pairs per round ({args.seconds:g} s), {args.rounds} rounds, {source_note}")
    target = f"(target >= {TARGET:g})"
    print(f"  MJPEG passthrough (record video:, {packet_kb:.0f} kB/packet): {passthrough:6.1f} x real time {target}")
    print(f"  raw BGR frames, JPEG q95 by the writer:            {encoded:6.1f} x real time {target}")
    print(f"  raw grey frames, JPEG q95 by the writer:           {encoded_grey:6.1f} x real time")
    for shape, prerender in ((SHAPE, True), (SHAPE, False), ((96, 160), False)):
        delivered, missed = synthetic_drops(shape, 3.0, prerender=prerender)
        share = 100 * missed / max(delivered + missed, 1)
        how = "pre-rendered, as record --realtime --duration 3" if prerender else "rendered live"
        print(
            f"  synthetic {shape[1]}x{shape[0]} paced at {FPS:g} fps for 3 s ({how}): {delivered} pairs delivered, "
            f"{missed} slots missed ({share:.0f} %)"
        )


if __name__ == "__main__":
    main()

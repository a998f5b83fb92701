"""``workbench detect``: streaming memory, speed against 30 fps, where the time goes, bytes per frame.

Run:  python benchmarks/detect_speed.py [--memory-frames 100,1000] [--speed-frames 30] [--size 640x480]

Three measurements, each run of the command in a fresh Python process
(``--child``), which reports its own peak resident memory
(``getrusage(RUSAGE_SELF).ru_maxrss``, which counts Rerun's native buffers
too, unlike tracemalloc):

* Streaming: peak memory processing a small session (160x120, fuzzy, 64
  disparities) of 100 and of 1000 frames, the same rendered pair written N
  times so that making the session is cheap. Target: the 1000-frame peak
  within 20 % of the 100-frame one.
* Speed: the three detectors on a synthetic 640x480 walk (128 disparities):
  frames per second end to end (reading the session to closing the .rrd)
  against 30 fps real time, and the mean milliseconds of each stage, read
  back from the recording's ``/timing`` entities.
* Size: bytes per frame of that recording (the file's growth per frame),
  and an estimate per entity (each chunk's Arrow IPC with LZ4, as Rerun
  compresses them).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath import synthetic  # noqa: E402
from freepath.stereo import StereoCalibration  # noqa: E402
from workbench.viz import entities as ent  # noqa: E402
from workbench.store.session import EncodedImage, ImageFormat, SessionInfo, SessionWriter  # noqa: E402

START_NS = 1_700_000_000_000_000_000
REAL_TIME_FPS = 30.0


def calibration_of(rig: synthetic.Rig) -> StereoCalibration:
    K = rig.camera_matrix()
    return StereoCalibration(
        K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3), T=np.array([-rig.baseline_m, 0.0, 0.0]),
        image_shape=rig.shape,
    )


def repeated_session(path: Path, *, n_frames: int, shape: tuple[int, int]) -> Path:
    """One rendered pair, JPEG-encoded once, written `n_frames` times at 30 fps."""
    rig = synthetic.Rig(shape=shape)
    frame = synthetic.render(synthetic.default_world(), rig, supersample=1, noise_grey=1.0, rng=0)
    left, right = (
        EncodedImage(cv2.imencode(".jpg", image)[1].tobytes(), ImageFormat.JPEG) for image in (frame.left, frame.right)
    )
    info = SessionInfo(rig="synthetic", image_shape=shape, fps=REAL_TIME_FPS, start_time_ns=START_NS)
    with SessionWriter(path, info=info, calibration=calibration_of(rig), overwrite=True) as writer:
        for index in range(n_frames):
            time_ns = START_NS + round(index * 1e9 / REAL_TIME_FPS)
            writer.write_frame(index, left, right, left_time_ns=time_ns, right_time_ns=time_ns)
    return path


def walk_session(path: Path, *, n_frames: int, shape: tuple[int, int]) -> Path:
    """A synthetic walk of distinct frames (sensor noise on)."""
    rig = synthetic.Rig(shape=shape)
    info = SessionInfo(rig="synthetic", image_shape=shape, fps=REAL_TIME_FPS, start_time_ns=START_NS)
    walk = synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=0)
    with SessionWriter(path, info=info, calibration=calibration_of(rig), overwrite=True) as writer:
        for frame in walk:
            time_ns = START_NS + frame.time_ns
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns)
    return path


# -- one run of the command, in a fresh process ------------------------------------------------


def child(args: list[str]) -> None:
    """Run ``workbench detect ARGS`` here and print its wall time and this process's peak memory as JSON."""
    import typer
    from typer.testing import CliRunner

    from workbench.commands import detect
    from workbench.errors import guard

    app = typer.Typer()
    app.callback()(lambda: None)
    app.command("detect")(guard(detect.detect))
    start = time.perf_counter()
    result = CliRunner().invoke(app, ["detect", *args])
    seconds = time.perf_counter() - start
    if result.exit_code != 0:
        raise SystemExit(f"detect failed ({result.exit_code}): {result.output}")
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    print(json.dumps({"seconds": seconds, "peak_mb": peak_kb / 1024}))


def run_detect(*args: object) -> dict:
    done = subprocess.run(
        [sys.executable, __file__, "--child", *map(str, args)], capture_output=True, text=True, check=False, cwd=REPO
    )
    if done.returncode != 0:
        raise SystemExit(done.stdout + done.stderr)
    return json.loads(done.stdout.strip().splitlines()[-1])


# -- reading the recording back ------------------------------------------------------------------


def stage_means_ms(rrd: Path) -> dict[str, float]:
    from rerun.chunk import RrdReader

    values = collections.defaultdict(list)
    for chunk in RrdReader(rrd).stream():
        if chunk.is_static or not chunk.entity_path.startswith(ent.TIMING + "/"):
            continue
        cells = chunk.to_record_batch().column("Scalars:scalars").to_pylist()
        values[chunk.entity_path.removeprefix(ent.TIMING + "/")] += [cell[0] for cell in cells]
    return {stage: float(np.mean(v)) for stage, v in values.items()}


def bytes_per_entity(rrd: Path, n_frames: int) -> dict[str, float]:
    """Estimated compressed bytes per frame of each entity (Arrow IPC + LZ4 of its chunks)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    sizes = collections.Counter()
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, batch.schema, options=pa.ipc.IpcWriteOptions(compression="lz4")) as writer:
            writer.write_batch(batch)
        sizes[chunk.entity_path] += sink.getvalue().size
    return {path: size / n_frames for path, size in sizes.most_common()}


# -- the measurements ------------------------------------------------------------------------------


def streaming(folder: Path, counts: list[int]) -> None:
    print("\n(a) streaming: peak memory of one run, 160x120, fuzzy, 64 disparities, fresh process each")
    peaks = {}
    for n in counts:
        session = repeated_session(folder / f"repeat{n}.mcap", n_frames=n, shape=(120, 160))
        out = folder / f"repeat{n}.rrd"
        report = run_detect(session, "-o", out, "--methods", "fuzzy", "--num-disparities", "64", "--overwrite")
        peaks[n] = report["peak_mb"]
        print(f"  {n:6d} frames: peak {report['peak_mb']:7.1f} MB, {n / report['seconds']:6.1f} frames/s, "
              f"{out.stat().st_size / n / 1024:.1f} KiB/frame")
    low, high = min(counts), max(counts)
    ratio = peaks[high] / peaks[low]
    growth = (peaks[high] - peaks[low]) / (high - low) * 1024
    print(f"  peak {high} / peak {low} = {ratio:.3f} (target <= 1.20); growth {growth:.2f} KB per frame")


def speed(folder: Path, n_frames: int, shape: tuple[int, int]) -> None:
    rows, cols = shape
    print(f"\n(b) speed: fuzzy, linear, vdisparity, {cols}x{rows} synthetic walk, 128 disparities, {n_frames} frames")
    session = walk_session(folder / "walk.mcap", n_frames=n_frames, shape=shape)
    short = walk_session(folder / "walk_short.mcap", n_frames=max(1, n_frames // 3), shape=shape)
    out = folder / "walk.rrd"
    report = run_detect(session, "-o", out, "--overwrite")
    fps = n_frames / report["seconds"]
    print(f"  end to end: {fps:.2f} frames/s = {fps / REAL_TIME_FPS:.1%} of {REAL_TIME_FPS:.0f} fps real time "
          f"(cv2 threads {cv2.getNumThreads()}, {os.cpu_count()} CPUs); peak {report['peak_mb']:.0f} MB")
    means = stage_means_ms(out)
    total = sum(means.values())
    print("  mean ms per frame and stage (from /timing):")
    for stage, ms in sorted(means.items(), key=lambda item: -item[1]):
        print(f"    {stage:12s} {ms:8.1f} ms  {ms / total:6.1%}")
    print(f"    {'sum':12s} {total:8.1f} ms  -> {1e3 / total:.2f} frames/s from the stages alone")
    short_out = folder / "walk_short.rrd"
    run_detect(short, "-o", short_out, "--overwrite")
    n_short = max(1, n_frames // 3)
    marginal = (out.stat().st_size - short_out.stat().st_size) / (n_frames - n_short)
    print(f"\n(c) size: {out.stat().st_size / n_frames / 1024:.1f} KiB per frame over the whole file, "
          f"{marginal / 1024:.1f} KiB per added frame ({marginal * REAL_TIME_FPS / 1e6:.1f} MB/s at 30 fps)")
    print("  estimated per entity (KiB per frame):")
    for path, size in bytes_per_entity(out, n_frames).items():
        if size >= 100:
            print(f"    {path:40s} {size / 1024:7.1f}")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--memory-frames", default="100,1000", help="frame counts of the streaming runs")
    parser.add_argument("--speed-frames", type=int, default=30)
    parser.add_argument("--size", default="640x480", help="COLSxROWS of the speed run")
    args = parser.parse_args()
    cols, rows = (int(v) for v in args.size.lower().split("x"))
    print(f"cv2 {cv2.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="detect_speed_") as folder:
        streaming(Path(folder), [int(n) for n in args.memory_frames.split(",")])
        speed(Path(folder), args.speed_frames, (rows, cols))


if __name__ == "__main__":
    main()

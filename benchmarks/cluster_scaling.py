"""compare on the Dask engine: 1 against 2 workers, the cluster with 1 worker against serial, bytes per frame.

Run:  python benchmarks/cluster_scaling.py [--kitti ../shared/data/kitti_road_train] [--frames 300] [--repeats 2]

Two sessions: the 28 KITTI road training frames (imported once) and a synthetic walk of ``--frames``
frames at 480x640 with exact labels, the three detectors. Each configuration is one fresh
``workbench compare`` process (as a user runs it), run side by side in alternating order, ``--repeats``
times; medians are reported:

* ``serial``: neither flag, in-process;
* ``--workers 1`` and ``--workers 2``: a LocalCluster of single-threaded workers.

From the JSON's ``run`` record: ``wall_time_s`` (the whole command after its checks, including the
cluster's start), ``start_s`` (starting the cluster) and ``bytes_to_client``. Targets (issue 18):
``--workers 2`` x1.7 faster than ``--workers 1``; ``--workers 1`` within 10 % of serial. Both are
given on the whole wall time and on the time after the cluster started (what grows with the frames).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from freepath import synthetic  # noqa: E402
from workbench.store.annotations import AnnotationStore, FrameStatus  # noqa: E402
from workbench.store.session import SessionInfo, SessionWriter  # noqa: E402
from tests.workbench.commands.test_detect import rig_calibration  # noqa: E402

CONFIGS = {"serial": (), "serial, OpenCV 1 thread": (), "workers 1": ("--workers", "1"), "workers 2": ("--workers", "2")}
#: OpenCV reads it as it loads: the serial run with the one thread each worker has
ENVIRONMENTS = {"serial, OpenCV 1 thread": {"OPENCV_FOR_THREADS_NUM": "1"}}
START_NS = 1_700_000_000_000_000_000


def workbench(*args: str, env: dict[str, str] | None = None) -> str:
    import os

    done = subprocess.run([sys.executable, "-m", "workbench.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})})
    if done.returncode != 0:
        raise SystemExit(f"workbench {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")
    return done.stdout


def synthetic_session(folder: Path, n_frames: int) -> tuple[Path, Path]:
    rig = synthetic.Rig(shape=(480, 640))
    info = SessionInfo(rig="synthetic", image_shape=rig.shape, fps=30.0, start_time_ns=START_NS)
    path, root = folder / "walk.mcap", folder / "walk-ann"
    store = AnnotationStore.for_session(root, path)
    with SessionWriter(path, info=info, calibration=rig_calibration(rig)) as writer:
        for frame in synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=0):
            time_ns = START_NS + frame.time_ns
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns)
    with store.transaction() as batch:
        for frame in synthetic.walk(synthetic.default_world(), rig, n_frames, supersample=1, noise_grey=1.0, rng=0):
            batch.write(frame.index, frame.labels, status=FrameStatus.IMPORTED, capture_time_ns=START_NS + frame.time_ns)
    return path, root


def measure(session: Path, root: Path, extra: tuple[str, ...], folder: Path, repeats: int) -> dict[str, dict]:
    runs: dict[str, list[dict]] = {name: [] for name in CONFIGS}
    outputs = {}
    for _ in range(repeats):
        for name, flags in CONFIGS.items():
            out = folder / f"{session.stem}-{name.replace(' ', '').replace(',', '')}"
            workbench("compare", str(session), "--annotations", str(root), *extra, *flags, "-o", f"{out}.rrd",
                      "--json", f"{out}.json", "--csv", f"{out}.csv", "--overwrite", env=ENVIRONMENTS.get(name))
            document = json.loads(Path(f"{out}.json").read_text())
            runs[name].append(document.pop("run"))
            outputs[name] = (json.dumps(document), Path(f"{out}.csv").read_bytes())
    same = all(outputs[name] == outputs["serial"] for name in CONFIGS)
    frames = json.loads(Path(f"{folder / session.stem}-serial.json").read_text())["frames"]
    out = {"frames": frames, "identical_to_serial": same}
    for name, records in runs.items():
        wall = statistics.median(r["wall_time_s"] for r in records)
        start = statistics.median(r["start_s"] for r in records)
        out[name] = {"wall_s": wall, "start_s": start, "after_start_s": wall - start,
                     "bytes_per_frame": records[0]["bytes_to_client"] / frames, "chunks": records[0]["chunks"]}
    return out


def report(title: str, result: dict) -> None:
    print(f"\n{title}: {result['frames']} frames; metrics and CSV identical to serial: {result['identical_to_serial']}")
    print("| run | wall s | cluster start s | after start s | chunks | kB per frame to the client |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in CONFIGS:
        r = result[name]
        print(f"| {name} | {r['wall_s']:.2f} | {r['start_s']:.2f} | {r['after_start_s']:.2f} | {r['chunks']} | "
              f"{r['bytes_per_frame'] / 1e3:.1f} |")
    one, two = result["workers 1"], result["workers 2"]
    print(f"- 2 workers over 1: x{one['wall_s'] / two['wall_s']:.2f} wall, x{one['after_start_s'] / two['after_start_s']:.2f} "
          "after start (target >= x1.7)")
    for name in ("serial", "serial, OpenCV 1 thread"):
        serial = result[name]
        print(f"- 1 worker over {name}: {100 * (one['wall_s'] / serial['wall_s'] - 1):+.1f} % wall, "
              f"{100 * (one['after_start_s'] / serial['after_start_s'] - 1):+.1f} % after start (target <= +10 %)")


def client_cost(session: Path, root: Path, height_m: float, folder: Path) -> tuple[float, float]:
    """(client ms per frame, worker ms per frame) of compare, serial, in this process, one after the other.

    The client's share is what stays on the client whatever the cluster: decoding what came back and
    logging it to the report (:func:`workbench.commands.compare._collect`); the worker's share is the
    chunks' own work (reading, matching, the detectors, the scores).
    """
    import functools
    import time

    from workbench.commands import compare as command
    from workbench.commands._options import parse_methods
    from workbench.engine import run_chunk
    from workbench.scoring import TRUTH_STATUSES
    from workbench.viz.rerun_log import CompareLog, recording_file
    from freepath.stereo import Matcher

    settings = command.Settings(specs=parse_methods("fuzzy,linear,vdisparity"), matcher=Matcher.SGBM,
                                num_disparities=64, camera_height_m=height_m, calibration_path=None,
                                annotations_root=str(root))
    planned, stems = command._plan([session], settings, TRUTH_STATUSES)
    chunks = command._chunks(planned, settings, workers=1)
    began = time.perf_counter()
    outcomes = [o for c in chunks for o in run_chunk(c, functools.partial(command._prepare_chunk, settings),
                                                     functools.partial(command._finish_chunk, settings), None)[0]]
    worker_s = time.perf_counter() - began
    with recording_file(folder / "client.rrd", overwrite=True) as rec:
        log = CompareLog(rec, methods=[s.label for s in settings.specs], metrics=command.METRIC_KEYS)
        began = time.perf_counter()
        command._collect(iter(outcomes), stems, settings.specs, log)
        client_s = time.perf_counter() - began
    return 1e3 * client_s / len(outcomes), 1e3 * worker_s / len(outcomes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        if args.kitti.is_dir():
            kitti, ann = folder / "kitti.mcap", folder / "kitti-ann"
            workbench("import", "kitti", str(args.kitti), "-o", str(kitti), "--annotations", str(ann))
            report("KITTI road training, 1242x375", measure(kitti, ann, ("--camera-height-m", "1.65"), folder,
                                                            args.repeats))
        else:
            print(f"KITTI skipped: {args.kitti} is absent")
        walk, root = synthetic_session(folder, args.frames)
        height_m = synthetic.Rig(shape=(480, 640)).height_m
        height = ("--camera-height-m", str(height_m))
        report("synthetic walk, 640x480", measure(walk, root, ("--num-disparities", "64", *height), folder, args.repeats))
        said = workbench("detect", str(walk), "-o", str(folder / "detect"), "--workers", "2", "--num-disparities", "64",
                         *height, "--overwrite")
        print("\ndetect, synthetic walk, --workers 2: " + [line for line in said.splitlines() if "MB per frame" in line][0])
        client_ms, worker_ms = client_cost(walk, root, height_m, folder)
        print(f"\ncompare, synthetic walk, serial in this process: {worker_ms:.0f} ms of chunk work per frame, "
              f"{client_ms:.1f} ms of client work (decoding and logging the report) per frame: the client saturates "
              f"at about {worker_ms / client_ms:.0f} workers")


if __name__ == "__main__":
    main()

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

CONFIGS = {"serial": (), "workers 1": ("--workers", "1"), "workers 2": ("--workers", "2")}
START_NS = 1_700_000_000_000_000_000


def workbench(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "workbench.cli", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"workbench {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")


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
            out = folder / f"{session.stem}-{name.replace(' ', '')}"
            workbench("compare", str(session), "--annotations", str(root), *extra, *flags, "-o", f"{out}.rrd",
                      "--json", f"{out}.json", "--csv", f"{out}.csv", "--overwrite")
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
    one, two, serial = result["workers 1"], result["workers 2"], result["serial"]
    print(f"- 2 workers over 1: x{one['wall_s'] / two['wall_s']:.2f} wall, x{one['after_start_s'] / two['after_start_s']:.2f} "
          "after start (target >= x1.7)")
    print(f"- 1 worker over serial: {100 * (one['wall_s'] / serial['wall_s'] - 1):+.1f} % wall, "
          f"{100 * (one['after_start_s'] / serial['after_start_s'] - 1):+.1f} % after start (target <= +10 %)")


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
        height = ("--camera-height-m", str(synthetic.Rig(shape=(480, 640)).height_m))
        report("synthetic walk, 640x480", measure(walk, root, ("--num-disparities", "64", *height), folder, args.repeats))


if __name__ == "__main__":
    main()

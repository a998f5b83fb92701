"""The annotation store's cost per write against its size, and the bulk commands that once grew with its square.

Run:  python benchmarks/store_write.py [--frames 20000] [--repeats 40]

* **A write into a store of 10 frames against one into a store of
  20,000** (target: at most 2x). Two stores are filled, one with 10 frames
  and one with ``--frames``; then single-frame writes (a new frame, and a
  rebuild of an existing one at the store's end) alternate between the two
  stores, so both are measured side by side in the same run on this shared
  machine, and the medians are compared. The masks are 375x1242 (a KITTI
  frame), random labels in blocks, as ``annotate --strokes`` writes them.
* **``import coco`` of 1,500 frames and ``annotate --accept all`` of those
  frames** through the real CLI (the issue measured 111 s and 295 s for
  them on the manifest store): one transaction each now.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from workbench.store.annotations import AnnotationStore
from workbench.cli import app
from workbench.exchange import ExportFrame, coco_document

SHAPE = (375, 1242)
PARAMS = {"proposal": {"refiner": "graph_cut"}, "camera_height_m": 1.65}


def _mask(rng: np.random.Generator, shape=SHAPE) -> np.ndarray:
    blocks = rng.choice(np.array([0, 1, 255], np.uint8), size=(shape[0] // 15 + 1, shape[1] // 18 + 1))
    return np.ascontiguousarray(np.kron(blocks, np.ones((15, 18), np.uint8))[: shape[0], : shape[1]])


def _fill(store: AnnotationStore, count: int, rng: np.random.Generator, *, batch: int = 500) -> None:
    mask = _mask(rng)  # one mask for the filling: its content does not change the index's work
    for start in range(0, count, batch):
        with store.transaction() as txn:
            for index in range(start, min(count, start + batch)):
                txn.write(index, mask, status="proposed", capture_time_ns=index, methods=("fuzzy",), params=PARAMS)


def _timed_write(store: AnnotationStore, index: int, rng: np.random.Generator) -> float:
    mask = _mask(rng)
    record = store.get(index)
    began = time.perf_counter()
    store.write(index, mask, status="edited", capture_time_ns=index, methods=("fuzzy",), params=PARAMS,
                strokes=[{"frame": index, "label": "free", "points_xy": [[10, 10]]}],
                expected_version=None if record is None else record.version)
    return time.perf_counter() - began


def write_cost(frames: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as folder:
        small, big = AnnotationStore(folder, "small"), AnnotationStore(folder, "big")
        _fill(small, 10, rng)
        began = time.perf_counter()
        _fill(big, frames, rng)
        fill_s = time.perf_counter() - began
        times = {"small": [], "big": []}
        for k in range(repeats):  # interleaved: the same machine state for both
            times["small"].append(_timed_write(small, 10 + k % 2, rng))  # frame 10 (new), then 11...
            times["big"].append(_timed_write(big, frames + k % 2, rng))  # frame 20,000 (new), then a rebuild
        index_mb = big.index_path.stat().st_size / 1e6
    small_ms, big_ms = (1e3 * statistics.median(times[k]) for k in ("small", "big"))
    return {"frames": frames, "fill_s": fill_s, "small_ms": small_ms, "big_ms": big_ms, "ratio": big_ms / small_ms,
            "index_mb": index_mb}


def bulk_commands(frames: int) -> dict:
    runner = CliRunner()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        session = folder / "walk.mcap"
        result = runner.invoke(app, ["record", "-o", str(session), "--source", "synthetic", "--count", str(frames),
                                     "--size", "160x120"])
        assert result.exit_code == 0, result.output
        rng = np.random.default_rng(1)
        exported = [ExportFrame(index=i, mask=_mask(rng, (120, 160)), capture_time_ns=i, status="edited")
                    for i in range(frames)]
        coco = folder / "masks.json"
        coco.write_text(json.dumps(coco_document(exported, session_stem="walk")))
        root = folder / "ann"
        began = time.perf_counter()
        result = runner.invoke(app, ["import", "coco", str(coco), "--session", str(session), "--annotations", str(root)])
        import_s = time.perf_counter() - began
        assert result.exit_code == 0, result.output
        began = time.perf_counter()
        result = runner.invoke(app, ["annotate", str(session), "--annotations", str(root), "--accept", "all"])
        accept_s = time.perf_counter() - began
        assert result.exit_code == 0, result.output
    return {"frames": frames, "import_s": import_s, "accept_s": accept_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--bulk-frames", type=int, default=1500)
    args = parser.parse_args()
    cost = write_cost(args.frames, args.repeats)
    print(f"filled {cost['frames']} frames of {SHAPE[1]}x{SHAPE[0]} in {cost['fill_s']:.1f} s; "
          f"index {cost['index_mb']:.1f} MB")
    print("| store | median write, ms |")
    print("| --- | ---: |")
    print(f"| 10 frames | {cost['small_ms']:.1f} |")
    print(f"| {cost['frames']:,} frames | {cost['big_ms']:.1f} |")
    print(f"ratio {cost['ratio']:.2f} (target <= 2)")
    bulk = bulk_commands(args.bulk_frames)
    print(f"import coco of {bulk['frames']} frames: {bulk['import_s']:.1f} s; "
          f"annotate --accept all: {bulk['accept_s']:.1f} s")


if __name__ == "__main__":
    main()

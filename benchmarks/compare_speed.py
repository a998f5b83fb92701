"""``workbench compare``: time against detect plus metrics, growth with frames (serial; the cluster: cluster_scaling.py).

Run:  python benchmarks/compare_speed.py [--kitti ../shared/data/kitti_road_train] [--repeats 2]

On the KITTI road training frames (imported once into a temporary folder),
the three detectors, each command run in-process (best of ``--repeats``):

* compare vs detect + metrics: ``workbench compare`` (serial) on the 28
  frames against ``workbench detect`` on the same frames (which logs more per
  frame than compare: both images, disparity, certainties, fits) plus
  :func:`freepath.metrics.frame_metrics` and a :class:`CurveAccumulator`
  on the same detections. Target: compare <= detect + metrics.
* growth: compare on the first N and on all 2N frames (a store holding only
  the first N frames' ground truth). Target: linear (ratio ~2).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import freepath  # noqa: E402
from freepath import metrics  # noqa: E402
from freepath.stereo import StereoParams, rectification_maps  # noqa: E402
from workbench import cli  # noqa: E402
from workbench.store.annotations import AnnotationStore  # noqa: E402
from workbench.pipeline import Pipeline
from freepath.rig import calibration_rig_params  # noqa: E402
from workbench.store.session import SessionReader  # noqa: E402

HEIGHT = ("--camera-height-m", "1.65")
runner = CliRunner()


def invoke(*args: str) -> float:
    """Seconds one CLI command takes (it must succeed)."""
    began = time.perf_counter()
    result = runner.invoke(cli.app, list(args))
    seconds = time.perf_counter() - began
    if result.exit_code != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{result.output}")
    return seconds


def best(repeats: int, *args: str) -> float:
    return min(invoke(*args, "--overwrite") for _ in range(repeats))


def metrics_seconds(session: Path, store: AnnotationStore) -> float:
    """Time of the metrics alone (frame_metrics and the curve) on the pipeline's detections."""
    reader = SessionReader(session)
    calib = reader.calibration
    params = calibration_rig_params(calib, height_m=1.65, num_disparities=128)
    pipeline = Pipeline(maps=rectification_maps(calib), stereo=StereoParams(), methods=("fuzzy", "linear", "vdisparity"),
                        params=params)
    curves = {spec.label: metrics.CurveAccumulator() for spec in pipeline.methods}
    spent = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", freepath.FreepathWarning)
        for frame in reader.frames():
            products = pipeline.process(frame)
            labels = store.read_mask(frame.index)
            began = time.perf_counter()
            for result in products.results:
                metrics.frame_metrics(result.certainty, labels, free=result.free & result.roi)
                curves[result.method].add(result.certainty, labels)
            spent += time.perf_counter() - began
    for accumulator in curves.values():
        accumulator.result()
    return spent


def half_store(source: AnnotationStore, root: Path, n_frames: int) -> None:
    target = AnnotationStore(root, source.session_stem)
    for record in source.frames()[:n_frames]:
        target.write(record.index, source.read_mask(record.index), status=record.status,
                     capture_time_ns=record.capture_time_ns)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_road_train")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        session, ann = tmp / "kitti.mcap", tmp / "ann"
        invoke("import", "kitti", str(args.kitti), "-o", str(session), "--annotations", str(ann))
        store = AnnotationStore(ann, "kitti")
        n_all = len(store.frames())
        half_store(store, tmp / "half", n_all // 2)
        compare = ("compare", str(session), *HEIGHT, "-o", str(tmp / "c.rrd"))
        serial = best(args.repeats, *compare, "--annotations", str(ann))
        half = best(args.repeats, *compare, "--annotations", str(tmp / "half"))
        detect = best(args.repeats, "detect", str(session), *HEIGHT, "-o", str(tmp / "d.rrd"))
        scoring = metrics_seconds(session, store)
    print(f"KITTI road training frames: {n_all} frames of 1242x375, fuzzy, linear, vdisparity, SGBM 128 disparities")
    print(f"compare (serial)        : {serial:6.2f} s ({1e3 * serial / n_all:.0f} ms/frame)")
    print(f"detect + metrics        : {detect:6.2f} s + {scoring:.2f} s = {detect + scoring:.2f} s; "
          f"compare / (detect + metrics) = {serial / (detect + scoring):.2f} (target <= 1)")
    print(f"growth: {n_all // 2} frames {half:.2f} s, {n_all} frames {serial:.2f} s, ratio {serial / half:.2f} (linear: 2)")


if __name__ == "__main__":
    main()

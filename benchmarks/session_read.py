"""Session reads through the MCAP chunk index (issue 12): a late frame costs what an early one does.

Run:  python benchmarks/session_read.py [--frames 1000] [--size 640x480] [--repeats 21]
                                        [--compare-lengths 100,200,400] [--compare-size 320x240]

The session: ``--frames`` frames of the synthetic walk at ``--size``, as
``workbench record --source synthetic`` writes them (grey images, JPEG
quality 95, 30 fps, chunks of 1 s). To save the rendering time (about 0.2 s
a frame at 640x480), ``--distinct`` frames of the walk are rendered and
encoded once, and the session cycles through them; the file is laid out
exactly as a recording of that length (``--record`` records it with the real
command instead). The old reader is timed on a copy of the file without its
summary and footer, cut where its data section ends: a reader takes that for
a file cut short and walks it from byte 0, which is what every read did
before (the same chunks, the same frames).

* **Seek**: one frame (10, or ``--frames`` - 100) read with a new
  :class:`SessionReader` each time (as each of compare's work units opens
  the session), decoded; the four variants (index / scan x early / late)
  interleaved, ``--repeats`` rounds, medians. Target: late / early <= 1.5.
* **Listing the frames** (index and capture times, no image): ``frame_times()``
  against the scan that ``annotate``/``compare``/``detect`` did
  (``frames(decode=False)``), on the complete file and on the copy.
* **Compare's reading pattern**: sessions of several lengths, each read as
  compare's work units read it (4 frames each, a new reader per unit),
  indexed against scanned: time per frame.
* **``workbench compare``** (``--methods vdisparity``, serial) at the
  ``--compare-lengths`` on ``--compare-size`` sessions whose every frame has
  the world's exact free-path mask as ground truth: time per frame, on the
  complete file (index) and on the copy without summary (the old scan).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from typer.testing import CliRunner  # noqa: E402

from freepath import synthetic  # noqa: E402
from workbench.capture.sources import rig_calibration, synthetic_walk  # noqa: E402
from workbench.cli import app  # noqa: E402
from workbench.store.annotations import AnnotationStore, FrameStatus  # noqa: E402
from workbench.store.session import EncodedImage, ImageFormat, SessionInfo, SessionReader, SessionWriter  # noqa: E402

START_NS = 1_700_000_000_000_000_000
FPS = 30.0
COMPARE_UNIT = 4  # frames per work unit of `workbench compare` (commands.compare.CHUNK_FRAMES)
runner = CliRunner()


def parse_size(text: str) -> tuple[int, int]:
    cols, rows = (int(v) for v in text.lower().split("x"))
    return rows, cols


def write_session(path: Path, *, n_frames: int, shape: tuple[int, int], distinct: int) -> list[np.ndarray]:
    """A synthetic session of `n_frames` cycling through `distinct` rendered frames; their free masks."""
    rendered = list(synthetic_walk(shape, fps=FPS, n_frames=min(distinct, n_frames)))
    encoded = [
        tuple(
            EncodedImage(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), ImageFormat.JPEG)
            for image in (frame.left, frame.right)
        )
        for frame in rendered
    ]
    info = SessionInfo(rig="synthetic", devices=("synthetic",), pixel_format="MONO8", image_shape=shape, fps=FPS,
                       start_time_ns=START_NS)
    calibration = rig_calibration(synthetic.Rig(shape=shape))
    with SessionWriter(path, info=info, calibration=calibration, overwrite=True) as writer:
        for index in range(n_frames):
            left, right = encoded[index % len(encoded)]
            time_ns = START_NS + round(index * 1e9 / FPS)
            writer.write_frame(index, left, right, left_time_ns=time_ns, right_time_ns=time_ns)
    return [frame.free.astype(np.uint8) for frame in rendered]


def record_session(path: Path, *, n_frames: int, shape: tuple[int, int]) -> None:
    rows, cols = shape
    invoke("record", "--source", "synthetic", "--count", str(n_frames), "--size", f"{cols}x{rows}",
           "-o", str(path), "--overwrite")


def without_summary(path: Path, destination: Path) -> Path:
    """The file cut where its data section ends: read as a file cut short, by the scan from byte 0."""
    data_end = SessionReader(path)._summary.summary_start
    with open(path, "rb") as source, open(destination, "wb") as out:
        out.write(source.read(data_end))
    reader = SessionReader(destination)
    assert not reader.complete and reader.frame_count == SessionReader(path).frame_count
    return destination


def invoke(*args: str) -> float:
    began = time.perf_counter()
    result = runner.invoke(app, list(args))
    seconds = time.perf_counter() - began
    if result.exit_code != 0:
        raise SystemExit(f"workbench {' '.join(args)} failed:\n{result.output}")
    return seconds


def timed(function) -> float:
    began = time.perf_counter()
    function()
    return time.perf_counter() - began


def interleaved(cases: dict[str, object], repeats: int) -> dict[str, float]:
    """Median seconds of each case, the cases run in turn in every round (one warm-up round)."""
    for function in cases.values():
        function()
    spent: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, function in cases.items():
            spent[name].append(timed(function))
    return {name: statistics.median(values) for name, values in spent.items()}


def read_one(path: Path, index: int):
    frame = next(SessionReader(path).frames(start=index, stop=index + 1))
    assert frame.index == index
    return frame


def read_like_compare(path: Path, n_frames: int) -> None:
    for first in range(0, n_frames, COMPARE_UNIT):
        unit = range(first, min(first + COMPARE_UNIT, n_frames))
        got = [f.index for f in SessionReader(path).frames(start=unit[0], stop=unit[-1] + 1)]
        assert got == list(unit)


def seek(path: Path, scan: Path, *, early: int, late: int, repeats: int) -> None:
    medians = interleaved({
        "index early": lambda: read_one(path, early),
        "index late": lambda: read_one(path, late),
        "scan early": lambda: read_one(scan, early),
        "scan late": lambda: read_one(scan, late),
    }, repeats)
    print(f"\nSeek: frame {early} against frame {late}, a new reader each, decoded (medians of {repeats})")
    print("| reader | frame %d, ms | frame %d, ms | late / early |" % (early, late))
    print("| --- | ---: | ---: | ---: |")
    for how in ("index", "scan"):
        a, b = medians[f"{how} early"], medians[f"{how} late"]
        print(f"| {'chunk index' if how == 'index' else 'scan from byte 0 (before)'} | {1e3 * a:.2f} | {1e3 * b:.2f} | "
              f"**{b / a:.2f}** |")
    sparse = sorted({early, (early + late) // 2, late})
    indices = interleaved({"indices": lambda: list(SessionReader(path).frames(indices=sparse))}, repeats)["indices"]
    print(f"frames(indices={sparse}) with a new reader: {1e3 * indices:.2f} ms")


def listing(path: Path, scan: Path, repeats: int) -> None:
    medians = interleaved({
        "frame_times": lambda: SessionReader(path).frame_times(),
        "chunks without decode": lambda: {f.index: f.left_time_ns for f in SessionReader(path).frames(decode=False)},
        "scan without decode": lambda: {f.index: f.left_time_ns for f in SessionReader(scan).frames(decode=False)},
    }, max(5, repeats // 3))
    n = SessionReader(path).frame_count
    print(f"\nListing the {n} frames' indices and capture times, a new reader each")
    print("| how | ms | ms per frame |")
    print("| --- | ---: | ---: |")
    for name, label in (("frame_times", "`frame_times()`: message indexes and message headers"),
                        ("chunks without decode",
                         "`frames(decode=False)`: every chunk read and checked, no image decoded"),
                        ("scan without decode", "the same, scanned from byte 0 (before)")):
        print(f"| {label} | {1e3 * medians[name]:.1f} | {1e3 * medians[name] / n:.3f} |")


def print_lengths(lengths: list[int], seconds: dict[tuple[int, str], float], *, digits: int) -> None:
    """A table of seconds per session length: total, per frame, and per frame added since the shorter length."""
    print("| frames | index, s | ms per frame | ms per added frame "
          "| scan (before), s | ms per frame | ms per added frame |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for position, n in enumerate(lengths):
        cells = [str(n)]
        for how in ("index", "scan"):
            total = seconds[n, how]
            added = ""
            if position:
                shorter = lengths[position - 1]
                added = f"{1e3 * (total - seconds[shorter, how]) / (n - shorter):.{digits}f}"
            cells += [f"{total:.2f}", f"{1e3 * total / n:.{digits}f}", added]
        print("| " + " | ".join(cells) + " |")


def compare_reads(folder: Path, lengths: list[int], shape: tuple[int, int], distinct: int, rounds: int) -> None:
    """Compare's reading pattern at several session lengths, every length and reader interleaved in each round."""
    cases = {}
    for n in lengths:
        path = folder / f"reads-{n}.mcap"
        write_session(path, n_frames=n, shape=shape, distinct=distinct)
        scan = without_summary(path, folder / f"reads-{n}-scan.mcap")
        cases[n, "index"] = lambda path=path, n=n: read_like_compare(path, n)
        cases[n, "scan"] = lambda scan=scan, n=n: read_like_compare(scan, n)
    spent: dict[tuple[int, str], list[float]] = {key: [] for key in cases}
    for _ in range(rounds):
        for key, function in cases.items():
            spent[key].append(timed(function))
    medians = {key: statistics.median(values) for key, values in spent.items()}
    print(f"\nCompare's reading pattern ({COMPARE_UNIT} frames per unit, a new reader per unit), "
          f"{shape[1]}x{shape[0]}, medians of {rounds} interleaved rounds")
    print_lengths(lengths, medians, digits=2)


def ground_truth(root: Path, session: Path, masks: list[np.ndarray], n_frames: int) -> None:
    store = AnnotationStore.for_session(root, session)
    with store.transaction() as txn:
        for index in range(n_frames):
            txn.write(index, masks[index % len(masks)], status=FrameStatus.IMPORTED,
                      capture_time_ns=START_NS + round(index * 1e9 / FPS))


def compare_command(folder: Path, lengths: list[int], shape: tuple[int, int], distinct: int, repeats: int) -> None:
    """``workbench compare`` at several lengths, on the complete files and their copies without summary, interleaved."""
    common = ("--methods", "vdisparity", "--camera-height-m", "1.5", "--num-disparities", "64")
    runs = {}
    for n in lengths:
        session = folder / f"compare-{n}" / "walk.mcap"
        session.parent.mkdir()
        masks = write_session(session, n_frames=n, shape=shape, distinct=distinct)
        root = folder / f"compare-{n}" / "annotations"
        ground_truth(root, session, masks, n)
        scan_folder = folder / f"compare-{n}-scan"
        scan_folder.mkdir()
        scan = without_summary(session, scan_folder / "walk.mcap.partial")
        shutil.copytree(root, scan_folder / "annotations")  # the same id and stem: the same ground truth
        for how, path, store_root in (("index", session, root), ("scan", scan, scan_folder / "annotations")):
            runs[n, how] = ("compare", str(path), "--annotations", str(store_root), "-o", str(path.parent / "c.rrd"),
                            "--overwrite", *common)
    spent: dict[tuple[int, str], list[float]] = {key: [] for key in runs}
    for _ in range(repeats):
        for key, args in runs.items():
            spent[key].append(invoke(*args))
    seconds = {key: min(values) for key, values in spent.items()}
    print(f"\n`workbench compare --methods vdisparity`, {shape[1]}x{shape[0]}, every frame annotated "
          f"(best of {repeats}, interleaved)")
    print_lengths(lengths, seconds, digits=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--size", default="640x480", help="COLSxROWS")
    parser.add_argument("--distinct", type=int, default=30, help="rendered frames the session cycles through")
    parser.add_argument("--record", action="store_true", help="record the session with `workbench record` instead")
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--read-lengths", default="250,500,1000")
    parser.add_argument("--read-rounds", type=int, default=3)
    parser.add_argument("--compare-lengths", default="100,200,400")
    parser.add_argument("--compare-size", default="320x240", help="COLSxROWS")
    parser.add_argument("--compare-repeats", type=int, default=1)
    parser.add_argument("--skip-compare", action="store_true")
    args = parser.parse_args()
    shape = parse_size(args.size)
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        path = folder / "walk.mcap"
        began = time.perf_counter()
        if args.record:
            record_session(path, n_frames=args.frames, shape=shape)
        else:
            write_session(path, n_frames=args.frames, shape=shape, distinct=args.distinct)
        scan = without_summary(path, folder / "walk-scan.mcap")
        reader = SessionReader(path)
        chunks = reader._indexed_chunks()
        size_mib = path.stat().st_size / 2**20
        print(f"session: {args.frames} frames of {args.size}, {size_mib:.0f} MiB, {len(chunks)} chunks "
              f"(written in {time.perf_counter() - began:.0f} s)")
        assert [f.index for f in reader.frames(indices=[0, args.frames - 1], decode=False)] == [0, args.frames - 1]
        seek(path, scan, early=10, late=args.frames - 100, repeats=args.repeats)
        listing(path, scan, args.repeats)
        lengths = [int(v) for v in args.read_lengths.split(",")]
        compare_reads(folder, lengths, shape, args.distinct, args.read_rounds)
        if not args.skip_compare:
            compare_command(folder, [int(v) for v in args.compare_lengths.split(",")], parse_size(args.compare_size),
                            args.distinct, args.compare_repeats)


if __name__ == "__main__":
    main()

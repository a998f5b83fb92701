"""``workbench record --live`` on a 640x480, 30 fps synthetic walk: latency, recording drops, share shown (issue 17).

Run:  python benchmarks/live_latency.py [--seconds 4] [--rounds 3] [--size 640x480] [--markdown]

Each round runs, in this process, ``workbench record --source synthetic
--realtime --count N --live --connect URL`` (N = seconds x 30) with the three
paper detectors (fuzzy, linear, vdisparity), streaming to a local Rerun gRPC
server started for the run (``rerun --serve-grpc --bind 127.0.0.1 --save``,
Rust, in its own process), in each configuration below; and once without
``--live`` for the recording's own drops.

The walk's frames are rendered once and reused by every run (the source
renders them before its clock starts anyway, see ``SyntheticSource``); the
source still releases them at their 30 fps slots and counts the slots it
misses as dropped.

Figures per configuration, medians over rounds:

* latency from capture to the viewer, p50 and p95, ms: from the moment the
  capture loop got a pair (monotonic clock) to the end of its logging, the
  flush to the gRPC server included (target p95 <= 150 ms);
* the same over one plain SGBM (128 disparities, block 5, 3-way) of the
  walk's first pair, timed just before and after each run: these machines
  are shared, their absolute speed swings;
* frames dropped from the recording (target 0): the source's missed slots
  and any frame missing from the session;
* the capture loop's time per pair, p99 and worst, ms: from getting a pair
  to asking for the next (offering it to the live view, encoding and
  writing it). Over a slot (33 ms), the source misses one. Measured with and
  without the live view, it shows what the live view costs the recording
  even where the machine's load makes the source miss slots anyway;
* a shown frame's work in the detection process, p50, ms: the sum of the
  stage times it logged (decoding, rectification, disparity, denoising,
  the detectors, logging); latency minus work is what the hand-off, the
  flush and the waiting for a processor add;
* the share of frames shown live, and the frames the server received
  (read back from what it saved), which must equal the frames shown.

Configurations: the default pipeline; ``--live-fast`` (detect's ``--fast``
preset: the pair reduced to 240 rows), also with the detection process at
normal priority (``DETECTION_NICENESS = 0``; the command lowers it by 10);
and ``--matcher bm --disparity raw`` at full size.
"""

from __future__ import annotations

import argparse
import collections
import re
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from freepath.stereo import plain_sgbm_disparity  # noqa: E402
from tests.rerun_server import GrpcServer  # noqa: E402
from workbench.capture import sources  # noqa: E402
from workbench.commands import record as record_module  # noqa: E402
from workbench.viz import live  # noqa: E402
from workbench.store.session import SessionReader  # noqa: E402

FPS = 30.0
METHODS = "fuzzy,linear,vdisparity"
# name: (options, the detection process's niceness)
CONFIGS = {
    "default": ([], live.DETECTION_NICENESS),
    "--live-fast": (["--live-fast"], live.DETECTION_NICENESS),
    "--live-fast, not niced": (["--live-fast"], 0),
    "bm raw": (["--matcher", "bm", "--disparity", "raw"], live.DETECTION_NICENESS),
}
TARGET_P95_MS = 150.0
_SUMMARY = re.compile(
    r"(?P<frames>\d+) frames?, [^,]+, (?P<dropped>\d+) dropped, [\d.]+ MB.*?(?:; live view: (?P<shown>\d+) shown "
    r"\((?P<share>[\d.]+) %\), (?P<not_shown>\d+) not shown, latency from capture p50 (?P<p50>\d+) ms, "
    r"p95 (?P<p95>\d+) ms)?$",
    re.MULTILINE,
)


class Server(GrpcServer):
    """``rerun --serve-grpc`` on 127.0.0.1, saving what it receives (:class:`tests.rerun_server.GrpcServer`)."""

    def frames_received(self) -> tuple[int, float | None]:
        """Stop the server; the distinct frames of the left image it saved, and the median over them of the
        stages' times the live view logged (decoding to logging: a frame's work in the detection process), ms."""
        self.stop()
        from rerun.chunk import RrdReader

        frames: set[int] = set()
        work: dict[int, float] = collections.defaultdict(float)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # saved as it came: no footer
            for chunk in RrdReader(self.saved).stream():
                if chunk.is_static or "frame" not in chunk.timeline_names:
                    continue
                batch = chunk.to_record_batch()
                indices = batch.column("frame").to_pylist()
                if chunk.entity_path == "/stereo/left/image":
                    frames.update(indices)
                elif chunk.entity_path.startswith("/timing/") and "Scalars:scalars" in batch.schema.names:
                    for index, value in zip(indices, batch.column("Scalars:scalars").to_pylist()):
                        work[index] += float(value[0] if isinstance(value, list) else value)
        return len(frames), (statistics.median(work.values()) if work else None)


def _cache_walk(shape: tuple[int, int], n: int) -> list:
    """Render the walk's first `n` frames once; the synthetic source gets them from here."""
    original = sources.synthetic_walk
    frames = list(original(shape, fps=FPS, n_frames=n))

    def cached(shape_, *, fps=FPS, n_frames=None):
        assert tuple(shape_) == shape and fps == FPS
        return iter(frames)

    sources.synthetic_walk = cached
    return frames


_LOOP_MS: list[float] = []


def _measure_loop() -> None:
    """Note, for every pair, the capture loop's time from getting it to asking for the next."""
    original = record_module._stamped

    def stamped(first, first_ns, pairs):
        for pair, received_ns in original(first, first_ns, pairs):
            yield pair, received_ns
            _LOOP_MS.append((time.monotonic_ns() - received_ns) / 1e6)

    record_module._stamped = stamped


def _sgbm_ms(frame) -> float:
    start = time.perf_counter()
    plain_sgbm_disparity(frame.left, frame.right, num_disparities=128, block_size=5)
    return (time.perf_counter() - start) * 1e3


def _record(folder: Path, size: str, count: int, extra: list[str], *, live: bool) -> dict:
    from typer.testing import CliRunner

    from workbench import cli

    out = folder / "live.mcap"
    server = Server(folder / "received.rrd") if live else None
    args = ["record", "-o", str(out), "--overwrite", "--source", "synthetic", "--size", size, "--realtime",
            "--count", str(count)]
    if live:
        args += ["--live", "--connect", server.url, "--methods", METHODS, *extra]
    _LOOP_MS.clear()
    try:
        result = CliRunner().invoke(cli.app, args)
        if result.exit_code != 0:
            raise SystemExit(f"record failed ({result.exit_code}): {result.output}")
        received, work_ms = server.frames_received() if server is not None else (None, None)
    finally:
        if server is not None:
            server.stop()
    match = _SUMMARY.search(result.output)
    if match is None:
        raise SystemExit(f"no summary in: {result.output}")
    with SessionReader(out) as reader:
        recorded = reader.info.frame_count
        indices = list(reader.frame_indices())
    figures = {k: None if v is None else float(v) for k, v in match.groupdict().items()}
    figures["missing"] = count - recorded + (indices != list(range(recorded)))
    figures["received"] = received
    figures["work_ms"] = work_ms
    figures["loop_p99"] = float(np.percentile(_LOOP_MS[1:], 99))  # the first waited for the output checks
    figures["loop_max"] = max(_LOOP_MS[1:])
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="Length of each recording, s (30 frames a second).")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", default="640x480", help="COLSxROWS of the walk.")
    parser.add_argument("--markdown", action="store_true", help="Print the table as Markdown.")
    args = parser.parse_args()
    cols, rows = (int(v) for v in args.size.lower().split("x"))
    count = round(args.seconds * FPS)
    print(f"rendering {count} frames of {args.size} once ...", flush=True)
    frames = _cache_walk((rows, cols), count)
    _measure_loop()
    results: dict[str, list[dict]] = collections.defaultdict(list)
    with tempfile.TemporaryDirectory(prefix="live-latency-") as tmp:
        folder = Path(tmp)
        for round_ in range(args.rounds):
            for name, (extra, niceness) in [("no live view", (None, 0)), *CONFIGS.items()]:
                live.DETECTION_NICENESS = niceness  # read by the forked detection process
                before = _sgbm_ms(frames[0])
                figures = _record(folder, args.size, count, extra or [], live=extra is not None)
                figures["sgbm_ms"] = statistics.median([before, _sgbm_ms(frames[0])])
                results[name].append(figures)
                print(f"round {round_ + 1} {name}: {figures}", flush=True)
    _report(results, count, markdown=args.markdown)


def _median(runs: list[dict], key: str) -> float | None:
    values = [r[key] for r in runs if r[key] is not None]
    return statistics.median(values) if values else None


def _report(results: dict[str, list[dict]], count: int, *, markdown: bool) -> None:
    header = ["configuration", "p50 ms", "p95 ms", "p95 / SGBM", "work p50 ms", "dropped from recording",
              "capture loop p99/max ms", "shown live", "received = shown", "SGBM ms"]
    lines = []
    for name, runs in results.items():
        sgbm = _median(runs, "sgbm_ms")
        p50, p95, work = _median(runs, "p50"), _median(runs, "p95"), _median(runs, "work_ms")
        dropped = max(r["dropped"] + r["missing"] for r in runs)  # the worst round
        shown = _median(runs, "share")
        agree = all(r["received"] == r["shown"] for r in runs) if runs[0]["received"] is not None else None
        lines.append([
            name, "-" if p50 is None else f"{p50:.0f}", "-" if p95 is None else f"{p95:.0f}",
            "-" if p95 is None else f"{p95 / sgbm:.2f}", "-" if work is None else f"{work:.0f}",
            f"{dropped:.0f} of {count} (worst round)",
            f"{_median(runs, 'loop_p99'):.0f} / {_median(runs, 'loop_max'):.0f}",
            "-" if shown is None else f"{shown:.1f} %", "-" if agree is None else ("yes" if agree else "NO"),
            f"{sgbm:.0f}",
        ])
    if markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "|".join(" --- " for _ in header) + "|")
        for line in lines:
            print("| " + " | ".join(line) + " |")
    else:
        widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
        for line in [header, *lines]:
            print("  ".join(cell.ljust(width) for cell, width in zip(line, widths)))
    print(f"targets: p95 <= {TARGET_P95_MS:.0f} ms, 0 frames dropped from the recording")


if __name__ == "__main__":
    main()

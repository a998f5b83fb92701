"""Session reads from s3:// (issue 18): requests and bytes per read, and time beside one plain SGBM.

Run:  python benchmarks/session_read_s3.py [--frames 300] [--size 640x480] [--repeats 5]

The session: ``--frames`` frames of the synthetic walk at ``--size``
(``benchmarks/session_read.py``'s writer: grey JPEG images, 30 fps, chunks
of 1 s), uploaded to moto's S3 server on 127.0.0.1 (``tests/s3_server.py``).
The server is local, so its requests cost far less than real S3's (some 10
to 50 ms each): the request counts and bytes are the figures that carry
over; the times are for this machine only.

Per read, with a new :class:`SessionReader` each time (as each work unit of
a cluster opens its session), on the local file and on ``s3://``:

* **open**: the reader's construction (footer, summary, metadata, calibration);
* **one frame**: frame 10 and frame ``--frames`` - 100, decoded;
* **a work unit**: 30 consecutive frames from the middle, decoded;
* **frame_times**: every frame's index and capture times, no image.

Requests are the ranged GETs of the file (s3fs ``S3File._fetch_range``;
each reader adds one HEAD, when it opens the file), bytes are what they
fetched. Times are medians of ``--repeats`` interleaved rounds (a read over 5 s on
s3, i.e. ``frame_times``, is timed once), each divided
by the median of one plain SGBM (``plain_sgbm_disparity``, 128 disparities,
block 5) of a frame pair of the session measured in the same rounds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from session_read import parse_size, write_session

from freepath.stereo import plain_sgbm_disparity
from tests.s3_server import S3Server
from workbench.store import locations
from workbench.store.session import SessionReader


class Fetches:
    """The ranged GETs of every session file of this process."""

    def __init__(self) -> None:
        import s3fs.core

        self.ranges: list[tuple[int, int]] = []
        original = s3fs.core.S3File._fetch_range

        def counting(file, start, end):
            self.ranges.append((start, end))
            return original(file, start, end)

        s3fs.core.S3File._fetch_range = counting

    def measure(self, function) -> tuple[int, int]:
        self.ranges = []
        function()
        return len(self.ranges), sum(end - start for start, end in self.ranges)


def cases(location, n_frames: int) -> dict[str, object]:
    middle = n_frames // 2
    return {
        "open": lambda: SessionReader(location),
        "frame 10": lambda: next(SessionReader(location).frames(start=10, stop=11)),
        f"frame {n_frames - 100}": lambda: next(SessionReader(location).frames(start=n_frames - 100, stop=n_frames - 99)),
        "30 frames": lambda: list(SessionReader(location).frames(start=middle, stop=middle + 30)),
        "frame_times": lambda: SessionReader(location).frame_times(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--size", default="640x480", help="COLSxROWS")
    parser.add_argument("--distinct", type=int, default=30, help="rendered frames the session cycles through")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    shape = parse_size(args.size)
    with tempfile.TemporaryDirectory() as temp, S3Server() as server:
        os.environ.update(server.env)
        path = Path(temp) / "walk.mcap"
        write_session(path, n_frames=args.frames, shape=shape, distinct=args.distinct)
        size = path.stat().st_size
        url = server.make_bucket("bench-sessions") + "/walk.mcap"
        locations.upload_file(path, url)
        chunks = len(SessionReader(path)._indexed_chunks())
        pair = next(SessionReader(path).frames(start=0, stop=1))
        fetches = Fetches()

        local, remote = cases(path, args.frames), cases(url, args.frames)
        counts, once = {}, {}
        for name, function in remote.items():
            began = time.perf_counter()
            counts[name] = fetches.measure(function)
            once[name] = time.perf_counter() - began
        slow = [name for name, seconds in once.items() if seconds > 5.0]  # timed once only (frame_times: a GET per image)
        for name in slow:
            del remote[name]
        everything = {("sgbm", ""): lambda: plain_sgbm_disparity(pair.left, pair.right, num_disparities=128, block_size=5)}
        everything.update({(name, "local"): function for name, function in local.items()})
        everything.update({(name, "s3"): function for name, function in remote.items()})
        for function in everything.values():  # warm-up
            function()
        spent = {key: [] for key in everything}
        for _ in range(args.repeats):
            for key, function in everything.items():
                began = time.perf_counter()
                function()
                spent[key].append(time.perf_counter() - began)
        medians = {key: statistics.median(values) for key, values in spent.items()}
        sgbm = medians["sgbm", ""]

    print(f"Session: {args.frames} frames {args.size}, {chunks} chunks, {size / 1e6:.1f} MB; "
          f"one plain SGBM: {1e3 * sgbm:.1f} ms (medians of {args.repeats} interleaved rounds)")
    print("| read (a new reader) | GETs | MB fetched | of the file | local / SGBM | s3 (moto) / SGBM |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name in local:
        requests, fetched = counts[name]
        s3 = medians.get((name, "s3"), once[name])
        print(f"| {name} | {requests} | {fetched / 1e6:.2f} | {fetched / size:.1%} | "
              f"{medians[name, 'local'] / sgbm:.2f} | {s3 / sgbm:.2f}{' (once)' if name in slow else ''} |")
    per_get = once["frame_times"] / max(1, counts["frame_times"][0])
    print(f"moto here: {1e3 * per_get:.1f} ms per small GET (real S3: some 10-50 ms)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()

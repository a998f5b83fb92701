"""``workbench record --live``: the detectors stream to a real Rerun gRPC server while every frame is recorded.

The server is Rerun's own CLI, ``rerun --serve-grpc --bind 127.0.0.1 --save FILE``, started by the tests on
a free port: what it saves is what the live view really sent. The recording is checked frame by frame;
a detector that sleeps makes the live view fall behind, so frames go unshown while the recording keeps
them all. Nothing here is timed: sleeps are only lower bounds that make detection slower than capture.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import freepath
from freepath import synthetic
from freepath.detectors import get_method
from tests.rerun_server import GrpcServer, ServerError, free_port, rerun_binary
from tests.workbench.capture.test_sources import avi_packets, write_mjpg
from workbench import cli
from workbench.capture.sources import rig_calibration, synthetic_walk
from workbench.store.calibration_file import write_calibration
from workbench.store.session import PARTIAL_SUFFIX, SessionReader
from workbench.viz import entities as ent
from workbench.viz import live as live_module

REPO = Path(__file__).resolve().parents[3]
SHAPE = (96, 160)  # rows, cols: lopsided on purpose
SIZE = f"{SHAPE[1]}x{SHAPE[0]}"
runner = CliRunner()

_SUMMARY = re.compile(
    r"(?P<frames>\d+) frames?, [^,]+, (?P<dropped>\d+) dropped, [\d.]+ MB.*; live view: (?P<shown>\d+) shown "
    r"\((?P<share>[\d.]+) %\), (?P<not_shown>\d+) not shown(?:, latency from capture p50 (?P<p50>\d+) ms, "
    r"p95 (?P<p95>\d+) ms)?"
)


def run(*args: object):
    return runner.invoke(cli.app, ["record", *map(str, args)])


def summary_of(output: str) -> dict[str, int | float | None]:
    match = _SUMMARY.search(output)
    assert match is not None, output
    return {k: (None if v is None else float(v) if k == "share" else int(v)) for k, v in match.groupdict().items()}


def _clean_failure(result, code: int, *words: str) -> None:
    assert result.exit_code == code, result.output
    for word in words:
        assert word in result.output, result.output
    assert "Traceback" not in result.output


# --------------------------------------------------------------------------- a real Rerun server


class Server(GrpcServer):
    """The test's server (:class:`tests.rerun_server.GrpcServer`); :meth:`received` stops it and reads what it saved."""

    def __init__(self, folder: Path) -> None:
        try:
            super().__init__(folder / "received.rrd")
        except ServerError as error:
            pytest.fail(str(error))

    def received(self) -> tuple[dict[str, set[int]], int]:
        """Stop the server; the frame indices it received per entity, and the blueprints it got."""
        self.stop()
        return received_in(self.saved)


def received_in(saved: Path) -> tuple[dict[str, set[int]], int]:
    """The frame indices per entity of what a server saved, and its blueprints."""
    from rerun.chunk import RrdReader

    frames: dict[str, set[int]] = collections.defaultdict(set)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a stream saved as it came has no footer: read chunk by chunk
        reader = RrdReader(saved)
        for chunk in reader.stream():
            if not chunk.is_static and ent.FRAME_TIMELINE in chunk.timeline_names:
                column = chunk.to_record_batch().column(ent.FRAME_TIMELINE).to_pylist()
                frames[chunk.entity_path].update(int(i) for i in column)
        blueprints = len(reader.blueprints())
    return frames, blueprints


@pytest.fixture
def server(tmp_path):
    started = Server(tmp_path)
    yield started
    started.stop()


# --------------------------------------------------------------------------- a slow detector


SLEEP_S = 0.25


@pytest.fixture
def sleepy():
    """``sleepy``: linear's results after a sleep of SLEEP_S, far longer than a frame period of the tests."""
    linear = get_method("linear")

    def slow(disparity, *, params, image, **shared):
        time.sleep(SLEEP_S)
        return linear.function(disparity, params=params, image=image, **shared)

    freepath.register(dataclasses.replace(linear, name="sleepy", function=slow, track=None))
    try:
        yield "sleepy"
    finally:
        freepath.unregister("sleepy")


# --------------------------------------------------------------------------- helpers


def frames_of(path: Path, *, decode: bool = False) -> list:
    with SessionReader(path) as reader:
        assert reader.complete
        return list(reader.frames(decode=decode))


def synthetic_video(folder: Path, n: int) -> tuple[Path, Path, Path]:
    """Two MJPG AVIs of the synthetic walk and its exact calibration file."""
    walk = list(synthetic_walk(SHAPE, n_frames=n))
    left = write_mjpg(folder / "left.avi", [cv2.cvtColor(f.left, cv2.COLOR_GRAY2BGR) for f in walk])
    right = write_mjpg(folder / "right.avi", [cv2.cvtColor(f.right, cv2.COLOR_GRAY2BGR) for f in walk])
    calibration = folder / "rig.yaml"
    write_calibration(calibration, rig_calibration(synthetic.Rig(shape=SHAPE)))
    return left, right, calibration


def assert_shown_frames_arrived(server: Server, counts: dict, *, recorded: int, methods: tuple[str, ...]) -> None:
    """The server holds exactly the frames the summary says were shown, each with detect's entities."""
    frames, blueprints = server.received()
    shown = frames[ent.LEFT_IMAGE]
    assert len(shown) == counts["shown"] >= min(recorded, 1)  # the last pair offered is always shown
    assert shown <= set(range(recorded))
    for path in (ent.RIGHT_IMAGE, ent.DISPARITY, ent.DENOISE_KEPT,
                 *(ent.certainty(m) for m in methods), *(ent.free(m) for m in methods)):
        assert frames[path] == shown, path
    assert frames[ent.timing("disparity")] == shown
    assert blueprints == 1  # detect's layout, sent once


# --------------------------------------------------------------------------- what is recorded and shown


def test_synthetic_realtime_records_every_frame_and_streams_the_shown_ones(tmp_path, server):
    out = tmp_path / "walk.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--realtime", "--fps", "10", "--count", 12,
                 "--live", "--connect", server.url)
    assert result.exit_code == 0, result.output
    counts = summary_of(result.output)
    assert counts["frames"] == 12 and counts["dropped"] == 0
    assert counts["shown"] + counts["not_shown"] == 12
    assert counts["share"] == pytest.approx(100 * counts["shown"] / 12, abs=0.05)
    assert counts["p50"] is not None and counts["p50"] <= counts["p95"]
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 12 and reader.info.dropped_frames == 0
    recorded = frames_of(out, decode=True)
    assert [f.index for f in recorded] == list(range(12))
    for frame, truth in zip(recorded, synthetic_walk(SHAPE, fps=10, n_frames=12)):  # the walk itself, JPEG-encoded
        assert np.abs(frame.left.astype(int) - truth.left).mean() < 2.0
    assert_shown_frames_arrived(server, counts, recorded=12, methods=("fuzzy", "linear", "vdisparity"))


def test_video_files_are_recorded_byte_for_byte_while_shown(tmp_path, server):
    left, right, calibration = synthetic_video(tmp_path, 10)
    out = tmp_path / "video.mcap"
    result = run("-o", out, "--source", f"video:{left},{right}", "--calibration", calibration, "--realtime",
                 "--live", "--connect", server.url, "--methods", "linear,vdisparity")
    assert result.exit_code == 0, result.output
    counts = summary_of(result.output)
    assert counts["frames"] == 10 and counts["dropped"] == 0 and counts["shown"] + counts["not_shown"] == 10
    frames = frames_of(out)
    assert [f.left.data for f in frames] == avi_packets(left)
    assert [f.right.data for f in frames] == avi_packets(right)
    assert_shown_frames_arrived(server, counts, recorded=10, methods=("linear", "vdisparity"))


def test_a_slow_detector_leaves_frames_unshown_but_the_recording_keeps_them_all(tmp_path, server, sleepy):
    out = tmp_path / "slow.mcap"
    n = 20  # 20 slots of 33 ms: at least 0.63 s of capture, each shown frame at least SLEEP_S
    result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--realtime", "--count", n,
                 "--live", "--connect", server.url, "--methods", sleepy)
    assert result.exit_code == 0, result.output
    counts = summary_of(result.output)
    assert counts["frames"] == n and counts["shown"] + counts["not_shown"] == n
    assert 1 <= counts["shown"] < n and counts["not_shown"] > 0
    assert counts["share"] < 100.0
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == n
    assert [f.index for f in frames_of(out)] == list(range(n))
    assert_shown_frames_arrived(server, counts, recorded=n, methods=(sleepy,))


def test_a_viewer_lost_during_the_recording_stops_the_live_view_only(tmp_path, server):
    """The server is stopped by the first detection: the recording goes on and is kept; the command says so."""
    linear = get_method("linear")

    def stop_the_server(disparity, *, params, image, **shared):
        # in the detection process, which is not the server's parent: signal it, then wait for its port to close
        os.kill(server.process.pid, signal.SIGTERM)
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", server.port), timeout=1.0).close()
            except OSError:
                break
            time.sleep(0.1)
        return linear.function(disparity, params=params, image=image, **shared)

    freepath.register(dataclasses.replace(linear, name="killer", function=stop_the_server, track=None))
    try:
        out = tmp_path / "lost.mcap"
        result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--count", 8,
                     "--live", "--connect", server.url, "--methods", "killer")
    finally:
        freepath.unregister("killer")
    _clean_failure(result, 4, "lost the Rerun viewer", "8 frames")
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == 8


# --------------------------------------------------------------------------- viewers that cannot be had


def test_an_unreachable_viewer_is_one_message_and_nothing_is_recorded(tmp_path):
    out = tmp_path / "never.mcap"
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nothing listens there
    result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--count", 3, "--live", "--connect", url)
    _clean_failure(result, 4, "cannot reach the Rerun viewer", url, "--connect")
    assert not out.exists() and not Path(str(out) + PARTIAL_SUFFIX).exists()


def test_a_viewer_that_cannot_be_spawned_is_one_message(tmp_path, monkeypatch):
    monkeypatch.setattr(live_module, "DEFAULT_VIEWER_PORT", free_port())  # not a viewer someone has open
    out = tmp_path / "never.mcap"
    monkeypatch.setenv("PATH", str(tmp_path))  # no rerun
    result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--count", 3, "--live")
    _clean_failure(result, 4, "cannot spawn a Rerun viewer", "no `rerun` program", "--connect")
    fake = tmp_path / "rerun"  # a `rerun`, but no display for it
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    if sys.platform.startswith("linux"):
        result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--count", 3, "--live")
        _clean_failure(result, 4, "cannot spawn a Rerun viewer", "no display", "--connect")
    assert not out.exists()


def test_without_connect_a_viewer_is_spawned_on_127_0_0_1_and_streamed_to(tmp_path, monkeypatch):
    """`rerun` on PATH is a stand-in that runs the real server headless where the viewer would listen."""
    port = free_port()
    monkeypatch.setattr(live_module, "DEFAULT_VIEWER_PORT", port)
    monkeypatch.setenv("DISPLAY", ":0")  # the stand-in needs none
    saved, pid = tmp_path / "spawned.rrd", tmp_path / "spawned.pid"
    stand_in = tmp_path / "bin" / "rerun"
    stand_in.parent.mkdir()
    # the arguments the viewer was spawned with are kept; then the server, on the port and address it was given
    stand_in.write_text(
        f'#!/bin/sh\necho "$@" > {tmp_path / "args"}\necho $$ > {pid}\n'
        f'exec {rerun_binary()} --serve-grpc --port "$2" --bind "$4" --save {saved}\n'
    )
    stand_in.chmod(0o755)
    monkeypatch.setenv("PATH", f"{stand_in.parent}:{Path(sys.executable).parent}")
    out = tmp_path / "spawned.mcap"
    try:
        result = run("-o", out, "--source", "synthetic", "--size", SIZE, "--count", 4, "--live")
    finally:
        if pid.exists():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid.read_text()), signal.SIGTERM)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "args").read_text().split()[:4] == ["--port", str(port), "--bind", "127.0.0.1"]
    assert f"rerun+http://127.0.0.1:{port}/proxy (a viewer spawned for it)" in result.output
    counts = summary_of(result.output)
    for _ in range(200):  # the server saves as it receives; its process is not ours to wait for
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            time.sleep(0.1)
        except OSError:
            break
    frames, blueprints = received_in(saved)
    assert len(frames[ent.LEFT_IMAGE]) == counts["shown"] >= 1 and blueprints == 1


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--connect", "rerun+http://127.0.0.1:9876/proxy"], "--connect"),
        (["--methods", "fuzzy"], "--methods"),
        (["--matcher", "bm"], "--matcher"),
        (["--live-fast"], "--live-fast"),
    ],
)
def test_live_options_without_live_are_usage_errors(tmp_path, args, option):
    result = run("-o", tmp_path / "x.mcap", "--source", "synthetic", "--count", 1, *args)
    _clean_failure(result, 2, option, "--live")


@pytest.mark.parametrize("url", ["http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876/", "rerun+http://127.0.0.1/proxy"])
def test_a_malformed_viewer_url_is_a_usage_error(tmp_path, url):
    result = run("-o", tmp_path / "x.mcap", "--source", "synthetic", "--count", 1, "--live", "--connect", url)
    _clean_failure(result, 2, "--connect", "rerun+http://HOST:PORT/proxy")


def test_a_bare_port_is_a_viewer_on_this_machine():
    assert live_module.viewer_url("9876") == ("rerun+http://127.0.0.1:9876/proxy", "127.0.0.1", 9876)


def test_live_without_a_calibration_says_how_to_give_one_and_records_nothing(tmp_path, server):
    left, right, _ = synthetic_video(tmp_path, 3)
    out = tmp_path / "uncalibrated.mcap"
    result = run("-o", out, "--source", f"video:{left},{right}", "--live", "--connect", server.url)
    _clean_failure(result, 3, "calibration", "--calibration FILE")
    assert not out.exists() and not Path(str(out) + PARTIAL_SUFFIX).exists()


# --------------------------------------------------------------------------- the hand-off


def test_the_hand_off_keeps_the_newest_pair_and_counts_the_replaced():
    slot = live_module.LatestPair()
    pairs = [live_module.LivePair(i, None, None, i, i, i) for i in range(4)]
    assert slot.put(pairs[0]) and slot.put(pairs[1]) and slot.put(pairs[2])
    assert slot.take() is pairs[2] and slot.replaced == 2
    assert slot.put(pairs[3])
    slot.close()
    assert slot.take() is pairs[3]  # a closed slot still gives the pair waiting
    assert slot.take() is None and not slot.put(pairs[0])


# --------------------------------------------------------------------------- Ctrl-C


_CHILD = """
from workbench import cli
cli.app()
"""


def test_ctrl_c_ends_the_recording_and_the_live_stream_cleanly(tmp_path, server):
    out = tmp_path / "stopped.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, "record", "-o", str(out), "--source", "synthetic", "--size", SIZE,
         "--realtime", "--fps", "10", "--live", "--connect", server.url],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        partial = Path(str(out) + PARTIAL_SUFFIX)
        for _ in range(600):  # up to about 60 s for the recording to start
            if partial.exists() or child.poll() is not None:
                break
            time.sleep(0.1)
        assert partial.exists(), child.communicate(timeout=60)
        time.sleep(0.5)  # a few frames in
        child.send_signal(signal.SIGINT)
        stdout, stderr = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=20)
    assert child.returncode == 0, stderr
    assert "stopped by Ctrl-C" in stdout and "Traceback" not in stderr
    counts = summary_of(stdout)
    with SessionReader(out) as reader:
        assert reader.complete and reader.info.frame_count == counts["frames"] >= 1
    assert_shown_frames_arrived(server, counts, recorded=counts["frames"], methods=("fuzzy", "linear", "vdisparity"))


def test_the_live_summary_counts_and_percentiles():
    summary = live_module.LiveSummary(offered=8, shown=4, latencies_ms=np.array([10.0, 20.0, 30.0, 40.0]))
    assert summary.not_shown == 4 and summary.shown_share == 0.5
    assert summary.latency_ms(50) == 25.0 and summary.latency_ms(100) == 40.0
    nothing = live_module.LiveSummary(offered=0, shown=0, latencies_ms=np.zeros(0))
    assert nothing.shown_share == 0.0 and nothing.latency_ms(95) is None


def _static_cells(saved: Path, entity: str, component: str) -> list:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [cell for chunk in RrdReader(saved).stream() if chunk.is_static and chunk.entity_path == entity
                and component in chunk.to_record_batch().schema.names
                for cell in chunk.to_record_batch().column(component).to_pylist()]


def test_live_fast_shows_detect_s_fast_preset_while_the_recording_keeps_the_full_size(tmp_path, server):
    from freepath.stereo import FAST_ROWS

    out = tmp_path / "walk.mcap"
    result = run("-o", out, "--source", "synthetic", "--size", "410x300", "--realtime", "--fps", "10", "--count", 6,
                 "--live", "--live-fast", "--connect", server.url, "--methods", "fuzzy")
    assert result.exit_code == 0, result.output
    counts = summary_of(result.output)
    assert counts["frames"] == 6 and counts["dropped"] == 0
    assert {f.left.shape[:2] for f in frames_of(out, decode=True)} == {(300, 410)}
    server.stop()
    (resolution,) = _static_cells(server.saved, ent.LEFT_CAMERA, "Pinhole:resolution")
    assert [round(v) for v in resolution[0]] == [328, FAST_ROWS]

"""``workbench compare`` on a real Dask cluster: a ``dask scheduler`` and two ``dask worker`` processes.

Checked: the metrics and the CSV byte-identical to a serial run, with and without a state carried
along the frames; a worker killed mid-run; the scheduler from DASK_SCHEDULER_ADDRESS; an unreachable
scheduler; a chunk that fails on bad data.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from freepath import synthetic
from tests.dask_cluster import START_TIMEOUT_S, DaskCluster, free_port
from tests.workbench.commands.test_compare import COMMON, SHAPE, START_NS, write_session
from tests.workbench.commands.test_detect import rig_calibration
from tests.workbench.store.test_session import chunk_indexes
from workbench import cli, engine
from workbench.store.annotations import AnnotationStore, FrameStatus
from workbench.store.session import SessionInfo, SessionWriter

runner = CliRunner()
METHODS = ("--methods", "fuzzy,linear,vdisparity")


def compare(*args: object, env: dict[str, str] | None = None):
    return runner.invoke(cli.app, ["compare", *map(str, args)], env=env)


def outputs(folder: Path, name: str) -> tuple[str, ...]:
    return ("-o", folder / f"{name}.rrd", "--json", folder / f"{name}.json", "--csv", folder / f"{name}.csv")


def metrics_and_run(folder: Path, name: str) -> tuple[str, dict, bytes]:
    """The JSON without its run record (as text), the run record, the CSV's bytes."""
    document = json.loads((folder / f"{name}.json").read_text())
    run = document.pop("run")
    return json.dumps(document), run, (folder / f"{name}.csv").read_bytes()


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Two synthetic sessions with exact labels: 12 and 5 frames."""
    folder = tmp_path_factory.mktemp("cluster")
    write_session(folder / "a.mcap", folder / "ann", n_frames=12, rng=1)
    write_session(folder / "b.mcap", folder / "ann", n_frames=5, rng=2)
    return folder


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with DaskCluster(2, log_dir=tmp_path_factory.mktemp("dask-logs")) as running:
        yield running


@pytest.fixture(scope="module")
def serial_run(sessions):
    result = compare(sessions / "a.mcap", sessions / "b.mcap", "--annotations", sessions / "ann", *METHODS,
                     *outputs(sessions, "serial"), *COMMON)
    assert result.exit_code == 0, result.output
    return metrics_and_run(sessions, "serial")


def test_metrics_and_csv_on_the_cluster_are_byte_identical_to_serial(sessions, cluster, serial_run):
    result = compare(sessions / "a.mcap", sessions / "b.mcap", "--annotations", sessions / "ann", *METHODS,
                     *outputs(sessions, "cluster"), "--scheduler", cluster.address, *COMMON)
    assert result.exit_code == 0, result.output
    metrics, run, csv = metrics_and_run(sessions, "cluster")
    assert metrics == serial_run[0] and csv == serial_run[2]
    assert run["engine"] == "cluster" and run["workers"] == 2 and run["scheduler"] == cluster.address
    assert serial_run[1]["engine"] == "serial" and serial_run[1]["bytes_to_client"] > 0
    assert run["bytes_to_client"] == serial_run[1]["bytes_to_client"]  # the same results travel, counted alike
    assert "Dask dashboard: http://127.0.0.1:" in result.output and "on 2 Dask worker(s)" in result.output
    assert (sessions / "cluster.rrd").stat().st_size > 0


def test_a_state_carried_along_the_frames_gives_the_serial_numbers(sessions, cluster):
    # ransac's Kalman track and --temporal smoothing: a run's chunks hand the state along, in order
    common = (sessions / "a.mcap", "--annotations", sessions / "ann", "--methods", "ransac,fuzzy", "--temporal", "0.4",
              *COMMON)
    documents = []
    for name, engine_args in (("chain-serial", ()), ("chain-cluster", ("--scheduler", cluster.address))):
        result = compare(*common, *outputs(sessions, name), *engine_args)
        assert result.exit_code == 0, result.output
        documents.append(metrics_and_run(sessions, name))
    assert documents[0][0] == documents[1][0] and documents[0][2] == documents[1][2]
    assert documents[1][1]["chunks"] >= 3  # 12 frames cut for two workers: the state crossed chunk borders


def test_the_scheduler_is_taken_from_dask_scheduler_address(sessions, cluster, serial_run):
    result = compare(sessions / "a.mcap", sessions / "b.mcap", "--annotations", sessions / "ann", *METHODS,
                     *outputs(sessions, "env"), *COMMON, env={engine.SCHEDULER_ENV: cluster.address})
    assert result.exit_code == 0, result.output
    metrics, run, csv = metrics_and_run(sessions, "env")
    assert run["engine"] == "cluster" and (metrics, csv) == (serial_run[0], serial_run[2])


def test_a_worker_killed_mid_run_has_its_chunks_run_again_elsewhere(tmp_path):
    write_session(tmp_path / "long.mcap", tmp_path / "ann", n_frames=24, rng=3)
    args = (tmp_path / "long.mcap", "--annotations", tmp_path / "ann", *METHODS, *COMMON)
    result = compare(*args, *outputs(tmp_path, "serial"))
    assert result.exit_code == 0, result.output
    with DaskCluster(2, log_dir=tmp_path) as cluster:
        killed = threading.Event()
        finished = threading.Event()

        def kill_when_busy() -> None:
            # the second worker is killed once it runs a chunk, while the command still runs
            with cluster.client() as client:
                deadline = time.monotonic() + START_TIMEOUT_S
                while time.monotonic() < deadline and not finished.is_set():
                    busy = {info["name"] for address, info in client.scheduler_info()["workers"].items()
                            if client.processing().get(address)}
                    if "w1" in busy:
                        time.sleep(0.3)  # well inside its first chunk
                        if not finished.is_set():
                            cluster.kill_worker(1)
                            killed.set()
                        return
                    time.sleep(0.05)

        killer = threading.Thread(target=kill_when_busy)
        killer.start()
        try:
            result = compare(*args, *outputs(tmp_path, "killed"), "--scheduler", cluster.address)
        finally:
            finished.set()
            killer.join(timeout=START_TIMEOUT_S)
        assert result.exit_code == 0, result.output
        assert killed.is_set(), "the worker was not killed while the command ran"
        assert cluster.workers[1].returncode == -9
    serial, killed_run = metrics_and_run(tmp_path, "serial"), metrics_and_run(tmp_path, "killed")
    assert killed_run[0] == serial[0] and killed_run[2] == serial[2]


def test_an_unreachable_scheduler_is_one_message_and_nothing_is_written(sessions, monkeypatch, tmp_path):
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 2.0)
    address = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    result = compare(sessions / "a.mcap", "--annotations", sessions / "ann", *METHODS, *outputs(tmp_path, "none"),
                     "--scheduler", address, *COMMON)
    assert result.exit_code == engine.SchedulerUnreachableError.exit_code != 0
    assert f"cannot reach the Dask scheduler at {address}" in result.output and "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == []


def test_workers_and_scheduler_together_are_refused(sessions, tmp_path):
    result = compare(sessions / "a.mcap", "--annotations", sessions / "ann", *outputs(tmp_path, "x"),
                     "--workers", 2, "--scheduler", "tcp://127.0.0.1:1", *COMMON)
    assert result.exit_code == 2 and "either --workers or --scheduler" in result.output
    assert list(tmp_path.iterdir()) == []


def test_a_chunk_that_fails_on_bad_data_is_named_and_nothing_is_written(tmp_path, cluster):
    # frames 0.4 s apart: the writer closes a chunk every second, so the session has several; one is damaged
    rig = synthetic.Rig(shape=SHAPE)
    info = SessionInfo(rig="synthetic", image_shape=SHAPE, fps=2.5, start_time_ns=START_NS)
    walk = list(synthetic.walk(synthetic.default_world(), rig, 9, supersample=1, noise_grey=1.0, rng=4))
    path = tmp_path / "bad.mcap"
    with SessionWriter(path, info=info, calibration=rig_calibration(rig)) as writer:
        for frame in walk:
            time_ns = START_NS + frame.index * 400_000_000
            writer.write_frame(frame.index, frame.left, frame.right, left_time_ns=time_ns, right_time_ns=time_ns)
    store = AnnotationStore.for_session(tmp_path / "ann", path)
    for frame in walk:
        store.write(frame.index, frame.labels, status=FrameStatus.IMPORTED, capture_time_ns=START_NS)
    chunks = sorted(chunk_indexes(path), key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    data = bytearray(path.read_bytes())
    data[chunks[1].chunk_start_offset + chunks[1].chunk_length // 2] ^= 0x01
    path.write_bytes(bytes(data))
    out = tmp_path / "out"
    result = compare(path, "--annotations", tmp_path / "ann", *METHODS, *outputs(out, "bad"),
                     "--scheduler", cluster.address, *COMMON)
    assert result.exit_code != 0 and "Traceback" not in result.output
    message = result.output.strip().splitlines()[-1]
    assert f"session {path}, frame" in message and "is damaged" in message and "nothing was written" in message
    assert not out.exists() or list(out.iterdir()) == []
    np.testing.assert_array_equal(store.read_mask(0), walk[0].labels)  # the inputs untouched

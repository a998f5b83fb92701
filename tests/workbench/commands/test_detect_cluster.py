"""``workbench detect A.mcap B.mcap -o DIR/``: one recording per session, serial or on a real Dask cluster."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from tests.dask_cluster import DaskCluster
from tests.s3_server import s3_env, s3_server  # noqa: F401 - fixtures
from tests.workbench.commands.test_detect import write_walk
from tests.workbench.test_pipeline_stream import _contents
from workbench import cli
from workbench.store import locations

runner = CliRunner()
METHODS = "fuzzy,vdisparity,ransac"  # ransac tracks its plane: the chunks of a session hand the track along


def detect(*args: object):
    return runner.invoke(cli.app, ["detect", *map(str, args)])


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sessions")
    return [write_walk(folder / "a.mcap", n_frames=10), write_walk(folder / "b.mcap", n_frames=4)]


def test_several_sessions_write_one_recording_each_the_same_on_a_cluster(sessions, tmp_path):
    result = detect(*sessions, "-o", tmp_path / "serial", "--methods", METHODS)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "serial").iterdir()) == ["a.rrd", "b.rrd"]
    with DaskCluster(2, log_dir=tmp_path) as cluster:
        result = detect(*sessions, "-o", tmp_path / "cluster", "--methods", METHODS, "--scheduler", cluster.address)
    assert result.exit_code == 0, result.output
    assert "on 2 Dask worker(s)" in result.output and "MB per frame" in result.output
    assert sorted(p.name for p in (tmp_path / "cluster").iterdir()) == ["a.rrd", "b.rrd"]
    for name in ("a.rrd", "b.rrd"):
        serial, clustered = _contents(tmp_path / "serial" / name), _contents(tmp_path / "cluster" / name)
        assert len(serial) > 3 * 4 and serial.keys() == clustered.keys()
        assert [key for key in serial if serial[key] != clustered[key]] == []


def test_several_sessions_need_a_folder_and_different_names(sessions, tmp_path):
    result = detect(*sessions, "-o", tmp_path / "one.rrd")
    assert result.exit_code == 2 and "a folder for the 2 sessions" in result.output
    twin = tmp_path / "other"
    twin.mkdir()
    copy = twin / "a.mcap"
    copy.write_bytes(sessions[0].read_bytes())
    result = detect(sessions[0], copy, "-o", tmp_path / "out")
    assert result.exit_code == 2 and "different file names" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other"]


def test_s3_sessions_write_their_recordings_to_an_s3_folder(sessions, s3_env, tmp_path):
    server = s3_env
    bucket = server.make_bucket("walks")
    for path in sessions:
        locations.upload_file(path, f"{bucket}/in/{path.name}")
    result = detect(f"{bucket}/in/a.mcap", f"{bucket}/in/b.mcap", "-o", f"{bucket}/out", "--methods", "vdisparity")
    assert result.exit_code == 0, result.output
    assert {"out/a.rrd", "out/b.rrd"} <= set(server.keys("walks"))
    local = detect(sessions[0], "-o", tmp_path / "a.rrd", "--methods", "vdisparity")
    assert local.exit_code == 0, local.output
    (tmp_path / "remote.rrd").write_bytes(server.get("walks", "out/a.rrd"))
    assert _contents(tmp_path / "remote.rrd") == _contents(tmp_path / "a.rrd")

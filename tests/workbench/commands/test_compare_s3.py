"""``workbench compare`` with s3:// sessions, annotations and outputs, on a real Dask cluster and a local S3 server.

The moto server runs on 127.0.0.1; the ``dask scheduler`` and two ``dask worker`` processes get its
address and credentials in their environment, as workers on a real cluster would get theirs.
"""

from __future__ import annotations

import json

import boto3
import pytest
from typer.testing import CliRunner

from tests.dask_cluster import DaskCluster
from tests.s3_server import s3_env, s3_server  # noqa: F401 - fixtures
from tests.workbench.commands.test_compare import COMMON, write_session
from workbench import cli

runner = CliRunner()
METHODS = ("--methods", "fuzzy,linear,vdisparity")


def compare(*args: object):
    return runner.invoke(cli.app, ["compare", *map(str, args)])


def upload_tree(server, bucket: str, folder, prefix: str) -> None:
    client = boto3.client("s3", endpoint_url=server.endpoint_url, region_name="us-east-1",
                          aws_access_key_id="testing", aws_secret_access_key="testing")
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        client.upload_file(str(path), bucket, f"{prefix}/{path.relative_to(folder).as_posix()}")


def without_run(text: str) -> str:
    document = json.loads(text)
    document.pop("run")
    return json.dumps(document)


def test_s3_sessions_annotations_and_outputs_on_a_cluster_equal_a_local_serial_run(s3_env, tmp_path):
    server = s3_env
    write_session(tmp_path / "a.mcap", tmp_path / "ann", n_frames=6, rng=5)
    write_session(tmp_path / "b.mcap", tmp_path / "ann", n_frames=3, rng=6)
    local = compare(tmp_path / "a.mcap", tmp_path / "b.mcap", "--annotations", tmp_path / "ann", *METHODS,
                    "-o", tmp_path / "local.rrd", "--json", tmp_path / "local.json", "--csv", tmp_path / "local.csv",
                    *COMMON)
    assert local.exit_code == 0, local.output
    bucket = server.make_bucket("walks")
    upload_tree(server, "walks", tmp_path, "data")  # the sessions and ann/<stem>/ (index and masks)
    sessions = (f"{bucket}/data/a.mcap", f"{bucket}/data/b.mcap")
    outputs = ("-o", f"{bucket}/out/report.rrd", "--json", f"{bucket}/out/m.json", "--csv", f"{bucket}/out/m.csv")
    with DaskCluster(2, env=server.env, log_dir=tmp_path) as cluster:
        result = compare(*sessions, "--annotations", f"{bucket}/data/ann", *METHODS, *outputs,
                         "--scheduler", cluster.address, *COMMON)
        assert result.exit_code == 0, result.output
        assert {"out/report.rrd", "out/m.json", "out/m.csv"} <= set(server.keys("walks"))
        remote_json = server.get("walks", "out/m.json").decode()
        assert without_run(remote_json) == without_run((tmp_path / "local.json").read_text())
        assert server.get("walks", "out/m.csv") == (tmp_path / "local.csv").read_bytes()
        assert server.get("walks", "out/report.rrd")[:4] == (tmp_path / "local.rrd").read_bytes()[:4]
        assert json.loads(remote_json)["run"]["engine"] == "cluster"
        # an existing output is kept without --overwrite, before any work
        again = compare(*sessions, "--annotations", f"{bucket}/data/ann", *METHODS, *outputs,
                        "--scheduler", cluster.address, *COMMON)
    assert again.exit_code == 4 and "exists" in again.output and "Traceback" not in again.output
    assert server.get("walks", "out/m.csv") == (tmp_path / "local.csv").read_bytes()


@pytest.mark.parametrize("where", ["inside the store", "the session itself"])
def test_an_s3_output_that_is_an_input_is_refused(s3_env, tmp_path, where):
    server = s3_env
    write_session(tmp_path / "a.mcap", tmp_path / "ann", n_frames=2, rng=7)
    bucket = server.make_bucket("walks")
    upload_tree(server, "walks", tmp_path, "data")
    before = {key: server.get("walks", key) for key in server.keys("walks")}
    option, output, word = {
        "inside the store": ("-o", f"{bucket}/data/ann/a/report.rrd", "annotation store"),
        # refused already by its name (an equal input of the same suffix: test_locations.py)
        "the session itself": ("--json", f"{bucket}/data/a.mcap", "ending in .json"),
    }[where]
    extra = () if option == "-o" else ("-o", tmp_path / "r.rrd")
    result = compare(f"{bucket}/data/a.mcap", "--annotations", f"{bucket}/data/ann", *METHODS,
                     option, output, *extra, "--overwrite", *COMMON)
    assert result.exit_code != 0 and word in result.output and "Traceback" not in result.output
    assert {key: server.get("walks", key) for key in server.keys("walks")} == before  # nothing written or replaced
    assert not (tmp_path / "r.rrd").exists()


@pytest.mark.parametrize("where", ["session", "annotations"])
def test_a_missing_s3_input_is_one_message(s3_env, tmp_path, where):
    server = s3_env
    write_session(tmp_path / "a.mcap", tmp_path / "ann", n_frames=2, rng=8)
    bucket = server.make_bucket("walks")
    upload_tree(server, "walks", tmp_path, "data")
    session = f"{bucket}/data/{'gone' if where == 'session' else 'a'}.mcap"
    root = f"{bucket}/data/{'gone' if where == 'annotations' else 'ann'}"
    result = compare(session, "--annotations", root, *METHODS, "-o", tmp_path / "x.rrd", *COMMON)
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert ("gone.mcap" in result.output) if where == "session" else ("no ground truth" in result.output)
    assert not (tmp_path / "x.rrd").exists()


def test_tune_reads_s3_inputs_and_writes_s3_outputs_as_a_local_run(s3_env, tmp_path):
    server = s3_env
    write_session(tmp_path / "walk.mcap", tmp_path / "ann", n_frames=4, rng=9)
    common = ("--methods", "linear", "--max-rounds", 1, "--widen-steps", 0, *COMMON)
    local = runner.invoke(cli.app, ["tune", str(tmp_path / "walk.mcap"), "--annotations", str(tmp_path / "ann"),
                                    "-o", str(tmp_path / "p.json"), "--report", str(tmp_path / "r.json"),
                                    *map(str, common)])
    assert local.exit_code == 0, local.output
    bucket = server.make_bucket("walks")
    upload_tree(server, "walks", tmp_path, "data")
    remote = runner.invoke(cli.app, ["tune", f"{bucket}/data/walk.mcap", "--annotations", f"{bucket}/data/ann",
                                     "-o", f"{bucket}/out/p.json", "--report", f"{bucket}/out/r.json",
                                     *map(str, common)])
    assert remote.exit_code == 0, remote.output
    tuned = json.loads(server.get("walks", "out/p.json"))
    expected = json.loads((tmp_path / "p.json").read_text())
    assert tuned["methods"] == expected["methods"]  # the source names differ: the paths written
    record = json.loads(server.get("walks", "out/r.json"))
    assert record["methods"] == json.loads((tmp_path / "r.json").read_text())["methods"]
    assert record["params_file"] == f"{bucket}/out/p.json"

"""Locations: local paths and s3:// URLs, against a real S3 server (moto's server mode on 127.0.0.1).

Names without a server; then reads and writes, the listing cache, the output
checks, local snapshots of a store folder and their limits, and the errors of
a missing object, an endpoint that does not answer and missing credentials.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.s3_server import free_port, s3_env, s3_server  # noqa: F401 - fixtures
from workbench.errors import UsageError, exit_code_for
from workbench.store import locations
from workbench.store.annotations import AnnotationStore
from workbench.store.files import (
    OutputError,
    OutputExistsError,
    OutputIsInputError,
    check_output,
)
from workbench.store.limits import LimitExceededError
from workbench.store.locations import LocationError

BUCKET = "bench-bucket"


@pytest.fixture
def bucket(s3_env):
    """An empty bucket on the test's server: ``s3://bench-bucket``."""
    return s3_env.make_bucket(BUCKET)


# --------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------


@pytest.mark.parametrize("text, expected", [
    ("s3://bucket/walk.mcap", True), ("S3://bucket/walk.mcap", True), ("gs://b/k", True), ("memory://x", True),
    ("simplecache::s3://bucket/k", True), ("file:///tmp/walk.mcap", False), ("/tmp/walk.mcap", False),
    ("walk.mcap", False), ("runs/s3:/walk.mcap", False), ("C:\\walk.mcap", False), ("", False),
])
def test_is_url(text, expected):
    assert locations.is_url(text) is expected


def test_a_path_object_is_never_a_url():
    assert locations.is_url(Path("s3://bucket/walk.mcap")) is False
    assert isinstance(locations.as_location(Path("s3://bucket/walk.mcap")), Path)


def test_locations_are_paths_for_local_files_and_strings_for_urls():
    assert locations.as_location("runs/walk.mcap") == Path("runs/walk.mcap")
    assert locations.as_location("file:///tmp/a%20b.mcap") == Path("/tmp/a b.mcap")
    assert locations.as_location("s3://bucket/walk.mcap") == "s3://bucket/walk.mcap"
    with pytest.raises(UsageError, match="a URL naming a bucket"):
        locations.as_location("s3://")


def test_join_name_and_stem_of_paths_and_urls():
    assert locations.join("s3://bucket/annotations/", "walk", "index.sqlite3") == "s3://bucket/annotations/walk/index.sqlite3"
    assert locations.join("s3://bucket", "/runs/", "", "out.json") == "s3://bucket/runs/out.json"
    assert locations.join("s3://bucket/x") == "s3://bucket/x"
    assert locations.join("runs", "walk", "out.json") == Path("runs/walk/out.json")
    assert locations.name("s3://bucket/runs/walk.mcap") == "walk.mcap"
    assert locations.name("s3://bucket/annotations/walk/") == "walk"
    assert locations.name("s3://bucket") == "bucket"
    assert locations.name(Path("/data/walk.mcap")) == "walk.mcap"
    assert locations.stem("s3://bucket/runs/walk.mcap") == "walk"
    assert locations.stem("s3://bucket/runs/walk.mcap.partial") == "walk.mcap"
    assert locations.stem("runs/walk.mcap") == "walk"


def test_a_session_stem_and_its_store_of_a_url_are_those_of_the_file_name(tmp_path):
    from workbench.store.annotations import session_stem

    assert session_stem("s3://bucket/runs/walk.mcap") == "walk"
    assert session_stem("s3://bucket/runs/walk.mcap.partial") == "walk"


# --------------------------------------------------------------------------
# Reads and writes
# --------------------------------------------------------------------------


def test_write_bytes_then_read_back_from_s3(bucket, s3_env):
    url = locations.join(bucket, "runs", "out.json")
    assert not locations.exists(url)
    locations.write_bytes(url, b'{"a": 1}')
    assert s3_env.get(BUCKET, "runs/out.json") == b'{"a": 1}'  # as the server holds it
    assert locations.exists(url) and locations.exists(locations.join(bucket, "runs"))
    assert locations.input_size(url) == 8
    with locations.open_input(url) as file:
        assert file.seekable()
        file.seek(6)
        assert file.read() == b"1}"
        file.seek(0)
        assert file.read(5) == b'{"a":'
    locations.write_bytes(url, b"[]")  # replaced whole
    with locations.open_input(url) as file:
        assert file.read() == b"[]"
    assert s3_env.keys(BUCKET) == ["runs/out.json"]  # one object, no temporary key left


def test_write_bytes_and_upload_file_locally_are_atomic_writes(tmp_path):
    target = tmp_path / "out.json"
    locations.write_bytes(target, b"one")
    assert target.read_bytes() == b"one" and locations.exists(target) and locations.input_size(target) == 3
    source = tmp_path / "made.rrd"
    source.write_bytes(os.urandom(3 << 20))
    locations.upload_file(source, tmp_path / "copy.rrd")
    assert (tmp_path / "copy.rrd").read_bytes() == source.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.rrd", "made.rrd", "out.json"]  # no temporary file


def test_upload_file_puts_one_object(bucket, s3_env, tmp_path):
    source = tmp_path / "walk.rrd"
    source.write_bytes(os.urandom(1 << 20))
    locations.upload_file(source, f"{bucket}/detect/walk.rrd")
    assert s3_env.keys(BUCKET) == ["detect/walk.rrd"]
    assert s3_env.get(BUCKET, "detect/walk.rrd") == source.read_bytes()
    with pytest.raises(FileNotFoundError):
        locations.upload_file(tmp_path / "none.rrd", f"{bucket}/detect/none.rrd")


def test_exists_sees_an_object_written_after_a_listing(bucket, s3_env):
    """s3fs keeps its listings; a later write (here by another client) must still be seen."""
    import fsspec

    locations.write_bytes(f"{bucket}/runs/a.json", b"a")
    assert not locations.exists(f"{bucket}/runs/b.json")
    fs, _ = fsspec.core.url_to_fs(bucket)
    assert fs.ls(f"{BUCKET}/runs") == [f"{BUCKET}/runs/a.json"]  # the listing is now cached
    s3_env._client().put_object(Bucket=BUCKET, Key="runs/b.json", Body=b"b")  # another process's write
    assert fs.exists(f"{BUCKET}/runs/b.json") is False  # what the cache alone says
    assert locations.exists(f"{bucket}/runs/b.json")
    assert locations.input_size(f"{bucket}/runs/b.json") == 1


def test_the_read_cache_keeps_a_few_ranges_and_fetches_each_byte_it_gives():
    data = np.random.default_rng(1).bytes(1000)
    calls = []

    def fetcher(start, end):
        calls.append((start, end))
        return data[start:end]

    cache = locations._recent_ranges()(10, fetcher, len(data), keep=2)
    assert cache._fetch(0, 5) == data[0:5] and cache._fetch(900, 905) == data[900:905]
    assert cache._fetch(2, 4) == data[2:4] and cache._fetch(902, 904) == data[902:904]  # both kept: no request
    assert calls == [(0, 15), (900, 915)]
    assert cache._fetch(100, 600) == data[100:600] and calls[-1] == (100, 610)  # a large read is one request
    assert cache._fetch(605, 700) == data[605:700] and calls[-1] == (610, 710)  # only the rest is fetched
    assert cache._fetch(0, 5) == data[0:5] and calls[-1] == (0, 15)  # the oldest range was dropped
    assert cache._fetch(995, 2000) == data[995:] and cache._fetch(1000, 1001) == b""
    rng = np.random.default_rng(2)
    for start in rng.integers(0, 1000, 200):
        end = int(start + rng.integers(1, 80))
        assert cache._fetch(int(start), end) == data[start:end]


def test_a_missing_object_or_bucket_is_file_not_found_carrying_the_url(bucket):
    for url in (f"{bucket}/none.mcap", "s3://no-such-bucket-here/none.mcap"):
        with pytest.raises(FileNotFoundError) as caught:
            with locations.open_input(url):
                pass
        assert caught.value.filename == url
        with pytest.raises(FileNotFoundError) as caught:
            locations.input_size(url)
        assert caught.value.filename == url
        assert not locations.exists(url)
    with pytest.raises(FileNotFoundError) as caught:
        with locations.open_input(Path("/nonexistent/walk.mcap")):
            pass
    assert caught.value.filename == "/nonexistent/walk.mcap"


def test_a_scheme_without_an_implementation_is_one_clear_error():
    for url, reason in (("nosuchscheme://bucket/x", "Protocol not known"), ("gs://bucket/x", "install gcsfs")):
        if reason == "install gcsfs" and importlib.util.find_spec("gcsfs") is not None:
            continue
        with pytest.raises(LocationError, match=f"no filesystem for its scheme .*{reason}") as caught:
            locations.exists(url)
        assert caught.value.exit_code == 4 and "\n" not in str(caught.value)


# --------------------------------------------------------------------------
# Output checks
# --------------------------------------------------------------------------


def test_an_existing_output_needs_overwrite(bucket):
    url = f"{bucket}/runs/compare.json"
    assert locations.check_output_location(url, overwrite=False, suffixes=(".json",)) == url  # not there: fine
    locations.write_bytes(url, b"{}")
    with pytest.raises(OutputExistsError, match="--overwrite") as caught:
        locations.check_output_location(url, overwrite=False, option="--json", suffixes=(".json",))
    assert str(caught.value).startswith(f"--json {url} exists")
    assert locations.check_output_location(url, overwrite=True, suffixes=(".json",)) == url


def test_a_wrong_suffix_is_the_usage_error_of_a_local_output(bucket, tmp_path):
    with pytest.raises(UsageError) as local:
        check_output(tmp_path / "out.csv", overwrite=False, option="--json", suffixes=(".json",))
    with pytest.raises(UsageError) as remote:
        locations.check_output_location(f"{bucket}/out.csv", overwrite=False, option="--json", suffixes=(".json",))
    assert remote.value.expected == local.value.expected == "a file name ending in .json"
    assert remote.value.option == "--json" and exit_code_for(remote.value) == 2


def test_an_output_that_is_an_input_is_refused_even_with_overwrite(bucket):
    session = f"{bucket}/sessions/walk.mcap"
    locations.write_bytes(session, b"x")
    for output in (session, session.replace("s3://", "s3a://")):
        with pytest.raises(OutputIsInputError, match="also an input"):
            locations.check_output_location(output, overwrite=True, inputs=(None, Path("walk.mcap"), session))
    # another object of the same name elsewhere is no input
    assert locations.check_output_location(f"{bucket}/out/walk.mcap", overwrite=True, inputs=(session,))


def test_an_output_inside_an_annotation_store_is_refused(bucket, s3_env):
    locations.write_bytes(f"{bucket}/annotations/walk/index.sqlite3", b"SQLite format 3\0")
    for output in (f"{bucket}/annotations/walk/compare.json", f"{bucket}/annotations/walk/masks/compare.json"):
        with pytest.raises(OutputIsInputError, match="inside the annotation store s3://bench-bucket/annotations/walk"):
            locations.check_output_location(output, overwrite=True, suffixes=(".json",))
    with pytest.raises(OutputIsInputError, match="annotation store"):
        locations.check_output_location(f"{bucket}/annotations/walk", overwrite=True, folder=True)
    # beside the store, not in it: allowed
    assert locations.check_output_location(f"{bucket}/annotations/compare.json", overwrite=False)
    # a version-1 store: its manifest beside its lock; a manifest alone is some other folder's file
    locations.write_bytes(f"{bucket}/old/walk/manifest.json", b"{}")
    assert locations.check_output_location(f"{bucket}/old/walk/out.json", overwrite=False)
    locations.write_bytes(f"{bucket}/old/walk/.lock", b"")
    with pytest.raises(OutputIsInputError, match="annotation store"):
        locations.check_output_location(f"{bucket}/old/walk/out.json", overwrite=False)


def test_an_output_that_is_a_folder_or_in_no_bucket_is_refused(bucket):
    locations.write_bytes(f"{bucket}/runs/a/one.json", b"1")
    with pytest.raises(OutputError, match="it is a folder"):
        locations.check_output_location(f"{bucket}/runs/a", overwrite=True)
    assert locations.check_output_location(f"{bucket}/runs/a", overwrite=False, folder=True) == f"{bucket}/runs/a"
    with pytest.raises(OutputError, match="not a folder"):
        locations.check_output_location(f"{bucket}/runs/a/one.json", overwrite=True, folder=True)
    with pytest.raises(OutputError, match="its bucket no-such-bucket-here does not exist"):
        locations.check_output_location("s3://no-such-bucket-here/out.json", overwrite=False)


def test_a_local_output_is_checked_by_check_output(tmp_path):
    session = tmp_path / "walk.mcap"
    session.write_bytes(b"x")
    with pytest.raises(OutputIsInputError):
        locations.check_output_location(str(session), overwrite=True, inputs=("s3://bucket/walk.mcap", session))
    made = locations.check_output_location(str(tmp_path / "new" / "out.json"), overwrite=False, suffixes=(".json",))
    assert made == tmp_path / "new" / "out.json" and made.parent.is_dir()  # check_output made its folder


# --------------------------------------------------------------------------
# Local snapshots
# --------------------------------------------------------------------------


def _upload_folder(folder: Path, url: str) -> None:
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            locations.upload_file(path, locations.join(url, path.relative_to(folder).as_posix()))


def test_a_snapshot_of_a_store_folder_is_a_store_that_reads(bucket, tmp_path):
    mask = np.random.default_rng(0).choice(np.array([0, 1, 255], np.uint8), size=(12, 20))
    local = AnnotationStore(tmp_path / "ann", "walk", session_id="id-walk")
    local.write(3, mask, status="reviewed", capture_time_ns=1, params={})
    _upload_folder(local.folder, f"{bucket}/annotations/walk")
    locations.write_bytes(f"{bucket}/annotations/walk2/index.sqlite3", b"another session's")  # a sibling prefix
    with locations.local_snapshot(f"{bucket}/annotations/walk/") as copy:
        assert copy.name == "walk" and copy.is_dir()
        names = sorted(p.relative_to(copy).as_posix() for p in copy.rglob("*") if p.is_file())
        assert names == sorted(p.relative_to(local.folder).as_posix() for p in local.folder.rglob("*") if p.is_file())
        store = AnnotationStore(copy.parent, copy.name)
        assert [record.index for record in store.frames()] == [3]
        np.testing.assert_array_equal(store.read_mask(3), mask)
    assert not copy.exists() and not copy.parent.exists()  # removed afterwards


def test_a_snapshot_of_a_missing_folder_does_not_exist(bucket):
    with locations.local_snapshot(f"{bucket}/annotations/none") as copy:
        assert copy.name == "none" and not copy.exists() and copy.parent.is_dir()


def test_a_snapshot_of_a_local_folder_is_the_folder(tmp_path):
    with locations.local_snapshot(tmp_path) as copy:
        assert copy == tmp_path


def test_a_snapshot_beyond_its_limits_is_refused_before_any_download(bucket, monkeypatch):
    for index in range(3):
        locations.write_bytes(f"{bucket}/annotations/walk/{index:06d}.png", bytes(400_000))
    monkeypatch.setenv("WORKBENCH_MAX_SNAPSHOT_FILES", "2")
    with pytest.raises(LimitExceededError, match="WORKBENCH_MAX_SNAPSHOT_FILES") as caught:
        with locations.local_snapshot(f"{bucket}/annotations/walk"):
            pytest.fail("the snapshot was made")
    assert "3 files, more than the limit of 2 files" in str(caught.value)
    monkeypatch.setenv("WORKBENCH_MAX_SNAPSHOT_FILES", "3")
    monkeypatch.setenv("WORKBENCH_MAX_SNAPSHOT_MB", "1")
    with pytest.raises(LimitExceededError, match="WORKBENCH_MAX_SNAPSHOT_MB"):
        with locations.local_snapshot(f"{bucket}/annotations/walk"):
            pytest.fail("the snapshot was made")
    monkeypatch.setenv("WORKBENCH_MAX_SNAPSHOT_MB", "2")
    with locations.local_snapshot(f"{bucket}/annotations/walk") as copy:
        assert len(list(copy.iterdir())) == 3


def test_a_snapshot_of_an_object_is_refused(bucket):
    locations.write_bytes(f"{bucket}/annotations/walk", b"not a folder")
    with pytest.raises(LocationError, match="is an object, not a folder"):
        with locations.local_snapshot(f"{bucket}/annotations/walk"):
            pytest.fail("the snapshot was made")


# --------------------------------------------------------------------------
# A store that cannot be used
# --------------------------------------------------------------------------


def _no_server(monkeypatch) -> str:
    """Point s3fs at a port where nothing listens, with one attempt per request (botocore's own variable)."""
    from tests.s3_server import clear_s3fs_cache

    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    clear_s3fs_cache()
    return "s3://bench-bucket/sessions/walk.mcap"


def test_an_endpoint_that_does_not_answer_is_one_location_error(s3_env, monkeypatch, tmp_path):
    url = _no_server(monkeypatch)
    calls = [
        lambda: locations.open_input(url).__enter__(),
        lambda: locations.exists(url),
        lambda: locations.input_size(url),
        lambda: locations.write_bytes(url, b"x"),
        lambda: locations.check_output_location(url, overwrite=True),
        lambda: locations.local_snapshot(url).__enter__(),
    ]
    for call in calls:
        with pytest.raises(LocationError) as caught:
            call()
        message = str(caught.value)
        assert message.startswith(url) and "Could not connect to the endpoint URL" in message
        assert "AWS_ENDPOINT_URL" in message and "\n" not in message
        assert exit_code_for(caught.value) == 4


def test_missing_credentials_are_one_location_error(s3_env, monkeypatch):
    from tests.s3_server import clear_s3fs_cache

    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.delenv(name)
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")  # no instance metadata service to ask
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    clear_s3fs_cache()
    with pytest.raises(LocationError, match="Unable to locate credentials") as caught:
        with locations.open_input("s3://bench-bucket/walk.mcap"):
            pass
    assert "AWS_ACCESS_KEY_ID" in str(caught.value)


def test_the_fsspec_configuration_variables_point_s3fs_at_a_server(bucket, s3_env):
    """``FSSPEC_S3_ENDPOINT_URL`` instead of ``AWS_ENDPOINT_URL`` (read when fsspec is imported: a new process)."""
    locations.write_bytes(f"{bucket}/x.bin", b"through fsspec's configuration")
    env = {k: v for k, v in os.environ.items() if k != "AWS_ENDPOINT_URL"}
    env["FSSPEC_S3_ENDPOINT_URL"] = s3_env.endpoint_url
    code = "from workbench.store import locations\nwith locations.open_input('s3://bench-bucket/x.bin') as f: print(f.read().decode())"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).parents[3])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "through fsspec's configuration"

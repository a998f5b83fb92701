"""A real S3 server on 127.0.0.1 (moto's server mode), for the tests of s3:// sessions, annotation roots and outputs.

:class:`S3Server` starts ``python -m moto.server -H 127.0.0.1 -p PORT`` as a
subprocess and waits (bounded) until it answers; :attr:`S3Server.env` is the
environment a process needs to reach it (the test process through the
:func:`s3_env` fixture, dask workers through their own environment). The
fixtures: ``s3_server`` (one server per test module) and ``s3_env`` (per
test: the server emptied, the environment set, s3fs's cached filesystems
dropped). A test module uses them with
``from tests.s3_server import s3_env, s3_server  # noqa: F401``.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest
from tests.ports import free_port, stop

#: Credentials moto accepts (any); the region s3fs and botocore need to sign.
CREDENTIALS = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}
#: Variables of the test process's environment that would send requests elsewhere or sign them otherwise.
_FOREIGN = ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_SECURITY_TOKEN", "AWS_ENDPOINT_URL_S3")


class ServerError(RuntimeError):
    """The server could not be started (moto is not installed, it exited, or it did not answer in time)."""


def moto_available() -> bool:
    """moto's server mode is installed (``moto[server]``: moto, flask and werkzeug)."""
    return all(importlib.util.find_spec(name) is not None for name in ("moto", "flask", "werkzeug"))


class S3Server:
    """moto's S3 server on a free port of 127.0.0.1, answering when constructed; a context manager.

    Attributes
    ----------
    endpoint_url : str
        ``http://127.0.0.1:PORT``.
    env : dict of str to str
        ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``,
        ``AWS_DEFAULT_REGION`` (and ``NO_PROXY`` for 127.0.0.1): what a
        process (a test, a dask worker) needs in its environment to reach it.
    """

    START_TIMEOUT_S = 30.0

    def __init__(self) -> None:
        if not moto_available():
            raise ServerError("moto[server] is not installed (pip install 'moto[server]')")
        self.port = free_port()
        self.endpoint_url = f"http://127.0.0.1:{self.port}"
        self.env = {"AWS_ENDPOINT_URL": self.endpoint_url, **CREDENTIALS, "NO_PROXY": "127.0.0.1,localhost"}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + self.START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise ServerError(f"python -m moto.server exited with {self.process.returncode}")
            try:
                self._api("GET", "/moto-api/data.json")
                return
            except (OSError, urllib.error.URLError):
                time.sleep(0.1)
        self.stop()
        raise ServerError(f"python -m moto.server did not answer within {self.START_TIMEOUT_S:g} s")

    def _api(self, method: str, path: str) -> bytes:
        request = urllib.request.Request(self.endpoint_url + path, method=method)
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never through a proxy
        with opener.open(request, timeout=5) as response:
            return response.read()

    def _client(self):
        import boto3  # a requirement of moto

        return boto3.client("s3", endpoint_url=self.endpoint_url, region_name=CREDENTIALS["AWS_DEFAULT_REGION"],
                            aws_access_key_id=CREDENTIALS["AWS_ACCESS_KEY_ID"],
                            aws_secret_access_key=CREDENTIALS["AWS_SECRET_ACCESS_KEY"])

    def make_bucket(self, name: str) -> str:
        """Create bucket `name`; returns ``s3://name``."""
        self._client().create_bucket(Bucket=name)
        return f"s3://{name}"

    def keys(self, bucket: str) -> list[str]:
        """Every key of `bucket`, sorted (read by the server's own client, not through the code under test)."""
        pages = self._client().get_paginator("list_objects_v2").paginate(Bucket=bucket)
        return sorted(item["Key"] for page in pages for item in page.get("Contents", ()))

    def get(self, bucket: str, key: str) -> bytes:
        return self._client().get_object(Bucket=bucket, Key=key)["Body"].read()

    def reset(self) -> None:
        """Empty the server: every bucket and object gone."""
        self._api("POST", "/moto-api/reset")

    def stop(self) -> None:
        stop(self.process)

    def __enter__(self) -> S3Server:
        return self

    def __exit__(self, *exc_info) -> bool:
        self.stop()
        return False


def clear_s3fs_cache() -> None:
    """Drop s3fs's cached filesystem instances, which keep the endpoint and credentials they were made with."""
    try:
        import s3fs
    except ImportError:
        return
    s3fs.S3FileSystem.clear_instance_cache()


def set_environment(monkeypatch: pytest.MonkeyPatch, server: S3Server) -> None:
    """Point this process at `server`: its :attr:`~S3Server.env`, without variables that would lead elsewhere."""
    for name in _FOREIGN:
        monkeypatch.delenv(name, raising=False)
    for name, value in server.env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("AWS_CONFIG_FILE", os.devnull)  # no profile of the machine's user
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", os.devnull)
    clear_s3fs_cache()


@pytest.fixture(scope="module")
def s3_server():
    """One moto S3 server for a test module; the module is skipped when moto[server] is not installed."""
    if not moto_available():
        pytest.skip("moto[server] is not installed: the s3:// tests need a local S3 server (pip install 'moto[server]')")
    with S3Server() as server:
        yield server


@pytest.fixture
def s3_env(s3_server, monkeypatch):
    """The module's server, emptied, with the test process's environment pointed at it; yields the server."""
    s3_server.reset()
    set_environment(monkeypatch, s3_server)
    yield s3_server
    clear_s3fs_cache()


__all__ = ["S3Server", "ServerError", "clear_s3fs_cache", "free_port", "moto_available", "s3_env", "s3_server",
           "set_environment"]

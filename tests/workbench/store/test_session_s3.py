"""Sessions read from s3:// (moto's server on 127.0.0.1): the same frames as the local file, and only the chunks asked for.

The bytes fetched are counted at s3fs's one call per ranged GET
(``S3File._fetch_range``), so a read that fetched whole chunks it does not
need fails the test.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.s3_server import s3_env, s3_server  # noqa: F401 - fixtures
from tests.workbench.store.test_calibration_file import (
    assert_same_calibration,
    chessboard_like,
)
from tests.workbench.store.test_session import make_info, times, without_summary
from workbench.store import locations
from workbench.store.annotations import AnnotationStore
from workbench.store.session import (
    ImageFormat,
    NotASessionError,
    SessionReader,
    SessionWriter,
)

BUCKET = "session-bucket"
SHAPE = (120, 200)  # lopsided
FRAMES = 90
CHUNK_NS = 500_000_000  # 15 frames a chunk: 6 chunks of about 1.4 MB, each far above the read block


@pytest.fixture(scope="module")
def local_session(tmp_path_factory):
    """A complete session of 6 chunks of noise PNGs (incompressible, so chunks are large), with calibration and names."""
    path = tmp_path_factory.mktemp("s3-session") / "walk.mcap"
    rng = np.random.default_rng(11)
    calibration = dataclasses.replace(chessboard_like(), image_shape=SHAPE)
    with SessionWriter(path, info=make_info(image_shape=SHAPE), calibration=calibration, calibration_rms_px=0.25,
                       image_format=ImageFormat.PNG, max_chunk_duration_ns=CHUNK_NS) as writer:
        for index in range(FRAMES):
            left = rng.integers(0, 256, SHAPE, dtype=np.uint8)
            right = rng.integers(0, 256, (*SHAPE, 3), dtype=np.uint8)
            left_ns, right_ns = times(index)
            writer.write_frame(index, left, right, left_time_ns=left_ns, right_time_ns=right_ns,
                               source_name=f"frame_{index:04d}.png")
    return path


@pytest.fixture
def uploaded(s3_env, local_session):
    """``s3://session-bucket/runs/walk.mcap``, the local session uploaded."""
    bucket = s3_env.make_bucket(BUCKET)
    url = f"{bucket}/runs/walk.mcap"
    locations.upload_file(local_session, url)
    return url


class Fetches:
    """Every ranged GET a session file makes: ``(start, end)`` at s3fs's ``S3File._fetch_range``."""

    def __init__(self, monkeypatch) -> None:
        import s3fs.core

        self.ranges: list[tuple[int, int]] = []
        original = s3fs.core.S3File._fetch_range

        def counting(file, start, end):
            self.ranges.append((start, end))
            return original(file, start, end)

        monkeypatch.setattr(s3fs.core.S3File, "_fetch_range", counting)

    @property
    def bytes(self) -> int:
        return sum(end - start for start, end in self.ranges)

    def covered(self, start: int, end: int) -> int:
        """Bytes of ``[start, end)`` fetched at least once."""
        seen = np.zeros(end - start, bool)
        for a, b in self.ranges:
            seen[max(0, a - start) : max(0, min(end, b) - start)] = True
        return int(np.count_nonzero(seen))

    def clear(self) -> None:
        self.ranges = []


def _frame_keys(frames):
    return [(f.index, f.left_time_ns, f.right_time_ns, f.left, f.right, f.source_name) for f in frames]


def test_a_session_on_s3_reads_as_the_local_file(uploaded, local_session):
    local, remote = SessionReader(local_session), SessionReader(uploaded)
    assert remote.path == uploaded and isinstance(local.path, type(local_session))  # a URL stays a string
    assert remote.complete and remote.frame_count == local.frame_count == FRAMES
    assert remote.info == local.info
    assert remote.session_id == local.session_id
    assert_same_calibration(remote.calibration, local.calibration)
    assert remote.calibration_rms_px == local.calibration_rms_px == 0.25
    assert remote.frame_times() == local.frame_times()
    assert _frame_keys(remote.frames(decode=False)) == _frame_keys(local.frames(decode=False))
    for ours, theirs in zip(remote.frames(start=40, stop=44), local.frames(start=40, stop=44), strict=True):
        np.testing.assert_array_equal(ours.left, theirs.left)
        np.testing.assert_array_equal(ours.right, theirs.right)
        assert ours.right.shape == (*SHAPE, 3)
    picked = [f.index for f in remote.frames(indices=[89, 3, 47, 200], decode=False)]
    assert picked == [3, 47, 89]


def test_reading_three_frames_fetches_their_chunk_and_the_indexes_only(uploaded, local_session, monkeypatch):
    size = local_session.stat().st_size
    chunks = sorted(SessionReader(local_session)._indexed_chunks(), key=lambda c: c.index.chunk_start_offset)
    assert len(chunks) >= 5 and all(c.index.chunk_length > 10 * locations.READ_BLOCK_BYTES for c in chunks)
    fetches = Fetches(monkeypatch)
    frames = [f.index for f in SessionReader(uploaded).frames(start=10, stop=13, decode=False)]
    assert frames == [10, 11, 12]
    for chunk in chunks:
        first, last = chunk.span
        start, length = chunk.index.chunk_start_offset, chunk.index.chunk_length
        fetched = fetches.covered(start, start + length)
        if first <= 12 and last >= 10:
            assert fetched == length  # read whole
        else:
            assert fetched < 0.2 * length, (chunk.span, fetched, length)  # its message headers, not its images
    assert fetches.bytes < 0.4 * size  # every request counted, overlaps too
    # the counter sees every byte: a read of every frame fetches the whole file
    fetches.clear()
    assert sum(1 for _ in SessionReader(uploaded).frames(decode=False)) == FRAMES
    assert fetches.covered(0, size) == size


def test_a_session_cut_short_on_s3_reads_as_the_local_file(s3_env, local_session, tmp_path):
    cut = without_summary(local_session, tmp_path / "walk.mcap.partial")
    bucket = s3_env.make_bucket(BUCKET)
    locations.upload_file(cut, f"{bucket}/walk.mcap.partial")
    local, remote = SessionReader(cut), SessionReader(f"{bucket}/walk.mcap.partial")
    assert not remote.complete and remote.recovered_frames == local.recovered_frames == FRAMES
    assert remote.session_id == local.session_id
    assert _frame_keys(remote.frames(start=20, stop=23, decode=False)) == _frame_keys(local.frames(start=20, stop=23, decode=False))


def test_an_annotation_store_for_an_s3_session_is_bound_to_its_identity(uploaded, local_session, tmp_path):
    store = AnnotationStore.for_session(tmp_path / "annotations", uploaded)
    assert store.session_stem == "walk"
    store.write(3, np.zeros(SHAPE, np.uint8), status="reviewed", capture_time_ns=1, params={})
    assert store.bound_session_id() == SessionReader(local_session).session_id


def test_garbage_empty_and_missing_objects(s3_env):
    bucket = s3_env.make_bucket(BUCKET)
    locations.write_bytes(f"{bucket}/garbage.mcap", np.random.default_rng(0).bytes(5000))
    locations.write_bytes(f"{bucket}/empty.mcap", b"")
    with pytest.raises(NotASessionError, match="not an MCAP file") as caught:
        SessionReader(f"{bucket}/garbage.mcap")
    assert str(caught.value).startswith(f"{bucket}/garbage.mcap is not a workbench session")
    with pytest.raises(NotASessionError, match="the file is empty"):
        SessionReader(f"{bucket}/empty.mcap")
    with pytest.raises(FileNotFoundError) as missing:
        SessionReader(f"{bucket}/none.mcap")
    assert missing.value.filename == f"{bucket}/none.mcap"

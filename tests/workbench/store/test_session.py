"""Sessions: the MCAP round trip, lazy reading, chunking, reads through the chunk index, files cut short, recovery, errors, Rerun."""

from __future__ import annotations

import collections
import dataclasses
import errno
import hashlib
import io
import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from tests.workbench.store.test_calibration_file import assert_same_calibration, chessboard_like, kitti_like
from freepath.errors import InvalidParameterError
from workbench.store import session
from workbench.store.session import reader as session_reader
from workbench.store.session import writer as session_writer
from workbench.store.files import OutputIsInputError
from workbench.errors import exit_code_for
from workbench.store.session import CALIBRATION_ATTACHMENT, LEFT_CALIBRATION_TOPIC, LEFT_IMAGE_TOPIC, PARTIAL_SUFFIX, RIGHT_CALIBRATION_TOPIC, RIGHT_IMAGE_TOPIC, SESSION_METADATA, EncodedImage, ImageFormat, NotASessionError, NothingToRecoverError, SessionExistsError, SessionFormatError, SessionInfo, SessionReader, SessionWriteError, SessionWriter, recover

SHAPE = (90, 160)  # lopsided: rows != cols catches swapped axes
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333  # 30 fps


def make_info(**changes) -> SessionInfo:
    values = dict(
        rig="bench-rig", devices=("/dev/video0", "/dev/video2"), pixel_format="MJPG",
        image_shape=SHAPE, fps=30.0, start_time_ns=START_NS,
    )
    values.update(changes)
    return SessionInfo(**values)


def make_pairs(n: int, *, seed: int = 0, color_right: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """Smooth (JPEG-friendly) random images: grey left, BGR right, each frame different."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n):
        small = rng.integers(0, 256, (9, 16, 3), dtype=np.uint8)
        right = cv2.resize(small, SHAPE[::-1], interpolation=cv2.INTER_CUBIC)
        left = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        pairs.append((left, right if color_right else left.copy()))
    return pairs


def times(index: int) -> tuple[int, int]:
    left_ns = START_NS + index * PERIOD_NS
    return left_ns, left_ns + 250_000  # the right camera a quarter millisecond later


def write_session(path, pairs, *, calibration=None, rms_px=None, sources=False, **options):
    with SessionWriter(path, info=make_info(), calibration=calibration, calibration_rms_px=rms_px, **options) as writer:
        for index, (left, right) in enumerate(pairs):
            left_ns, right_ns = times(index)
            writer.write_frame(
                index, left, right, left_time_ns=left_ns, right_time_ns=right_ns,
                source_name=f"frame_{index:04d}.png" if sources else None,
            )
    return path


def jpeg(image: np.ndarray) -> EncodedImage:
    return EncodedImage(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes(), ImageFormat.JPEG)


# -- round trip ----------------------------------------------------------------------


def test_png_round_trip_is_lossless(tmp_path):
    pairs = make_pairs(20)
    path = write_session(tmp_path / "walk.mcap", pairs, image_format=ImageFormat.PNG)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mcap"]  # the .partial was renamed
    with SessionReader(path) as reader:
        assert reader.complete and reader.frame_count == 20 and reader.recovered_frames is None
        frames = list(reader.frames())
    assert [f.index for f in frames] == list(range(20))
    for frame, (left, right) in zip(frames, pairs):
        assert frame.left.dtype == np.uint8 and frame.left.shape == SHAPE
        assert frame.right.shape == (*SHAPE, 3)
        np.testing.assert_array_equal(frame.left, left)
        np.testing.assert_array_equal(frame.right, right)
        assert (frame.left_time_ns, frame.right_time_ns) == times(frame.index)
        assert frame.source_name is None


def test_jpeg_round_trip_from_arrays(tmp_path):
    pairs = make_pairs(20)
    path = write_session(tmp_path / "walk.mcap", pairs, jpeg_quality=95)
    frames = list(SessionReader(path).frames())
    assert len(frames) == 20
    for frame, (left, right) in zip(frames, pairs):
        assert frame.left.shape == SHAPE and frame.right.shape == (*SHAPE, 3)
        assert np.abs(frame.left.astype(int) - left).mean() < 2.0
        assert np.abs(frame.right.astype(int) - right).mean() < 3.0
    raw = next(SessionReader(path).frames(decode=False))
    assert raw.left.format is ImageFormat.JPEG and raw.left.data.startswith(b"\xff\xd8")


def test_passthrough_bytes_are_stored_unchanged(tmp_path):
    encoded = [(jpeg(left), jpeg(right)) for left, right in make_pairs(20)]
    path = write_session(tmp_path / "walk.mcap", encoded, image_format=ImageFormat.PNG)  # passthrough ignores it
    frames = list(SessionReader(path).frames(decode=False))
    assert [(f.left, f.right) for f in frames] == encoded
    decoded = next(SessionReader(path).frames())
    first_left = cv2.imdecode(np.frombuffer(encoded[0][0].data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded.left, first_left)


def test_frames_are_read_lazily_by_index_range(tmp_path):
    path = write_session(tmp_path / "walk.mcap", make_pairs(20), image_format=ImageFormat.PNG, sources=True)
    reader = SessionReader(path)
    assert [f.index for f in reader.frames(start=5, stop=9)] == [5, 6, 7, 8]
    assert [f.index for f in reader.frames(start=18)] == [18, 19]
    assert list(reader.frames(start=25)) == []
    iterator = reader.frames()
    first = next(iterator)
    assert first.index == 0 and first.source_name == "frame_0000.png"
    assert next(iterator).index == 1  # a generator: nothing beyond what was asked is decoded
    names = [f.source_name for f in reader.frames(start=10, stop=12, decode=False)]
    assert names == ["frame_0010.png", "frame_0011.png"]


def test_gaps_in_the_index_and_a_single_frame(tmp_path):
    pairs = make_pairs(3)
    with SessionWriter(tmp_path / "gaps.mcap", info=make_info()) as writer:
        for index, (left, right) in zip((0, 5, 6), pairs):
            writer.write_frame(index, left, right, left_time_ns=times(index)[0], right_time_ns=times(index)[1])
        writer.add_dropped(4)
    reader = SessionReader(tmp_path / "gaps.mcap")
    assert [f.index for f in reader.frames()] == [0, 5, 6]
    assert reader.info.frame_count == 3 and reader.info.dropped_frames == 4


def test_frame_indices_must_increase(tmp_path):
    left, right = make_pairs(1)[0]
    with SessionWriter(tmp_path / "walk.mcap", info=make_info()) as writer:
        writer.write_frame(3, left, right, left_time_ns=START_NS, right_time_ns=START_NS)
        with pytest.raises(ValueError, match="index"):
            writer.write_frame(3, left, right, left_time_ns=START_NS, right_time_ns=START_NS)


def test_images_of_the_wrong_shape_or_type_are_refused(tmp_path):
    with SessionWriter(tmp_path / "walk.mcap", info=make_info()) as writer:
        good = np.zeros(SHAPE, np.uint8)
        with pytest.raises(ValueError, match=r"right: expected a uint8 \(90, 160\) grey"):
            writer.write_frame(0, good, np.zeros(SHAPE[::-1], np.uint8), left_time_ns=START_NS, right_time_ns=START_NS)
        with pytest.raises(ValueError, match="left: expected a uint8"):
            writer.write_frame(0, good.astype(np.float32), good, left_time_ns=START_NS, right_time_ns=START_NS)
    with pytest.raises(ValueError, match="png bytes"):
        EncodedImage(b"\xff\xd8\xff", ImageFormat.PNG)


# -- metadata, attachment, calibration -------------------------------------------------


@pytest.mark.parametrize(
    "calibration",
    [kitti_like(), chessboard_like(5), chessboard_like(14)],
    ids=["kitti", "chessboard", "14-coefficients"],
)
def test_info_and_calibration_round_trip(tmp_path, calibration):
    path = write_session(tmp_path / "walk.mcap", make_pairs(4), calibration=calibration, rms_px=0.42)
    reader = SessionReader(path)
    assert re.fullmatch("[0-9a-f]{32}", reader.session_id)  # a new random id (uuid4 hex)
    assert reader.info == dataclasses.replace(make_info(), frame_count=4, session_id=reader.session_id)
    assert reader.info.software_version == session.SOFTWARE_VERSION
    assert reader.calibration_rms_px == 0.42
    assert_same_calibration(reader.calibration, calibration)


def test_a_session_without_calibration(tmp_path):
    path = write_session(tmp_path / "walk.mcap", make_pairs(2))
    reader = SessionReader(path)
    assert reader.calibration is None and reader.calibration_rms_px is None
    with open(path, "rb") as file:
        topics = {channel.topic for channel in make_reader(file).get_summary().channels.values()}
    assert {LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC} <= topics


def test_metadata_and_attachment_as_the_mcap_library_sees_them(tmp_path):
    calibration = chessboard_like()
    path = write_session(tmp_path / "walk.mcap", make_pairs(3), calibration=calibration, rms_px=0.5, sources=True)
    with open(path, "rb") as file:
        reader = make_reader(file)
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
    session_id = metadata[SESSION_METADATA].pop("session_id")
    assert metadata["session_start"]["session_id"] == session_id and re.fullmatch("[0-9a-f]{32}", session_id)
    assert metadata[SESSION_METADATA] == {
        "format_version": "1", "rig": "bench-rig", "devices": '["/dev/video0", "/dev/video2"]', "pixel_format": "MJPG",
        "width": "160", "height": "90", "fps": "30.0", "software_version": session.SOFTWARE_VERSION,
        "start_time_ns": str(START_NS), "frame_count": "3", "dropped_frames": "0",
    }
    assert metadata["sources"] == {"0": "frame_0000.png", "1": "frame_0001.png", "2": "frame_0002.png"}
    assert [(a.name, a.media_type) for a in attachments] == [(CALIBRATION_ATTACHMENT, "application/x-yaml")]
    from workbench.store.calibration_file import calibration_to_yaml

    assert attachments[0].data.decode() == calibration_to_yaml(calibration, rms_px=0.5)


@settings(max_examples=50, deadline=None)
@given(
    rig=st.text(max_size=20),
    devices=st.lists(st.text(max_size=10), max_size=3).map(tuple),
    rows=st.integers(1, 5000), cols=st.integers(1, 5000),
    fps=st.floats(min_value=1e-3, max_value=1e4, allow_nan=False),
    start=st.integers(0, 2**63 - 1), frames=st.integers(0, 2**32), dropped=st.integers(0, 10**6),
    session_id=st.none() | st.from_regex(r"[0-9A-Za-z_-]{1,64}", fullmatch=True),
)
def test_session_info_metadata_round_trip(rig, devices, rows, cols, fps, start, frames, dropped, session_id):
    info = SessionInfo(
        rig=rig, devices=devices, image_shape=(rows, cols), fps=fps, start_time_ns=start,
        frame_count=frames, dropped_frames=dropped, session_id=session_id,
    )
    metadata = info.to_metadata()
    assert all(isinstance(v, str) for v in metadata.values())
    assert SessionInfo.from_metadata(metadata) == info


def test_bad_metadata_names_the_key():
    metadata = make_info().to_metadata()
    with pytest.raises(SessionFormatError, match="missing key 'fps'"):
        SessionInfo.from_metadata({k: v for k, v in metadata.items() if k != "fps"})
    with pytest.raises(SessionFormatError, match="key 'width': expected an integer"):
        SessionInfo.from_metadata({**metadata, "width": "wide"})
    with pytest.raises(SessionFormatError, match="image_shape"):
        SessionInfo.from_metadata({**metadata, "height": "0"})
    with pytest.raises(SessionFormatError, match="version '9'"):
        SessionInfo.from_metadata({**metadata, "format_version": "9"})


def test_session_info_checks_its_values():
    with pytest.raises(ValueError, match="fps"):
        make_info(fps=0)
    with pytest.raises(ValueError, match="image_shape"):
        make_info(image_shape=(480,))
    with pytest.raises(ValueError, match="devices"):
        make_info(devices="/dev/video0")
    for bad in ("", "x" * 65, "a b", "../a", 12):
        with pytest.raises(ValueError, match="session_id"):
            make_info(session_id=bad)
    assert make_info(session_id="A-z_09").session_id == "A-z_09"


# -- the mcap library's own reader ---------------------------------------------------------


def test_every_message_decodes_with_the_mcap_library(tmp_path):
    calibration = kitti_like()
    path = write_session(tmp_path / "walk.mcap", make_pairs(20), calibration=calibration)
    counts = collections.Counter()
    with open(path, "rb") as file:
        reader = make_reader(file, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            assert message.log_time == message.publish_time
            stamp_ns = decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos
            assert stamp_ns == message.log_time
            if channel.topic in (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC):
                side = "left" if channel.topic == LEFT_IMAGE_TOPIC else "right"
                assert schema.name == "foxglove.CompressedImage"
                assert decoded.frame_id == side and decoded.format == "jpeg"
                assert message.log_time == times(message.sequence)[0 if side == "left" else 1]
                assert cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_UNCHANGED).shape[:2] == SHAPE
            else:
                assert schema.name == "foxglove.CameraCalibration"
                assert message.log_time == START_NS
                assert (decoded.width, decoded.height, decoded.distortion_model) == (1242, 375, "plumb_bob")
                assert list(decoded.D) == [0.0] * 5
                expected_p = calibration.P1 if channel.topic == LEFT_CALIBRATION_TOPIC else calibration.P2
                np.testing.assert_allclose(np.reshape(decoded.P, (3, 4)), expected_p)
                np.testing.assert_allclose(np.reshape(decoded.K, (3, 3)), expected_p[:, :3])  # a rectified pair
    assert counts == {
        LEFT_IMAGE_TOPIC: 20, RIGHT_IMAGE_TOPIC: 20, LEFT_CALIBRATION_TOPIC: 1, RIGHT_CALIBRATION_TOPIC: 1
    }


def test_the_right_projection_carries_the_baseline(tmp_path):
    calibration = chessboard_like()
    path = write_session(tmp_path / "walk.mcap", make_pairs(1), calibration=calibration)
    with open(path, "rb") as file:
        decoded = {
            channel.topic: message
            for _, channel, _, message in make_reader(file, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[LEFT_CALIBRATION_TOPIC, RIGHT_CALIBRATION_TOPIC]
            )
        }
    right = decoded[RIGHT_CALIBRATION_TOPIC]
    assert right.P[3] == pytest.approx(-right.P[0] * calibration.baseline_m)
    assert decoded[LEFT_CALIBRATION_TOPIC].P[3] == 0.0
    np.testing.assert_allclose(right.D, calibration.D2)  # the raw camera's, as ROS CameraInfo states it
    np.testing.assert_allclose(np.reshape(right.R, (3, 3)), calibration.R2)


# -- chunking ----------------------------------------------------------------------------


def chunk_indexes(path):
    with open(path, "rb") as file:
        return make_reader(file).get_summary().chunk_indexes


def test_chunks_span_at_most_a_second_of_capture_time(tmp_path):
    path = write_session(tmp_path / "walk.mcap", make_pairs(90), calibration=kitti_like())  # 3 s at 30 fps
    chunks = chunk_indexes(path)
    assert len(chunks) >= 3
    for chunk in chunks:
        assert chunk.message_end_time - chunk.message_start_time < 1_000_000_000
    assert sum(1 for _ in SessionReader(path).frames(decode=False)) == 90


def test_a_shorter_chunk_duration_and_a_size_limit(tmp_path):
    pairs = make_pairs(30)
    short = write_session(tmp_path / "short.mcap", pairs, max_chunk_duration_ns=250_000_000)
    assert len(chunk_indexes(short)) >= 4
    assert all(c.message_end_time - c.message_start_time < 250_000_000 for c in chunk_indexes(short))
    pair_bytes = max(len(f.left.data) + len(f.right.data) for f in SessionReader(short).frames(decode=False))
    small = write_session(tmp_path / "small.mcap", pairs, chunk_size_bytes=3 * pair_bytes + 1000)
    chunks = chunk_indexes(small)
    assert len(chunks) >= 10
    assert all(c.uncompressed_size < 4 * pair_bytes + 2000 for c in chunks)
    assert [f.index for f in SessionReader(small).frames(decode=False)] == list(range(30))


# -- reads through the chunk index ---------------------------------------------------------


def without_summary(path, destination):
    """The file cut where its data section ends: read as a file cut short, so by the scan from byte 0."""
    data_end = SessionReader(path)._summary.summary_start
    destination.write_bytes(path.read_bytes()[:data_end])
    return destination


def frame_key(frame):
    return (frame.index, frame.left_time_ns, frame.right_time_ns, frame.left, frame.right, frame.source_name)


@pytest.fixture(scope="module")
def gappy_session(tmp_path_factory):
    """Many small chunks (about 3 frames each), gaps in the indices, source names; and its scanned frames."""
    folder = tmp_path_factory.mktemp("gappy")
    rng = np.random.default_rng(7)
    indices = sorted(rng.choice(130, size=70, replace=False).tolist())
    encoded = [(jpeg(left), jpeg(right)) for left, right in make_pairs(len(indices), seed=3)]
    path = folder / "walk.mcap"
    with SessionWriter(path, info=make_info(), max_chunk_duration_ns=100_000_000) as writer:
        for index, (left, right) in zip(indices, encoded):
            left_ns, right_ns = times(index)
            name = f"frame_{index:04d}.jpg" if index % 3 else None  # some frames named, some not
            writer.write_frame(index, left, right, left_time_ns=left_ns, right_time_ns=right_ns, source_name=name)
    scan = without_summary(path, folder / "walk.mcap.partial")
    scanned = [frame_key(f) for f in SessionReader(scan).frames(decode=False)]
    assert [key[0] for key in scanned] == indices
    return path, scan, scanned


class ChunkCounter:
    """Counts the chunks a read parses (each one read whole and CRC-checked)."""

    def __init__(self, monkeypatch):
        self.offsets = []
        original = session_reader._chunk_records

        def counting(chunk):
            self.offsets.append(chunk.message_start_time)
            return original(chunk)

        monkeypatch.setattr(session_reader, "_chunk_records", counting)

    def take(self) -> int:
        count, self.offsets = len(self.offsets), []
        return count


@settings(max_examples=80, deadline=None)
@given(
    start=st.integers(0, 135),
    stop=st.none() | st.integers(0, 135),
    indices=st.none() | st.sets(st.integers(0, 135), max_size=12),
)
def test_indexed_reads_give_the_frames_the_scan_gives(gappy_session, start, stop, indices):
    path, _, scanned = gappy_session
    reader = SessionReader(path)
    assert reader.complete and len(reader._indexed_chunks()) >= 20
    expected = [
        key for key in scanned
        if key[0] >= start and (stop is None or key[0] < stop) and (indices is None or key[0] in indices)
    ]
    got = [frame_key(f) for f in reader.frames(start=start, stop=stop, indices=indices, decode=False)]
    assert got == expected


def test_frame_times_list_the_frames_without_reading_a_chunk(gappy_session, monkeypatch):
    path, scan, scanned = gappy_session
    expected = {index: (left_ns, right_ns) for index, left_ns, right_ns, *_ in scanned}
    counter = ChunkCounter(monkeypatch)
    reader = SessionReader(path)
    listed = reader.frame_times()
    assert listed == expected and list(listed) == sorted(listed)  # FrameTime is a (left, right) tuple
    assert listed[scanned[5][0]].right_time_ns == scanned[5][2]
    assert counter.take() == 0  # the message indexes and headers only
    assert reader.frame_indices() == tuple(expected) and reader.frame_times() == expected
    assert SessionReader(scan).frame_times() == expected  # a file cut short: by the scan
    assert counter.take() == len(reader._indexed_chunks()) + 1  # and the first once more as it opens (its channels)


def test_a_late_frame_is_read_from_its_chunk_alone(gappy_session, monkeypatch):
    path, scan, scanned = gappy_session
    late, last = scanned[-3][0], scanned[-1][0]
    counter = ChunkCounter(monkeypatch)
    assert [f.index for f in SessionReader(path).frames(start=late, stop=late + 1)] == [late]
    assert counter.take() == 1
    assert [f.index for f in SessionReader(path).frames(indices=[scanned[2][0], late, 999])] == [scanned[2][0], late]
    assert counter.take() == 2
    assert [f.index for f in SessionReader(path).frames(start=late)][-1] == last
    assert counter.take() <= 2
    reader = SessionReader(path)
    chunks = reader._indexed_chunks()
    assert all(isinstance(c.span, tuple) for c in chunks)  # every chunk located from its indexes
    assert list(SessionReader(path).frames(indices=[])) == [] and counter.take() == 0
    # a file cut short is still walked from byte 0: every chunk up to the frame
    partial = SessionReader(scan)
    assert not partial.complete and partial._indexed_chunks() == []
    assert [f.index for f in partial.frames(start=late, stop=late + 1)] == [late]
    assert counter.take() >= len(chunks) - 2
    assert [f.index for f in partial.frames(indices=[late])] == [late]


def test_indices_are_checked(gappy_session):
    path, _, scanned = gappy_session
    reader = SessionReader(path)
    for bad in ("12", [1, -2], [1.5], 7):
        with pytest.raises(InvalidParameterError, match="indices"):
            list(reader.frames(indices=bad))
    assert [f.index for f in reader.frames(indices=(i for i in [scanned[1][0], scanned[1][0]]))] == [scanned[1][0]]


def _foreign_session(path, n_frames, *, compression):
    """A session written by the plain mcap writer: one message per chunk, so each pair is split across two chunks."""
    from mcap.writer import CompressionType

    with open(path, "wb") as file:
        writer = ProtobufWriter(file, chunk_size=1, compression=getattr(CompressionType, compression))
        for index in range(n_frames):
            for topic, side, time_ns in zip((LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC), ("left", "right"), times(index)):
                image = CompressedImage(frame_id=side, data=b"\xff\xd8" + bytes([index, side == "left"]), format="jpeg")
                writer.write_message(topic, image, log_time=time_ns, publish_time=time_ns, sequence=index)
        writer.finish()
    return path


@pytest.mark.parametrize("compression", ["NONE", "ZSTD"])
def test_pairs_split_across_chunks_and_compressed_chunks(tmp_path, compression, monkeypatch):
    path = _foreign_session(tmp_path / "foreign.mcap", 12, compression=compression)
    reader = SessionReader(path)
    assert reader.complete and reader.info is None and len(reader._indexed_chunks()) >= 24
    scanned = [frame_key(f) for f in reader.frames(decode=False)]  # a read of every frame walks every chunk
    assert [key[0] for key in scanned] == list(range(12))
    counter = ChunkCounter(monkeypatch)
    assert [frame_key(f) for f in reader.frames(indices=[3, 7], decode=False)] == [scanned[3], scanned[7]]
    if compression == "NONE":
        assert counter.take() == 4  # the two chunks of each pair
    else:
        assert counter.take() >= 4  # compressed chunks cannot be located from their headers: read where they may be
    assert [frame_key(f) for f in reader.frames(start=5, stop=9, decode=False)] == scanned[5:9]
    assert reader.frame_times() == {key[0]: (key[1], key[2]) for key in scanned}
    assert reader.frame_count == 12  # counted from the indexes: the file has no session metadata


@pytest.mark.parametrize("how", ["content", "length", "opcode"])
def test_indexed_reads_and_a_damaged_chunk(tmp_path, long_session, how):
    path, _ = long_session
    chunks = sorted(chunk_indexes(path), key=lambda c: c.chunk_start_offset)
    chunk = chunks[1]
    lost = [i for i in range(90) if chunk.message_start_time <= times(i)[0] <= chunk.message_end_time]
    offset = chunk.chunk_start_offset
    position = {"content": offset + chunk.chunk_length // 2, "length": offset + 6, "opcode": offset}[how]
    damaged = flip_bit(path, position, tmp_path / "walk.mcap")
    reader = SessionReader(damaged)
    before, after = lost[0] - 1, lost[-1] + 1
    # the damaged chunk is not read for frames outside it
    assert [f.index for f in reader.frames(indices=[0, before, after, 89], decode=False)] == [0, before, after, 89]
    assert [f.index for f in reader.frames(start=after, decode=False)] == list(range(after, 90))
    message = rf"walk.mcap is damaged: the chunk at byte {offset}: .*`workbench recover"
    with pytest.raises(SessionFormatError, match=message):
        list(reader.frames(indices=[lost[3]], decode=False))
    with pytest.raises(SessionFormatError, match=message):
        list(reader.frames(start=before, stop=after, decode=False))
    kept = [f.index for f in reader.frames(start=before, stop=after + 1, decode=False, skip_damaged=True)]
    assert kept == [before, after] and reader.damaged_chunks == (offset,)
    assert [f.index for f in reader.frames(indices=lost, skip_damaged=True)] == [] and reader.damaged_chunks == (offset,)


def test_a_damaged_message_index_falls_back_to_reading_the_chunk(tmp_path, long_session, monkeypatch):
    path, pairs = long_session
    chunk = sorted(chunk_indexes(path), key=lambda c: c.chunk_start_offset)[1]
    first_entry_offset = min(chunk.message_index_offsets.values()) + 9 + 2 + 4 + 8  # the first entry's offset field
    damaged = flip_bit(path, first_entry_offset, tmp_path / "walk.mcap")
    reader = SessionReader(damaged)
    spans = [c.span for c in reader._indexed_chunks()]
    assert spans[1] is None and isinstance(spans[0], tuple) and isinstance(spans[2], tuple)
    lost = [i for i in range(90) if chunk.message_start_time <= times(i)[0] <= chunk.message_end_time]
    counter = ChunkCounter(monkeypatch)
    frames = list(reader.frames(indices=[lost[2]]))
    assert [f.index for f in frames] == [lost[2]] and counter.take() == 1  # only the chunk that may hold it
    np.testing.assert_array_equal(frames[0].right, pairs[lost[2]][1])
    assert list(reader.frame_times()) == list(range(90)) and counter.take() == 1  # that chunk read whole
    originals = [frame_key(f) for f in SessionReader(path).frames(decode=False)]
    assert [frame_key(f) for f in reader.frames(start=lost[0] - 2, stop=lost[-1] + 2, decode=False)] == (
        originals[lost[0] - 2 : lost[-1] + 2]
    )



# -- files cut short, and recovery ------------------------------------------------------------


@pytest.fixture(scope="module")
def long_session(tmp_path_factory):
    """A 3 s session at 30 fps (PNG, so decoded frames compare exactly) and its frames."""
    pairs = make_pairs(90, seed=1)
    path = write_session(
        tmp_path_factory.mktemp("long") / "walk.mcap", pairs, calibration=chessboard_like(), rms_px=0.3,
        image_format=ImageFormat.PNG, sources=True,
    )
    return path, pairs


@pytest.mark.parametrize("fraction", [0.2, 0.37, 0.5, 0.71, 0.9, 0.999])
def test_a_file_cut_short_yields_every_frame_of_its_complete_chunks(tmp_path, long_session, fraction):
    path, pairs = long_session
    data = path.read_bytes()
    chunks = chunk_indexes(path)
    data_end = max(c.chunk_start_offset + c.chunk_length for c in chunks)
    cut = int(fraction * data_end)
    cut_file = tmp_path / "walk.mcap.partial"
    cut_file.write_bytes(data[:cut])

    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    in_complete_chunks = sum(
        1 for i in range(len(pairs)) if any(c.message_start_time <= times(i)[0] <= c.message_end_time for c in complete)
    )
    # what the recorder had captured when the file had `cut` bytes: up to the end of the chunk being written
    captured_until_ns = max(c.message_end_time for c in chunks if c.chunk_start_offset < cut)
    older_than_a_second = sum(1 for i in range(len(pairs)) if times(i)[1] < captured_until_ns - 1_000_000_000)

    reader = SessionReader(cut_file)
    assert not reader.complete
    frames = list(reader.frames())
    assert reader.recovered_frames == len(frames) == in_complete_chunks
    assert reader.recovered_frames >= older_than_a_second
    assert [f.index for f in frames] == list(range(len(frames)))
    for frame in frames:
        np.testing.assert_array_equal(frame.left, pairs[frame.index][0])
        np.testing.assert_array_equal(frame.right, pairs[frame.index][1])
        assert frame.source_name == f"frame_{frame.index:04d}.png"
    assert reader.info.image_shape == SHAPE  # from the metadata written at the start
    assert_same_calibration(reader.calibration, chessboard_like())


def test_recover_writes_a_complete_session_of_the_complete_frames(tmp_path, long_session):
    path, pairs = long_session
    data = path.read_bytes()
    partial = tmp_path / f"walk.mcap{PARTIAL_SUFFIX}"
    partial.write_bytes(data[: len(data) // 2])
    expected = SessionReader(partial).recovered_frames
    assert expected > 0

    report = recover(partial, tmp_path / "walk.mcap")
    assert report.frames == expected and not report.complete_source
    assert report.first_time_ns == times(0)[0] and report.last_time_ns == times(expected - 1)[0]
    assert partial.read_bytes() == data[: len(data) // 2]  # the source is only read

    reader = SessionReader(tmp_path / "walk.mcap")
    assert reader.complete and reader.frame_count == expected
    assert reader.session_id == SessionReader(path).session_id == SessionReader(partial).session_id  # kept
    assert reader.info == dataclasses.replace(make_info(), frame_count=expected, session_id=reader.session_id)
    assert reader.calibration_rms_px == 0.3
    assert_same_calibration(reader.calibration, chessboard_like())
    originals = {f.index: f for f in SessionReader(path).frames(stop=expected, decode=False)}
    for frame in reader.frames(decode=False):
        assert (frame.left, frame.right) == (originals[frame.index].left, originals[frame.index].right)
        assert frame.source_name == originals[frame.index].source_name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mcap", "walk.mcap.partial"]


def test_recover_of_a_complete_session_and_an_existing_destination(tmp_path, long_session):
    path, _ = long_session
    destination = tmp_path / "copy.mcap"
    report = recover(path, destination)
    assert report.frames == 90 and report.complete_source
    destination.write_bytes(b"keep me")
    with pytest.raises(SessionExistsError, match="copy.mcap exists; pass --overwrite"):
        recover(path, destination)
    assert destination.read_bytes() == b"keep me"
    recover(path, destination, overwrite=True)
    assert SessionReader(destination).frame_count == 90


def test_a_recording_cut_before_its_first_chunk_has_no_frames(tmp_path, long_session):
    path, _ = long_session
    first_chunk = min(c.chunk_start_offset for c in chunk_indexes(path))
    partial = tmp_path / "walk.mcap.partial"
    partial.write_bytes(path.read_bytes()[: first_chunk + 100])
    reader = SessionReader(partial)
    assert reader.recovered_frames == 0 and list(reader.frames()) == []
    assert reader.info.rig == "bench-rig"
    assert reader.session_id == SessionReader(path).session_id  # in the session_start metadata
    with pytest.raises(NothingToRecoverError, match="no complete frame can be recovered .*nothing was written") as caught:
        recover(partial, tmp_path / "walk.mcap")
    assert exit_code_for(caught.value) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mcap.partial"]  # no destination, no temporary


def test_recover_refuses_to_write_onto_its_source(tmp_path, long_session):
    path, _ = long_session
    copy = tmp_path / "walk.mcap"
    shutil.copyfile(path, copy)
    before = copy.read_bytes()
    for overwrite in (False, True):
        with pytest.raises(OutputIsInputError, match="is also an input") as caught:
            recover(copy, copy, overwrite=overwrite)
        assert exit_code_for(caught.value) == 4
    os.link(copy, tmp_path / "alias.mcap")
    with pytest.raises(OutputIsInputError):
        recover(tmp_path / "alias.mcap", copy, overwrite=True)
    assert copy.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alias.mcap", "walk.mcap"]


# -- session identity ------------------------------------------------------------------------------


def write_without_id(monkeypatch, path, pairs, **options):
    """A session as written before session ids: no ``session_id`` in its metadata."""
    original = SessionInfo.to_metadata

    def before_ids(self):
        metadata = original(self)
        del metadata["session_id"]
        return metadata

    with monkeypatch.context() as patch:
        patch.setattr(SessionInfo, "to_metadata", before_ids)
        return write_session(path, pairs, **options)


def test_every_new_session_gets_its_own_id(tmp_path):
    first = SessionReader(write_session(tmp_path / "a" / "walk.mcap", make_pairs(2)))
    second = SessionReader(write_session(tmp_path / "b" / "walk.mcap", make_pairs(2)))  # same stem, same content
    assert first.session_id != second.session_id
    assert all(re.fullmatch("[0-9a-f]{32}", r.session_id) and r.info.session_id == r.session_id for r in (first, second))
    with SessionWriter(tmp_path / "given.mcap", info=make_info(session_id="rig-7_walk-2")) as writer:
        assert writer.info.session_id == "rig-7_walk-2"
    assert SessionReader(tmp_path / "given.mcap").session_id == "rig-7_walk-2"
    metadata = make_info().to_metadata()
    assert "session_id" not in metadata and SessionInfo.from_metadata(metadata).session_id is None
    with pytest.raises(SessionFormatError, match="session_id"):
        SessionInfo.from_metadata({**metadata, "session_id": "not an id"})


def test_a_session_without_an_id_has_a_content_id_that_recovery_keeps(tmp_path, monkeypatch):
    path = write_without_id(monkeypatch, tmp_path / "old.mcap", make_pairs(75), image_format=ImageFormat.PNG)
    with open(path, "rb") as file:
        assert all("session_id" not in record.metadata for record in make_reader(file).iter_metadata())
    reader = SessionReader(path)
    assert reader.info.session_id is None
    content_id = reader.session_id
    assert re.fullmatch("content-[0-9a-f]{32}", content_id)
    assert SessionReader(path).session_id == content_id  # deterministic
    first = next(reader.frames(decode=False))
    line = f"workbench-session-content-v1 90x160 0 {times(0)[0]} {times(0)[1]} {len(first.left.data)} {len(first.right.data)}\n"
    digest = hashlib.sha256(line.encode() + first.left.data + first.right.data).hexdigest()
    assert content_id == "content-" + digest[:32]  # as docs/format.md states it
    other = write_without_id(monkeypatch, tmp_path / "other.mcap", make_pairs(2, seed=5))
    assert SessionReader(other).session_id != content_id

    partial = tmp_path / "cut.mcap.partial"
    partial.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert SessionReader(partial).session_id == content_id  # recover keeps the first frame, so the id
    for source, name in ((path, "whole.mcap"), (partial, "cut.mcap")):
        recover(source, tmp_path / name)
        fixed = SessionReader(tmp_path / name)
        assert fixed.info.session_id == fixed.session_id == content_id  # now written in the metadata

    empty = write_without_id(monkeypatch, tmp_path / "empty.mcap", [])
    with pytest.raises(SessionFormatError, match="has no frames and no session id"):
        _ = SessionReader(empty).session_id


# -- damaged chunks ----------------------------------------------------------------------------------


def flip_bit(path, position, destination):
    data = bytearray(path.read_bytes())
    data[position] ^= 0x01
    destination.write_bytes(bytes(data))
    return destination


@pytest.mark.parametrize("how", ["content", "length", "opcode"])
@pytest.mark.parametrize("which", [1, 0, -1], ids=["middle", "first", "last"])
def test_recover_goes_around_a_damaged_chunk(tmp_path, long_session, which, how):
    path, _ = long_session
    chunks = sorted(chunk_indexes(path), key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    chunk = chunks[which]
    lost = [i for i in range(90) if chunk.message_start_time <= times(i)[0] <= chunk.message_end_time]
    assert lost
    # a bit in the images (CRC), in the record's length (its framing), in its opcode (no chunk where indexed)
    offset = chunk.chunk_start_offset
    position = {"content": offset + chunk.chunk_length // 2, "length": offset + 6, "opcode": offset}[how]
    damaged = flip_bit(path, position, tmp_path / "walk.mcap")

    reader = SessionReader(damaged)
    assert reader.complete
    message = rf"walk.mcap is damaged: the chunk at byte {offset}: .*`workbench recover .*walk.mcap -o FIXED.mcap`"
    with pytest.raises(SessionFormatError, match=message):
        list(reader.frames(decode=False))
    kept = [f.index for f in reader.frames(decode=False, skip_damaged=True)]
    assert kept == [i for i in range(90) if i not in lost] and reader.damaged_chunks == (offset,)

    report = recover(damaged, tmp_path / "fixed.mcap")
    assert (report.frames, report.damaged_chunks, report.lost_frames) == (90 - len(lost), 1, tuple(lost))
    fixed = SessionReader(tmp_path / "fixed.mcap")
    assert fixed.complete and fixed.session_id == SessionReader(path).session_id
    originals = {f.index: f for f in SessionReader(path).frames(decode=False)}
    frames = list(fixed.frames(decode=False))
    assert [f.index for f in frames] == kept
    for frame in frames:
        original = originals[frame.index]
        assert (frame.left, frame.right) == (original.left, original.right)  # byte for byte
        assert (frame.left_time_ns, frame.right_time_ns, frame.source_name) == (
            original.left_time_ns, original.right_time_ns, original.source_name,
        )
    assert_same_calibration(fixed.calibration, chessboard_like())


def test_recover_goes_around_a_damaged_chunk_of_a_file_cut_short(tmp_path, long_session):
    path, _ = long_session
    chunks = sorted(chunk_indexes(path), key=lambda c: c.chunk_start_offset)
    middle = chunks[1]
    lost = [i for i in range(90) if middle.message_start_time <= times(i)[0] <= middle.message_end_time]
    damaged = flip_bit(path, middle.chunk_start_offset + middle.chunk_length // 2, tmp_path / "damaged.mcap")
    partial = tmp_path / "walk.mcap.partial"
    partial.write_bytes(damaged.read_bytes()[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length])
    reader = SessionReader(partial)
    assert not reader.complete and reader.recovered_frames == lost[0]  # an ordinary read stops at the damage
    report = recover(partial, tmp_path / "walk.mcap")
    assert report.damaged_chunks == 1 and report.lost_frames == tuple(lost) and report.frames == 90 - len(lost)


def test_recover_of_a_session_whose_every_chunk_is_damaged(tmp_path):
    path = write_session(tmp_path / "walk.mcap", make_pairs(2))
    (chunk,) = chunk_indexes(path)
    damaged = flip_bit(path, chunk.chunk_start_offset + chunk.chunk_length // 2, tmp_path / "damaged.mcap")
    with pytest.raises(NothingToRecoverError, match=r"no complete frame .*\(1 damaged chunk skipped\)"):
        recover(damaged, tmp_path / "fixed.mcap")
    assert not (tmp_path / "fixed.mcap").exists()


def test_the_partial_file_of_a_running_recording_holds_all_but_the_open_chunk(tmp_path):
    pairs = make_pairs(75)  # 2.5 s at 30 fps
    with SessionWriter(tmp_path / "walk.mcap", info=make_info(), image_format=ImageFormat.PNG) as writer:
        for index, (left, right) in enumerate(pairs):
            writer.write_frame(index, left, right, left_time_ns=times(index)[0], right_time_ns=times(index)[1])
        # as a crash would leave it now: the chunks of the first two seconds are on disk
        live = SessionReader(writer.partial_path)
        assert not live.complete
        assert live.recovered_frames == 60
        assert live.recovered_frames >= len(pairs) - 30  # at most about a second (the open chunk) is missing
        last = list(live.frames())[-1]
        np.testing.assert_array_equal(last.right, pairs[59][1])
    assert SessionReader(tmp_path / "walk.mcap").frame_count == 75


def test_an_exception_inside_the_writer_still_finishes_the_file(tmp_path):
    pairs = make_pairs(5)
    with pytest.raises(KeyboardInterrupt):  # a recording stopped by Ctrl-C
        with SessionWriter(tmp_path / "walk.mcap", info=make_info()) as writer:
            for index, (left, right) in enumerate(pairs):
                writer.write_frame(index, left, right, left_time_ns=times(index)[0], right_time_ns=times(index)[1])
            raise KeyboardInterrupt
    reader = SessionReader(tmp_path / "walk.mcap")
    assert reader.complete and reader.frame_count == 5


class _FillingDisk(io.RawIOBase):
    """A file that takes `capacity` bytes, then fails like a full disk."""

    def __init__(self, path, capacity: int) -> None:
        self._file = open(path, "wb")
        self._left = capacity

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        if len(data) > self._left:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self._file.name)
        self._left -= len(data)
        return self._file.write(data)

    def tell(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        self._file.flush()

    def fileno(self) -> int:
        return self._file.fileno()

    def close(self) -> None:
        super().close()
        self._file.close()


def test_a_full_disk_is_a_clear_error_and_keeps_the_frames_written(tmp_path, monkeypatch):
    monkeypatch.setattr(session_writer, "open", lambda path, mode: _FillingDisk(path, 400_000), raising=False)
    pairs = make_pairs(60)
    writer = SessionWriter(
        tmp_path / "walk.mcap", info=make_info(), image_format=ImageFormat.PNG, max_chunk_duration_ns=200_000_000
    )
    message = "cannot write .*walk.mcap: the disk is full; the frames written so far are in .*walk.mcap.partial"
    with pytest.raises(SessionWriteError, match=message):
        for index, (left, right) in enumerate(pairs):
            writer.write_frame(index, left, right, left_time_ns=times(index)[0], right_time_ns=times(index)[1])
    with pytest.raises(SessionWriteError, match="recover them"):
        writer.close()
    monkeypatch.undo()
    assert not (tmp_path / "walk.mcap").exists()
    reader = SessionReader(tmp_path / "walk.mcap.partial")
    assert 0 < reader.recovered_frames < index


# -- refusals and clear errors ----------------------------------------------------------------


def test_an_existing_session_is_not_overwritten(tmp_path):
    path = tmp_path / "walk.mcap"
    path.write_bytes(b"an earlier walk")
    with pytest.raises(SessionExistsError, match="walk.mcap exists; pass --overwrite") as caught:
        SessionWriter(path, info=make_info())
    assert exit_code_for(caught.value) == 4
    assert path.read_bytes() == b"an earlier walk"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mcap"]
    write_session(path, make_pairs(2), overwrite=True)
    assert SessionReader(path).frame_count == 2


def test_a_stale_partial_file_is_not_overwritten(tmp_path):
    partial = tmp_path / "walk.mcap.partial"
    partial.write_bytes(b"an unfinished walk")
    message = "walk.mcap.partial exists; it may hold an unfinished recording: recover it"
    with pytest.raises(SessionExistsError, match=message):
        SessionWriter(tmp_path / "walk.mcap", info=make_info())
    assert partial.read_bytes() == b"an unfinished walk"


def test_a_missing_folder_is_created_and_one_that_cannot_be_is_named(tmp_path):
    with SessionWriter(tmp_path / "absent" / "deeper" / "walk.mcap", info=make_info()) as writer:
        pass
    assert writer.close().is_file()
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    with pytest.raises(SessionWriteError, match="cannot write .*walk.mcap: the folder .*file cannot be created or written"):
        SessionWriter(not_a_folder / "walk.mcap", info=make_info())


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder(tmp_path):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(SessionWriteError, match="cannot be written"):
            SessionWriter(folder / "walk.mcap", info=make_info())
    finally:
        folder.chmod(0o700)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "the file is empty"),
        (b"P6\n160 90\n255\n" + bytes(100), "not an MCAP file"),
        (b"\x89MCAP0\r\n" + bytes(range(256)) * 4, "it has no topics"),
    ],
    ids=["empty", "not-mcap", "garbage-after-magic"],
)
def test_files_that_are_not_sessions(tmp_path, content, problem):
    path = tmp_path / "walk.mcap"
    path.write_bytes(content)
    with pytest.raises(NotASessionError, match=problem) as caught:
        SessionReader(path)
    message = str(caught.value)
    assert message.startswith(f"{path} is not a workbench session: ")
    assert message.endswith(f"expected an MCAP file with {LEFT_IMAGE_TOPIC} and {RIGHT_IMAGE_TOPIC}")
    assert exit_code_for(caught.value) == 4


def _mcap_with(path, topics):
    with open(path, "wb") as file:
        writer = ProtobufWriter(file)
        for topic in topics:
            image = CompressedImage(frame_id="left", data=b"\xff\xd8", format="jpeg")
            writer.write_message(topic, image, log_time=START_NS, publish_time=START_NS, sequence=0)
        writer.finish()
    return path


def test_an_mcap_file_with_one_camera(tmp_path):
    path = _mcap_with(tmp_path / "mono.mcap", [LEFT_IMAGE_TOPIC])
    with pytest.raises(NotASessionError, match=f"it has only {LEFT_IMAGE_TOPIC}; expected an MCAP file with"):
        SessionReader(path)


def test_an_mcap_file_of_something_else(tmp_path):
    path = _mcap_with(tmp_path / "robot.mcap", ["/camera/image"])
    with pytest.raises(NotASessionError, match="it has /camera/image; expected an MCAP file with"):
        SessionReader(path)


def test_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        SessionReader(tmp_path / "absent.mcap")


def test_a_damaged_chunk_in_a_complete_file(tmp_path):
    path = write_session(tmp_path / "walk.mcap", make_pairs(30))
    chunk = chunk_indexes(path)[0]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    reader = SessionReader(path)
    assert reader.complete
    message = rf"is damaged: the chunk at byte {chunk.chunk_start_offset}: its content is corrupt .*`workbench recover"
    with pytest.raises(SessionFormatError, match=message):
        list(reader.frames(decode=False))


# -- Rerun ---------------------------------------------------------------------------------------


def _rerun_mcap_convert() -> str:
    executable = shutil.which("rerun")
    if executable is None:
        pytest.skip("the rerun CLI (rerun-sdk) is not on PATH")
    probe = subprocess.run([executable, "mcap", "convert", "--help"], capture_output=True, text=True, timeout=60)
    if probe.returncode != 0 or "--output" not in probe.stdout:
        pytest.skip(f"this rerun has no `rerun mcap convert`: {probe.stderr.strip()[:200]}")
    return executable


def _rrd_contents(path):
    """Rows per entity of the temporal chunks, the image blobs, and each Pinhole's matrix."""
    from rerun.chunk import RrdReader

    rows, blobs, pinholes = collections.Counter(), collections.defaultdict(list), {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        rows[chunk.entity_path] += chunk.num_rows
        if "EncodedImage:blob" in batch.schema.names:
            blobs[chunk.entity_path] += [bytes(cell[0]) for cell in batch.column("EncodedImage:blob").to_pylist()]
        if "Pinhole:image_from_camera" in batch.schema.names:
            # column-major 3x3, as Rerun stores it
            matrix = batch.column("Pinhole:image_from_camera").to_pylist()[0][0]
            pinholes[chunk.entity_path] = np.reshape(matrix, (3, 3)).T
    return rows, blobs, pinholes


def test_rerun_converts_a_session_and_a_file_cut_short(tmp_path):
    rerun = _rerun_mcap_convert()
    calibration = chessboard_like()
    encoded = [(jpeg(left), jpeg(right)) for left, right in make_pairs(20)]
    path = write_session(tmp_path / "walk.mcap", encoded, calibration=calibration)
    rrd = tmp_path / "walk.rrd"
    done = subprocess.run([rerun, "mcap", "convert", str(path), "-o", str(rrd)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    check = subprocess.run([rerun, "mcap", "check", str(path)], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stdout + check.stderr  # structure and timelines
    for topic in (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC, LEFT_CALIBRATION_TOPIC, RIGHT_CALIBRATION_TOPIC):
        ok_rows = [line for line in check.stdout.splitlines() if line.startswith("ok")]
        assert any(line.split()[-2] == topic for line in ok_rows), check.stdout
    rows, blobs, pinholes = _rrd_contents(rrd)
    assert rows[LEFT_IMAGE_TOPIC] == rows[RIGHT_IMAGE_TOPIC] == 20
    assert blobs[LEFT_IMAGE_TOPIC] == [left.data for left, _ in encoded]  # the JPEG bytes as written
    assert blobs[RIGHT_IMAGE_TOPIC] == [right.data for _, right in encoded]
    np.testing.assert_allclose(pinholes[LEFT_CALIBRATION_TOPIC], calibration.K1, rtol=1e-6)  # float32 in Rerun
    np.testing.assert_allclose(pinholes[RIGHT_CALIBRATION_TOPIC], calibration.K2, rtol=1e-6)

    longer_pairs = [(jpeg(left), jpeg(right)) for left, right in make_pairs(75)]
    longer = write_session(tmp_path / "longer.mcap", longer_pairs, calibration=calibration)
    partial = tmp_path / "cut.mcap"  # Rerun picks its importer by the extension: not .partial
    partial.write_bytes(longer.read_bytes()[: int(longer.stat().st_size * 0.8)])
    expected = SessionReader(partial).recovered_frames
    assert 30 <= expected < 75
    cut_rrd = tmp_path / "cut.rrd"
    command = [rerun, "mcap", "convert", "--recover", str(partial), "-o", str(cut_rrd)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows, _, pinholes = _rrd_contents(cut_rrd)
    assert rows[LEFT_IMAGE_TOPIC] == rows[RIGHT_IMAGE_TOPIC] == expected
    assert set(pinholes) == {LEFT_CALIBRATION_TOPIC, RIGHT_CALIBRATION_TOPIC}


# -- found in review -----------------------------------------------------------------


def test_a_writer_that_fails_before_its_first_frame_leaves_the_session_it_would_replace(tmp_path):
    """Found: `record --overwrite` failing on the first frame replaced a good session by an empty one."""
    path = write_session(tmp_path / "keep.mcap", make_pairs(3))
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="the source failed"):
        with SessionWriter(path, info=make_info(), overwrite=True):
            raise RuntimeError("the source failed")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.mcap"]  # no partial file either


def test_a_damaged_calibration_attachment_is_said_not_dropped_in_silence(tmp_path):
    """Found: one changed byte in the calibration made the session silently uncalibrated."""
    from typer.testing import CliRunner

    from workbench.cli import app

    path = write_session(tmp_path / "walk.mcap", make_pairs(3), calibration=kitti_like(), rms_px=0.3)
    data = bytearray(path.read_bytes())
    at = data.index(b"camera_matrix") if b"camera_matrix" in data else data.index(b"K1")
    data[at + 40] ^= 0x01  # inside the attachment: its CRC no longer matches
    path.write_bytes(bytes(data))
    reader = SessionReader(path)
    assert reader.calibration is None and reader.calibration_damaged
    runner = CliRunner()
    info = runner.invoke(app, ["info", str(path), "--annotations", str(tmp_path / "ann")])
    assert info.exit_code == 0 and "DAMAGED" in info.output
    detect = runner.invoke(app, ["detect", str(path), "-o", str(tmp_path / "d.rrd")])
    assert detect.exit_code == 3 and "calibration attachment" in detect.output and "damaged" in detect.output
    fixed = runner.invoke(app, ["recover", str(path), "-o", str(tmp_path / "fixed.mcap")])
    assert fixed.exit_code == 0 and "warning: the calibration attachment" in fixed.output

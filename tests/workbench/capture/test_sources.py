"""Capture sources: MJPEG passthrough through the VideoCapture path, image folders, the synthetic walk, bad input."""

from __future__ import annotations

import glob
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from freepath import synthetic
from workbench.capture import sources
from workbench.errors import UsageError
from workbench.store.session import EncodedImage, ImageFormat
from workbench.capture.sources import CaptureSource, SideBySideSource, SourceDisconnected, SourceError, SyntheticSource, open_source

SHAPE = (96, 160)  # rows, cols: lopsided on purpose, so that a swapped axis shows


# --------------------------------------------------------------------------- helpers (also used by test_record)


def textures(n: int, *, seed: int, shape=SHAPE) -> list[np.ndarray]:
    """`n` random BGR frames, smoothed so that JPEG keeps them recognisable."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (n, *shape, 3), dtype=np.uint8)
    return [cv2.GaussianBlur(frame, (5, 5), 0) for frame in noise]


def write_mjpg(path: Path, frames: list[np.ndarray], *, fps: float = 30.0, fourcc: str = "MJPG") -> Path:
    rows, cols = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (cols, rows))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} AVI files here"
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def avi_packets(path: Path) -> list[bytes]:
    """The ``##dc`` (compressed video) chunks of an AVI file, read with a RIFF parser of our own."""
    data = path.read_bytes()
    packets: list[bytes] = []

    def walk(start: int, end: int) -> None:
        offset = start
        while offset + 8 <= end:
            chunk_id = data[offset : offset + 4]
            (size,) = struct.unpack("<I", data[offset + 4 : offset + 8])
            if chunk_id in (b"RIFF", b"LIST"):
                walk(offset + 12, offset + 8 + size)
            elif chunk_id[2:] == b"dc" and size:
                packets.append(data[offset + 8 : offset + 8 + size])
            offset += 8 + size + (size & 1)

    walk(0, len(data))
    return packets


def mjpg_pair(folder: Path, *, n_left: int = 6, n_right: int = 6, fps: float = 30.0) -> tuple[Path, Path]:
    """Left and right MJPG AVI files of different random content (seeds 1 and 2)."""
    left = write_mjpg(folder / "left.avi", textures(n_left, seed=1), fps=fps)
    right = write_mjpg(folder / "right.avi", textures(n_right, seed=2), fps=fps)
    return left, right


def jpeg_folders(folder: Path, n: int = 4, *, suffix: str = ".jpg") -> tuple[Path, Path]:
    """Folders left/ and right/ of `n` encoded images each, named frame1, frame2, ..., frame10, ..."""
    out = []
    for side, seed in (("left", 3), ("right", 4)):
        path = folder / side
        path.mkdir()
        for index, frame in enumerate(textures(n, seed=seed)):
            ok, data = cv2.imencode(suffix, frame)
            assert ok
            (path / f"frame{index + 1}{suffix}").write_bytes(data.tobytes())
        out.append(path)
    return out[0], out[1]


def collect(source) -> list:
    with source:
        return list(source.pairs())


# --------------------------------------------------------------------------- video files: the capture path


def test_mjpg_files_give_their_packets_unchanged(tmp_path):
    left, right = mjpg_pair(tmp_path)
    source = open_source(f"video:{left},{right}")
    pairs = collect(source)
    assert len(pairs) == 6
    assert source.image_shape == SHAPE and source.fps == 30.0 and source.pixel_format == "MJPG"
    assert source.devices == (str(left), str(right)) and source.dropped == 0
    for pair, left_packet, right_packet in zip(pairs, avi_packets(left), avi_packets(right)):
        assert isinstance(pair.left, EncodedImage) and pair.left.format is ImageFormat.JPEG
        assert pair.left.data == left_packet and pair.right.data == right_packet  # left is left, byte for byte
    assert avi_packets(left)[0] != avi_packets(right)[0]  # the check above can tell the sides apart


def test_file_time_stamps_follow_the_stream_position(tmp_path):
    left, right = mjpg_pair(tmp_path, fps=25.0)
    source = open_source(f"video:{left},{right}")
    pairs = collect(source)
    offsets_ns = [pair.left_time_ns - source.start_time_ns for pair in pairs]
    assert offsets_ns == pytest.approx([i * 40_000_000 for i in range(6)], abs=1000)
    assert all(pair.left_time_ns == pair.right_time_ns for pair in pairs)


def test_a_decoded_codec_gives_arrays(tmp_path):
    frames = textures(3, seed=5)
    left = write_mjpg(tmp_path / "l.avi", frames, fourcc="FFV1")
    right = write_mjpg(tmp_path / "r.avi", frames, fourcc="FFV1")
    source = open_source(f"video:{left},{right}")
    pairs = collect(source)
    assert source.pixel_format == "ffv1" and len(pairs) == 3 and pairs[0].left.shape == (*SHAPE, 3)
    np.testing.assert_array_equal(pairs[1].left, frames[1])  # FFV1 is lossless


def test_a_shorter_right_video_is_a_disconnect_after_the_common_frames(tmp_path):
    left, right = mjpg_pair(tmp_path, n_left=6, n_right=4)
    got = []
    with open_source(f"video:{left},{right}") as source:
        with pytest.raises(SourceDisconnected, match=r"right video .*right\.avi stopped delivering frames after 4"):
            for pair in source.pairs():
                got.append(pair)
    assert len(got) == 4


@pytest.mark.parametrize("option", ["size", "fps"])
def test_a_size_or_rate_the_file_does_not_have_is_refused_saying_what_it_has(tmp_path, option):
    left, right = mjpg_pair(tmp_path)
    kwargs = {"size": (480, 640)} if option == "size" else {"fps": 60.0}
    with pytest.raises(SourceError, match=r"gives 160x96 at 30 fps \(MJPG\)"):
        open_source(f"video:{left},{right}", **kwargs).open()


def test_the_two_files_must_match(tmp_path):
    left = write_mjpg(tmp_path / "l.avi", textures(3, seed=1))
    right = write_mjpg(tmp_path / "r.avi", textures(3, seed=1, shape=(96, 128)))
    with pytest.raises(SourceError, match="the two streams differ"):
        open_source(f"video:{left},{right}").open()


@pytest.mark.parametrize("content", [None, b"not a video at all" * 50])
def test_a_missing_or_garbage_video_file_is_named(tmp_path, content):
    left, _ = mjpg_pair(tmp_path)
    bad = tmp_path / "bad.avi"
    if content is not None:
        bad.write_bytes(content)
    with pytest.raises(SourceError, match="bad.avi"):
        open_source(f"video:{left},{bad}").open()


def test_side_by_side_frames_are_split_into_halves(tmp_path):
    frames = textures(3, seed=6, shape=(96, 320))
    path = write_mjpg(tmp_path / "sbs.avi", frames)
    source = open_source(f"sbs:{path}")
    pairs = collect(source)
    assert isinstance(source, SideBySideSource) and source.image_shape == SHAPE and len(pairs) == 3
    capture = cv2.VideoCapture(str(path))
    ok, decoded = capture.read()
    np.testing.assert_array_equal(pairs[0].left, decoded[:, :160])
    np.testing.assert_array_equal(pairs[0].right, decoded[:, 160:])


# --------------------------------------------------------------------------- pairing by time, with fake captures


class _FakeCapture:
    """Grab times of a stream, in ms; no image content."""

    def __init__(self, times_ms: list[float], path: str) -> None:
        self.times_ms = list(times_ms)
        self.path = path
        self.frames = 0

    def grab(self):
        if not self.times_ms:
            return None
        self.frames += 1
        return round(self.times_ms.pop(0) * 1e6)

    def retrieve(self):
        return np.zeros(SHAPE, np.uint8)

    def release(self) -> None:
        pass


def _fake_pair_source(left_ms, right_ms, *, device: bool) -> CaptureSource:
    source = CaptureSource("L", "R", device=device, size=None, fps=None)
    source._captures = (_FakeCapture(left_ms, "L"), _FakeCapture(right_ms, "R"))
    source.fps = 30.0
    return source


def test_pairs_are_matched_within_half_a_period_and_the_older_frame_is_dropped():
    source = _fake_pair_source([0, 33.3, 66.7, 100], [20, 36, 70, 103], device=False)
    times = [(p.left_time_ns // 10**5, p.right_time_ns // 10**5) for p in source.pairs()]
    assert times == [(333, 200), (667, 700), (1000, 1030)]  # left 0 and right 36 had no partner
    assert source.dropped == 2


def test_a_camera_that_stops_is_a_disconnect():
    source = _fake_pair_source([0, 33.3, 66.7, 100], [0, 33.3], device=True)
    got = []
    with pytest.raises(SourceDisconnected, match="right camera R stopped delivering frames after 2"):
        for pair in source.pairs():
            got.append(pair)
    assert len(got) == 2


def test_a_camera_that_gives_no_frame_at_all_is_busy():
    source = _fake_pair_source([], [0], device=True)
    with pytest.raises(SourceError, match="L opened but delivers no frames") as caught:
        list(source.pairs())
    assert not isinstance(caught.value, SourceDisconnected)


def test_device_time_prefers_a_plausible_driver_stamp(monkeypatch):
    grab_ns = 5_000_000_000_000
    assert sources._device_time_ns(0.0, grab_ns) == grab_ns  # no stamp
    assert sources._device_time_ns(1.0, grab_ns) == grab_ns  # a stamp of another clock (1 ms after boot)
    import time

    mono_ms = time.monotonic_ns() / 1e6 - 20.0  # exposed 20 ms ago on the monotonic clock
    stamped = sources._device_time_ns(mono_ms, grab_ns)
    assert abs((time.time_ns() - stamped) - 20_000_000) < 50_000_000


# --------------------------------------------------------------------------- image folders


def test_image_folders_store_the_files_bytes_in_name_order(tmp_path):
    left, right = jpeg_folders(tmp_path, n=11)
    source = open_source(f"images:{left},{right}", fps=10.0)
    pairs = collect(source)
    names = [f"frame{i}" for i in range(1, 12)]  # frame2 before frame10
    assert [p.source_name for p in pairs] == names
    assert source.image_shape == SHAPE and source.pixel_format == "JPEG"
    for pair, name in zip(pairs, names):
        assert pair.left.data == (left / f"{name}.jpg").read_bytes()
        assert pair.right.data == (right / f"{name}.jpg").read_bytes()
    assert [p.left_time_ns - source.start_time_ns for p in pairs] == [i * 100_000_000 for i in range(11)]


def test_png_folders_are_stored_as_png(tmp_path):
    left, right = jpeg_folders(tmp_path, n=2, suffix=".png")
    pairs = collect(open_source(f"images:{left},{right}"))
    assert pairs[0].left.format is ImageFormat.PNG and pairs[0].left.data == (left / "frame1.png").read_bytes()


def test_other_image_formats_are_decoded(tmp_path):
    left, right = jpeg_folders(tmp_path, n=2, suffix=".bmp")
    pairs = collect(open_source(f"images:{left},{right}"))
    np.testing.assert_array_equal(pairs[1].right, cv2.imread(str(right / "frame2.bmp")))


def test_encoded_shape_reads_jpeg_and_png_headers():
    image = np.zeros((37, 53), np.uint8)
    for suffix, image_format in ((".jpg", ImageFormat.JPEG), (".png", ImageFormat.PNG)):
        data = cv2.imencode(suffix, image)[1].tobytes()
        assert sources._encoded_shape(data) == (image_format, (37, 53))
    assert sources._encoded_shape(b"\xff\xd8 garbage") is None
    assert sources._encoded_shape(b"GIF89a") is None


@pytest.mark.parametrize(
    "damage, message",
    [
        ("count", "different numbers of images"),
        ("garbage", r"frame2\.jpg is not a JPG image"),
        ("empty", "holds no images"),
        ("missing", "no such folder"),
    ],
)
def test_bad_image_folders_are_named(tmp_path, damage, message):
    left, right = jpeg_folders(tmp_path, n=3)
    if damage == "count":
        (right / "frame3.jpg").unlink()
    elif damage == "garbage":
        (right / "frame2.jpg").write_bytes(b"definitely not a jpeg")
    elif damage == "empty":
        for path in right.iterdir():
            path.unlink()
    elif damage == "missing":
        right = tmp_path / "nowhere"
    with pytest.raises(SourceError, match=message):
        collect(open_source(f"images:{left},{right}"))


def test_a_pair_of_another_size_is_skipped_with_a_message(tmp_path):
    """Found: the source stopped at the first image of another size; now it skips, as import kitti does."""
    left, right = jpeg_folders(tmp_path, n=3)
    (right / "frame2.jpg").write_bytes(cv2.imencode(".jpg", np.zeros((96, 128), np.uint8))[1].tobytes())
    source = open_source(f"images:{left},{right}")
    pairs = collect(source)
    assert [p.source_name for p in pairs] == ["frame1", "frame3"]
    assert source.skipped == ["skipped frame2.jpg / frame2.jpg: 128x96, not the session's 160x96"]
    assert pairs[1].left_time_ns - pairs[0].left_time_ns == round(1e9 / source.fps)  # no gap in the timing


def test_a_size_other_than_the_images_is_refused(tmp_path):
    left, right = jpeg_folders(tmp_path, n=1)
    with pytest.raises(SourceError, match="is 160x96, --size asked 640x480"):
        open_source(f"images:{left},{right}", size=(480, 640)).open()


# --------------------------------------------------------------------------- synthetic


def test_synthetic_gives_the_walk_of_freepath():
    source = open_source("synthetic", size=SHAPE, fps=10.0)
    with source:
        pairs = [pair for _, pair in zip(range(3), source.pairs())]
    walk = synthetic.walk(synthetic.default_world(), synthetic.Rig(shape=SHAPE), 3, fps=10.0, supersample=1)
    for pair, frame in zip(pairs, walk):
        np.testing.assert_array_equal(pair.left, frame.left)
        np.testing.assert_array_equal(pair.right, frame.right)
    assert not np.array_equal(pairs[0].left, pairs[0].right)
    assert [p.left_time_ns - source.start_time_ns for p in pairs] == [0, 100_000_000, 200_000_000]
    assert source.rig == "synthetic" and source.pixel_format == "MONO8" and source.fps == 10.0


class _FakeClock:
    """Stands in for the ``time`` module in workbench.capture.sources: sleeping advances it, nothing else does."""

    def __init__(self, now_ns: int) -> None:
        self.now_ns = now_ns

    def time_ns(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += round(seconds * 1e9)


def test_paced_synthetic_releases_frames_at_their_slots_and_counts_missed_ones(monkeypatch):
    clock = _FakeClock(10**18)
    monkeypatch.setattr(sources, "time", clock)
    source = SyntheticSource(shape=SHAPE, fps=10.0, realtime=True)
    period_ns = 100_000_000
    with source:
        stamps, drops = [], []
        for pair in source.pairs():
            stamps.append(pair.left_time_ns - source.start_time_ns)
            assert clock.now_ns >= pair.left_time_ns  # not released before its slot
            drops.append(source.dropped)
            if len(stamps) == 2:
                clock.now_ns += round(2.5 * period_ns)  # the consumer (or the renderer) stalls 2.5 periods
            if len(stamps) == 4:
                break
    assert stamps == [0, period_ns, 3 * period_ns, 4 * period_ns]  # slot 2 passed during the stall: missed
    assert drops == [0, 0, 1, 1]


# --------------------------------------------------------------------------- bad specs and devices


@pytest.mark.parametrize("spec", ["webcam:/dev/video0", "", "v4l2", "video:a.avi", "images:a,b,c", "synthetic:x"])
def test_malformed_specs_are_usage_errors_naming_the_schemes(spec):
    with pytest.raises(UsageError) as caught:
        open_source(spec)
    assert "--source" in str(caught.value)
    if spec.startswith("webcam") or not spec:
        for scheme in ("v4l2:", "sbs:", "video:", "images:", "synthetic"):
            assert scheme in str(caught.value)


def test_missing_devices_are_named():
    with pytest.raises(SourceError, match=r"no such device: /dev/video98, /dev/video99 \(video devices here: "):
        open_source("v4l2:/dev/video98,/dev/video99").open()


def test_a_file_is_not_a_device(tmp_path):
    fake = tmp_path / "video0"
    fake.write_bytes(b"")
    with pytest.raises(SourceError, match="is not a device"):
        open_source(f"v4l2:{fake},{fake}").open()


def _capture_devices() -> list[str]:
    found = []
    for path in sorted(glob.glob("/dev/video*")):
        capture = cv2.VideoCapture(path, cv2.CAP_V4L2)
        if capture.isOpened():
            found.append(path)
        capture.release()
    return found


def test_hardware_cameras_record_ten_pairs():
    nodes = sorted(glob.glob("/dev/video*"))
    if not nodes:
        pytest.skip("no /dev/video* device on this machine: the camera path is tested with MJPG AVI files instead")
    devices = _capture_devices()
    if not devices:
        pytest.skip(f"{', '.join(nodes)} exist but none opens as a V4L2 capture device")
    spec = f"v4l2:{devices[0]},{devices[1]}" if len(devices) >= 2 else f"sbs:{devices[0]}"
    with open_source(spec) as source:
        pairs = [pair for _, pair in zip(range(10), source.pairs())]
    assert len(pairs) == 10
    assert all(b.left_time_ns > a.left_time_ns for a, b in zip(pairs, pairs[1:]))

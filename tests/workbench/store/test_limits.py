"""Bounded inputs: every reader of outside data refuses, with one ``error:`` line, what is too large or hostile.

The hostile inputs are made here, small: PNG headers that claim a huge size,
zips whose headers are patched (encrypted flag, compression method 99, sizes
that lie, a bad CRC), members that inflate beyond a limit lowered through its
environment variable, JSON nested deep or with a 5000-digit integer, RLE
counts of 10**30, a strokes file of 10**6 points. And outputs that would
overwrite an input (the annotation store's masks), even with ``--overwrite``.
"""

from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from typer.testing import CliRunner

from workbench.exchange import cvat
from workbench.store import limits
from workbench.store.files import JsonInputError, OutputIsInputError, _nesting_depth, check_output, json_array_count, parse_json
from workbench.store.annotations import FREE, IGNORE, NOT_FREE, AnnotationStore, FrameStatus
from workbench.cli import app
from workbench.errors import WorkbenchError
from workbench.exchange import ExchangeFormatError, ExportFrame, cvat_archive, decode_rle, read_coco, read_cvat
from workbench.store.limits import LimitExceededError, check_image_bytes, check_pixels, image_header_size
from workbench.commands._options import parse_size
from workbench.store.params_file import ParamsFileError, read_params_file
from workbench.store.session import ImageFormat, SessionInfo, SessionWriter
from workbench.store.strokes import StrokesError, StrokesLimitError, parse_strokes, read_strokes

from tests.workbench.kitti_layout import make_kitti

SHAPE = (12, 20)  # rows, cols
INDICES = (0, 1, 2)
runner = CliRunner()


def cli(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def assert_clean_error(result, *words: str, code: int | None = None) -> None:
    """A non-zero exit, one ``error:`` line holding `words`, no traceback."""
    assert result.exit_code not in (0, None), result.output
    if code is not None:
        assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, result.output
    for word in words:
        assert word in errors[0], (word, errors[0])


# --------------------------------------------------------------------------
# Hostile files, built small
# --------------------------------------------------------------------------


def png_claiming(cols: int, rows: int, *, mode: str = "RGB") -> bytes:
    """A valid PNG of one pixel whose IHDR states `cols` x `rows` (CRC fixed): decoders believe the header."""
    buffer = io.BytesIO()
    Image.new(mode, (1, 1)).save(buffer, format="PNG")
    data = bytearray(buffer.getvalue())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", cols, rows)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def zip_of(members: dict[str, bytes | str], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return buffer.getvalue()


def members_of(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


# Offsets in a local file header and in a central directory entry (APPNOTE 4.3.7, 4.3.12).
_LOCAL, _CENTRAL = b"PK\x03\x04", b"PK\x01\x02"
_FIELDS = {  # name: (offset in the local header, offset in the central entry, struct format)
    "flags": (6, 8, "<H"), "method": (8, 10, "<H"), "crc": (14, 16, "<I"),
    "compressed": (18, 20, "<I"), "uncompressed": (22, 24, "<I"),
}


def patch_zip(data: bytes, member: str, **values: int) -> bytes:
    """`data` with header fields of `member` set in both its local header and its central directory entry."""
    out = bytearray(data)
    name = member.encode()
    patched = 0
    for signature, name_length_at, name_at, which in ((_LOCAL, 26, 30, 0), (_CENTRAL, 28, 46, 1)):
        at = out.find(signature)
        while at >= 0:
            length = struct.unpack_from("<H", out, at + name_length_at)[0]
            if bytes(out[at + name_at:at + name_at + length]) == name:
                for field, value in values.items():
                    offset, fmt = _FIELDS[field][which], _FIELDS[field][2]
                    struct.pack_into(fmt, out, at + offset, value)
                patched += 1
            at = out.find(signature, at + 4)
    assert patched == 2, f"{member}: found {patched} headers"
    return bytes(out)


def labels(seed: int = 0, shape=SHAPE) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice(np.array([NOT_FREE, FREE, IGNORE], np.uint8), size=shape)


def cvat_zip(labelmap: str | None = None, class_png: bytes | None = None, *, compression=zipfile.ZIP_DEFLATED) -> bytes:
    """A CVAT export of frame 1 as workbench writes it, with its labelmap or class mask replaced if given."""
    members = members_of(cvat_archive([ExportFrame(1, labels(1))]))
    if labelmap is not None:
        members["labelmap.txt"] = labelmap.encode()
    if class_png is not None:
        members["SegmentationClass/000001.png"] = class_png
    return zip_of(members, compression)


def write_session(path: Path, *, shape=SHAPE, indices=INDICES) -> Path:
    info = SessionInfo(rig="test", image_shape=shape, fps=10.0, start_time_ns=0)
    rng = np.random.default_rng(1)
    with SessionWriter(path, info=info, image_format=ImageFormat.PNG) as writer:
        for index in indices:
            left, right = (rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(2))
            writer.write_frame(index, left, right, left_time_ns=index * 100_000_000, right_time_ns=index * 100_000_000)
    return path


@pytest.fixture
def session(tmp_path) -> Path:
    return write_session(tmp_path / "walk.mcap")


def import_file(kind: str, path: Path, session: Path, tmp_path: Path):
    return cli("import", kind, path, "--session", session, "--annotations", tmp_path / "ann")


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------
# limits: pixels, environment variables
# --------------------------------------------------------------------------


def test_check_pixels_names_the_size_the_limit_and_its_variable(monkeypatch):
    monkeypatch.delenv("WORKBENCH_MAX_MEGAPIXELS", raising=False)
    check_pixels(8000, 8000, what="x")  # 64 megapixels: at the limit
    with pytest.raises(LimitExceededError) as caught:
        check_pixels(20000, 20000, what="big.png")
    message = str(caught.value)
    assert "big.png is 20000x20000" in message and "400.0 megapixels" in message and "limit of 64" in message
    assert "WORKBENCH_MAX_MEGAPIXELS" in message and caught.value.exit_code == 3
    monkeypatch.setenv("WORKBENCH_MAX_MEGAPIXELS", "500")
    check_pixels(20000, 20000, what="big.png")  # raised: the same size passes


@pytest.mark.parametrize("text", ["lots", "-3", "0", "nan", "inf"])
def test_a_limit_variable_that_is_no_positive_number_is_one_clear_error(monkeypatch, text):
    monkeypatch.setenv("WORKBENCH_MAX_MEGAPIXELS", text)
    with pytest.raises(WorkbenchError, match="WORKBENCH_MAX_MEGAPIXELS: expected a positive number"):
        limits.max_pixels()


def test_image_header_size_reads_the_header_only():
    assert image_header_size(png_claiming(20000, 30000)) == (30000, 20000)  # rows, cols; nothing decoded
    assert image_header_size(b"not an image") is None
    with pytest.raises(LimitExceededError, match="30000x30000"):
        check_image_bytes(png_claiming(30000, 30000), what="x.png")
    check_image_bytes(b"not an image", what="x")  # nothing to check: the decoder reports it


def test_parse_size_refuses_sizes_over_the_pixel_limit(monkeypatch):
    monkeypatch.delenv("WORKBENCH_MAX_MEGAPIXELS", raising=False)
    assert parse_size("640x480") == (480, 640)
    with pytest.raises(LimitExceededError, match=r"--size is 100000x100000: 10000\.0 megapixels"):
        parse_size("100000x100000")
    with pytest.raises(WorkbenchError, match="COLSxROWS"):
        parse_size("1x" + "9" * 5000)  # no int() of 5000 digits
    monkeypatch.setenv("WORKBENCH_MAX_MEGAPIXELS", "10001")
    assert parse_size("60000x60000") == (60000, 60000)
    with pytest.raises(WorkbenchError, match="at most 65500 px"):  # JPEG's longest side, whatever the limit
        parse_size("100000x100000")
    with pytest.raises(WorkbenchError, match="at most 65500 px"):  # few pixels, but a side no encoder takes
        parse_size("70000x2")


# --------------------------------------------------------------------------
# _files: the bounded JSON reader
# --------------------------------------------------------------------------


def _depth(value) -> int:
    if isinstance(value, list):
        return 1 + max((_depth(v) for v in value), default=0)
    if isinstance(value, dict):
        return 1 + max((_depth(v) for v in value.values()), default=0)
    return 0


# Strings full of what could fool a scanner: brackets, quotes and backslashes (escaped by json.dumps), non-ASCII.
_tricky_text = st.text(alphabet=st.sampled_from(['[', ']', '{', '}', '"', '\\', 'a', ',', ':', 'é', '\n', '\x00']),
                       max_size=8)
_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | _tricky_text,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(_tricky_text, children, max_size=4),
    max_leaves=30,
)


@settings(max_examples=200, deadline=None)
@given(_json_values, st.booleans(), st.sampled_from([1, 2, 3, 5, 64, 1 << 20]))
def test_nesting_depth_is_the_real_depth_of_any_json(value, ascii_only, chunk):
    text = json.dumps(value, ensure_ascii=ascii_only)
    assert _nesting_depth(text, chunk=chunk) == _depth(value)


@pytest.mark.parametrize(
    ("text", "depth"),
    [
        ("[]", 1),
        ('["[[[", {"a": "]]]"}]', 2),
        (r'["\\", [[1]]]', 3),  # an escaped backslash, then a real closing quote
        (r'["\"[[", [1]]', 2),  # an escaped quote: the brackets after it are in the string
        (r'["\\\"[[[", 0]', 1),  # \\ then \": still in the string
        ("", 0),
        ("7", 0),
    ],
)
def test_nesting_depth_of_hand_made_texts(text, depth):
    for chunk in (1, 2, 3, 1 << 20):
        assert _nesting_depth(text, chunk=chunk) == depth


def test_json_array_count_counts_the_arrays_at_one_depth():
    strokes = [{"frame": 0, "label": "free", "points_xy": [[1, 2], [3, 4], [5, 6]]},
               {"frame": 1, "label": "[[x]]", "points_xy": [[7, 8]]}]
    text = json.dumps(strokes, indent=1)
    for chunk in (1, 3, 1 << 20):
        assert json_array_count(text, depth=4, chunk=chunk) == 4
        assert json_array_count(text, depth=3, chunk=chunk) == 2
        assert json_array_count(text, depth=1, chunk=chunk) == 1


def test_parse_json_refuses_deep_nesting_and_the_variable_raises_the_limit(monkeypatch):
    monkeypatch.delenv("WORKBENCH_MAX_JSON_DEPTH", raising=False)
    deep = "[" * 100 + "]" * 100
    with pytest.raises(LimitExceededError) as caught:
        parse_json(deep, source="d.json", expected="x")
    assert "d.json: JSON nesting depth: 100 levels, more than the limit of 64" in str(caught.value)
    assert "WORKBENCH_MAX_JSON_DEPTH" in str(caught.value)
    with pytest.raises(LimitExceededError, match="200000 levels"):
        parse_json("[" * 200_000 + "]" * 200_000, source="d.json", expected="x")
    monkeypatch.setenv("WORKBENCH_MAX_JSON_DEPTH", "100")
    assert _depth(parse_json(deep, source="d.json", expected="x")) == 100


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"[" + b"1" * 5000 + b"]", "an integer of more than 4300 digits"),
        (b"\xff\xfe garbage", "not UTF-8"),
        (b'{"a": ', "not valid JSON"),
    ],
)
def test_parse_json_names_what_it_cannot_read(data, words):
    with pytest.raises(JsonInputError) as caught:
        parse_json(data, source="f.json", expected="a thing")
    assert words in str(caught.value) and str(caught.value).startswith("f.json: ")


# --------------------------------------------------------------------------
# Outputs: never an input, never inside an annotation store
# --------------------------------------------------------------------------


@pytest.fixture
def world(tmp_path, session):
    store = AnnotationStore.for_session(tmp_path / "ann", session)
    for index in INDICES:
        store.write(index, labels(index), status=FrameStatus.EDITED, capture_time_ns=index)
    return tmp_path, session, store


def test_export_images_into_the_store_folder_is_refused_even_with_overwrite(world):
    tmp_path, session, store = world
    before = files_of(store.folder)
    for folder in (store.folder, store.folder / "images", tmp_path / "ann" / ".." / "ann" / store.folder.name):
        result = cli("export", "cvat", session, "-o", tmp_path / "o.zip", "--annotations", tmp_path / "ann",
                     "--images", folder, "--overwrite")
        assert_clean_error(result, "--images", "annotation store", code=4)
        assert files_of(store.folder) == before, folder  # the masks untouched
        assert not (tmp_path / "o.zip").exists()
    result = cli("export", "cvat", session, "-o", tmp_path / "o.zip", "--annotations", tmp_path / "ann",
                 "--images", tmp_path / "images")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert files_of(store.folder) == before


def test_export_output_inside_the_store_or_on_the_session_is_refused(world):
    tmp_path, session, store = world
    before = files_of(store.folder)
    result = cli("export", "coco", session, "-o", store.folder / "out.json", "--annotations", tmp_path / "ann",
                 "--overwrite")
    assert_clean_error(result, "annotation store", code=4)
    assert files_of(store.folder) == before
    twin = tmp_path / "walk.json"
    twin.hardlink_to(session)  # the session under an output's name
    result = cli("export", "coco", session, "-o", twin, "--annotations", tmp_path / "ann", "--overwrite")
    assert_clean_error(result, "also an input", code=4)
    images = tmp_path / "images"
    images.mkdir()
    (images / "000001.png").symlink_to(next(p for p in store.folder.rglob("*") if p.is_file()))
    result = cli("export", "cvat", session, "-o", tmp_path / "o.zip", "--annotations", tmp_path / "ann",
                 "--images", images, "--overwrite")
    assert_clean_error(result, "--images", code=4)
    assert files_of(store.folder) == before


def test_check_output_refuses_a_file_of_any_store(tmp_path):
    store = tmp_path / "ann" / "walk"
    store.mkdir(parents=True)
    (store / "index.sqlite3").write_bytes(b"")
    for path in (store / "000000.png", store / "deeper" / "new" / "x.json"):
        with pytest.raises(OutputIsInputError, match="annotation store"):
            check_output(path, overwrite=True)
    assert check_output(tmp_path / "out" / "x.json", overwrite=False, suffixes=(".json",)) == tmp_path / "out" / "x.json"


# --------------------------------------------------------------------------
# CVAT zips
# --------------------------------------------------------------------------


def test_a_labelmap_inflating_beyond_the_cap_is_refused_and_the_variable_lets_it_in(tmp_path, session, monkeypatch):
    padding = "# a comment line, as long as it takes\n" * 1000  # 38 kB of text
    labelmap = members_of(cvat_archive([]))["labelmap.txt"].decode() + padding
    path = tmp_path / "big_labelmap.zip"
    path.write_bytes(cvat_zip(labelmap))
    monkeypatch.setenv("WORKBENCH_MAX_ZIP_MEMBER_MB", "1")  # text members: 1/64 of it, 16 kB
    result = import_file("cvat", path, session, tmp_path)
    assert_clean_error(result, "labelmap.txt", "WORKBENCH_MAX_ZIP_MEMBER_MB", "a text member", code=3)
    assert not (tmp_path / "ann").exists()
    monkeypatch.setenv("WORKBENCH_MAX_ZIP_MEMBER_MB", "4")  # 64 kB of text: the same zip imports
    result = import_file("cvat", path, session, tmp_path)
    assert result.exit_code == 0, result.output


def test_a_member_larger_than_the_member_limit_is_refused_from_its_header(tmp_path, session, monkeypatch):
    monkeypatch.setenv("WORKBENCH_MAX_ZIP_MEMBER_MB", "0.01")  # 10 kB
    noise = np.random.default_rng(0).integers(0, 256, (100, 100, 3), dtype=np.uint8)  # incompressible: ~30 kB
    path = tmp_path / "big_member.zip"
    path.write_bytes(cvat_zip(class_png=cv2.imencode(".png", noise)[1].tobytes(), compression=zipfile.ZIP_STORED))
    result = import_file("cvat", path, session, tmp_path)
    assert_clean_error(result, "SegmentationClass/000001.png", "more than the limit of 0.01 MiB",
                       "WORKBENCH_MAX_ZIP_MEMBER_MB", code=3)


def test_a_member_of_a_high_compression_ratio_is_refused_and_the_variable_lets_it_in(tmp_path, session, monkeypatch):
    labelmap = members_of(cvat_archive([]))["labelmap.txt"].decode() + "#" * (2 << 20) + "\n"  # 2 MiB, ~1000:1
    path = tmp_path / "ratio.zip"
    path.write_bytes(cvat_zip(labelmap))
    result = import_file("cvat", path, session, tmp_path)
    assert_clean_error(result, "labelmap.txt", "compression ratio", "more than the limit of 200 to 1",
                       "WORKBENCH_MAX_ZIP_RATIO", code=3)
    monkeypatch.setenv("WORKBENCH_MAX_ZIP_RATIO", "5000")
    assert import_file("cvat", path, session, tmp_path).exit_code == 0


def test_a_member_that_inflates_beyond_its_declared_size_is_refused(tmp_path, session):
    padding = "#" * 5000 + "\n"
    data = cvat_zip(members_of(cvat_archive([]))["labelmap.txt"].decode() + padding)
    lying = patch_zip(data, "labelmap.txt", uncompressed=100)  # the header says 100 bytes; it inflates to 5 kB
    with pytest.raises(ExchangeFormatError, match="labelmap.txt cannot be read"):
        read_cvat(lying, source="t.zip")
    path = tmp_path / "lying.zip"
    path.write_bytes(lying)
    assert_clean_error(import_file("cvat", path, session, tmp_path), "labelmap.txt", code=3)


def test_a_bad_crc_is_one_clear_error(tmp_path, session):
    data = cvat_zip(compression=zipfile.ZIP_STORED)
    info = zipfile.ZipFile(io.BytesIO(data)).getinfo("labelmap.txt")
    bad = patch_zip(data, "labelmap.txt", crc=info.CRC ^ 0xFFFF)
    path = tmp_path / "crc.zip"
    path.write_bytes(bad)
    assert_clean_error(import_file("cvat", path, session, tmp_path), "labelmap.txt", "CRC", code=3)


def test_an_encrypted_member_is_refused_by_name(tmp_path, session):
    path = tmp_path / "encrypted.zip"
    path.write_bytes(patch_zip(cvat_zip(), "SegmentationClass/000001.png", flags=0x1))
    assert_clean_error(import_file("cvat", path, session, tmp_path), "SegmentationClass/000001.png", "encrypted",
                       code=3)


def test_compression_method_99_is_refused_by_name(tmp_path, session):
    path = tmp_path / "aes.zip"
    path.write_bytes(patch_zip(cvat_zip(compression=zipfile.ZIP_STORED), "labelmap.txt", method=99))
    assert_clean_error(import_file("cvat", path, session, tmp_path), "labelmap.txt", "method 99", code=3)


def test_a_png_mask_claiming_20000x20000_is_refused_before_decoding(tmp_path, session, monkeypatch):
    path = tmp_path / "bomb.zip"
    path.write_bytes(cvat_zip(class_png=png_claiming(20000, 20000)))
    result = import_file("cvat", path, session, tmp_path)
    assert_clean_error(result, "SegmentationClass/000001.png", "20000x20000", "WORKBENCH_MAX_MEGAPIXELS", code=3)
    monkeypatch.setenv("WORKBENCH_MAX_MEGAPIXELS", "500")  # beyond Pillow's own limit: no DecompressionBombError
    result = import_file("cvat", path, session, tmp_path)
    assert_clean_error(result, "20000x20000", "the session's images are 20x12", code=3)


def test_a_mask_raised_beyond_pillow_s_own_limit_still_decodes(monkeypatch):
    monkeypatch.setenv("WORKBENCH_MAX_MEGAPIXELS", "500")
    frame = read_cvat(cvat_zip(class_png=png_claiming(20000, 10000, mode="L"))).frames[0]
    assert frame.shape == (10000, 20000)  # read without Pillow's DecompressionBombError (the pixels are broken)
    with pytest.raises(ExchangeFormatError, match="not a readable PNG"):
        frame.mask()


# --------------------------------------------------------------------------
# COCO JSON
# --------------------------------------------------------------------------


def coco(counts, *, size=(3, 5), width=5, height=3) -> bytes:
    return json.dumps({
        "images": [{"id": 1, "file_name": "000001.png", "width": width, "height": height}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1,
                         "segmentation": {"size": list(size), "counts": counts}}],
        "categories": [{"id": 1, "name": "free"}],
    }).encode()


@pytest.mark.parametrize(
    ("counts", "words"),
    [
        ([10**30], "run length of about 10^30 pixels is longer than the 3x5 image"),
        ([1, 10**30, 2], "longer than the 3x5 image"),
        ([5, 5, 4], "add up to 14 pixels, the 3x5 image has 15"),
        ([5, 5, 6], "add up to 16 pixels"),
        ([1] * 17, "17 run lengths, more than the 3x5 image can have"),
        ([True, 14], "integers >= 0"),
        ([7.5, 7.5], "integers >= 0"),
        ("11110O30M", "add up to 13 pixels, the 3x5 image has 15"),  # compressed: its decoded counts too
        ("oooooooooo0", "longer than the 3x5 image"),
        ("0" * 200, "more than the 3x5 image can have"),
    ],
)
def test_rle_counts_must_add_up_to_the_image(counts, words):
    frame = read_coco(coco(counts), source="c.json")[0]
    with pytest.raises(ExchangeFormatError) as caught:
        frame.mask()
    assert words in str(caught.value) and "annotations[0] (free on image 1 '000001.png')" in str(caught.value)


def test_rle_counts_of_10_to_the_30_are_one_clear_error_from_the_command(tmp_path):
    session = write_session(tmp_path / "walk.mcap", shape=(3, 5))
    path = tmp_path / "huge.json"
    path.write_bytes(coco([10**30]))
    assert_clean_error(import_file("coco", path, session, tmp_path), "annotations[0]", "longer than", code=3)
    assert not (tmp_path / "ann").exists()


def test_decode_rle_refuses_a_size_over_the_pixel_limit_before_allocating():
    with pytest.raises(LimitExceededError, match="megapixels"):
        decode_rle({"size": [100000, 100000], "counts": [10**10]})


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (b"[" * 200_000 + b"]" * 200_000, ["JSON nesting depth: 200000 levels", "WORKBENCH_MAX_JSON_DEPTH"]),
        (b'{"images": [], "x": ' + b"7" * 5000 + b"}", ["an integer of more than 4300 digits"]),
        (coco([100000 * 100000], size=(100000, 100000), width=100000, height=100000),
         ["images[0] is 100000x100000", "WORKBENCH_MAX_MEGAPIXELS"]),
    ],
    ids=["deep", "5000-digits", "huge-image"],
)
def test_hostile_coco_files_are_one_clear_error(tmp_path, session, content, words):
    path = tmp_path / "hostile.json"
    path.write_bytes(content)
    assert_clean_error(import_file("coco", path, session, tmp_path), *words, code=3)
    assert not (tmp_path / "ann").exists()


# --------------------------------------------------------------------------
# Strokes
# --------------------------------------------------------------------------


def strokes_file(path: Path, n_points: int, *, per_stroke: int = 1000) -> Path:
    """Strokes of `per_stroke` points (the last one fewer) on frame 0, `n_points` in all, written as text directly."""
    sizes = [min(per_stroke, n_points - start) for start in range(0, n_points, per_stroke)]
    strokes = (f'{{"frame": 0, "label": "free", "points_xy": [{", ".join(["[3.25, 7.5]"] * size)}]}}' for size in sizes)
    path.write_text("[" + ", ".join(strokes) + "]")
    return path


def test_a_strokes_file_of_a_million_points_is_refused(tmp_path, session):
    path = strokes_file(tmp_path / "s.json", 1_000_000)
    result = cli("annotate", session, "--annotations", tmp_path / "ann", "--strokes", path)
    assert_clean_error(result, "1000000 points", "limit of 100000 points", "WORKBENCH_MAX_STROKE_POINTS", code=3)
    assert not (tmp_path / "ann").exists()


def test_the_point_limit_is_exact_and_its_variable_raises_it(tmp_path, monkeypatch):
    monkeypatch.setenv("WORKBENCH_MAX_STROKE_POINTS", "1000")
    assert sum(len(s.points_xy) for s in read_strokes(strokes_file(tmp_path / "a.json", 1000, per_stroke=7))) == 1000
    with pytest.raises(StrokesLimitError) as caught:
        read_strokes(strokes_file(tmp_path / "b.json", 1001, per_stroke=7))
    assert isinstance(caught.value, StrokesError) and isinstance(caught.value, LimitExceededError)
    assert "1001 points, more than the limit of 1000 points" in str(caught.value)
    with pytest.raises(StrokesLimitError, match="1001 points"):  # decoded documents (the manifest's) too
        parse_strokes(json.loads((tmp_path / "b.json").read_text()))
    monkeypatch.setenv("WORKBENCH_MAX_STROKE_POINTS", "1001")
    assert len(read_strokes(tmp_path / "b.json")) == 143


def test_a_deep_strokes_file_names_the_depth_limit(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(StrokesLimitError, match="WORKBENCH_MAX_JSON_DEPTH"):
        read_strokes(path)


def test_a_hundred_thousand_points_parse_into_floats(tmp_path):
    path = strokes_file(tmp_path / "s.json", 100_000, per_stroke=100_000)
    strokes = read_strokes(path)
    assert len(strokes[0].points_xy) == 100_000 and isinstance(strokes[0].points_xy[0][0], float)


# --------------------------------------------------------------------------
# Images: KITTI folders, the images: source, record --size
# --------------------------------------------------------------------------


def test_a_30000x30000_png_in_a_kitti_folder_is_refused_before_decoding(tmp_path):
    root = tmp_path / "kitti"
    for side in ("image_2", "image_3"):
        (root / side).mkdir(parents=True)
        (root / side / "um_000000.png").write_bytes(png_claiming(30000, 30000))
    result = cli("import", "kitti", root, "-o", tmp_path / "k.mcap", "--annotations", tmp_path / "ann")
    assert_clean_error(result, "um_000000.png is 30000x30000", "900.0 megapixels", "WORKBENCH_MAX_MEGAPIXELS", code=3)
    assert not (tmp_path / "k.mcap").exists()


def test_a_huge_kitti_ground_truth_is_refused_before_decoding(tmp_path):
    make_kitti(tmp_path / "kitti")
    (tmp_path / "kitti/training/gt_image_2/um_road_000001.png").write_bytes(png_claiming(20000, 20000))
    result = cli("import", "kitti", tmp_path / "kitti", "-o", tmp_path / "k.mcap", "--annotations", tmp_path / "ann")
    assert_clean_error(result, "um_road_000001.png is 20000x20000", "WORKBENCH_MAX_MEGAPIXELS", code=3)
    assert not (tmp_path / "k.mcap").exists()


@pytest.mark.parametrize("suffix", [".png", ".bmp"])
def test_an_image_folder_source_checks_each_header_before_decoding(tmp_path, suffix):
    left, right = tmp_path / "L", tmp_path / "R"
    for folder in (left, right):
        folder.mkdir()
        for name in ("a", "b"):
            cv2.imwrite(str(folder / f"{name}{suffix}"), np.zeros((8, 10), np.uint8))
    huge = png_claiming(20000, 20000)
    if suffix == ".bmp":  # a BMP header claiming 20000x20000 (BITMAPINFOHEADER, 8 bits)
        huge = b"BM" + struct.pack("<IHHI", 54, 0, 0, 54) + struct.pack("<IiiHHIIiiII", 40, 20000, 20000, 1, 8, 0, 0,
                                                                         0, 0, 0, 0)
    (right / f"b{suffix}").write_bytes(huge)
    result = cli("record", "-o", tmp_path / "r.mcap", "--source", f"images:{left},{right}")
    assert_clean_error(result, f"b{suffix} is 20000x20000", "WORKBENCH_MAX_MEGAPIXELS", code=3)


def test_record_of_a_synthetic_100000x100000_is_refused_at_once(tmp_path):
    result = cli("record", "-o", tmp_path / "s.mcap", "--source", "synthetic", "--size", "100000x100000")
    assert_clean_error(result, "--size is 100000x100000", "10000.0 megapixels", "WORKBENCH_MAX_MEGAPIXELS", code=3)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------
# Parameter files
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "kind", "words"),
    [
        ("[" * 100 + "]" * 100, LimitExceededError, "WORKBENCH_MAX_JSON_DEPTH"),
        ('{"version": ' + "1" * 5000 + ', "methods": {}}', ParamsFileError, "4300 digits"),
        ('{"version": 1,', ParamsFileError, "not valid JSON"),
    ],
)
def test_parameter_files_are_read_through_the_bounded_reader(tmp_path, text, kind, words):
    path = tmp_path / "p.json"
    path.write_text(text)
    with pytest.raises(kind) as caught:
        read_params_file(path)
    assert words in str(caught.value) and "p.json" in str(caught.value)


# --------------------------------------------------------------------------
# Found in review: variations the first fixes missed
# --------------------------------------------------------------------------


def test_a_coco_width_of_four_thousand_digits_is_one_clear_error(tmp_path, session):
    document = json.loads(coco([15], size=(3, 5)))
    document["images"][0]["width"] = 10**4000
    path = tmp_path / "wide.json"
    path.write_text(json.dumps(document))
    assert_clean_error(import_file("coco", path, session, tmp_path), "megapixels", "WORKBENCH_MAX_MEGAPIXELS", code=3)


def test_a_coco_file_name_of_five_thousand_digits_is_one_clear_error(tmp_path, session):
    document = json.loads(coco([15], size=(3, 5)))
    document["images"][0]["file_name"] = "0" * 5000 + "1" * 10 + ".png"
    path = tmp_path / "long.json"
    path.write_text(json.dumps(document))
    assert_clean_error(import_file("coco", path, session, tmp_path), "beyond the largest index", code=3)


def test_a_labelmap_of_many_labels_is_read_and_a_repeated_one_is_named(tmp_path):
    lines = [f"label{k}:{k % 256},{k // 256 % 256 + 1},7::" for k in range(1, 30_000)]  # colours of their own
    text = "\n".join(["free:0,200,0::", "not_free:139,0,0::", *lines, "label7:1,2,3::"]) + "\n"
    with pytest.raises(ExchangeFormatError, match="label 'label7' is defined twice"):
        cvat._parse_labelmap(text.encode(), "labelmap.txt")


def test_calibrate_checks_each_image_header_before_decoding(tmp_path):
    (tmp_path / "pairs").mkdir()
    for side in ("left", "right"):
        (tmp_path / "pairs" / f"{side}01.png").write_bytes(png_claiming(30000, 30000))
    result = cli("calibrate", tmp_path / "pairs", "-o", tmp_path / "c.yml", "--board", "9x6", "--square", "0.025")
    assert_clean_error(result, "30000x30000", "WORKBENCH_MAX_MEGAPIXELS", code=3)


def test_strokes_stored_and_new_together_are_held_to_the_limit(tmp_path, monkeypatch):
    session = tmp_path / "walk.mcap"
    assert cli("record", "-o", session, "--source", "synthetic", "--count", "2", "--size", "128x96").exit_code == 0
    monkeypatch.setenv("WORKBENCH_MAX_STROKE_POINTS", "5")
    root = tmp_path / "ann"
    first = strokes_file(tmp_path / "a.json", 3, per_stroke=3)
    assert cli("annotate", session, "--annotations", root, "--strokes", first, "--methods", "vdisparity",
               "--num-disparities", "16").exit_code == 0
    store = AnnotationStore.for_session(root, session)
    before = store.get(0)
    result = cli("annotate", session, "--annotations", root, "--strokes", first, "--methods", "vdisparity",
                 "--num-disparities", "16")
    assert_clean_error(result, "frame 0's strokes, stored and new", "6 points", "limit of 5", code=3)
    assert store.get(0) == before

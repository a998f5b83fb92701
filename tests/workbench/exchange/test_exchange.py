"""Export and import of masks: COCO RLE JSON and CVAT "Segmentation mask 1.1" zips, the CLI, bad input."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image
from typer.testing import CliRunner

from freepath.stereo import StereoCalibration, rectification_maps, rectify
from workbench.store.annotations import FREE, IGNORE, NOT_FREE, AnnotationStore, FrameStatus
from workbench.cli import app
from workbench.errors import WorkbenchError
from workbench.exchange import ExchangeFormatError, ExportFrame, ImportConflictError, coco_document, cvat_archive, decode_rle, encode_rle, import_frames, read_coco, read_cvat, rle_counts, rle_counts_from_string, rle_counts_to_string, voc_instance_color
from workbench.store.session import ImageFormat, SessionInfo, SessionReader, SessionWriter

SHAPE = (12, 20)  # rows, cols: lopsided, so a transposed mask cannot pass
INDICES = (0, 1, 2, 5)  # a gap: images map to frame indices, not positions
START_NS = 1_700_000_000_000_000_000
runner = CliRunner()

label_masks = arrays(np.uint8, st.tuples(st.integers(1, 9), st.integers(1, 9)), elements=st.sampled_from([0, 1, 255]))


def _labels(seed: int, shape=SHAPE) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice(np.array([NOT_FREE, FREE, IGNORE], np.uint8), size=shape)


def _calibration(shape=SHAPE) -> StereoCalibration:
    """A rig whose rectification visibly moves the image (the cameras are rotated against each other)."""
    rows, cols = shape
    K = np.array([[30.0, 0, cols / 2], [0, 30.0, rows / 2], [0, 0, 1]])
    angle = 0.08
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    return StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=R, T=np.array([-0.1, 0.0, 0.0]), image_shape=shape)


def write_session(path: Path, *, calibration: bool = True, indices=INDICES, shape=SHAPE) -> dict[int, np.ndarray]:
    """A small session of random grey PNG pairs; returns the left images by frame index."""
    info = SessionInfo(rig="test", image_shape=shape, fps=10.0, start_time_ns=START_NS)
    rng = np.random.default_rng(1)
    lefts = {}
    with SessionWriter(path, info=info, calibration=_calibration(shape) if calibration else None,
                       image_format=ImageFormat.PNG) as writer:
        for index in indices:
            left, right = (cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (3, 3), 0) for _ in range(2))
            time_ns = START_NS + index * 100_000_000
            writer.write_frame(index, left, right, left_time_ns=time_ns, right_time_ns=time_ns + 7,
                               source_name=f"src{index}")
            lefts[index] = left
    return lefts


@pytest.fixture
def world(tmp_path):
    """A session and a store with three annotated frames of different statuses."""
    session = tmp_path / "walk.mcap"
    write_session(session)
    store = AnnotationStore.for_session(tmp_path / "ann", session)
    masks = {0: _labels(0), 2: _labels(2), 5: _labels(5)}
    masks[5][:] = IGNORE  # a frame with no label at all
    masks[5][3, 4] = FREE
    for index, status in zip(masks, (FrameStatus.PROPOSED, FrameStatus.EDITED, FrameStatus.REVIEWED)):
        store.write(index, masks[index], status=status, capture_time_ns=START_NS + index)
    return tmp_path, session, store, masks


def cli(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def files_of(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------
# RLE
# --------------------------------------------------------------------------

# Column-major: 0 1 0 | 1 1 0 | 1 0 0 | 0 0 1 | 0 1 1 -> runs 1,1,1,2,1,1,4,1,1,2.
HAND_MASK = np.array([[0, 1, 1, 0, 0], [1, 1, 0, 0, 1], [0, 0, 0, 1, 1]], bool)
HAND_COUNTS = [1, 1, 1, 2, 1, 1, 4, 1, 1, 2]
# From the fourth count on, differences to the count two before: 1 1 1 1 0 -1 3 0 -3 1;
# one char each: 48 + x, and 48 + (x & 31) for -1 ('O') and -3 ('M').
HAND_STRING = "11110O30M1"


def test_rle_of_a_hand_counted_3x5_mask():
    assert rle_counts(HAND_MASK).tolist() == HAND_COUNTS
    assert rle_counts_to_string(HAND_COUNTS) == HAND_STRING
    assert rle_counts_from_string(HAND_STRING).tolist() == HAND_COUNTS
    assert encode_rle(HAND_MASK) == {"size": [3, 5], "counts": HAND_STRING}
    assert np.array_equal(decode_rle({"size": [3, 5], "counts": HAND_STRING}), HAND_MASK)
    assert np.array_equal(decode_rle({"size": [3, 5], "counts": HAND_COUNTS}), HAND_MASK)  # uncompressed counts


def test_rle_starts_with_zeros_and_spans_several_chars_for_long_runs():
    assert rle_counts(np.ones((2, 3), bool)).tolist() == [0, 6]
    assert rle_counts(np.zeros((2, 3), bool)).tolist() == [6]
    line = np.zeros((1, 100), bool)
    line[0, 40:] = True
    # 40 = 8 + 1*32: 'X' (8 | continuation 32, + 48) then '1'; 60 = 28 + 32: 'l' then '1'.
    assert encode_rle(line)["counts"] == "X1l1"
    assert rle_counts_from_string("X1l1").tolist() == [40, 60]


@settings(max_examples=150, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 12), st.integers(1, 12))))
def test_rle_is_pycocotools_rle(mask):
    cocomask = pytest.importorskip("pycocotools.mask")
    reference = cocomask.encode(np.asfortranarray(mask.astype(np.uint8)))
    ours = encode_rle(mask)
    assert ours["counts"] == reference["counts"].decode("ascii") and ours["size"] == list(reference["size"])
    assert np.array_equal(decode_rle(ours), mask)


def test_rle_of_a_large_mask_is_pycocotools_rle_and_its_area_and_bbox_too():
    cocomask = pytest.importorskip("pycocotools.mask")
    mask = np.zeros((375, 1242), bool)
    mask[200:, 300:900] = True
    mask[0, 0] = True
    reference = cocomask.encode(np.asfortranarray(mask.astype(np.uint8)))
    frame = ExportFrame(index=3, mask=np.where(mask, FREE, IGNORE).astype(np.uint8))
    annotation = coco_document([frame], session_stem="s")["annotations"][0]
    assert annotation["segmentation"]["counts"] == reference["counts"].decode("ascii")
    assert annotation["area"] == int(cocomask.area(reference))
    assert annotation["bbox"] == cocomask.toBbox(reference).tolist()


@pytest.mark.parametrize(
    ("rle", "words"),
    [
        ({"size": [3, 5], "counts": "11110O30M"}, "add up to"),
        ({"size": [3, 5], "counts": "1111 O30M1"}, "outside '0'"),
        ({"size": [3, 5], "counts": "11110O30MX"}, "cut off"),
        ({"size": [3, 5], "counts": "ooooooooooooooo1"}, "too long"),
        ({"size": [3, 5], "counts": [1, 1, -1, 14]}, "integers >= 0"),
        ({"size": [3, 5], "counts": [14]}, "add up to"),
        ({"size": [3, 5], "counts": [16]}, "longer than"),
        ({"size": [3, 5], "counts": 15}, "compressed RLE string"),
        ({"size": [5, 3], "counts": HAND_STRING}, "differs"),
        ({"size": [3], "counts": HAND_STRING}, "[height, width]"),
        ([[0.0, 0.0, 4.0, 0.0, 4.0, 2.0]], "polygon"),
        ({"counts": HAND_STRING}, "RLE mask"),
    ],
)
def test_bad_rle_is_one_clear_error(rle, words):
    with pytest.raises(ExchangeFormatError) as caught:
        decode_rle(rle, shape=(3, 5))
    assert words in str(caught.value)


# --------------------------------------------------------------------------
# COCO
# --------------------------------------------------------------------------


def test_coco_document_has_one_annotation_per_label_present():
    mask = np.full((3, 5), IGNORE, np.uint8)
    mask[HAND_MASK] = FREE
    mask[0, 0] = NOT_FREE
    empty = np.full((3, 5), IGNORE, np.uint8)
    frames = [ExportFrame(42, mask, capture_time_ns=7, status=FrameStatus.EDITED), ExportFrame(3, empty)]
    document = coco_document(frames, session_stem="walk", created_time_ns=1_714_564_800_000_000_000)
    assert document["info"]["session"] == "walk" and document["info"]["date_created"] == "2024-05-01T12:00:00.000000Z"
    assert document["categories"] == [{"id": 1, "name": "free"}, {"id": 2, "name": "not_free"}]
    assert document["images"][0] == {"id": 1, "file_name": "000042.png", "width": 5, "height": 3, "frame_index": 42,
                                     "capture_time_ns": 7, "status": "edited"}
    free, not_free = document["annotations"]
    assert (free["image_id"], free["category_id"], free["iscrowd"]) == (1, 1, 1)
    assert free["segmentation"] == {"size": [3, 5], "counts": HAND_STRING} and free["area"] == 7
    assert free["bbox"] == [0.0, 0.0, 5.0, 3.0]
    assert (not_free["category_id"], not_free["area"], not_free["bbox"]) == (2, 1, [0.0, 0.0, 1.0, 1.0])
    assert not [a for a in document["annotations"] if a["image_id"] == 2]  # nothing labelled, nothing annotated
    json.dumps(document, allow_nan=False)


def _coco_round_trip(masks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    document = coco_document([ExportFrame(i, m) for i, m in masks.items()], session_stem="s")
    return {f.index: f.mask() for f in read_coco(json.dumps(document).encode())}


def _cvat_round_trip(masks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    contents = read_cvat(cvat_archive([ExportFrame(i, m) for i, m in masks.items()]))
    assert contents.unannotated == ()
    return {f.index: f.mask() for f in contents.frames}


@settings(max_examples=60, deadline=None)
@given(label_masks, st.integers(0, 999_999))
def test_random_masks_round_trip_exactly_through_both_formats(mask, index):
    for round_trip in (_coco_round_trip, _cvat_round_trip):
        back = round_trip({index: mask})
        assert list(back) == [index]
        assert back[index].dtype == np.uint8 and np.array_equal(back[index], mask)


def _coco(images, annotations, categories=None) -> bytes:
    categories = categories or [{"id": 1, "name": "free"}, {"id": 2, "name": "not_free"}]
    return json.dumps({"images": images, "annotations": annotations, "categories": categories}).encode()


def _image(image_id=1, **fields):
    return {"id": image_id, "file_name": "000002.png", "width": 5, "height": 3, **fields}


def _annotation(category_id, mask, image_id=1):
    return {"id": 1, "image_id": image_id, "category_id": category_id, "segmentation": encode_rle(mask), "iscrowd": 1}


def test_coco_from_elsewhere_names_capitalised_ignore_and_plain_counts():
    free = np.zeros((3, 5), bool)
    free[:, :2] = True
    ignore = np.zeros((3, 5), bool)
    ignore[0, 4] = True
    categories = [{"id": 7, "name": "Free"}, {"id": 9, "name": "NOT-FREE"}, {"id": 3, "name": "ignore"},
                  {"id": 4, "name": "sky"}]  # a category no annotation uses is harmless
    plain = {"id": 3, "image_id": "a", "category_id": 9,
             "segmentation": {"size": [3, 5], "counts": rle_counts(~free & ~ignore).tolist()}}
    data = _coco([_image("a", file_name="images/000002.jpg"), _image("b", file_name="x.png", frame_index=4)],
                 [_annotation(7, free, "a"), plain, _annotation(3, ignore, "a")], categories)
    frames = {f.index: f.mask() for f in read_coco(data)}
    expected = np.where(free, FREE, NOT_FREE).astype(np.uint8)
    expected[ignore] = IGNORE
    assert np.array_equal(frames[2], expected)
    assert np.array_equal(frames[4], np.full((3, 5), IGNORE))  # an image without annotations is all ignore


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"{not json", "not valid JSON"),
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "expected a COCO JSON object"),
        (json.dumps({"images": [], "annotations": []}).encode(), "'categories'"),
        (_coco([_image(file_name="frame.png")], []), "cannot tell its frame"),
        (_coco([_image(frame_index=3)], []), "frame_index says 3"),
        (_coco([_image(1), _image(2)], []), "both frame 2"),
        (_coco([_image(1), _image(1, file_name="000003.png")], []), "listed twice"),
        (_coco([_image(width=0)], []), "'width' and 'height'"),
        (_coco([_image()], [_annotation(1, HAND_MASK, image_id=9)]), "image_id 9"),
        (_coco([_image()], [_annotation(5, HAND_MASK)]), "category_id 5"),
        (_coco([_image()], [_annotation(4, HAND_MASK)], [{"id": 4, "name": "car"}]), "'car' is not a free-path label"),
        (_coco([_image()], [{"image_id": 1, "category_id": 1}]), "missing 'segmentation'"),
        (_coco([_image()], [], [{"id": 1}]), '"name": string'),
    ],
)
def test_bad_coco_structure_is_one_clear_error(data, words):
    with pytest.raises(ExchangeFormatError) as caught:
        read_coco(data, source="in.json")
    assert words in str(caught.value) and str(caught.value).startswith("in.json")


def test_overlapping_labels_and_bad_rle_fail_when_the_frame_is_loaded():
    overlap = _coco([_image()], [_annotation(1, HAND_MASK), _annotation(2, HAND_MASK)])
    (frame,) = read_coco(overlap, source="in.json")
    with pytest.raises(ExchangeFormatError, match="free and not_free annotations overlap on 7 pixels"):
        frame.mask()
    wrong_size = _coco([_image(width=6)], [_annotation(1, HAND_MASK)])
    with pytest.raises(ExchangeFormatError, match=r"RLE size \[3, 5\] differs"):
        read_coco(wrong_size)[0].mask()
    # Two annotations of one label add up (COCO's instances), without overlap errors.
    left, right = HAND_MASK.copy(), HAND_MASK.copy()
    left[:, 2:], right[:, :2] = False, False
    (frame,) = read_coco(_coco([_image()], [_annotation(1, left), _annotation(1, right), _annotation(1, left)]))
    assert np.array_equal(frame.mask() == FREE, HAND_MASK)


# --------------------------------------------------------------------------
# CVAT
# --------------------------------------------------------------------------


def _zip(members: dict[str, bytes | str]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def _png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _read_png(data: bytes) -> tuple[str, np.ndarray]:
    with Image.open(io.BytesIO(data)) as image:
        return image.mode, np.array(image)


def test_cvat_archive_has_the_segmentation_mask_layout():
    mask = np.full((3, 5), IGNORE, np.uint8)
    mask[HAND_MASK] = NOT_FREE
    mask[2, 0] = FREE
    only_not_free = np.where(HAND_MASK, NOT_FREE, IGNORE).astype(np.uint8)
    archive = zipfile.ZipFile(io.BytesIO(cvat_archive([ExportFrame(42, mask), ExportFrame(7, only_not_free)])))
    assert sorted(archive.namelist()) == [
        "ImageSets/Segmentation/default.txt", "SegmentationClass/000007.png", "SegmentationClass/000042.png",
        "SegmentationObject/000007.png", "SegmentationObject/000042.png", "labelmap.txt",
    ]
    assert archive.read("labelmap.txt").decode() == (
        "# label:color_rgb:parts:actions\nbackground:0,0,0::\nfree:0,200,0::\nnot_free:139,0,0::\n"
    )
    assert archive.read("ImageSets/Segmentation/default.txt").decode() == "000042\n000007\n"
    mode, rgb = _read_png(archive.read("SegmentationClass/000042.png"))
    assert mode == "RGB" and rgb.shape == (3, 5, 3)
    assert tuple(rgb[2, 0]) == (0, 200, 0) and tuple(rgb[0, 1]) == (139, 0, 0) and tuple(rgb[0, 0]) == (0, 0, 0)
    _, objects = _read_png(archive.read("SegmentationObject/000042.png"))
    # One instance per label present, free first, in Pascal VOC's instance colours; ignore is no instance.
    assert tuple(objects[2, 0]) == (128, 0, 0) and tuple(objects[0, 1]) == (0, 128, 0) and tuple(objects[0, 0]) == (0, 0, 0)
    _, objects = _read_png(archive.read("SegmentationObject/000007.png"))
    assert tuple(objects[0, 1]) == (128, 0, 0)


def test_voc_instance_colours_are_pascal_voc_s():
    assert [voc_instance_color(i) for i in range(5)] == [(0, 0, 0), (128, 0, 0), (0, 128, 0), (128, 128, 0), (0, 0, 128)]


def test_a_zip_as_cvat_exports_it_with_the_task_s_own_colours():
    """CVAT writes the task's label colours, labels sorted, background first; the names decide."""
    labelmap = "# label:color_rgb:parts:actions\nbackground:0,0,0::\ncar:10,20,30::\nFree:51,221,255::\nnot_free:250,50,83::\n"
    rgb = np.zeros((3, 5, 3), np.uint8)
    rgb[HAND_MASK] = (51, 221, 255)
    rgb[0, 0] = (250, 50, 83)
    data = _zip({
        "task/labelmap.txt": labelmap,
        "task/ImageSets/Segmentation/default.txt": "000002\n000004\n",
        "task/SegmentationClass/000002.png": _png(rgb),
        "task/SegmentationObject/000002.png": _png(np.zeros((3, 5, 3), np.uint8)),
    })
    contents = read_cvat(data, source="t.zip")
    assert contents.unannotated == ("000004",)  # listed but no mask: not annotated in CVAT, left out
    (frame,) = contents.frames
    expected = np.where(HAND_MASK, FREE, IGNORE).astype(np.uint8)
    expected[0, 0] = NOT_FREE
    assert frame.index == 2 and frame.shape == (3, 5) and np.array_equal(frame.mask(), expected)


def test_grey_and_palette_class_masks_are_read_too():
    labelmap = "background:0,0,0::\nnot_free:139,0,0::\nfree:0,200,0::\n"
    grey = np.where(HAND_MASK, 2, 1).astype(np.uint8)  # label numbers in labelmap order
    palette = Image.fromarray(np.where(HAND_MASK, 1, 0).astype(np.uint8), "P")
    palette.putpalette([0, 0, 0, 0, 200, 0] + [0] * 762)
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG")
    data = _zip({"labelmap.txt": labelmap, "ImageSets/Segmentation/default.txt": "000001\n000002\n",
                 "SegmentationClass/000001.png": _png(grey), "SegmentationClass/000002.png": buffer.getvalue()})
    first, second = read_cvat(data).frames
    assert np.array_equal(first.mask(), np.where(HAND_MASK, FREE, NOT_FREE))
    assert np.array_equal(second.mask(), np.where(HAND_MASK, FREE, IGNORE))


def _cvat_zip(rgb: np.ndarray, labelmap="background:0,0,0::\nfree:0,200,0::\nnot_free:139,0,0::\n", name="000002"):
    return _zip({"labelmap.txt": labelmap, "ImageSets/Segmentation/default.txt": f"{name}\n",
                 f"SegmentationClass/{name}.png": _png(rgb)})


def test_unknown_colours_name_the_file_and_the_colour():
    rgb = np.zeros((3, 5, 3), np.uint8)
    rgb[1, 3] = (1, 2, 3)
    with pytest.raises(ExchangeFormatError) as caught:
        read_cvat(_cvat_zip(rgb), source="t.zip").frames[0].mask()
    assert "t.zip: SegmentationClass/000002.png" in str(caught.value) and "(1, 2, 3)" in str(caught.value)
    assert "row 1, column 3" in str(caught.value)
    rgb[1, 3] = (10, 20, 30)
    labelmap = "background:0,0,0::\ncar:10,20,30::\nfree:0,200,0::\n"
    with pytest.raises(ExchangeFormatError, match="label 'car'"):
        read_cvat(_cvat_zip(rgb, labelmap)).frames[0].mask()


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"PK\x03\x04 not really a zip", "not a zip file"),
        (_zip({"labelmap.txt": "free:0,200,0::\n"}), "no ImageSets/Segmentation/default.txt"),
        (_zip({"ImageSets/Segmentation/default.txt": "000001\n"}), "no labelmap.txt"),
        (_cvat_zip(np.zeros((3, 5, 3), np.uint8), "free:0,200,0\n"), "line 1: expected 'label:r,g,b:parts:actions'"),
        (_cvat_zip(np.zeros((3, 5, 3), np.uint8), "free:0,300,0::\n"), "three integers 0 ... 255"),
        (_cvat_zip(np.zeros((3, 5, 3), np.uint8), "free:0,1,0::\nnot_free:0,1,0::\n"), "have one colour"),
        (_cvat_zip(np.zeros((3, 5, 3), np.uint8), "road:0,1,0::\n"), "no label free or not_free"),
        (_cvat_zip(np.zeros((3, 5, 3), np.uint8), name="frame_2"), "expected the frame index"),
        (_zip({"labelmap.txt": "free:0,200,0::\n", "ImageSets/Segmentation/default.txt": "000001\n",
               "SegmentationClass/000001.png": b"garbage"}), "not a readable PNG"),
        (_zip({"labelmap.txt": "free:0,200,0::\n", "ImageSets/Segmentation/default.txt": "1\n000001\n",
               "SegmentationClass/000001.png": b"garbage"}), "both frame 1"),
    ],
)
def test_bad_cvat_zips_are_one_clear_error(data, words):
    with pytest.raises(ExchangeFormatError) as caught:
        read_cvat(data, source="t.zip")
    assert words in str(caught.value)


# --------------------------------------------------------------------------
# The commands
# --------------------------------------------------------------------------


@pytest.mark.parametrize(("kind", "suffix"), [("coco", "json"), ("cvat", "zip")])
def test_store_to_file_to_a_fresh_store_gives_the_same_masks(world, kind, suffix):
    tmp_path, session, store, masks = world
    out = tmp_path / f"out.{suffix}"
    result = cli("export", kind, session, "-o", out, "--annotations", tmp_path / "ann")
    assert result.exit_code == 0, result.output
    assert f"{out}: 3 frames" in result.output
    result = cli("import", kind, out, "--session", session, "--annotations", tmp_path / "fresh")
    assert result.exit_code == 0, result.output
    assert "3 masks imported" in result.output and "as edited" in result.output
    fresh = AnnotationStore.for_session(tmp_path / "fresh", session)
    records = fresh.frames()
    assert [r.index for r in records] == sorted(masks)
    times = {f.index: f.left_time_ns for f in SessionReader(session).frames(decode=False)}
    for record in records:
        assert np.array_equal(fresh.read_mask(record.index), masks[record.index])
        assert record.status is FrameStatus.EDITED
        assert record.capture_time_ns == times[record.index]  # from the session, not the file
        assert record.source_name == f"src{record.index}"
        assert record.params["imported_from"] == {"format": kind, "file": out.name}


def test_export_status_filter_and_import_status(world):
    tmp_path, session, _, masks = world
    out = tmp_path / "some.json"
    result = cli("export", "coco", session, "-o", out, "--annotations", tmp_path / "ann", "--status", "edited, reviewed")
    assert result.exit_code == 0, result.output
    document = json.loads(out.read_text())
    assert [(i["frame_index"], i["status"]) for i in document["images"]] == [(2, "edited"), (5, "reviewed")]
    result = cli("import", "coco", out, "--session", session, "--annotations", tmp_path / "fresh", "--status", "REVIEWED")
    assert result.exit_code == 0, result.output
    fresh = AnnotationStore.for_session(tmp_path / "fresh", session)
    assert [(r.index, r.status) for r in fresh.frames()] == [(2, FrameStatus.REVIEWED), (5, FrameStatus.REVIEWED)]


def test_images_are_the_rectified_left_images_under_the_annotation_names(world):
    tmp_path, session, _, masks = world
    images = tmp_path / "images"
    result = cli("export", "cvat", session, "-o", tmp_path / "o.zip", "--annotations", tmp_path / "ann", "--images", images)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in images.iterdir()) == ["000000.png", "000002.png", "000005.png"]
    names = zipfile.ZipFile(tmp_path / "o.zip").read("ImageSets/Segmentation/default.txt").decode().split()
    assert sorted(f"{n}.png" for n in names) == sorted(p.name for p in images.iterdir())
    reader = SessionReader(session)
    maps = rectification_maps(reader.calibration)
    for frame in reader.frames():
        if frame.index in masks:
            written = cv2.imread(str(images / f"{frame.index:06d}.png"), cv2.IMREAD_UNCHANGED)
            rectified = rectify(maps, frame.left, frame.right)[0]
            assert np.array_equal(written, rectified)
            assert not np.array_equal(written, frame.left)  # the rectification did move the image
    again = cli("export", "cvat", session, "-o", tmp_path / "p.zip", "--annotations", tmp_path / "ann", "--images", images)
    assert again.exit_code == 4 and "000000.png" in again.output and "--overwrite" in again.output
    assert not (tmp_path / "p.zip").exists()


def test_images_of_a_session_without_calibration_are_its_stored_left_images(tmp_path):
    session = tmp_path / "raw.mcap"
    lefts = write_session(session, calibration=False)
    AnnotationStore.for_session(tmp_path / "ann", session).write(1, _labels(1), status="edited", capture_time_ns=0)
    result = cli("export", "coco", session, "-o", tmp_path / "o.json", "--annotations", tmp_path / "ann",
                 "--images", tmp_path / "img")
    assert result.exit_code == 0, result.output
    assert "no calibration" in result.output
    assert np.array_equal(cv2.imread(str(tmp_path / "img" / "000001.png"), cv2.IMREAD_UNCHANGED), lefts[1])


def _import_coco(tmp_path, session, document, *extra):
    path = tmp_path / "in.json"
    path.write_text(json.dumps(document))
    return cli("import", "coco", path, "--session", session, "--annotations", tmp_path / "ann", *extra)


def test_a_different_mask_does_not_replace_a_person_s_work_without_force(world):
    tmp_path, session, store, masks = world
    changed = {i: m.copy() for i, m in masks.items()}
    for index in changed:
        changed[index][0, 0] = FREE if changed[index][0, 0] != FREE else NOT_FREE
    document = coco_document([ExportFrame(i, m) for i, m in changed.items()], session_stem="walk")
    before = files_of(store.folder)
    result = _import_coco(tmp_path, session, document)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "2 (edited)" in result.output and "5 (reviewed)" in result.output and "--force" in result.output
    assert "0 (proposed)" not in result.output  # a proposal may be replaced
    assert files_of(store.folder) == before  # nothing written, not even the proposed frame
    result = _import_coco(tmp_path, session, document, "--force")
    assert result.exit_code == 0, result.output
    for index, mask in changed.items():
        assert np.array_equal(store.read_mask(index), mask)
        assert store.get(index).status is FrameStatus.EDITED


def test_identical_masks_leave_a_person_s_work_as_it_is(world):
    tmp_path, session, store, masks = world
    document = coco_document([ExportFrame(i, m) for i, m in masks.items()], session_stem="walk")
    reviewed_before = store.get(5)
    result = _import_coco(tmp_path, session, document, "--status", "imported")
    assert result.exit_code == 0, result.output
    assert "1 masks imported" in result.output and "2 unchanged" in result.output
    assert store.get(5) == reviewed_before and store.get(2).status is FrameStatus.EDITED
    assert store.get(0).status is FrameStatus.IMPORTED  # the proposal became the person's import
    assert [h.status for h in store.get(0).history] == [FrameStatus.PROPOSED, FrameStatus.IMPORTED]


@pytest.mark.parametrize(("kind", "suffix"), [("coco", "json"), ("cvat", "zip")])
def test_a_round_trip_leaves_untouched_proposals_proposed(world, kind, suffix):
    """Found: an export/import round trip turned proposals nobody touched into edited ground truth."""
    tmp_path, session, store, masks = world
    out = tmp_path / f"round.{suffix}"
    assert cli("export", kind, session, "-o", out, "--annotations", tmp_path / "ann").exit_code == 0
    before = store.get(0)
    result = cli("import", kind, out, "--session", session, "--annotations", tmp_path / "ann")
    assert result.exit_code == 0, result.output
    assert "0 masks imported" in result.output and "3 unchanged" in result.output
    assert store.get(0) == before and before.status is FrameStatus.PROPOSED
    # Asked for explicitly, the status is given even to an unchanged proposal.
    result = cli("import", kind, out, "--session", session, "--annotations", tmp_path / "ann", "--status", "edited")
    assert result.exit_code == 0, result.output
    assert store.get(0).status is FrameStatus.EDITED
    np.testing.assert_array_equal(store.read_mask(0), masks[0])


def test_import_frames_refuses_conflicts_through_the_api_too(world):
    _, _, store, masks = world
    (frame,) = read_coco(json.dumps(coco_document([ExportFrame(2, np.full(SHAPE, FREE, np.uint8))], session_stem="s")).encode())
    with pytest.raises(ImportConflictError, match="frames of .* hold a person's or imported mask"):
        import_frames(store, [frame], times_ns={2: 0})
    assert np.array_equal(store.read_mask(2), masks[2])


def _bad_inputs(tmp_path: Path) -> list[tuple[str, str, bytes, str]]:
    """(command, file name, content, words of the message) of inputs every import must refuse."""
    good = coco_document([ExportFrame(2, _labels(2))], session_stem="walk")
    wrong_size = coco_document([ExportFrame(2, _labels(2, shape=(20, 12)))], session_stem="walk")
    outside = coco_document([ExportFrame(3, _labels(3)), ExportFrame(7, _labels(7))], session_stem="walk")
    bad_rle = json.loads(json.dumps(good))
    bad_rle["annotations"][0]["segmentation"]["counts"] = "~~~"
    cvat_good = cvat_archive([ExportFrame(2, _labels(2))])
    no_labelmap = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(cvat_good)) as source, zipfile.ZipFile(no_labelmap, "w") as target:
        for name in source.namelist():
            if name != "labelmap.txt":
                target.writestr(name, source.read(name))
    return [
        ("coco", "garbage.json", b"\x00garbage{", "not"),
        ("coco", "wrong_size.json", json.dumps(wrong_size).encode(), "12x20, the session's images are 20x12"),
        ("coco", "outside.json", json.dumps(outside).encode(), "name frames 3, 7, which"),
        ("coco", "bad_rle.json", json.dumps(bad_rle).encode(), "outside '0'"),
        ("coco", "empty.json", json.dumps({"images": [], "annotations": [], "categories": []}).encode(), "no annotated images"),
        ("cvat", "not_a.zip", b"this is not a zip", "not a zip file"),
        ("cvat", "no_labelmap.zip", no_labelmap.getvalue(), "no labelmap.txt"),
        ("cvat", "wrong_size.zip", cvat_archive([ExportFrame(2, _labels(2, shape=(20, 12)))]), "12x20"),
        ("cvat", "outside.zip", cvat_archive([ExportFrame(9, _labels(9))]), "names frame 9, which"),
    ]


def test_every_bad_input_is_one_clear_message_and_writes_nothing(tmp_path):
    session = tmp_path / "walk.mcap"
    write_session(session)
    for kind, name, content, words in _bad_inputs(tmp_path):
        path = tmp_path / name
        path.write_bytes(content)
        result = cli("import", kind, path, "--session", session, "--annotations", tmp_path / "ann")
        assert result.exit_code not in (0, None) and isinstance(result.exit_code, int), (name, result.output)
        assert "error:" in result.output and words in result.output, (name, result.output)
        assert "Traceback" not in result.output and isinstance(result.exception, SystemExit), name
        assert not (tmp_path / "ann").exists(), name
    missing = cli("import", "cvat", tmp_path / "none.zip", "--session", session, "--annotations", tmp_path / "ann")
    assert missing.exit_code == 4 and "none.zip" in missing.output
    not_session = cli("import", "coco", tmp_path / "garbage.json", "--session", tmp_path / "garbage.json")
    assert not_session.exit_code != 0 and "Traceback" not in not_session.output


def test_export_refuses_an_existing_output_bad_statuses_and_an_empty_store(world):
    tmp_path, session, _, _ = world
    out = tmp_path / "o.json"
    out.write_text("keep me")
    result = cli("export", "coco", session, "-o", out, "--annotations", tmp_path / "ann")
    assert result.exit_code == 4 and "--overwrite" in result.output and out.read_text() == "keep me"
    result = cli("export", "coco", session, "-o", out, "--annotations", tmp_path / "ann", "--overwrite")
    assert result.exit_code == 0 and json.loads(out.read_text())["images"]
    result = cli("export", "coco", session, "-o", tmp_path / "x.json", "--annotations", tmp_path / "ann", "--status", "done")
    assert result.exit_code == 2 and "proposed, edited, reviewed, imported" in result.output
    result = cli("export", "cvat", session, "-o", tmp_path / "x.json", "--annotations", tmp_path / "ann")
    assert result.exit_code == 2 and ".zip" in result.output
    result = cli("export", "cvat", session, "-o", tmp_path / "x.zip", "--annotations", tmp_path / "empty")
    assert result.exit_code == 1 and "no annotated frames" in result.output
    result = cli("export", "coco", session, "-o", tmp_path / "x.json", "--annotations", tmp_path / "ann", "--status", "imported")
    assert result.exit_code == 1 and "with status imported" in result.output
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "x.zip").exists()


def test_errors_are_workbench_errors_with_exit_codes():
    from workbench import exchange

    for name in exchange.__all__:
        kind = getattr(exchange, name)
        if isinstance(kind, type) and issubclass(kind, Exception):
            assert issubclass(kind, WorkbenchError) and kind.exit_code in (1, 2, 3, 4)

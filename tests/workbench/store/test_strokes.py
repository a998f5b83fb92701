"""``workbench.store.strokes``: parsing strokes JSON, the (x, y) -> (row, col) swap, fitting the session, messages."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from freepath.metrics import FREE, NOT_FREE
from freepath.proposal import Stroke
from workbench.store.strokes import DEFAULT_RADIUS_PX, StrokeRecord, StrokesError, check_strokes_fit, parse_strokes, read_strokes, write_strokes_json

SHAPE = (96, 160)  # rows, cols: lopsided, so that a swapped x and y shows
FRAMES = {0: 10, 1: 20, 2: 30, 3: 40}


def stroke(**fields) -> dict:
    return {"frame": 1, "label": "free", "points_xy": [[10, 20]], "radius_px": 4, **fields}


# -- parsing -------------------------------------------------------------------------------------


def test_parse_and_to_json_round_trip():
    document = [
        {"frame": 3, "label": "free", "points_xy": [[12.5, 40.0]], "radius_px": 6.0},
        {"frame": 0, "label": "not_free", "points_xy": [[0.0, 0.0], [159.0, 95.0], [80.0, 3.25]], "radius_px": 2.5},
    ]
    records = parse_strokes(document)
    assert records == [
        StrokeRecord(frame=3, label="free", points_xy=((12.5, 40.0),), radius_px=6.0),
        StrokeRecord(frame=0, label="not_free", points_xy=((0.0, 0.0), (159.0, 95.0), (80.0, 3.25)), radius_px=2.5),
    ]
    assert [r.to_json() for r in records] == document
    assert parse_strokes(json.loads(json.dumps([r.to_json() for r in records]))) == records


def test_integers_become_floats_and_the_radius_defaults():
    (record,) = parse_strokes([{"frame": 2, "label": "not_free", "points_xy": [[7, 9]]}])
    assert record.radius_px == DEFAULT_RADIUS_PX == 6.0
    assert record.points_xy == ((7.0, 9.0),) and all(isinstance(v, float) for v in record.points_xy[0])
    assert record.to_json() == {"frame": 2, "label": "not_free", "points_xy": [[7.0, 9.0]], "radius_px": 6.0}
    assert isinstance(parse_strokes([stroke(radius_px=3)])[0].radius_px, float)


def test_to_stroke_swaps_x_y_to_row_col():
    record = StrokeRecord(frame=0, label="free", points_xy=((150.0, 5.0), (20.0, 90.0)), radius_px=3.0)
    converted = record.to_stroke()
    assert isinstance(converted, Stroke)
    assert converted.label == FREE and converted.radius_px == 3.0
    np.testing.assert_array_equal(converted.points_rc, [[5.0, 150.0], [90.0, 20.0]])
    assert StrokeRecord(frame=0, label="not_free", points_xy=((1.0, 2.0),)).to_stroke().label == NOT_FREE


def test_from_stroke_is_the_inverse_of_to_stroke():
    original = Stroke(label=NOT_FREE, points_rc=np.array([[5.0, 150.0], [90.0, 20.0]]), radius_px=2.0)
    record = StrokeRecord.from_stroke(7, original)
    assert record == StrokeRecord(frame=7, label="not_free", points_xy=((150.0, 5.0), (20.0, 90.0)), radius_px=2.0)
    back = record.to_stroke()
    assert back.label == original.label and back.radius_px == original.radius_px
    np.testing.assert_array_equal(back.points_rc, original.points_rc)


def test_a_click_on_the_rasterised_image_lands_on_row_y_col_x():
    from freepath.proposal import rasterise_strokes

    (record,) = parse_strokes([{"frame": 0, "label": "free", "points_xy": [[150, 5]], "radius_px": 1}])
    labels = rasterise_strokes([record.to_stroke()], SHAPE)
    assert labels.shape == SHAPE and labels[5, 150] == FREE
    assert set(map(tuple, np.argwhere(labels == FREE))) <= {(r, c) for r in range(3, 8) for c in range(148, 153)}


# -- malformed strokes ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("document", "words"),
    [
        ({"frame": 0}, ["expected a JSON list of strokes", "dict"]),
        ("free", ["expected a JSON list of strokes", "str"]),
        ([["frame", 0]], ["stroke 0", "expected an object"]),
        ([stroke(), stroke(label="maybe")], ["stroke 1", "label", "'maybe'", "free", "not_free"]),
        ([stroke(label=None)], ["stroke 0", "label"]),
        ([stroke(colour="red")], ["stroke 0", "unknown field", "colour", "points_xy"]),
        ([stroke(frame=-1)], ["stroke 0", "frame", ">= 0", "-1"]),
        ([stroke(frame=1.0)], ["frame", "1.0"]),
        ([stroke(frame=True)], ["frame", "True"]),
        ([stroke(frame="1")], ["frame", "'1'"]),
        ([{"label": "free", "points_xy": [[1, 1]]}], ["frame", "None"]),
        ([stroke(radius_px=0)], ["radius_px", "(0, 500]", "0"]),
        ([stroke(radius_px=-2.5)], ["radius_px", "-2.5"]),
        ([stroke(radius_px=501)], ["radius_px", "501"]),
        ([stroke(radius_px=float("nan"))], ["radius_px", "nan"]),
        ([stroke(radius_px="6")], ["radius_px", "'6'"]),
        ([stroke(radius_px=False)], ["radius_px", "False"]),
        ([stroke(points_xy=[])], ["points_xy", "non-empty list", "x = column, y = row"]),
        ([stroke(points_xy=None)], ["points_xy", "None"]),
        ([stroke(points_xy=[10, 20])], ["points_xy", "the point 10"]),
        ([stroke(points_xy=[[1, 2, 3]])], ["points_xy", "[1, 2, 3]"]),
        ([stroke(points_xy=[[1, "2"]])], ["points_xy", "'2'"]),
        ([stroke(points_xy=[[1, float("inf")]])], ["points_xy", "inf"]),
        ([stroke(points_xy=[[True, 2]])], ["points_xy", "True"]),
    ],
)
def test_malformed_strokes_name_their_position_and_field(document, words):
    with pytest.raises(StrokesError) as caught:
        parse_strokes(document, where="s.json")
    message = str(caught.value)
    assert message.startswith("s.json: ")
    for word in words:
        assert word in message, message
    assert StrokesError.exit_code == 2


@pytest.mark.parametrize("field", ["points_xy", "radius_px"])
def test_integers_beyond_float_range_are_refused_with_a_message(field):
    huge = 10**400  # valid JSON: a 401-digit integer literal
    document = [stroke(points_xy=[[huge, 1]])] if field == "points_xy" else [stroke(radius_px=huge)]
    with pytest.raises(StrokesError, match=field):
        parse_strokes(document)


# -- files ---------------------------------------------------------------------------------------


def test_read_strokes_reads_what_write_strokes_json_wrote(tmp_path):
    records = [StrokeRecord(frame=1, label="free", points_xy=((3.0, 4.0), (5.5, 6.0)), radius_px=2.0),
               StrokeRecord(frame=0, label="not_free", points_xy=((0.0, 95.0),))]
    path = tmp_path / "s.json"
    path.write_bytes(write_strokes_json(records))
    assert read_strokes(path) == records
    assert json.loads(path.read_text()) == [r.to_json() for r in records]


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(StrokesError, match=r"--strokes: no such file: .*absent\.json"):
        read_strokes(tmp_path / "absent.json")


def test_invalid_json_says_where_and_what_is_expected(tmp_path):
    path = tmp_path / "s.json"
    path.write_text('[\n {"frame": 0,\n')
    with pytest.raises(StrokesError) as caught:
        read_strokes(path)
    message = str(caught.value)
    assert str(path) in message and "not valid JSON" in message and "line 3" in message
    assert '"points_xy"' in message  # the expected form


def test_a_file_that_is_not_text_is_refused(tmp_path):
    path = tmp_path / "s.json"
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(StrokesError, match="cannot read"):
        read_strokes(path)


def test_a_folder_is_refused(tmp_path):
    with pytest.raises(StrokesError, match="cannot read"):
        read_strokes(tmp_path)


def test_the_file_name_prefixes_parse_errors(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps([stroke(), stroke(label="grass")]))
    with pytest.raises(StrokesError, match=rf"^{path}: stroke 1: label"):
        read_strokes(path)


@pytest.mark.parametrize("text", ["[" + "1" * 5000 + "]", "[" * 100_000 + "]" * 100_000], ids=["5000-digits", "deep"])
def test_json_python_cannot_decode_is_refused_with_a_message(tmp_path, text):
    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(StrokesError, match="s.json"):
        read_strokes(path)


# -- fitting the session -------------------------------------------------------------------------


def test_strokes_within_the_image_fit():
    rows, cols = SHAPE
    corners = [[-0.5, -0.5], [cols - 0.5, rows - 0.5], [cols - 1, 0], [0, rows - 1]]
    check_strokes_fit(parse_strokes([stroke(frame=0, points_xy=corners), stroke(frame=3)]), frames=FRAMES, shape=SHAPE)
    check_strokes_fit([], frames={}, shape=SHAPE)


def test_a_stroke_on_a_frame_the_session_lacks_is_refused():
    with pytest.raises(StrokesError) as caught:
        check_strokes_fit(parse_strokes([stroke(frame=0), stroke(frame=9)]), frames=FRAMES, shape=SHAPE)
    assert str(caught.value) == "stroke on frame 9: the session has no such frame (frames 0 to 3)"


def test_a_session_without_frames_says_so():
    with pytest.raises(StrokesError, match=r"frames none"):
        check_strokes_fit(parse_strokes([stroke(frame=0)]), frames={}, shape=SHAPE)


@pytest.mark.parametrize("point", [[160, 10], [159.6, 10], [-0.6, 10], [10, 96], [10, -1], [96, 160]])
def test_points_outside_the_image_are_refused_with_its_size(point):
    with pytest.raises(StrokesError) as caught:
        check_strokes_fit(parse_strokes([stroke(frame=2, points_xy=[[5, 5], point])]), frames=FRAMES, shape=SHAPE)
    message = str(caught.value)
    x, y = point
    assert message.startswith(f"stroke on frame 2: the point [{x:g}, {y:g}] lies outside the 160x96 image")
    assert "x = column in 0..159, y = row in 0..95" in message


# -- property ------------------------------------------------------------------------------------

coordinates = st.one_of(
    st.integers(min_value=-(10**6), max_value=10**6),
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False),
)
valid_strokes = st.fixed_dictionaries(
    {
        "frame": st.integers(min_value=0, max_value=10**6),
        "label": st.sampled_from(["free", "not_free"]),
        "points_xy": st.lists(st.lists(coordinates, min_size=2, max_size=2), min_size=1, max_size=6),
    },
    optional={"radius_px": st.one_of(st.integers(min_value=1, max_value=500),
                                     st.floats(min_value=1e-3, max_value=500.0, allow_nan=False))},
)


@settings(max_examples=150, deadline=None)
@given(st.lists(valid_strokes, max_size=5))
def test_valid_strokes_parse_and_serialise_identically(document):
    records = parse_strokes(document)
    assert len(records) == len(document)
    expected = [{**d, "radius_px": d.get("radius_px", DEFAULT_RADIUS_PX)} for d in document]
    assert [r.to_json() for r in records] == expected
    # through JSON text, as the manifest stores them: the same records again
    assert parse_strokes(json.loads(json.dumps([r.to_json() for r in records]))) == records
    for record, d in zip(records, document):
        np.testing.assert_array_equal(record.to_stroke().points_rc, np.array(d["points_xy"], float)[:, ::-1])

"""The calibration file: OpenCV YAML round trips, clear errors, and KITTI's projections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from freepath.errors import InvalidInputError
from freepath.stereo import StereoCalibration
from tests.conftest import data_path
from workbench.store.calibration_file import CalibrationFile, CalibrationFileError, CalibrationFileExistsError, calibration_from_projections, calibration_from_yaml, calibration_to_yaml, read_calibration, write_calibration

KEYS = ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")


def chessboard_like(distortion_length: int = 5) -> StereoCalibration:
    """A 640x480 rig with distortion and a small rotation, as stereoCalibrate gives for OpenCV's sample."""
    k1 = np.array([[536.1, 0.0, 342.4], [0.0, 536.1, 235.6], [0.0, 0.0, 1.0]])
    k2 = np.array([[531.0, 0.0, 330.2], [0.0, 531.0, 240.9], [0.0, 0.0, 1.0]])
    d1 = np.array(
        [-0.2664, -0.0386, 0.00178, -0.00028, 0.2384, 0.01, -0.002, 0.003, 1e-4, 2e-4, 3e-4, 4e-4, 1e-3, 2e-3]
    )
    d2 = d1[::-1] * 0.5
    rotation, _ = cv2.Rodrigues(np.array([0.01, -0.012, 0.004]))
    return StereoCalibration(
        K1=k1, D1=d1[:distortion_length], K2=k2, D2=d2[:distortion_length], R=rotation,
        T=np.array([-0.0831, 0.00095, -0.00145]), image_shape=(480, 640),
    )


def kitti_like() -> StereoCalibration:
    p2 = np.array(
        [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
    )
    p3 = p2.copy()
    p3[:, 3] = (-339.5242, 2.199936, 0.002729905)
    return calibration_from_projections(p2, p3, image_shape=(375, 1242))


def assert_same_calibration(a: StereoCalibration, b: StereoCalibration) -> None:
    assert a.image_shape == b.image_shape
    for key in KEYS:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


def read_kitti_calib(path) -> dict[str, np.ndarray]:
    values = {}
    for line in path.read_text().splitlines():
        key, _, numbers = line.partition(":")
        if numbers.strip():
            values[key.strip()] = np.array(numbers.split(), dtype=np.float64)
    return values


# -- round trips ------------------------------------------------------------------


@pytest.mark.parametrize("distortion_length", [0, 4, 5, 8, 12, 14])
def test_yaml_text_round_trip_is_exact(distortion_length):
    calibration = chessboard_like(distortion_length)
    loaded = calibration_from_yaml(calibration_to_yaml(calibration, rms_px=0.471))
    assert isinstance(loaded, CalibrationFile)
    assert loaded.rms_px == 0.471
    assert_same_calibration(loaded.calibration, calibration)


def test_kitti_like_round_trip_and_missing_rms():
    calibration = kitti_like()
    loaded = calibration_from_yaml(calibration_to_yaml(calibration))
    assert loaded.rms_px is None
    assert_same_calibration(loaded.calibration, calibration)


def test_the_text_is_opencv_yaml_with_the_documented_keys():
    text = calibration_to_yaml(chessboard_like(), rms_px=0.5)
    storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    assert set(storage.root().keys()) == set(KEYS) | {"image_width", "image_height", "rms"}
    assert storage.getNode("image_width").real() == 640 and storage.getNode("image_height").real() == 480
    assert storage.getNode("T").mat().shape == (3, 1) and storage.getNode("D1").mat().shape == (1, 5)


def test_write_and_read_a_file(tmp_path):
    calibration = chessboard_like()
    path = write_calibration(tmp_path / "rig.yml", calibration, rms_px=0.4)
    assert path == tmp_path / "rig.yml"
    assert [p.name for p in tmp_path.iterdir()] == ["rig.yml"]  # no temporary file left behind
    loaded = read_calibration(path)
    assert loaded.rms_px == 0.4
    assert_same_calibration(loaded.calibration, calibration)


def test_an_existing_file_is_kept_unless_overwrite(tmp_path):
    path = tmp_path / "rig.yml"
    path.write_text("precious")
    with pytest.raises(CalibrationFileExistsError, match="rig.yml: exists; pass --overwrite"):
        write_calibration(path, chessboard_like())
    assert path.read_text() == "precious"
    write_calibration(path, chessboard_like(), overwrite=True)
    assert_same_calibration(read_calibration(path).calibration, chessboard_like())


def test_xml_written_by_opencv_is_read(tmp_path):
    calibration = chessboard_like()
    path = tmp_path / "rig.xml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):  # no rectification: computed on reading
        storage.write(key, np.asarray(getattr(calibration, key)))
    storage.write("image_width", 640)
    storage.write("image_height", 480)
    storage.release()
    loaded = read_calibration(path)
    assert loaded.rms_px is None
    np.testing.assert_allclose(loaded.calibration.P2, calibration.P2)
    np.testing.assert_allclose(loaded.calibration.Q, calibration.Q)


# -- errors ------------------------------------------------------------------------


def _without(text: str, key: str) -> str:
    """The YAML text with one top-level key (and its indented block) removed."""
    lines, out, skipping = text.splitlines(), [], False
    for line in lines:
        if line.startswith(f"{key}:"):
            skipping = True
            continue
        if skipping and line.startswith(" "):
            continue
        skipping = False
        out.append(line)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("key", ["K1", "D2", "T", "image_width", "image_height"])
def test_a_missing_key_is_named(key):
    text = _without(calibration_to_yaml(chessboard_like()), key)
    with pytest.raises(CalibrationFileError, match=f"rig.yml: missing key '{key}'"):
        calibration_from_yaml(text, source="rig.yml")


def test_rectification_keys_go_together():
    text = _without(calibration_to_yaml(chessboard_like()), "Q")
    with pytest.raises(CalibrationFileError, match="missing key 'Q'"):
        calibration_from_yaml(text)


def test_a_bad_matrix_is_named():
    square = "R: !!opencv-matrix\n   rows: 3\n   cols: 3"
    text = calibration_to_yaml(chessboard_like()).replace(square, "R: !!opencv-matrix\n   rows: 1\n   cols: 9")
    with pytest.raises(CalibrationFileError, match="bad key 'R'"):
        calibration_from_yaml(text)


def test_a_value_that_is_not_a_matrix_is_named():
    text = _without(calibration_to_yaml(chessboard_like()), "K2") + "K2: 3\n"
    with pytest.raises(CalibrationFileError, match="bad key 'K2': expected an !!opencv-matrix"):
        calibration_from_yaml(text)


def test_a_bad_size_is_named():
    text = calibration_to_yaml(chessboard_like()).replace("image_width: 640", "image_width: -640")
    with pytest.raises(CalibrationFileError, match="bad key 'image_width'"):
        calibration_from_yaml(text)


@pytest.mark.parametrize("text", ["", "   \n", "just some words", "K1: [1, 2", "\x00\x01\x02binary"])
def test_garbage_text_is_refused_clearly(text):
    with pytest.raises(CalibrationFileError, match="notes.txt: (is empty|is not an OpenCV YAML/XML file)"):
        calibration_from_yaml(text, source="notes.txt")


def test_a_binary_file_and_a_missing_file(tmp_path):
    binary = tmp_path / "image.yml"
    binary.write_bytes(b"\xff\xd8\xff\xe0 not text \xfe\xfa")
    with pytest.raises(CalibrationFileError, match="image.yml: is not a text file"):
        read_calibration(binary)
    with pytest.raises(FileNotFoundError):
        read_calibration(tmp_path / "absent.yml")


def test_opencvs_old_sample_with_m1_m2_names_the_missing_key():
    path = data_path("opencv_stereo_chessboard", "intrinsics.yml")
    with pytest.raises(CalibrationFileError, match=r"intrinsics.yml: missing key 'K1'"):
        read_calibration(path)


def test_the_error_is_a_workbench_error_with_an_exit_code():
    from workbench.errors import WorkbenchError, exit_code_for

    error = CalibrationFileError("rig.yml", "missing key 'K1'")
    assert isinstance(error, WorkbenchError) and exit_code_for(error) == 3
    assert exit_code_for(CalibrationFileExistsError("rig.yml")) == 4


# -- rectified pairs from projections --------------------------------------------------


def test_projections_give_the_rectified_rig_opencv_computes():
    calibration = kitti_like()
    assert calibration.focal_px == 721.5377
    assert calibration.baseline_m == pytest.approx((44.85728 + 339.5242) / 721.5377)
    np.testing.assert_array_equal(calibration.D1, np.zeros(5))
    np.testing.assert_array_equal(calibration.R, np.eye(3))
    assert calibration.P2[0, 3] == pytest.approx(-721.5377 * calibration.baseline_m)
    reference = StereoCalibration(
        K1=calibration.K1, D1=np.zeros(5), K2=calibration.K2, D2=np.zeros(5), R=np.eye(3), T=calibration.T,
        image_shape=calibration.image_shape,
    )  # rectification computed by cv2.stereoRectify
    for key in ("R1", "R2", "P1", "P2", "Q"):
        np.testing.assert_allclose(
            getattr(calibration, key), getattr(reference, key), rtol=1e-6, atol=1e-6, err_msg=key
        )


def test_q_turns_disparity_into_depth():
    calibration = kitti_like()
    points = cv2.perspectiveTransform(np.array([[[600.0, 200.0, 40.0]]]), calibration.Q)
    depth_m = calibration.focal_px * calibration.baseline_m / 40.0
    assert points[0, 0, 2] == pytest.approx(depth_m)


def test_kitti_calibration_files():
    folder = data_path("kitti_road_train", "training", "calib")
    focal_px = []
    for path in sorted(folder.glob("*.txt")):
        values = read_kitti_calib(path)
        p2, p3 = values["P2"].reshape(3, 4), values["P3"].reshape(3, 4)
        calibration = calibration_from_projections(p2, p3, image_shape=(375, 1242))
        focal_px.append(calibration.focal_px)
        # the colour pair P2/P3: 0.533 m on most days (KITTI's grey pair P0/P1: 0.537 m)
        assert 0.53 < calibration.baseline_m < 0.54, path.name
        assert_same_calibration(calibration_from_yaml(calibration_to_yaml(calibration)).calibration, calibration)
    # two recording days: 721.5377 px for most frames, 707.0912 px for the 1226x370 ones
    assert set(focal_px) == {721.5377, 707.0912}
    assert focal_px.count(721.5377) > len(focal_px) / 2


def test_projections_that_are_not_a_rectified_pair_are_refused():
    left = kitti_like().P1
    right = kitti_like().P2
    with pytest.raises(InvalidInputError, match="baseline"):
        calibration_from_projections(right, left, image_shape=(375, 1242))  # swapped
    other_focal = right.copy()
    other_focal[0, 0] = 700.0
    with pytest.raises(InvalidInputError, match="P3: expected the same fx, fy and cy"):
        calibration_from_projections(left, other_focal, image_shape=(375, 1242))
    with pytest.raises(InvalidInputError, match=r"P2: expected a finite \(3, 4\) projection"):
        calibration_from_projections(left[:, :3], right, image_shape=(375, 1242))

"""Tests of the synthetic stereo world: exact geometry, consistent pair, labels, walk."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from freepath.errors import InvalidInputError, InvalidParameterError
from freepath.roi import RegionOfInterest, first_roi_row
from freepath.synthetic import Box, Camera, Frame, Hole, Label, Rig, Step, World, default_world, easy_world, render, walk

# Lopsided (rows != cols) and small, so that axis swaps show and tests stay fast.
SMALL = Rig(shape=(120, 200), focal_px=130.0)


@pytest.fixture(scope="module")
def default_frame() -> Frame:
    return render(default_world(), Rig())


@pytest.fixture(scope="module")
def easy_frame() -> Frame:
    return render(easy_world(), Rig())


WORLDS = {"default": default_world, "easy": easy_world}


@pytest.fixture(scope="module")
def small_easy_frame() -> Frame:
    return render(easy_world(), SMALL)


def _grid(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = rig.shape
    return np.arange(rows, dtype=np.float64)[:, None], np.arange(cols, dtype=np.float64)[None, :]


def _ground_point(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """World (X, Y) where each left pixel centre's ray meets the plane Z = 0 (NaN above the horizon)."""
    row, col = _grid(rig)
    rotation = rig.rotation_camera_from_world()
    u = (col - rig.col_px) / rig.focal_px
    v = (row - rig.row_px) / rig.focal_px
    d = [u * rotation[0, k] + v * rotation[1, k] + rotation[2, k] for k in range(3)]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[2] < 0, -rig.height_m / d[2], np.nan)
    return rig.lateral_m + t * d[0], rig.forward_m + t * d[1]


def _project(rig: Rig, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row, col (pixels) and depth (metres) of world points (3, N) in the left camera."""
    camera = rig.camera_from_world() @ np.vstack([points_m, np.ones(points_m.shape[1])])
    pixels = rig.camera_matrix() @ camera[:3]
    return pixels[1] / pixels[2], pixels[0] / pixels[2], camera[2]


# ---------------------------------------------------------------- shapes


@pytest.mark.parametrize("which", ["small", "default"])
def test_frame_arrays_have_the_rig_shape_and_dtypes(which, small_easy_frame, default_frame):
    frame = small_easy_frame if which == "small" else default_frame
    shape = frame.rig.shape
    assert shape == ((120, 200) if which == "small" else (480, 640))
    for name, dtype in [("left", np.uint8), ("right", np.uint8), ("disparity", np.float32),
                        ("depth_m", np.float32), ("labels", np.uint8)]:
        array = getattr(frame, name)
        assert array.shape == shape, name
        assert array.dtype == dtype, name
        assert not array.flags.writeable, name
    assert frame.free.dtype == bool and frame.free.shape == shape
    # the texture gives the matcher something to work with
    assert frame.left.std() > 15 and frame.right.std() > 15


# -------------------------------------------------------- exact geometry


def test_flat_ground_disparity_matches_the_analytic_formula():
    # Zero roll: the ray of row r meets Z = 0 at depth h / (v cos(a) + sin(a)), v = (r - row_px) / f,
    # so d = f b / depth = (b cos(a) / h) (r - r_h) with the horizon r_h = row_px - f tan(a).
    rig = Rig(shape=(120, 200), focal_px=130.0, pitch_rad=0.25, height_m=1.3, baseline_m=0.1)
    frame = render(World(), rig, supersample=1)
    r_h = rig.row_px - rig.focal_px * math.tan(rig.pitch_rad)
    slope = rig.baseline_m * math.cos(rig.pitch_rad) / rig.height_m
    rows = np.arange(rig.shape[0])
    expected = np.where(rows > r_h, slope * (rows - r_h), 0.0)
    np.testing.assert_allclose(frame.disparity, np.repeat(expected[:, None], rig.shape[1], 1), atol=1e-3, rtol=0)
    below = rows > r_h
    assert np.all(np.isinf(frame.depth_m[~below]))
    np.testing.assert_allclose(frame.depth_m[below] * frame.disparity[below], rig.focal_px * rig.baseline_m, rtol=1e-5)
    # the rig's own plane agrees with the derivation
    row, col = _grid(rig)
    np.testing.assert_allclose(rig.ground_disparity_px(row, col)[below], frame.disparity[below], atol=1e-3)


def test_flat_ground_labels_follow_the_range_rule():
    world = World(max_range_m=6.0)
    frame = render(world, SMALL, supersample=1)
    ground = np.isfinite(frame.depth_m)
    assert np.all(frame.labels[~ground] == Label.NOT_FREE)
    near = ground & (frame.depth_m <= 6.0)
    assert np.all(frame.labels[near] == Label.FREE)
    assert np.all(frame.labels[ground & ~near] == Label.IGNORE)
    assert near.sum() > 0 and (ground & ~near).sum() > 0


def test_default_rig_ground_slope(default_frame):
    rig = default_frame.rig
    slope = rig.baseline_m * math.cos(rig.pitch_rad) / rig.height_m
    column = default_frame.disparity[400:480, 320].astype(np.float64)
    assert np.diff(column) == pytest.approx(np.full(79, slope), abs=1e-4)
    assert slope == pytest.approx(0.07840, abs=1e-5)


def test_camera_transforms_and_calibration_agree():
    rig = Rig(shape=(120, 200), focal_px=130.0, pitch_rad=0.3, roll_rad=0.1, lateral_m=0.4, forward_m=-1.0)
    rotation = rig.rotation_camera_from_world()
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rig.world_from_camera() @ rig.camera_from_world(), np.eye(4), atol=1e-12)
    point = np.array([0.3, 4.0, 0.2, 1.0])
    left = rig.camera_from_world(Camera.LEFT) @ point
    right = rig.camera_from_world(Camera.RIGHT) @ point
    np.testing.assert_allclose(right[:3], left[:3] - [rig.baseline_m, 0.0, 0.0], atol=1e-12)
    pixel_left = rig.projection_matrix(Camera.LEFT) @ left
    pixel_right = rig.projection_matrix(Camera.RIGHT) @ left  # P_right acts on left-camera coordinates
    disparity = pixel_left[0] / pixel_left[2] - pixel_right[0] / pixel_right[2]
    assert disparity == pytest.approx(rig.focal_px * rig.baseline_m / left[2])
    # camera axes: x right, y down, z forward for a level camera
    level = Rig(pitch_rad=0.0)
    np.testing.assert_allclose(level.rotation_camera_from_world(), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_roll_rotates_the_horizon():
    slopes = {}
    for roll in (0.1, -0.1):
        rig = Rig(shape=(120, 200), focal_px=130.0, roll_rad=roll)
        frame = render(World(), rig, supersample=1)
        first_ground_row = np.argmax(np.isfinite(frame.depth_m), axis=0).astype(float)
        cols = np.arange(rig.shape[1])
        slopes[roll] = np.polyfit(cols, first_ground_row, 1)[0]
        np.testing.assert_allclose(first_ground_row, np.ceil(rig.horizon_row_px(cols)), atol=1)
    # positive roll dips the camera's right side: the horizon rises (row decreases) to the right
    assert slopes[0.1] == pytest.approx(-math.tan(0.1), abs=0.01)
    assert slopes[-0.1] == pytest.approx(math.tan(0.1), abs=0.01)


def test_world_axes_appear_where_expected():
    # A box to the right (X > 0) lands right of the principal point; a nearer box has larger disparity.
    world = World(boxes=(Box(3.0, 1.0, 0.5, 0.5, 2.0), Box(6.0, -1.0, 0.5, 0.5, 2.0)))
    frame = render(world, SMALL, supersample=1)
    row, col = _grid(SMALL)
    ground = np.abs(frame.disparity - SMALL.ground_disparity_px(row, col)) < 1e-3
    box = np.isfinite(frame.depth_m) & ~ground
    cols = np.broadcast_to(col, SMALL.shape)
    right_box = box & (cols > SMALL.col_px)
    left_box = box & (cols < SMALL.col_px)
    assert right_box.sum() > 20 and left_box.sum() > 20
    assert frame.disparity[right_box].mean() > 1.5 * frame.disparity[left_box].mean()
    np.testing.assert_allclose(frame.depth_m[right_box].min(), 3.0 * math.cos(SMALL.pitch_rad), rtol=0.2)


# ------------------------------------------------------------ the image pair


def test_right_image_warped_by_the_exact_disparity_reproduces_the_left():
    rig = Rig(shape=(240, 320), focal_px=262.5)
    frame = render(World(), rig)
    rows, cols = rig.shape
    map_col = np.arange(cols, dtype=np.float32)[None, :] - frame.disparity
    map_row = np.repeat(np.arange(rows, dtype=np.float32)[:, None], cols, 1)
    check = frame.free & (map_col > 1)

    def mean_abs_error(shift_px: float) -> float:
        warped = cv2.remap(frame.right, map_col + np.float32(shift_px), map_row, cv2.INTER_LINEAR)
        return float(np.abs(warped.astype(np.float64) - frame.left)[check].mean())

    exact, quarter = mean_abs_error(0.0), mean_abs_error(0.25)
    # measured: 0.69 grey levels with the exact disparity, 1.85 a quarter pixel off, 3.48 half a pixel off
    assert exact < 1.0
    assert exact < 0.5 * quarter


def test_sgbm_recovers_the_exact_disparity_on_the_ground(default_frame):
    matcher = cv2.StereoSGBM_create(0, 64, 5, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    estimate = matcher.compute(default_frame.left, default_frame.right).astype(np.float32) / 16.0
    ground = default_frame.free.copy()
    ground[:, :64] = False  # no match possible left of the disparity range
    close = (estimate > 0) & (np.abs(estimate - default_frame.disparity) < 1.0)
    # measured: 0.990 of the free pixels within 1 px, median error 0.06 px
    assert close[ground].mean() > 0.95


# ------------------------------------------------------------------ labels


@pytest.mark.parametrize("which", ["default", "easy"])
def test_free_pixels_are_exactly_the_visible_base_ground(which, request):
    world, frame = WORLDS[which](), request.getfixturevalue(f"{which}_frame")
    rig = frame.rig
    row, col = _grid(rig)
    on_plane = np.abs(frame.disparity - rig.ground_disparity_px(row, col)) < 1e-3
    on_plane &= np.isfinite(frame.depth_m)
    x, y = _ground_point(rig)
    step_m = math.inf if world.step is None else world.step.forward_m

    def footprint(thing, margin_m):
        """Pixels whose ray meets Z = 0 within `thing`'s footprint grown by `margin_m`."""
        return (np.abs(x - thing.lateral_m) < thing.width_m / 2 + margin_m) & (
            (y > thing.forward_m - margin_m) & (y < thing.forward_m + thing.depth_m + margin_m)
        )

    objects = [thing for thing in (world.hole, *world.boxes) if thing is not None]
    near_object = np.any([footprint(thing, 0.001) for thing in objects], axis=0)
    inside_object = np.any([footprint(thing, -0.001) for thing in objects], axis=0)
    visible_ground = on_plane & ~near_object & (y < step_m - 0.001)
    in_range = frame.depth_m <= world.max_range_m
    assert np.all(frame.free[visible_ground & in_range])
    assert np.all(frame.labels[visible_ground & ~in_range] == Label.IGNORE)
    assert np.all(on_plane[frame.free])  # and every free pixel is on the plane
    assert not frame.free[inside_object].any()
    assert not frame.free[y > step_m + 0.001].any()
    # the bottom quarter has a clear corridor (measured 0.78 free in default, 0.91 in easy) and the first box
    bottom = first_roi_row(rig.shape[0], RegionOfInterest.BOTTOM_QUARTER)
    assert frame.free[bottom:].mean() > 0.6
    assert footprint(world.boxes[0], -0.02)[bottom:].sum() > 500
    if world.hole is not None:
        assert footprint(world.hole, -0.02)[bottom:].sum() > 500


def test_hole_pixels_are_deeper_than_the_ground(default_frame):
    hole, rig = default_world().hole, default_frame.rig
    x, y = _ground_point(rig)
    inside = (np.abs(x - hole.lateral_m) < hole.width_m / 2 - 0.02) & (
        (y > hole.forward_m + 0.02) & (y < hole.forward_m + hole.depth_m - 0.02)
    )
    row, col = _grid(rig)
    assert inside.sum() > 500
    assert np.all(default_frame.labels[inside] == Label.NOT_FREE)
    assert np.all(default_frame.disparity[inside] < rig.ground_disparity_px(row, col)[inside] - 0.05)
    depth_cam = rig.focal_px * rig.baseline_m / default_frame.disparity[inside]
    assert depth_cam.max() < 10  # floor or walls, not sky


@pytest.mark.parametrize("height_m", [0.15, -0.15])
def test_step_changes_the_level_beyond_its_edge(height_m):
    frame = render(World(step=Step(forward_m=4.0, height_m=height_m)), SMALL, supersample=1)
    x, y = _ground_point(SMALL)
    row, col = _grid(SMALL)
    beyond = y > 4.05
    offset = frame.disparity - SMALL.ground_disparity_px(row, col)
    assert beyond.sum() > 100
    assert np.all(frame.labels[beyond] == Label.NOT_FREE)
    # a step up is hit before the base plane (nearer), a step down after it (farther)
    assert np.all(np.sign(offset[beyond]) == np.sign(height_m))
    assert np.all(frame.labels[y < 3.95] == Label.FREE)


@pytest.mark.parametrize("which", ["default", "easy"])
def test_box_front_faces_have_the_disparity_of_a_vertical_plane(which, request):
    world, frame = WORLDS[which](), request.getfixturevalue(f"{which}_frame")
    rig = frame.rig
    ground_slope = rig.baseline_m * math.cos(rig.pitch_rad) / rig.height_m
    for box in world.boxes:
        # points of the front face, Y = forward_m, up to 1 px from its edges
        gx, gz = np.meshgrid(
            np.linspace(box.lateral_m - 0.47 * box.width_m, box.lateral_m + 0.47 * box.width_m, 40),
            np.linspace(0.03 * box.height_m, 0.97 * box.height_m, 40),
        )
        points = np.vstack([gx.ravel(), np.full(gx.size, box.forward_m), gz.ravel()])
        rows, cols, _ = _project(rig, points)
        rows, cols = np.rint(rows).astype(int), np.rint(cols).astype(int)
        keep = (rows >= 0) & (rows < rig.shape[0]) & (cols >= 0) & (cols < rig.shape[1])
        rows, cols = rows[keep], cols[keep]
        assert rows.size > 100
        # zero roll: depth on the plane Y = y0 is (y0 - C_Y) / (cos a - v sin a), the same along a row
        v = (rows - rig.row_px) / rig.focal_px
        expected = rig.focal_px * rig.baseline_m * (np.cos(rig.pitch_rad) - v * np.sin(rig.pitch_rad))
        expected /= box.forward_m - rig.forward_m
        np.testing.assert_allclose(frame.disparity[rows, cols], expected, atol=1e-3)
        assert np.all(frame.labels[rows, cols] == Label.NOT_FREE)
        # near-constant down the face's columns: far flatter than the ground (a V-disparity line)
        face_slope = rig.baseline_m * math.sin(rig.pitch_rad) / (box.forward_m - rig.forward_m)
        assert face_slope < 0.2 * ground_slope
        column = frame.disparity[rows.min() : rows.max() + 1, int(np.median(cols))]
        assert np.ptp(column) < 0.2 * ground_slope * column.size
        # the top face is a horizontal plane: the ground formula for a camera height_m - box height above it
        gx, gy = np.meshgrid(
            np.linspace(box.lateral_m - 0.47 * box.width_m, box.lateral_m + 0.47 * box.width_m, 40),
            np.linspace(box.forward_m + 0.1 * box.depth_m, box.forward_m + 0.97 * box.depth_m, 40),
        )
        rows, cols, _ = _project(rig, np.vstack([gx.ravel(), gy.ravel(), np.full(gx.size, box.height_m)]))
        rows, cols = np.rint(rows).astype(int), np.rint(cols).astype(int)
        above = replace(rig, height_m=rig.height_m - box.height_m)
        np.testing.assert_allclose(frame.disparity[rows, cols], above.ground_disparity_px(rows, cols), atol=1e-3)
        assert np.all(frame.labels[rows, cols] == Label.NOT_FREE)


def test_a_wall_beside_the_camera_is_rendered():
    # The box starts behind the camera: its image cannot be bounded from its corners.
    wall = Box(forward_m=-1.0, lateral_m=0.9, width_m=0.6, depth_m=6.0, height_m=3.0)
    frame = render(World(boxes=(wall,)), SMALL, supersample=1)
    row, col = _grid(SMALL)
    rotation = SMALL.rotation_camera_from_world()
    u = (col - SMALL.col_px) / SMALL.focal_px
    v = (row - SMALL.row_px) / SMALL.focal_px
    x0 = wall.lateral_m - wall.width_m / 2
    # zero roll: the ray's X component is u, so it meets the plane X = x0 at depth x0 / u
    with np.errstate(divide="ignore"):
        t = np.where(u > 0, x0 / u, np.inf)
    y = t * (v * rotation[1, 1] + rotation[2, 1])
    z = SMALL.height_m + t * (v * rotation[1, 2] + rotation[2, 2])
    on_face = (u > 0) & (y > 0.05) & (y < wall.forward_m + wall.depth_m - 0.05)
    on_face &= (z > 0.05) & (z < wall.height_m - 0.05)
    assert on_face.sum() > 500
    expected = np.broadcast_to(SMALL.baseline_m * (col - SMALL.col_px) / x0, SMALL.shape)
    np.testing.assert_allclose(frame.disparity[on_face], expected[on_face], atol=1e-3)
    assert not frame.free[on_face].any()


# -------------------------------------------------------------------- walk


def test_walk_moves_forward_with_a_bobbing_camera():
    rig = Rig(shape=(60, 100), focal_px=65.0)
    fps, speed, bob, step_hz = 30.0, 1.2, 0.03, 1.8
    frames = list(walk(World(), rig, 12, fps=fps, speed_mps=speed, bob_amplitude_m=bob,
                       step_frequency_hz=step_hz, supersample=1))
    assert len(frames) == 12
    assert [f.index for f in frames] == list(range(12))
    times = [f.time_ns for f in frames]
    assert times == [round(i * 1e9 / fps) for i in range(12)]
    assert all(b > a for a, b in zip(times, times[1:]))
    forward = np.array([f.rig.forward_m for f in frames])
    np.testing.assert_allclose(np.diff(forward), speed / fps)
    heights = np.array([f.rig.height_m for f in frames])
    np.testing.assert_allclose(heights, rig.height_m + bob * np.sin(2 * np.pi * step_hz * np.arange(12) / fps))
    assert np.ptp(heights) > bob
    for name in ("pitch_rad", "roll_rad"):  # nod and sway
        assert np.ptp([getattr(f.rig, name) for f in frames]) > 0.01, name
    # the bob shows in the ground disparity of the bottom row (d is proportional to 1 / height)
    bottom = np.array([f.disparity[-1, 50] for f in frames])
    expected = np.array([f.rig.ground_disparity_px(59, 50) for f in frames])
    np.testing.assert_allclose(bottom, expected, atol=1e-3)
    assert np.ptp(bottom) > 0.05


def test_walk_checks_its_arguments_before_rendering():
    with pytest.raises(InvalidParameterError) as info:
        walk(World(), SMALL, 0)
    assert info.value.name == "n_frames"
    with pytest.raises(InvalidParameterError) as info:
        walk(World(), SMALL, 3, fps=0.0)
    assert info.value.name == "fps"
    with pytest.raises(InvalidParameterError) as info:
        walk(World(), SMALL, 3, bob_amplitude_m=2.0)
    assert info.value.name == "bob_amplitude_m"


# ------------------------------------------------------------- determinism


def test_rendering_is_deterministic(small_easy_frame):
    again = render(easy_world(), SMALL)
    for name in ("left", "right", "disparity", "depth_m", "labels"):
        np.testing.assert_array_equal(getattr(again, name), getattr(small_easy_frame, name))


def test_noise_follows_the_rng():
    first = render(easy_world(), SMALL, noise_grey=3.0, rng=7)
    same = render(easy_world(), SMALL, noise_grey=3.0, rng=np.random.default_rng(7))
    other = render(easy_world(), SMALL, noise_grey=3.0, rng=8)
    clean = render(easy_world(), SMALL)
    np.testing.assert_array_equal(first.left, same.left)
    np.testing.assert_array_equal(first.right, same.right)
    assert np.any(first.left != other.left)
    assert 2.0 < np.abs(first.left.astype(float) - clean.left).mean() < 4.0
    np.testing.assert_array_equal(first.disparity, clean.disparity)


def test_texture_seed_changes_the_images_not_the_geometry(small_easy_frame):
    other = render(easy_world(texture_seed=1), SMALL)
    assert np.abs(other.left.astype(float) - small_easy_frame.left).mean() > 5
    np.testing.assert_array_equal(other.disparity, small_easy_frame.disparity)
    np.testing.assert_array_equal(other.labels, small_easy_frame.labels)


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda: Rig(shape=(1, 10)), "shape"),
        (lambda: Rig(shape=(10,)), "shape"),
        (lambda: Rig(focal_px=0.0), "focal_px"),
        (lambda: Rig(row_px=math.nan), "row_px"),
        (lambda: Rig(baseline_m=-0.1), "baseline_m"),
        (lambda: Rig(height_m=0.0), "height_m"),
        (lambda: Rig(pitch_rad=2.0), "pitch_rad"),
        (lambda: Rig(roll_rad=-1.6), "roll_rad"),
        (lambda: Rig(forward_m=math.inf), "forward_m"),
        (lambda: Box(2.0, 0.0, 0.0, 0.5, 0.5), "width_m"),
        (lambda: Box(2.0, 0.0, 0.5, 0.5, -1.0), "height_m"),
        (lambda: Step(3.0, 0.0), "height_m"),
        (lambda: Hole(2.0, 0.0, 0.5, 0.5, 0.0), "depth_below_m"),
        (lambda: World(boxes=("box",)), "boxes"),
        (lambda: World(boxes=[Box(2.0, 0.0, 0.1, 0.1, 0.1)] * 201), "boxes"),
        (lambda: World(texture_seed=-1), "texture_seed"),
        (lambda: World(max_range_m=0.0), "max_range_m"),
        (lambda: World(step=Step(3.0, 0.1), hole=Hole(2.8, 0.0, 0.5, 0.5, 0.2)), "hole"),
        (lambda: render(World(), SMALL, supersample=0), "supersample"),
        (lambda: render(World(), SMALL, noise_grey=-1.0), "noise_grey"),
    ],
)
def test_invalid_parameters_name_the_parameter(make, name):
    with pytest.raises(InvalidParameterError) as info:
        make()
    assert info.value.name == name


def test_render_rejects_objects_of_the_wrong_type():
    with pytest.raises(InvalidInputError) as info:
        render("world", SMALL)
    assert info.value.argument == "world"
    with pytest.raises(InvalidInputError) as info:
        render(World(), (120, 200))
    assert info.value.argument == "rig"


# ----------------------------------------------------------------- property


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    pitch=st.floats(0.05, 0.5),
    height=st.floats(0.5, 2.5),
    roll=st.floats(-0.2, 0.2),
    rows=st.integers(16, 40),
    cols=st.integers(16, 60),
    world_name=st.sampled_from(["default", "easy", "flat"]),
)
def test_labels_and_disparity_invariants(pitch, height, roll, rows, cols, world_name):
    world = {"default": default_world(), "easy": easy_world(), "flat": World()}[world_name]
    rig = Rig(shape=(rows, cols), focal_px=0.8 * cols, pitch_rad=pitch, height_m=height, roll_rad=roll)
    frame = render(world, rig, supersample=1)
    assert set(np.unique(frame.labels)) <= {0, 1, 255}
    assert np.all(np.isfinite(frame.disparity)) and np.all(frame.disparity >= 0)
    assert np.all((frame.disparity == 0) == np.isinf(frame.depth_m))
    row, col = _grid(rig)
    free = frame.free
    assert np.all(frame.disparity[free] > 0)
    assert np.all(np.broadcast_to(row, rig.shape)[free] > np.broadcast_to(rig.horizon_row_px(col), rig.shape)[free])
    np.testing.assert_allclose(frame.disparity[free], rig.ground_disparity_px(row, col)[free], atol=1e-3)

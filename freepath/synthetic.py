"""A synthetic stereo world with exact disparity and an exact free-path mask.

The world is a textured ground plane with optional box obstacles, one step
(a curb, up or down) across the whole width and one rectangular hole. A
rectified pinhole stereo rig looks at it; :func:`render` casts one ray per
sub-pixel sample of both cameras, analytically and vectorised over pixels,
and returns the grey images together with the exact disparity, depth and
free-path labels of the left camera. :func:`walk` moves the rig forward with
the bob and sway of a head-mounted camera.

Frames
------
World: right-handed, metres, X right (lateral), Y forward, Z up; the base
ground is the plane Z = 0. Camera: OpenCV, x right, y down, z along the
optical axis. Image: pixel (row, col) has its centre at integer
coordinates; ``col = col_px + focal_px * x / z`` and
``row = row_px + focal_px * y / z``. The right camera is the left camera
translated by ``baseline_m`` along the left camera's x axis, so a point at
depth ``z`` (metres along the optical axis) has disparity
``focal_px * baseline_m / z`` pixels.

See docs/methods/synthetic.md for the geometry, the label rule and what is
exact.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from freepath._checks import check_int, check_range
from freepath.errors import InvalidInputError, InvalidParameterError

__all__ = [
    "OBSTACLE_WALK",
    "Box",
    "Camera",
    "Frame",
    "Hole",
    "Label",
    "Rig",
    "Step",
    "World",
    "default_world",
    "easy_world",
    "obstacle_world",
    "render",
    "walk",
]


class Label(enum.IntEnum):
    """Values of :attr:`Frame.labels`."""

    NOT_FREE = 0
    FREE = 1
    IGNORE = 255


class Camera(enum.Enum):
    """Which camera of the rectified pair."""

    LEFT = "left"
    RIGHT = "right"


def _check_finite(name: str, value: float) -> None:
    check_range(name, value, -math.inf, math.inf, low_open=True, high_open=True)


# --------------------------------------------------------------------------- rig


@dataclass(frozen=True)
class Rig:
    """A rectified pinhole stereo rig, placed in the world.

    Parameters
    ----------
    shape : (int, int)
        Image size as (rows, cols), each at least 2.
    focal_px : float
        Focal length in pixels (same for rows and columns), > 0.
    row_px, col_px : float or None
        Principal point in pixels; None = the image centre,
        ``(rows - 1) / 2`` and ``(cols - 1) / 2`` (pixel centres at integers).
    baseline_m : float
        Distance between the two optical centres, metres, > 0.
    height_m : float
        Height of the left optical centre above the base ground Z = 0, > 0.
    pitch_rad : float
        Tilt of the optical axis below the horizontal, radians, in
        (-pi/2, pi/2); positive = looking down.
    roll_rad : float
        Rotation about the optical axis, radians, in (-pi/2, pi/2); positive
        = the right side of the camera dips, so the horizon rises to the
        right of the image.
    lateral_m, forward_m : float
        World X and Y of the left optical centre, metres.
    yaw_rad : float
        Heading about the world's Z axis, radians, in (-pi, pi); 0 = looking
        along +Y, positive = turned to the right (towards +X).

    Notes
    -----
    The rows of the rotation ``R`` (camera from world) are the camera axes
    in world coordinates. With ``c = cos``, ``s = sin``, pitch ``a``, roll
    ``b``, yaw ``g``, the heading's right ``r = (c g, -s g, 0)``, forward
    ``f = (s g, c g, 0)`` and up ``u = (0, 0, 1)``::

        x1 = r,  y1 = -s a f - c a u,  z1 = c a f - s a u
        x = c b x1 + s b y1,  y = -s b x1 + c b y1,  z = z1

    and a world point ``P`` is at ``R (P - C)`` in the camera frame, ``C``
    the optical centre.
    """

    shape: tuple[int, int] = (480, 640)
    focal_px: float = 525.0
    row_px: float | None = None
    col_px: float | None = None
    baseline_m: float = 0.12
    height_m: float = 1.5
    pitch_rad: float = 0.2
    roll_rad: float = 0.0
    lateral_m: float = 0.0
    forward_m: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        shape = self.shape
        ok = isinstance(shape, (tuple, list)) and len(shape) == 2
        ok = ok and all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 2 for n in shape)
        if not ok:
            raise InvalidParameterError("shape", "a (rows, cols) pair of integers >= 2", shape)
        object.__setattr__(self, "shape", (int(shape[0]), int(shape[1])))
        check_range("focal_px", self.focal_px, 0.0, math.inf, low_open=True, high_open=True)
        if self.row_px is None:
            object.__setattr__(self, "row_px", (self.shape[0] - 1) / 2.0)
        if self.col_px is None:
            object.__setattr__(self, "col_px", (self.shape[1] - 1) / 2.0)
        _check_finite("row_px", self.row_px)
        _check_finite("col_px", self.col_px)
        check_range("baseline_m", self.baseline_m, 0.0, math.inf, low_open=True, high_open=True)
        check_range("height_m", self.height_m, 0.0, math.inf, low_open=True, high_open=True)
        check_range("pitch_rad", self.pitch_rad, -math.pi / 2, math.pi / 2, low_open=True, high_open=True)
        check_range("roll_rad", self.roll_rad, -math.pi / 2, math.pi / 2, low_open=True, high_open=True)
        _check_finite("lateral_m", self.lateral_m)
        _check_finite("forward_m", self.forward_m)
        check_range("yaw_rad", self.yaw_rad, -math.pi, math.pi, low_open=True, high_open=True)

    # Geometry -----------------------------------------------------------------

    def rotation_camera_from_world(self) -> np.ndarray:
        """(3, 3) float64 rotation ``R``: camera-frame vector = ``R @`` world vector."""
        ca, sa = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        cb, sb = math.cos(self.roll_rad), math.sin(self.roll_rad)
        if self.yaw_rad == 0.0:  # exactly the axes of a rig without yaw
            x1 = np.array([1.0, 0.0, 0.0])
            y1 = np.array([0.0, -sa, -ca])
            z1 = np.array([0.0, ca, -sa])
        else:
            cg, sg = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            x1 = np.array([cg, -sg, 0.0])
            y1 = np.array([-sa * sg, -sa * cg, -ca])
            z1 = np.array([ca * sg, ca * cg, -sa])
        return np.stack([cb * x1 + sb * y1, -sb * x1 + cb * y1, z1])

    def centre_m(self, camera: Camera = Camera.LEFT) -> np.ndarray:
        """(3,) float64 world position of the optical centre of `camera`, metres."""
        centre = np.array([self.lateral_m, self.forward_m, self.height_m])
        if camera is Camera.RIGHT:
            centre = centre + self.baseline_m * self.rotation_camera_from_world()[0]
        return centre

    def camera_from_world(self, camera: Camera = Camera.LEFT) -> np.ndarray:
        """(4, 4) float64 rigid transform taking world points (metres) to `camera`'s frame."""
        rotation = self.rotation_camera_from_world()
        transform = np.eye(4)
        transform[:3, :3] = rotation
        transform[:3, 3] = -rotation @ self.centre_m(camera)
        return transform

    def world_from_camera(self, camera: Camera = Camera.LEFT) -> np.ndarray:
        """(4, 4) float64 inverse of :meth:`camera_from_world`."""
        rotation = self.rotation_camera_from_world()
        transform = np.eye(4)
        transform[:3, :3] = rotation.T
        transform[:3, 3] = self.centre_m(camera)
        return transform

    # Calibration --------------------------------------------------------------

    def camera_matrix(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix ``K`` (OpenCV: first row = columns), shared by both cameras."""
        return np.array([[self.focal_px, 0.0, self.col_px], [0.0, self.focal_px, self.row_px], [0.0, 0.0, 1.0]])

    def projection_matrix(self, camera: Camera = Camera.LEFT) -> np.ndarray:
        """(3, 4) float64 rectified projection ``P`` of `camera` in the left camera frame.

        ``P = K [I | 0]`` for the left camera and ``P[0, 3] = -focal_px *
        baseline_m`` for the right one, as in OpenCV ``stereoRectify`` and
        ROS/Foxglove ``CameraCalibration``.
        """
        projection = np.zeros((3, 4))
        projection[:, :3] = self.camera_matrix()
        if camera is Camera.RIGHT:
            projection[0, 3] = -self.focal_px * self.baseline_m
        return projection

    # Ground plane in the image ----------------------------------------------------

    def ground_disparity_px(self, row_px, col_px) -> np.ndarray:
        """Disparity of the infinite base ground plane Z = 0 at pixel (row, col).

        Parameters
        ----------
        row_px, col_px : array_like of float
            Pixel coordinates, broadcast together.

        Returns
        -------
        ndarray of float64, pixels
            ``d = -(baseline_m / height_m) * (R[0, 2] (col - col_px) +
            R[1, 2] (row - row_px) + focal_px R[2, 2])``, a plane in (row,
            col); zero on the horizon and negative above it, where the ray
            does not meet the ground.
        """
        rotation = self.rotation_camera_from_world()
        row = np.asarray(row_px, dtype=np.float64)
        col = np.asarray(col_px, dtype=np.float64)
        up = rotation[0, 2] * (col - self.col_px) + rotation[1, 2] * (row - self.row_px)
        up = up + self.focal_px * rotation[2, 2]
        return -(self.baseline_m / self.height_m) * up

    def horizon_row_px(self, col_px) -> np.ndarray:
        """Row (float64, pixels) of the horizon at column `col_px`: where the ground disparity is zero.

        For zero roll it is ``row_px - focal_px * tan(pitch_rad)`` in every
        column; roll tilts it with slope d(row)/d(col) = ``-tan(roll_rad)``.
        """
        rotation = self.rotation_camera_from_world()
        col = np.asarray(col_px, dtype=np.float64)
        return self.row_px - (self.focal_px * rotation[2, 2] + rotation[0, 2] * (col - self.col_px)) / rotation[1, 2]


# ------------------------------------------------------------------------ scene


@dataclass(frozen=True)
class Box:
    """An axis-aligned box obstacle standing on the base ground.

    Parameters
    ----------
    forward_m : float
        World Y of its near face, metres.
    lateral_m : float
        World X of its centre, metres.
    width_m, depth_m, height_m : float
        Extent along X, Y and Z (up from Z = 0), metres, > 0.

    Notes
    -----
    The box is rendered as a prism reaching down below the ground, so it
    never floats: over a hole or beyond a step it simply continues down.
    """

    forward_m: float
    lateral_m: float
    width_m: float
    depth_m: float
    height_m: float

    def __post_init__(self) -> None:
        _check_finite("forward_m", self.forward_m)
        _check_finite("lateral_m", self.lateral_m)
        for name in ("width_m", "depth_m", "height_m"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)


@dataclass(frozen=True)
class Step:
    """A step across the whole width: the ground level changes at Y = `forward_m`.

    Parameters
    ----------
    forward_m : float
        World Y of the step's edge, metres.
    height_m : float
        Level of the ground beyond the edge, metres, non-zero: positive = a
        step up (a curb, 0.10 to 0.15 m), negative = a step down.
    """

    forward_m: float
    height_m: float

    def __post_init__(self) -> None:
        _check_finite("forward_m", self.forward_m)
        _check_finite("height_m", self.height_m)
        if self.height_m == 0:
            raise InvalidParameterError("height_m", "a non-zero number", self.height_m)


@dataclass(frozen=True)
class Hole:
    """A rectangular pit in the base ground.

    Parameters
    ----------
    forward_m : float
        World Y of its near edge, metres.
    lateral_m : float
        World X of its centre, metres.
    width_m, depth_m : float
        Extent along X and Y, metres, > 0.
    depth_below_m : float
        Depth of its floor below the ground, metres, > 0.
    """

    forward_m: float
    lateral_m: float
    width_m: float
    depth_m: float
    depth_below_m: float

    def __post_init__(self) -> None:
        _check_finite("forward_m", self.forward_m)
        _check_finite("lateral_m", self.lateral_m)
        for name in ("width_m", "depth_m", "depth_below_m"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)


_MAX_BOXES = 200


@dataclass(frozen=True)
class World:
    """The static scene.

    Parameters
    ----------
    boxes : tuple of Box
        Obstacles, at most 200 (a list is converted to a tuple).
    step : Step or None
        The step, if any.
    hole : Hole or None
        The hole, if any; it must end before the step (its far edge at Y <=
        ``step.forward_m``).
    texture_seed : int
        Seed of the procedural surface textures, >= 0.
    max_range_m : float
        Free ground farther than this depth (metres along the optical axis)
        is labelled IGNORE rather than FREE, > 0. The default 20 m is a
        disparity of 3.15 px with the default rig.
    """

    boxes: tuple[Box, ...] = ()
    step: Step | None = None
    hole: Hole | None = None
    texture_seed: int = 0
    max_range_m: float = 20.0

    def __post_init__(self) -> None:
        if not isinstance(self.boxes, (tuple, list)) or not all(isinstance(b, Box) for b in self.boxes):
            raise InvalidParameterError("boxes", "a tuple of Box", self.boxes)
        object.__setattr__(self, "boxes", tuple(self.boxes))
        if len(self.boxes) > _MAX_BOXES:  # materials are stored as uint8
            raise InvalidParameterError("boxes", f"at most {_MAX_BOXES} boxes", len(self.boxes))
        if self.step is not None and not isinstance(self.step, Step):
            raise InvalidParameterError("step", "a Step or None", self.step)
        if self.hole is not None and not isinstance(self.hole, Hole):
            raise InvalidParameterError("hole", "a Hole or None", self.hole)
        check_int("texture_seed", self.texture_seed, 0)
        check_range("max_range_m", self.max_range_m, 0.0, low_open=True)
        if self.step is not None and self.hole is not None:
            if self.hole.forward_m + self.hole.depth_m > self.step.forward_m:
                raise InvalidParameterError(
                    "hole", f"a hole ending before the step at forward_m={self.step.forward_m}", self.hole
                )


def default_world(*, texture_seed: int = 0) -> World:
    """The demo scene: two boxes, a hole and a 12 cm curb, with a free corridor ahead.

    Layout (metres; X right, Y forward, boxes and hole given by near edge Y
    and centre X), seen by the default :class:`Rig` at the origin, whose
    bottom quarter of rows spans ground from Y = 2.06 to 3.30 m:

    * box A: Y 2.5 to 3.0, X 0.75 to 1.35, 0.6 m high (in the bottom quarter,
      right);
    * box B: Y 3.4 to 3.8, X -1.3 to -0.7, 1.1 m high (left, just beyond the
      bottom quarter);
    * hole: Y 2.2 to 2.8, X -1.9 to -1.0, 0.3 m deep (bottom quarter, left);
    * curb: 0.12 m up at Y = 4.5 across the whole width;
    * free corridor: X -1.0 to 0.75 from the camera to the curb.
    """
    return World(
        boxes=(
            Box(forward_m=2.5, lateral_m=1.05, width_m=0.6, depth_m=0.5, height_m=0.6),
            Box(forward_m=3.4, lateral_m=-1.0, width_m=0.6, depth_m=0.4, height_m=1.1),
        ),
        step=Step(forward_m=4.5, height_m=0.12),
        hole=Hole(forward_m=2.2, lateral_m=-1.45, width_m=0.9, depth_m=0.6, depth_below_m=0.3),
        texture_seed=texture_seed,
    )


def easy_world(*, texture_seed: int = 0) -> World:
    """Flat ground and two boxes, no step and no hole.

    Layout (metres): box A at Y 2.6 to 3.1, X 0.6 to 1.2, 0.8 m high (bottom
    quarter of the default rig, right); box B at Y 5.0 to 5.5, X -1.6 to
    -0.8, 1.0 m high.
    """
    return World(
        boxes=(
            Box(forward_m=2.6, lateral_m=0.9, width_m=0.6, depth_m=0.5, height_m=0.8),
            Box(forward_m=5.0, lateral_m=-1.2, width_m=0.8, depth_m=0.5, height_m=1.0),
        ),
        texture_seed=texture_seed,
    )


def obstacle_world(*, texture_seed: int = 0) -> World:
    """A walk's scene: boxes of several heights along a right turn, a hole and a curb.

    Made for :data:`OBSTACLE_WALK`, a 100-frame walk of the default
    :class:`Rig` from the origin at 1.2 m/s turning right at 0.25 rad/s (it
    ends 1.5 m right and 3.5 m ahead, turned by 47 degrees): the boxes on
    the left leave the view through its left side and bottom as the walk
    passes and turns away from them; the boxes far on the right, outside
    the first frame's view (beyond its 31-degree half field of view), come
    into view from the right edge as it turns towards them. Layout (metres;
    near edge Y, centre X, height):

    * low boxes (easy to miss by geometry): Y 3.0, X 1.0, 0.15 m; Y 6.0,
      X 1.5, 0.25 m;
    * tall boxes: Y 4.5, X -0.9, 0.9 m and Y 7.5, X -1.5, 0.6 m (both
      leave on the left); Y 6.5, X 3.0, 1.2 m;
    * entering from the right: Y 4.5, X 4.0, 1.0 m; Y 7.0, X 5.5, 1.4 m;
    * hole: Y 3.5 to 4.1, X -2.0 to -1.2, 0.3 m deep;
    * curb: 0.12 m up at Y = 10.5 across the width.
    """
    return World(
        boxes=(
            Box(forward_m=3.0, lateral_m=1.0, width_m=0.5, depth_m=0.5, height_m=0.15),
            Box(forward_m=6.0, lateral_m=1.5, width_m=0.4, depth_m=0.4, height_m=0.25),
            Box(forward_m=4.5, lateral_m=-0.9, width_m=0.6, depth_m=0.4, height_m=0.9),
            Box(forward_m=7.5, lateral_m=-1.5, width_m=0.7, depth_m=0.5, height_m=0.6),
            Box(forward_m=6.5, lateral_m=3.0, width_m=0.6, depth_m=0.5, height_m=1.2),
            Box(forward_m=4.5, lateral_m=4.0, width_m=0.6, depth_m=0.5, height_m=1.0),
            Box(forward_m=7.0, lateral_m=5.5, width_m=0.8, depth_m=0.6, height_m=1.4),
        ),
        step=Step(forward_m=10.5, height_m=0.12),
        hole=Hole(forward_m=3.5, lateral_m=-1.6, width_m=0.8, depth_m=0.6, depth_below_m=0.3),
        texture_seed=texture_seed,
    )


#: The walk :func:`obstacle_world` is made for: keyword arguments of :func:`walk` with the default Rig.
OBSTACLE_WALK = {"n_frames": 100, "speed_mps": 1.2, "yaw_rate_rad_s": 0.25}


# ------------------------------------------------------------------------ frame


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered stereo frame with its exact ground truth.

    The arrays are made read-only; frames compare by identity.

    Attributes
    ----------
    left, right : (H, W) uint8 ndarray
        Grey images of the left and right cameras.
    disparity : (H, W) float32 ndarray, pixels
        Exact disparity of the surface seen by the left camera's pixel
        centre, ``focal_px * baseline_m / depth_m``; 0.0 for sky (no NaN).
        Pixels occluded in the right image keep their left-camera value.
    depth_m : (H, W) float32 ndarray, metres
        Depth along the left optical axis (not Euclidean range); inf for sky.
    labels : (H, W) uint8 ndarray
        :class:`Label` values: 1 = free (base ground Z = 0, outside the hole,
        before the step, depth <= ``World.max_range_m``), 255 = ignore (base
        ground beyond that range), 0 = everything else (boxes, hole, step
        face and the other level beyond it, sky).
    rig : Rig
        The rig that took the frame.
    index : int
        Frame number, from 0.
    time_ns : int
        Time stamp, nanoseconds.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    depth_m: np.ndarray
    labels: np.ndarray
    rig: Rig
    index: int = 0
    time_ns: int = 0

    def __post_init__(self) -> None:
        for name in ("left", "right", "disparity", "depth_m", "labels"):
            getattr(self, name).setflags(write=False)

    @property
    def free(self) -> np.ndarray:
        """(H, W) bool ndarray, True where ``labels == Label.FREE``."""
        return self.labels == Label.FREE


# --------------------------------------------------------------- ray casting

# Materials of the surfaces; boxes are _BOX0, _BOX0 + 1, ...
_SKY, _GROUND, _STEP, _PIT, _BOX0 = 0, 1, 2, 3, 4


class _Solid(NamedTuple):
    """An axis-aligned box with possibly infinite bounds, in world metres."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: int


class _Hits(NamedTuple):
    """What each ray hit: ray parameter (= depth along the optical axis; inf = sky), material, normal axis."""

    t: np.ndarray
    material: np.ndarray
    axis: np.ndarray


def _solids(world: World) -> list[_Solid]:
    """The world as a union of convex solids; the hole is cut from the ground in :func:`_cut_pit`."""
    inf = math.inf
    step_y = inf if world.step is None else world.step.forward_m
    solids = [_Solid((-inf, -inf, -inf), (inf, step_y, 0.0), _GROUND)]
    if world.step is not None:
        solids.append(_Solid((-inf, step_y, -inf), (inf, inf, world.step.height_m), _STEP))
    for i, box in enumerate(world.boxes):
        half = box.width_m / 2
        lo = (box.lateral_m - half, box.forward_m, -inf)
        hi = (box.lateral_m + half, box.forward_m + box.depth_m, box.height_m)
        solids.append(_Solid(lo, hi, _BOX0 + i))
    return solids


def _pit(hole: Hole) -> _Solid:
    half = hole.width_m / 2
    lo = (hole.lateral_m - half, hole.forward_m, -hole.depth_below_m)
    return _Solid(lo, (hole.lateral_m + half, hole.forward_m + hole.depth_m, 0.0), _PIT)


def _lowest_level_m(world: World) -> float:
    """Lowest visible terrain height: solids below it are hidden by the terrain."""
    low = 0.0 if world.step is None else min(0.0, world.step.height_m)
    return low if world.hole is None else min(low, -world.hole.depth_below_m)


def _window(rig: Rig, origin, solid: _Solid, low_m: float, rows_px: np.ndarray, cols_px: np.ndarray):
    """(row slice, col slice) of the sample grid that can see a finite solid; None if none can.

    The solid's visible part (above `low_m`) projects inside the bounding
    box of its projected corners when all corners are in front of the camera;
    otherwise the whole grid is returned.
    """
    full = (slice(None), slice(None))
    lo = (solid.lo[0], solid.lo[1], max(solid.lo[2], low_m))
    if not all(map(math.isfinite, lo + solid.hi)):
        return full
    corners = np.array(np.meshgrid(*zip(lo, solid.hi), indexing="ij")).reshape(3, -1)
    camera = rig.rotation_camera_from_world() @ (corners - np.asarray(origin)[:, None])
    if np.any(camera[2] <= 1e-6):
        return full
    rows = rig.row_px + rig.focal_px * camera[1] / camera[2]
    cols = rig.col_px + rig.focal_px * camera[0] / camera[2]
    r0, r1 = np.searchsorted(rows_px, [rows.min() - 1.0, rows.max() + 1.0])
    c0, c1 = np.searchsorted(cols_px, [cols.min() - 1.0, cols.max() + 1.0])
    if r0 >= r1 or c0 >= c1:
        return None
    return slice(r0, r1), slice(c0, c1)


def _slab(origin, inv_dirs, solid: _Solid):
    """Ray/box slab test: entry and exit parameters and the axis of the entry and exit faces.

    NaN (a ray exactly in a face plane) compares false and counts as a miss.
    """
    near = far = near_axis = far_axis = None
    for axis in range(3):
        lo, hi = solid.lo[axis], solid.hi[axis]
        if lo == -math.inf and hi == math.inf:
            continue
        with np.errstate(invalid="ignore", over="ignore"):
            t_lo = (lo - origin[axis]) * inv_dirs[axis]
            t_hi = (hi - origin[axis]) * inv_dirs[axis]
        a_near, a_far = np.minimum(t_lo, t_hi), np.maximum(t_lo, t_hi)
        if near is None:
            near, far = a_near, a_far
            near_axis = np.full(near.shape, axis, dtype=np.uint8)
            far_axis = near_axis.copy()
            continue
        np.copyto(near_axis, axis, where=a_near > near)
        np.maximum(near, a_near, out=near)
        np.copyto(far_axis, axis, where=a_far < far)
        np.minimum(far, a_far, out=far)
    return near, far, near_axis, far_axis


def _cut_pit(origin, dirs, near, near_axis, material, pit: _Solid) -> None:
    """Where a ray enters the ground through the hole's opening, move its hit to where it leaves the pit."""
    t = near.ravel()
    candidates = np.flatnonzero((near_axis.ravel() == 2) & np.isfinite(t) & (t > 0))
    flat_dirs = [d.ravel() for d in dirs]
    px = origin[0] + t[candidates] * flat_dirs[0][candidates]
    py = origin[1] + t[candidates] * flat_dirs[1][candidates]
    inside = (px > pit.lo[0]) & (px < pit.hi[0]) & (py > pit.lo[1]) & (py < pit.hi[1])
    idx = candidates[inside]
    if idx.size == 0:
        return
    with np.errstate(divide="ignore", over="ignore"):
        inv_sub = [1.0 / d[idx] for d in flat_dirs]
    _, exit_t, _, exit_axis = _slab(origin, inv_sub, pit)
    np.put(near, idx, exit_t)
    np.put(near_axis, idx, exit_axis)
    np.put(material, idx, pit.material)


def _cast(world: World, rig: Rig, origin, rows_px: np.ndarray, cols_px: np.ndarray, dirs) -> _Hits:
    """First hit of each ray ``origin + t * dirs``; dirs are scaled so that t is the depth along the optical axis.

    `origin` is a tuple of Python floats (so float32 rays stay float32);
    `rows_px`, `cols_px` are the sample coordinates of the (rows, cols) grid
    of `dirs`.
    """
    with np.errstate(divide="ignore", over="ignore"):  # inf for (nearly) zero components is what the slabs want
        inv_dirs = [1.0 / d for d in dirs]
    t = np.full(dirs[0].shape, np.inf, dtype=dirs[0].dtype)
    material = np.zeros(dirs[0].shape, dtype=np.uint8)
    axis = np.zeros(dirs[0].shape, dtype=np.uint8)
    low_m = _lowest_level_m(world)
    for solid in _solids(world):
        window = _window(rig, origin, solid, low_m, rows_px, cols_px)
        if window is None:
            continue
        near, far, near_axis, _ = _slab(origin, [inv[window] for inv in inv_dirs], solid)
        solid_material = np.full(near.shape, solid.material, dtype=np.uint8)
        if solid.material == _GROUND and world.hole is not None:
            _cut_pit(origin, [d[window] for d in dirs], near, near_axis, solid_material, _pit(world.hole))
        hit = (near <= far) & (near > 0) & (near < t[window])
        np.copyto(t[window], near, where=hit)
        np.copyto(material[window], solid_material, where=hit)
        np.copyto(axis[window], near_axis, where=hit)
    return _Hits(t, material, axis)


def _ray_directions(rig: Rig, rows_px: np.ndarray, cols_px: np.ndarray, dtype) -> tuple[np.ndarray, ...]:
    """World directions (X, Y, Z arrays of shape (rows, cols)) with unit component along the optical axis."""
    rotation = rig.rotation_camera_from_world()
    u = ((cols_px - rig.col_px) / rig.focal_px).astype(dtype)[None, :]
    v = ((rows_px - rig.row_px) / rig.focal_px).astype(dtype)[:, None]
    return tuple(
        (u * dtype(rotation[0, k]) + v * dtype(rotation[1, k])) + dtype(rotation[2, k]) for k in range(3)
    )


# -------------------------------------------------------------------- shading

# (base grey, texture contrast) per material; boxes get theirs from the seed.
_ALBEDO = {_GROUND: (115.0, 42.0), _STEP: (165.0, 32.0), _PIT: (80.0, 30.0)}
# Lambertian-like shade per visible normal: +X, -X, +Y, -Y, +Z, -Z.
_SHADE = np.array([0.72, 0.78, 0.6, 0.88, 1.0, 0.5], dtype=np.float32)
_WAVELENGTHS_M = (0.012, 0.8)  # range of the texture's wavelengths, log-uniform
_N_WAVES = 32
_WARP_STRAIN = 0.15  # peak stretch of each of the 2 + 2 smooth coordinate warps, breaks the sinusoids' coherence
_BLUR_PX = 0.7  # Gaussian prefilter of the texture, standard deviation in pixels


def _albedo(world: World, material: int) -> tuple[float, float]:
    if material in _ALBEDO:
        return _ALBEDO[material]
    rng = np.random.default_rng([world.texture_seed, material, 99])
    return float(rng.uniform(70.0, 190.0)), 40.0


def _waves(world: World, material: int, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Texture of one face orientation of one material, both (N, 4) float32: sinusoids and warps.

    Rows are wave vector (2, rad/m), phase (rad) and amplitude (unit total
    variance for the sinusoids, metres for the warps).
    """
    rng = np.random.default_rng([world.texture_seed, material, axis])
    low, high = np.log(_WAVELENGTHS_M)
    wavelength = np.exp(rng.uniform(low, high, _N_WAVES))
    weight = wavelength**0.15  # a little more power at long wavelengths
    amplitude = weight / np.sqrt(np.sum(weight**2) / 2)
    waves = _wave_rows(rng, wavelength, amplitude)
    warp_wavelength = rng.uniform(0.6, 1.4, 4)
    warps = _wave_rows(rng, warp_wavelength, _WARP_STRAIN * warp_wavelength / (2 * np.pi))
    return waves, warps


def _wave_rows(rng: np.random.Generator, wavelength: np.ndarray, amplitude: np.ndarray) -> np.ndarray:
    k = 2 * np.pi / wavelength
    angle = rng.uniform(0.0, np.pi, wavelength.size)
    phase = rng.uniform(0.0, 2 * np.pi, wavelength.size)
    return np.stack([k * np.cos(angle), k * np.sin(angle), phase, amplitude], -1).astype(np.float32)


def _metric(rig: Rig, axis: int, t: np.ndarray, sub_dirs) -> tuple[np.ndarray, ...]:
    """Image-space metric of a face's coordinates, scaled so that a wave (ka, kb) is attenuated by exp(-q).

    With ``J`` the Jacobian of the face coordinates (a, b) with respect to
    (col, row) in pixels, ``q = sigma^2 / 2 |J^T k|^2`` is the attenuation
    exponent of a Gaussian prefilter of ``sigma`` pixels. The filter is set
    on the pixel grid, not the sample grid, so that no texture detail is
    finer than what the pixels can hold and the pair stays consistent.
    """
    rotation = rig.rotation_camera_from_world().tolist()  # Python floats keep float32 arrays float32
    a, b = [k for k in range(3) if k != axis]
    scale = t / rig.focal_px
    jac = []
    for image_axis in (0, 1):  # d/dcol then d/drow of P = C + t D on the plane
        row = rotation[image_axis]
        slope = 1.0 / sub_dirs[axis]
        jac.append([scale * (row[c] - row[axis] * sub_dirs[c] * slope) for c in (a, b)])
    (j_ac, j_bc), (j_ar, j_br) = jac
    gain = _BLUR_PX**2 / 2
    return (
        (gain * (j_ac**2 + j_ar**2)).astype(np.float32),
        (2 * gain * (j_ac * j_bc + j_ar * j_br)).astype(np.float32),
        (gain * (j_bc**2 + j_br**2)).astype(np.float32),
    )


def _texture(waves, coord_a: np.ndarray, coord_b: np.ndarray, metric) -> np.ndarray:
    """Sum of random-phase sinusoids of warped face coordinates (metres), each prefiltered for the image.

    The coordinates are first warped by smooth sinusoids (a stretch of at
    most 30 %) so that the pattern is not periodic over the whole face. Each
    sinusoid is multiplied by the Gaussian prefilter's response at its
    image-space frequency, so the texture is band-limited in the image:
    both cameras see the same signal rather than their own aliasing, and
    far surfaces fade to their mean grey.
    """
    sinusoids, warps = waves
    m_aa, m_ab, m_bb = metric
    total = np.zeros(coord_a.shape, dtype=np.float32)
    phase = np.empty_like(total)
    term = np.empty_like(total)
    atten = np.empty_like(total)
    warped = [coord_a.copy(), coord_b.copy()]
    for i, (ka, kb, phi, amplitude) in enumerate(warps):
        np.sin(coord_a * ka + coord_b * kb + phi, out=phase)
        phase *= amplitude
        warped[i % 2] += phase
    warped_a, warped_b = warped
    for ka, kb, phi, amplitude in sinusoids:
        np.multiply(m_aa, -ka * ka, out=atten)
        np.multiply(m_ab, -ka * kb, out=term)
        atten += term
        np.multiply(m_bb, -kb * kb, out=term)
        atten += term
        # -k'Mk <= 0 for the (positive semi-definite) metric; rounding at grazing rays can flip it.
        np.minimum(atten, 0.0, out=atten)
        np.exp(atten, out=atten)
        np.multiply(warped_a, ka, out=phase)
        np.multiply(warped_b, kb, out=term)
        phase += term
        phase += phi
        np.sin(phase, out=phase)
        phase *= atten
        phase *= amplitude
        total += phase
    return total


def _radiance(world: World, rig: Rig, origin, dirs, hits: _Hits) -> np.ndarray:
    """Grey level (float32) of every sample: textured, shaded faces and a smooth sky."""
    n_materials = _BOX0 + len(world.boxes)
    key = (hits.material.astype(np.intp) * 3 + hits.axis).ravel()
    order = np.argsort(key, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=3 * n_materials))])
    flat_dirs = [d.ravel() for d in dirs]
    out = np.empty(key.size, dtype=np.float32)
    sky = order[: bounds[3]]
    norm = np.sqrt(flat_dirs[0][sky] ** 2 + flat_dirs[1][sky] ** 2 + flat_dirs[2][sky] ** 2)
    out[sky] = 175.0 + 60.0 * flat_dirs[2][sky] / norm
    t = hits.t.ravel()
    for group in range(3, 3 * n_materials):
        idx = order[bounds[group] : bounds[group + 1]]
        if idx.size == 0:
            continue
        material, axis = divmod(group, 3)
        a, b = [k for k in range(3) if k != axis]
        t_sub = t[idx]
        sub_dirs = [d[idx] for d in flat_dirs]
        coord_a = (origin[a] + t_sub * sub_dirs[a]).astype(np.float32)
        coord_b = (origin[b] + t_sub * sub_dirs[b]).astype(np.float32)
        metric = _metric(rig, axis, t_sub, sub_dirs)
        noise = _texture(_waves(world, material, axis), coord_a, coord_b, metric)
        base, contrast = _albedo(world, material)
        normal = 2 * axis + (sub_dirs[axis] > 0)  # the visible face looks back along the ray
        out[idx] = _SHADE[normal] * (base + contrast * noise)
    return out.reshape(hits.t.shape)


# ------------------------------------------------------------------- render


def _check_world_rig(world: object, rig: object) -> None:
    if not isinstance(world, World):
        raise InvalidInputError("world", "a freepath.synthetic.World", type(world).__name__)
    if not isinstance(rig, Rig):
        raise InvalidInputError("rig", "a freepath.synthetic.Rig", type(rig).__name__)


def _image(world: World, rig: Rig, camera: Camera, supersample: int, noise_grey: float, rng) -> np.ndarray:
    """Render one camera: supersample x supersample rays per pixel, averaged, then optional noise."""
    rows, cols = rig.shape
    s = supersample
    rows_px = (np.arange(rows * s) + 0.5) / s - 0.5
    cols_px = (np.arange(cols * s) + 0.5) / s - 0.5
    dirs = _ray_directions(rig, rows_px, cols_px, np.float32)
    origin = tuple(float(c) for c in rig.centre_m(camera))  # Python floats keep float32 rays float32
    hits = _cast(world, rig, origin, rows_px, cols_px, dirs)
    radiance = _radiance(world, rig, origin, dirs, hits)
    grey = radiance.reshape(rows, s, cols, s).mean(axis=(1, 3))
    if noise_grey > 0:
        grey = grey + rng.normal(0.0, noise_grey, grey.shape)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def _truth(world: World, rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact depth, disparity and labels of the left camera's pixel centres (float64 rays)."""
    rows_px = np.arange(rig.shape[0], dtype=np.float64)
    cols_px = np.arange(rig.shape[1], dtype=np.float64)
    dirs = _ray_directions(rig, rows_px, cols_px, np.float64)
    origin = tuple(float(c) for c in rig.centre_m(Camera.LEFT))
    hits = _cast(world, rig, origin, rows_px, cols_px, dirs)
    sky = ~np.isfinite(hits.t)
    with np.errstate(divide="ignore"):
        disparity = np.where(sky, 0.0, rig.focal_px * rig.baseline_m / hits.t)
    base_ground = (hits.material == _GROUND) & (hits.axis == 2)
    labels = np.full(rig.shape, Label.NOT_FREE, dtype=np.uint8)
    labels[base_ground & (hits.t <= world.max_range_m)] = Label.FREE
    labels[base_ground & (hits.t > world.max_range_m)] = Label.IGNORE
    return hits.t.astype(np.float32), disparity.astype(np.float32), labels


def render(
    world: World,
    rig: Rig,
    *,
    supersample: int = 2,
    noise_grey: float = 0.0,
    rng=None,
    index: int = 0,
    time_ns: int = 0,
) -> Frame:
    """Render a stereo frame of `world` seen by `rig`, with its exact ground truth.

    Parameters
    ----------
    world : World
        The scene.
    rig : Rig
        The stereo rig and its pose.
    supersample : int
        Rays per pixel along each axis (1 to 8), averaged: anti-aliasing.
    noise_grey : float
        Standard deviation of Gaussian noise added to each image, grey
        levels, >= 0; 0 = none.
    rng : None, int or numpy.random.Generator
        Source of the noise, used only when ``noise_grey > 0``; None = fresh
        entropy (not reproducible), an int = a seed.
    index, time_ns : int
        Stored in the frame.

    Returns
    -------
    Frame
        Images, exact disparity, depth and labels of the left camera.

    Notes
    -----
    Every ray ``C + t D`` is cast with ``D`` scaled to a unit component
    along the optical axis, so ``t`` is the depth ``z`` and the disparity is
    ``focal_px * baseline_m / t``. The scene is a union of axis-aligned
    solids (the ground ``Z <= 0`` before the step, the level beyond it, the
    boxes); the first hit is the smallest slab-test entry over the solids,
    with rays entering the ground through the hole's opening continued to
    where they leave the pit. Textures are functions of world coordinates on
    each face, so both cameras see the same surface.
    """
    _check_world_rig(world, rig)
    check_int("supersample", supersample, 1, 8)
    check_range("noise_grey", noise_grey, 0.0, 255.0)
    check_int("index", index, 0)
    check_int("time_ns", time_ns, 0)
    rng = np.random.default_rng(rng) if noise_grey > 0 else None
    left = _image(world, rig, Camera.LEFT, supersample, noise_grey, rng)
    right = _image(world, rig, Camera.RIGHT, supersample, noise_grey, rng)
    depth_m, disparity, labels = _truth(world, rig)
    return Frame(left, right, disparity, depth_m, labels, rig, int(index), int(time_ns))


def walk(
    world: World,
    rig: Rig,
    n_frames: int,
    *,
    fps: float = 30.0,
    speed_mps: float = 1.2,
    bob_amplitude_m: float = 0.03,
    step_frequency_hz: float = 1.8,
    sway_rad: float = 0.02,
    yaw_rate_rad_s: float = 0.0,
    supersample: int = 2,
    noise_grey: float = 0.0,
    rng=None,
) -> Iterator[Frame]:
    """Frames of a walk forward along Y with the bob of a head-mounted camera.

    Parameters
    ----------
    world : World
        The scene.
    rig : Rig
        The rig at time 0; its pose is the centre of the oscillations.
    n_frames : int
        Number of frames, >= 1.
    fps : float
        Frame rate, frames per second, > 0.
    speed_mps : float
        Walking speed along +Y, metres per second (>= 0).
    bob_amplitude_m : float
        Amplitude of the vertical bob, metres, in [0, rig.height_m).
    step_frequency_hz : float
        Steps per second, >= 0.
    sway_rad : float
        Amplitude of the pitch nod and of the roll sway, radians, >= 0 and
        small enough to keep pitch and roll within (-pi/2, pi/2).
    yaw_rate_rad_s : float
        Turning rate, radians per second (positive = to the right); 0 =
        straight ahead. The walk follows its heading, so a turn brings
        obstacles at the side it turns to into view. The heading must stay
        within (-pi, pi).
    supersample, noise_grey, rng
        As in :func:`render`; one generator serves the whole walk.

    Returns
    -------
    iterator of Frame
        Frame ``i`` at ``time_ns = round(i * 1e9 / fps)``.

    Notes
    -----
    With ``t = i / fps`` and ``w = 2 pi step_frequency_hz``: ``forward_m =
    forward0 + speed_mps t``, ``height_m = height0 + bob_amplitude_m sin(w
    t)`` (one bob per step), ``pitch_rad = pitch0 + sway_rad cos(w t)`` (a
    nod a quarter period out of phase with the bob) and ``roll_rad = roll0 +
    sway_rad sin(w t / 2)`` (one side-to-side sway per stride of two steps).
    With a turn, ``yaw_rad = yaw0 + yaw_rate_rad_s t`` and the position is
    the integral of ``speed_mps (sin yaw, cos yaw)``: ``lateral_m = lateral0
    + (speed_mps / rate) (cos yaw0 - cos yaw)``, ``forward_m = forward0 +
    (speed_mps / rate) (sin yaw - sin yaw0)``. Collisions are not checked.
    """
    _check_world_rig(world, rig)
    check_int("n_frames", n_frames, 1)
    check_range("fps", fps, 0.0, math.inf, low_open=True, high_open=True)
    check_range("speed_mps", speed_mps, 0.0, math.inf, high_open=True)
    check_range("bob_amplitude_m", bob_amplitude_m, 0.0, rig.height_m, high_open=True)
    check_range("step_frequency_hz", step_frequency_hz, 0.0, math.inf, high_open=True)
    sway_limit = math.pi / 2 - max(abs(rig.pitch_rad), abs(rig.roll_rad))
    check_range("sway_rad", sway_rad, 0.0, sway_limit, high_open=True)
    check_range("yaw_rate_rad_s", yaw_rate_rad_s, -math.inf, math.inf, low_open=True, high_open=True)
    end_yaw = rig.yaw_rad + yaw_rate_rad_s * (n_frames - 1) / fps
    if not -math.pi < end_yaw < math.pi:
        raise InvalidParameterError("yaw_rate_rad_s", "a rate keeping the heading within (-pi, pi) over the walk",
                                    yaw_rate_rad_s)
    check_int("supersample", supersample, 1, 8)
    check_range("noise_grey", noise_grey, 0.0, 255.0)
    rng = np.random.default_rng(rng) if noise_grey > 0 else None
    motion = (fps, speed_mps, bob_amplitude_m, step_frequency_hz, sway_rad, yaw_rate_rad_s)
    return _walk(world, rig, n_frames, motion, supersample, noise_grey, rng)


def _walk(world: World, rig: Rig, n_frames: int, motion, supersample: int, noise_grey: float, rng) -> Iterator[Frame]:
    fps, speed_mps, bob_m, step_hz, sway_rad, yaw_rate = motion
    for index in range(n_frames):
        t_s = index / fps
        phase = 2 * math.pi * step_hz * t_s
        lateral_m, forward_m, yaw_rad = _walked(rig, speed_mps, yaw_rate, t_s)
        pose = replace(
            rig,
            forward_m=forward_m,
            lateral_m=lateral_m,
            yaw_rad=yaw_rad,
            height_m=rig.height_m + bob_m * math.sin(phase),
            pitch_rad=rig.pitch_rad + sway_rad * math.cos(phase),
            roll_rad=rig.roll_rad + sway_rad * math.sin(phase / 2),
        )
        yield render(
            world,
            pose,
            supersample=supersample,
            noise_grey=noise_grey,
            rng=rng,
            index=index,
            time_ns=int(round(index * 1e9 / fps)),
        )


def _walked(rig: Rig, speed_mps: float, yaw_rate: float, t_s: float) -> tuple[float, float, float]:
    """Lateral and forward position (metres) and heading (radians) after `t_s` seconds of the walk."""
    if yaw_rate == 0.0:  # straight on, exactly as a walk without turning
        if rig.yaw_rad == 0.0:
            return rig.lateral_m, rig.forward_m + speed_mps * t_s, 0.0
        distance = speed_mps * t_s
        return (rig.lateral_m + distance * math.sin(rig.yaw_rad), rig.forward_m + distance * math.cos(rig.yaw_rad),
                rig.yaw_rad)
    yaw = rig.yaw_rad + yaw_rate * t_s
    radius = speed_mps / yaw_rate
    return (rig.lateral_m + radius * (math.cos(rig.yaw_rad) - math.cos(yaw)),
            rig.forward_m + radius * (math.sin(yaw) - math.sin(rig.yaw_rad)), yaw)

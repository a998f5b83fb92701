"""Stereo rectification and dense disparity.

Two stages turn a raw stereo pair into the disparity map the free-path
detectors read:

* rectification, computed once from a :class:`StereoCalibration`
  (:func:`rectification_maps`) and applied to every frame (:func:`rectify`);
* disparity, :func:`compute_disparity`: OpenCV semi-global matching followed by
  a left-right consistency check, occlusion filling along the rows and a 5 x 5
  median (:attr:`DisparitySetting.FILTERED`, the default), or the matcher
  alone with every filter off (:attr:`DisparitySetting.RAW`,
  :meth:`StereoParams.raw`): the noisy maps the papers detect on.
  :func:`plain_sgbm_disparity` is one plain SGBM computation, the reference
  the benchmarks time against and the quality tests compare with;
* presets, :class:`StereoPreset` and :func:`preset_params`: FULL matches at
  the image's size; FAST matches the pair reduced to the papers' 240 rows
  (:func:`reduce_pair`), about 0.4-0.5 of one full-size SGBM at 640 x 480
  against 2.8 for FULL (benchmarks/fast_quality.py), and :func:`upsample_disparity`
  brings its map back to full size.

Disparity maps are (H, W) float32 arrays in pixels with NaN = invalid; the
left image is the reference, so left pixel ``(row, col)`` matches right pixel
``(row, col - d)``.

References
----------
.. [1] H. Hirschmueller, "Stereo processing by semiglobal matching and mutual
   information", IEEE TPAMI 30(2), 2008.
.. [2] K. He, J. Sun, X. Tang, "Guided image filtering", IEEE TPAMI 35(6), 2013.
.. [3] D. Scharstein, R. Szeliski, "A taxonomy and evaluation of dense
   two-frame stereo correspondence algorithms", IJCV 47, 2002.
"""

from __future__ import annotations

import enum
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np

from freepath._checks import as_disparity, as_image, as_real_array, check_bool, check_int, check_range, check_same_shape, describe
from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError

__all__ = [
    "FAST_ROWS",
    "DisparitySetting",
    "Matcher",
    "RectificationMaps",
    "SgbmMode",
    "StereoCalibration",
    "StereoParams",
    "StereoPreset",
    "bad_pixel_fraction",
    "compute_disparity",
    "plain_sgbm_disparity",
    "preset_params",
    "rectification_maps",
    "rectify",
    "reduce_pair",
    "reduced_shape",
    "upsample_disparity",
]

# OpenCV matchers return fixed-point disparities with 4 fractional bits.
_DISP_SCALE = 16
# Distortion vector lengths OpenCV accepts.
_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
_REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


# --------------------------------------------------------------------------
# Rectification
# --------------------------------------------------------------------------


def _camera_matrix(name: str, value: object) -> np.ndarray:
    matrix = as_real_array(name, value, (3, 3))
    if not (matrix[0, 0] > 0 and matrix[1, 1] > 0 and np.allclose(matrix[2], (0.0, 0.0, 1.0))):
        expected = "a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
        raise InvalidInputError(name, expected, f"{matrix.tolist()}")
    return matrix


def _distortion(name: str, value: object) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim == 2 and 1 in array.shape:
        array = array.reshape(-1)  # OpenCV files store (1, n) or (n, 1)
    if array.ndim != 1 or array.size not in _DISTORTION_LENGTHS:
        raise InvalidInputError(name, f"a (n,) distortion vector with n in {_DISTORTION_LENGTHS}", describe(array))
    return as_real_array(name, array, array.shape)


def _rotation(name: str, value: object) -> np.ndarray:
    matrix = as_real_array(name, value, (3, 3))
    if not (np.allclose(matrix.T @ matrix, np.eye(3), atol=1e-6) and np.linalg.det(matrix) > 0):
        raise InvalidInputError(name, "a rotation matrix (orthonormal, determinant +1)", f"{matrix.tolist()}")
    return matrix


def _translation(name: str, value: object) -> np.ndarray:
    array = np.asarray(value)
    if array.shape == (3, 1):
        array = array.reshape(3)
    vector = as_real_array(name, array, (3,))
    if not np.linalg.norm(vector) > 0:
        raise InvalidInputError(name, "a non-zero translation (the baseline)", f"{vector.tolist()}")
    return vector


def _image_shape(value: object) -> tuple[int, int]:
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in value)
    if not ok:
        raise InvalidParameterError("image_shape", "a (rows, cols) pair of positive integers", value)
    return (int(value[0]), int(value[1]))


_RECTIFICATION_SHAPES = {"R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Intrinsics and extrinsics of a stereo pair, and its rectification.

    Parameters
    ----------
    K1, K2 : (3, 3) float ndarray
        Camera matrices of the left and right camera, pixels.
    D1, D2 : (n,) float ndarray
        Distortion coefficients in OpenCV's order, n in {0, 4, 5, 8, 12, 14}.
    R : (3, 3) float ndarray
        Rotation from the left to the right camera frame
        (``x_right = R @ x_left + T``), as returned by ``cv2.stereoCalibrate``.
    T : (3,) float ndarray
        Translation from the left to the right camera frame, in metres (or any
        unit: the baseline is ``|T|`` in that unit). About ``(-b, 0, 0)`` for a
        horizontal rig with the right camera at the right.
    image_shape : (int, int)
        ``(rows, cols)`` of the calibrated images.
    R1, R2, P1, P2, Q : float ndarray, optional
        A precomputed rectification: rotations (3, 3), projections (3, 4) and
        the disparity-to-depth matrix (4, 4). Give all five or none; when
        absent they are computed with ``cv2.stereoRectify`` (zero disparity at
        infinity, ``alpha = 0``: only valid pixels are kept).

    Raises
    ------
    InvalidInputError
        An array has the wrong shape, is not finite, or is not what its name
        says (e.g. ``R`` not a rotation).
    InvalidParameterError
        `image_shape` is not two positive integers, or only some of the
        rectification matrices are given.

    Notes
    -----
    Build a changed rig with the constructor, not ``dataclasses.replace``:
    replace would pass the old R1, R2, P1, P2, Q on as precomputed.
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_shape: tuple[int, int]
    R1: np.ndarray | None = None
    R2: np.ndarray | None = None
    P1: np.ndarray | None = None
    P2: np.ndarray | None = None
    Q: np.ndarray | None = None
    _precomputed: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        store = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen dataclass)
        store("K1", _camera_matrix("K1", self.K1))
        store("K2", _camera_matrix("K2", self.K2))
        store("D1", _distortion("D1", self.D1))
        store("D2", _distortion("D2", self.D2))
        store("R", _rotation("R", self.R))
        store("T", _translation("T", self.T))
        store("image_shape", _image_shape(self.image_shape))
        given = [name for name in _RECTIFICATION_SHAPES if getattr(self, name) is not None]
        if given and len(given) != len(_RECTIFICATION_SHAPES):
            raise InvalidParameterError("R1, R2, P1, P2, Q", "all five given or none", f"only {', '.join(given)}")
        if given:
            for name, shape in _RECTIFICATION_SHAPES.items():
                store(name, as_real_array(name, getattr(self, name), shape))
            store("_precomputed", True)
        else:
            for name, matrix in zip(_RECTIFICATION_SHAPES, _stereo_rectify(self, alpha=0.0)):
                store(name, matrix)

    @property
    def baseline_m(self) -> float:
        """Baseline ``|T|``, in the unit of `T` (metres by convention)."""
        return float(np.linalg.norm(self.T))

    @property
    def focal_px(self) -> float:
        """Focal length of the rectified images, ``P1[0, 0]``, pixels."""
        return float(self.P1[0, 0])


def _stereo_rectify(calibration: StereoCalibration, *, alpha: float) -> tuple[np.ndarray, ...]:
    """R1, R2, P1, P2, Q of ``cv2.stereoRectify`` with zero disparity at infinity."""
    rows, cols = calibration.image_shape
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
        calibration.K1, calibration.D1, calibration.K2, calibration.D2, (cols, rows),
        calibration.R, calibration.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )
    out = tuple(np.array(m, dtype=np.float64) for m in (r1, r2, p1, p2, q))
    for matrix in out:
        matrix.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class RectificationMaps:
    """Look-up maps of ``cv2.remap`` for both cameras, fixed-point form.

    Parameters
    ----------
    left_map1, right_map1 : (H, W, 2) int16 ndarray
        Integer source (column, row) of every rectified pixel (CV_16SC2).
    left_map2, right_map2 : (H, W) uint16 ndarray
        Index of the sub-pixel interpolation weights (``cv2.INTER_TAB_SIZE``
        steps of 1/32 px along each axis).
    """

    left_map1: np.ndarray
    left_map2: np.ndarray
    right_map1: np.ndarray
    right_map2: np.ndarray

    def __post_init__(self) -> None:
        shape = np.asarray(self.left_map1).shape[:2]
        for side in ("left", "right"):
            map1 = np.asarray(getattr(self, f"{side}_map1"))
            map2 = np.asarray(getattr(self, f"{side}_map2"))
            if map1.dtype != np.int16 or map1.shape != (*shape, 2) or min(shape, default=0) < 1:
                expected = f"a non-empty (H, W, 2) int16 map, (H, W) = {shape}"
                raise InvalidInputError(f"{side}_map1", expected, describe(map1))
            if map2.dtype != np.uint16 or map2.shape != shape:
                raise InvalidInputError(f"{side}_map2", f"a (H, W) uint16 map with (H, W) = {shape}", describe(map2))

    @property
    def image_shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the images the maps apply to (and produce)."""
        return tuple(self.left_map1.shape[:2])


def rectification_maps(calibration: StereoCalibration, *, alpha: float = 0.0) -> RectificationMaps:
    """Compute the rectification look-up maps once for a calibrated rig.

    Parameters
    ----------
    calibration : StereoCalibration
        The rig. Its R1, R2, P1, P2 are used as they are when `alpha` is 0.
    alpha : float
        Free scaling of ``cv2.stereoRectify`` in [0, 1]: 0 zooms so that every
        rectified pixel is valid, 1 keeps every source pixel (black borders).
        A value other than 0 recomputes the rectification, so it is refused
        for a calibration given with precomputed matrices.

    Returns
    -------
    RectificationMaps
        Maps in the fast fixed-point CV_16SC2 form, of the calibration's
        image shape.

    Raises
    ------
    InvalidParameterError
        `calibration` is not a StereoCalibration, `alpha` is outside [0, 1],
        or `alpha` is not 0 for a precomputed rectification.
    """
    if not isinstance(calibration, StereoCalibration):
        raise InvalidParameterError("calibration", "a StereoCalibration", type(calibration).__name__)
    check_range("alpha", alpha, 0.0, 1.0)
    if alpha == 0.0:
        r1, r2, p1, p2 = calibration.R1, calibration.R2, calibration.P1, calibration.P2
    elif calibration._precomputed:
        raise InvalidParameterError("alpha", "0.0 for a calibration given with precomputed R1, R2, P1, P2, Q", alpha)
    else:
        r1, r2, p1, p2, _ = _stereo_rectify(calibration, alpha=float(alpha))
    rows, cols = calibration.image_shape
    left = cv2.initUndistortRectifyMap(calibration.K1, calibration.D1, r1, p1, (cols, rows), cv2.CV_16SC2)
    right = cv2.initUndistortRectifyMap(calibration.K2, calibration.D2, r2, p2, (cols, rows), cv2.CV_16SC2)
    return RectificationMaps(left[0], left[1], right[0], right[1])


def _check_remap_image(name: str, image: object, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise InvalidInputError(name, "a (H, W) or (H, W, C) image with C in {1, 3, 4}", describe(array))
    if array.dtype.type not in _REMAP_DTYPES:
        raise InvalidInputError(name, "dtype uint8, uint16, int16, float32 or float64", describe(array))
    if array.shape[:2] != shape:
        raise InvalidInputError(name, f"the calibrated image size (rows, cols) = {shape}", f"{array.shape[:2]}")
    return np.ascontiguousarray(array)


def rectify(maps: RectificationMaps, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectify one stereo frame with precomputed maps.

    Parameters
    ----------
    maps : RectificationMaps
        From :func:`rectification_maps`.
    left, right : (H, W) or (H, W, C) ndarray
        Raw images of the calibrated size, grey or colour, dtype uint8,
        uint16, int16, float32 or float64.

    Returns
    -------
    left_rect, right_rect : ndarray
        Rectified images, same shape and dtype as the inputs (bilinear
        interpolation, black outside the source image).

    Raises
    ------
    InvalidInputError
        An image is not an image, or its size differs from the calibration's.
    """
    if not isinstance(maps, RectificationMaps):
        raise InvalidParameterError("maps", "a RectificationMaps", type(maps).__name__)
    left_img = _check_remap_image("left", left, maps.image_shape)
    right_img = _check_remap_image("right", right, maps.image_shape)
    left_rect = cv2.remap(left_img, maps.left_map1, maps.left_map2, cv2.INTER_LINEAR)
    right_rect = cv2.remap(right_img, maps.right_map1, maps.right_map2, cv2.INTER_LINEAR)
    return left_rect.reshape(left_img.shape), right_rect.reshape(right_img.shape)


# --------------------------------------------------------------------------
# Disparity
# --------------------------------------------------------------------------


class Matcher(enum.Enum):
    """OpenCV block matcher behind :func:`compute_disparity`."""

    SGBM = "sgbm"  #: semi-global block matching (Hirschmueller 2008)
    BM = "bm"  #: local block matching (faster, sparser)


class SgbmMode(enum.Enum):
    """Cost aggregation of ``cv2.StereoSGBM`` (ignored by the BM matcher)."""

    SGBM = cv2.STEREO_SGBM_MODE_SGBM  #: 5 paths, single pass
    HH = cv2.STEREO_SGBM_MODE_HH  #: full 8 paths (Hirschmueller), slow and memory hungry
    SGBM_3WAY = cv2.STEREO_SGBM_MODE_SGBM_3WAY  #: 3 paths, fastest


class DisparitySetting(enum.Enum):
    """The named disparity settings of :meth:`StereoParams.of` (``--disparity`` of the workbench)."""

    #: The defaults of :class:`StereoParams`: padded matching, left-right check, hole filling, 5 x 5 median.
    FILTERED = "filtered"
    #: The matcher alone (:meth:`StereoParams.raw`): the noisy maps of the papers, before their denoising.
    RAW = "raw"


# What RAW turns off: every stage of ours after the matcher, and the matcher's own
# post-filters (uniqueness test, speckle removal; its left-right check is already off).
_RAW_FIELDS = dict(
    pad_border=False, left_right_check=False, fill_holes=False, median_size=1, guided_radius_px=0,
    uniqueness_ratio=0, speckle_window_size=0,
)


@dataclass(frozen=True)
class StereoParams:
    """Settings of :func:`compute_disparity`.

    The defaults were tuned on Middlebury Aloe and Motorcycle (see
    docs/methods/stereo.md): they cut the fraction of pixels wrong by more
    than 2 px to a fifth (Aloe) and to less than half (Motorcycle) of plain
    SGBM's, at about 2.8 times its time at 640 x 480 (two matcher runs, one on
    a padded pair, plus about 0.15 of one run for the refinements).

    Parameters
    ----------
    matcher : Matcher
        SGBM (default) or BM.
    num_disparities : int
        Disparity search range, pixels; a positive multiple of 16. Disparities
        lie in ``[min_disparity, min_disparity + num_disparities)``.
    block_size : int
        Matching window side, pixels; odd, in [1, 255] for SGBM, [5, 255] for BM.
    min_disparity : int
        Smallest disparity searched, pixels, >= 0.
    p1, p2 : int or None
        SGBM smoothness penalties for disparity changes of 1 px and of more
        than 1 px between neighbours; None gives ``8 * bs**2`` and
        ``32 * bs**2`` (one grey channel). ``p2 > p1`` is required.
    uniqueness_ratio : int
        Percent by which the best cost must beat the second best, in [0, 100].
    speckle_window_size : int
        Largest connected blob (pixels) removed as speckle; 0 disables.
    speckle_range : int
        Largest disparity step, pixels, inside one speckle blob, >= 0.
    disp12_max_diff : int
        OpenCV's internal left-right check, pixels; -1 disables it (the
        default, as `left_right_check` does it explicitly).
    pre_filter_cap : int
        Clip of the prefiltered (x-Sobel) image, in [1, 63].
    mode : SgbmMode
        SGBM aggregation; SGBM_3WAY (default) is the fastest and, on the tuning
        data, within 0.002 of HH's bad-pixel fraction at an eighth of its time.
    pad_border : bool
        Pad the pair on the left with ``min_disparity + num_disparities``
        replicated columns before matching the left image, so that the
        matcher also sees the left border (whose matches lie in the right
        image, within reach of the search range, or in the padding, where the
        left-right check rejects them). False leaves that border NaN, unless
        hole-filled.
    left_right_check : bool
        Keep a left pixel only if the right image's disparity at its match
        agrees within `lr_tolerance_px`. Costs a second, unpadded matcher
        run; the few left pixels whose match falls on the right image's blind
        right border (its last ``min_disparity + num_disparities`` columns)
        cannot be checked and are kept.
    lr_tolerance_px : float
        Tolerance of the left-right check, pixels, >= 0.
    fill_holes : bool
        Fill invalid pixels along their row with the smaller (background) of
        the nearest valid disparities to the left and right.
    median_size : int
        Side of the median filter applied last, 1 (off), 3 or 5.
    guided_radius_px : int
        Radius of an edge-aware guided filter of the disparity, guided by the
        left image [2]_; 0 (default) disables it. It smooths surfaces but
        blurs depth edges, raising the >2 px error on the tuning data, so it is
        off by default.
    guided_eps : float
        Regularisation of the guided filter, in squared intensity with the
        image scaled to [0, 1], > 0.
    """

    matcher: Matcher = Matcher.SGBM
    num_disparities: int = 128
    block_size: int = 5
    min_disparity: int = 0
    p1: int | None = None
    p2: int | None = None
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = -1
    pre_filter_cap: int = 63
    mode: SgbmMode = SgbmMode.SGBM_3WAY
    pad_border: bool = True
    left_right_check: bool = True
    lr_tolerance_px: float = 1.0
    fill_holes: bool = True
    median_size: int = 5
    guided_radius_px: int = 0
    guided_eps: float = 1e-3

    def __post_init__(self) -> None:
        if not isinstance(self.matcher, Matcher):
            raise InvalidParameterError("matcher", f"a Matcher ({', '.join(m.name for m in Matcher)})", self.matcher)
        if not isinstance(self.mode, SgbmMode):
            raise InvalidParameterError("mode", f"an SgbmMode ({', '.join(m.name for m in SgbmMode)})", self.mode)
        check_int("num_disparities", self.num_disparities, 16)
        if self.num_disparities % 16:
            raise InvalidParameterError("num_disparities", "a positive multiple of 16", self.num_disparities)
        low = 5 if self.matcher is Matcher.BM else 1
        check_int("block_size", self.block_size, low, 255)
        if self.block_size % 2 == 0:
            raise InvalidParameterError("block_size", f"an odd integer in [{low}, 255]", self.block_size)
        check_int("min_disparity", self.min_disparity, 0)
        self._check_penalties()
        check_int("uniqueness_ratio", self.uniqueness_ratio, 0, 100)
        check_int("speckle_window_size", self.speckle_window_size, 0)
        check_int("speckle_range", self.speckle_range, 0)
        check_int("disp12_max_diff", self.disp12_max_diff, -1)
        check_int("pre_filter_cap", self.pre_filter_cap, 1, 63)
        for name in ("pad_border", "left_right_check", "fill_holes"):
            check_bool(name, getattr(self, name))
        check_range("lr_tolerance_px", self.lr_tolerance_px, 0.0)
        check_int("median_size", self.median_size, 1, 5)
        if self.median_size % 2 == 0:
            raise InvalidParameterError("median_size", "1 (off), 3 or 5", self.median_size)
        check_int("guided_radius_px", self.guided_radius_px, 0)
        check_range("guided_eps", self.guided_eps, 0.0, low_open=True)

    @classmethod
    def raw(cls, **fields: object) -> StereoParams:
        """The papers' setting: one run of the matcher, with no filter of its output.

        Parameters
        ----------
        **fields
            Any other fields (``matcher``, ``num_disparities``, ``block_size``...);
            the filters cannot be switched back on here.

        Returns
        -------
        StereoParams
            `fields` over the defaults, with ``pad_border``, ``left_right_check``
            and ``fill_holes`` False, ``median_size`` 1, ``guided_radius_px``,
            ``uniqueness_ratio`` and ``speckle_window_size`` 0.

        Raises
        ------
        InvalidParameterError
            Naming a filter field given in `fields`, or a value the settings refuse.

        Notes
        -----
        Ortigosa et al. detect on dense dynamic-programming disparity maps
        (Birchfield & Tomasi 1999) as the matcher gives them: matching errors,
        untextured and occluded "flat black zones" included (Ortigosa et al.
        2010, Sect. 2; Ortigosa & Morillas 2014, Sect. 3). Their denoising
        (section 5.2, :mod:`freepath.denoise`) removes those pixels, and
        Table 1 compares detection on the maps with noise against the denoised
        ones. Here the matcher's unmatched pixels are NaN (invalid), not 0;
        the left border it cannot see (``min_disparity + num_disparities``
        columns) stays NaN; the pre-filter of the images (`pre_filter_cap`)
        is part of the matcher and kept.
        """
        given = sorted(set(fields) & set(_RAW_FIELDS))
        if given:
            expected = "no filter setting in StereoParams.raw (it turns them all off)"
            raise InvalidParameterError(given[0], expected, fields[given[0]])
        return cls(**{**fields, **_RAW_FIELDS})

    @classmethod
    def of(cls, setting: DisparitySetting, **fields: object) -> StereoParams:
        """The settings of a named :class:`DisparitySetting` with `fields` (``matcher``, ``num_disparities``...).

        ``FILTERED`` is ``StereoParams(**fields)``, ``RAW`` is :meth:`raw`.

        Raises
        ------
        InvalidParameterError
            `setting` is not a DisparitySetting, or a value the settings refuse.
        """
        if not isinstance(setting, DisparitySetting):
            raise InvalidParameterError(
                "setting", f"a DisparitySetting ({', '.join(m.value for m in DisparitySetting)})", setting
            )
        return cls.raw(**fields) if setting is DisparitySetting.RAW else cls(**fields)

    def _check_penalties(self) -> None:
        for name in ("p1", "p2"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), 0)
        p1, p2 = self.penalties
        if p2 <= p1:
            raise InvalidParameterError("p2", f"an integer greater than p1 = {p1}", p2)

    @property
    def penalties(self) -> tuple[int, int]:
        """SGBM penalties ``(P1, P2)`` with the None defaults resolved."""
        area = self.block_size**2
        p1 = 8 * area if self.p1 is None else int(self.p1)
        p2 = 32 * area if self.p2 is None else int(self.p2)
        return p1, p2

    @property
    def max_disparity(self) -> int:
        """One past the largest disparity searched, pixels."""
        return self.min_disparity + self.num_disparities


def _check_pair(left: object, right: object, params: StereoParams) -> tuple[np.ndarray, np.ndarray]:
    """Grey uint8 images of one shape, large enough for the search range."""
    left_grey = as_image(left, name="left")
    right_grey = as_image(right, name="right")
    check_same_shape(left_grey, right_grey, names=("left", "right"))
    rows, cols = left_grey.shape
    min_cols = params.max_disparity + params.block_size
    if cols < min_cols:
        raise InvalidInputError(
            "left",
            f"at least min_disparity + num_disparities + block_size = {min_cols} columns",
            f"{cols} columns",
        )
    if rows <= params.block_size:
        raise InvalidInputError("left", f"more than block_size = {params.block_size} rows", f"{rows} rows")
    return left_grey, right_grey


def _create_matcher(params: StereoParams) -> cv2.StereoMatcher:
    if params.matcher is Matcher.BM:
        matcher = cv2.StereoBM_create(params.num_disparities, params.block_size)
        matcher.setMinDisparity(params.min_disparity)
        matcher.setUniquenessRatio(params.uniqueness_ratio)
        matcher.setSpeckleWindowSize(params.speckle_window_size)
        matcher.setSpeckleRange(params.speckle_range)
        matcher.setDisp12MaxDiff(params.disp12_max_diff)
        matcher.setPreFilterCap(params.pre_filter_cap)
        return matcher
    p1, p2 = params.penalties
    return cv2.StereoSGBM_create(
        minDisparity=params.min_disparity, numDisparities=params.num_disparities, blockSize=params.block_size,
        P1=p1, P2=p2, disp12MaxDiff=params.disp12_max_diff, preFilterCap=params.pre_filter_cap,
        uniquenessRatio=params.uniqueness_ratio, speckleWindowSize=params.speckle_window_size,
        speckleRange=params.speckle_range, mode=params.mode.value,
    )


def _to_pixels(raw: np.ndarray, min_disparity: int) -> np.ndarray:
    """Fixed-point matcher output to float32 pixels, NaN = invalid.

    OpenCV marks invalid pixels with ``(min_disparity - 1) * 16``.
    """
    disparity = raw.astype(np.float32) * np.float32(1.0 / _DISP_SCALE)
    disparity[raw < min_disparity * _DISP_SCALE] = np.nan
    return disparity


def _match(matcher: cv2.StereoMatcher, reference: np.ndarray, other: np.ndarray, *, pad: int) -> np.ndarray:
    """Disparity of `reference` against `other`, optionally left-padded by `pad` columns."""
    if pad:
        reference = cv2.copyMakeBorder(reference, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        other = cv2.copyMakeBorder(other, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(reference, other)
    return raw[:, pad:]


def _right_disparity(matcher: cv2.StereoMatcher, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Raw disparity of the right image, by matching the mirrored pair.

    Mirroring swaps the roles: right pixel ``col_r`` matching left
    ``col_r + d`` becomes mirrored pixel ``W-1-col_r`` matching ``W-1-col_r - d``,
    the ordinary left-reference convention. (Headless OpenCV has no
    ``createRightMatcher``.) Not padded: the blind right border costs less
    to leave unchecked than to match.
    """
    mirrored = matcher.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
    return mirrored[:, ::-1]


def _left_right_check(
    left_disp: np.ndarray, right_disp: np.ndarray, *, tolerance_px: float, blind_from_col: int
) -> np.ndarray:
    """Invalidate left pixels whose match in the right map disagrees.

    Keeps ``d_L(r, c)`` when ``|d_L(r, c) - d_R(r, round(c - d_L(r, c)))| <= tolerance``;
    matches outside the right image or on an invalid right pixel fail, except
    in the right map's blind columns ``>= blind_from_col``, where they pass
    unchecked.
    """
    rows, cols = left_disp.shape
    valid = np.isfinite(left_disp)
    match_col = np.rint(np.arange(cols, dtype=np.float32)[None, :] - np.where(valid, left_disp, np.float32(0.0)))
    match_col = match_col.astype(np.int32)
    # Flat indices into the right map plus one NaN sentinel for "outside".
    flat = match_col + (np.arange(rows, dtype=np.int32) * cols)[:, None]
    flat[match_col < 0] = rows * cols
    right_ext = np.append(right_disp.ravel(), np.float32(np.nan))
    with np.errstate(invalid="ignore"):
        agree = np.abs(left_disp - right_ext[flat]) <= tolerance_px
    agree |= valid & (match_col >= blind_from_col)
    return np.where(agree, left_disp, np.float32(np.nan))


def _fill_holes(disparity: np.ndarray) -> np.ndarray:
    """Fill NaN pixels with the smaller of the nearest valid row neighbours.

    An occluded pixel belongs to the background, which has the smaller
    disparity; rows without a valid pixel stay NaN.
    """
    valid = np.isfinite(disparity)
    if valid.all():
        return disparity
    rows, cols = disparity.shape
    size = rows * cols
    flat = np.arange(size, dtype=np.int32).reshape(rows, cols)
    # Running max/min of the flat index of valid pixels gives, per pixel, the
    # nearest valid one to its left/right in the same row; -1 and `size` point
    # at an inf sentinel when there is none.
    nearest_left = np.maximum.accumulate(np.where(valid, flat, -1), axis=1)
    nearest_right = np.minimum.accumulate(np.where(valid, flat, size)[:, ::-1], axis=1)[:, ::-1]
    values = np.append(disparity.ravel(), np.float32(np.inf))
    fill = np.minimum(values[nearest_left], values[nearest_right])
    fill[np.isinf(fill)] = np.nan
    return np.where(valid, disparity, fill)


def _filter_keeping_holes(disparity: np.ndarray, apply, *, background: float) -> np.ndarray:
    """Apply a filter that needs a complete map; pixels invalid before stay NaN.

    Rows without any valid pixel enter the filter as `background` (the
    smallest disparity searched), so that a median stays in the searched range.
    """
    holes = np.isnan(disparity)
    filled = _fill_holes(disparity) if holes.any() else disparity
    still_empty = np.isnan(filled)
    filtered = apply(np.where(still_empty, np.float32(background), filled).astype(np.float32))
    filtered[holes] = np.nan
    return filtered


def _guided_filter(guide: np.ndarray, disparity: np.ndarray, *, radius: int, eps: float) -> np.ndarray:
    """He et al.'s grey-guided filter of `disparity` with box windows of side 2r+1.

    Notes
    -----
    In each window ``w_k``, ``q = a_k I + b_k`` with
    ``a_k = cov_k(I, p) / (var_k(I) + eps)`` and ``b_k = mean_k(p) - a_k mean_k(I)``;
    the output averages ``a`` and ``b`` over the windows covering a pixel.
    """
    image = guide.astype(np.float32) * np.float32(1.0 / 255.0)
    size = (2 * radius + 1, 2 * radius + 1)
    box = lambda x: cv2.boxFilter(x, cv2.CV_32F, size, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    mean_i, mean_p = box(image), box(disparity)
    a = (box(image * disparity) - mean_i * mean_p) / (box(image * image) - mean_i * mean_i + np.float32(eps))
    b = mean_p - a * mean_i
    return box(a) * image + box(b)


def _refine(disparity: np.ndarray, guide: np.ndarray, params: StereoParams) -> np.ndarray:
    """Hole filling, median and guided filter, as switched on in `params`."""
    if params.fill_holes:
        disparity = _fill_holes(disparity)
    if params.median_size > 1:
        median = lambda d: cv2.medianBlur(d, params.median_size)  # noqa: E731
        disparity = _filter_keeping_holes(disparity, median, background=params.min_disparity)
    if params.guided_radius_px > 0:
        guided = lambda d: _guided_filter(guide, d, radius=params.guided_radius_px, eps=params.guided_eps)  # noqa: E731
        disparity = _filter_keeping_holes(disparity, guided, background=params.min_disparity)
        # The filter may overshoot the searched range; keep the contract.
        top = np.float32(params.max_disparity - 1.0 / _DISP_SCALE)
        disparity = np.clip(disparity, np.float32(params.min_disparity), top)
    return disparity


def _warn_if_empty(stage: str, disparity: np.ndarray) -> None:
    if not np.isfinite(disparity).any():
        warnings.warn(
            f"{stage}: no pixel could be matched (textureless or too small images); the disparity is NaN everywhere",
            FreepathWarning,
            stacklevel=3,
        )


def compute_disparity(left: np.ndarray, right: np.ndarray, *, params: StereoParams | None = None) -> np.ndarray:
    """Dense disparity of a rectified pair, refined for accuracy.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) ndarray
        Rectified grey or BGR images of one shape, dtype uint8 (or uint16,
        or float in [0, 1]; see ``as_image``). The left image is the reference.
    params : StereoParams, optional
        Matcher and refinement settings; None gives the defaults.

    Returns
    -------
    disparity : (H, W) float32 ndarray, pixels; NaN = invalid
        Left-image disparity in ``[min_disparity, min_disparity + num_disparities)``,
        at 1/16 px resolution (SGBM's parabolic sub-pixel fit).

    Raises
    ------
    InvalidInputError
        An image is empty, of an unsupported dtype or shape, the two shapes
        differ, or the images have fewer than
        ``min_disparity + num_disparities + block_size`` columns or no more
        than ``block_size`` rows.
    InvalidParameterError
        `params` is not a StereoParams.

    Warns
    -----
    FreepathWarning
        When no pixel could be matched (the result is NaN everywhere).

    Notes
    -----
    The default pipeline (:attr:`DisparitySetting.FILTERED`; with
    :meth:`StereoParams.raw` only step 1, unpadded, without the matcher's
    uniqueness test and speckle filter):

    1. SGBM [1]_ on the pair, left-padded (`pad_border`) so the left border
       is matched too;
    2. the right image's disparity ``d_R`` from the mirrored pair, and the
       left-right check ``|d_L(c) - d_R(c - d_L(c))| <= 1`` px [3]_, which
       removes occluded and mismatched pixels (matches on the right map's
       blind right border are kept unchecked);
    3. occlusion filling: an invalid pixel takes
       ``min(d(nearest valid to the left), d(nearest valid to the right))``
       in its row, the background side;
    4. a 5 x 5 median, which removes the streaks of step 3 and isolated
       outliers while keeping depth steps.

    Pixels the matcher cannot see (with ``pad_border=False``, the left
    border of width ``min_disparity + num_disparities``) are NaN unless
    hole-filled.
    """
    params = _check_params(params)
    left_grey, right_grey = _check_pair(left, right, params)
    matcher = _create_matcher(params)
    pad = params.max_disparity if params.pad_border else 0
    disparity = _to_pixels(_match(matcher, left_grey, right_grey, pad=pad), params.min_disparity)
    if params.left_right_check:
        right_disp = _to_pixels(_right_disparity(matcher, left_grey, right_grey), params.min_disparity)
        blind_from_col = left_grey.shape[1] - params.max_disparity
        disparity = _left_right_check(
            disparity, right_disp, tolerance_px=params.lr_tolerance_px, blind_from_col=blind_from_col
        )
    disparity = _refine(disparity, left_grey, params)
    _warn_if_empty("compute_disparity", disparity)
    return np.ascontiguousarray(disparity, dtype=np.float32)


def _check_params(params: object) -> StereoParams:
    if params is None:
        return StereoParams()
    if not isinstance(params, StereoParams):
        raise InvalidParameterError("params", "a StereoParams or None", type(params).__name__)
    return params


# --------------------------------------------------------------------------
# Presets: the disparity stage at full size or at the papers' 240 rows
# --------------------------------------------------------------------------

#: Rows the FAST preset matches at: the papers' 240 x 320 images.
FAST_ROWS = 240
# A 3 x 3 window on the reduced pair covers about what the 5 x 5 default
# covers at twice the size; it scored better than 5 on Aloe and Motorcycle.
_FAST_BLOCK_SIZE = 3


class StereoPreset(enum.Enum):
    """The named disparity stages of :func:`preset_params` (``--fast`` of the workbench)."""

    #: Match the pair at its own size with the settings as given.
    FULL = "full"
    #: Match the pair reduced to :data:`FAST_ROWS` rows (:func:`reduce_pair`),
    #: block 3, the range scaled; the detectors read the reduced map.
    FAST = "fast"


def preset_params(
    preset: StereoPreset,
    *,
    image_rows: int,
    num_disparities: int = 128,
    setting: DisparitySetting = DisparitySetting.FILTERED,
    **fields: object,
) -> tuple[StereoParams, int]:
    """The settings and working rows of a :class:`StereoPreset` for images of `image_rows` rows.

    Parameters
    ----------
    preset : StereoPreset
        FULL or FAST.
    image_rows : int
        Rows of the full-size rectified pair, > 0.
    num_disparities : int
        Full-size search range, pixels; a positive multiple of 16.
    setting : DisparitySetting
        FILTERED (default) or RAW, applied at the working size.
    **fields
        Other :class:`StereoParams` fields, in working-size pixels
        (``matcher``, ``block_size``, which FAST sets to 3 unless given...).
        ``min_disparity`` is the full-size one.

    Returns
    -------
    params : StereoParams
        Settings of :func:`compute_disparity` on the working-size pair. FAST
        searches ``[floor(min * s), ceil(max * s))`` rounded up to a multiple
        of 16 (at least 16), ``s = rows / image_rows``, ``max = min +
        num_disparities``: the full-size range, scaled.
    rows : int
        Rows of the working-size pair: `image_rows` for FULL, and
        ``min(FAST_ROWS, image_rows)`` for FAST (a small pair is not enlarged).

    Raises
    ------
    InvalidParameterError
        `preset` or `setting` not of their enum, `image_rows` not a positive
        integer, or a value the settings refuse.

    Notes
    -----
    FAST at 640 x 480 with 128 disparities matches 320 x 240 with 64: an
    eighth of the matcher work of FULL. Reduce the pair with
    :func:`reduce_pair` and scale the rig (focal length, principal point,
    disparities) by its `scale`; :func:`upsample_disparity` gives a
    full-size map when one is needed. ``left_right_check=False`` drops the
    second matcher run (about 0.26 of a full-size SGBM instead of 0.4-0.5 at
    640 x 480) at twice the bad-2 on the synthetic walk (2.1 % against 0.9 %).
    """
    if not isinstance(preset, StereoPreset):
        raise InvalidParameterError("preset", f"a StereoPreset ({', '.join(m.value for m in StereoPreset)})", preset)
    check_int("image_rows", image_rows, 1)
    min_disparity = fields.pop("min_disparity", 0)
    check_int("min_disparity", min_disparity, 0)
    check_int("num_disparities", num_disparities, 16)
    if num_disparities % 16:
        raise InvalidParameterError("num_disparities", "a positive multiple of 16", num_disparities)
    if preset is StereoPreset.FULL:
        params = StereoParams.of(setting, num_disparities=num_disparities, min_disparity=min_disparity, **fields)
        return params, int(image_rows)
    rows = min(FAST_ROWS, int(image_rows))
    scale = rows / image_rows
    low = int(np.floor(min_disparity * scale))
    high = int(np.ceil((min_disparity + num_disparities) * scale))
    working = max(16, -(-(high - low) // 16) * 16)
    fields.setdefault("block_size", _FAST_BLOCK_SIZE)
    return StereoParams.of(setting, num_disparities=working, min_disparity=low, **fields), rows


def _check_resizable(name: str, image: object) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim not in (2, 3) or array.size == 0 or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise InvalidInputError(name, "a non-empty (H, W) or (H, W, C) image with C in {1, 3, 4}", describe(array))
    if array.dtype.type not in _REMAP_DTYPES:
        raise InvalidInputError(name, "dtype uint8, uint16, int16, float32 or float64", describe(array))
    return array


def reduced_shape(image_shape: tuple[int, int], *, rows: int) -> tuple[int, int]:
    """``(rows, cols)`` of an `image_shape` pair reduced by :func:`reduce_pair` to `rows` rows; never enlarged.

    The aspect is kept: ``cols = max(1, round(W * rows / H))``.
    """
    height, width = (int(v) for v in image_shape)
    if rows >= height:
        return (height, width)
    return (int(rows), max(1, round(width * rows / height)))


def reduce_pair(left: np.ndarray, right: np.ndarray, *, rows: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Shrink a rectified pair to `rows` rows, keeping its aspect, by pixel-area averaging.

    Parameters
    ----------
    left, right : (H, W) or (H, W, C) ndarray
        Rectified images of one shape, C in {1, 3, 4}, dtype uint8, uint16,
        int16, float32 or float64.
    rows : int
        Rows wanted, > 0. A pair of `rows` rows or fewer is returned as it is.

    Returns
    -------
    left_small, right_small : (rows, round(W * scale)) or (rows, round(W * scale), C) ndarray
        The reduced images (``cv2.INTER_AREA``), same dtype and channels as
        the inputs; the inputs themselves when they are not larger.
    scale : float
        ``rows / H`` in (0, 1]: a reduced pixel ``(r, c)`` and its disparity
        ``d`` are ``(r, c) / scale`` and ``d / scale`` at full size (columns
        are rounded, so their own factor differs by less than ``0.5 / W``).

    Raises
    ------
    InvalidInputError
        An image is empty, of another dtype or shape, or the shapes differ.
    InvalidParameterError
        `rows` is not a positive integer.

    Notes
    -----
    Rows stay epipolar lines: reducing both images alike keeps the pair
    rectified.
    """
    left_img, right_img = _check_resizable("left", left), _check_resizable("right", right)
    if left_img.shape != right_img.shape:
        raise InvalidInputError("right", f"the same shape as left {left_img.shape}", describe(right_img))
    check_int("rows", rows, 1)
    height, width = left_img.shape[:2]
    if rows >= height:
        return left_img, right_img, 1.0
    scale = rows / height
    size = reduced_shape((height, width), rows=rows)[::-1]
    shrink = lambda image: cv2.resize(image, size, interpolation=cv2.INTER_AREA).reshape(  # noqa: E731
        (size[1], size[0], *image.shape[2:])
    )
    return shrink(left_img), shrink(right_img), scale


def upsample_disparity(disparity: np.ndarray, *, shape: tuple[int, int]) -> np.ndarray:
    """A reduced disparity map at full size: nearest neighbour, values scaled by the column ratio.

    Parameters
    ----------
    disparity : (h, w) float ndarray, pixels; NaN = invalid
        A map of a :func:`reduce_pair` pair.
    shape : (int, int)
        ``(H, W)`` of the full-size pair, each >= the map's.

    Returns
    -------
    (H, W) float32 ndarray, pixels; NaN = invalid
        ``disparity[r * h / H, c * w / W] * W / w``; invalid pixels stay NaN.

    Raises
    ------
    InvalidInputError
        `disparity` is not a 2-D real array.
    InvalidParameterError
        `shape` is not a pair of integers at least the map's size.

    Notes
    -----
    Nearest neighbour keeps depth steps sharp and NaN where it is; linear
    interpolation scored 0.3-0.4 point of bad-2 worse on Aloe and Motorcycle.
    """
    small = as_disparity(disparity, name="disparity")
    pair = isinstance(shape, (tuple, list)) and len(shape) == 2
    pair = pair and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in shape)
    if not pair or shape[0] < small.shape[0] or shape[1] < small.shape[1]:
        raise InvalidParameterError("shape", f"an (H, W) pair of integers at least the map's {small.shape}", shape)
    height, width = int(shape[0]), int(shape[1])
    full = cv2.resize(np.ascontiguousarray(small, dtype=np.float32), (width, height), interpolation=cv2.INTER_NEAREST)
    return full * np.float32(width / small.shape[1])


def plain_sgbm_disparity(
    left: np.ndarray, right: np.ndarray, *, num_disparities: int = 128, block_size: int = 5
) -> np.ndarray:
    """One plain OpenCV SGBM computation, without any refinement.

    The reference of the benchmarks ("one SGBM computation, 128 disparities,
    block 5, 3-way") and the baseline of the quality tests.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) ndarray
        Rectified grey or BGR images of one shape, as for :func:`compute_disparity`.
    num_disparities : int
        Search range ``[0, num_disparities)``, pixels; a positive multiple of 16.
    block_size : int
        Odd matching window side, pixels.

    Returns
    -------
    disparity : (H, W) float32 ndarray, pixels; NaN = invalid
        Includes the unseen left border of width `num_disparities` as NaN.

    Notes
    -----
    ``cv2.StereoSGBM`` in MODE_SGBM_3WAY with ``P1 = 8 bs^2``, ``P2 = 32 bs^2``
    (one grey channel) and OpenCV's defaults otherwise (no uniqueness,
    speckle or pre-filter settings).
    """
    params = StereoParams(num_disparities=num_disparities, block_size=block_size)
    left_grey, right_grey = _check_pair(left, right, params)
    p1, p2 = params.penalties
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block_size, P1=p1, P2=p2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disparity = _to_pixels(matcher.compute(left_grey, right_grey), 0)
    _warn_if_empty("plain_sgbm_disparity", disparity)
    return disparity


def bad_pixel_fraction(disparity: np.ndarray, ground_truth: np.ndarray, *, threshold_px: float = 2.0) -> float:
    """Fraction of pixels with known ground truth that are wrong or invalid.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        The estimate. Invalid pixels count as wrong.
    ground_truth : (H, W) float or integer ndarray, pixels
        Known where finite and > 0 (Middlebury's 0 and inf are unknown).
    threshold_px : float
        A pixel is wrong when ``|disparity - ground_truth| > threshold_px``, >= 0.

    Returns
    -------
    float
        In [0, 1].

    Raises
    ------
    InvalidInputError
        Not 2-D real arrays, shapes differ, or no pixel has a known ground truth.

    Notes
    -----
    The "bad 2.0" measure of the Middlebury benchmark [3]_, with invalid
    pixels included in the denominator and counted wrong.
    """
    estimate = as_disparity(disparity, name="disparity")
    truth = as_disparity(ground_truth, name="ground_truth")
    check_same_shape(estimate, truth, names=("disparity", "ground_truth"))
    check_range("threshold_px", threshold_px, 0.0)
    known = truth > 0  # NaN compares False
    if not known.any():
        raise InvalidInputError("ground_truth", "at least one pixel with known disparity (finite and > 0)", "none")
    with np.errstate(invalid="ignore"):
        correct = np.abs(estimate[known] - truth[known]) <= threshold_px
    return float(1.0 - np.count_nonzero(correct) / correct.size)

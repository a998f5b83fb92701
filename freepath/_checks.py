"""Input and parameter checks shared by the freepath stages."""

from __future__ import annotations

import math
import warnings

import numpy as np

from freepath.errors import FreepathWarning, InvalidInputError, InvalidParameterError


def describe(array: np.ndarray) -> str:
    """Shape and dtype of `array`, for error messages."""
    return f"shape {array.shape} and dtype {array.dtype}"


def check_disparity(disparity: object, *, name: str = "disparity", min_shape: tuple[int, int] = (1, 1)) -> np.ndarray:
    """Check that `disparity` is a real (H, W) array of at least `min_shape`; return it uncopied."""
    array = np.asarray(disparity)
    if array.ndim != 2:
        raise InvalidInputError(name, "a 2-D (H, W) array", describe(array))
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InvalidInputError(name, "an integer or floating dtype", describe(array))
    if array.shape[0] < min_shape[0] or array.shape[1] < min_shape[1]:
        raise InvalidInputError(name, f"at least {min_shape[0]}x{min_shape[1]} pixels (rows x columns)", describe(array))
    return array


def as_disparity(
    disparity: object,
    *,
    name: str = "disparity",
    min_shape: tuple[int, int] = (1, 1),
    first_row: int = 0,
) -> np.ndarray:
    """Return `disparity` as a (H, W) float32 array with NaN = invalid.

    Integer and floating dtypes are accepted. Non-finite and negative values
    become NaN. Raises InvalidInputError for anything that is not a real 2-D
    array of at least `min_shape`. With `first_row`, only rows from there on
    are converted and returned (a detector that reads only those rows need
    not copy the rest).
    """
    array = check_disparity(disparity, name=name, min_shape=min_shape)
    out = array[first_row:].astype(np.float32, copy=True)
    out[~np.isfinite(out) | (out < 0)] = np.nan
    return out


def as_image(image: object, *, name: str = "image") -> np.ndarray:
    """Return `image` as a (H, W) uint8 grey image.

    Accepts (H, W) or (H, W, 3) BGR arrays of dtype uint8, uint16 (scaled by
    1/257) or float in [0, 1].
    """
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise InvalidInputError(name, "a (H, W) grey or (H, W, 3) BGR image", describe(array))
    if array.size == 0:
        raise InvalidInputError(name, "a non-empty image", describe(array))
    if array.dtype == np.uint8:
        grey = array
    elif array.dtype == np.uint16:
        grey = (array // 257).astype(np.uint8)
    elif np.issubdtype(array.dtype, np.floating):
        if not np.all(np.isfinite(array)):
            raise InvalidInputError(name, "finite pixel values", "NaN or inf values")
        grey = np.clip(np.rint(array * 255.0), 0, 255).astype(np.uint8)
    else:
        raise InvalidInputError(name, "dtype uint8, uint16 or float in [0, 1]", describe(array))
    if grey.ndim == 3:
        import cv2  # local: keeps this module importable without cv2 for pure checks

        grey = cv2.cvtColor(np.ascontiguousarray(grey), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(grey)


def check_same_shape(first: np.ndarray, second: np.ndarray, *, names: tuple[str, str]) -> None:
    """Raise InvalidInputError unless both arrays have the same (H, W)."""
    if first.shape[:2] != second.shape[:2]:
        raise InvalidInputError(
            names[1], f"the same (H, W) as {names[0]} {first.shape[:2]}", f"{second.shape[:2]}"
        )


def check_range(
    name: str,
    value: float,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise InvalidParameterError unless `low <= value <= high` (open ends optional)."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok:
        v = float(value)
        ok = not math.isnan(v) and (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        left = "(" if low_open else "["
        right = ")" if high_open else "]"
        raise InvalidParameterError(name, f"a number in {left}{low}, {high}{right}", value)


def check_bool(name: str, value: object) -> None:
    """Raise InvalidParameterError unless `value` is True or False."""
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidParameterError(name, "True or False", value)


def check_int(name: str, value: int, low: int = 1, high: int | None = None) -> None:
    """Raise InvalidParameterError unless `value` is an int in [low, high]."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    ok = ok and value >= low and (high is None or value <= high)
    if not ok:
        upper = "inf" if high is None else str(high)
        raise InvalidParameterError(name, f"an integer in [{low}, {upper}]", value)


def warn_no_valid(stage: str) -> None:
    """Warn that `stage` had too little valid disparity to work and returns certainty 0."""
    warnings.warn(
        f"{stage}: too little valid disparity in the region of interest; certainty is 0 everywhere",
        FreepathWarning,
        stacklevel=3,
    )


def as_real_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """`value` as a read-only finite float64 array of exactly `shape`."""
    array = np.asarray(value)
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InvalidInputError(name, f"a real {shape} array", describe(array))
    if array.shape != shape:
        raise InvalidInputError(name, f"an array of shape {shape}", describe(array))
    if not np.all(np.isfinite(array)):
        raise InvalidInputError(name, "finite values", "NaN or inf values")
    out = array.astype(np.float64, copy=True)
    out.setflags(write=False)
    return out

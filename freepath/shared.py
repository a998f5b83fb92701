"""Per-frame computations several detectors need: declared by each detector, computed once by the caller.

A detector's registered method lists what it needs from a disparity map
(:attr:`freepath.detectors.Method.needs`: a :class:`Need` is a
:class:`SharedProduct` with the settings it is computed with). The caller
(``workbench``'s pipeline) gathers the needs of every method of a run, computes
each distinct one once per map (:func:`compute_shared`) and hands the
:class:`SharedProducts` to each detector. A detector called without them
computes the same values itself: the results are the same either way.

The products are read-only arrays (or immutable values): a detector that wrote
into one would change what the next detector sees, so it cannot.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from freepath._checks import as_disparity, check_disparity
from freepath.errors import InvalidInputError, InvalidParameterError

__all__ = ["CHECKED", "VALID", "Need", "SharedProduct", "SharedProducts", "checked_map", "compute_shared"]


@dataclass(frozen=True)
class SharedProduct:
    """A computation on one disparity map that more than one detector may need.

    Attributes
    ----------
    name : str
        What it is called in timings and messages, e.g. ``"valid"``.
    compute : callable
        ``compute(disparity, settings) -> value``; `disparity` is the map as
        given to the detectors (any real (H, W) array, NaN = invalid), and
        ``settings`` the :attr:`Need.settings` (None when it takes none). It
        must be deterministic: the same map and settings give the same value.
    summary : str
        One line on what it holds (shape, dtype, unit).

    Products are equal by name (a copy sent to another process is the same
    product), so names must not be reused for different computations.
    """

    name: str
    compute: Callable[[np.ndarray, Any], Any] = field(compare=False)
    summary: str = field(compare=False)

    def __repr__(self) -> str:
        return f"SharedProduct({self.name!r})"


@dataclass(frozen=True)
class Need:
    """One product a detector needs, with the settings it is computed with (equal needs are computed once)."""

    product: SharedProduct
    settings: Hashable = None

    def __post_init__(self) -> None:
        if not isinstance(self.product, SharedProduct):
            raise InvalidParameterError("product", "a SharedProduct", type(self.product).__name__)
        try:
            hash(self.settings)
        except TypeError:
            raise InvalidParameterError("settings", "hashable settings (a frozen dataclass, a tuple, a number)",
                                        type(self.settings).__name__) from None

    @property
    def label(self) -> str:
        return self.product.name if self.settings is None else f"{self.product.name}({self.settings!r})"


class SharedProducts:
    """The declared products of one disparity map, each computed once (see :func:`compute_shared`).

    Parameters
    ----------
    disparity : ndarray
        The map they were computed from; :meth:`for_map` refuses another one.
    values : mapping of Need to value
    """

    __slots__ = ("_disparity", "_values")

    def __init__(self, disparity: np.ndarray, values: Mapping[Need, Any]) -> None:
        self._disparity = disparity
        self._values = dict(values)

    def __contains__(self, need: Need) -> bool:
        return need in self._values

    def __len__(self) -> int:
        return len(self._values)

    @property
    def needs(self) -> tuple[Need, ...]:
        return tuple(self._values)

    def for_map(self, disparity: object) -> SharedProducts:
        """Self, after checking that it was computed from `disparity` (the very same array object).

        Raises
        ------
        InvalidInputError
            The products belong to another map: they would silently describe the wrong frame.
        """
        if disparity is not self._disparity:
            raise InvalidInputError("shared", "the products of this very disparity map (compute_shared(disparity, ...))",
                                    "products computed from another array")
        return self

    def get(self, need: Need) -> Any:
        """The value of `need`.

        Raises
        ------
        InvalidParameterError
            `need` was not declared when the products were computed.
        """
        try:
            return self._values[need]
        except KeyError:
            declared = ", ".join(n.label for n in self._values) or "none"
            raise InvalidParameterError("need", f"one of the declared needs ({declared})", need.label) from None


def compute_shared(disparity: np.ndarray, needs: Iterable[Need]) -> SharedProducts:
    """Compute each distinct need of `needs` once on `disparity`.

    Parameters
    ----------
    disparity : (H, W) real ndarray, pixels; NaN = invalid
        The map the detectors will be given (the same object).
    needs : iterable of Need
        What the detectors of a run declared (duplicates computed once).

    Returns
    -------
    SharedProducts
        Array values are made read-only.
    """
    values: dict[Need, Any] = {}
    for need in needs:
        if not isinstance(need, Need):
            raise InvalidParameterError("needs", "Need instances", type(need).__name__)
        if need not in values:
            values[need] = _read_only(need.product.compute(disparity, need.settings))
    return SharedProducts(disparity, values)


def _read_only(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, tuple):
        for item in value:
            _read_only(item)
    return value


# --------------------------------------------------------------------------
# The products the built-in detectors share
# --------------------------------------------------------------------------


def _checked(disparity: np.ndarray, settings: None) -> np.ndarray:
    return as_disparity(disparity)


def _valid(disparity: np.ndarray, settings: None) -> np.ndarray:
    # in float32, as the detectors read the map (a tiny negative float64 becomes -0.0: valid)
    array = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(array)
    np.greater_equal(array, 0, out=valid, where=valid)
    return valid


#: The map as every detector reads it: (H, W) float32, px, NaN = invalid (also negative and infinite values).
CHECKED = SharedProduct("checked", _checked, "(H, W) float32 disparity, px; NaN = invalid (negative, inf, NaN)")
#: (H, W) bool: finite and non-negative disparity.
VALID = SharedProduct("valid", _valid, "(H, W) bool: finite, non-negative disparity")


#: What a detector that reads the checked map declares.
NEEDS_CHECKED = (Need(CHECKED),)


def checked_map(
    disparity: object, shared: SharedProducts | None, *, min_shape: tuple[int, int] = (1, 1), first_row: int = 0,
) -> np.ndarray:
    """The map as a detector reads it: ``shared``'s :data:`CHECKED` (read-only, not copied) or its own conversion.

    Parameters
    ----------
    disparity : (H, W) real ndarray, pixels; NaN = invalid
    shared : SharedProducts or None
        The products of this very map (checked with :meth:`SharedProducts.for_map`), holding :data:`CHECKED`.
    min_shape : (int, int)
        The smallest map the detector accepts.
    first_row : int
        Only the rows from there on (a view of the shared map; a copy of those rows without it).

    Returns
    -------
    (H - first_row, W) float32 ndarray, px; NaN = invalid
        Read-only when shared.
    """
    if shared is None:
        return as_disparity(disparity, min_shape=min_shape, first_row=first_row)
    check_disparity(disparity, min_shape=min_shape)
    return shared.for_map(disparity).get(Need(CHECKED))[first_row:]

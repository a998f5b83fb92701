"""Temporal coherence: a detector's certainty smoothed along the timeline, reset on a scene change.

A head-mounted rig sees nearly the same scene from one frame to the next,
so most of the frame-to-frame change of a detector's certainty is noise (of
the matching, of the fits). The recursive filter

.. math:: c_t = \\alpha\\, c^{new}_t + (1 - \\alpha)\\, c_{t-1}

averages it away with an exponential memory of about ``1 / alpha`` frames.
A real change of the scene (a turn, a new surface, a plane jump) must not
be smeared over the next frames: the filter restarts from the new frame's
certainty when the mean absolute change of the certainty exceeds
``reset_change``, when the ground plane moved by more than
``reset_plane_px`` anywhere in the image (for the detectors that fit one),
or when the caller asks (frames not consecutive, a Kalman reset).

Pure: no state is hidden here; :func:`smooth_certainty` takes the previous
:class:`TemporalState` and returns the next one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from freepath._checks import check_range
from freepath.errors import InvalidInputError, InvalidParameterError

__all__ = ["TemporalParams", "TemporalState", "plane_change_px", "smooth_certainty"]


@dataclass(frozen=True)
class TemporalParams:
    """Settings of the recursive certainty filter.

    Parameters
    ----------
    alpha : float
        Weight of the new frame, in (0, 1]; 1 = no smoothing. 0.5 (our
        choice) halves the weight of each older frame: a memory of about 2
        frames, a lag of 1 frame.
    reset_change : float
        The filter restarts when the mean absolute difference between the
        new certainty and the filtered one exceeds this (0.25, our choice: a
        quarter of the image turning from free to not free).
    reset_plane_px : float
        For detectors that fit a ground plane ``d = a col + b row + c``: the
        filter restarts when the plane's disparity changed by more than this
        at some pixel of the image (2.0 px, our choice; a walk's bob moves it
        by well under 1 px per frame at 30 fps on the synthetic rig).
    free_threshold : float
        The smoothed decision: free where the smoothed certainty is at least
        this (0.5).
    """

    alpha: float = 0.5
    reset_change: float = 0.25
    reset_plane_px: float = 2.0
    free_threshold: float = 0.5

    def __post_init__(self) -> None:
        check_range("alpha", self.alpha, 0.0, 1.0, low_open=True)
        check_range("reset_change", self.reset_change, 0.0, 1.0, low_open=True)
        check_range("reset_plane_px", self.reset_plane_px, 0.0, math.inf, low_open=True)
        check_range("free_threshold", self.free_threshold, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class TemporalState:
    """The filter after a frame.

    Attributes
    ----------
    certainty : (H, W) float32 ndarray, read-only
        The filtered certainty, in [0, 1].
    frames : int
        Frames merged since the last restart (1 right after one).
    resets : int
        Restarts so far, the first frame included.
    """

    certainty: np.ndarray
    frames: int
    resets: int

    def __post_init__(self) -> None:
        array = np.array(self.certainty, dtype=np.float32)  # a copy, frozen
        array.setflags(write=False)
        object.__setattr__(self, "certainty", array)


def smooth_certainty(
    certainty,
    *,
    state: TemporalState | None = None,
    params: TemporalParams | None = None,
    reset: bool = False,
) -> tuple[np.ndarray, TemporalState]:
    """One step of the recursive filter: ``alpha * new + (1 - alpha) * previous``.

    Parameters
    ----------
    certainty : (H, W) float ndarray in [0, 1]
        This frame's certainty; NaN counts as 0 (nothing known to be free).
    state : TemporalState, optional
        The filter after the previous frame; None starts it here.
    params : TemporalParams, optional
        Settings; the defaults when omitted.
    reset : bool
        Restart from this frame (the caller saw a scene change: frames not
        consecutive, a plane jump, a Kalman reset).

    Returns
    -------
    smoothed : (H, W) float32 ndarray in [0, 1]
        The filtered certainty (this frame's own on a restart).
    state : TemporalState
        To pass with the next frame.

    Notes
    -----
    Besides `reset`, the filter restarts when there is no previous state,
    when the image size changed, and when the mean absolute difference of
    the new and the filtered certainty exceeds ``params.reset_change``.
    """
    params = _check_params(params)
    new = _certainty(certainty)
    if state is not None and not isinstance(state, TemporalState):
        raise InvalidInputError("state", "a TemporalState or None", type(state).__name__)
    restart = reset or state is None or state.certainty.shape != new.shape
    if not restart:
        change = float(np.mean(np.abs(new - state.certainty), dtype=np.float64))
        restart = change > params.reset_change
    if restart:
        resets = 1 if state is None else state.resets + 1
        return new, TemporalState(new, 1, resets)
    smoothed = new * np.float32(params.alpha)
    smoothed += state.certainty * np.float32(1.0 - params.alpha)
    np.clip(smoothed, 0.0, 1.0, out=smoothed)  # rounding only
    return smoothed, TemporalState(smoothed, state.frames + 1, state.resets)


def plane_change_px(previous, current, *, shape: tuple[int, int]) -> float:
    """Largest change of a plane's disparity over an image: ``max |Δa col + Δb row + Δc|``, px.

    Parameters
    ----------
    previous, current : (a, b, c) sequences of float
        Planes ``d = a col + b row + c`` (px per column, px per row, px).
    shape : (int, int)
        (rows, cols) of the image.

    Returns
    -------
    float
        The change at the worst pixel (a linear function peaks at a corner);
        infinity when either plane has a non-finite coefficient (no plane).
    """
    p = np.asarray(previous, dtype=np.float64).reshape(-1)
    q = np.asarray(current, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or q.shape != (3,):
        raise InvalidInputError("previous, current", "planes of three coefficients (a, b, c)", f"{p.shape}, {q.shape}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        return math.inf
    da, db, dc = q - p
    rows, cols = shape
    corners = [da * col + db * row + dc for row in (0, rows - 1) for col in (0, cols - 1)]
    return float(max(abs(v) for v in corners))


def _certainty(certainty) -> np.ndarray:
    array = np.asarray(certainty)
    if array.ndim != 2 or array.size == 0 or not np.issubdtype(array.dtype, np.floating):
        raise InvalidInputError("certainty", "a non-empty (H, W) float array in [0, 1]", f"{array.dtype} {array.shape}")
    out = np.nan_to_num(array.astype(np.float32, copy=True), nan=0.0)
    if out.min() < 0.0 or out.max() > 1.0:
        raise InvalidInputError("certainty", "values in [0, 1]", f"[{out.min()}, {out.max()}]")
    return out


def _check_params(params) -> TemporalParams:
    if params is None:
        return _DEFAULT_PARAMS
    if not isinstance(params, TemporalParams):
        raise InvalidParameterError("params", "a TemporalParams or None", type(params).__name__)
    return params


_DEFAULT_PARAMS = TemporalParams()

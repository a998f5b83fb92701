"""Disparity denoising of the fuzzy paper (Ortigosa & Morillas 2014, section 5.2)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from freepath._checks import as_disparity, check_int, check_range
from freepath.errors import InvalidParameterError
from freepath.units import PaperUnits


@dataclass(frozen=True)
class DenoiseParams:
    """Settings of the denoising stage.

    Parameters
    ----------
    jump_grey : float
        An abrupt change: more than this many grey levels between two adjacent
        rows of a column (paper: 15, a depth change of about 5 m).
    min_jumps : int
        What "repeatedly" means. Each column is cut into runs of valid pixels
        at every abrupt change; a run shorter than `window_paper_rows` that
        has at least `min_jumps` abrupt changes at its ends (0, 1 or 2) is
        removed. With the default 2 the disparity jumps away and back: a spike
        or a short run of mismatches. A single jump is an object's border, so
        the run next to it is kept. The paper gives no number; 2 is our
        reading of "repeatedly".
    window_paper_rows : int
        Runs shorter than this, in rows of the paper's 240-row maps, can be
        removed (default 10, the size of the fuzzy detector's blocks): an
        object at least that tall survives.
    zero_is_invalid : bool
        Remove zero disparity: the paper's "flat black zones" of untextured or
        occluded pixels, which its matcher marks with 0. Non-finite values are
        always removed.
    units : PaperUnits
        Conversion of grey levels and paper rows to pixels (a rig's: the
        jump follows its ground, see :mod:`freepath.units`).
    """

    jump_grey: float = 15.0
    min_jumps: int = 2
    window_paper_rows: int = 10
    zero_is_invalid: bool = True
    units: PaperUnits = field(default_factory=PaperUnits)

    def __post_init__(self) -> None:
        check_range("jump_grey", self.jump_grey, 0.0, low_open=True)
        check_int("min_jumps", self.min_jumps, 1)
        check_int("window_paper_rows", self.window_paper_rows, 1)
        if not isinstance(self.units, PaperUnits):
            raise InvalidParameterError("units", "a PaperUnits instance", self.units)


def denoise_mask(disparity, *, params: DenoiseParams | None = None) -> np.ndarray:
    """Mask of the disparity pixels the fuzzy paper keeps after denoising.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
        Disparity map. Negative and non-finite values count as invalid.
    params : DenoiseParams, optional
        Settings; the paper's defaults when omitted.

    Returns
    -------
    kept : (H, W) bool ndarray
        True where the pixel is kept; False where it was invalid, zero (when
        `zero_is_invalid`) or changes abruptly and repeatedly along its column.

    Notes
    -----
    With ``J = jump_grey / g`` the jump threshold in disparity pixels (see
    :mod:`freepath.units`; with a rig's units, the disparity its flat ground
    gains over ``jump_grey`` paper rows), rows ``r`` and ``r + 1`` of a column
    are joined when both are valid and ``|D(r+1) - D(r)| <= J``, and
    separated otherwise: by an abrupt change when both are valid, by an
    invalid pixel when not. The column thus falls into runs of joined valid
    pixels. A run's two ends are each an abrupt change or not (an invalid
    neighbour or the image border is not); a pixel is removed when its run
    is shorter than ``L = round(window_paper_rows * H / 240)`` rows and at
    least ``min_jumps`` of its ends are abrupt changes. Runs are found
    without loops: each row carries the start and end row of its run by a
    running maximum down and a running minimum up the column.

    References
    ----------
    N. Ortigosa, S. Morillas, "Fuzzy Free Path Detection from Disparity Maps by
    Using Least-Squares Fitting to a Plane", J. Intell. Robot. Syst. 75(2),
    2014, section 5.2.
    """
    params = DenoiseParams() if params is None else params
    disp = as_disparity(disparity)
    valid = np.isfinite(disp)
    if params.zero_is_invalid:
        valid &= disp != 0
    return valid & ~_short_jumpy_runs(disp, valid, params)


def remove_noise(disparity, *, params: DenoiseParams | None = None) -> np.ndarray:
    """Disparity with the pixels that :func:`denoise_mask` removes set to NaN.

    Parameters
    ----------
    disparity : (H, W) float ndarray, pixels; NaN = invalid
    params : DenoiseParams, optional

    Returns
    -------
    denoised : (H, W) float32 ndarray, pixels; NaN = invalid or removed
    """
    disp = as_disparity(disparity)
    kept = denoise_mask(disp, params=params)
    disp[~kept] = np.nan
    return disp


def _short_jumpy_runs(disp: np.ndarray, valid: np.ndarray, params: DenoiseParams) -> np.ndarray:
    """True on pixels of short column runs bounded by abrupt changes."""
    n_rows = disp.shape[0]
    threshold_px = params.units.grey_to_px(params.jump_grey, n_rows)
    both = valid[1:] & valid[:-1]
    with np.errstate(invalid="ignore"):
        jump = both & (np.abs(disp[1:] - disp[:-1]) > threshold_px)
    cut = jump | ~both  # runs end at a jump or at an invalid pixel
    # Each run's first row carries key 2*row + (jump above it), forwarded down the run by a
    # running maximum; its last row carries 2*row + (jump below), sent up by a running minimum.
    twice_row = 2 * np.arange(n_rows, dtype=np.int32)[:, None]
    head = np.zeros(valid.shape, dtype=np.int32)
    head[0] = 0
    head[1:] = np.where(cut, twice_row[1:] + jump, 0)
    tail = np.full(valid.shape, 2 * (n_rows - 1), dtype=np.int32)
    tail[:-1] = np.where(cut, twice_row[:-1] + jump, 2 * (n_rows - 1))
    np.maximum.accumulate(head, axis=0, out=head)
    tail = np.minimum.accumulate(tail[::-1], axis=0)[::-1]
    length = (tail >> 1) - (head >> 1) + 1
    n_jumps = (head & 1) + (tail & 1)
    short = length < params.units.length_px(params.window_paper_rows, n_rows)
    return valid & short & (n_jumps >= params.min_jumps)

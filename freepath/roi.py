"""Regions of interest shared by the detectors."""

from __future__ import annotations

import enum

import numpy as np


class RegionOfInterest(enum.Enum):
    """Which rows a detector processes.

    BOTTOM_QUARTER is the fuzzy and linear papers' choice: the last 25 % of
    rows, the part of the scene the user walks through first.
    """

    BOTTOM_QUARTER = "bottom_quarter"
    WHOLE_IMAGE = "whole_image"


def first_roi_row(n_rows: int, roi: RegionOfInterest) -> int:
    """Index of the first row of `roi` in a map of `n_rows` rows."""
    if roi is RegionOfInterest.WHOLE_IMAGE:
        return 0
    return n_rows - max(1, n_rows // 4)


def roi_mask(shape: tuple[int, int], roi: RegionOfInterest) -> np.ndarray:
    """(H, W) bool mask of `roi` for a map of `shape`."""
    mask = np.zeros(shape, dtype=bool)
    mask[first_roi_row(shape[0], roi):, :] = True
    return mask

"""The result every detector returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class DetectionResult:
    """What a free-path detector returns for one disparity map.

    Detectors subclass this and add their intermediate products (fits,
    memberships, histograms...) as further fields, for logging.

    Attributes
    ----------
    method : str
        The registered name of the detector.
    certainty : (H, W) float32 ndarray
        Certainty of each pixel being free path, in [0, 1]; 0 outside `roi`.
    free : (H, W) bool ndarray
        The detector's decision: True = free path.
    roi : (H, W) bool ndarray
        The pixels the detector looked at (its region of interest).
    """

    method: str
    certainty: np.ndarray
    free: np.ndarray
    roi: np.ndarray

    def __post_init__(self) -> None:
        shape = self.certainty.shape
        if self.certainty.dtype != np.float32 or self.free.dtype != bool or self.roi.dtype != bool:
            raise TypeError("DetectionResult: certainty must be float32, free and roi bool")
        if self.free.shape != shape or self.roi.shape != shape:
            raise TypeError(f"DetectionResult: shapes differ: {shape}, {self.free.shape}, {self.roi.shape}")

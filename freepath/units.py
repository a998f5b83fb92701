"""The one place where pixel units are converted to the papers' units.

The fuzzy (2014) and linear (2010) papers state their thresholds in grey
levels of an 8-bit disparity map of 240 x 320 pixels, with the row axis
pointing up. freepath works in disparity pixels at any resolution. This
module converts between the two so that the papers' numbers stay the
defaults, and so that each of them means the same physical thing on any
rig, image size and disparity range (docs/methods/units.md).

Notes
-----
Let ``H`` be the number of rows of the disparity map and ``s = H / 240`` the
number of pixel rows per paper row (one scale for both axes, so that square
windows stay square): a length of ``L`` paper pixels is ``round(L * s)``
pixels, the same fraction of the image at any resolution.

Grey levels come from the rig's flat ground. A rectified rig of baseline
``B``, at height ``h`` above the ground and pitched down by ``p``, sees the
ground with a disparity that grows by ``k_g = B cos(p) / h`` pixels per pixel
row, whatever its focal length and image size (both the disparity and the
row offset from the horizon are proportional to the focal length). The
papers' maps are read as showing that ground with a gradient of
``A = ground_grey_per_row`` grey levels per paper row (our reading: 1; the
papers give neither their baseline, height nor matcher range). Hence, with
``c = A / k_g``,

* a gradient of ``k`` disparity pixels per pixel is ``c * k`` grey levels per
  paper pixel: ``k / k_g`` times the ground's gradient, at any resolution
  and disparity range;
* a disparity ``d`` pixels is ``g * d`` grey levels, ``g = c / s``;
* a jump of ``J`` grey levels between adjacent rows is ``J / g`` disparity
  pixels between adjacent pixel rows: the disparity the ground gains over
  ``J / A`` paper rows.

Without a rig (``ground_px_per_row=None``) the grey levels are spent on a
disparity range instead, ``g = 255 / max_disparity_px`` and ``c = g * s``:
the rule of an 8-bit disparity image, which gives the same scene different
gradients at different ranges and image sizes.

The row axis of the papers points up: a row gradient in the papers' sense is
minus the gradient along NumPy's row index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from freepath._checks import check_int, check_range


@dataclass(frozen=True)
class PaperUnits:
    """Conversion between disparity pixels and the papers' grey levels.

    Parameters
    ----------
    max_disparity_px : float
        The matcher's disparity range, pixels, > 0. It converts only when
        `ground_px_per_row` is None: then it is the disparity an 8-bit map
        would show as grey level 255 (default 128, as
        ``StereoParams.num_disparities``).
    reference_rows : int
        Rows of the papers' disparity maps (240).
    grey_levels : int
        Largest grey level of the papers' maps (255).
    ground_px_per_row : float or None
        The rig's flat ground: disparity pixels gained per pixel row
        downwards, ``baseline_m * cos(pitch_rad) / height_m``, > 0
        (:class:`freepath.rig.Rig` sets it). None: no rig is known, and the
        grey levels are spent on `max_disparity_px`.
    ground_grey_per_row : float
        The gradient the papers' maps are read to show that ground with,
        grey levels per paper row, > 0 (default 1, our reading: inside the
        plateaus of both the fuzzy paper's *smooth* and *very smooth*,
        [-3, -0.4], and below the linear paper's a_T = -0.2).
    """

    max_disparity_px: float = 128.0
    reference_rows: int = 240
    grey_levels: int = 255
    ground_px_per_row: float | None = None
    ground_grey_per_row: float = 1.0

    def __post_init__(self) -> None:
        check_range("max_disparity_px", self.max_disparity_px, 0.0, low_open=True)
        check_int("reference_rows", self.reference_rows, 1)
        check_int("grey_levels", self.grey_levels, 1)
        if self.ground_px_per_row is not None:
            check_range("ground_px_per_row", self.ground_px_per_row, 0.0, math.inf, low_open=True, high_open=True)
        check_range("ground_grey_per_row", self.ground_grey_per_row, 0.0, math.inf, low_open=True, high_open=True)

    @property
    def from_ground(self) -> bool:
        """Whether the grey levels come from the rig's ground (else from the disparity range)."""
        return self.ground_px_per_row is not None

    def scale(self, n_rows: int) -> float:
        """Pixel rows per paper row, ``s = n_rows / reference_rows``."""
        return n_rows / self.reference_rows

    def length_px(self, paper_px: float, n_rows: int) -> int:
        """A length of `paper_px` paper pixels in pixels of an `n_rows` map (at least 1)."""
        return max(1, int(round(paper_px * self.scale(n_rows))))

    def gradient_per_px(self, n_rows: int) -> float:
        """Grey levels per paper pixel for one disparity pixel per pixel, ``c``."""
        if self.from_ground:
            return self.ground_grey_per_row / self.ground_px_per_row
        return self.grey_levels / self.max_disparity_px * self.scale(n_rows)

    def grey_per_px(self, n_rows: int) -> float:
        """Grey levels per disparity pixel on an `n_rows` map, ``g = c / s``."""
        return self.gradient_per_px(n_rows) / self.scale(n_rows)

    def gradient_to_paper(self, gradient_px_per_px, n_rows: int):
        """Disparity pixels per pixel to grey levels per paper pixel."""
        return gradient_px_per_px * self.gradient_per_px(n_rows)

    def grey_to_px(self, grey, n_rows: int):
        """Grey levels to disparity pixels of an `n_rows` map."""
        return grey / self.grey_per_px(n_rows)

"""The one place where pixel units are converted to the papers' units.

The fuzzy (2014) and linear (2010) papers state their thresholds in grey
levels of an 8-bit disparity map of 240 x 320 pixels, with the row axis
pointing up. freepath works in disparity pixels at any resolution. This
module converts between the two so that the papers' numbers stay the
defaults.

Notes
-----
Let ``H`` be the number of rows of the disparity map and ``s = H / 240`` the
number of pixel rows per paper row (one scale for both axes, so that square
windows stay square). An 8-bit disparity map spends its 255 grey levels on the
matcher's disparity range, so with ``g = 255 / max_disparity_px``

* a disparity ``d`` pixels is ``g * d`` grey levels;
* a length of ``L`` paper pixels is ``round(L * s)`` pixels;
* a gradient of ``k`` disparity pixels per pixel row is ``k * g * s`` grey
  levels per paper row (and likewise along columns);
* a jump of ``J`` grey levels between adjacent rows is ``J / g`` disparity
  pixels between adjacent pixel rows (a jump happens between two rows at
  any resolution, so it is not scaled by ``s``).

The row axis of the papers points up: a row gradient in the papers' sense is
minus the gradient along NumPy's row index.
"""

from __future__ import annotations

from dataclasses import dataclass

from freepath._checks import check_int, check_range


@dataclass(frozen=True)
class PaperUnits:
    """Conversion between disparity pixels and the papers' grey levels.

    Parameters
    ----------
    max_disparity_px : float
        The disparity, in pixels of the map being processed, that an 8-bit map
        would show as grey level 255: the matcher's disparity range. The
        default matches ``StereoParams.num_disparities``.
    reference_rows : int
        Rows of the papers' disparity maps (240).
    grey_levels : int
        Largest grey level of the papers' maps (255).
    """

    max_disparity_px: float = 128.0
    reference_rows: int = 240
    grey_levels: int = 255

    def __post_init__(self) -> None:
        check_range("max_disparity_px", self.max_disparity_px, 0.0, low_open=True)
        check_int("reference_rows", self.reference_rows, 1)
        check_int("grey_levels", self.grey_levels, 1)

    @property
    def grey_per_px(self) -> float:
        """Grey levels per disparity pixel, ``g``."""
        return self.grey_levels / self.max_disparity_px

    def scale(self, n_rows: int) -> float:
        """Pixel rows per paper row, ``s = n_rows / reference_rows``."""
        return n_rows / self.reference_rows

    def length_px(self, paper_px: float, n_rows: int) -> int:
        """A length of `paper_px` paper pixels in pixels of an `n_rows` map (at least 1)."""
        return max(1, int(round(paper_px * self.scale(n_rows))))

    def gradient_to_paper(self, gradient_px_per_px, n_rows: int):
        """Disparity pixels per pixel to grey levels per paper pixel."""
        return gradient_px_per_px * (self.grey_per_px * self.scale(n_rows))

    def grey_to_px(self, grey):
        """Grey levels to disparity pixels."""
        return grey / self.grey_per_px

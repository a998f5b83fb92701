"""Settings of every stage for a rig: its focal length, baseline, camera height and the matcher's disparity range.

The papers state their thresholds in grey levels of a 255-level disparity image of their own rig; here
each detector's settings follow from the rig the session was recorded with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from freepath.denoise import DenoiseParams
from freepath.detectors.curb import CurbParams
from freepath.detectors.fuzzy import FuzzyParams
from freepath.detectors.linear import LinearParams
from freepath.detectors.ransac import RansacParams
from freepath.detectors.vdisparity import VDisparityParams
from freepath.stereo import StereoCalibration
from freepath.units import PaperUnits


#: The settings class of each built-in detector that :class:`RigParams` sets for a rig.
METHOD_SETTINGS: dict[str, type] = {
    "fuzzy": FuzzyParams, "linear": LinearParams, "vdisparity": VDisparityParams,
    "ransac": RansacParams, "curb": CurbParams,
}


@dataclass(frozen=True)
class RigParams:
    """Settings of the denoising and the built-in detectors for one rig and matcher range.

    Attributes
    ----------
    units : PaperUnits
        The papers' grey levels on the matcher's disparity range.
    denoise : DenoiseParams
    fuzzy : FuzzyParams
    linear : LinearParams
    vdisparity : VDisparityParams
        With the obstacle/ground split of the rig's expected ground slope.
    ransac : RansacParams
        The paper's obstacle (10 cm at 5 m) in the rig's pixels
        (:meth:`RansacParams.for_rig`).
    curb : CurbParams
        Near-camera test at 5 m for the rig (:meth:`CurbParams.for_rig`), its
        ground plane fitted with the default RANSAC settings under the rig's
        orientation prior (`min_row_gradient_px` of `ransac`).
    """

    units: PaperUnits
    denoise: DenoiseParams
    fuzzy: FuzzyParams
    linear: LinearParams
    vdisparity: VDisparityParams
    ransac: RansacParams
    curb: CurbParams

    def for_method(self, name: str) -> object | None:
        """The settings of detector `name`; None (its defaults) for a detector this does not know."""
        return self.methods().get(name)

    def methods(self) -> dict[str, object]:
        """Each built-in detector's settings by registered name."""
        return {name: getattr(self, name) for name in METHOD_SETTINGS}

    def replaced(self, settings: dict[str, object]) -> RigParams:
        """A copy with the settings of the detectors named in `settings` replaced (e.g. from a params file)."""
        unknown = sorted(set(settings) - set(self.methods()))
        if unknown:
            raise ValueError(f"RigParams has no settings for {unknown}")
        return dataclasses.replace(self, **settings)


def rig_params(
    *, focal_px: float, baseline_m: float, height_m: float, num_disparities: int, pitch_rad: float = 0.0
) -> RigParams:
    """Each stage's settings for a rig: paper units on the matcher's range, the detectors set for the rig.

    Parameters
    ----------
    focal_px : float
        Focal length of the rectified cameras, px, > 0
        (``StereoCalibration.focal_px``).
    baseline_m : float
        Stereo baseline, metres, > 0.
    height_m : float
        Height of the cameras above the ground, metres, > 0.
    num_disparities : int
        The matcher's disparity range, px: the papers' 255 grey levels.
    pitch_rad : float
        Downward tilt of the cameras, radians.

    Raises
    ------
    InvalidParameterError
        A value the settings refuse (e.g. a height <= 0).
    """
    units = PaperUnits(max_disparity_px=float(num_disparities))
    ransac = RansacParams.for_rig(focal_px=focal_px, baseline_m=baseline_m, height_m=height_m)
    return RigParams(
        units=units,
        denoise=DenoiseParams(units=units),
        fuzzy=FuzzyParams(units=units),
        linear=LinearParams(units=units),
        vdisparity=VDisparityParams.for_rig(
            baseline_m=baseline_m, height_m=height_m, pitch_rad=pitch_rad, max_disparity_px=float(num_disparities)
        ),
        ransac=ransac,
        # the curb's robust plane keeps its 1 px tolerance; only the orientation prior follows the rig
        curb=CurbParams.for_rig(
            focal_px=focal_px, baseline_m=baseline_m, units=units,
            plane=RansacParams(min_row_gradient_px=ransac.min_row_gradient_px),
        ),
    )


def calibration_rig_params(calib: StereoCalibration, *, height_m: float, num_disparities: int) -> RigParams:
    """:func:`rig_params` for a calibrated rig: its rectified focal length and baseline."""
    return rig_params(
        focal_px=calib.focal_px, baseline_m=calib.baseline_m, height_m=height_m, num_disparities=num_disparities
    )

"""Settings of every stage for a rig: its focal length, baseline, camera height and the matcher's disparity range.

The papers state their thresholds in grey levels of a 255-level disparity image of their own rig; here
each detector's settings follow from the rig the session was recorded with, through the ``for_rig`` hook
it was registered with (:class:`freepath.detectors.Method`). The grey levels of the fuzzy and linear
papers come from the rig's flat ground (:mod:`freepath.units`), so that they mean the same on any rig,
image size and disparity range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from freepath._checks import check_range
from freepath.denoise import DenoiseParams
from freepath.detectors import get_method, method_names
from freepath.stereo import StereoCalibration
from freepath.units import PaperUnits


@dataclass(frozen=True)
class Rig:
    """What the detectors' settings follow from: the rectified rig and the matcher's range.

    Attributes
    ----------
    focal_px : float
        Focal length of the rectified cameras, px, > 0 (``StereoCalibration.focal_px``).
    baseline_m : float
        Stereo baseline, metres, > 0.
    height_m : float
        Height of the cameras above the ground, metres, > 0.
    num_disparities : int
        The matcher's disparity range, px (recorded in the units; it does not
        change what a paper threshold means).
    pitch_rad : float
        Downward tilt of the cameras, radians, in (-pi/2, pi/2).
    units : PaperUnits
        The papers' grey levels from the rig's flat ground, whose disparity
        grows by :attr:`ground_px_per_row` per row (derived; one instance
        shared by every stage's settings).

    Raises
    ------
    InvalidParameterError
        A range the paper units refuse, a focal length, baseline or height that is not > 0, a pitch
        outside (-pi/2, pi/2).
    """

    focal_px: float
    baseline_m: float
    height_m: float
    num_disparities: int
    pitch_rad: float = 0.0
    units: PaperUnits = field(init=False)

    def __post_init__(self) -> None:
        for name in ("focal_px", "baseline_m", "height_m"):
            check_range(name, getattr(self, name), 0.0, math.inf, low_open=True, high_open=True)
        check_range("pitch_rad", self.pitch_rad, -math.pi / 2, math.pi / 2, low_open=True, high_open=True)
        units = PaperUnits(max_disparity_px=float(self.num_disparities), ground_px_per_row=self.ground_px_per_row)
        object.__setattr__(self, "units", units)

    @property
    def ground_px_per_row(self) -> float:
        """Disparity the flat ground gains per pixel row downwards, px: ``B cos(pitch) / h``, at any focal length."""
        return self.baseline_m * math.cos(self.pitch_rad) / self.height_m


@dataclass(frozen=True)
class RigParams:
    """Settings of the denoising and of every registered detector for one rig and matcher range.

    Attributes
    ----------
    units : PaperUnits
        The papers' grey levels from the rig's flat ground.
    denoise : DenoiseParams
    settings : mapping of str to settings
        Each detector's settings by registered name, as its ``for_rig``
        hook made them (:func:`rig_params`), then as a parameter file
        replaced them. Also read as attributes: ``params.ransac``.
    """

    units: PaperUnits
    denoise: DenoiseParams
    settings: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "settings", dict(self.settings))

    def __getattr__(self, name: str) -> object:
        # only called for names that are not attributes: a detector's settings, ``params.fuzzy``
        if name.startswith("_") or name == "settings":
            raise AttributeError(name)
        try:
            return self.settings[name]
        except KeyError:
            raise AttributeError(f"RigParams has no settings for {name!r} (it has {', '.join(self.settings)})") from None

    def __hash__(self) -> int:
        return hash((self.units, self.denoise, tuple(self.settings.items())))

    def for_method(self, name: str) -> object | None:
        """The settings of detector `name`; None (its defaults) for a detector this does not know."""
        return self.settings.get(name)

    def methods(self) -> dict[str, object]:
        """Each detector's settings by registered name."""
        return dict(self.settings)

    def replaced(self, settings: Mapping[str, object]) -> RigParams:
        """A copy with the settings of the detectors named in `settings` replaced (e.g. from a params file).

        A name must be one of these settings' or a registered detector's (one registered after these were made).
        """
        unknown = sorted(set(settings) - set(self.settings) - set(method_names()))
        if unknown:
            raise ValueError(f"RigParams has no settings for {unknown}")
        return dataclasses.replace(self, settings={**self.settings, **settings})


def params_for(rig: Rig) -> RigParams:
    """Each stage's settings for `rig`: the denoising on its paper units, each registered detector's by its hook."""
    return RigParams(
        units=rig.units,
        denoise=DenoiseParams(units=rig.units),
        settings={name: get_method(name).settings_for_rig(rig) for name in method_names()},
    )


def rig_params(
    *, focal_px: float, baseline_m: float, height_m: float, num_disparities: int, pitch_rad: float = 0.0
) -> RigParams:
    """Each stage's settings for a rig: paper units from its ground, every detector set for the rig.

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
        The matcher's disparity range, px.
    pitch_rad : float
        Downward tilt of the cameras, radians.

    Raises
    ------
    InvalidParameterError
        A value the rig or the settings refuse (e.g. a height <= 0).
    """
    rig = Rig(
        focal_px=focal_px, baseline_m=baseline_m, height_m=height_m, num_disparities=num_disparities, pitch_rad=pitch_rad
    )
    return params_for(rig)


def calibration_rig_params(calib: StereoCalibration, *, height_m: float, num_disparities: int) -> RigParams:
    """:func:`rig_params` for a calibrated rig: its rectified focal length and baseline."""
    return rig_params(
        focal_px=calib.focal_px, baseline_m=calib.baseline_m, height_m=height_m, num_disparities=num_disparities
    )

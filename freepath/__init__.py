"""freepath: free-path detection from stereo disparity maps.

Pure functions on NumPy arrays: rectification and disparity (:mod:`.stereo`),
the fuzzy paper's denoising (:mod:`.denoise`), the detectors (:mod:`.fuzzy`,
:mod:`.linear`, :mod:`.vdisparity`, :mod:`.ransac`, :mod:`.curb`, found by
name through :func:`detect`; every detector's settings for a rig from
:func:`rig_params`), smoothing of certainty over frames
(:mod:`.temporal`), masks proposed for annotation and the simulated
annotator (:mod:`.proposal`), evaluation (:mod:`.metrics`) and a synthetic
stereo world (:mod:`.synthetic`). No file I/O happens here.
"""

from freepath.denoise import DenoiseParams, denoise_mask, remove_noise
from freepath.errors import FreepathError, FreepathWarning, InvalidInputError, InvalidParameterError, UnknownMethodError
from freepath.detectors import Method, detect, get_method, method_names, register, track, unregister, value_grid
from freepath.result import DetectionResult, Product, ProductClass, ProductKind
from freepath.rig import RigParams, calibration_rig_params, rig_params
from freepath.roi import RegionOfInterest
from freepath.shared import Need, SharedProduct, SharedProducts, compute_shared
from freepath.stereo import StereoParams, compute_disparity
from freepath.units import PaperUnits

__all__ = [
    "DenoiseParams",
    "DetectionResult",
    "FreepathError",
    "FreepathWarning",
    "InvalidInputError",
    "InvalidParameterError",
    "Method",
    "PaperUnits",
    "Product",
    "ProductClass",
    "ProductKind",
    "RegionOfInterest",
    "RigParams",
    "StereoParams",
    "UnknownMethodError",
    "calibration_rig_params",
    "compute_disparity",
    "denoise_mask",
    "detect",
    "compute_shared",
    "Need",
    "SharedProduct",
    "SharedProducts",
    "get_method",
    "method_names",
    "register",
    "remove_noise",
    "rig_params",
    "track",
    "unregister",
    "value_grid",
]

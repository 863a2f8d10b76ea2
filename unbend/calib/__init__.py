"""Offline side of unbend: models, error measures, optimisers, inverse fitting
and calibration files.  Pure NumPy/SciPy/OpenCV; nothing here needs OpenCL."""
from .model import BrownModel, Gain, ModelSpec, parse_model_name, GAIN_KINDS, GAIN_PARAMS
from .calfile import Calibration, load_calibration, save_calibration, calibration_from_dict, FORMAT
from .inverse import fit_inverse, framing_scale, mapping_error, refine_newton, FRAMINGS
from .reference import invert, reference_maps, remap_bilinear, to_dtype

__all__ = [
    "BrownModel", "Gain", "ModelSpec", "parse_model_name", "GAIN_KINDS", "GAIN_PARAMS",
    "Calibration", "load_calibration", "save_calibration", "calibration_from_dict", "FORMAT",
    "fit_inverse", "framing_scale", "mapping_error", "refine_newton", "FRAMINGS",
    "invert", "reference_maps", "remap_bilinear", "to_dtype",
]

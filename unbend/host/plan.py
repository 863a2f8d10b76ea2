"""The undistortion plan: everything an engine needs except a device.

>>> plan = UndistortPlan("camera.json", channels=3, framing="fit")   # doctest: +SKIP
>>> engine = plan.compile()             # an Undistorter on the default device  # doctest: +SKIP

An :class:`UndistortPlan` is made and validated without OpenCL (this module
never imports pyopencl): the calibration (loaded and checked), the inverse
model for the framing (``Calibration.inverse_for``: refused here when the
model folds over, cannot be inverted over the frame or overflows float32)
and its framing scale, the pixel type, channel count, border and border
value, the requested Newton steps and whether to build the portable core
only.  It pickles (a Dask or multiprocessing worker gets the validated plan,
inverse included, and compiles it on its own device) and derives the
kernel's build options.  An :class:`~unbend.host.engine.Undistorter` is a
plan compiled on a queue: ``plan.compile(device)`` or ``Undistorter(plan,
device=...)``.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV).
"""
from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
from os import PathLike

import numpy as np

from .._validate import fail, finite_float, one_of
from ..calib.calfile import Calibration, calibration_from_dict, load_calibration
from ..calib.fisheye import INVERSE_TERMS as FISHEYE_INVERSE_TERMS, FisheyeInverse
from ..calib.inverse import FRAMINGS, framing_scale
from ..errors import CalibrationError, ImageError
from . import codegen

__all__ = ["UndistortPlan", "DTYPES", "CHANNELS", "BORDERS", "INTERPOLATIONS", "MAX_REFINE",
           "MAX_TERMS", "MODEL_KINDS", "check_format"]

#: supported pixel types -> the DTYPE macro of the kernel (options.cl)
DTYPES = {np.dtype(np.uint8): 0, np.dtype(np.uint16): 1, np.dtype(np.float32): 2}
#: supported channel counts (interleaved HxWxC; 1 also takes HxW)
CHANNELS = (1, 3, 4)
#: border modes -> the kernel's ``border`` argument
BORDERS = {"constant": 0, "replicate": 1}
#: interpolation modes -> the kernel's INTERP macro (kernels/samplers/)
INTERPOLATIONS = {"bilinear": 0, "nearest": 1, "bicubic": 2}
#: the most Newton steps the kernel takes (refine); refine="auto" takes the fewest within
#: the tolerance: wide lenses with framing="fit" need 3 or 4 (their closed form is fitted
#: over a wider field), most lenses 0 to 2
MAX_REFINE = 4
#: radial and tangential terms the kernel takes per model
MAX_TERMS = 9
#: calibration model kinds -> the kernel's INVERSE_KIND (kernels/models/)
MODEL_KINDS = {"brown": 0, "opencv": 1, "opencv-fisheye": 2, "kannala-brandt": 3, "division": 3}
#: the kernel names' pixel-type part (entry.cl)
_DTNAMES = {0: "u8", 1: "u16", 2: "f32"}
_DTYPE_TEXT = "uint8, uint16 or float32"


def check_format(channels, dtype, exc: type = ValueError) -> tuple:
    """``(channels, numpy dtype)`` validated against what the engine takes, or
    ``exc`` naming what is wrong (``ImageError`` for an image's format)."""
    if isinstance(channels, bool) or channels not in CHANNELS:
        if exc is ValueError:
            fail("channels", "1, 3 or 4", channels)
        raise exc(f"unsupported channel count {channels} (expected 1, 3 or 4)")
    try:
        dt = np.dtype(dtype)
    except TypeError:
        fail("dtype", _DTYPE_TEXT, dtype, exc)
    if dt not in DTYPES:
        if exc is ValueError:
            fail("dtype", _DTYPE_TEXT, dt.name)
        raise exc(f"unsupported pixel type {dt.name} (expected {_DTYPE_TEXT})")
    return int(channels), dt


def _check_terms(name: str, model) -> None:
    """A CalibrationError where ``model`` has more terms than the kernel holds."""
    if isinstance(model, FisheyeInverse):
        if len(model.coeffs) > FISHEYE_INVERSE_TERMS:
            raise CalibrationError(f"{name} model: at most {FISHEYE_INVERSE_TERMS} terms m "
                                   f"are supported")
        return
    if len(model.radial) > MAX_TERMS or len(model.tangential) > MAX_TERMS:
        raise CalibrationError(f"{name} model: at most {MAX_TERMS} radial and "
                               f"{MAX_TERMS} tangential terms are supported")


def _portable_from_env() -> bool:
    return os.environ.get("UNBEND_PORTABLE", "") not in ("", "0")


class UndistortPlan:
    """A validated undistortion job for one camera and one image format, without a device.

    Parameters are those of :class:`~unbend.host.engine.Undistorter` (which
    see) except ``device``: ``calibration`` (a Calibration or a file path),
    ``channels``, ``dtype``, ``framing``, ``border``, ``border_value``,
    ``refine`` (``"auto"`` is decided when compiling, on the device's own
    kernel), ``portable`` (``None``: the ``UNBEND_PORTABLE`` environment
    variable, read now) and ``interpolation`` (``bilinear``, ``nearest``,
    ``bicubic``).

    Attributes: ``calibration``, ``channels``, ``dtype``, ``framing``,
    ``border``, ``border_value``, ``refine`` (as requested), ``portable``,
    ``interpolation``,
    ``size`` ``(W, H)``, ``model_kind`` (``brown``, ``opencv``, ``opencv-fisheye``,
    ``kannala-brandt``, ``division``),
    ``forward``, ``opencv``, ``inverse`` (the inverse for the framing; None
    for OpenCV calibrations), ``scale`` (the framing scale), ``length`` (the
    normalising length, half the frame diagonal, pixels).
    Raises ``ValueError`` for bad options and
    :class:`~unbend.errors.CalibrationError` for a calibration no engine can
    use, naming the file and the problem.
    """

    IMAGE_MACROS = ("DTYPE", "CHANNELS", "INTERP")

    def __init__(self, calibration, channels: int = 1, dtype=np.uint8, framing: str = "same",
                 border: str = "constant", border_value: float = 0.0, refine="auto",
                 portable=None, interpolation: str = "bilinear"):
        if isinstance(calibration, (str, PathLike)):
            calibration = load_calibration(calibration)
        if not isinstance(calibration, Calibration):
            fail("calibration", "a Calibration or the path of a calibration file", calibration)
        channels, dt = check_format(channels, dtype)
        one_of(framing, FRAMINGS, "framing")
        one_of(border, BORDERS, "border")
        one_of(interpolation, INTERPOLATIONS, "interpolation")
        bv = finite_float(border_value, "border_value")
        if dt.kind == "u":
            info = np.iinfo(dt)
            if not info.min <= bv <= info.max:
                fail("border_value", f"a value in [{info.min}, {info.max}] for {dt.name}",
                     border_value)
        if refine != "auto" and (isinstance(refine, bool) or refine not in range(MAX_REFINE + 1)):
            fail("refine", f"'auto' or 0 to {MAX_REFINE}", refine)
        if portable is None:
            portable = _portable_from_env()
        elif not isinstance(portable, bool):
            fail("portable", "True, False or None (None: the UNBEND_PORTABLE environment variable)",
                 portable)

        self.calibration = calibration
        self.channels = channels
        self.dtype = dt
        self.framing = framing
        self.border = border
        self.border_value = bv
        self.refine = refine
        self.portable = bool(portable)
        self.interpolation = interpolation
        self.size = tuple(int(s) for s in calibration.image_size)   # (W, H)
        self.forward = calibration.forward
        self.opencv = calibration.opencv
        self.model_kind = self.opencv.kind if self.opencv is not None else "brown"
        if getattr(calibration, "fisheye", None) is not None:    # models/fisheye.cl
            self.model_kind = calibration.fisheye.kind
        if self.opencv is not None:
            # options this calibration cannot take: a CalibrationError (a ValueError) naming
            # the file, so a batch refuses before reading any image
            src = calibration.source or "<calibration>"
            if framing != "same":
                fail(f"{src}: framing", "'same' for an OpenCV calibration (its new_camera_matrix "
                     "does the framing: choose it with new_camera_matrix or alpha when "
                     "importing, e.g. `unbend import-opencv --alpha A`)", framing,
                     CalibrationError)
            if refine not in ("auto", 0) or isinstance(refine, bool):
                fail(f"{src}: refine", "'auto' or 0 for an OpenCV calibration (the kernel "
                     "evaluates OpenCV's closed form exactly: there is nothing to refine)",
                     refine, CalibrationError)
            self.inverse = None
            self.scale = 1.0
        else:
            self.inverse, domain = calibration.inverse_for(framing)
            scale = domain.get("scale") if isinstance(domain, dict) else None
            if scale is None:
                scale = framing_scale(self.forward, self.size, framing)
            self.scale = float(scale)
            for name, m in (("forward", self.forward), ("inverse", self.inverse)):
                _check_terms(name, m)
        w, h = self.size
        #: the normalising length L (half the frame diagonal), pixels
        self.length = 0.5 * math.hypot(w, h)
        if w < 2:
            raise CalibrationError(f"image_size: the engine needs images at least 2 pixels wide, "
                                   f"got {w}x{h}")

    # ------------------------------------------------------------ variants
    def _options(self) -> dict:
        return {"framing": self.framing, "border": self.border, "border_value": self.border_value,
                "refine": self.refine, "portable": self.portable,
                "interpolation": self.interpolation}

    def with_format(self, channels: int, dtype) -> "UndistortPlan":
        """This plan for another pixel format (the calibration and its inverse shared)."""
        channels, dt = check_format(channels, dtype)
        if (channels, dt) == (self.channels, self.dtype):
            return self
        plan = UndistortPlan(self.calibration, channels, dt, **self._options())
        plan.inverse = self.inverse            # the same one (with_inverse's included)
        return plan

    def with_inverse(self, inverse) -> "UndistortPlan":
        """This plan with another closed-form inverse for the same framing (of
        the plan's inverse's type: a Brown model fitted for it, e.g.
        ``calibration.inverse_for(framing, spec="R5P2")``, or a fisheye
        family's :class:`~unbend.calib.fisheye.FisheyeInverse` of the same
        kind): what ``refine="auto"`` switches to where a higher-order inverse
        needs fewer Newton steps (engine.HIGHER_INVERSE)."""
        if self.inverse is None:
            raise ValueError("with_inverse: an OpenCV calibration has no closed-form inverse")
        fish = isinstance(self.inverse, FisheyeInverse)
        if fish != isinstance(inverse, FisheyeInverse) or (fish and inverse.kind != self.inverse.kind):
            raise ValueError(f"with_inverse: expected a {type(self.inverse).__name__} like the "
                             f"plan's, got {type(inverse).__name__}")
        _check_terms("inverse", inverse)
        plan = copy.copy(self)
        plan.inverse = inverse
        return plan

    def rescaled(self, size) -> "UndistortPlan":
        """This plan for images of ``size`` resampled from the calibration's
        (``Calibration.rescaled``; the same aspect ratio, to one pixel)."""
        cal = self.calibration.rescaled(size)
        return self if cal is self.calibration else \
            UndistortPlan(cal, self.channels, self.dtype, **self._options())

    # ------------------------------------------------------------ kernel
    @property
    def kernel_name(self) -> str:
        """The undistort kernel's name (entry.cl)."""
        return "undistort_%s_c%d" % (_DTNAMES[DTYPES[self.dtype]], self.channels)

    def defines(self, vector_width: int, pixels_per_item: int) -> dict:
        """The kernel's ``-D`` macros (validated numbers, codegen) for a device
        that runs ``vector_width`` pixels per vector and ``pixels_per_item``
        per work item; without ``REFINE`` (the Newton steps are decided when
        compiling)."""
        d = {"DTYPE": DTYPES[self.dtype], "CHANNELS": self.channels, "VW": vector_width,
             "PPW": pixels_per_item}
        if self.interpolation != "bilinear":   # bilinear: INTERP's default, the same program
            d["INTERP"] = INTERPOLATIONS[self.interpolation]
        d.update(self.model_defines())
        return d

    def model_defines(self) -> dict:
        """The model's macros (kernels/models/<kind>.cl), by ``model_kind``."""
        if self.model_kind == "opencv":
            return codegen.opencv_defines(self.opencv)
        if self.model_kind == "opencv-fisheye":
            return codegen.opencv_fisheye_defines(self.opencv)
        if self.model_kind in ("kannala-brandt", "division"):
            return self._brown_defines(fisheye=True)
        return self._brown_defines()

    def _brown_defines(self, fisheye: bool = False) -> dict:
        """Brown (INVERSE_KIND 0, the default): the framing of newton.cl and
        the normalised inverse and forward models; ``fisheye``: the same
        framing with the fisheye families' macros (INVERSE_KIND 3,
        codegen.fisheye_defines)."""
        L = self.length
        s = self.scale
        cx, cy = self.forward.centre
        cix, ciy = int(round(cx)), int(round(cy))
        icx, icy = self.inverse.centre
        d = {
            "CXI": cix, "CYI": ciy, "CXF": cx - cix, "CYF": cy - ciy,
            "LEN": L, "INV_SL": 1.0 / (s * L),
            "HAS_SCALE": int(s != 1.0), "SM1": 1.0 / s - 1.0,
            "DCX": (cx - icx) / L, "DCY": (cy - icy) / L,
        }
        if fisheye:
            try:
                d.update(codegen.fisheye_defines(self.forward, self.inverse, L))
            except ValueError as e:
                raise CalibrationError(f"{self.calibration.source or '<calibration>'}: {e}") from None
            return d
        d.update(codegen.model_defines("INV", self.inverse.normalised(L)))
        d.update(codegen.model_defines("FWD", self.forward.normalised(L)))
        return d

    def build_options(self, refine: int, vector_width: int, pixels_per_item: int,
                      image: bool = True) -> list:
        """The build options of the program for ``refine`` steps.  ``image=False``:
        the program the ``maps`` kernel is taken from, without the pixel-format
        macros, so plans that differ only in dtype or channels share it."""
        d = dict(self.defines(vector_width, pixels_per_item), REFINE=int(refine))
        if not image:
            for k in self.IMAGE_MACROS:
                d.pop(k, None)
        return codegen.build_options(d)

    def compile(self, device=None):
        """An :class:`~unbend.host.engine.Undistorter` for this plan on ``device``
        (as the engine's ``device``: None, a spec string, a pyopencl Device,
        Context or CommandQueue)."""
        from .engine import Undistorter

        return Undistorter(self, device=device)

    # ------------------------------------------------------------ images
    @property
    def shape(self) -> tuple:
        """The image shape this plan takes: ``(H, W)`` or ``(H, W, C)``."""
        w, h = self.size
        return (h, w) if self.channels == 1 else (h, w, self.channels)

    def expected(self) -> str:
        """The image format in words (``uint8 HxWx3``)."""
        return f"{self.dtype.name} HxW" + ("" if self.channels == 1 else f"x{self.channels}")

    def check_image(self, image) -> np.ndarray:
        """``image`` as the kernel takes it (a non-native byte order of the
        right type converted), or :class:`ImageError` naming what is wrong."""
        # the common case in few operations (every frame of a stream comes this way)
        if type(image) is np.ndarray and image.dtype is self.dtype and image.shape in self._shapes:
            return image
        if not isinstance(image, np.ndarray):
            raise ImageError(f"image: expected a numpy array ({self.expected()}), "
                             f"got {type(image).__name__}")
        c = self.channels
        shape_ok = (image.ndim == 3 and image.shape[2] == c) or (c == 1 and image.ndim == 2)
        if (not image.dtype.isnative and image.dtype.newbyteorder("=") == self.dtype
                and shape_ok):
            # the same type in the other byte order (e.g. big-endian '>u2' from a
            # FITS or raw reader): converted to native order, the result is native
            image = image.astype(self.dtype)
        if image.dtype != self.dtype or not shape_ok:
            got = image.dtype.name if image.dtype.isnative else \
                f"{image.dtype.name} in non-native byte order ({image.dtype.str})"
            raise ImageError(f"image: expected {self.expected()}, got {got} "
                             f"{tuple(image.shape)}{self._rebuild_hint(image)}")
        w, h = self.size
        if image.shape[:2] != (h, w):
            raise ImageError(f"image: expected size {w}x{h} (W x H, from the calibration), got "
                             f"{image.shape[1]}x{image.shape[0]} (for images resampled from "
                             f"{w}x{h}, build the engine from calibration.rescaled((W, H)))")
        return image

    @functools.cached_property
    def _shapes(self) -> tuple:
        """The array shapes of this format's images (HxW and HxWx1 for one channel)."""
        w, h = self.size
        return ((h, w), (h, w, 1)) if self.channels == 1 else ((h, w, self.channels),)

    def _rebuild_hint(self, image) -> str:
        """What to pass to build an engine for ``image`` (the engine is
        specialised to one dtype and channel count when it compiles)."""
        c = 1 if image.ndim == 2 else (int(image.shape[2]) if image.ndim == 3 else None)
        args = []
        if c in CHANNELS and c != self.channels:
            args.append(f"channels={c}")
        dt = image.dtype.newbyteorder("=")
        if dt in DTYPES and dt != self.dtype:
            args.append(f"dtype=np.{dt.name}")
        if not args:
            return ""
        return (f" -- this engine is compiled for {self.expected()}; for these images pass "
                f"Undistorter(..., {', '.join(args)}) (or leave channels/dtype out: the engine "
                f"takes them from its first image), or call unbend.undistort(image, cal), which "
                f"takes them from the image")

    # ------------------------------------------------------------ identity
    def to_dict(self) -> dict:
        """A JSON-able summary (the options, the size, the model kind, the scale)."""
        return {"image_size": list(self.size), "channels": self.channels,
                "dtype": self.dtype.name, "model": self.model_kind, "framing": self.framing,
                "scale": self.scale, "border": self.border, "border_value": self.border_value,
                "refine": self.refine, "portable": self.portable,
                "interpolation": self.interpolation}

    @property
    def key(self) -> str:
        """A digest of everything the plan's kernels depend on (calibration,
        inverse, options): equal plans share it, across processes."""
        doc = [self.calibration.to_dict(), self.to_dict(),
               self.inverse.to_dict() if self.inverse is not None else None]
        blob = json.dumps(doc, sort_keys=True, default=repr, allow_nan=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    def __eq__(self, other):
        return isinstance(other, UndistortPlan) and other.key == self.key

    def __hash__(self):
        return hash(self.key)

    def __getstate__(self):
        d = dict(self.__dict__)
        cal = d.pop("calibration")
        d["_calibration_doc"] = (cal.to_dict(), cal.source)   # a Calibration holds a lock
        d.pop("forward")
        d.pop("opencv")
        return d

    def __setstate__(self, d):
        doc, source = d.pop("_calibration_doc")
        self.__dict__.update(d)
        self.calibration = calibration_from_dict(doc, source)
        self.forward = self.calibration.forward
        self.opencv = self.calibration.opencv

    def __repr__(self) -> str:
        w, h = self.size
        return (f"UndistortPlan({w}x{h}, channels={self.channels}, dtype={self.dtype.name}, "
                f"model={self.model_kind!r}, framing={self.framing!r}, refine={self.refine!r}"
                + (f", interpolation={self.interpolation!r}" if self.interpolation != "bilinear"
                   else "")
                + (", portable=True" if self.portable else "") + ")")

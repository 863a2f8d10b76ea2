"""Calibration files, format ``unbend-calibration/1`` (JSON).

Shape (extra keys are allowed and kept)::

    {
      "format": "unbend-calibration/1",
      "image_size": [W, H],
      "forward": {"centre": [xc, yc], "radial": [K1, ...],
                  "tangential": [P1, P2, ...], "gain": {"kind": "none"}},
      "inverse": {"centre": [xc, yc], "radial": [k1, ...],
                  "tangential": [p1, p2, ...], "gain": {"kind": "none"},
                  "domain": {"framing": "same", "scale": 1.0}},
      "fit": { ... statistics, free form ... }
    }

Pixel units throughout (r in pixels, pixel centres at integer coordinates,
(0, 0) the centre of the top-left pixel).  ``tangential`` is ``[]`` or has at
least two values.  Gain kinds and parameters: ``none``; ``conic`` {b, alpha};
``zero-order`` {a, b, alpha}; ``first-order`` {a, b, c, alpha}; ``sine``
{a, b, alpha}; alpha in radians.  ``inverse`` may be omitted: it is then
fitted (R3P2, ``same`` framing) when first needed.

Loading validates every field; any problem is a :class:`CalibrationError`
whose message names the file and the field.  Saving writes a temporary file
in the destination directory and renames it, so a file is never half-written.

Validation rules beyond the shape above:

* every number anywhere in the document (``fit`` and extra keys included)
  must be finite: ``NaN``/``Infinity`` tokens and literals that overflow a
  float64 (``1e400``) are rejected, naming the field;
* nesting deeper than :data:`MAX_DEPTH` levels is rejected (so loading,
  saving and re-saving never recurse without bound);
* a gain object holds ``kind`` and exactly that kind's parameters; a
  parameter of another kind is rejected (it would silently do nothing);
* an unknown key inside ``forward``/``inverse``/``inverse.domain`` is
  rejected, naming it and the nearest valid name (``forward.tangental:
  unknown key; did you mean "tangential"?``): a misspelt field would
  otherwise load silently as its default.  The valid names of each section
  come from :data:`SECTION_KEYS` (per model kind; a kind not listed there is
  not checked).  Extra top-level keys are kept (e.g. ``"camera": {...}``),
  except one that is a near-miss of a top-level name (``"imagesize"``),
  which is an error the same way; ``fit`` is free-form.
* Large finite values (``1e308``) are accepted: the file holds float64
  pixel-unit coefficients, and whether a coefficient can be represented in a
  kernel's float32 depends on the normalisation the engine applies
  (``BrownModel.normalised``), so the engine checks the values it actually
  uses when it generates code, not this loader.

Model kinds (a compatible extension of ``unbend-calibration/1``)
-----------------------------------------------------------------

Fisheye kinds (:mod:`unbend.calib.fisheye`), forward = distorted -> undistorted::

    "forward": {"kind": "kannala-brandt", "focal": f, "k": [k1, ...],
                "centre": [xc, yc], "tangential": [] or [P1, P2], "gain": {...}}
    "forward": {"kind": "division", "norm": L, "lambda": [l1, ...],
                "centre": [xc, yc], "tangential": [] or [P1, P2], "gain": {...}}
    "inverse": {"kind": <the forward kind>, "centre": [xc, yc], "length": f or L,
                "base": l1 or 0, "m": [m1, ...], "domain": {...}}

``focal`` / ``norm`` in pixels (> 0), ``k`` (0 to 6 values) and ``lambda``
(1 to 6) dimensionless; the gain object as for Brown.  ``inverse`` is the
closed form of :class:`~unbend.calib.fisheye.FisheyeInverse`.  Loaded,
``Calibration.fisheye`` is the forward model; :meth:`Calibration.inverse_for`
raises :class:`CalibrationError` (no OpenCL kernel runs these kinds).

``forward`` may carry ``"kind"``: ``"brown"`` (the default when absent: the
shape above, unchanged) or ``"opencv"``, OpenCV's pinhole distortion model
(:mod:`unbend.calib.opencv_model`)::

    "forward": {"kind": "opencv",
                "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                "dist_coeffs": [k1, k2, p1, p2, k3, ...],
                "new_camera_matrix": [[fx', 0, cx'], [0, fy', cy'], [0, 0, 1]]}

``dist_coeffs`` has 4, 5, 8, 12 or 14 values in OpenCV's order (``k1, k2,
p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, taux, tauy]]]]``, normalised
units, ``taux``/``tauy`` in radians); ``new_camera_matrix`` is the camera
matrix of the corrected image (default ``camera_matrix``).  Camera matrices
must be plain pinhole matrices (``fx, fy > 0``, zero skew, last row
``[0, 0, 1]``).  Such a file has no ``inverse``: the undistorted ->
distorted direction is OpenCV's own closed form, exactly what
``cv2.initUndistortRectifyMap`` evaluates, so nothing is fitted (an
``inverse`` key is rejected; ``inverse.kind``, if given, must be ``brown``).
Brown fields (``centre``, ``radial``, ``tangential``, ``gain``) in an
``opencv`` forward object are rejected.

Rectification (stereo), for both OpenCV kinds: optional
``"rectification_matrix"`` (``R``, 3x3, a rotation to within 1e-4:
``stereoRectify``'s ``R1``/``R2``, ROS ``rectification_matrix``; absent:
the identity) and ``"projection_matrix"`` (``P``, 3x4 or 3x3 with a pinhole
left 3x3 and ``P[2][3] = 0``: ``stereoRectify``'s ``P1``/``P2``, ROS
``projection_matrix``).  Output pixel ``(u, v)`` then samples the source where
``initUndistortRectifyMap(K, D, R, P)`` does: the ray ``inv(new_K R) (u, v,
1)`` is distorted.  With a ``P``, the new camera matrix is its left 3x3 (a
``new_camera_matrix`` beside it must equal that); the 4th column (the
baseline term ``Tx f``) is kept and written back but not used by the map, as
OpenCV's map uses only the 3x3 part.

``"kind": "opencv-fisheye"``: OpenCV's fisheye (Kannala-Brandt) model
(:mod:`unbend.calib.opencv_fisheye`), the same fields with ``dist_coeffs``
exactly ``[k1, k2, k3, k4]``; evaluated as
``cv2.fisheye.initUndistortRectifyMap(K, D, R, P)``.  Loaded, ``Calibration.opencv`` is
the :class:`~unbend.calib.opencv_model.OpenCVModel` (and ``forward`` is the
same object, ``inverse`` is None); :meth:`Calibration.inverse_for` raises
:class:`CalibrationError` for it, so Brown-only code fails with a clear
message.  For Brown files ``opencv`` is None and nothing else changes.
"""
from __future__ import annotations

import json
import math
import os
import reprlib
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._validate import finite_float, image_size as _image_size
from ..errors import CalibrationError, ConvergenceError
from .model import GAIN_PARAMS, BrownModel, Gain
from .opencv_fisheye import OpenCVFisheyeModel, fisheye_model_from_dict
from .opencv_model import OpenCVModel, model_from_dict
from .fisheye import FISHEYE_KINDS, DivisionModel, FisheyeInverse, FisheyeModel, KannalaBrandtModel
from .fisheye import INVERSE_TERMS as FISHEYE_INVERSE_TERMS

__all__ = ["FORMAT", "Calibration", "load_calibration", "save_calibration", "calibration_from_dict"]

FORMAT = "unbend-calibration/1"
MAX_FILE_BYTES = 16 * 1024 * 1024
MAX_TERMS = 9
#: Deepest nesting of objects/lists accepted anywhere in a document.
MAX_DEPTH = 64
#: Values of ``forward.kind`` (absent means ``brown``).
MODEL_KINDS = ("brown", "opencv", "opencv-fisheye") + FISHEYE_KINDS
#: the kinds held by ``Calibration.opencv`` (OpenCV's own closed forms, no inverse)
OPENCV_KINDS = ("opencv", "opencv-fisheye")
#: Top-level names of a calibration document (other top-level keys are kept as extras).
TOP_LEVEL_KEYS = ("format", "image_size", "forward", "inverse", "fit")
#: Valid keys of each checked section, by section name (``forward.<kind>``,
#: ``inverse``, ``domain``); a model kind adds its own ``forward.<kind>`` entry.
SECTION_KEYS = {
    "forward.brown": ("kind", "centre", "radial", "tangential", "gain"),
    "forward.opencv": ("kind", "camera_matrix", "dist_coeffs", "new_camera_matrix",
                       "rectification_matrix", "projection_matrix"),
    "forward.opencv-fisheye": ("kind", "camera_matrix", "dist_coeffs", "new_camera_matrix",
                               "rectification_matrix", "projection_matrix"),
    "forward.kannala-brandt": ("kind", "centre", "focal", "k", "tangential", "gain"),
    "forward.division": ("kind", "centre", "norm", "lambda", "tangential", "gain"),
    "inverse": ("kind", "centre", "radial", "tangential", "gain", "domain"),
    "inverse.fisheye": ("kind", "centre", "length", "base", "m", "domain"),
    "domain": ("framing", "scale", "max_fov"),
}


@dataclass
class Calibration:
    """A validated calibration: the forward model, its inverse, and how it was fitted.

    ``image_size`` is ``(W, H)``.  ``inverse`` maps undistorted -> distorted
    and is valid on ``domain`` (``{"framing": ..., "scale": ...}``).  Use
    :meth:`inverse_for` to get an inverse for another framing: it refits
    (linear, fast) rather than extrapolating.

    ``opencv`` is set (an :class:`~unbend.calib.opencv_model.OpenCVModel`)
    for calibrations of kind ``opencv``; ``forward`` is then the same object
    and ``inverse`` None (OpenCV's model is its own closed-form inverse).
    """

    image_size: tuple[int, int]
    forward: BrownModel
    inverse: BrownModel | None = None
    domain: dict = field(default_factory=lambda: {"framing": "same", "scale": 1.0})
    fit: dict = field(default_factory=dict)
    source: str | None = None
    extra: dict = field(default_factory=dict)
    opencv: OpenCVModel | OpenCVFisheyeModel | None = None
    #: set (the forward :class:`~unbend.calib.fisheye.FisheyeModel`) for the fisheye kinds
    fisheye: FisheyeModel | None = None
    _inverse_cache: dict = field(default_factory=dict, repr=False, compare=False)
    _lock: Any = field(default_factory=threading.Lock, repr=False, compare=False)
    _checked: dict = field(default_factory=dict, repr=False, compare=False)

    def inverse_for(self, framing: str = "same", spec: str | None = None):
        """``(inverse_model, domain)`` valid for ``framing``.

        Returns the stored inverse when its domain matches; otherwise fits one
        for that framing (same shape as the stored inverse, R3P2 if none) and
        caches it on this object.

        First checks, once per framing, that the calibration can be used at all
        (:meth:`check_invertible`): a model that folds over, cannot be inverted
        over the output frame, or whose coefficients a float32 kernel cannot
        hold raises :class:`CalibrationError` naming the file and where.  The
        engine gets its inverse here, so it never builds a kernel for such a
        model.
        """
        from .inverse import fit_inverse

        if self.fisheye is not None:
            return self._fisheye_inverse_for(framing)
        if self.opencv is not None:
            kind = getattr(self.opencv, "kind", "opencv")
            raise CalibrationError(
                f"{self.source or '<calibration>'}: forward.kind '{kind}': this calibration has no "
                f"Brown inverse to fit; its undistorted -> distorted map is OpenCV's closed form "
                f"(Calibration.opencv: distort(), maps())")
        scale = self.check_invertible(framing)
        if spec is None and self.inverse is not None and self.domain.get("framing") == framing:
            return self.inverse, dict(self.domain)
        if spec is None:
            spec = _spec_name(self.inverse) if self.inverse is not None else "R3P2"
        key = (framing, spec)
        with self._lock:
            hit = self._inverse_cache.get(key)
            if hit is None:
                gain = self.inverse.gain.kind if self.inverse is not None else None
                try:
                    fitted = fit_inverse(self.forward, self.image_size, framing, spec=spec,
                                         gain=gain, scale=scale)
                except (CalibrationError, ConvergenceError) as e:
                    raise CalibrationError(f"{self.source or '<calibration>'}: forward: {e}") from None
                hit = (fitted.model, fitted.domain)
                self._inverse_cache[key] = hit
        return hit

    @property
    def max_fov(self) -> float:
        """The widest view (degrees) that the ``fit`` and ``fill`` framings of a
        fisheye-family correction show (:func:`~unbend.calib.inverse.framing_scale`):
        ``inverse.domain.max_fov`` as ``unbend calibrate --max-fov`` stored it, else
        :data:`~unbend.calib.inverse.DEFAULT_MAX_FOV` (150).  Other models ignore it."""
        from .inverse import DEFAULT_MAX_FOV

        return float(self.domain.get("max_fov", DEFAULT_MAX_FOV)) if self.domain else DEFAULT_MAX_FOV

    def _fisheye_inverse_for(self, framing: str):
        """Fisheye kinds: the stored closed-form inverse when its framing matches, else one
        fitted (:func:`~unbend.calib.fisheye.fit_closed_form_inverse`) over that framing's
        output frame.  The closed form has no angular gain: with one on the forward
        model, the engine's Newton steps (models/fisheye.cl) correct for it."""
        import numpy as np

        from .fisheye import fit_closed_form_inverse
        from .inverse import FRAMINGS, fold_check, framing_scale
        from .reference import output_positions

        src = self.source or "<calibration>"
        fw = self.fisheye
        if framing not in FRAMINGS:
            raise CalibrationError(f"{src}: framing: expected one of {', '.join(FRAMINGS)}, got {framing!r}")
        with self._lock:
            hit = self._inverse_cache.get((framing, "fisheye"))
        if hit is not None:
            return hit
        with np.errstate(all="ignore"):
            fold = fold_check(fw, self.image_size)
        if fold is not None:
            raise CalibrationError(f"{src}: forward: the correction folds the frame over near "
                                   f"({fold[0]:.1f}, {fold[1]:.1f}) px; recalibrate")
        try:
            scale = framing_scale(fw, self.image_size, framing, max_fov=self.max_fov)
        except CalibrationError as e:
            raise CalibrationError(f"{src}: forward: {e}") from None
        if (isinstance(self.inverse, FisheyeInverse) and self.domain.get("framing") == framing
                and abs(float(self.domain.get("scale", 1.0)) - scale) <= 1e-6 * scale):
            hit = (self.inverse, dict(self.domain))
        else:
            w, h = self.image_size
            px, py = output_positions((w, h), fw.centre, scale)
            st = max(1, int(math.ceil(math.sqrt(w * h / 2.5e5))))
            inv, _ = fit_closed_form_inverse(fw, px[::st, ::st], py[::st, ::st])
            hit = (inv, {"framing": framing, "scale": scale, "max_fov": self.max_fov})
        with self._lock:
            self._inverse_cache[(framing, "fisheye")] = hit
        return hit

    def check_invertible(self, framing: str = "same") -> float:
        """Check that this (Brown) calibration can correct images in ``framing``;
        return the framing scale.

        Raises :class:`CalibrationError` naming the file and the field or the
        place, for:

        * a centre or a coefficient the float32 kernel cannot hold: a centre
          beyond +-2**31 px, or a coefficient that overflows float32 in the
          normalised units the engine uses (``BrownModel.normalised``, r over
          half the frame diagonal) -- e.g. ``radial: [1e308]`` loads (finite
          float64) but is refused here;
        * a forward map that folds over inside the source frame (the Jacobian
          determinant of Eq 6-1 is <= 0 somewhere: ``inverse.fold_check``, the
          same test ``unbend calibrate`` applies before writing a file);
        * a forward map without an inverse over the output frame of
          ``framing``: the float64 Newton inverse (``reference.invert``) fails
          at some of up to 64 x 64 sampled output pixels (edges included) --
          the test ``fit_inverse`` applies to its grid, applied to stored
          inverses too;
        * a stored inverse whose ``domain.scale`` is not the scale this
          framing gives the forward model, or that lands further than the
          frame diagonal from the exact inverse.

        Done once per framing (cached); a few milliseconds.
        """
        with self._lock:
            hit = self._checked.get(framing)
        if hit is not None:
            return hit
        scale = _check_invertible(self, framing)
        with self._lock:
            self._checked[framing] = scale
        return scale

    def rescaled(self, size) -> "Calibration":
        """This calibration for images of ``size`` ``(W, H)`` resampled from
        ``image_size`` by one factor ``s = W / image_size[0]`` (the same
        lens, e.g. a video recorded at a lower resolution): see
        :meth:`BrownModel.rescaled` / :meth:`OpenCVModel.rescaled`.

        The height must match ``s`` to within one pixel
        (``|H - s * image_size[1]| <= 1``): a different aspect ratio is a
        crop or an anamorphic resample, which no isotropic rescale
        describes -- :class:`CalibrationError` saying so.  A stored inverse is
        kept for ``same`` framing (rescaled the same way); for ``fit`` and
        ``fill`` it is dropped and refitted on use.  The fit statistics (in
        the old pixels) move to ``fit["rescaled_from"]``.
        """
        from .._validate import image_size as check_size

        src = self.source or "<calibration>"
        w, h = check_size(size, "size")
        w0, h0 = self.image_size
        if (w, h) == (w0, h0):
            return self
        s = w / w0
        if not abs(h - s * h0) <= 1.0:
            raise CalibrationError(
                f"{src}: calibrated for {w0}x{h0}, images are {w}x{h}: not the same aspect ratio "
                f"(x{s:.6g} across, x{h / h0:.6g} down), so the calibration cannot be rescaled; "
                f"the images are cropped or resampled unevenly -- recalibrate at {w}x{h}")
        fit = {"rescaled_from": {"image_size": [w0, h0], "scale": s, "fit": _jsonable(self.fit)}}
        if self.fisheye is not None:
            fwd = self.fisheye.rescaled(s)
            inv = None
            if isinstance(self.inverse, FisheyeInverse) and self.domain.get("framing") == "same":
                t = 0.5 * s - 0.5
                i = self.inverse
                inv = FisheyeInverse(i.kind, (i.centre[0] * s + t, i.centre[1] * s + t),
                                     i.length * s, i.coeffs, i.base)
            dom = dict(self.domain) if inv is not None else {"framing": "same", "scale": 1.0}
            if "max_fov" in self.domain:          # the view limit is the user's, at any size
                dom["max_fov"] = float(self.domain["max_fov"])
            return Calibration((w, h), fwd, inv, dom, fit, self.source, dict(self.extra),
                               fisheye=fwd)
        if self.opencv is not None:
            ocv = self.opencv.rescaled(s)
            return Calibration((w, h), ocv, None, dict(self.domain), fit, self.source,
                               dict(self.extra), ocv)
        inverse, domain = None, {"framing": "same", "scale": 1.0}
        if self.inverse is not None and self.domain.get("framing") == "same":
            inverse, domain = self.inverse.rescaled(s), dict(self.domain)
        return Calibration((w, h), self.forward.rescaled(s), inverse, domain, fit, self.source,
                           dict(self.extra))

    def to_dict(self) -> dict:
        out: dict = _jsonable(dict(self.extra))
        out["format"] = FORMAT
        out["image_size"] = [int(self.image_size[0]), int(self.image_size[1])]
        if self.opencv is not None:
            out["forward"] = self.opencv.to_dict()
            out["fit"] = _jsonable(self.fit)
            return out
        out["forward"] = self.forward.to_dict()
        if self.inverse is not None:
            inv = self.inverse.to_dict()
            inv["domain"] = {"framing": self.domain.get("framing", "same"),
                             "scale": float(self.domain.get("scale", 1.0))}
            if "max_fov" in self.domain:
                inv["domain"]["max_fov"] = float(self.domain["max_fov"])
            out["inverse"] = inv
        out["fit"] = _jsonable(self.fit)
        return out


#: float32's largest finite value: what a kernel constant may be
_F32_MAX = 3.4028234663852886e38
#: the kernel keeps the rounded centre in an int32
_CENTRE_LIMIT = 2.0 ** 31 - 1
#: output pixels per axis sampled by the invertibility check (edges included)
_CHECK_GRID = 64


def _check_invertible(cal: "Calibration", framing: str) -> float:
    """:meth:`Calibration.check_invertible`; returns the framing scale."""
    import numpy as np

    from .inverse import FRAMINGS, fold_check, framing_scale
    from .reference import invert, output_positions

    src = cal.source or "<calibration>"
    if framing not in FRAMINGS:
        raise CalibrationError(f"{src}: framing: expected one of {', '.join(FRAMINGS)}, got {framing!r}")
    w, h = (int(v) for v in cal.image_size)
    L = 0.5 * math.hypot(w, h)
    models = [("forward", cal.forward)] + ([("inverse", cal.inverse)] if cal.inverse is not None else [])
    for name, m in models:
        _check_kernel_range(src, name, m, L)
    with np.errstate(all="ignore"):
        fold = fold_check(cal.forward, (w, h))
        if fold is not None:
            raise CalibrationError(
                f"{src}: forward: the correction folds the frame over near ({fold[0]:.1f}, "
                f"{fold[1]:.1f}) px (Jacobian determinant {fold[2]:.3g} <= 0), so it has no inverse "
                f"there and no image can be corrected with it; recalibrate (unbend calibrate "
                f"refuses such fits) or use a model with fewer terms")
        try:
            scale = framing_scale(cal.forward, (w, h), framing)
        except CalibrationError as e:
            raise CalibrationError(f"{src}: forward: {e}") from None
        stored_scale = None
        if cal.inverse is not None and cal.domain.get("framing") == framing:
            stored_scale = float(cal.domain.get("scale", 1.0))
        px, py = output_positions((w, h), cal.forward.centre, scale)
        iy = np.unique(np.linspace(0, h - 1, min(h, _CHECK_GRID)).round().astype(int))
        ix = np.unique(np.linspace(0, w - 1, min(w, _CHECK_GRID)).round().astype(int))
        px, py = px[np.ix_(iy, ix)], py[np.ix_(iy, ix)]
        res = invert(cal.forward, px, py)
    if res.n_failed:
        bad = np.flatnonzero(~res.converged.ravel())[:3]
        where = ", ".join(f"output pixel ({ix[i % ix.size]}, {iy[i // ix.size]})" for i in bad)
        raise CalibrationError(
            f"{src}: forward: the correction cannot be inverted at {res.n_failed} of "
            f"{res.converged.size} sampled output pixels of the {framing!r} frame (scale "
            f"{scale:.6g}), e.g. {where}: no source position maps there (the model folds over "
            f"or runs away beyond the frame); recalibrate, use a model with fewer terms, or "
            f"another framing")
    if stored_scale is not None and not abs(stored_scale - scale) <= 1e-6 * scale:
        # the stored inverse was fitted for another output frame than this forward
        # model's framing gives: using it would frame the image differently
        raise CalibrationError(
            f"{src}: inverse.domain.scale: {stored_scale!r} is not the {framing!r} scale of the "
            f"forward model ({scale:.9g}): the stored inverse was fitted for another frame; "
            f"remove \"inverse\" from the file to have it refitted")
    if cal.inverse is not None and cal.domain.get("framing") == framing:
        # a stored inverse that lands further than the frame diagonal from the exact
        # inverse does not invert this forward model at all (Newton steps cannot save it)
        with np.errstate(all="ignore"):
            x, y = cal.inverse.apply(px, py)
            miss = np.hypot(x - res.x, y - res.y)
        worst = np.argmax(np.where(np.isfinite(miss), miss, np.inf))
        if not miss.ravel()[worst] <= 2.0 * L:
            i = int(worst)
            raise CalibrationError(
                f"{src}: inverse: does not invert the forward model: at output pixel "
                f"({ix[i % ix.size]}, {iy[i // ix.size]}) it gives a source position "
                f"{miss.ravel()[i]:.3g} px from the exact one (more than the frame diagonal, "
                f"{2.0 * L:.4g} px); remove \"inverse\" from the file to have it refitted")
    return scale


def _check_kernel_range(src: str, name: str, m: BrownModel, L: float) -> None:
    """Coefficients and centre representable by the float32/int32 kernel constants."""
    for i, c in enumerate(m.centre):
        if not abs(c) <= _CENTRE_LIMIT:
            raise CalibrationError(f"{src}: {name}.centre[{i}]: expected a position within "
                                   f"+-{_CENTRE_LIMIT:.0f} px (the kernel's int32), got {c!r}")
    terms = [(f"radial[{i}]", k, 2 * (i + 1)) for i, k in enumerate(m.radial)]
    terms += [(f"tangential[{j}]", p, 1 if j < 2 else 2 * (j - 1)) for j, p in enumerate(m.tangential)]
    for field_, v, power in terms:
        try:
            n = v * L ** power
        except OverflowError:
            n = math.inf
        if not abs(n) <= _F32_MAX:
            raise CalibrationError(
                f"{src}: {name}.{field_}: {v!r} is too large for the kernel: in the normalised "
                f"units it runs in (r over {L:.6g} px, half the frame diagonal) it is {n:.3g}, "
                f"beyond float32 (|x| <= 3.4e38)")
    for pname, v in m.gain.params.items():
        if pname != "alpha" and not abs(v) <= _F32_MAX:
            raise CalibrationError(f"{src}: {name}.gain.{pname}: {v!r} is beyond float32 "
                                   f"(|x| <= 3.4e38), the kernel's precision")


def _spec_name(model: BrownModel) -> str:
    n = max(len(model.radial), 1)
    m = len(model.tangential)
    return "R" + (str(n) if n != 1 else "") + (f"P{m}" if m else "")


def _jsonable(obj):
    """Make ``fit`` statistics JSON-safe (non-finite floats become None)."""
    if type(obj) is float:  # the common case, fast
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    try:
        f = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    if float(f).is_integer() and hasattr(obj, "dtype") and obj.dtype.kind in "iu":
        return int(obj)  # int(f) would round integers beyond 2**53
    return f if math.isfinite(f) else None


# --------------------------------------------------------------- validation
class _Constant:
    """A ``NaN``/``Infinity``/``-Infinity`` token read from the JSON text.

    Kept (instead of failing inside the parser) so that validation can name
    the field that holds it; it is never a valid value."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


def _did_you_mean(key: str, valid) -> str:
    """``'; did you mean "x"?'`` for the nearest valid name, or ``''``."""
    import difflib

    hit = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.6)
    if not hit:
        hit = difflib.get_close_matches(str(key).lower(), [v.lower() for v in valid], n=1, cutoff=0.6)
        hit = [v for v in valid if hit and v.lower() == hit[0]]
    return f'; did you mean "{hit[0]}"?' if hit else ""


def _check_keys(ctx: "_Ctx", d: dict, where: str, valid, ignore=()) -> None:
    """Reject keys of ``d`` not in ``valid`` (``ignore``: keys another check reports)."""
    for key in d:
        if key not in valid and key not in ignore:
            raise CalibrationError(
                f"{ctx.source}: {where}.{key}: unknown key{_did_you_mean(key, valid)} "
                f"(valid: {', '.join(valid)})")


def _check_top_level(ctx: "_Ctx", d: dict) -> None:
    """Extra top-level keys are allowed, but not a near-miss of a top-level name."""
    import difflib

    for key in d:
        if key in TOP_LEVEL_KEYS or not isinstance(key, str):
            continue
        if difflib.get_close_matches(key.lower(), TOP_LEVEL_KEYS, n=1, cutoff=0.8):
            raise CalibrationError(f"{ctx.source}: {key}: unknown key{_did_you_mean(key, TOP_LEVEL_KEYS)}"
                                   f" (extra top-level keys are kept, but this one looks like a "
                                   f"misspelt name)")


def _check_tree(ctx: "_Ctx", doc: dict) -> None:
    """Reject non-finite numbers and over-deep nesting anywhere in ``doc``.

    Iterative (no recursion), so any document the JSON parser accepted is
    checked without a RecursionError; paths are only built for containers
    and offending values, so long lists of numbers are cheap."""
    stack = [(doc, "", 0)]
    while stack:
        value, where, depth = stack.pop()
        if depth >= MAX_DEPTH:
            top = where if len(where) <= 60 else where[:57] + "..."
            raise CalibrationError(f"{ctx.source}: {top or 'document'}: expected at most "
                                   f"{MAX_DEPTH} levels of nesting, got deeper")
        is_dict = isinstance(value, dict)
        for k, v in (value.items() if is_dict else enumerate(value)):
            if isinstance(v, float):
                if math.isfinite(v):
                    continue
            elif not isinstance(v, (dict, list, _Constant)):
                continue
            w = (f"{where}.{k}" if where else str(k)) if is_dict else f"{where}[{k}]"
            if isinstance(v, (dict, list)):
                stack.append((v, w, depth + 1))
            elif isinstance(v, _Constant):
                raise ctx.err(w, "a finite number (NaN and Infinity are not allowed)", v)
            else:
                raise ctx.err(w, "a finite number", v)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 6, 4, 60, 60


class _Ctx:
    def __init__(self, source: str | None):
        self.source = source or "<calibration>"

    def err(self, where: str, expected: str, got: Any) -> CalibrationError:
        text = _REPR.repr(got)  # bounded: safe on huge or deeply nested values
        if len(text) > 80:
            text = text[:77] + "..."
        return CalibrationError(f"{self.source}: {where}: expected {expected}, got {text}")

    def number(self, value, where) -> float:
        try:
            return finite_float(value, where, CalibrationError)
        except CalibrationError:
            raise self.err(where, "a finite number", value) from None

    def obj(self, value, where) -> dict:
        if not isinstance(value, dict):
            raise self.err(where, "an object", value)
        return value

    def numbers(self, value, where, length=None, min_length=0, max_length=None) -> list[float]:
        if not isinstance(value, list):
            raise self.err(where, "a list of numbers", value)
        if length is not None and len(value) != length:
            raise self.err(where, f"a list of {length} numbers", value)
        if len(value) < min_length:
            raise self.err(where, f"at least {min_length} numbers", value)
        if max_length is not None and len(value) > max_length:
            raise self.err(where, f"at most {max_length} numbers", value)
        return [self.number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _model(ctx: _Ctx, d: Any, where: str) -> BrownModel:
    d = ctx.obj(d, where)
    _check_keys(ctx, d, where, SECTION_KEYS["inverse" if where == "inverse" else "forward.brown"])
    for key in ("centre", "radial", "tangential", "gain"):
        if key not in d:
            raise CalibrationError(f"{ctx.source}: {where}.{key}: missing")
    centre = ctx.numbers(d["centre"], f"{where}.centre", length=2)
    radial = ctx.numbers(d["radial"], f"{where}.radial", max_length=MAX_TERMS)
    tang = ctx.numbers(d["tangential"], f"{where}.tangential", max_length=MAX_TERMS)
    if len(tang) == 1:
        raise ctx.err(f"{where}.tangential", "[] or at least two values [P1, P2, ...]", d["tangential"])
    g = ctx.obj(d["gain"], f"{where}.gain")
    kind = g.get("kind")
    if not isinstance(kind, str) or kind not in GAIN_PARAMS:
        raise ctx.err(f"{where}.gain.kind", "one of " + ", ".join(GAIN_PARAMS), kind)
    params = {}
    for name in GAIN_PARAMS[kind]:
        if name not in g:
            raise CalibrationError(f"{ctx.source}: {where}.gain.{name}: missing (gain kind {kind!r})")
        params[name] = ctx.number(g[name], f"{where}.gain.{name}")
    for name in g:
        if name != "kind" and name not in GAIN_PARAMS[kind]:
            raise CalibrationError(
                f"{ctx.source}: {where}.gain.{name}: not a parameter of gain kind {kind!r} "
                f"(expected only {', '.join(GAIN_PARAMS[kind]) or 'kind'})")
    return BrownModel(tuple(centre), tuple(radial), tuple(tang), Gain(kind, params))


def _kind(ctx: _Ctx, d: Any, where: str) -> str:
    """``d["kind"]`` of a forward/inverse object (``brown`` when absent)."""
    if not isinstance(d, dict) or "kind" not in d:
        return "brown"
    kind = d["kind"]
    if not isinstance(kind, str) or kind not in MODEL_KINDS:
        raise ctx.err(f"{where}.kind", "one of " + ", ".join(MODEL_KINDS), kind)
    return kind


def _opencv_model(ctx: _Ctx, d: dict, where: str, kind: str = "opencv"):
    build = fisheye_model_from_dict if kind == "opencv-fisheye" else model_from_dict
    return build(d, where, ctx.err, lambda f: CalibrationError(f"{ctx.source}: {f}: missing"))


def _fisheye_model(ctx: _Ctx, d: dict, where: str) -> FisheyeModel:
    """``forward`` of kind ``kannala-brandt`` / ``division`` (see the module docstring)."""
    kind = d["kind"]
    length_key, coeff_key = ("focal", "k") if kind == "kannala-brandt" else ("norm", "lambda")
    for key in ("centre", length_key, coeff_key, "tangential", "gain"):
        if key not in d:
            raise CalibrationError(f"{ctx.source}: {where}.{key}: missing (forward.kind {kind!r})")
    for key in ("radial", "camera_matrix", "dist_coeffs"):
        if key in d:
            raise CalibrationError(f"{ctx.source}: {where}.{key}: not a field of forward.kind "
                                   f"{kind!r} (it has {length_key}, {coeff_key}, centre, "
                                   f"tangential, gain)")
    centre = ctx.numbers(d["centre"], f"{where}.centre", length=2)
    length = ctx.number(d[length_key], f"{where}.{length_key}")
    if not 0 < length <= 1e7:
        raise ctx.err(f"{where}.{length_key}", "a positive length in pixels (at most 1e7)", d[length_key])
    coeffs = ctx.numbers(d[coeff_key], f"{where}.{coeff_key}", max_length=6)
    if kind == "division" and not coeffs:
        raise ctx.err(f"{where}.{coeff_key}", "at least one value", d[coeff_key])
    tang = ctx.numbers(d["tangential"], f"{where}.tangential", max_length=2)
    if len(tang) == 1:
        raise ctx.err(f"{where}.tangential", "[] or [P1, P2]", d["tangential"])
    gain = _model(ctx, {"centre": centre, "radial": [], "tangential": [], "gain": d["gain"]},
                  where).gain
    if kind == "kannala-brandt":
        return KannalaBrandtModel(tuple(centre), tuple(coeffs), tuple(tang), gain, focal=length)
    return DivisionModel(tuple(centre), tuple(coeffs), tuple(tang), gain, norm=length)


def _domain(ctx: _Ctx, dom) -> dict:
    """Validate an ``inverse.domain`` object: ``{"framing": ..., "scale": ...}``."""
    dom = ctx.obj(dom, "inverse.domain")
    _check_keys(ctx, dom, "inverse.domain", SECTION_KEYS["domain"])
    framing = dom.get("framing")
    if framing not in ("same", "fit", "fill", "custom"):
        raise ctx.err("inverse.domain.framing", "one of 'same', 'fit', 'fill', 'custom'", framing)
    if "scale" not in dom:
        raise CalibrationError(f"{ctx.source}: inverse.domain.scale: missing")
    scale = ctx.number(dom["scale"], "inverse.domain.scale")
    if not 1e-3 <= scale <= 1e3:
        raise ctx.err("inverse.domain.scale", "a scale between 1e-3 and 1e3", dom["scale"])
    out = {"framing": framing, "scale": scale}
    if "max_fov" in dom:
        fov = ctx.number(dom["max_fov"], "inverse.domain.max_fov")
        if not 0 < fov < 180:
            raise ctx.err("inverse.domain.max_fov", "an angle between 0 and 180 degrees (exclusive)",
                          dom["max_fov"])
        out["max_fov"] = fov
    return out


def _fit_and_extra(ctx: _Ctx, d: dict) -> tuple[dict, dict]:
    """The document's ``fit`` object (checked) and its unknown top-level keys, kept as they are."""
    fit = d.get("fit", {})
    if not isinstance(fit, dict):
        raise ctx.err("fit", "an object", fit)
    extra = {k: v for k, v in d.items() if k not in ("format", "image_size", "forward", "inverse", "fit")}
    return fit, extra


def _fisheye_calibration(ctx: _Ctx, d: dict, size, source) -> Calibration:
    # Brown and OpenCV fields get _fisheye_model's own, clearer, message
    _check_keys(ctx, d["forward"], "forward", SECTION_KEYS[f"forward.{d['forward']['kind']}"],
                ignore=SECTION_KEYS["forward.brown"] + ("camera_matrix", "dist_coeffs"))
    forward = _fisheye_model(ctx, d["forward"], "forward")
    inverse, domain = None, {"framing": "same", "scale": 1.0}
    inv = d.get("inverse")
    if inv is not None:
        inv = ctx.obj(inv, "inverse")
        _check_keys(ctx, inv, "inverse", SECTION_KEYS["inverse.fisheye"])
        if inv.get("kind") != forward.kind:
            raise ctx.err("inverse.kind", f"{forward.kind!r} (the closed form of the forward kind)",
                          inv.get("kind"))
        for key in ("centre", "length", "base", "m"):
            if key not in inv:
                raise CalibrationError(f"{ctx.source}: inverse.{key}: missing")
        c = ctx.numbers(inv["centre"], "inverse.centre", length=2)
        L = ctx.number(inv["length"], "inverse.length")
        if not L > 0:
            raise ctx.err("inverse.length", "a positive length in pixels", inv["length"])
        inverse = FisheyeInverse(forward.kind, tuple(c), L,
                                 tuple(ctx.numbers(inv["m"], "inverse.m", max_length=FISHEYE_INVERSE_TERMS)),
                                 ctx.number(inv["base"], "inverse.base"))
        if "domain" in inv:
            domain = _domain(ctx, inv["domain"])
    fit, extra = _fit_and_extra(ctx, d)
    return Calibration(size, forward, inverse, domain, fit, source, extra, fisheye=forward)


def calibration_from_dict(d: Any, source: str | None = None) -> Calibration:
    """Validate a decoded calibration document and build a :class:`Calibration`."""
    ctx = _Ctx(source)
    d = ctx.obj(d, "document")
    fmt = d.get("format")
    if fmt != FORMAT:
        raise ctx.err("format", repr(FORMAT), fmt)
    _check_tree(ctx, d)
    _check_top_level(ctx, d)
    if "image_size" not in d:
        raise CalibrationError(f"{ctx.source}: image_size: missing")
    try:
        size = _image_size(d["image_size"], "image_size", CalibrationError)
    except CalibrationError:
        raise ctx.err("image_size", "[W, H] with two positive integers (at most 65536)",
                      d["image_size"]) from None
    if "forward" not in d:
        raise CalibrationError(f"{ctx.source}: forward: missing")
    kind = _kind(ctx, d["forward"], "forward")
    if kind != "brown" and f"forward.{kind}" in SECTION_KEYS and isinstance(d["forward"], dict):
        # Brown fields in another kind's object get that kind's own, clearer, message
        _check_keys(ctx, d["forward"], "forward", SECTION_KEYS[f"forward.{kind}"],
                    ignore=SECTION_KEYS["forward.brown"])
    if kind in FISHEYE_KINDS:
        return _fisheye_calibration(ctx, d, size, source)
    if kind in OPENCV_KINDS:
        opencv = _opencv_model(ctx, d["forward"], "forward", kind)
        if d.get("inverse") is not None:
            raise ctx.err("inverse", f"no inverse with forward.kind '{kind}' (OpenCV's model is its "
                          "own closed-form undistorted -> distorted map)", d["inverse"])
        fit, extra = _fit_and_extra(ctx, d)
        return Calibration(size, opencv, None, {"framing": "same", "scale": 1.0}, fit, source, extra,
                           opencv=opencv)
    forward = _model(ctx, d["forward"], "forward")
    inverse = None
    domain = {"framing": "same", "scale": 1.0}
    if "inverse" in d and d["inverse"] is not None:
        if _kind(ctx, d["inverse"], "inverse") != "brown":
            raise ctx.err("inverse.kind", "'brown' (an OpenCV model goes in forward, with no "
                          "inverse)", d["inverse"]["kind"])
        inverse = _model(ctx, d["inverse"], "inverse")
        inv = d["inverse"]
        if "domain" in inv:
            domain = _domain(ctx, inv["domain"])
    fit, extra = _fit_and_extra(ctx, d)
    return Calibration(size, forward, inverse, domain, fit, source, extra)


def load_calibration(path) -> Calibration:
    """Read and validate a calibration file (``unbend-calibration/1``).

    Raises :class:`CalibrationError` naming the file and the field for any
    problem: unreadable, not JSON, too large, a missing key, a wrong length,
    a non-finite or non-numeric value, an unknown gain kind.
    """
    p = Path(path)
    src = str(path)
    try:
        st = p.stat()
    except OSError as e:
        raise CalibrationError(f"{src}: cannot read: {e.strerror or e}") from None
    if not p.is_file():
        raise CalibrationError(f"{src}: not a file")
    if st.st_size > MAX_FILE_BYTES:
        raise CalibrationError(f"{src}: file is {st.st_size} bytes; a calibration is at most {MAX_FILE_BYTES}")
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)  # bounded even if the file grows meanwhile
        if len(data) > MAX_FILE_BYTES:
            raise CalibrationError(f"{src}: file is over {MAX_FILE_BYTES} bytes, the most a "
                                   f"calibration may be")
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{src}: cannot read: {e}") from None
    try:
        doc = json.loads(text, parse_constant=_Constant)
    except (ValueError, RecursionError) as e:
        raise CalibrationError(f"{src}: not valid JSON: {e}") from None
    return calibration_from_dict(doc, src)


def save_calibration(cal: Calibration, path) -> None:
    """Write ``cal`` to ``path`` atomically (temporary file + rename)."""
    doc = cal.to_dict()
    calibration_from_dict(json.loads(json.dumps(doc)), str(path))  # never write what we cannot read
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    if len(text.encode("utf-8")) > MAX_FILE_BYTES:
        # indentation can push a large (but loadable) document past the size limit of
        # load_calibration; the compact form is the same document
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n"
        if len(text.encode("utf-8")) > MAX_FILE_BYTES:
            raise CalibrationError(f"{path}: the calibration would be {len(text.encode('utf-8'))} "
                                   f"bytes, over the {MAX_FILE_BYTES} a calibration file may be "
                                   f"(trim the fit statistics or extra keys); nothing was written")
    atomic_write_text(path, text)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same directory."""
    p = Path(path)
    directory = p.parent if str(p.parent) else Path(".")
    try:  # keep the mode of the file we replace; a new file gets 0666 & ~umask
        mode = os.stat(p).st_mode & 0o7777
    except OSError:
        mode = 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)
    except OSError as e:   # name the file the user asked for, not the temporary one
        raise OSError(e.errno, e.strerror, str(path)) from None
    try:
        os.chmod(tmp, mode)  # mkstemp creates 0600
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise


_umask_lock = threading.Lock()


def _umask() -> int:
    """The process umask (read by setting and restoring it, under a lock)."""
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask

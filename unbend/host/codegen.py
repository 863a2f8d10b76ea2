"""Validated numbers -> OpenCL literal text and ``-D`` build options.

Only numbers reach kernel source, and only through this module: a model's
coefficients are checked (finite Python/NumPy floats or ints, not bools or
strings), converted to float32 (a value that overflows float32 is an error),
and written in a form that parses back to exactly the same float32.  No
string read from a file is ever put into a program or its options.

Every macro set here has an ``#ifndef`` default in the ``.cl`` files, so each
program (the joined undistortion program, ``ablation.cl``) compiles on its own.
Generated source text (the Newton lattice's tables) comes from here too.
"""
from __future__ import annotations

import math
import re
from typing import Any, Mapping

import numpy as np

from ..calib.fisheye import INVERSE_TERMS as FISHEYE_INVERSE_TERMS
from ..errors import CalibrationError

__all__ = ["float_literal", "int_literal", "define", "build_options", "model_defines",
           "opencv_defines", "opencv_fisheye_defines", "fisheye_defines", "gain_defines", "lattice_tables", "GAIN_CODES"]

#: ``Gain.kind`` -> the value of the ``*_GAIN`` macro (kernels/models/gain.cl, brown.cl, fisheye.cl)
GAIN_CODES = {"none": 0, "conic": 1, "zero-order": 2, "first-order": 3, "sine": 4}

_NAME = re.compile(r"^[A-Z_][A-Z0-9_]*$")


def _as_float(value: Any, what: str) -> float:
    if isinstance(value, (bool, np.bool_)) or isinstance(value, (str, bytes)):
        raise CalibrationError(f"{what}: expected a finite number, got {value!r}")
    if isinstance(value, (float, int, np.floating, np.integer)):
        out = float(value)
    else:
        raise CalibrationError(f"{what}: expected a finite number, got {value!r}")
    if not math.isfinite(out):
        raise CalibrationError(f"{what}: expected a finite number, got {value!r}")
    return out


def float_literal(value: Any, what: str = "value") -> str:
    """``value`` as an OpenCL float literal that round-trips exactly.

    >>> float_literal(0.1)
    '1.000000015e-01f'

    Raises :class:`CalibrationError` for NaN, infinities, non-numbers and
    values outside the float32 range.
    """
    v64 = _as_float(value, what)
    with np.errstate(over="ignore"):
        v32 = np.float32(v64)
    if not np.isfinite(v32):
        raise CalibrationError(f"{what}: {v64!r} overflows float32 (|x| < 3.4e38 is needed)")
    text = "%.9e" % float(v32)
    assert np.float32(float(text)) == v32, (text, v32)
    return text + "f"


def int_literal(value: Any, what: str = "value") -> str:
    """A validated int as decimal text (bools rejected)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise CalibrationError(f"{what}: expected an integer, got {value!r}")
    v = int(value)
    if not -2 ** 31 < v < 2 ** 31:
        raise CalibrationError(f"{what}: {v} does not fit a 32-bit int")
    return str(v)


def define(name: str, value: Any) -> str:
    """One ``-DNAME=literal`` option: ints as ints, floats as float literals."""
    if not _NAME.match(name):
        raise ValueError(f"macro name: expected an upper-case identifier, got {name!r}")
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return f"-D{name}={int_literal(value, name)}"
    return f"-D{name}={float_literal(value, name)}"


def build_options(defines: Mapping[str, Any], extra=()) -> list[str]:
    """``-D`` options for ``defines`` (sorted) plus fixed ``extra`` options."""
    return sorted(define(k, v) for k, v in defines.items()) + list(extra)


def model_defines(prefix: str, model) -> dict:
    """The macros describing a *normalised* :class:`~unbend.calib.model.BrownModel`
    (centre at 0) for ``kernels/models/brown.cl``: ``<prefix>_NR``, ``<prefix>_K1..``,
    ``<prefix>_NT``, ``<prefix>_P1..``, ``<prefix>_GAIN`` and the gain's
    parameters (``GA, GB, GC, GALPHA`` with alpha reduced to [0, 2 pi),
    and ``GCA, GSA`` = cos/sin alpha)."""
    d: dict = {}
    d[f"{prefix}_NR"] = len(model.radial)
    for i, k in enumerate(model.radial):
        d[f"{prefix}_K{i + 1}"] = _as_float(k, f"{prefix.lower()} radial[{i}]")
    d[f"{prefix}_NT"] = len(model.tangential)
    for j, p in enumerate(model.tangential):
        d[f"{prefix}_P{j + 1}"] = _as_float(p, f"{prefix.lower()} tangential[{j}]")
    d.update(gain_defines(prefix, model.gain))
    return d


def gain_defines(prefix: str, gain) -> dict:
    """The macros of an angular :class:`~unbend.calib.model.Gain` for
    ``kernels/models/gain.cl`` (``gain_eval``): ``<prefix>_GAIN`` (GAIN_CODES)
    and, with a gain, ``<prefix>_GA, _GB, _GC`` (those of the kind),
    ``<prefix>_GALPHA`` (alpha reduced to [0, 2 pi)) and ``<prefix>_GCA,
    _GSA`` = cos/sin alpha."""
    d: dict = {f"{prefix}_GAIN": GAIN_CODES[gain.kind]}
    if gain.kind != "none":
        p = gain.params
        alpha = math.fmod(_as_float(p["alpha"], "gain.alpha"), 2.0 * math.pi)
        if alpha < 0:
            alpha += 2.0 * math.pi
        if np.float32(alpha) >= np.float32(2.0 * math.pi):
            alpha = 0.0
        d[f"{prefix}_GALPHA"] = alpha
        d[f"{prefix}_GCA"] = math.cos(alpha)
        d[f"{prefix}_GSA"] = math.sin(alpha)
        for name in ("a", "b", "c"):
            if name in p:
                d[f"{prefix}_G{name.upper()}"] = _as_float(p[name], f"gain.{name}")
    return d


def opencv_defines(model) -> dict:
    """The macros of the OpenCV model (``kernels/models/opencv.cl``, ``INVERSE_KIND`` 1) for an
    :class:`~unbend.calib.opencv_model.OpenCVModel`: the float64 constants of
    :meth:`~unbend.calib.opencv_model.OpenCVModel.kernel_constants` (``OCV_IFX,
    OCV_IFY, OCV_OX, OCV_OY``, ``OCV_K1..K6``, ``OCV_P1, OCV_P2``,
    ``OCV_S1..S4``, ``OCV_T0..T8``, ``OCV_FX, OCV_FY, OCV_CX, OCV_CY``), rounded
    to float32 when emitted, and the switches ``RATIONAL`` (some of k4..k6
    non-zero), ``PRISM`` (some of s1..s4 non-zero) and ``TILT`` (taux or tauy
    non-zero).  A switched-off step contributes exactly nothing, so leaving
    it out changes no result."""
    if getattr(model, "kind", "opencv") == "opencv-fisheye":
        return opencv_fisheye_defines(model)
    c = model.kernel_constants()
    k = [_as_float(v, f"dist_coeffs[{i}]") for i, v in enumerate(c["k"])]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = k[:12]
    d: dict = {"INVERSE_KIND": 1}
    for name in ("ifx", "ify", "ox", "oy", "fx", "fy", "cx", "cy"):
        d["OCV_" + name.upper()] = _as_float(c[name], name)
    for name, v in (("K1", k1), ("K2", k2), ("K3", k3), ("P1", p1), ("P2", p2)):
        d["OCV_" + name] = v
    d["RATIONAL"] = int(any(v != 0.0 for v in (k4, k5, k6)))
    if d["RATIONAL"]:
        d.update(OCV_K4=k4, OCV_K5=k5, OCV_K6=k6)
    d["PRISM"] = int(any(v != 0.0 for v in (s1, s2, s3, s4)))
    if d["PRISM"]:
        d.update(OCV_S1=s1, OCV_S2=s2, OCV_S3=s3, OCV_S4=s4)
    d["TILT"] = int(c["tilt"] is not None)
    if d["TILT"]:
        for i, t in enumerate(c["tilt"]):
            d[f"OCV_T{i}"] = _as_float(t, f"tilt[{i}]")
    d["RECTIFY"] = int(c["H"] is not None)
    if d["RECTIFY"]:   # (X, Y, W) = H (u, v, 1), H = inv(new_K R): replaces OCV_IFX .. OCV_OY
        for i, t in enumerate(c["H"]):
            d[f"OCV_H{i}"] = _as_float(t, f"inv(new_K R)[{i // 3}][{i % 3}]")
    return d


def opencv_fisheye_defines(model) -> dict:
    """The macros of OpenCV's fisheye model (``kernels/models/opencv_fisheye.cl``, ``INVERSE_KIND`` 2) for an
    :class:`~unbend.calib.opencv_fisheye.OpenCVFisheyeModel`: ``FE_H0..H8``
    (``inv(new_K R)``, row-major), ``FE_K1..K4``, ``FE_FX, FE_FY, FE_CX,
    FE_CY`` of ``K``: float64 values, rounded to float32 when emitted."""
    c = model.kernel_constants()
    d: dict = {"INVERSE_KIND": 2}
    for i, t in enumerate(c["H"]):
        d[f"FE_H{i}"] = _as_float(t, f"inv(new_K R)[{i // 3}][{i % 3}]")
    for i, k in enumerate(c["k"]):
        d[f"FE_K{i + 1}"] = _as_float(k, f"dist_coeffs[{i}]")
    for name in ("fx", "fy", "cx", "cy"):
        d["FE_" + name.upper()] = _as_float(c[name], name)
    return d


def fisheye_defines(forward, inverse, length: float) -> dict:
    """The macros of the fisheye families (``kernels/models/fisheye.cl``, ``INVERSE_KIND`` 3)
    for a :class:`~unbend.calib.fisheye.FisheyeModel` ``forward`` and its
    :class:`~unbend.calib.fisheye.FisheyeInverse`, in coordinates normalised by ``length``
    (the engine's L): ``FISH_FAMILY`` (0 Kannala-Brandt, 1 division), ``FISH_Q = (L /
    f)^2``, ``FISH_NC``, ``FISH_C1..``, ``FISH_NT``, ``FISH_P1, FISH_P2`` (times L),
    ``FINV_W = L / length``, ``FINV_BASE``, ``FINV_NM``, ``FINV_M1..``, and with an
    angular gain on the forward model ``FISH_GAIN`` and its parameters (:func:`gain_defines`;
    without one no gain macro is emitted, so that program is the gain-free one)."""
    L = _as_float(length, "length")
    fam = {"kannala-brandt": 0, "division": 1}[forward.kind]
    d: dict = {"INVERSE_KIND": 3, "FISH_FAMILY": fam,
               "FISH_Q": (L / _as_float(forward.length, "focal/norm")) ** 2,
               "FISH_NC": len(forward.coeffs), "FISH_NT": len(forward.tangential)}
    for i, c in enumerate(forward.coeffs):
        d[f"FISH_C{i + 1}"] = _as_float(c, f"forward coefficient [{i}]")
    for j, p in enumerate(forward.tangential):
        d[f"FISH_P{j + 1}"] = _as_float(p * L, f"forward tangential[{j}]")
    if forward.gain.kind != "none":
        d.update(gain_defines("FISH", forward.gain))
    d["FINV_W"] = L / _as_float(inverse.length, "inverse length")
    d["FINV_BASE"] = _as_float(inverse.base, "inverse base")
    if len(inverse.coeffs) > FISHEYE_INVERSE_TERMS:
        raise CalibrationError(f"fisheye kernel: at most {FISHEYE_INVERSE_TERMS} inverse terms m, "
                               f"got {len(inverse.coeffs)}")
    d["FINV_NM"] = len(inverse.coeffs)
    for i, m in enumerate(inverse.coeffs):
        d[f"FINV_M{i + 1}"] = _as_float(m, f"inverse m[{i}]")
    for k, v in d.items():  # float32 range: the kernel's precision
        if isinstance(v, float) and not abs(v) <= 3.4028234663852886e38:
            raise ValueError(f"fisheye kernel: {k} = {v!r} is beyond float32")
    return d


#: the lattice densities the kernel source carries tables for (-DLATTICE_POINTS;
#: default the first): points per 64-pixel work item
LATTICE_POINTS = (16, 32, 8)


def lattice_tables(pixels: int = 64, points=LATTICE_POINTS) -> str:
    """The Newton lattice's tables (``lattice.cl``) as OpenCL macro text.

    A work item of ``pixels`` pixels runs the Newton steps at ``points``
    lattice points, at item columns ``k (pixels - 1) / (points - 1)``
    (``LAT_POS<n>``, in chunks of the coordinate lanes CW); pixel ``j``
    interpolates between the points ``a = min(floor(q), points - 2)`` and
    ``a + 1`` (``LAT_A<g>``, ``LAT_B<g>``, per group ``g`` of CW pixels,
    indices into the two chunks ``LAT_LO<g>``, ``LAT_HI<g>`` side by side) with
    weight ``t = q - a`` (``LAT_T<g>``), ``q = j (points - 1) / (pixels - 1)``,
    computed exactly (fractions) and written as its 8-significant-digit
    decimal (within one float32 ulp of the exact weight: the tables'
    long-standing values, kept so the kernel's output does not change);
    ``LAT_C<g>``: ``-t (1 - t) / 2``, the weight of the second differences in
    the quadratic lattice (``-DLATTICE_QUAD``), and ``LAT_S<g>`` the segment
    whose second differences it takes for each pixel: the pixel's own, ``a``
    (measured on a 122-degree lens framed to fit, 640x480, 8 points: 0.0257 px
    max over the frame, where the segment under the centre of the pixel's 8,
    one for all 8, gave 0.0385).
    Both layouts are emitted, CW 16 and CW 8, selected by ``#if CW == 16``;
    ``points`` (one count or several) gives the densities, selected by
    ``-DLATTICE_POINTS`` (default: the first).
    """
    from fractions import Fraction

    counts = (points,) if isinstance(points, int) else tuple(points)
    if not counts:
        raise ValueError("lattice: expected at least one point count")
    lines = [f"/* generated by unbend/host/codegen.py (lattice_tables({pixels}, {counts})) */",
             f"#ifndef LATTICE_POINTS\n#define LATTICE_POINTS {counts[0]}\n#endif"]
    for i, pts in enumerate(counts):
        if not (isinstance(pixels, int) and isinstance(pts, int) and 2 <= pts <= pixels):
            raise ValueError(f"lattice: expected 2 <= points <= pixels, got {pts}, {pixels}")
        lines.append(f"#{'if' if i == 0 else 'elif'} LATTICE_POINTS == {pts}")
        for cw in (16, 8):
            # 8 points with 16-lane coordinates: one chunk, its last 8 lanes repeating
            # the last point (evaluated, never picked)
            padded = cw == 16 and pts == 8
            if pixels % cw or (pts % cw and not padded):
                raise ValueError(f"lattice: {pixels} pixels and {pts} points must be multiples of {cw}")
            lines.append("#if CW == 16" if cw == 16 else "#else")
            pos = [float(Fraction(k * (pixels - 1), pts - 1)) for k in range(pts)]
            chunks = -(-pts // cw)
            pos += [pos[-1]] * (chunks * cw - pts)
            for n in range(chunks):
                lits = ", ".join(float_literal(p, "lattice position") for p in pos[n * cw:(n + 1) * cw])
                lines.append(f"#define LAT_POS{n} ((cf)({lits}))")
            for g in range(pixels // cw):
                a_s, t_s, c_s, s_s = [], [], [], []
                for j in range(g * cw, (g + 1) * cw):
                    q = Fraction(j * (pts - 1), pixels - 1)
                    a = min(int(q), pts - 2)
                    a_s.append(a)
                    t_s.append(float_literal(float("%.8g" % float(q - a)), "lattice weight"))
                    c_s.append(float_literal(float(-(q - a) * (1 - (q - a)) / 2), "lattice weight"))
                    s_s.append(a)       # the quadratic lattice's segment: the pixel's own
                lo = max(0, min(min(a_s) // cw, chunks - 2))    # the pair (lo, lo + 1)
                hi = min(lo + 1, chunks - 1)
                if not (min(a_s) >= lo * cw and max(a_s) + 1 < (hi + 1) * cw):
                    raise ValueError(f"lattice: group {g} of {pts} points spans more than two chunks")
                lines.append(f"#define LAT_LO{g} {lo}")
                lines.append(f"#define LAT_HI{g} {hi}")
                lines.append(f"#define LAT_A{g} " + ", ".join(str(a - lo * cw) for a in a_s))
                lines.append(f"#define LAT_B{g} " + ", ".join(str(a + 1 - lo * cw) for a in a_s))
                lines.append(f"#define LAT_T{g} ((cf)({', '.join(t_s)}))")
                lines.append(f"#define LAT_C{g} ((cf)({', '.join(c_s)}))")
                if not all(lo * cw <= a < (hi + 1) * cw for a in s_s):
                    raise ValueError(f"lattice: group {g}'s segments lie outside its chunks")
                lines.append(f"#define LAT_S{g} " + ", ".join(str(a - lo * cw) for a in s_s))
            lines.append("#define LAT_CHUNKS(M) " + " ".join(f"M({n})" for n in range(chunks)))
            lines.append("#define FOR_GROUPS(M) " + " ".join(f"M({g})" for g in range(pixels // cw)))
        lines.append("#endif")
    lines.append("#else\n#error \"LATTICE_POINTS: no tables for this count (codegen.LATTICE_POINTS)\"\n#endif")
    return "\n".join(lines) + "\n"

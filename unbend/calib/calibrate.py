"""Plumb-line calibration: fit Brown's forward model, then its closed-form inverse.

Pixel convention: pixel centres at integer coordinates, (0, 0) is the centre
of the top-left pixel (as OpenCV).

Pipeline (thesis ch. 3-6):

1. lines of points that should be straight (chessboard rows and columns, or a
   line file) -- the raw, distorted measurements;
2. the forward model ``R<n>[P<m>][DC]`` with an optional angular gain
   (Eq 6-1) is fitted by one of the thesis' optimisers minimising a
   plumb-line measure of the corrected lines:

   * ``rms``: RMS perpendicular distance from each line's total-least-squares
     line (Eq 3-1, TLS fit), each line's residuals divided by its
     corrected/raw length ratio, so the figure is in source pixels and a
     model cannot win by shrinking the picture (the degenerate minimum of the
     plain measure);
   * ``gradient``: sum of gradient differences (Eq 3-3, absolute values, x as
     a function of y for steep lines); scale-invariant by construction.

   With ``DC`` the centre is kept inside the image by a quadratic penalty that
   is zero inside the frame; a fit that still ends outside, or whose
   correction folds the frame over (Jacobian determinant <= 0), is reported
   as failed (:class:`CalibrationFailed`) and not written;
3. the inverse model is fitted by linear least squares over the output frame
   plus the calibration points (:func:`unbend.calib.inverse.fit_inverse`),
   and its error is reported over every pixel of the output frame and over
   the calibration points, with 0, 1 and 2 refinement steps.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .._validate import one_of
from ..errors import CalibrationError
from .calfile import Calibration
from .inverse import (DEFAULT_MAX_FOV, fit_inverse, fold_check, framing_scale, mapping_error,
                      refine_newton)
from .fisheye import DivisionModel, FisheyeModel, KannalaBrandtModel
from .model import GAIN_PARAMS, BrownModel, Gain, ModelSpec, parse_model_name
from .reference import frame_stride, invert, output_positions

log = logging.getLogger(__name__)

__all__ = [
    "MEASURES",
    "OPTIMIZERS",
    "SCALINGS",
    "CalibrationFailed",
    "LineSet",
    "Parametrisation",
    "fit_forward",
    "calibrate_lines",
    "choose_inverse",
    "inverse_report",
]

MEASURES = ("rms", "gradient")
OPTIMIZERS = ("leapfrog", "fletcher-reeves", "steepest-descent", "levenberg-marquardt",
              "least-squares")
SCALINGS = ("thesis", "normalised")

#: Thesis Table 4.3 scale factors (for a 667x502 image).
TABLE_4_3 = {"K": [1e-6, 1e-12, 1e-18, 1e-24, 1e-30], "P12": 1e-10, "P3": 1e-2, "centre": 1.0}
_THESIS_HALF_DIAGONAL = 0.5 * math.hypot(667.0, 502.0)
#: Scale of gain parameters (the thesis gives none): 0.01 per scaled unit.
GAIN_SCALE = 1e-2


class CalibrationFailed(CalibrationError):
    """A fit that must not be written: centre off the frame, a fold, divergence."""


# ------------------------------------------------------------------ lines
@dataclass
class LineSet:
    """Lines of raw (distorted) points, grouped by length for fast evaluation.

    ``lines``: list of ``(n_i, 2)`` float64 arrays, pixels.  ``image_index``:
    for each line, which image it came from (``-1`` if unknown).
    """

    lines: list
    image_index: np.ndarray = None
    groups: dict = field(init=False)

    def __post_init__(self):
        self.lines = [np.asarray(l, dtype=np.float64).reshape(-1, 2) for l in self.lines]
        if not self.lines:
            raise CalibrationError("no lines to calibrate on")
        for i, l in enumerate(self.lines):
            if l.shape[0] < 3:
                raise CalibrationError(f"line {i}: expected at least 3 points, got {l.shape[0]}")
            if not np.isfinite(l).all():
                raise CalibrationError(f"line {i}: expected finite coordinates")
        if self.image_index is None:
            self.image_index = np.full(len(self.lines), -1)
        self.image_index = np.asarray(self.image_index)
        groups: dict = {}
        for i, l in enumerate(self.lines):
            groups.setdefault(l.shape[0], []).append(i)
        from .measures import line_lengths

        self.groups = {}
        for n, idx in groups.items():
            arr = np.stack([self.lines[i] for i in idx])
            self.groups[n] = (np.array(idx), arr, line_lengths(arr))

    @property
    def n_lines(self) -> int:
        return len(self.lines)

    @property
    def n_points(self) -> int:
        return int(sum(l.shape[0] for l in self.lines))

    def subset(self, mask) -> "LineSet":
        mask = np.asarray(mask, dtype=bool)
        return LineSet([l for l, m in zip(self.lines, mask) if m], self.image_index[mask])

    def all_points(self) -> np.ndarray:
        return np.concatenate(self.lines, 0)

    def corrected_groups(self, model: BrownModel):
        out = []
        for n, (idx, arr, raw_len) in self.groups.items():
            ux, uy = model.apply(arr[..., 0], arr[..., 1])
            out.append((np.stack([ux, uy], -1), raw_len))
        return out

    def corrected_lines(self, model: BrownModel) -> list:
        return [np.stack(model.apply(l[:, 0], l[:, 1]), -1) for l in self.lines]


def _gradient_residuals(arr: np.ndarray) -> np.ndarray:
    """Eq 3-3 terms for an ``(L, n, 2)`` group: ``g_i - g_0`` for i >= 1,
    with x as a function of y for lines whose first gradient exceeds 1."""
    d = np.diff(arr, axis=1)
    dx, dy = d[..., 0], d[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        g0 = dy[:, :1] / dx[:, :1]
        steep = ~(np.abs(g0) <= 1.0)
        g = np.where(steep, dx / dy, dy / dx)
    return (g[:, 1:] - g[:, :1]).ravel()


# -------------------------------------------------------- parametrisation
@dataclass
class Parametrisation:
    """Map a parameter vector to a forward :class:`BrownModel`.

    Order: ``K1..Kn, P1..Pm, [xc, yc], gain parameters`` (names in
    :attr:`names`).  ``scale`` is the optimisers' parameter scaling:

    * ``thesis``: Table 4.3 (K_i 1e-6i, P1,P2 1e-10, P3.. 1e-2, centre 1 px),
      adapted to the image size through its half-diagonal L:
      ``K_i (L_ref/L)^2i``, ``P1,P2 (L_ref/L)``, ``P_j (L_ref/L)^2(j-2)``
      with ``L_ref`` the thesis' 667x502 frame -- for that frame it is the
      table verbatim;
    * ``normalised``: one scaled unit of each term moves a point at the
      half-diagonal by one pixel (``K_i 1/L^(2i+1)``, ``P1,P2 1/L^2``,
      ``P_j 1/L^2(j-2)``, centre 1 px).

    Gain parameters use 0.01 per scaled unit.
    """

    spec: ModelSpec
    gain: str
    image_size: tuple
    centre0: tuple
    scaling: str = "thesis"

    def __post_init__(self):
        one_of(self.gain, GAIN_PARAMS, "gain")
        one_of(self.scaling, SCALINGS, "scaling")
        w, h = self.image_size
        L = 0.5 * math.hypot(w, h)
        self.length = L
        self.family = getattr(self.spec, "family", "brown")
        n, m = self.spec.n_radial, self.spec.n_tangential
        names, sc = [], []
        self._lead = 0
        if self.family == "kannala-brandt":
            # f (pixels, 1 % of the half-diagonal per scaled unit), then k1..kn (0.01)
            names.append("f")
            sc.append(0.01 * L)
            self._lead = 1
        if self.family != "brown":
            prefix = "k" if self.family == "kannala-brandt" else "l"
            for i in range(n):
                names.append(f"{prefix}{i + 1}")
                sc.append(1e-2)
            n_fam = n
            n = 0
        for i in range(n):
            names.append(f"K{i + 1}")
            if self.scaling == "thesis":
                base = TABLE_4_3["K"][i] if i < 5 else 10.0 ** (-6 * (i + 1))
                sc.append(base * (_THESIS_HALF_DIAGONAL / L) ** (2 * (i + 1)))
            else:
                sc.append(L ** -(2 * i + 3))
        for j in range(m):
            names.append(f"P{j + 1}")
            if self.scaling == "thesis":
                if j < 2:
                    sc.append(TABLE_4_3["P12"] * _THESIS_HALF_DIAGONAL / L)
                else:
                    sc.append(TABLE_4_3["P3"] * (_THESIS_HALF_DIAGONAL / L) ** (2 * (j - 1)))
            else:
                sc.append(L ** -2 if j < 2 else L ** -(2 * (j - 1)))
        if self.spec.free_centre:
            names += ["xc", "yc"]
            sc += [1.0, 1.0]
        self.gain_names = list(GAIN_PARAMS[self.gain])
        names += ["gain." + g for g in self.gain_names]
        sc += [GAIN_SCALE] * len(self.gain_names)
        self.names = names
        self.scale = np.array(sc, dtype=np.float64)
        self._n, self._m = (n, m) if self.family == "brown" else (self._lead + n_fam, m)
        self.f0 = L

    @property
    def size(self) -> int:
        return len(self.names)

    def x0(self) -> np.ndarray:
        """The thesis' starting point: no distortion (Table 4.3), unity gain."""
        x = np.zeros(self.size)
        if self.family == "kannala-brandt":
            x[0] = self.f0
        k = self._n + self._m
        if self.spec.free_centre:
            x[k:k + 2] = self.centre0
            k += 2
        unity = Gain.unity(self.gain)
        x[k:] = unity.vector()
        return x

    def model(self, x: np.ndarray) -> BrownModel:
        n, m = self._n, self._m
        k = n + m
        if self.spec.free_centre:
            centre = (float(x[k]), float(x[k + 1]))
            k += 2
        else:
            centre = tuple(self.centre0)
        gain = Gain.unity(self.gain).with_vector(x[k:]) if self.gain != "none" else Gain()
        if self.family == "kannala-brandt":
            return KannalaBrandtModel(centre, tuple(x[1:n]), tuple(x[n:n + m]), gain,
                                      focal=float(x[0]))
        if self.family == "division":
            return DivisionModel(centre, tuple(x[:n]), tuple(x[n:n + m]), gain, norm=self.length)
        return BrownModel(centre, tuple(x[:n]), tuple(x[n:n + m]), gain)

    def centre_penalty(self, x: np.ndarray) -> float:
        """Zero inside the frame, quadratic (per pixel outside) beyond it."""
        if not self.spec.free_centre:
            return 0.0
        k = self._n + self._m
        w, h = self.image_size
        cx, cy = x[k], x[k + 1]
        ox = max(0.0, -cx, cx - (w - 1))
        oy = max(0.0, -cy, cy - (h - 1))
        return ox + oy


# ----------------------------------------------------------- objectives
#: The fold barrier (item of every fit): margins (:func:`~unbend.calib.inverse.fold_margins`)
#: below FOLD_MARGIN on a FOLD_GRID x FOLD_GRID grid over the source frame (corners included)
#: cost FOLD_WEIGHT px of residual per unit of shortfall.
FOLD_MARGIN = 0.05
FOLD_GRID = 25
FOLD_WEIGHT = 100.0
#: Penalty (px of residual per radian of overshoot, times the half-diagonal / 100) for
#: calibration points a fisheye fit would send beyond its cap (no perspective image).
CAP_WEIGHT = 10.0


def make_objective(lines: LineSet, par: Parametrisation, measure: str = "rms",
                   barrier: bool = True):
    """``(f(x) -> float, residuals(x) -> vector)`` for the chosen measure.

    Residuals: the plumb-line residuals of every point, then for the fisheye
    families one cap penalty per point (zero unless the point would have no
    perspective image), then one residual whose square is the centre
    penalty's plus the fold barrier's: ``FOLD_GRID**2`` hinge terms
    ``FOLD_WEIGHT * max(0, FOLD_MARGIN - margin)``, zero for a correction
    that is comfortably invertible over the whole source frame.  ``f`` is the RMS of the plumb-line part plus the
    squared penalties (or the Eq 3-3 sum plus them).
    """
    from .inverse import fold_margins, frame_samples
    from .measures import straightness_residuals

    one_of(measure, MEASURES, "measure")
    n_res = lines.n_points
    GX, GY = frame_samples(par.image_size, FOLD_GRID)
    GX, GY = GX.ravel(), GY.ravel()
    n_bar = 0      # the barrier is folded into the last residual
    fam = par.family != "brown"
    n_cap = lines.n_points if fam else 0
    cap_scale = CAP_WEIGHT * par.length / 100.0
    n_meas = n_res if measure == "rms" else sum(l.shape[0] - 2 for l in lines.lines)
    n_total = n_meas + n_bar + n_cap + 1

    def residuals(x):
        try:
            model = par.model(x)
        except ValueError:
            return np.full(n_total, 1e6)
        parts, caps = [], []
        with np.errstate(all="ignore"):
            for n, (idx, arr, raw_len) in lines.groups.items():
                if fam:
                    ux, uy, over = model.apply_capped(arr[..., 0], arr[..., 1])
                    caps.append(cap_scale * over.ravel())
                else:
                    ux, uy = model.apply(arr[..., 0], arr[..., 1])
                c = np.stack([ux, uy], -1)
                if measure == "rms":
                    parts.append(straightness_residuals(c, raw_lengths=raw_len))
                else:
                    parts.append(_gradient_residuals(c))
            fold = 0.0
            if barrier and hasattr(model, "apply_with_jacobian_parts"):  # (a map without a
                # Jacobian has no barrier)
                hinge = FOLD_WEIGHT * np.maximum(0.0, FOLD_MARGIN - fold_margins(model, GX, GY))
                fold = float(np.dot(hinge, hinge))
        # the last residual carries the centre penalty and the fold barrier together (the same
        # sum of squares as one residual per grid point, and the residual vector keeps its size)
        last = math.sqrt((10.0 * par.centre_penalty(x)) ** 2 + fold)
        r = np.concatenate(parts + caps + [[last]])
        r[~np.isfinite(r)] = 1e6
        return r

    if measure == "rms":
        def f(x):
            r = residuals(x)
            m = r[:n_res]
            pen = r[n_res:]
            return float(math.sqrt(np.dot(m, m) / n_res + np.dot(pen, pen) / n_res))
    else:
        n_pen = n_bar + n_cap + 1

        def f(x):
            r = residuals(x)
            return float(np.abs(r[:-n_pen]).sum() + np.dot(r[-n_pen:], r[-n_pen:]))
    return f, residuals


@dataclass
class ForwardFit:
    """Result of :func:`fit_forward`: the model and the optimiser's report."""

    model: BrownModel
    spec: ModelSpec
    gain: str
    measure: str
    optimizer: str
    result: object  # unbend.calib.optim.OptimResult
    parameters: dict


def fit_forward(lines: LineSet, image_size, model: str | ModelSpec = "R3P2", gain: str = "none",
                optimizer: str = "least-squares", measure: str = "rms", scaling: str = "thesis",
                criteria=None, callback: Callable | None = None, x0=None,
                **optim_options) -> ForwardFit:
    """Fit the forward (correction) model to lines by one optimiser.

    The start is the thesis' "no distortion" point (Table 4.3) with the centre
    at the image centre (for Kannala-Brandt: the equidistant lens whose focal
    length straightens the lines best on a coarse scan).  ``model`` may name a
    fisheye family (``KB<n>``, ``D<n>``).  The fit carries the fold barrier of
    :func:`make_objective`.  Returns a :class:`ForwardFit`; the caller checks
    it with :func:`check_forward`.
    """
    from . import optim

    spec = parse_model_name(model) if isinstance(model, str) else model
    one_of(optimizer, OPTIMIZERS, "optimizer")
    w, h = image_size
    par = Parametrisation(spec, gain, (w, h), ((w - 1) / 2.0, (h - 1) / 2.0), scaling)
    f, res = make_objective(lines, par, measure)
    if x0 is None and par.family != "brown" and gain != "none":
        # a gain at unity is a degenerate start (its angle has no gradient there): the fisheye
        # families start a gain fit from their fit without one
        base = fit_forward(lines, image_size, spec, "none", optimizer, measure, scaling, criteria,
                           **optim_options)
        x0 = par.x0()
        for i, n in enumerate(par.names):
            if n in base.parameters:
                x0[i] = base.parameters[n]
    if x0 is None and par.family == "kannala-brandt":
        # the equidistant start: the focal length with the straightest lines on a coarse
        # logarithmic scan (0.3 to 5 half-diagonals), the k_i at zero
        best = None
        for fac in (0.3, 0.4, 0.5, 0.65, 0.8, 1.0, 1.3, 1.7, 2.2, 3.0, 5.0):
            par.f0 = fac * par.length
            v = f(par.x0())
            if best is None or v < best[0]:
                best = (v, par.f0)
        par.f0 = best[1]
    start = par.x0() if x0 is None else np.asarray(x0, dtype=np.float64)
    kwargs = {}
    if optimizer in ("least-squares", "levenberg-marquardt"):
        kwargs["residuals"] = res
    kwargs.update(optim_options)
    out = optim.minimize(f, start, method=optimizer, scale=par.scale, criteria=criteria,
                         callback=callback, **kwargs)
    fitted = par.model(out.x)
    params = {n: float(v) for n, v in zip(par.names, out.x)}
    return ForwardFit(fitted, spec, gain, measure, optimizer, out, params)


def check_forward(model: BrownModel, image_size, free_centre: bool) -> None:
    """Raise :class:`CalibrationFailed` for a centre off the frame or a fold.

    "Off the frame" means outside the image area ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel
    centres at integer coordinates).  The centre penalty of :class:`Parametrisation` is soft: a
    fit that it stops at the border of ``[0, W - 1] x [0, H - 1]`` ends a fraction of a micropixel
    beyond it, which must not count as off the frame.
    """
    w, h = image_size
    cx, cy = model.centre
    if free_centre and not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise CalibrationFailed(
            f"the fit moved the distortion centre off the frame to ({cx:.1f}, {cy:.1f}); "
            f"not written (try a model without DC, or more lines near the edges)")
    fold = fold_check(model, image_size)
    if fold is not None:
        raise CalibrationFailed(
            f"the fitted correction folds the frame over near ({fold[0]:.0f}, {fold[1]:.0f}) "
            f"(Jacobian determinant {fold[2]:.3g}); not written (try a smaller model)")


# ------------------------------------------------------------ inverse
def inverse_report(inverse: BrownModel, forward: BrownModel, image_size, scale: float,
                   points=None, stride: int | None = None) -> dict:
    """Inverse error with 0, 1 and 2 refinement steps.

    Domains: every pixel of the output frame (``stride`` 1; larger frames may
    pass a stride, recorded as ``pixels``) and, when ``points`` =
    ``(undistorted, distorted)`` is given, the calibration points (the
    thesis' domain, Eq 5-1): the distance between ``inverse(undistorted)``
    and the measured distorted point.  Statistic: RMS and max, pixels.
    """
    if stride is None:
        stride = frame_stride(image_size)
    px, py = output_positions(image_size, forward.centre, scale)
    px, py = px[::stride, ::stride], py[::stride, ::stride]
    from .inverse import invert_any

    ref = invert_any(forward, px, py)       # the fisheye families: their own exact inverse
    out = {"frame": {}, "points": {}}
    for k in (0, 1, 2):
        e = mapping_error(inverse, forward, image_size, scale, refine=k, stride=stride,
                          reference=(ref.x, ref.y))
        out["frame"][f"refine{k}"] = e
    if points is not None:
        und, dist = (np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in points)
        x, y = inverse.apply(und[:, 0], und[:, 1])
        for k in (0, 1, 2):
            xr, yr = refine_newton(forward, und[:, 0], und[:, 1], x, y, k) if k else (x, y)
            e = np.hypot(xr - dist[:, 0], yr - dist[:, 1])
            out["points"][f"refine{k}"] = {"rms_px": float(np.sqrt(np.mean(e * e))),
                                           "max_px": float(e.max()), "points": int(e.size)}
    return out


INVERSE_CANDIDATES = ("R", "R2", "R3", "R2P2", "R3P2", "R4P2", "R5P2", "R5P3")
#: the search over INVERSE_CANDIDATES checks each on a coarser grid than the
#: final report (reference.frame_stride): at most about this many output pixels
SEARCH_PIXELS = 1024 * 1024


def choose_inverse(forward: BrownModel, image_size, framing: str = "same", target: float = 0.01,
                   points=None):
    """``--inverse auto``: the smallest inverse model (and the fewest refine
    steps) whose max mapping error over the output frame is within ``target``.

    Tries the candidates in :data:`INVERSE_CANDIDATES` with no refinement
    first; if none meets the target, R3P2 with 1 then 2 refinement steps.
    Returns ``(InverseFit, refine_steps, max_error_px)``.
    """
    scale = framing_scale(forward, image_size, framing)
    stride = frame_stride(image_size, SEARCH_PIXELS)
    px, py = output_positions(image_size, forward.centre, scale)
    px, py = px[::stride, ::stride], py[::stride, ::stride]
    ref = invert(forward, px, py)
    best = None
    for name in INVERSE_CANDIDATES:
        fit = fit_inverse(forward, image_size, framing, spec=name, scale=scale, points=points)
        e = mapping_error(fit.model, forward, image_size, scale, stride=stride, reference=(ref.x, ref.y))
        if e["max_px"] <= target:
            return fit, 0, e["max_px"]
        if best is None or e["max_px"] < best[2]:
            best = (fit, 0, e["max_px"])
    fit = fit_inverse(forward, image_size, framing, spec="R3P2", scale=scale, points=points)
    for k in (1, 2):
        e = mapping_error(fit.model, forward, image_size, scale, refine=k, stride=stride,
                          reference=(ref.x, ref.y))
        if e["max_px"] <= target or k == 2:
            return fit, k, e["max_px"]
    return best  # pragma: no cover


# ------------------------------------------------------------ top level
def calibrate_lines(lines: LineSet, image_size, model: str = "R3P2", gain: str = "none",
                    optimizer: str = "least-squares", measure: str = "rms",
                    inverse: str = "R3P2", framing: str = "same", target: float = 0.01,
                    scaling: str = "thesis", criteria=None, holdout: LineSet | None = None,
                    callback=None, source: dict | None = None,
                    max_fov: float = DEFAULT_MAX_FOV, x0=None) -> Calibration:
    """Fit forward and inverse models to ``lines`` and return a :class:`Calibration`.

    ``fit`` records: the optimiser's report (iterations, evaluations, wall
    time, final error, converged), straightness before and after (RMS and
    max over the calibration points, source pixels) on the training lines
    and on ``holdout`` lines, the skewness (Eq 6-8, degrees) when a gain is
    used, and the inverse error over every pixel of the output frame and
    over the calibration points with 0, 1 and 2 refinement steps.
    """
    from .measures import skewness, straightness

    if isinstance(model, str) and model.strip().lower() == "auto":
        from .auto import calibrate_auto

        return calibrate_auto(lines, image_size, gain=gain, optimizer=optimizer, measure=measure,
                              inverse=inverse, framing=framing, target=target, scaling=scaling,
                              criteria=criteria, holdout=holdout, source=source, max_fov=max_fov)
    t0 = time.perf_counter()
    size = (int(image_size[0]), int(image_size[1]))
    ff = fit_forward(lines, size, model, gain, optimizer, measure, scaling, criteria, callback, x0=x0)
    res = ff.result
    if not np.isfinite(res.fun):
        raise CalibrationFailed(f"the {optimizer} optimiser diverged (final error {res.fun})")
    check_forward(ff.model, size, ff.spec.free_centre)

    def straight(ls: LineSet, m: BrownModel | None):
        return line_straightness(ls, m)

    fit: dict = {
        "method": "plumb-line",
        "model": ff.spec.name,
        "gain": gain,
        "measure": measure,
        "measure_definition": ("RMS perpendicular distance from each line's total-least-squares "
                               "line, residuals divided by corrected/raw line length (source px)"
                               if measure == "rms" else
                               "sum of absolute gradient differences, Eq 3-3"),
        "optimizer": res.to_dict(),
        "scaling": scaling,
        "parameters": ff.parameters,
        "straightness": {"train": {"before": straight(lines, None), "after": straight(lines, ff.model)}},
    }
    # per-line RMS (source px, same definitions as "before"/"after"), for reports
    fit["straightness"]["train"]["per_line_before"] = straightness(lines.lines)["per_line_rms"]
    fit["straightness"]["train"]["per_line_after"] = line_straightness(
        lines, ff.model, per_line=True)["per_line_rms"]
    if holdout is not None and holdout.n_lines:
        fit["straightness"]["holdout"] = {"before": straight(holdout, None),
                                          "after": straight(holdout, ff.model)}
    if isinstance(ff.model, FisheyeModel):
        return _finish_fisheye(ff, lines, size, framing, max_fov, fit, t0, source)
    if gain != "none":
        base = fit_forward(lines, size, ff.spec, "none", optimizer, measure, scaling, criteria)
        fit["skewness_deg"] = math.degrees(skewness(lines.corrected_lines(ff.model),
                                                    lines.corrected_lines(base.model)))
    raw = lines.all_points()
    und = np.stack(ff.model.apply(raw[:, 0], raw[:, 1]), -1)
    pts = (und, raw)
    if inverse == "auto":
        inv, refine, err = choose_inverse(ff.model, size, framing, target, points=pts)
        fit["inverse_choice"] = {"model": _name(inv.model), "refine": refine, "target_max_px": target,
                                 "max_px": err}
    else:
        inv = fit_inverse(ff.model, size, framing, spec=inverse, points=pts)
    rep = inverse_report(inv.model, ff.model, size, inv.domain["scale"], points=pts)
    rep["model"] = _name(inv.model)
    rep["domain"] = inv.domain
    rep["statistic"] = "Euclidean source-position error, px: RMS and max"
    fit["inverse_error"] = rep
    closed = rep["frame"]["refine0"]["max_px"]
    fit["inverse_note"] = ("the closed form alone meets %.3g px max over the frame" % target
                           if closed <= target else
                           "the closed form alone is %.3g px max over the frame: not enough for "
                           "%.3g px; the engine adds Newton refinement steps (refine=auto)" % (closed, target))
    fit["wall_time_s"] = time.perf_counter() - t0
    if source:
        fit["source"] = source
    return Calibration(size, ff.model, inv.model, inv.domain, fit)


def line_straightness(ls: LineSet, model=None, per_line: bool = False) -> dict:
    """Length-normalised straightness of ``ls`` corrected by ``model`` (raw if None):
    ``{"rms_px", "max_px", "lines", "points"}`` (RMS and max over the points, source px).

    Points a fisheye model gives no perspective image (Kannala-Brandt
    ``theta >= 90`` degrees) are left out of their line, and lines with fewer
    than 3 points left are left out; their counts are ``excluded_points`` and
    ``excluded_lines`` (0 for Brown models).  ``per_line``: add
    ``per_line_rms`` (NaN for an excluded line)."""
    from .measures import straightness

    if model is None:
        s = straightness(ls.lines)
        out = {"rms_px": s["rms"], "max_px": s["max"], "lines": s["n_lines"], "points": s["n_points"]}
        if per_line:
            out["per_line_rms"] = s["per_line_rms"]
        return out
    corr, raw, keep, n_ex = [], [], [], 0
    with np.errstate(all="ignore"):
        for i, l in enumerate(ls.lines):
            ux, uy = model.apply(l[:, 0], l[:, 1])
            ok = np.isfinite(ux) & np.isfinite(uy)
            n_ex += int((~ok).sum())
            if ok.sum() >= 3:
                corr.append(np.stack([ux[ok], uy[ok]], -1))
                raw.append(l[ok])
                keep.append(i)
    if not corr:
        raise CalibrationFailed("the correction leaves no line with 3 or more points that have "
                                "a perspective image")
    s = straightness(corr, raw)
    out = {"rms_px": s["rms"], "max_px": s["max"], "lines": s["n_lines"], "points": s["n_points"],
           "excluded_points": n_ex, "excluded_lines": ls.n_lines - len(keep)}
    if per_line:
        pl = [float("nan")] * ls.n_lines
        for i, v in zip(keep, s["per_line_rms"]):
            pl[i] = v
        out["per_line_rms"] = pl
    return out


def _finish_fisheye(ff, lines: LineSet, size, framing: str, max_fov: float, fit: dict, t0: float,
                    source) -> Calibration:
    """Closed-form inverse and its report for a fisheye-family forward model."""
    from .fisheye import fit_closed_form_inverse
    from .inverse import angle_focal, field_of_view, framing_scale, refine_newton

    fwd = ff.model
    try:
        scale = framing_scale(fwd, size, framing, max_fov=max_fov)
    except CalibrationError as e:
        raise CalibrationFailed(str(e)) from None
    w, h = size
    stride = max(1, int(math.ceil(math.sqrt(w * h / 2.5e5))))
    px, py = output_positions(size, fwd.centre, scale)
    px, py = px[::stride, ::stride].ravel(), py[::stride, ::stride].ravel()
    inv, stats = fit_closed_form_inverse(fwd, px, py)
    rx, ry, ok, _ = fwd.distort(px, py)
    rep: dict = {"model": f"{fwd.kind} closed form, {len(inv.coeffs)} terms", "frame": {},
                 "points": {}, "domain": {"framing": framing, "scale": scale}}
    x0, y0 = inv.apply(px[ok], py[ok])
    for k in (0, 1, 2):
        with np.errstate(all="ignore"):
            x, y = refine_newton(fwd, px[ok], py[ok], x0, y0, k) if k else (x0, y0)
            e = np.hypot(x - rx[ok], y - ry[ok])
        e = np.where(np.isfinite(e), e, np.inf)
        rep["frame"][f"refine{k}"] = {"rms_px": float(np.sqrt(np.mean(e * e))) if e.size else 0.0,
                                      "max_px": float(e.max()) if e.size else 0.0,
                                      "p99_px": float(np.percentile(e, 99)) if e.size else 0.0,
                                      "pixels": int(e.size)}
    rep["frame_without_source"] = int((~ok).sum())
    rep["stride"] = stride
    rep["statistic"] = ("Euclidean source-position error against the float64 Newton inverse, px: "
                        "RMS, max and 99th percentile over every stride-th output pixel that has a "
                        "source position")
    fit["inverse_error"] = rep
    fov = field_of_view(fwd, size, scale)
    if fov is not None:
        # lens_diagonal_deg: the model's angle across the frame diagonal (extrapolated where the
        # frame corners lie outside a fisheye's image circle)
        if hasattr(fwd, "field_of_view_deg"):
            lens = fwd.field_of_view_deg(size)
        else:   # division: its equidistant match (inverse.angle_focal), theta = rd / f
            w, h = size
            cx, cy = fwd.centre
            r = max(math.hypot(px - cx, py - cy) for px in (0, w - 1) for py in (0, h - 1))
            lens = float(2.0 * math.degrees(r / angle_focal(fwd)))
        fit["field_of_view"] = dict(fov, max_fov_deg=float(max_fov), lens_diagonal_deg=lens)
    closed = rep["frame"]["refine0"]["max_px"]
    fit["inverse_note"] = (f"closed form alone {closed:.3g} px max over the output frame; Newton "
                           f"steps on the forward model reduce it (refine1, refine2)")
    fit["wall_time_s"] = time.perf_counter() - t0
    if source:
        fit["source"] = source
    return Calibration(size, fwd, inv, {"framing": framing, "scale": scale, "max_fov": float(max_fov)},
                       fit, fisheye=fwd)


def _name(m: BrownModel) -> str:
    n = max(len(m.radial), 1)
    return "R" + (str(n) if n != 1 else "") + (f"P{len(m.tangential)}" if m.tangential else "")

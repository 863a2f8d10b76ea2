"""Wide-angle and fisheye correction models: Kannala-Brandt and division.

Pixel convention (everywhere in unbend): pixel centres at integer
coordinates, (0, 0) is the centre of the top-left pixel, ``x`` to the right,
``y`` down -- exactly as in OpenCV.

Both families are *forward* (correction) models in the sense of
:class:`~unbend.calib.model.BrownModel`: they map a distorted (measured)
point to its undistorted (perspective) position, and are fitted by the same
plumb-line measures.  They share one structure (with the thesis' angular
gain ``g(phi)`` of Eq 6-1 on the radial part, and Brown's P1, P2 on top)::

    d = p - c,  rd = |d|,  phi = atan2(dy, dx)
    S(rd) = ru(rd) / rd                      (the family's radial scale)
    p' = p + g(phi) d (S(rd) - 1) + T(d)
    T(d) = (P1 (rd^2 + 2 dx^2) + 2 P2 dx dy,  2 P1 dx dy + P2 (rd^2 + 2 dy^2))

* ``kannala-brandt`` (:class:`KannalaBrandtModel`): the lens is taken to
  map a ray at angle ``theta`` off the axis to the distorted radius
  ``rd``; ``theta`` is an odd polynomial in ``rho = rd / f``::

      theta(rho) = rho (1 + k1 rho^2 + k2 rho^4 + ...),   ru = f tan(theta)

  With no ``k`` terms it is the equidistant fisheye (``rd = f theta``).
  ``f`` (pixels) and the ``k_i`` (dimensionless) are fitted.  A point with
  ``theta >= pi/2`` looks at or behind the image plane and has **no
  perspective image**: :meth:`~FisheyeModel.valid` is False there,
  :meth:`~FisheyeModel.apply` returns NaN for it, and the plumb-line fit
  excludes such points from the lines (with a penalty, see
  :mod:`unbend.calib.calibrate`).
* ``division`` (:class:`DivisionModel`, Fitzgibbon 2001): in the
  normalised radius ``u = rd / norm`` (``norm`` pixels, fixed when the fit
  starts: half the frame diagonal)::

      ru = rd / (1 + l1 u^2 + l2 u^4 + ...)

  valid where the denominator is positive.

The Jacobian is analytic (:meth:`~FisheyeModel.apply_with_jacobian_parts`,
checked against central differences in the tests); the exact inverse
(undistorted -> distorted, :meth:`~FisheyeModel.distort`) is a safeguarded
Newton iteration (radial 1-D when there are no tangential terms, since the
gain only scales the displacement along the ray; 2-D otherwise) that
reports convergence per point.  :func:`fit_closed_form_inverse` fits the
closed-form inverse over an output frame (for Kannala-Brandt
``rd = f theta (1 + m1 theta^2 + ...)``, ``theta = atan(ru / f)``; for the
division model the exact one-term solution times a polynomial), by linear
least squares against the exact inverse, or for the smallest worst case
(``objective="max"``, what ``refine="auto"`` tries where it saves Newton steps).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from .._validate import fail, finite_float
from .inverse import minimax_lstsq
from .model import Gain, _poly, check_model_fields

__all__ = [
    "FISHEYE_KINDS",
    "FisheyeModel",
    "KannalaBrandtModel",
    "DivisionModel",
    "FisheyeInverse",
    "fit_closed_form_inverse",
    "HALF_PI",
    "INVERSE_TERMS",
]

HALF_PI = 0.5 * math.pi
#: Largest ``theta`` (radians, 85.5 degrees) the plumb-line fit uses; calibration
#: points beyond it are penalised (see :meth:`FisheyeModel.apply_capped`).
THETA_CAP = 0.95 * HALF_PI
#: Smallest division-model denominator the fit uses (``ru <= 20 rd``).
DIVISION_MIN = 0.05
#: ``forward.kind`` values of this module.
FISHEYE_KINDS = ("kannala-brandt", "division")


def _dhorner(c: Sequence[float], u):
    """d/du of ``c0 + c1 u + c2 u^2 + ...``."""
    acc = 0.0
    for i in range(len(c) - 1, 0, -1):
        acc = acc * u + i * c[i]
    return acc


def _tan_ratio(theta):
    """``(tan(t)/t, (t sec^2 t - tan t) / t^3)``, with series near t = 0."""
    t = np.asarray(theta, dtype=np.float64)
    small = np.abs(t) < 1e-3
    ts = np.where(small, 1.0, t)
    with np.errstate(all="ignore"):
        tn = np.tan(ts)
        c = np.cos(ts)
        T = tn / ts
        h = (ts / (c * c) - tn) / (ts * ts * ts)
    t2 = t * t
    T = np.where(small, 1.0 + t2 / 3.0 + 2.0 * t2 * t2 / 15.0, T)
    h = np.where(small, 2.0 / 3.0 + 8.0 * t2 / 15.0, h)
    return T, h


@dataclass(frozen=True)
class FisheyeModel:
    """Common part of the fisheye families (see the module docstring).

    Attributes: ``centre`` ``(xc, yc)`` pixels; ``coeffs`` the family's
    radial coefficients (``k_i`` or ``l_i``, dimensionless); ``tangential``
    ``()`` or ``(P1, P2)`` (px^-1, Brown's convention); ``gain`` a
    :class:`~unbend.calib.model.Gain` on the radial displacement.
    Subclasses define :meth:`scale_u` (``S`` and ``dS/du`` as functions of
    ``u = rd^2 / length^2``) and :attr:`length` (pixels).
    """

    centre: tuple
    coeffs: tuple = ()
    tangential: tuple = ()
    gain: Gain = field(default_factory=Gain)

    kind = "abstract"

    def __post_init__(self):
        check_model_fields(self, "coeffs", self._coeff_name, lambda n: n in (0, 2), "[] or [P1, P2]")

    _coeff_name = "coeffs"

    # -- family interface -------------------------------------------------
    @property
    def length(self) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def scale_u(self, u):  # pragma: no cover - abstract
        """``(S, dS/du, valid)`` at ``u = (rd / length)^2``."""
        raise NotImplementedError

    # -- shared -----------------------------------------------------------
    @property
    def radial(self) -> tuple:
        """The family's radial coefficients (alias of ``coeffs``)."""
        return self.coeffs

    def replace(self, **kw):
        return replace(self, **kw)

    def radial_map(self, rd):
        """Undistorted radius ``ru(rd)`` without gain and tangential terms
        (pixels; NaN where invalid) and ``dru/drd``."""
        rd = np.asarray(rd, dtype=np.float64)
        L = self.length
        S, dS, ok = self.scale_u((rd / L) ** 2)
        ru = np.where(ok, rd * S, np.nan)
        dru = np.where(ok, S + 2.0 * (rd / L) ** 2 * dS, np.nan)
        return ru, dru

    def valid(self, x, y):
        """Bool mask: the correction is defined at distorted points ``(x, y)``
        (for Kannala-Brandt ``theta < pi/2``; for division a positive
        denominator)."""
        dx = np.asarray(x, dtype=np.float64) - self.centre[0]
        dy = np.asarray(y, dtype=np.float64) - self.centre[1]
        L = self.length
        return self.scale_u((dx * dx + dy * dy) / (L * L))[2]

    def displacement(self, x, y):
        """``(x' - x, y' - y)``; NaN where the correction is undefined."""
        fx, fy = self.apply(x, y)
        return fx - np.asarray(x, dtype=np.float64), fy - np.asarray(y, dtype=np.float64)

    def apply(self, x, y):
        """Correct distorted points ``(x, y)`` (arrays of any matching shape,
        pixels): float64 ``(x', y')``, NaN where :meth:`valid` is False."""
        return self.apply_with_jacobian_parts(x, y)[:2]

    __call__ = apply

    def undistort(self, x, y):
        """Distorted -> undistorted, float64, with a validity mask:
        ``(xu, yu, valid)`` (``xu``, ``yu`` NaN where not valid)."""
        xu, yu = self.apply(x, y)
        return xu, yu, np.isfinite(xu) & np.isfinite(yu)

    def apply_with_jacobian_parts(self, x, y):
        """``(x', y', Jxx, Jxy, Jyx, Jyy)``: the map and its analytic Jacobian
        with respect to the distorted point (NaN where invalid)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        x, y = np.broadcast_arrays(x, y)
        dx = x - self.centre[0]
        dy = y - self.centre[1]
        r2 = dx * dx + dy * dy
        L = self.length
        S, dSu, ok = self.scale_u(r2 / (L * L))
        R = S - 1.0
        dR = dSu / (L * L)                 # dR/d(r^2)
        if self.gain.kind != "none":
            g, dg = self.gain.evaluate(np.arctan2(dy, dx))
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = np.where(r2 > 0, 1.0 / np.where(r2 > 0, r2, 1.0), 0.0)
            tx, ty = -dy * inv, dx * inv
        else:
            g, dg, tx, ty = 1.0, 0.0, 0.0, 0.0
        ox = g * dx * R
        oy = g * dy * R
        jxx = 1.0 + dg * tx * dx * R + g * R + g * dx * dR * 2 * dx
        jxy = dg * ty * dx * R + g * dx * dR * 2 * dy
        jyx = dg * tx * dy * R + g * dy * dR * 2 * dx
        jyy = 1.0 + dg * ty * dy * R + g * R + g * dy * dR * 2 * dy
        if self.tangential:
            p1, p2 = self.tangential
            ox = ox + p1 * (r2 + 2 * dx * dx) + 2 * p2 * dx * dy
            oy = oy + 2 * p1 * dx * dy + p2 * (r2 + 2 * dy * dy)
            jxx = jxx + 6 * p1 * dx + 2 * p2 * dy
            jxy = jxy + 2 * p1 * dy + 2 * p2 * dx
            jyx = jyx + 2 * p1 * dy + 2 * p2 * dx
            jyy = jyy + 2 * p1 * dx + 6 * p2 * dy
        nan = ~ok
        out = [x + ox, y + oy, jxx, jxy, jyx, jyy]
        if nan.any():
            out = [np.where(nan, np.nan, a) for a in out]
        return tuple(np.asarray(a, dtype=np.float64) for a in out)

    def apply_with_jacobian(self, x, y):
        """``(x', y', J)`` with ``J[..., i, j] = d out_i / d in_j``."""
        fx, fy, a, b, c, d = self.apply_with_jacobian_parts(x, y)
        J = np.stack([np.stack([a, b], -1), np.stack([c, d], -1)], -2)
        return fx, fy, J

    def jacobian(self, x, y) -> np.ndarray:
        return self.apply_with_jacobian(x, y)[2]

    def radial_derivative(self, x, y):
        """``d|p' - c| / d rd`` along the ray through ``(x, y)`` without the
        tangential terms (the monotonicity the fit enforces); NaN where
        invalid."""
        dx = np.asarray(x, dtype=np.float64) - self.centre[0]
        dy = np.asarray(y, dtype=np.float64) - self.centre[1]
        r2 = dx * dx + dy * dy
        L = self.length
        S, dSu, ok = self.scale_u(r2 / (L * L))
        g = self.gain.evaluate(np.arctan2(dy, dx))[0] if self.gain.kind != "none" else 1.0
        dru = S + 2.0 * r2 / (L * L) * dSu
        return np.where(ok, 1.0 + g * (dru - 1.0), np.nan)

    def apply_capped(self, x, y):
        """:meth:`apply` made finite for the fit: points beyond the family's cap
        (:meth:`overshoot` > 0: Kannala-Brandt ``theta`` above
        :data:`THETA_CAP`, division denominator below :data:`DIVISION_MIN`)
        are placed on their ray at the capped radius (gain and tangential
        terms left out).  Returns ``(x', y', overshoot)``; the fit adds a
        penalty in proportion to ``overshoot`` (radians / dimensionless)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        fx, fy = self.apply(x, y)
        over = self.overshoot(x, y)
        bad = (over > 0) | ~np.isfinite(fx) | ~np.isfinite(fy)
        if bad.any():
            dx = x - self.centre[0]
            dy = y - self.centre[1]
            rd = np.hypot(dx, dy)
            with np.errstate(all="ignore"):
                q = np.where(rd > 0, self._capped_radius(rd) / np.where(rd > 0, rd, 1.0), 1.0)
            fx = np.where(bad, self.centre[0] + dx * q, fx)
            fy = np.where(bad, self.centre[1] + dy * q, fy)
        return fx, fy, over

    def overshoot(self, x, y):  # pragma: no cover - abstract
        raise NotImplementedError

    def fold_margin_invalid(self, x, y):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- exact inverse ----------------------------------------------------
    def distort(self, xu, yu, tol: float = 1e-10, max_iter: int = 60, rd_max: float | None = None):
        """Exact inverse: distorted positions of undistorted points.

        Returns ``(xd, yd, converged, iterations)``: float64 arrays of the
        input shape, a bool mask, and the iterations used.  ``converged`` is
        False where no distorted point within ``rd_max`` (pixels from the
        centre; default ten times :attr:`length`) corrects to the target
        with a positive radial derivative, or the residual stayed above
        ``tol`` px (``tol * ru / length`` beyond ``ru = length``, for targets
        near theta = 90 degrees) after ``max_iter`` iterations; ``xd``/``yd`` are NaN there.

        Without tangential terms the problem is one-dimensional along the
        ray (the gain scales the displacement along it), solved by Newton's
        method safeguarded by bisection on the monotonic part of
        ``rd -> rd (1 + g (S - 1))``; with P1, P2 that solution starts a 2-D
        Newton iteration (:func:`unbend.calib.reference.invert`).
        """
        xu = np.asarray(xu, dtype=np.float64)
        yu = np.asarray(yu, dtype=np.float64)
        xu, yu = np.broadcast_arrays(xu, yu)
        shape = xu.shape
        tx, ty = xu.ravel(), yu.ravel()
        cx, cy = self.centre
        ux, uy = tx - cx, ty - cy
        ru = np.hypot(ux, uy)
        phi = np.arctan2(uy, ux)
        g = self.gain.evaluate(phi)[0] if self.gain.kind != "none" else np.ones_like(ru)
        L = self.length
        hi_lim = 10.0 * L if rd_max is None else float(rd_max)
        # the monotonic range along each ray: where the radial derivative stays > 0
        grid = np.linspace(0.0, hi_lim, 257)
        S, dSu, ok = self.scale_u((grid / L) ** 2)
        dru = S + 2.0 * (grid / L) ** 2 * dSu
        ok = ok & np.isfinite(dru)

        def h(rd, gg):
            S, dSu, v = self.scale_u((rd / L) ** 2)
            val = rd * (1.0 + gg * (S - 1.0))
            der = 1.0 + gg * (S + 2.0 * (rd / L) ** 2 * dSu - 1.0)
            return np.where(v, val, np.inf), np.where(v, der, np.nan), v

        # per point: bracket [0, b] with b the first grid radius where the ray stops being
        # monotonic or valid; h(b) must exceed ru
        # rays share the bracket when the gain is constant (no gain): one row then
        g_rows, g_inv = (np.unique(g, return_inverse=True) if g.size else (g, g.astype(int)))
        with np.errstate(all="ignore"):
            der = 1.0 + g_rows[:, None] * (dru[None, :] - 1.0)
            good = ok[None, :] & (der > 0)
        first_bad = np.where(good.all(1), grid.size, np.argmin(good, axis=1))[g_inv.ravel()]
        b_idx = np.maximum(first_bad - 1, 0)
        hi = grid[b_idx]
        # refine the end of the monotonic range between the last good and first bad grid radius
        edge = first_bad < grid.size
        if edge.any():
            a_ = hi[edge].copy()
            b_ = grid[np.minimum(first_bad[edge], grid.size - 1)]
            ge = g[edge]
            with np.errstate(all="ignore"):
                for _ in range(48):
                    mid = 0.5 * (a_ + b_)
                    S_, dS_, v_ = self.scale_u((mid / L) ** 2)
                    ok_ = v_ & (1.0 + ge * (S_ + 2.0 * (mid / L) ** 2 * dS_ - 1.0) > 0)
                    a_ = np.where(ok_, mid, a_)
                    b_ = np.where(ok_, b_, mid)
            hi[edge] = a_
        lo = np.zeros_like(ru)
        with np.errstate(all="ignore"):
            h_hi = h(hi, g)[0]
        reach = (h_hi >= ru) & (b_idx > 0)
        rd = np.clip(ru, lo, hi)
        conv = np.zeros(ru.size, dtype=bool)
        it = 0
        # Newton safeguarded as rtsafe (Numerical Recipes): bisect where the step leaves the
        # bracket or does not halve the step before last (near a pole of h, as Kannala-Brandt's
        # at theta = 90 degrees, plain Newton creeps away from it one doubling at a time)
        dx_old = hi - lo
        dx = dx_old.copy()
        with np.errstate(all="ignore"):
            for it in range(1, max_iter + 1):
                val, d1, _ = h(rd, g)
                e = val - ru
                conv = reach & (np.abs(e) <= tol * np.maximum(1.0, ru / L))
                act = reach & ~conv
                if not act.any():
                    break
                lo = np.where(act & (e < 0), rd, lo)
                hi = np.where(act & (e > 0), rd, hi)
                step = rd - e / d1
                inside = (np.isfinite(step) & (step > lo) & (step < hi)
                          & (np.abs(2.0 * e) <= np.abs(dx_old * d1)))
                new = np.where(inside, step, 0.5 * (lo + hi))
                dx_old = np.where(act, dx, dx_old)
                dx = np.where(act, new - rd, dx)
                rd = np.where(act, new, rd)
        with np.errstate(all="ignore"):
            q = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 0.0)
            xd, yd = cx + ux * q, cy + uy * q
            if ru.size:
                zero = ru == 0
                xd[zero], yd[zero] = tx[zero], ty[zero]
        conv = conv | (reach & (ru == 0))
        if self.tangential:
            from .reference import invert

            res = invert(self, tx, ty, x0=np.where(conv, xd, tx), y0=np.where(conv, yd, ty),
                         tol=tol, max_iter=max_iter)
            xd, yd = res.x.ravel(), res.y.ravel()
            rad = np.hypot(xd - cx, yd - cy)
            conv = res.converged.ravel() & (rad <= hi_lim)
            it += res.iterations
        xd = np.where(conv, xd, np.nan)
        yd = np.where(conv, yd, np.nan)
        return xd.reshape(shape), yd.reshape(shape), conv.reshape(shape), it

    def distort_points(self, points, **kw):
        """:meth:`distort` for an ``(N, 2)`` array: ``((N, 2) distorted, (N,) valid)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x, y, ok, _ = self.distort(p[:, 0], p[:, 1], **kw)
        return np.stack([x, y], -1), ok

    def undistort_points(self, points):
        """:meth:`undistort` for an ``(N, 2)`` array: ``((N, 2) undistorted, (N,) valid)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x, y, ok = self.undistort(p[:, 0], p[:, 1])
        return np.stack([x, y], -1), ok

    # -- scaling ----------------------------------------------------------
    def rescaled(self, s: float):
        """The same lens for images resampled by ``s`` (pixel centres at integer
        coordinates: ``x -> (x + 0.5) s - 0.5``): lengths scale by ``s``,
        ``P1, P2`` by ``1/s``, dimensionless coefficients are kept."""
        s = finite_float(s, "scale")
        if not s > 0:
            fail("scale", "a positive factor", s)
        t = 0.5 * s - 0.5
        c = (self.centre[0] * s + t, self.centre[1] * s + t)
        tang = tuple(p / s for p in self.tangential)
        return self._with_length(self.length * s).replace(centre=c, tangential=tang)

    def _with_length(self, L):  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict:
        raise NotImplementedError  # pragma: no cover

    def _common_dict(self) -> dict:
        return {"centre": [float(self.centre[0]), float(self.centre[1])],
                "tangential": [float(v) for v in self.tangential],
                "gain": self.gain.to_dict()}


@dataclass(frozen=True)
class KannalaBrandtModel(FisheyeModel):
    """Kannala-Brandt correction: ``theta = rho (1 + k1 rho^2 + ...)``,
    ``rho = rd / focal``, ``ru = focal tan(theta)`` (module docstring).

    ``focal`` in pixels (> 0); ``coeffs`` = ``(k1, k2, ...)``, dimensionless.
    Valid where ``0 <= theta < pi/2`` and ``theta(rho) > 0`` for ``rho > 0``.
    """

    focal: float = 1.0
    kind = "kannala-brandt"
    _coeff_name = "k"

    def __post_init__(self):
        super().__post_init__()
        f = finite_float(self.focal, "focal")
        if not f > 0:
            fail("focal", "a positive length in pixels", f)
        object.__setattr__(self, "focal", f)

    @property
    def k(self) -> tuple:
        return self.coeffs

    @property
    def length(self) -> float:
        return self.focal

    def theta(self, rd):
        """``theta(rd)`` in radians (any value; not clipped)."""
        rho = np.asarray(rd, dtype=np.float64) / self.focal
        return rho * (1.0 + rho * rho * _poly(self.coeffs, rho * rho)) if self.coeffs else rho

    def scale_u(self, u):
        u = np.asarray(u, dtype=np.float64)
        c = (1.0,) + self.coeffs
        P = _poly(c, u)
        dP = _dhorner(c, u)
        rho = np.sqrt(u)
        th = rho * P
        ok = (th < HALF_PI) & (P > 0)
        T, hh = _tan_ratio(np.where(ok, th, 0.0))
        S = P * T
        dS = dP * T + hh * P * P * (0.5 * P + u * dP)   # T'(theta) = h theta
        return S, dS, ok

    def _with_length(self, L):
        return self.replace(focal=L)

    def _rho_P(self, x, y):
        dx = np.asarray(x, dtype=np.float64) - self.centre[0]
        dy = np.asarray(y, dtype=np.float64) - self.centre[1]
        u = (dx * dx + dy * dy) / (self.focal * self.focal)
        c = (1.0,) + self.coeffs
        return np.sqrt(u), u, _poly(c, u), _dhorner(c, u)

    def overshoot(self, x, y):
        """``max(0, theta - THETA_CAP)`` plus ``max(0, -P)`` (a polynomial
        that turns ``theta`` negative), per point."""
        rho, u, P, _ = self._rho_P(x, y)
        return np.maximum(0.0, rho * P - THETA_CAP) + np.maximum(0.0, -P)

    def _capped_radius(self, rd):
        return np.full_like(rd, self.focal * math.tan(THETA_CAP))

    def fold_margin_invalid(self, x, y):
        """Where ``theta >= pi/2`` the fold test is on ``d theta / d rho``
        (the lens map itself must stay monotonic over the frame)."""
        rho, u, P, dP = self._rho_P(x, y)
        return P + 2.0 * u * dP

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "focal": float(self.focal), "k": [float(v) for v in self.coeffs]}
        d.update(self._common_dict())
        return d

    def field_of_view_deg(self, size) -> float:
        """Full angle (degrees) seen along the frame diagonal: ``2 theta`` at
        the farthest frame corner from the centre (may exceed 180)."""
        w, h = size
        cx, cy = self.centre
        r = max(math.hypot(px - cx, py - cy) for px in (0, w - 1) for py in (0, h - 1))
        return float(2.0 * math.degrees(self.theta(r)))


@dataclass(frozen=True)
class DivisionModel(FisheyeModel):
    """Division correction (Fitzgibbon): ``ru = rd / (1 + l1 u^2 + l2 u^4 ...)``,
    ``u = rd / norm`` (module docstring).

    ``norm`` in pixels (> 0; unbend's fit uses half the frame diagonal);
    ``coeffs`` = ``(l1, l2, ...)``, dimensionless.  Valid where the
    denominator is positive.
    """

    norm: float = 1.0
    kind = "division"
    _coeff_name = "lambda"

    def __post_init__(self):
        super().__post_init__()
        n = finite_float(self.norm, "norm")
        if not n > 0:
            fail("norm", "a positive length in pixels", n)
        object.__setattr__(self, "norm", n)

    @property
    def lambdas(self) -> tuple:
        return self.coeffs

    @property
    def length(self) -> float:
        return self.norm

    def scale_u(self, u):
        u = np.asarray(u, dtype=np.float64)
        c = (1.0,) + self.coeffs
        D = _poly(c, u)
        dD = _dhorner(c, u)
        ok = D > 0
        Ds = np.where(ok, D, 1.0)
        return 1.0 / Ds, -dD / (Ds * Ds), ok

    def _with_length(self, L):
        return self.replace(norm=L)

    def _D(self, x, y):
        dx = np.asarray(x, dtype=np.float64) - self.centre[0]
        dy = np.asarray(y, dtype=np.float64) - self.centre[1]
        return _poly((1.0,) + self.coeffs, (dx * dx + dy * dy) / (self.norm * self.norm))

    def overshoot(self, x, y):
        """``max(0, DIVISION_MIN - D)`` per point, ``D`` the denominator."""
        return np.maximum(0.0, DIVISION_MIN - self._D(x, y))

    def _capped_radius(self, rd):
        return rd / DIVISION_MIN

    def fold_margin_invalid(self, x, y):
        """Where the denominator ``D <= 0`` the correction has no perspective image (the
        lens sees 180 degrees or more there, ``ru -> infinity`` as ``D -> 0``); the map stays
        one-to-one if ``D`` keeps decreasing there: the margin is ``-dD/du`` (dimensionless)."""
        dx = np.asarray(x, dtype=np.float64) - self.centre[0]
        dy = np.asarray(y, dtype=np.float64) - self.centre[1]
        u = (dx * dx + dy * dy) / (self.norm * self.norm)
        return -_dhorner((1.0,) + self.coeffs, u)

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "norm": float(self.norm), "lambda": [float(v) for v in self.coeffs]}
        d.update(self._common_dict())
        return d


# ------------------------------------------------------------ closed-form inverse
@dataclass(frozen=True)
class FisheyeInverse:
    """Closed-form inverse (undistorted -> distorted) of a fisheye forward model.

    ``kind``: the forward kind.  Along the ray from ``centre`` through an
    undistorted point at radius ``ru`` (pixels) the distorted radius is

    * ``kannala-brandt``: ``rd = f t (1 + m1 t^2 + m2 t^4 + ...)`` with
      ``t = atan(ru / f)``;
    * ``division``: ``rd = ru * 2 / (1 + sqrt(1 - 4 l1 v^2)) * (1 + m1 v^2 + ...)``
      with ``v = ru / norm``: the exact one-term solution (``m = 0`` when
      the forward has one term, no gain and no tangential terms);

    ``length`` is ``f`` or ``norm`` (pixels), ``base`` the ``l1`` of the
    division form (0 for Kannala-Brandt), ``coeffs`` the ``m_i``.  Gain and
    tangential terms of the forward are not in the closed form; Newton steps
    on the forward model close the gap (its error is reported).
    """

    kind: str
    centre: tuple
    length: float
    coeffs: tuple = ()
    base: float = 0.0

    def apply(self, x, y):
        """Distorted positions ``(xd, yd)`` of undistorted points (float64;
        NaN where the closed form has no value, e.g. ``4 l1 v^2 > 1``)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        cx, cy = self.centre
        ux, uy = x - cx, y - cy
        ru = np.hypot(ux, uy)
        L = self.length
        with np.errstate(all="ignore"):
            if self.kind == "kannala-brandt":
                t = np.arctan(ru / L)
                rd = L * t * (1.0 + t * t * _poly(self.coeffs, t * t)) if self.coeffs else L * t
            else:
                v2 = (ru / L) ** 2
                disc = 1.0 - 4.0 * self.base * v2
                rd = ru * 2.0 / (1.0 + np.sqrt(disc))
                if self.coeffs:
                    rd = rd * (1.0 + v2 * _poly(self.coeffs, v2))
            q = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 1.0)
        return cx + ux * q, cy + uy * q

    __call__ = apply

    @property
    def radial(self) -> tuple:
        """The ``m_i`` (for code that counts terms)."""
        return self.coeffs

    @property
    def tangential(self) -> tuple:
        return ()

    def to_dict(self) -> dict:
        return {"kind": self.kind, "centre": [float(self.centre[0]), float(self.centre[1])],
                "length": float(self.length), "base": float(self.base),
                "m": [float(v) for v in self.coeffs]}


#: the closed-form inverse's ``m_i`` the kernel holds (kernels/models/fisheye.cl:
#: FINV_M1..FINV_M10)
INVERSE_TERMS = 10


def fit_closed_form_inverse(forward: FisheyeModel, px, py, n_terms: int = 4,
                            objective: str = "rms"):
    """Fit :class:`FisheyeInverse` of ``forward`` at undistorted points ``(px, py)``
    (e.g. every pixel of an output frame) on the exact inverse's radii.
    Points where the exact inverse does not exist are left out.

    ``n_terms``: the ``m_i`` (0 to :data:`INVERSE_TERMS`, the kernel's limit).
    ``objective``: ``"rms"`` (linear least squares: the smallest RMS radius
    error at the points, what ``unbend calibrate`` stores) or ``"max"`` (the
    smallest worst-case radius error, approached by Lawson's iteratively
    reweighted least squares: :func:`unbend.calib.inverse.minimax_lstsq`).
    The worst case is what the engine's 0.01 px tolerance bounds: on a
    fisheye frame it is several times smaller than the least-squares fit's,
    for an RMS somewhat larger (``refine="auto"`` fits such an inverse where
    it saves Newton steps).

    Returns ``(FisheyeInverse, stats)`` with ``stats`` the residual error at
    the points (Euclidean distance to the exact inverse, px: RMS and max) and
    the counts.
    """
    if objective not in ("rms", "max"):
        fail("objective", "'rms' or 'max'", objective)
    n_terms = int(n_terms)
    if not 0 <= n_terms <= INVERSE_TERMS:
        fail("n_terms", f"0 to {INVERSE_TERMS} (the kernel's limit)", n_terms)
    px = np.asarray(px, dtype=np.float64).ravel()
    py = np.asarray(py, dtype=np.float64).ravel()
    xd, yd, ok, _ = forward.distort(px, py)
    cx, cy = forward.centre
    ru = np.hypot(px - cx, py - cy)[ok]
    rd = np.hypot(xd - cx, yd - cy)[ok]
    L = forward.length
    if forward.kind == "kannala-brandt":
        t = np.arctan(ru / L)
        base_rd = L * t
        var = t * t
        base = 0.0
    else:
        base = forward.coeffs[0] if forward.coeffs else 0.0
        v2 = (ru / L) ** 2
        with np.errstate(all="ignore"):
            base_rd = ru * 2.0 / (1.0 + np.sqrt(1.0 - 4.0 * base * v2))
        var = v2
    good = np.isfinite(base_rd) & (ru > 0)
    coeffs: tuple = ()
    if n_terms and good.sum() > n_terms:
        # rd - base_rd = base_rd * sum m_i var^i (weights: plain radius error)
        A = np.stack([base_rd[good] * var[good] ** (i + 1) for i in range(n_terms)], -1)
        b = rd[good] - base_rd[good]
        sc = np.abs(A).max(0)
        sc[sc == 0] = 1.0
        A = A / sc
        m, *_ = np.linalg.lstsq(A, b, rcond=None)
        if objective == "max":
            m = minimax_lstsq(A, b, m)
        coeffs = tuple(float(v) for v in m / sc)
    inv = FisheyeInverse(forward.kind, forward.centre, L, coeffs, float(base))
    xi, yi = inv.apply(px[ok], py[ok])
    e = np.hypot(xi - xd[ok], yi - yd[ok])
    e = e[np.isfinite(e)]
    stats = {"rms_px": float(np.sqrt(np.mean(e * e))) if e.size else float("nan"),
             "max_px": float(e.max()) if e.size else float("nan"),
             "points": int(ok.sum()), "no_inverse": int((~ok).sum())}
    return inv, stats

"""Framing and the closed-form inverse model (thesis ch. 5, improved).

Pixel convention: pixel centres at integer coordinates, (0, 0) is the centre
of the top-left pixel (as OpenCV).

Framing
-------
Output pixel ``q`` shows the undistorted position ``p = c + (q - c) / s``
where ``c`` is the forward model's distortion centre and ``s`` the framing
scale (see :func:`framing_scale`):

* ``same``: ``s = 1``: output pixel (u, v) is the undistorted position (u, v);
* ``fit``: the largest ``s`` for which the whole source frame is visible;
* ``fill``: the smallest ``s`` for which no output pixel falls outside the
  source frame.

Inverse fitting
---------------
For a fixed centre (and fixed gain and higher tangential terms) the inverse
model ``p -> x_d`` is *linear* in ``K1..Kn, P1, P2``, so it is fitted by
linear least squares -- not iteratively as in the thesis -- against the exact
(Newton) inverse of the forward model on a dense grid over the output frame
of the framing it will serve, plus any calibration points inside that
domain.  Gain parameters and ``P3...`` enter nonlinearly and are found by
variable projection (an outer ``scipy.optimize.least_squares`` over those few
parameters around the inner linear solve).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._validate import fail, one_of
from ..errors import CalibrationError, ConvergenceError
from .model import BrownModel, Gain, ModelSpec, parse_model_name
from .reference import invert, output_positions

__all__ = [
    "FRAMINGS",
    "framing_scale",
    "fit_inverse",
    "InverseFit",
    "refine_newton",
    "mapping_error",
    "fold_check",
    "fold_margins",
    "field_of_view",
    "invert_any",
    "DEFAULT_MAX_FOV",
    "frame_samples",
]

FRAMINGS = ("same", "fit", "fill")

#: The parameter of each gain kind that only scales the gain (held at 1 in
#: the inverse fit, where it would be redundant with the K terms).
_GAIN_OFFSET = {"zero-order": "b", "first-order": "c", "sine": "b"}


def _edge_points(size, n_per_side: int | None = None):
    """Points along the border of a ``W x H`` frame (pixel centres)."""
    w, h = int(size[0]), int(size[1])
    nx = n_per_side or min(w, 2048)
    ny = n_per_side or min(h, 2048)
    xs = np.linspace(0.0, w - 1.0, max(nx, 2))
    ys = np.linspace(0.0, h - 1.0, max(ny, 2))
    px = np.concatenate([xs, xs, np.zeros_like(ys), np.full_like(ys, w - 1.0)])
    py = np.concatenate([np.zeros_like(xs), np.full_like(xs, h - 1.0), ys, ys])
    return px, py


#: Default ``max_fov`` (degrees): the widest angle a ``fit`` framing of a
#: Kannala-Brandt correction shows (a perspective image of 180 degrees or more
#: is infinitely large).
DEFAULT_MAX_FOV = 150.0


class _Inverted:
    def __init__(self, x, y, ok):
        self.x, self.y, self.converged = x, y, ok

    @property
    def n_failed(self):
        return int(self.converged.size - np.count_nonzero(self.converged))

    def failed_points(self, tx, ty, limit=5):
        idx = np.flatnonzero(~self.converged.ravel())[:limit]
        tx = np.broadcast_to(tx, self.converged.shape).ravel()
        ty = np.broadcast_to(ty, self.converged.shape).ravel()
        return [(float(tx[i]), float(ty[i])) for i in idx]


def invert_any(forward, px, py):
    """The exact float64 inverse of any forward model: Brown's by
    :func:`unbend.calib.reference.invert`, the fisheye families by their own
    safeguarded Newton (``FisheyeModel.distort``).  Returns an object with
    ``x``, ``y``, ``converged``, ``n_failed`` and ``failed_points``."""
    if hasattr(forward, "distort") and hasattr(forward, "scale_u"):
        x, y, ok, _ = forward.distort(px, py)
        return _Inverted(x, y, ok)
    return invert(forward, px, py)


def angle_focal(forward) -> float | None:
    """The focal length (px) that turns an undistorted radius ``ru`` into a
    view angle ``atan(ru / f)``: Kannala-Brandt's own ``f``; for a division
    correction with ``l1 < 0`` (barrel: the usual fisheye case) the focal
    length of the equidistant lens (``rd = f theta``) that the model matches
    to third order in ``rd``: ``ru = rd (1 - l1 rd^2 / norm^2 + ...)`` against
    ``f tan(rd / f) = rd (1 + rd^2 / (3 f^2) + ...)``, so ``f = norm /
    sqrt(-3 l1)``.  The division model itself has no angle, so its angles
    are this equivalent lens' (reported as such).  ``None`` for other models."""
    kind = getattr(forward, "kind", None)
    if kind == "kannala-brandt":
        return float(forward.focal)
    if kind == "division" and forward.coeffs and forward.coeffs[0] < 0:
        return float(forward.norm / math.sqrt(-3.0 * forward.coeffs[0]))
    return None


def _fov_limited_edges(forward, ux, uy, max_fov: float):
    """Corrected border points of a fisheye-family correction, each moved in
    along its ray to at most ``f tan(max_fov / 2)`` from the centre (and the
    ones without a perspective image put there); ``f``: :func:`angle_focal`."""
    if not 0 < max_fov < 180:
        raise CalibrationError(f"max_fov: expected an angle between 0 and 180 degrees (exclusive), "
                               f"got {max_fov!r}")
    rmax = angle_focal(forward) * np.tan(np.radians(0.5 * max_fov))
    return ux, uy, rmax


def field_of_view(forward, size, scale: float) -> dict | None:
    """Angles (degrees) the output frame of framing scale ``scale`` covers, for
    a fisheye-family correction: ``horizontal``, ``vertical`` and
    ``diagonal`` (through the farther pair of opposite corners), measured
    from the distortion centre, ``atan(ru / f)`` on each side, ``f`` from
    :func:`angle_focal` (``equivalent`` True for a division model: the angles
    of its third-order equidistant match).  ``None`` for models without one
    (Brown, a division model with l1 >= 0)."""
    f0 = angle_focal(forward)
    if f0 is None:
        return None
    w, h = int(size[0]), int(size[1])
    cx, cy = forward.centre
    f = f0 * scale

    def ang(a, b):
        return float(np.degrees(np.arctan(abs(a) / f) + np.arctan(abs(b) / f)))

    d1 = ang(math.hypot(cx, cy), math.hypot(w - 1 - cx, h - 1 - cy))
    d2 = ang(math.hypot(w - 1 - cx, cy), math.hypot(cx, h - 1 - cy))
    return {"horizontal_deg": ang(cx, w - 1 - cx), "vertical_deg": ang(cy, h - 1 - cy),
            "diagonal_deg": max(d1, d2), "focal_px": f0,
            "equivalent": getattr(forward, "kind", None) != "kannala-brandt"}


def framing_scale(forward: BrownModel, size, framing: str = "same",
                  max_fov: float = DEFAULT_MAX_FOV) -> float:
    """The framing scale ``s`` (module docstring) for ``framing``.

    ``fit`` is closed form: the undistorted image of the source border must
    fit inside the output frame.  ``fill`` bisects on ``s`` until every
    border pixel of the output maps inside the source frame (exact Newton
    inverse), to 1e-9 relative; for a fisheye-family correction also within
    ``max_fov`` degrees (below), which bounds it where the lens' horizon lies
    inside the source frame (a circular fisheye: without the bound every
    ``s > 0`` would map inside).

    For a fisheye-family correction (Kannala-Brandt, or a division model
    with l1 < 0) ``fit`` shows at most ``max_fov`` degrees (default
    :data:`DEFAULT_MAX_FOV`; a division model's angles are those of its
    equidistant match, :func:`angle_focal`): border points beyond half of it
    from the axis (or with no perspective image at all: a lens that sees 180
    degrees or more) count as if at ``f tan(max_fov / 2)`` on their ray, so
    the scale stays finite.  Other models ignore ``max_fov``.
    """
    one_of(framing, FRAMINGS, "framing")
    if framing == "same":
        return 1.0
    w, h = int(size[0]), int(size[1])
    cx, cy = forward.centre
    if not (0.0 <= cx <= w - 1.0 and 0.0 <= cy <= h - 1.0):
        # scaling about a centre off the frame cannot frame it (for 'fit' the
        # bounds below would only be one-sided and the result silently wrong)
        raise CalibrationError(f"framing {framing!r}: the distortion centre ({cx:g}, {cy:g}) "
                               f"lies outside the {w}x{h} frame")
    if framing == "fit":
        bx, by = _edge_points(size)
        with np.errstate(all="ignore"):
            ux, uy = forward.apply(bx, by)
        dx, dy = ux - cx, uy - cy
        if angle_focal(forward) is not None:
            _, _, rmax = _fov_limited_edges(forward, ux, uy, max_fov)
            ddx, ddy = bx - cx, by - cy
            rd = np.hypot(ddx, ddy)
            ru = np.hypot(dx, dy)
            far = ~np.isfinite(ru) | (ru > rmax)
            with np.errstate(all="ignore"):
                q = np.where(rd > 0, rmax / np.where(rd > 0, rd, 1.0), 0.0)
            dx = np.where(far, ddx * q, dx)
            dy = np.where(far, ddy * q, dy)
        elif not (np.isfinite(dx).all() and np.isfinite(dy).all()):
            raise CalibrationError("framing 'fit': the correction is undefined at the border of the "
                                   "source frame (no perspective image there: the lens sees 180 "
                                   "degrees or more, and this model has no angle to limit the view "
                                   "by); use framing 'same' or 'fill', or a Kannala-Brandt or "
                                   "division model (e.g. --model KB2DC or D2DC), whose 'fit' shows "
                                   "at most --max-fov degrees")
        lim = []
        for d, lo, hi in ((dx, -cx, w - 1.0 - cx), (dy, -cy, h - 1.0 - cy)):
            pos, neg = d > 1e-9, d < -1e-9
            if pos.any():
                lim.append(np.min(hi / d[pos]))
            if neg.any():
                lim.append(np.min(lo / d[neg]))
        s = float(min(lim)) if lim else 1.0
        if not np.isfinite(s) or s <= 0:
            raise CalibrationError("framing 'fit': the distortion centre lies outside the frame")
        return s
    # fill
    qx, qy = _edge_points(size, None)
    # A fisheye-family correction whose horizon (180 degrees, or the division
    # model's pole) lies inside the source frame maps the whole plane into
    # the frame: every s > 0 would pass the source test, and its infimum 0
    # shows an infinite view.  Such a correction fills at most max_fov degrees
    # (as 'fit' does): every output border pixel must also lie within
    # f tan(max_fov / 2) of the centre.  Lenses whose view the source frame
    # clips first are unaffected.
    rmax = None
    if angle_focal(forward) is not None:
        _, _, rmax = _fov_limited_edges(forward, qx, qy, max_fov)

    def inside(s: float) -> bool:
        px = cx + (qx - cx) / s
        py = cy + (qy - cy) / s
        if rmax is not None and np.hypot(px - cx, py - cy).max() > rmax:
            return False
        res = invert_any(forward, px, py)
        if res.n_failed:
            return False
        return bool(np.all((res.x >= 0) & (res.x <= w - 1) & (res.y >= 0) & (res.y <= h - 1)))

    lo = framing_scale(forward, size, "fit", max_fov) * 0.5
    hi = 1.0
    grow = 0
    while not inside(hi):
        lo, hi = hi, hi * 1.5
        grow += 1
        if grow > 40:
            raise CalibrationError("framing 'fill': no magnification keeps the output inside the source")
    while inside(lo) and lo > 1e-6:
        hi, lo = lo, lo * 0.5
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if inside(mid):
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-9 * hi:
            break
    return float(hi)


def refine_newton(forward: BrownModel, px, py, x, y, steps: int):
    """``steps`` Newton steps on ``forward(x) = p`` from ``(x, y)``, float64.

    The float64 mirror of the kernel's refinement: each step evaluates the
    forward model and its analytic Jacobian at the current estimate and
    solves the 2x2 system.  No damping (the closed form starts close).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    for _ in range(int(steps)):
        fx, fy, J = forward.apply_with_jacobian(x, y)
        ex, ey = fx - px, fy - py
        a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
        det = a * d - b * c
        x = x - (d * ex - b * ey) / det
        y = y - (-c * ex + a * ey) / det
    return x, y


@dataclass
class InverseFit:
    """A fitted inverse model and where it is valid.

    ``model``: the inverse :class:`BrownModel` (undistorted -> distorted);
    ``domain``: ``{"framing": ..., "scale": ...}``; ``stats``: the fit's
    residuals on its grid (RMS and max, pixels) and the sample counts.
    """

    model: BrownModel
    domain: dict
    stats: dict = field(default_factory=dict)


#: rounds of Lawson's reweighting in the fits for the smallest worst case
#: (``objective="max"``: fit_inverse, fisheye.fit_closed_form_inverse): measured on the
#: real 180-degree division fisheye (``same`` framing, 6 terms), the worst case 0.620 px
#: (least squares) -> 0.0548 px after 10 rounds, 0.0545 after 30
MINIMAX_ITERATIONS = 20


def minimax_lstsq(A, b, m, points: int | None = None):
    """Lawson's algorithm for the minimax solution of ``A m ~ b``, started from the
    least-squares ``m``: each point's weight is multiplied by its residual's share of
    the largest (the row weights, the square roots of Lawson's weights, by its square
    root; floored at 1e-6 so that no point drops out), and the weighted least squares
    solved again, MINIMAX_ITERATIONS times; the iterate with the smallest worst case
    is returned.  ``points``: the rows are the x equations of ``points`` points then
    their y equations, and a point's residual is the length of its pair (its error in
    pixels); None: each row is a point."""
    def worst(m):
        r = np.abs(A @ m - b)
        return np.hypot(r[:points], r[points:]) if points else r
    best, best_max = m, float(np.max(worst(m)))
    s = np.ones(points or len(b))
    for _ in range(MINIMAX_ITERATIONS):
        res = worst(m)
        top = float(res.max())
        if not top > 0:
            break
        s = s * np.sqrt(res / top + 1e-6)
        s /= s.max()
        rows = np.concatenate([s, s]) if points else s
        m, *_ = np.linalg.lstsq(A * rows[:, None], b * rows, rcond=None)
        w = float(np.max(worst(m)))
        if w < best_max:
            best, best_max = m, w
    return best


def _design(xi, yi, n_radial: int, gain: Gain, hi_tang: np.ndarray):
    """Columns of the linear inverse model in normalised coordinates.

    Rows: the x equations then the y equations.  Columns:
    ``K1..Kn`` (times the gain), then ``P1, P2`` (times ``1 + P3 r^2 ...``).
    """
    r2 = xi * xi + yi * yi
    cols_x, cols_y = [], []
    if gain.kind != "none":
        g, _ = gain.evaluate(np.arctan2(yi, xi))
    else:
        g = 1.0
    rp = r2.copy()
    for _ in range(n_radial):
        cols_x.append(g * xi * rp)
        cols_y.append(g * yi * rp)
        rp = rp * r2
    if hi_tang is not None:
        S = 1.0
        rp = r2.copy()
        for pj in hi_tang:
            S = S + pj * rp
            rp = rp * r2
        cols_x += [(r2 + 2 * xi * xi) * S, 2 * xi * yi * S]
        cols_y += [2 * xi * yi * S, (r2 + 2 * yi * yi) * S]
    A = np.concatenate([np.stack(cols_x, -1), np.stack(cols_y, -1)], 0)
    return A


def fit_inverse(forward: BrownModel, size, framing: str = "same", spec: ModelSpec | str = "R3P2",
                scale: float | None = None, gain: str | None = None, points=None,
                grid: int = 256, objective: str = "rms") -> InverseFit:
    """Fit the closed-form inverse of ``forward`` for one framing.

    Parameters
    ----------
    forward : the forward (correction) model.
    size : ``(W, H)`` of the frame.
    framing : ``same``, ``fit`` or ``fill`` (module docstring); or pass
        ``scale`` explicitly (then ``framing`` is recorded as given).
    spec : the inverse's shape, ``R<n>[P<m>]`` (``DC`` is not allowed: the
        inverse keeps the forward centre).  Default R3P2 (thesis ch. 5).
    gain : the inverse's gain kind; default the forward's kind (fitted).
    points : optional ``(N, 2)`` undistorted / distorted pairs as a tuple
        ``(undistorted, distorted)`` -- the calibration points; those inside
        the output domain are added to the grid.
    grid : samples per axis of the fitting grid over the output frame
        (its edges included).
    objective : ``"rms"`` (least squares: the thesis' fit, what ``unbend
        calibrate`` stores) or ``"max"`` (then the linear terms refitted at the
        fitted gain for the smallest worst-case error, :func:`minimax_lstsq`:
        what ``refine="auto"`` tries where that saves Newton steps).

    Returns an :class:`InverseFit`.  Raises :class:`ConvergenceError` when
    the forward model cannot be inverted on the grid (it folds over).
    """
    if objective not in OBJECTIVES:
        fail("objective", "'rms' or 'max'", objective)
    return fit_inverses(forward, size, framing, spec, scale, gain, points, grid, (objective,))[objective]


#: fit_inverse's objectives: the smallest RMS, the smallest worst case
OBJECTIVES = ("rms", "max")


def fit_inverses(forward: BrownModel, size, framing: str = "same", spec: ModelSpec | str = "R3P2",
                 scale: float | None = None, gain: str | None = None, points=None,
                 grid: int = 256, objectives=OBJECTIVES) -> dict:
    """:func:`fit_inverse` for several ``objectives`` at once: ``{objective:
    InverseFit}``.  The exact inverse on the grid and the gain's fit are computed
    once and shared (the worst-case fit refits the linear terms at the fitted gain)."""
    if isinstance(objectives, str) or not objectives or any(o not in OBJECTIVES for o in objectives):
        fail("objectives", "some of 'rms', 'max'", objectives)
    if isinstance(spec, str):
        spec = parse_model_name(spec)
    if spec.free_centre:
        fail("inverse model", "R<n>[P<m>] without DC (the inverse keeps the forward centre)", spec.name)
    if scale is None:
        scale = framing_scale(forward, size, framing)
    scale = float(scale)
    gain_kind = forward.gain.kind if gain is None else gain
    w, h = int(size[0]), int(size[1])
    cx, cy = forward.centre
    qx = np.linspace(0.0, w - 1.0, min(grid, w))
    qy = np.linspace(0.0, h - 1.0, min(grid, h))
    QX, QY = np.meshgrid(qx, qy)
    px = (cx + (QX - cx) / scale).ravel()
    py = (cy + (QY - cy) / scale).ravel()
    res = invert(forward, px, py)
    if res.n_failed:
        raise ConvergenceError(
            f"cannot fit an inverse: the forward model does not invert at {res.n_failed} grid points "
            f"(e.g. undistorted {res.failed_points(px, py)}); it folds over inside the {framing} frame")
    dxs, dys = res.x, res.y
    n_grid = px.size
    n_points = 0
    if points is not None:
        und, dist = points
        und = np.asarray(und, dtype=np.float64).reshape(-1, 2)
        dist = np.asarray(dist, dtype=np.float64).reshape(-1, 2)
        lo_x, hi_x = px.min(), px.max()
        lo_y, hi_y = py.min(), py.max()
        m = (und[:, 0] >= lo_x) & (und[:, 0] <= hi_x) & (und[:, 1] >= lo_y) & (und[:, 1] <= hi_y)
        n_points = int(m.sum())
        px = np.concatenate([px, und[m, 0]])
        py = np.concatenate([py, und[m, 1]])
        dxs = np.concatenate([dxs, dist[m, 0]])
        dys = np.concatenate([dys, dist[m, 1]])
    L = 0.5 * float(np.hypot(w, h)) / scale
    xi = (px - cx) / L
    yi = (py - cy) / L
    b = np.concatenate([(dxs - px) / L, (dys - py) / L])

    n_hi = max(spec.n_tangential - 2, 0)
    base_gain = forward.gain if forward.gain.kind == gain_kind else Gain.unity(gain_kind)
    # The offset of the zero-order, first-order and sine gains only rescales
    # the K terms (f K = (f/offset)(offset K)), so it is held at 1 and the
    # other gain parameters are divided by it: the fit stays well posed.
    offset = _GAIN_OFFSET.get(gain_kind)
    full = base_gain.vector()
    names = list(base_gain.names)
    if offset is not None:
        o = base_gain.params[offset]
        o = o if abs(o) > 1e-12 else 1.0
        for i, nm in enumerate(names):
            if nm in ("a",) or (nm == offset):
                full[i] = full[i] / o
        free = [i for i, nm in enumerate(names) if nm != offset]
    else:
        free = list(range(len(names)))
    g0 = full[free]

    def gain_of(tg):
        v = full.copy()
        v[free] = tg
        return base_gain.with_vector(v)

    def solve(theta):
        gn = gain_of(theta[: g0.size]) if full.size else base_gain
        hi = theta[g0.size:] if spec.n_tangential else None
        A = _design(xi, yi, spec.n_radial, gn, hi)
        beta, *_ = np.linalg.lstsq(A, b, rcond=None)
        return beta, A @ beta - b, gn, hi

    theta0 = np.concatenate([g0, np.zeros(n_hi)])
    if theta0.size:
        from scipy.optimize import least_squares

        sol = least_squares(lambda t: solve(t)[1], theta0, method="lm", xtol=1e-14, ftol=1e-14)
        theta = sol.x
    else:
        theta = theta0
    beta_ls, resid_ls, gn, hi = solve(theta)
    n = spec.n_radial
    out = {}
    for objective in objectives:
        beta, resid = beta_ls, resid_ls
        if objective == "max":
            A = _design(xi, yi, spec.n_radial, gn, hi)
            beta = minimax_lstsq(A, b, beta, points=px.size)
            resid = A @ beta - b
        radial = tuple(float(beta[i]) / L ** (2 * (i + 1)) for i in range(n))
        tang: tuple[float, ...] = ()
        if spec.n_tangential:
            tang = (float(beta[n]) / L, float(beta[n + 1]) / L) + tuple(
                float(pj) / L ** (2 * (j + 1)) for j, pj in enumerate(hi))
        model = BrownModel(forward.centre, radial, tang, gn)
        err = np.hypot(resid[: px.size], resid[px.size:]) * L
        stats = {
            "grid_rms_px": float(np.sqrt(np.mean(err[:n_grid] ** 2))),
            "grid_max_px": float(err[:n_grid].max()),
            "grid_samples": int(n_grid),
            "calibration_points_used": n_points,
        }
        if n_points:
            stats["points_rms_px"] = float(np.sqrt(np.mean(err[n_grid:] ** 2)))
            stats["points_max_px"] = float(err[n_grid:].max())
        out[objective] = InverseFit(model, {"framing": framing, "scale": scale}, stats)
    return out


def mapping_error(inverse: BrownModel, forward: BrownModel, size, scale: float = 1.0,
                  refine: int = 0, stride: int = 1, reference=None) -> dict:
    """Error of the inverse (+ ``refine`` Newton steps) over the output frame.

    Statistic and domain: the Euclidean distance, in source pixels, between
    the closed-form source position and the exact (Newton, float64) inverse
    of ``forward``, at every ``stride``-th pixel of the output frame
    (``stride=1``: every pixel).  Returns ``{"rms_px", "max_px", "p99_px",
    "pixels"}``.  ``reference``: precomputed ``(map_x, map_y)`` of the same
    pixels, to share the exact inverse between calls.
    """
    px, py = output_positions(size, forward.centre, scale)
    px, py = px[::stride, ::stride], py[::stride, ::stride]
    if reference is None:
        res = invert(forward, px, py)
        if res.n_failed:  # an error against a non-converged "exact" inverse means nothing
            raise ConvergenceError(
                f"mapping_error: the forward model does not invert at {res.n_failed} of "
                f"{res.converged.size} pixels (e.g. undistorted {res.failed_points(px, py)})")
        rx, ry = res.x, res.y
    else:
        rx, ry = reference
    x, y = inverse.apply(px, py)
    if refine:
        x, y = refine_newton(forward, px, py, x, y, refine)
    e = np.hypot(x - rx, y - ry)
    known = np.isfinite(rx) & np.isfinite(ry)    # pixels without a source (fisheye) are left out
    e = np.where(np.isfinite(e), e, np.inf)[known]
    return {"rms_px": float(np.sqrt(np.mean(e * e))), "max_px": float(e.max()),
            "p99_px": float(np.percentile(e, 99)), "pixels": int(e.size)}


def frame_samples(size, samples: int = 128):
    """A ``samples x samples`` grid over the source frame, corners and edges
    included (pixel centres ``0 .. W-1``, ``0 .. H-1``): ``(X, Y)``."""
    w, h = int(size[0]), int(size[1])
    xs = np.linspace(0.0, w - 1.0, min(samples, w))
    ys = np.linspace(0.0, h - 1.0, min(samples, h))
    return np.meshgrid(xs, ys)


def fold_margins(forward, X, Y) -> np.ndarray:
    """Local invertibility margins of a correction at distorted points ``(X, Y)``.

    ``min(det J / s^2, radial derivative / s)``: the Jacobian determinant of
    the map and ``e^T J e`` with ``e`` the unit vector from the centre (how
    fast the corrected radius grows along the ray), relative to the map's
    scale ``s`` at the centre (so a uniform magnification changes nothing).
    Both are 1 for the identity; the
    correction folds (is not invertible, or runs backwards along a ray)
    where the margin is <= 0.  For fisheye models, where the correction is
    undefined (Kannala-Brandt ``theta >= 90`` degrees, which a wide lens
    legitimately reaches inside its frame) the margin is the family's own
    (``FisheyeModel.fold_margin_invalid``: ``d theta / d rho``; the division
    denominator).
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    with np.errstate(all="ignore"):
        _, _, a, b, c, d = forward.apply_with_jacobian_parts(X, Y)
        det = a * d - b * c
        dx = X - forward.centre[0]
        dy = Y - forward.centre[1]
        r2 = dx * dx + dy * dy
        rad = np.where(r2 > 0, (dx * (a * dx + b * dy) + dy * (c * dx + d * dy)) /
                       np.where(r2 > 0, r2, 1.0), np.minimum(a, d))
        # relative to the map's own scale at the centre (a uniform magnification changes
        # neither straightness nor whether the map folds)
        _, _, a0, b0, c0, d0 = forward.apply_with_jacobian_parts(
            np.array([forward.centre[0]]), np.array([forward.centre[1]]))
        s0 = 0.5 * (a0[0] + d0[0])
        if not (np.isfinite(s0) and s0 > 0):
            s0 = 1.0
        m = np.minimum(det / (s0 * s0), rad / s0)
        bad = ~np.isfinite(m)
        if bad.any() and hasattr(forward, "fold_margin_invalid"):
            m = np.where(bad, forward.fold_margin_invalid(X, Y), m)
        m = np.where(np.isfinite(m), m, -1.0)
    return m


def fold_check(forward, size, samples: int = 128):
    """Where the forward map folds over inside the source frame.

    Based on the Jacobian of Eq 6-1 (:func:`fold_margins`): a valid
    correction keeps its determinant and its radial derivative positive over
    the whole frame, corners included.  Returns ``None`` when it does,
    otherwise ``(x, y, margin)`` of the worst sample (pixels).
    """
    X, Y = frame_samples(size, samples)
    m = fold_margins(forward, X, Y)
    i = np.unravel_index(np.argmin(m), m.shape)
    if m[i] > 0:
        return None
    return float(X[i]), float(Y[i]), float(m[i])

"""Float64 CPU reference: the iterative inverse and resampling (bilinear,
nearest, bicubic).

This module is the yardstick the OpenCL engine is validated against.  It is
deliberately simple NumPy, float64 throughout, and needs no OpenCL.

Pixel convention: pixel centres at integer coordinates, (0, 0) is the centre
of the top-left pixel (as OpenCV).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import BrownModel

__all__ = [
    "CHECK_PIXELS", "frame_stride",
    "InverseResult",
    "invert",
    "output_positions",
    "reference_maps",
    "remap",
    "remap_bicubic",
    "remap_bilinear",
    "remap_nearest",
    "cubic_weights",
    "to_dtype",
    "INTERPOLATIONS",
    "CUBIC_A",
]

#: the resampling modes of :func:`remap` (and of the engine)
INTERPOLATIONS = ("bilinear", "nearest", "bicubic")
#: the Keys cubic's parameter of OpenCV's ``INTER_CUBIC`` (imgwarp.cpp, ``interpolateCubic``)
CUBIC_A = -0.75

#: output frames up to this many pixels are checked at every pixel, larger ones on a stride
CHECK_PIXELS = 4 * 1024 * 1024


def frame_stride(size, max_pixels: int = CHECK_PIXELS) -> int:
    """The one sampling rule for checks over an output frame of ``size``
    ``(W, H)`` (the engine's mapping error, the calibrator's inverse
    report and search): every pixel up to ``max_pixels``, beyond that every
    ``stride``-th row and column, the smallest stride that leaves at most
    about ``max_pixels`` points."""
    w, h = size
    n = int(w) * int(h)
    return 1 if n <= max_pixels else int(math.ceil(math.sqrt(n / max_pixels)))



@dataclass
class InverseResult:
    """Result of :func:`invert`.

    ``x``, ``y``: the solutions (float64, input shape); ``converged``: a bool
    mask; ``iterations``: the Newton iterations taken; ``max_residual``: the
    largest ``|model(x, y) - target|`` in pixels over converged points.
    """

    x: np.ndarray
    y: np.ndarray
    converged: np.ndarray
    iterations: int
    max_residual: float

    @property
    def n_failed(self) -> int:
        return int(self.converged.size - np.count_nonzero(self.converged))

    def failed_points(self, target_x, target_y, limit: int = 5):
        """Up to ``limit`` ``(x, y)`` targets that did not converge."""
        idx = np.flatnonzero(~self.converged.ravel())[:limit]
        tx = np.broadcast_to(target_x, self.converged.shape).ravel()
        ty = np.broadcast_to(target_y, self.converged.shape).ravel()
        return [(float(tx[i]), float(ty[i])) for i in idx]


def invert(model: BrownModel, tx, ty, x0=None, y0=None, tol: float = 1e-10,
           max_iter: int = 50) -> InverseResult:
    """Solve ``model(x, y) = (tx, ty)`` for ``(x, y)`` by Newton's method.

    Applied to the forward model this gives the exact distorted position of an
    undistorted point: the "guess and refine" method of thesis §2.5 / §5.1,
    done with the analytic Jacobian.  Float64, vectorised over any shape.

    Parameters
    ----------
    model : the map to invert (usually the forward model).
    tx, ty : target points, pixels.
    x0, y0 : starting guess; default ``t - (model(t) - t)``, i.e. subtract
        the correction evaluated at the target (thesis §2.5).
    tol : convergence tolerance on the residual, pixels.
    max_iter : iteration limit.

    A step that increases a point's residual is halved (up to 30 times), so
    the iteration does not run away near a fold; a point for which even the
    smallest step does not reduce the residual is stuck (at a fold, where the
    Jacobian is singular) and is given up at once.  Points whose residual is
    still above ``tol`` after ``max_iter`` iterations, stuck points, and
    solutions where the map folds over (Jacobian determinant <= 0: not a
    local inverse) are reported in ``converged`` (False) rather than raised.
    Note that beyond a fold a polynomial model can have a second, "reflected"
    preimage with a positive determinant; that one is a genuine solution of
    ``model(x, y) = t`` and is reported as converged.
    """
    tx = np.asarray(tx, dtype=np.float64)
    ty = np.asarray(ty, dtype=np.float64)
    tx, ty = np.broadcast_arrays(tx, ty)
    shape = tx.shape
    tx = tx.ravel()
    ty = ty.ravel()
    if x0 is None or y0 is None:
        fx, fy = model.apply(tx, ty)
        x = 2.0 * tx - fx
        y = 2.0 * ty - fy
    else:
        x = np.broadcast_to(np.asarray(x0, dtype=np.float64), shape).ravel().copy()
        y = np.broadcast_to(np.asarray(y0, dtype=np.float64), shape).ravel().copy()
    active = np.arange(tx.size)
    converged = np.zeros(tx.size, dtype=bool)
    residual = np.full(tx.size, np.inf)
    it = 0
    carried = None    # the model and its Jacobian at x[active], y[active], from the last step
    for it in range(1, max_iter + 1):
        if active.size == 0:
            it -= 1
            break
        ax, ay = x[active], y[active]
        if carried is None:
            fx, fy, a, b, c, d = model.apply_with_jacobian_parts(ax, ay)
        else:
            fx, fy, a, b, c, d = carried
        ex, ey = fx - tx[active], fy - ty[active]
        err = np.hypot(ex, ey)
        residual[active] = err
        done = err <= tol
        det = a * d - b * c
        converged[active[done & (det > 0)]] = True
        keep = ~done
        active = active[keep]
        if active.size == 0:
            break
        ax, ay, ex, ey, err = ax[keep], ay[keep], ex[keep], ey[keep], err[keep]
        a, b, c, d, det = a[keep], b[keep], c[keep], d[keep], det[keep]
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (d * ex - b * ey) / det
            sy = (-c * ex + a * ey) / det
        bad = ~np.isfinite(sx) | ~np.isfinite(sy)
        sx[bad] = ex[bad]
        sy[bad] = ey[bad]
        step = np.ones_like(sx)
        nx, ny = ax - sx, ay - sy
        stuck = np.zeros(active.size, dtype=bool)
        for k in range(31):  # backtracking on points whose residual grew
            # with the Jacobian: at the accepted points it is the next iteration's
            parts = model.apply_with_jacobian_parts(nx, ny)
            gx, gy = parts[0], parts[1]
            nerr = np.hypot(gx - tx[active], gy - ty[active])
            worse = ~(nerr <= err)
            if not worse.any():
                break
            if k == 30:  # no step of 2^-30 or more helps: stuck
                stuck = worse
                break
            step[worse] *= 0.5
            nx = np.where(worse, ax - step * sx, nx)
            ny = np.where(worse, ay - step * sy, ny)
        x[active] = np.where(stuck, ax, nx)
        y[active] = np.where(stuck, ay, ny)
        active = active[~stuck]
        carried = tuple(v[~stuck] for v in parts)   # parts were evaluated at nx, ny
    else:
        # final residual check after the last update
        if active.size:
            fx, fy, J = model.apply_with_jacobian(x[active], y[active])
            err = np.hypot(fx - tx[active], fy - ty[active])
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            residual[active] = err
            converged[active[(err <= tol) & (det > 0)]] = True
    good = converged
    max_res = float(residual[good].max()) if good.any() else float("inf")
    return InverseResult(x.reshape(shape), y.reshape(shape), good.reshape(shape), it, max_res)


def output_positions(size, centre, scale: float = 1.0):
    """Undistorted positions of every output pixel for a framing scale.

    Output pixel ``q = (u, v)`` (integer pixel centres, ``size = (W, H)``)
    shows the undistorted position ``p = c + (q - c) / scale`` where ``c`` is
    the distortion centre: ``scale > 1`` magnifies, ``scale < 1`` shows more.
    Returns float64 ``(px, py)`` of shape ``(H, W)``.
    """
    w, h = int(size[0]), int(size[1])
    u = np.arange(w, dtype=np.float64)
    v = np.arange(h, dtype=np.float64)
    px = centre[0] + (u - centre[0]) / scale
    py = centre[1] + (v - centre[1]) / scale
    return np.broadcast_to(px[None, :], (h, w)), np.broadcast_to(py[:, None], (h, w))


#: lattice_maps' kinks: a block is taken per pixel where its lattice points lie within
#: this many pixels of the ray's line on both sides (kernels/lattice.cl KINK_M)
KINK_MARGIN_PX = 2.0


def lattice_maps(source_at, size, pixels: int = 64, points: int = 16, rows: int = 1,
                 quad: bool = False, out_rows=None, kinks=()):
    """Float64 twin of the kernel's full lattice (``kernels/lattice.cl`` with
    ``-DLATTICE_FULL``): source positions computed at ``points`` lattice
    points of every work item's ``pixels``-pixel row segment and interpolated
    linearly to its pixels.

    Work item ``i`` of a row covers columns ``ub .. ub + pixels - 1``,
    ``ub = min(i * pixels, W - pixels)`` (the last item is moved back to end
    at the frame's edge, as the kernel's ``ROW_AND_COLUMNS``); its lattice
    points are at columns ``ub + k (pixels - 1) / (points - 1)``; pixel ``ub + j``
    interpolates between points ``a = min(floor(q), points - 2)`` and ``a + 1``
    with weight ``q - a``, ``q = j (points - 1) / (pixels - 1)``.
    ``source_at(qx, qy)`` gives the float64 source position of output
    positions (arrays; pixel centres at integer coordinates), e.g. the
    closed-form inverse plus the kernel's Newton steps.  With ``rows`` R > 1
    (``-DLATTICE_ROWS``) the lattice runs on rows ``vt = R k`` and ``vb =
    min(vt + R, H - 1)`` only, and row ``v`` in ``[vt, vt + R)`` takes their
    blend ``(v - vt) / (vb - vt)`` before the interpolation along the row.
    With ``quad`` (``-DLATTICE_QUAD``, ``rows`` > 1) the lattice is quadratic:
    the blend between rows adds ``-s (1 - s) / 2 C`` (``s`` the row's blend
    weight), ``C`` the mean of the second differences across rows at ``vt``
    (rows ``vt - R, vt, vb``) and at ``vb`` (``vt, vb, vb + R``; only the one
    at ``vt`` where ``vb + R`` is past the last row, only the one at ``vb``
    where ``vt < R``, none where ``vb - vt < R``); then the interpolation
    along the row adds ``-t (1 - t) / 2 S_a``, ``S_a = (D_a + D_a+1) / 2``,
    ``D_k = f_k-1 - 2 f_k + f_k+1`` the second differences of the blended
    row's points (``D_0 = D_1``, ``D_last = D_last-1``), ``a`` the pixel's own
    segment.
    Returns float64 ``(map_x, map_y)`` of shape ``(H, W)`` (``W >= pixels``);
    with ``out_rows`` (output row indices) only those rows, shape
    ``(len(out_rows), W)``, the same values as those rows of the whole maps
    (only the lattice rows they need are computed).
    With ``kinks`` (``rows`` > 1: the kernel's kink blocks, ``kernels/lattice.cl``
    LAT_KINK_DECL), each a function ``(qx, qy, sx, sy) -> (cross, dot)`` of output
    positions and their lattice source positions giving, in pixels, the signed
    distance of a point from the line of a ray along which the mapping bends and its
    distance along the ray: a block (rows ``vt .. vt + R - 1`` of one work item)
    whose lattice points (rows ``vt``, ``vb`` and with ``quad`` ``vp``, ``vn``) lie
    within KINK_MARGIN_PX of the line on both sides, one of them at most that far
    behind the origin, takes ``source_at`` at each of its pixels instead.
    """
    w, h = int(size[0]), int(size[1])
    if w < pixels:
        raise ValueError(f"lattice_maps: expected a frame at least {pixels} wide, got {w}")
    if not (isinstance(rows, (int, np.integer)) and rows >= 1):
        raise ValueError(f"lattice_maps: expected rows >= 1, got {rows!r}")
    starts = np.minimum(np.arange(0, w, pixels), w - pixels)
    k = np.arange(points, dtype=np.float64) * (pixels - 1) / (points - 1)
    qx = (starts[:, None] + k[None, :]).ravel()
    sel = np.arange(h) if out_rows is None else np.asarray(out_rows, dtype=np.int64).ravel()
    if sel.size and (sel.min() < 0 or sel.max() >= h):
        raise ValueError(f"lattice_maps: out_rows must lie in 0..{h - 1}")
    n = sel.size
    if quad and (rows < 2 or points < 3):
        raise ValueError(f"lattice_maps: the quadratic lattice needs rows > 1 and 3 points or "
                         f"more, got rows={rows}, points={points}")
    if rows > 1:
        vt = (sel // rows) * rows
        vb = np.minimum(vt + rows, h - 1)
        vp = np.where(vt >= rows, vt - rows, 0)
        vn = np.minimum(vb + rows, h - 1)
        lrows = np.unique(np.concatenate([vt, vb] + ([vp, vn] if quad else []))).astype(np.float64)
    else:
        lrows = sel.astype(np.float64)
    lqx = np.broadcast_to(qx[None, :], (lrows.size, qx.size))
    lqy = np.broadcast_to(lrows[:, None], (lrows.size, qx.size))
    lx, ly = source_at(lqx, lqy)
    kinked = None
    if rows > 1 and kinks:
        kinked = _kinked(kinks, lrows, lqx, lqy, lx, ly, [vt, vb] + ([vp, vn] if quad else []),
                         starts.size, points)
    if rows > 1:
        at = {int(r): i for i, r in enumerate(lrows)}
        it = np.array([at[int(r)] for r in vt])
        ib = np.array([at[int(r)] for r in vb])
        den = (vb - vt).astype(np.float64)
        t = np.where(den > 0, (sel - vt) / np.where(den > 0, den, 1.0), 0.0)[:, None]
        lx = np.asarray(lx, np.float64)
        ly = np.asarray(ly, np.float64)
        if quad:
            ip = np.array([at[int(r)] for r in vp])
            inn = np.array([at[int(r)] for r in vn])
            reg = (vb - vt) == rows
            hp = (reg & (vt >= rows))[:, None]
            hn = (reg & (vb + rows <= h - 1))[:, None]

            def blend(f):
                dt = f[ip] - 2.0 * f[it] + f[ib]
                db = f[it] - 2.0 * f[ib] + f[inn]
                c = np.where(hp, np.where(hn, 0.5 * (dt + db), dt), np.where(hn, db, 0.0))
                return f[it] + t * (f[ib] - f[it]) - 0.5 * t * (1.0 - t) * c
            lx, ly = blend(lx), blend(ly)
        else:
            lx = lx[it] + t * (lx[ib] - lx[it])
            ly = ly[it] + t * (ly[ib] - ly[it])
    lx = np.asarray(lx, np.float64).reshape(n, starts.size, points)
    ly = np.asarray(ly, np.float64).reshape(n, starts.size, points)
    j = np.arange(pixels)
    q = j * (points - 1) / (pixels - 1)
    a = np.minimum(np.floor(q).astype(int), points - 2)
    t = q - a
    if quad:
        def segment_curvature(f):
            d = np.empty_like(f)
            d[..., 1:-1] = f[..., :-2] - 2.0 * f[..., 1:-1] + f[..., 2:]
            d[..., 0], d[..., -1] = d[..., 1], d[..., -2]
            return 0.5 * (d[..., :-1] + d[..., 1:])
        sx, sy = segment_curvature(lx), segment_curvature(ly)
        c = -t * (1.0 - t) / 2.0
        sa = a          # each pixel's own segment
    mx = np.empty((n, w))
    my = np.empty((n, w))
    for i, ub in enumerate(starts):     # later items overwrite the overlap, as in the kernel
        ox = lx[:, i, a] + t * (lx[:, i, a + 1] - lx[:, i, a])
        oy = ly[:, i, a] + t * (ly[:, i, a + 1] - ly[:, i, a])
        if quad:
            ox = ox + c * sx[:, i, sa]
            oy = oy + c * sy[:, i, sa]
        if kinked is not None and kinked[:, i].any():
            kr = np.nonzero(kinked[:, i])[0]
            ex, ey = source_at(np.broadcast_to(np.arange(ub, ub + pixels, dtype=np.float64),
                                               (kr.size, pixels)),
                               np.broadcast_to(sel[kr].astype(np.float64)[:, None],
                                               (kr.size, pixels)))
            ox[kr], oy[kr] = ex, ey
        mx[:, ub:ub + pixels] = ox
        my[:, ub:ub + pixels] = oy
    return mx, my


def _kinked(kinks, lrows, lqx, lqy, lx, ly, used, items: int, points: int) -> np.ndarray:
    """lattice_maps' kink rule: for each block (one entry of the arrays in ``used``,
    the lattice rows its interpolation reads) and work item, whether its lattice
    points lie within KINK_MARGIN_PX of one kink's line on both sides, one of them
    at most that far behind its origin (NaN never counts)."""
    m = KINK_MARGIN_PX
    idx = {int(r): i for i, r in enumerate(lrows)}
    out = np.zeros((len(used[0]), items), dtype=bool)
    for kink in kinks:
        cr, dt = (np.asarray(a, np.float64).reshape(len(lrows), items, points)
                  for a in kink(lqx, lqy, np.asarray(lx, np.float64), np.asarray(ly, np.float64)))
        with np.errstate(invalid="ignore"):
            sides = np.stack([cr > -m, cr < m, dt > -m])
        at = np.stack([sides[:, [idx[int(r)] for r in rr]] for rr in used])  # used, 3, blocks, items, points
        out |= at.any(axis=(0, 4)).all(axis=0)
    return out


def kink_blocks(source_at, size, kinks, rows: int, pixels: int = 64, points: int = 16,
                quad: bool = False) -> np.ndarray:
    """Which blocks of the row lattice (rows ``R k .. R k + R - 1`` of the work item
    covering columns ``ub .. ub + pixels - 1``, as lattice_maps takes them) the kink
    rule of ``lattice_maps(kinks=...)`` takes per pixel: a boolean array, one row per
    block row and one column per work item.  ``source_at`` as lattice_maps'."""
    w, h = int(size[0]), int(size[1])
    starts = np.minimum(np.arange(0, w, pixels), w - pixels)
    k = np.arange(points, dtype=np.float64) * (pixels - 1) / (points - 1)
    qx = (starts[:, None] + k[None, :]).ravel()
    vt = np.arange(0, h, rows)
    vb = np.minimum(vt + rows, h - 1)
    used = [vt, vb]
    if quad:
        used += [np.where(vt >= rows, vt - rows, 0), np.minimum(vb + rows, h - 1)]
    lrows = np.unique(np.concatenate(used)).astype(np.float64)
    lqx = np.broadcast_to(qx[None, :], (lrows.size, qx.size))
    lqy = np.broadcast_to(lrows[:, None], (lrows.size, qx.size))
    lx, ly = source_at(lqx, lqy)
    return _kinked(kinks, lrows, lqx, lqy, lx, ly, used, starts.size, points)


def reference_maps(forward: BrownModel, size, scale: float = 1.0, tol: float = 1e-10,
                   max_iter: int = 50, strict: bool = True):
    """Exact source-position maps of a frame: the Newton inverse of ``forward``.

    Returns float64 ``(map_x, map_y)`` of shape ``(H, W)``: for each output
    pixel, the distorted (source) position whose correction lands on it.
    With ``strict`` a point that does not converge raises
    :class:`~unbend.errors.ConvergenceError` naming where.
    """
    px, py = output_positions(size, forward.centre, scale)
    res = invert(forward, px, py, tol=tol, max_iter=max_iter)
    if strict and res.n_failed:
        from ..errors import ConvergenceError

        pts = res.failed_points(px, py)
        raise ConvergenceError(
            f"the forward model cannot be inverted at {res.n_failed} of {res.converged.size} "
            f"output pixels (e.g. undistorted positions {pts}); the model folds over there")
    return res.x, res.y


def _source(image):
    img = np.asarray(image)
    if img.ndim == 2:
        return img, img[:, :, None].astype(np.float64)
    if img.ndim == 3:
        return img, img.astype(np.float64)
    raise ValueError(f"image: expected HxW or HxWxC, got shape {img.shape}")


def _check_border(border: str) -> None:
    if border not in ("constant", "replicate"):
        raise ValueError(f"border: expected 'constant' or 'replicate', got {border!r}")


def _positions(map_x, map_y, w: int, h: int, margin: float):
    """float64 maps, their finiteness, and the maps with NaN sent off the
    top-left corner and everything clipped to ``margin`` pixels beyond the
    frame (far-away positions stay representable as ints; all their taps are
    outside either way)."""
    mx = np.asarray(map_x, dtype=np.float64)
    my = np.asarray(map_y, dtype=np.float64)
    finite = np.isfinite(mx) & np.isfinite(my)
    # NaN has no side: send it off the top-left corner; +-inf is clamped
    # below like any far-away position (replicate then takes that edge).
    mx = np.where(np.isnan(mx), -margin, mx)
    my = np.where(np.isnan(my), -margin, my)
    return finite, np.clip(mx, -margin, w - 1 + margin), np.clip(my, -margin, h - 1 + margin)


def _tap_function(src, border: str, border_value: float):
    h, w = src.shape[:2]

    def tap(xi, yi):
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        vals = src[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
        if border == "constant":
            vals = np.where(inside[..., None], vals, float(border_value))
        return vals

    return tap


def remap_bilinear(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray,
                   border: str = "constant", border_value: float = 0.0) -> np.ndarray:
    """Float64 bilinear resampling (Eq 2-2) of ``image`` at ``(map_x, map_y)``.

    ``image``: HxW or HxWxC (C = 1, 3, 4), any numeric dtype.  Returns
    float64 of shape ``map_x.shape`` (+ ``(C,)``) -- no rounding; see
    :func:`to_dtype`.  Pixel centres at integer coordinates (as OpenCV).

    Border semantics (same as the engine, and as ``cv2.remap`` with
    ``INTER_LINEAR``): each of the four taps ``(x0, y0) ... (x0+1, y0+1)``
    with ``x0 = floor(x)`` that lies outside the image takes the border value
    (``constant``) or the nearest edge pixel (``replicate``).  So a position
    whose whole 2x2 neighbourhood is inside is plain bilinear interpolation,
    one within a pixel of the edge blends towards the border value, and one
    further out is the border value.  Non-finite positions give the border
    value (``constant``) or are clamped (``replicate``).
    """
    img, src = _source(image)
    _check_border(border)
    h, w, c = src.shape
    finite, mx, my = _positions(map_x, map_y, w, h, 2.0)
    x0 = np.floor(mx)
    y0 = np.floor(my)
    ax = (mx - x0)[..., None]
    ay = (my - y0)[..., None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    tap = _tap_function(src, border, border_value)
    out = (1 - ay) * ((1 - ax) * tap(x0, y0) + ax * tap(x0 + 1, y0)) + \
        ay * ((1 - ax) * tap(x0, y0 + 1) + ax * tap(x0 + 1, y0 + 1))
    if border == "constant":
        out = np.where(finite[..., None], out, float(border_value))
    return out[..., 0] if img.ndim == 2 else out


def remap_nearest(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray,
                  border: str = "constant", border_value: float = 0.0) -> np.ndarray:
    """Float64 nearest-neighbour resampling of ``image`` at ``(map_x, map_y)``.

    Each output is exactly one source pixel, ``(floor(x + 0.5), floor(y +
    0.5))``: the pixel whose centre is nearest (pixel centres at integer
    coordinates), ties rounded up (towards +x, +y).  Rounding half up is
    translation-invariant (``floor(u + b + 0.5) = u + floor(b + 0.5)`` for an
    integer ``u``), which the engine relies on; ``cv2.remap`` with
    ``INTER_NEAREST`` rounds ties to even instead (``cvRound``), so the two
    differ only at positions exactly half-way between two pixel centres.

    Borders as :func:`remap_bilinear` with a single tap: a chosen pixel
    outside the image takes the border value (``constant``) or the nearest
    edge pixel (``replicate``); non-finite positions give the border value
    (``constant``) or are clamped (``replicate``).  Returns float64 (values
    of the source, unchanged).
    """
    img, src = _source(image)
    _check_border(border)
    h, w, c = src.shape
    finite, mx, my = _positions(map_x, map_y, w, h, 2.0)
    xi = np.floor(mx + 0.5).astype(np.int64)
    yi = np.floor(my + 0.5).astype(np.int64)
    out = _tap_function(src, border, border_value)(xi, yi)
    if border == "constant":
        out = np.where(finite[..., None], out, float(border_value))
    return out[..., 0] if img.ndim == 2 else out


def cubic_weights(t, a: float = CUBIC_A):
    """The four weights of the Keys cubic convolution kernel for fractional
    offsets ``t`` in [0, 1): taps at ``-1, 0, 1, 2`` relative to ``floor(x)``.

    With ``a = -0.75`` these are OpenCV's ``INTER_CUBIC`` weights (imgwarp.cpp,
    ``interpolateCubic``, the fourth weight as ``1 - w0 - w1 - w2``), in
    float64.  Returns a tuple of four arrays of ``t``'s shape."""
    t = np.asarray(t, dtype=np.float64)
    t1 = t + 1.0
    s = 1.0 - t
    w0 = ((a * t1 - 5.0 * a) * t1 + 8.0 * a) * t1 - 4.0 * a
    w1 = ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0
    w2 = ((a + 2.0) * s - (a + 3.0)) * s * s + 1.0
    return w0, w1, w2, 1.0 - w0 - w1 - w2


def remap_bicubic(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray,
                  border: str = "constant", border_value: float = 0.0) -> np.ndarray:
    """Float64 bicubic resampling of ``image`` at ``(map_x, map_y)``: as
    ``cv2.remap`` with ``INTER_CUBIC``, at the exact positions.

    The 4x4 taps ``x0 - 1 .. x0 + 2`` by ``y0 - 1 .. y0 + 2`` (``x0 =
    floor(x)``, pixel centres at integer coordinates) weighted separably by
    :func:`cubic_weights` (Keys, ``a = -0.75``) of ``x - x0`` and ``y - y0``.
    Borders as ``cv2.remap`` (``remapBicubic``): each tap outside the image
    takes the border value (``constant``) or the nearest edge pixel
    (``replicate``), so a position whose 4x4 neighbourhood is wholly outside
    is the border value.  Non-finite positions give the border value
    (``constant``) or are clamped (``replicate``).

    Measured against OpenCV 5.1's ``cv2.remap(..., cv2.INTER_CUBIC)`` with
    float32 maps (``tests/test_reference.py``, random images and positions
    inside and around the frame): within 1 LSB for uint8 and uint16 (its
    rounding of ties, half to even for 16 bits), within 3e-7 for float32, for
    both border modes.  (OpenCV's fixed-point maps, ``CV_16SC2``, round
    positions to 1/32 px; this reference never does.)  The result can overshoot the input's range (the kernel has
    negative lobes): returns float64, unrounded and unsaturated; see
    :func:`to_dtype`.
    """
    img, src = _source(image)
    _check_border(border)
    h, w, c = src.shape
    finite, mx, my = _positions(map_x, map_y, w, h, 3.0)
    x0 = np.floor(mx)
    y0 = np.floor(my)
    wx = [v[..., None] for v in cubic_weights(mx - x0)]
    wy = [v[..., None] for v in cubic_weights(my - y0)]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    tap = _tap_function(src, border, border_value)
    out = 0.0
    for j in range(4):
        row = 0.0
        for i in range(4):
            row = row + wx[i] * tap(x0 - 1 + i, y0 - 1 + j)
        out = out + wy[j] * row
    if border == "constant":
        out = np.where(finite[..., None], out, float(border_value))
    return out[..., 0] if img.ndim == 2 else out


def remap(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray,
          interpolation: str = "bilinear", border: str = "constant",
          border_value: float = 0.0) -> np.ndarray:
    """Float64 resampling with one of :data:`INTERPOLATIONS`:
    :func:`remap_bilinear`, :func:`remap_nearest` or :func:`remap_bicubic`."""
    fns = {"bilinear": remap_bilinear, "nearest": remap_nearest, "bicubic": remap_bicubic}
    if interpolation not in fns:
        raise ValueError(f"interpolation: expected one of {', '.join(INTERPOLATIONS)}, "
                         f"got {interpolation!r}")
    return fns[interpolation](image, map_x, map_y, border, border_value)


def to_dtype(values: np.ndarray, dtype) -> np.ndarray:
    """Convert float64 samples to ``dtype``: round half up (to nearest) and
    saturate for integer types (as the kernels do), plain cast for floats.
    NaN becomes 0 for integer types (OpenCL ``convert_<int>_sat`` semantics)."""
    dtype = np.dtype(dtype)
    values = np.asarray(values, dtype=np.float64)
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        values = np.where(np.isnan(values), 0.0, values)
        return np.clip(np.floor(values + 0.5), info.min, info.max).astype(dtype)
    return values.astype(dtype)

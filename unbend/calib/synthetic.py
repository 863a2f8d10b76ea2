"""Synthetic ground truth for calibration tests: rendered chessboards and plumb-line jigs.

Pure NumPy (and OpenCV only for the optional blur); no OpenCL.

Pixel convention: pixel centres at integer coordinates, ``(0, 0)`` is the centre of the top-left
pixel (as OpenCV); pixel ``(x, y)`` covers ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``.

The lens is given as ``forward(xd, yd) -> (xu, yu)``: a vectorised float64 callable mapping
*distorted* pixel coordinates (where a point appears in the image) to *undistorted* ones (where
a pinhole camera would have put it) - the correction direction of Brown's model, Eq 2-1 (e.g.
``BrownModel.apply``).  It must accept arrays of any shape and return two arrays of that shape.

Board coordinates are in units of squares, with inner corner ``(i, j)`` (column ``i``, row
``j``) at ``(i, j)``; so the squares span ``[-1, columns] x [-1, rows]`` for a pattern of
``(columns, rows)`` inner corners, and the square touching corner ``(0, 0)`` at its top left is
black (OpenCV's board layout).  A *homography* maps board coordinates to undistorted pixels.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from unbend.errors import ConvergenceError

__all__ = [
    "distort_points",
    "board_corners",
    "default_homography",
    "render_chessboard_view",
    "random_views",
    "jig_points",
    "synthetic_jig_lines",
]

Forward = Callable[[np.ndarray, np.ndarray], tuple]


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def _rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ValueError(f"expected rng as a numpy Generator, an int seed or None, got {type(rng).__name__}")


def _size(image_size) -> tuple[int, int]:
    ok = (
        isinstance(image_size, (tuple, list))
        and len(image_size) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 16
                for v in image_size)
    )
    if not ok:
        raise ValueError(f"expected image_size as (W, H), two integers >= 16, got {image_size!r}")
    return int(image_size[0]), int(image_size[1])


def _pattern(pattern) -> tuple[int, int]:
    ok = (
        isinstance(pattern, (tuple, list))
        and len(pattern) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 2
                for v in pattern)
    )
    if not ok:
        raise ValueError(f"expected pattern as (columns, rows) of inner corners, two integers >= 2, got {pattern!r}")
    return int(pattern[0]), int(pattern[1])


def _homography(H, what="homography") -> np.ndarray:
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3) or not np.isfinite(H).all():
        raise ValueError(f"expected {what} as a finite (3, 3) matrix, got shape {H.shape}")
    if abs(np.linalg.det(H)) < 1e-300:
        raise ValueError(f"expected an invertible {what}, got a singular matrix")
    return H


def _apply_h(H: np.ndarray, x, y):
    """Apply a homography to arrays; returns (x', y', w) with w the homogeneous scale."""
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w, w


def _call_forward(forward: Forward, x: np.ndarray, y: np.ndarray):
    out = forward(x, y)
    try:
        xu, yu = out
    except (TypeError, ValueError):
        raise ValueError(f"expected forward(xd, yd) to return (xu, yu), got {type(out).__name__}") from None
    xu = np.asarray(xu, dtype=np.float64)
    yu = np.asarray(yu, dtype=np.float64)
    if xu.shape != x.shape or yu.shape != y.shape:
        raise ValueError(
            f"expected forward(xd, yd) to return arrays of the input shape {x.shape}, "
            f"got {xu.shape} and {yu.shape}"
        )
    return xu, yu


# ---------------------------------------------------------------------------------------------
# inverse of the forward (correction) map
# ---------------------------------------------------------------------------------------------


def distort_points(forward: Forward, xu, yu, *, tol: float = 1e-10, max_iter: int = 50,
                   step: float = 1e-3, raise_on_failure: bool = True):
    """Distorted positions of undistorted points: solve ``forward(xd, yd) = (xu, yu)``.

    Vectorised damped Newton iteration started at ``xd = xu``, with a central-difference
    Jacobian (``step`` px).  Each point's step is halved (up to 30 times) until its residual
    decreases.

    Parameters
    ----------
    forward : callable(xd, yd) -> (xu, yu)
        Distorted -> undistorted pixels (Eq 2-1 direction), vectorised float64.
    xu, yu : array_like, same shape
        Undistorted pixel coordinates (pixel centres at integer coordinates, as OpenCV).
    tol : float
        Convergence when ``hypot(forward(xd) - xu) <= tol`` (pixels).
    max_iter : int
        Newton iteration limit.
    raise_on_failure : bool
        Raise ConvergenceError if any point did not converge; otherwise report it in the mask.

    Returns
    -------
    xd, yd : ndarray (input shape), float64, pixels
    converged : ndarray of bool (input shape)

    Raises
    ------
    ConvergenceError
        Some points did not converge within ``max_iter`` (``raise_on_failure``).
    """
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ValueError(f"expected max_iter as a positive integer, got {max_iter!r}")
    if not (tol > 0 and step > 0):
        raise ValueError(f"expected positive tol and step, got tol={tol!r}, step={step!r}")
    xu = np.asarray(xu, dtype=np.float64)
    yu = np.asarray(yu, dtype=np.float64)
    if xu.shape != yu.shape:
        raise ValueError(f"expected xu and yu of the same shape, got {xu.shape} and {yu.shape}")
    shape = xu.shape
    tx = xu.reshape(-1)
    ty = yu.reshape(-1)
    xd = tx.copy()
    yd = ty.copy()
    fx, fy = _call_forward(forward, xd, yd)
    err = np.hypot(fx - tx, fy - ty)
    err[~np.isfinite(err)] = np.inf
    stalled = np.zeros(tx.shape, dtype=bool)
    for _ in range(int(max_iter)):
        act = np.flatnonzero((err > tol) & ~stalled)
        if act.size == 0:
            break
        a, b = xd[act], yd[act]
        ex, ey = fx[act] - tx[act], fy[act] - ty[act]
        p1 = _call_forward(forward, a + step, b)
        m1 = _call_forward(forward, a - step, b)
        p2 = _call_forward(forward, a, b + step)
        m2 = _call_forward(forward, a, b - step)
        j11 = (p1[0] - m1[0]) / (2 * step)
        j21 = (p1[1] - m1[1]) / (2 * step)
        j12 = (p2[0] - m2[0]) / (2 * step)
        j22 = (p2[1] - m2[1]) / (2 * step)
        det = j11 * j22 - j12 * j21
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = -(j22 * ex - j12 * ey) / det
            dy = -(-j21 * ex + j11 * ey) / det
        good = np.isfinite(dx) & np.isfinite(dy)
        stalled[act[~good]] = True
        act, a, b, dx, dy = act[good], a[good], b[good], dx[good], dy[good]
        lam = np.ones(act.size)
        pending = np.arange(act.size)
        for _k in range(30):
            if pending.size == 0:
                break
            na = a[pending] + lam[pending] * dx[pending]
            nb = b[pending] + lam[pending] * dy[pending]
            nfx, nfy = _call_forward(forward, na, nb)
            nerr = np.hypot(nfx - tx[act[pending]], nfy - ty[act[pending]])
            ok = np.isfinite(nerr) & ((nerr < err[act[pending]]) | (nerr <= tol))
            idx = act[pending[ok]]
            xd[idx], yd[idx], fx[idx], fy[idx], err[idx] = na[ok], nb[ok], nfx[ok], nfy[ok], nerr[ok]
            pending = pending[~ok]
            lam[pending] *= 0.5
        stalled[act[pending]] = True  # no decrease even with a tiny step
    converged = err <= tol
    if raise_on_failure and not converged.all():
        bad = np.flatnonzero(~converged)
        i = int(bad[0])
        raise ConvergenceError(
            f"distort_points: expected every point to converge to {tol:g} px within {max_iter} "
            f"iterations, got {bad.size} of {converged.size} not converged, e.g. undistorted "
            f"({tx[i]:.6g}, {ty[i]:.6g}) with residual {err[i]:.3g} px"
        )
    return xd.reshape(shape), yd.reshape(shape), converged.reshape(shape)


# ---------------------------------------------------------------------------------------------
# chessboard rendering
# ---------------------------------------------------------------------------------------------


def board_corners(pattern=(9, 6)) -> np.ndarray:
    """Board coordinates of the inner corners, ``(columns * rows, 2)``, in OpenCV order (row by row)."""
    cols, rows = _pattern(pattern)
    j, i = np.mgrid[0:rows, 0:cols]
    return np.stack([i.ravel(), j.ravel()], axis=-1).astype(np.float64)


def _board_extent(pattern, margin):
    cols, rows = pattern
    return (-1.0 - margin, cols + margin, -1.0 - margin, rows + margin)


def default_homography(image_size, pattern=(9, 6), square: Optional[float] = None,
                       margin: float = 1.0) -> np.ndarray:
    """Fronto-parallel view of the board centred in the frame.

    ``square`` is the square size in undistorted pixels; by default the board with its margin
    fills 70 % of the frame in its tighter direction.
    """
    W, H = _size(image_size)
    cols, rows = _pattern(pattern)
    x0, x1, y0, y1 = _board_extent((cols, rows), margin)
    if square is None:
        square = 0.7 * min(W / (x1 - x0), H / (y1 - y0))
    if not (np.isfinite(square) and square > 0):
        raise ValueError(f"expected a positive square size in pixels, got {square!r}")
    bcx, bcy = (cols - 1) / 2.0, (rows - 1) / 2.0
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    return np.array([[square, 0.0, cx - square * bcx], [0.0, square, cy - square * bcy], [0.0, 0.0, 1.0]])


def _board_values(bx, by, w, pattern, margin, dark, light, background):
    cols, rows = pattern
    x0, x1, y0, y1 = _board_extent(pattern, margin)
    ix = np.floor(bx) + 1.0
    iy = np.floor(by) + 1.0
    in_squares = (bx >= -1.0) & (bx < cols) & (by >= -1.0) & (by < rows)
    black = in_squares & (np.mod(ix + iy, 2.0) == 0.0)
    on_board = (bx >= x0) & (bx < x1) & (by >= y0) & (by < y1) & (w > 0)
    out = np.where(on_board, light, background)
    return np.where(black & on_board, dark, out)


def render_chessboard_view(forward: Forward, image_size=(640, 480), pattern=(9, 6), *,
                           square: Optional[float] = None, homography=None, rng=None,
                           supersample: int = 4, noise_sigma: float = 1.0, blur: float = 0.0,
                           margin: float = 1.0, levels=(30.0, 220.0, 128.0),
                           chunk_samples: int = 1 << 20):
    """Render a chessboard as seen through a distorting lens, with its exact corner positions.

    For every distorted output pixel, ``supersample**2`` sample points inside the pixel (one per
    sub-cell of a ``supersample x supersample`` grid, sheared so that every sample has its own x
    and y offset, which resolves axis-aligned edges to ``1 / supersample**2`` px) are mapped to undistorted pixels with ``forward``, then through the
    inverse of ``homography`` (board -> undistorted pixels) to board coordinates, where the
    ideal board is evaluated (squares, a white margin of ``margin`` squares around them, and a
    ``background`` level beyond).  The samples are averaged (box pixel), optionally blurred
    (Gaussian, ``blur`` px sigma), Gaussian noise of ``noise_sigma`` grey levels is added, and
    the result is rounded to uint8.

    Parameters
    ----------
    forward : callable(xd, yd) -> (xu, yu)
        Distorted -> undistorted pixels (Eq 2-1 direction), vectorised float64.
    image_size : (W, H)
    pattern : (columns, rows) of inner corners
    square : float, optional
        Square size in undistorted pixels for the default fronto-parallel centred view; only
        without ``homography``.
    homography : (3, 3) array_like, optional
        Board coordinates (squares; inner corner (i, j) at (i, j)) -> undistorted pixels, e.g.
        from :func:`random_views`.
    rng : numpy Generator, int seed or None
        Noise source.
    supersample : int
        ``supersample**2`` samples per pixel.
    noise_sigma : float
        Standard deviation of the additive Gaussian noise, grey levels (0..255).
    blur : float
        Gaussian blur sigma in pixels (0: none) applied before the noise.
    levels : (dark, light, background)
        Grey levels of the black squares, the white squares and margin, and the surround.

    Returns
    -------
    image : ndarray (H, W) uint8
    corners : ndarray (columns * rows, 2) float64
        True distorted positions of the inner corners in pixels (pixel centres at integer
        coordinates, OpenCV order), from :func:`distort_points` (1e-10 px).
    """
    W, H = _size(image_size)
    pattern = _pattern(pattern)
    if not callable(forward):
        raise ValueError(f"expected forward as a callable(xd, yd) -> (xu, yu), got {type(forward).__name__}")
    if homography is None:
        Hm = default_homography((W, H), pattern, square, margin)
    else:
        if square is not None:
            raise ValueError("expected square or homography, got both")
        Hm = _homography(homography)
    if not (isinstance(supersample, (int, np.integer)) and 1 <= supersample <= 16):
        raise ValueError(f"expected supersample as an integer in 1..16, got {supersample!r}")
    if not (noise_sigma >= 0 and blur >= 0 and margin >= 0):
        raise ValueError(
            f"expected non-negative noise_sigma, blur and margin, got {noise_sigma!r}, {blur!r}, {margin!r}"
        )
    dark, light, background = (float(v) for v in levels)
    gen = _rng(rng)
    Hinv = np.linalg.inv(Hm)
    s = int(supersample)
    # Sample offsets inside a pixel: a stratified "n-rooks" pattern, one sample in each of the
    # s x s sub-cells, sheared so that all s*s samples have distinct x and distinct y offsets.
    # A regular s x s grid would quantise the position of axis-aligned edges to 1/s px (a
    # 0.1 px RMS corner error at s = 4); this pattern quantises them to 1/s^2 px.
    k, l = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    offx = ((k * s + l + 0.5) / (s * s) - 0.5).ravel()
    offy = ((l * s + k + 0.5) / (s * s) - 0.5).ravel()
    s2 = s * s
    rows_per_chunk = max(1, int(chunk_samples // (W * s2)))
    img = np.empty((H, W), dtype=np.float64)
    xs = np.arange(W, dtype=np.float64)[None, None, :] + offx[None, :, None]  # (1, s2, W)
    for r0 in range(0, H, rows_per_chunk):
        r1 = min(H, r0 + rows_per_chunk)
        ys = np.arange(r0, r1, dtype=np.float64)[:, None, None] + offy[None, :, None]  # (nr, s2, 1)
        xd, yd = np.broadcast_arrays(xs, ys)
        xd = np.ascontiguousarray(xd)
        yd = np.ascontiguousarray(yd)
        xu, yu = _call_forward(forward, xd, yd)
        bx, by, w = _apply_h(Hinv, xu, yu)
        v = _board_values(bx, by, w, pattern, margin, dark, light, background)
        img[r0:r1] = v.mean(axis=1)
    if blur > 0:
        import cv2

        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(blur), sigmaY=float(blur),
                               borderType=cv2.BORDER_REFLECT)
    if noise_sigma > 0:
        img = img + gen.normal(0.0, float(noise_sigma), img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    bc = board_corners(pattern)
    cu, cv_, _ = _apply_h(Hm, bc[:, 0], bc[:, 1])
    xdc, ydc, _ = distort_points(forward, cu, cv_)
    return image, np.stack([xdc, ydc], axis=-1)


def _rotation(axis_angle: float, tilt: float, roll: float) -> np.ndarray:
    """Roll about the optical axis after a tilt of ``tilt`` about the in-plane axis at ``axis_angle``."""
    a = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    Rt = np.eye(3) + math.sin(tilt) * K + (1 - math.cos(tilt)) * (K @ K)
    c, s_ = math.cos(roll), math.sin(roll)
    Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
    return Rz @ Rt


def _outline(pattern, margin, per_side=40):
    x0, x1, y0, y1 = _board_extent(pattern, margin)
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full_like(t, x1), x1 - (x1 - x0) * t, np.full_like(t, x0)])
    ys = np.concatenate([np.full_like(t, y0), y0 + (y1 - y0) * t, np.full_like(t, y1), y1 - (y1 - y0) * t])
    return xs, ys


def random_views(n: int, image_size=(640, 480), pattern=(9, 6), rng=None, coverage: float = 0.8, *,
                 forward: Optional[Forward] = None, margin: float = 1.0, max_tilt_deg: float = 40.0,
                 min_tilt_deg: float = 5.0, max_roll_deg: float = 25.0, size_range=(0.4, 0.65),
                 focal: Optional[float] = None, border: float = 3.0, min_square_px: float = 12.0,
                 max_tries: int = 300) -> list[np.ndarray]:
    """Varied, tilted chessboard views that together cover the frame.

    A pinhole camera (focal length ``focal`` px, default the frame width; principal point at the
    frame centre) looks at the board rotated by a random tilt (``min_tilt_deg`` ..
    ``max_tilt_deg`` about a random in-plane axis) and roll (within ``max_roll_deg``), at a
    distance where the board with its margin spans ``size_range`` of the frame width.  The views'
    centres are spread over a jittered grid covering the central ``coverage`` fraction of the
    frame (in each direction), in random order.  Each view is checked: the board outline
    (including the white margin), mapped through the homography and - when ``forward`` is given -
    distorted with :func:`distort_points`, must lie at least ``border`` px inside the frame, and
    neighbouring inner corners must be at least ``min_square_px`` apart; otherwise the view is
    redrawn, moving its centre towards the frame centre and shrinking it after many failures.

    Returns
    -------
    list of (3, 3) float64 arrays
        Homographies board coordinates (squares) -> undistorted pixels, for
        :func:`render_chessboard_view`.

    Raises
    ------
    ValueError
        No acceptable view was found in ``max_tries`` for some view (frame too small for the
        pattern, or distortion too strong).
    """
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"expected n as a positive integer, got {n!r}")
    W, H = _size(image_size)
    pattern = _pattern(pattern)
    if not (0.0 <= coverage <= 1.0):
        raise ValueError(f"expected coverage in [0, 1], got {coverage!r}")
    lo, hi = (float(v) for v in size_range)
    if not (0 < lo <= hi <= 1.0):
        raise ValueError(f"expected size_range (lo, hi) with 0 < lo <= hi <= 1, got {size_range!r}")
    if forward is not None and not callable(forward):
        raise ValueError(f"expected forward as a callable or None, got {type(forward).__name__}")
    gen = _rng(rng)
    f = float(focal) if focal is not None else float(W)
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    cols, rows = pattern
    x0, x1, y0, y1 = _board_extent(pattern, margin)
    extent = x1 - x0
    bcx, bcy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    T = np.array([[1.0, 0, -bcx], [0, 1.0, -bcy], [0, 0, 1.0]])
    ox, oy = _outline(pattern, margin)
    bc = board_corners(pattern)

    # jittered grid of target centres
    nx = max(1, int(math.ceil(math.sqrt(n * W / H))))
    ny = max(1, int(math.ceil(n / nx)))
    cells = gen.permutation(nx * ny)[:n]

    views = []
    for k in range(n):
        ci, cj = cells[k] % nx, cells[k] // nx
        u = (ci + gen.uniform(0.2, 0.8)) / nx - 0.5
        v = (cj + gen.uniform(0.2, 0.8)) / ny - 0.5
        for attempt in range(max_tries):
            pull = max(0.0, 1.0 - attempt / (0.5 * max_tries))  # centre moves inward after failures
            shrink = 1.0 if attempt < max_tries // 2 else 0.6 + 0.4 * (1 - (attempt - max_tries // 2) / max(1, max_tries // 2))
            uc = cx + u * coverage * W * pull
            vc = cy + v * coverage * H * pull
            tilt = math.radians(gen.uniform(min_tilt_deg, max_tilt_deg))
            R = _rotation(gen.uniform(0, 2 * math.pi), tilt, math.radians(gen.uniform(-max_roll_deg, max_roll_deg)))
            frac = gen.uniform(lo, hi) * shrink
            tz = f * extent / (frac * W)
            t = np.array([(uc - cx) * tz / f, (vc - cy) * tz / f, tz])
            Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ T
            Hm = Hm / Hm[2, 2]
            px, py, w = _apply_h(Hm, ox, oy)
            if not (w > 0).all():
                continue
            qx, qy, _ = _apply_h(Hm, bc[:, 0], bc[:, 1])
            g = np.stack([qx, qy], -1).reshape(rows, cols, 2)
            spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=-1).min(),
                          np.linalg.norm(np.diff(g, axis=1), axis=-1).min())
            if spacing < min_square_px:
                continue
            if forward is not None:
                px, py, conv = distort_points(forward, px, py, raise_on_failure=False)
                if not conv.all():
                    continue
            inside = (px >= border) & (px <= W - 1 - border) & (py >= border) & (py <= H - 1 - border)
            if inside.all():
                views.append(Hm)
                break
        else:
            raise ValueError(
                f"expected a {W}x{H} frame to fit a {cols}x{rows} board view, got no acceptable "
                f"view {k} in {max_tries} tries (shrink size_range or the distortion)"
            )
    return views


# ---------------------------------------------------------------------------------------------
# the thesis' jig
# ---------------------------------------------------------------------------------------------


def jig_points(n_squares: int = 6, points_per_unit: int = 6) -> list[np.ndarray]:
    """Straight lines of the reference jig in jig coordinates ``[-1, 1]^2`` (section 3.2).

    ``n_squares`` concentric squares with half-sizes ``k / n_squares`` (k = 1 .. n_squares); each
    side of square ``k`` carries ``points_per_unit * k + 1`` evenly spaced points, corner to
    corner, so the density per unit length is the same on every square and the outer squares,
    at the edge of the field of view, carry the most points.  With the defaults (6 and 6) the
    jig has 504 distinct points, as the thesis' jig.  Sides are listed square by square
    (innermost first), each square clockwise on screen (y down) from its top-left corner: top,
    right, bottom, left.

    Returns
    -------
    list of (n, 2) float64 arrays, 4 * n_squares lines
    """
    if not (isinstance(n_squares, (int, np.integer)) and n_squares >= 1):
        raise ValueError(f"expected n_squares as a positive integer, got {n_squares!r}")
    if not (isinstance(points_per_unit, (int, np.integer)) and points_per_unit >= 2):
        raise ValueError(f"expected points_per_unit as an integer >= 2, got {points_per_unit!r}")
    lines = []
    for k in range(1, n_squares + 1):
        h = k / n_squares
        t = np.linspace(-h, h, points_per_unit * k + 1)
        lines.append(np.stack([t, np.full_like(t, -h)], -1))  # top, left -> right
        lines.append(np.stack([np.full_like(t, h), t], -1))  # right, top -> bottom
        lines.append(np.stack([t[::-1], np.full_like(t, h)], -1))  # bottom, right -> left
        lines.append(np.stack([np.full_like(t, -h), t[::-1]], -1))  # left, bottom -> top
    return lines


def _default_jig_positions(W, H, positions, jig_scale):
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    half = jig_scale * min(W, H) / 2.0
    if positions == 1:
        centres = [(cx, cy)]
    elif positions == 4:
        centres = [(cx + sx * W / 4.0, cy + sy * H / 4.0) for sy in (-1, 1) for sx in (-1, 1)]
    else:
        raise ValueError(f"expected positions as 1, 4 or a list of (3, 3) homographies, got {positions!r}")
    return [np.array([[half, 0, ux], [0, half, uy], [0, 0, 1.0]]) for ux, uy in centres]


def synthetic_jig_lines(forward: Forward, image_size=(640, 480), *, positions=4,
                        n_squares: int = 6, points_per_unit: int = 6, jig_scale: float = 0.9,
                        noise_sigma: float = 0.0, rng=None, inside_only: bool = True,
                        min_points: int = 3, return_undistorted: bool = False):
    """Distorted plumb lines of the thesis' reference jig seen from several positions (section 3.2).

    The jig (:func:`jig_points`) is placed in the undistorted image plane, where its sides are
    straight, and every point is moved to its distorted position with :func:`distort_points`.

    Parameters
    ----------
    forward : callable(xd, yd) -> (xu, yu)
        Distorted -> undistorted pixels (Eq 2-1 direction), vectorised float64.
    image_size : (W, H)
    positions : 1, 4, or list of (3, 3) array_like
        ``4`` (default): the jig centred on each quadrant centre of the frame, as the thesis'
        four camera positions that together sample the whole field of view; ``1``: centred;
        or explicit homographies from jig coordinates ``[-1, 1]^2`` to undistorted pixels.
    jig_scale : float
        For the default positions: the jig's side as a fraction of the frame's smaller side.
    noise_sigma : float
        Gaussian noise added to the distorted points, pixels (per coordinate).
    rng : numpy Generator, int seed or None
    inside_only : bool
        Drop distorted points outside the frame ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, and then
        lines with fewer than ``min_points`` points.
    return_undistorted : bool
        Also return the exact undistorted (straight) lines, point for point, before noise.

    Returns
    -------
    lines : list of (n, 2) float64 arrays
        Distorted points in pixels (pixel centres at integer coordinates, as OpenCV), line by
        line in position order then :func:`jig_points` order.
    undistorted : list of (n, 2) float64 arrays, with ``return_undistorted``
    """
    W, H = _size(image_size)
    if not callable(forward):
        raise ValueError(f"expected forward as a callable(xd, yd) -> (xu, yu), got {type(forward).__name__}")
    if not noise_sigma >= 0:
        raise ValueError(f"expected a non-negative noise_sigma, got {noise_sigma!r}")
    if not (isinstance(min_points, (int, np.integer)) and min_points >= 3):
        raise ValueError(f"expected min_points as an integer >= 3, got {min_points!r}")
    if isinstance(positions, (int, np.integer)) and not isinstance(positions, bool):
        if not jig_scale > 0:
            raise ValueError(f"expected a positive jig_scale, got {jig_scale!r}")
        homs = _default_jig_positions(W, H, int(positions), float(jig_scale))
    else:
        try:
            homs = [_homography(h, f"positions[{i}]") for i, h in enumerate(positions)]
        except TypeError:
            raise ValueError(f"expected positions as 1, 4 or a list of (3, 3) homographies, got {positions!r}") from None
        if not homs:
            raise ValueError("expected at least one position, got none")
    gen = _rng(rng)
    jig = jig_points(n_squares, points_per_unit)
    counts = [ln.shape[0] for ln in jig]
    allj = np.concatenate(jig)
    out_d, out_u = [], []
    for Hm in homs:
        ux, uy, w = _apply_h(Hm, allj[:, 0], allj[:, 1])
        if not (w > 0).all():
            raise ValueError("expected jig positions in front of the camera, got a homography with w <= 0")
        dx, dy, _ = distort_points(forward, ux, uy)
        d = np.stack([dx, dy], -1)
        if noise_sigma > 0:
            d = d + gen.normal(0.0, float(noise_sigma), d.shape)
        u = np.stack([ux, uy], -1)
        start = 0
        for c in counts:
            dl, ul = d[start:start + c], u[start:start + c]
            start += c
            if inside_only:
                keep = (dl[:, 0] >= -0.5) & (dl[:, 0] <= W - 0.5) & (dl[:, 1] >= -0.5) & (dl[:, 1] <= H - 0.5)
                dl, ul = dl[keep], ul[keep]
            if dl.shape[0] >= min_points:
                out_d.append(dl)
                out_u.append(ul)
    return (out_d, out_u) if return_undistorted else out_d

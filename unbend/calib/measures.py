"""Plumb-line distortion measures ("straight lines are straight").

A *line* is an ``(n, 2)`` float array of ``(x, y)`` points in pixels, ``n >= 3``, that should be
collinear in a distortion-free image (e.g. one row of chessboard corners).  A *set of lines* is
either a sequence of such arrays (they may differ in length) or, as a fast path, one
``(L, n, 2)`` array of ``L`` lines of equal length.

Pixel convention: pixel centres at integer coordinates, ``(0, 0)`` is the centre of the top-left
pixel (as OpenCV).  The measures only use differences of coordinates, so they do not depend on
the convention, but every figure they return is in pixels of that grid.

Measures
--------
- :func:`perpendicular_residuals` / :func:`straightness` / :func:`straightness_residuals` /
  :func:`rms_measure`: RMS perpendicular miss distance from the best straight line.  Based on the
  thesis' Eq 3-1 (de Villiers 2007, section 3.3.1), but the line is the total-least-squares
  (principal axis) line rather than ``y = c1 x + c0``, so steep and vertical lines are fitted
  properly.
- :func:`gradient_difference`: sum of gradient differences, Eq 3-3 (section 3.3.2).
- :func:`skewness`: largest angle between corresponding lines, Eq 6-8 (section 6.2).

Length normalisation (shrink-proofing)
--------------------------------------
A correction model can lower the raw RMS simply by shrinking the picture.  When the raw
(distorted, as detected) lines are given, each corrected line's residuals are divided by
``corrected_length / raw_length``, where a line's *length* is the distance between the extreme
projections of its points on its TLS line.  The figure is then in source-image pixels and is
invariant to a uniform scaling of the corrected points.  This is the definition used for the
figures in ``shared/data/README.md``.

Non-finite values
-----------------
:func:`straightness` (a report) raises ``ValueError`` for non-finite points.  The optimiser entry
points :func:`straightness_residuals`, :func:`rms_measure` and :func:`gradient_difference` do not
check the *corrected* points for finiteness: a NaN/inf point, or a corrected line collapsed to
zero length, gives non-finite residuals (``rms_measure`` and ``gradient_difference`` then return
``inf``), so that an optimiser such as ``scipy.optimize.least_squares`` rejects the step instead
of crashing.  Raw lines are always validated.
"""

from __future__ import annotations

from typing import Sequence, Union

import numpy as np

__all__ = [
    "line_fit_tls",
    "perpendicular_residuals",
    "line_lengths",
    "straightness",
    "straightness_residuals",
    "rms_measure",
    "gradient_difference",
    "skewness",
]

LinesLike = Union[np.ndarray, Sequence[np.ndarray]]


# --------------------------------------------------------------------------------------------
# packing helpers
# --------------------------------------------------------------------------------------------


class _Packed:
    """Lines as either one ``(L, n, 2)`` array (``uniform``) or concatenated points.

    Attributes: ``uniform`` ((L, n, 2) or None), ``pts`` ((N, 2)), ``counts`` ((L,)),
    ``starts`` ((L,)), ``idx`` ((N,) line index of each point; ragged case only).
    """

    __slots__ = ("uniform", "pts", "counts", "starts", "idx")

    @property
    def n_lines(self) -> int:
        return int(self.counts.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.pts.shape[0])


def _type_name(obj) -> str:
    if isinstance(obj, np.ndarray):
        return f"array of shape {obj.shape} and dtype {obj.dtype}"
    return type(obj).__name__


def _pack(lines: LinesLike, what: str = "lines", check_finite: bool = False) -> _Packed:
    """Validate a set of lines and pack it.  Raises ValueError on bad structure."""
    p = _Packed()
    if isinstance(lines, np.ndarray) and lines.ndim == 3:
        arr = lines
        if arr.shape[2] != 2 or arr.shape[1] < 3 or arr.shape[0] < 1:
            raise ValueError(
                f"expected {what} as an (L, n, 2) array with L >= 1 and n >= 3, "
                f"got shape {arr.shape}"
            )
        if arr.dtype != np.float64:
            if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
                raise ValueError(f"expected {what} of real numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
        p.uniform = arr
        L, n = arr.shape[:2]
        p.pts = arr.reshape(L * n, 2)
        p.counts = np.full(L, n, dtype=np.intp)
        p.starts = np.arange(0, L * n, n, dtype=np.intp)
        p.idx = None
    else:
        if isinstance(lines, np.ndarray) or not isinstance(lines, (list, tuple)):
            if isinstance(lines, np.ndarray) and lines.ndim == 2:
                raise ValueError(
                    f"expected {what} as a list of (n, 2) arrays or an (L, n, 2) array, "
                    f"got a single (n, 2) array of shape {lines.shape}; wrap it in a list"
                )
            try:
                lines = list(lines)
            except TypeError:
                raise ValueError(
                    f"expected {what} as a list of (n, 2) arrays or an (L, n, 2) array, "
                    f"got {_type_name(lines)}"
                ) from None
        if len(lines) == 0:
            raise ValueError(f"expected at least one line in {what}, got none")
        try:  # one C call for the common case of equal-length lines
            arr = np.array(lines, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim == 3 and arr.shape[1] >= 3 and arr.shape[2] == 2:
            return _pack(arr, what, check_finite)
        arrs = []
        for i, ln in enumerate(lines):
            try:
                a = np.asarray(ln, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(
                    f"expected {what}[{i}] to be an (n, 2) array of numbers, "
                    f"got {_type_name(ln)}"
                ) from None
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
                raise ValueError(
                    f"expected {what}[{i}] to be an (n, 2) array with n >= 3, got shape {a.shape}"
                )
            arrs.append(a)
        counts = np.fromiter((a.shape[0] for a in arrs), dtype=np.intp, count=len(arrs))
        if np.all(counts == counts[0]):
            arr = np.stack(arrs)
            p.uniform = arr
            L, n = arr.shape[:2]
            p.pts = arr.reshape(L * n, 2)
            p.idx = None
        else:
            p.uniform = None
            p.pts = np.concatenate(arrs, axis=0)
            p.idx = np.repeat(np.arange(len(arrs), dtype=np.intp), counts)
        p.counts = counts
        p.starts = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.intp)
    if check_finite and not np.isfinite(p.pts).all():
        bad = np.flatnonzero(~np.isfinite(p.pts).all(axis=1))[0]
        line = int(np.searchsorted(p.starts, bad, side="right") - 1)
        raise ValueError(
            f"expected finite points in {what}, got {p.pts[bad].tolist()} "
            f"at line {line} point {int(bad - p.starts[line])}"
        )
    return p


def _fit(p: _Packed):
    """TLS fit of every line.

    Returns ``(centroid (L, 2), direction (L, 2), t, r)``.  ``t`` (projection of each centred
    point on the direction) and ``r`` (signed perpendicular residual) have shape ``(n, L)``
    (point-major, the fast layout) in the uniform case and ``(N,)`` otherwise.

    The direction is the principal axis of the point scatter, oriented so that it points from
    the first point towards the last; the normal is the direction rotated by +90 degrees,
    ``(-dy, dx)``.
    """
    if p.uniform is not None:
        # (2, n, L) contiguous: reductions over the short point axis become fast
        # element-wise operations across lines (a 10x speed-up for 1000 lines of 9 points).
        Q = np.ascontiguousarray(p.uniform.transpose(2, 1, 0))
        X, Y = Q[0], Q[1]
        c = np.empty((X.shape[1], 2))
        cx = X.mean(axis=0)
        cy = Y.mean(axis=0)
        c[:, 0] = cx
        c[:, 1] = cy
        dx = X - cx
        dy = Y - cy
        sxx = np.einsum("ij,ij->j", dx, dx)
        syy = np.einsum("ij,ij->j", dy, dy)
        sxy = np.einsum("ij,ij->j", dx, dy)
        ex = X[-1] - X[0]
        ey = Y[-1] - Y[0]
    else:
        idx = p.idx
        L = p.n_lines
        cnt = p.counts.astype(np.float64)
        c = np.empty((L, 2))
        c[:, 0] = np.bincount(idx, p.pts[:, 0], minlength=L) / cnt
        c[:, 1] = np.bincount(idx, p.pts[:, 1], minlength=L) / cnt
        D = p.pts - c[idx]
        dx = D[:, 0]
        dy = D[:, 1]
        sxx = np.bincount(idx, dx * dx, minlength=L)
        syy = np.bincount(idx, dy * dy, minlength=L)
        sxy = np.bincount(idx, dx * dy, minlength=L)
        ends = p.pts[p.starts + p.counts - 1] - p.pts[p.starts]
        ex, ey = ends[:, 0], ends[:, 1]
    # Major-axis eigenvector of [[sxx, sxy], [sxy, syy]] in closed form (no trigonometry):
    # with h = (sxx - syy) / 2 and q = hypot(h, sxy) it is (h + q, sxy) for h >= 0 and
    # (sxy, q - h) otherwise, the better conditioned of the two equivalent forms.
    h = 0.5 * (sxx - syy)
    q = np.sqrt(h * h + sxy * sxy)
    pos = h >= 0
    ux = np.where(pos, h + q, sxy)
    uy = np.where(pos, sxy, q - h)
    nrm = np.sqrt(ux * ux + uy * uy)
    deg = ~(nrm > 0)  # all points coincide (or NaN): any direction; take +x
    if deg.any():
        ux[deg], uy[deg], nrm[deg] = 1.0, 0.0, 1.0
    # orient from the first point towards the last
    nrm = np.where(ux * ex + uy * ey < 0, -nrm, nrm)
    ux /= nrm
    uy /= nrm
    direction = np.stack([ux, uy], axis=-1)
    if p.uniform is None:
        ux = ux[idx]
        uy = uy[idx]
    t = dx * ux + dy * uy
    r = dy * ux - dx * uy
    return c, direction, t, r


def _lengths_from_t(p: _Packed, t: np.ndarray) -> np.ndarray:
    if p.uniform is not None:
        return t.max(axis=0) - t.min(axis=0)
    return np.maximum.reduceat(t, p.starts) - np.minimum.reduceat(t, p.starts)


def _flat(p: _Packed, a: np.ndarray) -> np.ndarray:
    """Point-major (n, L) or flat (N,) per-point values -> flat (N,) in line order."""
    return a.T.reshape(-1) if p.uniform is not None else a


# --------------------------------------------------------------------------------------------
# single-line / batch primitives
# --------------------------------------------------------------------------------------------


def _single_or_batch(points, name: str):
    a = np.asarray(points, dtype=np.float64)
    if a.ndim == 2 and a.shape[1] == 2 and a.shape[0] >= 3:
        return _pack(a[None], name), True
    if a.ndim == 3 and a.shape[2] == 2 and a.shape[1] >= 3 and a.shape[0] >= 1:
        return _pack(a, name), False
    raise ValueError(f"expected {name} of shape (n, 2) or (L, n, 2) with n >= 3, got shape {a.shape}")


def line_fit_tls(points):
    """Total-least-squares straight line through points.

    Parameters
    ----------
    points : array_like, shape (n, 2) or (L, n, 2)
        Pixel coordinates ``(x, y)``, pixel centres at integer coordinates (OpenCV convention),
        ``n >= 3``.  A 3-D array fits ``L`` lines at once.

    Returns
    -------
    centroid : ndarray, shape (2,) or (L, 2)
        Mean of the points (a point on the line), pixels.
    direction : ndarray, shape (2,) or (L, 2)
        Unit vector along the principal axis of the points (the direction minimising the sum of
        squared perpendicular distances), oriented from the first point towards the last.

    Notes
    -----
    The thesis (Eq 3-1) fits ``y = c1 x + c0``; the TLS line used here is the same line for
    shallow lines but is also correct for steep and vertical ones.
    """
    p, single = _single_or_batch(points, "points")
    c, d, _, _ = _fit(p)
    return (c[0], d[0]) if single else (c, d)


def perpendicular_residuals(points) -> np.ndarray:
    """Signed perpendicular distances of points from their total-least-squares line.

    Based on Eq 3-1 (perpendicular miss distance), but with the TLS (principal-axis) line
    instead of the thesis' ``y = c1 x + c0`` fit, so steep and vertical lines are fine.

    Parameters
    ----------
    points : array_like, shape (n, 2) or (L, n, 2)
        Pixel coordinates, pixel centres at integer coordinates (OpenCV convention), ``n >= 3``.

    Returns
    -------
    ndarray, shape (n,) or (L, n)
        Signed distances in pixels.  Positive means on the side of the normal ``(-dy, dx)``,
        where ``(dx, dy)`` is the unit line direction pointing from the first point towards the
        last.  The residuals of one line sum to zero.
    """
    p, single = _single_or_batch(points, "points")
    r = _fit(p)[3].T
    return r[0].copy() if single else np.ascontiguousarray(r)


def line_lengths(lines: LinesLike) -> np.ndarray:
    """Length of each line: distance between the extreme projections of its points on its TLS line.

    Parameters
    ----------
    lines : list of (n, 2) arrays or (L, n, 2) array
        Pixel coordinates (pixel centres at integer coordinates, as OpenCV).

    Returns
    -------
    ndarray, shape (L,)
        Lengths in pixels.  Pass the lengths of the raw lines as ``raw_lengths=`` to the
        straightness functions to avoid recomputing them inside an optimiser loop.
    """
    p = _pack(lines, "lines", check_finite=True)
    t = _fit(p)[2]
    return _lengths_from_t(p, t)


# --------------------------------------------------------------------------------------------
# RMS straightness
# --------------------------------------------------------------------------------------------


def _raw_lengths(pc: _Packed, raw_lines, raw_lengths) -> np.ndarray | None:
    if raw_lines is not None and raw_lengths is not None:
        raise ValueError("expected raw_lines or raw_lengths, got both")
    if raw_lines is None and raw_lengths is None:
        return None
    if raw_lengths is not None:
        lens = np.asarray(raw_lengths, dtype=np.float64)
        if lens.shape != (pc.n_lines,):
            raise ValueError(
                f"expected raw_lengths of shape ({pc.n_lines},), got shape {lens.shape}"
            )
    else:
        pr = _pack(raw_lines, "raw_lines", check_finite=True)
        if pr.n_lines != pc.n_lines or not np.array_equal(pr.counts, pc.counts):
            if pr.n_lines != pc.n_lines:
                got = f"{pr.n_lines} raw lines for {pc.n_lines} corrected lines"
            else:
                i = int(np.flatnonzero(pr.counts != pc.counts)[0])
                got = f"line {i} with {pr.counts[i]} raw points and {pc.counts[i]} corrected points"
            raise ValueError(f"expected raw_lines matching corrected_lines point for point, got {got}")
        lens = _lengths_from_t(pr, _fit(pr)[2])
    if not (np.isfinite(lens).all() and (lens > 0).all()):
        i = int(np.flatnonzero(~(np.isfinite(lens) & (lens > 0)))[0])
        raise ValueError(f"expected raw lines of positive finite length, got length {lens[i]} for line {i}")
    return lens


def _normalised(pc: _Packed, raw_len):
    """(flat residuals (N,), per-point scale or None) for corrected lines ``pc``."""
    _, _, t, r = _fit(pc)
    if raw_len is None:
        return _flat(pc, r)
    corr_len = _lengths_from_t(pc, t)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = raw_len / corr_len
        rn = r * (s if pc.uniform is not None else s[pc.idx])
    return _flat(pc, rn)


def straightness_residuals(corrected_lines: LinesLike, raw_lines: LinesLike | None = None, *,
                           raw_lengths=None) -> np.ndarray:
    """Length-normalised perpendicular residuals of all points of all lines, for least squares.

    Based on Eq 3-1 with a total-least-squares line fit (see :func:`perpendicular_residuals`).
    Line ``i``'s signed residuals are multiplied by ``raw_length_i / corrected_length_i`` so that
    they are in source-image pixels and a model cannot reduce them by shrinking the picture.
    ``sqrt(mean(residuals**2))`` is :func:`rms_measure` and ``straightness(...)["rms"]``.

    Parameters
    ----------
    corrected_lines : list of (n_i, 2) arrays or (L, n, 2) array
        Corrected (undistorted) points, pixels; pixel centres at integer coordinates (OpenCV).
        The ``(L, n, 2)`` float64 array is the fast path (no copies).
    raw_lines : same structure, optional
        The raw (distorted) points the corrected ones came from: same number of lines and points
        per line.  ``None`` (and no ``raw_lengths``): no normalisation.
    raw_lengths : array_like, shape (L,), optional
        Precomputed :func:`line_lengths` of the raw lines (use inside optimiser loops).

    Returns
    -------
    ndarray, shape (N,)
        The residuals, pixels, concatenated line by line in input order.  Non-finite corrected
        points or a corrected line of zero length give non-finite entries (not an exception).

    Performance: about 0.2 ms for 1000 lines of 9 points as an (L, n, 2) array (see tests).
    """
    pc = _pack(corrected_lines, "corrected_lines")
    raw_len = _raw_lengths(pc, raw_lines, raw_lengths)
    return _normalised(pc, raw_len)


def rms_measure(corrected_lines: LinesLike, raw_lines: LinesLike | None = None, *,
                raw_lengths=None) -> float:
    """RMS of :func:`straightness_residuals` (pixels): the scalar plumb-line objective.

    Based on Eq 3-1 with a TLS line fit and length normalisation (see module docstring).  Pixel
    centres at integer coordinates (OpenCV).  Returns ``inf`` (not NaN, not an exception) when
    the corrected points are non-finite or a corrected line collapses to zero length, so that
    minimisers treat such parameters as bad.
    """
    r = straightness_residuals(corrected_lines, raw_lines, raw_lengths=raw_lengths)
    v = float(np.sqrt(np.dot(r, r) / r.size))
    return v if np.isfinite(v) else float("inf")


def straightness(corrected_lines: LinesLike, raw_lines: LinesLike | None = None, *,
                 raw_lengths=None) -> dict:
    """Straightness report: RMS and worst perpendicular distance from the TLS lines.

    Based on Eq 3-1 (RMS perpendicular miss distance), with a total-least-squares line fit
    and, when ``raw_lines`` is given, each line's residuals divided by
    ``corrected_length / raw_length`` (length = distance between the extreme projections on
    the line) so that the figure is in source-image pixels and a model cannot win by shrinking
    the picture.  This is the definition used in ``shared/data/README.md``.

    Parameters
    ----------
    corrected_lines : list of (n_i, 2) arrays or (L, n, 2) array
        Points in pixels, pixel centres at integer coordinates ((0, 0) = centre of the top-left
        pixel, as OpenCV).  Pass the raw lines here too (and ``raw_lines=None``) to measure the
        raw distortion.
    raw_lines : same structure, optional
        Raw points corresponding point for point.  ``None``: no normalisation.
    raw_lengths : array_like, shape (L,), optional
        Precomputed :func:`line_lengths` of the raw lines instead of ``raw_lines``.

    Returns
    -------
    dict
        ``rms`` (float, RMS over all points of all lines, px), ``max`` (float, largest absolute
        residual, px), ``per_line_rms`` (list of float, RMS of each line, px), ``n_points``
        (int), ``n_lines`` (int).

    Raises
    ------
    ValueError
        Bad structure, non-finite points, or a line of zero length.
    """
    pc = _pack(corrected_lines, "corrected_lines", check_finite=True)
    raw_len = _raw_lengths(pc, raw_lines, raw_lengths)
    r = _normalised(pc, raw_len)
    if not np.isfinite(r).all():
        i = int(np.searchsorted(pc.starts, np.flatnonzero(~np.isfinite(r))[0], side="right") - 1)
        raise ValueError(f"expected corrected lines of non-zero length, got line {i} of length 0")
    sq = r * r
    if pc.uniform is not None:
        per_line = np.sqrt(sq.reshape(pc.uniform.shape[:2]).mean(axis=1))
    else:
        per_line = np.sqrt(np.bincount(pc.idx, sq, minlength=pc.n_lines) / pc.counts)
    return {
        "rms": float(np.sqrt(sq.mean())),
        "max": float(np.abs(r).max()),
        "per_line_rms": [float(v) for v in per_line],
        "n_points": pc.n_points,
        "n_lines": pc.n_lines,
    }


# --------------------------------------------------------------------------------------------
# Eq 3-3 and Eq 6-8
# --------------------------------------------------------------------------------------------


def gradient_difference(lines: LinesLike, *, per_line: bool = False):
    """Sum of gradient differences, Eq 3-3 (de Villiers 2007, section 3.3.2).

    For each line with points ``p_0 .. p_{n-1}``, the gradient of every segment
    ``(p_{i-1}, p_i)``, ``i >= 2``, is compared with the gradient of the first segment
    ``(p_0, p_1)``; the gradient is ``dy/dx``, or ``dx/dy`` when ``|dy/dx|`` of the first
    segment exceeds 1 (so near-vertical lines do not blow up).  The measure is
    ``sum_lines sum_{i>=2} |g(i-1, i) - g(0, 1)|``.

    The thesis writes the signed sum; signed terms of a bowed line cancel (a symmetric arc gives
    about zero), so absolute values are used.  Gradients are scale-invariant, so unlike
    :func:`straightness` no length normalisation is needed: shrinking the corrected picture does
    not change this measure.

    Parameters
    ----------
    lines : list of (n_i, 2) arrays or (L, n, 2) array
        Points in pixels (pixel centres at integer coordinates, as OpenCV), ``n_i >= 3``, in
        order along each line.
    per_line : bool
        Also return the per-line sums.

    Returns
    -------
    float, or (float, ndarray of shape (L,)) with ``per_line``
        Dimensionless.  ``inf`` where a gradient is undefined or infinite (coincident first two
        points, a segment perpendicular to the chosen axis, non-finite points).
    """
    p = _pack(lines, "lines")
    pts = p.pts
    L = p.n_lines
    seg = pts[1:] - pts[:-1]  # segment j joins point j and j+1
    first = seg[p.starts]  # first segment of each line
    with np.errstate(divide="ignore", invalid="ignore"):
        g01_yx = first[:, 1] / first[:, 0]
        swap = np.abs(g01_yx) > 1  # use x as a function of y
        g01 = np.where(swap, first[:, 0] / first[:, 1], g01_yx)
        # valid segments: not crossing a line boundary, and not the first one of its line
        if p.uniform is not None:
            s3 = np.diff(p.uniform, axis=1)[:, 1:, :]  # (L, n-2, 2)
            num = np.where(swap[:, None], s3[..., 0], s3[..., 1])
            den = np.where(swap[:, None], s3[..., 1], s3[..., 0])
            terms = np.abs(num / den - g01[:, None])
            sums = terms.sum(axis=1)
        else:
            mask = np.ones(seg.shape[0], dtype=bool)
            ends = p.starts + p.counts - 1
            mask[ends[:-1]] = False  # segment from the last point of a line to the next line
            mask[p.starts] = False  # first segments
            j = np.flatnonzero(mask)
            li = p.idx[j]
            sw = swap[li]
            num = np.where(sw, seg[j, 0], seg[j, 1])
            den = np.where(sw, seg[j, 1], seg[j, 0])
            terms = np.abs(num / den - g01[li])
            sums = np.bincount(li, terms, minlength=L)
    sums = np.where(np.isnan(sums), np.inf, sums)
    total = float(sums.sum())
    return (total, sums) if per_line else total


def _end_directions(p: _Packed, what: str) -> np.ndarray:
    v = p.pts[p.starts + p.counts - 1] - p.pts[p.starts]
    nrm = np.hypot(v[:, 0], v[:, 1])
    if not (np.isfinite(nrm).all() and (nrm > 0).all()):
        i = int(np.flatnonzero(~(np.isfinite(nrm) & (nrm > 0)))[0])
        raise ValueError(
            f"expected distinct finite first and last points in {what}, got line {i} with "
            f"end-to-end length {nrm[i]}"
        )
    return v / nrm[:, None]


def skewness(lines_a: LinesLike, lines_b: LinesLike) -> float:
    """Largest angle between corresponding lines, Eq 6-8 (de Villiers 2007, section 6.2).

    Each line's direction is its end-to-end vector (last point minus first point), normalised.
    The skewness is ``max_i angle(p_i, q_i)`` in radians.  Unlike the thesis'
    ``|acos(p . q)|`` it is sign-insensitive (a line traversed the other way has angle 0, so the
    result is in ``[0, pi/2]``), and it is computed as ``atan2(|p x q|, |p . q|)``, which is
    accurate for small angles where ``acos`` is not.

    Parameters
    ----------
    lines_a, lines_b : list of (n_i, 2) arrays or (L, n, 2) array
        Corresponding lines (same number of lines; point counts may differ), pixels, pixel
        centres at integer coordinates (OpenCV).

    Returns
    -------
    float
        Worst-case angle, radians.
    """
    pa = _pack(lines_a, "lines_a", check_finite=True)
    pb = _pack(lines_b, "lines_b", check_finite=True)
    if pa.n_lines != pb.n_lines:
        raise ValueError(
            f"expected the same number of lines in lines_a and lines_b, got {pa.n_lines} and {pb.n_lines}"
        )
    a = _end_directions(pa, "lines_a")
    b = _end_directions(pb, "lines_b")
    cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    dot = np.abs(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    return float(np.arctan2(cross, dot).max())

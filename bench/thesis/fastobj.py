"""A vectorised copy of :func:`unbend.calib.calibrate.make_objective`.

Same measures, same residuals (up to their order and rounding), one NumPy
pass over all lines padded to a common length instead of one pass per
line-length group -- about 5x faster on the thesis' ~2000-point jig, which
is what makes the robustness study fit on two cores.  ``tests/test_thesis_quick.py``
checks it against ``make_objective`` to 1e-10 relative.

* ``rms``: length-normalised TLS perpendicular residuals (Eq 3-1 with a TLS
  line, residuals times raw/corrected line length), ``f = sqrt(mean r^2)``
  with the centre penalty as one extra residual;
* ``gradient``: Eq 3-3 terms, ``f = sum |r| + penalty^2``.
"""
from __future__ import annotations

import math

import numpy as np

from unbend.calib.measures import line_lengths


class FastObjective:
    def __init__(self, lines, par, measure="rms"):
        if measure not in ("rms", "gradient"):
            raise ValueError(f"expected measure 'rms' or 'gradient', got {measure!r}")
        self.par, self.measure = par, measure
        L = len(lines)
        cnt = np.array([len(l) for l in lines])
        n = int(cnt.max())
        X = np.empty((L, n))
        Y = np.empty((L, n))
        for i, l in enumerate(lines):
            X[i, :cnt[i]] = l[:, 0]
            Y[i, :cnt[i]] = l[:, 1]
            X[i, cnt[i]:] = l[-1, 0]  # pad with the last point (finite, masked out)
            Y[i, cnt[i]:] = l[-1, 1]
        self.X, self.Y, self.cnt = X, Y, cnt
        self.M = np.arange(n)[None, :] < cnt[:, None]
        self.Mf = self.M.astype(np.float64)
        self.last = cnt - 1
        self.rows = np.arange(L)
        self.raw_len = np.array([line_lengths([np.asarray(l, float)])[0] for l in lines])
        # gradient terms: segment j (j = 1 .. cnt-2) against segment 0
        self.Mg = (np.arange(n - 2)[None, :] + 1) < (cnt[:, None] - 1)
        self.n_res = int(cnt.sum()) if measure == "rms" else int(self.Mg.sum())

    def residuals(self, x):
        par = self.par
        try:
            model = par.model(x)
        except ValueError:
            return np.full(self.n_res + 1, 1e6)
        with np.errstate(all="ignore"):
            ux, uy = model.apply(self.X, self.Y)
            if self.measure == "rms":
                r = self._rms_res(ux, uy)
            else:
                r = self._grad_res(ux, uy)
        r = np.concatenate([r, [10.0 * par.centre_penalty(x)]])
        r[~np.isfinite(r)] = 1e6
        return r

    def _rms_res(self, ux, uy):
        M, Mf, cnt = self.M, self.Mf, self.cnt
        cx = (ux * Mf).sum(1) / cnt
        cy = (uy * Mf).sum(1) / cnt
        dx = (ux - cx[:, None]) * Mf
        dy = (uy - cy[:, None]) * Mf
        sxx = (dx * dx).sum(1)
        syy = (dy * dy).sum(1)
        sxy = (dx * dy).sum(1)
        ex = ux[self.rows, self.last] - ux[:, 0]
        ey = uy[self.rows, self.last] - uy[:, 0]
        h = 0.5 * (sxx - syy)
        q = np.sqrt(h * h + sxy * sxy)
        pos = h >= 0
        vx = np.where(pos, h + q, sxy)
        vy = np.where(pos, sxy, q - h)
        nrm = np.sqrt(vx * vx + vy * vy)
        deg = ~(nrm > 0)
        if deg.any():
            vx[deg], vy[deg], nrm[deg] = 1.0, 0.0, 1.0
        nrm = np.where(vx * ex + vy * ey < 0, -nrm, nrm)
        vx = vx / nrm
        vy = vy / nrm
        t = dx * vx[:, None] + dy * vy[:, None]
        r = dy * vx[:, None] - dx * vy[:, None]
        tmax = np.where(M, t, -np.inf).max(1)
        tmin = np.where(M, t, np.inf).min(1)
        s = self.raw_len / (tmax - tmin)
        return (r * s[:, None])[M]

    def _grad_res(self, ux, uy):
        dx = np.diff(ux, axis=1)
        dy = np.diff(uy, axis=1)
        g0 = dy[:, :1] / dx[:, :1]
        steep = ~(np.abs(g0) <= 1.0)
        g = np.where(steep, dx / dy, dy / dx)
        return (g[:, 1:] - g[:, :1])[self.Mg]

    def __call__(self, x):
        r = self.residuals(x)
        if self.measure == "rms":
            return float(math.sqrt((np.dot(r[:-1], r[:-1]) + r[-1] ** 2) / (r.size - 1)))
        return float(np.abs(r[:-1]).sum() + r[-1] ** 2)

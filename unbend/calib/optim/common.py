"""Shared pieces of the generic optimisers: results, criteria, scaling,
numerical derivatives, evaluation counting and Powell's line search.

Nothing here knows about lenses: an objective is any callable
``fun(x) -> float`` of a 1-D float64 parameter vector ``x`` of shape ``(N,)``.

Parameter scaling (thesis §4.2, Table 4.3)
------------------------------------------
Every optimiser works in *scaled* variables ``z`` with ``x = z * scale``
(element-wise).  With Table 4.3's ``K1`` scale of ``1e-6``, ``z = 1`` means
``K1 = 1e-6``.  Steps, gradients and all tolerances in :class:`Criteria` are in
these scaled units; results (:attr:`OptimResult.x`) are always unscaled.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Optional

import numpy as np

from unbend._validate import fail

__all__ = [
    "OptimResult",
    "Criteria",
    "CountedFunction",
    "ScaledProblem",
    "LineSearchResult",
    "central_gradient",
    "central_hessian",
    "central_jacobian",
    "powell_line_search",
    "as_vector",
    "as_scale",
    "resolve_criteria",
    "DEFAULT_LINE_SEARCH_MAX_STEP",
]

#: Maximum line-search step (scaled units) used by steepest descent and
#: Fletcher-Reeves when :attr:`Criteria.max_step` is ``None``.  The thesis
#: (§2.6.1, §4.2) does not state the value it used; 1 is the leap-frog
#: default ``delta`` and one "scale unit" of every parameter.
DEFAULT_LINE_SEARCH_MAX_STEP = 1.0


# --------------------------------------------------------------------------
# Results and criteria
# --------------------------------------------------------------------------
def _json_float(value: float) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


@dataclass
class OptimResult:
    """Outcome of one minimisation.

    Attributes
    ----------
    x : np.ndarray, shape (N,)
        Final parameters in *unscaled* units (``x = z * scale``).
    fun : float
        Objective value at ``x``.
    iterations : int
        Iterations performed (what one iteration is depends on the method and
        is stated in each method's docstring).
    nfev : int
        Number of calls of the user's callables, *including* those spent on
        numerical derivatives and line searches.  For the residual-based
        methods a call of ``residuals`` counts as one evaluation, as does a
        call of ``fun``.
    wall_time : float
        Wall-clock seconds spent inside the optimiser.
    converged : bool
        True when a convergence criterion (gradient norm or step size) stopped
        the run; False for the iteration limit, a damping abort, a callback
        request or a non-finite objective.
    message : str
        Which criterion stopped the run, in words.
    method : str
        Name of the method, as a key of ``unbend.calib.optim.METHODS``.
    """

    x: np.ndarray
    fun: float
    iterations: int
    nfev: int
    wall_time: float
    converged: bool
    message: str
    method: str

    def to_dict(self) -> dict:
        """Return the result as JSON-friendly built-ins.

        ``x`` becomes a list of floats; non-finite floats become ``None`` (JSON
        has no NaN/Infinity).
        """
        return {
            "x": [_json_float(v) for v in np.asarray(self.x, dtype=float).ravel()],
            "fun": _json_float(self.fun),
            "iterations": int(self.iterations),
            "nfev": int(self.nfev),
            "wall_time": _json_float(self.wall_time),
            "converged": bool(self.converged),
            "message": str(self.message),
            "method": str(self.method),
        }


@dataclass
class Criteria:
    """Stopping criteria and derivative step, all in *scaled* units.

    Attributes
    ----------
    max_iter : int
        Iteration limit (see each method for what an iteration is).
    min_step : float
        Stop (converged) when an accepted step is shorter than this (2-norm,
        scaled units).  Also the tolerance of Powell's line search (§2.6.1):
        the trial step is halved until it is shorter than ``min_step``.
    grad_tol : float
        Stop (converged) when the 2-norm of the (scaled) gradient is at most
        this.
    max_step : float or None
        Largest step (2-norm, scaled units) a method may take in one
        iteration: the line-search bracket of steepest descent and
        Fletcher-Reeves, leap-frog's ``delta``.  ``None`` lets each method use
        its default (1 for all of them).  Levenberg-Marquardt and
        ``least-squares`` ignore it (damping / trust region control the step).
    grad_delta : float
        Step ``delta`` of the central differences (Eq 6-7), scaled units.

    The defaults are those of §4.2 (:meth:`thesis_4_2`).
    """

    max_iter: int = 1000
    min_step: float = 1e-12
    grad_tol: float = 1e-6
    max_step: Optional[float] = None
    grad_delta: float = 1e-8

    def __post_init__(self):
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)) \
                or self.max_iter < 0:
            fail("Criteria.max_iter", "a non-negative integer", self.max_iter)
        self.max_iter = int(self.max_iter)
        for name in ("min_step", "grad_tol"):
            value = getattr(self, name)
            if not _is_real(value) or not (value >= 0) or not math.isfinite(value):
                fail(f"Criteria.{name}", "a finite number >= 0", value)
            setattr(self, name, float(value))
        for name in ("grad_delta",):
            value = getattr(self, name)
            if not _is_real(value) or not (value > 0) or not math.isfinite(value):
                fail(f"Criteria.{name}", "a finite number > 0", value)
            setattr(self, name, float(value))
        if self.max_step is not None:
            if not _is_real(self.max_step) or not (self.max_step > 0) \
                    or not math.isfinite(self.max_step):
                fail("Criteria.max_step", "None or a finite number > 0", self.max_step)
            self.max_step = float(self.max_step)

    @classmethod
    def thesis_4_2(cls, **overrides: Any) -> "Criteria":
        """Criteria of the robustness study, thesis §4.2.

        Maximum 1000 iterations, minimum step 1e-12, target gradient norm
        1e-6, central-difference step 1e-8 (all scaled units, Table 4.3).
        §4.2 states no maximum step, so ``max_step`` is ``None`` (each
        method's default).  Any field can be overridden by keyword.

        Based on: thesis §4.2 ("Verification").
        """
        base = dict(max_iter=1000, min_step=1e-12, grad_tol=1e-6, max_step=None,
                    grad_delta=1e-8)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def thesis_6_2(cls, n: int, **overrides: Any) -> "Criteria":
        """Criteria of the angular-gain study, thesis §6.2 (leap-frog runs).

        Maximum 10000 iterations, maximum step 0.1, minimum step 1e-8,
        gradient norm ``sqrt(n) * 1e-6`` for ``n`` parameters (so each
        gradient element is on average below 1e-6), central-difference step
        1e-8 (Eq 6-7).  Any field can be overridden by keyword.

        Based on: thesis §6.2 ("Verification"), Eq 6-7.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            fail("Criteria.thesis_6_2 n", "a positive integer", n)
        base = dict(max_iter=10000, min_step=1e-8, grad_tol=math.sqrt(int(n)) * 1e-6,
                    max_step=0.1, grad_delta=1e-8)
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes: Any) -> "Criteria":
        """Return a copy with some fields changed (validated again)."""
        return replace(self, **changes)


def _is_real(value: Any) -> bool:
    return (not isinstance(value, bool)) and isinstance(value, (int, float, np.integer,
                                                                np.floating))


def resolve_criteria(criteria: Optional[Criteria]) -> Criteria:
    """Return ``criteria`` or the §4.2 defaults when it is ``None``."""
    if criteria is None:
        return Criteria.thesis_4_2()
    if not isinstance(criteria, Criteria):
        fail("criteria", "a Criteria instance or None", criteria)
    return criteria


# --------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------
def as_vector(x0: Any, what: str = "x0") -> np.ndarray:
    """Return ``x0`` as a fresh finite float64 vector of shape ``(N,)``, N >= 1."""
    try:
        arr = np.array(x0, dtype=np.float64)
    except (TypeError, ValueError):
        fail(what, "a 1-D array of finite numbers", x0)
    if arr.ndim != 1 or arr.size == 0:
        fail(what, "a non-empty 1-D array", f"shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        fail(what, "finite values", x0)
    return arr


def as_scale(scale: Any, n: int) -> np.ndarray:
    """Return the scale vector (shape ``(n,)``, finite, > 0); ``None`` -> ones.

    A scalar is broadcast to all ``n`` parameters.
    """
    if scale is None:
        return np.ones(n)
    try:
        arr = np.array(scale, dtype=np.float64)
    except (TypeError, ValueError):
        fail("scale", f"None or {n} positive finite numbers", scale)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        fail("scale", f"shape ({n},) like x0", f"shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0):
        fail("scale", "positive finite numbers", scale)
    return arr


# --------------------------------------------------------------------------
# Counting and scaling
# --------------------------------------------------------------------------
class CountedFunction:
    """Wrap a callable and count its calls.

    ``CountedFunction(fun)(x)`` returns ``float(fun(x))`` (or, with
    ``vector=True``, ``np.asarray(fun(x), float).ravel()``) and increments
    :attr:`count`.  Used for ``nfev``.
    """

    def __init__(self, fun: Callable, vector: bool = False):
        if not callable(fun):
            fail("objective", "a callable", fun)
        self.fun = fun
        self.vector = vector
        self.count = 0

    def __call__(self, x: np.ndarray):
        self.count += 1
        value = self.fun(x)
        if self.vector:
            return np.asarray(value, dtype=np.float64).ravel()
        return float(value)


class ScaledProblem:
    """An objective (and optional residual vector) seen in scaled variables.

    Parameters
    ----------
    fun : callable ``fun(x) -> float`` or None
        Scalar objective of the unscaled parameters ``x``, shape ``(N,)``.
        May be ``None`` only when ``residuals`` is given; then the objective
        is ``sum(residuals(x)**2)``.
    scale : np.ndarray, shape (N,)
        ``x = z * scale``.
    residuals : callable ``residuals(x) -> array (M,)`` or None

    ``f(z)`` and ``r(z)`` evaluate at ``x = z * scale``; :attr:`nfev` is the
    total number of user calls (objective plus residual vector).
    """

    def __init__(self, fun: Optional[Callable], scale: np.ndarray,
                 residuals: Optional[Callable] = None):
        if fun is None and residuals is None:
            fail("fun", "a callable (or residuals)", fun)
        self.scale = scale
        self._fun = CountedFunction(fun) if fun is not None else None
        self._res = CountedFunction(residuals, vector=True) if residuals is not None else None

    @property
    def has_residuals(self) -> bool:
        return self._res is not None

    @property
    def nfev(self) -> int:
        n = 0
        if self._fun is not None:
            n += self._fun.count
        if self._res is not None:
            n += self._res.count
        return n

    def x(self, z: np.ndarray) -> np.ndarray:
        """Unscaled parameters for scaled ``z`` (a new array)."""
        return np.asarray(z, dtype=np.float64) * self.scale

    def z(self, x: np.ndarray) -> np.ndarray:
        """Scaled variables for unscaled ``x`` (a new array)."""
        return np.asarray(x, dtype=np.float64) / self.scale

    def f(self, z: np.ndarray) -> float:
        """Objective at scaled ``z`` (counted)."""
        if self._fun is None:
            r = self._res(self.x(z))
            return float(np.dot(r, r))
        return self._fun(self.x(z))

    def r(self, z: np.ndarray) -> np.ndarray:
        """Residual vector at scaled ``z`` (counted)."""
        if self._res is None:  # pragma: no cover - guarded by callers
            raise ValueError("residuals: expected a callable, got None")
        return self._res(self.x(z))


# --------------------------------------------------------------------------
# Numerical derivatives (scaled units)
# --------------------------------------------------------------------------
def central_gradient(f: Callable[[np.ndarray], float], z: np.ndarray,
                     delta: float) -> tuple[np.ndarray, float]:
    """Central-difference gradient of ``f`` at ``z``.

    ``g_i = (f(z + delta e_i) - f(z - delta e_i)) / (2 delta)``, costing
    ``2N`` evaluations.

    Parameters
    ----------
    f : callable, ``f(z) -> float`` of a vector of shape ``(N,)``
    z : np.ndarray, shape (N,), scaled units
    delta : float, scaled units (thesis: 1e-8)

    Returns
    -------
    g : np.ndarray, shape (N,)
        Gradient with respect to the scaled variables.
    f_mid : float
        Mean of the ``2N`` evaluations, an estimate of ``f(z)`` accurate to
        ``O(delta**2)`` that costs nothing extra (leap-frog uses it for
        progress reports, as it never evaluates ``f(z)`` itself).

    Based on: Eq 6-7 (central gradient, thesis §6.2; the same method is
    described in §4.2).
    """
    z = np.asarray(z, dtype=np.float64)
    n = z.size
    g = np.empty(n)
    total = 0.0
    zp = z.copy()
    for i in range(n):
        zi = z[i]
        zp[i] = zi + delta
        fp = f(zp)
        zp[i] = zi - delta
        fm = f(zp)
        zp[i] = zi
        g[i] = (fp - fm) / (2.0 * delta)
        total += fp + fm
    return g, total / (2 * n)


def central_hessian(f: Callable[[np.ndarray], float], z: np.ndarray, f0: float,
                    delta: float, grad_delta: Optional[float] = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference Hessian and gradient of ``f`` at ``z``, exploiting symmetry.

    Diagonal: ``H_ii = (f(z+h e_i) - 2 f0 + f(z-h e_i)) / h**2``;
    off-diagonal, only for ``i < j`` and mirrored (the symmetry the thesis
    exploits to save calls):
    ``H_ij = (f(z+h e_i+h e_j) - f(z+h e_i-h e_j) - f(z-h e_i+h e_j)
    + f(z-h e_i-h e_j)) / (4 h**2)``.

    The gradient uses step ``grad_delta`` (default: ``delta``).  When the two
    steps are equal the gradient reuses the diagonal stencil points.

    Parameters
    ----------
    f : callable ``f(z) -> float``
    z : np.ndarray, shape (N,), scaled units
    f0 : float
        ``f(z)``, already known (not re-evaluated).
    delta : float
        Hessian step ``h``, scaled units.
    grad_delta : float or None
        Gradient step, scaled units.

    Returns
    -------
    H : np.ndarray, shape (N, N), symmetric
    g : np.ndarray, shape (N,)

    Cost: ``2N + 2N(N-1)`` evaluations, plus ``2N`` when
    ``grad_delta != delta``.

    Based on: thesis §4.2 (central differences, symmetric second-derivative
    matrix exploited for Levenberg-Marquardt), Eq 2-5.
    """
    z = np.asarray(z, dtype=np.float64)
    n = z.size
    h = float(delta)
    H = np.empty((n, n))
    fplus = np.empty(n)
    fminus = np.empty(n)
    w = z.copy()
    for i in range(n):
        w[i] = z[i] + h
        fplus[i] = f(w)
        w[i] = z[i] - h
        fminus[i] = f(w)
        w[i] = z[i]
        H[i, i] = (fplus[i] - 2.0 * f0 + fminus[i]) / (h * h)
    for i in range(n):
        for j in range(i + 1, n):
            w[i] = z[i] + h
            w[j] = z[j] + h
            fpp = f(w)
            w[j] = z[j] - h
            fpm = f(w)
            w[i] = z[i] - h
            fmm = f(w)
            w[j] = z[j] + h
            fmp = f(w)
            w[i] = z[i]
            w[j] = z[j]
            H[i, j] = H[j, i] = (fpp - fpm - fmp + fmm) / (4.0 * h * h)
    if grad_delta is None or float(grad_delta) == h:
        g = (fplus - fminus) / (2.0 * h)
    else:
        g, _ = central_gradient(f, z, float(grad_delta))
    return H, g


def central_jacobian(r: Callable[[np.ndarray], np.ndarray], z: np.ndarray,
                     delta: float) -> np.ndarray:
    """Central-difference Jacobian of a residual vector function.

    ``J[:, i] = (r(z + delta e_i) - r(z - delta e_i)) / (2 delta)``, costing
    ``2N`` residual-vector evaluations.

    Parameters
    ----------
    r : callable ``r(z) -> array (M,)``
    z : np.ndarray, shape (N,), scaled units
    delta : float, scaled units

    Returns
    -------
    J : np.ndarray, shape (M, N)

    Based on: Eq 2-4 (Jacobian of the M equations), estimated with the
    central differences of §4.2 / Eq 6-7.
    """
    z = np.asarray(z, dtype=np.float64)
    n = z.size
    w = z.copy()
    cols = []
    for i in range(n):
        w[i] = z[i] + delta
        rp = r(w)
        w[i] = z[i] - delta
        rm = r(w)
        w[i] = z[i]
        cols.append((rp - rm) / (2.0 * delta))
    return np.stack(cols, axis=1)


# --------------------------------------------------------------------------
# Powell's quadratic-interpolation line search (§2.6.1)
# --------------------------------------------------------------------------
@dataclass
class LineSearchResult:
    """Outcome of :func:`powell_line_search`.

    Attributes
    ----------
    success : bool
        False when no point lower than ``f0`` was found before the trial step
        became shorter than the tolerance (then ``alpha == 0``, ``z`` is the
        start point and ``f == f0``).
    alpha : float
        Step length taken along the unit direction (scaled units).
    z : np.ndarray, shape (N,)
        New point ``z0 + alpha * d``.
    f : float
        ``f(z)``.
    """

    success: bool
    alpha: float
    z: np.ndarray
    f: float


def powell_line_search(f: Callable[[np.ndarray], float], z0: np.ndarray, f0: float,
                       direction: np.ndarray, max_step: float, tol: float
                       ) -> LineSearchResult:
    """Powell's quadratic-interpolation line search along a direction.

    Steps (``t`` is the distance along the unit vector ``d`` of
    ``direction``):

    1. ``f0 = f(z0)`` is given; evaluate ``f`` at ``t = max_step``.
    2. Evaluate half way, ``t = max_step / 2``.  While that is not lower
       than ``f0``, halve ``t`` again; give up (``success=False``, no
       evaluation) when the halved ``t`` is smaller than ``tol``.
    3. Fit a quadratic in ``t`` through ``(0, f0)``, ``(t, f(t))`` and
       ``(2t, f(2t))`` (the last point tried before ``t``; ``max_step`` when
       no halving was needed) and take its turning point, clipped to
       ``(0, max_step]``; evaluate ``f`` there (unless it coincides with an
       evaluated point).
    4. Robustness (not in the thesis text): if the quadratic is not convex,
       or its turning point is not the lowest evaluated point, return the
       lowest evaluated point instead.  So a successful search always
       returns ``f < f0``.

    Parameters
    ----------
    f : callable ``f(z) -> float``
    z0 : np.ndarray, shape (N,), scaled units
    f0 : float, ``f(z0)``
    direction : np.ndarray, shape (N,)
        Search direction; only its direction is used (normalised here).
    max_step : float
        Maximum step length, scaled units.
    tol : float
        Smallest trial step length (the minimum step criterion).

    Returns
    -------
    LineSearchResult

    Cost: 2 evaluations, plus one per halving, plus at most one at the
    turning point.

    Based on: thesis §2.6.1 (Powell's quadratic interpolation, adapted from
    Burden and Faires [39]), used by Eq 2-3 and Eq 2-6.
    """
    z0 = np.asarray(z0, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    norm = float(np.linalg.norm(d))
    if not (norm > 0) or not math.isfinite(norm):
        return LineSearchResult(False, 0.0, z0.copy(), f0)
    d = d / norm

    # Points tried: t -> f(t).
    t_far = float(max_step)
    f_far = f(z0 + t_far * d)
    t = t_far / 2.0
    f_t = f(z0 + t * d)
    while not (f_t < f0):  # "not <" so that NaN counts as not lower
        t_far, f_far = t, f_t
        t = t / 2.0
        if t < tol:
            # Closer than the tolerance: no likely improvement ([39]).
            return LineSearchResult(False, 0.0, z0.copy(), f0)
        f_t = f(z0 + t * d)

    candidates = [(t, f_t)]
    if math.isfinite(f_far):
        candidates.append((t_far, f_far))
    # Newton divided differences through (0, f0), (t, f_t), (t_far, f_far).
    if math.isfinite(f_far):
        h1 = (f_t - f0) / t
        h2 = (f_far - f_t) / (t_far - t)
        h3 = (h2 - h1) / t_far
        if h3 > 0 and math.isfinite(h3):
            t_star = 0.5 * (t - h1 / h3)
            t_star = min(max(t_star, 0.0), float(max_step))
            if t_star > 0 and t_star != t and t_star != t_far:
                candidates.append((t_star, f(z0 + t_star * d)))
    best_t, best_f = min(candidates, key=lambda c: (not (c[1] == c[1]), c[1]))
    if not (best_f < f0):  # pragma: no cover - f_t < f0 always qualifies
        best_t, best_f = t, f_t
    return LineSearchResult(True, best_t, z0 + best_t * d, best_f)


# --------------------------------------------------------------------------
# Small helpers for the method modules
# --------------------------------------------------------------------------
class Timer:
    """Wall-clock timer (``time.perf_counter``)."""

    def __init__(self):
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


def make_result(problem: ScaledProblem, z: np.ndarray, fval: float, iterations: int,
                timer: Timer, converged: bool, message: str, method: str) -> OptimResult:
    """Build an :class:`OptimResult` with unscaled ``x`` and the true ``nfev``."""
    return OptimResult(x=problem.x(z), fun=float(fval), iterations=int(iterations),
                       nfev=int(problem.nfev), wall_time=timer.elapsed(),
                       converged=bool(converged), message=str(message), method=method)


def gradient_or_stop(problem: ScaledProblem, z: np.ndarray, f: float, k: int,
                     crit: Criteria, timer: Timer, method: str):
    """The checks the gradient methods (steepest descent, Fletcher-Reeves) make at
    the top of iteration ``k``: ``(g, gnorm, None)`` to go on (the central-difference
    gradient at ``z`` and its norm), or ``(None, None, result)`` where the objective
    or the gradient is not finite, the gradient norm is within ``grad_tol``
    (converged) or ``max_iter`` is reached."""
    if not math.isfinite(f):
        return None, None, make_result(problem, z, f, k, timer, False,
                                       "objective is not finite", method)
    g, _ = central_gradient(problem.f, z, crit.grad_delta)
    gnorm = float(np.linalg.norm(g))
    if gnorm <= crit.grad_tol:
        return None, None, make_result(problem, z, f, k, timer, True,
                                       f"gradient norm {gnorm:.3g} <= grad_tol", method)
    if not math.isfinite(gnorm):
        return None, None, make_result(problem, z, f, k, timer, False,
                                       "gradient is not finite", method)
    if k >= crit.max_iter:
        return None, None, make_result(problem, z, f, k, timer, False,
                                       f"max_iter ({crit.max_iter}) reached", method)
    return g, gnorm, None


def check_no_options(method: str, options: dict) -> None:
    """Reject unknown method options with a ValueError naming them."""
    if options:
        fail(f"{method} options", "no further options",
             ", ".join(sorted(options)))


def call_callback(callback: Optional[Callable], iteration: int, x: np.ndarray,
                  f: float) -> bool:
    """Call ``callback(iteration, x, f)``; True when it asks to stop."""
    if callback is None:
        return False
    return bool(callback(int(iteration), np.array(x, dtype=np.float64), float(f)))

"""``least-squares``: SciPy's trust-region-reflective least squares.

A modern reference to compare the thesis's optimisers against; not in the
thesis.
"""
from __future__ import annotations

import inspect
import math
from typing import Callable, Optional

import numpy as np
from scipy.optimize import least_squares as _scipy_least_squares

from unbend._validate import fail

from .common import (Criteria, OptimResult, ScaledProblem, Timer, as_scale, as_vector,
                     make_result, resolve_criteria)

__all__ = ["least_squares"]

METHOD = "least-squares"

_EPS = float(np.finfo(float).eps)
_HAS_CALLBACK = "callback" in inspect.signature(_scipy_least_squares).parameters
_RESERVED = ("fun", "x0", "method", "x_scale", "callback", "args", "kwargs")


def least_squares(fun: Optional[Callable], x0, scale=None,
                  criteria: Optional[Criteria] = None,
                  callback: Optional[Callable] = None,
                  residuals: Optional[Callable] = None,
                  **scipy_options) -> OptimResult:
    """Minimise ``sum(residuals(x)**2)`` with ``scipy.optimize.least_squares``.

    Runs ``method="trf"`` on the scaled variables ``z = x / scale``, which is
    the problem SciPy solves for ``x_scale=scale``; working on ``z`` also
    makes SciPy's finite-difference steps (relative to ``max(1, |z|)``)
    proportional to each parameter's scale instead of ``max(1, |x|)``
    (important for parameters of magnitude 1e-6).  The Jacobian is
    estimated with SciPy's central differences (``jac="3-point"``) unless
    ``jac``/``diff_step`` are given in ``scipy_options``.

    Tolerances: ``gtol = grad_tol``, ``xtol = ftol = min_step`` (each at
    least machine epsilon; note SciPy's ``xtol``/``ftol`` are relative),
    ``max_nfev = max_iter``.  Any other ``scipy.optimize.least_squares``
    keyword (``ftol``, ``loss``, ``jac``, ``diff_step``, ...) may be passed
    and wins; ``method``, ``x_scale`` and ``callback`` are fixed here.
    ``criteria.max_step`` is ignored (the trust region controls the step).

    Parameters
    ----------
    fun : callable ``fun(x) -> float`` or None
        Evaluated once at the end to report ``OptimResult.fun``; ``None``
        reports ``sum(residuals(x)**2)``.
    x0 : array_like, shape (N,), unscaled
    scale : array_like, shape (N,), scalar or None (ones)
    criteria : Criteria or None (:meth:`Criteria.thesis_4_2`)
    callback : callable ``callback(iteration, x, f) -> bool`` or None
        Called once per SciPy iteration with unscaled ``x`` and
        ``f = sum(residuals(x)**2)``; True stops the run (SciPy >= 1.16; with
        an older SciPy it is called once, at the end).
    residuals : callable ``residuals(x) -> array (M,)``
        Required.

    Returns
    -------
    OptimResult
        ``nfev`` counts *every* call of ``residuals`` (SciPy's own ``nfev``
        leaves out the Jacobian's) plus the final ``fun`` call;
        ``iterations`` is SciPy's ``nfev`` (one residual evaluation per
        trust-region iteration); ``converged`` is ``status > 0``.

    Based on: SciPy ``least_squares`` (Branch, Coleman and Li's trust-region
    reflective method); scaling as in thesis §4.2 / Table 4.3.
    """
    if residuals is None:
        raise ValueError("least-squares: expected residuals, a callable returning the "
                         "residual vector residuals(x) -> array (M,), got None")
    if not callable(residuals):
        fail("least-squares residuals", "a callable", residuals)
    for key in _RESERVED:
        if key in scipy_options:
            fail("least-squares options", f"no {key!r} (it is set by unbend)", key)
    timer = Timer()
    x0 = as_vector(x0)
    crit = resolve_criteria(criteria)
    problem = ScaledProblem(fun, as_scale(scale, x0.size), residuals)

    options = dict(
        jac="3-point",
        gtol=max(crit.grad_tol, _EPS),
        xtol=max(crit.min_step, _EPS),
        ftol=max(crit.min_step, _EPS),
        max_nfev=max(crit.max_iter, 1),
    )
    options.update(scipy_options)

    iteration = [0]
    stopped = [False]
    if callback is not None and _HAS_CALLBACK:
        def scipy_callback(intermediate_result):
            iteration[0] += 1
            x = problem.x(intermediate_result.x)
            f = 2.0 * float(intermediate_result.cost)
            if callback(iteration[0], x, f):
                stopped[0] = True
                raise StopIteration
        options["callback"] = scipy_callback

    res = _scipy_least_squares(problem.r, problem.z(x0), method="trf", x_scale=1.0,
                               **options)
    if callback is not None and not _HAS_CALLBACK:  # pragma: no cover - old SciPy
        if callback(1, problem.x(res.x), 2.0 * float(res.cost)):
            stopped[0] = True
    z = np.asarray(res.x, dtype=np.float64)
    value = problem.f(z) if fun is not None else 2.0 * float(res.cost)
    if stopped[0]:
        message, converged = "stopped by callback", False
    else:
        message, converged = f"scipy status {res.status}: {res.message}", res.status > 0
    if not math.isfinite(value):
        converged = False
    return make_result(problem, z, value, int(res.nfev), timer, converged, message, METHOD)

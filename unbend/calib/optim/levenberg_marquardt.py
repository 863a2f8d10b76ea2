"""Levenberg-Marquardt with numerical derivatives only, as the thesis ran it.

Based on: thesis §2.6.2 (Eq 2-4, Eq 2-5) and §4.2 (central differences, the
symmetric second-derivative matrix exploited, abort when the damping factor
exceeds 1e300).
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from unbend._validate import fail

from .common import (Criteria, OptimResult, ScaledProblem, Timer, as_scale, as_vector,
                     call_callback, central_hessian, central_jacobian, check_no_options,
                     make_result, resolve_criteria)

__all__ = ["levenberg_marquardt", "DEFAULT_HESS_DELTA", "LAMBDA_ABORT"]

METHOD = "levenberg-marquardt"

#: Damping factor above which the run is aborted (thesis §4.2).
LAMBDA_ABORT = 1e300

#: Default step (scaled units) of the central second differences in the
#: scalar-objective mode.  The thesis gives 1e-8 for the gradient only; a
#: second difference with step h has rounding error ~ eps_mach |f| / h**2,
#: which for h = 1e-8 is about 2|f| - noise as large as the Hessian itself.
#: eps_mach**(1/4) ~ 1e-4 balances rounding against truncation.
DEFAULT_HESS_DELTA = 1e-4


def _solve(A: np.ndarray, b: np.ndarray) -> Optional[np.ndarray]:
    try:
        q = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return None
    return q if np.all(np.isfinite(q)) else None


def levenberg_marquardt(fun: Optional[Callable], x0, scale=None,
                        criteria: Optional[Criteria] = None,
                        callback: Optional[Callable] = None,
                        residuals: Optional[Callable] = None,
                        *, lambda0: float = 1e-3,
                        hess_delta: Optional[float] = DEFAULT_HESS_DELTA,
                        **unknown) -> OptimResult:
    """Minimise with Levenberg-Marquardt, numerical derivatives only.

    Two modes, both in scaled variables ``z`` (``x = z * scale``):

    * **residual mode** (``residuals`` given, ``residuals(x) -> (M,)``):
      Eq 2-4, ``(J^T J + lambda I) q = -J^T F`` with a central-difference
      Jacobian (2N residual evaluations, step ``criteria.grad_delta``).
      Steps are accepted when ``sum(F**2)`` decreases; the gradient
      criterion is applied to ``J^T F`` (the gradient of ``sum(F**2)/2``).
      ``fun`` (which should be a monotone function of ``sum(F**2)``, e.g. the
      RMS) is evaluated once at the end to report ``OptimResult.fun``; with
      ``fun=None`` the reported value is ``sum(F**2)``.
    * **scalar mode** (no ``residuals``): Eq 2-5 damped,
      ``(H + lambda I) q = -grad f``, with a central-difference Hessian that
      evaluates only the upper triangle (``2N + 2N(N-1)`` calls, step
      ``hess_delta``) and the central gradient (``2N`` calls, step
      ``criteria.grad_delta``; shared with the Hessian stencil when the two
      steps are equal).

    ``lambda`` starts at ``lambda0``; it is divided by 10 after an accepted
    step and multiplied by 10 after a rejected one (objective not lower, or
    singular/non-finite system).  When it exceeds 1e300 the run is aborted
    (``converged=False``, message "damping factor exceeded 1e300").

    Parameters
    ----------
    fun, x0, scale, criteria, callback
        As for :func:`~unbend.calib.optim.steepest_descent.steepest_descent`.
    residuals : callable ``residuals(x) -> array (M,)`` or None
        Selects the residual mode.
        In residual mode ``callback`` receives ``sum(F**2)`` as ``f``.
    lambda0 : float
        Initial damping factor (1e-3).
    hess_delta : float or None
        Second-difference step of the scalar mode, scaled units; ``None``
        means ``criteria.grad_delta`` (1e-8 in the thesis, see
        :data:`DEFAULT_HESS_DELTA` for why that is not the default).

    Returns
    -------
    OptimResult
        ``iterations`` counts accepted steps (each needs one derivative
        evaluation; rejected trials in between cost one evaluation each).

    Stops (``converged=True``) when the gradient norm is at most
    ``grad_tol`` or an accepted step is shorter than ``min_step``; rejected
    trial steps never trigger ``min_step`` (so a point where no step
    decreases the objective ends with the damping abort, as in the thesis).
    ``converged=False`` after ``max_iter`` accepted steps, on the damping
    abort, a non-finite objective or a callback request.

    Based on: thesis §2.6.2, Eq 2-4 (residual mode), Eq 2-5 (scalar mode);
    §4.2 (numerical derivatives, symmetric Hessian, abort above 1e300).
    """
    check_no_options(METHOD, unknown)
    timer = Timer()
    x0 = as_vector(x0)
    n = x0.size
    crit = resolve_criteria(criteria)
    lam = float(lambda0)
    if not (lam > 0) or not math.isfinite(lam):
        fail("levenberg-marquardt lambda0", "a finite number > 0", lambda0)
    if hess_delta is None:
        hess_delta = crit.grad_delta
    hess_delta = float(hess_delta)
    if not (hess_delta > 0) or not math.isfinite(hess_delta):
        fail("levenberg-marquardt hess_delta", "a finite number > 0", hess_delta)
    problem = ScaledProblem(fun, as_scale(scale, n), residuals)
    use_res = residuals is not None
    eye = np.eye(n)

    z = problem.z(x0)
    if use_res:
        F = problem.r(z)
        S = float(np.dot(F, F))
    else:
        S = problem.f(z)

    def finish(z, S, k, converged, message):
        if use_res and fun is not None:
            value = problem.f(z)  # fun(x), counted
        else:
            value = S
        return make_result(problem, z, value, k, timer, converged, message, METHOD)

    k = 0
    while True:
        if not math.isfinite(S):
            return finish(z, S, k, False, "objective is not finite")
        # Derivatives at z.
        if use_res:
            J = central_jacobian(problem.r, z, crit.grad_delta)
            A = J.T @ J
            g = J.T @ F
        else:
            A, g = central_hessian(problem.f, z, S, hess_delta, crit.grad_delta)
        gnorm = float(np.linalg.norm(g))
        if gnorm <= crit.grad_tol:
            return finish(z, S, k, True, f"gradient norm {gnorm:.3g} <= grad_tol")
        if not math.isfinite(gnorm) or not np.all(np.isfinite(A)):
            return finish(z, S, k, False, "derivatives are not finite")
        if k >= crit.max_iter:
            return finish(z, S, k, False, f"max_iter ({crit.max_iter}) reached")
        # Trial steps until one decreases the objective.
        while True:
            q = _solve(A + lam * eye, -g)
            if q is not None:
                z_new = z + q
                if use_res:
                    F_new = problem.r(z_new)
                    S_new = float(np.dot(F_new, F_new))
                else:
                    S_new = problem.f(z_new)
                if S_new < S:
                    lam = lam / 10.0
                    break
            lam = lam * 10.0
            if lam > LAMBDA_ABORT:
                return finish(z, S, k, False,
                              f"damping factor exceeded {LAMBDA_ABORT:.0e}")
        z, S = z_new, S_new
        if use_res:
            F = F_new
        k += 1
        if call_callback(callback, k, problem.x(z), S):
            return finish(z, S, k, False, "stopped by callback")
        step = float(np.linalg.norm(q))
        if step < crit.min_step:
            return finish(z, S, k, True, f"step {step:.3g} < min_step")

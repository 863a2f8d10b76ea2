"""Steepest descent with Powell's quadratic-interpolation line search.

Based on: thesis §2.6.1, Eq 2-3.
"""
from __future__ import annotations

from typing import Callable, Optional

from .common import (DEFAULT_LINE_SEARCH_MAX_STEP, Criteria, OptimResult, ScaledProblem,
                     Timer, as_scale, as_vector, call_callback, check_no_options,
                     gradient_or_stop, make_result, powell_line_search, resolve_criteria)

__all__ = ["steepest_descent"]

METHOD = "steepest-descent"


def steepest_descent(fun: Optional[Callable], x0, scale=None,
                     criteria: Optional[Criteria] = None,
                     callback: Optional[Callable] = None,
                     residuals: Optional[Callable] = None,
                     **method_options) -> OptimResult:
    """Minimise ``fun`` by steepest descent (Eq 2-3).

    Each iteration: central-difference gradient ``g`` (2N evaluations,
    step ``criteria.grad_delta``), direction ``d = -g / |g|``, then Powell's
    line search (:func:`~unbend.calib.optim.common.powell_line_search`)
    along ``d`` with bracket ``criteria.max_step`` (default 1) and tolerance
    ``criteria.min_step``.

    Parameters
    ----------
    fun : callable ``fun(x) -> float``
        Objective of the unscaled parameters ``x``, shape ``(N,)``.  May be
        ``None`` if ``residuals`` is given (objective ``sum(r**2)``).
    x0 : array_like, shape (N,)
        Start, unscaled.
    scale : array_like, shape (N,), scalar or None
        ``x = z * scale``; ``None`` means ones.
    criteria : Criteria or None
        Stopping criteria in scaled units; ``None`` means
        :meth:`Criteria.thesis_4_2`.
    callback : callable ``callback(iteration, x, f) -> bool`` or None
        Called after every iteration with the unscaled ``x``; returning True
        stops the run (``converged=False``).
    residuals : callable or None
        Only used when ``fun`` is None.

    Returns
    -------
    OptimResult
        ``iterations`` is the number of line searches performed.

    Stops (``converged=True``) when ``|g| <= grad_tol``, when a step is shorter
    than ``min_step`` or when the line search finds no decrease for steps of
    at least ``min_step``; (``converged=False``) after ``max_iter``
    iterations, on a non-finite objective or gradient, or on callback request.

    Based on: thesis §2.6.1, Eq 2-3; criteria of §4.2.
    """
    check_no_options(METHOD, method_options)
    timer = Timer()
    x0 = as_vector(x0)
    crit = resolve_criteria(criteria)
    problem = ScaledProblem(fun, as_scale(scale, x0.size),
                            residuals if fun is None else None)
    max_step = crit.max_step if crit.max_step is not None else DEFAULT_LINE_SEARCH_MAX_STEP

    z = problem.z(x0)
    f = problem.f(z)
    k = 0
    while True:
        g, gnorm, stop = gradient_or_stop(problem, z, f, k, crit, timer, METHOD)
        if stop is not None:
            return stop
        ls = powell_line_search(problem.f, z, f, -g, max_step, crit.min_step)
        if not ls.success:
            return make_result(problem, z, f, k, timer, True,
                               "line search found no decrease for steps >= min_step",
                               METHOD)
        z, f = ls.z, ls.f
        k += 1
        if call_callback(callback, k, problem.x(z), f):
            return make_result(problem, z, f, k, timer, False, "stopped by callback", METHOD)
        if ls.alpha < crit.min_step:
            return make_result(problem, z, f, k, timer, True,
                               f"step {ls.alpha:.3g} < min_step", METHOD)

"""Fletcher-Reeves conjugate gradients with periodic restart.

Based on: thesis §2.6.3, Eq 2-6 (restart every N+1 iterations, §4.2).
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from .common import (DEFAULT_LINE_SEARCH_MAX_STEP, Criteria, OptimResult, ScaledProblem,
                     Timer, as_scale, as_vector, call_callback, check_no_options,
                     gradient_or_stop, make_result, powell_line_search, resolve_criteria)

__all__ = ["fletcher_reeves"]

METHOD = "fletcher-reeves"


def fletcher_reeves(fun: Optional[Callable], x0, scale=None,
                    criteria: Optional[Criteria] = None,
                    callback: Optional[Callable] = None,
                    residuals: Optional[Callable] = None,
                    **method_options) -> OptimResult:
    """Minimise ``fun`` by Fletcher-Reeves conjugate gradients (Eq 2-6).

    Directions (scaled units, ``g_k`` the central-difference gradient)::

        d_k = -g_k / |g_k| + b_k d_{k-1},
        b_k = |g_k| / |g_{k-1}|   if k mod (N+1) != 0,   0 otherwise,

    so every ``N+1`` iterations the accumulated information is "forgotten"
    and a steepest-descent step is taken (k = 0, N+1, 2(N+1), ...).  This is
    the classical FR ``beta = |g_k|^2/|g_{k-1}|^2`` written for directions
    normalised by ``|g_k|``.  The line search is the one of steepest
    descent (Powell's quadratic interpolation, §2.6.1) along ``d_k / |d_k|``,
    so ``criteria.max_step`` bounds the step length.

    Safeguards (not in the thesis): if ``d_k`` is not a descent direction
    (``g_k . d_k >= 0``), or the line search along it finds no decrease, the
    iteration restarts with the steepest-descent direction.

    Parameters and stopping rules are those of
    :func:`~unbend.calib.optim.steepest_descent.steepest_descent`;
    ``iterations`` is the number of successful line searches.

    Returns
    -------
    OptimResult

    Based on: thesis §2.6.3, Eq 2-6; criteria of §4.2.
    """
    check_no_options(METHOD, method_options)
    timer = Timer()
    x0 = as_vector(x0)
    n = x0.size
    crit = resolve_criteria(criteria)
    problem = ScaledProblem(fun, as_scale(scale, n), residuals if fun is None else None)
    max_step = crit.max_step if crit.max_step is not None else DEFAULT_LINE_SEARCH_MAX_STEP

    z = problem.z(x0)
    f = problem.f(z)
    k = 0
    d_prev = None
    gnorm_prev = None
    while True:
        g, gnorm, stop = gradient_or_stop(problem, z, f, k, crit, timer, METHOD)
        if stop is not None:
            return stop
        sd = -g / gnorm
        if d_prev is None or k % (n + 1) == 0:
            d = sd
        else:
            d = sd + (gnorm / gnorm_prev) * d_prev
            if not (float(np.dot(d, g)) < 0):
                d = sd  # not a descent direction: restart
        ls = powell_line_search(problem.f, z, f, d, max_step, crit.min_step)
        if not ls.success and d is not sd:
            d = sd  # conjugate direction failed: retry steepest descent
            ls = powell_line_search(problem.f, z, f, d, max_step, crit.min_step)
        if not ls.success:
            return make_result(problem, z, f, k, timer, True,
                               "line search found no decrease for steps >= min_step",
                               METHOD)
        z, f = ls.z, ls.f
        d_prev, gnorm_prev = d, gnorm
        k += 1
        if call_callback(callback, k, problem.x(z), f):
            return make_result(problem, z, f, k, timer, False, "stopped by callback", METHOD)
        if ls.alpha < crit.min_step:
            return make_result(problem, z, f, k, timer, True,
                               f"step {ls.alpha:.3g} < min_step", METHOD)

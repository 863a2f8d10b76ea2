"""Snyman's leap-frog dynamic minimiser, LFOP1(b).

Based on: thesis §2.6.4 and Appendix A (Figure A.1); J.A. Snyman, Appl. Math.
Modelling 7(3):216-218 (1983) [43]; steps as listed in
``shared/notes/leapfrog.md``.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from unbend._validate import fail

from .common import (Criteria, OptimResult, ScaledProblem, Timer, as_scale, as_vector,
                     call_callback, central_gradient, check_no_options, make_result,
                     resolve_criteria)

__all__ = ["leapfrog", "RESET_MODES", "DEFAULT_RESET_MODE"]

METHOD = "leapfrog"

#: Where step 3 (the reset after ``m`` consecutive uphill accelerations)
#: runs: ``"always"`` - every iteration, after step 2 whichever branch it
#: took (the order of the numbered steps); ``"capped"`` - only after step 2
#: capped the velocity (the other reading of the sources).
RESET_MODES = ("always", "capped")

#: Default of ``reset_mode``.
DEFAULT_RESET_MODE = "always"


def _positive(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not (value > 0) or not math.isfinite(value):
        fail(what, "a finite number > 0", value)
    return float(value)


def _nonneg_int(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        fail(what, "a non-negative integer", value)
    return int(value)


def leapfrog(fun: Optional[Callable], x0, scale=None,
             criteria: Optional[Criteria] = None,
             callback: Optional[Callable] = None,
             residuals: Optional[Callable] = None,
             *, dt: float = 0.5, delta: Optional[float] = None, m: int = 3,
             delta1: float = 0.001, j: int = 2,
             reset_mode: str = DEFAULT_RESET_MODE, **unknown) -> OptimResult:
    """Minimise ``fun`` with Snyman's leap-frog method LFOP1(b).

    A unit-mass particle starts at rest at ``z0`` (scaled units) in the
    force field ``a = -grad f`` (central differences, step
    ``criteria.grad_delta``) and is integrated with the leap-frog scheme,
    with Snyman's interference and step-size controls:

    1. ``a0 = -grad f(z0)``, ``v0 = a0 dt / 2``; ``i = 0``, ``s = 0``, ``p = 1``.
    2. If ``|v| dt >= delta`` scale ``v`` to length ``delta / dt``;
       otherwise ``p = p + delta1``, ``dt = p dt``.
    3. If ``s >= m``: ``dt = dt/2``, ``z = (z + z_prev)/2``,
       ``v = (v + v_prev)/4``, ``s = 0``.  Where this runs is ``reset_mode``:
       ``"always"`` (default: every iteration, the order of the numbered
       steps) or ``"capped"`` (only when step 2 capped the velocity).
    4. ``z+ = z + v dt``; ``a+ = -grad f(z+)``; ``v+ = v + a+ dt``.
    5. If ``a+ . a > 0``: ``s = 0``; else ``s = s + 1``, ``p = 1``.
    6. Stop if ``|a+| <= criteria.grad_tol``.
    7. If ``|v+| > |v|``: ``i = 0``, accept (``z_prev, v_prev = z, v``;
       ``z, v, a = z+, v+, a+``) and go to 2.
    8. Else ``z = (z+ + z)/2``, ``i = i + 1``; if ``i <= j``
       ``v = (v+ + v)/4`` else ``v = 0``, ``j = 1``; go to 4 (skipping 2 and
       3).  ``a``, ``z_prev`` and ``v_prev`` are kept: the midpoint
       replaces ``z`` in place, as in Snyman's indexing.

    Parameters
    ----------
    fun, x0, scale, criteria, callback, residuals
        As for :func:`~unbend.calib.optim.steepest_descent.steepest_descent`.
        ``callback`` receives ``f`` estimated as the mean of the gradient
        stencil's evaluations (``f(z) + O(grad_delta**2)``), since leap-frog
        never evaluates ``f`` itself.
    dt : float
        Initial time step (default 0.5).
    delta : float or None
        Maximum step length, scaled units; ``None`` means
        ``criteria.max_step`` or, if that is ``None`` too, 1.
    m : int
        Consecutive non-descent accelerations before the step-3 reset (3).
    delta1 : float
        Time-step growth increment (0.001).
    j : int
        Interference halvings of the velocity before it is zeroed (2).
    reset_mode : {"always", "capped"}
        See step 3.

    Returns
    -------
    OptimResult
        ``x`` is the last point where the gradient was evaluated;
        ``iterations`` is the number of leap-frog moves (step 4), so the
        number of gradient evaluations is ``iterations + 1`` and ``nfev`` is
        ``2N (iterations + 1) + 1`` (the final ``+1`` evaluates ``fun`` at
        ``x``).

    Stops (``converged=True``) when ``|a+| <= grad_tol`` or when a move
    (other than the restart from rest after step 8 zeroed ``v``) is shorter
    than ``criteria.min_step``; (``converged=False``) after ``max_iter``
    moves, a non-finite gradient or a callback request.

    Based on: thesis §2.6.4 / Appendix A; Snyman LFOP1(b) [43];
    ``shared/notes/leapfrog.md``; criteria of §6.2.
    """
    check_no_options(METHOD, unknown)
    timer = Timer()
    x0 = as_vector(x0)
    crit = resolve_criteria(criteria)
    if reset_mode not in RESET_MODES:
        fail("leapfrog reset_mode", "one of " + ", ".join(repr(r) for r in RESET_MODES),
             reset_mode)
    dt = _positive(dt, "leapfrog dt")
    if delta is None:
        delta = crit.max_step if crit.max_step is not None else 1.0
    delta = _positive(delta, "leapfrog delta")
    m = _nonneg_int(m, "leapfrog m")
    j = _nonneg_int(j, "leapfrog j")
    delta1 = float(delta1)
    if not math.isfinite(delta1) or delta1 < 0:
        fail("leapfrog delta1", "a finite number >= 0", delta1)
    problem = ScaledProblem(fun, as_scale(scale, x0.size), residuals if fun is None else None)
    eps = crit.grad_tol

    def finish(z, k, converged, message):
        return make_result(problem, z, problem.f(z), k, timer, converged, message, METHOD)

    # Step 1.
    z = problem.z(x0)
    g, _ = central_gradient(problem.f, z, crit.grad_delta)
    a = -g
    anorm = float(np.linalg.norm(a))
    if anorm <= eps:
        return finish(z, 0, True, f"gradient norm {anorm:.3g} <= grad_tol")
    if not math.isfinite(anorm):
        return finish(z, 0, False, "gradient is not finite")
    v = a * (dt / 2.0)
    z_prev, v_prev = z.copy(), v.copy()
    i = 0
    s = 0
    p = 1.0
    k = 0
    from_midpoint = False
    restart_move = False
    while True:
        if not from_midpoint:
            # Step 2.
            vnorm = float(np.linalg.norm(v))
            capped = vnorm * dt >= delta
            if capped:
                v = v * (delta / (dt * vnorm))
            else:
                p = p + delta1
                dt = p * dt
            # Step 3.
            if s >= m and (reset_mode == "always" or capped):
                dt = dt / 2.0
                z = (z + z_prev) / 2.0
                v = (v + v_prev) / 4.0
                s = 0
        if k >= crit.max_iter:
            return finish(z_plus if k else z, k, False, f"max_iter ({crit.max_iter}) reached")
        # Step 4.
        step = v * dt
        z_plus = z + step
        g, f_est = central_gradient(problem.f, z_plus, crit.grad_delta)
        a_plus = -g
        v_plus = v + a_plus * dt
        k += 1
        # Step 5.
        if float(np.dot(a_plus, a)) > 0:
            s = 0
        else:
            s += 1
            p = 1.0
        # Step 6.
        anorm = float(np.linalg.norm(a_plus))
        if anorm <= eps:
            return finish(z_plus, k, True, f"gradient norm {anorm:.3g} <= grad_tol")
        if not math.isfinite(anorm):
            return finish(z_plus, k, False, "gradient is not finite")
        step_len = float(np.linalg.norm(step))
        if not restart_move and step_len < crit.min_step:
            return finish(z_plus, k, True, f"step {step_len:.3g} < min_step")
        if call_callback(callback, k, problem.x(z_plus), f_est):
            return finish(z_plus, k, False, "stopped by callback")
        # Step 7.
        if float(np.linalg.norm(v_plus)) > float(np.linalg.norm(v)):
            i = 0
            z_prev, v_prev = z, v
            z, v, a = z_plus, v_plus, a_plus
            from_midpoint = False
            restart_move = False
        else:
            # Step 8.
            z = (z_plus + z) / 2.0
            i += 1
            if i <= j:
                v = (v_plus + v) / 4.0
                restart_move = False
            else:
                v = np.zeros_like(v)
                j = 1
                restart_move = True
            from_midpoint = True

"""Generic numerical optimisers (no lens knowledge).

Every method minimises a scalar objective ``fun(x) -> float`` of a 1-D
parameter vector ``x`` of shape ``(N,)`` (or, for ``least-squares`` and the
residual mode of ``levenberg-marquardt``, a residual vector
``residuals(x) -> (M,)``), in scaled variables ``z = x / scale`` (thesis
§4.2, Table 4.3), with numerical derivatives only.

Methods (:data:`METHODS`):

* ``"steepest-descent"`` - Eq 2-3 with Powell's line search (§2.6.1);
* ``"levenberg-marquardt"`` - Eq 2-4 / Eq 2-5, damping x10 / /10, abort
  above 1e300 (§2.6.2, §4.2);
* ``"fletcher-reeves"`` - Eq 2-6, restart every N+1 iterations (§2.6.3);
* ``"leapfrog"`` - Snyman's LFOP1(b) (§2.6.4, Appendix A);
* ``"least-squares"`` - ``scipy.optimize.least_squares`` (trf), a modern
  reference.
"""
from __future__ import annotations

from typing import Callable, Optional

from unbend._validate import fail

from .common import Criteria, OptimResult
from .fletcher_reeves import fletcher_reeves
from .leapfrog import leapfrog
from .levenberg_marquardt import levenberg_marquardt
from .scipy_ls import least_squares
from .steepest_descent import steepest_descent

__all__ = ["OptimResult", "Criteria", "minimize", "METHODS"]

#: Method name -> function ``fn(fun, x0, scale=None, criteria=None,
#: callback=None, residuals=None, **method_options) -> OptimResult``.
METHODS: dict[str, Callable[..., OptimResult]] = {
    "steepest-descent": steepest_descent,
    "levenberg-marquardt": levenberg_marquardt,
    "fletcher-reeves": fletcher_reeves,
    "leapfrog": leapfrog,
    "least-squares": least_squares,
}


def minimize(fun: Optional[Callable], x0, method: str = "leapfrog", scale=None,
             criteria: Optional[Criteria] = None, residuals: Optional[Callable] = None,
             callback: Optional[Callable] = None, **options) -> OptimResult:
    """Minimise ``fun`` from ``x0`` with the named method.

    Parameters
    ----------
    fun : callable ``fun(x) -> float`` or None
        Objective of the unscaled parameters ``x`` (shape ``(N,)``).  May be
        ``None`` when ``residuals`` is given (objective ``sum(r**2)``).
    x0 : array_like, shape (N,)
        Start, unscaled.
    method : str
        A key of :data:`METHODS` (default ``"leapfrog"``, the method of
        thesis §6.2).
    scale : array_like, shape (N,), scalar or None
        ``x = z * scale`` (Table 4.3; e.g. 1e-6 for K1); ``None`` means ones.
        Steps, gradients and tolerances are in scaled units.
    criteria : Criteria or None
        ``None`` means :meth:`Criteria.thesis_4_2`.
    residuals : callable ``residuals(x) -> array (M,)`` or None
        Required by ``"least-squares"``; selects Eq 2-4 in
        ``"levenberg-marquardt"``; ignored by the others unless ``fun`` is
        None.
    callback : callable ``callback(iteration, x, f) -> bool`` or None
        Progress hook (unscaled ``x``); returning True stops the run.
    **options
        Method-specific options (e.g. leap-frog ``reset_mode``, ``dt``;
        Levenberg-Marquardt ``lambda0``, ``hess_delta``; SciPy keywords
        for ``"least-squares"``).

    Returns
    -------
    OptimResult

    Raises
    ------
    ValueError
        For an unknown ``method`` (the message names the valid ones) or bad
        arguments.

    Based on: thesis §2.6 (the four methods), §4.2 (scaling, criteria,
    central differences), §6.2 (leap-frog criteria).
    """
    if not isinstance(method, str) or method not in METHODS:
        fail("method", "one of " + ", ".join(repr(name) for name in METHODS), method)
    return METHODS[method](fun, x0, scale=scale, criteria=criteria, callback=callback,
                           residuals=residuals, **options)

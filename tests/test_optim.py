"""Tests of the generic optimisers, unbend.calib.optim (thesis §2.6, §4.2, §6.2)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unbend.calib.optim import METHODS, Criteria, OptimResult, minimize
from unbend.calib.optim.common import (central_gradient, central_hessian, central_jacobian,
                                       powell_line_search)
from unbend.calib.optim.leapfrog import DEFAULT_RESET_MODE, RESET_MODES, leapfrog
from unbend.calib.optim.levenberg_marquardt import levenberg_marquardt

ALL = list(METHODS)


# --------------------------------------------------------------------------
# Test problems (each with a residual form so least-squares / LM-residual
# can run on it: fun(x) == sum(residuals(x)**2)).
# --------------------------------------------------------------------------
def rosenbrock(x):
    return 100.0 * (x[1] - x[0] ** 2) ** 2 + (1.0 - x[0]) ** 2


def rosenbrock_res(x):
    return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


ROSEN_X0 = np.array([-1.2, 1.0])


def _quadratic():
    """Rotated quadratic, Hessian eigenvalues 2, 20, 200, 2000 (condition 1000)."""
    rng = np.random.default_rng(7)
    q, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    r = np.diag(np.sqrt([1.0, 10.0, 100.0, 1000.0])) @ q.T
    c = np.array([0.3, -0.7, 1.1, 0.45])

    def res(x):
        return r @ (np.asarray(x) - c)

    def fun(x):
        e = res(x)
        return float(e @ e)

    return fun, res, c, np.array([-1.2, 0.8, 0.1, 2.3])


QUAD_FUN, QUAD_RES, QUAD_MIN, QUAD_X0 = _quadratic()

# Steepest descent zig-zags (§2.6.1): it needs more than §4.2's 1000 iterations
# on these problems (measured: ~3900 on the quadratic, ~10900 on Rosenbrock).
MAX_ITER = {"steepest-descent": 20000}


def _criteria(method, **kw):
    return Criteria.thesis_4_2(max_iter=MAX_ITER.get(method, 1000), **kw)


def _run(method, fun, res, x0, **kw):
    return minimize(fun, x0, method=method, residuals=res if method == "least-squares" else None,
                    criteria=kw.pop("criteria", _criteria(method)), **kw)


# --------------------------------------------------------------------------
# Convergence
# --------------------------------------------------------------------------
@pytest.mark.parametrize("method", ALL)
def test_ill_conditioned_quadratic(method):
    r = _run(method, QUAD_FUN, QUAD_RES, QUAD_X0)
    assert r.converged, r.message
    # |g| <= 1e-6 and smallest Hessian eigenvalue 2 bound |x - x*| by 5e-7.
    np.testing.assert_allclose(r.x, QUAD_MIN, rtol=0, atol=1e-5)
    assert r.fun < 1e-10
    assert r.method == method


@pytest.mark.parametrize("method", ALL)
def test_rosenbrock(method):
    r = _run(method, rosenbrock, rosenbrock_res, ROSEN_X0)
    assert r.converged, r.message
    # Gradient norm 1e-6 at the minimum (Hessian eigenvalues ~0.4 and ~1000).
    np.testing.assert_allclose(r.x, [1.0, 1.0], rtol=0, atol=1e-5)
    assert r.fun < 1e-10


def test_levenberg_marquardt_residual_mode_rosenbrock():
    r = levenberg_marquardt(rosenbrock, ROSEN_X0, residuals=rosenbrock_res)
    assert r.converged, r.message
    np.testing.assert_allclose(r.x, [1.0, 1.0], rtol=0, atol=1e-6)
    # fun is reported from the user's objective.
    assert r.fun == pytest.approx(rosenbrock(r.x), abs=1e-20)


# Measured here (grad_tol 1e-6, grad_delta 1e-8, dt 0.5, delta 1, m 3,
# delta1 0.001, j 2, central-difference gradients): "always" 276 gradient
# evaluations (275 moves, nfev 1105), "capped" 427 (426 moves, nfev 1709).
# The note quotes ~186 and ~446 without saying which mode is which; the
# counts depend on readings of step 8 it leaves open (see leapfrog.py).
@pytest.mark.parametrize("mode", RESET_MODES)
def test_leapfrog_reset_modes_rosenbrock(mode):
    r = leapfrog(rosenbrock, ROSEN_X0, reset_mode=mode)
    assert r.converged, r.message
    assert "gradient" in r.message
    np.testing.assert_allclose(r.x, [1.0, 1.0], rtol=0, atol=1e-5)
    gradient_evaluations = r.iterations + 1
    assert gradient_evaluations < 1000
    assert r.nfev == 2 * 2 * gradient_evaluations + 1


def test_leapfrog_default_reset_mode_and_bad_mode():
    assert DEFAULT_RESET_MODE == "always"
    with pytest.raises(ValueError, match="capped"):
        leapfrog(rosenbrock, ROSEN_X0, reset_mode="sometimes")


def test_leapfrog_thesis_6_2_max_step():
    # §6.2: max step 0.1 is leap-frog's delta: a capped move is 0.1 long
    # (scaled units).  The first move is capped (|v0| dt = |a0| dt^2 / 2 ~ 29).
    def first_steps(criteria):
        xs = [ROSEN_X0]

        def cb(k, x, f):
            xs.append(x)

        r = leapfrog(rosenbrock, ROSEN_X0, criteria=criteria, callback=cb)
        return r, np.linalg.norm(np.diff(np.array(xs), axis=0), axis=1)

    r, steps = first_steps(Criteria.thesis_6_2(2))
    assert r.converged, r.message
    np.testing.assert_allclose(r.x, [1.0, 1.0], rtol=0, atol=1e-4)
    assert steps[0] == pytest.approx(0.1, rel=1e-12)
    # Between evaluated points the step-3/step-8 midpoint jumps add to a move.
    assert steps.max() <= 0.2
    _, steps = first_steps(Criteria.thesis_4_2())
    assert steps[0] == pytest.approx(1.0, rel=1e-12)  # default delta = 1


# --------------------------------------------------------------------------
# Scaling (Table 4.3)
# --------------------------------------------------------------------------
SCALE = np.array([1e-6, 1e2])
TRUTH = np.array([3.2e-6, 123.4])


def scaled_fun(x):
    z = (np.asarray(x) - TRUTH) / SCALE
    return float(z[0] ** 2 + 10.0 * z[1] ** 2 + 0.1 * z[0] ** 4)


def scaled_res(x):
    z = (np.asarray(x) - TRUTH) / SCALE
    return np.array([z[0], math.sqrt(10.0) * z[1], math.sqrt(0.1) * z[0] ** 2])


@pytest.mark.parametrize("method", ALL)
def test_scaling(method):
    x0 = np.array([0.0, 100.0])
    r = minimize(scaled_fun, x0, method=method, scale=SCALE, criteria=_criteria(method),
                 residuals=scaled_res if method == "least-squares" else None)
    assert r.converged, r.message
    # Result in unscaled units: within 1e-5 scale units of the truth.
    assert np.all(np.abs(r.x - TRUTH) <= 1e-5 * SCALE), (r.x - TRUTH) / SCALE
    assert 3e-6 < r.x[0] < 3.4e-6 and 123 < r.x[1] < 124


def test_scaling_matters_for_steepest_descent():
    # Unscaled, a 1e-8 step in the 1e-6 parameter is 0.01 scale units and the
    # gradient is ~1e12 times larger in it: the run stops far from the truth.
    r = minimize(scaled_fun, [0.0, 100.0], method="steepest-descent")
    assert np.max(np.abs((r.x - TRUTH) / SCALE)) > 1e-2


# --------------------------------------------------------------------------
# Levenberg-Marquardt damping abort (§4.2)
# --------------------------------------------------------------------------
def test_levenberg_marquardt_aborts_when_damping_explodes():
    # A kink at c that rises in every direction, with different slopes on
    # each side: the central gradient is 1 (not 0) per coordinate, yet no
    # step decreases f, so lambda grows x10 per rejection past 1e300.
    c = np.array([0.37, -1.15])

    def kink(x):
        t = np.asarray(x) - c
        return float(np.sum(2.0 * np.abs(t) + t) + 1.5)

    r = levenberg_marquardt(kink, c.copy())
    assert not r.converged
    assert "damping" in r.message and "1e+300" in r.message
    assert r.iterations == 0
    np.testing.assert_array_equal(r.x, c)
    assert r.fun == 1.5
    # 1 + Hessian (2N^2 = 8) + gradient (2N = 4) + one trial per lambda
    # value 1e-3, 1e-2, ... up to 1e300 (about 304; counted as the code
    # multiplies, since rounding decides whether the last one exceeds 1e300).
    trials, lam = 0, 1e-3
    while True:
        trials += 1
        lam *= 10.0
        if lam > 1e300:
            break
    assert 303 <= trials <= 304
    assert r.nfev == 1 + 8 + 4 + trials


# --------------------------------------------------------------------------
# nfev is exact
# --------------------------------------------------------------------------
class Counter:
    def __init__(self, fun):
        self.fun = fun
        self.n = 0

    def __call__(self, x):
        self.n += 1
        return self.fun(x)


def _bowl(x):
    x = np.asarray(x)
    return float(np.sum((x - np.array([0.3, -0.45])) ** 2 * np.array([1.0, 3.0])))


def _bowl_res(x):
    x = np.asarray(x)
    return (x - np.array([0.3, -0.45])) * np.sqrt([1.0, 3.0])


@pytest.mark.parametrize("method", ALL)
def test_nfev_counts_every_call(method):
    f = Counter(_bowl)
    res = Counter(_bowl_res)
    r = minimize(f, [1.1, 0.7], method=method, criteria=_criteria(method),
                 residuals=res if method in ("least-squares", "levenberg-marquardt") else None)
    assert r.converged, r.message
    assert r.nfev == f.n + res.n
    assert r.nfev > 0


def test_nfev_exact_steepest_descent_1d():
    # f(x0) (1) + gradient (2) + line search f(1), f(0.5) and the turning
    # point 0.3 (3) + gradient at 0.3, which is ~0 (2) = 8.
    f = Counter(lambda x: (x[0] - 0.3) ** 2)
    r = minimize(f, [0.0], method="steepest-descent")
    assert r.converged
    assert r.iterations == 1
    assert r.nfev == f.n == 8
    assert r.x[0] == pytest.approx(0.3, abs=1e-12)


def test_nfev_exact_at_the_minimum():
    c = np.array([0.3, -0.45])
    f = lambda x: float(np.sum((np.asarray(x) - c) ** 2))  # noqa: E731
    n = 2
    # f(x0) + central gradient.
    assert minimize(f, c, method="steepest-descent").nfev == 1 + 2 * n
    assert minimize(f, c, method="fletcher-reeves").nfev == 1 + 2 * n
    # Gradient at x0, then fun at the result.
    r = minimize(f, c, method="leapfrog")
    assert (r.iterations, r.nfev) == (0, 2 * n + 1)
    # f(x0) + Hessian diagonal and upper triangle + gradient (own step).
    r = minimize(f, c, method="levenberg-marquardt")
    assert (r.iterations, r.nfev) == (0, 1 + 2 * n + 2 * n * (n - 1) + 2 * n)
    # Sharing the stencil when hess_delta == grad_delta saves the 2N.
    r = minimize(f, c, method="levenberg-marquardt", hess_delta=None)
    assert r.nfev == 1 + 2 * n * n


# --------------------------------------------------------------------------
# Criteria presets
# --------------------------------------------------------------------------
def test_criteria_thesis_4_2():
    c = Criteria.thesis_4_2()
    assert (c.max_iter, c.min_step, c.grad_tol, c.grad_delta) == (1000, 1e-12, 1e-6, 1e-8)
    assert c.max_step is None
    assert Criteria() == c
    assert Criteria.thesis_4_2(max_iter=5).max_iter == 5


def test_criteria_thesis_6_2():
    c = Criteria.thesis_6_2(9)
    assert (c.max_iter, c.max_step, c.min_step, c.grad_delta) == (10000, 0.1, 1e-8, 1e-8)
    assert c.grad_tol == pytest.approx(3e-6, rel=1e-15)
    assert Criteria.thesis_6_2(4, grad_tol=1e-3, max_step=0.5).grad_tol == 1e-3
    with pytest.raises(ValueError):
        Criteria.thesis_6_2(0)


@pytest.mark.parametrize("field,value", [("max_iter", -1), ("min_step", -1.0),
                                          ("grad_tol", float("nan")), ("grad_delta", 0.0),
                                          ("max_step", 0.0), ("max_iter", 2.5)])
def test_criteria_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        Criteria(**{field: value})


# --------------------------------------------------------------------------
# Dispatch and argument errors
# --------------------------------------------------------------------------
def test_methods_names():
    assert set(METHODS) == {"steepest-descent", "levenberg-marquardt", "fletcher-reeves",
                            "leapfrog", "least-squares"}


@pytest.mark.parametrize("method", ALL)
def test_minimize_dispatches(method):
    r = minimize(_bowl, [1.1, 0.7], method=method, residuals=_bowl_res,
                 criteria=_criteria(method))
    assert isinstance(r, OptimResult)
    assert r.method == method
    assert r.converged
    assert r.x.shape == (2,) and r.x.dtype == np.float64


def test_minimize_default_is_leapfrog():
    assert minimize(_bowl, [1.1, 0.7]).method == "leapfrog"


def test_minimize_rejects_unknown_method():
    with pytest.raises(ValueError) as err:
        minimize(_bowl, [1.1, 0.7], method="nelder-mead")
    for name in ALL:
        assert repr(name) in str(err.value)
    assert "nelder-mead" in str(err.value)


def test_least_squares_requires_residuals():
    with pytest.raises(ValueError, match="residuals"):
        minimize(_bowl, [1.1, 0.7], method="least-squares")


def test_least_squares_counts_jacobian_calls():
    res = Counter(_bowl_res)
    r = minimize(None, [1.1, 0.7], method="least-squares", residuals=res)
    assert r.converged
    # SciPy's own nfev (our `iterations`) leaves the Jacobian's calls out.
    assert r.nfev == res.n > r.iterations
    assert r.fun == pytest.approx(0.0, abs=1e-20)


@pytest.mark.parametrize("bad", [[], [[1.0, 2.0]], [1.0, float("nan")], "ab"])
def test_bad_x0(bad):
    with pytest.raises(ValueError, match="x0"):
        minimize(_bowl, bad, method="steepest-descent")


@pytest.mark.parametrize("bad", [[1.0], [1.0, 0.0], [1.0, -2.0], [1.0, float("inf")]])
def test_bad_scale(bad):
    with pytest.raises(ValueError, match="scale"):
        minimize(_bowl, [1.1, 0.7], method="leapfrog", scale=bad)


@pytest.mark.parametrize("method", [m for m in ALL if m != "least-squares"])
def test_unknown_option_rejected(method):
    with pytest.raises(ValueError, match="bogus"):
        minimize(_bowl, [1.1, 0.7], method=method, residuals=_bowl_res, bogus=1)


def test_least_squares_passes_scipy_options_and_guards_its_own():
    r = minimize(None, [1.1, 0.7], method="least-squares", residuals=_bowl_res, loss="soft_l1")
    assert r.converged
    np.testing.assert_allclose(r.x, [0.3, -0.45], atol=1e-8)
    with pytest.raises(ValueError, match="x_scale"):
        minimize(None, [1.1, 0.7], method="least-squares", residuals=_bowl_res, x_scale=2.0)


# --------------------------------------------------------------------------
# Callback, max_iter, result serialisation
# --------------------------------------------------------------------------
@pytest.mark.parametrize("method", ALL)
def test_callback_can_stop(method):
    seen = []

    def cb(k, x, f):
        seen.append((k, x.copy(), f))
        return k >= 2

    r = minimize(rosenbrock, ROSEN_X0, method=method, callback=cb, residuals=rosenbrock_res)
    assert not r.converged
    assert r.message == "stopped by callback"
    assert [k for k, _, _ in seen] == [1, 2]
    assert all(np.all(np.isfinite(x)) and math.isfinite(f) for _, x, f in seen)


@pytest.mark.parametrize("method", [m for m in ALL if m != "least-squares"])
def test_max_iter(method):
    r = minimize(rosenbrock, ROSEN_X0, method=method, criteria=Criteria(max_iter=3))
    assert not r.converged
    assert r.iterations == 3
    assert "max_iter" in r.message


def test_to_dict_is_json():
    r = minimize(_bowl, [1.1, 0.7], method="fletcher-reeves")
    d = r.to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["method"] == "fletcher-reeves"
    assert back["x"] == pytest.approx(list(r.x))
    assert set(back) == {"x", "fun", "iterations", "nfev", "wall_time", "converged",
                         "message", "method"}
    r.fun = float("nan")
    assert r.to_dict()["fun"] is None


# --------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------
def test_central_derivatives():
    f = lambda z: float(np.sin(z[0]) * z[1] ** 3 + 0.5 * z[0] * z[1])  # noqa: E731
    z = np.array([0.37, -1.21])
    g, fmid = central_gradient(f, z, 1e-6)
    exact = [np.cos(z[0]) * z[1] ** 3 + 0.5 * z[1], 3 * np.sin(z[0]) * z[1] ** 2 + 0.5 * z[0]]
    np.testing.assert_allclose(g, exact, rtol=1e-8)
    assert fmid == pytest.approx(f(z), rel=1e-10)
    H, g2 = central_hessian(f, z, f(z), 1e-4, 1e-6)
    Hx = [[-np.sin(z[0]) * z[1] ** 3, 3 * np.cos(z[0]) * z[1] ** 2 + 0.5],
          [3 * np.cos(z[0]) * z[1] ** 2 + 0.5, 6 * np.sin(z[0]) * z[1]]]
    np.testing.assert_allclose(H, Hx, rtol=1e-6)
    assert np.array_equal(H, H.T)
    np.testing.assert_allclose(g2, exact, rtol=1e-8)
    J = central_jacobian(lambda w: np.array([w[0] * w[1], w[1] ** 2, 1.0]), z, 1e-6)
    np.testing.assert_allclose(J, [[z[1], z[0]], [0, 2 * z[1]], [0, 0]], atol=1e-9)


def test_line_search_exact_on_quadratic():
    f = Counter(lambda z: float((z[0] - 0.23) ** 2 + 4 * (z[1] + 0.11) ** 2))
    z0 = np.array([0.0, 0.0])
    d = np.array([0.23, -0.44])  # line through z0 in direction d
    ls = powell_line_search(f, z0, f(z0), d, 1.0, 1e-12)
    dn = d / np.linalg.norm(d)
    # Exact minimiser of the quadratic along the line.
    a = np.array([1.0, 4.0])
    t_exact = float(np.sum(a * dn * (np.array([0.23, -0.11]) - z0)) / np.sum(a * dn ** 2))
    assert ls.success
    assert ls.alpha == pytest.approx(t_exact, rel=1e-12)
    # f(z0); f(1); f(1/2), not lower than f(z0) (t_exact ~ 0.15); f(1/4);
    # f(turning point).
    assert f.n == 5


def test_line_search_concave_takes_best_point():
    f = lambda z: float(-z[0] ** 2)  # noqa: E731
    ls = powell_line_search(f, np.array([0.1]), f([0.1]), np.array([1.0]), 1.0, 1e-12)
    assert ls.success and ls.alpha == 1.0 and ls.f == pytest.approx(-1.21)


def test_line_search_uphill_fails():
    f = Counter(lambda z: float(z[0]))
    ls = powell_line_search(f, np.array([0.0]), 0.0, np.array([1.0]), 1.0, 1e-3)
    assert not ls.success and ls.alpha == 0.0 and ls.f == 0.0
    # 1, 1/2, 1/4, ..., 1/512 (>= 1e-3): ten evaluations.
    assert f.n == 10


@settings(max_examples=60, deadline=None)
@given(st.floats(0.05, 50.0), st.floats(-3.0, 3.0), st.floats(-2.0, 2.0),
       st.floats(0.01, 5.0))
def test_line_search_never_increases(curv, center, z0, max_step):
    f = lambda z: float(curv * (z[0] - center) ** 2 + 0.3 * np.sin(5 * z[0]))  # noqa: E731
    z = np.array([z0])
    f0 = f(z)
    ls = powell_line_search(f, z, f0, np.array([-1.0 if z0 > center else 1.0]), max_step,
                            1e-12)
    if ls.success:
        assert ls.f < f0
        assert 0 < ls.alpha <= max_step
        assert ls.f == f(ls.z)
    else:
        assert ls.alpha == 0.0 and ls.f == f0

"""Tests of unbend.calib.model: Eq 6-1 (Eq 2-1 with a radial gain), its
Jacobian, the angular gains Eq 6-3..6-6, normalisation and model names
(thesis Table 4.2).

Pixel convention: pixel centres at integer coordinates; all test points are
random and fractional (never integer-only).
"""
import math

import numpy as np
import pytest

from unbend.calib.model import GAIN_KINDS, GAIN_PARAMS, BrownModel, Gain, ModelSpec, parse_model_name

TWO_PI = 2.0 * math.pi
W, H = 640, 480
L = 0.5 * math.hypot(W, H)  # half-diagonal, 400 px

# Gains with non-trivial parameters (the thesis' Fig 6.3-6.5 examples where given).
GAINS = {
    "none": Gain("none"),
    "conic": Gain("conic", {"b": 0.93, "alpha": 0.4}),
    "zero-order": Gain("zero-order", {"a": 0.05, "b": 1.0, "alpha": math.pi / 2}),     # Fig 6.3
    "first-order": Gain("first-order", {"a": 0.02, "b": 2.5, "c": 0.98, "alpha": -0.7}),
    "sine": Gain("sine", {"a": 0.2, "b": 1.0, "alpha": 1.0}),                         # Fig 6.5
}


def _k(*normalised):
    """Pixel-unit radial coefficients from normalised ones: K_i = k_i / L^2i."""
    return tuple(k / L ** (2 * (i + 1)) for i, k in enumerate(normalised))


def _p(p1, p2, *hi):
    """Pixel-unit tangential coefficients: P1, P2 in px^-1, P_j in px^-2(j-2)."""
    return (p1 / L, p2 / L) + tuple(p / L ** (2 * (j + 1)) for j, p in enumerate(hi))


# Model shapes of thesis Table 4.2 (and R3P3 without DC), in pixel units.
SHAPES = {
    "R": dict(centre=(321.37, 238.91), radial=_k(0.08)),
    "RDC": dict(centre=(287.23, 262.71), radial=_k(-0.06)),  # off-centre distortion centre
    "R3P2": dict(centre=(318.4, 243.6), radial=_k(0.09, -0.02, 0.01), tangential=_p(3e-3, -2e-3)),
    "R3P3": dict(centre=(325.1, 236.2), radial=_k(0.07, 0.015, -0.005),
                 tangential=_p(2e-3, 4e-3, 0.3)),
    "R5": dict(centre=(319.8, 240.3), radial=_k(0.1, -0.03, 0.02, -0.01, 0.004)),
}


def _points(rng, n, centre, gain, r_min=20.0):
    """Random fractional points in the frame, at least ``r_min`` px from the
    centre (the angular derivative grows as 1/r) and at least 0.01 rad from
    the gain's wrap angle (where zero/first-order gains have a kink)."""
    x = rng.uniform(0.0, W - 1.0, 4 * n)
    y = rng.uniform(0.0, H - 1.0, 4 * n)
    dx, dy = x - centre[0], y - centre[1]
    keep = np.hypot(dx, dy) > r_min
    if gain.kind != "none":
        t = np.mod(np.arctan2(dy, dx) - gain.params["alpha"], TWO_PI)
        keep &= (t > 0.01) & (t < TWO_PI - 0.01)
    return x[keep][:n], y[keep][:n]


@pytest.mark.parametrize("gain", GAIN_KINDS)
@pytest.mark.parametrize("shape", list(SHAPES))
def test_jacobian_matches_central_differences(shape, gain):
    model = BrownModel(gain=GAINS[gain], **SHAPES[shape])
    rng = np.random.default_rng(abs(hash((shape, gain))) % 2**32)
    x, y = _points(rng, 200, model.centre, model.gain)
    J = model.jacobian(x, y)
    assert J.shape == x.shape + (2, 2)
    # Central differences with h = 1e-3 px.  Error budget per entry:
    # truncation h^2/6 |d3 x'/dx3| -- the displacement is at most ~0.1 L and
    # varies on a scale of >= r_min = 20 px (the gain's 1/r angular
    # dependence), so <= 1e-6 * 40 / 20^3 / 6 ~ 1e-9; round-off
    # eps |x'| / h ~ 2.2e-16 * 700 / 1e-3 ~ 1.6e-10 (measured worst: 8e-11).
    # J is O(1), so a tolerance of 1e-8 relative to max(|J|, 1) has a >= 5x
    # margin over the budget while any wrong or missing term (each is
    # >= 1e-3 here) fails by five orders of magnitude.
    h = 1e-3
    fd = np.empty_like(J)
    xp, yp = model.apply(x + h, y)
    xm, ym = model.apply(x - h, y)
    fd[..., 0, 0], fd[..., 1, 0] = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
    xp, yp = model.apply(x, y + h)
    xm, ym = model.apply(x, y - h)
    fd[..., 0, 1], fd[..., 1, 1] = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
    err = np.abs(J - fd) / np.maximum(np.abs(J), 1.0)
    assert err.max() < 1e-8, (shape, gain, err.max())
    # The Jacobian departs from the identity: the test has teeth.
    assert np.abs(J - np.eye(2)).max() > 1e-2
    # apply_with_jacobian returns the same positions as apply (the products
    # are associated differently, so equal up to float64 round-off)
    ax, ay, _ = model.apply_with_jacobian(x, y)
    bx, by = model.apply(x, y)
    np.testing.assert_allclose(ax, bx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ay, by, rtol=0, atol=1e-12)


def test_jacobian_at_the_centre_is_identity_plus_tangential():
    # r = 0 (theta undefined): the gain term vanishes and J is finite.
    m = BrownModel((100.25, 80.75), _k(0.1), (0.0, 0.0), GAINS["conic"])
    J = m.jacobian(100.25, 80.75)
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, np.eye(2), atol=0)


@pytest.mark.parametrize("kind", GAIN_KINDS)
def test_unity_gain_is_one(kind):
    g = Gain.unity(kind)
    assert g.is_unity
    theta = np.random.default_rng(1).uniform(-math.pi, math.pi, 1000)
    f, df = g.evaluate(theta)
    # conic: sqrt(cos^2 + sin^2) is 1 up to one rounding; the others exactly
    np.testing.assert_allclose(f, 1.0, rtol=0, atol=4e-16 if kind == "conic" else 0)
    np.testing.assert_allclose(df, 0.0, rtol=0, atol=4e-16 if kind == "conic" else 0)
    # and a model with a unity gain equals the model without a gain
    x = np.random.default_rng(2).uniform(0, W - 1, 50) + 0.37
    y = np.random.default_rng(3).uniform(0, H - 1, 50) + 0.61
    a = BrownModel((320.5, 240.5), _k(0.1, 0.01), _p(1e-3, 2e-3), g).apply(x, y)
    b = BrownModel((320.5, 240.5), _k(0.1, 0.01), _p(1e-3, 2e-3)).apply(x, y)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", [k for k in GAIN_KINDS if k != "none"])
def test_non_unity_gain_is_not_unity(kind):
    params = dict(GAINS[kind].params)
    assert not GAINS[kind].is_unity
    assert Gain(kind, params).vector().size == len(GAIN_PARAMS[kind])


# Hand-computed values of Eq 6-3..6-6.  theta is what atan2 returns, in
# (-pi, pi]; t = (theta - alpha) wrapped to [0, 2 pi).  Each case is chosen
# so that theta - alpha < 0: without the wrap the value would differ.
#   theta = -pi/2, alpha = pi/4  ->  theta - alpha = -3pi/4, t = 5pi/4
#   theta = -pi/3, alpha = pi/2  ->  t = 7pi/6 ; theta = 0.5, alpha = 1 -> t = 2pi - 0.5
HAND = [
    # conic (Eq 6-3): f = sqrt(cos^2 t + b^2 sin^2 t).  t = 5pi/4: cos^2 = sin^2 = 1/2,
    # b = 0.5 -> sqrt(1/2 + 1/8) = sqrt(0.625)
    ("conic", {"b": 0.5, "alpha": math.pi / 4}, -math.pi / 2, math.sqrt(0.625)),
    # conic at t = pi/3 (no wrap): cos^2 = 1/4, sin^2 = 3/4, b = 0.8 -> sqrt(0.25 + 0.48)
    ("conic", {"b": 0.8, "alpha": math.pi / 6}, math.pi / 2, math.sqrt(0.73)),
    # zero-order (Eq 6-4): f = a (t^2 - 2 pi t) + b, Fig 6.3 parameters a = 0.05, b = 1,
    # alpha = pi/2; t = 7pi/6: t^2 - 2 pi t = 49pi^2/36 - 84pi^2/36 = -35pi^2/36
    ("zero-order", {"a": 0.05, "b": 1.0, "alpha": math.pi / 2}, -math.pi / 3,
     1.0 - 0.05 * 35.0 * math.pi ** 2 / 36.0),
    # first-order (Eq 6-5): f = a t (t - b)(t - 2pi) + c, Fig 6.4 parameters a = 0.05,
    # b = pi, c = 1, alpha = pi/4; t = 5pi/4: t(t - pi)(t - 2pi) = (5pi/4)(pi/4)(-3pi/4)
    ("first-order", {"a": 0.05, "b": math.pi, "c": 1.0, "alpha": math.pi / 4}, -math.pi / 2,
     1.0 - 0.05 * 15.0 * math.pi ** 3 / 64.0),
    # sine (Eq 6-6): f = a sin t + b, Fig 6.5 parameters a = 0.2, b = 1, alpha = 1 rad;
    # theta = 0.5 -> t = 2pi - 0.5, sin t = -sin 0.5
    ("sine", {"a": 0.2, "b": 1.0, "alpha": 1.0}, 0.5, 1.0 - 0.2 * math.sin(0.5)),
    # sine, t = 5pi/4: sin = -sqrt(2)/2
    ("sine", {"a": 0.3, "b": 0.9, "alpha": math.pi / 4}, -math.pi / 2, 0.9 - 0.3 * math.sqrt(0.5)),
]


@pytest.mark.parametrize("kind,params,theta,expected", HAND)
def test_gain_matches_thesis_formula(kind, params, theta, expected):
    f, _ = Gain(kind, params).evaluate(np.array([theta]))
    assert f[0] == pytest.approx(expected, rel=1e-14, abs=1e-14)


def test_zero_order_uses_the_wrapped_angle():
    # Without the wrap, t = -3pi/4 gives a (9pi^2/16 + 6pi^2/4) + b = b + 33 a pi^2/16;
    # with it, t = 5pi/4 gives b - 15 a pi^2/16.
    g = Gain("zero-order", {"a": 0.05, "b": 1.0, "alpha": math.pi / 4})
    f, df = g.evaluate(np.array([-math.pi / 2]))
    assert f[0] == pytest.approx(1.0 - 0.05 * 15 * math.pi ** 2 / 16, rel=1e-14)
    assert f[0] != pytest.approx(1.0 + 0.05 * 33 * math.pi ** 2 / 16)
    assert df[0] == pytest.approx(0.05 * (2 * 5 * math.pi / 4 - TWO_PI), rel=1e-14)


@pytest.mark.parametrize("kind,params,theta,expected", HAND)
def test_gain_scales_only_the_radial_part_of_eq_6_1(kind, params, theta, expected):
    # Eq 6-1: x' = x + f(theta) dx (K1 r^2 + ...) + tangential (no gain).
    g = Gain(kind, params)
    c = (300.25, 200.75)
    r = 123.45
    x, y = c[0] + r * math.cos(theta), c[1] + r * math.sin(theta)
    K1, P1, P2 = 3e-7, 2e-6, -1e-6
    dx, dy = x - c[0], y - c[1]
    ox, oy = BrownModel(c, (K1,), (P1, P2), g).displacement(x, y)
    tx = P1 * (r * r + 2 * dx * dx) + 2 * P2 * dx * dy
    ty = 2 * P1 * dx * dy + P2 * (r * r + 2 * dy * dy)
    assert ox == pytest.approx(expected * dx * K1 * r * r + tx, rel=1e-12)
    assert oy == pytest.approx(expected * dy * K1 * r * r + ty, rel=1e-12)


@pytest.mark.parametrize("kind", ["conic", "zero-order", "first-order", "sine"])
def test_gain_is_continuous_at_the_wrap(kind):
    # f(0) = f(2 pi) (thesis §6.1): just either side of theta = alpha.
    params = dict(GAINS[kind].params, alpha=0.83)
    g = Gain(kind, params)
    eps = 1e-9
    f, _ = g.evaluate(np.array([0.83 - eps, 0.83 + eps]))
    assert abs(f[0] - f[1]) < 1e-8
    # and across atan2's branch cut at theta = +-pi nothing happens either
    f, _ = g.evaluate(np.array([math.pi - eps, -math.pi + eps]))
    assert abs(f[0] - f[1]) < 1e-8


@pytest.mark.parametrize("kind,params", [
    ("conic", {"b": 0.7, "alpha": 0.83}),
    ("sine", {"a": 0.2, "b": 1.0, "alpha": 0.83}),
    # first-order: the slope at t = 0 is 2 pi a b, at t = 2 pi it is 2 pi a (2 pi - b):
    # smooth only for b = pi (the thesis' Fig 6.4 value)
    ("first-order", {"a": 0.05, "b": math.pi, "c": 1.0, "alpha": 0.83}),
])
def test_gain_slope_is_continuous_at_the_wrap(kind, params):
    g = Gain(kind, params)
    _, df = g.evaluate(np.array([0.83 - 1e-9, 0.83 + 1e-9]))
    assert abs(df[0] - df[1]) < 1e-7


def test_zero_order_has_a_kink_at_the_wrap():
    # Documented behaviour (thesis §6.1.3): slope -2 pi a at t = 0+, +2 pi a at t = 2 pi-.
    g = Gain("zero-order", {"a": 0.05, "b": 1.0, "alpha": 0.83})
    _, df = g.evaluate(np.array([0.83 - 1e-9, 0.83 + 1e-9]))
    assert df[0] == pytest.approx(TWO_PI * 0.05, rel=1e-6)
    assert df[1] == pytest.approx(-TWO_PI * 0.05, rel=1e-6)


@pytest.mark.parametrize("kind", ["conic", "first-order", "sine", "zero-order"])
def test_model_is_continuous_across_the_wrap_ray(kind):
    params = dict(GAINS[kind].params, alpha=0.6)
    m = BrownModel((320.5, 240.5), _k(0.1, 0.02), (), Gain(kind, params))
    r = np.array([50.3, 150.7, 310.9])
    a = np.array([0.6 - 1e-10, 0.6 + 1e-10])
    x = 320.5 + r[:, None] * np.cos(a)
    y = 240.5 + r[:, None] * np.sin(a)
    ox, oy = m.apply(x, y)
    assert np.abs(np.diff(ox, axis=1)).max() < 1e-6
    assert np.abs(np.diff(oy, axis=1)).max() < 1e-6


@pytest.mark.parametrize("gain", GAIN_KINDS)
@pytest.mark.parametrize("shape", ["R3P3", "R5", "RDC"])
def test_normalised_gives_the_same_map(shape, gain):
    model = BrownModel(gain=GAINS[gain], **SHAPES[shape])
    n = model.normalised(L)
    assert n.centre == (0.0, 0.0)
    rng = np.random.default_rng(7)
    x = rng.uniform(-50.0, W + 50.0, 500)
    y = rng.uniform(-50.0, H + 50.0, 500)
    cx, cy = model.centre
    ux, uy = n.apply((x - cx) / L, (y - cy) / L)
    ex, ey = model.apply(x, y)
    # float64 round-off only: displacements are <= ~100 px, coordinates <= 700
    np.testing.assert_allclose(cx + L * ux, ex, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cy + L * uy, ey, rtol=0, atol=1e-9)
    # coefficients are O(0.1) after normalisation (the point of it)
    coeffs = np.abs(np.array(n.radial + n.tangential))
    assert coeffs.max() < 1.0


def test_normalised_coefficients_scale_as_documented():
    m = BrownModel((1.5, 2.5), (1e-6, 2e-12, 3e-18), (4e-7, 5e-7, 6e-6, 7e-12))
    n = m.normalised(10.0)
    np.testing.assert_allclose(n.radial, (1e-4, 2e-8, 3e-12), rtol=1e-14)
    np.testing.assert_allclose(n.tangential, (4e-6, 5e-6, 6e-4, 7e-8), rtol=1e-14)


# ------------------------------------------------------------ model names
TABLE_4_2 = {
    "R": (1, 0, False),
    "RDC": (1, 0, True),
    "R2DC": (2, 0, True),
    "R3P2": (3, 2, False),
    "R3P2DC": (3, 2, True),
    "R3P3DC": (3, 3, True),
    "R5": (5, 0, False),
}


@pytest.mark.parametrize("name", list(TABLE_4_2))
def test_parse_table_4_2_names(name):
    spec = parse_model_name(name)
    assert (spec.n_radial, spec.n_tangential, spec.free_centre) == TABLE_4_2[name]
    assert spec.name == name
    assert parse_model_name(spec.name) == spec


@pytest.mark.parametrize("name,expected", [
    ("R4", (4, 0, False)), ("R9P9DC", (9, 9, True)), ("R2P5", (2, 5, False)),
    ("RP2", (1, 2, False)), ("r3p2dc", (3, 2, True)), (" R3P3 ", (3, 3, False)),
    ("R1", (1, 0, False)),
])
def test_parse_general_pattern(name, expected):
    spec = parse_model_name(name)
    assert (spec.n_radial, spec.n_tangential, spec.free_centre) == expected


@pytest.mark.parametrize("name", [
    "P1", "R0", "foo", "", "R3P1", "R3P0", "RP1DC", "R3P2D", "R3P2DCX", "DC", "R-1", "R3 P2",
    "R\u0663",  # an Arabic-Indic digit three: names use ASCII digits only
    "R10",      # more than 9 terms
])
def test_parse_rejects(name):
    with pytest.raises(ValueError) as e:
        parse_model_name(name)
    assert "model" in str(e.value)


@pytest.mark.parametrize("bad", [3, None, b"R3"])
def test_parse_rejects_non_strings(bad):
    with pytest.raises(ValueError):
        parse_model_name(bad)


def test_model_spec_and_identity():
    assert ModelSpec(3, 2, True).name == "R3P2DC"
    with pytest.raises(ValueError):
        ModelSpec(3, 1)
    ident = BrownModel.identity((10.5, 20.5), "R3P3", gain="conic")
    x, y = np.array([1.25, 600.5]), np.array([3.75, 400.25])
    np.testing.assert_array_equal(ident.apply(x, y), (x, y))
    assert ident.spec == ModelSpec(3, 3)


@pytest.mark.parametrize("kw", [
    dict(centre=(1.0,)),
    dict(centre=5.0),
    dict(centre=(1.0, float("nan"))),
    dict(centre=(1.0, 2.0), radial=(float("inf"),)),
    dict(centre=(1.0, 2.0), radial=("0.1",)),
    dict(centre=(1.0, 2.0), radial=(True,)),
    dict(centre=(1.0, 2.0), tangential=(1e-6,)),
    dict(centre=(1.0, 2.0), gain="conic"),
])
def test_model_rejects_bad_fields(kw):
    with pytest.raises(ValueError):
        BrownModel(**kw)


@pytest.mark.parametrize("kind,params", [
    ("bogus", {}), ("conic", {"b": 1.0}), ("conic", {"b": 1.0, "alpha": 0.0, "a": 1.0}),
    ("sine", {"a": float("nan"), "b": 1.0, "alpha": 0.0}), ("none", {"b": 1.0}),
    (["conic"], {}), (None, {}),
])
def test_gain_rejects_bad_parameters(kind, params):
    with pytest.raises(ValueError):
        Gain(kind, params)


@pytest.mark.parametrize("kind", ["bogus", ["conic"], None])
def test_unity_rejects_unknown_kinds(kind):
    with pytest.raises(ValueError):
        Gain.unity(kind)


def test_plain_jacobian_path_equals_the_general_one():
    """apply_with_jacobian_parts takes a shortcut for models without a gain
    and with P1, P2 only; it gives the general expressions' values (the
    general path is forced with an explicit P3 = 0)."""
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-10, 650, 2000), rng.uniform(-10, 490, 2000)
    for radial, tang in [((1e-6, 2e-12, -1e-18), (1e-6, -2e-6)), ((1e-6,), ()), ((), (1e-6, -2e-6)),
                         ((), ())]:
        m = BrownModel((320.3, 241.1), radial, tang)
        general = BrownModel(m.centre, radial, tang + (0.0,) if tang else (0.0, 0.0, 0.0))
        a = m.apply_with_jacobian_parts(x, y)
        b = general.apply_with_jacobian_parts(x, y)
        for u, v in zip(a, b):
            assert u.shape == x.shape and np.allclose(u, v, rtol=1e-14, atol=1e-12)
        fx, fy, J = m.apply_with_jacobian(x, y)
        assert np.array_equal(J[:, 0, 1], a[3]) and np.array_equal(J[:, 1, 0], a[4])

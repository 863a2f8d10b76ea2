"""Tests of unbend.calib.measures (plumb-line measures, Eq 3-1, Eq 3-3, Eq 6-8)."""

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unbend.calib import measures as M

# Default tolerance for float64 geometry on coordinates of a few hundred pixels.
ATOL = 1e-9


def _rot(a):
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _straight_line(rng, n=9, angle=None, length=200.0):
    angle = rng.uniform(0, math.pi) if angle is None else angle
    t = np.sort(rng.uniform(0, length, n))
    p0 = rng.uniform(50.3, 500.7, 2)
    return p0 + t[:, None] * np.array([math.cos(angle), math.sin(angle)])


def _arc(R, half_angle, n, rot=0.0, offset=(0.0, 0.0)):
    th = np.linspace(-half_angle, half_angle, n)
    pts = np.stack([R * np.sin(th), R * np.cos(th)], axis=-1)
    return pts @ _rot(rot).T + np.asarray(offset)


def _bowed_lines(rng, L=20, n=9):
    """Lines with a random bow, as from a distorting lens."""
    out = []
    for _ in range(L):
        ln = _straight_line(rng, n)
        d = ln[-1] - ln[0]
        nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        u = np.linspace(-1, 1, n)
        out.append(ln + rng.uniform(-3, 3) * (1 - u * u)[:, None] * nrm + rng.normal(0, 0.05, (n, 2)))
    return out


# --------------------------------------------------------------------------------------------
# TLS fit and residuals
# --------------------------------------------------------------------------------------------


def test_line_fit_shapes_and_unit_direction():
    rng = np.random.default_rng(1)
    ln = _straight_line(rng, angle=0.3)
    c, d = M.line_fit_tls(ln)
    assert c.shape == (2,) and d.shape == (2,)
    assert np.allclose(c, ln.mean(axis=0))
    assert abs(np.linalg.norm(d) - 1) < 1e-15
    assert np.allclose(d, [math.cos(0.3), math.sin(0.3)], atol=1e-12)
    batch = np.stack([_straight_line(rng) for _ in range(5)])
    cb, db = M.line_fit_tls(batch)
    assert cb.shape == (5, 2) and db.shape == (5, 2)
    r = M.perpendicular_residuals(batch)
    assert r.shape == (5, 9)


@pytest.mark.parametrize("angle", [0.0, 0.4, math.pi / 2, math.pi / 2 + 1e-7, 2.9, math.pi])
def test_straight_lines_give_zero_including_steep_and_vertical(angle):
    rng = np.random.default_rng(2)
    ln = _straight_line(rng, angle=angle)
    r = M.perpendicular_residuals(ln)
    assert r.shape == (9,)
    assert np.abs(r).max() < ATOL
    s = M.straightness([ln])
    assert s["rms"] < ATOL and s["max"] < ATOL
    # direction oriented from the first point towards the last
    _, d = M.line_fit_tls(ln)
    assert np.dot(d, ln[-1] - ln[0]) > 0


def test_vertical_line_exact():
    ln = np.array([[100.25, 10.5], [100.25, 40.75], [100.25, 77.125], [100.25, 90.0]])
    c, d = M.line_fit_tls(ln)
    assert np.allclose(d, [0, 1]) and np.allclose(c, [100.25, ln[:, 1].mean()])
    assert np.all(M.perpendicular_residuals(ln) == 0)


def test_signed_residuals_known_offsets():
    # horizontal line, traversed left to right: normal is (-dy, dx) = (0, 1) (down the image)
    x = np.array([10.5, 20.5, 30.5, 40.5])
    off = np.array([0.25, -0.25, -0.25, 0.25])  # zero mean, uncorrelated with x: TLS line y = 100.3
    ln = np.stack([x, 100.3 + off], -1)
    r = M.perpendicular_residuals(ln)
    assert np.allclose(r, off, atol=1e-12)
    assert np.allclose(M.perpendicular_residuals(ln[::-1]), off[::-1] * -1, atol=1e-12)
    s = M.straightness([ln])
    assert s["rms"] == pytest.approx(0.25, abs=1e-12)
    assert s["max"] == pytest.approx(0.25, abs=1e-12)


def test_circle_arc_gives_sagitta_rms():
    # Points on an arc of radius R, half angle a: by symmetry the TLS line is parallel to the
    # chord, and the residuals are R cos(theta_i) - mean, so the RMS is R * std(cos theta_i).
    R, a, n = 1234.5, 0.05, 2001
    th = np.linspace(-a, a, n)
    arc = _arc(R, a, n, rot=0.7, offset=(311.3, 207.9))
    s = M.straightness([arc])
    assert s["rms"] == pytest.approx(R * np.std(np.cos(th)), rel=1e-9)
    # shallow arc: y = sagitta * (1 - u^2) with u uniform on [-1, 1] has RMS sagitta * 2/(3 sqrt 5)
    sagitta = R * (1 - math.cos(a))
    assert s["rms"] == pytest.approx(sagitta * 2 / (3 * math.sqrt(5)), rel=2e-3)
    # worst residual: the ends (or the middle), sagitta - mean deviation
    assert s["max"] == pytest.approx(np.abs(R * np.cos(th) - R * np.cos(th).mean()).max(), rel=1e-9)


def test_arc_straightness_is_rotation_and_translation_invariant():
    base = M.straightness([_arc(800.0, 0.2, 11)])["rms"]
    for rot in (0.1, 1.3, 2.2, -0.9):
        moved = _arc(800.0, 0.2, 11, rot=rot, offset=(123.4, -56.7))
        assert M.straightness([moved])["rms"] == pytest.approx(base, rel=1e-10)


# --------------------------------------------------------------------------------------------
# straightness: normalisation, dict, ragged lines
# --------------------------------------------------------------------------------------------


def test_length_normalisation_defeats_a_shrinking_model():
    rng = np.random.default_rng(3)
    raw = _bowed_lines(rng)
    centre = np.array([319.5, 239.5])
    shrunk = [centre + 0.5 * (ln - centre) for ln in raw]
    raw_rms = M.straightness(raw)["rms"]
    assert raw_rms > 0.3
    # un-normalised RMS halves ...
    assert M.straightness(shrunk)["rms"] == pytest.approx(0.5 * raw_rms, rel=1e-12)
    # ... the normalised one is unchanged
    s = M.straightness(shrunk, raw)
    assert s["rms"] == pytest.approx(raw_rms, rel=1e-12)
    assert s["max"] == pytest.approx(M.straightness(raw)["max"], rel=1e-12)
    assert M.rms_measure(shrunk, raw) == pytest.approx(raw_rms, rel=1e-12)
    assert M.rms_measure(shrunk, raw_lengths=M.line_lengths(raw)) == pytest.approx(raw_rms, rel=1e-12)
    # magnification does not win either
    grown = [centre + 1.7 * (ln - centre) for ln in raw]
    assert M.straightness(grown, raw)["rms"] == pytest.approx(raw_rms, rel=1e-12)


def test_normalisation_per_line():
    # each line divides by its own length ratio
    a = np.array([[0.0, 0.0], [5.0, 1.0], [10.0, 0.0]])
    b = np.array([[0.0, 0.0], [0.0, 5.0], [0.0, 10.0], [1.5, 15.0], [0.0, 20.0]])
    raw = [a, b]
    cor = [a * 2.0, b * 0.25]
    r_raw = np.concatenate([M.perpendicular_residuals(a), M.perpendicular_residuals(b)])
    r = M.straightness_residuals(cor, raw)
    assert np.allclose(r, r_raw, atol=1e-12)
    un = M.straightness_residuals(cor)
    assert np.allclose(un[:3], 2.0 * r_raw[:3]) and np.allclose(un[3:], 0.25 * r_raw[3:])


def test_line_lengths():
    ln = np.array([[1.5, 2.5], [4.5, 6.5], [2.0, 3.166666666666667], [7.5, 10.5]])  # collinear, jumbled
    assert M.line_lengths([ln])[0] == pytest.approx(10.0, rel=1e-12)


def test_straightness_dict_and_ragged_lines():
    rng = np.random.default_rng(4)
    lines = [_bowed_lines(rng, 1, n)[0] for n in (3, 9, 5, 12, 9)]
    s = M.straightness(lines)
    assert set(s) == {"rms", "max", "per_line_rms", "n_points", "n_lines"}
    assert s["n_lines"] == 5 and s["n_points"] == 38
    per = [math.sqrt(np.mean(M.perpendicular_residuals(ln) ** 2)) for ln in lines]
    assert np.allclose(s["per_line_rms"], per, rtol=1e-12)
    allr = np.concatenate([M.perpendicular_residuals(ln) for ln in lines])
    assert s["rms"] == pytest.approx(math.sqrt(np.mean(allr ** 2)), rel=1e-12)
    assert s["max"] == pytest.approx(np.abs(allr).max(), rel=1e-12)
    assert np.allclose(M.straightness_residuals(lines), allr, atol=1e-12)
    assert isinstance(s["rms"], float) and isinstance(s["per_line_rms"][0], float)


def test_uniform_array_list_and_ragged_paths_agree():
    rng = np.random.default_rng(5)
    raw = np.stack(_bowed_lines(rng, 30, 9))
    cor = raw * 1.01 + np.array([0.3, -0.7]) + rng.normal(0, 0.02, raw.shape)
    r_arr = M.straightness_residuals(cor, raw)
    r_list = M.straightness_residuals(list(cor), list(raw))
    # force the ragged path with one extra line of another length
    extra_raw = _bowed_lines(rng, 1, 5)[0]
    r_rag = M.straightness_residuals(list(cor) + [extra_raw * 1.01], list(raw) + [extra_raw])
    assert r_arr.shape == (270,)
    assert np.allclose(r_arr, r_list, atol=1e-12)
    assert np.allclose(r_arr, r_rag[:270], atol=1e-11)
    assert np.allclose(M.straightness_residuals(cor.astype(np.float32)), M.straightness_residuals(cor.astype(np.float32).astype(np.float64)))


@settings(max_examples=40, deadline=None)
@given(
    scale=st.floats(0.2, 5.0),
    angle=st.floats(-math.pi, math.pi),
    tx=st.floats(-300, 300),
    ty=st.floats(-300, 300),
    seed=st.integers(0, 2**16),
)
def test_normalised_straightness_is_similarity_invariant(scale, angle, tx, ty, seed):
    rng = np.random.default_rng(seed)
    raw = _bowed_lines(rng, 4, 7)
    R = _rot(angle)
    cor = [scale * ln @ R.T + [tx, ty] for ln in raw]
    assert M.rms_measure(cor, raw) == pytest.approx(M.rms_measure(raw), rel=1e-9)


# --------------------------------------------------------------------------------------------
# bad input and non-finite values
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        [],
        [np.zeros((2, 2))],
        [np.zeros((5, 3))],
        [np.zeros(6)],
        np.zeros((4, 2, 2)),
        np.zeros((4, 5, 3)),
        [["a", "b"], ["c", "d"], ["e", "f"]],
        [[["a", 1.0], [2.0, 3.0], [4.0, 5.0]]],
        "lines",
        5,
    ],
)
def test_bad_structure_raises_value_error(bad):
    with pytest.raises(ValueError, match="expected"):
        M.straightness(bad)
    with pytest.raises(ValueError, match="expected"):
        M.straightness_residuals(bad)


def test_single_line_array_is_refused_with_hint():
    ln = np.array([[0.5, 1.5], [2.5, 3.5], [4.5, 5.0]])
    with pytest.raises(ValueError, match="wrap it in a list"):
        M.straightness(ln)
    with pytest.raises(ValueError, match=r"shape \(n, 2\) or \(L, n, 2\)"):
        M.perpendicular_residuals(ln[:2])


def test_raw_mismatch_raises():
    rng = np.random.default_rng(6)
    raw = _bowed_lines(rng, 3, 7)
    with pytest.raises(ValueError, match="raw lines for"):
        M.straightness(raw, raw[:2])
    with pytest.raises(ValueError, match="point for point"):
        M.straightness(raw, [raw[0], raw[1], raw[2][:5]])
    with pytest.raises(ValueError, match="raw_lengths of shape"):
        M.straightness(raw, raw_lengths=[1.0, 2.0])
    with pytest.raises(ValueError, match="got both"):
        M.straightness(raw, raw, raw_lengths=[1.0, 2.0, 3.0])
    degenerate = [np.full((7, 2), 3.25)] + raw[1:]
    with pytest.raises(ValueError, match="positive finite length"):
        M.straightness(raw, degenerate)


def test_non_finite_handling():
    rng = np.random.default_rng(7)
    raw = _bowed_lines(rng, 3, 7)
    bad = [ln.copy() for ln in raw]
    bad[1][2, 0] = np.nan
    with pytest.raises(ValueError, match="finite points"):
        M.straightness(bad)
    with pytest.raises(ValueError, match="finite"):
        M.straightness(raw, bad)
    # optimiser entry points: non-finite out, not an exception
    r = M.straightness_residuals(bad, raw)
    assert np.isnan(r[7:14]).all() and np.isfinite(r[:7]).all()
    assert M.rms_measure(bad, raw) == math.inf
    collapsed = [raw[0], np.full((7, 2), 5.5), raw[2]]
    assert M.rms_measure(collapsed, raw) == math.inf
    with pytest.raises(ValueError, match="non-zero length"):
        M.straightness(collapsed, raw)


# --------------------------------------------------------------------------------------------
# Eq 3-3 gradient difference
# --------------------------------------------------------------------------------------------


def test_gradient_difference_zero_for_straight_lines_steep_included():
    rng = np.random.default_rng(8)
    lines = [_straight_line(rng, 9, angle=a) for a in (0.0, 0.3, 0.9, 1.2, math.pi / 2, 1.9, 3.0)]
    lines.append(np.array([[7.25, 1.5], [7.25, 9.5], [7.25, 20.0], [7.25, 33.3]]))  # exactly vertical
    assert M.gradient_difference(lines) < 1e-9
    total, per = M.gradient_difference(lines, per_line=True)
    assert per.shape == (8,) and np.all(per < 1e-9)


def test_gradient_difference_known_value_and_steep_equivalence():
    ln = np.array([[0.5, 0.25], [1.5, 0.25], [2.5, 1.25], [3.5, 1.25]])
    # g01 = 0; segments (1,2): 1, (2,3): 0 -> |1 - 0| + |0 - 0| = 1
    assert M.gradient_difference([ln]) == pytest.approx(1.0, abs=1e-15)
    # the transposed (steep) line uses x as a function of y: same value, no blow-up
    assert M.gradient_difference([ln[:, ::-1].copy()]) == pytest.approx(1.0, abs=1e-15)
    # scale invariant
    assert M.gradient_difference([ln * 7.3]) == pytest.approx(1.0, abs=1e-12)
    # uniform (L, n, 2) fast path and ragged path agree
    arr = np.stack([ln, ln[:, ::-1] * 2.0])
    assert M.gradient_difference(arr) == pytest.approx(2.0, abs=1e-12)
    assert M.gradient_difference([ln, ln[:3]]) == pytest.approx(2.0, abs=1e-12)


def test_gradient_difference_uses_absolute_values():
    # two arcs bowed opposite ways: a signed sum would cancel to 0
    up = _arc(500.0, 0.3, 9, rot=math.pi / 2)
    down = up * [-1.0, 1.0]
    single = M.gradient_difference([up])
    assert single > 0.1
    assert M.gradient_difference([up, down]) == pytest.approx(2 * single, rel=1e-12)


def test_gradient_difference_degenerate_is_inf():
    ln = np.array([[1.5, 2.5], [1.5, 2.5], [3.0, 4.0]])  # coincident first two points
    assert M.gradient_difference([ln]) == math.inf
    with pytest.raises(ValueError, match="expected"):
        M.gradient_difference([ln[:2]])


# --------------------------------------------------------------------------------------------
# Eq 6-8 skewness
# --------------------------------------------------------------------------------------------


def test_skewness_of_rotated_copy_equals_rotation_angle():
    rng = np.random.default_rng(9)
    lines = _bowed_lines(rng, 12, 9)
    for angle in (1e-6, 0.0123, 0.4, 1.2):
        centre = np.array([300.7, 200.2])
        rotated = [(ln - centre) @ _rot(angle).T + centre for ln in lines]
        assert M.skewness(lines, rotated) == pytest.approx(angle, rel=1e-9)
    # sign-insensitive: a line traversed backwards is not skewed
    assert M.skewness(lines, [ln[::-1] for ln in lines]) < 1e-12
    # the worst line counts
    mixed = [ln.copy() for ln in lines]
    mixed[4] = (lines[4] - centre) @ _rot(0.05).T + centre
    assert M.skewness(lines, mixed) == pytest.approx(0.05, rel=1e-9)


def test_skewness_bad_input():
    rng = np.random.default_rng(10)
    lines = _bowed_lines(rng, 3, 5)
    with pytest.raises(ValueError, match="same number of lines"):
        M.skewness(lines, lines[:2])
    loop = np.array([[1.5, 1.5], [5.0, 3.0], [1.5, 1.5]])
    with pytest.raises(ValueError, match="distinct finite first and last"):
        M.skewness([loop], [loop])


# --------------------------------------------------------------------------------------------
# speed
# --------------------------------------------------------------------------------------------


def test_residual_speed_1000_lines_of_9_points():
    rng = np.random.default_rng(11)
    raw = np.stack(_bowed_lines(rng, 1000, 9))
    cor = raw * 1.02 - 3.0
    lengths = M.line_lengths(raw)
    M.straightness_residuals(cor, raw_lengths=lengths)  # warm up
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        r = M.straightness_residuals(cor, raw_lengths=lengths)
        times.append(time.perf_counter() - t0)
    assert r.shape == (9000,)
    median_ms = 1e3 * float(np.median(times))
    print(f"straightness_residuals, 1000 lines x 9 points, (L, n, 2) + raw_lengths: median {median_ms:.3f} ms")
    # measured about 0.13-0.25 ms on the development machine; generous bound for loaded CI
    assert median_ms < 5.0

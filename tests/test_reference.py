"""Tests of the float64 CPU reference (unbend.calib.reference): the Newton
inverse and bilinear resampling (Eq 2-2) with its border semantics.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel.  Sample positions are fractional throughout.
"""
import math
import time

import numpy as np
import pytest

from unbend.calib.model import BrownModel, Gain
from unbend.calib.reference import invert, output_positions, reference_maps, remap_bilinear, to_dtype
from unbend.errors import ConvergenceError


def mild_lens():
    """640x480, corner correction ~2 px (0.5 % of the half-diagonal)."""
    return BrownModel((322.31, 237.83), (2e-8, 1e-14), (1e-7, -2e-7))


def strong_lens():
    """1280x960 wide-angle: corner correction ~10 % of the 800 px half-diagonal,
    with a conic gain and tangential terms."""
    hd = 800.0
    k1 = 0.08 / hd ** 2
    return BrownModel((641.3, 477.6), (k1, 0.25 * k1 / hd ** 2), (1.5e-7, -1e-7),
                      Gain("conic", {"b": 0.97, "alpha": 0.3}))


def test_lenses_are_what_they_say():
    dx, dy = mild_lens().displacement(0.0, 0.0)
    assert 1.0 < math.hypot(dx, dy) < 4.0
    dx, dy = strong_lens().displacement(0.0, 0.0)
    assert 0.09 < math.hypot(dx, dy) / 800.0 < 0.11


@pytest.mark.parametrize("lens,size", [(mild_lens, (640, 480)), (strong_lens, (1280, 960))])
def test_invert_round_trip(lens, size):
    f = lens()
    rng = np.random.default_rng(11)
    # fractional undistorted targets over the frame and a margin around it
    tx = rng.uniform(-20.0, size[0] + 20.0, 20000)
    ty = rng.uniform(-20.0, size[1] + 20.0, 20000)
    res = invert(f, tx, ty)
    assert res.converged.all() and res.n_failed == 0
    assert res.x.shape == tx.shape
    fx, fy = f.apply(res.x, res.y)
    err = np.hypot(fx - tx, fy - ty)
    assert err.max() < 1e-9                 # worst case, pixels
    assert res.max_residual <= 1e-10         # the tolerance it reports
    assert res.iterations <= 10
    # it really moved the points (the test is not trivially satisfied)
    assert np.hypot(res.x - tx, res.y - ty).max() > 1.0


def test_invert_shapes_and_start():
    f = mild_lens()
    tx = np.array([[10.25, 600.5], [300.75, 5.125]])
    ty = np.array([[20.5, 400.25], [240.125, 470.875]])
    res = invert(f, tx, ty)
    assert res.x.shape == (2, 2) and res.converged.shape == (2, 2)
    # an explicit start converges to the same points
    res2 = invert(f, tx, ty, x0=tx + 0.3, y0=ty - 0.2)
    np.testing.assert_allclose(res2.x, res.x, atol=1e-9)
    np.testing.assert_allclose(res2.y, res.y, atol=1e-9)
    # scalars broadcast
    r = invert(f, 100.5, 200.25)
    assert r.x.shape == () and bool(r.converged)


def folding_lens(centre=(320.5, 240.5), r_fold=200.0):
    """x' = x (1 + K1 r^2) with K1 = -1/(3 r_fold^2) < 0: r' = r (1 + K1 r^2)
    peaks at r = r_fold, where r' = 2/3 r_fold, and the Jacobian determinant
    (1 + 3 K1 r^2)(1 + K1 r^2) is negative for r_fold < r < sqrt(3) r_fold.
    An undistorted radius beyond 2/3 r_fold has no preimage inside the fold;
    its only preimage is the "reflected" one at r > sqrt(3) r_fold, on the
    opposite side of the centre."""
    return BrownModel(centre, (-1.0 / (3 * r_fold ** 2),))


def test_invert_reports_points_it_cannot_solve():
    f = folding_lens()
    rng = np.random.default_rng(5)
    ang = rng.uniform(-math.pi, math.pi, 400)
    rad = np.concatenate([rng.uniform(1.0, 120.0, 200), rng.uniform(140.0, 300.0, 200)])
    tx = 320.5 + rad * np.cos(ang)
    ty = 240.5 + rad * np.sin(ang)
    t0 = time.perf_counter()
    res = invert(f, tx, ty, max_iter=50)
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0                      # bounded: no hang
    assert res.iterations <= 50
    # inside the fold radius every target converges, on the principal branch
    assert res.converged[:200].all()
    assert np.hypot(res.x[:200] - 320.5, res.y[:200] - 240.5).max() < 200.0
    # beyond it: reported as not converged, unless Newton reached the genuine
    # reflected preimage at r > sqrt(3) * 200 (documented)
    far = np.hypot(res.x[200:] - 320.5, res.y[200:] - 240.5)
    assert np.all(~res.converged[200:] | (far > math.sqrt(3) * 200.0))
    assert res.n_failed > 50
    pts = res.failed_points(tx, ty, limit=3)
    assert len(pts) == 3
    assert all(math.hypot(x - 320.5, y - 240.5) > 133.3 for x, y in pts)
    # every point reported converged is a true solution, with a positive determinant
    ok = res.converged
    fx, fy, J = f.apply_with_jacobian(res.x[ok], res.y[ok])
    assert np.hypot(fx - tx[ok], fy - ty[ok]).max() < 1e-9
    assert np.all(np.linalg.det(J) > 0)
    assert math.isfinite(res.max_residual)


def test_invert_never_reports_a_folded_solution():
    # Start inside the fold zone right next to a fold-zone solution of a
    # target at r' = 120 < 133.3: Newton lands on it (det < 0) -> not converged.
    f = folding_lens()
    # r (1 - r^2 / 120000) = 120 has a root near r = 264.6 (inside 200..346)
    r = 264.575
    for _ in range(50):
        r -= (r * (1 - r * r / 120000) - 120) / (1 - 3 * r * r / 120000)
    assert 200 < r < 346
    res = invert(f, np.array([320.5 + 120.0]), np.array([240.5]),
                 x0=np.array([320.5 + r + 0.01]), y0=np.array([240.5]))
    assert not res.converged[0]
    assert res.x[0] == pytest.approx(320.5 + r, abs=1e-6)   # it found the folded root ...
    assert res.n_failed == 1                               # ... and refused it


def test_reference_maps_strict_raises_on_a_fold():
    f = folding_lens((100.5, 75.5), 50.0)
    with pytest.raises(ConvergenceError, match="folds over"):
        reference_maps(f, (200, 150))
    mx, my = reference_maps(f, (200, 150), max_iter=5, strict=False)
    assert mx.shape == (150, 200)


def test_reference_maps_and_output_positions():
    f = mild_lens()
    px, py = output_positions((64, 48), f.centre, 1.25)
    assert px.shape == (48, 64)
    # p = c + (q - c) / s
    assert px[0, 7] == pytest.approx(f.centre[0] + (7 - f.centre[0]) / 1.25)
    assert py[9, 0] == pytest.approx(f.centre[1] + (9 - f.centre[1]) / 1.25)
    mx, my = reference_maps(f, (64, 48), 1.25)
    fx, fy = f.apply(mx, my)
    assert np.hypot(fx - px, fy - py).max() < 1e-9


# ------------------------------------------------------------ remap_bilinear
IMG = np.array([[10.0, 20.0, 30.0],
                [40.0, 50.0, 60.0]])  # W = 3, H = 2


def eq_2_2(img, x, y, border="constant", bv=0.0):
    """Eq 2-2 for one position, written out as a plain scalar loop:
    I(X+a, Y+b) = (1-b)((1-a) I(X,Y) + a I(X+1,Y)) + b((1-a) I(X,Y+1) + a I(X+1,Y+1))."""
    h, w = img.shape[:2]
    X, Y = math.floor(x), math.floor(y)
    a, b = x - X, y - Y

    def I(m, n):
        if border == "replicate":
            return img[min(max(n, 0), h - 1), min(max(m, 0), w - 1)]
        if 0 <= m < w and 0 <= n < h:
            return img[n, m]
        return bv

    return (1 - b) * ((1 - a) * I(X, Y) + a * I(X + 1, Y)) + \
        b * ((1 - a) * I(X, Y + 1) + a * I(X + 1, Y + 1))


# Hand-computed Eq 2-2 values on IMG (border value 100 for 'constant').
HAND = [
    # interior: X=0, Y=0, a=0.25, b=0.5: 0.5(0.75*10 + 0.25*20) + 0.5(0.75*40 + 0.25*50)
    (0.25, 0.5, 27.5, 27.5),
    # X=1, Y=0, a=0.5, b=0.75: 0.25(0.5*20 + 0.5*30) + 0.75(0.5*50 + 0.5*60)
    (1.5, 0.75, 47.5, 47.5),
    # X=0.6, Y=0.1: 0.9(0.4*10 + 0.6*20) + 0.1(0.4*40 + 0.6*50) = 14.4 + 4.6
    (0.6, 0.1, 19.0, 19.0),
    # right edge, tap X+1 = 3 outside: a=0.25, b=0.5
    #   constant: 0.5(0.75*30 + 0.25*100) + 0.5(0.75*60 + 0.25*100) = 58.75
    #   replicate: X+1 clamps to 2: 0.5*30 + 0.5*60 = 45
    (2.25, 0.5, 58.75, 45.0),
    # left edge, X = -1 outside: a = 0.75, b = 0.5
    #   constant: 0.5(0.25*100 + 0.75*10) + 0.5(0.25*100 + 0.75*40) = 43.75
    #   replicate: 0.5*10 + 0.5*40 = 25
    (-0.25, 0.5, 43.75, 25.0),
    # bottom edge, Y+1 = 2 outside: X=1, a=0.5, Y=1, b=0.25
    #   constant: 0.75(0.5*50 + 0.5*60) + 0.25*100 = 66.25; replicate: 55
    (1.5, 1.25, 66.25, 55.0),
    # top-left corner outside on both axes: a = b = 0.5, three taps outside
    #   constant: 0.5(0.5*100 + 0.5*100) + 0.5(0.5*100 + 0.5*10) = 77.5; replicate: 10
    (-0.5, -0.5, 77.5, 10.0),
    # whole neighbourhood outside (more than a pixel beyond the edge)
    (-1.25, 0.5, 100.0, 25.0),
    (3.5, 1.5, 100.0, 60.0),
    # far outside
    (-1e9, 0.3, 100.0, 10 * 0.7 + 40 * 0.3),
    (1e9, 1e12, 100.0, 60.0),
    (0.5, -7e15, 100.0, 15.0),
]


@pytest.mark.parametrize("x,y,const,repl", HAND)
def test_remap_hand_values(x, y, const, repl):
    mx, my = np.array([[x]]), np.array([[y]])
    got_c = remap_bilinear(IMG, mx, my, "constant", 100.0)[0, 0]
    got_r = remap_bilinear(IMG, mx, my, "replicate")[0, 0]
    assert got_c == pytest.approx(const, abs=1e-12)
    assert got_r == pytest.approx(repl, abs=1e-12)
    # and the scalar Eq 2-2 agrees with the hand value
    if abs(x) < 1e6 and abs(y) < 1e6:
        assert eq_2_2(IMG, x, y, "constant", 100.0) == pytest.approx(const, abs=1e-12)
        assert eq_2_2(IMG, x, y, "replicate") == pytest.approx(repl, abs=1e-12)


@pytest.mark.parametrize("border", ["constant", "replicate"])
def test_remap_random_positions_match_eq_2_2(border):
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 255, (7, 9))
    # fractional positions, some inside, some within a pixel of the edges, some far out
    mx = rng.uniform(-2.5, 10.5, 600)
    my = rng.uniform(-2.5, 8.5, 600)
    got = remap_bilinear(img, mx, my, border, 17.5)
    want = np.array([eq_2_2(img, x, y, border, 17.5) for x, y in zip(mx, my)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
    assert got.dtype == np.float64 and got.shape == mx.shape


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_remap_channels(channels, dtype):
    rng = np.random.default_rng(channels)
    img = rng.integers(0, 200, (6, 8, channels)).astype(dtype)
    mx = rng.uniform(-1.5, 8.5, (5, 4))
    my = rng.uniform(-1.5, 6.5, (5, 4))
    out = remap_bilinear(img, mx, my, "constant", 9.0)
    assert out.shape == (5, 4, channels) and out.dtype == np.float64
    for c in range(channels):
        np.testing.assert_allclose(out[..., c], remap_bilinear(img[..., c], mx, my, "constant", 9.0),
                                   rtol=0, atol=1e-12)
        want = [eq_2_2(img[..., c].astype(float), x, y, "constant", 9.0)
                for x, y in zip(mx.ravel(), my.ravel())]
        np.testing.assert_allclose(out[..., c].ravel(), want, rtol=0, atol=1e-9)


def test_remap_identity_at_pixel_centres_and_no_rounding():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    mx, my = np.meshgrid(np.arange(4.0), np.arange(3.0))
    np.testing.assert_array_equal(remap_bilinear(img, mx, my), img.astype(float))
    # a half-way value between 0 and 20 is 10 exactly, between 20 and 40 at a=0.3 is 26 (no rounding)
    v = remap_bilinear(img, np.array([0.5, 1.3]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(v, [10.0, 26.0], atol=1e-12)


def test_remap_non_finite_positions():
    mx = np.array([np.nan, 1.5, np.inf, -np.inf, 0.5])
    my = np.array([0.5, np.nan, 0.5, 0.5, np.inf])
    out = remap_bilinear(IMG, mx, my, "constant", 7.0)
    np.testing.assert_array_equal(out, 7.0)
    rep = remap_bilinear(IMG, mx, my, "replicate")
    assert np.all(np.isfinite(rep))
    # infinities clamp to the edge they point at
    assert rep[2] == pytest.approx(0.5 * 30 + 0.5 * 60)   # x = +inf -> right column
    assert rep[3] == pytest.approx(0.5 * 10 + 0.5 * 40)   # x = -inf -> left column
    assert rep[4] == pytest.approx(0.5 * 40 + 0.5 * 50)   # y = +inf -> bottom row


def test_remap_bad_arguments():
    with pytest.raises(ValueError, match="border"):
        remap_bilinear(IMG, np.zeros(1) + 0.5, np.zeros(1) + 0.5, "wrap")
    with pytest.raises(ValueError, match="image"):
        remap_bilinear(np.zeros((2, 2, 2, 2)), np.zeros(1) + 0.5, np.zeros(1) + 0.5)


# ------------------------------------------------------------ to_dtype
def test_to_dtype_rounds_half_up_and_saturates():
    v = np.array([0.4, 0.5, 1.5, 2.49, 2.5, -0.4, -0.6, 254.5, 255.4, 300.0, -10.0, 1e300, -1e300])
    np.testing.assert_array_equal(
        to_dtype(v, np.uint8), [0, 1, 2, 2, 3, 0, 0, 255, 255, 255, 0, 255, 0])
    v = np.array([-2.5, -2.6, -2.4, 32767.4, 32767.5, -32768.4, -32768.6, 1e9, -1e9])
    np.testing.assert_array_equal(
        to_dtype(v, np.int16), [-2, -3, -2, 32767, 32767, -32768, -32768, 32767, -32768])
    np.testing.assert_array_equal(to_dtype(np.array([65534.5, 65535.7, -3.2]), np.uint16),
                                  [65535, 65535, 0])
    assert to_dtype(v, np.int16).dtype == np.int16


def test_to_dtype_non_finite():
    v = np.array([np.nan, np.inf, -np.inf, 3.7])
    np.testing.assert_array_equal(to_dtype(v, np.uint8), [0, 255, 0, 4])
    np.testing.assert_array_equal(to_dtype(v, np.int16), [0, 32767, -32768, 4])


def test_to_dtype_float_is_a_plain_cast():
    v = np.array([0.1, 1.5, -2.5, 1e-30, 3.4e38])
    out = to_dtype(v, np.float32)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, v.astype(np.float32))


@pytest.mark.parametrize("points, rows, quad", [(16, 1, False), (16, 4, False), (32, 2, False),
                                                (8, 4, True)])
def test_lattice_maps_out_rows_equal_those_rows_of_the_whole_maps(points, rows, quad):
    """``out_rows`` computes only the lattice rows the chosen output rows need,
    with the same values as the whole maps there (the engine's twin prescreen
    checks a subset of rows)."""
    from unbend.calib.reference import lattice_maps

    fwd = BrownModel((101.3, 58.7), (3e-6, 2e-11), (1e-5, -2e-5))
    size = (200, 117)                      # the last item moved back over its neighbour

    def source_at(qx, qy):
        return fwd.apply(np.asarray(qx, float), np.asarray(qy, float))

    mx, my = lattice_maps(source_at, size, points=points, rows=rows, quad=quad)
    sel = np.array([0, 1, 3, 4, 5, 37, 64, 100, 115, 116])
    sx, sy = lattice_maps(source_at, size, points=points, rows=rows, quad=quad, out_rows=sel)
    assert sx.shape == (sel.size, size[0])
    np.testing.assert_array_equal(sx, mx[sel])
    np.testing.assert_array_equal(sy, my[sel])
    with pytest.raises(ValueError, match="out_rows"):
        lattice_maps(source_at, size, out_rows=[size[1]])


def test_lattice_maps_kinks_take_the_crossed_blocks_per_pixel():
    """``kinks``: a mapping that bends along a ray (its slope jumps across it, as the
    zero- and first-order gains bend the positions where their angle wraps).  The
    blocks whose lattice points straddle the ray's line within the margin, in front of
    its origin, take ``source_at`` at every pixel (kink_blocks names them); every other
    pixel keeps the lattice's value; the worst case of the lattice there falls to the
    float64 rounding, while elsewhere it stays; the half-line behind the origin flags
    nothing; and out_rows gives the same rows."""
    from unbend.calib.reference import KINK_MARGIN_PX, kink_blocks, lattice_maps

    size, origin, alpha, a = (320, 200), (150.3, 97.6), 0.4, 2e-3
    ca, sa = np.cos(alpha), np.sin(alpha)

    def side(qx, qy, sx, sy):
        x, y = np.asarray(sx) - origin[0], np.asarray(sy) - origin[1]
        return x * sa - y * ca, x * ca + y * sa

    def source_at(qx, qy):
        # a radial displacement with the zero-order gain's shape, a (t^2 - 2 pi t): its
        # value joins up where t wraps, on the ray at alpha, its slope does not
        x, y = np.asarray(qx, float) - origin[0], np.asarray(qy, float) - origin[1]
        t = np.mod(np.arctan2(y, x) - alpha, 2 * np.pi)
        g = 1.0 + a * (t * t - 2 * np.pi * t)
        return origin[0] + x * g, origin[1] + y * g

    rows = 4
    plain = lattice_maps(source_at, size, rows=rows, quad=True)
    kinked = lattice_maps(source_at, size, rows=rows, quad=True, kinks=[side])
    blocks = kink_blocks(source_at, size, [side], rows, quad=True)
    assert blocks.shape == (size[1] // rows, 5) and 0 < blocks.mean() < 0.5
    per_pixel = np.repeat(np.repeat(blocks, rows, axis=0), 64, axis=1)
    qx, qy = np.meshgrid(np.arange(size[0], dtype=float), np.arange(size[1], dtype=float))
    ex, ey = source_at(qx, qy)
    np.testing.assert_array_equal(kinked[0][per_pixel], ex[per_pixel])
    np.testing.assert_array_equal(kinked[1][per_pixel], ey[per_pixel])
    np.testing.assert_array_equal(kinked[0][~per_pixel], plain[0][~per_pixel])
    err_plain = np.hypot(plain[0] - ex, plain[1] - ey)
    err_kinked = np.hypot(kinked[0] - ex, kinked[1] - ey)
    assert err_plain.max() > 1e-3 and err_plain[per_pixel].max() == err_plain.max()
    assert err_kinked.max() < 0.1 * err_plain.max()
    # every block the ray's half-line crosses (its pixels on both sides) is taken
    cr, dt = side(qx, qy, ex, ey)
    both = [(cr[r:r + rows, c:c + 64] > 0).any() and (cr[r:r + rows, c:c + 64] < 0).any()
            and (dt[r:r + rows, c:c + 64] > 0).any()
            for r in range(0, size[1], rows) for c in range(0, size[0], 64)]
    assert np.all(blocks.ravel()[np.array(both)])
    # a block taken has pixels within the margin of the ray's line, in its own rows or in
    # the rows either side that its quadratic lattice reads
    for (br, bc) in zip(*np.nonzero(blocks)):
        r0, c0 = br * rows, min(bc * 64, size[0] - 64)
        near = np.abs(cr[max(r0 - rows, 0):r0 + 2 * rows + 1, c0:c0 + 64])
        assert near.min() <= KINK_MARGIN_PX + 1, (br, bc, near.min())
    # the opposite half-line (the ray at alpha + pi) takes other blocks: only those about
    # the origin (in its work item, within 32 rows) are both
    opposite = kink_blocks(source_at, size, [lambda *a: tuple(-v for v in side(*a))], rows,
                           quad=True)
    both = np.nonzero(opposite & blocks)
    assert opposite.sum() > len(both[0]) and blocks.sum() > len(both[0]) + 10, both
    assert np.all(both[1] == int(origin[0]) // 64), both
    assert np.all(np.abs(both[0] * rows - origin[1]) <= 32), both
    sel = np.array([0, 5, 77, 150, 199])
    sx, sy = lattice_maps(source_at, size, rows=rows, quad=True, kinks=[side], out_rows=sel)
    np.testing.assert_array_equal(sx, kinked[0][sel])
    np.testing.assert_array_equal(sy, kinked[1][sel])

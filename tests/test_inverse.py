"""Tests of the closed-form inverse and framing (unbend.calib.inverse, thesis ch. 5).

Every error figure names its statistic and domain: "max over the output
frame" is the worst case of the Euclidean distance, in source pixels,
between the inverse's source position and the exact one, at every output
pixel (or every 2nd pixel where stated) of the framing's output frame.
"""
import math

import numpy as np
import pytest

from unbend.calib.inverse import fit_inverse, fold_check, framing_scale, mapping_error, refine_newton
from unbend.calib.model import BrownModel, Gain
from unbend.calib.reference import invert, output_positions
from unbend.errors import CalibrationError, ConvergenceError

SMALL = (640, 480)
LARGE = (1280, 960)


def mild_lens(gain=None, tangential=(1e-7, -2e-7)):
    """640x480, corner correction ~2 px (0.5 % of the half-diagonal)."""
    return BrownModel((322.31, 237.83), (2e-8, 1e-14), tangential, gain or Gain())


def strong_lens():
    """1280x960 wide-angle (~120 degree class): the correction at the corners
    is ~10 % of the 800 px half-diagonal (about 80 px)."""
    hd = 800.0
    k1 = 0.08 / hd ** 2
    return BrownModel((641.3, 477.6), (k1, 0.25 * k1 / hd ** 2), (1.5e-7, -1e-7))


def own_exact_inverse(forward, px, py, iters=200):
    """Independent of unbend.calib.reference: the fixed-point iteration
    x <- p - D(x) (D = forward displacement), which converges for these
    lenses because |dD/dx| < 1 (at most ~0.35 for the strong lens)."""
    x, y = np.array(px, dtype=np.float64), np.array(py, dtype=np.float64)
    for _ in range(iters):
        dx, dy = forward.displacement(x, y)
        nx, ny = px - dx, py - dy
        step = np.hypot(nx - x, ny - y).max()
        x, y = nx, ny
        if step < 1e-12:
            break
    fx, fy = forward.apply(x, y)
    assert np.hypot(fx - px, fy - py).max() < 1e-9  # it is an exact inverse
    return x, y


def own_error(inverse, forward, size, scale, refine=0, stride=1):
    """Max and RMS over the output frame (every ``stride``-th pixel), pixels."""
    px, py = output_positions(size, forward.centre, scale)
    px, py = px[::stride, ::stride], py[::stride, ::stride]
    rx, ry = own_exact_inverse(forward, px, py)
    x, y = inverse.apply(px, py)
    if refine:
        x, y = refine_newton(forward, px, py, x, y, refine)
    e = np.hypot(x - rx, y - ry)
    return float(e.max()), float(np.sqrt(np.mean(e * e)))


def test_mild_lens_r3p2_meets_a_hundredth_of_a_pixel():
    f = mild_lens()
    fit = fit_inverse(f, SMALL, "same", spec="R3P2")
    assert fit.domain == {"framing": "same", "scale": 1.0}
    assert len(fit.model.radial) == 3 and len(fit.model.tangential) == 2
    assert fit.model.centre == f.centre
    e = mapping_error(fit.model, f, SMALL, 1.0)          # every pixel of the 640x480 output
    assert e["pixels"] == 640 * 480
    assert e["max_px"] < 0.01                           # measured ~0.0009 px
    mx, rms = own_error(fit.model, f, SMALL, 1.0)
    assert mx == pytest.approx(e["max_px"], abs=1e-9)
    assert rms == pytest.approx(e["rms_px"], abs=1e-9)
    # the inverse really does something: identity would be off by the corner correction
    ident = BrownModel(f.centre, (0.0,) * 3, (0.0, 0.0))
    assert mapping_error(ident, f, SMALL, 1.0, stride=4)["max_px"] > 1.0
    # the fit's own statistics agree with the independent measure on its grid
    assert fit.stats["grid_max_px"] <= e["max_px"] + 1e-9
    assert fit.stats["grid_samples"] == 256 * 256


def test_strong_lens_needs_one_refinement_step():
    f = strong_lens()
    dx, dy = f.displacement(0.0, 0.0)
    assert math.hypot(dx, dy) / 800.0 > 0.09
    fit = fit_inverse(f, LARGE, "same", spec="R3P2")
    # every 2nd pixel of the 1280x960 output (307200 pixels), to keep it quick
    e0 = mapping_error(fit.model, f, LARGE, 1.0, stride=2)
    e1 = mapping_error(fit.model, f, LARGE, 1.0, refine=1, stride=2)
    assert e0["max_px"] > 0.05      # closed form alone: measured ~0.089 px max
    assert e1["max_px"] < 0.01      # one Newton step: measured ~3e-6 px max
    mx0, _ = own_error(fit.model, f, LARGE, 1.0, stride=2)
    mx1, _ = own_error(fit.model, f, LARGE, 1.0, refine=1, stride=2)
    assert mx0 == pytest.approx(e0["max_px"], abs=1e-9)
    assert mx1 == pytest.approx(e1["max_px"], abs=1e-9)
    # two steps: quadratic convergence
    e2 = mapping_error(fit.model, f, LARGE, 1.0, refine=2, stride=2)
    assert e2["max_px"] < 1e-8


def _dense_border(size, per_pixel=4):
    w, h = size
    xs = np.linspace(0.0, w - 1.0, (w - 1) * per_pixel + 1)
    ys = np.linspace(0.0, h - 1.0, (h - 1) * per_pixel + 1)
    bx = np.concatenate([xs, xs, np.zeros_like(ys), np.full_like(ys, w - 1.0)])
    by = np.concatenate([np.zeros_like(xs), np.full_like(xs, h - 1.0), ys, ys])
    return bx, by


@pytest.mark.parametrize("lens", ["strong", "pincushion"])
def test_fit_framing_touches_and_fits(lens):
    if lens == "strong":
        f, size = strong_lens(), LARGE
    else:  # a forward that contracts (pincushion lens): 'fit' magnifies
        f, size = BrownModel((318.2, 243.7), (-1.2e-7,), (2e-7, 1e-7)), SMALL
    w, h = size
    s = framing_scale(f, size, "fit")
    assert (s < 1.0) if lens == "strong" else (s > 1.0)
    # the undistorted source border, in output coordinates q = c + s (p - c),
    # sampled 4x denser than framing_scale samples it
    bx, by = _dense_border(size)
    ux, uy = f.apply(bx, by)
    cx, cy = f.centre
    qx, qy = cx + s * (ux - cx), cy + s * (uy - cy)
    slack = 1e-6  # px; between the pixel-centre samples the border bulges by less
    assert qx.min() >= -slack and qx.max() <= w - 1 + slack
    assert qy.min() >= -slack and qy.max() <= h - 1 + slack
    # it touches an edge of the output frame
    gap = min(qx.min(), qy.min(), w - 1 - qx.max(), h - 1 - qy.max())
    assert abs(gap) < 1e-6
    # every source pixel shows: a slightly larger scale pushes some out
    s2 = s * (1 + 1e-6)
    qx2, qy2 = cx + s2 * (ux - cx), cy + s2 * (uy - cy)
    assert min(qx2.min(), qy2.min(), w - 1 - qx2.max(), h - 1 - qy2.max()) < 0


@pytest.mark.parametrize("lens", ["strong", "pincushion"])
def test_fill_framing_stays_inside_and_is_tight(lens):
    if lens == "strong":
        f, size = strong_lens(), LARGE
    else:
        f, size = BrownModel((318.2, 243.7), (-1.2e-7,), (2e-7, 1e-7)), SMALL
    w, h = size
    s = framing_scale(f, size, "fill")
    s_fit = framing_scale(f, size, "fit")
    assert s > s_fit

    def sources(scale, stride=1):
        px, py = output_positions(size, f.centre, scale)
        px, py = px[::stride, ::stride], py[::stride, ::stride]
        return own_exact_inverse(f, px, py)

    def border_sources(scale):
        bx, by = _dense_border(size, 1)
        cx, cy = f.centre
        return own_exact_inverse(f, cx + (bx - cx) / scale, cy + (by - cy) / scale)

    def inside(x, y):
        return (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)

    # every output border pixel maps inside the source ...
    assert inside(*border_sources(s)).all()
    # ... and so does every 4th output pixel of the whole frame
    assert inside(*sources(s, 4)).all()
    # tight: a slightly smaller scale (shows more) puts a border pixel outside
    assert not inside(*border_sources(s * (1 - 1e-6))).all()


def test_same_framing_is_one_and_unknown_framing_fails():
    assert framing_scale(mild_lens(), SMALL, "same") == 1.0
    with pytest.raises(ValueError, match="framing"):
        framing_scale(mild_lens(), SMALL, "stretch")


def test_fit_framing_rejects_a_centre_off_the_frame():
    f = BrownModel((-50.5, 240.5), (1e-7,))
    with pytest.raises(CalibrationError, match="centre"):
        framing_scale(f, SMALL, "fit")


def test_refit_for_fit_beats_reusing_the_same_inverse():
    f = strong_lens()
    s = framing_scale(f, LARGE, "fit")
    same = fit_inverse(f, LARGE, "same")
    fitted = fit_inverse(f, LARGE, "fit")
    assert fitted.domain == {"framing": "fit", "scale": s}
    e_same = mapping_error(same.model, f, LARGE, s, stride=4)
    e_fit = mapping_error(fitted.model, f, LARGE, s, stride=4)
    # over every 4th pixel of the 'fit' output (76800 pixels), measured:
    # refit 0.145 px max / 0.0115 px RMS; the 'same' inverse extrapolated to
    # the corners 0.342 px max / 0.0186 px RMS
    assert e_fit["max_px"] < 0.6 * e_same["max_px"]
    assert e_fit["rms_px"] < 0.8 * e_same["rms_px"]
    assert e_fit["max_px"] < 0.2
    # and one refinement step makes either usable, the refit still ahead
    r_same = mapping_error(same.model, f, LARGE, s, refine=1, stride=4)["max_px"]
    r_fit = mapping_error(fitted.model, f, LARGE, s, refine=1, stride=4)["max_px"]
    assert r_fit < r_same < 0.01


@pytest.mark.parametrize("gain", [
    Gain("conic", {"b": 0.97, "alpha": 0.4}),
    Gain("sine", {"a": 0.04, "b": 1.0, "alpha": 1.1}),
])
def test_inverse_with_a_gain(gain):
    f = mild_lens(gain)
    fit = fit_inverse(f, SMALL, "same", spec="R3P2")  # gain kind: the forward's, fitted
    assert fit.model.gain.kind == gain.kind
    e = mapping_error(fit.model, f, SMALL, 1.0, stride=2)
    assert e["max_px"] < 0.01                     # max over every 2nd pixel
    mx, _ = own_error(fit.model, f, SMALL, 1.0, stride=2)
    assert mx == pytest.approx(e["max_px"], abs=1e-9)
    # fitting the gain matters: the same shape without one is clearly worse
    plain = fit_inverse(f, SMALL, "same", spec="R3P2", gain="none")
    assert plain.model.gain.kind == "none"
    assert mapping_error(plain.model, f, SMALL, 1.0, stride=2)["max_px"] > 2 * e["max_px"]


@pytest.mark.parametrize("gain", [None, Gain("first-order", {"a": 0.004, "b": 2.5, "c": 1.0,
                                                           "alpha": 1.0})])
def test_minimax_inverse_lowers_the_worst_case(gain):
    """fit_inverse(objective="max"): the linear terms refitted at the fitted gain by
    Lawson's reweighting (minimax_lstsq), for the smallest worst case over the grid,
    which is what the engine's tolerance bounds; least squares keeps the smallest RMS.
    The strong lens framed to fit (R5P2): the worst case over every 2nd output pixel
    falls to less than three quarters (measured 0.37x, 0.42x with the gain), checked
    against this file's own exact inverse."""
    f = BrownModel(strong_lens().centre, strong_lens().radial, strong_lens().tangential,
                   gain or Gain())
    ls = fit_inverse(f, LARGE, "fit", spec="R5P2", grid=64)
    mm = fit_inverse(f, LARGE, "fit", spec="R5P2", grid=64, objective="max")
    assert mm.model.gain == ls.model.gain and mm.domain == ls.domain
    assert mm.stats["grid_max_px"] < 0.75 * ls.stats["grid_max_px"]
    assert mm.stats["grid_rms_px"] >= ls.stats["grid_rms_px"]
    scale = ls.domain["scale"]
    a, _ = own_error(ls.model, f, LARGE, scale, stride=2)
    b, _ = own_error(mm.model, f, LARGE, scale, stride=2)
    assert b < 0.75 * a, (a, b)
    with pytest.raises(ValueError, match="objective: expected 'rms' or 'max'"):
        fit_inverse(f, LARGE, "fit", spec="R5P2", objective="minimax")


def test_inverse_with_p3_uses_variable_projection():
    f = mild_lens(tangential=(4e-7, -3e-7, 2e-6))
    fit = fit_inverse(f, SMALL, "same", spec="R3P3")
    assert len(fit.model.tangential) == 3 and fit.model.tangential[2] != 0.0
    e = mapping_error(fit.model, f, SMALL, 1.0, stride=2)
    assert e["max_px"] < 0.01
    mx, _ = own_error(fit.model, f, SMALL, 1.0, stride=2)
    assert mx == pytest.approx(e["max_px"], abs=1e-9)


def test_inverse_with_calibration_points():
    f = mild_lens()
    rng = np.random.default_rng(4)
    und = np.column_stack([rng.uniform(5.5, 630.5, 50), rng.uniform(5.5, 470.5, 50)])
    und = np.vstack([und, [[-400.0, 100.0]]])  # one outside the domain: ignored
    rx, ry = own_exact_inverse(f, und[:, 0], und[:, 1])
    fit = fit_inverse(f, SMALL, points=(und, np.column_stack([rx, ry])))
    assert fit.stats["calibration_points_used"] == 50
    assert fit.stats["points_max_px"] < 0.01


def test_fit_inverse_rejects_dc_and_folding_models():
    with pytest.raises(ValueError, match="DC"):
        fit_inverse(mild_lens(), SMALL, spec="R3P2DC")
    folding = BrownModel((320.5, 240.5), (-1.0 / (3 * 150.0 ** 2),))
    with pytest.raises(ConvergenceError):
        fit_inverse(folding, SMALL, "same")
    with pytest.raises(ConvergenceError):
        mapping_error(folding, folding, SMALL, 1.0, stride=8)


def test_fold_check():
    assert fold_check(mild_lens(), SMALL) is None
    assert fold_check(strong_lens(), LARGE) is None
    # absurd: the correction turns round at r = 150 px, well inside the frame
    absurd = BrownModel((320.5, 240.5), (-1.0 / (3 * 150.0 ** 2),))
    got = fold_check(absurd, SMALL)
    assert got is not None
    x, y, det = got
    assert det <= 0
    assert 0 <= x <= 639 and 0 <= y <= 479
    assert math.hypot(x - 320.5, y - 240.5) > 150.0
    # a wildly wrong tangential term folds too
    assert fold_check(BrownModel((320.5, 240.5), (), (-5e-3, 0.0)), SMALL) is not None

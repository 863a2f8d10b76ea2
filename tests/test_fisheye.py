"""Fisheye families (Kannala-Brandt, division): float64 model, inverse, fit, file, kernel.

Pixel convention: pixel centres at integer coordinates (as OpenCV).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from unbend.calib import calibrate as C
from unbend.calib.calfile import Calibration, calibration_from_dict, load_calibration, save_calibration
from unbend.calib.fisheye import (DivisionModel, FisheyeInverse, KannalaBrandtModel,
                                  fit_closed_form_inverse)
from unbend.calib.inverse import field_of_view, fold_check, framing_scale
from unbend.calib.model import Gain, parse_model_name
from unbend.errors import CalibrationError

SIZE = (640, 480)
KB = KannalaBrandtModel((330.0, 235.0), (0.05, -0.01), focal=230.0)          # ~216 deg diagonal
KB_GAIN = KannalaBrandtModel((322.0, 238.0), (0.03,), (), Gain("conic", {"b": 1.04, "alpha": 0.4}),
                             focal=260.0)
KB_TANG = KannalaBrandtModel((320.0, 241.0), (0.02,), (2e-5, -1e-5), focal=280.0)
DIV = DivisionModel((315.0, 245.0), (-0.35, 0.03), norm=400.0)
DIV_GAIN = DivisionModel((310.0, 240.0), (-0.3, 0.02), (1e-5, 2e-5),
                         Gain("sine", {"a": 0.02, "b": 1.0, "alpha": 0.1}), norm=400.0)
MODELS = {"kb": KB, "kb-gain": KB_GAIN, "kb-tang": KB_TANG, "div": DIV, "div-gain": DIV_GAIN}


def _lines(model, size=SIZE, n=40, pts=12, seed=1):
    """Straight undistorted lines through random points, distorted by ``model``'s exact
    inverse; only the points inside the frame are kept (at least 6 per line)."""
    rng = np.random.default_rng(seed)
    w, h = size
    out = []
    while len(out) < n:
        p = np.array([rng.uniform(0.1 * w, 0.9 * w), rng.uniform(0.1 * h, 0.9 * h)])
        ang = rng.uniform(0, math.pi)
        d = np.array([math.cos(ang), math.sin(ang)])
        pu = np.array(model.apply(p[0], p[1]))
        q = pu[None] + np.linspace(-1, 1, pts)[:, None] * rng.uniform(100, 400) * d[None]
        xd, yd, ok, _ = model.distort(q[:, 0], q[:, 1])
        ok &= (xd >= 0) & (xd <= w - 1) & (yd >= 0) & (yd <= h - 1)
        if ok.sum() >= 6:
            out.append(np.stack([xd[ok], yd[ok]], -1))
    return C.LineSet(out)


@pytest.mark.parametrize("name", list(MODELS))
def test_jacobian_matches_central_differences(name):
    m = MODELS[name]
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 639, 400), rng.uniform(0, 479, 400)
    keep = np.hypot(x - m.centre[0], y - m.centre[1]) > 1.0
    if isinstance(m, KannalaBrandtModel):   # away from theta = 90 deg, where differences fail
        keep &= m.theta(np.hypot(x - m.centre[0], y - m.centre[1])) < 1.2
    x, y = x[keep], y[keep]
    fx, fy, a, b, c, d = m.apply_with_jacobian_parts(x, y)
    h = 1e-5
    px, py = m.apply(x + h, y)
    mx, my = m.apply(x - h, y)
    qx, qy = m.apply(x, y + h)
    nx, ny = m.apply(x, y - h)
    num = np.stack([(px - mx), (qx - nx), (py - my), (qy - ny)]) / (2 * h)
    ana = np.stack([a, b, c, d])
    assert np.isfinite(ana).all()
    assert np.abs(num - ana).max() <= 1e-5 * np.abs(ana).max()


@pytest.mark.parametrize("name", list(MODELS))
def test_exact_inverse_round_trip_and_mask(name):
    m = MODELS[name]
    X, Y = np.meshgrid(np.linspace(0, 639, 41), np.linspace(0, 479, 31))
    ux, uy, valid = m.undistort(X, Y)
    xd, yd, ok, it = m.distort(ux[valid], uy[valid])
    assert ok.all() and it <= 120
    assert np.hypot(xd - X[valid], yd - Y[valid]).max() < 1e-7
    pts, ok2 = m.distort_points(np.stack([ux[valid], uy[valid]], -1))
    assert ok2.all() and np.allclose(pts[:, 0], X[valid])
    if name == "kb":   # a lens that sees over 180 degrees: the corners have no perspective image
        assert not valid.all() and not np.isfinite(ux[~valid]).any()
        assert KB.field_of_view_deg(SIZE) > 180


def test_closed_form_inverse_exact_for_one_term_division():
    m = DivisionModel((320.0, 240.0), (-0.2,), norm=400.0)
    X, Y = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    inv, st = fit_closed_form_inverse(m, X, Y)
    assert st["max_px"] < 1e-9 and st["no_inverse"] == 0
    assert max(abs(c) for c in inv.coeffs) < 1e-9


def test_closed_form_inverse_kb_close_and_refined_by_newton():
    from unbend.calib.inverse import refine_newton
    from unbend.calib.reference import output_positions

    px, py = output_positions(SIZE, KB.centre, 1.0)
    px, py = px[::4, ::4], py[::4, ::4]
    inv, st = fit_closed_form_inverse(KB, px, py)
    assert st["max_px"] < 0.01                            # 8e-4 px measured
    xd, yd, ok, _ = KB.distort(px, py)
    x0, y0 = inv.apply(px, py)
    x2, y2 = refine_newton(KB, px, py, x0, y0, 2)
    assert np.hypot(x2 - xd, y2 - yd)[ok].max() < 1e-6


@pytest.mark.parametrize("truth,name,gain", [(KB, "KB2DC", "none"), (DIV, "D2DC", "none"),
                                              (KB_GAIN, "KB1DC", "conic")],
                         ids=["kannala-brandt", "division", "kb-conic"])
def test_fit_recovers_synthetic_ground_truth(truth, name, gain):
    ff = C.fit_forward(_lines(truth), SIZE, name, gain)
    m = ff.model
    assert m.kind == truth.kind
    assert math.dist(m.centre, truth.centre) < 1e-4
    assert m.length == pytest.approx(truth.length, rel=1e-6)
    np.testing.assert_allclose(m.coeffs, truth.coeffs, atol=1e-6)
    if gain == "conic":   # alpha is defined modulo pi for the conic gain
        assert m.gain.params["b"] == pytest.approx(1.04, abs=1e-6)
        assert math.cos(2 * (m.gain.params["alpha"] - 0.4)) == pytest.approx(1.0, abs=1e-9)
    C.check_forward(m, SIZE, True)


def test_fold_barrier_keeps_an_extrapolated_fit_invertible(monkeypatch):
    """Lines seen only within 230 px of the centre of a lens whose exact correction folds at the
    frame corners (radial derivative < 0 there): without the barrier the fit recovers that
    correction, fold included; with it (the default) the fit stays invertible over the whole
    frame, corners included, and still straightens the lines (0.02 px measured)."""
    from unbend.calib.model import BrownModel
    from unbend.calib.reference import invert

    truth = BrownModel((320.0, 240.0), (1e-6, -1.5e-11))
    assert fold_check(truth, SIZE) is not None
    rng = np.random.default_rng(2)
    ls = []
    while len(ls) < 40:
        p = rng.uniform([200, 130], [440, 350])
        a = rng.uniform(0, math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        q = np.array(truth.apply(p[0], p[1]))[None] + np.linspace(-1, 1, 10)[:, None] * 100 * d
        r = invert(truth, q[:, 0], q[:, 1])
        xd = np.stack([r.x, r.y], -1)
        ok = r.converged & (np.hypot(xd[:, 0] - 320, xd[:, 1] - 240) < 230)
        if ok.sum() >= 5:
            ls.append(xd[ok])
    lines = C.LineSet(ls)
    ff = C.fit_forward(lines, SIZE, "R2DC")
    assert fold_check(ff.model, SIZE) is None
    C.check_forward(ff.model, SIZE, True)
    assert ff.result.fun < 0.05
    monkeypatch.setattr(C, "FOLD_WEIGHT", 0.0)
    free = C.fit_forward(lines, SIZE, "R2DC")
    assert fold_check(free.model, SIZE) is not None and free.result.fun < 1e-6


def test_model_names():
    s = parse_model_name("kb3p2dc")
    assert (s.family, s.n_radial, s.n_tangential, s.free_centre, s.name) == \
        ("kannala-brandt", 3, 2, True, "KB3P2DC")
    assert parse_model_name("KB0").name == "KB0"
    assert parse_model_name("D2").family == "division"
    for bad in ("D0", "KB3P3", "KB7", "KBX"):
        with pytest.raises(ValueError):
            parse_model_name(bad)


def test_framing_fit_stays_finite_past_180_degrees():
    s = framing_scale(KB, SIZE, "fit")                     # the lens sees ~216 deg diagonally
    assert 0 < s < 1
    fov = field_of_view(KB, SIZE, s)
    assert 140 < fov["horizontal_deg"] < 180
    s2 = framing_scale(KB, SIZE, "fit", max_fov=120.0)
    assert s2 > s                                          # a narrower view: less shrinking
    assert framing_scale(KB, SIZE, "same") == 1.0
    fill = framing_scale(KB, SIZE, "fill")
    assert s < fill
    with pytest.raises(CalibrationError, match="max_fov"):
        framing_scale(KB, SIZE, "fit", max_fov=180.0)


def test_division_fit_framing_limited_by_its_equidistant_match():
    """A division correction past 180 degrees: 'fit' stays finite, its view
    measured by the equidistant lens the model matches to third order."""
    from unbend.calib.inverse import angle_focal

    wide = DivisionModel((320.0, 240.0), (-1.2,), norm=400.0)   # denominator 0 inside the frame
    with np.errstate(all="ignore"):
        ux, _ = wide.apply(np.array([0.0]), np.array([0.0]))
    assert not np.isfinite(ux).all()                             # no perspective image at a corner
    f = angle_focal(wide)
    assert f == pytest.approx(400.0 / np.sqrt(3.6))
    # third-order match: ru / rd of the model and of f tan(rd / f) agree for small rd
    rd = 5.0
    with np.errstate(all="ignore"):
        ru, _ = wide.apply(np.array([320.0 + rd]), np.array([240.0]))
    assert (ru[0] - 320.0) / rd == pytest.approx(f * np.tan(rd / f) / rd, abs=1e-5)
    s = framing_scale(wide, SIZE, "fit")
    assert 0 < s < 1
    fov = field_of_view(wide, SIZE, s)
    assert fov["equivalent"] and 120 < fov["horizontal_deg"] < 180   # as for Kannala-Brandt
    assert framing_scale(wide, SIZE, "fit", max_fov=100.0) > s
    assert angle_focal(DivisionModel((320.0, 240.0), (0.1,), norm=400.0)) is None   # pincushion


def test_calibration_file_round_trip_and_errors(tmp_path):
    cal = C.calibrate_lines(_lines(KB_TANG, n=25), SIZE, "KB1P2DC")
    assert isinstance(cal.inverse, FisheyeInverse) and cal.fisheye is cal.forward
    p = tmp_path / "kb.json"
    save_calibration(cal, p)
    back = load_calibration(p)
    assert back.forward == cal.forward and back.inverse == cal.inverse
    assert back.to_dict()["forward"]["kind"] == "kannala-brandt"
    doc = json.loads(p.read_text())
    for mutate, match in [
        (lambda d: d["forward"].pop("focal"), r"forward\.focal: missing"),
        (lambda d: d["forward"].__setitem__("focal", -3.0), r"forward\.focal: expected a positive"),
        (lambda d: d["forward"].__setitem__("k", [1, 2, 3, 4, 5, 6, 7]), r"forward\.k: expected at most 6"),
        (lambda d: d["forward"].__setitem__("radial", []), r"forward\.radial: not a field"),
        (lambda d: d["inverse"].__setitem__("kind", "division"), r"inverse\.kind: expected 'kannala-brandt'"),
        (lambda d: d["forward"].__setitem__("tangential", [1e-5]), r"forward\.tangential"),
    ]:
        d = json.loads(json.dumps(doc))
        mutate(d)
        with pytest.raises(CalibrationError, match=match) as e:
            calibration_from_dict(d, "bad.json")
        assert "bad.json" in str(e.value)
    div = calibration_from_dict({"format": "unbend-calibration/1", "image_size": [640, 480],
                                 "forward": {"kind": "division", "norm": 400, "lambda": [-0.2],
                                             "centre": [320, 240], "tangential": [],
                                             "gain": {"kind": "none"}}}, "d.json")
    inv, dom = div.inverse_for("fit")                      # fitted on demand
    assert inv.kind == "division" and dom["framing"] == "fit"
    half = div.rescaled((320, 240))
    assert half.forward.norm == pytest.approx(200.0)


#: a 180-degree circular fisheye of the division family at 320x320 (the real 640x640 one's
#: normalised coefficients, ../shared/data/ricoh_fisheye_8x5 calibrated D2DC, halved)
FISH180 = DivisionModel((167.15, 148.75), (-1.70, -1.50), norm=0.5 * math.hypot(320, 320))


def test_minimax_closed_form_lowers_the_worst_case():
    """fit_closed_form_inverse(objective="max"): Lawson's reweighting trades RMS for the worst
    case, which is what the engine's tolerance bounds; least squares keeps the smallest RMS.
    The kernel holds 10 terms m, and a calibration file with more is refused, naming it."""
    from unbend.calib.reference import output_positions

    px, py = output_positions((320, 320), FISH180.centre, 1.0)
    ls, s_ls = fit_closed_form_inverse(FISH180, px, py, n_terms=6)
    mm, s_mm = fit_closed_form_inverse(FISH180, px, py, n_terms=6, objective="max")
    assert len(mm.coeffs) == 6 and s_mm["points"] == s_ls["points"] == 320 * 320
    assert s_mm["max_px"] < 0.25 * s_ls["max_px"], (s_ls, s_mm)
    assert s_mm["rms_px"] >= s_ls["rms_px"]
    # the stats are the distance to the exact inverse
    xd, yd, ok, _ = FISH180.distort(px, py)
    xi, yi = mm.apply(px, py)
    assert np.nanmax(np.hypot(xi - xd, yi - yd)[ok]) == pytest.approx(s_mm["max_px"], rel=1e-9)
    with pytest.raises(ValueError, match="objective: expected 'rms' or 'max'"):
        fit_closed_form_inverse(FISH180, px, py, objective="minimax")
    with pytest.raises(ValueError, match="n_terms: expected 0 to 10"):
        fit_closed_form_inverse(FISH180, px, py, n_terms=11)
    cal = Calibration((320, 320), FISH180, mm, {"framing": "same", "scale": 1.0}, fisheye=FISH180)
    d = json.loads(json.dumps(cal.to_dict()))
    assert calibration_from_dict(d, "ok.json").inverse.coeffs == mm.coeffs
    d["inverse"]["m"] = d["inverse"]["m"] + [0.0] * 5
    with pytest.raises(CalibrationError, match=r"bad\.json: inverse\.m: expected at most 10"):
        calibration_from_dict(d, "bad.json")


def test_gain_reaches_the_kernel_macros():
    """A forward gain: the closed-form inverse stays gain-free and the kernel gets the gain's
    macros (FISH_GAIN ...); without one, no gain macro at all (the gain-free program)."""
    from unbend.host.codegen import GAIN_CODES, fisheye_defines

    cal = Calibration(SIZE, KB_GAIN, None, fisheye=KB_GAIN, source="g.json")
    inv, dom = cal.inverse_for("same")
    assert isinstance(inv, FisheyeInverse) and dom["framing"] == "same"
    d = fisheye_defines(KB_GAIN, inv, 400.0)
    assert d["FISH_GAIN"] == GAIN_CODES["conic"] and d["FISH_GB"] == 1.04
    assert d["FISH_GCA"] == pytest.approx(math.cos(0.4))
    plain = fisheye_defines(KB, fit_closed_form_inverse(KB, [400.0, 500.0, 600.0] * 3,
                                                        [240.0, 300.0, 350.0] * 3, 1)[0], 400.0)
    assert not any(k.startswith("FISH_G") for k in plain)


# --------------------------------------------------------------------------- kernel
KERNEL_SIZE = (160, 120)


@pytest.fixture(scope="module")
def ctx():
    from unbend.host.context import resolve

    try:
        return resolve(None)
    except Exception as e:  # pragma: no cover - no OpenCL
        pytest.skip(f"no OpenCL device: {e}")


@pytest.mark.parametrize("fw", [KannalaBrandtModel((81.0, 58.5), (0.05, -0.01), (2e-5, -1e-5),
                                                   focal=60.0),
                                DivisionModel((79.5, 60.2), (-0.35, 0.03), norm=100.0)],
                         ids=["kannala-brandt", "division"])
def test_kernel_matches_float64_reference(ctx, fw):
    """Every output pixel: the kernel's source positions against the float64 Newton inverse
    (fit framing, 2 Newton steps) and the corrected image against the float64 bilinear
    resampling at those positions: within 1 LSB."""
    from unbend.calib.reference import remap_bilinear, to_dtype
    from unbend.host.engine import Undistorter

    cal = Calibration(KERNEL_SIZE, fw, None, fisheye=fw)
    u = Undistorter(cal, framing="fit", refine=2)
    err = u.mapping_error
    assert err["max_px"] < 2e-3 and err["unconverged"] == 0, err
    rng = np.random.default_rng(3)
    img = (rng.random((KERNEL_SIZE[1], KERNEL_SIZE[0])) * 255).astype(np.uint8)
    out = u(img)
    from unbend.calib.reference import output_positions

    px, py = output_positions(KERNEL_SIZE, fw.centre, u.scale)
    mx, my, _, _ = fw.distort(px, py)                      # the exact float64 inverse
    ref = to_dtype(remap_bilinear(img, mx, my), np.uint8)
    ok = np.isfinite(mx) & np.isfinite(my)
    diff = np.abs(out.astype(int) - ref.astype(int))[ok]
    assert diff.max() <= 1


#: the angular gains of thesis Eq 6-1 to 6-6 on the fisheye families (models/gain.cl in
#: models/fisheye.cl): every kind once, conic and first-order on both families
_GAINS = {"conic": Gain("conic", {"b": 1.1, "alpha": 0.4}),
          "zero-order": Gain("zero-order", {"a": 0.004, "b": 1.0, "alpha": 0.3}),
          "first-order": Gain("first-order", {"a": 0.004, "b": 2.5, "c": 1.0, "alpha": 1.0}),
          "sine": Gain("sine", {"a": 0.03, "b": 1.0, "alpha": 0.1})}


def _gain_model(family, gain):
    g = _GAINS[gain]
    if family == "kannala-brandt":
        return KannalaBrandtModel((81.0, 58.5), (0.05, -0.01), (2e-5, -1e-5), g, focal=60.0)
    return DivisionModel((79.5, 60.2), (-0.35, 0.03), (1e-5, 2e-5), g, norm=100.0)


@pytest.mark.parametrize("family,gain", [("kannala-brandt", "conic"), ("kannala-brandt", "first-order"),
                                         ("kannala-brandt", "sine"), ("division", "conic"),
                                         ("division", "first-order"), ("division", "zero-order")])
def test_kernel_with_gain_matches_float64_reference(ctx, family, gain):
    """A forward model with an angular gain (and P1 P2): with 2 Newton steps from the
    gain-free closed form, the kernel's maps against the float64 exact inverse
    (FisheyeModel.distort) over every output pixel (fit framing): max <= 1e-3 px; the
    corrected image within 1 LSB of the float64 bilinear resampling at the exact
    positions; refine='auto' keeps the max error within REFINE_TOLERANCE_PX."""
    from unbend.calib.reference import output_positions, remap_bilinear, to_dtype
    from unbend.host.engine import REFINE_TOLERANCE_PX, Undistorter

    fw = _gain_model(family, gain)
    cal = Calibration(KERNEL_SIZE, fw, None, fisheye=fw)
    u = Undistorter(cal, framing="fit", refine=2)
    px, py = output_positions(KERNEL_SIZE, fw.centre, u.scale)
    rx, ry, ok, _ = fw.distort(px, py)
    assert ok.all()
    mx, my = u.maps()
    e = np.hypot(mx.astype(np.float64) - rx, my.astype(np.float64) - ry)
    assert np.isfinite(e).all() and e.max() <= 1e-3, e.max()
    rng = np.random.default_rng(5)
    img = (rng.random((KERNEL_SIZE[1], KERNEL_SIZE[0], 3)) * 255).astype(np.uint8)
    ref = to_dtype(remap_bilinear(img, rx, ry), np.uint8)
    assert np.abs(u(img).astype(int) - ref.astype(int)).max() <= 1
    a = Undistorter(cal, framing="fit", refine="auto")
    err = a.mapping_error
    assert err["max_px"] <= REFINE_TOLERANCE_PX and err["unconverged"] == 0, err


@pytest.mark.parametrize("lens", [DivisionModel((320.0, 240.0), (-3.0,), norm=400.0),
                                  KannalaBrandtModel((318.0, 243.0), (0.01,), focal=120.0)],
                         ids=["division", "kannala-brandt"])
def test_fill_framing_of_a_circular_fisheye_is_bounded_by_max_fov(lens):
    """A circular fisheye: its horizon (the division model's pole, or 90
    degrees off axis) lies inside the source frame on every side, so the
    whole plane maps into the source and only max_fov bounds 'fill'."""
    from unbend.calib.inverse import invert_any, output_positions

    fit = framing_scale(lens, SIZE, "fit")
    fill = framing_scale(lens, SIZE, "fill")
    assert fit < fill < 2.0
    fov = field_of_view(lens, SIZE, fill)
    assert 140.0 < fov["diagonal_deg"] <= 150.0 + 1e-6
    narrow = framing_scale(lens, SIZE, "fill", max_fov=120.0)
    assert narrow > fill
    # every output pixel has an exact inverse inside the source
    px, py = output_positions(SIZE, lens.centre, fill)
    res = invert_any(lens, px, py)
    assert res.n_failed == 0
    assert res.x.min() >= 0 and res.x.max() <= SIZE[0] - 1
    assert res.y.min() >= 0 and res.y.max() <= SIZE[1] - 1


def test_max_fov_from_calibrate_is_stored_and_used_for_fit_and_fill(tmp_path):
    """``unbend calibrate --max-fov`` (calibrate_lines(max_fov=...)) is the view the
    calibration's 'fit' and 'fill' framings show everywhere after: it is stored in
    inverse.domain, survives the file and a rescale, and the engine's plan uses it."""
    from unbend.host.plan import UndistortPlan

    cal = C.calibrate_lines(_lines(KB, n=25), SIZE, "KB2DC", framing="fit", max_fov=120.0)
    assert cal.domain["max_fov"] == 120.0 and cal.max_fov == 120.0
    narrow = framing_scale(cal.forward, SIZE, "fit", max_fov=120.0)
    assert cal.domain["scale"] == pytest.approx(narrow)
    p = tmp_path / "kb120.json"
    save_calibration(cal, p)
    back = load_calibration(p)
    assert back.max_fov == 120.0
    inv, dom = back.inverse_for("fit")
    assert inv == back.inverse and dom["scale"] == pytest.approx(narrow)   # the stored inverse
    _, dom = back.inverse_for("fill")
    assert dom["scale"] == pytest.approx(framing_scale(cal.forward, SIZE, "fill", max_fov=120.0))
    assert UndistortPlan(back, framing="fit").scale == pytest.approx(narrow)
    assert back.rescaled((320, 240)).max_fov == 120.0
    # without the key: the default view
    doc = json.loads(p.read_text())
    del doc["inverse"]["domain"]["max_fov"]
    plain = calibration_from_dict(doc, "plain.json")
    assert plain.max_fov == 150.0
    assert plain.inverse_for("fit")[1]["scale"] == pytest.approx(framing_scale(cal.forward, SIZE, "fit"))
    doc["inverse"]["domain"]["max_fov"] = 200
    with pytest.raises(CalibrationError, match=r"bad\.json: inverse\.domain\.max_fov"):
        calibration_from_dict(doc, "bad.json")


def test_auto_takes_a_higher_order_fisheye_inverse_where_it_saves_steps(ctx, monkeypatch):
    """refine='auto' on a fisheye family tries the closed form with two, four, six more
    terms m (up to the kernel's 10), fitted for the worst case (engine.HIGHER_INVERSE_KINDS),
    takes the first that needs fewer Newton steps within the tolerance and no more than
    1.25x the error, and goes on from it: the 180-degree division fisheye at 320x320 needs
    2 steps with the stored 4-term least-squares closed form (measured 4.95e-3 px), 1 with
    the 6-term minimax one, none with 10 terms (5.50e-3 px).  The plan and info() carry
    it; the calibration's own inverse is left as it was; the images agree."""
    import unbend.host.engine as engine_mod
    from unbend.host.engine import Undistorter
    from _fault_helpers import textured

    cal0 = Calibration((320, 320), FISH180, None, fisheye=FISH180)
    inv, dom = cal0.inverse_for("same")
    cal = Calibration((320, 320), FISH180, inv, dom, fisheye=FISH180)
    with monkeypatch.context() as m:
        m.setattr(engine_mod, "HIGHER_INVERSE", 0)
        plain = Undistorter(cal)
    u = Undistorter(cal)
    assert (plain.refine, plain.info()["inverse_model"]) == (2, "division M4")
    assert (u.refine, u.info()["inverse_model"]) == (0, "division M10")
    assert u.plan.inverse is u.inverse and cal.inverse is inv and len(inv.coeffs) == 4
    err, err0 = u.mapping_error["max_px"], plain.mapping_error["max_px"]
    assert err <= engine_mod.REFINE_TOLERANCE_PX and err <= 1.25 * err0
    img = textured((320, 320), np.uint8, seed=5)
    assert np.abs(u(img).astype(int) - plain(img).astype(int)).max() <= 2
    with pytest.raises(ValueError, match="with_inverse: expected a FisheyeInverse"):
        u.plan.with_inverse(cal.forward)

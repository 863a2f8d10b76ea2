"""The thesis reproduction's --quick mode gives sane results (bench/thesis/).

Asserts measured relations, never timings.  Set-up and criteria: see
bench/thesis/README.md.  One quick run (2 cameras, R and R3P2, leap-frog and
least-squares, small iteration caps) is shared by the tests of this module.
"""
import math
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench", "thesis"))

import fastobj  # noqa: E402
import reproduce  # noqa: E402
import synth  # noqa: E402

from unbend.calib.calibrate import LineSet, make_objective  # noqa: E402


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("thesis") / "thesis_quick.json")
    config = dict(reproduce.QUICK, noise=synth.NOISE_PX, seed=2007, workers=2)
    return reproduce.run(config, out, log=lambda *a: None)


def _rows(data, kind, **match):
    return [r for r in data[kind] if all(r.get(k) == v for k, v in match.items())]


@pytest.mark.parametrize("measure", ["rms", "gradient"])
@pytest.mark.parametrize("model,gain", [("R3P2DC", "conic"), ("R", "none"), ("R3P3DC", "sine")])
def test_fast_objective_matches_make_objective(measure, model, gain):
    cam = synth.make_camera(1, "A", 11)
    lines = cam.combo_lines(synth.COMBOS[1])
    par = reproduce.make_par(model, gain)
    f_ref, r_ref = make_objective(LineSet(lines), par, measure)
    fast = fastobj.FastObjective(lines, par, measure)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = par.x0() + rng.normal(0, 0.3, par.size) * par.scale
        x[0] = 0.8e-6
        assert fast(x) == pytest.approx(f_ref(x), rel=1e-10)
        a, b = np.sort(np.abs(fast.residuals(x))), np.sort(np.abs(r_ref(x)))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_synthetic_setup_is_the_thesis_camera():
    cam = synth.make_camera(1, "A", 5)
    lines = cam.combo_lines(synth.COMBOS[4])
    n = sum(len(l) for l in lines)
    assert 1800 <= n <= 4 * 504            # "approximately 2000" points (§6.2)
    assert 88 <= len(lines) <= 96          # 4 positions x 24 sides
    assert 60 < synth.corner_displacement(cam.truth) < 90   # ~73 px at the top-right (§3.2)
    a = synth.design_summary()
    assert a["B"]["corner_correction_px"] > a["A"]["corner_correction_px"]
    # every §4.2 pair combination has data in both halves of the frame
    for combo in synth.COMBOS[:4]:
        xs = np.concatenate([l[:, 0] for l in cam.combo_lines(combo)])
        assert xs.min() < synth.W * 0.25 and xs.max() > synth.W * 0.75


def test_h1_unity_gain_r3p2_removes_most_distortion(quick):
    before = {a["camera"]: a["rms_px"] for a in quick["apriori"]}
    for r in _rows(quick, "h1", model="R3P2", optimizer="least-squares"):
        for f in r["fits"]:
            # > 80 % lower RMS straightness than the raw lines ...
            assert f["fun_all4"] < 0.2 * before[r["camera"]]
            # ... but not below the centroid noise (0.07 px per coordinate)
            assert f["fun"] > 0.8 * synth.NOISE_PX * math.sqrt(0.5)


def test_h1_more_terms_fit_better(quick):
    for c in (1, 2):
        r = _rows(quick, "h1", camera=c, optimizer="least-squares")
        err = {x["model"]: np.mean([f["fun"] for f in x["fits"]]) for x in r}
        assert err["R3P2"] < 0.8 * err["R"]


def test_h1_summary_tables_are_complete(quick):
    s = quick["summary"]["h1"]["rms"]
    for model in reproduce.QUICK["models"]:
        for opt in reproduce.QUICK["optimizers"]:
            cell = s[model][opt]
            assert cell["fits"] == 2 * 5
            assert np.isfinite(cell["ave_error"]) and np.isfinite(cell["sensitivity"])
    assert quick["machine"]["nproc"] >= 1 and quick["complete"]


def test_h2_linear_full_frame_inverse_beats_pairs_only(quick):
    for r in _rows(quick, "h2", model="R3P2"):
        th, ub_same, ub_fit = r["thesis_R3P2"], r["unbend_R3P2_same"], r["unbend_R3P2"]
        # over every pixel of the output frame (same framing) ...
        assert ub_same["same_rms_px"] < th["same_rms_px"]
        # ... and of the frame showing the whole source (the pairs' domain)
        assert ub_fit["fit_max_px"] < th["fit_max_px"]
        # the pairs-only inverse is sub-pixel on its own pairs
        assert th["pairs_rms_px"] < 0.2


def test_h2_r3p2_inverts_r_better_than_r_itself(quick):
    for r in _rows(quick, "h2", model="R"):
        assert r["thesis_R3P2"]["pairs_rms_px"] < r["thesis_own"]["pairs_rms_px"]


def test_h3_conic_gain_does_not_hurt_and_barely_skews(quick):
    for r in quick["h3"] + quick["h3lf"]:
        g = r["gains"]
        assert g["conic"]["rms_px"] <= g["none"]["rms_px"] * (1 + 1e-3)
        assert 0 <= g["conic"]["skewness_deg"] < 1.0

"""The lens-suite bench (unbend.workflows.bench_lenses, ``unbend bench --lenses``).

Not a timing test: a smoke run on a tiny frame checks the report's structure,
that every figure is finite and positive, and that the engine's mapping error
on each lens is within refine='auto''s 0.01 px; the suite's lenses are
checked for what they claim (the wide lens's corner shift and its two
Newton steps, in float64, no kernel).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from unbend.workflows import bench_lenses as BL


def test_wide_lens_is_wide_and_needs_two_steps():
    from unbend.calib.inverse import fit_inverse, mapping_error

    size = BL.DEFAULT_SIZE
    fwd = BL.wide_lens(size)
    w, h = size
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    d = np.hypot(*fwd.displacement(corners[:, 0], corners[:, 1]))
    assert 850 < d.min() and d.max() < 1200                     # about 1000 px at 1280x960
    inv = fit_inverse(fwd, size, "same", spec="R3P2").model
    e1 = mapping_error(inv, fwd, size, refine=1, stride=8)["max_px"]
    e2 = mapping_error(inv, fwd, size, refine=2, stride=8)["max_px"]
    assert e1 > 0.01 > e2                                       # two Newton steps, float64
    for name in BL.SUITE:
        assert BL.suite_calibration(name, (64, 48)).image_size == (64, 48)


def test_fisheye_lenses_are_strong():
    """The output corners of the fisheye lenses (same framing, 1280x960) sample the
    source a few hundred px away (float64 maps, no kernel)."""
    size = BL.DEFAULT_SIZE
    for name, lo, hi in (("kannala-brandt", 250, 300), ("division", 170, 200),
                         ("opencv-fisheye", 380, 480)):
        rec = BL._lens_record(name, BL.suite_calibration(name, size), None)
        assert rec["kind"] == name
        shift = rec["output_corner_shift_px"]
        assert all(v is not None and lo < v < hi for v in shift), (name, shift)


def test_parse_lenses():
    assert BL.parse_lenses("all") == list(BL.SUITE)
    assert BL.parse_lenses("wide, bench,wide") == ["wide", "bench"]
    with pytest.raises(ValueError, match="lens"):
        BL.parse_lenses("fisheye9")
    with pytest.raises(ValueError, match="at least one"):
        BL.parse_lenses(" , ")


def _finite_positive(v):
    return isinstance(v, float) and math.isfinite(v) and v > 0


def test_lens_bench_smoke(device, tmp_path, capsys):
    """One suite lens with a gain, one OpenCV import, a Kannala-Brandt fisheye, an
    OpenCV fisheye import and a user's own file (--lens), gray8, a 64x48 frame,
    two rounds: the JSON has every lens x
    format with finite positive times and ratios, a refine and a mapping
    error, and the table shows them."""
    from unbend.calib.calfile import save_calibration
    from unbend.cli.main import main

    cal_path = tmp_path / "mine.json"
    save_calibration(BL.suite_calibration("bench", (64, 48)), cal_path)
    out, md = tmp_path / "lenses.json", tmp_path / "lenses.md"
    rc = main(["bench", "--lenses", "wide-sine,opencv-rational,kannala-brandt,opencv-fisheye",
               "--lens", str(cal_path),
               "--sizes", "64x48", "--cases", "gray8", "--repeats", "2", "--warmup", "1",
               "--json-out", str(out), "--markdown", str(md), "-q", "--device", str(device)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["format"] == "unbend-bench-lenses/1"
    lenses = ["wide-sine", "opencv-rational", "kannala-brandt", "opencv-fisheye", "mine.json"]
    assert [ln["lens"] for ln in rep["lenses"]] == lenses
    assert [(c["lens"], c["case"]) for c in rep["cases"]] == [(n, "gray8") for n in lenses]
    for c in rep["cases"]:
        assert c["refine"] in (0, 1, 2)
        assert c["size"] == [64, 48]
        for k in ("unbend_e2e", "unbend_kernel", "cv2_remap_32f"):
            assert c["stats"][k]["n"] == 2 and _finite_positive(c["stats"][k]["median_ms"])
        for k in ("e2e", "kernel"):
            assert _finite_positive(c["ratios_vs_cv2_remap_32f"][k])
            P = c["paired_ratios_vs_cv2_remap_32f"]
            assert all(_finite_positive(P[k + q]) for q in ("", "_q25", "_q75"))
            assert P[k + "_q25"] <= P[k] <= P[k + "_q75"]
        E = c["mapping_error"]
        assert E["pixels"] == 64 * 48 and E["stride"] == 1
        assert 0 <= E["rms_px"] <= E["max_px"] <= 0.01
        # cv2.remap samples the engine's own maps: the outputs agree to rounding
        assert c["agreement_with_cv2"]["max_abs"] <= 1
    assert rep["cases"][1]["refine"] == 0                        # OpenCV: exact closed form
    assert rep["cases"][3]["refine"] == 0
    # the closed form each engine evaluates: Brown's shape, the fisheye family's terms,
    # none for the OpenCV imports (evaluated as they are)
    models = [c["inverse_model"] for c in rep["cases"]]
    assert models[0].startswith("R") and models[0].endswith("+sine")
    assert models[1] is None and models[3] is None
    assert models[2].startswith("kannala-brandt M") and models[4].startswith("R3P2")
    text = capsys.readouterr().out
    assert text == md.read_text()
    assert "| wide-sine | 64x48 | gray8 |" in text and "| mine.json |" in text


def test_lens_bench_framing(device, tmp_path):
    """--framing fit: the suite's Brown and fisheye lenses framed to fit, each within
    the tolerance; an OpenCV import stays 'same' (its new camera matrix frames it), and
    each case says which it had.  Without --lenses / --lens the option is refused."""
    from unbend.cli.main import main

    out = tmp_path / "fit.json"
    rc = main(["bench", "--lenses", "wide,division,opencv-rational", "--framing", "fit",
               "--sizes", "128x96", "--cases", "gray8", "--repeats", "1", "--warmup", "0",
               "--json-out", str(out), "-q", "--device", str(device)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["settings"]["framing"] == "fit"
    assert [c["framing"] for c in rep["cases"]] == ["fit", "fit", "same"]
    assert all(c["mapping_error"]["max_px"] <= 0.01 for c in rep["cases"])
    assert main(["bench", "--framing", "fit", "--quick", "-q"]) == 2


def test_lens_bench_cli_rejects_bad_options(tmp_path, capsys):
    from unbend.cli.main import main

    assert main(["bench", "--lenses", "fisheye9", "-q"]) == 2
    assert "fisheye9" in capsys.readouterr().err
    assert main(["bench", "--lens", str(tmp_path / "none.json"), "-q"]) == 2
    assert "none.json" in capsys.readouterr().err
    assert main(["bench", "--lenses", "wide", "--sizes", "64x48,32x24", "-q"]) == 2
    assert "one WxH" in capsys.readouterr().err

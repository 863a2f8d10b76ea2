"""The OpenCL engine against the float64 reference (unbend.calib.reference).

Tolerances (one place, see ``assert_close_to_reference``):

* integer outputs: at most 1 LSB at every pixel -- the kernel computes its
  source positions in float32 (~1e-5 px from the float64 ones on these small
  frames), so a value sitting on a rounding boundary may round the other way;
* float32 outputs: within 1e-4 of the value range (the data range is [0, 1]
  and neighbouring pixels differ by up to the whole range, so 1e-5 px of
  position difference is up to 1e-5 of the range, plus float32 arithmetic).

Images are random uniform noise plus a smooth pattern (never zeros, never
integer positions: the lenses put every source position off the grid).
"""
from __future__ import annotations

import functools
import logging
import math
import sys
import threading

import numpy as np
import pytest

from unbend.calib.calfile import Calibration, save_calibration
from unbend.calib.inverse import refine_newton
from unbend.calib.model import BrownModel, Gain
from unbend.calib.reference import invert, output_positions, remap_bilinear, to_dtype
from unbend.errors import CalibrationError, ImageError
from unbend.host import engine as engine_mod
from unbend.host.engine import Undistorter
from unbend.host.source import FEATURES
from unbend.workflows.bench import bench_calibration

W, H = 160, 120
L = 0.5 * math.hypot(W, H)          # 100 px: normalised coefficient k gives k * 100 px at the corner

DTYPES = [np.uint8, np.uint16, np.float32]
CHANNELS = [1, 3, 4]
BORDERS = ["constant", "replicate"]
FRAMINGS = ["same", "fit", "fill"]
BORDER_VALUES = {np.uint8: 37, np.uint16: 12345, np.float32: 0.625}


def _lens(kind: str, size=(W, H)) -> BrownModel:
    """Forward (correction) models scaled to ``size``.

    ``mild``: barrel, about 10 px displacement at the corners of 160x120;
    ``strong``: wide angle, about 60 px at the corners; ``gain-<kind>``: a
    moderate lens with each angular gain.
    """
    w, h = size
    Ln = 0.5 * math.hypot(w, h)
    cx, cy = 0.5 * (w - 1) + 1.8 * w / W, 0.5 * (h - 1) - 1.3 * h / H   # off-centre, fractional
    if kind == "mild":
        return BrownModel((cx, cy), (0.08 / Ln ** 2, 0.02 / Ln ** 4), (0.001 / Ln, -0.002 / Ln))
    if kind == "strong":
        return BrownModel((cx, cy), (0.4 / Ln ** 2, 0.2 / Ln ** 4), (0.002 / Ln, -0.001 / Ln))
    gains = {
        "conic": {"b": 1.1, "alpha": 0.4},
        "zero-order": {"a": 0.01, "b": 1.0, "alpha": 0.5},
        "first-order": {"a": 0.003, "b": math.pi, "c": 1.0, "alpha": 0.2},
        "sine": {"a": 0.05, "b": 1.0, "alpha": -0.3},
    }
    g = kind.split("-", 1)[1]
    return BrownModel((cx, cy), (0.15 / Ln ** 2, 0.03 / Ln ** 4), (0.001 / Ln, -0.002 / Ln),
                      Gain(g, gains[g]))


@functools.lru_cache(maxsize=None)
def calibration(kind: str, size=(W, H)) -> Calibration:
    """A calibration without a stored inverse: ``inverse_for`` fits (and caches) one."""
    return Calibration(tuple(size), _lens(kind, size))


def textured(shape, dtype, seed=0) -> np.ndarray:
    """Uniform noise plus a smooth pattern over most of the dtype's range."""
    rng = np.random.default_rng(seed)
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    smooth = 0.5 + 0.4 * np.sin(xx / 9.0 + 0.3) * np.cos(yy / 7.0 - 0.2)
    if len(shape) == 3:
        smooth = smooth[..., None] * np.linspace(1.0, 0.6, shape[2])
    v = 0.5 * smooth + 0.5 * rng.uniform(0.0, 1.0, shape)
    dt = np.dtype(dtype)
    if dt.kind == "u":
        return np.floor(v * np.iinfo(dt).max).astype(dt)
    return v.astype(dt)


def source_positions(u: Undistorter):
    """Float64 source positions of the same inverse model + the same Newton steps."""
    px, py = output_positions(u.size, u.forward.centre, u.scale)
    x, y = u.inverse.apply(px, py)
    return refine_newton(u.forward, px, py, x, y, u.refine)


def reference_output(u: Undistorter, image):
    x, y = source_positions(u)
    vals = remap_bilinear(image, x, y, u.border, u.border_value)
    return to_dtype(vals, u.dtype)


def assert_close_to_reference(got, ref, dtype):
    dt = np.dtype(dtype)
    assert got.shape == ref.shape and got.dtype == ref.dtype
    if dt.kind == "u":
        diff = np.abs(got.astype(np.int64) - ref.astype(np.int64))
        assert diff.max() <= 1, f"max |diff| {diff.max()} LSB at {np.unravel_index(diff.argmax(), diff.shape)}"
    else:
        diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
        assert diff.max() <= 1e-4, f"max |diff| {diff.max()} (range 1)"


# ---------------------------------------------------------------- resampling
@pytest.mark.parametrize("framing", FRAMINGS)
@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("channels", CHANNELS)
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
@pytest.mark.parametrize("lens", ["mild", "strong"])
def test_matches_reference(device, lens, dtype, channels, border, framing):
    u = Undistorter(calibration(lens), channels=channels, dtype=dtype, framing=framing,
                    border=border, border_value=BORDER_VALUES[dtype], device=device)
    shape = (H, W) if channels == 1 else (H, W, channels)
    img = textured(shape, dtype, seed=channels)
    got = u(img)
    ref = reference_output(u, img)
    assert_close_to_reference(got, ref, dtype)
    # the constant border is really exercised (fit shows outside the source)
    if border == "constant" and framing == "fit":
        assert np.count_nonzero(got == np.asarray(BORDER_VALUES[dtype], dtype)) > 0


@pytest.mark.parametrize("vector_width", [1, 4, 8])
@pytest.mark.parametrize("dtype, channels, border", [
    (np.uint8, 1, "constant"), (np.uint8, 3, "replicate"), (np.uint8, 4, "constant"),
    (np.uint16, 3, "constant"), (np.float32, 4, "replicate"), (np.float32, 1, "constant"),
])
def test_portable_code_paths(device, monkeypatch, vector_width, dtype, channels, border):
    """Every vector width (GPUs use 1 pixel per work item, CPUs 8) gives the
    same results on every device, also at a width that is not a multiple of
    the vector width (the unaligned store path); one-pixel RGBA (vector
    loads) equals the one-channel kernel per channel, bit for bit."""
    monkeypatch.setattr(engine_mod, "CPU_VECTOR_WIDTH", vector_width)
    monkeypatch.setattr(engine_mod, "GPU_VECTOR_WIDTH", vector_width)
    w, h = 157, 61                      # not a multiple of any vector width
    cal = calibration("strong", (w, h))
    u = Undistorter(cal, channels=channels, dtype=dtype, framing="fit", border=border,
                    border_value=BORDER_VALUES[dtype], refine=1, device=device)
    assert u.vector_width == vector_width
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = textured(shape, dtype, seed=11)
    out = u(img)
    assert_close_to_reference(out, reference_output(u, img), dtype)
    if channels == 4 and vector_width == 1:
        # one pixel per work item (the GPU layout): RGBA taps are whole-pixel
        # vector loads, Eq 2-2 on float4; each channel is bit-identical to the
        # one-channel kernel (the same coordinate code, the per-channel gather)
        grey = Undistorter(cal, channels=1, dtype=dtype, framing="fit", border=border,
                           border_value=BORDER_VALUES[dtype], refine=1, device=device)
        for c in range(4):
            assert np.array_equal(out[..., c], grey(np.ascontiguousarray(img[..., c]))), c


@pytest.mark.parametrize("lens", ["gain-conic", "gain-zero-order", "gain-first-order", "gain-sine"])
@pytest.mark.parametrize("refine", [0, 1, 2])
def test_gains_maps_match_float64(device, lens, refine):
    """Both the inverse's and the forward's gain (the Newton steps) match the float64 model."""
    u = Undistorter(calibration(lens), refine=refine, device=device)
    assert u.inverse.gain.kind == lens.split("-", 1)[1]
    mx, my = u.maps()
    x, y = source_positions(u)
    e = np.hypot(mx - x, my - y)
    assert e.max() < 1e-4, e.max()
    img = textured((H, W, 3), np.uint8, seed=refine)
    u3 = Undistorter(calibration(lens), channels=3, refine=refine, device=device)
    assert_close_to_reference(u3(img), reference_output(u3, img), np.uint8)


# ------------------------------------------------------------- mapping error
@pytest.mark.parametrize("lens", ["mild", "strong"])
@pytest.mark.parametrize("refine", [0, 1, 2])
def test_maps_within_reported_error(device, lens, refine):
    u = Undistorter(calibration(lens), refine=refine, device=device)
    me = u.mapping_error
    assert set(me) >= {"rms_px", "max_px", "pixels", "refine"}
    assert me["refine"] == refine and me["pixels"] == W * H and me["stride"] == 1
    mx, my = u.maps()
    assert mx.dtype == np.float32 and mx.shape == (H, W) and my.shape == (H, W)
    px, py = output_positions(u.size, u.forward.centre, u.scale)
    exact = invert(u.forward, px, py)
    assert exact.n_failed == 0
    e = np.hypot(mx - exact.x, my - exact.y)
    assert e.max() <= me["max_px"] * (1 + 1e-6) + 1e-9      # Newton residual 1e-10 px
    assert abs(np.sqrt(np.mean(e * e)) - me["rms_px"]) <= 1e-9 + 1e-6 * me["rms_px"]
    if refine == 2:
        assert me["max_px"] <= 0.01


@pytest.mark.parametrize("framing", FRAMINGS)
@pytest.mark.parametrize("lens", ["mild", "strong"])
def test_auto_refine_picks_fewest_steps(device, lens, framing):
    u = Undistorter(calibration(lens), framing=framing, device=device)
    assert u.refine == u.mapping_error["refine"]
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    if u.refine > 0:
        fewer = Undistorter(calibration(lens), framing=framing, refine=u.refine - 1, device=device)
        assert fewer.mapping_error["max_px"] > engine_mod.REFINE_TOLERANCE_PX
    if lens == "strong":
        assert u.refine >= 1           # the closed form alone misses 0.01 px on this lens


def _bad_inverse_calibration():
    strong = _lens("strong")
    # an inverse with K1 of the wrong sign (the strong lens's is 4e-5 px^-2, the
    # inverse's about -4e-5): 0.31 px off after 4 steps in float64
    return Calibration((W, H), strong, inverse=BrownModel(strong.centre, (8e-5,), ()),
                       domain={"framing": "same", "scale": 1.0})


def test_auto_refine_warns_when_the_most_steps_miss(device, caplog, monkeypatch):
    """With the stored inverse only (HIGHER_INVERSE off), a closed form that 4
    steps cannot bring within the tolerance: MAX_REFINE steps and a warning."""
    monkeypatch.setattr(engine_mod, "HIGHER_INVERSE", 0)
    with caplog.at_level(logging.WARNING, logger="unbend.host.engine"):
        u = Undistorter(_bad_inverse_calibration(), device=device)
    assert u.refine == engine_mod.MAX_REFINE
    assert u.mapping_error["max_px"] > engine_mod.REFINE_TOLERANCE_PX
    assert any("Newton steps" in r.getMessage() for r in caplog.records)


def test_auto_takes_a_higher_order_inverse_where_it_saves_steps(device, caplog, monkeypatch):
    """refine='auto' on a Brown calibration tries the inverse refitted with two
    more radial terms (the same tangential terms and gain) and takes it where it
    needs fewer Newton steps within the tolerance and no more than 1.25x the
    error (engine.HIGHER_INVERSE).  The suite's wide lens with the first-order
    gain at 512x384: R3P2 needs 2 steps, R5P2 1, at no loss of accuracy; the
    plan, info() and an engine whose format the first image fixes
    (plan.with_format) carry the refitted inverse, and the kernel's positions
    are measured against the exact inverse as before.  A stored inverse that 4
    steps cannot correct (K1 of the wrong sign) is replaced the same way, and
    then nothing warns."""
    from unbend.workflows.bench_lenses import suite_calibration

    cal = suite_calibration("wide-first-order", (512, 384))
    with monkeypatch.context() as m:
        m.setattr(engine_mod, "HIGHER_INVERSE", 0)
        plain = Undistorter(cal, device=device)
    u = Undistorter(cal, device=device)
    assert (plain.refine, plain.info()["inverse_model"]) == (2, "R3P2+first-order")
    assert (u.refine, u.info()["inverse_model"]) == (1, "R5P2+first-order")
    assert u.plan.inverse is u.inverse and len(u.inverse.radial) == 5
    assert cal.inverse is not u.inverse and len(cal.inverse.radial) == 3      # not changed
    err, err0 = u.mapping_error["max_px"], plain.mapping_error["max_px"]
    assert err <= engine_mod.REFINE_TOLERANCE_PX and err <= 1.25 * err0
    # the same positions as the exact inverse, through the image kernel too
    img = textured((384, 512), np.uint8, seed=4)
    assert np.abs(u(img).astype(int) - plain(img).astype(int)).max() <= 2
    late = Undistorter(cal, dtype=None, device=device)       # the format from the first image
    late(img)
    assert late.plan.inverse is late.inverse and late.info()["inverse_model"] == "R5P2+first-order"
    with caplog.at_level(logging.WARNING, logger="unbend.host.engine"):
        fixed = Undistorter(_bad_inverse_calibration(), device=device)
    assert fixed.refine < engine_mod.MAX_REFINE and len(fixed.inverse.radial) == 3
    assert fixed.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    assert not any("Newton steps" in r.getMessage() for r in caplog.records)


def test_auto_chains_higher_order_inverses_while_they_save_steps(device, monkeypatch):
    """Framed to fit, the suite's wide lens at 384x288 needs 4 Newton steps with R3P2
    (measured 9.8e-3 px on the dense lattice); the search takes an inverse with two more
    radial terms, then starts again from it (R5, R7, R9: up to MAX_TERMS), each round
    keeping the lattice layout, while a round saves steps within the bound the plan's
    inverse set: R9P3 with 1 step (measured 9.6e-3 px).  The exact reference is computed
    once for all the candidates (cached by the forward model and the frame)."""
    from unbend.workflows.bench_lenses import suite_calibration

    cal = suite_calibration("wide", (384, 288))
    with monkeypatch.context() as m:
        m.setattr(engine_mod, "HIGHER_INVERSE", 0)
        plain = Undistorter(cal, framing="fit", device=device)
    if plain.pixels_per_item != 64:
        pytest.skip("the lattice is for CPU devices")
    calls = []
    real = engine_mod.invert
    monkeypatch.setattr(engine_mod, "invert", lambda *a, **k: calls.append(1) or real(*a, **k))
    u = Undistorter(cal, framing="fit", device=device)
    assert plain.refine == 4 and u.refine < 4 and len(u.inverse.radial) > 5     # two rounds or more
    assert u._extra_options == plain._extra_options
    err, err0 = u.mapping_error["max_px"], plain.mapping_error["max_px"]
    assert err <= engine_mod.REFINE_TOLERANCE_PX and err <= max(1.25 * err0, 2.5e-3)
    assert calls == []                           # the reference of `plain` served every candidate


@pytest.mark.parametrize("size", [(128, 96), (300, 180)])
def test_auto_refine_takes_more_steps_for_a_wide_lens_framed_to_fit(device, size, monkeypatch):
    """framing='fit' on a wide lens refits the closed form over a wider field,
    where it is far off (the suite's wide lens, 128x96: 0.46 px after 2 steps
    in float64); refine='auto' goes on past 2 steps until the kernel is within
    the tolerance, rather than keeping 2 with a warning.  At 300x180 (the
    lattice layout; not a whole number of 64-pixel items wide, so no full
    lattice) the Newton correction is too large to interpolate (measured 0.41
    px with 4 steps on the lattice), so auto takes the steps at every pixel
    (-DNO_LATTICE, measured 5e-5 px), gain or no gain.  With the plan's R3P2
    inverse (HIGHER_INVERSE off: a higher-order one needs fewer steps here)."""
    from unbend.workflows.bench_lenses import suite_calibration

    monkeypatch.setattr(engine_mod, "HIGHER_INVERSE", 0)
    u = Undistorter(suite_calibration("wide", size), framing="fit", device=device)
    assert u.scale < 0.5
    assert u._twin_max_error(2) > 10 * engine_mod.REFINE_TOLERANCE_PX
    assert 3 <= u.refine <= engine_mod.MAX_REFINE
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    if u.pixels_per_item == 64:
        assert u._extra_options == ["-DNO_LATTICE=1"] and "lattice" not in u.features


def test_cli_refine_steps_follow_the_engine():
    """--refine takes exactly the step counts the engine does (0..MAX_REFINE)."""
    from unbend.cli.correct import REFINE_STEPS

    assert REFINE_STEPS == tuple(str(i) for i in range(engine_mod.MAX_REFINE + 1))


def test_refit_beats_extrapolation(device):
    """An inverse fitted for 'fit' beats the 'same' inverse used at the 'fit' scale."""
    cal = calibration("strong")
    refit = Undistorter(cal, framing="fit", refine=0, device=device)
    same_inv, _ = cal.inverse_for("same")
    extrap_cal = Calibration(cal.image_size, cal.forward, inverse=same_inv,
                             domain={"framing": "fit", "scale": refit.scale})
    extrap = Undistorter(extrap_cal, framing="fit", refine=0, device=device)
    assert extrap.inverse is same_inv and extrap.scale == refit.scale
    a, b = refit.mapping_error, extrap.mapping_error
    assert a["max_px"] < 0.5 * b["max_px"], (a, b)
    assert a["rms_px"] < 0.5 * b["rms_px"], (a, b)


def test_large_frame_precision(device):
    """Float32 stays within 1e-3 px of the float64 evaluation of the same model
    (+ the same Newton steps) on a 4096x4096 frame; the kernel computes every
    pixel, the comparison uses a strided subset."""
    size = (4096, 4096)
    Ln = 0.5 * math.hypot(*size)
    fwd = BrownModel((2049.37, 2046.81), (0.35 / Ln ** 2, 0.15 / Ln ** 4), (0.002 / Ln, -0.001 / Ln),
                     Gain("conic", {"b": 1.05, "alpha": 0.3}))
    cal = Calibration(size, fwd)
    for refine in (0, 2):
        u = Undistorter(cal, refine=refine, device=device)
        mx, my = u.maps()
        assert mx.shape == (4096, 4096)
        s = 13
        px, py = output_positions(size, fwd.centre, u.scale)
        px, py = px[::s, ::s], py[::s, ::s]
        x, y = u.inverse.apply(px, py)
        x, y = refine_newton(fwd, px, py, x, y, refine)
        e = np.hypot(mx[::s, ::s] - x, my[::s, ::s] - y)
        assert e.max() < 1e-3, e.max()
        # the last row / column too (the corners are the worst conditioned)
        for sl in (np.s_[-1, :], np.s_[:, -1]):
            pxe, pye = output_positions(size, fwd.centre, u.scale)
            xe, ye = u.inverse.apply(pxe[sl], pye[sl])
            xe, ye = refine_newton(fwd, pxe[sl], pye[sl], xe, ye, refine)
            assert np.hypot(mx[sl] - xe, my[sl] - ye).max() < 1e-3


def test_large_frame_uses_stride(device, monkeypatch):
    monkeypatch.setattr(engine_mod, "FULL_CHECK_PIXELS", 100 * 60)
    u = Undistorter(calibration("mild"), device=device)
    me = u.mapping_error
    assert me["stride"] == 2 and me["pixels"] == 60 * 80


# ----------------------------------------------------------------- round trip
@pytest.mark.parametrize("dtype", [np.float32, np.uint8], ids=lambda d: np.dtype(d).name)
@pytest.mark.parametrize("lens", ["mild", "strong", "gain-conic"])
def test_round_trip(device, lens, dtype):
    """Distort an ideal smooth image with a known forward model, correct it,
    compare with the ideal in the valid interior."""
    fwd = _lens(lens)

    def ideal(x, y):
        return 0.5 + 0.3 * np.sin(2 * np.pi * x / 57.0 + 0.4) * np.cos(2 * np.pi * y / 47.0) + \
            0.1 * x / W

    yd, xd = np.mgrid[0:H, 0:W].astype(np.float64)
    ux, uy = fwd.apply(xd, yd)                          # where each distorted pixel belongs
    distorted = ideal(ux, uy)
    scale = np.iinfo(dtype).max if np.dtype(dtype).kind == "u" else 1.0
    img = to_dtype(distorted * scale, dtype)
    u = Undistorter(calibration(lens), dtype=dtype, device=device)
    out = u(img).astype(np.float64) / scale
    mx, my = u.maps()
    valid = (mx >= 1) & (mx <= W - 2) & (my >= 1) & (my <= H - 2)
    assert valid.mean() > 0.6
    q_y, q_x = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = ideal(q_x, q_y)
    err = np.abs(out - truth)[valid]
    # bilinear interpolation error of this pattern, |f''| h^2 / 4 ~ 0.3 (2 pi / 47)^2 / 4 ~ 0.0014,
    # grows with the square of the lens's compression (about 2 at the strong lens's corners);
    # integer types add up to one LSB of rounding (once when rendering, once when correcting)
    lsb = 1.0 / scale if np.dtype(dtype).kind == "u" else 0.0
    assert err.max() < 0.006 + lsb, err.max()
    assert np.sqrt(np.mean(err ** 2)) < 0.0015 + 0.5 * lsb
    # and the uncorrected image is far off (the test has power)
    assert np.abs(distorted - truth)[valid].max() > 0.1


# ------------------------------------------------------------------ interface
@pytest.mark.parametrize("path", ["copy", "map", "direct"])
def test_layouts_and_out(device, monkeypatch, path):
    """Every layout of image and out on each memory path: copies in and out of
    engine buffers, zero copy with the result mapped, and zero copy waiting for
    the kernel alone (PoCL's CPU devices, SKIP_MAP_ON_POCL_CPU)."""
    monkeypatch.setattr(engine_mod, "USE_ZERO_COPY", path != "copy")
    monkeypatch.setattr(engine_mod, "SKIP_MAP_ON_POCL_CPU", path == "direct")
    cal = calibration("mild")
    u1 = Undistorter(cal, device=device)
    assert not u1.direct_host or path == "direct"
    if path == "direct" and not u1.direct_host:
        pytest.skip(f"not a PoCL CPU device: {u1.device.name}")
    img = textured((H, W), np.uint8, seed=5)
    ref = u1(img)
    if path != "copy":
        # the same bytes as the copy path's (engine buffers, copied in and out)
        monkeypatch.setattr(engine_mod, "USE_ZERO_COPY", False)
        assert np.array_equal(Undistorter(cal, device=device)(img), ref)
        monkeypatch.setattr(engine_mod, "USE_ZERO_COPY", True)
    assert ref.shape == (H, W)
    out3 = u1(img[:, :, None])                              # HxWx1 accepted
    assert out3.shape == (H, W, 1) and np.array_equal(out3[..., 0], ref)
    big = np.zeros((H, 2 * W), np.uint8)
    big[:, ::2] = img
    assert np.array_equal(u1(big[:, ::2]), ref)             # non-contiguous input
    ro = img.copy()
    ro.flags.writeable = False
    assert np.array_equal(u1(ro), ref)                      # read-only input
    fortran = np.asfortranarray(img)
    assert np.array_equal(u1(fortran), ref)
    out = np.empty((H, W), np.uint8)
    assert u1(img, out=out) is out and np.array_equal(out, ref)
    outbig = np.zeros((H, 2 * W), np.uint8)
    res = u1(img, out=outbig[:, 1::2])                      # non-contiguous out
    assert np.array_equal(res, ref) and np.array_equal(outbig[:, 1::2], ref)
    inplace = img.copy()
    assert u1(inplace, out=inplace) is inplace and np.array_equal(inplace, ref)   # out is the input
    raw = np.zeros(H * W + 3, np.uint8)
    odd = raw[3:].reshape(H, W)                             # start not 4-byte aligned
    odd[...] = img
    oddout = np.zeros(H * W + 5, np.uint8)[5:].reshape(H, W)
    assert np.array_equal(u1(odd), ref) and np.array_equal(u1(odd, out=oddout), ref)
    f4 = textured((H, W, 4), np.float32, seed=7)
    u4 = Undistorter(cal, channels=4, dtype=np.float32, device=device)
    ref4 = u4(f4)
    rawf = np.zeros(H * W * 4 + 1, np.float32)
    oddf = rawf[1:].reshape(H, W, 4)                        # float4 pixels not 16-byte aligned
    oddf[...] = f4
    assert np.array_equal(u4(oddf), ref4)
    rgb = textured((H, W, 3), np.uint8, seed=6)
    u3 = Undistorter(cal, channels=3, device=device)
    ref3 = u3(rgb)
    assert np.array_equal(u3(np.ascontiguousarray(rgb[:, :, ::-1])[:, :, ::-1]), ref3)


def test_same_arrays_again_only_launch_and_see_new_content(device):
    """A second call with the same image and out memory launches the kernel on
    the last call's buffers (REUSE_FRAME_BUFFERS, PoCL's CPU devices): the
    frame's new content is read, and any change of memory, layout or write
    flag goes through the checks again."""
    cal = calibration("mild")
    u = Undistorter(cal, device=device)
    if not u.direct_host:
        pytest.skip(f"not a PoCL CPU device: {u.device.name}")
    fresh = Undistorter(cal, device=device)
    img = textured((H, W), np.uint8, seed=11)
    out = np.empty((H, W), np.uint8)
    assert u(img, out=out) is out and np.array_equal(out, fresh(img))
    assert u._fast is not None                                  # kept for the next call
    img[...] = textured((H, W), np.uint8, seed=12)               # the next frame, same array
    assert u(img, out=out) is out and np.array_equal(out, fresh(img))
    view = img[:]                                               # another object, same memory
    assert u(view, out=out) is out and np.array_equal(out, fresh(img))
    other = np.empty_like(out)                                  # another out: rechecked, kept
    assert np.array_equal(u(img, out=other), out)
    assert u._fast is not None and u._fast.args[1][0][0] == other.__array_interface__["data"][0]
    assert len(u._fast.dst) == 2 and len(u._fast.src) == 1      # both outs kept
    other.flags.writeable = False                               # write flag changed: refused
    with pytest.raises(ImageError, match="read-only"):
        u(img, out=other)
    assert u._fast is not None                                  # the state is still the old one
    img.shape = (W, H)                                          # layout changed in place
    with pytest.raises(ImageError, match="size"):
        u(img, out=out.reshape(W, H))
    img.shape = (H, W)
    img.dtype = np.int8                                         # dtype changed in place
    with pytest.raises(ImageError, match="int8"):
        u(img, out=out)
    img.dtype = np.uint8
    assert u(img, out=out) is out and np.array_equal(out, fresh(img))
    res = u(img)                                                # a result array of its own:
    assert np.array_equal(res, fresh(img)) and u._fast is None  # nothing held

def test_rotating_arrays_only_launch(device, monkeypatch):
    """A stream that rotates through a few images and outs (double buffering, unbend
    video's rings) launches on kept buffers (engine.FRAME_BUFFER_ARRAYS per side), any
    image with any out: each result is the fresh engine's.  An image that is also the
    out (in place), or an out overlapping the image, goes through the checks (a copy),
    and then nothing is kept; more arrays than the limit drop the oldest; a byte cap
    keeps fewer."""
    cal = calibration("mild")
    u = Undistorter(cal, device=device)
    if not u.direct_host:
        pytest.skip(f"not a PoCL CPU device: {u.device.name}")
    fresh = Undistorter(cal, device=device)
    imgs = [textured((H, W), np.uint8, seed=20 + i) for i in range(3)]
    outs = [np.empty((H, W), np.uint8) for _ in range(2)]
    wraps = []
    real = Undistorter._wrap
    monkeypatch.setattr(Undistorter, "_wrap", lambda self, f, a: wraps.append(self is u) or real(self, f, a))
    for k in range(12):
        img, out = imgs[k % 3], outs[k % 2]
        img[0, k] ^= 0xFF                                        # new content, same memory
        assert u(img, out=out) is out and np.array_equal(out, fresh(img))
    assert len(u._fast.src) == 3 and len(u._fast.dst) == 2
    assert sum(wraps) == 5                      # 12 calls, 3 + 2 buffers wrapped (and kept)
    # in place: the checks copy the image, and nothing is kept
    a = imgs[0].copy()
    ref = fresh(a)
    assert np.array_equal(u(a, out=a), ref) and u._fast is None
    # an out overlapping a kept image (ping-pong arrays: each kept as image and as out)
    b, c = imgs[1].copy(), imgs[2].copy()
    u(b, out=c)
    u(c, out=b)
    assert u._fast is not None and len(u._fast.src) == 2 and len(u._fast.dst) == 2
    ref = fresh(b)
    assert np.array_equal(u(b, out=b), ref)                     # both kept, yet the same memory
    monkeypatch.setattr(engine_mod, "FRAME_BUFFER_ARRAYS", 2)
    for i in range(4):
        u(imgs[i % 3], out=outs[i % 2])
    assert len(u._fast.src) == 2
    monkeypatch.setattr(engine_mod, "FRAME_BUFFER_BYTES", H * W)   # one frame's bytes
    u(imgs[0].copy(), out=np.empty_like(outs[0]))
    assert len(u._fast.src) == 1 and len(u._fast.dst) == 1
    assert u._fast.nbytes == 2 * H * W


@pytest.mark.parametrize("image, message", [
    (np.zeros((H, W), np.uint16), "expected uint8 HxWx3, got uint16 (120, 160)"),
    (np.zeros((H, W, 3), np.uint16), "expected uint8 HxWx3, got uint16 (120, 160, 3)"),
    (np.zeros((H, W, 4), np.uint8), "expected uint8 HxWx3, got uint8 (120, 160, 4)"),
    (np.zeros((H, W), np.uint8), "expected uint8 HxWx3, got uint8 (120, 160)"),
    (np.zeros((H, W, 3, 1), np.uint8), "got uint8 (120, 160, 3, 1)"),
    (np.zeros((W, H, 3), np.uint8), "expected size 160x120"),
    (np.zeros((H + 1, W, 3), np.uint8), "got 160x121"),
    ([[1, 2], [3, 4]], "numpy array"),
])
def test_bad_images(device, image, message):
    u = Undistorter(calibration("mild"), channels=3, dtype=np.uint8, device=device)
    with pytest.raises(ImageError, match=message.replace("(", r"\(").replace(")", r"\)")):
        u(image)


def test_bad_out(device):
    u = Undistorter(calibration("mild"), device=device)
    img = textured((H, W), np.uint8)
    for out in (np.empty((H, W), np.uint16), np.empty((H, W + 1), np.uint8), "x"):
        with pytest.raises(ImageError, match="out"):
            u(img, out=out)
    ro = np.empty((H, W), np.uint8)
    ro.flags.writeable = False
    with pytest.raises(ImageError, match="writeable"):
        u(img, out=ro)


@pytest.mark.parametrize("kwargs, match", [
    ({"channels": 2}, "channels"), ({"channels": True}, "channels"),
    ({"dtype": np.int32}, "dtype"), ({"dtype": "complex64"}, "dtype"),
    ({"framing": "zoom"}, "framing"), ({"border": "wrap"}, "border"),
    ({"border_value": float("nan")}, "border_value"),
    ({"border_value": 300, "dtype": np.uint8}, "border_value"),   # (no dtype: the first image's)
    ({"refine": 5}, "refine"), ({"refine": True}, "refine"), ({"refine": "2"}, "refine"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Undistorter(calibration("mild"), **kwargs)


def test_calibration_path_and_info(device, tmp_path):
    p = tmp_path / "cal.json"
    save_calibration(calibration("mild"), p)
    u = Undistorter(str(p), channels=4, dtype=np.uint16, device=device)
    img = textured((H, W, 4), np.uint16, seed=3)
    assert_close_to_reference(u(img), reference_output(u, img), np.uint16)
    info = u.info()
    for key in ("device", "refine", "mapping_error", "scale", "framing", "memory_bytes"):
        assert key in info
    # on host-memory devices the kernel works in the caller's arrays
    assert info["memory_bytes"] == (0 if info["zero_copy"] else 2 * W * H * 4 * 2)
    assert info["refine"] == u.refine and info["framing"] == "same" and info["scale"] == 1.0
    # the paths the program compiled, as its features kernel reports them
    assert info["features"] == u.features and set(u.features) <= set(FEATURES)
    assert info["portable"] is False and info["addons"] == (["x86"] if u.addons else [])
    with pytest.raises(CalibrationError):
        Undistorter(str(tmp_path / "missing.json"), device=device)


def test_unbend_info_shows_the_kernel_paths(device, capsys, monkeypatch):
    """``unbend info`` builds the kernel on each device and lists the optional
    paths its compiler built (the features kernel), text and JSON."""
    import json

    from unbend.cli.main import main

    monkeypatch.setenv("PYOPENCL_CTX", device)
    assert main(["info", "--json"]) == 0
    rows = [d for d in json.loads(capsys.readouterr().out)["devices"] if d.get("device")]
    assert rows and all(set(d["kernel"]["features"]) <= set(FEATURES) for d in rows)
    assert main(["info"]) == 0
    assert "kernel paths (uint8 grey, 1920x1080, refine 1" in capsys.readouterr().out


@pytest.mark.parametrize("zero_copy", [False, True])
def test_no_allocation_per_call(device, monkeypatch, zero_copy):
    """Copy path: the two frame buffers are allocated once.  Zero-copy path
    (host-memory devices): no device memory at all, each call wraps the
    caller's input and the result array (CL_MEM_USE_HOST_PTR)."""
    import pyopencl as cl

    monkeypatch.setattr(engine_mod, "USE_ZERO_COPY", zero_copy)
    u = Undistorter(calibration("mild"), channels=3, device=device)
    img = textured((H, W, 3), np.uint8)
    first = u(img)
    buffers = u._buffers
    created = []
    real = cl.Buffer

    def counting(*a, **k):
        created.append((a, k))
        return real(*a, **k)

    monkeypatch.setattr(cl, "Buffer", counting)
    results = [u(img) for _ in range(5)]
    assert all(np.array_equal(r, first) for r in results)
    assert u._buffers is buffers
    if not u.zero_copy:
        assert created == []
    else:
        assert buffers is None and len(created) == 10
        hosts = [k["hostbuf"] for a, k in created]
        assert all(a[1] & cl.mem_flags.USE_HOST_PTR for a, k in created)
        assert all(np.shares_memory(h, img) for h in hosts[0::2])
        assert all(np.shares_memory(h, r) for h, r in zip(hosts[1::2], results))


def test_threads_share_one_engine(device):
    u = Undistorter(calibration("strong"), channels=3, device=device)
    imgs = [textured((H, W, 3), np.uint8, seed=s) for s in range(6)]
    expected = [u(im) for im in imgs]
    results: dict = {}
    errors = []

    def work(t):
        try:
            for rep in range(4):
                i = (t + rep) % len(imgs)
                results[(t, rep)] = (i, u(imgs[i]))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for i, out in results.values():
        assert np.array_equal(out, expected[i])


def test_maps_work_with_cv2(device):
    cv2 = pytest.importorskip("cv2")
    u = Undistorter(calibration("mild"), device=device)
    img = textured((H, W), np.float32, seed=9)
    mx, my = u.maps()
    cvout = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    uf = Undistorter(calibration("mild"), dtype=np.float32, device=device)
    # OpenCV quantises the interpolation weights to 1/32 px: a loose comparison
    assert np.abs(uf(img) - cvout)[2:-2, 2:-2].max() < 0.1


# -------------------------------------------------------------------- context
def test_list_devices():
    from unbend.host.context import list_devices

    try:
        rows = list_devices()
    except Exception as e:
        pytest.skip(f"no OpenCL platform: {e}")
    keys = {"platform", "device", "type", "version", "driver", "compute_units",
            "global_mem_bytes", "max_alloc_bytes", "max_image_size"}
    for r in rows:
        if r.get("device"):
            assert keys <= set(r)
            assert r["compute_units"] >= 1 and len(r["max_image_size"]) == 2


def test_select_device_forms(device, monkeypatch):
    import pyopencl as cl

    from unbend.errors import OpenCLError
    from unbend.host import context as ctxmod

    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    pi, di = (int(s) for s in device.split(":"))
    plat = cl.get_platforms()[pi]
    dev = plat.get_devices()[di]
    assert ctxmod.select_device(device) == dev
    assert ctxmod.select_device(dev) == dev
    ctx = ctxmod.get_context(device)
    assert ctxmod.get_context(device) is ctx                    # one shared context per device
    assert ctxmod.select_device(ctx) == dev
    q = ctxmod.get_queue(device)
    assert ctxmod.select_device(q) == dev and ctxmod.get_queue(q) is q
    if len(plat.get_devices()) == 1:
        assert ctxmod.select_device(plat.name.upper()) == dev         # substring, any case
        assert ctxmod.select_device(f"{pi}") == dev
    if "pocl" in (plat.vendor + plat.name).lower():
        assert ctxmod.select_device("pocl").platform == plat
    same_name = [d for p in cl.get_platforms() for d in p.get_devices() if d.name == dev.name]
    if len(same_name) == 1 and dev.name.lower() not in " ".join(
            (p.name + p.vendor).lower() for p in cl.get_platforms()):
        assert ctxmod.select_device(dev.name.strip().lower()) == dev      # a device name
    monkeypatch.setenv("PYOPENCL_CTX", device)
    assert ctxmod.select_device(None) == dev
    monkeypatch.setenv("PYOPENCL_CTX", "no-such-platform-xyz")
    with pytest.raises(OpenCLError, match="no-such-platform-xyz"):
        ctxmod.select_device(None)
    with pytest.raises(OpenCLError, match="out of range"):
        ctxmod.select_device("99:0")
    with pytest.raises(OpenCLError, match="expected"):
        ctxmod.select_device(3.5)
    # the engine takes a queue as is (e.g. one with profiling)
    pq = ctxmod.get_queue(device, profiling=True)
    u = Undistorter(calibration("mild"), device=pq)
    assert u.queue is pq
    u(textured((H, W), np.uint8))
    assert u.last_event.profile.end >= u.last_event.profile.start


class _FakePlatform:
    def __init__(self, name):
        self.name = name
        self.vendor = "fake vendor"

    def get_devices(self):
        import pyopencl as cl

        raise cl.LogicError("clGetDeviceIDs failed: DEVICE_NOT_FOUND")


def test_no_platform(monkeypatch):
    import pyopencl as cl

    from unbend.errors import NoPlatformError
    from unbend.host import context as ctxmod

    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(cl, "get_platforms", lambda: [])
    with pytest.raises(NoPlatformError, match=r"pip install \"unbend\[pocl\]\"") as ei:
        ctxmod.select_device()
    assert "pocl-binary-distribution" in str(ei.value) and "pocl-opencl-icd" in str(ei.value)
    with pytest.raises(NoPlatformError):
        ctxmod.list_devices()

    def raising():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")

    monkeypatch.setattr(cl, "get_platforms", raising)
    with pytest.raises(NoPlatformError, match="pip install"):
        Undistorter(calibration("mild"))


def test_platform_without_devices(monkeypatch):
    import pyopencl as cl

    from unbend.errors import NoPlatformError, OpenCLError
    from unbend.host import context as ctxmod

    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(cl, "get_platforms", lambda: [_FakePlatform("Empty Platform")])
    with pytest.raises(OpenCLError, match="Empty Platform") as ei:
        ctxmod.select_device()
    assert not isinstance(ei.value, NoPlatformError)
    with pytest.raises(OpenCLError, match="Empty Platform"):
        ctxmod.select_device("0:0")
    with pytest.raises(OpenCLError, match="Empty Platform"):
        ctxmod.select_device("empty")
    rows = ctxmod.list_devices()
    assert rows[0]["device"] is None and rows[0]["platform"] == "Empty Platform"


def test_without_pyopencl(monkeypatch):
    import sys

    from unbend.errors import NoPlatformError
    from unbend.host import context as ctxmod

    monkeypatch.setitem(sys.modules, "pyopencl", None)
    with pytest.raises(NoPlatformError, match="pip install"):
        ctxmod.select_device()


@pytest.mark.parametrize("lens, framing", [("mild", "same"), ("strong", "fit"), ("gain-sine", "fill")])
def test_maps_are_what_the_kernel_samples(device, lens, framing):
    """Undistorting the ramps I = x and I = y returns the source positions
    themselves (bilinear interpolation is exact on a linear function), so the
    undistort kernel samples exactly where maps() says."""
    cal = calibration(lens)
    u = Undistorter(cal, channels=3, dtype=np.float32, framing=framing, border="replicate",
                    device=device)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ramps = np.stack([xx, yy, xx + yy], -1)
    out = u(ramps)
    mx, my = u.maps()
    inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    assert inside.mean() > 0.6
    # float32 rounding of x0 + w (values up to 160): a few ulps
    assert np.abs(out[..., 0] - mx)[inside].max() < 1e-4
    assert np.abs(out[..., 1] - my)[inside].max() < 1e-4


def require_feature(u: Undistorter, feature: str) -> None:
    """Skip, saying why, where ``u``'s program did not compile ``feature``
    (its ``features`` kernel says which paths it has): a test of that path
    would compare two builds of the same code."""
    if feature not in u.features:
        what = FEATURES[feature][2]
        fmt = (f"{u.dtype.name} x {u.channels}" if u.dtype is not None and u.channels is not None
               else "the format of its first image")
        pytest.skip(f"{feature} ({what}) is not compiled for {u.device.name.strip()!r}, "
                    f"{fmt}, VW {u.vector_width}, PPW "
                    f"{u.pixels_per_item}: compiled {u.features or 'no optional path'}")


def _fast_path_is_bit_identical(device, monkeypatch, channels, dtype, feature, lanes, span, room,
                                seed, applies, short=None):
    """A fast sampling path (``feature``) gives exactly the bytes of the
    kernel built with its switch (which turns it off), on a strong lens where
    some groups of ``lanes`` pixels fit its window (every lane's pair within
    ``span`` pixels of the first lane's, two top rows, ``room`` pixels of
    row) and some do not, counted from the engine's maps (where
    ``applies(engine)``).  ``short``: the (span, room) of a shorter window
    tried first; then some groups fit it and some fit only the longer one.
    Skips where the device did not compile the path."""
    option = f"-D{FEATURES[feature][1]}=1"
    w, h = 203, 117
    L = 0.5 * math.hypot(w, h)
    cal = Calibration((w, h), BrownModel((w / 2 + 9.3, h / 2 - 5.1), (0.35 / L ** 2, 0.1 / L ** 4),
                                         (4e-3 / L, -3e-3 / L)))
    shape = (h, w) if channels == 1 else (h, w, channels)
    rng = np.random.default_rng(seed)
    img = (rng.random(shape).astype(dtype) if dtype == np.float32 else
           rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True, dtype=dtype))
    # 'fill': output edges map to the source edges, where the windows would
    # leave the image and the per-lane loads take over
    fast = Undistorter(cal, channels=channels, dtype=dtype, refine=1, framing="fill",
                       device=device)
    require_feature(fast, feature)
    real = engine_mod.get_program
    monkeypatch.setattr(engine_mod, "get_program",
                        lambda ctx, src, opts=(): real(ctx, src, list(opts) + [option]))
    plain = Undistorter(cal, channels=channels, dtype=dtype, refine=1, framing="fill",
                        device=device)
    assert feature not in plain.features          # the switch turned it off
    assert np.array_equal(fast(img), plain(img))
    if applies(fast):
        mx, my = fast.maps()
        x0, y0 = np.floor(mx).astype(int), np.floor(my).astype(int)
        n = (w // lanes) * lanes
        gx, gy = x0[:, :n].reshape(h, -1, lanes), y0[:, :n].reshape(h, -1, lanes)
        ylo = np.minimum(gy[..., 0], gy[..., -1])
        inside = (gx >= 0).all(-1) & (gx <= w - 2).all(-1) & (gy >= 0).all(-1) & (gy <= h - 2).all(-1)

        def fits(span, room):
            return inside & (np.all((gx - gx[..., :1] >= 0) & (gx - gx[..., :1] <= span), axis=-1)
                             & np.all((gy - ylo[..., None] >= 0) & (gy - ylo[..., None] <= 1), axis=-1)
                             & (ylo + 2 <= h - 1) & (gx[..., 0] + room <= w))
        long_ = fits(span, room)
        assert 0.0 < long_.mean() < 1.0, long_.mean()
        if short is not None:
            s = fits(*short)
            assert s.mean() > 0.0 and (long_ & ~s).mean() > 0.0, (s.mean(), long_.mean())


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (3, np.uint8), (4, np.uint8),
                                            (1, np.uint16), (1, np.float32)])
def test_row_windows_match_the_per_lane_loads(device, monkeypatch, channels, dtype):
    """The 8-lane uint8 grey, RGB and RGBA, uint16 grey and float32 grey fast
    paths (row windows + byte shuffles or float permutes, x86 only) read
    exactly the taps the per-lane loads read: outputs bit-identical to the
    kernel built with -DNO_ROW_WINDOWS.  uint16 and float32 grey (AVX2) try a
    7-pixel window first, then the 14-pixel one: the lens has groups of each."""
    span, room = (14, 16) if channels == 1 else (8, 11)
    short = (7, 9) if channels == 1 and dtype in (np.uint16, np.float32) else None
    _fast_path_is_bit_identical(device, monkeypatch, channels, dtype, "row_windows", 8,
                                span, room, 5, lambda u: u.vector_width == 8, short)


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (3, np.uint8), (4, np.uint8),
                                            (1, np.uint16), (1, np.float32)])
def test_wide_sampler_matches_the_8_lane_one(device, monkeypatch, channels, dtype):
    """The 16-lane sampler (AVX-512BW: grey, uint8 RGB and RGBA in one pass on
    zmm registers, taps from 32-pixel row windows, 21 for RGB) gives the bytes
    of the 8-lane sample_store it bypasses (-DNO_WIDE_SAMPLER)."""
    span, room = (19, 22) if channels == 3 else (30, 32)
    _fast_path_is_bit_identical(device, monkeypatch, channels, dtype, "wide_sampler", 16,
                                span, room, 6, lambda u: u.pixels_per_item >= 16)


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (4, np.uint8), (1, np.float32)])
def test_floor_instruction_matches_the_portable_floor(device, monkeypatch, channels, dtype):
    """The bilinear sampler's floor as one vroundps (x86 AVX) gives the bytes
    of the portable floor (-DNO_FLOOR_PS), with both borders, on a strong lens
    whose 'same' framing reaches outside the source (border lanes) and
    inside it (interior lanes)."""
    cal = _strong_calibration()
    w, h = cal.image_size
    shape = (h, w) if channels == 1 else (h, w, channels)
    rng = np.random.default_rng(12)
    img = (rng.random(shape).astype(dtype) if dtype == np.float32 else
           rng.integers(0, 256, shape, dtype=dtype))
    for border in ("constant", "replicate"):
        fast = Undistorter(cal, channels=channels, dtype=dtype, refine=1, border=border,
                           border_value=7.0, device=device)
        require_feature(fast, "floor_ps")
        plain = _built_with(monkeypatch, "-DNO_FLOOR_PS=1", cal, channels=channels, dtype=dtype,
                            refine=1, border=border, border_value=7.0, device=device)
        assert "floor_ps" not in plain.features
        assert np.array_equal(fast(img), plain(img))


def _pairs_match(device, monkeypatch, cal, refine, framing, channels, dtype, seed):
    """The kernel with group pairs and the one without (-DNO_GROUP_PAIRS) give
    the same bytes on noise, constant border 7."""
    w, h = cal.image_size
    shape = (h, w) if channels == 1 else (h, w, channels)
    rng = np.random.default_rng(seed)
    img = (rng.random(shape).astype(dtype) if dtype == np.float32 else
           rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True, dtype=dtype))
    kw = dict(channels=channels, dtype=dtype, refine=refine, framing=framing, border_value=7.0,
              device=device)
    fast = Undistorter(cal, **kw)
    require_feature(fast, "group_pairs")
    with monkeypatch.context() as m:
        plain = _built_with(m, "-DNO_GROUP_PAIRS=1", cal, **kw)
    # (the gathered pairs, uint8 and uint16 grey, go with the pairs)
    assert set(fast.features) - set(plain.features) - {"gather_pairs"} == {"group_pairs"}
    assert np.array_equal(fast(img), plain(img)), (cal.image_size, refine)


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (4, np.uint8), (1, np.uint16),
                                            (1, np.float32)])
def test_group_pairs_match_one_group_at_a_time(device, monkeypatch, channels, dtype):
    """x86 AVX2: two groups of 8 interior pixels sampled at once (x86/rows.cl
    x86_pair, their dependency chains interleaved) give the bytes of the
    kernel that samples one group after the other (-DNO_GROUP_PAIRS), for
    each format that has them, on the coordinate lattice (bench lens,
    1024x160, refine='auto')."""
    _pairs_match(device, monkeypatch, bench_calibration((1024, 160)), "auto", "same",
                 channels, dtype, 17)


def test_window_share_counts_the_groups_a_row_window_takes():
    """engine.window_share: of the interior 8-pixel groups (every 4th row), those
    whose lanes' pair columns lie within 14 px of the first lane's and whose top
    rows lie at most one below the lower of lanes 0 and 7 (x86/rows.cl
    ROW_WINDOW); groups with a tap outside the frame or a NaN are not counted."""
    h, w = 40, 64
    x, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    assert engine_mod.window_share(x, y) == 1.0
    # the source sampled at a scale of 2.5 about the centre: 8 lanes span 17.5 px
    assert engine_mod.window_share((x - 32) * 2.5 + 32, y) == 0.0
    # rows slanting by 0.5 px per pixel: 8 lanes span 3.5 rows
    assert engine_mod.window_share(x, 0.9 * y + 0.5 * (x % 8)) == 0.0
    # half the groups of each row outside the frame, and a NaN in the others: none counted
    mx = x.copy()
    mx[:, :32] = -5.0
    assert engine_mod.window_share(mx, y) == 1.0
    mx[:, 33] = np.nan                       # group 4 of each row: not counted
    assert engine_mod.window_share(mx, y) == 1.0
    # group 5 spans 21 px: counted, not fitting; group 6 fits; group 7 is not interior
    # (column 63 has no right neighbour)
    mx[:, 40:48] = 40 + 3 * np.arange(8)
    assert engine_mod.window_share(mx, y) == 0.5
    # per group, every row (window_groups): groups 0-4 and 7 not interior, 5 and 6
    # interior, 6 alone fitting; the last row (no row below) not interior
    interior, fits = engine_mod.window_groups(mx, y)
    assert interior.shape == fits.shape == (h, w // 8)
    assert (interior[:-1] == [0, 0, 0, 0, 0, 1, 1, 0]).all() and not interior[-1].any()
    assert (fits[:-1] == [0, 0, 0, 0, 0, 0, 1, 0]).all() and not fits[-1].any()
    mx[:, 32:] = np.nan
    assert engine_mod.window_share(mx, y) == 0.0


def test_window_share_orders_the_pairs_taps(device):
    """One-channel engines keep the group pairs and order their taps by the share of
    interior groups that fit a row window, measured on their own maps: at least
    WINDOWS_FIRST_MIN_SHARE (the bench lens framed `same`, every group), the windows
    first and the gathered pairs where a pair misses them; fewer (the suite's wide
    lens framed to fit, the source sampled at a scale of about 2.4 at the centre:
    about 0.3 fit), the gathers (float32 grey: the pair loads) first.  The format
    from the first image measures the share under the engine's lock; uint8 RGBA
    keeps its pairs (they take no window) and measures none."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 480)
    same = Undistorter(bench_calibration(size), channels=1, dtype=np.uint8, refine=1,
                       device=device)
    require_feature(same, "group_pairs")
    assert same.window_share > 0.9 and "gather_first" not in same.features
    assert "gather_pairs" in same.features        # where a pair misses the windows
    cal = suite_calibration("wide", size)
    for dtype in (np.uint8, np.float32):
        fit = Undistorter(cal, channels=1, dtype=dtype, framing="fit", refine=1, device=device)
        assert fit.window_share < engine_mod.WINDOWS_FIRST_MIN_SHARE
        assert {"group_pairs", "gather_pairs", "gather_first"} <= set(fit.features), dtype
        assert fit.window_share == engine_mod.window_share(*fit.maps()) == fit.info()["window_share"]
    late = Undistorter(cal, framing="fit", refine=1, device=device)
    img = np.random.default_rng(31).random((size[1], size[0]), dtype=np.float32)
    assert np.array_equal(late(img).view(np.uint8), fit(img).view(np.uint8))
    assert "gather_first" in late.features and late.window_share == fit.window_share
    rgba = Undistorter(cal, channels=4, dtype=np.uint8, framing="fit", refine=1, device=device)
    assert rgba.window_share is None and "group_pairs" in rgba.features


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("first", [True, False])
def test_gathered_pairs_match_one_group_at_a_time(device, monkeypatch, dtype, first):
    """x86 AVX2, one-channel (x86/rows.cl X86_GATHER_PAIR): two groups gathered
    (float32: pair-loaded) at once give the bytes of the kernel without them
    (-DNO_GATHER_PAIRS),
    with the gathers before the windows' tests (-DGATHER_FIRST, as the engine builds
    it where fewer than half the groups fit a window) and after them (the pairs that
    miss a window), on the wide lens framed to fit and full-range noise."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 192)
    cal = suite_calibration("wide", size)
    kw = dict(channels=1, dtype=dtype, framing="fit", refine=2, device=device)
    real = engine_mod.get_program

    def built(extra, drop):
        with monkeypatch.context() as m:
            m.setattr(engine_mod, "get_program", lambda ctx, src, opts=(): real(
                ctx, src, [o for o in list(opts) + extra if not (drop and drop in o)]))
            return Undistorter(cal, **kw)

    extra, drop = (["-DGATHER_FIRST=1"], None) if first else ([], "GATHER_FIRST")
    fast = built(extra, drop)
    require_feature(fast, "gather_pairs")
    assert ("gather_first" in fast.features) == first
    plain = built(extra + ["-DNO_GATHER_PAIRS=1"], drop)
    assert set(fast.features) - set(plain.features) == {"gather_pairs"}
    rng = np.random.default_rng(37)
    img = (rng.random((size[1], size[0]), dtype=np.float32) if dtype == np.float32 else
           rng.integers(0, np.iinfo(dtype).max, (size[1], size[0]), endpoint=True, dtype=dtype))
    assert np.array_equal(fast(img).view(np.uint8), plain(img).view(np.uint8))


@pytest.mark.parametrize("channels", [1, 4])
def test_group_pairs_per_pixel(device, monkeypatch, channels):
    """The same with the source positions per pixel: 16 pixels per item (a
    strong lens at 203x117, 'fill' framing, where the frame's edges take the
    per-group paths) and, for grey, 64 (the bench lens at 1024x160, refine=1)."""
    _pairs_match(device, monkeypatch, _strong_calibration(), 1, "fill", channels, np.uint8, 18)
    if channels == 1:
        _pairs_match(device, monkeypatch, bench_calibration((1024, 160)), 1, "same",
                     channels, np.uint8, 19)


@pytest.mark.parametrize("channels", [1, 4])
def test_interior_round_matches_the_clamped_one(device, monkeypatch, channels):
    """uint8 grey and RGBA on AVX2: interior lanes rounded without the clamp
    (x86/rows.cl) give the bytes of the clamped rounding
    (-DNO_INTERIOR_ROUND), on noise of 0, 1, 254 and 255, where many samples
    round to the ends of the range."""
    cal = _strong_calibration()
    w, h = cal.image_size
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = np.random.default_rng(13).choice(np.array([0, 1, 254, 255], np.uint8), shape)
    fast = Undistorter(cal, channels=channels, refine=1, device=device)
    require_feature(fast, "interior_round")
    plain = _built_with(monkeypatch, "-DNO_INTERIOR_ROUND=1", cal, channels=channels, refine=1,
                        device=device)
    assert "interior_round" not in plain.features
    assert np.array_equal(fast(img), plain(img))


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_prefetch_changes_no_byte(device, monkeypatch, channels):
    """The x86 bilinear sampler's software prefetch of the source rows ahead
    (x86/rows.cl PREFETCH_AHEAD, a hint clamped to the last row) is compiled
    for uint8 grey, RGB and RGBA and gives the bytes of the kernel without it
    (-DNO_PREFETCH), on a strong lens whose frame takes the edge paths too."""
    cal = _strong_calibration()
    w, h = cal.image_size
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = textured(shape, np.uint8, seed=21)
    fast = Undistorter(cal, channels=channels, refine=1, device=device)
    require_feature(fast, "prefetch")
    plain = _built_with(monkeypatch, "-DNO_PREFETCH=1", cal, channels=channels, refine=1,
                        device=device)
    assert set(fast.features) - set(plain.features) == {"prefetch"}
    assert np.array_equal(fast(img), plain(img))


@pytest.mark.parametrize("dtype, taps", [(np.uint8, None), (np.uint16, None),
                                         (np.float32, None), (np.uint8, "GATHER_TAPS"),
                                         (np.uint16, "GATHER_TAPS"), (np.uint8, "SCALAR_TAPS"),
                                         (np.uint16, "SCALAR_TAPS")])
def test_gathers_match_the_per_lane_loads(device, monkeypatch, dtype, taps):
    """x86 AVX2, one-channel: the taps of interior groups the row windows miss,
    gathered (uint8 and uint16 grey: x86/rows.cl x86_gather_taps_c1, vpgatherdd)
    or pair-loaded (float32 grey: x86_pairload_taps_c1, one 8-byte load per lane and
    row), give the bytes of the per-lane loads (-DNO_GATHER), with the gathers as the
    device's CPU takes them and forced each way (-DGATHER_TAPS: vpgatherdd;
    -DSCALAR_TAPS: one 2- or 4-byte load per lane and row), on the wide lens framed to
    fit, where many groups' rows slant across their 8 lanes (checked here on
    the engine's own maps: more than a tenth of the interior groups miss the
    windows), and on full-range noise."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (1024, 192)
    cal = suite_calibration("wide", size)
    # an explicit step count: the closed form at every pixel, no lattice search (the
    # sampler is the same; positions only need to be the kernel's own here)
    kw = dict(channels=1, dtype=dtype, framing="fit", refine=2, device=device)
    fast = (_built_with(monkeypatch, f"-D{taps}=1", cal, **kw) if taps else
            Undistorter(cal, **kw))
    feature = "pair_loads" if dtype == np.float32 else "gather"
    require_feature(fast, feature)
    if taps:
        assert ("scalar_taps" in fast.features) == (taps == "SCALAR_TAPS")
    mx, my = fast.maps()
    interior, window = engine_mod.window_groups(mx, my)
    assert (interior & ~window).sum() > 0.1 * interior.sum()
    plain = _built_with(monkeypatch, "-DNO_GATHER=1", cal, channels=1, dtype=dtype,
                        framing="fit", refine=2, device=device)
    # (the gathers first and the gathered pairs, where the engine builds them, go with
    # the gathers)
    assert set(fast.features) - set(plain.features) - {"gather_first", "gather_pairs",
                                                       "scalar_taps"} == {feature}
    rng = np.random.default_rng(23)
    img = (rng.random((size[1], size[0]), dtype=np.float32) if dtype == np.float32 else
           rng.integers(0, np.iinfo(dtype).max, (size[1], size[0]), endpoint=True, dtype=dtype))
    assert np.array_equal(fast(img).view(np.uint8), plain(img).view(np.uint8))


@pytest.mark.parametrize("lens, framing, dtype, first", [
    ("wide", "fit", np.uint8, True), ("wide", "fit", np.uint16, True),
    ("bench", "same", np.uint8, False), ("bench", "same", np.uint16, False),
    ("wide", "fit", np.float32, True), ("bench", "same", np.float32, False)])
def test_gathers_first_change_no_byte(device, monkeypatch, lens, framing, dtype, first):
    """x86 AVX2, one-channel (-DGATHER_FIRST, x86/rows.cl): the gathers (float32
    grey: the pair loads) tried before the row windows give the bytes of the windows
    first.  The engine builds it where fewer than WINDOWS_FIRST_MIN_SHARE of the
    interior groups fit a row window (framed to fit on the wide lens; framed `same`
    on the bench lens they all do)."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 480)
    cal = suite_calibration(lens, size)
    # an explicit step count: no lattice search (the choice reads the engine's own maps)
    kw = dict(channels=1, dtype=dtype, framing=framing, refine=2, device=device)
    built = Undistorter(cal, **kw)
    if not {"gather", "pair_loads"} & set(built.features):
        pytest.skip("the gathers and pair loads are for x86 AVX2 CPU devices")
    assert ("gather_first" in built.features) == first, (built.features, built.window_share)
    assert ("-DGATHER_FIRST=1" in built._image_options) == first
    assert (built.window_share < engine_mod.WINDOWS_FIRST_MIN_SHARE) == (framing == "fit")
    if not first:
        return
    real = engine_mod.get_program
    with monkeypatch.context() as m:
        m.setattr(engine_mod, "get_program", lambda ctx, src, opts=(): real(
            ctx, src, [o for o in opts if "GATHER_FIRST" not in o]))
        plain = Undistorter(cal, **kw)
    assert set(built.features) - set(plain.features) == {"gather_first"}
    rng = np.random.default_rng(29)
    img = (rng.random((size[1], size[0]), dtype=np.float32) if dtype == np.float32 else
           rng.integers(0, np.iinfo(dtype).max, (size[1], size[0]), endpoint=True, dtype=dtype))
    assert np.array_equal(built(img).view(np.uint8), plain(img).view(np.uint8))


def _opencv_fisheye_zoomed_out(size):
    """An OpenCV fisheye (a direct model, 180 degrees across the width) with its new
    camera matrix at half the focal length: the frame reaches past the source above
    and below."""
    from unbend.calib.opencv_fisheye import OpenCVFisheyeModel
    from unbend.calib.opencv_io import opencv_calibration

    w, h = size
    f = w / math.pi                     # 180 degrees across the width
    K = np.array([[f, 0.0, (w - 1) / 2 - 0.005 * w], [0.0, f, (h - 1) / 2 + 0.004 * h],
                  [0.0, 0.0, 1.0]])
    Knew = K.copy()
    Knew[0, 0] = Knew[1, 1] = 0.5 * f
    return opencv_calibration(OpenCVFisheyeModel(K, (-0.012, 0.018, -0.010, 0.0021), Knew), size)


@pytest.mark.parametrize("lens,channels,dtype,interpolation", [
    ("wide", 1, np.uint8, "bilinear"),
    ("wide", 4, np.uint8, "bilinear"),
    ("wide", 1, np.float32, "nearest"),
    ("kannala-brandt", 3, np.uint8, "bilinear"),
    ("kannala-brandt", 1, np.uint16, "bilinear"),
    ("opencv-fisheye-out", 1, np.uint8, "bilinear"),
])
def test_block_skip_changes_no_byte(device, monkeypatch, lens, channels, dtype, interpolation):
    """The row lattice's blocks whose source positions all lie outside the image
    (kernels/lattice.cl BLOCK_SKIP: the constant border stored without their
    positions) give the bytes of the kernel that computes every position, on wide
    and fisheye lenses framed to fit (Newton models) and an OpenCV fisheye zoomed out
    (a direct model), for the bilinear and
    nearest samplers; the engine builds it from its own maps' share of such blocks
    (outside_block_share), and that share is the one the kernel skips.  Not with the
    replicate border."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 256)
    if lens == "opencv-fisheye-out":
        # keep the direct model's lattice whatever its measured error: the bytes are compared
        monkeypatch.setattr(engine_mod, "DIRECT_LATTICE_TOLERANCE_PX", 1.0)
        cal = _opencv_fisheye_zoomed_out(size)
        framing = "same"
    else:
        cal = suite_calibration(lens, size)
        framing = "fit"
    kw = dict(channels=channels, dtype=dtype, framing=framing, interpolation=interpolation,
              device=device)
    fast = Undistorter(cal, **kw)
    if "lattice_rows" not in fast.features:
        pytest.skip("the row lattice is for CPU devices (64 pixels per work item)")
    assert fast.block_skip_share >= max(0.05, engine_mod.BLOCK_SKIP_MIN_SHARE), fast.block_skip_share
    assert "block_skip" in fast.features
    monkeypatch.setattr(engine_mod, "BLOCK_SKIP_MIN_SHARE", 2.0)
    plain = Undistorter(cal, **kw)
    assert set(fast.features) - set(plain.features) == {"block_skip"}
    w, h = size
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = textured(shape, dtype, seed=31)
    out = fast(img)
    assert np.array_equal(out.view(np.uint8), plain(img).view(np.uint8))
    # the share the host measured is the share the kernel skipped: a border value no
    # sampled pixel of this image takes, stored by the skip only where it is built
    mx, my = fast.maps()
    share = engine_mod.outside_block_share(mx, my, int(fast._defines()["LATTICE_ROWS"]))
    assert share == fast.block_skip_share
    rep = Undistorter(cal, border="replicate", **kw)
    assert "block_skip" not in rep.features and rep.block_skip_share is None


def test_block_skip_is_left_out_where_the_maps_do_not_fit(device, monkeypatch):
    """Measuring the block skip's share takes the engine's maps (two float32
    frames); where the device refuses them the engine builds without the skip and
    corrects as before."""
    from unbend.errors import OpenCLError
    from unbend.workflows.bench_lenses import suite_calibration

    cal = suite_calibration("wide", (384, 160))
    kw = dict(channels=3, dtype=np.uint8, framing="fit", device=device)
    plain = Undistorter(cal, **kw)
    if "lattice_rows" not in plain.features:
        pytest.skip("the row lattice is for CPU devices (64 pixels per work item)")

    assert "block_skip" in plain.features

    def refused(self):
        raise OpenCLError("refused (test)")

    monkeypatch.setattr(Undistorter, "_build_maps", refused)
    u = Undistorter(cal, **kw)
    assert u.block_skip_share is None and "block_skip" not in u.features
    monkeypatch.undo()
    img = textured((160, 384, 3), np.uint8, seed=41)
    assert np.array_equal(u(img), plain(img))


def test_outside_block_share_counts_the_kernels_blocks():
    """outside_block_share: blocks of R rows from every multiple of R by the 64
    columns of a work item (the last item's from the right edge), out on one side
    beyond the margin, NaN counted as inside; against a loop over the blocks."""
    rng = np.random.default_rng(5)
    h, w, rows = 37, 150, 4
    mx = rng.uniform(-20, w + 20, (h, w)).astype(np.float32)
    my = rng.uniform(-20, h + 20, (h, w)).astype(np.float32)
    mx[:12, :70] = -9.0                    # out on the left: the first items' top blocks
    my[20:, 86:] = h + 10.0                # out below: the last item's lower blocks
    my[21, 100] = np.nan                   # counted as inside: block 20-23 of that item is not out
    starts = [0, 64, w - 64]
    n = out = 0
    for vt in range(0, h, rows):
        for u in starts:
            X, Y = mx[vt:vt + rows, u:u + 64], my[vt:vt + rows, u:u + 64]
            n += 1
            out += bool((X < -4).all() or (X > w + 3).all() or (Y < -4).all() or (Y > h + 3).all())
    got = engine_mod.outside_block_share(mx, my, rows)
    assert out == 3 + 4 and got == out / n      # rows 0-11 left; 24-36 below (the last block one row)
    assert engine_mod.outside_block_share(mx[:, :40], my[:, :40], rows) == 0.0


def _built_with(monkeypatch, option, *args, **kwargs):
    """An Undistorter whose programs are built with the extra ``option``."""
    real = engine_mod.get_program
    with monkeypatch.context() as m:
        m.setattr(engine_mod, "get_program",
                  lambda ctx, src, opts=(): real(ctx, src, list(opts) + [option]))
        return Undistorter(*args, **kwargs)


def _strong_calibration(w=203, h=117, gain=None, tangential=(4e-3, -3e-3)):
    L = 0.5 * math.hypot(w, h)
    return Calibration((w, h), BrownModel((w / 2 + 9.3, h / 2 - 5.1), (0.35 / L ** 2, 0.1 / L ** 4),
                                          tuple(t / L ** (1 if i < 2 else 2 * i - 1)
                                                for i, t in enumerate(tangential)),
                                          gain or Gain.unity("none")))


#: 4 float32 ulps of a position below 256 px
ULPS_4 = 4 * float(np.spacing(np.float32(255.0)))


def _close_maps(a, b, tol_px):
    d = max(float(np.abs(a[0] - b[0]).max()), float(np.abs(a[1] - b[1]).max()))
    assert d <= tol_px, d
    return d


@pytest.mark.parametrize("channels,dtype", [(1, np.uint8), (3, np.uint8), (4, np.float32)])
def test_sixteen_pixels_per_item_match_eight(device, monkeypatch, channels, dtype):
    """CPU work items do 16 pixels (on AVX-512 the coordinate function on all
    16 as one float16); built for 8 pixels per item instead, the source
    positions agree within 4 float32 ulps (at 128-256 px one ulp is 1.5e-5
    px) and the outputs within the 1-LSB tolerance, on a width that is not a
    multiple of 16 (the last item is clamped)."""
    cal = _strong_calibration()
    wide = Undistorter(cal, channels=channels, dtype=dtype, refine=1, framing="fill", device=device)
    monkeypatch.setattr(engine_mod, "CPU_PIXELS_PER_ITEM", 8)
    narrow = Undistorter(cal, channels=channels, dtype=dtype, refine=1, framing="fill", device=device)
    if wide.vector_width == 8:
        assert (wide.pixels_per_item, narrow.pixels_per_item) == (16, 8)
    _close_maps(wide.maps(), narrow.maps(), ULPS_4)
    img = textured((117, 203) + (() if channels == 1 else (channels,)), dtype, seed=9)
    a, b = wide(img), narrow(img)
    if dtype == np.float32:
        assert np.abs(a - b).max() <= 1e-4
    else:
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_cpu_launch_pads_rows_least(device):
    """CPU launches: the global size covers every work item once rounded up
    to whole work-groups, and the work-group width is the one (up to twice
    LOCAL_SIZE's) that pads a row least: 1920 px at 64 per item is one group
    of 30 items."""
    import pyopencl as cl

    for w in (1920, 1100, 203):
        u = Undistorter(_strong_calibration(w=w, h=16), refine=1, device=device)
        (gx, gy), (lx, ly) = u._launch_size()
        items = -(-w // u.pixels_per_item)
        assert gx % lx == 0 and gy % ly == 0 and gx >= items and gy >= 16
        if u.device.type & cl.device_type.CPU:
            cap = min(2 * engine_mod.LOCAL_SIZE[0], items)
            assert gx - items == min(-(-items // n) * n - items for n in range(1, cap + 1))
            if w == 1920 and u.pixels_per_item == 64:
                assert (gx, lx) == (30, 30)


def test_gpu_work_groups_and_memory_path():
    """GPU launch shape and memory path, without a GPU (pure functions):
    rows of the kernel's SIMD multiple stacked to 256 items within the
    device's and the kernel's limits; zero copy on CPUs, copies on discrete
    and (by default) integrated GPUs."""
    glx = engine_mod.gpu_local_size
    assert glx(1920, 1080, 32, 1024) == (32, 8)           # NVIDIA-like
    assert glx(1920, 1080, 64, 256) == (64, 4)            # AMD-like
    assert glx(1920, 1080, 32, 128) == (32, 4)            # a kernel with a lower limit
    assert glx(10, 3, 32, 1024) == (10, 3)                # a frame smaller than one group
    assert glx(100, 100, 0, 1) == (1, 1)
    assert engine_mod.use_zero_copy(True, True) and engine_mod.use_zero_copy(True, False)
    assert not engine_mod.use_zero_copy(False, True) and not engine_mod.use_zero_copy(False, False)


def test_gpu_launch_path_runs_on_this_device(device):
    """The GPU launch path (work-group from the kernel's own limits), forced
    on this device: the same output as the CPU launch, group sizes within the
    kernel's limits."""
    import pyopencl as cl

    u = Undistorter(_strong_calibration(), channels=4, refine=1, framing="fill", device=device)
    img = textured((117, 203, 4), np.uint8, seed=12)
    ref = u(img)
    u._cpu = False
    u._launches.clear()
    (gx, gy), (lx, ly) = u._launch_size()
    wg = u._knl.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, u.device)
    assert lx * ly <= min(wg, u.device.max_work_group_size) and gx % lx == 0 and gy % ly == 0
    assert np.array_equal(u(img), ref)
    mx, my = u.maps()
    u._cpu = True
    u._launches.clear()
    assert all(np.array_equal(a, b) for a, b in zip(u.maps(), (mx, my)))


def test_newton_lattice_matches_per_pixel_newton(device, monkeypatch):
    """Frames at least LATTICE_MIN_WIDTH wide do 64 pixels per CPU work item
    and run the Newton steps on a 16-point lattice of each item's pixels, the
    correction interpolated.  On the bench's strong lens at 1100x620 (not a
    multiple of 64 wide: the last item is clamped), for 1 and 2 steps: the
    source positions are within 2e-4 px of the per-pixel steps
    (-DNO_LATTICE; measured 1.2e-4) and within 3e-4 px of the float64
    inverse (measured 1.8e-4, per pixel 1.0e-4); outputs within 1 LSB;
    narrower frames keep 16."""
    cal = bench_calibration((1100, 620))
    img = textured((620, 1100), np.uint8, seed=4)
    for refine in (1, 2):
        lattice = Undistorter(cal, refine=refine, device=device)
        require_feature(lattice, "lattice")
        assert lattice.pixels_per_item == 64
        per_pixel = _built_with(monkeypatch, "-DNO_LATTICE=1", cal, refine=refine, device=device)
        assert "lattice" not in per_pixel.features
        m = lattice.maps()
        _close_maps(m, per_pixel.maps(), 2e-4)
        assert lattice.mapping_error["max_px"] <= 3e-4
        a, b = lattice(img), per_pixel(img)
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
    small = Undistorter(_strong_calibration(), device=device)
    assert small.pixels_per_item == 16


def _twin_positions(u: Undistorter, refine: int, rows: int = 1, points: int = 16,
                    quad: bool = False, kinks=()):
    """reference.lattice_maps of the float64 closed form + ``refine`` Newton steps."""
    from unbend.calib.reference import lattice_maps

    c, s = u.forward.centre, u.scale

    def source_at(qx, qy):
        px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
        x, y = u.inverse.apply(px, py)
        return refine_newton(u.forward, px, py, x, y, refine)

    return lattice_maps(source_at, u.size, u.pixels_per_item, points=points, rows=rows,
                        quad=quad, kinks=kinks)


# every layout on the bench lens; on the two-step gain lens and the fisheye, the layouts
# refine="auto" takes first (each case is a cold kernel build, a few seconds on CI)
_LAYOUTS = [(1, 1, 16, False), (4, 1, 16, False), (4, 3, 16, False), (1, 1, 32, False),
            (2, 8, 32, False), (4, 3, 8, True), (4, 3, 16, True), (2, 8, 16, True)]
_USUAL = [(4, 3, 16, False), (2, 8, 32, False), (4, 3, 8, True)]


@pytest.mark.parametrize("lens, rows, blocks, points, quad",
                         [("bench", *x) for x in _LAYOUTS]
                         + [(lens, *x) for lens in ("wide-conic", "kannala-brandt") for x in _USUAL]
                         + [("kannala-brandt", 4, 3, 16, True)])
def test_full_lattice_matches_its_float64_twin(device, monkeypatch, lens, rows, blocks, points,
                                               quad):
    """-DLATTICE_FULL: the whole source position (the closed form and the
    Newton steps) at the 16 lattice points of each 64-pixel work item,
    interpolated linearly to its pixels.  Its maps equal the float64 twin
    (reference.lattice_maps of the same closed form and steps) within float32
    rounding (2e-4 px at positions up to 1024 px), its outputs are within 1 LSB
    of the float64 bilinear at the twin's positions, and its positions are
    within refine='auto''s 0.01 px of the exact inverse.  With -DLATTICE_ROWS=4
    the lattice runs on every 4th row and is blended between rows (the twin
    with rows=4; 190 rows: the last item's rows are clamped to the frame); with
    -DLATTICE_BLOCKS=3 a work item does three such blocks, each taking its top
    lattice from the one before (the same twin: the same values; 190 rows: the
    last item stops after its first block).  -DLATTICE_POINTS=32: the dense
    lattice, 32 points per item (the twin with points=32), on every row and on
    every second row.  -DLATTICE_QUAD: the quadratic lattice, second
    differences along and across rows correcting the interpolation, 8 or 16
    points per item (the twin with points=8 or 16, quad=True; 16: two 8-lane
    chunks, the differences taken across them), on every 4th row (three
    blocks: the last item's are cut short by the frame, where the correction
    across rows stops)."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (1024, 190)
    cal = suite_calibration(lens, size)
    refine = 1 if lens != "wide-conic" else 2
    dense = [f"-DLATTICE_POINTS={points}"] if points != 16 else []
    dense += ["-DLATTICE_QUAD=1"] if quad else []
    if rows == 1 and not dense:
        u = _built_with(monkeypatch, "-DLATTICE_FULL=1", cal, refine=refine, device=device)
    else:
        real = engine_mod.get_program
        layout = [f"-DLATTICE_ROWS={rows}", f"-DLATTICE_BLOCKS={blocks}"] if rows > 1 else []
        with monkeypatch.context() as m:
            m.setattr(engine_mod, "get_program", lambda ctx, src, opts=(): real(
                ctx, src, list(opts) + ["-DLATTICE_FULL=1"] + dense + layout))
            m.setattr(Undistorter, "_rows_per_item", lambda self: rows * blocks)
            u = Undistorter(cal, refine=refine, device=device)
            u(textured((size[1], size[0]), np.uint8))      # builds the image kernel here
        if rows > 1:
            require_feature(u, "lattice_rows")
        u._rows_per_item = lambda: rows * blocks
    require_feature(u, "lattice_full")
    if points == 32:
        require_feature(u, "lattice_dense")
    if quad:
        require_feature(u, "lattice_quad")
    tx, ty = _twin_positions(u, refine, rows, points, quad)
    _close_maps(u.maps(), (tx, ty), 2e-4)
    img = textured((size[1], size[0]), np.uint8, seed=6)
    ref = to_dtype(remap_bilinear(img, tx, ty, u.border, u.border_value), np.uint8)
    assert np.abs(u(img).astype(int) - ref.astype(int)).max() <= 1
    assert u.mapping_error["max_px"] <= 0.01



def _exact_error(u: Undistorter, mx, my):
    """Per-pixel distance (px) of maps from the exact float64 inverse (NaN where there is none)."""
    rx, ry, ok = engine_mod._reference(u.forward, u.inverse, u.size, u.scale, 1)
    return np.where(ok, np.hypot(mx - rx, my - ry), np.nan)


@pytest.mark.parametrize("lens, mask", [("wide-zero-order", 1), ("wide-first-order", 2)])
def test_kink_blocks_match_their_float64_twin(device, monkeypatch, lens, mask):
    """-DKINK_RAYS (kernels/lattice.cl): on the row lattice, the blocks whose lattice
    points straddle the ray where a zero- or first-order gain bends the positions
    (the forward model's: mask 1, the closed-form inverse's: 2) take each pixel's own
    position.  The kernel's maps equal the float64 twin
    (reference.lattice_maps(kinks=...) with the engine's rays) within float32
    rounding, and the twin's kink blocks (reference.kink_blocks) are what makes them
    differ from the lattice's there, by more than that rounding; its outputs are
    within 1 LSB of the float64 bilinear at the twin's positions; and its worst-case
    error against the exact inverse, over every pixel of the frame, is below the
    lattice's without the kink blocks, which all lie along the ray (16-point
    quadratic lattice on every 4th row, framed to fit, 4 Newton steps)."""
    from unbend.calib.reference import kink_blocks
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 256)
    cal = suite_calibration(lens, size)
    layout = list(engine_mod.QUAD16_LATTICE_2D_OPTIONS)
    rows = int(engine_mod.LATTICE_ROWS) * int(engine_mod.LATTICE_BLOCKS)

    def built(extra):
        real = engine_mod.get_program
        with monkeypatch.context() as m:
            m.setattr(engine_mod, "get_program", lambda ctx, src, opts=(): real(
                ctx, src, list(opts) + layout + extra))
            m.setattr(Undistorter, "_rows_per_item", lambda self: rows)
            u = Undistorter(cal, framing="fit", refine=steps, device=device)
            u(textured((size[1], size[0]), np.uint8))      # builds the image kernel here
        u._rows_per_item = lambda: rows
        return u

    steps = 4           # the closed form's own error, large at the frame's edges, falls away
    kinked = built([f"-DKINK_RAYS={mask}"])
    if "lattice_rows" not in kinked.features:
        pytest.skip("the row lattice is for CPU devices (64 pixels per work item)")
    require_feature(kinked, "kink_exact")
    plain = built([])
    assert "kink_exact" not in plain.features
    rays = kinked._kink_rays(mask)
    assert len(rays) == bin(mask).count("1")
    tx, ty = _twin_positions(kinked, steps, 4, 16, True, kinks=rays)
    lx, ly = _twin_positions(kinked, steps, 4, 16, True)
    mx, my = kinked.maps()
    _close_maps((mx, my), (tx, ty), 2e-4)
    _close_maps(plain.maps(), (lx, ly), 2e-4)
    blocks = kink_blocks(lambda qx, qy: _twin_source(kinked, steps, qx, qy), size, rays, 4,
                         quad=True)
    assert 0 < blocks.mean() < 0.5, blocks.mean()
    per_pixel = np.repeat(np.repeat(blocks, 4, axis=0)[:size[1]], 64, axis=1)[:, :size[0]]
    moved = np.hypot(tx - lx, ty - ly)
    assert moved[~per_pixel].max() == 0.0
    assert moved[per_pixel].max() > 1e-3, moved[per_pixel].max()
    img = textured((size[1], size[0]), np.uint8, seed=8)
    ref = to_dtype(remap_bilinear(img, tx, ty, kinked.border, kinked.border_value), np.uint8)
    assert np.abs(kinked(img).astype(int) - ref.astype(int)).max() <= 1
    # on the kink blocks the error is that of the closed form and the steps at the pixel
    # (the kernel without the lattice), below the lattice's there
    ek, ep = _exact_error(kinked, mx, my), _exact_error(plain, *plain.maps())
    assert np.nanmax(ek[per_pixel]) < 0.1 * np.nanmax(ep[per_pixel])
    # the lattice alone is worst on a kink block; with them the frame's worst case falls
    worst = np.unravel_index(np.nanargmax(ep), ep.shape)
    assert per_pixel[worst], worst
    assert np.nanmax(ek) < np.nanmax(ep), (np.nanmax(ek), np.nanmax(ep))


def _twin_source(u: Undistorter, refine: int, qx, qy):
    c, s = u.forward.centre, u.scale
    px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
    x, y = u.inverse.apply(px, py)
    return refine_newton(u.forward, px, py, x, y, refine)


def test_auto_rescues_a_row_lattice_the_kink_holds_back(device, monkeypatch):
    """refine='auto' on the wide lens with the zero-order gain framed to fit: the
    16-point quadratic lattice on every 4th row misses the tolerance only along the
    gain's kink, and with the kink blocks (-DKINK_RAYS) it takes that layout instead
    of a costlier one, with no more Newton steps and a smaller worst-case error than
    the choice made before the rescue; the reported error is the kernel's as built; with
    KINK_MAX_SHARE below zero there is no rescue to try.  A lens without a kinked gain (the conic gain) has no rays
    to rescue."""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (640, 480)
    cal = suite_calibration("wide-zero-order", size)
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    before = {}
    real = Undistorter._auto_kink_rescue

    def recorded(self):
        # the choice without the rescue: what KINK_MAX_SHARE below zero leaves
        before.update(refine=self.refine, options=list(self._extra_options),
                      error=dict(self._mapping_error))
        real(self)
    monkeypatch.setattr(Undistorter, "_auto_kink_rescue", recorded)
    u = Undistorter(cal, channels=1, dtype=np.uint8, framing="fit", device=device)
    if "lattice_rows" not in u.features:
        pytest.skip("the row lattice is for CPU devices (64 pixels per work item)")
    require_feature(u, "kink_exact")
    assert tuple(o for o in u._extra_options if "KINK" not in o) == \
        engine_mod.QUAD16_LATTICE_2D_OPTIONS, u._extra_options
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    assert u.mapping_error == u._measure(u._maps_program, u.refine)
    assert not any("KINK" in o for o in before["options"]), before
    assert engine_mod.LATTICE_CANDIDATES.index(tuple(before["options"])) > \
        engine_mod.LATTICE_CANDIDATES.index(engine_mod.QUAD16_LATTICE_2D_OPTIONS), before
    assert u.refine <= before["refine"]
    assert u.mapping_error["max_px"] < before["error"]["max_px"]
    # the rescue's choice is cached with the rest of refine='auto''s
    again = Undistorter(cal, channels=1, dtype=np.uint8, framing="fit", device=device)
    assert again._extra_options == u._extra_options and again.refine == u.refine
    # without it (KINK_MAX_SHARE below zero) the engine keeps the choice made before it
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    monkeypatch.setattr(engine_mod, "KINK_MAX_SHARE", -1.0)
    assert u._kink_options(engine_mod.QUAD16_LATTICE_2D_OPTIONS) == []
    conic = Undistorter(suite_calibration("wide-conic", size), channels=1, dtype=np.uint8,
                        framing="fit", refine=1, device=device)
    assert conic._kink_rays(3) == [] and conic._kink_options(
        engine_mod.QUAD16_LATTICE_2D_OPTIONS) == []


def test_auto_rules_out_candidates_by_their_float64_twin(device, monkeypatch):
    """refine='auto' does not build a candidate whose float64 twin (the same
    closed form, Newton steps and lattice in NumPy) misses the tolerance by
    more than PRESCREEN_FACTOR.  The twin's worst case equals the one the
    kernel's own maps are measured at, within float32 rounding, with the
    lattice auto chose and per pixel (-DNO_LATTICE); and auto chooses the same steps, lattice and error as it does
    without the twin, in fewer builds (the wide lens with the conic gain: 2
    steps, so 0 and 1 are ruled out; with the plan's inverse: HIGHER_INVERSE
    off)."""
    from unbend.workflows.bench_lenses import suite_calibration

    monkeypatch.setattr(engine_mod, "HIGHER_INVERSE", 0)
    cal = suite_calibration("wide-conic", (1024, 190))
    measured = []
    real = Undistorter._measure
    monkeypatch.setattr(Undistorter, "_measure", lambda self, prg, r: measured.append(
        (tuple(self._extra_options), r)) or real(self, prg, r))
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    u = Undistorter(cal, device=device)
    if u.pixels_per_item != 64:
        pytest.skip("the lattice layout is for CPU devices")
    chosen, err, tried = list(u._extra_options), u.mapping_error, list(measured)
    assert u.refine == 2 and chosen, (u.refine, chosen)
    for opts in (chosen, ["-DNO_LATTICE=1"]):
        u._extra_options = list(opts)
        for r in (0, 2):
            twin = u._twin_max_error(r)
            got = real(u, u._build(r, image=False), r)["max_px"]
            assert abs(twin - got) <= 3e-4 + 0.02 * got, (opts, r, twin, got)
            if r == 0:
                assert u._rules_out(0, engine_mod.REFINE_TOLERANCE_PX)
    u._extra_options = chosen
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    monkeypatch.setattr(engine_mod, "PRESCREEN_FACTOR", float("inf"))
    measured.clear()
    v = Undistorter(cal, device=device)
    assert (v.refine, v._extra_options, v.mapping_error) == (u.refine, chosen, err)
    assert len(tried) < len(measured), (tried, measured)



def test_auto_searches_the_steps_for_each_lattice_candidate(device, monkeypatch):
    """refine='auto' tries each lattice candidate with the fewest steps within the
    tolerance, building only what the float64 twin does not rule out (more than
    PRESCREEN_FACTOR times the tolerance, or no better than PRESCREEN_NO_GAIN
    times the error measured with fewer steps).  The decision alone, on a table
    of errors shaped like the wide lens framed to fit (the 2-D lattice misses
    with any steps; the dense 2-D one needs 4): _build, _measure and the twin
    are replaced, so nothing is compiled here beyond the engine itself."""
    u = Undistorter(bench_calibration((256, 64)), device=device)
    if u.pixels_per_item != 64:
        pytest.skip("the lattice layout is for CPU devices")
    first, quad, quad16, quad16r2, row, dense2d, dense = (
        tuple(c) for c in engine_mod.LATTICE_CANDIDATES)
    twin = {first: [9, 3, 0.3, 0.035, 0.035], quad: [9, 3, 0.3, 0.019, 0.0185],
            quad16: [9, 3, 0.3, 0.021, 0.021], quad16r2: [9, 3, 0.3, 0.021, 0.021],
            row: [9, 3, 0.3, 0.025, 0.025], dense2d: [9, 3, 0.3, 0.031, 0.0057],
            dense: [9, 3, 0.3, 0.031, 0.0057]}
    kernel = {quad: {3: 0.02, 4: 0.019}, dense2d: {4: 0.0083}}
    measured = []

    def measure(program, r):
        key = tuple(u._extra_options)
        measured.append((key, r))
        return {"max_px": kernel[key][r], "rms_px": 0.0, "pixels": 1, "stride": 1,
                "refine": r, "unconverged": 0}

    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    monkeypatch.setattr(u, "_build", lambda r, image=True: None)
    monkeypatch.setattr(u, "_measure", measure)
    monkeypatch.setattr(u, "_twin_max_error", lambda r: twin[tuple(u._extra_options)][r])
    r, err = u._auto_refine()
    assert (r, err["max_px"], u._extra_options) == (4, 0.0083, list(dense2d))
    # the quadratic lattice: 3 steps built and missed, 4 not (0.0185 > 0.9 * 0.02); the
    # 2-D, 16-point quadratic (every 4th and every 2nd row) and row lattices: nothing built
    assert measured == [(quad, 3), (dense2d, 4)]
    # a twin within the tolerance is always built, even no better than 0.9x the last
    # measured error (0.0098 > 0.9 * 0.0105)
    twin[quad][3:] = [0.019, 0.0098]
    kernel[quad] = {3: 0.0105, 4: 0.0099}
    measured.clear()
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    r, err = u._auto_refine()
    assert (r, err["max_px"], u._extra_options) == (4, 0.0099, list(quad))
    assert measured == [(quad, 3), (quad, 4)]


_CW16_SCRIPT = r"""
import json, sys
import numpy as np
import unbend.host.engine as E
from unbend.calib.inverse import refine_newton
from unbend.calib.reference import lattice_maps, remap_bilinear, to_dtype
from unbend.host.context import select_device
from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import suite_calibration
dev = select_device(sys.argv[1])
real = E.get_program
E.get_program = lambda ctx, src, opts=(): real(ctx, src, list(opts) + ["-DCW=16"])
E.DIRECT_LATTICE_TOLERANCE_PX = 1.0     # keep it on the fisheye too: the twin is the reference
size = (1024, 190)
out = {}
CANDIDATES = E.LATTICE_CANDIDATES
for lens, points in (("opencv-fisheye", 8), ("bench", 8), ("bench", 16)):
    E.LATTICE_CANDIDATES = (E.QUAD_LATTICE_2D_OPTIONS if points == 8 else E.QUAD16_LATTICE_2D_OPTIONS,)
    E._auto_cache.clear()
    cal = suite_calibration(lens, size)
    u = Undistorter(cal, channels=1, dtype=np.uint8, device=dev)
    if u.pixels_per_item != 64:
        out[f"{lens} {points}"] = {"skip": "the lattice is for CPU devices"}
        continue
    if cal.opencv is not None:
        source_at = cal.opencv.distort
    else:
        c, s = u.forward.centre, u.scale
        def source_at(qx, qy):
            px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
            x, y = u.inverse.apply(px, py)
            return refine_newton(u.forward, px, py, x, y, u.refine)
    tx, ty = lattice_maps(source_at, size, points=points, rows=4, quad=True)
    mx, my = u.maps()
    ok = (np.abs(tx) < 1e4) & (np.abs(ty) < 1e4)
    img = (np.arange(size[0] * size[1]) * 2654435761 % 251).astype(np.uint8).reshape(size[1], size[0])
    ref = to_dtype(remap_bilinear(img, tx, ty, u.border, u.border_value), np.uint8)
    out[f"{lens} {points}"] = {"features": u.features, "options": u._extra_options, "refine": u.refine,
                 "window_share": u.window_share,
                 "maps": float(max(np.abs(mx - tx)[ok].max(), np.abs(my - ty)[ok].max())),
                 "lsb": int(np.abs(u(img).astype(int) - ref.astype(int)).max())}
# the block skip with 16-lane coordinates: the wide lens framed to fit, against the same
# engine computing every position
E.LATTICE_CANDIDATES = CANDIDATES
E._auto_cache.clear()
cal = suite_calibration("wide", size)
a = Undistorter(cal, channels=1, dtype=np.uint8, framing="fit", device=dev)
E.BLOCK_SKIP_MIN_SHARE = 2.0
b = Undistorter(cal, channels=1, dtype=np.uint8, framing="fit", device=dev)
img = (np.arange(size[0] * size[1]) * 2654435761 % 251).astype(np.uint8).reshape(size[1], size[0])
out["block skip"] = {"features": a.features, "plain": b.features, "share": a.block_skip_share,
                     "same": bool(np.array_equal(a(img), b(img)))}
# the kink blocks with 16-lane coordinates: the wide lens with the zero-order gain framed to
# fit, both rays, against the float64 twin with its kinks
E.BLOCK_SKIP_MIN_SHARE = 0.05
kcal = suite_calibration("wide-zero-order", size)
layout = list(E.QUAD16_LATTICE_2D_OPTIONS) + ["-DKINK_RAYS=3"]
E.get_program = lambda ctx, src, opts=(): real(ctx, src, list(opts) + ["-DCW=16"] + layout)
rows = E.LATTICE_ROWS * E.LATTICE_BLOCKS
Undistorter._rows_per_item = lambda self: rows
k = Undistorter(kcal, channels=1, dtype=np.uint8, framing="fit", refine=4, device=dev)
c, s = k.forward.centre, k.scale
def ksource(qx, qy):
    px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
    x, y = k.inverse.apply(px, py)
    return refine_newton(k.forward, px, py, x, y, 4)
tx, ty = lattice_maps(ksource, size, rows=4, quad=True, kinks=k._kink_rays(3))
lx, ly = lattice_maps(ksource, size, rows=4, quad=True)
mx, my = k.maps()
out["kink"] = {"features": k.features,
               "maps": float(max(np.abs(mx - tx).max(), np.abs(my - ty).max())),
               "moved": float(np.hypot(tx - lx, ty - ly).max())}
print(json.dumps(out))
"""


def test_quad_lattice_with_16_lane_coordinates_matches_its_twin(device):
    """The quadratic lattice with 16-lane coordinates (CW 16, the AVX-512 layout:
    8 points padded to a 16-lane chunk, or 16 points in one), forced with -DCW=16
    where the CPU has no AVX-512 (as AVX2 code), in its own process: its maps equal
    the float64 twin (reference.lattice_maps(points=8 or 16, rows=4, quad=True))
    within float32 rounding, on a direct model (the OpenCV fisheye, 8 points) and a
    Newton one (the bench lens, 8 and 16 points, with the steps refine='auto'
    takes), and its uint8 outputs are within 1 LSB of the
    float64 bilinear at the twin's positions; without group pairs there, no
    window share is measured (an extra maps run per build); the block skip (the wide
    lens framed to fit) gives the bytes of the kernel without it; the kink blocks (the
    wide lens with the zero-order gain framed to fit, -DKINK_RAYS=3) equal their twin.  Skips where the runtime cannot
    run 16-lane coordinates there (a crash of that process)."""
    import json
    import subprocess

    p = subprocess.run([sys.executable, "-c", _CW16_SCRIPT, device], capture_output=True,
                       text=True, timeout=600)
    if p.returncode < 0:
        pytest.skip(f"16-lane coordinates crashed the runtime on this CPU (signal {-p.returncode})")
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    skip = r.pop("block skip", None)
    kink = r.pop("kink", None)
    for lens, res in r.items():
        if "skip" in res:
            pytest.skip(res["skip"])
        assert {"wide_coords", "lattice_full", "lattice_rows", "lattice_quad"} <= set(res["features"]), (lens, res)
        assert res["maps"] <= 2e-4, (lens, res)
        assert res["lsb"] <= 1, (lens, res)
        # no group pairs with 16-lane coordinates, so no share measured for them
        assert "group_pairs" not in res["features"] and res["window_share"] is None, (lens, res)
    # the block skip (wide lens framed to fit): built where the blocks are out, same bytes
    assert {"wide_coords", "lattice_rows", "block_skip"} <= set(skip["features"]), skip
    assert "block_skip" not in skip["plain"] and skip["share"] >= 0.05 and skip["same"], skip
    # the kink blocks (zero-order gain, both rays): the twin with its kinks, within rounding
    # (4 steps, positions up to 1030 px: 2.6e-4 px, off the kink blocks and the same with 8
    # lanes), where they move positions by far more than that
    assert {"wide_coords", "lattice_rows", "lattice_quad", "kink_exact"} <= set(kink["features"]), kink
    assert kink["maps"] <= 3e-4 and kink["moved"] > 3e-3, kink


def test_auto_refine_takes_the_full_lattice_where_it_is_within_tolerance(device):
    """refine='auto' on a CPU frame a whole number of 64-pixel items wide tries
    the full lattice first and keeps it (its measured worst case within 0.01 px);
    an explicit refine, and a frame whose last item would overlap its
    neighbour's pixels (1100 wide), keep the closed form at every pixel."""
    cal = bench_calibration((1024, 160))
    u = Undistorter(cal, device=device)
    if u.pixels_per_item != 64:
        pytest.skip("the lattice is for CPU devices")
    assert "lattice_full" in u.features
    assert u.mapping_error["max_px"] <= 0.01
    assert "lattice_full" not in Undistorter(cal, refine=u.refine, device=device).features
    assert "lattice_full" not in Undistorter(bench_calibration((1100, 160)), device=device).features


def test_gain_lattice_matches_per_pixel_gain(device, monkeypatch):
    """An inverse with an angular gain on a lattice-wide frame: the gain's
    share of the closed form is computed at the lattice points with the
    Newton steps and interpolated (the rest of the closed form per pixel).
    On the suite's wide lens (about 1000 px of corner shift at 1280x960)
    with a zero-order gain, whose angle wraps (a kink along one ray, where
    the interpolation errs most), 1024x320, 2 steps: positions within 8e-3
    px of the per-pixel gain (-DNO_GAIN_LATTICE) and within refine='auto''s
    0.01 px of the float64 inverse over every pixel; outputs within 1 LSB.
    (Measured on an AVX2 CPU at 1100x620: 4.6e-3 px from the per-pixel gain,
    4.7e-3 px from the float64 inverse; conic 1.2e-4 and 3.8e-3.)"""
    from unbend.workflows.bench_lenses import suite_calibration

    size = (1024, 320)
    img = textured((size[1], size[0]), np.uint8, seed=5)
    cal = suite_calibration("wide-zero-order", size)
    lat = Undistorter(cal, refine=2, device=device)
    require_feature(lat, "gain_lattice")
    per_pixel = _built_with(monkeypatch, "-DNO_GAIN_LATTICE=1", cal, refine=2, device=device)
    assert "gain_lattice" not in per_pixel.features
    _close_maps(lat.maps(), per_pixel.maps(), 8e-3)
    assert lat.mapping_error["max_px"] <= 0.01
    a, b = lat(img), per_pixel(img)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_auto_refine_leaves_the_lattice_for_a_strong_kinked_gain(device):
    """A strong zero-order gain (a = 0.02: the gain's angle wraps, a kink
    along one ray, where the lattice's interpolation errs) on the wide lens,
    1100x320 (not a whole number of 64-pixel items wide, so the full
    lattice is not tried): with the Newton steps on the lattice no step count
    meets 0.01 px (measured at 1100x320: 0.0102 px with 2, 3 and 4 steps and
    the gain on the lattice, 0.0100 px with the gain per pixel), so
    refine='auto' with the plan's R3P2 inverse builds the Newton steps at every
    pixel too (-DNO_LATTICE) and meets it (measured 8e-5 px with 2 steps).  The
    higher-order inverse search then holds a candidate to the tolerance (not to
    1.25x that fallback's error) and takes R5P3 with 1 step on the lattice
    (measured 3.3e-3 px; its kernel 2.26x faster, uint8 grey).  At 1024x320 it takes the
    full lattice, whose measured worst case is within 0.01 px."""
    from unbend.calib.model import Gain
    from unbend.workflows import bench_lenses as BL

    gain = Gain("zero-order", {"a": 0.02, "b": 1.0, "alpha": 0.4})
    size = (1100, 320)
    cal = BL._brown_calibration(BL.wide_lens(size, gain), size)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(engine_mod, "HIGHER_INVERSE", 0)
        u = Undistorter(cal, device=device)
    if u.pixels_per_item != 64:
        pytest.skip("the lattice is for CPU devices")
    assert u.mapping_error["max_px"] <= 0.01 and u.refine == 2
    assert "lattice" not in u.features and not u.newton_lattice
    higher = Undistorter(cal, device=device)
    assert (higher.refine, higher.info()["inverse_model"]) == (1, "R5P3+zero-order")
    assert higher.mapping_error["max_px"] <= 0.01 and higher.newton_lattice
    size = (1024, 320)
    full = Undistorter(BL._brown_calibration(BL.wide_lens(size, gain), size), device=device)
    assert full.mapping_error["max_px"] <= 0.01
    assert "lattice_full" in full.features or not full.newton_lattice


def test_wide_coordinates_match_eight_lanes(device, monkeypatch):
    """The 16-lane coordinate function (AVX-512: one float16 per 16 pixels, with
    the lattice) gives the positions of the 8-lane one (-DNO_WIDE_COORDS, as
    on CPUs without AVX-512) within one float32 ulp, for 1 and 2 steps."""
    cal = bench_calibration((1100, 620))
    for refine in (1, 2):
        wide = Undistorter(cal, refine=refine, device=device)
        require_feature(wide, "wide_coords")
        narrow = _built_with(monkeypatch, "-DNO_WIDE_COORDS=1", cal, refine=refine, device=device)
        assert "wide_coords" not in narrow.features
        _close_maps(wide.maps(), narrow.maps(), float(np.spacing(np.float32(1024.0))))


def test_portable_build_matches_the_reference(device, monkeypatch):
    """portable=True (and UNBEND_PORTABLE=1) builds the portable core without
    the CPU add-ons: no add-on path compiled, and the output within the
    reference tolerance (on the lattice frame size too: the lattice is
    portable code)."""
    cal = calibration("strong")
    u = Undistorter(cal, channels=3, refine=1, framing="fill", portable=True, device=device)
    assert u.portable and not u.addons and u.info()["addons"] == []
    assert not {"row_windows", "wide_sampler", "wide_coords", "fast_recip", "floor_ps"} & set(u.features)
    img = textured((H, W, 3), np.uint8, seed=11)
    assert_close_to_reference(u(img), reference_output(u, img), np.uint8)
    # the environment variable, read when the plan is made (no build needed to see it)
    from unbend.host.plan import UndistortPlan

    monkeypatch.setenv("UNBEND_PORTABLE", "1")
    assert UndistortPlan(cal, channels=3, refine=1, framing="fill").portable
    monkeypatch.setenv("UNBEND_PORTABLE", "0")
    assert not UndistortPlan(cal, channels=3, refine=1, framing="fill").portable
    assert not UndistortPlan(cal, portable=False).portable
    with pytest.raises(ValueError, match="portable"):
        Undistorter(cal, portable="yes", device=device)


@pytest.mark.parametrize("spec,framing", [("R3P2", "same"), ("R", "same"), ("R5", "fit"),
                                          ("R3P2 shifted", "fill"), ("R2P3", "same")])
def test_row_polynomial_closed_form_matches_brown_eval(device, monkeypatch, spec, framing):
    """The closed-form inverse evaluated as per-row polynomials in x^2
    (ROW_POLY: radial terms, P1 P2 or none, no gain) gives the positions of
    brown_eval (-DNO_ROW_POLY) within 4 float32 ulps, with and without a
    Newton step, an inverse centred off the forward centre (a stored inverse
    may be) and a framing scale; other shapes (P3) compile brown_eval (the
    features kernel says so: no second build needed to show it)."""
    from unbend.calib.inverse import fit_inverse

    base = _strong_calibration()
    fit = fit_inverse(base.forward, base.image_size, framing, spec=spec.split()[0])
    inv = fit.model
    if spec.endswith("shifted"):
        inv = inv.replace(centre=(inv.centre[0] + 0.7, inv.centre[1] - 0.4))
    cal = Calibration(base.image_size, base.forward, inv, fit.domain)
    for refine in ((0, 1) if spec == "R3P2" else (1,)):     # each build compiles (CI time)
        fast = Undistorter(cal, refine=refine, framing=framing, device=device)
        if spec == "R2P3":
            assert "row_poly" not in fast.features     # brown_eval, as -DNO_ROW_POLY builds
            continue
        assert "row_poly" in fast.features
        plain = _built_with(monkeypatch, "-DNO_ROW_POLY=1", cal, refine=refine, framing=framing,
                            device=device)
        assert "row_poly" not in plain.features
        _close_maps(fast.maps(), plain.maps(), ULPS_4)


@pytest.mark.parametrize("lens", ["plain", "p3", "gain"])
def test_written_out_newton_step_matches_the_generic_one(device, monkeypatch, lens):
    """The Newton step written out for the common forward model (radial, P1 P2,
    no gain) gives the source positions of the generic step (brown_eval with
    its Jacobian, selected by -DGENERIC_NEWTON) within 4 float32 ulps of the
    position (other rounding, the same arithmetic); models the
    written-out step does not cover compile the generic one (the features
    kernel says so: no second build needed to show it)."""
    kw = {"plain": {}, "p3": {"tangential": (4e-3, -3e-3, 0.02)},
          "gain": {"gain": Gain("conic", {"b": 1.02, "alpha": 0.3})}}[lens]
    cal = _strong_calibration(**kw)
    for refine in (1, 2):
        fast = Undistorter(cal, refine=refine, device=device)
        assert fast.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
        if lens != "plain":
            assert "newton_written_out" not in fast.features    # as -DGENERIC_NEWTON builds
            continue
        assert "newton_written_out" in fast.features
        generic = _built_with(monkeypatch, "-DGENERIC_NEWTON=1", cal, refine=refine, device=device)
        assert "newton_written_out" not in generic.features
        _close_maps(fast.maps(), generic.maps(), ULPS_4)


_PRIORITY_SCRIPT = r"""
import json, os, sys, threading
import numpy as np
from unbend.host.context import lower_runtime_priority, select_device, _runtime_threads
from unbend.host.engine import Undistorter
from unbend.host.source import FEATURES
from unbend.workflows.bench import bench_calibration
from unbend.calib.calfile import Calibration
from unbend.calib.model import BrownModel, Gain
dev = select_device(sys.argv[1])
fwd = BrownModel((47.3, 31.6), (4e-5,), (), Gain("none", {}))
u = Undistorter(Calibration((96, 64), fwd), device=dev)
img = (np.arange(96 * 64) % 251).astype(np.uint8).reshape(64, 96)
before = u(img)
main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
try:
    lower_runtime_priority(dev, nice=20)
    refused = False
except ValueError:
    refused = True
n = lower_runtime_priority(dev)
tids = sorted(_runtime_threads[dev.platform.int_ptr])
print(json.dumps({
    "changed": n, "cpu": bool(dev.type & 2), "pocl": "portable" in dev.platform.name.lower(),
    "compute_units": int(dev.max_compute_units), "refused": refused,
    "nice": [os.getpriority(os.PRIO_PROCESS, t) for t in tids],
    "main_before": main_nice,
    "main_after": os.getpriority(os.PRIO_PROCESS, threading.get_native_id()),
    "same": bool(np.array_equal(u(img), before)), "again": lower_runtime_priority(dev)}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priorities: Linux")
def test_lower_runtime_priority(device):
    """In its own process (a lowered priority cannot be raised again): the OpenCL CPU runtime's
    worker threads go to nice 19, the calling thread keeps its priority, kernels give the same
    result, and a second call changes nothing more."""
    import json
    import subprocess

    p = subprocess.run([sys.executable, "-c", _PRIORITY_SCRIPT, device], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["refused"] and r["same"]
    assert r["main_after"] == r["main_before"]
    if not r["cpu"]:
        assert r["changed"] == 0
        return
    if r["pocl"]:       # PoCL's pthread driver starts its workers when the device is listed
        assert 1 <= r["changed"] <= r["compute_units"] + 2
    assert r["nice"].count(19) == r["changed"] and r["again"] == r["changed"]


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32], ids=lambda d: np.dtype(d).name)
def test_groups_wholly_outside_the_source_are_the_border_value(device, interpolation, dtype):
    """With the constant border, a group of lanes none of whose taps lies in
    the source is stored as the border value without sampling (entry.cl,
    SAMPLER_OUTSIDE_TEST): exactly the value the sampler gives there (the
    float64 references give it too), on a fisheye 'fit' frame where many
    groups lie wholly outside; the rest within the usual tolerance."""
    from unbend.calib.reference import remap_nearest
    from unbend.workflows.bench_lenses import _fisheye_calibration

    size = (320, 240)
    cal = _fisheye_calibration("kannala-brandt", size)
    bv = 77.0 if dtype == np.uint8 else 0.3
    u = Undistorter(cal, channels=1, dtype=dtype, framing="fit", border="constant",
                    border_value=bv, interpolation=interpolation, device=device)
    img = textured((size[1], size[0]), dtype, seed=9)
    got = u(img)
    mx, my = (m.astype(np.float64) for m in u.maps())
    if interpolation == "bilinear":
        out = ~((np.floor(mx) >= -1) & (np.floor(mx) <= size[0] - 1) &
                (np.floor(my) >= -1) & (np.floor(my) <= size[1] - 1))
        ref = to_dtype(remap_bilinear(img, mx, my, "constant", bv), dtype)
    else:
        out = ~((np.floor(mx + 0.5) >= 0) & (np.floor(mx + 0.5) <= size[0] - 1) &
                (np.floor(my + 0.5) >= 0) & (np.floor(my + 0.5) <= size[1] - 1))
        ref = to_dtype(remap_nearest(img, mx, my, "constant", bv), dtype)
    n = (size[0] // u.vector_width) * u.vector_width
    groups = out[:, :n].reshape(size[1], -1, u.vector_width).all(-1)
    assert groups.mean() > 0.05, groups.mean()              # the path is exercised
    b = np.asarray(bv, dtype)
    assert np.all(got[out] == b) and np.all(ref[out] == b)
    if interpolation == "nearest":
        # a position within float32 rounding of a tie (x + 0.5 an integer) may pick
        # either pixel: the kernel rounds its offset from the pixel, the maps store
        # the sum (samplers/nearest.cl)
        tie = np.zeros(got.shape, bool)
        for m in (mx, my):
            f = m + 0.5 - np.floor(m + 0.5)
            tie |= (f < 1e-4) | (f > 1 - 1e-4)
        assert tie.mean() < 0.01
        got, ref = np.where(tie, ref, got), ref
    assert_close_to_reference(got, ref, dtype)

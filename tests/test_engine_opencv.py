"""The OpenCL engine on OpenCV calibrations (``forward.kind`` ``opencv``).

The kernel evaluates OpenCV's own closed form (``cv2.initUndistortRectifyMap``,
R = identity) in float32 from float64 constants; nothing is fitted or refined.

Tolerances (measured with OpenCV 5.1 on this file's models, 640x480):

* maps vs ``cv2.initUndistortRectifyMap(..., CV_32FC1)``: the brief's bound
  1e-3 px; measured worst case 1.2e-4 px (float32 arithmetic on coordinates of
  ~600 px: a couple of ulps);
* uint8 images vs ``cv2.remap(..., INTER_LINEAR)`` on those float maps, and vs
  ``reference.remap_bilinear`` on the float64 ``OpenCVModel.maps``: at most
  1 LSB (a value on a rounding boundary may round the other way; OpenCV 5.1's
  float-map remap interpolates in float, without the old 1/32-px tables);
* uint16 / float32: 1 LSB / 1e-4 of the range, as tests/test_engine.py.

Compile budget: each distinct model (coefficients + new_K) is one maps program,
each (model, dtype, channels) one image program; the image tests reuse the
models of the maps tests.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from unbend.calib.calfile import load_calibration
from unbend.calib.opencv_io import opencv_calibration
from unbend.calib.opencv_model import OpenCVModel
from unbend.calib.reference import remap_bilinear, to_dtype
from unbend.cli.main import main
from unbend.host import engine as engine_mod
from unbend.host.engine import Undistorter

SIZE = (640, 480)
K = np.array([[612.3, 0.0, 318.7], [0.0, 608.9, 243.2], [0.0, 0.0, 1.0]])
#: the models of tests/test_opencv_interop.py: each length OpenCV accepts
#: (rational with strong k's, thin prism, a ~0.7 / 0.5 degree sensor tilt)
DISTS = {
    4: [-0.28, 0.09, 0.0011, -0.0007],
    5: [-0.31, 0.12, 0.0009, -0.0012, -0.02],
    8: [0.6, -0.3, 0.001, -0.002, 0.05, 0.9, -0.2, 0.08],
    12: [0.6, -0.3, 0.001, -0.002, 0.05, 0.9, -0.2, 0.08, 0.002, -0.001, 0.0015, 0.0007],
    14: [0.6, -0.3, 0.001, -0.002, 0.05, 0.9, -0.2, 0.08, 0.002, -0.001, 0.0015, 0.0007,
         0.012, -0.008],
}
#: new_K = K, or cv2.getOptimalNewCameraMatrix(alpha, centre)
VARIANTS = ["K", (0.0, False), (1.0, True)]
#: the variant the image tests use for each model (every variant is covered)
IMAGE_VARIANT = {4: "K", 5: (0.0, False), 8: (1.0, True), 12: "K", 14: (0.0, False)}
#: the engine's bound for OpenCV calibrations: refine="auto" puts the source
#: positions on a lattice where its measured worst case is within it (at 640x480
#: too), per pixel they are within float32 rounding of the float64 maps
MAP_TOL_PX = engine_mod.DIRECT_LATTICE_TOLERANCE_PX


def _vid(v) -> str:
    return "newK=K" if v == "K" else f"alpha{v[0]}{'-centred' if v[1] else ''}"


@functools.lru_cache(maxsize=None)
def model(n: int, variant, size=SIZE) -> OpenCVModel:
    D = np.array(DISTS[n])
    if variant == "K":
        return OpenCVModel(K, DISTS[n], K)
    alpha, centre = variant
    nk, _ = cv2.getOptimalNewCameraMatrix(K, D, size, alpha, size, centre)
    return OpenCVModel(K, DISTS[n], nk)


def calibration(n, variant, size=SIZE):
    return opencv_calibration(model(n, variant, size), size)


def cv2_maps(m: OpenCVModel, size):
    return cv2.initUndistortRectifyMap(m.K, np.array(m.dist), None, m.new_K, size, cv2.CV_32FC1)


def noise(shape, dtype=np.uint8, seed=0):
    """Random texture: uniform noise plus a smooth pattern (never flat)."""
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


def max_lsb(a, b) -> int:
    return int(np.abs(a.astype(np.int64) - b.astype(np.int64)).max())


# ------------------------------------------------------------------ maps
@pytest.mark.parametrize("variant", VARIANTS, ids=_vid)
@pytest.mark.parametrize("n", sorted(DISTS))
def test_maps_match_initUndistortRectifyMap(device, n, variant):
    """The engine's source positions against cv2.initUndistortRectifyMap's:
    with refine='auto' (the variant the image tests use; on the lattice where it
    is within DIRECT_LATTICE_TOLERANCE_PX) within that bound, and with refine=0
    (the other variants: the model at every pixel) within 1e-3 px (float32
    rounding; measured at most 1.6e-4 px)."""
    auto = variant == IMAGE_VARIANT[n]
    u = Undistorter(calibration(n, variant), refine="auto" if auto else 0, device=device)
    assert u.refine == 0 and u.opencv == model(n, variant) and u.inverse is None
    tol = MAP_TOL_PX if auto else 1e-3
    if not auto:
        assert not set(u.features) & {"lattice_full", "lattice_rows"}, u.features
    mx, my = u.maps()
    cx, cy = cv2_maps(u.opencv, SIZE)
    err = max(np.abs(mx - cx).max(), np.abs(my - cy).max())
    assert err < tol, (n, variant, err)
    # mapping_error: against the float64 OpenCVModel.maps, every pixel
    me = u.mapping_error
    assert me["refine"] == 0 and me["pixels"] == SIZE[0] * SIZE[1] and me["unconverged"] == 0
    fx, fy = u.opencv.maps(SIZE)
    e = np.hypot(mx - fx, my - fy)
    assert abs(e.max() - me["max_px"]) <= 1e-9 and me["max_px"] < tol
    assert abs(np.sqrt(np.mean(e * e)) - me["rms_px"]) <= 1e-9 + 1e-6 * me["rms_px"]


# ---------------------------------------------------------------- images
@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("n", sorted(DISTS))
def test_uint8_matches_cv2_remap(device, n, channels):
    variant = IMAGE_VARIANT[n]
    u = Undistorter(calibration(n, variant), channels=channels, device=device)
    shape = (SIZE[1], SIZE[0]) if channels == 1 else (SIZE[1], SIZE[0], channels)
    img = noise(shape, seed=n + channels)
    got = u(img)
    cx, cy = cv2_maps(u.opencv, SIZE)
    want = cv2.remap(img, cx, cy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    assert max_lsb(got, want) <= 1
    fx, fy = u.opencv.maps(SIZE)
    assert max_lsb(got, to_dtype(remap_bilinear(img, fx, fy, "constant", 0.0), np.uint8)) <= 1
    if n == 14:   # alpha 0: every pixel from inside; check the border semantics elsewhere
        return
    # replicate and a non-zero constant: kernel arguments, same program
    for border, cvb, value in (("replicate", cv2.BORDER_REPLICATE, 0), ("constant", cv2.BORDER_CONSTANT, 37)):
        ub = Undistorter(calibration(n, variant), channels=channels, border=border,
                         border_value=value, device=device)
        got = ub(img)
        want = cv2.remap(img, cx, cy, cv2.INTER_LINEAR, borderMode=cvb, borderValue=(value,) * 4)
        assert max_lsb(got, want) <= 1, border
        ref = to_dtype(remap_bilinear(img, fx, fy, border, value), np.uint8)
        assert max_lsb(got, ref) <= 1, border


@pytest.mark.parametrize("dtype, channels", [(np.uint16, 3), (np.float32, 1), (np.uint8, 4)],
                         ids=["u16-c3", "f32-c1", "u8-c4"])
def test_other_pixel_types(device, dtype, channels):
    """Against the float64 model the difference is the position error times
    the local gradient (random noise over the whole uint16 range: ~1e-4 px of
    float32 position error is a few uint16 LSB), so the 1-LSB check is made on
    the kernel's own maps (the sampler) and the float64 check with that budget."""
    u = Undistorter(calibration(12, "K"), channels=channels, dtype=dtype, device=device)
    shape = (SIZE[1], SIZE[0]) if channels == 1 else (SIZE[1], SIZE[0], channels)
    img = noise(shape, dtype, seed=7)
    got = u(img)
    mx, my = u.maps()
    own = to_dtype(remap_bilinear(img, mx, my), dtype)
    fx, fy = u.opencv.maps(SIZE)
    ref = to_dtype(remap_bilinear(img, fx, fy), dtype)
    f = img.astype(np.float64)
    step = max(np.abs(np.diff(f, axis=0)).max(), np.abs(np.diff(f, axis=1)).max())
    budget = 2 * step * u.mapping_error["max_px"]          # |grad| <= 2 steps per px (diagonal)
    cx, cy = cv2_maps(u.opencv, SIZE)
    want = cv2.remap(img, cx, cy, cv2.INTER_LINEAR)
    # the kernel samples at u + b (its offset form), the maps store that sum in float32:
    # up to half a float32 ulp of the largest coordinate apart
    own_budget = 2 * step * float(np.spacing(np.float32(max(SIZE)))) / 2
    if np.dtype(dtype).kind == "u":
        assert max_lsb(got, own) <= 1 + own_budget
        assert max_lsb(got, ref) <= 1 + budget
        assert max_lsb(got, want) <= 1 + 2 * budget      # cv2's maps: float32 rounding too
    else:
        assert np.abs(got.astype(np.float64) - own).max() <= 1e-4
        assert np.abs(got.astype(np.float64) - ref).max() <= 1e-5 + budget
        assert np.abs(got.astype(np.float64) - want).max() <= 1e-5 + 2 * budget


@pytest.mark.parametrize("vector_width", [1, 4])
def test_scalar_and_narrow_vector_paths(device, monkeypatch, vector_width):
    """GPUs run 1 pixel per work item: the same closed form there (and a width
    that is no multiple of the vector width: the unaligned stores)."""
    monkeypatch.setattr(engine_mod, "CPU_VECTOR_WIDTH", vector_width)
    monkeypatch.setattr(engine_mod, "GPU_VECTOR_WIDTH", vector_width)
    size = (637, 479)
    cal = opencv_calibration(model(14, "K"), size)
    u = Undistorter(cal, channels=3, device=device)
    assert u.vector_width == vector_width
    mx, my = u.maps()
    cx, cy = cv2_maps(u.opencv, size)
    assert max(np.abs(mx - cx).max(), np.abs(my - cy).max()) < MAP_TOL_PX
    img = noise((size[1], size[0], 3), seed=3)
    assert max_lsb(u(img), cv2.remap(img, cx, cy, cv2.INTER_LINEAR)) <= 1


def test_large_frame_precision(device):
    """4096x4096, refine 0 (OpenCV's closed form at every pixel): float32
    within 1e-3 px of the float64 model (strided check plus the last row and
    column); refine='auto' (which may take the coordinate lattice) within
    DIRECT_LATTICE_TOLERANCE_PX."""
    size = (4096, 4096)
    Kb = np.array([[3300.0, 0.0, 2049.37], [0.0, 3290.0, 2046.81], [0.0, 0.0, 1.0]])
    m = OpenCVModel(Kb, DISTS[14], Kb)
    auto = Undistorter(opencv_calibration(m, size), device=device)
    assert auto.mapping_error["max_px"] <= engine_mod.DIRECT_LATTICE_TOLERANCE_PX
    u = Undistorter(opencv_calibration(m, size), refine=0, device=device)
    mx, my = u.maps()
    s = 13
    uu, vv = np.arange(0, 4096, s, dtype=np.float64), np.arange(0, 4096, s, dtype=np.float64)
    fx, fy = m.distort(uu[None, :], vv[:, None])
    assert np.hypot(mx[::s, ::s] - fx, my[::s, ::s] - fy).max() < 1e-3
    last = np.arange(4096, dtype=np.float64)
    fx, fy = m.distort(last, np.full(4096, 4095.0))
    assert np.hypot(mx[-1] - fx, my[-1] - fy).max() < 1e-3
    fx, fy = m.distort(np.full(4096, 4095.0), last)
    assert np.hypot(mx[:, -1] - fx, my[:, -1] - fy).max() < 1e-3


# ------------------------------------------------------------- interface
def test_framing_and_refine_are_checked(device):
    cal = calibration(5, "K")
    for framing in ("fit", "fill"):
        with pytest.raises(ValueError, match="new_camera_matrix.*alpha"):
            Undistorter(cal, framing=framing, device=device)
    for refine in (1, 2):
        with pytest.raises(ValueError, match="refine"):
            Undistorter(cal, refine=refine, device=device)
    u = Undistorter(cal, refine=0, device=device)
    info = u.info()
    assert info["model"] == "opencv" and info["refine"] == 0 and info["scale"] == 1.0
    assert info["mapping_error"]["max_px"] < MAP_TOL_PX


def test_cli_correct_with_imported_calibration(device, tmp_path, capsys):
    """``unbend import-opencv`` then ``unbend correct``: the files equal
    cv2.remap on OpenCV's own maps within 1 LSB."""
    cal_path = tmp_path / "cam.json"
    n = 5
    assert main(["import-opencv", "--K", "612.3,608.9,318.7,243.2",
                 "--dist", ",".join(str(v) for v in DISTS[n]), "--image-size", "640x480",
                 "--alpha", "0", "-o", str(cal_path)]) == 0
    cal = load_calibration(cal_path)
    assert cal.opencv == model(n, (0.0, False))
    d = tmp_path / "in"
    d.mkdir()
    imgs = {"grey.png": noise((480, 640), seed=1), "colour.png": noise((480, 640, 3), seed=2)}
    for name, img in imgs.items():
        assert cv2.imwrite(str(d / name), img)
    out = tmp_path / "out"
    assert main(["correct", str(d), "-c", str(cal_path), "-o", str(out), "--device", device,
                 "-q", "--jobs", "1"]) == 0
    cx, cy = cv2_maps(cal.opencv, SIZE)
    for name, img in imgs.items():
        got = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
        assert got is not None and got.shape == img.shape
        assert max_lsb(got, cv2.remap(img, cx, cy, cv2.INTER_LINEAR)) <= 1, name
    # framing other than 'same': refused before any file is read, naming the file, exit code 2
    assert main(["correct", str(d), "-c", str(cal_path), "-o", str(tmp_path / "o2"),
                 "--device", device, "-q", "--framing", "fit"]) == 2
    err = capsys.readouterr().err
    assert str(cal_path) in err and "framing: expected 'same' for an OpenCV calibration" in err
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())


def test_opencv_defines_switch_steps_by_coefficients():
    from unbend.host import codegen

    d4 = codegen.opencv_defines(model(4, "K"))
    assert d4["INVERSE_KIND"] == 1 and (d4["RATIONAL"], d4["PRISM"], d4["TILT"]) == (0, 0, 0)
    d14 = codegen.opencv_defines(model(14, "K"))
    assert (d14["RATIONAL"], d14["PRISM"], d14["TILT"]) == (1, 1, 1)
    assert d14["OCV_K4"] == 0.9 and d14["OCV_S4"] == 0.0007
    assert d14["OCV_IFX"] == 1.0 / 612.3 and d14["OCV_OX"] == -318.7 / 612.3
    for v in d14.values():
        codegen.define("X", v)          # every value is emittable


def test_direct_lattice_for_a_mild_opencv_model(device):
    """refine='auto' on a CPU frame a whole number of 64-pixel items wide tries
    OpenCV's source positions on the lattice (16 or 32 points per 64-pixel work
    item, interpolated; kernels/lattice.cl) and keeps them only where the measured
    worst case is within 2.5e-3 px (uint8 outputs then stay within 1 LSB of the
    float64 bilinear at OpenCV's own map).  A mild 5-coefficient lens at
    1024x192: the maps equal the float64 twin (reference.lattice_maps of
    OpenCVModel.distort; on every 4th row, blended between, where the
    two-dimensional lattice was taken) within float32 rounding, and the uint8
    output is within 1 LSB of remap_bilinear at OpenCVModel.maps.  A lens that
    misses the tolerance on every lattice runs per pixel, as exact."""
    from unbend.calib.reference import lattice_maps

    size = (1024, 192)
    Km = np.array([[900.0, 0.0, 511.3], [0.0, 900.0, 95.6], [0.0, 0.0, 1.0]])
    m = OpenCVModel(Km, [-0.05, 0.01, 0.0004, -0.0003, 0.0])
    u = Undistorter(opencv_calibration(m, size), channels=1, dtype=np.uint8, device=device)
    if u.pixels_per_item != 64:
        pytest.skip("the lattice is for CPU devices")
    assert "lattice_full" in u.features
    assert u.mapping_error["max_px"] <= engine_mod.DIRECT_LATTICE_TOLERANCE_PX
    opts = {o.split("=")[0]: int(o.split("=")[1]) for o in u._extra_options}
    rows = opts.get("-DLATTICE_ROWS", 1)
    points = opts.get("-DLATTICE_POINTS", 16)
    quad = bool(opts.get("-DLATTICE_QUAD", 0))
    assert ("lattice_rows" in u.features) == (rows > 1)
    assert ("lattice_dense" in u.features) == (points == 32)
    assert ("lattice_quad" in u.features) == quad
    tx, ty = lattice_maps(m.distort, size, points=points, rows=rows, quad=quad)
    mx, my = u.maps()
    assert max(np.abs(mx - tx).max(), np.abs(my - ty).max()) <= 2e-4
    rng = np.random.default_rng(8)
    img = rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8)
    ox, oy = m.maps(size)
    ref = to_dtype(remap_bilinear(img, ox, oy, u.border, u.border_value), np.uint8)
    assert np.abs(u(img).astype(int) - ref.astype(int)).max() <= 1
    # the suite's 180-degree OpenCV fisheye at 256x192 misses the tolerance on
    # every lattice, the dense one on every row too: per pixel (at 512x384 the
    # 16-point quadratic lattice is within it, 2.3e-3 px; at 384x288 the same on
    # every 2nd row, 1.2e-3 px)
    from unbend.workflows.bench_lenses import suite_calibration
    big = (256, 192)
    cal = suite_calibration("opencv-fisheye", big)
    strong = Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    assert "lattice_full" not in strong.features
    # after the lattice trials the engine runs (and launches) the per-pixel kernel
    img = rng.integers(0, 256, (big[1], big[0]), dtype=np.uint8)
    ox, oy = cal.opencv.maps(big)
    ref = to_dtype(remap_bilinear(img, ox, oy, strong.border, strong.border_value), np.uint8)
    assert np.abs(strong(img).astype(int) - ref.astype(int)).max() <= 1
    assert strong.mapping_error["max_px"] < 1e-3

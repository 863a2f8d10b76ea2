"""GPU builds checked without a GPU: every kernel variant the engine builds for
a GPU device goes through a real OpenCL C compiler front end (libclang, the
``libclang`` wheel of the test extra) for nvptx64 (OpenCL C 1.2, and 3.0 with
every optional feature off), amdgcn and spir64; any error fails.  The x86
add-ons are compiled for the x86-64 levels this machine may not have (AVX2:
x86-64-v3, AVX-512: x86-64-v4), with the paths each level must enable.

Variants: every dtype x channel count x refine (0, 1, 2) x model kind
(Brown with its two code shapes: radial + P1 P2 and P3 + angular gain, with
every gain kind among them; OpenCV plain and with every optional step; a
rectified camera, R and a 3x4 P, of the OpenCV kind and of OpenCV's fisheye
kind; Kannala-Brandt with P1 P2 and an angular gain), the
image program and the maps program, with exactly the source and build
options the engine uses (``kernel_layout``, ``UndistortPlan.build_options``,
``undistort_source``).  Syntax and semantic analysis only (``-fsyntax-only``):
no code generation.  Declarations come from clang's own builtin tables
(``-fdeclare-opencl-builtins``) plus PoCL's ``opencl-c-base.h`` (types,
macros), from the ``pocl-binary-distribution`` wheel.

Negative controls show the check can fail: the x86 row windows forced on for
nvptx (and an undeclared function in the portable core) are errors.
"""
from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pytest

cindex = pytest.importorskip("clang.cindex", reason="the GPU compile check needs the libclang "
                                                    "wheel (pip install 'unbend[test]')")

from unbend.calib.calfile import Calibration  # noqa: E402
from unbend.calib.model import BrownModel, Gain  # noqa: E402
from unbend.host import engine as engine_mod  # noqa: E402
from unbend.host.plan import CHANNELS, DTYPES, UndistortPlan  # noqa: E402
from unbend.host.source import FEATURES, undistort_source  # noqa: E402


def _pocl_include() -> Path | None:
    spec = importlib.util.find_spec("pocl_binary_distribution")
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        hits = sorted(Path(root).rglob("opencl-c-base.h"))
        if hits:
            return hits[0].parent
    return None


INCLUDE = _pocl_include()
if INCLUDE is None:
    pytest.skip("PoCL's opencl-c-base.h (the pocl-binary-distribution wheel) is not installed",
                allow_module_level=True)

#: (name, clang target arguments)
GPU_TARGETS = [
    ("nvptx64 CL1.2", ["-target", "nvptx64-nvidia-nvcl", "-cl-std=CL1.2"]),
    # -cl-ext=-all: every extension and optional OpenCL C 3.0 feature off (fp64, images,
    # the generic address space, subgroups, program-scope globals ...)
    ("nvptx64 CL3.0 no optional features", ["-target", "nvptx64-nvidia-nvcl", "-cl-std=CL3.0",
                                            "-Xclang", "-cl-ext=-all"]),
    ("amdgcn CL1.2", ["-target", "amdgcn-amd-amdhsa", "-nogpulib", "-cl-std=CL1.2"]),
    ("spir64 CL1.2", ["-target", "spir64-unknown-unknown", "-cl-std=CL1.2"]),
]

#: the calibrations' frame (small: fitting their inverses is most of this module's time;
#: the frame size changes only numbers in the options); LAYOUT_WIDTHS pick the layouts
W, H = 320, 180
LAYOUT_WIDTHS = (1920, 203)     # CPU: PPW 64 (the lattice) and 16
_L = 0.5 * math.hypot(W, H)


def _brown(shape: str) -> Calibration:
    c = (W / 2 + 7.3, H / 2 - 4.1)
    if shape == "plain":      # ROW_POLY closed form, written-out Newton step
        fwd = BrownModel(c, (0.3 / _L ** 2, 0.1 / _L ** 4), (2e-3 / _L, -1e-3 / _L))
    else:                     # P3 and a gain: brown_eval and the generic Newton step
        g = {"conic": Gain("conic", {"b": 1.05, "alpha": 0.3}),
             "sine": Gain("sine", {"a": 0.02, "b": 1.0, "alpha": -0.2}),
             "zero-order": Gain("zero-order", {"a": 0.005, "b": 1.0, "alpha": 0.5}),
             "first-order": Gain("first-order", {"a": 0.001, "b": math.pi, "c": 1.0,
                                                 "alpha": 0.2})}[shape]
        fwd = BrownModel(c, (0.2 / _L ** 2, 0.05 / _L ** 4),
                         (2e-3 / _L, -1e-3 / _L, 0.02 / _L ** 2), g)
        # a stored inverse of the same shape (the negated terms: a rough inverse, within
        # what the calibration checks accept), so no inverse is fitted here
        inv = fwd.replace(radial=tuple(-k for k in fwd.radial),
                          tangential=tuple(-p for p in fwd.tangential))
        return Calibration((W, H), fwd, inv, {"framing": "same", "scale": 1.0})
    return Calibration((W, H), fwd)


def _opencv(full: bool) -> Calibration:
    from unbend.calib.opencv_io import opencv_calibration
    from unbend.calib.opencv_model import OpenCVModel

    K = np.array([[250.0, 0, 159.5], [0, 248.0, 89.5], [0, 0, 1]])
    d = ([-0.3, 0.1, 1e-3, -2e-3, 0.02, 0.01, 0.005, 0.001, 1e-3, 5e-4, 2e-4, 1e-4, 0.01, -0.02]
         if full else [-0.25, 0.08, 1e-3, -1e-3, 0.0])
    return opencv_calibration(OpenCVModel(K, d, K), (W, H))


def _stereo(kind: str) -> Calibration:
    """A rectified camera (R and a 3x4 P) of the pinhole or the fisheye OpenCV kind."""
    import cv2

    from unbend.calib.opencv_fisheye import OpenCVFisheyeModel
    from unbend.calib.opencv_io import opencv_calibration
    from unbend.calib.opencv_model import OpenCVModel

    K = np.array([[250.0, 0, 159.5], [0, 248.0, 89.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0]
    P = np.array([[240.0, 0, 155.0, -700.0], [0, 240.0, 92.0, 0], [0, 0, 1, 0]])
    if kind == "fisheye":
        return opencv_calibration(OpenCVFisheyeModel(K, [0.03, -0.01, 4e-3, -7e-4], None, R, P),
                                  (W, H))
    return opencv_calibration(OpenCVModel(K, [-0.25, 0.08, 1e-3, -1e-3, 0.0], None, R, P), (W, H))


def _fisheye_gain() -> Calibration:
    """Kannala-Brandt with P1 P2 and a first-order gain (models/fisheye.cl + models/gain.cl,
    its atan2 path): the fisheye families' fullest shape."""
    from unbend.calib.fisheye import KannalaBrandtModel

    fw = KannalaBrandtModel((W / 2 + 3.2, H / 2 - 2.5), (0.04, -0.01), (2e-5, -1e-5),
                            Gain("first-order", {"a": 0.002, "b": 2.5, "c": 1.0, "alpha": 0.7}),
                            focal=140.0)
    return Calibration((W, H), fw, None, fisheye=fw)


#: the stereo/fisheye shapes (models/opencv.cl RECTIFY, models/opencv_fisheye.cl)
STEREO_MODELS = [("opencv+R+P", _stereo("pinhole"), 0), ("opencv-fisheye+R+P", _stereo("fisheye"), 0)]

#: (model label, calibration, refine steps); every gain kind appears once, with a
#: refine step of its own so both the closed form and the Newton step see it
MODELS = ([("brown", _brown("plain"), r) for r in (0, 1, 2)]
          + [(f"brown+P3+{g}", _brown(g), r) for g, r in
             (("conic", 1), ("sine", 2), ("zero-order", 0), ("first-order", 1))]
          + [("kannala-brandt+P2+first-order", _fisheye_gain(), 1)]
          + [("opencv", _opencv(False), 0)] + STEREO_MODELS
          + [("opencv+rational+prism+tilt", _opencv(True), 0)])


def _gpu_variants():
    """Every (label, build options) of the programs the engine builds for a GPU."""
    vw, ppw, addons = engine_mod.kernel_layout(False, LAYOUT_WIDTHS[0])
    assert not addons and vw == ppw == engine_mod.GPU_VECTOR_WIDTH
    out = {}
    for label, cal, refine in MODELS:
        base = UndistortPlan(cal, refine=refine)
        for dt in DTYPES:
            for ch in CHANNELS:
                plan = base.with_format(ch, dt)
                out[f"{label} r{refine} {dt.name} c{ch}"] = plan.build_options(refine, vw, ppw)
        out[f"{label} r{refine} maps"] = base.build_options(refine, vw, ppw, image=False)
    return out


_PROBE = """
#define UNBEND_STR2(x) #x
#define UNBEND_STR(x) UNBEND_STR2(x)
#pragma message("unbend-features=" UNBEND_STR(FEATURE_ROW_WINDOWS | FEATURE_WIDE_SAMPLER | \
    FEATURE_WIDE_COORDS | FEATURE_FAST_RECIP | FEATURE_LATTICE | FEATURE_ROW_POLY | \
    FEATURE_NEWTON_WRITTEN_OUT | FEATURE_FLOOR_PS | FEATURE_INTERIOR_ROUND | \
    FEATURE_LATTICE_FULL | FEATURE_LATTICE_ROWS | FEATURE_LATTICE_DENSE | FEATURE_GROUP_PAIRS | \
    FEATURE_LATTICE_QUAD | FEATURE_BLOCK_SKIP | FEATURE_KINK_EXACT))
"""

_index = None


def compile_check(source: str, target_args, options) -> tuple:
    """``(errors, features)``: the error diagnostics of parsing ``source``
    with ``options`` for the target, and the names of the paths it compiled
    (the features bitmask of entry.cl, read back through a #pragma message)."""
    global _index
    if _index is None:
        _index = cindex.Index.create()
    args = (["-x", "cl"] + list(target_args) + ["-I", str(INCLUDE), "-Xclang", "-fdeclare-opencl-builtins",
                                                  "-include", str(INCLUDE / "opencl-c-base.h"),
                                                  "-fsyntax-only"] + list(options))
    tu = _index.parse("unbend.cl", args=args, unsaved_files=[("unbend.cl", source + _PROBE)])
    errors, mask = [], None
    for d in tu.diagnostics:
        m = re.search(r"unbend-features=([0-9 |]+)", d.spelling)
        if m:
            mask = sum(int(v) for v in m.group(1).split("|"))
        elif d.severity >= cindex.Diagnostic.Error:
            errors.append(f"{d.location.line}: {d.spelling}")
    names = None if mask is None else [n for n, (bit, _, _) in FEATURES.items() if mask & bit]
    return errors, names


@pytest.mark.parametrize("target", [t for _, t in GPU_TARGETS], ids=[n for n, _ in GPU_TARGETS])
def test_every_gpu_variant_compiles(target):
    src = undistort_source(addons=False)
    variants = _gpu_variants()
    assert len(variants) == len(MODELS) * (len(DTYPES) * len(CHANNELS) + 1)
    bad = {}
    for label, options in variants.items():
        errors, features = compile_check(src, target, options)
        if errors:
            bad[label] = errors[:3]
            continue
        # the portable core only: no CPU path on a GPU, the lattice included
        assert features is not None and set(features) <= {"row_poly", "newton_written_out"}, \
            (label, features)
    assert not bad, f"{len(bad)} of {len(variants)} variants fail to compile: {bad}"


def test_the_check_can_fail():
    """Negative controls: the x86 row windows forced on for nvptx (their
    pshufb builtins do not exist there) and an undeclared function in the
    portable core are errors; the same forced build for x86-64 is not."""
    nvptx = GPU_TARGETS[0][1]
    forced = ["-DVW=8", "-DPPW=16", "-DROW_PSHUFB=1"]
    errors, _ = compile_check(undistort_source(addons=True), nvptx, forced)
    assert any("pshufb" in e for e in errors), errors[:5]
    x86 = ["-target", "x86_64-unknown-linux-gnu", "-march=x86-64-v3", "-cl-std=CL1.2"]
    assert compile_check(undistort_source(addons=True), x86, forced)[0] == []
    broken = undistort_source(addons=False).replace(
        "INLINE void sample_store(", "INLINE void unbend_broken(void) { undeclared_fn(1); }\n"
        "INLINE void sample_store(", 1)
    errors, _ = compile_check(broken, nvptx, [])
    assert any("undeclared_fn" in e for e in errors), errors


@pytest.mark.parametrize("level", ["x86-64-v3", "x86-64-v4"])
def test_x86_addons_compile_for_each_level(level):
    """The CPU programs (VW 8, PPW 64 and 16, add-ons joined) of every format
    and refine for AVX2 (x86-64-v3) and AVX-512 (x86-64-v4) CPUs, which this
    machine may not be: no errors, and the paths each level must enable."""
    target = ["-target", "x86_64-unknown-linux-gnu", f"-march={level}", "-cl-std=CL1.2"]
    src = undistort_source(addons=True)
    avx512 = level == "x86-64-v4"
    bad = {}
    for width in LAYOUT_WIDTHS:
        vw, ppw, addons = engine_mod.kernel_layout(True, width)
        assert addons and vw == 8
        # refine 1 of each code shape (0 and 2 change nothing in the add-ons)
        for label, cal, refine in (MODELS[1], MODELS[3], *STEREO_MODELS, MODELS[-1]):
            base = UndistortPlan(cal, refine=refine)
            for dt in DTYPES:
                for ch in CHANNELS:
                    key = f"{label} r{refine} {dt.name} c{ch} PPW {ppw}"
                    errors, features = compile_check(
                        src, target, base.with_format(ch, dt).build_options(refine, vw, ppw))
                    if errors:
                        bad[key] = errors[:3]
                        continue
                    u8 = dt == np.dtype(np.uint8)
                    want = set()
                    if u8 or ch == 1:      # float32 grey: vpermi2ps, or AVX2 vpermps
                        want.add("row_windows")
                    if avx512 and ppw >= 16 and (ch == 1 or u8):
                        want.add("wide_sampler")
                    if avx512 and ppw >= 16:
                        want.add("wide_coords")
                    want.add("fast_recip")
                    want.add("floor_ps")
                    if not avx512 and u8 and ch in (1, 4):
                        want.add("interior_round")
                    if not avx512 and ppw % 16 == 0 and (ch == 1 or (u8 and ch == 4)):
                        want.add("group_pairs")     # 8-lane groups two at a time (AVX2)
                    got = set(features) - {"lattice", "row_poly", "newton_written_out"}
                    assert got == want, (key, sorted(got), sorted(want))
                    if label == "brown" and refine and ppw == 64:
                        assert "lattice" in features, key
    assert not bad, f"{len(bad)} CPU variants fail to compile for {level}: {bad}"


@pytest.mark.parametrize("level", ["x86-64-v3", "x86-64-v4"])
def test_coordinate_lattices_compile_for_each_level(level):
    """The full and two-dimensional coordinate lattices (-DLATTICE_FULL,
    -DLATTICE_ROWS, -DLATTICE_POINTS: refine='auto''s candidates; PPW 64; the grey ones
    with the block skip, -DBLOCK_SKIP, and the kink blocks, -DKINK_RAYS=3, which the
    zero- and first-order gains take) for every model shape, uint8 grey and RGBA, for
    AVX2 (CW 8) and AVX-512 (CW 16, which this machine may not have): no
    errors, and the features kernel reports the lattice the options ask for."""
    target = ["-target", "x86_64-unknown-linux-gnu", f"-march={level}", "-cl-std=CL1.2"]
    src = undistort_source(addons=True)
    vw, ppw, addons = engine_mod.kernel_layout(True, LAYOUT_WIDTHS[0])
    assert ppw == 64
    bad = {}
    for label, cal, refine in MODELS:
        base = UndistortPlan(cal, refine=refine)
        for extra in engine_mod.LATTICE_CANDIDATES:
            for ch in (1, 4):
                key = f"{label} r{refine} c{ch} {' '.join(extra)}"
                opts = base.with_format(ch, np.dtype(np.uint8)).build_options(refine, vw, ppw)
                # the block skip and the kink blocks (both rays) on the grey builds (the
                # engine adds them where blocks are out, where a kink holds a layout back)
                skip = ["-DBLOCK_SKIP=1", "-DKINK_RAYS=3"] if ch == 1 else []
                errors, features = compile_check(src, target, opts + list(extra) + skip)
                if errors:
                    bad[key] = errors[:3]
                    continue
                assert "lattice_full" in features and "lattice" in features, (key, features)
                assert ("lattice_rows" in features) == any(
                    o.startswith("-DLATTICE_ROWS=") for o in extra), (key, features)
                assert ("lattice_dense" in features) == ("-DLATTICE_POINTS=32" in extra), (
                    key, features)
                assert ("lattice_quad" in features) == ("-DLATTICE_QUAD=1" in extra), (
                    key, features)
                assert ("block_skip" in features) == bool(skip and "lattice_rows" in features), (
                    key, features)
                kinked = "zero-order" in label or "first-order" in label
                assert ("kink_exact" in features) == bool(
                    skip and kinked and "lattice_rows" in features), (key, features)
    assert not bad, f"{len(bad)} lattice variants fail to compile for {level}: {bad}"

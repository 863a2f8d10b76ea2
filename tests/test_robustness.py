"""Robustness against bad input: calibration files, models that cannot be
inverted, images of every awkward size, layout and type, and paths.

Every input is either accepted and handled correctly, or refused with a
clear error naming what is wrong -- never a crash, a traceback from deep
inside, an ``inf`` in kernel source, or a wrong image.  What each test
tried is counted (:func:`tests._fault_helpers.tally`); ``docs/robustness.md``
quotes the counts of a run.

Correct output means: equal (integer types within 1 LSB, float32 within 1e-4
of the data range; see ``_fault_helpers.assert_matches_cpu``) to the float64
CPU sampler ``reference.remap_bilinear`` + ``to_dtype`` applied at the
engine's own source positions (``Undistorter.maps()``).
"""
from __future__ import annotations

import copy
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import (DeviceBudget, assert_matches_cpu, cli, tally, textured,  # noqa: E402
                            tiny_calibration)

from unbend.calib import calibrate as C  # noqa: E402
from unbend.calib.calfile import (FORMAT, MAX_DEPTH, MAX_FILE_BYTES, Calibration,  # noqa: E402
                                  calibration_from_dict, load_calibration, save_calibration)
from unbend.calib.model import BrownModel, Gain  # noqa: E402
from unbend.errors import CalibrationError, ImageError, OpenCLError, UnbendError  # noqa: E402
from unbend.host import engine as engine_mod  # noqa: E402
from unbend.host.cache import get_program as real_get_program  # noqa: E402
from unbend.host.engine import Undistorter  # noqa: E402
from unbend.workflows import batch  # noqa: E402
from unbend.workflows.batch import OutputError, UndistorterCache, correct_files, output_path  # noqa: E402
from unbend.workflows.inputs import expand_inputs  # noqa: E402

F32_MAX = float(np.finfo(np.float32).max)
W, H = 24, 16


def small_doc(w=W, h=H, inverse=False) -> dict:
    """A valid calibration of a small frame (mild barrel, tangential terms, a gain)."""
    L = 0.5 * math.hypot(w, h)
    fwd = {"centre": [(w - 1) / 2 + 0.137, (h - 1) / 2 - 0.071],
           "radial": [0.05 / L ** 2, 0.01 / L ** 4], "tangential": [0.001 / L, -0.002 / L],
           "gain": {"kind": "conic", "b": 1.02, "alpha": 0.3}}
    doc = {"format": FORMAT, "image_size": [w, h], "forward": fwd, "fit": {"rms_px": 0.01}}
    if inverse:
        cal = calibration_from_dict(copy.deepcopy(doc))
        inv, dom = cal.inverse_for("same")
        doc["inverse"] = dict(inv.to_dict(), domain=dom)
    return doc


# ====================================================================== calibration files
def test_file_at_the_size_limit_loads_one_byte_more_does_not(tmp_path):
    """A document padded to exactly MAX_FILE_BYTES loads (in bounded time);
    one byte more is refused by name, before it is parsed."""
    text = json.dumps(small_doc())
    p = tmp_path / "at.json"
    p.write_text(text + " " * (MAX_FILE_BYTES - len(text)))
    assert p.stat().st_size == MAX_FILE_BYTES
    t0 = time.perf_counter()
    cal = load_calibration(p)
    assert time.perf_counter() - t0 < 5 and cal.image_size == (W, H)
    p.write_text(text + " " * (MAX_FILE_BYTES + 1 - len(text)))
    with pytest.raises(CalibrationError, match=re.escape(str(p)) + ".*bytes"):
        load_calibration(p)
    tally("calibration files", tried=2, accepted=1, rejected=1)


def test_huge_but_valid_fit_section_loads_round_trips_and_builds(tmp_path, device):
    """13 MB of statistics (1.2 million numbers) is a legal file: it loads in
    bounded time, re-saves identically, and the engine builds from it."""
    doc = small_doc()
    rng = np.random.default_rng(0)
    doc["fit"]["per_point"] = [round(float(v), 6) for v in rng.normal(size=1_200_000)]
    p = tmp_path / "huge.json"
    p.write_text(json.dumps(doc))
    assert 12e6 < p.stat().st_size <= MAX_FILE_BYTES
    t0 = time.perf_counter()
    cal = load_calibration(p)
    assert time.perf_counter() - t0 < 10
    save_calibration(cal, tmp_path / "again.json")
    assert load_calibration(tmp_path / "again.json").fit == cal.fit
    u = Undistorter(cal, device=device)
    img = textured((H, W), np.uint8)
    assert_matches_cpu(u(img), u, img)
    tally("calibration files", tried=1, accepted=1)


def test_nesting_boundary_both_sides(tmp_path):
    """The deepest accepted nesting loads and round-trips; one level more is a
    CalibrationError naming the field and 'nesting' (never RecursionError)."""
    def doc_with(depth):
        d = small_doc()
        node = 1.5
        for _ in range(depth):
            node = [node]
        d["fit"]["deep"] = node
        return d

    accepted = rejected = 0
    for depth in range(MAX_DEPTH - 4, MAX_DEPTH + 2):
        p = tmp_path / f"d{depth}.json"
        p.write_text(json.dumps(doc_with(depth)))
        try:
            cal = load_calibration(p)
        except CalibrationError as e:
            assert "fit.deep" in str(e) and "nesting" in str(e), e
            rejected += 1
            continue
        accepted += 1
        assert rejected == 0, "accepted a deeper document after refusing a shallower one"
        save_calibration(cal, tmp_path / "o.json")
        assert load_calibration(tmp_path / "o.json").fit == cal.fit
    assert accepted and rejected
    tally("calibration files", tried=accepted + rejected, accepted=accepted, rejected=rejected)


# ------------------------------------------------- only validated numbers reach kernel source
_LITERAL = re.compile(r"^-D[A-Z_][A-Z0-9_]*=(-?[0-9]+|-?[0-9]\.[0-9]{9}e[+-][0-9]{2,3}f)$")
_PASS_THROUGH = ("-DDTYPE=", "-DCHANNELS=", "-DVW=", "-DREFINE=")


class KernelOptionAudit:
    """Stands in for ``engine.get_program``: checks every build option the
    engine asks for (each a ``-DNAME=literal`` whose literal is an int32 or a
    float literal that parses back to a finite float32), then hands out a real
    program built only from the pixel-format options (so the audit needs a few
    compilations in all, not one per model)."""

    def __init__(self):
        self.options = 0
        self.floats = 0

    def __call__(self, context, source, options=()):
        for o in options:
            if o.startswith("-I"):
                continue
            assert _LITERAL.match(o), f"build option not a validated literal: {o!r}"
            value = o.split("=", 1)[1]
            if value.endswith("f"):
                # the compiler reads the literal as a float32: it must be finite there
                # and the text must be that float32 printed back (a round trip)
                with np.errstate(over="ignore"):
                    v32 = np.float32(float(value[:-1]))
                assert np.isfinite(v32) and "%.9e" % float(v32) == value[:-1], o
                self.floats += 1
            else:
                assert -2 ** 31 < int(value) < 2 ** 31, o
            self.options += 1
        keep = [o for o in options if o.startswith(_PASS_THROUGH)]
        return real_get_program(context, source, keep)


_EXTREMES = [1e308, -1e308, 1.7976931348623157e308, 5e-324, -5e-324, 1e-320, 3.4e38, 3.5e38,
             -3.4e38, 1e38, 1e39, 1e-45, 1e-46, 1e30, -1e30, 1e15, 1e-15, 0.0, -0.0, 1.0, -1.0,
             2 ** 31, 2 ** 63, -2 ** 63, 10 ** 30, 0.5, 1e-3, -1e-3, 1e-6, 7.0]
# the numbers the engine turns into kernel constants
_FIELDS = [("forward", "centre", 0), ("forward", "centre", 1), ("forward", "radial", 0),
           ("forward", "radial", 1), ("forward", "tangential", 0), ("forward", "tangential", 1),
           ("forward", "gain", "b"), ("forward", "gain", "alpha"), ("inverse", "centre", 0),
           ("inverse", "radial", 0), ("inverse", "radial", 2), ("inverse", "tangential", 1),
           ("inverse", "gain", "b"), ("inverse", "gain", "alpha"), ("inverse", "domain", "scale")]

extreme_edit = st.tuples(st.sampled_from(_FIELDS),
                         st.one_of(st.sampled_from(_EXTREMES),
                                   st.floats(allow_nan=False, allow_infinity=False),
                                   st.floats(-1e-2, 1e-2)))
extra_terms = st.lists(st.one_of(st.sampled_from(_EXTREMES), st.floats(-1e-3, 1e-3)), max_size=3)


@pytest.fixture(scope="module")
def audit():
    return KernelOptionAudit()


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(edits=st.lists(extreme_edit, min_size=1, max_size=3), more=extra_terms,
       with_inverse=st.booleans(),
       size=st.sampled_from([(W, H), (2, 1), (3, 2), (2, 40), (97, 3)]),
       framing=st.sampled_from(["same", "fit", "fill"]))
def test_accepted_extreme_files_never_put_unvalidated_values_in_kernels(
        tmp_path, device, audit, monkeypatch, edits, more, with_inverse, size, framing):
    """Files with extreme but finite numbers in every field the kernel uses
    (1e308, 5e-324, float32's limits, 2**63 ...): each is refused on load, or
    refused by the engine with a CalibrationError / ValueError naming the
    problem, or builds an engine whose every build option is a validated
    finite float32 / int32 literal.  Nothing else escapes."""
    doc = small_doc(*size, inverse=with_inverse)
    for (part, key, idx), value in edits:
        if part not in doc:
            continue
        doc[part][key][idx] = value
    doc["forward"]["radial"] += more
    p = tmp_path / "x.json"
    p.write_text(json.dumps(doc))
    try:
        cal = load_calibration(p)
    except CalibrationError as e:
        assert str(p) in str(e)
        tally("calibration extremes", tried=1, rejected_on_load=1)
        return
    monkeypatch.setattr(engine_mod, "get_program", audit)
    try:
        u = Undistorter(cal, framing=framing, device=device)
    except (CalibrationError, ValueError) as e:
        assert isinstance(e, UnbendError) or "expected" in str(e), e
        tally("calibration extremes", tried=1, rejected_by_engine=1)
        return
    assert np.isfinite(u.scale) and u.refine in range(engine_mod.MAX_REFINE + 1)
    tally("calibration extremes", tried=1, built=1)


def test_option_audit_inspects_every_option_and_can_fail(tmp_path, device, monkeypatch):
    """The audit the property test relies on, on its own (no test order): an
    engine built through it has every build option inspected, float literals
    among them, and options that are not validated literals fail it (NaN, too
    few digits, a float32 overflow, an int beyond int32, free text)."""
    p = tmp_path / "x.json"
    p.write_text(json.dumps(small_doc(inverse=True)))
    audit = KernelOptionAudit()
    monkeypatch.setattr(engine_mod, "get_program", audit)
    u = Undistorter(load_calibration(p), refine=1, device=device)
    assert audit.options >= 20 and audit.floats >= 10, (audit.options, audit.floats)
    seen = audit.options
    for bad in ("-DINV_K1=nan", "-DINV_K1=0.1f", "-DINV_K1=3.500000000e+38f",
                "-DCXI=4294967296", "-DINV_K1=1.0f+x"):
        with pytest.raises(AssertionError):
            audit(u.context, "", [bad])
    assert audit.options == seen
    tally("calibration extremes", build_options_checked=audit.options,
          float_literals_checked=audit.floats)


EXTREME_FILES = {
    # (description, edit, expected: "error" or "ok")
    "K1 = 1e308": ({"forward.radial": [1e308]}, "forward.radial[0]"),
    "K1 = -1.8e308": ({"forward.radial": [-1.7976931348623157e308]}, "forward.radial[0]"),
    "P1 = 1e308": ({"forward.tangential": [1e308, 0.0]}, "forward.tangential[0]"),
    "K9 = 1e300 (overflows once normalised)": (
        {"forward.radial": [1e-4] + [0.0] * 7 + [1e300]}, "forward.radial[8]"),
    "centre 1e308": ({"forward.centre": [1e308, 7.5]}, "forward.centre[0]"),
    "gain b 1e308": ({"forward.gain": {"kind": "conic", "b": 1e308, "alpha": 0.0}}, "forward.gain.b"),
    "inverse K1 1e308": ({"inverse.radial": [1e308]}, "inverse.radial[0]"),
    "inverse K1 1e36 (fits float32, no inverse at all)": ({"inverse.radial": [1e36]}, "inverse"),
    "K1 = 1e30 (cannot be inverted)": ({"forward.radial": [1e30]}, "cannot be inverted"),
}


@pytest.mark.parametrize("name", list(EXTREME_FILES))
def test_extreme_files_are_refused_by_name_before_any_kernel(tmp_path, device, name, monkeypatch):
    edit, field = EXTREME_FILES[name]
    doc = small_doc(inverse=True)
    for k, v in edit.items():
        part, key = k.split(".")
        doc[part][key] = v
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(doc))
    cal = load_calibration(p)              # finite float64: the loader accepts it (calfile docs)
    built = []
    monkeypatch.setattr(engine_mod, "get_program", lambda *a: built.append(a) or real_get_program(*a))
    with pytest.raises(CalibrationError) as e:
        Undistorter(cal, device=device)
    assert str(p) in str(e.value) and field in str(e.value), str(e.value)
    assert not built, "a kernel was built for a refused calibration"
    tally("calibration extremes", tried=1, refused_by_name=1)


def test_extreme_but_representable_values_compile_and_are_correct(device):
    """Values at the edge of what the kernel can hold, through the real
    compiler: a denormal float32 coefficient, one of 1e-320 (rounds to 0), a
    huge alpha (reduced mod 2 pi), and tangential terms of 1e-300.  The engine builds and its output equals the CPU's."""
    L = 0.5 * math.hypot(W, H)
    cases = [
        BrownModel((11.6, 7.4), (0.05 / L ** 2, 1e-40 / L ** 4), ()),
        BrownModel((11.6, 7.4), (0.05 / L ** 2, 1e-320), ()),
        BrownModel((11.6, 7.4), (0.05 / L ** 2,), (), Gain("conic", {"b": 1.05, "alpha": 1e300})),
        BrownModel((11.6, 7.4), (0.05 / L ** 2,), (1e-300, -1e-300)),
    ]
    for fwd in cases:
        u = Undistorter(Calibration((W, H), fwd), channels=3, dtype=np.float32, device=device)
        img = textured((H, W, 3), np.float32)
        assert_matches_cpu(u(img), u, img)
    tally("calibration extremes", tried=len(cases), built_and_correct=len(cases))


# ====================================================================== models that fold
def _cal_file(tmp_path, fwd: BrownModel, size, inverse=None, domain=None, name="cal.json"):
    cal = Calibration(size, fwd, inverse, domain or {"framing": "same", "scale": 1.0})
    p = tmp_path / name
    p.write_text(json.dumps(cal.to_dict()))
    return p


FOLDS = {
    # name: (forward, size, framing, words the message must hold)
    "folds inside the image": (BrownModel((31.7, 23.2), (-1.2e-3,), ()), (64, 48), "same",
                               ["folds the frame over near", "Jacobian"]),
    "folds with tangential terms": (BrownModel((31.7, 23.2), (-3e-4,), (-0.03, 0.02)), (64, 48),
                                    "same", ["folds"]),
    "folds off centre (gain)": (BrownModel((10.2, 40.1), (-4e-4,), (), Gain("sine", {"a": 0.3, "b": 1.0, "alpha": 0.2})),
                                (64, 48), "same", ["folds"]),
    # folds beyond the source frame, where the 'fit' output frame still looks
    "no inverse beyond the frame ('fit')": (BrownModel((31.7, 23.2), (0.3 / 40 ** 2, -0.3 / 40 ** 4), ()),
                                            (64, 48), "fit",
                                            ["cannot be inverted", "output pixel (", "'fit'"]),
    # the correction never reaches the output corners: they have no source position
    "no inverse at the output corners": (BrownModel((31.7, 23.2), (-1.5e-4,), ()), (64, 48),
                                         "same", ["cannot be inverted", "output pixel ("]),
}


@pytest.mark.parametrize("name", list(FOLDS))
@pytest.mark.parametrize("stored", [False, True], ids=["fitted-inverse", "stored-inverse"])
def test_models_that_cannot_be_inverted_are_refused_saying_where(tmp_path, device, name, stored):
    """Detected at calibration (check_forward, where it applies), at load ->
    engine construction (with or without an inverse stored in the file), by
    the batch before any file is read, and by the CLI (exit 2, one line)."""
    fwd, size, framing, words = FOLDS[name]
    inverse = domain = None
    if stored:   # a plausible inverse stored with the file (the identity plus a sign flip)
        inverse = BrownModel(fwd.centre, tuple(-k for k in fwd.radial), ())
        domain = {"framing": framing, "scale": 1.0}
    p = _cal_file(tmp_path, fwd, size, inverse, domain)
    if "folds" in words[0]:
        with pytest.raises(C.CalibrationFailed, match="folds"):
            C.check_forward(fwd, size, free_centre=False)
    cal = load_calibration(p)
    with pytest.raises(CalibrationError) as e:
        Undistorter(cal, framing=framing, device=device)
    msg = str(e.value)
    assert str(p) in msg and all(w in msg for w in words), msg
    # where: a pixel position inside the frame
    nums = [float(v) for v in re.findall(r"\((-?[\d.]+), (-?[\d.]+)\)", msg)[0]]
    assert 0 <= nums[0] <= size[0] and 0 <= nums[1] <= size[1], msg
    # the batch refuses before any work
    with pytest.raises(CalibrationError):
        UndistorterCache(cal, framing=framing, device=device)
    tally("folding models", tried=1, refused_at_engine=1, refused_by_batch=1)


def test_folding_calibration_through_the_cli(tmp_path, device):
    fwd, size, _, _ = FOLDS["folds inside the image"]
    p = _cal_file(tmp_path, fwd, size, BrownModel(fwd.centre, (1.2e-3,), ()))
    img = tmp_path / "in" / "a.png"
    img.parent.mkdir()
    cv2.imwrite(str(img), textured((size[1], size[0]), np.uint8))
    for verb in (["correct", img, "-c", p, "-o", tmp_path / "out", "--device", device],
                 ["export-opencv", p, "-o", tmp_path / "maps.yaml"]):
        r = cli(verb)
        assert r.returncode == 2, (r.returncode, r.stderr)
        assert "folds the frame over near" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())
    assert not (tmp_path / "maps.yaml").exists()
    tally("folding models", tried=2, refused_by_cli=2)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(k1=st.floats(-2.0, 2.0), k2=st.floats(-2.0, 2.0), p1=st.floats(-0.05, 0.05))
def test_calibrator_and_engine_agree_on_folds(k1, k2, p1):
    """Random models (normalised coefficients): whatever check_forward (the
    calibrator's test) refuses, the load/engine path refuses too."""
    size = (64, 48)
    L = 0.5 * math.hypot(*size)
    fwd = BrownModel((31.7, 23.2), (k1 / L ** 2, k2 / L ** 4), (p1 / L, 0.0))
    try:
        C.check_forward(fwd, size, free_centre=False)
        folds = False
    except C.CalibrationFailed:
        folds = True
    cal = Calibration(size, fwd)
    try:
        cal.check_invertible("same")
        usable = True
    except CalibrationError as e:
        usable = False
        assert "forward" in str(e)
    assert not (folds and usable)
    tally("folding models", random_models=1, fold=int(folds), refused_at_load=int(not usable))


# ====================================================================== images
SIZES = [(2, 1), (9, 1), (31, 1), (2, 2), (3, 2), (2, 33), (5, 7), (17, 13), (33, 3)]
COMBOS = [(np.uint8, 1, "constant"), (np.uint16, 3, "replicate"), (np.float32, 4, "constant"),
          (np.uint8, 4, "replicate"), (np.float32, 1, "replicate"), (np.uint16, 1, "constant"),
          (np.uint8, 3, "constant"), (np.float32, 3, "replicate"), (np.uint16, 4, "constant")]


@pytest.mark.parametrize("i", range(len(SIZES)), ids=[f"{w}x{h}" for w, h in SIZES])
def test_tiny_and_odd_frames_are_correct(device, i):
    """Nx1 rows, 2-pixel frames, odd sizes: each with a different pixel type,
    channel count and border, against the CPU."""
    (w, h), (dt, c, border) = SIZES[i], COMBOS[i]
    u = Undistorter(tiny_calibration(w, h), channels=c, dtype=dt, border=border,
                    border_value=3, device=device)
    img = textured(u.shape, dt, seed=i)
    assert_matches_cpu(u(img), u, img)
    tally("images", sizes_tried=1, correct=1)


@pytest.mark.parametrize("w,h", [(1, 1), (1, 9), (1, 65536)])
def test_one_pixel_wide_frames_are_a_clear_error(device, w, h):
    """The engine needs two columns (its source positions interpolate
    between neighbours); one-pixel-wide frames are refused by name."""
    with pytest.raises(CalibrationError, match=r"at least 2 pixels wide, got %dx%d" % (w, h)):
        Undistorter(tiny_calibration(w, h), device=device)
    tally("images", sizes_tried=1, clear_error=1)


def _max_alloc(device):
    from unbend.host.context import select_device

    return int(select_device(device).max_mem_alloc_size)


def test_frame_at_the_allocation_limit_works(device, monkeypatch):
    """With the device's per-buffer limit (monkeypatched) set to exactly one
    frame's bytes, that frame is corrected correctly: on the copy path, with
    the engine's two frame buffers, and on the zero-copy path, wrapping the
    caller's arrays."""
    for zero_copy in (False, True):
        monkeypatch.setattr(engine_mod, "USE_ZERO_COPY", zero_copy)
        _frame_at_the_allocation_limit(device, monkeypatch)


def _frame_at_the_allocation_limit(device, monkeypatch):
    w, h, c = 40, 30, 3
    budget = DeviceBudget(monkeypatch, max_alloc=w * h * c * 4)
    u = Undistorter(tiny_calibration(w, h), channels=c, dtype=np.float32, refine=1, device=device)
    img = textured((h, w, c), np.float32)
    assert_matches_cpu(u(img), u, img)
    held = 0 if u.zero_copy else 2 * w * h * c * 4
    assert u.info()["memory_bytes"] == held and budget.refused == 0
    tally("images", limit_tried=1, correct=1)


def test_frame_one_beyond_the_allocation_limit_is_a_clear_error(device, monkeypatch):
    w, h, c = 40, 31, 3
    DeviceBudget(monkeypatch, max_alloc=40 * 30 * c * 4)
    tally("images", limit_tried=1)
    u = Undistorter(tiny_calibration(w, h), channels=c, dtype=np.float32, refine=1, device=device)
    with pytest.raises(OpenCLError) as e:
        u(textured((h, w, c), np.float32))
    assert re.search(r"\d+ bytes", str(e.value)) and "max_mem_alloc_size" in str(e.value)


def test_largest_calibration_frame_beyond_the_real_device_limit(device, monkeypatch):
    """The real device's limit: nothing is materialised (the image is a
    broadcast view, the map check is skipped with refine=0, and the buffer
    class refuses what the device says it cannot hold)."""
    w = h = 65536
    need = w * h * 4 * 4
    limit = _max_alloc(device)
    if need <= limit:
        pytest.skip("this device could hold a 64 GiB buffer: the test would allocate it")
    DeviceBudget(monkeypatch, max_alloc=limit)
    tally("images", limit_tried=1)
    cal = Calibration((w, h), BrownModel((32767.3, 32768.6), (1e-12,), ()))
    # refused at construction, before anything is compiled or allocated
    with pytest.raises(OpenCLError, match=r"needs one buffer of \d+ bytes.*max_mem_alloc_size"):
        Undistorter(cal, channels=4, dtype=np.float32, refine=0, device=device)
    tally("images", clear_error=1)


@pytest.fixture(scope="module")
def rgb_engine(device):
    return Undistorter(tiny_calibration(33, 21), channels=3, dtype=np.uint8, device=device)


def _layouts(img):
    """Views of ``img`` (HxWx3) in every layout, each holding the same pixels."""
    h, w, c = img.shape
    big = np.zeros((2 * h, 3 * w, c + 1), img.dtype)
    big[::2, ::3, :c] = img
    ro = img.copy()
    ro.flags.writeable = False
    f = np.asfortranarray(img)
    flipped = np.ascontiguousarray(img[::-1, ::-1])[::-1, ::-1]
    planar = np.ascontiguousarray(img.transpose(2, 0, 1)).transpose(1, 2, 0)
    return {"strided": big[::2, ::3, :c], "read-only": ro, "fortran": f,
            "negative strides": flipped, "planar (transposed)": planar}


def test_non_contiguous_and_read_only_inputs(rgb_engine, tmp_path):
    u = rgb_engine
    img = textured(u.shape, np.uint8, seed=3)
    want = u(img)
    assert_matches_cpu(want, u, img)
    views = _layouts(img)
    mm_path = tmp_path / "img.raw"
    img.tofile(mm_path)
    views["read-only memmap"] = np.memmap(mm_path, np.uint8, "r", shape=img.shape)
    for name, v in views.items():
        np.testing.assert_array_equal(v, img)
        np.testing.assert_array_equal(u(v), want, err_msg=name)
        np.testing.assert_array_equal(v, img, err_msg=f"{name}: the input changed")
    # zero strides (read-only broadcast views): the same as their contiguous copy
    for name, v in {"row broadcast": np.broadcast_to(img[:1], img.shape),
                    "pixel broadcast": np.broadcast_to(img[5:6, 7:8], img.shape)}.items():
        np.testing.assert_array_equal(u(v), u(np.ascontiguousarray(v)), err_msg=name)
        assert_matches_cpu(u(v), u, v)
    tally("images", layouts_tried=len(views) + 2, correct=len(views) + 2)


def test_out_arrays_of_every_layout_and_in_place(rgb_engine):
    u = rgb_engine
    img = textured(u.shape, np.uint8, seed=4)
    want = u(img)
    h, w, c = img.shape
    outs = {"c": np.empty_like(img), "strided": np.zeros((h, 2 * w, c), np.uint8)[:, ::2],
            "fortran": np.empty(img.shape, np.uint8, order="F")}
    for name, o in outs.items():
        r = u(img, out=o)
        assert r is o
        np.testing.assert_array_equal(o, want, err_msg=name)
    same = img.copy()
    assert u(same, out=same) is same          # in place: the input is uploaded first
    np.testing.assert_array_equal(same, want)
    ro = np.empty_like(img)
    ro.flags.writeable = False
    with pytest.raises(ImageError, match="writeable"):
        u(img, out=ro)
    tally("images", out_layouts_tried=len(outs) + 2, correct=len(outs) + 1, clear_error=1)


BAD_IMAGES = {
    "int8": lambda s: np.zeros(s, np.int8), "int16": lambda s: np.zeros(s, np.int16),
    "int32": lambda s: np.zeros(s, np.int32), "float64": lambda s: np.zeros(s, np.float64),
    "float16": lambda s: np.zeros(s, np.float16), "bool": lambda s: np.zeros(s, bool),
    "complex64": lambda s: np.zeros(s, np.complex64), "object": lambda s: np.zeros(s, object),
    "structured": lambda s: np.zeros(s[:2], [("b", "u1"), ("g", "u1"), ("r", "u1")]),
    "2 channels": lambda s: np.zeros(s[:2] + (2,), np.uint8),
    "5 channels": lambda s: np.zeros(s[:2] + (5,), np.uint8),
    "grey for colour": lambda s: np.zeros(s[:2], np.uint8),
    "HxWx3x1": lambda s: np.zeros(s + (1,), np.uint8),
    "1-D": lambda s: np.zeros(s[0] * s[1] * 3, np.uint8),
    "0-d": lambda s: np.array(7, np.uint8),
    "transposed size": lambda s: np.zeros((s[1], s[0], 3), np.uint8),
    "one row short": lambda s: np.zeros((s[0] - 1, s[1], 3), np.uint8),
    "empty": lambda s: np.zeros((0, s[1], 3), np.uint8),
    "a list": lambda s: np.zeros(s, np.uint8).tolist(),
    "bytes": lambda s: bytes(s[0] * s[1] * 3),
    "None": lambda s: None,
}


@pytest.mark.parametrize("name", list(BAD_IMAGES))
def test_wrong_images_are_clear_errors(rgb_engine, name):
    u = rgb_engine
    bad = BAD_IMAGES[name](u.shape)
    with pytest.raises(ImageError) as e:
        u(bad)
    assert "expected" in str(e.value) and "got" in str(e.value), str(e.value)
    tally("images", bad_tried=1, clear_error=1)


def test_other_byte_order_is_converted(device):
    """A big-endian uint16 / float32 image (FITS, raw readers) is corrected as
    its native-order twin; the result is native.  The wrong type in the other
    byte order is refused, naming the byte order."""
    for dt in (np.uint16, np.float32):
        u = Undistorter(tiny_calibration(W, H), channels=1, dtype=dt, device=device)
        img = textured((H, W), dt)
        got = u(img.astype(np.dtype(dt).newbyteorder(">")))
        assert got.dtype == np.dtype(dt) and got.dtype.isnative
        assert np.array_equal(got, u(img))
    with pytest.raises(ImageError, match=r"non-native byte order \(>i2\)"):
        u(textured((H, W), np.uint16).astype(">i2"))
    tally("images", bad_tried=3, correct=2, clear_error=1)


def test_float_images_with_nan_and_inf_do_not_spread_beyond_their_taps(device):
    """Non-finite pixel values: outputs whose four taps are finite stay
    exactly as the CPU computes them; the others are not finite."""
    u = Undistorter(tiny_calibration(W, H), channels=1, dtype=np.float32, device=device)
    img = textured((H, W), np.float32)
    img[3, 4], img[9, 17], img[12, 2] = np.nan, np.inf, -np.inf
    got = u(img)
    from _fault_helpers import cpu_output

    ref = cpu_output(u, img)
    fin = np.isfinite(ref)
    assert np.abs(got[fin] - ref[fin]).max() <= 1e-4
    assert not np.isfinite(got[~fin]).any()
    tally("images", nonfinite_tried=1, correct=1)


# ====================================================================== paths
ODD_NAMES = ["plain.png", "space in name.png", "ünïcødé.png", "中文.png", "emoji-📷.png",
             "-leading-dash.png", "glob[1]*?.png", "new\nline.png", "tab\tname.png",
             "semi;colon&amp.png", "quote'\"s.png", ".hidden.png", "a..b.png", "x" * 240 + ".png",
             ".plain.png.abcdefgh.unbend-tmp.png", "UPPER.PNG", "back\\slash.png"]


def test_odd_names_stay_inside_the_output_directory(tmp_path, device):
    """Inputs with every awkward name, in a tree: each output lands at the
    same relative path inside the output directory and equals the engine's
    result; nothing is written anywhere else."""
    u_cache = UndistorterCache(tiny_calibration(W, H), device=device)
    src = tmp_path / "in"
    imgs = {}
    for i, name in enumerate(ODD_NAMES):
        rel = Path(f"d{i % 3}") / name
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        img = textured((H, W), np.uint8, seed=i)
        ok, buf = cv2.imencode(".png", img)
        (src / rel).write_bytes(buf.tobytes())
        imgs[rel] = img
    out = tmp_path / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    rep = correct_files([src], None, out, recursive=True, get_undistorter=u_cache, jobs=2)
    assert not rep.failed, [(r.path, r.reason) for r in rep.failed]
    assert len(rep.ok) == len(ODD_NAMES)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["out"])
    for rel, img in imgs.items():
        got = cv2.imdecode(np.frombuffer((out / rel).read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(got, u_cache((W, H), 1, np.uint8)(img))
    written = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert written == set(imgs)
    tally("paths", odd_names_tried=len(ODD_NAMES), inside=len(ODD_NAMES))


def test_odd_names_through_the_cli(tmp_path, device):
    """Named one by one on the command line (a leading dash after --, a
    newline): every output inside -o, exit 0."""
    from unbend.calib.calfile import save_calibration

    cal = tmp_path / "cal.json"
    save_calibration(tiny_calibration(W, H), cal)
    names = ["-dash.png", "new\nline.png", "ünï 中.png", "glob[1].png"]
    for i, n in enumerate(names):
        cv2.imwrite(str(tmp_path / "src.png"), textured((H, W), np.uint8, seed=i))
        os.replace(tmp_path / "src.png", tmp_path / n)
    r = cli(["correct", "-c", cal, "-o", "out", "--device", device, "-q", "--"] + names,
            cwd=tmp_path)         # relative names: "-dash.png" really starts with a dash
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(names)
    tally("paths", odd_names_tried=len(names), inside=len(names))


def test_dot_dot_and_absolute_components_never_escape(tmp_path):
    out = tmp_path / "out"
    refused = 0
    for rel in ["../x.png", "a/../../x.png", "/etc/x.png", "a/../b/../../x.png", "..", "/"]:
        with pytest.raises(ImageError, match="relative path"):
            output_path(out, rel)
        refused += 1
    # inputs named with .. and absolute paths expand to safe relative names
    d = tmp_path / "in" / "sub"
    d.mkdir(parents=True)
    cv2.imwrite(str(d / "a.png"), textured((H, W), np.uint8))
    items = [str(tmp_path / "in" / "sub" / ".." / "sub"), str((d / "a.png").resolve()),
             str(tmp_path / "in" / "sub" / ".." / "sub" / "a.png"),
             str(tmp_path / "in" / "sub" / ".." / "*" / "a.png")]
    for item in items:
        for p, rel in expand_inputs([item], recursive=True):
            assert not rel.is_absolute() and ".." not in rel.parts, (item, rel)
            dest = output_path(out, rel)
            assert os.path.realpath(dest).startswith(os.path.realpath(out) + os.sep)
    tally("paths", dotdot_or_absolute_tried=6 + len(items), refused=refused,
          expanded_inside=len(items))


@pytest.mark.skipif(not hasattr(os, "symlink"), reason="no symbolic links")
def test_symlinks_pointing_outside(tmp_path, device):
    """Input side: a symlinked directory pointing outside is not followed by
    -r, a symlink loop does not hang, a symlinked file is read and its output
    lands inside.  Output side: a symlink already inside the output tree
    (out/sub -> elsewhere) is refused per file, and nothing is written or
    created through it."""
    u_cache = UndistorterCache(tiny_calibration(W, H), device=device)
    outside = tmp_path / "outside"
    outside.mkdir()
    cv2.imwrite(str(outside / "o.png"), textured((H, W), np.uint8, seed=9))
    src = tmp_path / "in"
    (src / "sub").mkdir(parents=True)
    cv2.imwrite(str(src / "sub" / "a.png"), textured((H, W), np.uint8, seed=1))
    cv2.imwrite(str(src / "b.png"), textured((H, W), np.uint8, seed=2))
    os.symlink(outside, src / "ext")                      # directory outside
    os.symlink("..", src / "sub" / "loop")                # a loop
    os.symlink(outside / "o.png", src / "linked.png")     # a file outside
    pairs = expand_inputs([src], recursive=True)
    rels = sorted(str(r) for _, r in pairs)
    assert rels == ["b.png", "linked.png", "sub/a.png"], rels
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(outside, out / "sub")                      # planted in the output tree
    listing = sorted(p.name for p in outside.iterdir())
    rep = correct_files([src], None, out, recursive=True, get_undistorter=u_cache, jobs=1)
    assert sorted(r.path.split(os.sep)[-1] for r in rep.ok) == ["b.png", "linked.png"]
    assert len(rep.failed) == 1 and "outside the output directory" in rep.failed[0].reason
    assert sorted(p.name for p in outside.iterdir()) == listing, "wrote through the symlink"
    assert (out / "linked.png").is_file() and not (out / "linked.png").is_symlink()
    tally("paths", symlink_cases=4, escapes_refused=1, written_outside=0)

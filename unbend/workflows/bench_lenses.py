"""The lens-suite benchmark: the engine beside ``cv2.remap`` on the lenses that
need correction most.

For every lens of the suite (:data:`SUITE`, plus any user calibration given
with ``--lens CAL.json``) and every pixel format (``gray8``, ``rgb8``,
``rgba8``, ``gray16``, ``grayf32``), in one process, one frame size:

* ``unbend_e2e``: :class:`~unbend.host.engine.Undistorter` ``__call__`` with
  ``out=`` preallocated, NumPy in and out (wall clock, ``perf_counter``);
* ``unbend_kernel``: the same calls' kernel time (OpenCL event profiling);
* ``cv2_remap_32f``: ``cv2.remap(img, map_x, map_y, INTER_LINEAR, dst=out)``
  with the CV_32FC1 maps the engine itself samples (``Undistorter.maps()``),
  border constant 0, preallocated ``dst``.

Each repeat runs the three once, in an order rotated by one per repeat
(interleaved: a burst of load from other processes hits both); warm-up
rounds first; the garbage collector off while timing.  Ratios (> 1:
unbend faster): the median over the rounds of each round's
``cv2 time / unbend time`` (the two calls run back to back; robust to load
from other processes) with its quartiles, and ``cv2 median / unbend
median`` of the same rounds.

Every lens × format also reports the refine the engine chose
(``refine="auto"``), whether the Newton steps ran on the lattice, and the
mapping error: RMS and max Euclidean distance, source pixels, between the
kernel's own source positions and the exact float64 inverse, over every
pixel of the output frame (``Undistorter.mapping_error``; frames over
4 MP on a stride, which the report states).

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..calib.calfile import Calibration, load_calibration
from ..calib.inverse import fit_inverse
from ..calib.model import BrownModel, Gain
from .bench import (CASES, DEFAULT_CASES, _ev_seconds, _lens_summary, _loadavg, _test_image,
                    _time_rounds, environment, parse_cases, summarise)

__all__ = ["SUITE", "DEFAULT_SIZE", "WIDE_GAINS", "wide_lens", "fisheye_lens", "suite_calibration",
           "parse_lenses", "run_lens_bench", "format_lens_markdown"]

#: the suite's frame size (the wide lens is defined relative to it, so any size works)
DEFAULT_SIZE = (1280, 960)

#: the angular gains of the wide lens (thesis Eq 6-3 to 6-6), each a few per cent
WIDE_GAINS = {
    "conic": Gain("conic", {"b": 1.06, "alpha": 0.4}),
    "zero-order": Gain("zero-order", {"a": 0.006, "b": 1.0, "alpha": 0.4}),
    "first-order": Gain("first-order", {"a": 0.003, "b": 3.0, "c": 1.0, "alpha": 0.4}),
    "sine": Gain("sine", {"a": 0.04, "b": 1.0, "alpha": 0.4}),
}

#: lens name -> description (the order of the report)
SUITE = {
    "bench": "the bench lens (bench_lens: R3P2 with centre offset, about 7 % of the half diagonal "
             "at the farthest corner)",
    "wide": "a wide-angle R3P2DC lens, about 1000 px of corner shift at 1280x960 (wide_lens)",
    **{f"wide-{k}": f"the wide lens with a {k} angular gain (Eq 6-{3 + i})"
       for i, k in enumerate(("conic", "zero-order", "first-order"))},
    "wide-sine": "the wide lens with a sine angular gain (Eq 6-6)",
    "opencv-rational": "an imported OpenCV rational model (k1..k6, p1, p2; 8 coefficients), "
                       "wide-angle barrel",
    "kannala-brandt": "a Kannala-Brandt fisheye (focal 0.7 L, k1 0.02, k2 -0.005, P1 P2; 164 deg "
                      "across the source diagonal; fisheye_lens)",
    "division": "a division-model fisheye (norm L, lambda1 -0.4, lambda2 0.02, P1 P2; "
                "fisheye_lens)",
    "opencv-fisheye": "an imported OpenCV fisheye model (cv2.fisheye, k1..k4 of a typical 180 deg "
                      "lens, focal H / pi, new_K = K)",
}


def wide_lens(size, gain: Gain | None = None) -> BrownModel:
    """A wide-angle forward model for a ``W x H`` frame (R3P2DC).

    Normalised to ``L`` = half the frame diagonal (so it scales with the
    frame): barrel ``K = (0.6, 0.4, 0.25) / L^2i``, tangential
    ``P = (0.004, -0.003) / L``, the distortion centre 1.2 % of the width
    left of and 1.0 % of the height below the frame centre, and ``gain``
    (default none).  At 1280x960 the corners move 890 to 1110 px; the R3P2
    inverse alone is off by about 5 px and needs two Newton steps to come
    within 0.01 px.
    """
    w, h = int(size[0]), int(size[1])
    L = 0.5 * math.hypot(w, h)
    centre = ((w - 1) / 2 - 0.012 * w, (h - 1) / 2 + 0.010 * h)
    k = (0.6, 0.4, 0.25)
    p = (0.004, -0.003)
    return BrownModel(centre, tuple(ki / L ** (2 * (i + 1)) for i, ki in enumerate(k)),
                      tuple(pi / L for pi in p), gain or Gain())


def fisheye_lens(kind: str, size):
    """A fisheye-family forward model (``kannala-brandt`` or ``division``) for a
    ``W x H`` frame, normalised to ``L`` = half the frame diagonal (so it scales
    with the frame), the centre 0.8 % of the width right of and 0.6 % of the
    height above the frame centre, tangential ``P = (0.002, -0.0015) / L``.

    * ``kannala-brandt``: focal ``0.7 L``, ``k = (0.02, -0.005)``: the source
      diagonal spans about 164 degrees; the ``same`` output's corners
      (57 degrees off the axis) sample the source 260-280 px closer to the
      centre at 1280x960;
    * ``division``: norm ``L``, ``lambda = (-0.4, 0.02)``: the ``same``
      output's corners sample the source 180-190 px closer in.
    """
    from ..calib.fisheye import DivisionModel, KannalaBrandtModel

    w, h = int(size[0]), int(size[1])
    L = 0.5 * math.hypot(w, h)
    centre = ((w - 1) / 2 + 0.008 * w, (h - 1) / 2 - 0.006 * h)
    tang = (0.002 / L, -0.0015 / L)
    if kind == "kannala-brandt":
        return KannalaBrandtModel(centre, (0.02, -0.005), tang, focal=0.7 * L)
    if kind == "division":
        return DivisionModel(centre, (-0.4, 0.02), tang, norm=L)
    raise ValueError(f"kind: expected 'kannala-brandt' or 'division', got {kind!r}")


def _fisheye_calibration(kind: str, size) -> Calibration:
    fw = fisheye_lens(kind, size)
    cal = Calibration(tuple(int(s) for s in size), fw, None, fisheye=fw)
    inv, dom = cal.inverse_for("same")          # the closed form, fitted over the output frame
    return Calibration(cal.image_size, fw, inv, dom, fisheye=fw)


def _opencv_fisheye(size) -> Calibration:
    from ..calib.opencv_fisheye import OpenCVFisheyeModel
    from ..calib.opencv_io import opencv_calibration

    w, h = int(size[0]), int(size[1])
    f = h / math.pi                     # equidistant: 180 degrees across the frame height
    K = np.array([[f, 0.0, (w - 1) / 2 - 0.005 * w], [0.0, f, (h - 1) / 2 + 0.004 * h],
                  [0.0, 0.0, 1.0]])
    D = (-0.012, 0.018, -0.010, 0.0021)                      # k1..k4 (theta_d's polynomial)
    return opencv_calibration(OpenCVFisheyeModel(K, D, K), size)


def _brown_calibration(fwd: BrownModel, size, spec: str = "R3P2") -> Calibration:
    fit = fit_inverse(fwd, size, "same", spec=spec)
    return Calibration(tuple(int(s) for s in size), fwd, fit.model, dict(fit.domain),
                       fit={"inverse_fit": fit.stats})


def _opencv_rational(size) -> Calibration:
    from ..calib.opencv_io import opencv_calibration
    from ..calib.opencv_model import OpenCVModel

    w, h = int(size[0]), int(size[1])
    f = 0.5 * w
    K = np.array([[f, 0.0, (w - 1) / 2 + 0.01 * w], [0.0, f, (h - 1) / 2 - 0.01 * h], [0.0, 0.0, 1.0]])
    dist = (0.8, 0.1, 6e-4, -4e-4, 0.0, 1.2, 0.3, 0.0)      # k1 k2 p1 p2 k3 k4 k5 k6
    return opencv_calibration(OpenCVModel(K, dist, K), size)


def suite_calibration(name: str, size) -> Calibration:
    """The :class:`Calibration` of suite lens ``name`` for a ``W x H`` frame."""
    from .bench import bench_calibration

    if name == "bench":
        return bench_calibration(size)
    if name == "wide":
        return _brown_calibration(wide_lens(size), size)
    if name.startswith("wide-") and name[5:] in WIDE_GAINS:
        return _brown_calibration(wide_lens(size, WIDE_GAINS[name[5:]]), size)
    if name == "opencv-rational":
        return _opencv_rational(size)
    if name in ("kannala-brandt", "division"):
        return _fisheye_calibration(name, size)
    if name == "opencv-fisheye":
        return _opencv_fisheye(size)
    raise ValueError(f"lens: expected one of {', '.join(SUITE)}, got {name!r}")


def parse_lenses(text) -> list:
    """``"all"``, ``"bench,wide"`` or a list -> validated suite names."""
    items = text if isinstance(text, (list, tuple)) else str(text).split(",")
    out = []
    for n in items:
        n = n.strip()
        if not n:
            continue
        if n == "all":
            out += [k for k in SUITE if k not in out]
            continue
        if n not in SUITE:
            raise ValueError(f"lens: expected 'all' or one of {', '.join(SUITE)}, got {n!r}")
        if n not in out:
            out.append(n)
    if not out:
        raise ValueError("lenses: expected at least one lens")
    return out


def _lens_record(name: str, cal: Calibration, source: str | None) -> dict:
    rec = {"lens": name, "source": source, "image_size": list(cal.image_size)}
    if cal.opencv is not None:
        rec["forward"] = cal.opencv.to_dict()
        rec["kind"] = cal.opencv.kind
    elif cal.fisheye is not None:
        rec["kind"] = cal.fisheye.kind
        rec["forward"] = cal.fisheye.to_dict()
        rec["inverse"] = cal.inverse.to_dict() if cal.inverse is not None else None
    else:
        rec["kind"] = "brown"
        rec.update(_lens_summary(cal.forward, cal.image_size))
        rec["inverse"] = cal.inverse.to_dict() if cal.inverse is not None else None
        if cal.fit and "inverse_fit" in cal.fit:
            rec["inverse_fit"] = cal.fit["inverse_fit"]
    if cal.opencv is not None or cal.fisheye is not None:
        # how far the output frame's corners sample from themselves (exact float64 maps)
        from ..points import distort_points

        w, h = cal.image_size
        q = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
        r = distort_points(cal, q, framing=cal.domain.get("framing", "same")
                           if cal.fisheye is not None else "same")
        rec["output_corner_shift_px"] = [float(np.hypot(*(s - c))) if ok else None
                                         for s, c, ok in zip(r.xy, q, r.valid)]
    if name in SUITE:
        rec["description"] = SUITE[name]
    return rec


def run_lens_bench(lenses=("all",), calibrations=(), size=None, cases=None,
                   repeats: int | None = None, warmup: int | None = None, device=None,
                   quick: bool = False, progress=None, framing: str = "same") -> dict:
    """Run the lens-suite benchmark and return the report (a JSON-ready dict).

    ``lenses``: suite names (:func:`parse_lenses`), may be empty when
    ``calibrations`` are given.  ``calibrations``: paths of calibration files
    (``--lens CAL.json``), benchmarked at their own image size.  ``size``:
    ``(W, H)`` of the suite lenses (default :data:`DEFAULT_SIZE`; ``quick``:
    320x240).  ``cases``: pixel formats (default :data:`DEFAULT_CASES`).
    ``repeats`` / ``warmup``: timed and untimed rounds (default 15 / 3;
    ``quick``: 3 / 1).  ``device``: as ``Undistorter``'s (a profiling queue
    is made on it).  ``progress``: a callable taking a message.  ``framing``:
    the engines' (``same``, ``fit``, ``fill``; OpenCV imports are always ``same``,
    their new camera matrix frames them: each case records its own).
    """
    from ..calib.inverse import FRAMINGS

    if framing not in FRAMINGS:
        raise ValueError(f"framing: expected one of {', '.join(FRAMINGS)}, got {framing!r}")
    import cv2
    import pyopencl as cl

    from ..host.context import get_queue
    from ..host.engine import Undistorter

    say = progress or (lambda msg: None)
    names = parse_lenses(lenses) if lenses else []
    cal_paths = [Path(p) for p in (calibrations or ())]
    if not names and not cal_paths:
        raise ValueError("lenses: expected at least one suite lens or calibration file")
    case_names = parse_cases(cases) if cases else list(DEFAULT_CASES)
    size = tuple(int(v) for v in (size or ((320, 240) if quick else DEFAULT_SIZE)))
    repeats = int(repeats if repeats is not None else (3 if quick else 15))
    warmup = int(warmup if warmup is not None else (1 if quick else 3))
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats/warmup: expected >= 1 / >= 0, got {repeats} / {warmup}")

    queue = get_queue(device, profiling=True)
    if not queue.properties & cl.command_queue_properties.PROFILING_ENABLE:
        raise ValueError("device: a CommandQueue passed as device must have PROFILING_ENABLE")
    env = environment(queue.device)
    env["cpu_flags"] = _cpu_simd_flags()
    env["pocl_target"] = _pocl_target(queue.device)
    report = {
        "format": "unbend-bench-lenses/1",
        "environment": env,
        "loadavg_start": _loadavg(),
        "settings": {
            "repeats": repeats, "warmup": warmup, "quick": bool(quick), "size": list(size),
            "cases": case_names,
            "statistic": "median and IQR (75th - 25th percentile) over the timed rounds, ms",
            "interleaving": "each round runs unbend and cv2.remap once, the order rotated by one "
                            "per round",
            "baseline": "cv2.remap INTER_LINEAR, BORDER_CONSTANT 0, CV_32FC1 maps from "
                        "Undistorter.maps() (the positions the engine samples), preallocated dst",
            "ratio": "cv2.remap median time / unbend median time (> 1: unbend is faster); e2e: "
                     "NumPy in and out, kernel: the OpenCL event time of the same calls",
            "mapping_error": "Undistorter.mapping_error: Euclidean distance (source px) between "
                             "the kernel's source positions and the exact float64 inverse; RMS "
                             "and max over every pixel of the output frame (a stride beyond 4 MP)",
            "border": "constant 0", "framing": framing, "interpolation": "bilinear",
            "refine": "auto",
        },
        "lenses": [],
        "cases": [],
    }
    t_start = time.perf_counter()
    plan = [(n, None) for n in names] + [(p.name, p) for p in cal_paths]
    for name, path in plan:
        say(f"{name}: calibration")
        cal = load_calibration(path) if path is not None else suite_calibration(name, size)
        lens_size = tuple(int(v) for v in cal.image_size)
        lens_rec = _lens_record(name, cal, str(path) if path is not None else None)
        report["lenses"].append(lens_rec)
        npx = lens_size[0] * lens_size[1]
        for case in case_names:
            channels, dtype = CASES[case]
            say(f"{name} {case}: build (refine auto)")
            fr = framing if cal.opencv is None else "same"
            und = Undistorter(cal, channels=channels, dtype=dtype, device=queue, framing=fr)
            err = und.mapping_error
            map_x, map_y = und.maps()
            img = _test_image(lens_size, channels, dtype)
            out_un = np.empty_like(img)
            out_cv = np.empty_like(img)

            def m_unbend(und=und, img=img, out=out_un):
                t = time.perf_counter()
                und(img, out=out)
                wall = time.perf_counter() - t
                return {"unbend_e2e": wall, "unbend_kernel": _ev_seconds(und.last_event)}

            def m_cv2(img=img, out=out_cv, mx=map_x, my=map_y):
                t = time.perf_counter()
                cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)
                return {"cv2_remap_32f": time.perf_counter() - t}

            say(f"{name} {case}: timing, {warmup} + {repeats} rounds")
            samples = _time_rounds({"unbend": m_unbend, "cv2_remap_32f": m_cv2}, repeats, warmup)
            stats = {k: summarise(v, npx) for k, v in samples.items()}
            med = {k: v["median_ms"] for k, v in stats.items()}
            ratios = {"e2e": med["cv2_remap_32f"] / med["unbend_e2e"] if med["unbend_e2e"] else None,
                      "kernel": (med["cv2_remap_32f"] / med["unbend_kernel"]
                                 if med["unbend_kernel"] else None)}
            paired = _paired_ratios(samples)
            d = np.abs(out_un.astype(np.float64) - out_cv.astype(np.float64))
            info = und.info()
            report["cases"].append({
                "lens": name, "case": case, "size": list(lens_size), "channels": channels,
                "dtype": np.dtype(dtype).name, "refine": int(und.refine),
                "inverse_model": info.get("inverse_model"), "framing": fr,
                "newton_lattice": bool(und.newton_lattice),
                "vector_width": info["vector_width"], "pixels_per_item": info["pixels_per_item"],
                "features": info.get("features"),
                "mapping_error": {"rms_px": err["rms_px"], "max_px": err["max_px"],
                                  "pixels": err["pixels"], "stride": err["stride"],
                                  "unconverged": err["unconverged"]},
                "stats": stats, "ratios_vs_cv2_remap_32f": ratios,
                "paired_ratios_vs_cv2_remap_32f": paired,
                "agreement_with_cv2": {"max_abs": float(d.max()), "mean_abs": float(d.mean()),
                                       "unit": "output levels (float32: value units)"},
            })
            del und
    report["loadavg_end"] = _loadavg()
    report["wall_s"] = time.perf_counter() - t_start
    return report


def _paired_ratios(samples: dict) -> dict:
    """Per round, cv2.remap's time over unbend's (the two run back to back in
    the round, so a burst of load from other processes hits both): the
    median and quartiles over the rounds, e2e and kernel."""
    cv = np.asarray(samples["cv2_remap_32f"], np.float64)
    out = {}
    for key, series in (("e2e", "unbend_e2e"), ("kernel", "unbend_kernel")):
        un = np.asarray(samples[series], np.float64)
        r = cv / un
        q25, q50, q75 = np.percentile(r, [25, 50, 75])
        out[key] = float(q50)
        out[key + "_q25"] = float(q25)
        out[key + "_q75"] = float(q75)
    return out


def _cpu_simd_flags() -> list:
    """The x86 SIMD flags of /proc/cpuinfo (AVX, AVX2, FMA, AVX-512 parts)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return sorted(v for v in line.split(":", 1)[1].split()
                                  if v.startswith(("avx", "fma", "sse4")))
    except OSError:
        pass
    return []


def _pocl_target(device) -> str | None:
    """PoCL's compile target from the driver string (e.g. ``...-znver3``), else None."""
    try:
        v = device.version
    except Exception:  # noqa: BLE001
        return None
    return v.split("HSTR:", 1)[1].strip() if "HSTR:" in v else None


# ------------------------------------------------------------------- output
def _x(v) -> str:
    return "-" if v is None else f"{v:.2f}x"


def format_lens_markdown(report: dict) -> str:
    """The report as Markdown: one table of ratios (lens × format) and one of times."""
    env, st = report["environment"], report["settings"]
    avx512 = any(f.startswith("avx512") for f in env.get("cpu_flags", []))
    lines = [
        f"# unbend lens bench: {env['device']} ({env['platform']}, driver {env['driver_version']})",
        "",
        f"{env['cpu_model']}, nproc {env['nproc']}, SIMD {'AVX-512' if avx512 else 'AVX2 (no AVX-512)'}"
        f"; PoCL target {env.get('pocl_target')}; OpenCV {env['opencv']} "
        f"({env['opencv_threads']} threads); {env['date']}; load average "
        f"{report.get('loadavg_start')} -> {report.get('loadavg_end')}.",
        f"Framing {st.get('framing', 'same')!r} (OpenCV imports: 'same'). "
        f"{st['repeats']} timed rounds after {st['warmup']} warm-up, unbend and cv2.remap "
        "interleaved. Ratios: **cv2.remap (CV_32FC1 maps from the engine's maps()) / unbend**, "
        "> 1: unbend faster; the median over the rounds of each round's ratio (the two run back "
        "to back) [its quartiles], and the ratio of the medians. Times: medians, ms. Mapping "
        "error: kernel positions vs the float64 inverse, over every pixel of the output frame.",
        "",
        "| lens | size | format | refine, inverse | e2e | kernel | e2e, ratio of medians | unbend e2e ms "
        "| kernel ms | cv2.remap ms | mapping error max px | RMS px |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in report["cases"]:
        S, R, E = c["stats"], c["ratios_vs_cv2_remap_32f"], c["mapping_error"]
        P = c["paired_ratios_vs_cv2_remap_32f"]
        feats = c.get("features") or []
        dense = "dense " if "lattice_dense" in feats else ""
        lat = (f" ({dense}2-D lattice)" if "lattice_rows" in feats else
               f" ({dense}full lattice)" if "lattice_full" in feats else
               " (lattice)" if c["newton_lattice"] else "")
        inv = f", {c['inverse_model']}" if c.get("inverse_model") else ""
        lines.append(
            f"| {c['lens']} | {c['size'][0]}x{c['size'][1]} | {c['case']} | {c['refine']}{lat}{inv} "
            f"| {_x(P['e2e'])} [{P['e2e_q25']:.2f}-{P['e2e_q75']:.2f}] "
            f"| {_x(P['kernel'])} [{P['kernel_q25']:.2f}-{P['kernel_q75']:.2f}] "
            f"| {_x(R['e2e'])} | {S['unbend_e2e']['median_ms']:.2f} "
            f"| {S['unbend_kernel']['median_ms']:.2f} | {S['cv2_remap_32f']['median_ms']:.2f} "
            f"| {E['max_px']:.2e} | {E['rms_px']:.2e} |")
    e2e = [c["paired_ratios_vs_cv2_remap_32f"]["e2e"] for c in report["cases"]]
    if e2e and all(v is not None for v in e2e):
        lines += ["", f"e2e ratio (paired): min {min(e2e):.2f}x, median {float(np.median(e2e)):.2f}x "
                      f"over {len(e2e)} lens × format cases."]
    lines += ["", "Lenses:", ""]
    for ln in report["lenses"]:
        extra = ""
        if ln.get("corner_displacement_px"):
            extra = (f"; corner shift {min(ln['corner_displacement_px']):.0f}-"
                     f"{max(ln['corner_displacement_px']):.0f} px")
        elif any(v is not None for v in ln.get("output_corner_shift_px") or ()):
            v = [x for x in ln["output_corner_shift_px"] if x is not None]
            extra = f"; the output's corners sample the source {min(v):.0f}-{max(v):.0f} px away"
        lines.append(f"- `{ln['lens']}` ({ln['image_size'][0]}x{ln['image_size'][1]}, {ln['kind']}): "
                     f"{ln.get('description') or ln.get('source')}{extra}")
    lines += ["", f"Total wall time {report.get('wall_s', 0):.0f} s.", ""]
    return "\n".join(lines)

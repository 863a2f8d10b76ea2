"""The engine's steady-state call (``REUSE_FRAME_BUFFERS``) against the same
call without it, in one process, and ``cv2.remap``.

Method
------
* Two ``Undistorter`` engines per lens of ``unbend bench --lenses``
  (``--lenses``, default all) and case (``--cases``), ``refine="auto"``, the
  same calibration.  "new": ``und(img, out=out)`` with the same two arrays
  every round (after the first call it only launches the kernel).  "old": the
  other engine's steady state dropped before each call (``_drop_fast``), so it
  checks the arrays and wraps them in new buffers as every call did before.
* The two outputs compared byte for byte (an assertion: the reuse must not
  change a value).
* Timed, interleaved: each round runs new, old and ``cv2.remap`` (CV_32FC1
  maps from the engine's ``maps()``, ``INTER_LINEAR``, ``BORDER_CONSTANT``,
  ``dst`` preallocated), the order reversed every other round, after 10
  untimed calls of each engine; wall clock (``perf_counter_ns``), NumPy in and
  out.  Reported: old / new medians (the speed-up) and cv2.remap / unbend
  medians (> 1: unbend faster).  No timing assertion.

Run: ``python bench/ab_frame_reuse.py --size 640x480 --rounds 200 --markdown out.md``.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import parse_lenses, suite_calibration

CASES = {"gray8": (1, np.uint8), "rgb8": (3, np.uint8), "rgba8": (4, np.uint8),
         "gray16": (1, np.uint16), "grayf32": (1, np.float32)}


def run(size, lenses, cases, rounds: int):
    w, h = size
    rng = np.random.default_rng(0)
    rows = []
    for lens in lenses:
        cal = suite_calibration(lens, size)
        for case in cases:
            ch, dt = CASES[case]
            new_u = Undistorter(cal, channels=ch, dtype=dt)
            old_u = Undistorter(cal, channels=ch, dtype=dt)
            shape = (h, w, ch) if ch > 1 else (h, w)
            top = 1.0 if dt == np.float32 else np.iinfo(dt).max
            img = (rng.random(shape) * top).astype(dt)
            o_new, o_old, o_cv = (np.empty_like(img) for _ in range(3))
            mx, my = new_u.maps()
            for _ in range(10):
                new_u(img, out=o_new)
                old_u(img, out=o_old)

            def new():
                new_u(img, out=o_new)

            def old():
                old_u._drop_fast()
                old_u(img, out=o_old)

            def remap():
                cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=o_cv, borderMode=cv2.BORDER_CONSTANT)

            fs = [new, old, remap]
            t = {f.__name__: [] for f in fs}
            for r in range(rounds):
                for f in (fs if r % 2 else fs[::-1]):
                    t0 = time.perf_counter_ns()
                    f()
                    t[f.__name__].append(time.perf_counter_ns() - t0)
            assert np.array_equal(o_new, o_old), (lens, case)
            m = {k: float(np.median(v)) / 1e6 for k, v in t.items()}
            rows.append({"lens": lens, "case": case, "new_ms": m["new"], "old_ms": m["old"],
                         "remap_ms": m["remap"], "speedup": m["old"] / m["new"],
                         "remap_over_old": m["remap"] / m["old"],
                         "remap_over_new": m["remap"] / m["new"]})
            r = rows[-1]
            print(f"{lens:17s} {case:8s} speed-up {r['speedup']:.3f}  cv2.remap / unbend: "
                  f"{r['remap_over_old']:.2f} -> {r['remap_over_new']:.2f}", flush=True)
    return rows


def markdown(rows, size, rounds: int) -> str:
    sp = np.array([r["speedup"] for r in rows])
    ro = np.array([r["remap_over_old"] for r in rows])
    rn = np.array([r["remap_over_new"] for r in rows])
    out = [f"# Steady-state call: same arrays again, {size[0]}x{size[1]}",
           "",
           f"{rounds} interleaved rounds (bench/ab_frame_reuse.py); NumPy in and out, wall clock, "
           "medians. speed-up: old / new; cv2.remap / unbend: > 1 unbend faster.",
           "",
           "| lens | format | old ms | new ms | speed-up | cv2.remap ms | cv2.remap / old | cv2.remap / new |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['lens']} | {r['case']} | {r['old_ms']:.3f} | {r['new_ms']:.3f} | "
                   f"{r['speedup']:.3f}x | {r['remap_ms']:.3f} | {r['remap_over_old']:.2f}x | "
                   f"{r['remap_over_new']:.2f}x |")
    out += ["", f"speed-up: median {np.median(sp):.3f}x, {sp.min():.3f}-{sp.max():.3f}x over "
                f"{len(rows)} cases; at 1.0x cv2.remap or faster: {(ro >= 1).sum()} before, "
                f"{(rn >= 1).sum()} after (medians {np.median(ro):.2f}x, {np.median(rn):.2f}x)", ""]
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--lenses", default="all")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--rounds", type=int, default=100)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.lower().split("x"))
    rows = run(size, parse_lenses(a.lenses), a.cases.split(","), a.rounds)
    md = markdown(rows, size, a.rounds)
    print(md)
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(md)


if __name__ == "__main__":
    main()

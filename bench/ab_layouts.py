"""The kernel as ``refine="auto"`` builds it against the same calibration built with other
lattice options and Newton steps, side by side in one process.

Method: for each format, engine A is ``Undistorter(cal, framing=...)`` as it ships
(``refine="auto"``: its inverse, steps and lattice options); engine B is the same
construction (the same inverse: the choice is cached per process) rebuilt with the build
options ``--options`` (comma separated, e.g. ``-DLATTICE_FULL=1,-DLATTICE_POINTS=32``; empty:
the Newton lattice with the closed form per pixel) and ``--refine`` steps.  Each round calls
both on the same image and their own ``out``, the order alternating; kernel event times,
medians over ``--rounds`` rounds after 3, and ``cv2.remap`` (CV_32FC1 maps from A's
``maps()``) timed in the same rounds.  The speed-up is B's median over A's.  B's mapping
error is measured on its own positions (``Undistorter._measure``), max over every pixel of
the output frame.  No assertion.

Run: ``python bench/ab_layouts.py CAL.json|SUITE-LENS --framing fit [--size 640x480]
--options=-DLATTICE_FULL=1,-DLATTICE_POINTS=32 --refine 1``.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from unbend.calib.calfile import load_calibration
from unbend.host.context import get_queue
from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import suite_calibration

CASES = {"gray8": (1, np.uint8), "rgb8": (3, np.uint8), "rgba8": (4, np.uint8),
         "gray16": (1, np.uint16), "grayf32": (1, np.float32)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("lens", help="a calibration file, or a name of the bench's lens suite")
    ap.add_argument("--framing", default="same", choices=("same", "fit", "fill"))
    ap.add_argument("--size", default="1280x960", help="WxH, for a suite lens")
    ap.add_argument("--options", default="", help="B's build options, comma separated")
    ap.add_argument("--refine", type=int, required=True, help="B's Newton steps")
    ap.add_argument("--rounds", type=int, default=31)
    ap.add_argument("--cases", default=",".join(CASES))
    a = ap.parse_args(argv)
    if a.lens.endswith(".json"):
        cal = load_calibration(a.lens)
    else:
        cal = suite_calibration(a.lens, tuple(int(v) for v in a.size.split("x")))
    opts = [o for o in a.options.split(",") if o]
    q = get_queue(None, profiling=True)
    print(f"| format | A: refine, options | A ms | B ms | cv2.remap ms | B/A speed-up of A | "
          f"A max px | B max px |\n|---|---|---|---|---|---|---|---|")
    for case in a.cases.split(","):
        ch, dt = CASES[case]
        A = Undistorter(cal, channels=ch, dtype=dt, device=q, framing=a.framing)
        B = Undistorter(cal, channels=ch, dtype=dt, device=q, framing=a.framing)
        B._extra_options = list(opts)
        B.refine = a.refine
        B._build_image_kernel()
        err_b = B._measure(B._build(a.refine, image=False), a.refine)["max_px"]
        w, h = A.size
        shape = (h, w) if ch == 1 else (h, w, ch)
        img = (np.random.default_rng(0).random(shape) * 200).astype(dt)
        outs = (np.empty_like(img), np.empty_like(img))
        mx, my = A.maps()
        t = {0: [], 1: [], 2: []}
        for r in range(a.rounds + 3):
            for i in ((0, 1, 2) if r % 2 == 0 else (2, 1, 0)):
                if i == 2:
                    t0 = time.perf_counter()
                    cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=outs[0])
                    t[2].append((time.perf_counter() - t0) * 1e3)
                    continue
                u = (A, B)[i]
                u(img, out=outs[i])
                ev = u.last_event
                t[i].append((ev.profile.end - ev.profile.start) * 1e-6)
        ta, tb, tc = (float(np.median(t[i][3:])) for i in range(3))
        print(f"| {case} | {A.refine}, {' '.join(A._extra_options) or '-'} | {ta:.3f} | {tb:.3f} | "
              f"{tc:.3f} | {tb / ta:.2f}x | {A.mapping_error['max_px']:.3g} | {err_b:.3g} |",
              flush=True)


if __name__ == "__main__":
    main()

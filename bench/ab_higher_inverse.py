"""refine="auto" with and without the higher-order inverse (engine.HIGHER_INVERSE), side by
side in one process, and cv2.remap.

Method
------
* For each lens (``--lenses``: names of ``unbend bench --lenses``, default the bench lens and
  the wide lens with each gain, or calibration files, e.g. the real ones in ``shared/data``
  calibrated with ``unbend calibrate``: a file's lens runs at its own image size) and case
  (``--cases``), two engines on one profiling queue, both ``refine="auto"`` and
  ``--framing``: A with ``HIGHER_INVERSE = 0`` (the plan's inverse: R3P2, or a fisheye
  family's 4-term closed form), B as the engine ships.  Each reports its steps, its inverse and its worst-case mapping error over
  every pixel of the output frame (against the float64 exact inverse).
* Timed, interleaved: each round runs A and B (the order alternating) and ``cv2.remap``
  (CV_32FC1 maps from A's ``maps()``, ``INTER_LINEAR``, ``dst`` preallocated), after 3 untimed
  rounds.  Kernel: the OpenCL event; e2e: wall clock around ``engine(img, out=out)``.
  Reported: medians in ms over ``--rounds`` rounds, the median over rounds of each round's
  A/B kernel time ratio (B's speed-up), and cv2.remap / engine e2e (> 1: the engine faster).
  Also the engine construction time of each (warm build cache; A first).  No assertion.

Run: ``python bench/ab_higher_inverse.py --size 1280x960 --markdown out.md``.
"""
from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

import unbend.host.engine as engine_mod
from unbend.calib.calfile import load_calibration
from unbend.host.context import get_queue
from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import suite_calibration

CASES = {"gray8": (1, np.uint8), "rgb8": (3, np.uint8), "rgba8": (4, np.uint8),
         "gray16": (1, np.uint16), "grayf32": (1, np.float32)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lenses", default="bench,wide,wide-conic,wide-zero-order,wide-first-order,"
                                        "wide-sine")
    ap.add_argument("--cases", default="gray8,rgb8,rgba8,gray16,grayf32")
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--framing", default="same", choices=("same", "fit", "fill"))
    ap.add_argument("--rounds", type=int, default=25)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    queue = get_queue(None, profiling=True)
    rng = np.random.default_rng(1)
    rows = ["| lens, size | format | A: steps, inverse, max px | B: steps, inverse, max px | kernel "
            "speed-up B/A | A kernel ms | B kernel ms | cv2.remap/e2e A | cv2.remap/e2e B | "
            "ctor s A / B |", "|---|---|---|---|---|---|---|---|---|---|"]
    speed = []
    for lens in a.lenses.split(","):
        cal = load_calibration(lens) if lens.endswith(".json") else suite_calibration(lens, size)
        w, h = cal.image_size
        for case in a.cases.split(","):
            channels, dtype = CASES[case]
            engines, ctor = [], []
            for higher in (0, engine_mod.HIGHER_INVERSE):
                real = engine_mod.HIGHER_INVERSE
                engine_mod.HIGHER_INVERSE = higher
                try:
                    t = time.perf_counter()
                    engines.append(Undistorter(cal, channels=channels, dtype=dtype, device=queue,
                                               framing=a.framing))
                    ctor.append(time.perf_counter() - t)
                finally:
                    engine_mod.HIGHER_INVERSE = real
            A, B = engines
            shape = (h, w) if channels == 1 else (h, w, channels)
            img = (rng.random(shape, dtype=np.float32) if dtype == np.float32 else
                   rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True, dtype=dtype))
            mx, my = A.maps()
            outs = [np.empty_like(img) for _ in range(3)]
            k = {0: [], 1: []}
            e = {0: [], 1: []}
            cv = []
            for r in range(a.rounds + 3):
                for i in ((0, 1) if r % 2 == 0 else (1, 0)):
                    t = time.perf_counter()
                    engines[i](img, out=outs[i])
                    dt = (time.perf_counter() - t) * 1e3
                    ev = engines[i].last_event
                    if r >= 3:
                        e[i].append(dt)
                        k[i].append((ev.profile.end - ev.profile.start) * 1e-6)
                t = time.perf_counter()
                cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=outs[2])
                if r >= 3:
                    cv.append((time.perf_counter() - t) * 1e3)
            s = float(np.median(np.array(k[0]) / np.array(k[1])))
            speed.append(s)
            c = float(np.median(cv))

            def desc(u):
                return (f"{u.refine}, {u.info()['inverse_model']}, "
                        f"{u.mapping_error['max_px']:.2e}")
            row = (f"| {os.path.basename(lens)} {w}x{h} | {case} | {desc(A)} | {desc(B)} | {s:.3f}x | "
                   f"{np.median(k[0]):.3f} | {np.median(k[1]):.3f} | {c / np.median(e[0]):.2f}x | "
                   f"{c / np.median(e[1]):.2f}x | {ctor[0]:.1f} / {ctor[1]:.1f} |")
            rows.append(row)
            print(row, flush=True)
    tail = (f"\nKernel speed-up B/A over {len(speed)} cases: median {np.median(speed):.3f}x, "
            f"range {min(speed):.3f}-{max(speed):.3f}x.")
    print(tail)
    if a.markdown:
        with open(a.markdown, "w", encoding="utf-8") as f:
            f.write(f"# refine='auto' with (B) and without (A) the higher-order inverse, "
                    f"framing {a.framing!r}\n\n"
                    f"{a.rounds} interleaved rounds after 3 untimed; device "
                    f"{queue.device.name.strip()}; OpenCV {cv2.__version__} "
                    f"({cv2.getNumThreads()} threads).\n\n" + "\n".join(rows) + "\n" + tail + "\n")


if __name__ == "__main__":
    main()

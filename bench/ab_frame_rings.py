"""The steady-state call with a rotation of arrays (engine.FRAME_BUFFER_ARRAYS): a stream
that cycles through ``--ring`` images and as many outs (double buffering, ``unbend video``'s
rings of 6), with the kept buffers (B, as the engine ships) and with one array per side
(A: ``FRAME_BUFFER_ARRAYS = 1``, so every call of the rotation wraps new buffers, as before
the rings were kept), side by side in one process, with ``cv2.remap``.

Method: one engine per case (``refine="auto"``, the bench lens), on PoCL's CPU device.  Each
round runs A, B (the order alternating) and ``cv2.remap`` (CV_32FC1 maps from the engine's
``maps()``, ``INTER_LINEAR``, ``dst`` preallocated), each on the next image and out of its
own ring, after a warm-up of two rotations.  Wall clock around the call; medians over
``--rounds`` rounds (ms), the median over rounds of each round's A/B time ratio, and
cv2.remap / engine.  No assertion.

Run: ``python bench/ab_frame_rings.py --sizes 640x480,1280x960 --markdown out.md``.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import unbend.host.engine as engine_mod
from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import suite_calibration

CASES = {"gray8": (1, np.uint8), "rgb8": (3, np.uint8), "rgba8": (4, np.uint8),
         "gray16": (1, np.uint16), "grayf32": (1, np.float32)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="640x480,1280x960")
    ap.add_argument("--cases", default="gray8,rgba8,grayf32")
    ap.add_argument("--lens", default="bench")
    ap.add_argument("--ring", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=61)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    rows = ["| size | format | A ms (1 per side) | B ms (kept) | B/A speed-up | cv2.remap ms | "
            "cv2.remap/A | cv2.remap/B |", "|---|---|---|---|---|---|---|---|"]
    real = engine_mod.FRAME_BUFFER_ARRAYS
    dev = None
    for size in a.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        for case in a.cases.split(","):
            channels, dtype = CASES[case]
            u = Undistorter(suite_calibration(a.lens, (w, h)), channels=channels, dtype=dtype)
            dev = u.device.name.strip()
            if not u.direct_host:
                raise SystemExit(f"{dev}: not a PoCL CPU device (the kept buffers are for those)")
            shape = (h, w) if channels == 1 else (h, w, channels)

            def frame():
                return (rng.random(shape, dtype=np.float32) if dtype == np.float32 else
                        rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True, dtype=dtype))
            rings = [([frame() for _ in range(a.ring)], [np.empty(shape, dtype) for _ in range(a.ring)])
                     for _ in range(3)]
            mx, my = u.maps()
            t = {0: [], 1: [], 2: []}
            try:
                for r in range(a.rounds + 2 * a.ring):
                    j = r % a.ring
                    for i in ((0, 1, 2) if r % 2 == 0 else (1, 0, 2)):
                        img, out = rings[i][0][j], rings[i][1][j]
                        t0 = time.perf_counter()
                        if i == 2:
                            cv2.remap(img, mx, my, cv2.INTER_LINEAR, dst=out)
                        else:
                            engine_mod.FRAME_BUFFER_ARRAYS = 1 if i == 0 else real
                            u(img, out=out)
                        dt = (time.perf_counter() - t0) * 1e3
                        if r >= 2 * a.ring:
                            t[i].append(dt)
            finally:
                engine_mod.FRAME_BUFFER_ARRAYS = real
            A, B, C = (float(np.median(t[i])) for i in range(3))
            s = float(np.median(np.array(t[0]) / np.array(t[1])))
            row = (f"| {w}x{h} | {case} | {A:.3f} | {B:.3f} | {s:.3f}x | {C:.3f} | {C / A:.2f}x | "
                   f"{C / B:.2f}x |")
            rows.append(row)
            print(row, flush=True)
    if a.markdown:
        with open(a.markdown, "w", encoding="utf-8") as f:
            f.write(f"# A rotation of {a.ring} images and outs: kept buffers (B) or one per side (A)\n\n"
                    f"Lens {a.lens!r}; {a.rounds} interleaved rounds after {2 * a.ring} untimed; "
                    f"device {dev}; OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads).\n\n"
                    + "\n".join(rows) + "\n")


if __name__ == "__main__":
    main()

"""The steady-state call's key of an array from its own attributes (engine._Frames.key) against
one ``__array_interface__`` per array per call, side by side in one process.

Method: one engine per size and case (``refine="auto"``, the bench lens, PoCL's CPU device),
the same image and out every call; each round calls it twice, once with ``_Frames.key``
replaced by the ``__array_interface__`` form (A) and once as the engine ships (B), the order
alternating; wall clock around the call, medians over ``--rounds`` rounds after 20 untimed,
and the median over rounds of each round's A/B ratio.  The outputs are the same bytes either
way (the same kernel on the same buffers).  No assertion.

Run: ``python bench/ab_fast_key.py --markdown out.md``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from unbend.host.engine import Undistorter, _Frames, _memory_key
from unbend.workflows.bench_lenses import suite_calibration

CASES = {"gray8": (1, np.uint8), "grayf32": (1, np.float32)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="320x240,640x480,1280x960")
    ap.add_argument("--rounds", type=int, default=400)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    shipped = _Frames.key

    def interface(self, side, arr):
        return _memory_key(arr.__array_interface__)
    rows = ["| size | format | A µs (`__array_interface__`) | B µs (shipped) | B/A speed-up |",
            "|---|---|---|---|---|"]
    dev = None
    try:
        for size in a.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            for case, (ch, dt) in CASES.items():
                u = Undistorter(suite_calibration("bench", (w, h)), channels=ch, dtype=dt)
                dev = u.device.name.strip()
                img = (np.random.default_rng(0).random((h, w)) * 200).astype(dt)
                out = np.empty_like(img)
                t = {0: [], 1: []}
                for r in range(a.rounds + 20):
                    for i in ((0, 1) if r % 2 == 0 else (1, 0)):
                        _Frames.key = (interface, shipped)[i]
                        t0 = time.perf_counter()
                        u(img, out=out)
                        if r >= 20:
                            t[i].append(time.perf_counter() - t0)
                A, B = np.array(t[0]), np.array(t[1])
                row = (f"| {w}x{h} | {case} | {np.median(A) * 1e6:.1f} | {np.median(B) * 1e6:.1f} | "
                       f"{np.median(A / B):.4f}x |")
                rows.append(row)
                print(row, flush=True)
    finally:
        _Frames.key = shipped
    if a.markdown:
        with open(a.markdown, "w", encoding="utf-8") as f:
            f.write(f"# The steady-state call's array key: own attributes (B) or __array_interface__ (A)\n\n"
                    f"Bench lens; {a.rounds} interleaved rounds after 20 untimed; device {dev}.\n\n"
                    + "\n".join(rows) + "\n")


if __name__ == "__main__":
    main()

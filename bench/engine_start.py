"""Start-up time of an engine with ``refine="auto"``, with and without its entry in the
disk cache of choices (unbend.host.autocache), each in a fresh process.

For each lens, each round runs two processes back to back: one with an empty cache
directory (refine='auto' fits and measures its candidates) and one with the entry the
first wrote (the named program is built and measured once).  The OpenCL compilers'
own caches are warmed by a first process per lens, so both sides find compiled
binaries and the difference is the choice itself.  Reported: the medians of the time
``Undistorter(...)`` took (s) and the median of the rounds' ratios.

    python bench/engine_start.py [--lenses bench,wide,...] [--size 1280x960]
        [--lens CAL.json ...] [--rounds 3] [--markdown F.md] [--json F.json]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, sys, time
import numpy as np
from unbend.host.engine import Undistorter
from unbend.calib.calfile import load_calibration
from unbend.workflows.bench_lenses import suite_calibration
lens, w, h, framing = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cal = load_calibration(lens) if lens.endswith(".json") else suite_calibration(lens, (w, h))
t = time.perf_counter()
u = Undistorter(cal, channels=1, dtype=np.uint8, framing=framing)
dt = time.perf_counter() - t
print(json.dumps({"seconds": dt, "refine": u.refine, "options": u._extra_options,
                  "max_px": u.mapping_error["max_px"] if u.mapping_error else None,
                  "size": list(u.size), "device": u.device.name.strip()}))
"""


def _run(lens, size, framing, cache):
    env = dict(os.environ, UNBEND_CACHE_DIR=str(cache))
    env.pop("UNBEND_NO_CACHE", None)
    out = subprocess.run([sys.executable, "-c", CHILD, lens, str(size[0]), str(size[1]), framing],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lenses", default="bench,wide,wide-conic,wide-zero-order,wide-first-order,"
                                        "kannala-brandt,division,opencv-fisheye")
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--framing", default="fit", help="framing of the suite's lenses and --lens "
                                                     "(OpenCV imports: same)")
    ap.add_argument("--lens", action="append", default=[], help="a calibration file (its own size)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--markdown")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    cases = [(n, size) for n in a.lenses.split(",") if n] + [(p, (0, 0)) for p in a.lens]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (lens, sz) in enumerate(cases):
            framing = "same" if lens.startswith("opencv") else a.framing
            if lens.endswith(".json"):
                with open(lens, encoding="utf-8") as f:
                    sz = tuple(json.load(f)["image_size"])
            warm = Path(tmp) / f"warm{i}"
            info = _run(lens, sz, framing, warm)            # the compilers' caches, filled
            kept = Path(tmp) / f"kept{i}"
            _run(lens, sz, framing, kept)                   # the entry, written
            fresh_s, kept_s = [], []
            for r in range(a.rounds):
                fresh = Path(tmp) / f"fresh{i}-{r}"
                fresh_s.append(_run(lens, sz, framing, fresh)["seconds"])
                got = _run(lens, sz, framing, kept)
                kept_s.append(got["seconds"])
                if got["options"] != info["options"] or got["refine"] != info["refine"]:
                    raise SystemExit(f"{lens}: the entry's choice differs from the search's")
            ratio = [f / k for f, k in zip(fresh_s, kept_s)]
            row = {"lens": Path(lens).name, "size": list(sz), "framing": framing,
                   "refine": info["refine"], "max_px": info["max_px"],
                   "no_entry_s": float(np.median(fresh_s)), "entry_s": float(np.median(kept_s)),
                   "speedup": float(np.median(ratio)), "rounds": a.rounds}
            rows.append(row)
            print(f"{row['lens']} {sz[0]}x{sz[1]} {framing}: {row['no_entry_s']:.2f} s without the "
                  f"entry, {row['entry_s']:.2f} s with it ({row['speedup']:.1f}x)", flush=True)
    from unbend.host.context import get_queue
    from unbend.workflows.bench import environment

    from unbend.workflows.bench_lenses import _pocl_target

    dev = get_queue(None).device
    env = environment(dev)
    env["pocl_target"] = _pocl_target(dev)
    if a.json:
        Path(a.json).write_text(json.dumps({"environment": env, "rows": rows}, indent=1) + "\n")
    if a.markdown:
        lines = ["# Engine start-up with and without the stored refine='auto' choice", "",
                 f"{env['cpu_model']}, nproc {env['nproc']}; {env['device']} ({env['platform']}, "
                 f"driver {env['driver_version']}), PoCL target {env.get('pocl_target')}; "
                 f"{env['date']}. Each figure is the median over "
                 f"{a.rounds} rounds of the time `Undistorter(cal, channels=1, dtype=uint8, "
                 "framing=...)` took in a fresh process, the OpenCL compilers' caches warm; the "
                 "speed-up is the median of the rounds' ratios.", "",
                 "| lens | size | framing | refine | mapping error max px | no entry s | entry s "
                 "| speed-up |", "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            mx = "-" if r["max_px"] is None else f"{r['max_px']:.2e}"
            lines.append(f"| {r['lens']} | {r['size'][0]}x{r['size'][1]} | {r['framing']} | "
                         f"{r['refine']} | {mx} | {r['no_entry_s']:.2f} | {r['entry_s']:.2f} | "
                         f"{r['speedup']:.1f}x |")
        Path(a.markdown).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

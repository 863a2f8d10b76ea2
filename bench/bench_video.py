"""Video: what the correction adds to the wall time of decoding and encoding.

Method
------
* Input: a synthetic clip written once to a temporary directory: ``--frames``
  (240) frames of ``--size`` (1280x720), BGR uint8, the bench test pattern
  (smooth pattern plus noise) shifted 3 px per frame, encoded with ``mp4v``
  at 30 fps.  Calibration: ``unbend.workflows.bench.bench_calibration`` at
  that size (the wide-angle R3P2 lens of ``unbend bench``), refine auto.
* One job = one ``unbend video CLIP -c CAL -o OUT --baseline --json`` process
  with a variant's options: it first runs decode + encode alone through the
  same three-stage pipeline (the baseline, to a temporary file), then the
  corrected pipeline, and reports both wall times (first read to last write)
  and their ratio.  A process per job, because ``--priority low`` cannot be
  undone inside a process.
* ``--rounds`` rounds; each round runs every variant once, the order
  rotating by one per round, so a burst of load from other processes hits
  all variants alike.  One untimed warm-up job first (kernel cache, disk
  cache).
* Reported per variant: the ratio of each job (corrected / baseline, the
  issue's "adds no more than 10 %" figure), their median, IQR, min and max;
  the medians of the baseline and corrected seconds and CPU seconds (every
  thread of the process); the ratio of the two medians; and the floor of
  each job: ``max(corrected CPU seconds / cores, baseline seconds) /
  baseline seconds``, the ratio if the corrected run's work were spread
  perfectly over every core (computed, not measured: no schedule beats it).
  Load averages before and after are recorded: this machine may be shared,
  and a job's ratio moves with the load on it.

    python bench/bench_video.py                     # -> bench/results/video.{json,md}
    python bench/bench_video.py --rounds 3 --out /tmp/v.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import quantiles as _quantiles  # noqa: E402

#: variant name -> extra ``unbend video`` options
VARIANTS = {
    "normal": ["--priority", "normal"],                  # the correction at normal priority
    "default": [],                                       # --priority auto: low for a file
    "normal+dt1": ["--priority", "normal", "--decode-threads", "1"],
    "default+dt1": ["--decode-threads", "1"],
}


def make_clip(root: Path, size: tuple, frames: int) -> tuple:
    import cv2

    from unbend.calib.calfile import save_calibration
    from unbend.workflows.bench import _test_image, bench_calibration

    clip = root / "clip.mp4"
    cal = root / "cal.json"
    save_calibration(bench_calibration(size), cal)
    w = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size)
    if not w.isOpened():
        raise SystemExit("bench_video: this OpenCV cannot write mp4v")
    base = _test_image(size, 3, np.uint8)
    for i in range(frames):
        w.write(np.roll(base, 3 * i, axis=1))
    w.release()
    return clip, cal


def run_job(clip: Path, cal: Path, out: Path, opts: list, device) -> dict:
    cmd = [sys.executable, "-m", "unbend.cli.main", "video", str(clip), "-c", str(cal),
           "-o", str(out), "--baseline", "--json", *opts]
    if device:
        cmd += ["--device", device]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bench_video: {' '.join(cmd)} failed ({p.returncode}):\n{p.stderr}")
    rep = json.loads(p.stdout)
    out.unlink(missing_ok=True)
    cores = os.cpu_count() or 1
    # the floor: the corrected run's CPU work spread perfectly over every core, and never
    # shorter than decode + encode alone
    floor = max(rep["cpu_seconds"] / cores, rep["baseline"]["seconds"]) / rep["baseline"]["seconds"]
    return {"ratio": rep["ratio"], "seconds": rep["seconds"],
            "baseline_seconds": rep["baseline"]["seconds"], "frames": rep["frames"],
            "cpu_seconds": rep["cpu_seconds"], "baseline_cpu_seconds": rep["baseline"]["cpu_seconds"],
            "floor_ratio": floor,
            "priority": rep["priority"], "priority_threads": rep["priority_threads"],
            "stages_median_ms": {k: v["median_ms"] for k, v in rep["stages"].items()},
            "device": rep["device"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="1280x720", help="WxH (default %(default)s)")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--variants", default="normal,default,default+dt1",
                    help=f"comma-separated, of {', '.join(VARIANTS)} (default %(default)s)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(HERE / "results" / "video.json"))
    args = ap.parse_args(argv)
    try:
        w, h = (int(t) for t in args.size.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        ap.error(f"--size: expected WxH, each at least 16, got {args.size!r}")
    if args.rounds < 1 or args.frames < 2:
        ap.error("--rounds must be at least 1 and --frames at least 2")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise SystemExit(f"bench_video: unknown variant(s) {', '.join(bad)}")

    import cv2
    import pyopencl

    load0 = os.getloadavg()
    jobs = {n: [] for n in names}
    with tempfile.TemporaryDirectory(prefix="unbend-bench-video-") as tmp:
        root = Path(tmp)
        clip, cal = make_clip(root, (w, h), args.frames)
        out = root / "out.mp4"
        run_job(clip, cal, out, VARIANTS[names[0]], args.device)      # warm-up
        for r in range(args.rounds):
            order = names[r % len(names):] + names[:r % len(names)]
            for n in order:
                j = run_job(clip, cal, out, VARIANTS[n], args.device)
                jobs[n].append(j)
                print(f"round {r + 1}/{args.rounds} {n:12s} ratio {j['ratio']:.3f} "
                      f"({j['seconds']:.2f} s / {j['baseline_seconds']:.2f} s)", flush=True)
    load1 = os.getloadavg()

    summary = {}
    for n, js in jobs.items():
        sec = _quantiles([j["seconds"] for j in js])
        base = _quantiles([j["baseline_seconds"] for j in js])
        summary[n] = {"options": VARIANTS[n], "ratio": _quantiles([j["ratio"] for j in js]),
                      "seconds": sec, "baseline_seconds": base,
                      "ratio_of_medians": sec["median"] / base["median"],
                      "cpu_seconds": _quantiles([j["cpu_seconds"] for j in js]),
                      "baseline_cpu_seconds": _quantiles([j["baseline_cpu_seconds"] for j in js]),
                      "floor_ratio": _quantiles([j["floor_ratio"] for j in js]),
                      "priority_threads": js[0]["priority_threads"]}
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "method": "bench/bench_video.py (docstring)",
        "clip": {"size": [w, h], "frames": args.frames, "codec": "mp4v", "fps": 30},
        "rounds": args.rounds,
        "environment": {"machine": platform.processor() or platform.machine(),
                        "cpu_count": os.cpu_count(), "python": platform.python_version(),
                        "opencv": cv2.__version__, "pyopencl": pyopencl.VERSION_TEXT,
                        "device": jobs[names[0]][0]["device"] if names else None,
                        "loadavg_before": load0, "loadavg_after": load1},
        "variants": summary,
        "jobs": jobs,
    }
    outp = Path(args.out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    outp.write_text(json.dumps(res, indent=1) + "\n")
    lines = [f"# Video: correction vs decode + encode alone ({res['date']})", "",
             "Ratio: corrected wall time / decode + encode alone, per job (one process); "
             "seconds: medians; method: bench/bench_video.py.", "",
             f"{w}x{h} mp4v, {args.frames} frames, {args.rounds} rounds, device "
             f"{res['environment']['device']}; load average before {load0[0]:.2f}, after "
             f"{load1[0]:.2f}.", "",
             "| variant | options | ratio median | IQR | min | max | floor (median) "
             "| baseline s | corrected s | baseline CPU s | corrected CPU s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, s in summary.items():
        q = s["ratio"]
        opts = f"`{' '.join(s['options'])}`" if s["options"] else "(none: --priority auto)"
        lines.append(f"| {n} | {opts} | {q['median']:.3f} | {q['iqr']:.3f} | "
                     f"{q['min']:.3f} | {q['max']:.3f} | {s['floor_ratio']['median']:.3f} | "
                     f"{s['baseline_seconds']['median']:.2f} | {s['seconds']['median']:.2f} | "
                     f"{s['baseline_cpu_seconds']['median']:.2f} | "
                     f"{s['cpu_seconds']['median']:.2f} |")
    md = "\n".join(lines) + "\n"
    outp.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

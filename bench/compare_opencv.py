"""Held-out straightness of unbend's plumb-line fits against OpenCV's calibrateCamera, on real data.

For each real set of ``shared/data`` (OpenCV's ``left*.jpg`` and the lane camera's 1280x720 frames)
the 9x6 chessboard is detected in natural file order, the even-indexed detections (0-based) train
and the odd-indexed are held out.  Every combination of

* model (thesis Table 4.2): R, RDC, R2DC, R3P2, R3P2DC, R3P3DC, R5,
* optimiser: least-squares, leapfrog, fletcher-reeves, steepest-descent, levenberg-marquardt,
* measure: rms, gradient,

is fitted with gain none and the thesis' parameter scaling (Table 4.3, the default); the default
model (R3P2) also with each angular gain (conic, sine, zero-order, first-order; measure rms); and,
to show what the scaling does to the gradient-based optimisers, every model x optimiser again with
the ``normalised`` scaling (measure rms, gain none).  Criteria: the thesis' §4.2 defaults (1000 iterations, step 1e-12,
gradient norm 1e-6), as ``unbend calibrate``.  OpenCV rows: ``cv2.calibrateCamera`` with the
5-coefficient and the rational model and ``cv2.fisheye.calibrate``, trained on the same detections;
held-out corners corrected by ``cv2.undistortPoints`` (``P = K``, 100 iterations / 1e-12).

Every row records held-out and training straightness (length-normalised RMS, source px: see
``unbend/calib/opencv_compare.py``), iterations, function evaluations, wall time and whether the
optimiser reported convergence; ``ok`` is False for a fit that ``check_forward`` rejects (centre off
the frame, fold).  Runs are serial, one process; wall times are of one run each (no repeats), so they
are indicative only.

Usage::

    PYTHONPATH=. python bench/compare_opencv.py --json bench/results/compare_opencv.json \
        --md bench/results/compare_opencv.md
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MODELS = ["R", "RDC", "R2DC", "R3P2", "R3P2DC", "R3P3DC", "R5"]
OPTIMIZERS = ["least-squares", "leapfrog", "fletcher-reeves", "steepest-descent", "levenberg-marquardt"]
MEASURES = ["rms", "gradient"]
GAINS = ["none", "conic", "sine", "zero-order", "first-order"]
SCALINGS = ["thesis", "normalised"]
DEFAULT_MODEL = "R3P2"


def machine() -> dict:
    import cv2
    import numpy
    import scipy

    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"nproc": os.cpu_count(), "cpu": cpu, "platform": platform.platform(),
            "python": platform.python_version(), "numpy": numpy.__version__,
            "scipy": scipy.__version__, "opencv": cv2.__version__, "git_commit": commit,
            "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def _clean(o):
    """JSON-safe copy: non-finite floats -> None, numpy scalars -> Python."""
    import math

    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if hasattr(o, "item") and not isinstance(o, (str, bytes)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _fmt(v, spec=".4f"):
    return "-" if v is None else format(v, spec)


def _holdout(row):
    h = row.get("holdout")
    return h["rms_px"] if h else None


def _train(row):
    t = row.get("train")
    return t["rms_px"] if t else None


def markdown(doc: dict) -> str:
    out = []
    m = doc["machine"]
    out.append("# unbend vs OpenCV: held-out straightness on real chessboards\n")
    out.append(f"Machine: {m['cpu']}, {m['nproc']} CPUs; Python {m['python']}, NumPy {m['numpy']}, "
               f"SciPy {m['scipy']}, OpenCV {m['opencv']}; commit {m['git_commit']}; {m['date_utc']}. "
               f"{doc['workers']} worker process(es). Times are of single runs on a shared machine "
               f"(load average {doc['load_average']}): CPU seconds of the fitting process are the "
               f"figure to compare, wall seconds are inflated by other jobs. Corners: findChessboardCornersSB (EXHAUSTIVE | ACCURACY)"
               f"{' + cornerSubPix refinement' if doc['corner_refine'] else ', not refined'}.\n")
    out.append("Figures: straightness of the **held-out** (odd-indexed) boards' rows and columns after "
               "correction, length-normalised RMS in source px (lower is better); training on the "
               "even-indexed boards. `*`: rejected by check_forward (centre off the frame or a fold); "
               "`~`: the optimiser did not report convergence (iteration limit, damping abort).\n")
    for name, s in doc["sets"].items():
        rows = s["rows"]
        out.append(f"## {name}: {s['image_size'][0]}x{s['image_size'][1]}, "
                   f"{s['n_train']} training / {s['n_holdout']} held-out boards\n")
        out.append(f"Raw (uncorrected) held-out straightness: {s['raw_holdout']['rms_px']:.4f} px; "
                   f"raw training: {s['raw_train']['rms_px']:.4f} px. Not found: "
                   f"{', '.join(s['not_found']) or 'none'}; other size, skipped: "
                   f"{', '.join(s['skipped']) or 'none'}.\n")
        out.append("| OpenCV model | held-out px | train px | reprojection RMS px | CPU s |")
        out.append("|---|---|---|---|---|")
        for r in rows:
            if r["method"] != "opencv":
                continue
            if r.get("ok"):
                out.append(f"| {r['model']} | {_fmt(_holdout(r))} | {_fmt(_train(r))} | "
                           f"{r['reprojection_rms_px']:.4f} | {r['cpu_time_s']:.3f} |")
            else:
                out.append(f"| {r['model']} | failed: {r.get('error', '')} | | | |")
        out.append("")
        ub = [r for r in rows if r["method"] == "unbend"]
        opts = [o for o in OPTIMIZERS if any(r["optimizer"] == o for r in ub)]

        def cell(r):
            if r is None:
                return ""
            v = _fmt(_holdout(r))
            if not r.get("ok"):
                v += "*"
            if not r.get("converged", True):
                v += "~"
            return v

        for scaling in SCALINGS:
            for meas in MEASURES:
                sel = [r for r in ub if r["gain"] == "none" and r["measure"] == meas and r["scaling"] == scaling]
                if not sel:
                    continue
                out.append(f"Held-out px, gain none, measure {meas}, scaling {scaling}:\n")
                out.append("| model | " + " | ".join(opts) + " |")
                out.append("|---" * (len(opts) + 1) + "|")
                for model in MODELS:
                    cells = []
                    for o in opts:
                        r = next((x for x in sel if x["model"] == model and x["optimizer"] == o), None)
                        cells.append(cell(r))
                    if any(cells):
                        out.append(f"| {model} | " + " | ".join(cells) + " |")
                out.append("")
        gains = [r for r in ub if r["model"] == DEFAULT_MODEL]
        if any(r["gain"] != "none" for r in gains):
            for scaling in SCALINGS:
                for meas in MEASURES:
                    sel = [r for r in gains if r["measure"] == meas and r["scaling"] == scaling]
                    if not any(r["gain"] != "none" for r in sel):
                        continue
                    out.append(f"Held-out px, model {DEFAULT_MODEL} with angular gains, measure {meas}, "
                               f"scaling {scaling}:\n")
                    out.append("| gain | " + " | ".join(opts) + " |")
                    out.append("|---" * (len(opts) + 1) + "|")
                    for g in GAINS:
                        cells = [cell(next((x for x in sel if x["gain"] == g and x["optimizer"] == o), None))
                                 for o in opts]
                        if any(cells):
                            out.append(f"| {g} | " + " | ".join(cells) + " |")
                    out.append("")
        out.append("<details><summary>All unbend rows</summary>\n")
        out.append("| model | gain | optimizer | measure | scaling | held-out px | train px | iterations | "
                   "nfev | CPU s | wall s | converged | ok |")
        out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in ub:
            out.append(f"| {r['model']} | {r['gain']} | {r['optimizer']} | {r['measure']} | {r['scaling']} | "
                       f"{_fmt(_holdout(r))} | {_fmt(_train(r))} | {r.get('iterations', '-')} | "
                       f"{r.get('nfev', '-')} | {_fmt(r.get('cpu_time_s'), '.2f')} | {r['wall_time_s']:.2f} | "
                       f"{r.get('converged', '-')} | "
                       f"{r['ok']}{'' if r['ok'] else ' (' + r.get('error', '')[:60] + ')'} |")
        out.append("\n</details>\n")
    return "\n".join(out) + "\n"


_STATE: dict = {}


def _init(lines, crit):
    _STATE["lines"] = lines
    _STATE["crit"] = crit


def _run_row(item):
    from unbend.calib import opencv_compare as O

    name, size, (model, opt, meas, g, scaling) = item
    ltr, lho = _STATE["lines"][name]
    return name, O.unbend_row(ltr, lho, size, model, opt, meas, g, _STATE["crit"], scaling)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"),
                   help="shared/data folder (default: next to the repository)")
    p.add_argument("--sets", nargs="+", default=None, help="real sets (default: all)")
    p.add_argument("--models", nargs="+", default=MODELS)
    p.add_argument("--optimizers", nargs="+", default=OPTIMIZERS)
    p.add_argument("--measures", nargs="+", default=MEASURES)
    p.add_argument("--gains", nargs="+", default=GAINS, help="gains tried on the default model R3P2")
    p.add_argument("--scalings", nargs="+", default=SCALINGS)
    p.add_argument("--max-iter", type=int, default=None, help="optimiser iteration limit (default 1000)")
    p.add_argument("--full", action="store_true",
                   help="every scaling x measure x gain (default: gains and the normalised scaling "
                        "with measure rms only, gains with the thesis scaling only)")
    p.add_argument("--refine", action="store_true",
                   help="refine the detected corners with cornerSubPix (as `unbend calibrate` does)")
    p.add_argument("--workers", type=int, default=1,
                   help="worker processes for the unbend fits (default 1; wall times are per fit)")
    p.add_argument("--rows-log", metavar="LOG", help="JSON-lines log of finished rows (default: OUT.jsonl)")
    p.add_argument("--resume", action="store_true", help="skip the rows already in the log")
    p.add_argument("--json", metavar="OUT", help="write all rows as JSON")
    p.add_argument("--md", metavar="OUT", help="write the markdown tables to a file too")
    p.add_argument("--from-json", metavar="IN", help="only rewrite the markdown of an earlier --json run")
    args = p.parse_args(argv)
    if args.from_json:
        md = markdown(json.loads(Path(args.from_json).read_text()))
        print(md)
        if args.md:
            Path(args.md).write_text(md)
        return 0

    from unbend.calib import opencv_compare as O
    from unbend.calib.optim import Criteria

    crit = Criteria.thesis_4_2(max_iter=args.max_iter) if args.max_iter else None
    sets = args.sets or list(O.REAL_SETS)
    doc = {"machine": machine(), "method": O.__doc__, "criteria": "thesis 4.2" if crit is None else
           {"max_iter": args.max_iter}, "workers": args.workers,
           "load_average": [round(v, 1) for v in os.getloadavg()], "corner_refine": args.refine,
           "sets": {}}
    t_all = time.perf_counter()
    todo = []
    for name in sets:
        det = O.detect_set(args.data, name, refine=args.refine)
        train, hold = det.split()
        ltr, lho = O.lines_of(train), O.lines_of(hold)
        s = {"image_size": list(det.image_size), "images": det.paths, "train_images": det.paths[0::2],
             "holdout_images": det.paths[1::2], "not_found": det.not_found, "skipped": det.skipped,
             "n_train": len(train), "n_holdout": len(hold), "detect_time_s": det.detect_time_s,
             "raw_holdout": O.measure(hold, hold), "raw_train": O.measure(train, train), "rows": []}
        for kind in O.OPENCV_KINDS:
            r = O.opencv_row(kind, train, hold, det.image_size)
            s["rows"].append(r)
            print(f"{name} {kind}: held-out {_fmt(_holdout(r))} train {_fmt(_train(r))} ok {r['ok']}",
                  flush=True)
        jobs = []
        for scaling in args.scalings:
            for meas in args.measures:
                if scaling != "thesis" and meas != "rms" and not args.full:
                    continue
                for model in args.models:
                    for opt in args.optimizers:
                        jobs.append((model, opt, meas, "none", scaling))
                if DEFAULT_MODEL in args.models and (args.full or (scaling == "thesis" and meas == "rms")):
                    for g in args.gains:
                        if g == "none":
                            continue
                        for opt in args.optimizers:
                            jobs.append((DEFAULT_MODEL, opt, meas, g, scaling))
        s["jobs"] = len(jobs)
        todo.append((name, det, s, jobs))
        doc["sets"][name] = s
    flat = [(name, det.image_size, job) for name, det, s, jobs in todo for job in jobs]
    # finished rows go to a JSON-lines log as they come, so a long run can be resumed
    log_path = Path(args.rows_log) if args.rows_log else (Path(args.json + "l") if args.json else None)
    done = {}
    if log_path and args.resume and log_path.exists():
        for text in log_path.read_text().splitlines():
            if text.strip():
                name, r = json.loads(text)
                done[(name, r["model"], r["optimizer"], r["measure"], r["gain"], r["scaling"])] = r
    log = open(log_path, "a" if args.resume else "w") if log_path else None
    pending = [it for it in flat if (it[0], *it[2]) not in done]
    lines = {name: (O.lines_of(det.split()[0]), O.lines_of(det.split()[1])) for name, det, _, _ in todo}
    results = dict(done)
    with multiprocessing.get_context("fork").Pool(args.workers, _init, (lines, crit)) as pool:
        for i, (name, r) in enumerate(pool.imap_unordered(_run_row, pending), 1):
            results[(name, r["model"], r["optimizer"], r["measure"], r["gain"], r["scaling"])] = r
            if log:
                log.write(json.dumps([name, _clean(r)]) + "\n")
                log.flush()
            print(f"[{i}/{len(pending)}] {name} {r['model']} {r['gain']} {r['optimizer']} {r['measure']} "
                  f"{r['scaling']}: held-out {_fmt(_holdout(r))} train {_fmt(_train(r))} it "
                  f"{r.get('iterations')} nfev {r.get('nfev')} {r['wall_time_s']:.2f}s conv "
                  f"{r.get('converged')} ok {r['ok']} cpu {_fmt(r.get('cpu_time_s'), '.2f')}s", flush=True)
    if log:
        log.close()
    for name, size, job in flat:  # rows in job order
        doc["sets"][name]["rows"].append(results[(name, *job)])
    doc["total_wall_time_s"] = time.perf_counter() - t_all
    doc["load_average_end"] = list(os.getloadavg())
    md = markdown(doc)
    print(md)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(_clean(doc), f, indent=1, allow_nan=False)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reproduce the thesis' three experiments on a synthetic jig (de Villiers 2007).

Usage (from the repository root)::

    PYTHONPATH=. python bench/thesis/reproduce.py --quick            # CI, < 1 min
    PYTHONPATH=. python bench/thesis/reproduce.py --cameras 2 6 ...   # the full (scaled) run
    PYTHONPATH=. python bench/thesis/report.py bench/results/thesis_full.json

Experiments (the set-up is :mod:`synth`):

* **Hypothesis 1** (§4.2-4.3, Tables 4.4-4.7): for every camera, model
  (Table 4.2), optimiser and measure, five fits, one per data combination
  of §4.2, from the no-distortion start with Table 4.3 scaling and the §4.2
  criteria (:meth:`Criteria.thesis_4_2`).  Levenberg-Marquardt runs in the
  thesis' scalar-objective mode (numerical Hessian, Eq 2-5); ``least-squares``
  (SciPy trf on the residual vector) is the modern reference column.
  Reported: average optimised error, sensitivity (per-parameter standard
  deviation over the five fits, in Table 4.3 scaled units, averaged over
  parameters and cameras) and time.
* **Hypothesis 2** (ch. 5): from each camera/model's best thesis fit on all
  four positions (measure rms), the inverse model fitted (a) as the thesis
  did -- leap-frog on the calibration pairs only (§5.3 criteria: 10000
  iterations, step <= 1e-2, gradient or step < 1e-6) -- in the model's own
  form and as R3P2, and (b) as unbend does -- :func:`fit_inverse`, linear
  least squares over the full output frame plus the pairs.  Errors: RMS and
  max over the calibration pairs (Eq 5-1's domain) and over every pixel of
  the output frame (``same`` framing) against the exact Newton inverse.
* **Hypothesis 3** (ch. 6, Table 6.1): per camera/model, leap-frog with the
  §6.2 criteria and each angular gain (unity, conic, zero-order,
  first-order, sine) on all four positions; improvement over unity gain and
  skewness (Eq 6-8, degrees).

Results go to ``--out`` (JSON), rewritten after every task, so a killed run
keeps what it finished; ``--resume`` skips finished tasks.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import sys
import time
from functools import lru_cache

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import synth  # noqa: E402
from fastobj import FastObjective  # noqa: E402

from unbend.calib.calibrate import Parametrisation  # noqa: E402
from unbend.calib.inverse import fit_inverse, mapping_error  # noqa: E402
from unbend.calib.measures import gradient_difference, skewness, straightness  # noqa: E402
from unbend.calib.model import BrownModel, parse_model_name  # noqa: E402
from unbend.calib.optim import Criteria, minimize  # noqa: E402
from unbend.calib.reference import invert, output_positions  # noqa: E402

MODELS = ("R", "RDC", "R2DC", "R3P2", "R3P2DC", "R3P3DC", "R5")
THESIS_OPTIMIZERS = ("steepest-descent", "levenberg-marquardt", "fletcher-reeves", "leapfrog")
OPTIMIZERS = THESIS_OPTIMIZERS + ("least-squares",)
MEASURES = ("rms", "gradient")
GAINS = ("none", "conic", "zero-order", "first-order", "sine")
#: §5.3 criteria of the thesis' iterative inverse fit.
CRIT_5_3 = dict(max_iter=10000, min_step=1e-6, grad_tol=1e-6, max_step=1e-2, grad_delta=1e-8)


# ---------------------------------------------------------------- set-up
CONFIG: dict = {}


@lru_cache(maxsize=None)
def camera(index: int):
    n_a = CONFIG["cameras"][0]
    design = "A" if index <= n_a else "B"
    seed = CONFIG["seed"]
    k = index - 1 if design == "A" else index - 1 - n_a
    return synth.make_camera(index, design, seed * 1000 + (0 if design == "A" else 500) + k,
                             CONFIG["noise"])


def _init(config):
    CONFIG.clear()
    CONFIG.update(config)


def make_par(model: str, gain: str = "none") -> Parametrisation:
    return Parametrisation(parse_model_name(model), gain, synth.SIZE, (synth.CX, synth.CY), "thesis")


def h1_criteria(optimizer: str) -> Criteria:
    over = CONFIG.get("max_iter", {})
    kw = {}
    if optimizer in over:
        kw["max_iter"] = int(over[optimizer])
    elif "*" in over:
        kw["max_iter"] = int(over["*"])
    return Criteria.thesis_4_2(**kw)


def run_fit(lines, model, measure, optimizer, criteria, gain="none", x0=None):
    par = make_par(model, gain)
    obj = FastObjective(lines, par, measure)
    kw = {"residuals": obj.residuals} if optimizer == "least-squares" else {}
    start = par.x0() if x0 is None else np.asarray(x0, float)
    res = minimize(obj, start, method=optimizer, scale=par.scale, criteria=criteria, **kw)
    fun = obj(res.x)
    return par, res, fun


def _res_dict(par, res, fun):
    return {"fun": float(fun), "x": [float(v) for v in res.x],
            "z": [float(v) for v in res.x / par.scale], "iterations": int(res.iterations),
            "nfev": int(res.nfev), "wall_s": float(res.wall_time), "converged": bool(res.converged),
            "message": res.message}


# ---------------------------------------------------------------- tasks
def task_h1(key):
    _, cam_i, measure, model, optimizer = key
    cam = camera(cam_i)
    crit = h1_criteria(optimizer)
    fits = []
    all4 = cam.combo_lines(synth.COMBOS[4])
    for combo in synth.COMBOS:
        lines = cam.combo_lines(combo)
        par, res, fun = run_fit(lines, model, measure, optimizer, crit)
        d = _res_dict(par, res, fun)
        d["fun_all4"] = float(FastObjective(all4, par, measure)(res.x)) if len(combo) < 4 else float(fun)
        fits.append(d)
    return {"key": list(key), "camera": cam_i, "design": cam.design, "measure": measure,
            "model": model, "optimizer": optimizer, "names": make_par(model).names, "fits": fits}


def _pairs(cam, forward: BrownModel):
    dist = np.concatenate(cam.combo_lines(synth.COMBOS[4]), 0)
    ux, uy = forward.apply(dist[:, 0], dist[:, 1])
    return np.stack([ux, uy], -1), dist


def _fit_inverse_thesis(und, dist, form: str, max_iter: int):
    """§5.3: leap-frog on Eq 5-1 over the calibration pairs only."""
    par = make_par(form)
    X, Y = und[:, 0], und[:, 1]

    def f(x):
        try:
            m = par.model(x)
        except ValueError:
            return 1e6
        with np.errstate(all="ignore"):
            px, py = m.apply(X, Y)
            e2 = (px - dist[:, 0]) ** 2 + (py - dist[:, 1]) ** 2
        v = float(math.sqrt(e2.mean())) + 10.0 * par.centre_penalty(x)
        return v if math.isfinite(v) else 1e6

    crit = Criteria(**dict(CRIT_5_3, max_iter=max_iter))
    res = minimize(f, par.x0(), method="leapfrog", scale=par.scale, criteria=crit)
    return par.model(res.x), res


def _frame_ref(fwd: BrownModel, scale: float):
    """Exact source position of every output pixel; mask: converged and inside the source."""
    px, py = output_positions(synth.SIZE, fwd.centre, scale)
    r = invert(fwd, px, py)
    W, H = synth.SIZE
    ok = r.converged & (r.x >= -0.5) & (r.x <= W - 0.5) & (r.y >= -0.5) & (r.y <= H - 0.5)
    return px[ok], py[ok], r.x[ok], r.y[ok], int(r.n_failed)


def _errors(inv: BrownModel, und, dist, frames):
    px, py = inv.apply(und[:, 0], und[:, 1])
    e = np.hypot(px - dist[:, 0], py - dist[:, 1])
    out = {"pairs_rms_px": float(np.sqrt(np.mean(e * e))), "pairs_max_px": float(e.max()),
           "pairs": int(e.size)}
    for name, (fx, fy, rx, ry, _) in frames.items():
        qx, qy = inv.apply(fx, fy)
        e = np.hypot(qx - rx, qy - ry)
        out[f"{name}_rms_px"] = float(np.sqrt(np.mean(e * e)))
        out[f"{name}_max_px"] = float(e.max())
        out[f"{name}_pixels"] = int(e.size)
    return out


#: Output-frame domains of Hypothesis 2: ``fit`` framing (the whole source
#: frame visible: the domain the calibration pairs cover) and ``same``
#: (output pixel = undistorted position, unbend's default).
H2_FRAMINGS = ("fit", "same")
H2_KINDS = ("thesis_own", "thesis_R3P2", "unbend_own", "unbend_R3P2", "unbend_R3P2_same")
H2_STATS = ("pairs_rms_px", "pairs_max_px", "fit_rms_px", "fit_max_px", "same_rms_px", "same_max_px")


def task_h2(key, forward_x):
    from unbend.calib.inverse import framing_scale

    _, cam_i, model, optimizer = key
    cam = camera(cam_i)
    fwd = make_par(model).model(np.asarray(forward_x))
    und, dist = _pairs(cam, fwd)
    scales = {f: framing_scale(fwd, synth.SIZE, f) for f in H2_FRAMINGS}
    frames = {f: _frame_ref(fwd, scales[f]) for f in H2_FRAMINGS}
    out = {"key": list(key), "camera": cam_i, "design": cam.design, "model": model,
           "forward_optimizer": optimizer, "scales": scales,
           "frame_failed_pixels": {f: frames[f][4] for f in H2_FRAMINGS}}
    max_iter = int(CONFIG.get("inverse_max_iter", 10000))
    own_nodc = parse_model_name(model).name.replace("DC", "")
    for label, form in (("own", model), ("R3P2", "R3P2")):
        if label == "R3P2" and model == "R3P2":
            out["thesis_R3P2"] = dict(out["thesis_own"])
            continue
        t0 = time.perf_counter()
        inv, res = _fit_inverse_thesis(und, dist, form, max_iter)
        d = _errors(inv, und, dist, frames)
        d.update({"form": form, "iterations": int(res.iterations), "converged": bool(res.converged),
                  "message": res.message, "wall_s": time.perf_counter() - t0})
        out[f"thesis_{label}"] = d
    for label, form, framing in (("own", own_nodc, "fit"), ("R3P2", "R3P2", "fit"),
                                 ("R3P2_same", "R3P2", "same")):
        t0 = time.perf_counter()
        try:
            fit = fit_inverse(fwd, synth.SIZE, framing, spec=form, scale=scales[framing],
                              points=(und, dist))
            d = _errors(fit.model, und, dist, frames)
        except Exception as exc:  # a fold inside the frame: recorded, not fatal
            d = {"error": f"{type(exc).__name__}: {exc}"}
        d.update({"form": form, "framing": framing, "wall_s": time.perf_counter() - t0})
        out[f"unbend_{label}"] = d
    return out


def task_h3(key):
    kind, cam_i, model = key
    cam = camera(cam_i)
    lines = cam.combo_lines(synth.COMBOS[4])
    before = straightness(lines)["rms"]
    optimizer = "leapfrog" if kind == "h3lf" else CONFIG.get("h3_optimizer", "leapfrog")
    max_iter = CONFIG.get("h3_max_iter") if optimizer == "leapfrog" else None
    out = {"key": list(key), "camera": cam_i, "design": cam.design, "model": model,
           "optimizer": optimizer, "before_rms_px": before, "gains": {}}
    corrected = {}
    for gain in CONFIG.get("gains", GAINS):
        par = make_par(model, gain)
        kw = {"max_iter": int(max_iter)} if max_iter else {}
        crit = Criteria.thesis_6_2(par.size, **kw)
        par, res, fun = run_fit(lines, model, "rms", optimizer, crit, gain)
        d = _res_dict(par, res, fun)
        m = par.model(res.x)
        corrected[gain] = [np.stack(m.apply(l[:, 0], l[:, 1]), -1) for l in lines]
        try:
            st = straightness(corrected[gain], lines)
            d["rms_px"] = st["rms"]
        except ValueError:
            d["rms_px"] = float("nan")
        if gain != "none":
            d["gain"] = m.gain.to_dict()
        out["gains"][gain] = d
    base = corrected.get("none")
    for gain, d in out["gains"].items():
        if gain == "none" or base is None:
            continue
        u = out["gains"]["none"]["rms_px"]
        d["improvement_pct"] = 100.0 * (u - d["rms_px"]) / u
        try:
            d["skewness_deg"] = math.degrees(skewness(corrected[gain], base))
        except ValueError:
            d["skewness_deg"] = float("nan")
    return out


def _dispatch(item):
    kind, key, arg = item
    t0 = time.perf_counter()
    if kind == "h1":
        r = task_h1(key)
    elif kind == "h2":
        r = task_h2(key, arg)
    elif kind == "h3lf":
        r = task_h3(key)
    else:
        r = task_h3(key)
    r["task_wall_s"] = time.perf_counter() - t0
    return kind, r


# ---------------------------------------------------------------- runner
def machine_info() -> dict:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import scipy

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "platform": platform.platform(),
            "loadavg_at_start": load}


def _save(path, data):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(data, fh, allow_nan=True)
    os.replace(tmp, path)


def apriori(cams) -> list:
    out = []
    for c in cams:
        lines = c.combo_lines(synth.COMBOS[4])
        out.append({"camera": c.index, "design": c.design, "rms_px": straightness(lines)["rms"],
                    "gradient": gradient_difference(lines),
                    "points": int(sum(len(l) for l in lines)), "lines": len(lines),
                    "points_per_position": {p: int(sum(len(l) for l in c.lines[p])) for p in synth.POSITIONS},
                    "corner_correction_px": synth.corner_displacement(c.truth),
                    "truth": c.truth.to_dict()})
    return out


def best_forward(h1_results, cam_i, model):
    """The thesis optimiser with the lowest rms error on all four positions."""
    best = None
    for r in h1_results:
        if r["camera"] == cam_i and r["model"] == model and r["measure"] == "rms" \
                and r["optimizer"] in THESIS_OPTIMIZERS:
            f = r["fits"][4]
            if np.isfinite(f["fun"]) and (best is None or f["fun"] < best[0]):
                best = (f["fun"], r["optimizer"], f["x"])
    return best


def run(config: dict, out_path: str, resume: bool = False, log=print) -> dict:
    t_start = time.time()
    _init(config)
    n_a, n_b = config["cameras"]
    cam_ids = list(range(1, n_a + n_b + 1))
    data = None
    if resume and os.path.exists(out_path):
        with open(out_path) as fh:
            data = json.load(fh)
        if data.get("config") != config:
            log("config differs from the saved run; starting afresh")
            data = None
    if data is None:
        cams = [camera(i) for i in cam_ids]
        data = {"config": config, "machine": machine_info(), "setup": synth.design_summary(),
                "noise_px": config["noise"], "apriori": apriori(cams),
                "h1": [], "h2": [], "h3": [], "h3lf": [], "phase_wall_s": {}, "complete": False}
        _save(out_path, data)
    done = {tuple(r["key"]) for k in ("h1", "h2", "h3", "h3lf") for r in data[k]}

    def phase(name, items, workers):
        items = [it for it in items if tuple(it[1]) not in done]
        if not items:
            return
        t0 = time.time()
        log(f"[{name}] {len(items)} tasks")
        n = 0
        if workers > 1:
            with mp.get_context("fork").Pool(workers, initializer=_init, initargs=(config,)) as pool:
                for kind, r in pool.imap_unordered(_dispatch, items):
                    data[kind].append(r)
                    n += 1
                    if n % 5 == 0 or n == len(items):
                        _save(out_path, data)
                        log(f"[{name}] {n}/{len(items)}  {time.time() - t0:.0f}s")
        else:
            for it in items:
                kind, r = _dispatch(it)
                data[kind].append(r)
                n += 1
            _save(out_path, data)
        data["phase_wall_s"][name] = data["phase_wall_s"].get(name, 0.0) + time.time() - t0
        _save(out_path, data)

    workers = int(config.get("workers", 2))
    models, opts = config["models"], config["optimizers"]

    def h1_items(measure):
        # heaviest first (steepest descent, big models) for better load balance
        order = sorted(((o, m) for o in opts for m in models),
                       key=lambda om: (om[0] != "steepest-descent", -len(make_par(om[1]).names)))
        return [("h1", ("h1", c, measure, m, o), None) for (o, m) in order for c in cam_ids]

    if "rms" in config["measures"]:
        phase("h1-rms", h1_items("rms"), workers)
    if config.get("h2", True):
        items = []
        for c in cam_ids:
            for m in models:
                b = best_forward(data["h1"], c, m)
                if b is not None:
                    items.append(("h2", ("h2", c, m, b[1]), b[2]))
        phase("h2", items, workers)
    if config.get("h3", True):
        phase("h3", [("h3", ("h3", c, m), None) for m in config.get("h3_models", models)
                     for c in cam_ids], workers)
    lf = config.get("h3lf")
    if lf:
        phase("h3lf", [("h3lf", ("h3lf", c, m), None) for m in lf["models"]
                       for c in lf["cameras"]], workers)
    if "gradient" in config["measures"]:
        gc = config.get("gradient_cameras") or cam_ids
        phase("h1-gradient", [it for it in h1_items("gradient") if it[1][1] in gc], workers)
    data["complete"] = True
    data["total_wall_s"] = data.get("total_wall_s", 0.0) + time.time() - t_start
    try:
        data["machine"]["loadavg_at_end"] = os.getloadavg()
    except OSError:
        pass
    data["summary"] = summarise(data)
    _save(out_path, data)
    return data


# ---------------------------------------------------------------- summary
def _nanmean(v):
    v = np.asarray([x for x in v if x is not None], float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


@lru_cache(maxsize=None)
def _norm_scale(model):
    return Parametrisation(parse_model_name(model), "none", synth.SIZE, (synth.CX, synth.CY),
                           "normalised").scale


def summarise(data) -> dict:
    s: dict = {"apriori": {}}
    for d in ("A", "B", "all"):
        rows = [a for a in data["apriori"] if d == "all" or a["design"] == d]
        if rows:
            s["apriori"][d] = {k: {"min": float(np.min([a[k] for a in rows])),
                                   "max": float(np.max([a[k] for a in rows])),
                                   "mean": float(np.mean([a[k] for a in rows])),
                                   "std": float(np.std([a[k] for a in rows], ddof=1)) if len(rows) > 1 else 0.0}
                               for k in ("rms_px", "gradient", "points", "corner_correction_px")}
    h1: dict = {}
    for r in data["h1"]:
        cell = h1.setdefault(r["measure"], {}).setdefault(r["model"], {}).setdefault(
            r["optimizer"], {"err": [], "sens": [], "time": 0.0, "n": 0, "not_converged": 0,
                             "iterations": []})
        z = np.array([f["z"] for f in r["fits"]])
        zn = np.array([f["x"] for f in r["fits"]]) / _norm_scale(r["model"])
        cell["err"].extend(f["fun"] for f in r["fits"])
        cell["sens"].append(float(np.mean(np.std(z, axis=0, ddof=1))))
        cell.setdefault("sens_px", []).append(float(np.mean(np.std(zn, axis=0, ddof=1))))
        cell["time"] += sum(f["wall_s"] for f in r["fits"])
        cell["n"] += len(r["fits"])
        cell["not_converged"] += sum(not f["converged"] for f in r["fits"])
        cell["iterations"].extend(f["iterations"] for f in r["fits"])
    for meas in h1.values():
        for mod in meas.values():
            for o, cell in mod.items():
                mod[o] = {"ave_error": _nanmean(cell["err"]), "sensitivity": _nanmean(cell["sens"]),
                          "sensitivity_px": _nanmean(cell["sens_px"]),
                          "time_s": cell["time"], "fits": cell["n"],
                          "time_per_fit_s": cell["time"] / max(cell["n"], 1),
                          "not_converged": cell["not_converged"],
                          "median_iterations": float(np.median(cell["iterations"]))}
    s["h1"] = h1
    h2: dict = {}
    for r in data["h2"]:
        cell = h2.setdefault(r["model"], {})
        for k in H2_KINDS:
            c = cell.setdefault(k, {})
            for q in H2_STATS:
                c.setdefault(q, []).append(r[k].get(q))
            if k.startswith("thesis"):
                c.setdefault("not_converged", []).append(0 if r[k]["converged"] else 1)
    for mod in h2.values():
        for k, c in mod.items():
            for q in list(c):
                c[q] = float(np.sum(c[q])) if q == "not_converged" else _nanmean(c[q])
    s["h2"] = h2
    r3 = [r for r in data["h2"] if r["model"] == "R3P2"]
    if r3:
        s["h2_headline"] = {k: {q: _nanmean([r[k].get(q) for r in r3]) for q in H2_STATS}
                            for k in H2_KINDS}
    s["h3"] = _summ_h3(data["h3"])
    s["h3lf"] = _summ_h3(data.get("h3lf", []))
    return s


def _summ_h3(rows) -> dict:
    h3: dict = {}
    for r in rows:
        for g, d in r["gains"].items():
            c = h3.setdefault(r["model"], {}).setdefault(g, {"imp": {"A": [], "B": []}, "skew": [],
                                                             "rms": [], "nc": 0})
            c["rms"].append(d["rms_px"])
            c["nc"] += 0 if d["converged"] else 1
            if g != "none":
                c["imp"][r["design"]].append(d["improvement_pct"])
                c["skew"].append(d["skewness_deg"])
    for mod in h3.values():
        for g, c in mod.items():
            mod[g] = {"rms_px": _nanmean(c["rms"]), "not_converged": c["nc"],
                      "improvement_pct": {d: _nanmean(v) for d, v in c["imp"].items()},
                      "improvement_all": c["imp"],
                      "skewness_deg": _nanmean(c["skew"])}
    return h3


# ---------------------------------------------------------------- CLI
QUICK = {"cameras": [1, 1], "models": ["R", "R3P2"], "optimizers": ["leapfrog", "least-squares"],
         "measures": ["rms"], "max_iter": {"*": 120}, "inverse_max_iter": 1000,
         "h3_models": ["R3P2"], "gains": ["none", "conic"], "h3_optimizer": "least-squares",
         "h3lf": {"cameras": [1], "models": ["R"]}, "h3_max_iter": 300}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI mode: 2 cameras, few models, small max_iter")
    ap.add_argument("--cameras", type=int, nargs=2, default=[8, 24], metavar=("N_A", "N_B"))
    ap.add_argument("--models", nargs="+", default=list(MODELS))
    ap.add_argument("--optimizers", nargs="+", default=list(OPTIMIZERS))
    ap.add_argument("--measures", nargs="+", default=list(MEASURES))
    ap.add_argument("--max-iter", nargs="*", default=[], metavar="OPT=N",
                    help="iteration caps, e.g. steepest-descent=300 or *=500")
    ap.add_argument("--inverse-max-iter", type=int, default=10000)
    ap.add_argument("--h3-max-iter", type=int, default=None)
    ap.add_argument("--h3-models", nargs="+", default=None)
    ap.add_argument("--h3-optimizer", default="leapfrog")
    ap.add_argument("--h3lf-cameras", type=int, nargs="*", default=[])
    ap.add_argument("--h3lf-models", nargs="*", default=[])
    ap.add_argument("--gradient-cameras", type=int, nargs="*", default=None)
    ap.add_argument("--no-h2", action="store_true")
    ap.add_argument("--no-h3", action="store_true")
    ap.add_argument("--noise", type=float, default=synth.NOISE_PX)
    ap.add_argument("--seed", type=int, default=2007)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--summarise", metavar="JSON", help="only (re)compute the summary of a saved run")
    a = ap.parse_args(argv)
    if a.summarise:
        with open(a.summarise) as fh:
            data = json.load(fh)
        data["summary"] = summarise(data)
        _save(a.summarise, data)
        print(f"summarised {a.summarise} (complete: {data.get('complete')})")
        return data
    if a.quick:
        config = dict(QUICK)
    else:
        config = {"cameras": a.cameras, "models": a.models, "optimizers": a.optimizers,
                  "measures": a.measures,
                  "max_iter": {k: int(v) for k, v in (s.split("=") for s in a.max_iter)},
                  "inverse_max_iter": a.inverse_max_iter, "h3_max_iter": a.h3_max_iter,
                  "h3_models": a.h3_models or a.models, "gains": list(GAINS),
                  "h3_optimizer": a.h3_optimizer, "gradient_cameras": a.gradient_cameras}
        if a.h3lf_cameras and a.h3lf_models:
            config["h3lf"] = {"cameras": a.h3lf_cameras, "models": a.h3lf_models}
        if a.no_h2:
            config["h2"] = False
        if a.no_h3:
            config["h3"] = False
    config.update({"noise": a.noise, "seed": a.seed, "workers": a.workers})
    out = a.out or os.path.join("bench", "results", "thesis_quick.json" if a.quick else "thesis_full.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    data = run(config, out, resume=a.resume)
    print(f"wrote {out} ({data['total_wall_s']:.0f} s)")
    return data


if __name__ == "__main__":
    main()

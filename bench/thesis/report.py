"""Write docs/thesis-reproduction.md and docs/img/thesis_*.png from a run's JSON.

Usage: ``PYTHONPATH=. python bench/thesis/report.py bench/results/thesis_full.json``

The hand-written reading of the results is ``bench/thesis/reading.md``; it is
inserted into the report verbatim.
"""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import reproduce  # noqa: E402
import synth  # noqa: E402

MODELS = reproduce.MODELS
OPT_SHORT = {"steepest-descent": "SD", "levenberg-marquardt": "LM", "fletcher-reeves": "FR",
             "leapfrog": "LF", "least-squares": "LS (scipy trf)"}

# ---------------------------------------------------------------- thesis numbers
T34 = {"rms": {"A": 1.768, "B": 4.302, "all": 3.669}, "gradient": {"A": 59.139, "B": 137.562, "all": 117.956}}
# Table 4.4 / 4.6: model -> optimiser -> (ave error, sensitivity)
T44 = {
    "R": [(0.2810, 0.010), (1.8593, 0.79), (0.2810, 0.010), (0.2810, 0.010)],
    "RDC": [(0.2774, 0.80), (2.2858, 1.4), (0.2809, 0.49), (0.2659, 1.4)],
    "R2DC": [(0.0764, 0.10), (2.3670, 1.2), (0.0802, 0.084), (0.0719, 0.27)],
    "R3P2": [(0.0770, 0.041), (2.2159, 0.75), (0.0758, 0.066), (0.0742, 0.097)],
    "R3P2DC": [(0.0753, 0.065), (2.5708, 0.71), (0.0789, 0.052), (0.0710, 0.21)],
    "R3P3DC": [(0.0739, 0.069), (2.7033, 0.63), (0.0750, 0.056), (0.0703, 0.26)],
    "R5": [(0.0771, 0.042), (1.2676, 0.91), (0.0917, 0.097), (0.0742, 0.12)],
}
T46 = {
    "R": [(19.747, 0.018), (57.725, 0.073), (19.747, 0.018), (19.747, 0.018)],
    "RDC": [(19.739, 0.053), (57.642, 0.072), (19.745, 0.072), (19.627, 0.68)],
    "R2DC": [(12.644, 0.24), (57.670, 0.20), (12.767, 0.15), (12.457, 0.63)],
    "R3P2": [(12.790, 0.090), (57.725, 0.058), (12.801, 0.098), (12.624, 0.48)],
    "R3P2DC": [(12.605, 0.17), (57.653, 0.15), (12.734, 0.12), (12.247, 0.60)],
    "R3P3DC": [(12.410, 0.19), (57.670, 0.13), (12.553, 0.15), (12.047, 0.49)],
    "R5": [(12.789, 0.093), (57.724, 0.054), (12.800, 0.11), (12.590, 0.66)],
}
# Table 4.5 / 4.7: seconds for 160 fits (32 cameras x 5), SD, LM, FR, LF
T45 = {"R": (4, 3, 5, 4), "RDC": (59, 7, 13, 125), "R2DC": (304, 6, 127, 154), "R3P2": (355, 8, 176, 214),
       "R3P2DC": (444, 17, 224, 339), "R3P3DC": (490, 19, 244, 402), "R5": (347, 11, 163, 207)}
T47 = {"R": (3, 1, 4, 9), "RDC": (35, 3, 5, 167), "R2DC": (248, 5, 38, 229), "R3P2": (130, 7, 43, 321),
       "R3P2DC": (400, 11, 58, 449), "R3P3DC": (421, 13, 76, 527), "R5": (127, 7, 41, 310)}
T51 = {"R": 0, "RDC": 0, "R2DC": 0, "R3P2": 0, "R3P2DC": 2, "R3P3DC": 11, "R5": 8}
T52 = {"R": 8, "RDC": 8, "R2DC": 0, "R3P2": 0, "R3P2DC": 2, "R3P3DC": 20, "R5": 0}
T61 = {"R": (0.226, 11.839, 12.398, 8.585), "RDC": (0.233, 11.778, 12.395, 8.593),
       "R2DC": (0.218, 3.605, 7.364, 0.836), "R3P2": (0.225, 3.633, 7.472, 0.755),
       "R3P2DC": (0.213, 3.618, 7.500, 0.712), "R3P3DC": (0.241, 3.633, 7.646, 0.743),
       "R5": (0.217, 3.625, 7.463, 0.751)}
GAINS4 = ("conic", "zero-order", "first-order", "sine")


def f(v, nd=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if abs(v) >= 1000:
        return f"{v:.3g}"
    return f"{v:.{nd}g}" if abs(v) < 0.001 else f"{v:.{nd}f}".rstrip("0").rstrip(".") if nd > 4 else f"{v:.{nd}f}"


def g3(v):
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.3g}"


# ---------------------------------------------------------------- tables
def table_h1(s, measure, thesis, nd):
    opts = [o for o in reproduce.OPTIMIZERS if any(o in s.get(m, {}) for m in MODELS)]
    hdr = "| Model | " + " | ".join(f"{OPT_SHORT[o]} error | {OPT_SHORT[o]} sens." for o in opts) + " |"
    sep = "|---|" + "---|---|" * len(opts)
    rows = [hdr, sep]
    for m in MODELS:
        if m not in s:
            continue
        cells = []
        for i, o in enumerate(opts):
            c = s[m].get(o)
            if c is None:
                cells += ["-", "-"]
                continue
            if o in reproduce.THESIS_OPTIMIZERS:
                te, ts = thesis[m][reproduce.THESIS_OPTIMIZERS.index(o)]
                cells += [f"{c['ave_error']:.{nd}f} ({te})", f"{g3(c['sensitivity'])} ({ts})"]
            else:
                cells += [f"{c['ave_error']:.{nd}f}", g3(c["sensitivity"])]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table_h1_extra(s):
    opts = [o for o in reproduce.OPTIMIZERS if any(o in s.get(m, {}) for m in MODELS)]
    hdr = "| Model | " + " | ".join(f"{OPT_SHORT[o]} sens. (px) | {OPT_SHORT[o]} not conv. | {OPT_SHORT[o]} median it." for o in opts) + " |"
    rows = [hdr, "|---|" + "---|---|---|" * len(opts)]
    for m in MODELS:
        if m not in s:
            continue
        cells = []
        for o in opts:
            c = s[m].get(o)
            cells += ["-", "-", "-"] if c is None else [g3(c["sensitivity_px"]), f"{c['not_converged']}/{c['fits']}",
                                                      f"{c['median_iterations']:.0f}"]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table_time(s, thesis):
    opts = [o for o in reproduce.OPTIMIZERS if any(o in s.get(m, {}) for m in MODELS)]
    hdr = "| Model | " + " | ".join(f"{OPT_SHORT[o]}" for o in opts) + " | Total |"
    rows = [hdr, "|---|" + "---|" * (len(opts) + 1)]
    for m in MODELS:
        if m not in s:
            continue
        cells, tot, ttot = [], 0.0, 0
        for i, o in enumerate(opts):
            c = s[m].get(o)
            if c is None:
                cells.append("-")
                continue
            tot += c["time_s"]
            if o in reproduce.THESIS_OPTIMIZERS:
                tt = thesis[m][reproduce.THESIS_OPTIMIZERS.index(o)]
                ttot += tt
                cells.append(f"{c['time_s']:.0f} s; {c['time_per_fit_s']:.2f} s/fit ({tt / 160:.2f})")
            else:
                cells.append(f"{c['time_s']:.0f} s; {c['time_per_fit_s']:.2f} s/fit")
        rows.append(f"| {m} | " + " | ".join(cells) + f" | {tot:.0f} s ({ttot} s / 160 fits) |")
    return "\n".join(rows)


def table_h2(s2):
    kinds = [("thesis_own", "thesis-style, own form"), ("thesis_R3P2", "thesis-style, R3P2"),
             ("unbend_own", "unbend linear, own form (fit framing)"), ("unbend_R3P2", "unbend linear, R3P2 (fit framing)"),
             ("unbend_R3P2_same", "unbend linear, R3P2 (same framing)")]
    rows = ["| Model | Inverse | pairs RMS | pairs max | frame(fit) RMS | frame(fit) max | frame(same) RMS | frame(same) max |",
            "|---|---|---|---|---|---|---|---|"]
    for m in MODELS:
        if m not in s2:
            continue
        for k, label in kinds:
            c = s2[m].get(k, {})
            rows.append(f"| {m} | {label} | " + " | ".join(g3(c.get(q)) for q in reproduce.H2_STATS) + " |")
    return "\n".join(rows)


def table_51(s2, n_cam):
    rows = ["| | " + " | ".join(MODELS) + " |", "|---|" + "---|" * len(MODELS)]
    for k, t, label in (("thesis_own", T51, "own form (Table 5.1)"), ("thesis_R3P2", T52, "R3P2 (Table 5.2)")):
        cells = []
        for m in MODELS:
            c = s2.get(m, {}).get(k)
            cells.append("-" if c is None else f"{c['not_converged']:.0f}/{n_cam} ({t[m]}/32)")
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table_61(s3):
    rows = ["| Model | " + " | ".join(GAINS4) + " |", "|---|" + "---|" * 4]
    for m in MODELS:
        if m not in s3:
            continue
        cells = [f"{g3(s3[m].get(g, {}).get('skewness_deg'))} ({T61[m][i]})" for i, g in enumerate(GAINS4)]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _pct(v):
    return "-" if v is None or not math.isfinite(v) else f"{v:+.2f} %"


def table_imp(s3):
    rows = ["| Model | unity RMS (px) | " + " | ".join(f"{g} A | {g} B" for g in GAINS4) + " |",
            "|---|---|" + "---|---|" * 4]
    for m in MODELS:
        if m not in s3:
            continue
        cells = [g3(s3[m]["none"]["rms_px"])]
        for g in GAINS4:
            c = s3[m].get(g)
            cells += ["-", "-"] if c is None else [_pct(c['improvement_pct'].get(d)) for d in ("A", "B")]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table_apriori(sa):
    rows = ["| | design A (cameras 1-8 in the thesis) | design B (9-32) | all |", "|---|---|---|---|"]
    for q, lab, t in (("rms_px", "RMS straightness, px (Table 3.1)", T34["rms"]),
                      ("gradient", "sum of gradient differences (Table 3.2)", T34["gradient"])):
        rows.append(f"| {lab}: mean [min, max] | " + " | ".join(
            f"{sa[d][q]['mean']:.3f} [{sa[d][q]['min']:.3f}, {sa[d][q]['max']:.3f}] (thesis {t[d]})" if d in sa else "-"
            for d in ("A", "B", "all")) + " |")
    rows.append("| points per camera, mean | " + " | ".join(
        f"{sa[d]['points']['mean']:.0f}" if d in sa else "-" for d in ("A", "B", "all")) + " |")
    rows.append("| correction at the top-right corner, px | " + " | ".join(
        f"{sa[d]['corner_correction_px']['mean']:.1f}" if d in sa else "-" for d in ("A", "B", "all")) + " (thesis: 73 px, camera 1) |")
    return "\n".join(rows)


# ---------------------------------------------------------------- plots
def _save(fig, img_dir, name):
    p = os.path.join(img_dir, name)
    fig.tight_layout()
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return "img/" + name


def plot_jig(data, img_dir):
    cfg = data["config"]
    cams = reproduce
    reproduce._init(cfg)
    cam = reproduce.camera(1)
    fig, ax = plt.subplots(figsize=(7, 5.4))
    colours = {"red": "tab:red", "green": "tab:green", "blue": "tab:blue", "black": "k"}
    for p in synth.POSITIONS:
        for l in cam.lines[p]:
            ax.plot(l[:, 0], l[:, 1], ".", ms=2, color=colours[p])
    ax.plot([0, synth.W - 1, synth.W - 1, 0, 0], [0, 0, synth.H - 1, synth.H - 1, 0], color="purple")
    ax.set_xlim(-20, synth.W + 20)
    ax.set_ylim(synth.H + 20, -20)
    ax.set_aspect("equal")
    ax.set_title("Synthetic jig, camera 1 (design A), four positions (cf. Figure 3.1)")
    return _save(fig, img_dir, "thesis_jig.png")


def plot_h1(s, measure, img_dir, ylabel):
    opts = [o for o in reproduce.OPTIMIZERS if any(o in s.get(m, {}) for m in MODELS)]
    ms = [m for m in MODELS if m in s]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    w = 0.8 / len(opts)
    for i, o in enumerate(opts):
        e = [s[m].get(o, {}).get("ave_error", np.nan) for m in ms]
        se = [s[m].get(o, {}).get("sensitivity", np.nan) for m in ms]
        x = np.arange(len(ms)) + i * w
        axs[0].bar(x, e, w, label=OPT_SHORT[o])
        axs[1].bar(x, se, w, label=OPT_SHORT[o])
    for ax in axs:
        ax.set_xticks(np.arange(len(ms)) + 0.4 - w / 2)
        ax.set_xticklabels(ms)
        ax.set_yscale("log")
    axs[0].set_ylabel(ylabel)
    axs[0].set_title(f"Average error ({measure}; cf. Figure {'4.1' if measure == 'rms' else '4.3'})")
    axs[1].set_ylabel("mean parameter std over the 5 fits (Table 4.3 units)")
    axs[1].set_title(f"Sensitivity (cf. Figure {'4.2' if measure == 'rms' else '4.4'})")
    axs[0].legend(fontsize=8)
    return _save(fig, img_dir, f"thesis_h1_{measure}.png")


def plot_h2(data, img_dir):
    rows = data["h2"]
    cams = sorted({r["camera"] for r in rows})
    fig, axs = plt.subplots(2, 2, figsize=(12, 8))
    for m in MODELS:
        rr = sorted([r for r in rows if r["model"] == m], key=lambda r: r["camera"])
        if not rr:
            continue
        c = [r["camera"] for r in rr]
        axs[0, 0].plot(c, [r["thesis_own"]["pairs_rms_px"] for r in rr], "o-", label=m)
        axs[0, 1].plot(c, [r["thesis_R3P2"]["pairs_rms_px"] for r in rr], "o-", label=m)
    axs[0, 0].set_title("Thesis-style inverse, own form: RMS on the pairs (cf. Figure 5.1)")
    axs[0, 1].set_title("Thesis-style inverse, R3P2: RMS on the pairs (cf. Figure 5.3)")
    for ax in axs[0]:
        ax.set_yscale("log")
        ax.set_xlabel("camera")
        ax.set_ylabel("RMS error, px")
        ax.set_xticks(cams)
        ax.legend(fontsize=7)
    s2 = data["summary"]["h2"]
    ms = [m for m in MODELS if m in s2]
    x = np.arange(len(ms))
    w = 0.2
    for i, (k, lab) in enumerate((("thesis_own", "thesis-style own"), ("thesis_R3P2", "thesis-style R3P2"),
                                  ("unbend_R3P2", "unbend R3P2 (fit)"), ("unbend_R3P2_same", "unbend R3P2 (same)"))):
        q = "pairs_rms_px" if k.startswith("thesis") else ("same_rms_px" if k.endswith("same") else "fit_rms_px")
        axs[1, 0].bar(x + i * w, [s2[m][k][q] for m in ms], w, label=f"{lab}: {q.replace('_px', '')}")
    axs[1, 0].axhline(0.42, color="grey", ls="--")
    axs[1, 0].axhline(0.32, color="grey", ls=":")
    axs[1, 0].axhline(0.013, color="red", ls="-.", label="thesis R3P2 headline 0.013")
    axs[1, 0].set_yscale("log")
    axs[1, 0].set_xticks(x + 1.5 * w)
    axs[1, 0].set_xticklabels(ms)
    axs[1, 0].set_title("Average RMS inverse error (cf. Figure 5.2; 0.42 / 0.32 = [31])")
    axs[1, 0].legend(fontsize=7)
    imp = [100 * (s2[m]["thesis_own"]["pairs_rms_px"] - s2[m]["thesis_R3P2"]["pairs_rms_px"])
           / s2[m]["thesis_own"]["pairs_rms_px"] for m in ms]
    axs[1, 1].bar(x, imp)
    axs[1, 1].set_xticks(x)
    axs[1, 1].set_xticklabels(ms)
    axs[1, 1].set_ylabel("% lower RMS on the pairs")
    axs[1, 1].set_title("Improvement using R3P2 instead of the own form (cf. Figure 5.4)")
    return _save(fig, img_dir, "thesis_h2.png")


def plot_h3(s3, img_dir, name, title):
    ms = [m for m in MODELS if m in s3]
    if not ms:
        return None
    fig, axs = plt.subplots(1, len(ms), figsize=(2.6 * len(ms) + 1, 4), sharey=False, squeeze=False)
    for ax, m in zip(axs[0], ms):
        data, labels = [], []
        for g in GAINS4:
            c = s3[m].get(g)
            if c is None:
                continue
            for d in ("A", "B"):
                data.append(c["improvement_all"].get(d, []) or [np.nan])
                labels.append(f"{g[:5]} {d}")
        ax.boxplot(data, whis=(0, 100))
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels(labels, rotation=90, fontsize=7)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_title(m)
    axs[0][0].set_ylabel("improvement over unity gain, %")
    fig.suptitle(title)
    return _save(fig, img_dir, name)


def plot_h3_avg(s3, img_dir):
    ms = [m for m in MODELS if m in s3]
    fig, ax = plt.subplots(figsize=(8, 4))
    w = 0.2
    for i, g in enumerate(GAINS4):
        v = [np.nanmean(sum((s3[m][g]["improvement_all"][d] for d in ("A", "B")), [])) if g in s3[m] else np.nan
             for m in ms]
        ax.bar(np.arange(len(ms)) + i * w, v, w, label=g)
    ax.set_xticks(np.arange(len(ms)) + 1.5 * w)
    ax.set_xticklabels(ms)
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_ylabel("mean improvement over unity gain, %")
    ax.set_title("Average improvement of each angular gain (cf. Figure 6.16)")
    ax.legend(fontsize=8)
    return _save(fig, img_dir, "thesis_h3_avg.png")


# ---------------------------------------------------------------- report
def main(path):
    with open(path) as fh:
        data = json.load(fh)
    if "summary" not in data:
        data["summary"] = reproduce.summarise(data)
    s = data["summary"]
    cfg = data["config"]
    docs = os.path.join(ROOT, "docs")
    img = os.path.join(docs, "img")
    os.makedirs(img, exist_ok=True)
    mach = data["machine"]
    n_a, n_b = cfg["cameras"]
    n_cam = n_a + n_b
    pics = {"jig": plot_jig(data, img)}
    for meas in ("rms", "gradient"):
        if meas in s["h1"]:
            pics[meas] = plot_h1(s["h1"][meas], meas, img, "RMS straightness, px" if meas == "rms" else "sum of gradient differences")
    if data["h2"]:
        pics["h2"] = plot_h2(data, img)
    if data["h3"]:
        pics["h3"] = plot_h3(s["h3"], img, "thesis_h3_box.png",
                             f"Improvement over unity gain, {cfg.get('h3_optimizer', 'leapfrog')} (cf. Figures 6.8-6.14)")
        pics["h3avg"] = plot_h3_avg(s["h3"], img)
    if data.get("h3lf"):
        pics["h3lf"] = plot_h3(s["h3lf"], img, "thesis_h3lf_box.png", "Improvement over unity gain, leap-frog (§6.2 criteria)")
    reading_p = os.path.join(HERE, "reading.md")
    reading = open(reading_p).read() if os.path.exists(reading_p) else "(reading not written yet)\n"
    phase = data.get("phase_wall_s", {})
    L = []
    L.append("# Reproducing the thesis' experiments on a synthetic jig\n")
    L.append("J.P. de Villiers, *Correction of radially asymmetric lens distortion with a closed form "
             "solution and inverse function*, 2007 (`shared/seed/000_ffe863ff7b37e84b.txt`): "
             "§3.1-3.3, ch. 4 (Tables 4.2-4.7), ch. 5 (Tables 5.1-5.2, Figures 5.1-5.4), "
             "ch. 6 (Table 6.1, Eq 6-8). Code: `bench/thesis/` (method: `bench/thesis/README.md`); "
             f"raw results: `{os.path.relpath(path, ROOT)}`.\n")
    L.append("Every figure names its statistic and domain. Numbers in parentheses are the thesis'. "
             "Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of the top-left pixel.\n")
    L.append("## Reading\n")
    L.append(reading)
    L.append("\n## Run\n")
    L.append(f"* machine: {mach['nproc']} CPUs, {mach['cpu']}; Python {mach['python']}, NumPy {mach['numpy']}, "
             f"SciPy {mach['scipy']}; {mach['platform']}")
    L.append(f"* load average at start {mach.get('loadavg_at_start')}, at end {mach.get('loadavg_at_end')} "
             "(the machine was shared with other jobs: the times below are wall-clock on a loaded machine "
             "and are comparable between cells only roughly)")
    L.append(f"* wall time: {data.get('total_wall_s', float('nan')):.0f} s in total; per phase "
             + ", ".join(f"{k} {v:.0f} s" for k, v in phase.items()) + f"; {cfg.get('workers', 2)} worker processes")
    L.append(f"* complete: {data.get('complete')}")
    L.append("* command: see `bench/thesis/README.md`\n")
    L.append("### What was scaled down\n")
    mi = cfg.get("max_iter", {})
    L.append(f"* cameras: {n_a} of design A + {n_b} of design B = {n_cam} (thesis: 8 + 24 = 32)")
    L.append(f"* Hypothesis 1 iteration caps: " + (", ".join(f"{k} {v}" for k, v in mi.items()) or "none")
             + " (thesis: 1000 for every method); everything else as §4.2 (min step 1e-12, gradient norm 1e-6, "
             "central differences 1e-8, Table 4.3 scaling, no-distortion start)")
    gc = cfg.get("gradient_cameras")
    L.append(f"* gradient measure (Tables 4.6/4.7): cameras {gc if gc else 'all'}")
    L.append(f"* Hypothesis 2: leap-frog inverse with §5.3 criteria, max {cfg.get('inverse_max_iter')} iterations (thesis 10000)")
    lf = cfg.get("h3lf")
    L.append(f"* Hypothesis 3: all models x 5 gains with **{cfg.get('h3_optimizer', 'leapfrog')}** (§6.2 "
             "criteria otherwise); leap-frog with §6.2 criteria"
             + (f" capped at {cfg.get('h3_max_iter')} iterations only on cameras {lf['cameras']}, models {lf['models']}" if lf else "")
             + " (thesis: leap-frog, 10000 iterations, all 32 cameras)\n")
    L.append("## Set-up (§3.1, §3.2)\n")
    su = data["setup"]
    L.append(f"Camera 667 x 502 px, 78° horizontal FOV. Lens designs (projection `r_d = f (θ + a3 θ³ + a5 θ⁵)`, "
             f"f from the 78° HFOV; the nominal forward model is the K1..K4 radial polynomial fitted to it):\n")
    for d, v in su.items():
        L.append(f"* design {d}: {v['projection']}, f = {v['f_px']:.1f} px, nominal K = "
                 + ", ".join(f"{k:.3e}" for k in v["nominal_K"]) + f"; correction at the top-right corner {v['corner_correction_px']:.1f} px")
    L.append("\nPer camera (seeded): K_i x (1 + N(0, 2 %)), P1, P2 ~ N(0, 3e-7 px⁻¹) (about 0.15 px at the corner), "
             "centre offset N(0, 4 px) per axis, a conic angular gain (Eq 6-3) b ~ U(0.985, 0.997), α ~ U(0, π). "
             f"Centroid noise: Gaussian, **{data['noise_px']} px per coordinate**. No fitted model is the truth "
             "(none has K4 + tangential + centre + gain).\n")
    L.append("Jig: 504 points on six concentric squares (constant density per length), four positions, one per "
             "quadrant (red top-left, green bottom-left, blue top-right, black bottom-right), "
             "points outside the frame dropped. Data combinations (§4.2): red+blue, red+black, green+blue, "
             "green+black, all four.\n")
    L.append(f"![jig]({pics['jig']})\n")
    L.append("A-priori distortion of the raw lines (all four positions; statistic: RMS of the perpendicular "
             "distances from each line's TLS line, and Eq 3-3 sum over all lines):\n")
    L.append(table_apriori(s["apriori"]) + "\n")
    L.append("## Hypothesis 1: robustness of the parameter estimation (Tables 4.4-4.7)\n")
    L.append("Error: the optimiser's final value of its measure on the fit's own data, averaged over cameras x "
             "5 combinations (RMS: px, length-normalised TLS perpendicular distance; gradient: Eq 3-3 sum, "
             "dimensionless). Sensitivity: each parameter's standard deviation (ddof 1) over the five fits of a "
             "camera, in Table 4.3 scaled units, averaged over parameters, then cameras (as §4.3). "
             "LM: the thesis' scalar mode (numerical Hessian, Eq 2-5). LS: `scipy.optimize.least_squares` "
             "(trf) on the residual vector -- for the gradient measure it minimises the sum of *squared* "
             "gradient differences, so its error there is not its own objective.\n")
    for meas, t, nd, tn in (("rms", T44, 4, "4.4"), ("gradient", T46, 3, "4.6")):
        if meas not in s["h1"]:
            continue
        L.append(f"### Table {tn} ({meas} measure): average error and sensitivity\n")
        L.append(table_h1(s["h1"][meas], meas, t, nd) + "\n")
        L.append(f"Sensitivity in pixel units (one unit moves a point at the half-diagonal by 1 px), "
                 f"non-converged fits and median iterations ({meas}):\n")
        L.append(table_h1_extra(s["h1"][meas]) + "\n")
        L.append(f"### Table {'4.5' if meas == 'rms' else '4.7'} ({meas}): time\n")
        L.append("Ours: total seconds for all our fits of the cell, and seconds per fit; "
                 "in parentheses the thesis' seconds per fit (its total / 160 fits).\n")
        L.append(table_time(s["h1"][meas], T45 if meas == "rms" else T47) + "\n")
        L.append(f"![h1 {meas}]({pics[meas]})\n")
    lm_p = os.path.join(ROOT, "bench", "results", "thesis_lm_hessian_step.json")
    if os.path.exists(lm_p):
        lm = json.load(open(lm_p))
        L.append("### Side check: LM with the thesis' 1e-8 step for its Hessian\n")
        L.append("`bench/thesis/lm_hessian_step.py`: LM (scalar mode) on all four positions, max 60 "
                 "iterations, Hessian central-difference step 1e-4 (unbend's default) against 1e-8 "
                 "(the thesis' gradient step, §4.2). Final RMS straightness, px:\n")
        L.append("| camera | model | step 1e-4 | step 1e-8 |\n|---|---|---|---|")
        for c in sorted({r["camera"] for r in lm}):
            for m in [x for x in MODELS if any(r["model"] == x for r in lm)]:
                v = {r["hess_delta"]: r for r in lm if r["camera"] == c and r["model"] == m}
                L.append(f"| {c} | {m} | " + " | ".join(
                    f"{v[h]['fun']:.4f} ({v[h]['iterations']} it.)" if h in v else "-" for h in (1e-4, 1e-8)) + " |")
        L.append("")
    if data["h2"]:
        L.append("## Hypothesis 2: the inverse as a Brown model (ch. 5)\n")
        L.append("Data: per camera and model, the best of the four thesis optimisers (lowest RMS on all "
                 "four positions, rms measure) gives the forward model F and the calibration pairs "
                 "(F(x_d), x_d), ~2000 per camera. Inverses: *thesis-style* = leap-frog on Eq 5-1 over the "
                 "pairs only, §5.3 criteria, from no distortion, in the model's own form (DC: own free "
                 "centre) and as R3P2; *unbend* = `fit_inverse` (linear least squares over a 256x256 grid of "
                 "the output frame + the pairs inside it, centre kept; own form without DC). "
                 "Errors: Euclidean distance in source px, RMS and max, (a) on the pairs (the thesis' "
                 "domain), (b) over every pixel of the output frame whose exact source position "
                 "(Newton inverse of F) lies in the source frame, for `fit` framing (the whole source "
                 "visible: the region the pairs cover) and `same` framing (output pixel = undistorted "
                 "position: unbend's default).\n")
        hl = s.get("h2_headline", {})
        if hl:
            t = hl["thesis_own"]
            u = hl["unbend_R3P2_same"]
            uf = hl["unbend_own"]
            L.append(f"**Headline (R3P2 forward, R3P2 inverse, mean over {n_cam} cameras):** thesis-style "
                     f"RMS on the pairs **{g3(t['pairs_rms_px'])} px** (thesis: 0.013 px RMS), max "
                     f"{g3(t['pairs_max_px'])} px; over every pixel of the `fit` frame RMS {g3(t['fit_rms_px'])} px, "
                     f"max {g3(t['fit_max_px'])} px; `same` frame RMS {g3(t['same_rms_px'])}, max {g3(t['same_max_px'])} px. "
                     f"unbend's linear fit: `fit` frame RMS {g3(uf['fit_rms_px'])}, max {g3(uf['fit_max_px'])} px; "
                     f"`same` frame (fitted for it) RMS {g3(u['same_rms_px'])}, max {g3(u['same_max_px'])} px.\n")
        L.append("Per design (R3P2 forward, R3P2 inverse; mean over the design's cameras):\n")
        L.append("| design | inverse | pairs RMS | pairs max | frame(fit) RMS | frame(fit) max | frame(same) RMS | frame(same) max |")
        L.append("|---|---|---|---|---|---|---|---|")
        for d in ("A", "B"):
            rr = [r for r in data["h2"] if r["model"] == "R3P2" and r["design"] == d]
            if not rr:
                continue
            for k, lab in (("thesis_own", "thesis-style"), ("unbend_own", "unbend (fit framing)"),
                           ("unbend_R3P2_same", "unbend (same framing)")):
                L.append(f"| {d} ({len(rr)} cameras) | {lab} | " + " | ".join(
                    g3(float(np.nanmean([r[k].get(q, np.nan) for r in rr]))) for q in reproduce.H2_STATS) + " |")
        L.append("\nAll models (mean over cameras):\n")
        L.append(table_h2(s["h2"]) + "\n")
        L.append(f"Tables 5.1 / 5.2: thesis-style inverse fits that did not converge within "
                 f"{cfg.get('inverse_max_iter')} iterations (ours of {n_cam} cameras; thesis of 32 at 10000):\n")
        L.append(table_51(s["h2"], n_cam) + "\n")
        L.append(f"![h2]({pics['h2']})\n")
    if data["h3"]:
        L.append("## Hypothesis 3: angular gains (ch. 6, Table 6.1)\n")
        L.append(f"All four positions, rms measure, per camera and model five fits (unity, conic, zero-order, "
                 f"first-order, sine gain) with {cfg.get('h3_optimizer', 'leapfrog')}, §6.2 criteria "
                 "(Criteria.thesis_6_2: gradient norm sqrt(n) 1e-6, step 1e-8, max step 0.1), from no "
                 "distortion and unity gain. Improvement: (RMS_unity - RMS_gain) / RMS_unity, per design "
                 "(mean). Skewness: Eq 6-8, the largest angle between a line corrected with the gain and "
                 "the same line corrected with the unity-gain fit, over all lines, degrees, averaged over cameras.\n")
        L.append("### Table 6.1: average skewness, degrees\n")
        L.append(table_61(s["h3"]) + "\n")
        L.append("### Improvement over unity gain (Figures 6.8-6.16), mean per design\n")
        L.append(table_imp(s["h3"]) + "\n")
        L.append(f"![h3]({pics['h3']})\n\n![h3 avg]({pics['h3avg']})\n")
        if data.get("h3lf"):
            L.append("### The same with leap-frog (§6.2 criteria), subset\n")
            L.append(table_61(s["h3lf"]) + "\n\n" + table_imp(s["h3lf"]) + "\n")
            L.append(f"![h3lf]({pics['h3lf']})\n")
    out = os.path.join(docs, "thesis-reproduction.md")
    with open(out, "w") as fh:
        fh.write("\n".join(L))
    print("wrote", out)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "bench", "results", "thesis_full.json"))

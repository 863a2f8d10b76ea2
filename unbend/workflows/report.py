"""A one-page report figure of a calibration (``unbend inspect CAL.json --plot report.png``).

Four axes in three panels:

1. **distortion field** over the source frame: the magnitude of the forward
   model's displacement ``|forward(x) - x|`` (px) as a colour map with
   labelled contours, a sparse quiver of the displacement (arrows scaled to
   the grid, the longest value is stated), and the distortion centre;
2. **straightness** before/after, one point per calibration line (per-line
   RMS perpendicular distance, source px, from ``fit.straightness.<part>.
   per_line_before/per_line_after``); a file without per-line data says so
   and shows the overall figures it has;
3. **inverse error** over the output frame: the Euclidean distance (source
   px) between the closed-form inverse and the exact float64 Newton inverse
   of the forward model, at every pixel (every ``stride``-th pixel along x
   and y for frames over :data:`MAX_FULL_PIXELS`, stated on the figure), as
   log-scale heat maps with RMS and max printed on them: the closed form
   alone, and with the Newton refinement steps the engine's ``refine="auto"``
   would choose (the fewest of 0..2 whose max error is at most
   :data:`~unbend.host.engine.REFINE_TOLERANCE_PX`, estimated here in
   float64; the engine re-measures its float32 kernel when it compiles).
   When the closed form alone is enough, the second map shows one step,
   labelled as not used.  A footer lists RMS and max for 0, 1 and 2 steps.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV); image axes are drawn with y downwards.

matplotlib is optional (``pip install 'unbend[plot]'``) and imported only
here, with the Agg canvas (no GUI, no pyplot global state).  The figure is
written atomically: a temporary file in the destination directory, then
:func:`os.replace`; nothing else is written.  The format follows the file's
suffix (``.png``, ``.pdf``, ``.svg``, ... whatever matplotlib supports; no
suffix: PNG).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import UnbendError

__all__ = ["write_report", "inverse_error_maps", "MAX_FULL_PIXELS"]

#: frames up to this many output pixels get every pixel checked; larger ones a stride
MAX_FULL_PIXELS = 1_100_000
_MISSING = "--plot needs matplotlib: pip install 'unbend[plot]'"


#: inverse-error entries (0, 1, ... Newton steps) per line of the report's footer
FOOTER_PER_LINE = 3


def _matplotlib():
    """``(Figure, FigureCanvasAgg)``, or the clear error when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401  (first: a None entry in sys.modules must stop us here)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise UnbendError(_MISSING) from None
    return Figure, FigureCanvasAgg


def _engine_policy():
    """``(tolerance_px, max_refine)`` of the engine's ``refine="auto"``."""
    try:
        from ..host.engine import MAX_REFINE, REFINE_TOLERANCE_PX
        return float(REFINE_TOLERANCE_PX), int(MAX_REFINE)
    except Exception:  # pragma: no cover - the engine module is optional here
        return 0.01, 2


# ------------------------------------------------------------------ numbers
def _stats(e: np.ndarray) -> dict:
    v = e[np.isfinite(e)]
    if v.size == 0:
        return {"rms_px": float("nan"), "max_px": float("nan"), "pixels": 0}
    return {"rms_px": float(np.sqrt(np.mean(v * v))), "max_px": float(v.max()), "pixels": int(v.size)}


def inverse_error_maps(forward, inverse, image_size, scale: float = 1.0, stride: int | None = None,
                       max_refine: int = 2) -> dict:
    """Per-pixel source-position error of ``inverse`` (+ 0..``max_refine`` Newton steps).

    Against the exact float64 Newton inverse of ``forward``, at every
    ``stride``-th output pixel (default: 1 up to :data:`MAX_FULL_PIXELS`
    pixels).  Pixels where the exact inverse does not converge are NaN.
    Returns ``{"stride", "maps": [e0, e1, ...], "stats": [{rms_px, max_px,
    pixels}, ...], "unconverged", "shape"}``.
    """
    from ..calib.inverse import refine_newton
    from ..calib.reference import frame_stride, invert, output_positions

    w, h = int(image_size[0]), int(image_size[1])
    if stride is None:
        stride = frame_stride((w, h), MAX_FULL_PIXELS)
    px, py = output_positions((w, h), forward.centre, scale)
    px = np.ascontiguousarray(px[::stride, ::stride])
    py = np.ascontiguousarray(py[::stride, ::stride])
    ref = invert(forward, px, py)
    ok = ref.converged
    x, y = inverse.apply(px, py)
    maps, stats = [], []
    for k in range(max_refine + 1):
        if k:
            with np.errstate(all="ignore"):
                x, y = refine_newton(forward, px, py, x, y, 1)
        with np.errstate(invalid="ignore"):
            e = np.hypot(x - ref.x, y - ref.y)
        e = np.where(ok & np.isfinite(e), e, np.nan)
        maps.append(e)
        stats.append(_stats(e))
    return {"stride": int(stride), "maps": maps, "stats": stats,
            "unconverged": int(ok.size - np.count_nonzero(ok)),
            "shape": px.shape}


def _engine_choice(stats, tol: float, max_refine: int) -> int:
    for k, s in enumerate(stats):
        if s["max_px"] <= tol:
            return k
    return max_refine


def _per_line(fit: dict):
    """``[(part, before, after)]`` with per-line arrays, and ``[(part, before_rms, after_rms)]``."""
    st = fit.get("straightness") if isinstance(fit, dict) else None
    per, overall = [], []
    if not isinstance(st, dict):
        return per, overall
    for part, v in st.items():
        if not isinstance(v, dict):
            continue
        try:
            overall.append((str(part), float(v["before"]["rms_px"]), float(v["after"]["rms_px"])))
        except (KeyError, TypeError, ValueError):
            pass
        b, a = v.get("per_line_before"), v.get("per_line_after")
        if b is None or a is None:
            continue
        try:
            b = np.asarray(b, dtype=np.float64).ravel()
            a = np.asarray(a, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            continue
        if b.size and b.size == a.size and np.isfinite(b).all() and np.isfinite(a).all():
            per.append((str(part), b, a))
    return per, overall


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    if v == 0:
        return "0"
    if 1e-3 <= abs(v) < 1e4:
        return f"{v:.4g}"
    return f"{v:.2e}"


def _name(m) -> str:
    kind = getattr(m, "kind", "brown")
    if kind in ("kannala-brandt", "division"):
        # the fisheye families (unbend.calib.fisheye): a forward model has a gain,
        # the closed-form inverse (FisheyeInverse) has none
        fam = "KB" if kind == "kannala-brandt" else "D"
        if not hasattr(m, "gain"):
            return kind
        return fam + str(len(m.coeffs)) + ("P2" if m.tangential else "") + \
            ("" if m.gain.kind == "none" else f" + {m.gain.kind} gain")
    if not any(m.radial) and not any(m.tangential) and m.gain.kind == "none":
        return "identity"
    n = max(len(m.radial), 1)
    return "R" + (str(n) if n != 1 else "") + (f"P{len(m.tangential)}" if m.tangential else "") + \
        ("" if m.gain.kind == "none" else f" + {m.gain.kind} gain")


# ------------------------------------------------------------------ panels
_BOX = dict(boxstyle="round,pad=0.35", facecolor="white", edgecolor="0.6", alpha=0.9)


def _frame_axes(ax, w, h, title):
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # y down, as images
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(title, fontsize=11)


def _panel_field(fig, ax, cal):
    w, h = cal.image_size
    f = cal.forward
    nx = int(min(w, 241))
    ny = int(min(h, max(2, round(nx * h / max(w, 1)))))
    xs = np.linspace(0.0, w - 1.0, nx)
    ys = np.linspace(0.0, h - 1.0, ny)
    X, Y = np.meshgrid(xs, ys)
    dx, dy = f.displacement(X, Y)
    mag = np.hypot(dx, dy)
    top = float(mag.max()) if mag.size else 0.0
    im = ax.imshow(mag, extent=(-0.5, w - 0.5, h - 0.5, -0.5), origin="upper", cmap="viridis",
                   interpolation="bilinear", vmin=0.0, vmax=top if top > 0 else 1.0)
    cb = fig.colorbar(im, cax=_cax(ax))
    cb.set_label("|displacement| (px)")
    if top > 0 and nx >= 2 and ny >= 2:
        cs = ax.contour(X, Y, mag, levels=8, colors="white", linewidths=0.7, alpha=0.8)
        ax.clabel(cs, fontsize=7, fmt=lambda v: _fmt(v))
        qn = 15  # arrows along the longer side
        nqx = max(1, round(qn * w / max(w, h)))
        nqy = max(1, round(qn * h / max(w, h)))
        qx = np.linspace(0.0, w - 1.0, nqx + 2)[1:-1]
        qy = np.linspace(0.0, h - 1.0, nqy + 2)[1:-1]
        QX, QY = np.meshgrid(qx, qy)
        ux, uy = f.displacement(QX, QY)
        longest = float(np.hypot(ux, uy).max())
        if longest > 0:
            spacing = min((w - 1.0) / (nqx + 1), (h - 1.0) / (nqy + 1))
            # arrows drawn in data units, the longest 0.9 grid spacings long (not to scale)
            k = 0.9 * spacing / longest
            ax.quiver(QX, QY, ux * k, uy * k, angles="xy", scale_units="xy", scale=1.0,
                      color="white", edgecolor="black", linewidth=0.4, width=0.004)
            _note(ax, w, h, "arrows: the correction, not to scale\n"
                            f"(longest {_fmt(longest)} px, drawn x{_fmt(k)})", fontsize=8, corner="bottom")
    elif top == 0:
        ax.text(0.5, 0.9, "no distortion: the forward model is the identity",
                transform=ax.transAxes, ha="center", va="top", fontsize=9, bbox=_BOX)
    cx, cy = f.centre
    ax.plot([cx], [cy], marker="+", color="red", markersize=16, markeredgewidth=2.2, zorder=5)
    ax.plot([cx], [cy], marker="o", color="red", markersize=5, zorder=5)
    ax.annotate(f"centre ({cx:.1f}, {cy:.1f})", (cx, cy), xytext=(8, -10), textcoords="offset points",
                color="red", fontsize=8, fontweight="bold", bbox=_BOX)
    _frame_axes(ax, w, h, f"(1) distortion field: forward model {_name(f)}\n"
                          f"|forward(x) - x| over the source frame, max {_fmt(top)} px")


def _panel_straightness(ax, cal):
    per, overall = _per_line(cal.fit)
    ax.set_title("(2) straightness of the calibration lines, before / after\n"
                 "per-line RMS distance from the best straight line (source px)", fontsize=11)
    if not per:
        msg = "this calibration file has no per-line straightness data"
        if overall:
            labels, vals, colours = [], [], []
            for part, b, a in overall:
                labels += [f"{part}\nbefore", f"{part}\nafter"]
                vals += [b, a]
                colours += ["tab:orange", "tab:blue"]
            bars = ax.bar(range(len(vals)), vals, color=colours)
            ax.set_ylim(0, 1.45 * max(max(vals), 1e-12))
            for r, v in zip(bars, vals):
                ax.annotate(_fmt(v) + " px", (r.get_x() + r.get_width() / 2, r.get_height()),
                            xytext=(0, 3), textcoords="offset points", ha="center", fontsize=8)
            ax.set_xticks(range(len(vals)))
            ax.set_xticklabels(labels, fontsize=8)
            ax.set_ylabel("RMS over all points (px)")
            msg += "\n(overall RMS shown instead)"
            ax.text(0.5, 0.97, msg, transform=ax.transAxes, ha="center", va="top", fontsize=9, bbox=_BOX)
        else:
            ax.set_xticks([])
            ax.set_yticks([])
            ax.text(0.5, 0.5, msg + "\n(and no overall straightness either)", transform=ax.transAxes,
                    ha="center", va="center", fontsize=10, bbox=_BOX)
        return
    ax.set_yscale("log")
    markers = {"train": "o", "holdout": "s"}
    offset = 0
    allv = np.concatenate([np.concatenate([b, a]) for _, b, a in per])
    floor = _floor(allv)
    for part, b, a in per:
        idx = offset + np.arange(b.size)
        m = markers.get(part, "D")
        ms = 5 if b.size <= 80 else 3
        ax.vlines(idx, np.maximum(a, floor), np.maximum(b, floor), colors="0.8", linewidth=0.6, zorder=1)
        ov = {p: (x, y) for p, x, y in overall}.get(part)
        if ov is None:  # no overall figures: lines weighted equally instead
            ov = (float(np.sqrt(np.mean(b * b))), float(np.sqrt(np.mean(a * a))))
        rb, ra = ov
        ax.plot(idx, np.maximum(b, floor), m, color="tab:orange", markersize=ms, zorder=3,
                label=f"{part} before: RMS {_fmt(rb)} px, worst line {_fmt(b.max())} px ({b.size} lines)")
        ax.plot(idx, np.maximum(a, floor), m, color="tab:blue", markersize=ms, zorder=3,
                label=f"{part} after: RMS {_fmt(ra)} px, worst line {_fmt(a.max())} px")
        ax.hlines([max(rb, floor), max(ra, floor)], idx[0] - 0.5, idx[-1] + 0.5, colors=["tab:orange", "tab:blue"],
                  linestyles="dashed", linewidth=0.9, zorder=2)
        if len(per) > 1 and part != per[-1][0]:
            ax.axvline(idx[-1] + 1, color="0.5", linewidth=0.5)  # the gap between parts
        offset += b.size + 1
    ax.set_xlim(-1, offset - 1)
    shown = {part for part, _, _ in per}
    rest = [f"{part}: RMS {_fmt(b)} -> {_fmt(a)} px (no per-line data)"
            for part, b, a in overall if part not in shown]
    ax.set_xlabel("line index" + (" (parts side by side)" if len(per) > 1 else ""))
    ax.set_ylabel("per-line RMS (px, log scale)")
    ax.grid(True, which="major", axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.9, title_fontsize=8,
              title="\n".join(["dashed lines: the RMS values"] + rest))


def _floor(v: np.ndarray) -> float:
    pos = v[v > 0]
    return float(pos.min()) * 0.5 if pos.size else 1e-12


def _panel_heat(fig, ax, e, stats, w, h, stride, title, note):
    from matplotlib.colors import LogNorm, Normalize

    cmap = _cmap("magma")
    top = stats["max_px"]
    pos = e[np.isfinite(e) & (e > 0)]
    if np.isfinite(top) and top > 0 and pos.size:
        # log colours: the error spans decades (corners vs centre); 4 decades shown at most
        lo = max(float(np.percentile(pos, 0.5)), top * 1e-4)
        lo = min(lo, top * 0.1)
        norm, label = LogNorm(vmin=lo, vmax=top), "source-position error (px, log scale)"
        shown = np.where(np.isnan(e), np.nan, np.maximum(e, lo))
    else:  # exact everywhere (or nothing converged)
        norm, label = Normalize(vmin=0.0, vmax=1.0), "source-position error (px)"
        shown = e
    im = ax.imshow(shown, extent=(-0.5, w - 0.5, h - 0.5, -0.5), origin="upper", cmap=cmap,
                   interpolation="nearest", norm=norm)
    cb = fig.colorbar(im, cax=_cax(ax))
    cb.set_label(label)
    where = ("every output pixel" if stride == 1 else
             f"every {_ordinal(stride)} output pixel along x and y")
    text = (f"RMS {_fmt(stats['rms_px'])} px\nmax {_fmt(stats['max_px'])} px\n"
            f"{where} ({stats['pixels']:,})")
    if note:
        text += "\n" + note
    _note(ax, w, h, text, fontsize=9, corner="top")
    _frame_axes(ax, w, h, title)


def _note(ax, w, h, text, fontsize, corner):
    """A text box in a corner of a frame panel; beside the panel when the frame is a thin strip."""
    if w > 2.5 * h:  # wide strip: below the x label
        ax.annotate(text, (0.0, 0.0), xycoords="axes fraction", xytext=(0, -40),
                    textcoords="offset points", ha="left", va="top", fontsize=fontsize, bbox=_BOX)
    elif h > 2.5 * w:  # tall strip: right of the colour bar
        ax.annotate(text, (1.0, 1.0 if corner == "top" else 0.0), xycoords="axes fraction",
                    xytext=(100, 0), textcoords="offset points", ha="left",
                    va=corner, fontsize=fontsize, bbox=_BOX)
    else:
        y = 0.98 if corner == "top" else 0.01
        ax.text(0.02 if corner == "top" else 0.01, y, text, transform=ax.transAxes, ha="left",
                va=corner, fontsize=fontsize, bbox=_BOX)


def _cax(ax):
    """A colour-bar axes glued to the right of ``ax`` as drawn (fixed aspect included)."""
    from mpl_toolkits.axes_grid1 import make_axes_locatable

    return make_axes_locatable(ax).append_axes("right", size=0.2, pad=0.08)


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _cmap(name):
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad="0.55")


# ------------------------------------------------------------------ entry
def write_report(cal, path, dpi: int = 110) -> dict:
    """Write the report figure of ``cal`` (a :class:`~unbend.calib.calfile.Calibration`) to ``path``.

    The format follows the suffix (PNG when there is none).  Written
    atomically (temporary file in the same directory + :func:`os.replace`).
    Returns what it computed: ``{"path", "format", "inverse_error":
    {"stride", "refine0", "refine1", "refine2"}, "engine_refine",
    "tolerance_px"}``.  Raises :class:`~unbend.errors.UnbendError` when
    matplotlib is missing, the format is unknown or the file cannot be
    written.
    """
    Figure, FigureCanvasAgg = _matplotlib()
    p = Path(os.fspath(path))
    fmt = p.suffix[1:].lower() if p.suffix else "png"
    w, h = (int(v) for v in cal.image_size)
    # fixed layout, in inches (a layout engine costs more than the drawing): margins for the
    # titles, labels and colour bars; the frame panels keep the frame's aspect
    fig_w, left, right, gap = 14.5, 0.75, 0.95, 1.7
    tol, max_refine = _engine_policy()
    # the footer's inverse-error rows, FOOTER_PER_LINE steps a line, each line 0.16 in
    footer_lines = -(-(max_refine + 1) // FOOTER_PER_LINE)
    top, row_gap, bottom = 1.15, 1.15, 0.89 + 0.16 * footer_lines
    slot_w = (fig_w - left - right - gap) / 2
    panel_h = min(max((slot_w - 0.3) * h / w, 2.6), 7.0)
    fig_h = top + 2 * panel_h + row_gap + bottom
    fig = Figure(figsize=(fig_w, fig_h), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    supported = canvas.get_supported_filetypes()
    if fmt not in supported:
        raise UnbendError(f"--plot {p}: cannot write a '.{fmt}' figure; matplotlib writes "
                          + ", ".join("." + k for k in sorted(supported)))
    if p.is_dir():
        raise UnbendError(f"--plot {p}: is a directory; give a file name such as report.png")
    if not (p.parent if str(p.parent) else Path(".")).is_dir():
        raise UnbendError(f"--plot {p}: the directory {p.parent} does not exist")

    if cal.inverse is not None:
        inv, dom = cal.inverse, dict(cal.domain)
    else:
        inv, dom = cal.inverse_for("same")
    scale = float(dom.get("scale", 1.0))
    maps = inverse_error_maps(cal.forward, inv, (w, h), scale, max_refine=max_refine)
    choice = _engine_choice(maps["stats"], tol, max_refine)

    gs = fig.add_gridspec(2, 2, left=left / fig_w, right=1 - right / fig_w, top=1 - top / fig_h,
                          bottom=bottom / fig_h, wspace=gap / slot_w, hspace=row_gap / panel_h)
    _panel_field(fig, fig.add_subplot(gs[0, 0]), cal)
    _panel_straightness(fig.add_subplot(gs[0, 1]), cal)
    st = maps["stats"]
    unconv = (f"grey: exact inverse did not converge ({maps['unconverged']} px)"
              if maps["unconverged"] else "")
    _panel_heat(fig, fig.add_subplot(gs[1, 0]), maps["maps"][0], st[0], w, h, maps["stride"],
                f"(3) inverse error, closed form {_name(inv)} alone (refine=0)\n"
                f"vs the exact Newton inverse of the forward model", unconv)
    if choice > 0:
        k = choice
        title = (f"(4) inverse error with {k} Newton step{'s' if k > 1 else ''} (refine={k}):\n"
                 f"what the engine's refine=auto uses")
        note = "" if st[k]["max_px"] <= tol else f"still above {_fmt(tol)} px: engine warns"
    else:
        k = 1
        title = ("(4) inverse error with 1 Newton step (refine=1):\n"
                 "not used, the closed form already meets the engine's tolerance")
        note = ""
    note = "\n".join(t for t in (note, unconv) if t)
    _panel_heat(fig, fig.add_subplot(gs[1, 1]), maps["maps"][k], st[k], w, h, maps["stride"], title, note)

    f = cal.forward
    src = Path(cal.source).name if cal.source else "calibration"
    fig.suptitle(f"unbend calibration report: {src}, {w}x{h}\n"
                 f"forward {_name(f)}, centre ({f.centre[0]:.2f}, {f.centre[1]:.2f}); "
                 f"inverse {_name(inv)}, framing {dom.get('framing', 'same')}, scale {scale:.4g}",
                 fontsize=13, y=1 - 0.1 / fig_h, va="top")
    cells = [f"refine={i}: RMS {_fmt(s['rms_px'])} px, max {_fmt(s['max_px'])} px"
             + ("  <- engine" if i == choice else "") for i, s in enumerate(st)]
    rows = "\n".join("   ".join(cells[i:i + FOOTER_PER_LINE])
                     for i in range(0, len(cells), FOOTER_PER_LINE))
    fig.text(0.5, 0.12 / fig_h,
             f"Inverse error (float64, source px): {rows}\n"
             f"Engine refine=auto: the fewest Newton steps (0..{max_refine}) with max error <= "
             f"{_fmt(tol)} px over the output frame -> refine={choice} (the engine re-measures its "
             f"float32 kernel when it compiles).",
             fontsize=9, ha="center", va="bottom")

    panels = [a.get_title().splitlines()[0] for a in fig.axes if a.get_title()]
    _atomic_save(fig, p, fmt)
    return {"path": str(p), "format": fmt, "panels": panels,
            "inverse_error": {"stride": maps["stride"],
                              **{f"refine{i}": s for i, s in enumerate(st)}},
            "engine_refine": choice, "tolerance_px": tol}


def _atomic_save(fig, p: Path, fmt: str) -> None:
    directory = p.parent if str(p.parent) else Path(".")
    try:
        mode = os.stat(p).st_mode & 0o7777
    except OSError:
        mode = 0o666 & ~_process_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)
    except OSError as e:
        raise UnbendError(f"--plot {p}: cannot write there: {e.strerror or e}") from None
    try:
        os.chmod(tmp, mode)
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format=fmt, dpi=fig.dpi)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise UnbendError(f"--plot {p}: cannot write: {e.strerror or e}") from None
        raise


def _process_umask() -> int:
    """The process umask; through the calibration writer's helper (and its lock) when it has one."""
    from ..calib import calfile

    helper = getattr(calfile, "_umask", None)
    if helper is not None:
        return helper()
    mask = os.umask(0o022)  # pragma: no cover - older calfile
    os.umask(mask)
    return mask

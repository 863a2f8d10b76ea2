"""``unbend inspect``: what a calibration file holds, with its inverse error recomputed."""
from __future__ import annotations

from ._common import print_json


def add_parser(sub, verb):
    p = sub.add_parser(verb, help="show a calibration file and recompute its inverse error",
                       description="Print the model, the fit statistics and the inverse error "
                                   "recomputed from the file (every pixel of the output frame). "
                                   "For an OpenCV calibration: the model, its coefficients, the "
                                   "framing (new camera matrix) and the map's RMS and max "
                                   "difference from the exact inverse (every output pixel). "
                                   "For a fisheye family (kannala-brandt, division): its named "
                                   "coefficients, the closed-form inverse's error with 0-2 Newton "
                                   "steps and the output's field of view.")
    p.add_argument("calibration", help="calibration file (JSON)")
    p.add_argument("--plot", metavar="PNG", help="write a report figure (needs matplotlib: unbend[plot])")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..calib.calfile import load_calibration
    from ..calib.calibrate import inverse_report

    if args.plot:
        from ._common import check_output_file

        check_output_file(args.plot, "--plot")
    cal = load_calibration(args.calibration)
    if cal.opencv is not None:
        return _run_opencv(args, cal)
    if cal.fisheye is not None:
        return _run_fisheye(args, cal)
    out = {"file": args.calibration, "image_size": list(cal.image_size),
           "forward": cal.forward.to_dict()}
    if cal.inverse is not None:
        inv, dom = cal.inverse, cal.domain
    else:
        inv, dom = cal.inverse_for("same")
    out["inverse"] = inv.to_dict()
    out["inverse"]["domain"] = dom
    rep = inverse_report(inv, cal.forward, cal.image_size, dom["scale"])
    out["inverse_error_recomputed"] = rep
    out["fit"] = cal.fit
    if _plot_and_json(args, cal, out):
        return 0
    f = cal.forward
    from ..calib.calfile import _spec_name

    print(f"{args.calibration}: {cal.image_size[0]}x{cal.image_size[1]}, model brown "
          f"{_spec_name(f)}, gain {f.gain.kind}")
    print(f"forward (distorted -> undistorted): centre ({f.centre[0]:.3f}, {f.centre[1]:.3f}) px; "
          + _terms(f) + _gain_text(f))
    print(f"inverse (undistorted -> distorted) {_spec_name(inv)} for framing {dom.get('framing')} "
          f"(scale {float(dom.get('scale', 1.0)):.6g}): " + _terms(inv, lower=True) + _gain_text(inv))
    _print_straightness(cal)
    for k, e in rep["frame"].items():
        print(f"inverse error, every output pixel, {k}: RMS {e['rms_px']:.2e} px, max {e['max_px']:.2e} px")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def _terms(m, lower: bool = False) -> str:
    """``radial K1 1.05e-06, K2 ...; tangential P1 ..., P2 ...`` (pixel units)."""
    r, t = ("k", "p") if lower else ("K", "P")
    parts = ["radial " + (", ".join(f"{r}{i + 1} {v:.6g}" for i, v in enumerate(m.radial)) or "none")]
    if m.tangential:
        parts.append("tangential " + ", ".join(f"{t}{i + 1} {v:.6g}" for i, v in enumerate(m.tangential)))
    return "; ".join(parts) + " (pixel units)"


def _fisheye_name(f) -> str:
    """``KB<n>[P2]`` / ``D<n>[P2]`` (whether the centre was fitted is in ``fit.model`` only)."""
    return (("KB" if f.kind == "kannala-brandt" else "D") + str(len(f.coeffs))
            + ("P2" if f.tangential else ""))


def _plot_and_json(args, cal, out: dict) -> bool:
    """Write ``--plot`` (noted in ``out``) and, with ``--json``, print ``out``: True when printed."""
    if args.plot:
        from ..workflows.report import write_report

        write_report(cal, args.plot)
        out["plot"] = args.plot
    if args.json:
        print_json(out)
        return True
    return False


def _print_straightness(cal) -> None:
    """The plumb-line straightness before -> after of each part of the fit (RMS, source px)."""
    for part, v in cal.fit.get("straightness", {}).items():
        print(f"straightness ({part}, RMS source px): {v['before']['rms_px']:.4f} -> "
              f"{v['after']['rms_px']:.4f}")


def _gain_text(m) -> str:
    g = getattr(m, "gain", None)
    if g is None or g.kind == "none":
        return ""
    return "; gain " + g.kind + " " + ", ".join(f"{k} {v:.6g}" for k, v in g.params.items())


def opencv_map_report(model, size) -> dict:
    """The map of an OpenCV calibration against its exact inverse, every output pixel.

    For every output pixel ``q`` the map gives the source position
    ``s = distort(q)`` (OpenCV's closed form); the exact inverse (Newton to
    1e-10 px, :meth:`OpenCVModel.undistort`) maps ``s`` back to ``q'``.
    ``round_trip``: ``|q' - q|`` (output px), RMS and max, over the pixels
    where the inverse converges; ``not_invertible`` counts the others (where
    the model folds over).  ``cv2_undistort_points``: the error of OpenCV's
    own ``undistortPoints`` (5 fixed-point iterations) against the exact
    inverse at the same source positions."""
    import numpy as np

    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    with np.errstate(all="ignore"):
        sx, sy = model.distort(u, v)
        r = model.undistort(sx, sy)
        ok = r.converged & np.isfinite(sx) & np.isfinite(sy)
        e = np.hypot(r.x - u, r.y - v)[ok]
        ecv = None
        if getattr(model, "kind", "opencv") == "opencv" and not model.rectified:
            # cv2.undistortPoints' own iteration; compared only where it is defined
            # this way (the pinhole model without a rectification R)
            cx, cy = model._cv_fixed_point(sx[ok], sy[ok], 5)
            N = model.new_K
            ecv = np.hypot(N[0, 0] * cx + N[0, 2] - u[ok], N[1, 1] * cy + N[1, 2] - v[ok])
    def stats(a):
        a = a[np.isfinite(a)]
        return {"rms_px": float(np.sqrt(np.mean(a * a))) if a.size else None,
                "max_px": float(a.max()) if a.size else None}
    return {"domain": "every pixel of the output frame", "pixels": int(u.size),
            "not_invertible": int((~ok).sum()), "round_trip": stats(e),
            "cv2_undistort_points": stats(ecv) if ecv is not None else None}


def _run_opencv(args, cal) -> int:
    """OpenCV kinds (``opencv``, ``opencv-fisheye``): the model, its coefficients,
    its framing, for a rectified (stereo) camera R and P, and the map against
    its exact inverse."""
    from .opencv import rectification_lines

    m = cal.opencv
    names = m.coeffs
    rep = opencv_map_report(m, cal.image_size)
    out = {"file": args.calibration, "kind": m.kind, "image_size": list(cal.image_size),
           "forward": m.to_dict(),
           "coefficients": {k: float(v) for k, v in list(names.items())[:len(m.dist)]},
           "framing": {"new_camera_matrix": m.new_K.tolist(),
                       "from": cal.fit.get("imported", {}).get("new_camera_matrix")},
           "map_vs_exact_inverse": rep, "fit": cal.fit}
    if args.plot:
        from ..errors import CalibrationError

        raise CalibrationError(f"{args.calibration}: --plot draws Brown calibrations; this one is "
                               f"of kind {m.kind!r}")
    if args.json:
        print_json(out)
        return 0
    K, N = m.K, m.new_K
    print(f"{args.calibration}: {cal.image_size[0]}x{cal.image_size[1]}, model {m.kind} "
          f"({len(m.dist)} coefficients)")
    print(f"camera matrix     fx {K[0, 0]:.4f} fy {K[1, 1]:.4f} cx {K[0, 2]:.4f} cy {K[1, 2]:.4f}")
    print("coefficients: " + ", ".join(f"{k} {v:.6g}" for k, v in out["coefficients"].items()))
    how = out["framing"]["from"]
    print(f"framing: new camera matrix fx {N[0, 0]:.4f} fy {N[1, 1]:.4f} cx {N[0, 2]:.4f} "
          f"cy {N[1, 2]:.4f}" + (f" (from {how})" if how else ""))
    for line in rectification_lines(m):
        print(line)
    rt, cv = rep["round_trip"], rep["cv2_undistort_points"]
    if rt["rms_px"] is not None:
        print(f"map vs its exact inverse, every output pixel: RMS {rt['rms_px']:.2e} px, max "
              f"{rt['max_px']:.2e} px" + (f"; not invertible at {rep['not_invertible']} pixels"
                                          if rep["not_invertible"] else ""))
        if cv is not None:
            print(f"cv2.undistortPoints (5 iterations) vs the exact inverse, same pixels: RMS "
                  f"{cv['rms_px']:.2e} px, max {cv['max_px']:.2e} px")
    else:
        print(f"map: not invertible at any of the {rep['pixels']} output pixels")
    return 0


def fisheye_coefficients(m) -> dict:
    """The named coefficients of a fisheye-family forward model: ``focal`` (px)
    and ``k1..`` for Kannala-Brandt, ``norm`` (px) and ``lambda1..`` for the
    division model (dimensionless); ``P1``, ``P2`` (px^-1) where present."""
    if m.kind == "kannala-brandt":
        out = {"focal": float(m.focal)}
        out.update({f"k{i + 1}": float(v) for i, v in enumerate(m.coeffs)})
    else:
        out = {"norm": float(m.norm)}
        out.update({f"lambda{i + 1}": float(v) for i, v in enumerate(m.coeffs)})
    out.update({f"P{i + 1}": float(v) for i, v in enumerate(m.tangential)})
    return out


def _run_fisheye(args, cal) -> int:
    """The fisheye families (``kannala-brandt``, ``division``): the forward model
    with its coefficients named, the closed-form inverse (undistorted ->
    distorted) and its error recomputed with 0, 1 and 2 Newton steps on every
    (stride-th) output pixel, and the field of view the fit recorded."""
    import numpy as np

    from ..calib.calibrate import inverse_report
    from ..calib.inverse import field_of_view

    f = cal.fisheye
    if cal.inverse is not None:
        inv, dom = cal.inverse, dict(cal.domain)
    else:
        inv, dom = cal.inverse_for("same")
    scale = float(dom.get("scale", 1.0))
    with np.errstate(all="ignore"):
        rep = inverse_report(inv, f, cal.image_size, scale)
    rep["domain"] = ("every output pixel with a source position" if rep["frame"]["refine0"]
                     .get("pixels", 0) >= cal.image_size[0] * cal.image_size[1] else
                     "every stride-th output pixel with a source position")
    rep["statistic"] = ("Euclidean source-position error against the float64 exact inverse, "
                        "source px: RMS, max and 99th percentile")
    fov = cal.fit.get("field_of_view")
    if fov is None:
        fov = field_of_view(f, cal.image_size, scale)    # Kannala-Brandt: from the model
    coeffs = fisheye_coefficients(f)
    out = {"file": args.calibration, "kind": f.kind, "image_size": list(cal.image_size),
           "forward": f.to_dict(), "coefficients": coeffs, "inverse": inv.to_dict(),
           "inverse_error_recomputed": rep, "field_of_view": fov, "fit": cal.fit}
    out["inverse"]["domain"] = dom
    if _plot_and_json(args, cal, out):
        return 0
    w, h = cal.image_size
    unit = {"focal": " px", "norm": " px"}
    name = cal.fit.get("model") if isinstance(cal.fit.get("model"), str) else _fisheye_name(f)
    print(f"{args.calibration}: {w}x{h}, model {f.kind} {name}, gain {f.gain.kind}")
    named = ", ".join(f"{k} {v:.6g}{unit.get(k, '')}" for k, v in coeffs.items())
    print(f"forward (distorted -> undistorted): centre ({f.centre[0]:.3f}, {f.centre[1]:.3f}) px; "
          f"{named}" + _gain_text(f))
    if f.kind == "kannala-brandt":
        form = "rd = focal t (1 + m1 t^2 + ...), t = atan(ru / focal)"
        base = f"focal {inv.length:.6g} px"
    else:
        form = "rd = 2 ru / (1 + sqrt(1 - 4 lambda1 v^2)) (1 + m1 v^2 + ...), v = ru / norm"
        base = f"norm {inv.length:.6g} px, base {inv.base:.6g} (lambda1)"
    ms = ", ".join(f"m{i + 1} {v:.6g}" for i, v in enumerate(inv.coeffs)) or "no m terms"
    print(f"inverse (undistorted -> distorted), {f.kind} closed form {form}: {base}, {ms}; for framing "
          f"{dom.get('framing')} (scale {scale:.6g})")
    _print_straightness(cal)
    for k, e in rep["frame"].items():
        steps = {"refine0": "closed form alone", "refine1": "+1 Newton step",
                 "refine2": "+2 Newton steps"}.get(k, k)
        print(f"inverse error, {rep['domain']}, {steps}: RMS {e['rms_px']:.2e} px, "
              f"max {e['max_px']:.2e} px ({e.get('pixels', 0)} pixels)")
    if fov:
        line = "field of view of the output: " + ", ".join(
            f"{v:.1f} deg {k[:-4]}" for k, v in fov.items()
            if k in ("horizontal_deg", "vertical_deg", "diagonal_deg"))
        if "lens_diagonal_deg" in fov:
            line += f" (the model's angle across the frame diagonal: {fov['lens_diagonal_deg']:.1f} deg)"
        print(line)
    if args.plot:
        print(f"wrote {args.plot}")
    return 0

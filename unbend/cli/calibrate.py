"""``unbend calibrate``: chessboard images or line files -> a calibration file."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from ._common import Progress, check_output_file, print_json

DEFAULTS = {"model": "auto", "gain": "none", "optimizer": "least-squares", "measure": "rms",
            "inverse": "R3P2"}


def _pattern(text: str):
    try:
        a, b = text.lower().split("x")
        c, r = int(a), int(b)
        if c < 2 or r < 2:
            raise ValueError
        return c, r
    except ValueError:
        import argparse

        raise argparse.ArgumentTypeError(f"expected COLSxROWS of inner corners like 9x6, got {text!r}")


def add_parser(sub, verb):
    from ..calib.calibrate import MEASURES, OPTIMIZERS, SCALINGS
    from ..calib.model import GAIN_KINDS

    p = sub.add_parser(
        verb, help="fit a lens model to chessboard images or line files",
        description="Plumb-line calibration (thesis ch. 3-6): fit Brown's forward model to lines "
                    "that should be straight, then its closed-form inverse; writes an "
                    "unbend-calibration/1 JSON file.")
    p.add_argument("images", nargs="*", help="chessboard images, directories or globs")
    p.add_argument("--points", action="append", default=[], metavar="LINES.json",
                   help="line file(s): JSON list of lines, each a list of [x, y] pixels")
    p.add_argument("--image-size", metavar="WxH", help="frame size (required with --points only)")
    p.add_argument("--pattern", type=_pattern, default=(9, 6), help="inner corners, COLSxROWS (default 9x6)")
    p.add_argument("-o", "--output", required=True, help="calibration file to write (JSON)")
    p.add_argument("--model", default=DEFAULTS["model"],
                   help="'auto' (default: chosen by cross-validation over the images, folds by "
                        "image -- by line for --points only; the smallest model within one "
                        "standard error of the best), "
                        "Brown R<n>[P<m>][DC], or a fisheye family: KB<n>[P2][DC] "
                        "(Kannala-Brandt), D<n>[P2][DC] (division)")
    p.add_argument("--max-fov", type=float, default=None, metavar="DEG",
                   help="widest angle the 'fit' and 'fill' framings of a fisheye correction "
                        "(Kannala-Brandt, division) show, stored in the file for every later use "
                        "(default 150; a lens that sees 180 degrees or more has no finite "
                        "perspective 'fit')")
    p.add_argument("--strict", action="store_true",
                   help="exit with an error unless the quality verdict is 'good'")
    p.add_argument("--gain", default=DEFAULTS["gain"], choices=GAIN_KINDS, help="angular gain (default %(default)s)")
    p.add_argument("--optimizer", default=DEFAULTS["optimizer"], choices=OPTIMIZERS,
                   help="(default %(default)s)")
    p.add_argument("--measure", default=DEFAULTS["measure"], choices=MEASURES, help="(default %(default)s)")
    p.add_argument("--scaling", default="thesis", choices=SCALINGS,
                   help="optimiser parameter scaling (default: Table 4.3 adapted to the frame)")
    p.add_argument("--max-iter", type=int, default=None, help="optimiser iteration limit")
    p.add_argument("--inverse", default=DEFAULTS["inverse"],
                   help="inverse model R<n>[P<m>] or 'auto' (default %(default)s)")
    p.add_argument("--framing", default="same", choices=("same", "fit", "fill"),
                   help="output framing the inverse is fitted for (default %(default)s)")
    p.add_argument("--target", type=float, default=0.01,
                   help="--inverse auto: max mapping error over the frame, px (default 0.01)")
    p.add_argument("--holdout", type=int, default=0, metavar="K",
                   help="keep every K-th image (or line) out of the fit and report its straightness")
    p.add_argument("--no-diagonals", dest="diagonals", action="store_false",
                   help="fit on the chessboard rows and columns only (default: also its diagonals, "
                        "which are straight lines too; held-out figures always use rows and columns)")
    p.add_argument("--no-corner-refine", dest="corner_refine", action="store_false",
                   help="skip the cornerSubPix refinement of the chessboard detector's corners "
                        "(default: refine; it lowers held-out straightness on tilted views)")
    p.add_argument("--skip-other-sizes", action="store_true",
                   help="skip images whose size differs from the first (default: error)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ..calib import calibrate as C
    from ..calib.calfile import save_calibration
    from ..calib.optim import Criteria
    from ..errors import CalibrationError
    from ..workflows.inputs import expand_inputs

    t0 = time.perf_counter()
    out_path = Path(args.output)
    if not args.images and not args.points:
        raise CalibrationError("give chessboard images or --points LINES.json")
    from ..workflows.inputs import natural_key

    # natural order (img2 before img10) so --holdout K picks the same images however the
    # shell expanded the globs
    inputs = sorted((p for p, _ in expand_inputs(args.images)), key=natural_key) if args.images else []
    if args.images and not inputs:
        raise CalibrationError(f"{', '.join(args.images)}: no image files found")
    for p in inputs + [Path(x) for x in args.points]:
        if out_path.exists() and os.path.samefile(p, out_path):
            raise CalibrationError(f"{out_path}: refusing to overwrite an input")
    check_output_file(out_path, "-o")   # before any work: not after the whole fit

    if str(args.model).strip().lower() != "auto":   # a bad name: one clear line, before detection
        from ..calib.model import parse_model_name

        try:
            parse_model_name(args.model)
        except ValueError as e:
            raise CalibrationError(f"--model: {e}") from None
    summary: dict = {"inputs": {}}
    lines_train, lines_hold, idx_train = [], [], []
    size = None
    if inputs:
        prog = Progress(len(inputs), "detect", quiet=args.quiet or args.json)
        det, unreadable = _detect(inputs, args.pattern, args.skip_other_sizes, args.corner_refine,
                                  prog)
        prog.close()
        size = det.image_size
        from ..calib.detect import chessboard_lines, corners_to_lines

        found = det.found
        used, held = [], []
        for k, d in enumerate(found, start=1):
            if args.holdout and k % args.holdout == 0:
                lines_hold += corners_to_lines(d.corners, det.pattern)
                held.append(d.path)
            else:
                ls = chessboard_lines(d.corners, det.pattern, diagonals=args.diagonals)
                lines_train += ls
                idx_train += [k] * len(ls)
                used.append(d.path)
        summary["inputs"] = {"images": len(inputs), "found": len(found), "used": used,
                             "holdout": held, "not_found": det.not_found,
                             "skipped_other_size": [p for p, _ in det.skipped],
                             "unreadable": [{"path": p, "reason": r} for p, r in unreadable]}
        if not args.json:
            for p, r in unreadable:
                print(f"{p}: skipped: {r}", file=sys.stderr)
            for p, (w, h) in det.skipped:
                print(f"{p}: skipped: {w}x{h}, not {size[0]}x{size[1]} (--skip-other-sizes)",
                      file=sys.stderr)
        if not args.quiet and not args.json and det.not_found and found:
            print(f"pattern {_pattern_text(args.pattern)} not found in {len(det.not_found)} "
                  f"image(s), skipped: " + ", ".join(det.not_found), file=sys.stderr)
    if args.points:
        from ..calib.detect import load_lines

        allp = []
        for f in args.points:
            allp += load_lines(f)
        for k, l in enumerate(allp, start=1):
            if args.holdout and not inputs and k % args.holdout == 0:
                lines_hold.append(l)
            else:
                lines_train.append(l)
        summary["inputs"]["line_files"] = list(args.points)
        summary["inputs"]["lines"] = len(allp)
        if size is None:
            if not args.image_size:
                raise CalibrationError("--points needs --image-size WxH (the frame the points come from)")
            try:
                w, h = (int(v) for v in args.image_size.lower().split("x"))
                if w < 2 or h < 2:
                    raise ValueError
                size = (w, h)
            except ValueError:
                raise CalibrationError(f"--image-size: expected WxH like 1280x720, got {args.image_size!r}")
    if not lines_train:
        if lines_hold:
            raise CalibrationError(f"no lines left for the fit: --holdout {args.holdout} holds out "
                                   f"all of them")
        if inputs and not found:
            raise CalibrationError(
                f"pattern {_pattern_text(args.pattern)} found in none of the {len(det.images)} "
                f"image(s): --pattern counts the INNER corners of the chessboard, COLSxROWS (a board "
                f"of 10x7 squares has 9x6 inner corners); check it, and that the whole board is in "
                f"view")
        raise CalibrationError("no usable lines: the pattern was found in no image")
    crit = Criteria(max_iter=args.max_iter) if args.max_iter else None
    train = C.LineSet(lines_train, np.array(idx_train) if len(idx_train) == len(lines_train)
                      else None)
    hold = C.LineSet(lines_hold) if lines_hold else None

    bar = Progress(None, "fit", quiet=args.quiet or args.json)

    def cb(it, x, f):
        bar.update(1, note=f"error {f:.5f}")

    from ..calib.inverse import DEFAULT_MAX_FOV

    max_fov = DEFAULT_MAX_FOV if args.max_fov is None else args.max_fov
    if not 0 < max_fov < 180:
        raise CalibrationError(f"--max-fov: expected an angle between 0 and 180 degrees, got {max_fov:g}")
    if str(args.model).strip().lower() == "auto":
        from ..calib.auto import calibrate_auto

        if args.gain != "none":
            raise CalibrationError(f"--gain {args.gain}: applies to an explicit --model (--model "
                                   f"auto chooses the gain among its candidates); add e.g. "
                                   f"--model R5P2DC")

        if not inputs:
            # line files carry no images: the folds are by line
            train = C.LineSet(lines_train, np.arange(len(lines_train)))
        elif np.unique(train.image_index).size < 2:
            raise CalibrationError("--model auto needs the pattern in at least 2 training images "
                                   "(the cross-validation folds are by image); give more images "
                                   "or an explicit --model such as R3P2")

        def on_row(row):
            bar.update(1, note=f"{row['model']}{'+' + row['gain'] if row['gain'] != 'none' else ''}")

        cal = calibrate_auto(train, size, optimizer=args.optimizer, measure=args.measure,
                             inverse=args.inverse, framing=args.framing, target=args.target,
                             scaling=args.scaling, criteria=crit, holdout=hold,
                             source=summary["inputs"], max_fov=max_fov, progress=on_row)
    else:
        cal = C.calibrate_lines(train, size, model=args.model, gain=args.gain,
                                optimizer=args.optimizer, measure=args.measure,
                                inverse=args.inverse, framing=args.framing, target=args.target,
                                scaling=args.scaling, criteria=crit, holdout=hold, callback=cb,
                                source=summary["inputs"], max_fov=max_fov)
    bar.close()
    fit = cal.fit
    from ..calib.verdict import verdict

    boards, names, per_board = None, None, None
    if inputs:
        boards = [d.corners for d in found]
        names = [str(d.path) for d in found]
        pl = fit["straightness"]["train"].get("per_line_after", [])
        if len(pl) == len(train.image_index):
            per_board = []
            for k in np.unique(train.image_index):
                v = np.asarray([pl[i] for i in np.flatnonzero(train.image_index == k)], float)
                v = v[np.isfinite(v)]
                if v.size:
                    per_board.append(float(np.sqrt(np.mean(v * v))))
            names = [str(found[int(k) - 1].path) for k in np.unique(train.image_index)]
    fit["verdict"] = verdict(fit, size, boards, names, per_board)
    save_calibration(cal, out_path)
    summary.update({
        "output": str(out_path),
        "image_size": list(size),
        "model": fit["model"], "gain": fit["gain"], "measure": fit["measure"],
        "optimizer": fit["optimizer"],
        "straightness": fit["straightness"],
        "inverse_error": fit["inverse_error"],
        "inverse_note": fit["inverse_note"],
        "wall_time_s": time.perf_counter() - t0,
    })
    if "skewness_deg" in fit:
        summary["skewness_deg"] = fit["skewness_deg"]
    for key in ("model_selection", "field_of_view"):
        if key in fit:
            summary[key] = fit[key]
    summary["kind"] = getattr(cal.forward, "kind", "brown")
    summary["verdict"] = fit["verdict"]["verdict"]
    summary["verdict_reasons"] = fit["verdict"]["reasons"]
    if args.json:
        print_json(summary)
    else:
        _print_summary(summary)
    if args.strict and summary["verdict"] != "good":
        raise CalibrationError(f"--strict: the verdict is {summary['verdict']!r}, not 'good' "
                               f"({'; '.join(summary['verdict_reasons'])}); the calibration was "
                               f"written to {out_path} for inspection")
    return 0


def _pattern_text(pattern) -> str:
    return f"{pattern[0]}x{pattern[1]} (inner corners)"


def _detect(paths, pattern, skip_other_sizes: bool, refine: bool, prog):
    """Detect the chessboard in every file; unreadable files and (with
    ``--skip-other-sizes``) files of another size are skipped and named.
    Returns ``(DetectionResult, [(path, reason), ...])``."""
    from ..calib.detect import DetectionResult, ImageDetection, detect_chessboard, read_gray
    from ..errors import CalibrationError, ImageError

    res = DetectionResult(pattern=tuple(pattern), image_size=None)
    unreadable = []
    first = None
    pending = False   # the progress of the previous file (the last one's waits for the outcome)
    for path in map(str, paths):
        if pending:
            prog.update()
        pending = True
        try:
            img = read_gray(path)
        except ImageError as e:
            reason = str(e)
            unreadable.append((path, reason[len(path) + 2:] if reason.startswith(path + ": ") else reason))
            continue
        size = (int(img.shape[1]), int(img.shape[0]))
        if res.image_size is None:
            res.image_size, first = size, path
        if size != res.image_size:
            if not skip_other_sizes:
                raise CalibrationError(
                    f"{path}: {size[0]}x{size[1]} pixels, but {first} is {res.image_size[0]}x"
                    f"{res.image_size[1]}: all images must have one size (--skip-other-sizes skips "
                    f"the others)")
            res.skipped.append((path, size))
        else:
            corners = detect_chessboard(img, tuple(pattern), refine=refine)
            res.images.append(ImageDetection(path=path, size=size, corners=corners))
    if res.image_size is None:
        raise CalibrationError(f"none of the {len(unreadable)} image file(s) could be read: "
                               + "; ".join(f"{p}: {r}" for p, r in unreadable[:3])
                               + (" ..." if len(unreadable) > 3 else ""))
    if pending:
        prog.update()
    return res, unreadable


def _print_summary(s: dict) -> None:
    inp = s["inputs"]
    if "images" in inp:
        other = len(inp.get("skipped_other_size", []))
        bad = len(inp.get("unreadable", []))
        print(f"images: {inp['found']} of {inp['images']} with the pattern"
              + (f" ({other} of another size skipped)" if other else "")
              + (f" ({bad} unreadable skipped)" if bad else "")
              + f"; {len(inp['used'])} used for the fit, {len(inp['holdout'])} held out")
    if "lines" in inp:
        print(f"line files: {len(inp['line_files'])} with {inp['lines']} lines")
    ms = s.get("model_selection")
    if ms:
        print(f"model selection ({ms['folds']} folds by image; score: held-out straightness, RMS "
              f"source px; rule: {ms['rule']}):")
        print(f"  {'model':<16}{'params':>7}{'train':>9}{'CV held-out':>20}{'time s':>8}  status")
        for r in ms["candidates"]:
            name = r["model"] + ("+" + r["gain"] if r["gain"] != "none" else "")
            tr = f"{r['train_rms_px']:.4f}" if r.get("train_rms_px") is not None else "-"
            cv = (f"{r['cv_mean_px']:.4f} +- {r['cv_se_px']:.4f}" if r.get("cv_mean_px") is not None
                  else "-")
            print(f"  {name:<16}{r['parameters']:>7}{tr:>9}{cv:>20}{r.get('time_s', 0):>8.1f}  "
                  f"{'CHOSEN' if r.get('chosen') else r['status'][:60]}")
    o = s["optimizer"]
    print(f"model {s['model']} gain {s['gain']}, measure {s['measure']}, optimizer {o['method']}: "
          f"{o['iterations']} iterations, {o['nfev']} evaluations, {o['wall_time']:.2f} s, "
          f"{'converged' if o['converged'] else 'NOT converged'} ({o['message']})")
    for part in ("train", "holdout"):
        st = s["straightness"].get(part)
        if st:
            print(f"straightness ({part}, RMS over {st['after']['points']} corners, source px): "
                  f"{st['before']['rms_px']:.4f} before -> {st['after']['rms_px']:.4f} after "
                  f"(max {st['before']['max_px']:.3f} -> {st['after']['max_px']:.3f})")
    if "skewness_deg" in s:
        print(f"skewness (Eq 6-8): {s['skewness_deg']:.4f} degrees")
    ie = s["inverse_error"]
    print(f"inverse {ie['model']} for framing {ie['domain']['framing']} (scale {ie['domain']['scale']:.6f}):")
    for k in ("refine0", "refine1", "refine2"):
        fr = ie["frame"][k]
        dom = ("every output pixel" if ie.get("stride", 1) == 1 else
               f"output pixels at stride {ie['stride']}")
        line = f"  {k}: {dom} RMS {fr['rms_px']:.2e} max {fr['max_px']:.2e} px"
        if ie["points"]:
            pt = ie["points"][k]
            line += f"; calibration points RMS {pt['rms_px']:.2e} max {pt['max_px']:.2e} px"
        print(line)
    print(s["inverse_note"])
    fov = s.get("field_of_view")
    if fov:
        lens = fov["lens_diagonal_deg"]
        eq = " (the angles of the model's equidistant match)" if fov.get("equivalent") else ""
        print(f"field of view of the output{eq}: {fov['horizontal_deg']:.1f} deg horizontal, "
              f"{fov['vertical_deg']:.1f} vertical, {fov['diagonal_deg']:.1f} diagonal ("
              + (f"the model's angle across the frame diagonal: {lens:.1f} deg; " if lens < 360 else "")
              + f"--max-fov {fov['max_fov_deg']:g})")
    print(f"wrote {s['output']} in {s['wall_time_s']:.1f} s")
    print(f"verdict: {s['verdict']}")
    for r in s["verdict_reasons"]:
        print(f"  {r}")

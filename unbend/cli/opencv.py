"""``unbend import-opencv`` and ``unbend export-opencv``: OpenCV interoperability.

* ``import-opencv FILE -o CAL.json [--image-size WxH] [--alpha A [--center-principal-point]
  | --new-camera-matrix fx,fy,cx,cy]``: an OpenCV FileStorage (YAML/XML/JSON) or
  ROS camera_info YAML file -> a calibration of kind ``opencv``;
* ``import-opencv --K fx,fy,cx,cy --dist k1,k2,... --image-size WxH -o CAL.json``: the same
  from numbers on the command line;
* OpenCV's fisheye model: ROS camera_info with ``distortion_model: equidistant`` (or
  ``fisheye``) is read as such; a FileStorage file needs ``--fisheye`` (it carries no model
  name); ``--balance B`` frames it as ``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify``;
* stereo: ROS ``rectification_matrix``/``projection_matrix`` (R and P) are kept; a
  FileStorage stereo file (``M1 D1 M2 D2``, ``R1 R2 P1 P2``...) needs ``--camera left|right``,
  and ``--extrinsics FILE`` adds the sample's second file (R T R1 R2 P1 P2 Q);
* ``export-opencv CAL.json -o FILE.yml|.yaml|.xml|.json [--framing F] [--maps]``: an
  OpenCV calibration -> camera_matrix, distortion_coefficients, new_camera_matrix; a Brown
  calibration -> float32 source-position maps ``map_x``/``map_y`` for ``cv2.remap``;
* ``export-opencv CAL.json -o FILE.yml --fit 5|rational``: OpenCV's model fitted to a Brown
  calibration (:mod:`unbend.calib.opencv_fit`), written as matrices, with its error over every
  output pixel.

Bad input is a :class:`~unbend.errors.CalibrationError` naming the file (or option) and the
field; ``unbend`` prints it and exits with code 2.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

from ._common import check_output_file, print_json

_NUM = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
#: let "--dist -0.3,0.1,..." through as a value (argparse only knows "-0.3" as a number)
_NEGATIVE_LIST = re.compile(rf"^-{_NUM}(?:,[-+]?{_NUM})*$")


def add_parser(sub, verb):
    if verb == "import-opencv":
        p = sub.add_parser(
            verb, help="OpenCV / ROS camera file (or K and dist) -> calibration file",
            description="Read an OpenCV FileStorage YAML/XML/JSON (camera_matrix, "
                        "distortion_coefficients, image_width, image_height) or a ROS "
                        "camera_info YAML file, or take --K and --dist, and write an "
                        "unbend-calibration/1 file of kind 'opencv' (OpenCV's own model, "
                        "evaluated exactly as cv2.initUndistortRectifyMap does) or "
                        "'opencv-fisheye' (cv2.fisheye's model, as "
                        "cv2.fisheye.initUndistortRectifyMap), with the rectification R and "
                        "projection P of a stereo camera when the file has them.")
        p.add_argument("file", nargs="?", metavar="FILE",
                       help="OpenCV FileStorage or ROS camera_info file (or use --K/--dist)")
        p.add_argument("-o", "--output", required=True, metavar="CAL.json",
                       help="calibration file to write")
        p.add_argument("--K", dest="K", metavar="fx,fy,cx,cy",
                       help="camera matrix entries, pixels (instead of FILE)")
        p.add_argument("--dist", metavar="k1,k2,p1,p2[,...]",
                       help="4, 5, 8, 12 or 14 distortion coefficients in OpenCV's order "
                            "(with --K)")
        p.add_argument("--image-size", metavar="WxH",
                       help="image size (required with --K, or when FILE has none)")
        g = p.add_mutually_exclusive_group()
        g.add_argument("--alpha", type=float, metavar="A",
                       help="new camera matrix from cv2.getOptimalNewCameraMatrix's rule: 0 keeps "
                            "only valid pixels, 1 keeps every source pixel")
        g.add_argument("--new-camera-matrix", metavar="fx,fy,cx,cy",
                       help="new camera matrix of the corrected image")
        g.add_argument("--balance", type=float, metavar="B",
                       help="fisheye model: new camera matrix from cv2.fisheye."
                            "estimateNewCameraMatrixForUndistortRectify (0 crops to valid pixels "
                            "along the edge midlines, 1 keeps them all)")
        p.add_argument("--fisheye", action="store_true",
                       help="the file's (or --dist's 4) coefficients are OpenCV's fisheye model "
                            "k1..k4 (FileStorage files carry no model name; ROS files say "
                            "distortion_model: equidistant)")
        p.add_argument("--camera", choices=("left", "right"),
                       help="stereo FileStorage file (M1 D1 M2 D2 R1 R2 P1 P2...): the camera to "
                            "import, with its rectification R and projection P")
        p.add_argument("--extrinsics", metavar="FILE",
                       help="stereo: a second FileStorage file with R1 R2 P1 P2 (OpenCV's "
                            "stereo_calib sample writes intrinsics.yml and extrinsics.yml)")
        p.add_argument("--center-principal-point", action="store_true",
                       help="with --alpha: put the principal point at the image centre")
        p.add_argument("--json", action="store_true", help="print the summary as JSON")
        if hasattr(p, "_negative_number_matcher"):  # values like -0.3,0.1 are not options
            p._negative_number_matcher = _NEGATIVE_LIST
        p.set_defaults(func=run)
    elif verb == "export-opencv":
        p = sub.add_parser(
            verb, help="calibration file -> OpenCV FileStorage YAML/XML (matrices or remap maps)",
            description="Write a calibration for OpenCV: an 'opencv' calibration as "
                        "camera_matrix, distortion_coefficients and new_camera_matrix; a Brown "
                        "calibration as float32 source-position maps map_x, map_y for "
                        "cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR). The format follows the "
                        "suffix: .yml/.yaml, .xml or .json.")
        p.add_argument("calibration", metavar="CAL.json", help="calibration file")
        p.add_argument("-o", "--output", required=True, metavar="FILE.yml",
                       help="FileStorage file to write (.yml, .yaml, .xml or .json)")
        p.add_argument("--framing", choices=("same", "fit", "fill"), default=None,
                       help="Brown calibrations: output framing of the maps (default same)")
        p.add_argument("--maps", action="store_true",
                       help="OpenCV calibrations: also write map_x/map_y")
        p.add_argument("--fit", choices=("5", "rational"), default=None,
                       help="Brown calibrations: fit OpenCV's model (5: k1,k2,p1,p2,k3; rational: "
                            "8 coefficients) over every output pixel and write camera_matrix and "
                            "distortion_coefficients instead of maps; reports the fit's error")
        p.add_argument("--base64", action="store_true",
                       help="write matrices as FileStorage base64 (about 4.5x smaller; "
                            "cv2.FileStorage reads it since OpenCV 3.2)")
        p.add_argument("--json", action="store_true", help="print the summary as JSON")
        p.set_defaults(func=run)
    else:  # pragma: no cover - main.VERBS names only the two
        raise ValueError(f"unbend.cli.opencv: unknown verb {verb!r}")


def run(args) -> int:
    if args.verb == "import-opencv":
        return _run_import(args)
    return _run_export(args)


# ------------------------------------------------------------------ parsing
def _numbers(text: str, option: str, count=None):
    from ..errors import CalibrationError

    want = (f"{count} comma-separated numbers" if isinstance(count, int)
            else "comma-separated numbers")
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise CalibrationError(f"{option}: expected {want}, got {text!r}") from None
    for i, v in enumerate(vals):
        if not math.isfinite(v):
            raise CalibrationError(f"{option}: value {i + 1}: expected a finite number, got {text!r}")
    if isinstance(count, int) and len(vals) != count:
        raise CalibrationError(f"{option}: expected {want}, got {len(vals)} in {text!r}")
    if isinstance(count, tuple) and len(vals) not in count:
        raise CalibrationError(f"{option}: expected {', '.join(map(str, count[:-1]))} or "
                               f"{count[-1]} numbers, got {len(vals)} in {text!r}")
    return vals


def _size(text: str):
    from ..errors import CalibrationError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if not (1 <= w <= 65536 and 1 <= h <= 65536):
            raise ValueError
    except ValueError:
        raise CalibrationError(f"--image-size: expected WxH like 1280x720 (1 to 65536 each), "
                               f"got {text!r}") from None
    return w, h


def _pinhole(vals, option: str):
    from ..errors import CalibrationError

    fx, fy, cx, cy = vals
    if not (fx > 0 and fy > 0):
        raise CalibrationError(f"{option}: expected fx > 0 and fy > 0, got fx={fx:g}, fy={fy:g}")
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]


def _check_output(out: Path, inputs) -> None:
    from ..errors import CalibrationError

    for src in inputs:
        if src and out.exists() and Path(src).exists() and os.path.samefile(src, out):
            raise CalibrationError(f"{out}: refusing to overwrite an input")
    check_output_file(out, "-o")   # before any work; names the user's path


# ------------------------------------------------------------------- import
def _run_import(args) -> int:
    from ..calib.calfile import save_calibration
    from ..calib.opencv_io import _with_new_matrix, import_opencv, opencv_calibration
    from ..calib.opencv_model import DIST_LENGTHS, OpenCVModel
    from ..errors import CalibrationError

    out = Path(args.output)
    if args.center_principal_point and args.alpha is None:
        raise CalibrationError("--center-principal-point needs --alpha")
    for opt in ("alpha", "balance"):
        v = getattr(args, opt)
        if v is not None and not math.isfinite(v):
            raise CalibrationError(f"--{opt}: expected a finite number, got {v!r}")
    if args.balance is not None and not 0.0 <= args.balance <= 1.0:
        raise CalibrationError(f"--balance: expected a number in [0, 1], got {args.balance!r}")
    if args.extrinsics and not args.camera:
        raise CalibrationError("--extrinsics is for stereo files: give --camera left|right")
    if (args.camera or args.extrinsics) and not args.file:
        raise CalibrationError("--camera/--extrinsics read a stereo FILE; not with --K/--dist")
    new_K = _pinhole(_numbers(args.new_camera_matrix, "--new-camera-matrix", 4),
                     "--new-camera-matrix") if args.new_camera_matrix else None
    size = _size(args.image_size) if args.image_size else None
    if args.file and (args.K or args.dist):
        raise CalibrationError("give FILE or --K/--dist, not both")
    if args.file:
        _check_output(out, [args.file] + ([args.extrinsics] if args.extrinsics else []))
        cal = import_opencv(args.file, size, alpha=args.alpha, new_camera_matrix=new_K,
                            center_principal_point=args.center_principal_point,
                            fisheye=True if args.fisheye else None, balance=args.balance,
                            camera=args.camera,
                            extra=[args.extrinsics] if args.extrinsics else None)
        origin = args.file
    else:
        if not args.K or not args.dist:
            raise CalibrationError("give an OpenCV/ROS camera FILE, or --K fx,fy,cx,cy and "
                                   "--dist k1,k2,p1,p2[,...]")
        if size is None:
            raise CalibrationError("--K/--dist need --image-size WxH")
        _check_output(out, [])
        K = _pinhole(_numbers(args.K, "--K", 4), "--K")
        if args.fisheye:
            from ..calib.opencv_fisheye import OpenCVFisheyeModel

            base = OpenCVFisheyeModel(K, _numbers(args.dist, "--dist", 4))
        else:
            base = OpenCVModel(K, _numbers(args.dist, "--dist", DIST_LENGTHS))
        model, how = _with_new_matrix(base, size, args.alpha, new_K,
                                      args.center_principal_point, None, args.balance)
        fit = {"imported": {"file": None, "format": "command-line", "new_camera_matrix": how}}
        if args.alpha is not None:
            fit["imported"].update(alpha=args.alpha,
                                   center_principal_point=bool(args.center_principal_point))
        if args.balance is not None:
            fit["imported"]["balance"] = args.balance
        cal = opencv_calibration(model, size, fit)
        origin = "--K/--dist"
    save_calibration(cal, out)
    m = cal.opencv
    summary = {
        "output": str(out), "input": origin, "image_size": list(cal.image_size),
        "format": cal.fit["imported"]["format"],
        "kind": m.kind, "camera_matrix": m.K.tolist(), "dist_coeffs": list(m.dist),
        "new_camera_matrix": m.new_K.tolist(),
        "new_camera_matrix_from": cal.fit["imported"]["new_camera_matrix"],
    }
    if m.R is not None:
        summary["rectification_matrix"] = m.R.tolist()
    if m.P is not None:
        summary["projection_matrix"] = m.P.tolist()
    if args.json:
        print_json(summary)
        return 0
    K, N = m.K, m.new_K
    model_name = "fisheye model, " if m.kind == "opencv-fisheye" else ""
    cam = f" ({args.camera} camera)" if args.camera else ""
    print(f"{origin}{cam}: {summary['format']}, image {cal.image_size[0]}x{cal.image_size[1]}, "
          f"{model_name}{len(m.dist)} distortion coefficients")
    print(f"  camera matrix     fx {K[0, 0]:.4f} fy {K[1, 1]:.4f} cx {K[0, 2]:.4f} cy {K[1, 2]:.4f}")
    print(f"  new camera matrix fx {N[0, 0]:.4f} fy {N[1, 1]:.4f} cx {N[0, 2]:.4f} cy {N[1, 2]:.4f} "
          f"(from {summary['new_camera_matrix_from']})")
    for line in rectification_lines(m):
        print("  " + line)
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------- export
def _run_export(args) -> int:
    from ..calib.calfile import load_calibration
    from ..calib.opencv_io import export_opencv
    from ..errors import CalibrationError

    out = Path(args.output)
    _check_output(out, [args.calibration])
    cal = load_calibration(args.calibration)
    if args.fit:
        return _run_export_fit(args, cal, out)
    if cal.opencv is None and args.maps:
        raise CalibrationError("--maps is for OpenCV calibrations; a Brown or fisheye-family "
                               "(division, Kannala-Brandt) calibration is always exported as maps")
    s = export_opencv(cal, out, framing=args.framing, include_maps=args.maps or None,
                      base64=args.base64)
    if args.json:
        print_json(s)
        return 0
    if s["kind"] in ("opencv", "opencv-fisheye"):
        name = "OpenCV fisheye model" if s["kind"] == "opencv-fisheye" else "OpenCV model"
        print(f"{args.calibration}: {name} -> {', '.join(s['keys'])}")
    else:
        kind = getattr(cal.forward, "kind", "brown")
        model = {"brown": "Brown", "kannala-brandt": "Kannala-Brandt"}.get(kind, kind)
        print(f"{args.calibration}: {model} model -> float32 maps {s['image_size'][0]}x"
              f"{s['image_size'][1]} (framing {s['framing']}, scale {s['scale']:.6f}); "
              f"use cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR)")
        if s["unmapped_pixels"]:
            print(f"  {s['unmapped_pixels']} output pixels have no source position "
                  f"(set to -1e6: the border value)")
    print(f"wrote {out} ({s['bytes']} bytes)")
    return 0


def _run_export_fit(args, cal, out) -> int:
    """``export-opencv --fit``: OpenCV's model fitted to a Brown calibration."""
    from ..calib.opencv_fit import fit_opencv
    from ..calib.opencv_io import export_opencv, opencv_calibration

    model, rep = fit_opencv(cal, args.fit, framing=args.framing or "same")
    fitted = opencv_calibration(model, cal.image_size, {"fitted_to": str(args.calibration)})
    s = export_opencv(fitted, out, include_maps=args.maps or None, base64=args.base64)
    s["fit"] = rep
    if args.json:
        print_json(s)
        return 0
    e = rep["error"]
    K = model.K
    print(f"{args.calibration}: {cal.forward.kind if cal.fisheye is not None else 'Brown'} model -> OpenCV {args.fit} model ({rep['coefficients']} "
          f"coefficients), framing {rep['framing']} (scale {rep['scale']:.6f})")
    print(f"  camera matrix fx {K[0, 0]:.4f} fy {K[1, 1]:.4f} cx {K[0, 2]:.4f} cy {K[1, 2]:.4f}")
    print(f"  distortion coefficients {', '.join(f'{c:.6g}' for c in model.dist)}")
    print(f"  error vs the calibration's exact inverse, every output pixel ({e['pixels']}): RMS "
          f"{e['rms_px']:.3g} px, max {e['max_px']:.3g} px (99th percentile {e['p99_px']:.3g} px)")
    print(f"wrote {out} ({s['bytes']} bytes): use cv2.initUndistortRectifyMap(camera_matrix, "
          f"distortion_coefficients, None, new_camera_matrix, size, cv2.CV_32FC1)")
    return 0


def rectification_lines(m) -> list:
    """Human-readable lines for an OpenCV model's R and P (empty when not rectified)."""
    import numpy as np

    out = []
    if m.R is not None:
        angle = float(np.degrees(np.arccos(np.clip((np.trace(m.R) - 1) / 2, -1, 1))))
        out.append(f"rectification R   {np.round(m.R, 6).tolist()} (a {angle:.3f} deg rotation)")
    if m.P is not None:
        P = m.P
        base = ""
        if P[0, 3] != 0:
            base = f"; baseline Tx = P[0][3] / fx = {P[0, 3] / P[0, 0]:.6g} (the calibration's length unit)"
        out.append(f"projection P      {np.round(P, 6).tolist()}{base}")
    return out

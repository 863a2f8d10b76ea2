"""``unbend correct``: undistort image files into an output directory."""
from __future__ import annotations

import argparse
import sys
import time

from ._common import Progress, add_device_option, check_output_dir, print_json, remove_if_empty


#: the Newton step counts --refine takes (unbend.host.plan.MAX_REFINE, not imported here:
#: the CLI starts without the engine's modules)
REFINE_STEPS = ("0", "1", "2", "3", "4")


def _refine(s: str):
    if s == "auto":
        return s
    if s in REFINE_STEPS:
        return int(s)
    raise argparse.ArgumentTypeError(f"expected auto or 0 to {REFINE_STEPS[-1]}, got {s!r}")


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """The engine's options that `correct` and `video` share: --framing, --border,
    --border-value, --interpolation, --refine and --device."""
    p.add_argument("--framing", default="same", choices=("same", "fit", "fill"),
                   help="output framing (default %(default)s)")
    p.add_argument("--border", default="constant", choices=("constant", "replicate"),
                   help="samples outside the input: constant value or nearest edge (default %(default)s)")
    p.add_argument("--border-value", type=float, default=0.0, metavar="V",
                   help="value of --border constant (default 0)")
    p.add_argument("--interpolation", default="bilinear", choices=("bilinear", "nearest", "bicubic"),
                   help="resampling: bilinear, nearest (one source pixel, e.g. depth or label "
                        "images) or bicubic (as OpenCV's INTER_CUBIC) (default %(default)s)")
    p.add_argument("--refine", type=_refine, default="auto", metavar="auto|0..4",
                   help="Newton steps after the closed-form inverse (default auto: the fewest "
                        "within 0.01 px)")
    add_device_option(p)


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}")
    return v


def _quality(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        v = -1
    if not 0 <= v <= 100:
        raise argparse.ArgumentTypeError(f"expected an integer 0..100, got {s!r}")
    return v


def add_parser(sub, verb):
    p = sub.add_parser(
        verb, help="undistort image files into an output directory",
        description="Undistort images (PNG, JPEG, TIFF, ...) with a calibration file. The output "
                    "directory mirrors the input tree; each output keeps its input's format, bit "
                    "depth and channels. Outputs are written atomically (temporary file + rename), "
                    "inputs are never overwritten, and --skip-existing resumes an interrupted run. "
                    "Exit code 0: all done; 1: some files failed (listed); 2: bad usage or "
                    "calibration; 130: interrupted (nothing partial left).")
    p.add_argument("images", nargs="+", help="image files, directories or globs")
    p.add_argument("-c", "--calibration", metavar="CAL.json", help="calibration file")
    p.add_argument("-o", "--output", metavar="OUTDIR", help="output directory")
    p.add_argument("--pair", nargs=2, metavar=("LEFT.json", "RIGHT.json"),
                   help="a stereo pair (instead of -c): files whose name says 'left' are corrected "
                        "with LEFT.json, 'right' with RIGHT.json (left01.jpg / right01.jpg); "
                        "outputs keep their names")
    p.add_argument("--check", action="store_true",
                   help="with --pair: IMAGES are chessboard pairs; report the rectification's "
                        "row difference (RMS, max) of the same corners in the two rectified "
                        "images, unbend's and OpenCV's maps side by side; nothing is written")
    p.add_argument("--pattern", default="9x6", metavar="CxR",
                   help="with --check: inner corners of the chessboard (default %(default)s)")
    add_engine_options(p)
    p.add_argument("--rescale", action="store_true",
                   help="correct images of another size than the calibration's, with its aspect "
                        "ratio, by rescaling the calibration to them (e.g. 1920x1080 -> 1280x720)")
    p.add_argument("-r", "--recursive", action="store_true", help="descend into directories")
    p.add_argument("-j", "--jobs", type=_positive_int, default=None, metavar="N",
                   help="decode/encode threads (default: the CPU count)")
    p.add_argument("--jpeg-quality", type=_quality, default=95, metavar="Q",
                   help="JPEG output quality 0..100 (default %(default)s)")
    p.add_argument("--skip-existing", action="store_true",
                   help="leave outputs that already exist (resume an interrupted run)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="run on Dask workers: a scheduler address (tcp://host:8786), a scheduler "
                        "file, or local[:N] for a local cluster of N worker processes (needs "
                        "pip install 'unbend[dask]'; paths must be shared by all workers)")
    p.add_argument("--chunk-size", type=_positive_int, default=None, metavar="N",
                   help="files per Dask task (with --dask; default 8)")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import UnbendError
    from ..workflows.batch import BatchInterrupted, correct_files

    if (args.calibration is None) == (args.pair is None):
        raise UnbendError("give a calibration (-c CAL.json) or a stereo pair (--pair LEFT.json "
                          "RIGHT.json)")
    if args.check:
        if args.pair is None:
            raise UnbendError("--check measures a stereo pair: give --pair LEFT.json RIGHT.json")
        return _run_check(args)
    if args.output is None:
        raise UnbendError("-o/--output OUTDIR: missing (where the corrected images go)")
    if args.pair is not None and args.dask is not None:
        raise UnbendError("--pair runs locally; --dask takes one calibration (-c)")

    _quiet_opencv()
    bar = None
    t_run = time.perf_counter()

    def progress(result, done, total):
        nonlocal bar
        if bar is None:
            bar = Progress(total, "correct", quiet=args.quiet or args.json)
            bar.t0 = t_run   # the rate includes the first file (and its kernel build)
        bar.update(1, note="" if result.status != "failed" else f"failed: {result.path}")

    created = check_output_dir(args.output, "-o")   # before any work; creates nothing
    interrupted = False
    common = dict(framing=args.framing, border=args.border, border_value=args.border_value,
                  refine=args.refine, skip_existing=args.skip_existing,
                  jpeg_quality=args.jpeg_quality, recursive=args.recursive, progress=progress,
                  device=args.device, rescale=args.rescale, interpolation=args.interpolation)
    unpaired = []
    try:
        if args.pair is not None:
            from ..workflows.stereo import correct_pair

            rep, unpaired = correct_pair(args.images, args.pair[0], args.pair[1], args.output,
                                         jobs=args.jobs, **common)
        elif args.dask is not None:
            from ..dask import DEFAULT_CHUNK_SIZE, correct_files as dask_correct_files

            rep = dask_correct_files(args.images, args.calibration, args.output,
                                     address=args.dask,
                                     chunk_size=args.chunk_size or DEFAULT_CHUNK_SIZE, **common)
        else:
            rep = correct_files(args.images, args.calibration, args.output, jobs=args.jobs,
                                **common)
    except BatchInterrupted as e:
        rep = e.report
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
        remove_if_empty(created)   # a directory this run made and left empty (every file failed)
    if args.json:
        d = rep.to_dict()
        if args.pair is not None:
            d["pair"] = {"left": args.pair[0], "right": args.pair[1], "unpaired": unpaired}
        print_json(d)
    else:
        for u in unpaired:
            print(f"{u}: no partner (corrected alone)", file=sys.stderr)
        first: dict = {}   # a long reason (a build log) is printed once, then referred to
        for r in rep.failed:
            reason = r.reason or ""
            if "\n" in reason and reason in first:
                print(f"{r.path}: {reason.splitlines()[0]} (the same error as for "
                      f"{first[reason]}, above)", file=sys.stderr)
                continue
            first.setdefault(reason, r.path)
            print(f"{r.path}: {reason}", file=sys.stderr)
        if not args.quiet:
            parts = [f"corrected {len(rep.ok)}"]
            if rep.skipped:
                parts.append(f"skipped {len(rep.skipped)} (already done)")
            if rep.failed:
                parts.append(f"failed {len(rep.failed)}")
            if rep.cancelled:
                parts.append(f"not done {len(rep.cancelled)}")
            print(", ".join(parts) + f" in {rep.seconds:.2f} s ({rep.images_per_s:.3g} images/s, "
                  f"{rep.megapixels_per_s:.3g} MP/s) -> {rep.outdir}")
    if interrupted:
        print("unbend correct: interrupted; outputs written so far are complete, no temporary "
              "files left (rerun with --skip-existing to resume)", file=sys.stderr)
        return 130
    return 1 if rep.failed else 0


def _quiet_opencv() -> None:
    """Bad files are reported with their reason; OpenCV's own decoder
    chatter on stderr would only duplicate it."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except Exception:  # pragma: no cover - older OpenCV without the logging API
        pass


def _run_check(args) -> int:
    from ..errors import UnbendError
    from ..workflows.stereo import check_pair

    try:
        c, r = (int(v) for v in args.pattern.lower().split("x"))
        if c < 2 or r < 2:
            raise ValueError
    except ValueError:
        raise UnbendError(f"--pattern: expected CxR inner corners like 9x6, got "
                          f"{args.pattern!r}") from None
    if args.output is not None:
        raise UnbendError("--check writes nothing; leave out -o")
    _quiet_opencv()
    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            bar = Progress(total, "check", quiet=args.quiet or args.json)
        bar.update(1)

    try:
        rep = check_pair(args.pair[0], args.pair[1], args.images, (c, r), device=args.device,
                         recursive=args.recursive, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print_json(rep)
        return 0
    print(f"{rep['pairs']} image pairs, chessboard {c}x{r}: row difference y_left - y_right of "
          f"the same corner (rectified pixels)")
    names = {"unbend": "unbend (engine, corners found in the rectified images)",
             "opencv": "OpenCV maps (initUndistortRectifyMap + remap, same detection)",
             "points": "exact (raw corners through the float64 inverse)"}
    for k, label in names.items():
        m = rep[k]
        if not m["corners"]:
            print(f"  {label}: no pair with both boards found")
            continue
        print(f"  {label}: RMS {m['rms_px']:.4f} px, max {m['max_px']:.4f} px over "
              f"{m['corners']} corners of {m['pairs']} pairs")
    return 0

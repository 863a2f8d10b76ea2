"""``unbend video``: undistort a video file, camera or stream."""
from __future__ import annotations

import argparse
import sys

from ._common import Progress, check_output_file, print_json

#: the --codec default per container (the output's suffix); others: mp4v
DEFAULT_CODECS = {".avi": "MJPG", ".mkv": "mp4v", ".mp4": "mp4v", ".mov": "mp4v"}


def default_codec(output) -> str:
    """The --codec default for ``output``: MJPG for .avi, mp4v otherwise."""
    from pathlib import Path

    return DEFAULT_CODECS.get(Path(str(output)).suffix.lower(), "mp4v") if output else "mp4v"
from .correct import _positive_int, _quiet_opencv, add_engine_options


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}")
    return v


def _seconds(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {s!r}")
    return v


def add_parser(sub, verb):
    p = sub.add_parser(
        verb, help="undistort a video file, camera or stream",
        description="Undistort a video: decode, correct on the OpenCL device and encode run "
                    "concurrently. INPUT is a file, a camera index (0) or a URL (rtsp://, "
                    "http://) OpenCV can open. Without -o it only counts (a benchmark). "
                    "Exit code 0: done; 1: the stream stalled or failed (what was written is "
                    "kept and playable); 2: bad usage, input or output; 130: interrupted.")
    p.add_argument("input", help="video file, camera index or URL")
    p.add_argument("-o", "--output", default=None, metavar="OUT",
                   help="output video (container from the extension); omit to benchmark")
    p.add_argument("-c", "--calibration", metavar="CAL.json", help="calibration file")
    p.add_argument("--side-by-side", nargs=2, metavar=("LEFT.json", "RIGHT.json"),
                   help="side-by-side stereo frames [left | right] (instead of -c): each half "
                        "corrected (and rectified) by its own calibration; the frame is twice "
                        "the calibrations' width")
    p.add_argument("--codec", default=None, metavar="FOURCC",
                   help="output codec fourcc (default: MJPG for .avi, mp4v otherwise; FFV1 is "
                        "lossless)")
    p.add_argument("--fps", type=_positive_float, default=None,
                   help="output frame rate (default: the input's)")
    add_engine_options(p)
    p.add_argument("--rescale", action="store_true",
                   help="frames of another size than the calibration's, with its aspect ratio: "
                        "rescale the calibration to them")
    p.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="stop after N frames")
    p.add_argument("--read-timeout", type=_seconds, default=10.0, metavar="S",
                   help="seconds without a frame that count as a stalled source (default 10; 0: "
                        "wait forever)")
    p.add_argument("--priority", default="auto", choices=("auto", "low", "normal"),
                   help="CPU priority of the correction: low runs the OpenCL CPU workers at nice "
                        "19, in the cycles decode and encode leave idle (Linux); auto: low for "
                        "files, normal for cameras and streams (default %(default)s)")
    p.add_argument("--decode-threads", type=_positive_int, default=None, metavar="N",
                   help="FFmpeg decoding threads for files and URLs (default: OpenCV's, one per "
                        "core; 1 saves CPU when the encoder sets the pace)")
    p.add_argument("--baseline", action="store_true",
                   help="first run the same clip without correction (decode + encode alone) and "
                        "report the wall-time ratio")
    p.add_argument("--json", action="store_true", help="print a machine-readable report")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import UnbendError
    from ..workflows.video import VideoInterrupted, correct_video

    _quiet_opencv()
    if args.output is not None:
        check_output_file(args.output, "-o")   # before opening the source or building a kernel
    codec = args.codec or default_codec(args.output)
    quiet = args.quiet or args.json
    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            bar = Progress(total, "video", quiet=quiet, every=100)
        bar.update(1)

    if (args.calibration is None) == (args.side_by_side is None):
        raise UnbendError("give a calibration (-c CAL.json) or a stereo pair (--side-by-side "
                          "LEFT.json RIGHT.json)")
    engine = None
    if args.side_by_side is not None:
        from ..workflows.stereo import SideBySide

        if args.rescale:
            raise UnbendError("--rescale is for one calibration; rescale each side's file first")
        try:
            engine = SideBySide(args.side_by_side[0], args.side_by_side[1], channels=3,
                                framing=args.framing, border=args.border,
                                border_value=args.border_value, refine=args.refine,
                                interpolation=args.interpolation, device=args.device)
        except ValueError as e:
            if isinstance(e, UnbendError):
                raise
            raise UnbendError(str(e)) from None
    interrupted = False
    try:
        try:
            rep = correct_video(args.input, args.calibration, args.output, codec=codec,
                                fps=args.fps, framing=args.framing, border=args.border,
                                border_value=args.border_value, refine=args.refine,
                                interpolation=args.interpolation,
                                device=args.device, max_frames=args.max_frames,
                                read_timeout=args.read_timeout or None, baseline=args.baseline,
                                progress=progress, rescale=args.rescale, undistorter=engine,
                                priority=args.priority, decode_threads=args.decode_threads)
        except ValueError as e:   # an option the engine or the workflow rejects: usage
            if isinstance(e, UnbendError):
                raise
            raise UnbendError(str(e)) from None
    except VideoInterrupted as e:
        rep = e.report
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print_json(rep.to_dict())
    else:
        _print(rep, args.quiet)
    if interrupted:
        print("unbend video: interrupted; the output holds the frames written so far and is "
              "playable", file=sys.stderr)
        return 130
    return 0 if rep.stopped in ("end", "max-frames") else 1


def _print(rep, quiet: bool) -> None:
    for w in rep.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if rep.message and rep.stopped not in ("end", "max-frames"):
        print(f"unbend video: {rep.message}", file=sys.stderr)
    if quiet:
        return
    dest = f"-> {rep.output}" if rep.output_written else "(no output)"
    print(f"{rep.frames} frames {rep.width}x{rep.height}, {rep.dropped} dropped, "
          f"{rep.seconds:.2f} s ({rep.cpu_seconds:.2f} CPU-s), {rep.fps:.1f} fps {dest}")
    if rep.priority == "low":
        print(f"  correction at low CPU priority ({rep.priority_threads} OpenCL worker threads "
              f"at nice 19)")
    for name, s in rep.stages.items():
        if s["frames"]:
            print(f"  {name:8s} {s['total_s']:7.3f} s total, median {s['median_ms']:.2f} ms/frame")
    if rep.baseline:
        b = rep.baseline
        line = (f"  baseline (decode+encode alone): {b['seconds']:.2f} s "
                f"({b['cpu_seconds']:.2f} CPU-s), {b['fps']:.1f} fps")
        if rep.ratio:
            line += f"; with correction / without = {rep.ratio:.3f}"
        print(line)

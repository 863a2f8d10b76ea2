"""``unbend bench``: unbend beside OpenCV, the §5.1 ablations and the copy floor.

The method is in ``bench/README.md`` and :mod:`unbend.workflows.bench`.
Prints Markdown tables to stdout, or with ``--json`` the full report as JSON
(as every command's ``--json``); ``--json-out FILE`` and ``--markdown FILE``
also write them to files.
"""
from __future__ import annotations

import sys

from ._common import add_device_option, check_output_file, print_json


def add_arguments(p) -> None:
    """The bench options (shared with ``bench/run_bench.py``)."""
    from ..workflows.bench import CASES, DEFAULT_CASES
    from ..workflows.bench_lenses import SUITE

    p.add_argument("--sizes", default=None, metavar="WxH[,WxH[:CASE+CASE]]",
                   help="frame sizes, comma separated; a size may carry its own cases after ':' "
                        "joined by '+' (default 1920x1080,3840x2160; --quick: 320x240)")
    p.add_argument("--cases", default=",".join(DEFAULT_CASES), metavar="CASE[,CASE]",
                   help=f"pixel types (default %(default)s; known: {', '.join(CASES)})")
    p.add_argument("--repeats", type=int, default=None, metavar="N",
                   help="timed rounds, every method once per round (default 20; --quick: 3)")
    p.add_argument("--warmup", type=int, default=None, metavar="N",
                   help="untimed rounds first (default 3; --quick: 1)")
    p.add_argument("--json", action="store_true",
                   help="print the full report as JSON on stdout instead of the tables")
    p.add_argument("--json-out", default=None, metavar="FILE", help="also write the full report "
                   "(JSON) to FILE")
    p.add_argument("--markdown", default=None, metavar="FILE", help="also write the tables to FILE")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run: small default size, few rounds (timings mean little)")
    p.add_argument("--lenses", default=None, metavar="NAME[,NAME]",
                   help="the lens-suite bench instead: unbend (refine auto) beside cv2.remap with "
                        "the engine's own maps, every lens x format, kernel and e2e, with the "
                        "mapping error; 'all' or names of: " + ", ".join(SUITE)
                        + " (--sizes: one WxH, default 1280x960)")
    p.add_argument("--lens", action="append", default=None, metavar="CAL.json",
                   help="add a calibration file of your own to the lens-suite bench (at its own "
                        "image size; repeatable; alone it runs only these)")
    p.add_argument("--framing", default=None, choices=("same", "fit", "fill"),
                   help="with --lenses / --lens: the engines' framing (default same; OpenCV "
                        "imports are always 'same')")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    add_device_option(p)


def add_parser(sub, verb):
    p = sub.add_parser(
        verb, help="time unbend against cv2.remap / cv2.undistort and the copy floor",
        description="Time the OpenCL engine (kernel-only and NumPy in/out) beside cv2.remap "
                    "(CV_32FC1 and CV_16SC2 maps), cv2.undistort and cv2.UMat remap on the same "
                    "input in the same process, interleaved; the lookup-table and per-pixel "
                    "Newton methods of thesis §5.1 as ablation kernels with their accuracy; "
                    "and the copy-bandwidth floor. Median and IQR of every figure.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import UnbendError
    from ..workflows.bench import format_markdown, parse_cases, parse_sizes, run_bench, write_json

    try:
        cases = parse_cases(args.cases)
        sizes = parse_sizes(args.sizes, cases) if args.sizes else None
    except ValueError as e:
        raise UnbendError(str(e)) from None
    for opt, out in (("--json-out", args.json_out), ("--markdown", args.markdown)):
        if out:
            check_output_file(out, opt)   # before the (long) run
    if (args.repeats is not None and args.repeats < 1) or (args.warmup is not None and args.warmup < 0):
        raise UnbendError("--repeats must be >= 1 and --warmup >= 0")
    say = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    if args.lenses is not None or args.lens:
        return _run_lenses(args, cases, say)
    if args.framing is not None:
        raise UnbendError("--framing goes with --lenses or --lens (the lens-suite bench)")
    report = run_bench(sizes=sizes, cases=cases, repeats=args.repeats, warmup=args.warmup,
                       device=args.device, quick=args.quick, progress=say)
    text = format_markdown(report)
    if args.json_out:
        write_json(report, args.json_out)
    if args.markdown:
        from ..calib.calfile import atomic_write_text

        atomic_write_text(args.markdown, text)
    if args.json:
        print_json(report)
    else:
        sys.stdout.write(text)
    return 0


def _write_outputs(args, report, text, write_json) -> None:
    """The JSON file (``--json FILE``, or ``--json-out FILE`` where ``--json``
    is a flag that prints the JSON instead of the tables), the Markdown file
    (``--markdown``) and stdout."""
    import json
    from pathlib import Path

    json_file = getattr(args, "json_out", None) or (args.json if isinstance(args.json, str) else None)
    if json_file:
        write_json(report, json_file)
    if args.markdown:
        tmp = Path(args.markdown + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(args.markdown)
    if args.json is True:
        sys.stdout.write(json.dumps(report, indent=1, allow_nan=False) + "\n")
    else:
        sys.stdout.write(text)


def _run_lenses(args, cases, say) -> int:
    """``--lenses`` / ``--lens``: the lens-suite bench (unbend.workflows.bench_lenses)."""
    from pathlib import Path

    from ..calib.calfile import load_calibration
    from ..errors import UnbendError
    from ..workflows.bench import parse_sizes, write_json
    from ..workflows.bench_lenses import format_lens_markdown, parse_lenses, run_lens_bench

    try:
        names = parse_lenses(args.lenses) if args.lenses is not None else []
        size = None
        if args.sizes:
            sizes = parse_sizes(args.sizes, cases)
            if len(sizes) != 1:
                raise ValueError(f"--sizes: the lens bench takes one WxH, got {args.sizes!r}")
            size = sizes[0][0]
    except ValueError as e:
        raise UnbendError(str(e)) from None
    for p in args.lens or ():
        if not Path(p).is_file():
            raise UnbendError(f"{p}: --lens: no such calibration file")
        load_calibration(p)          # a bad file fails here, naming itself, before any timing
    report = run_lens_bench(names, args.lens or (), size=size, cases=cases, repeats=args.repeats,
                            warmup=args.warmup, device=args.device, quick=args.quick, progress=say,
                            framing=args.framing or "same")
    _write_outputs(args, report, format_lens_markdown(report), write_json)
    return 0

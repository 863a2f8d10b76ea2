"""``unbend demo``: the whole job on a built-in lens; no files, no GPU."""
from __future__ import annotations

import sys

from ._common import add_device_option, print_json


def add_parser(sub, verb):
    p = sub.add_parser(verb, help="calibrate and correct a built-in synthetic lens (no files needed)",
                       description="Render chessboard views through a built-in lens (strong barrel, "
                                   "tangential terms, off-centre), calibrate them, fit the inverse, "
                                   "correct a rendered scene, and report the accuracy against the known "
                                   "truth and the engine's throughput beside cv2.remap's.")
    p.add_argument("--views", type=int, default=10, help="chessboard views to render (default 10)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    add_device_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..workflows.demo import run_demo

    say = None if args.json else (lambda m: print(m, file=sys.stderr))
    r = run_demo(views=args.views, device=args.device, seed=args.seed, progress=say)
    if args.json:
        print_json(r)
        return 0
    L, v, c = r["lens"], r["views"], r["calibration"]
    print(f"lens: {L['size'][0]}x{L['size'][1]}, {L['corner_displacement_px']:.1f} px displacement at the "
          f"corner, centre ({L['truth']['centre'][0]:.1f}, {L['truth']['centre'][1]:.1f})")
    print(f"views: {v['detected']} of {v['rendered']} detected; {v['train']} to fit, {v['held_out']} held out")
    print(f"calibration: {c['model']} by {c['optimizer']} in {c['seconds']:.1f} s "
          f"({'converged' if c['converged'] else 'NOT converged'}), centre "
          f"({c['centre_fit'][0]:.1f}, {c['centre_fit'][1]:.1f})")
    s = r["straightness_held_out_rms_px"]
    print(f"straightness of held-out views (RMS, source px): {s['before']:.3f} -> {s['after']:.4f}")
    e = r["source_position_error_vs_truth"]
    print(f"source positions vs the true lens, every output pixel, after the best similarity: "
          f"RMS {e['after_similarity_rms_px']:.3f} px, max {e['after_similarity_max_px']:.3f} px")
    i = r["inverse_error"]
    me = i["engine_mapping_error"]
    print(f"inverse {i['model']}: closed form {i['frame_refine0']['max_px']:.3g} px max over the frame; "
          f"engine uses refine={i['engine_refine']}: {me['max_px']:.2g} px max, {me['rms_px']:.2g} px RMS")
    sc = r["scene"]
    print(f"corrected scene vs the ideal (mean |error|, uint8 levels, interior): "
          f"{sc['mean_abs_error_fitted']:.2f} with the fitted lens, {sc['mean_abs_error_true_lens']:.2f} with the true lens")
    t = r["throughput"]
    print(f"throughput ({t['image']}, {t['statistic']} of {t['repeats']}, {t['device']}): "
          f"unbend {t['unbend_ms']:.2f} ms ({t['unbend_MPx_s']:.0f} MPx/s), "
          f"cv2.remap {t['cv2_remap_ms']:.2f} ms ({t['cv2_remap_MPx_s']:.0f} MPx/s): "
          f"{t['ratio_unbend_over_cv2']:.2f}x")
    return 0

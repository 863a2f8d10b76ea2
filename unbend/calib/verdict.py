"""The quality verdict of a calibration: ``good``, ``check`` or ``poor``, with reasons.

Rules (each gives ``check`` or ``poor``; the verdict is the worst; the
thresholds are stated in :data:`RULES`):

* **held-out vs train**: the ratio of held-out straightness (the ``--holdout``
  images, or the chosen model's cross-validated score under ``--model
  auto``) to the training straightness: above 1.5 ``check``, above 3
  ``poor`` (the model follows the training boards, not the lens);
* **worst line**: the worst training line's RMS over the median line's
  RMS: above 6 ``check``, above 15 ``poor`` (a mis-detected board or a
  line that is not straight);
* **coverage**: the share of a 12 x 12 grid of frame cells that the boards
  (the convex hulls of their corners) touch: below 40 % ``check``, below
  15 % ``poor``; and each frame corner (the cells of its 25 % x 25 % box):
  a corner no board reaches gives ``check`` (the correction there is
  extrapolated);
* **pattern fit**: the training straightness (RMS, source px) against what
  chessboard corners give: above :data:`PATTERN_CHECK_PX` ``check``, above
  :data:`PATTERN_POOR_PX` ``poor`` -- and a board whose own RMS is more
  than 4 times the median board's is named (a pattern found in the wrong
  place, e.g. a 7x5 grid found inside a 9x6 board, fits far worse than the
  others).

Statistics: RMS over the corners of the lines (length-normalised, source
px), as everywhere in ``fit``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["RULES", "PATTERN_CHECK_PX", "PATTERN_POOR_PX", "verdict"]

PATTERN_CHECK_PX = 0.5
PATTERN_POOR_PX = 1.5
RULES = {
    "holdout_ratio": (1.5, 3.0),
    "worst_line_ratio": (6.0, 15.0),
    "coverage": (0.40, 0.15),
    "pattern_px": (PATTERN_CHECK_PX, PATTERN_POOR_PX),
    "board_ratio": 4.0,
}
_RANK = {"good": 0, "check": 1, "poor": 2}


def _coverage(boards, size, cells: int = 12):
    import cv2

    w, h = int(size[0]), int(size[1])
    mask = np.zeros((h, w), np.uint8)
    for c in boards:
        c = np.asarray(c, np.float64).reshape(-1, 2)
        if c.shape[0] >= 3:
            hull = cv2.convexHull(np.round(c).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
    ys = np.linspace(0, h, cells + 1).astype(int)
    xs = np.linspace(0, w, cells + 1).astype(int)
    hit = np.array([[mask[ys[i]:ys[i + 1], xs[j]:xs[j + 1]].any() for j in range(cells)]
                    for i in range(cells)])
    q = max(1, cells // 4)
    corners = {"top-left": hit[:q, :q].any(), "top-right": hit[:q, -q:].any(),
               "bottom-left": hit[-q:, :q].any(), "bottom-right": hit[-q:, -q:].any()}
    return float(hit.mean()), corners


def verdict(fit: dict, size, boards=None, board_names=None, per_board_rms=None) -> dict:
    """``{"verdict", "reasons", "measures"}`` for a calibration's ``fit`` (module docstring).

    ``boards``: the detected corner arrays (for coverage), ``board_names`` their files,
    ``per_board_rms`` each board's training straightness after the fit (RMS, px).
    """
    level = "good"
    reasons: list[str] = []
    measures: dict = {}

    def flag(lv, text):
        nonlocal level
        if _RANK[lv] > _RANK[level]:
            level = lv
        reasons.append(f"{lv}: {text}")

    st = fit.get("straightness", {})
    train = st.get("train", {}).get("after", {}).get("rms_px")
    hold = st.get("holdout", {}).get("after", {}).get("rms_px")
    source = "held-out images"
    if hold is None and "model_selection" in fit:
        ch = [r for r in fit["model_selection"]["candidates"] if r.get("chosen")]
        if ch and ch[0].get("cv_mean_px") is not None:
            hold, source = ch[0]["cv_mean_px"], "cross-validation"
    if train is not None:
        measures["train_rms_px"] = train
    if train and hold is not None:
        ratio = hold / train
        measures["holdout_rms_px"] = hold
        measures["holdout_ratio"] = ratio
        measures["holdout_source"] = source
        c, p = RULES["holdout_ratio"]
        if ratio > p:
            flag("poor", f"held-out straightness ({source}) {hold:.3f} px is {ratio:.1f}x the "
                         f"training {train:.3f} px (over {p:g}x): the model follows the boards, not the lens")
        elif ratio > c:
            flag("check", f"held-out straightness ({source}) {hold:.3f} px is {ratio:.1f}x the "
                          f"training {train:.3f} px (over {c:g}x)")
    per_line = [v for v in st.get("train", {}).get("per_line_after", []) if v is not None and
                np.isfinite(v)]
    if per_line:
        med = float(np.median(per_line))
        worst = float(np.max(per_line))
        measures["worst_line_rms_px"] = worst
        measures["median_line_rms_px"] = med
        if med > 0:
            r = worst / med
            measures["worst_line_ratio"] = r
            c, p = RULES["worst_line_ratio"]
            if r > p:
                flag("poor", f"the worst training line is {worst:.3f} px RMS, {r:.0f}x the median "
                             f"line ({med:.3f} px): a mis-detected board or a line that is not straight")
            elif r > c:
                flag("check", f"the worst training line is {worst:.3f} px RMS, {r:.0f}x the median "
                              f"line ({med:.3f} px)")
    if boards:
        cov, corners = _coverage(boards, size)
        measures["coverage"] = cov
        measures["corners_reached"] = corners
        c, p = RULES["coverage"]
        if cov < p:
            flag("poor", f"the boards cover {cov:.0%} of the frame (under {p:.0%}): the correction "
                         f"is extrapolated over most of it")
        elif cov < c:
            flag("check", f"the boards cover {cov:.0%} of the frame (under {c:.0%})")
        missed = [k for k, v in corners.items() if not v]
        if missed:
            flag("check", "no board reaches the " + ", ".join(missed) + " corner"
                 + ("s" if len(missed) > 1 else "") + " of the frame (the correction is "
                 "extrapolated there)")
    if train is not None:
        c, p = RULES["pattern_px"]
        if train > p:
            flag("poor", f"the pattern fits far worse than chessboard corners should: {train:.3f} px "
                         f"RMS after correction (over {p:g} px; check --pattern and the detections)")
        elif train > c:
            flag("check", f"the pattern fits worse than chessboard corners usually do: {train:.3f} px "
                          f"RMS after correction (over {c:g} px)")
    if per_board_rms is not None and len(per_board_rms) >= 3:
        v = np.asarray(per_board_rms, np.float64)
        med = float(np.median(v))
        bad = [i for i, x in enumerate(v) if med > 0 and x > RULES["board_ratio"] * med]
        measures["median_board_rms_px"] = med
        if bad:
            names = [board_names[i] if board_names else f"board {i}" for i in bad]
            flag("check", f"{len(bad)} board(s) fit over {RULES['board_ratio']:g}x worse than the "
                          f"median board ({med:.3f} px): " + ", ".join(str(n) for n in names[:5]))
    if not reasons:
        reasons.append("held-out close to training, no outlier line, the frame and its corners "
                       "covered, the pattern straight to chessboard accuracy")
    return {"verdict": level, "reasons": reasons, "measures": measures, "rules": RULES}

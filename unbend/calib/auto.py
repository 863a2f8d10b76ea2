"""``--model auto``: the model chosen by cross-validation over the user's own images.

Candidates (:data:`CANDIDATES`, smallest first; only kinds the OpenCL engine
can run, :data:`ENGINE_FAMILIES`): each is a model name and a gain kind.  Each
family has one candidate with the thesis' conic angular gain (Eq 6-4), placed
after the model it extends so that it starts from that model's fit.

Procedure
---------
1. Every candidate is fitted to all training lines (least squares from the
   usual start; the next larger candidate of the same family starts from the
   smaller one's parameters, padded with zeros: a warm start).  A candidate
   whose fit fails (centre off the frame, a fold the barrier could not
   prevent) is dropped, with the reason in the table.
2. Folds are by image: the images (``LineSet.image_index``) are dealt
   round-robin into ``k = min(FOLDS, images)`` folds, so no board is both
   trained on and measured.  For each fold the candidate is refitted on the
   other folds' lines, starting from its all-data fit (warm start, at most
   :data:`FOLD_MAX_ITER` iterations) and the held-out fold's lines are
   measured: length-normalised straightness, RMS over the corners, source
   px (the score).
3. Pruning: a candidate whose held-out score over its first fold(s) is
   more than :data:`PRUNE_RATIO` times the best candidate's on the same
   folds is not cross-validated further (it cannot come within one standard
   error of the best in any but pathological cases); it is listed as
   pruned.
4. The rule (the "one standard error" rule): among candidates whose mean
   held-out score is within one standard error (across folds) of the best
   mean, keep the one with the fewest parameters (ties: the lower mean).

The chosen candidate's all-data fit is then the calibration.  The table
(train, cross-validated held-out mean and standard error, time per
candidate) is returned and stored in the calibration's ``fit`` as
``model_selection``.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..errors import CalibrationError

__all__ = ["CANDIDATES", "ENGINE_FAMILIES", "FOLDS", "select_model", "calibrate_auto"]

#: Model families the engine can run on this branch (``unbend correct`` works with them).
ENGINE_FAMILIES = ("brown", "kannala-brandt", "division")

#: (model, gain) candidates, in order of size within each family.
CANDIDATES = (
    ("R3P2", "none"),
    ("R3P2DC", "none"),
    ("R5P2DC", "conic"),
    ("D2DC", "none"),
    ("D2DC", "conic"),
    ("D3DC", "none"),
    ("KB2DC", "none"),
    ("KB2DC", "conic"),
    ("KB3DC", "none"),
)
#: Early pruning: a candidate whose held-out score on its first folds exceeds the best
#: candidate's on the same folds by this factor is not cross-validated further.
PRUNE_RATIO = 1.5
#: Folds of the cross-validation (fewer when there are fewer images).
FOLDS = 3
#: Iteration limit of a fold's warm-started refit.
FOLD_MAX_ITER = 15
#: Iteration limit of a candidate's all-data fit.
FULL_MAX_ITER = 100


def _fast(optimizer: str) -> dict:
    """Forward-difference Jacobians for the selection's fits (half the evaluations of the
    default central differences; the chosen model is refitted with the defaults)."""
    return {"jac": "2-point"} if optimizer == "least-squares" else {}


def _family(model: str) -> str:
    from .model import parse_model_name

    return parse_model_name(model).family


def _pad(prev_names, prev_x, par):
    """Warm start: the previous fit's values for the parameters both share."""
    x = par.x0()
    lookup = dict(zip(prev_names, prev_x))
    for i, n in enumerate(par.names):
        if n in lookup:
            x[i] = lookup[n]
    return x


def select_model(lines, image_size, candidates=None, folds: int = FOLDS, optimizer="least-squares",
                 measure="rms", scaling="thesis", progress=None):
    """Cross-validate ``candidates`` (default :data:`CANDIDATES` of the engine's
    families) on ``lines`` (a :class:`~unbend.calib.calibrate.LineSet` with
    ``image_index``).  Returns ``(best_row, rows, fits)``: the chosen row, the
    table (dicts: ``model``, ``gain``, ``parameters``, ``train_rms_px``,
    ``cv_mean_px``, ``cv_se_px``, ``cv_folds_px``, ``time_s``, ``status``)
    and the all-data :class:`~unbend.calib.calibrate.ForwardFit` by row index.
    """
    from .calibrate import (CalibrationFailed, Parametrisation, check_forward, fit_forward,
                            line_straightness)
    from .model import parse_model_name
    from .optim import Criteria

    cands = [c for c in (candidates or CANDIDATES) if _family(c[0]) in ENGINE_FAMILIES]
    imgs = np.asarray(lines.image_index)
    uniq = np.unique(imgs[imgs >= 0])
    k = min(int(folds), uniq.size)
    if k < 2:
        raise CalibrationError(f"--model auto needs lines from at least 2 images (folds by image), "
                               f"got {uniq.size}; give more images or an explicit --model")
    # (a LineSet without images, image_index -1 everywhere, is refused the same way)
    fold_of = {int(im): i % k for i, im in enumerate(uniq)}
    fold = np.array([fold_of.get(int(i), -1) for i in imgs])
    splits = [(lines.subset(fold != j), lines.subset(fold == j)) for j in range(k)]
    w, h = image_size
    rows, fits = [], {}
    prev: dict = {}
    best_mean = math.inf
    best_folds = None
    for ci, (name, gain) in enumerate(cands):
        t0 = time.perf_counter()
        spec = parse_model_name(name)
        par = Parametrisation(spec, gain, (w, h), ((w - 1) / 2.0, (h - 1) / 2.0), scaling)
        row = {"model": name, "gain": gain, "parameters": par.size}
        x0 = None
        if spec.family in prev:
            x0 = _pad(*prev[spec.family], par)
        try:
            ff = fit_forward(lines, (w, h), spec, gain, optimizer, measure, scaling,
                             Criteria(max_iter=FULL_MAX_ITER, min_step=1e-9), x0=x0,
                             **_fast(optimizer))
            check_forward(ff.model, (w, h), spec.free_centre)
            tr = line_straightness(lines, ff.model)["rms_px"]
        except (CalibrationFailed, CalibrationError, ValueError) as e:
            row.update(status=f"failed: {e}"[:160], time_s=time.perf_counter() - t0)
            rows.append(row)
            if progress:
                progress(row)
            continue
        prev[spec.family] = (par.names, np.array([ff.parameters[n] for n in par.names]))
        row["train_rms_px"] = tr
        fits[ci] = ff
        xs = np.array([ff.parameters[n] for n in par.names])
        scores = []
        ok = True
        for j, (tr_l, ho_l) in enumerate(splits):
            if best_folds is not None and j >= 1 and \
                    np.mean(scores) > PRUNE_RATIO * np.mean(best_folds[:j]):
                ok = False
                row["status"] = (f"pruned after {j} fold(s): held-out {np.mean(scores):.4g} px, over "
                                 f"{PRUNE_RATIO:g}x the best candidate's {np.mean(best_folds[:j]):.4g} "
                                 f"px on the same folds")
                break
            try:
                fj = fit_forward(tr_l, (w, h), spec, gain, optimizer, measure, scaling,
                                 Criteria(max_iter=FOLD_MAX_ITER, min_step=1e-6), x0=xs,
                                 **_fast(optimizer))
                check_forward(fj.model, (w, h), spec.free_centre)
                scores.append(line_straightness(ho_l, fj.model)["rms_px"])
            except (CalibrationFailed, CalibrationError, ValueError) as e:
                ok = False
                row["status"] = f"failed in a fold: {e}"[:160]
                break
        row["time_s"] = time.perf_counter() - t0
        if ok:
            s = np.array(scores)
            mean = float(s.mean())
            se = float(s.std(ddof=1) / math.sqrt(s.size)) if s.size > 1 else 0.0
            row.update(cv_mean_px=mean, cv_se_px=se, cv_folds_px=[float(v) for v in s],
                       status="ok")
            if mean < best_mean:
                best_mean, best_folds = mean, list(s)
        rows.append(row)
        if progress:
            progress(row)
    ok_rows = [r for r in rows if r.get("status") == "ok"]
    if not ok_rows:
        raise CalibrationError("--model auto: no candidate model could be fitted: "
                               + "; ".join(f"{r['model']}: {r['status']}" for r in rows))
    best = min(ok_rows, key=lambda r: r["cv_mean_px"])
    limit = best["cv_mean_px"] + best["cv_se_px"]
    within = [r for r in ok_rows if r["cv_mean_px"] <= limit]
    chosen = min(within, key=lambda r: (r["parameters"], r["cv_mean_px"]))
    for r in rows:
        r["chosen"] = r is chosen
    return chosen, rows, {rows.index(r): fits[cands.index((r["model"], r["gain"]))]
                          for r in rows if cands.index((r["model"], r["gain"])) in fits}


def calibrate_auto(lines, image_size, *, gain="none", optimizer="least-squares", measure="rms",
                   inverse="R3P2", framing="same", target=0.01, scaling="thesis", criteria=None,
                   holdout=None, source=None, max_fov=150.0, candidates=None, progress=None):
    """:func:`~unbend.calib.calibrate.calibrate_lines` with the model chosen by
    :func:`select_model`; the table goes into ``fit["model_selection"]``.
    ``gain`` is ignored (the candidates carry their gains)."""
    from .calibrate import calibrate_lines

    t0 = time.perf_counter()
    chosen, rows, fits = select_model(lines, image_size, candidates, optimizer=optimizer,
                                      measure=measure, scaling=scaling, progress=progress)
    ff = fits[rows.index(chosen)]
    x0 = np.array(list(ff.parameters.values()))
    # the chosen model refitted from its selection fit with the default (central) differences
    cal = calibrate_lines(lines, image_size, chosen["model"], chosen["gain"], optimizer, measure,
                          inverse, framing, target, scaling, criteria, holdout, None, source,
                          max_fov=max_fov, x0=x0)
    cal.fit["model_selection"] = {
        "rule": ("fewest parameters among the candidates whose mean cross-validated held-out "
                 "straightness is within one standard error of the best mean"),
        "score": ("held-out straightness: RMS over the corners of the held-out images' lines, "
                  "length-normalised, source px; folds by image"),
        "folds": min(FOLDS, int(np.unique(lines.image_index[lines.image_index >= 0]).size)),
        "chosen": {"model": chosen["model"], "gain": chosen["gain"]},
        "candidates": rows,
        "wall_time_s": time.perf_counter() - t0,
    }
    return cal

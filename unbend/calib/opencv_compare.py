"""Held-out straightness: unbend's plumb-line calibration against ``cv2.calibrateCamera``.

The comparison used by ``tests/test_calibrate_real.py`` and ``bench/compare_opencv.py``.

Method
------
1. Detect the 9x6 chessboard in every image of a set with :func:`unbend.calib.detect.detect_chessboard`
   (``findChessboardCornersSB``, EXHAUSTIVE | ACCURACY, no extra refinement), in *natural* file order
   (``calibration2`` before ``calibration10``), keeping only frames of the set's nominal size.
2. Split the detections by their 0-based index: even -> training, odd -> held out.
3. unbend: fit the forward (correction) model to the rows and columns of the training corners
   (:func:`unbend.calib.calibrate.fit_forward`), check it (:func:`~unbend.calib.calibrate.check_forward`)
   and correct the held-out corners with it.
4. OpenCV: ``cv2.calibrateCamera`` (5-coefficient model, flags 0, or ``CALIB_RATIONAL_MODEL``) or
   ``cv2.fisheye.calibrate`` on the same training corners with the board's object points (unit
   squares), then correct the held-out corners with ``cv2.undistortPoints`` /
   ``cv2.fisheye.undistortPoints`` with ``P = K`` (so the output is in pixels of the same scale) and a
   tight termination criterion (``COUNT | EPS, 100, 1e-12``; OpenCV's default is 5 fixed iterations).
5. Both are measured the same way: :func:`unbend.calib.measures.straightness` of the corrected rows
   and columns against the raw ones -- RMS perpendicular distance from each line's total-least-squares
   line, each line's residuals divided by (corrected length / raw length), so the figure is in
   source-image pixels and neither side can win by shrinking the picture (``shared/data/README.md``).

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of the top-left pixel (as
OpenCV, whose corner positions already use it).
"""
from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import UnbendError

__all__ = [
    "PATTERN",
    "REAL_SETS",
    "UNDISTORT_CRITERIA",
    "OPENCV_KINDS",
    "natural_key",
    "SetDetections",
    "detect_set",
    "split_even_odd",
    "lines_of",
    "measure",
    "OpenCVFit",
    "opencv_fit",
    "opencv_row",
    "unbend_row",
]

#: Inner corners (columns, rows) of both real sets.
PATTERN = (9, 6)

#: The real sets of ``shared/data``: folder, file glob and the frame size kept.
REAL_SETS = {
    "opencv_left": {"folder": "opencv_stereo_9x6", "glob": "left*.jpg", "size": (640, 480)},
    "lane_camera": {"folder": "lane_camera_9x6", "glob": "calibration*.jpg", "size": (1280, 720)},
}

#: ``cv2.undistortPoints`` termination: up to 100 iterations, stop below 1e-12.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)

#: OpenCV models compared: name -> description.
OPENCV_KINDS = {
    "opencv-5coef": "cv2.calibrateCamera, flags 0 (k1, k2, p1, p2, k3)",
    "opencv-rational": "cv2.calibrateCamera, CALIB_RATIONAL_MODEL (k1..k6, p1, p2)",
    "opencv-fisheye": "cv2.fisheye.calibrate, RECOMPUTE_EXTRINSIC | FIX_SKEW (k1..k4)",
}


def natural_key(path) -> list:
    """Sort key putting ``calibration2`` before ``calibration10`` (digit runs compared as numbers)."""
    name = Path(path).name
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


@dataclass
class SetDetections:
    """Detections of one real set.

    ``paths``: the images whose pattern was found, natural order; ``corners``: their (54, 2)
    corners (pixels); ``not_found``: images of the right size without a detection; ``skipped``:
    images of another size; ``detect_time_s``: wall time of the detection.
    """

    name: str
    image_size: tuple
    paths: list
    corners: list
    not_found: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    detect_time_s: float = 0.0
    refine: bool = False

    def split(self):
        """``(train, holdout)`` corner lists: even and odd 0-based detection indices."""
        return split_even_odd(self.corners)


def detect_set(data_dir, name: str, refine: bool = False) -> SetDetections:
    """Detect the chessboard in every image of ``REAL_SETS[name]`` under ``data_dir``.

    ``refine``: also refine the corners with ``cv2.cornerSubPix``
    (:func:`unbend.calib.detect.refine_corners`, as ``unbend calibrate`` does by default); the
    default (False) is plain ``findChessboardCornersSB`` as in ``shared/data/README.md``.
    """
    from .detect import detect_chessboard, read_gray

    if name not in REAL_SETS:
        raise ValueError(f"expected a set name in {sorted(REAL_SETS)}, got {name!r}")
    spec = REAL_SETS[name]
    folder = Path(data_dir) / spec["folder"]
    paths = sorted(folder.glob(spec["glob"]), key=natural_key)
    if not paths:
        raise UnbendError(f"{folder}: no images matching {spec['glob']}")
    t0 = time.perf_counter()
    out = SetDetections(name, tuple(spec["size"]), [], [], refine=bool(refine))
    for p in paths:
        img = read_gray(p)
        size = (int(img.shape[1]), int(img.shape[0]))
        if size != out.image_size:
            out.skipped.append(p.name)
            continue
        c = detect_chessboard(img, PATTERN, refine=refine)
        if c is None:
            out.not_found.append(p.name)
        else:
            out.paths.append(p.name)
            out.corners.append(c)
    out.detect_time_s = time.perf_counter() - t0
    return out


def split_even_odd(items: Sequence):
    """``(items[0::2], items[1::2])``: the training and held-out halves."""
    items = list(items)
    return items[0::2], items[1::2]


def lines_of(corners: Sequence[np.ndarray]):
    """A :class:`~unbend.calib.calibrate.LineSet` of every row and column of every board."""
    from .calibrate import LineSet
    from .detect import corners_to_lines

    return LineSet([ln for c in corners for ln in corners_to_lines(c, PATTERN)])


def measure(corrected: Sequence[np.ndarray], raw: Sequence[np.ndarray]) -> dict:
    """Length-normalised straightness of corrected boards against the raw ones.

    ``corrected``, ``raw``: lists of (54, 2) corner arrays, point for point.  Returns
    ``{"rms_px", "max_px", "lines", "points"}`` (source pixels).
    """
    from .detect import corners_to_lines
    from .measures import straightness

    cl = [ln for c in corrected for ln in corners_to_lines(c, PATTERN)]
    rl = [ln for c in raw for ln in corners_to_lines(c, PATTERN)]
    s = straightness(cl, rl)
    return {"rms_px": s["rms"], "max_px": s["max"], "lines": s["n_lines"], "points": s["n_points"]}


def _object_points():
    obj = np.zeros((PATTERN[0] * PATTERN[1], 3), np.float64)
    obj[:, :2] = np.mgrid[0:PATTERN[0], 0:PATTERN[1]].T.reshape(-1, 2)  # OpenCV order, row by row
    return obj


@dataclass
class OpenCVFit:
    """An OpenCV calibration: camera matrix ``K``, coefficients ``dist``, reprojection RMS."""

    kind: str
    K: np.ndarray
    dist: np.ndarray
    reprojection_rms_px: float
    wall_time_s: float

    def undistort(self, corners: np.ndarray) -> np.ndarray:
        """Corrected (N, 2) pixel positions with ``P = K`` and :data:`UNDISTORT_CRITERIA`."""
        src = np.asarray(corners, np.float64).reshape(-1, 1, 2)
        if self.kind == "opencv-fisheye":
            out = cv2.fisheye.undistortPoints(src, self.K, self.dist, P=self.K, criteria=UNDISTORT_CRITERIA)
        else:
            out = cv2.undistortPoints(src, self.K, self.dist, P=self.K, criteria=UNDISTORT_CRITERIA)
        return out.reshape(-1, 2).astype(np.float64)


def opencv_fit(train: Sequence[np.ndarray], image_size, kind: str = "opencv-5coef") -> OpenCVFit:
    """Calibrate with OpenCV on training corners (board object points in squares).

    Raises ``cv2.error`` when OpenCV fails (the fisheye model may not converge).
    """
    if kind not in OPENCV_KINDS:
        raise ValueError(f"expected kind in {list(OPENCV_KINDS)}, got {kind!r}")
    obj = _object_points()
    size = (int(image_size[0]), int(image_size[1]))
    t0 = time.perf_counter()
    if kind == "opencv-fisheye":
        objs = [obj.reshape(-1, 1, 3) for _ in train]
        imgs = [np.asarray(c, np.float64).reshape(-1, 1, 2) for c in train]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        rms, K, D, _, _ = cv2.fisheye.calibrate(objs, imgs, size, np.eye(3), np.zeros(4),
                                                flags=flags, criteria=crit)
    else:
        flags = cv2.CALIB_RATIONAL_MODEL if kind == "opencv-rational" else 0
        objs = [obj.astype(np.float32) for _ in train]
        imgs = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in train]
        rms, K, D, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None, flags=flags)
    return OpenCVFit(kind, np.asarray(K, np.float64), np.asarray(D, np.float64), float(rms),
                     time.perf_counter() - t0)


def opencv_row(kind: str, train, holdout, image_size) -> dict:
    """One result row for an OpenCV model (``ok`` False with ``error`` when OpenCV fails)."""
    row = {"method": "opencv", "model": kind, "description": OPENCV_KINDS[kind]}
    try:
        c0 = time.process_time()
        fit = opencv_fit(train, image_size, kind)
        row["cpu_time_s"] = time.process_time() - c0
        h_corr = [fit.undistort(c) for c in holdout]
        t_corr = [fit.undistort(c) for c in train]
        row.update({
            "ok": bool(all(np.isfinite(c).all() for c in h_corr + t_corr)),
            "holdout": measure(h_corr, holdout),
            "train": measure(t_corr, train),
            "reprojection_rms_px": fit.reprojection_rms_px,
            "wall_time_s": fit.wall_time_s,
            "K": fit.K.tolist(),
            "dist": fit.dist.ravel().tolist(),
        })
    except (cv2.error, ValueError) as exc:  # ValueError: a non-finite correction in measure()
        row.update({"ok": False, "error": str(exc).strip().splitlines()[-1][:300]})
    return row


def unbend_row(train_lines, holdout_lines, image_size, model: str = "R3P2", optimizer: str = "least-squares",
               measure_name: str = "rms", gain: str = "none", criteria=None, scaling: str = "thesis") -> dict:
    """One result row for an unbend forward fit.

    ``ok`` is False when the fit fails :func:`~unbend.calib.calibrate.check_forward` (centre off
    the frame, fold; ``error`` says why) or gives non-finite straightness; the straightness is still
    recorded when it can be computed.
    """
    from .calibrate import CalibrationFailed, check_forward, fit_forward
    from .measures import straightness

    row = {"method": "unbend", "model": model, "optimizer": optimizer, "measure": measure_name,
           "gain": gain, "scaling": scaling}
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        ff = fit_forward(train_lines, image_size, model, gain, optimizer, measure_name, scaling, criteria)
    except (UnbendError, ValueError, FloatingPointError) as exc:
        row.update({"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300],
                    "wall_time_s": time.perf_counter() - t0})
        return row
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    res = ff.result
    row.update({"iterations": int(res.iterations), "nfev": int(res.nfev), "converged": bool(res.converged),
                "message": str(res.message)[:200], "optimizer_wall_time_s": float(res.wall_time),
                "wall_time_s": wall, "cpu_time_s": cpu, "objective": res.fun if math.isfinite(res.fun) else None,
                "centre": list(ff.model.centre), "parameters": ff.parameters})
    ok, err = True, None
    try:
        check_forward(ff.model, image_size, ff.spec.free_centre)
    except CalibrationFailed as exc:
        ok, err = False, str(exc)
    for part, ls in (("train", train_lines), ("holdout", holdout_lines)):
        try:
            s = straightness(ls.corrected_lines(ff.model), ls.lines)
            row[part] = {"rms_px": s["rms"], "max_px": s["max"], "lines": s["n_lines"],
                         "points": s["n_points"]}
        except ValueError as exc:
            ok, err = False, err or f"straightness: {exc}"
            row[part] = None
    row["ok"] = ok
    if err:
        row["error"] = err[:300]
    return row

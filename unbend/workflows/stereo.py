"""Stereo pairs: correcting left/right files, side-by-side frames, and the rectification check.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV).

How files are paired
--------------------
A file belongs to the left camera when its *name* (not its directory)
contains ``left`` and not ``right`` (case-insensitive), to the right camera
the other way round: ``left01.jpg`` / ``right01.jpg``, ``cam_Left_0003.png`` /
``cam_Right_0003.png``.  Its partner is the same name with that word swapped
(same case: ``left`` -> ``right``, ``Left`` -> ``Right``, ``LEFT`` -> ``RIGHT``)
in the same input directory.  A file whose name says neither (or both) is an
error naming it, before anything is written.  :func:`correct_pair` corrects
each file with its own side's calibration into the output directory under
its own (relative) name, so outputs keep their ``left``/``right`` names;
files without a partner are corrected too and listed as ``unpaired``.

Side-by-side frames
-------------------
:class:`SideBySide` corrects a frame ``[left | right]`` (width ``2 W``) half by
half, each with its own calibration of size ``W x H``.

The rectification check
-----------------------
:func:`check_pair` takes chessboard pairs and measures what rectification
promises: the same corner sits on the same row in both rectified images.
For every pair where the board is found in both images it reports the row
difference ``y_left - y_right`` of each corner (RMS and max of ``|dy|`` over
all corners of all pairs, pixels of the rectified images) for:

* ``unbend``: both images corrected by the engine, corners detected in the
  corrected images;
* ``opencv``: both images remapped with OpenCV's own maps
  (``cv2.initUndistortRectifyMap`` / ``cv2.fisheye.initUndistortRectifyMap``
  with the same ``K, D, R, P``, float32 maps, ``cv2.remap`` bilinear),
  corners detected the same way;
* ``points``: the corners detected in the *raw* images, taken through the
  exact float64 inverse of each model (``undistort``): the rectification
  itself, without resampling or re-detection.

Corners are detected by :func:`detect_board` (``findChessboardCornersSB``,
retried with the classic detector when the corners found are not a smooth
grid -- SB can take a column from the board's edge); a
detector may start a board from any of its four corners, so the right
board's corners are matched to the left's by :func:`match_corners` (of the
four orders, the one whose disparities vary least), for every method alike.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path, PurePath

import numpy as np

from ..errors import CalibrationError, ImageError

__all__ = ["side_of", "partner_name", "split_sides", "correct_pair", "SideBySide", "check_pair",
           "pair_images", "opencv_maps"]

_WORD = re.compile(r"left|right", re.IGNORECASE)


def side_of(path) -> str | None:
    """``"left"``, ``"right"`` or None (the name says neither, or both)."""
    name = PurePath(str(path)).name.lower()
    has_l, has_r = "left" in name, "right" in name
    if has_l == has_r:
        return None
    return "left" if has_l else "right"


def partner_name(name: str) -> str:
    """``name`` with its (first) ``left``/``right`` swapped, case kept."""
    m = _WORD.search(name)
    if m is None:
        raise ValueError(f"{name}: names neither left nor right")
    word = m.group(0)
    other = "right" if word.lower() == "left" else "left"
    if word.isupper():
        other = other.upper()
    elif word[0].isupper():
        other = other.capitalize()
    return name[:m.start()] + other + name[m.end():]


def split_sides(pairs):
    """``(left, right, unpaired)`` of ``(path, rel)`` pairs by name (module
    docstring); :class:`ImageError` for a name that says neither side."""
    left, right = [], []
    for p, rel in pairs:
        s = side_of(rel)
        if s is None:
            raise ImageError(f"{p}: the name says neither left nor right (or both); pairs are "
                             f"told apart by 'left'/'right' in the file name")
        (left if s == "left" else right).append((p, rel))
    names = {str(rel) for _, rel in left + right}
    unpaired = [str(p) for p, rel in left + right
                if str(PurePath(rel).with_name(partner_name(PurePath(rel).name))) not in names]
    return left, right, unpaired


def _load(cal):
    from ..calib.calfile import Calibration, load_calibration

    return cal if isinstance(cal, Calibration) else load_calibration(cal)


def correct_pair(inputs, left_cal, right_cal, outdir, *, recursive: bool = False, **kw):
    """Correct left/right image files (paired by name, module docstring)
    into ``outdir``, each with its own side's calibration.

    ``inputs``: files, directories and globs as for
    :func:`~unbend.workflows.batch.correct_files`; ``kw``: its options.
    Every output is planned (no input overwritten, no two inputs onto one
    output) and both calibrations are loaded before anything is written.
    Returns ``(report, unpaired)``: one merged
    :class:`~unbend.workflows.batch.BatchReport` and the inputs without a
    partner.  Ctrl-C raises :class:`~unbend.workflows.batch.BatchInterrupted`
    with the merged report so far.
    """
    from .batch import BatchInterrupted, BatchReport, _without_earlier_outputs, correct_files, \
        plan_outputs
    from .inputs import expand_inputs

    t0 = time.perf_counter()
    lcal, rcal = _load(left_cal), _load(right_cal)
    items = list(inputs)
    pairs = _without_earlier_outputs(expand_inputs(items, recursive=recursive), items, outdir)
    if not pairs:
        raise ImageError("no image files found in the inputs")
    left, right, unpaired = split_sides(pairs)
    plan_outputs(pairs, outdir)     # the whole set at once: refuses before any work
    merged = None
    progress = kw.pop("progress", None)
    done = [0]

    def step(result, _done, _total):    # one count over both sides
        done[0] += 1
        progress(result, done[0], len(pairs))

    for side, cal in ((left, lcal), (right, rcal)):
        if not side:
            continue
        try:
            rep = correct_files(side, cal, outdir, progress=step if progress else None, **kw)
        except BatchInterrupted as e:
            raise BatchInterrupted(_merge(merged, e.report, t0)) from None
        merged = _merge(merged, rep, t0)
    return merged if merged is not None else BatchReport(outdir=str(outdir)), unpaired


def _merge(a, b, t0):
    if a is None:
        b.seconds = time.perf_counter() - t0
        return b
    for k in ("ok", "failed", "skipped", "cancelled"):
        getattr(a, k).extend(getattr(b, k))
    a.engines.extend(b.engines)
    a.interrupted = a.interrupted or b.interrupted
    a.seconds = time.perf_counter() - t0
    return a


# ------------------------------------------------------------ side by side
@dataclass
class _Frame:
    image_size: tuple


class SideBySide:
    """Correct side-by-side frames ``[left | right]``: each half with its own
    calibration (both ``W x H``; the frame is ``2W x H``).

    Quacks like an :class:`~unbend.host.engine.Undistorter` where
    :func:`~unbend.workflows.video.correct_video` needs it (``calibration.
    image_size``, ``channels``, ``dtype``, ``device``, ``__call__(frame,
    out)``), so ``correct_video(..., undistorter=SideBySide(l, r))`` works.
    Engine options (``channels``, ``dtype``, ``border``...) go to both.
    """

    def __init__(self, left_cal, right_cal, **engine_kw):
        from ..host.engine import Undistorter

        lcal, rcal = _load(left_cal), _load(right_cal)
        if tuple(lcal.image_size) != tuple(rcal.image_size):
            raise CalibrationError(
                f"{rcal.source or 'right calibration'}: image size {rcal.image_size[0]}x"
                f"{rcal.image_size[1]}, but the left one is {lcal.image_size[0]}x"
                f"{lcal.image_size[1]}; the halves of a side-by-side frame are the same size")
        engine_kw.setdefault("channels", 1)      # fixed formats: channels, dtype read below
        engine_kw.setdefault("dtype", np.uint8)
        self.left = Undistorter(lcal, **engine_kw)
        self.right = Undistorter(rcal, device=self.left.queue, **{k: v for k, v in engine_kw.items()
                                                                  if k != "device"})
        w, h = lcal.image_size
        self.half_width = int(w)
        self.calibration = _Frame((2 * int(w), int(h)))
        self.channels = self.left.channels
        self.dtype = self.left.dtype
        self.device = self.left.device

    def __call__(self, frame, out=None):
        frame = np.asarray(frame)
        w = self.half_width
        W, H = self.calibration.image_size
        if frame.shape[:2] != (H, W):
            raise ImageError(f"frame: expected {W}x{H} (two {w}x{H} halves), got "
                             f"{frame.shape[1] if frame.ndim > 1 else '?'}x{frame.shape[0]}")
        if out is None:
            out = np.empty_like(frame, dtype=self.dtype)
        self.left(frame[:, :w], out[:, :w])
        self.right(frame[:, w:], out[:, w:])
        return out


# ------------------------------------------------------------ check
def opencv_maps(model, size):
    """OpenCV's own float32 maps for an ``opencv`` / ``opencv-fisheye`` model
    (``R``, ``P`` included)."""
    import cv2

    R = np.eye(3) if model.R is None else np.asarray(model.R)
    P = model.projection
    if model.kind == "opencv-fisheye":
        return cv2.fisheye.initUndistortRectifyMap(model.K, np.asarray(model.dist), R, P,
                                                   tuple(size), cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(model.K, np.asarray(model.dist), R, P, tuple(size),
                                       cv2.CV_32FC1)


def pair_images(images, recursive: bool = False):
    """``[(left_path, right_path)]`` from files/directories/globs, paired by name."""
    from .inputs import expand_inputs

    pairs = expand_inputs(list(images), recursive=recursive)
    left, right, _ = split_sides(pairs)
    by_rel = {str(rel): p for p, rel in right}
    out = []
    for p, rel in left:
        q = by_rel.get(str(PurePath(rel).with_name(partner_name(PurePath(rel).name))))
        if q is not None:
            out.append((Path(p), Path(q)))
    if not out:
        raise ImageError("no left/right pairs among the inputs (pairs are named like left01.jpg "
                         "and right01.jpg)")
    return out


def _orderings(c, pattern):
    """The four orders a detector may report a ``cols x rows`` board in."""
    g = c.reshape(pattern[1], pattern[0], 2)
    return [g, g[::-1, ::-1], g[:, ::-1], g[::-1, :]]


def match_corners(cl, cr, pattern):
    """``cr`` in the order of ``cl``: of the four orders a detector may start
    a board from (any corner of it), the one whose disparities ``cl - cr``
    vary least (the same corner in both images has a smooth disparity)."""
    best, score = None, np.inf
    for g in _orderings(cr, pattern):
        g = g.reshape(-1, 2)
        d = cl - g
        s = float(np.std(d[:, 0]) + np.std(d[:, 1]))
        if s < score:
            best, score = g, s
    return best


def grid_irregularity(c, pattern) -> float:
    """Largest second difference of a board's corners along its rows and
    columns, over the median corner spacing: 0.05-0.15 on the OpenCV stereo
    images (perspective and lens distortion, raw or rectified); a corner found
    off the grid (a column taken from the board's edge) gives 0.5 or more."""
    g = np.asarray(c, dtype=np.float64).reshape(pattern[1], pattern[0], 2)
    step = np.concatenate([np.hypot(*np.diff(g, axis=1).reshape(-1, 2).T),
                           np.hypot(*np.diff(g, axis=0).reshape(-1, 2).T)])
    d2 = [np.abs(np.diff(g, 2, axis=a)).max() for a in (0, 1) if g.shape[a] >= 3]
    return float(max(d2) / np.median(step)) if d2 else 0.0


#: above this grid_irregularity a detection is retried with the classic detector
MAX_IRREGULARITY = 0.3


def detect_board(img, pattern):
    """:func:`~unbend.calib.detect.detect_chessboard`, checked: a board whose
    corners are not a smooth grid (:func:`grid_irregularity` above
    :data:`MAX_IRREGULARITY`) is detected again with the classic detector,
    and dropped (None) if that is not a smooth grid either."""
    from ..calib.detect import detect_chessboard

    c = detect_chessboard(img, pattern)
    if c is not None and grid_irregularity(c, pattern) > MAX_IRREGULARITY:
        c = detect_chessboard(img, pattern, method="classic")
        if c is not None and grid_irregularity(c, pattern) > MAX_IRREGULARITY:
            c = None
    return c


def _dy(cl, cr, pattern=(9, 6)):
    """Row differences of the same corners (``match_corners``)."""
    if cl is None or cr is None:
        return None
    return cl[:, 1] - match_corners(cl, cr, pattern)[:, 1]


@dataclass
class _Acc:
    dy: list = field(default_factory=list)
    pairs: int = 0

    def add(self, d):
        if d is not None and np.all(np.isfinite(d)):
            self.dy.append(d)
            self.pairs += 1

    def result(self) -> dict:
        if not self.dy:
            return {"pairs": 0, "corners": 0, "rms_px": None, "max_px": None}
        d = np.concatenate(self.dy)
        return {"pairs": self.pairs, "corners": int(d.size),
                "rms_px": float(np.sqrt(np.mean(d * d))), "max_px": float(np.abs(d).max()),
                "mean_px": float(d.mean())}


def check_pair(left_cal, right_cal, images, pattern=(9, 6), device=None,
               recursive: bool = False, progress=None) -> dict:
    """The rectification check of a stereo pair on chessboard image pairs
    (module docstring).  Returns ``{"pairs": n, "pattern": [c, r],
    "unbend": {...}, "opencv": {...}, "points": {...}, "per_pair": [...]}``
    where each method gives ``pairs`` (board found in both images),
    ``corners``, ``rms_px``, ``max_px`` and ``mean_px`` of ``y_left -
    y_right`` (pixels of the rectified images).  ``progress(done, total)``
    after each pair."""
    import cv2

    from ..host.engine import Undistorter
    from .batch import read_image

    lcal, rcal = _load(left_cal), _load(right_cal)
    for c in (lcal, rcal):
        if c.opencv is None:
            raise CalibrationError(f"{c.source or 'calibration'}: the rectification check needs "
                                   f"OpenCV-kind calibrations (with R and P), got a Brown one")
    todo = pair_images(images, recursive)
    engines: dict = {}
    maps = {side: opencv_maps(c.opencv, c.image_size) for side, c in (("left", lcal),
                                                                      ("right", rcal))}
    acc = {k: _Acc() for k in ("unbend", "opencv", "points")}
    per_pair = []
    t0 = time.perf_counter()
    for i, (lp, rp) in enumerate(todo):
        found: dict = {}
        for side, path, cal in (("left", lp, lcal), ("right", rp, rcal)):
            img = read_image(path)
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3
                                   else cv2.COLOR_BGRA2GRAY)
            if img.dtype != np.uint8:
                raise ImageError(f"{path}: the check reads 8-bit images, got {img.dtype.name}")
            h, w = img.shape
            if (w, h) != tuple(cal.image_size):
                raise ImageError(f"{path}: image is {w}x{h}, the {side} calibration is for "
                                 f"{cal.image_size[0]}x{cal.image_size[1]}")
            if side not in engines:
                engines[side] = Undistorter(cal, channels=1, dtype=np.uint8, device=device)
            ours = engines[side](img)
            theirs = cv2.remap(img, maps[side][0], maps[side][1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT)
            raw = detect_board(img, pattern)
            pts = None
            if raw is not None:
                r = cal.opencv.undistort(raw[:, 0], raw[:, 1])
                pts = np.where(r.converged[:, None], np.stack([r.x, r.y], -1), np.nan)
            found[side] = {"unbend": detect_board(ours, pattern),
                           "opencv": detect_board(theirs, pattern), "points": pts}
        row = {"left": str(lp), "right": str(rp)}
        for k in acc:
            d = _dy(found["left"][k], found["right"][k], pattern)
            acc[k].add(d)
            row[k] = None if d is None else {"rms_px": float(np.sqrt(np.mean(d * d))),
                                             "max_px": float(np.abs(d).max())}
        per_pair.append(row)
        if progress is not None:
            progress(i + 1, len(todo))
    return {"pairs": len(todo), "pattern": list(pattern),
            **{k: a.result() for k, a in acc.items()},
            "per_pair": per_pair, "seconds": time.perf_counter() - t0,
            "statistic": "row difference y_left - y_right of the same chessboard corner, pixels "
                         "of the rectified images: RMS and max |dy| over every corner of every "
                         "pair where both boards are found"}


def opencv_stereo_calibration(pairs, pattern=(9, 6), square: float = 1.0, flags: int | None = None,
                              alpha: float = 0.0) -> dict:
    """Calibrate a stereo pair with OpenCV, as its ``stereo_calib`` sample does:
    ``cv2.calibrateCamera`` for each camera (5 coefficients), then
    ``cv2.stereoCalibrate`` (``CALIB_FIX_INTRINSIC`` by default) and
    ``cv2.stereoRectify`` (``CALIB_ZERO_DISPARITY``, ``alpha``).

    ``pairs``: ``[(left_path, right_path)]`` of chessboard images (``pattern``
    inner corners, ``square`` board units); pairs where either board is not
    found are left out.  Returns ``{"image_size", "pairs_used", "K1", "D1",
    "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q", "rms": {"left",
    "right", "stereo"}}`` (float64 arrays; RMS reprojection errors, px)."""
    import cv2

    from ..calib.detect import read_gray

    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square
    pl, pr, used, size = [], [], [], None
    for lp, rp in pairs:
        gl, gr = read_gray(lp), read_gray(rp)
        if size is None:
            size = (gl.shape[1], gl.shape[0])
        if (gl.shape[1], gl.shape[0]) != size or (gr.shape[1], gr.shape[0]) != size:
            raise ImageError(f"{lp} / {rp}: every image of a pair set must be {size[0]}x{size[1]}")
        cl, cr = detect_board(gl, pattern), detect_board(gr, pattern)
        if cl is None or cr is None:
            continue
        cr = match_corners(cl, cr, pattern)
        pl.append(cl.astype(np.float32).reshape(-1, 1, 2))
        pr.append(cr.astype(np.float32).reshape(-1, 1, 2))
        used.append((str(lp), str(rp)))
    if len(used) < 3:
        raise ImageError(f"the board was found in both images of only {len(used)} pair(s); "
                         f"stereo calibration needs at least 3")
    objs = [obj] * len(used)
    e1, K1, D1, _, _ = cv2.calibrateCamera(objs, pl, size, None, None)
    e2, K2, D2, _, _ = cv2.calibrateCamera(objs, pr, size, None, None)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-5)
    f = cv2.CALIB_FIX_INTRINSIC if flags is None else flags
    es, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(objs, pl, pr, K1, D1, K2, D2, size,
                                                          criteria=crit, flags=f)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T,
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    return {"image_size": size, "pairs_used": used,
            "K1": K1, "D1": D1.ravel(), "K2": K2, "D2": D2.ravel(), "R": R, "T": T.ravel(),
            "R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q,
            "rms": {"left": float(e1), "right": float(e2), "stereo": float(es)}}

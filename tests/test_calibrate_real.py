"""Real chessboards (shared/data): unbend's default calibration against cv2.calibrateCamera.

Method (unbend/calib/opencv_compare.py): 9x6 corners by findChessboardCornersSB (EXHAUSTIVE |
ACCURACY, not refined) in natural file order; the even-indexed detections (0-based) train, the
odd-indexed are held out.  unbend: model R3P2, least-squares, measure rms (the CLI defaults).
OpenCV: calibrateCamera, 5-coefficient and CALIB_RATIONAL_MODEL, on the same detections; held-out
corners corrected by cv2.undistortPoints with P = K and (COUNT | EPS, 100, 1e-12).  Both measured
by the length-normalised straightness (RMS, source px) of the held-out rows and columns.

Measured when written (OpenCV 5.1.0):

=============  =====  =========  ==============  ===============  ==============
set            raw    unbend     OpenCV 5-coef   OpenCV rational  OpenCV fisheye
=============  =====  =========  ==============  ===============  ==============
opencv left    0.660  0.1044     0.1113          0.1122           0.1135
lane camera    0.999  0.4247     0.4306          0.4378           0.4203
=============  =====  =========  ==============  ===============  ==============

(the fisheye model is in bench/compare_opencv.py only: on the lane camera it beats unbend's
default R3P2 by 1 %.)
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from unbend.calib import calibrate as C
from unbend.calib import opencv_compare as O

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

pytestmark = pytest.mark.skipif(
    not all((DATA / s["folder"]).is_dir() for s in O.REAL_SETS.values()),
    reason=f"real calibration images not found in {DATA} (see shared/data/README.md)")

#: Measured held-out straightness (px), unbend default and the best of OpenCV 5-coef/rational.
MEASURED = {"opencv_left": (0.1044, 0.1113), "lane_camera": (0.4247, 0.4306)}


@pytest.fixture(scope="module")
def detections():
    """Both sets detected once per session (about 2 s + 5 s)."""
    return {name: O.detect_set(DATA, name) for name in O.REAL_SETS}


def test_detections_in_natural_order(detections):
    left = detections["opencv_left"]
    assert left.image_size == (640, 480) and len(left.paths) == 13
    assert left.paths[:3] == ["left01.jpg", "left02.jpg", "left03.jpg"]
    lane = detections["lane_camera"]
    assert lane.image_size == (1280, 720)
    assert sorted(lane.skipped) == ["calibration15.jpg", "calibration7.jpg"]  # 1281 x 721
    idx = [int(p[len("calibration"):-len(".jpg")]) for p in lane.paths]
    assert idx == sorted(idx) and len(idx) >= 14                             # 16 measured
    train, hold = lane.split()
    assert len(train) == (len(idx) + 1) // 2 and len(hold) == len(idx) // 2


def test_opencv_undistort_points_converged(detections):
    """The tight criterion makes undistortPoints an exact inverse: projecting its output back
    through the OpenCV model returns the detected corners (1e-6 px), so OpenCV is measured at its
    best and not with its default 5 fixed iterations."""
    for name, det in detections.items():
        train, hold = det.split()
        for kind in ("opencv-5coef", "opencv-rational"):
            fit = O.opencv_fit(train, det.image_size, kind)
            for c in hold:
                u = fit.undistort(c)
                K = fit.K
                xn = np.stack([(u[:, 0] - K[0, 2]) / K[0, 0], (u[:, 1] - K[1, 2]) / K[1, 1],
                               np.ones(len(u))], -1)
                back, _ = cv2.projectPoints(xn, np.zeros(3), np.zeros(3), K, fit.dist)
                assert np.abs(back.reshape(-1, 2) - c).max() < 1e-6, (name, kind)


@pytest.mark.parametrize("name", list(O.REAL_SETS))
def test_unbend_default_beats_opencv_on_held_out_corners(detections, name):
    det = detections[name]
    train, hold = det.split()
    ltr, lho = O.lines_of(train), O.lines_of(hold)
    row = O.unbend_row(ltr, lho, det.image_size)                # R3P2, least-squares, rms
    assert row["ok"] and row["converged"]
    ours = row["holdout"]["rms_px"]
    if name == "opencv_left":  # the calibrator's own report agrees (skipped on the lane
        # camera: its inverse report over 1280 x 720 pixels costs 10 s)
        cal = C.calibrate_lines(ltr, det.image_size, holdout=lho)
        assert cal.fit["straightness"]["holdout"]["after"]["rms_px"] == pytest.approx(ours, rel=1e-9)
    opencv = {k: O.opencv_row(k, train, hold, det.image_size) for k in ("opencv-5coef", "opencv-rational")}
    assert all(r["ok"] for r in opencv.values())
    best = min(r["holdout"]["rms_px"] for r in opencv.values())
    raw = O.measure(hold, hold)["rms_px"]
    assert ours < best, (name, ours, {k: r["holdout"]["rms_px"] for k, r in opencv.items()})
    assert ours < 0.45 * raw
    # regression guard on the measured figures (detector or optimiser changes show up here)
    m_ours, m_best = MEASURED[name]
    assert ours == pytest.approx(m_ours, abs=0.005)
    assert best == pytest.approx(m_best, abs=0.005)


@pytest.mark.parametrize("refine", [False, True], ids=["sb-corners", "refined-corners"])
def test_cli_default_pipeline_beats_every_opencv_model(refine):
    """The CLI's default pipeline (R3P2, least-squares, rms, rows + columns + diagonals as plumb
    lines) against all three OpenCV models, fisheye included, on the same detections, both with
    plain SB corners (shared/data/README.md protocol) and refined corners (the CLI default).

    Measured when written (held-out rows and columns, RMS source px):
    sb: left 0.1069 vs best OpenCV 0.1113 (5-coef); lane 0.4176 vs 0.4203 (fisheye).
    refined: left 0.0792 vs 0.0847 (5-coef); lane 0.4393 vs 0.4406 (fisheye).
    """
    from unbend.calib.detect import chessboard_lines, corners_to_lines
    from unbend.calib.measures import straightness

    for name in O.REAL_SETS:
        d = O.detect_set(DATA, name, refine=refine)
        train, hold = d.split()
        T = C.LineSet([l for c in train for l in chessboard_lines(c, (9, 6))])
        H = C.LineSet([l for c in hold for l in corners_to_lines(c, (9, 6))])
        ff = C.fit_forward(T, d.image_size)
        ours = straightness(H.corrected_lines(ff.model), H.lines)["rms"]
        best = min(r["holdout"]["rms_px"] for r in
                   (O.opencv_row(k, train, hold, d.image_size) for k in O.OPENCV_KINDS) if r.get("ok"))
        raw = straightness(H.lines)["rms"]
        assert ours < best < raw, (name, refine, ours, best)


# ------------------------------------------------------------------ wide-angle and fisheye sets
from unbend.calib import wide_compare as W  # noqa: E402

WIDE = ("donkey_wide", "ricoh_fisheye", "boofcv_fisheye")
#: held-out straightness of unbend's default (--model auto) over the best OpenCV model (5-coef,
#: rational, thin prism, 14-coef, fisheye), measured when written (CLI-default refined corners,
#: OpenCV 5.1, corners refined with per-corner windows): donkey 0.0792 / 0.0882 (fisheye; ratio
#: 0.898), ricoh 0.4251 / 0.6177 (rational; 0.688), boofcv 0.3397 / 1.1759 (thin prism; 0.289);
#: cv2.fisheye.calibrate does not start on the two 180-degree sets.  The bounds leave room for
#: another OpenCV build's figures.
WIDE_RATIO = {"donkey_wide": 0.92, "ricoh_fisheye": 0.75, "boofcv_fisheye": 0.35}


@pytest.fixture(scope="module")
def wide():
    """Each wide set detected once (refined corners, the CLI default), unbend's default model
    selection trained on the even-indexed images, every OpenCV model on the same corners."""
    pytest.importorskip("cv2")
    if not all((DATA / W.WIDE_SETS[n][0]).is_dir() for n in WIDE):
        pytest.skip("wide-angle sets not in shared/data")
    from unbend.calib.auto import calibrate_auto

    out = {}
    for name in WIDE:
        det = W.detect(DATA, name)
        train, hold = det.split()
        T = W.train_lines(train, det.pattern)
        H = W.holdout_lines(hold, det.pattern)
        cal = calibrate_auto(T, det.image_size, holdout=H, inverse="R3P2")
        ocv = {k: W.opencv_row(k, train, hold, det.image_size, det.pattern) for k in W.OPENCV_MODELS}
        out[name] = (det, cal, ocv, C.line_straightness(H)["rms_px"])
    return out


@pytest.mark.parametrize("name", WIDE)
def test_auto_default_beats_every_opencv_model_on_wide_and_fisheye_sets(wide, name):
    det, cal, ocv, raw = wide[name]
    ours = cal.fit["straightness"]["holdout"]["after"]
    best = min(r["holdout"]["rms_px"] for r in ocv.values() if r["ok"])
    assert ours["rms_px"] < WIDE_RATIO[name] * best, (name, ours, {k: r.get("holdout") for k, r in ocv.items()})
    assert ours["rms_px"] < 0.2 * raw
    # a held-out corner without a perspective image is left out: at most 1 % of them here
    assert ours.get("excluded_points", 0) <= 0.01 * ours["points"]
    ms = cal.fit["model_selection"]
    assert ms["chosen"]["model"] == cal.fit["model"] and ms["folds"] == 3
    assert sum(bool(r.get("chosen")) for r in ms["candidates"]) == 1


def test_fisheye_sets_defeat_opencv_fisheye_defaults(wide):
    """As shared/data/README.md says: cv2.fisheye.calibrate does not start on the 180-degree
    sets with its defaults; unbend's correction there is a fisheye family the engine runs."""
    for name in ("ricoh_fisheye", "boofcv_fisheye"):
        det, cal, ocv, raw = wide[name]
        assert not ocv["opencv-fisheye"]["ok"]
        assert getattr(cal.forward, "kind", "brown") in ("kannala-brandt", "division")
        inv, dom = cal.inverse_for("same")               # the engine's closed form
        assert dom["framing"] == "same"
        assert cal.fit["inverse_error"]["frame"]["refine2"]["max_px"] < 1e-3


def test_verdict_flags_a_grid_found_inside_a_bigger_board(tmp_path, capsys):
    """A 7x5 grid looked for in 9x6 boards is found in most of them, fits far worse and gets
    `verdict: poor` (--strict makes it an error, the file is still written to be inspected)."""
    from unbend.cli.main import main

    imgs = sorted(str(p) for p in (DATA / "opencv_stereo_9x6").glob("left0[1-6].jpg"))
    out = tmp_path / "c.json"
    rc = main(["calibrate", *imgs, "--pattern", "7x5", "--model", "R3P2", "-o", str(out), "-q",
               "--strict"])
    text = capsys.readouterr()
    assert rc != 0 and "verdict" in text.err and "poor" in text.err
    assert out.exists()
    rc = main(["calibrate", *imgs, "--pattern", "7x5", "--model", "R3P2", "-o", str(out), "-q"])
    text = capsys.readouterr().out
    assert rc == 0 and "verdict: poor" in text and "worst training line" in text

"""Tests of unbend.calib.detect (chessboard detection, plumb lines, line files)."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from unbend.calib import detect as D
from unbend.calib import measures as M
from unbend.calib import synthetic as S
from unbend.errors import CalibrationError, ImageError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
STEREO = DATA / "opencv_stereo_9x6"
needs_data = pytest.mark.skipif(
    not (STEREO / "left01.jpg").is_file(),
    reason=f"real calibration images not found at {STEREO} (shared/data is not in the repository)",
)

W, H = 640, 480

# Local Brown lens (Eq 2-1, distorted -> undistorted), barrel, ~21 px at the frame corners.
XC, YC = 322.3, 237.6
K1, K2, P1, P2 = 3e-7, 2e-13, 4e-7, -3e-7


def forward(xd, yd):
    x = xd - XC
    y = yd - YC
    r2 = x * x + y * y
    rad = K1 * r2 + K2 * r2 * r2
    return (xd + x * rad + P1 * (r2 + 2 * x * x) + 2 * P2 * x * y,
            yd + y * rad + 2 * P1 * x * y + P2 * (r2 + 2 * y * y))


def corner_rms(found, truth):
    """RMS distance (px) to the truth, allowing for the detectors' 180-degree order ambiguity."""
    a = np.sqrt(((found - truth) ** 2).sum(axis=1).mean())
    b = np.sqrt(((found[::-1] - truth) ** 2).sum(axis=1).mean())
    return float(min(a, b))


# --------------------------------------------------------------------------------------------
# real images
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def left_paths():
    return sorted(STEREO.glob("left*.jpg"))


@pytest.fixture(scope="module")
def left_sb(left_paths):
    return D.detect_images(left_paths, (9, 6), method="sb")


@needs_data
def test_left01_finds_54_corners():
    img = D.read_gray(STEREO / "left01.jpg")
    assert img.shape == (480, 640) and img.dtype == np.uint8
    c = D.detect_chessboard(img, (9, 6))
    assert c is not None and c.shape == (54, 2) and c.dtype == np.float64
    assert (c[:, 0] > 0).all() and (c[:, 0] < 639).all() and (c[:, 1] > 0).all() and (c[:, 1] < 479).all()
    # colour input gives the same corners
    colour = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    assert np.allclose(D.detect_chessboard(colour, (9, 6)), c)
    # the classic detector finds the same board (to detector accuracy, up to order)
    cl = D.detect_chessboard(img, (9, 6), method="classic")
    assert corner_rms(cl, c) < 0.3


@needs_data
def test_raw_straightness_of_left_images_matches_readme(left_sb, left_paths):
    # shared/data/README.md: SB with EXHAUSTIVE|ACCURACY, held-out odd-indexed detections: 0.630 px
    assert left_sb.image_size == (640, 480)
    corners = left_sb.corners()
    assert len(corners) == 12 and len(left_sb.not_found) == 1  # SB misses one of the 13
    odd = [ln for i, c in enumerate(corners) if i % 2 == 1 for ln in D.corners_to_lines(c, (9, 6))]
    s = M.straightness(odd)
    print(f"raw straightness of odd-indexed SB detections: {s['rms']:.4f} px RMS, worst {s['max']:.3f} px")
    assert s["rms"] == pytest.approx(0.630, abs=0.005)
    allrms = M.straightness(left_sb.lines())["rms"]
    assert 0.5 < allrms < 0.8


@needs_data
def test_refine_improves_opencv_calibration_of_left_images(left_sb):
    """Held-out straightness after cv2.calibrateCamera (README protocol), SB vs SB + refine.

    README: 0.094 px with the 5-coefficient model on plain SB corners; measured here 0.0942 px,
    and 0.0797 px with refine_corners.
    """
    obj = np.c_[S.board_corners((9, 6)), np.zeros(54)].astype(np.float32)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)

    def held_out(corner_sets):
        train, test = corner_sets[0::2], corner_sets[1::2]
        _, K, dist, _, _ = cv2.calibrateCamera(
            [obj] * len(train), [c.astype(np.float32).reshape(-1, 1, 2) for c in train], (W, H), None, None)
        raw = [ln for c in test for ln in D.corners_to_lines(c, (9, 6))]
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spelling of the criteria overload
            und = [cv2.undistortPointsIter(c.reshape(-1, 1, 2), K, dist, None, K, crit).reshape(-1, 2) for c in test]
        else:
            und = [cv2.undistortPoints(c.reshape(-1, 1, 2), K, dist, R=None, P=K, criteria=crit).reshape(-1, 2)
                   for c in test]
        cor = [ln for c in und for ln in D.corners_to_lines(c, (9, 6))]
        return M.straightness(cor, raw)["rms"]

    plain = [d.corners for d in left_sb.found]
    refined = [D.refine_corners(D.read_gray(d.path), d.corners, (9, 6)) for d in left_sb.found]
    a, b = held_out(plain), held_out(refined)
    print(f"held-out straightness after calibrateCamera: SB {a:.4f} px, SB + refine {b:.4f} px")
    assert a == pytest.approx(0.094, abs=0.003)
    assert b < a


@needs_data
def test_detect_images_auto_uses_fallback_and_reports_progress(left_paths):
    calls = []
    res = D.detect_images(left_paths[:3], (9, 6), progress=lambda i, n, p: calls.append((i, n, p)))
    assert [c[:2] for c in calls] == [(1, 3), (2, 3), (3, 3)]
    assert calls[-1][2] == str(left_paths[2])
    assert res.image_size == (640, 480) and len(res.images) == 3
    assert all(d.found and d.corners.shape == (54, 2) for d in res.images)
    assert len(res.lines()) == 3 * 15


@needs_data
def test_detect_images_size_mismatch_unreadable_and_not_found(tmp_path):
    img = D.read_gray(STEREO / "left01.jpg")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), img[:240, :320])
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    good = STEREO / "left01.jpg"
    with pytest.raises(ImageError, match=r"small\.png.*640x480.*got 320x240"):
        D.detect_images([good, small], (9, 6))
    res = D.detect_images([good, small, blank], (9, 6), on_size_mismatch="skip")
    assert res.skipped == [(str(small), (320, 240))]
    assert res.not_found == [str(blank)] and len(res.found) == 1
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match="garbage.jpg"):
        D.detect_images([good, garbage], (9, 6))
    with pytest.raises(ImageError, match="missing.png"):
        D.detect_images([tmp_path / "missing.png"], (9, 6))
    with pytest.raises(ValueError, match="on_size_mismatch"):
        D.detect_images([good], (9, 6), on_size_mismatch="ignore")
    with pytest.raises(ValueError, match="single path"):
        D.detect_images(str(good), (9, 6))


# --------------------------------------------------------------------------------------------
# synthetic renders: accuracy against ground truth
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def renders():
    """A fronto-parallel view and two mildly tilted ones (<= 15 degrees), distorted, noisy."""
    rng = np.random.default_rng(21)
    views = [None] + S.random_views(2, (W, H), (9, 6), rng, forward=forward, max_tilt_deg=15.0)
    return [S.render_chessboard_view(forward, (W, H), (9, 6), homography=v, rng=rng) for v in views]


@pytest.fixture(scope="module")
def tilted_renders():
    """Two strongly tilted views (25-40 degrees), distorted, noisy."""
    rng = np.random.default_rng(22)
    views = S.random_views(2, (W, H), (9, 6), rng, forward=forward, min_tilt_deg=25.0, max_tilt_deg=40.0)
    return [S.render_chessboard_view(forward, (W, H), (9, 6), homography=v, rng=rng) for v in views]


def _errors(renders):
    errs = {"sb": [], "classic": [], "sb+refine": []}
    for img, truth in renders:
        errs["sb"].append(corner_rms(D.detect_chessboard(img, (9, 6)), truth))
        errs["classic"].append(corner_rms(D.detect_chessboard(img, (9, 6), method="classic"), truth))
        errs["sb+refine"].append(corner_rms(D.detect_chessboard(img, (9, 6), refine=True), truth))
    return errs


def test_detection_accuracy_on_synthetic_renders(renders):
    errs = _errors(renders)
    for k, v in errs.items():
        print(f"mild views, {k}: corner RMS error per view {np.round(v, 3).tolist()} px")
    # measured: sb 0.023-0.033, classic and sb+refine 0.028-0.034 px RMS
    assert max(errs["sb"]) < 0.1
    assert max(errs["classic"]) < 0.07
    assert max(errs["sb+refine"]) < 0.07


def test_detection_accuracy_on_strongly_tilted_renders(tilted_renders):
    errs = _errors(tilted_renders)
    for k, v in errs.items():
        print(f"tilted views, {k}: corner RMS error per view {np.round(v, 3).tolist()} px")
    # OpenCV's SB detector is biased under strong perspective (measured 0.09 and 0.15 px RMS here);
    # cornerSubPix on a blurred copy is not (measured 0.03 and 0.06 px RMS)
    assert max(errs["sb"]) < 0.3
    assert max(errs["classic"]) < 0.07
    assert max(errs["sb+refine"]) < 0.07


def test_detection_returns_none_without_board():
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (H, W), dtype=np.uint8)
    assert D.detect_chessboard(noise, (9, 6)) is None
    assert D.detect_chessboard(np.full((H, W), 200, np.uint8), (9, 6), method="sb") is None


def test_detect_input_types(renders):
    img, truth = renders[0]
    ref = D.detect_chessboard(img, (9, 6))
    assert np.allclose(D.detect_chessboard(img.astype(np.uint16) * 257, (9, 6)), ref)
    assert corner_rms(D.detect_chessboard(img.astype(np.float64) / 255.0, (9, 6)), truth) < 0.1
    bgra = cv2.cvtColor(img, cv2.COLOR_GRAY2BGRA)
    assert np.allclose(D.detect_chessboard(bgra, (9, 6)), ref)
    assert np.allclose(D.detect_chessboard(img[:, :, None], (9, 6)), ref)


@pytest.mark.parametrize(
    "image, pattern, match",
    [
        (np.zeros((10, 10, 2), np.uint8), (9, 6), "grey"),
        (np.zeros(100, np.uint8), (9, 6), "grey"),
        (np.zeros((4, 4), np.uint8), (9, 6), "at least 8"),
        (np.zeros((50, 50), np.int32), (9, 6), "dtype"),
        (np.full((50, 50), np.nan), (9, 6), "finite"),
        (np.zeros((50, 50), np.uint8), (9,), "pattern"),
        (np.zeros((50, 50), np.uint8), (9, 1), "pattern"),
        (np.zeros((50, 50), np.uint8), (9.0, 6), "pattern"),
    ],
)
def test_detect_bad_input(image, pattern, match):
    with pytest.raises(ValueError, match=match):
        D.detect_chessboard(image, pattern)


def test_detect_bad_method():
    with pytest.raises(ValueError, match="method"):
        D.detect_chessboard(np.zeros((50, 50), np.uint8), (9, 6), method="fast")


# --------------------------------------------------------------------------------------------
# corners_to_lines
# --------------------------------------------------------------------------------------------


def test_corners_to_lines_rows_then_columns():
    rng = np.random.default_rng(1)
    corners = S.board_corners((9, 6)) * 31.7 + [101.3, 77.9] + rng.normal(0, 0.01, (54, 2))
    lines = D.corners_to_lines(corners, (9, 6))
    assert len(lines) == 15
    assert all(ln.shape == (9, 2) for ln in lines[:6]) and all(ln.shape == (6, 2) for ln in lines[6:])
    assert np.array_equal(lines[0], corners[:9]) and np.array_equal(lines[6], corners[::9])
    assert np.array_equal(lines[14], corners[8::9])
    assert M.straightness(lines)["rms"] < 0.02
    # OpenCV's (N, 1, 2) layout is accepted
    assert np.array_equal(D.corners_to_lines(corners[:, None, :], (9, 6))[3], lines[3])
    with pytest.raises(ValueError, match=r"shape \(54, 2\)"):
        D.corners_to_lines(corners[:50], (9, 6))


# --------------------------------------------------------------------------------------------
# line files
# --------------------------------------------------------------------------------------------


def test_save_load_round_trip_exact(tmp_path):
    rng = np.random.default_rng(2)
    lines = [rng.uniform(-10.3, 700.7, (n, 2)) for n in (3, 9, 6, 9)]
    p = tmp_path / "lines.json"
    D.save_lines(p, lines)
    back = D.load_lines(p)
    assert len(back) == 4
    assert all(np.array_equal(a, b) and b.dtype == np.float64 for a, b in zip(lines, back))
    assert json.loads(p.read_text())[1][0] == lines[1][0].tolist()
    # overwrite atomically; no temporary files left behind
    D.save_lines(p, np.stack([lines[1], lines[3]]))
    assert len(D.load_lines(p)) == 2
    assert sorted(os.listdir(tmp_path)) == ["lines.json"]
    assert (p.stat().st_mode & 0o777) != 0o600


@pytest.mark.parametrize(
    "text, match",
    [
        ("not json", r"lines\.json: expected JSON"),
        ('{"a": 1}', r"lines\.json: expected a list of lines, got dict"),
        ("[]", r"lines\.json: expected at least one line"),
        ("[[[1, 2], [3, 4], [5, 6]], 7]", r"lines\.json: line 2: expected a list of \[x, y\] points, got 7"),
        ("[[[1, 2], [3, 4]]]", r"lines\.json: line 1: expected at least 3 points, got 2"),
        (
            '[[[1, 2], [3, 4], [5, 6]], [[1, 2], [3, 4], [5, 6]], [[1, 2], [3, 4], [5, 6], [7, 8], ["a", 1]]]',
            r"lines\.json: line 3 point 5: expected two finite numbers, got \['a', 1\]",
        ),
        ("[[[1, 2], [3, NaN], [5, 6]]]", r"line 1 point 2: expected two finite numbers, got \[3, nan\]"),
        ("[[[1, 2], [3, 4, 5], [5, 6]]]", r"line 1 point 2: expected two finite numbers"),
        ("[[[1, 2], [true, 4], [5, 6]]]", r"line 1 point 2: expected two finite numbers"),
        ("[[[1, 2], [1e400, 4], [5, 6]]]", r"line 1 point 2: expected two finite numbers"),
        ("[[[1, 2], [" + "9" * 400 + ", 4], [5, 6]]]", r"line 1 point 2: expected two finite numbers"),
    ],
)
def test_load_lines_validation(tmp_path, text, match):
    p = tmp_path / "lines.json"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        D.load_lines(p)


def test_load_lines_file_errors(tmp_path):
    with pytest.raises(CalibrationError, match="missing.json"):
        D.load_lines(tmp_path / "missing.json")
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationError, match="bin.json: expected UTF-8"):
        D.load_lines(p)


def test_save_lines_bad_input(tmp_path):
    p = tmp_path / "out.json"
    with pytest.raises(ValueError, match="non-empty list"):
        D.save_lines(p, [])
    with pytest.raises(ValueError, match=r"line 2: expected an \(n, 2\) array with n >= 3"):
        D.save_lines(p, [np.zeros((3, 2)), np.zeros((2, 2))])
    with pytest.raises(ValueError, match="line 1 point 2: expected two finite numbers"):
        D.save_lines(p, [np.array([[0.5, 1.5], [np.inf, 2.0], [3.0, 4.0]])])
    with pytest.raises(CalibrationError, match="nodir"):
        D.save_lines(tmp_path / "nodir" / "x.json", [np.zeros((3, 2))])
    assert not p.exists()


@pytest.fixture(scope="module")
def small_square_renders():
    """Fronto-parallel 8x6 boards of 11 and 13 px squares (a wide lens' far corners, a
    small board), no optical blur, noise 1 grey level."""
    rng = np.random.default_rng(23)
    ident = lambda x, y: (x, y)  # noqa: E731
    return [S.render_chessboard_view(ident, (320, 240), (8, 6), square=sq, rng=rng) for sq in (11.0, 13.0)]


def test_refine_blur_follows_the_square_size(small_square_renders):
    # the pre-blur scales with the window (0.3 x the half window, at most 1.5 px): on small
    # squares a fixed 1.5 px blur mixes the neighbouring edges into the X-junction
    assert D.subpix_blur_sigma(2) == pytest.approx(0.6)
    assert D.subpix_blur_sigma(3) == pytest.approx(0.9)
    assert D.subpix_blur_sigma(5) == D.subpix_blur_sigma(10) == D.SUBPIX_BLUR_SIGMA == 1.5
    for img, truth in small_square_renders:
        c = D.detect_chessboard(img, (8, 6), method="sb")
        assert c is not None
        auto = corner_rms(D.refine_corners(img, c, (8, 6)), truth)
        fixed = corner_rms(D.refine_corners(img, c, (8, 6), blur_sigma=1.5), truth)
        print(f"small squares: corner RMS {auto:.4f} px (blur in proportion), {fixed:.4f} px (1.5 px)")
        assert auto < 0.05  # measured 0.021 and 0.013 px (1.5 px: 0.17 and 0.021 px)
        assert auto < 0.7 * fixed


def test_refine_window_follows_each_corners_squares():
    # a board tilted 45-60 degrees has small squares on one side and large ones on the other:
    # each corner's window is sized by its own neighbours, not by the board's smallest square
    rng = np.random.default_rng(24)
    views = S.random_views(2, (W, H), (9, 6), rng, forward=forward, min_tilt_deg=45.0, max_tilt_deg=60.0)
    for v in views:
        img, truth = S.render_chessboard_view(forward, (W, H), (9, 6), homography=v, rng=rng, blur=0.5)
        c = D.detect_chessboard(img, (9, 6), method="sb")
        assert c is not None
        halves = D._subpix_half_windows(c, (9, 6))
        assert halves.shape == (54,) and halves.min() >= 2 and halves.max() <= 10
        assert halves.max() > halves.min()
        err = corner_rms(D.refine_corners(img, c, (9, 6)), truth)
        print(f"45-60 degree view: windows {halves.min()}..{halves.max()}, corner RMS {err:.4f} px")
        assert err < 0.07  # measured 0.045 and 0.044 px

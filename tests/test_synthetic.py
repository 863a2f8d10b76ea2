"""Tests of unbend.calib.synthetic (rendered chessboards, jig lines, the Newton inverse)."""

import math

import cv2
import numpy as np
import pytest

from unbend.calib import measures as M
from unbend.calib import synthetic as S
from unbend.errors import ConvergenceError

W, H = 640, 480

# A local strong-ish Brown lens (Eq 2-1, pixel units), distorted -> undistorted.  K1 > 0 pushes
# points outward when correcting: barrel distortion, about 21 px at the frame corners.
XC, YC = 322.3, 237.6
K1, K2, P1, P2 = 3e-7, 2e-13, 4e-7, -3e-7


def forward(xd, yd):
    x = xd - XC
    y = yd - YC
    r2 = x * x + y * y
    rad = K1 * r2 + K2 * r2 * r2
    return (xd + x * rad + P1 * (r2 + 2 * x * x) + 2 * P2 * x * y,
            yd + y * rad + 2 * P1 * x * y + P2 * (r2 + 2 * y * y))


def identity(xd, yd):
    return xd + 0.0, yd + 0.0


def test_local_lens_is_barrel():
    xu, yu = forward(np.array([0.0]), np.array([0.0]))
    disp = math.hypot(xu[0] - 0.0, yu[0] - 0.0)
    assert 15 < disp < 30  # visible distortion at the corner
    assert xu[0] < 0 and yu[0] < 0  # correction moves the corner outward


# --------------------------------------------------------------------------------------------
# distort_points
# --------------------------------------------------------------------------------------------


def test_distort_points_round_trip_and_shape():
    rng = np.random.default_rng(1)
    xu = rng.uniform(-20.3, W + 20.7, (7, 11))
    yu = rng.uniform(-20.1, H + 20.9, (7, 11))
    xd, yd, conv = S.distort_points(forward, xu, yu)
    assert xd.shape == (7, 11) and yd.shape == (7, 11) and conv.shape == (7, 11) and conv.all()
    fx, fy = forward(xd, yd)
    assert np.hypot(fx - xu, fy - yu).max() <= 1e-10
    # distorted points are closer to the centre than undistorted ones (barrel)
    assert (np.hypot(xd - XC, yd - YC) <= np.hypot(xu - XC, yu - YC) + 1e-9).all()


def test_distort_points_matches_opencv_projection():
    # OpenCV's model maps undistorted normalised coordinates to distorted pixels in closed form
    # (cv2.projectPoints); its iterative inverse cv2.undistortPoints (tight criteria) serves as `forward`.
    Kc = np.array([[600.0, 0, 321.7], [0, 600.0, 238.9], [0, 0, 1]])
    dist = np.array([-0.28, 0.09, 0.0011, -0.0007, 0.0])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)

    def cv_forward(xd, yd):
        pts = np.stack([np.ravel(xd), np.ravel(yd)], -1).reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spelling of the criteria overload
            und = cv2.undistortPointsIter(pts, Kc, dist, None, Kc, crit)
        else:
            und = cv2.undistortPoints(pts, Kc, dist, R=None, P=Kc, criteria=crit)
        und = und.reshape(-1, 2)
        return und[:, 0].reshape(np.shape(xd)), und[:, 1].reshape(np.shape(yd))

    rng = np.random.default_rng(2)
    xu = rng.uniform(60.3, 580.7, 25)
    yu = rng.uniform(40.1, 440.9, 25)
    xd, yd, conv = S.distort_points(cv_forward, xu, yu, tol=1e-8)
    obj = np.stack([(xu - Kc[0, 2]) / Kc[0, 0], (yu - Kc[1, 2]) / Kc[1, 1], np.ones_like(xu)], -1)
    ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), Kc, dist)
    ref = ref.reshape(-1, 2)
    assert conv.all()
    # tolerance: limited by the accuracy of cv2.undistortPoints' iteration, not by our solver
    assert np.abs(np.stack([xd, yd], -1) - ref).max() < 1e-6


def test_distort_points_non_convergence_is_reported():
    def no_solution(x, y):
        return x * x + 1.0, y + 0.0

    with pytest.raises(ConvergenceError, match="not converged"):
        S.distort_points(no_solution, np.array([0.0, 5.0]), np.array([1.5, 2.5]))
    xd, yd, conv = S.distort_points(no_solution, np.array([0.0, 5.0]), np.array([1.5, 2.5]),
                                    raise_on_failure=False)
    assert conv.tolist() == [False, True]
    with pytest.raises(ValueError, match="max_iter"):
        S.distort_points(forward, np.zeros(2), np.zeros(2), max_iter=0)
    with pytest.raises(ValueError, match="same shape"):
        S.distort_points(forward, np.zeros(2), np.zeros(3))

    def bad_shape(x, y):
        return x[:1], y[:1]

    with pytest.raises(ValueError, match="input shape"):
        S.distort_points(bad_shape, np.zeros(2), np.zeros(2))


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------


def test_board_corners_order():
    bc = S.board_corners((9, 6))
    assert bc.shape == (54, 2)
    assert bc[:3].tolist() == [[0, 0], [1, 0], [2, 0]] and bc[9].tolist() == [0, 1]


def test_render_shapes_determinism_and_truth_without_distortion():
    img, corners = S.render_chessboard_view(identity, (W, H), (9, 6), square=30.3, rng=5)
    assert img.shape == (H, W) and img.dtype == np.uint8
    assert corners.shape == (54, 2) and corners.dtype == np.float64
    img2, corners2 = S.render_chessboard_view(identity, (W, H), (9, 6), square=30.3, rng=5)
    assert np.array_equal(img, img2) and np.array_equal(corners, corners2)
    Hm = S.default_homography((W, H), (9, 6), 30.3)
    bc = S.board_corners((9, 6))
    exp = (Hm @ np.c_[bc, np.ones(54)].T).T
    assert np.allclose(corners, exp[:, :2] / exp[:, 2:], atol=1e-10)
    # board centred on the frame centre (pixel-centre convention: (W-1)/2)
    assert np.allclose(corners.mean(axis=0), [(W - 1) / 2, (H - 1) / 2])


def test_render_matches_analytic_pixel_coverage():
    """Fronto-parallel, no distortion: pixel values equal the exact area coverage.

    Pixel (x, y) covers [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]; a half-pixel error in the
    convention would show as ~95 grey levels along every edge.
    """
    sq = 30.3
    img, _ = S.render_chessboard_view(identity, (W, H), (9, 6), square=sq, noise_sigma=0.0,
                                      supersample=4, levels=(30.0, 220.0, 128.0))
    Hm = S.default_homography((W, H), (9, 6), sq)
    x = np.arange(W)
    y = np.arange(H)
    cells_x = np.arange(0, 10)  # squares [c - 1, c) in board x, index c (no margin)
    cells_y = np.arange(0, 7)
    ox = np.clip(np.minimum((x + 0.5 - Hm[0, 2]) / sq, cells_x[:, None])
                 - np.maximum((x - 0.5 - Hm[0, 2]) / sq, cells_x[:, None] - 1), 0, None)
    oy = np.clip(np.minimum((y + 0.5 - Hm[1, 2]) / sq, cells_y[:, None])
                 - np.maximum((y - 0.5 - Hm[1, 2]) / sq, cells_y[:, None] - 1), 0, None)
    colour = np.where((cells_y[:, None] + cells_x[None, :]) % 2 == 0, 30.0, 220.0)
    ana = (oy * sq).T @ colour @ (ox * sq)  # (H, W)
    # compare inside the squares, away from the outer edge of the squares area
    x0, y0 = int(Hm[0, 2] - sq) + 2, int(Hm[1, 2] - sq) + 2
    x1, y1 = int(Hm[0, 2] + 9 * sq) - 2, int(Hm[1, 2] + 6 * sq) - 2
    diff = np.abs(img[y0:y1, x0:x1].astype(float) - ana[y0:y1, x0:x1])
    # 16 samples per pixel with distinct x and y offsets: edges exact to 1/16 px (12 grey
    # levels); the mean is dominated by exact interior pixels and rounding (< 0.5)
    assert diff.mean() < 0.5
    edge = diff[diff > 0.5]
    assert np.percentile(edge, 90) <= 12.5


def test_render_noise_level_and_levels():
    img, _ = S.render_chessboard_view(identity, (W, H), (9, 6), square=30.3, rng=7, noise_sigma=3.0)
    patch = img[5:60, 5:60].astype(float)  # background, away from the board
    assert patch.mean() == pytest.approx(128, abs=0.5)
    assert patch.std() == pytest.approx(3.0, rel=0.1)
    clean, _ = S.render_chessboard_view(identity, (W, H), (9, 6), square=30.3, noise_sigma=0.0)
    cx, cy = S.default_homography((W, H), (9, 6), 30.3)[:2, 2]
    assert clean[int(cy - 15), int(cx - 15)] == 30  # the square touching corner (0, 0) at its top left is black
    assert clean[int(cy - 15), int(cx + 15)] == 220


def test_render_with_distortion_places_corners_at_truth():
    """The dark/light quadrant pattern flips exactly at the true distorted corners."""
    img, corners = S.render_chessboard_view(forward, (W, H), (9, 6), rng=3, noise_sigma=0.0,
                                            supersample=2)
    assert (corners[:, 0] > 0).all() and (corners[:, 0] < W - 1).all()
    # barrel: corners pulled towards the distortion centre compared with the pinhole positions
    Hm = S.default_homography((W, H), (9, 6))
    bc = S.board_corners((9, 6))
    und = (Hm @ np.c_[bc, np.ones(54)].T).T
    und = und[:, :2] / und[:, 2:]
    assert (np.hypot(*(corners - [XC, YC]).T) < np.hypot(*(und - [XC, YC]).T) + 1e-9).all()
    fx, fy = forward(corners[:, 0], corners[:, 1])
    assert np.abs(np.stack([fx, fy], -1) - und).max() < 1e-9


def test_render_bad_input():
    with pytest.raises(ValueError, match="image_size"):
        S.render_chessboard_view(forward, (640,), (9, 6))
    with pytest.raises(ValueError, match="pattern"):
        S.render_chessboard_view(forward, (W, H), (9, 1))
    with pytest.raises(ValueError, match="got both"):
        S.render_chessboard_view(forward, (W, H), (9, 6), square=20.0, homography=np.eye(3))
    with pytest.raises(ValueError, match="supersample"):
        S.render_chessboard_view(forward, (W, H), (9, 6), supersample=0)
    with pytest.raises(ValueError, match="callable"):
        S.render_chessboard_view("lens", (W, H), (9, 6))
    with pytest.raises(ValueError, match="singular"):
        S.render_chessboard_view(forward, (W, H), (9, 6), homography=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rng"):
        S.render_chessboard_view(forward, (W, H), (9, 6), rng="seed")


# --------------------------------------------------------------------------------------------
# random views
# --------------------------------------------------------------------------------------------


def _distorted_outline(Hm, pattern=(9, 6), margin=1.0):
    ox, oy = S._outline(pattern, margin, per_side=60)
    px, py, _ = S._apply_h(Hm, ox, oy)
    dx, dy, _ = S.distort_points(forward, px, py)
    return np.stack([dx, dy], -1)


def test_random_views_inside_varied_and_covering():
    rng = np.random.default_rng(11)
    views = S.random_views(10, (W, H), (9, 6), rng, forward=forward)
    assert len(views) == 10 and all(v.shape == (3, 3) for v in views)
    mask = np.zeros((H, W), np.uint8)
    tilts = []
    for Hm in views:
        poly = _distorted_outline(Hm)
        assert poly[:, 0].min() >= 3 and poly[:, 0].max() <= W - 4
        assert poly[:, 1].min() >= 3 and poly[:, 1].max() <= H - 4
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 1)
        tilts.append(np.linalg.norm(Hm[2, :2]))
    assert min(tilts) > 0  # every view is a perspective (tilted) view
    assert np.ptp(tilts) > 0  # and they differ
    coverage = mask.mean()
    print(f"10 random views cover {100 * coverage:.1f} % of the frame")
    assert coverage > 0.75
    # reproducible from the seed
    again = S.random_views(10, (W, H), (9, 6), np.random.default_rng(11), forward=forward)
    assert all(np.array_equal(a, b) for a, b in zip(views, again))


def test_random_views_bad_input():
    with pytest.raises(ValueError, match="positive integer"):
        S.random_views(0, (W, H))
    with pytest.raises(ValueError, match="coverage"):
        S.random_views(3, (W, H), coverage=1.5)
    with pytest.raises(ValueError, match="size_range"):
        S.random_views(3, (W, H), size_range=(0.8, 0.2))
    with pytest.raises(ValueError, match="no acceptable view"):
        S.random_views(1, (40, 30), (9, 6), rng=0, max_tries=20)


# --------------------------------------------------------------------------------------------
# jig lines
# --------------------------------------------------------------------------------------------


def test_jig_points_layout():
    lines = S.jig_points()
    assert len(lines) == 24
    pts = np.unique(np.round(np.concatenate(lines), 12), axis=0)
    assert pts.shape[0] == 504  # as the thesis' jig
    assert lines[0].shape == (7, 2) and lines[-1].shape == (37, 2)  # denser towards the edge
    assert np.abs(np.concatenate(lines)).max() == pytest.approx(1.0)


def test_synthetic_jig_lines_straight_when_undistorted_and_bowed_when_distorted():
    dist, und = S.synthetic_jig_lines(forward, (W, H), return_undistorted=True)
    assert 60 <= len(dist) <= 96 and len(dist) == len(und)
    for d, u in zip(dist, und):
        assert d.shape == u.shape and d.shape[0] >= 3
        assert (d[:, 0] >= -0.5).all() and (d[:, 0] <= W - 0.5).all()
        fx, fy = forward(d[:, 0], d[:, 1])
        assert np.abs(np.stack([fx, fy], -1) - u).max() < 1e-9
    assert M.straightness(und)["rms"] < 1e-9
    raw = M.straightness(dist)
    print(f"jig lines: {len(dist)} lines, raw straightness RMS {raw['rms']:.3f} px")
    assert raw["rms"] > 0.1  # measured 0.20 px: the jig's sides are short compared with the frame
    # a centred jig inside the frame keeps all 24 lines
    one = S.synthetic_jig_lines(forward, (W, H), positions=1, jig_scale=0.8)
    # 504 distinct points; the 4 corners of each of the 6 squares lie on two sides
    assert len(one) == 24 and sum(len(ln) for ln in one) == 504 + 4 * 6


def test_synthetic_jig_lines_noise_and_positions():
    clean = S.synthetic_jig_lines(forward, (W, H), positions=1, jig_scale=0.8)
    noisy = S.synthetic_jig_lines(forward, (W, H), positions=1, jig_scale=0.8, noise_sigma=0.5, rng=4)
    d = np.concatenate(noisy) - np.concatenate(clean)
    assert d.std() == pytest.approx(0.5, rel=0.1)
    Hm = np.array([[150.0, 0, 300.5], [0, 150.0, 250.5], [0, 0, 1.0]])
    custom = S.synthetic_jig_lines(forward, (W, H), positions=[Hm])
    assert len(custom) == 24
    with pytest.raises(ValueError, match="positions"):
        S.synthetic_jig_lines(forward, (W, H), positions=3)
    with pytest.raises(ValueError, match="noise_sigma"):
        S.synthetic_jig_lines(forward, (W, H), noise_sigma=-1.0)
    with pytest.raises(ValueError, match="callable"):
        S.synthetic_jig_lines(None, (W, H))

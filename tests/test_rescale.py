"""Rescaling a calibration to images resampled from the calibrated size
(``Calibration.rescaled``, ``unbend correct/video --rescale``).

Pixel convention: pixel centres at integer coordinates, so resampling by
``s`` maps a position x to ``(x + 0.5) s - 0.5``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from unbend.calib.calfile import Calibration, calibration_from_dict, load_calibration
from unbend.calib.model import BrownModel, Gain
from unbend.calib.opencv_model import OpenCVModel
from unbend.calib.reference import invert
from unbend.errors import CalibrationError

W0, H0 = 640, 480


def lens(w=W0, h=H0, gain=None) -> BrownModel:
    L = 0.5 * math.hypot(w, h)
    return BrownModel((w / 2 + 7.3, h / 2 - 4.1), (0.08 / L ** 2, 0.02 / L ** 4, -0.004 / L ** 6),
                      (0.002 / L, -0.001 / L, 0.05 / L ** 2), gain or Gain())


def _pixel(x, s):
    return (np.asarray(x) + 0.5) * s - 0.5


@pytest.mark.parametrize("s", [0.5, 2.0, 1280 / 640 * 0.75])
@pytest.mark.parametrize("gain", [None, Gain("conic", {"b": 1.03, "alpha": 0.4})])
def test_rescaled_model_is_the_same_lens(s, gain):
    """model'(s x + t) = s model(x) + t at points over the whole frame."""
    m = lens(gain=gain)
    r = m.rescaled(s)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-0.5, W0 - 0.5, 500), rng.uniform(-0.5, H0 - 0.5, 500)
    ux, uy = m.apply(x, y)
    vx, vy = r.apply(_pixel(x, s), _pixel(y, s))
    assert np.abs(vx - _pixel(ux, s)).max() < 1e-9 * max(W0 * s, 1)
    assert np.abs(vy - _pixel(uy, s)).max() < 1e-9 * max(W0 * s, 1)
    assert r.gain == m.gain


def test_bad_factors_are_refused():
    for s in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            lens().rescaled(s)


def test_calibration_rescaled_checks_the_aspect_ratio(tmp_path):
    cal = Calibration((W0, H0), lens())
    assert cal.rescaled((W0, H0)) is cal
    half = cal.rescaled((320, 240))
    assert half.image_size == (320, 240) and half.fit["rescaled_from"]["scale"] == 0.5
    assert cal.rescaled((427, 320)).image_size == (427, 320)      # 480 * 427/640 = 320.25
    p = tmp_path / "cal.json"
    p.write_text(__import__("json").dumps(cal.to_dict()))
    with pytest.raises(CalibrationError, match=r"cal\.json.*640x480.*320x320.*aspect ratio"):
        load_calibration(p).rescaled((320, 320))
    with pytest.raises(ValueError):
        cal.rescaled((0, 240))


def test_stored_inverse_is_kept_for_same_and_refitted_otherwise():
    cal = Calibration((W0, H0), lens())
    inv, dom = cal.inverse_for("same")
    fit_inv, fit_dom = cal.inverse_for("fit")
    stored = Calibration((W0, H0), cal.forward, inv, dom)
    half = stored.rescaled((320, 240))
    assert half.inverse == inv.rescaled(0.5) and half.domain == dom
    other = Calibration((W0, H0), cal.forward, fit_inv, fit_dom).rescaled((320, 240))
    assert other.inverse is None and other.domain["framing"] == "same"


def test_engine_on_rescaled_calibration_matches_the_exact_inverse(device):
    """The engine built from the rescaled calibration samples, at every output
    pixel of the half-size frame, the exact distorted position of the
    original lens carried to the half-size pixels (within 1e-3 px)."""
    from unbend.host.engine import Undistorter

    cal = Calibration((W0, H0), lens())
    s = 0.5
    und = Undistorter(cal.rescaled((320, 240)), device=device, refine=2)
    mx, my = und.maps()
    v, u = np.mgrid[0:240, 0:320].astype(np.float64)
    # output pixel (u, v) of the small frame is the undistorted position
    # ((u + 0.5) / s - 0.5, ...) of the full frame
    res = invert(cal.forward, _pixel(u, 1 / s), _pixel(v, 1 / s))
    assert res.n_failed == 0
    ex, ey = _pixel(res.x, s), _pixel(res.y, s)
    assert max(np.abs(mx - ex).max(), np.abs(my - ey).max()) < 1e-3


def test_opencv_calibration_rescales_like_its_camera_matrix():
    K = np.array([[500.0, 0, 319.5], [0, 505.0, 241.2], [0, 0, 1]])
    m = OpenCVModel(K, [-0.2, 0.05, 1e-3, -5e-4, 0.01], K)
    r = m.rescaled(0.5)
    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, W0 - 1, 200), rng.uniform(0, H0 - 1, 200)
    dx, dy = m.distort(x, y)
    ex, ey = r.distort(_pixel(x, 0.5), _pixel(y, 0.5))
    assert np.abs(ex - _pixel(dx, 0.5)).max() < 1e-9 and np.abs(ey - _pixel(dy, 0.5)).max() < 1e-9
    doc = {"format": "unbend-calibration/1", "image_size": [W0, H0],
           "forward": {"kind": "opencv", **m.to_dict()}}
    cal = calibration_from_dict(doc)
    half = cal.rescaled((320, 240))
    assert half.opencv == r and half.forward is half.opencv and half.inverse is None


def test_batch_and_video_rescale_through_the_cli(tmp_path, device):
    """`unbend correct --rescale`: half-size images are corrected like the
    engine built from the rescaled calibration; without the flag they fail
    with a message naming --rescale; another aspect ratio fails by name.
    `unbend video --rescale` likewise."""

    import cv2

    from unbend.calib.calfile import save_calibration
    from unbend.cli.main import main
    from unbend.host.engine import Undistorter

    cal = Calibration((W0, H0), lens())
    cp = tmp_path / "cal.json"
    save_calibration(cal, cp)
    src = tmp_path / "in"
    src.mkdir()
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3)).astype(np.uint8), (0, 0), 1.5)
    cv2.imwrite(str(src / "half.png"), img)
    cv2.imwrite(str(src / "square.png"), img[:, :240])
    out = tmp_path / "out"
    rc = main(["correct", str(src), "-c", str(cp), "-o", str(out), "--device", device, "-q"])
    assert rc == 1 and not (out / "half.png").exists()
    rc = main(["correct", str(src), "-c", str(cp), "-o", str(out), "--device", device, "-q",
               "--rescale", "--json"])
    assert rc == 1                                   # square.png: another aspect ratio
    got = cv2.imread(str(out / "half.png"), cv2.IMREAD_UNCHANGED)
    want = Undistorter(load_calibration(cp).rescaled((320, 240)), channels=3, device=device)(img)
    assert np.array_equal(got, want)
    assert not (out / "square.png").exists()

    clip = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240), True)
    for _ in range(3):
        vw.write(img)
    vw.release()
    assert main(["video", str(clip), "-c", str(cp), "--device", device, "-q"]) == 2
    assert main(["video", str(clip), "-c", str(cp), "--device", device, "-q", "--rescale",
                 "-o", str(tmp_path / "o.avi"), "--codec", "MJPG"]) == 0
    cap = cv2.VideoCapture(str(tmp_path / "o.avi"))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (240, 320, 3)

"""The engine on OpenCV's fisheye model and on rectified (stereo) cameras; pairs end to end.

Reference everywhere: the float64 bilinear sampler (``reference.remap_bilinear``)
at OpenCV's own float32 map (``cv2.initUndistortRectifyMap`` /
``cv2.fisheye.initUndistortRectifyMap`` with the same K, D, R, P), rounded
like the engine.  Bound: 1 LSB (a value on a rounding boundary may round
the other way; the engine's source positions are within ~2e-4 px of
OpenCV's, measured by ``mapping_error``).

The stereo set (``shared/data/opencv_stereo_9x6``, 13 pairs, 640x480) is
calibrated once per module with OpenCV (calibrateCamera, stereoCalibrate,
stereoRectify), written as one ROS camera_info file per camera, imported with
``unbend import-opencv`` and corrected by ``unbend correct --pair``.
Compile budget: one maps + one image program per model.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from unbend.calib.calfile import load_calibration
from unbend.calib.opencv_fisheye import OpenCVFisheyeModel
from unbend.calib.opencv_io import opencv_calibration
from unbend.calib.opencv_model import OpenCVModel
from unbend.calib.reference import remap_bilinear, to_dtype
from unbend.cli.main import main
from unbend.host import engine as engine_mod
from unbend.host.engine import Undistorter
from unbend.workflows.stereo import SideBySide, opencv_maps, opencv_stereo_calibration, pair_images

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "opencv_stereo_9x6"
SIZE = (640, 480)
FK = np.array([[281.7, 0.0, 322.4], [0.0, 280.9, 238.6], [0.0, 0.0, 1.0]])
FD = [0.031, -0.012, 0.0041, -0.0007]
K = np.array([[612.3, 0.0, 318.7], [0.0, 608.9, 243.2], [0.0, 0.0, 1.0]])
D5 = [-0.31, 0.12, 0.0009, -0.0012, -0.02]
R1 = cv2.Rodrigues(np.array([0.021, -0.034, 0.006]))[0]
P2 = np.array([[540.0, 0.0, 301.5, -3400.0], [0.0, 540.0, 251.25, 0.0], [0.0, 0.0, 1.0, 0.0]])
MODELS = {
    "pinhole-R-P": OpenCVModel(K, D5, None, R1, P2),
    "fisheye": OpenCVFisheyeModel(FK, FD),
    "fisheye-R-P": OpenCVFisheyeModel(FK, FD, None, R1, P2),
    # a wide output turned 70 degrees: part of it looks behind the camera (OpenCV: +-inf)
    "fisheye-behind": OpenCVFisheyeModel(FK, FD, np.array([[120.0, 0, 320], [0, 120.0, 240],
                                                           [0, 0, 1]]),
                                         cv2.Rodrigues(np.array([0.0, 1.22, 0.1]))[0]),
}


def noise(shape, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random(shape) * 255).astype(np.uint8)


def _lsb(out, img, maps, border="constant"):
    ref = to_dtype(remap_bilinear(img, maps[0], maps[1], border=border), np.uint8)
    return int(np.abs(out.astype(np.int64) - ref.astype(np.int64)).max())


@pytest.mark.parametrize("name", list(MODELS))
def test_engine_matches_opencvs_map(name):
    m = MODELS[name]
    u = Undistorter(opencv_calibration(m, SIZE))
    maps = opencv_maps(m, SIZE)
    fin = np.isfinite(maps[0])
    assert (~fin).any() == (name == "fisheye-behind")
    km = u.maps()
    e = np.hypot(km[0].astype(float) - maps[0], km[1].astype(float) - maps[1])[fin]
    # within the engine's bound for OpenCV calibrations (refine="auto" takes a lattice
    # only where its measured worst case is within it); measured 1.4e-3 to 2.3e-3 px
    # on the lattice at 640x480, 1.6e-4 px per pixel
    tol = engine_mod.DIRECT_LATTICE_TOLERANCE_PX
    assert e.max() < tol, e.max()
    assert u.mapping_error["max_px"] < tol
    assert u.info()["model"] == m.kind
    img = noise((SIZE[1], SIZE[0]))
    assert _lsb(u(img), img, maps) <= 1                 # uniform noise: the worst case


def test_engine_rgb_and_replicate_border():
    m = MODELS["fisheye-behind"]
    cal = opencv_calibration(m, SIZE)
    maps = opencv_maps(m, SIZE)
    img = noise((SIZE[1], SIZE[0], 3), seed=1)
    assert _lsb(Undistorter(cal, channels=3)(img), img, maps) <= 1
    g = noise((SIZE[1], SIZE[0]), seed=2)
    assert _lsb(Undistorter(cal, border="replicate")(g), g, maps, "replicate") <= 1


# ------------------------------------------------------------ the real stereo pair
def _ros(K_, D, R, P, size):
    """A ROS camera_info file, as camera_calibration_parsers writes it."""
    def row(vals):
        return ", ".join(repr(float(v)) for v in np.asarray(vals, dtype=float).ravel())
    return (f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: narrow_stereo\n"
            f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{row(K_)}]\n"
            f"distortion_model: plumb_bob\n"
            f"distortion_coefficients:\n  rows: 1\n  cols: {len(D)}\n  data: [{row(D)}]\n"
            f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{row(R)}]\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{row(P)}]\n")


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not found")
    d = tmp_path_factory.mktemp("stereo")
    pairs = pair_images([DATA])
    st = opencv_stereo_calibration(pairs)
    cams = {}
    for side, (Km, Dm, Rm, Pm) in (("left", ("K1", "D1", "R1", "P1")),
                                   ("right", ("K2", "D2", "R2", "P2"))):
        ros = d / f"{side}.yaml"
        ros.write_text(_ros(st[Km], st[Dm], st[Rm], st[Pm], st["image_size"]))
        out = d / f"{side}.json"
        assert main(["import-opencv", str(ros), "-o", str(out), "--json"]) == 0
        cams[side] = out
    return {"dir": d, "pairs": pairs, "calib": st, "cams": cams}


def test_stereo_import_is_opencvs_rectification(stereo):
    st = stereo["calib"]
    assert len(st["pairs_used"]) == 13 and st["rms"]["stereo"] < 0.5
    for side, (Km, Dm, Rm, Pm) in (("left", ("K1", "D1", "R1", "P1")),
                                   ("right", ("K2", "D2", "R2", "P2"))):
        m = load_calibration(stereo["cams"][side]).opencv
        assert np.array_equal(m.K, st[Km]) and np.array_equal(m.R, st[Rm])
        assert np.array_equal(m.P, st[Pm]) and m.dist == tuple(st[Dm])
    assert load_calibration(stereo["cams"]["right"]).opencv.P[0, 3] != 0   # the baseline term


def test_correct_pair_within_one_lsb_of_opencv(stereo, tmp_path, capsys):
    import json

    pairs = stereo["pairs"][:2]
    files = [str(p) for pr in pairs for p in pr] + [str(stereo["pairs"][2][0])]
    out = tmp_path / "out"
    assert main(["correct", "--pair", str(stereo["cams"]["left"]), str(stereo["cams"]["right"]),
                 *files, "-o", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] == 5 and not rep["failed"]
    assert rep["pair"]["unpaired"] == [files[-1]]          # left03 without right03: corrected alone
    assert sorted(p.name for p in out.iterdir()) == sorted(Path(f).name for f in files)
    st = stereo["calib"]
    for (lp, rp) in pairs:
        for path, (Km, Dm, Rm, Pm) in ((lp, ("K1", "D1", "R1", "P1")), (rp, ("K2", "D2", "R2", "P2"))):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            got = cv2.imread(str(out / path.name), cv2.IMREAD_UNCHANGED)
            assert got is not None and got.shape == img.shape
            maps = cv2.initUndistortRectifyMap(st[Km], st[Dm], st[Rm], st[Pm], SIZE, cv2.CV_32FC1)
            # the JPEG output re-encodes: compare the engine's own result, then the files exist
            cal = load_calibration(stereo["cams"]["left" if "left" in path.name else "right"])
            u = Undistorter(cal, channels=img.shape[2] if img.ndim == 3 else 1)
            assert _lsb(u(img), img, maps) <= 1
    # the same safety rules as correct: an output over its input is refused, nothing written
    before = sorted(p.name for p in DATA.iterdir())
    assert main(["correct", "--pair", str(stereo["cams"]["left"]), str(stereo["cams"]["right"]),
                 files[0], "-o", str(DATA), "-q"]) == 2
    assert sorted(p.name for p in DATA.iterdir()) == before


def test_pair_check_rows(stereo, capsys):
    import json

    three = [str(p) for pr in stereo["pairs"][:3] for p in pr]
    assert main(["correct", "--pair", str(stereo["cams"]["left"]), str(stereo["cams"]["right"]),
                 "--check", *three, "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["pairs"] == 3
    for k in ("unbend", "opencv", "points"):
        assert rep[k]["pairs"] == 3 and rep[k]["corners"] == 3 * 54, (k, rep[k])
        # rectified rows agree to a fraction of a pixel (13 pairs: RMS 0.15-0.16, max 0.93-1.03)
        assert rep[k]["rms_px"] < 0.5 and rep[k]["max_px"] < 2.0, (k, rep[k])
    # the engine's rectified images give OpenCV's figures (the same maps to ~1e-4 px)
    assert abs(rep["unbend"]["rms_px"] - rep["opencv"]["rms_px"]) < 0.01
    assert abs(rep["unbend"]["max_px"] - rep["opencv"]["max_px"]) < 0.05


def test_board_check_catches_an_off_grid_column():
    from unbend.workflows.stereo import MAX_IRREGULARITY, grid_irregularity

    g = np.stack(np.meshgrid(np.arange(9) * 40.0, np.arange(6) * 40.0), -1).reshape(-1, 2)
    assert grid_irregularity(g, (9, 6)) == 0.0
    bad = g.copy()
    bad[::9, 0] -= 25.0           # the first column taken from the board's edge
    assert grid_irregularity(bad, (9, 6)) > MAX_IRREGULARITY


def test_side_by_side_video(stereo, tmp_path):
    (lp, rp), = stereo["pairs"][:1]
    left = cv2.imread(str(lp))
    right = cv2.imread(str(rp))
    frame = np.hstack([left, right])
    clip = tmp_path / "sbs.avi"
    w = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"FFV1"), 10, (1280, 480))
    for _ in range(3):
        w.write(frame)
    w.release()
    out = tmp_path / "out.avi"
    assert main(["video", str(clip), "--side-by-side", str(stereo["cams"]["left"]),
                 str(stereo["cams"]["right"]), "-o", str(out), "--codec", "FFV1", "-q"]) == 0
    cap = cv2.VideoCapture(str(out))
    ok, got = cap.read()
    cap.release()
    assert ok and got.shape == frame.shape
    sbs = SideBySide(stereo["cams"]["left"], stereo["cams"]["right"], channels=3)
    assert np.array_equal(got, sbs(frame))           # FFV1 is lossless
    st = stereo["calib"]
    for half, img, (Km, Dm, Rm, Pm) in ((got[:, :640], left, ("K1", "D1", "R1", "P1")),
                                        (got[:, 640:], right, ("K2", "D2", "R2", "P2"))):
        maps = cv2.initUndistortRectifyMap(st[Km], st[Dm], st[Rm], st[Pm], SIZE, cv2.CV_32FC1)
        assert _lsb(half, img, maps) <= 1


@pytest.mark.parametrize("name", ["pinhole-R-P", "fisheye-behind"])
def test_portable_one_lane_build(monkeypatch, name):
    """The GPU shape of the kernel (one pixel per work item, scalar lanes), portable core only."""
    from unbend.host import engine as engine_mod

    monkeypatch.setattr(engine_mod, "CPU_VECTOR_WIDTH", 1)
    m = MODELS[name]
    u = Undistorter(opencv_calibration(m, SIZE), portable=True)
    assert u.vector_width == 1
    maps = opencv_maps(m, SIZE)
    img = noise((SIZE[1], SIZE[0]), seed=3)
    assert _lsb(u(img), img, maps) <= 1
    assert u.mapping_error["max_px"] < 1e-3

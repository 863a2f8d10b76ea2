"""Batch correction (``unbend correct`` / ``unbend.workflows.batch``).

Small synthetic frames (96x64) and a mild barrel distortion; the engine runs
on every available OpenCL device (the ``device`` fixture).  PNG and TIFF are
lossless, so outputs are compared with the engine's result exactly.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from unbend.calib.calfile import Calibration, save_calibration
from unbend.calib.model import BrownModel, Gain
from unbend.cli.main import main
from unbend.workflows import batch
from unbend.workflows.batch import (TEMP_SUFFIX, BatchInterrupted, OutputError, UndistorterCache,
                                    correct_files, plan_outputs, process_one)

W, H = 96, 64


def make_calibration() -> Calibration:
    """Mild barrel distortion: about 2.4 px at the corners, centre off the pixel grid."""
    L = 0.5 * np.hypot(W, H)
    fwd = BrownModel((47.37, 31.61), (0.04 / L ** 2, 0.01 / L ** 4), (), Gain("none", {}))
    return Calibration((W, H), fwd)


CAL = make_calibration()


def smooth(rng, shape, dtype=np.uint8):
    """Random but smooth content (so interpolation matters), full dtype range."""
    a = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    a = (a - a.min()) / (a.max() - a.min() + 1e-9)
    if dtype == np.float32:
        return a.astype(np.float32)
    return np.round(a * np.iinfo(dtype).max).astype(dtype)


def write(path: Path, img) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img), path
    return path


def digest_tree(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def temps(root: Path) -> list:
    return [p for p in root.rglob("*") if p.name.endswith(TEMP_SUFFIX)]


@pytest.fixture(scope="module")
def calfile(tmp_path_factory) -> str:
    p = tmp_path_factory.mktemp("cal") / "cal.json"
    save_calibration(CAL, p)
    return str(p)


@pytest.fixture(scope="module")
def engines(device):
    """One engine cache for the module: each (channels, dtype) compiles once."""
    return UndistorterCache(CAL, device=device)


def expected(engines, img):
    c = 1 if img.ndim == 2 else img.shape[2]
    return engines((W, H), c, img.dtype)(img)


@pytest.fixture
def tree(tmp_path):
    """in/: good files (BGR, grey, BGRA PNG; 16-bit grey and 3-channel TIFF;
    float32 TIFF) in a sub-tree, plus three bad files."""
    rng = np.random.default_rng(7)
    d = tmp_path / "in"
    good = {
        "a.png": smooth(rng, (H, W, 3)),
        "sub/grey.png": smooth(rng, (H, W)),
        "sub/alpha.png": smooth(rng, (H, W, 4)),
        "sub/deep/g16.tif": smooth(rng, (H, W), np.uint16),
        "sub/deep/c16.tiff": smooth(rng, (H, W, 3), np.uint16),
        "f32.tif": smooth(rng, (H, W, 3), np.float32),
    }
    for rel, img in good.items():
        write(d / rel, img)
    ok, buf = cv2.imencode(".png", smooth(rng, (H, W, 3)))
    (d / "truncated.png").write_bytes(buf.tobytes()[: len(buf) // 2])
    (d / "sub" / "notes.png").write_text("this is not an image\n")
    write(d / "wrong_size.png", smooth(rng, (H + 3, W, 3)))
    bad = {"truncated.png": "truncated", "sub/notes.png": "decode",
           "wrong_size.png": "calibration is for 96x64"}
    return d, good, bad


def run_cli(*argv) -> int:
    return main(["correct", *map(str, argv)])


# ---------------------------------------------------------------- the CLI
def test_mixed_good_and_bad_files(tree, tmp_path, calfile, device, engines, capsys):
    d, good, bad = tree
    out = tmp_path / "out"
    before = digest_tree(d)
    rc = run_cli(d, "-r", "-c", calfile, "-o", out, "--device", device, "-q", "--jobs", 2)
    err = capsys.readouterr().err
    assert rc == 1
    for rel in bad:
        assert str(d / rel) in err, err
        assert not (out / rel).exists()
    for rel, img in good.items():
        got = cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED)
        assert got is not None, rel
        # bit depth, channels and pixels kept: equal to the engine on the decoded input
        assert got.dtype == img.dtype and got.shape == img.shape, rel
        ref = expected(engines, cv2.imread(str(d / rel), cv2.IMREAD_UNCHANGED))
        np.testing.assert_array_equal(got, ref, err_msg=rel)
    assert digest_tree(d) == before, "inputs were modified"
    assert not temps(out)

    # the same run as JSON: failures carry path and reason
    rc = run_cli(d, "-r", "-c", calfile, "-o", tmp_path / "out2", "--device", device, "--json")
    cap = capsys.readouterr()
    assert rc == 1
    doc = json.loads(cap.out)
    assert doc["ok"] == len(good)
    reasons = {Path(f["path"]).relative_to(d).as_posix(): f["reason"] for f in doc["failed"]}
    assert set(reasons) == set(bad)
    for rel, word in bad.items():
        assert word in reasons[rel], reasons[rel]
    assert doc["skipped"] == [] and doc["seconds"] > 0 and doc["images_per_s"] > 0
    assert doc["megapixels_per_s"] > 0
    assert {(e["channels"], e["dtype"]) for e in doc["engines"]} == \
        {(3, "uint8"), (1, "uint8"), (4, "uint8"), (1, "uint16"), (3, "uint16"), (3, "float32")}


def test_all_good_exit_zero_and_glob(tmp_path, calfile, device, engines, capsys):
    rng = np.random.default_rng(3)
    d = tmp_path / "shots"
    imgs = {f"im{i}.png": smooth(rng, (H, W, 3)) for i in range(4)}
    for rel, img in imgs.items():
        write(d / rel, img)
    out = tmp_path / "o"
    rc = run_cli(str(d / "*.png"), "-c", calfile, "-o", out, "--device", device, "-q")
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == sorted(imgs)


def test_jpeg_quality_option(tmp_path, calfile, device, capsys):
    rng = np.random.default_rng(4)
    src = write(tmp_path / "in" / "p.jpg", smooth(rng, (H, W, 3)))
    sizes = {}
    for q in (10, 100):
        out = tmp_path / f"q{q}"
        assert run_cli(src, "-c", calfile, "-o", out, "--device", device, "-q",
                       "--jpeg-quality", q) == 0
        got = cv2.imread(str(out / "p.jpg"), cv2.IMREAD_UNCHANGED)
        assert got.shape == (H, W, 3) and got.dtype == np.uint8
        sizes[q] = (out / "p.jpg").stat().st_size
    assert sizes[100] > sizes[10]


def test_refuses_to_overwrite_inputs(tree, calfile, device, capsys):
    d, good, bad = tree
    before = digest_tree(d)
    rc = run_cli(d, "-r", "-c", calfile, "-o", d, "--device", device, "-q")
    err = capsys.readouterr().err
    assert rc == 2
    assert "overwrite the input" in err
    assert digest_tree(d) == before        # nothing modified, nothing added


def test_output_inside_the_input_tree(tmp_path, calfile, device, capsys):
    rng = np.random.default_rng(2)
    d = tmp_path / "photos"
    for i in range(2):
        write(d / f"p{i}.png", smooth(rng, (H, W, 3)))
    before = digest_tree(d)
    out = d / "corrected"
    for _ in range(2):   # the second run must not correct the corrected files again
        assert run_cli(d, "-r", "-c", calfile, "-o", out, "--device", device, "-q") == 0
    assert sorted(p.relative_to(d).as_posix() for p in d.rglob("*.png")) == \
        ["corrected/p0.png", "corrected/p1.png", "p0.png", "p1.png"]
    assert {k: v for k, v in digest_tree(d).items() if not k.startswith("corrected")} == before


def test_output_under_a_file_is_a_clear_error(tree, tmp_path, calfile, device, capsys):
    d, _, _ = tree
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    rc = run_cli(d, "-r", "-c", calfile, "-o", blocker / "out", "--device", device, "-q")
    err = capsys.readouterr().err
    assert rc == 2
    assert "cannot create the output directory" in err and str(blocker / "out") in err
    assert blocker.read_text() == "x"


def test_read_only_output_directory(tree, tmp_path, calfile, device, capsys):
    d, _, _ = tree
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        if os.access(out, os.W_OK):
            pytest.skip("running with privileges that ignore directory permissions (root)")
        rc = run_cli(d, "-r", "-c", calfile, "-o", out, "--device", device, "-q")
        err = capsys.readouterr().err
        assert rc == 2 and "cannot write to the output directory" in err
        assert list(out.iterdir()) == []
    finally:
        out.chmod(0o755)


def test_bad_calibration_is_usage_error(tree, tmp_path, device, capsys):
    d, _, _ = tree
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "unbend-calibration/1", "image_size": [96]}')
    assert run_cli(d, "-c", bad, "-o", tmp_path / "o", "--device", device, "-q") == 2
    assert "image_size" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_resume_with_skip_existing(tmp_path, calfile, device, engines, capsys):
    rng = np.random.default_rng(5)
    d = tmp_path / "in"
    imgs = {f"s{i // 3}/im{i}.png": smooth(rng, (H, W, 3)) for i in range(8)}
    for rel, img in imgs.items():
        write(d / rel, img)
    out = tmp_path / "out"
    from unbend.workflows.inputs import expand_inputs

    pairs = expand_inputs([d], recursive=True)
    # "the killed run": half the files done, one temporary file left behind
    first = correct_files(pairs[:4], CAL, out, device=device, get_undistorter=engines)
    assert len(first.ok) == 4
    victim = out / pairs[5][1]
    victim.parent.mkdir(parents=True, exist_ok=True)
    stray = victim.parent / f".{victim.name}.k1ll3d00{TEMP_SUFFIX}"
    stray.write_bytes(b"\x89PNG half a file")
    done_mtimes = {p: (out / r).stat().st_mtime_ns for p, r in pairs[:4]}

    rc = run_cli(d, "-r", "-c", calfile, "-o", out, "--device", device, "--skip-existing",
                 "--json")
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert doc["ok"] == 4 and len(doc["skipped"]) == 4 and doc["failed"] == []
    assert sorted(doc["skipped"]) == sorted(str(p) for p, _ in pairs[:4])
    assert not temps(out), "leftover temporary files"
    for p, r in pairs[:4]:
        assert (out / r).stat().st_mtime_ns == done_mtimes[p], "a finished file was rewritten"
    for rel, img in imgs.items():
        np.testing.assert_array_equal(cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED),
                                      expected(engines, img))


def test_ctrl_c_stops_cleanly(tmp_path, calfile, device, engines, monkeypatch, capsys):
    rng = np.random.default_rng(6)
    d = tmp_path / "in"
    imgs = {f"im{i:02d}.png": smooth(rng, (H, W, 3)) for i in range(12)}
    for rel, img in imgs.items():
        write(d / rel, img)
    out = tmp_path / "out"

    # API: Ctrl-C (raised where the calling thread waits) -> BatchInterrupted with the report.
    # Files after the 4th wait until the run is cancelled, so they surely end cancelled.
    import threading

    cancel = threading.Event()
    calls = []

    def gated(*a):
        calls.append(1)
        if len(calls) > 4:
            assert cancel.wait(10)
        return engines(*a)

    def progress(res, done, total):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(BatchInterrupted) as ei:
        correct_files([d], CAL, out, device=device, jobs=2, progress=progress,
                      get_undistorter=gated, cancel=cancel)
    rep = ei.value.report
    assert rep.interrupted and 3 <= len(rep.ok) <= 4 and len(rep.cancelled) >= 8
    assert len(rep.ok) + len(rep.cancelled) == len(imgs)
    assert not temps(out)
    for p in out.iterdir():       # whatever exists is complete
        np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
                                      expected(engines, imgs[p.name]))

    # CLI: exit code 130, then a resume completes the set
    import unbend.cli.correct as cc

    class Interrupting(cc.Progress):
        def update(self, k=1, note=""):
            super().update(k, note)
            if self.n == 2:
                raise KeyboardInterrupt

    monkeypatch.setattr(cc, "Progress", Interrupting)
    out2 = tmp_path / "out2"
    assert run_cli(d, "-c", calfile, "-o", out2, "--device", device, "-q") == 130
    assert "interrupted" in capsys.readouterr().err
    assert not temps(out2)
    monkeypatch.undo()
    assert run_cli(d, "-c", calfile, "-o", out2, "--device", device, "-q",
                   "--skip-existing") == 0
    assert sorted(p.name for p in out2.iterdir()) == sorted(imgs)


# ---------------------------------------------------------------- the API
def test_process_one_reusable(tmp_path, device, engines):
    rng = np.random.default_rng(8)
    src = write(tmp_path / "in" / "x.png", smooth(rng, (H, W)))
    out = tmp_path / "out"
    out.mkdir()
    r = process_one(src, "deeper/x.png", out, engines)
    assert r.status == "ok", r.reason
    assert (r.width, r.height, r.channels, r.dtype) == (W, H, 1, "uint8")
    assert set(r.seconds) == {"read", "decode", "correct", "encode", "write"}
    assert (out / "deeper" / "x.png").is_file()
    assert process_one(src, "deeper/x.png", out, engines, skip_existing=True).status == "skipped"
    r = process_one(tmp_path / "missing.png", "m.png", out, engines)
    assert r.status == "failed" and "cannot read" in r.reason
    r = process_one(src, "x.png", tmp_path / "in", engines, protect={os.path.realpath(src)})
    assert r.status == "failed" and "overwrite" in r.reason
    assert not temps(out)


def test_engine_cache_checks(engines):
    assert engines((W, H), 3, np.uint8) is engines((W, H), 3, np.uint8)
    with pytest.raises(batch.ImageError, match="calibration is for 96x64"):
        engines((W + 1, H), 3, np.uint8)
    with pytest.raises(batch.ImageError, match="channel count 2"):
        engines((W, H), 2, np.uint8)
    with pytest.raises(batch.ImageError, match="pixel type float64"):
        engines((W, H), 1, np.float64)
    import pickle

    clone = pickle.loads(pickle.dumps(engines))
    assert clone.engines() == [] and clone.calibration.image_size == (W, H)


def test_unsupported_pixel_type_and_format_reported(tmp_path, device, engines):
    rng = np.random.default_rng(9)
    f64 = write(tmp_path / "in" / "d.tif", rng.random((H, W)))           # float64 TIFF
    txt = tmp_path / "in" / "e.txt"
    txt.write_text("x")
    rep = correct_files([f64, txt], CAL, tmp_path / "out", device=device, get_undistorter=engines)
    reasons = {Path(r.path).name: r.reason for r in rep.failed}
    assert "float64" in reasons["d.tif"] and "unsupported format .txt" in reasons["e.txt"]
    assert rep.ok == [] and not any((tmp_path / "out").iterdir())
    json.dumps(rep.to_dict())


def test_plan_refuses_collisions(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for x in (a, b):
        write(x / "same.png", np.zeros((2, 2), np.uint8))
    pairs = [(a / "same.png", Path("same.png")), (b / "same.png", Path("same.png"))]
    with pytest.raises(OutputError, match="both be written"):
        plan_outputs(pairs, tmp_path / "out")
    os.link(a / "same.png", tmp_path / "hard.png")     # same file through a hard link
    with pytest.raises(OutputError, match="overwrite the input"):
        plan_outputs([(tmp_path / "hard.png", Path("same.png"))], a)

"""Video correction (``unbend video`` / ``unbend.workflows.video``).

A 20-frame 96x64 clip, MJPG in .avi (what opencv-python-headless writes
everywhere), corrected on every available OpenCL device.  Frames are
compared with the per-image engine applied to the decoded input frame:
exactly through a lossless codec (FFV1), and within codec tolerance through
MJPG (stated at the comparison).
"""
from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fault_helpers import read_frames  # noqa: E402

from unbend.calib.calfile import Calibration, save_calibration  # noqa: E402
from unbend.calib.model import BrownModel, Gain  # noqa: E402
from unbend.cli.main import main  # noqa: E402
from unbend.host.engine import Undistorter  # noqa: E402
from unbend.workflows import video as V  # noqa: E402
from unbend.workflows.batch import TEMP_SUFFIX, OutputError  # noqa: E402
from unbend.workflows.video import VideoError, VideoInterrupted, correct_video  # noqa: E402

W, H, N, FPS = 96, 64, 20, 25.0


def make_calibration() -> Calibration:
    """Mild barrel distortion: about 2.4 px at the corners, centre off the pixel grid."""
    L = 0.5 * np.hypot(W, H)
    fwd = BrownModel((47.37, 31.61), (0.04 / L ** 2, 0.01 / L ** 4), (), Gain("none", {}))
    return Calibration((W, H), fwd)


CAL = make_calibration()


def frame(i: int) -> np.ndarray:
    """Smooth colour gradients with a moving disc (compresses well in MJPG)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    f = np.empty((H, W, 3), np.float32)
    f[..., 0] = 40 + 1.5 * xx + 2 * i
    f[..., 1] = 30 + 2.5 * yy
    f[..., 2] = 128 + 60 * np.sin((xx + yy) / 9.0 + i / 3.0)
    disc = (xx - 20 - 2.5 * i) ** 2 + (yy - 32) ** 2 < 100
    f[disc] = (230, 200, 40)
    return cv2.GaussianBlur(np.clip(f, 0, 255).astype(np.uint8), (0, 0), 0.8)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("clip") / "clip.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert w.isOpened()
    for i in range(N):
        w.write(frame(i))
    w.release()
    return p


@pytest.fixture(scope="module")
def calfile(tmp_path_factory) -> str:
    p = tmp_path_factory.mktemp("vcal") / "cal.json"
    save_calibration(CAL, p)
    return str(p)


@pytest.fixture(scope="module")
def engine(device):
    return Undistorter(CAL, channels=3, dtype=np.uint8, device=device)


@pytest.fixture(scope="module")
def reference(clip, engine) -> list:
    """The per-image engine on each decoded input frame."""
    return [engine(f) for f in read_frames(clip)]


def no_temps(d: Path) -> bool:
    return not [p for p in d.iterdir() if TEMP_SUFFIX in p.name]


# ---------------------------------------------------------------- output
def test_lossless_output_matches_engine_exactly(clip, tmp_path, engine, reference):
    out = tmp_path / "out.mkv"
    rep = correct_video(clip, CAL, out, codec="FFV1", undistorter=engine)
    assert rep.stopped == "end" and rep.message is None and rep.output_written
    assert rep.frames == N and rep.dropped == 0 and rep.expected_frames == N
    assert rep.fps_in == FPS and rep.fps_out == FPS
    got = read_frames(out)
    assert len(got) == N
    for i, (g, r) in enumerate(zip(got, reference)):
        np.testing.assert_array_equal(g, r, err_msg=f"frame {i}")
    assert no_temps(tmp_path)
    for name in ("decode", "correct", "encode"):
        s = rep.stages[name]
        assert s["frames"] == N and s["median_ms"] > 0 and s["total_s"] > 0


def test_cli_mjpg_output_within_codec_tolerance(clip, tmp_path, calfile, device, reference,
                                                capsys):
    out = tmp_path / "out.avi"
    rc = main(["video", str(clip), "-o", str(out), "-c", calfile, "--codec", "MJPG",
               "--device", device, "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == N and doc["dropped"] == 0 and doc["output_written"]
    cap = cv2.VideoCapture(str(out))
    assert cap.get(cv2.CAP_PROP_FPS) == FPS          # frame rate kept from the input
    cap.release()
    got = read_frames(out)
    assert len(got) == N
    for i, (g, r) in enumerate(zip(got, reference)):
        # MJPG (4:2:0 chroma, default quality) re-encodes the corrected frame: tolerance is
        # mean absolute error <= 2.5 grey levels and PSNR >= 32 dB per frame (measured on
        # this clip with OpenCV 5.1's FFmpeg: worst frame 1.84 levels and 39.4 dB; the edge
        # of the black border is what the codec smears most).
        d = g.astype(np.float64) - r
        assert np.abs(d).mean() <= 2.5, f"frame {i}"
        psnr = 10 * np.log10(255.0 ** 2 / max(np.mean(d * d), 1e-12))
        assert psnr >= 32.0, f"frame {i}: PSNR {psnr:.1f} dB"


def test_benchmark_mode_and_baseline(clip, tmp_path, calfile, device, capsys):
    rc = main(["video", str(clip), "-c", calfile, "--device", device, "--baseline", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["output"] is None and not doc["output_written"]
    assert doc["frames"] == N and doc["fps"] > 0
    assert doc["stages"]["encode"]["frames"] == 0 and doc["stages"]["correct"]["frames"] == N
    assert doc["baseline"]["frames"] == N and doc["ratio"] > 0   # no timing is asserted
    assert doc["cpu_seconds"] > 0 and doc["baseline"]["cpu_seconds"] > 0
    assert list(tmp_path.iterdir()) == []


def test_baseline_with_output_leaves_only_the_output(clip, tmp_path, engine):
    out = tmp_path / "b.avi"
    rep = correct_video(clip, CAL, out, codec="MJPG", baseline=True, max_frames=7,
                        undistorter=engine)
    assert rep.frames == 7 and rep.stopped == "max-frames"
    assert rep.baseline["frames"] == 7 and rep.baseline["stages"]["encode"]["frames"] == 7
    assert rep.ratio > 0
    assert [p.name for p in tmp_path.iterdir()] == ["b.avi"]
    assert len(read_frames(out)) == 7


# ---------------------------------------------------------------- errors
def test_missing_input_is_clear(tmp_path, calfile, device, capsys):
    rc = main(["video", str(tmp_path / "nope.avi"), "-c", calfile, "--device", device])
    assert rc == 2
    assert "nope.avi: no such file" in capsys.readouterr().err


def test_not_a_video_is_clear(tmp_path, calfile, device, capsys):
    p = tmp_path / "text.avi"
    p.write_text("not a video\n" * 10)
    rc = main(["video", str(p), "-c", calfile, "--device", device])
    assert rc == 2
    assert "cannot open as a video source" in capsys.readouterr().err


def test_unopenable_output_is_clear(clip, tmp_path, calfile, device, capsys):
    rc = main(["video", str(clip), "-c", calfile, "-o", str(tmp_path / "no" / "dir.avi"),
               "--device", device])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    rc = main(["video", str(clip), "-c", calfile, "-o", str(tmp_path / "out.xyz"),
               "--device", device])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot open for writing" in err and "out.xyz" in err
    assert list(tmp_path.iterdir()) == []          # no temporary file left
    with pytest.raises(OutputError, match="overwrite the input"):
        correct_video(clip, CAL, clip)
    with pytest.raises(ValueError, match="four-character"):
        correct_video(clip, CAL, tmp_path / "x.avi", codec="MPEG4")


def test_wrong_frame_size_is_clear(tmp_path, engine):
    p = tmp_path / "small.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (80, 48))
    for i in range(3):
        w.write(cv2.resize(frame(i), (80, 48)))
    w.release()
    with pytest.raises(VideoError, match="frames are 80x48 but the calibration is for 96x64"):
        correct_video(p, CAL, tmp_path / "o.avi", codec="MJPG", undistorter=engine)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["small.avi"]


# ---------------------------------------------------------------- live-source behaviour
class FakeCapture:
    """A stand-in ``VideoCapture``: a script of frames (arrays) and failures
    (``None``); after the script it returns end of stream, or blocks
    (``stall=True``) until ``release_event`` is set."""

    def __init__(self, script, stall=False):
        self.script = list(script)
        self.stall = stall
        self.release_event = threading.Event()

    def read(self, image=None):
        if not self.script:
            if self.stall:
                self.release_event.wait(20)
            return False, None
        f = self.script.pop(0)
        if f is None:
            return False, None
        if image is not None and image.shape == f.shape:
            image[...] = f
            return True, image
        return True, f.copy()

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: W, cv2.CAP_PROP_FRAME_HEIGHT: H,
                cv2.CAP_PROP_FPS: FPS}.get(prop, 0.0)

    def isOpened(self):
        return True

    def release(self):
        pass


def fake_source(monkeypatch, cap):
    monkeypatch.setattr(V, "open_source",
                        lambda source, read_timeout=None, decode_threads=None: (cap, "url"))


def test_stalled_stream_stops_with_message_and_playable_output(tmp_path, engine, monkeypatch,
                                                               capsys):
    cap = FakeCapture([frame(i) for i in range(5)], stall=True)
    fake_source(monkeypatch, cap)
    out = tmp_path / "live.avi"
    try:
        rep = correct_video("rtsp://camera.invalid/stream", CAL, out, codec="MJPG",
                            read_timeout=0.5, undistorter=engine)
    finally:
        cap.release_event.set()
    assert rep.stopped == "stalled" and "no frame from the source for 0.5 s" in rep.message
    assert rep.frames == 5 and rep.output_written
    assert len(read_frames(out)) == 5                  # released: playable
    assert no_temps(tmp_path)


def test_decode_failures_mid_stream_are_dropped_frames(tmp_path, engine, monkeypatch):
    script = [frame(0), frame(1), None, frame(3), None, None, frame(6), frame(7)]
    fake_source(monkeypatch, FakeCapture(script))
    rep = correct_video("rtsp://camera.invalid/stream", CAL, None, undistorter=engine)
    assert rep.stopped == "end"
    assert rep.frames == 5 and rep.dropped == 3 and "3 frame(s) dropped" in rep.warnings[0]


def test_ctrl_c_drains_and_releases(clip, tmp_path, engine):
    class Interrupting:
        """The engine, raising KeyboardInterrupt (as Ctrl-C would) at the 6th frame."""

        def __init__(self, u):
            self.u, self.n = u, 0
            self.calibration, self.channels, self.dtype, self.device = \
                u.calibration, u.channels, u.dtype, u.device

        def __call__(self, img, out=None):
            self.n += 1
            if self.n == 6:
                raise KeyboardInterrupt
            return self.u(img, out)

    out = tmp_path / "cut.avi"
    with pytest.raises(VideoInterrupted) as ei:
        correct_video(clip, CAL, out, codec="MJPG", undistorter=Interrupting(engine))
    rep = ei.value.report
    assert rep.stopped == "interrupted" and rep.frames == 5 and rep.output_written
    assert len(read_frames(out)) == 5
    assert no_temps(tmp_path)


# ---------------------------------------------------------------- scheduling
def test_decode_threads_one_gives_the_same_frames(clip, tmp_path, engine, reference):
    out = tmp_path / "dt1.mkv"
    rep = correct_video(clip, CAL, out, codec="FFV1", undistorter=engine, decode_threads=1,
                        baseline=True)
    assert rep.stopped == "end" and rep.frames == N and rep.baseline["frames"] == N
    for i, (g, r) in enumerate(zip(read_frames(out), reference)):
        np.testing.assert_array_equal(g, r, err_msg=f"frame {i}")


@pytest.mark.parametrize("bad", [0, -1, True, 1.5, "2"])
def test_bad_decode_threads_is_refused(clip, engine, bad):
    with pytest.raises(ValueError, match="decode_threads: expected a positive integer"):
        correct_video(clip, CAL, None, undistorter=engine, decode_threads=bad)


@pytest.mark.parametrize("bad", ["high", "", None])
def test_bad_priority_is_refused(clip, engine, bad):
    with pytest.raises(ValueError, match="priority: expected one of normal, low, auto"):
        correct_video(clip, CAL, None, undistorter=engine, priority=bad)


def test_auto_priority_keeps_a_live_source_at_normal(tmp_path, engine, monkeypatch):
    """A camera or stream keeps the correction at normal priority under ``auto`` (other load
    must not starve it into dropping frames); nothing is lowered in this process."""
    fake_source(monkeypatch, FakeCapture([frame(i) for i in range(3)]))
    rep = correct_video("rtsp://camera.invalid/stream", CAL, None, undistorter=engine,
                        priority="auto")
    assert rep.frames == 3 and rep.priority == "normal" and rep.priority_threads == 0


def test_cli_priority_low_lowers_the_cpu_workers(clip, calfile, device, tmp_path):
    """``unbend video --priority low`` in its own process (a lowered priority cannot be raised
    again): on a CPU device the report names the worker threads it set to nice 19, and the
    output is the same as at normal priority."""
    import subprocess

    from unbend.host.context import select_device

    cpu = bool(select_device(device).type & 2)      # CL_DEVICE_TYPE_CPU
    docs = {}
    for prio in ("low", "normal"):
        out = tmp_path / f"{prio}.mkv"
        p = subprocess.run([sys.executable, "-m", "unbend.cli.main", "video", str(clip), "-c",
                            calfile, "-o", str(out), "--codec", "FFV1", "--device", device,
                            "--priority", prio, "--json"], capture_output=True, text=True,
                           timeout=300)
        assert p.returncode == 0, p.stderr
        docs[prio] = json.loads(p.stdout)
    assert docs["normal"]["priority"] == "normal" and docs["normal"]["priority_threads"] == 0
    if cpu:
        assert docs["low"]["priority"] == "low" and docs["low"]["priority_threads"] >= 1
    for a, b in zip(read_frames(tmp_path / "low.mkv"), read_frames(tmp_path / "normal.mkv")):
        np.testing.assert_array_equal(a, b)


def test_cli_bad_decode_threads_is_a_usage_error(clip, calfile, capsys):
    with pytest.raises(SystemExit) as ei:
        main(["video", str(clip), "-c", calfile, "--decode-threads", "0"])
    assert ei.value.code == 2

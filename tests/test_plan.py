"""UndistortPlan: a validated undistortion job made without a device, picklable;
an Undistorter is a plan compiled on a queue.  Batch, video and Dask share it."""
from __future__ import annotations

import math
import pickle
import subprocess
import sys

import numpy as np
import pytest

from unbend.calib.calfile import Calibration, save_calibration
from unbend.calib.model import BrownModel
from unbend.calib.reference import frame_stride
from unbend.errors import CalibrationError, ImageError
from unbend.host.plan import UndistortPlan, check_format

W, H = 96, 64
L = 0.5 * math.hypot(W, H)
CAL = Calibration((W, H), BrownModel((W / 2 + 1.3, H / 2 - 0.7), (0.2 / L ** 2, 0.05 / L ** 4),
                                     (1e-3 / L, -2e-3 / L)))


def test_plan_needs_no_opencl(tmp_path):
    """Made and validated in a process that never imports pyopencl."""
    p = tmp_path / "cal.json"
    save_calibration(CAL, p)
    code = ("import sys, unbend\n"
            f"plan = unbend.UndistortPlan({str(p)!r}, channels=3, framing='fit')\n"
            "assert plan.inverse is not None and plan.scale > 0\n"
            "assert plan.build_options(1, 8, 16)\n"
            "assert 'pyopencl' not in sys.modules, 'pyopencl imported'\n"
            "print(plan)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "UndistortPlan(96x64, channels=3, dtype=uint8" in r.stdout


@pytest.mark.parametrize("kwargs, match", [
    ({"channels": 2}, "channels: expected 1, 3 or 4"),
    ({"dtype": np.float64}, "dtype: expected uint8, uint16 or float32"),
    ({"framing": "wide"}, "framing: expected one of"),
    ({"border": "wrap"}, "border: expected one of"),
    ({"border_value": 300}, r"border_value: expected a value in \[0, 255\]"),
    ({"border_value": float("nan")}, "border_value: expected a finite number"),
    ({"refine": 5}, "refine: expected 'auto' or 0 to 4"),
    ({"refine": True}, "refine: expected 'auto' or 0 to 4"),
    ({"portable": "yes"}, "portable: expected True, False or None"),
])
def test_plan_validates_the_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UndistortPlan(CAL, **kwargs)


def test_plan_refuses_an_unusable_calibration():
    """A forward model that folds over inside the frame: refused when the plan
    is made (inverse_for), before any device or file."""
    folds = Calibration((W, H), BrownModel((W / 2, H / 2), (-3.0 / L ** 2,), ()))
    with pytest.raises(CalibrationError, match="fold"):
        UndistortPlan(folds)


def test_check_format():
    assert check_format(3, "uint16") == (3, np.dtype(np.uint16))
    with pytest.raises(ImageError, match="unsupported channel count 2"):
        check_format(2, np.uint8, exc=ImageError)
    with pytest.raises(ImageError, match="unsupported pixel type float64"):
        check_format(1, np.float64, exc=ImageError)


def test_plan_pickles_with_its_inverse(monkeypatch):
    plan = UndistortPlan(CAL, channels=4, dtype=np.uint16, framing="fill", border="replicate",
                         border_value=7, refine=2, portable=True)
    clone = pickle.loads(pickle.dumps(plan))
    assert clone == plan and clone.key == plan.key and hash(clone) == hash(plan)
    assert clone.inverse == plan.inverse and clone.scale == plan.scale
    assert UndistortPlan(CAL, framing="fill") != plan
    # the worker does not refit the inverse
    monkeypatch.setattr(Calibration, "inverse_for", lambda *a, **k: pytest.fail("refitted"))
    clone2 = pickle.loads(pickle.dumps(plan))
    for vw, ppw in ((1, 1), (8, 64)):
        for image in (True, False):
            assert clone2.build_options(2, vw, ppw, image) == plan.build_options(2, vw, ppw, image)
    assert clone2.to_dict() == plan.to_dict()


def test_variants_share_the_calibration():
    plan = UndistortPlan(CAL, framing="fit")
    rgb = plan.with_format(3, np.float32)
    assert rgb.inverse is plan.inverse and rgb.channels == 3 and rgb.dtype == np.float32
    assert rgb.kernel_name == "undistort_f32_c3" and rgb.shape == (H, W, 3)
    assert plan.with_format(1, np.uint8) is plan
    with pytest.raises(ValueError, match="border_value"):
        UndistortPlan(CAL, dtype=np.float32, border_value=1e6).with_format(1, np.uint16)
    half = plan.rescaled((W // 2, H // 2))
    assert half.size == (W // 2, H // 2) and half.framing == "fit"
    assert plan.rescaled((W, H)) is plan
    with pytest.raises(CalibrationError, match="aspect ratio"):
        plan.rescaled((W, H // 2))
    # no pixel-format macros in the maps program's options
    assert not [o for o in plan.build_options(1, 8, 16, image=False)
                if o.startswith(("-DDTYPE", "-DCHANNELS"))]


def test_check_image():
    plan = UndistortPlan(CAL, channels=3, dtype=np.uint16)
    img = np.zeros((H, W, 3), ">u2")
    assert plan.check_image(img).dtype == np.uint16          # byte order converted
    with pytest.raises(ImageError, match="expected uint16 HxWx3"):
        plan.check_image(np.zeros((H, W), np.uint16))
    with pytest.raises(ImageError, match="expected size 96x64"):
        plan.check_image(np.zeros((H, W + 1, 3), np.uint16))


def test_one_stride_rule():
    assert frame_stride((2048, 2048)) == 1
    assert frame_stride((2049, 2048)) == 2
    assert frame_stride((4000, 3000), 1024 * 1024) == 4
    assert frame_stride((10, 10), 1) == 10


def test_undistorter_is_a_compiled_plan(device):
    plan = UndistortPlan(CAL, channels=3, framing="fit", refine=1)
    u = plan.compile(device)
    assert u.plan is plan and u.shape == plan.shape and u.refine == 1
    img = np.random.default_rng(2).integers(0, 255, (H, W, 3), dtype=np.uint8)
    from unbend.host.engine import Undistorter

    v = Undistorter(CAL, channels=3, framing="fit", refine=1, device=device)
    assert np.array_equal(u(img), v(img)) and v.plan == plan
    with pytest.raises(ValueError, match="the plan holds the options"):
        Undistorter(plan, channels=4, device=device)
    # batch's engine cache: one plan, a format per image kind, picklable
    from unbend.workflows.batch import UndistorterCache

    cache = UndistorterCache(plan, device=device)
    assert cache((W, H), 3, np.uint8).plan == plan
    clone = pickle.loads(pickle.dumps(cache))
    assert clone.plan == plan and clone.engines() == []

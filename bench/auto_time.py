"""Wall time of ``unbend calibrate`` with its defaults (``--model auto``) on 18 images of
1280 x 960: the lane camera's boards (shared/data/lane_camera_9x6) resized, detection, model
selection, the final fit and its inverse report included -- the whole command, as a user runs it.

    python bench/auto_time.py [--data ../shared/data] [--images 18] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def main(argv=None):
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--images", type=int, default=18)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    src = sorted((Path(a.data) / "lane_camera_9x6").glob("calibration*.jpg"))
    if len(src) < a.images:
        sys.exit(f"bench/auto_time.py: {len(src)} images in {Path(a.data) / 'lane_camera_9x6'}, "
                 f"{a.images} needed")
    with tempfile.TemporaryDirectory() as tmp:
        for p in src[:a.images]:
            img = cv2.imread(str(p))
            cv2.imwrite(str(Path(tmp) / p.name), cv2.resize(img, (1280, 960), interpolation=cv2.INTER_AREA))
        out = Path(tmp) / "out"
        out.mkdir()
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        c0 = os.times()
        proc = subprocess.run([sys.executable, "-c", "import sys; from unbend.cli.main import main; sys.exit(main())", "calibrate", tmp, "--pattern", "9x6",
                               "-o", str(out / "cal.json"), "--json"], capture_output=True, text=True)
        c1 = os.times()
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            sys.exit(f"unbend calibrate failed ({proc.returncode}): {proc.stderr[-2000:]}")
        rep = json.loads(proc.stdout)
    sel = rep.get("fit", rep).get("model_selection", {}) if isinstance(rep, dict) else {}
    res = {"images": a.images, "size": [1280, 960], "wall_s": wall,
           "cpu_s": (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system),
           "chosen": sel.get("chosen"), "selection_s": sel.get("wall_time_s"),
           "load_average_before": load0, "load_average_after": os.getloadavg(),
           "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                       "processor": platform.processor()}}
    print(f"unbend calibrate, {a.images} images 1280x960, defaults: {wall:.1f} s wall, "
          f"{res['cpu_s']:.1f} s CPU; chosen {res['chosen']}; load average {load0[0]:.1f} -> "
          f"{res['load_average_after'][0]:.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

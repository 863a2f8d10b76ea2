"""Scaling of ``unbend.dask.correct_files`` with the number of Dask workers.

Method
------
* Inputs: ``--files`` (48) BGR 8-bit PNGs of ``--size`` (640x480), smooth
  random content, written once to a temporary directory; one mild
  barrel-distortion calibration (about 1 % of the half diagonal at the
  corners), ``refine="auto"``, framing ``same``.
* For each worker count in ``--workers`` (1,2): a LocalCluster of that many
  worker processes, 1 thread each (``unbend.dask.local_cluster``).  Its
  start-up is timed separately and not counted.  One untimed warm-up run
  (every worker compiles its engine and imports what it needs), then
  ``--repeats`` timed runs of the whole job, each into a fresh, empty output
  directory (deleted outside the timed region).
* Timed: the wall time of ``correct_files(...)`` as a user calls it with a
  connected client: planning, the worker check, chunked tasks
  (``--chunk-size``), the per-file results gathered back, the end-of-run temp
  cleanup.  Outputs are written durably (fsync + rename), as by default.
* Baseline in the same run: the local threaded batch
  (``unbend.workflows.batch.correct_files``) with ``jobs`` 1 and 2, same
  inputs, same repeats.
* Reported per series: files/s of each repeat, the median and the IQR
  (25th-75th percentile) of files/s, and the scaling relative to 1 worker
  (ratio of medians) and to the local batch with jobs=1.  The figures are
  a measurement, not an assertion: this machine may be shared, so the load
  average before and after is recorded.

    python bench/bench_dask.py                       # -> bench/results/dask_scaling.json
    python bench/bench_dask.py --files 16 --repeats 2 --out /tmp/quick.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _stats import quantiles as _quantiles  # noqa: E402


def make_inputs(root: Path, n: int, size: tuple) -> tuple:
    import cv2

    from unbend.calib.calfile import Calibration, save_calibration
    from unbend.calib.model import BrownModel, Gain

    w, h = size
    rng = np.random.default_rng(2026)
    base = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 3.0)
    base = (base - base.min()) / (base.max() - base.min() + 1e-9)
    src = root / "in"
    src.mkdir(parents=True)
    for i in range(n):
        img = np.roll(base, 7 * i, axis=1)   # different content, same statistics
        assert cv2.imwrite(str(src / f"img{i:03d}.png"), np.round(img * 255).astype(np.uint8))
    L = 0.5 * np.hypot(w, h)
    cal = Calibration((w, h), BrownModel((w / 2 - 0.63, h / 2 + 0.41),
                                         (0.01 / L ** 2, 0.002 / L ** 4), (), Gain("none", {})))
    calfile = root / "cal.json"
    save_calibration(cal, calfile)
    return src, str(calfile)


def environment(device) -> dict:
    import cv2
    import dask
    import distributed
    import pyopencl

    import unbend
    from unbend.host.context import describe_device, select_device

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except OSError:
        commit = None
    d = describe_device(select_device(device))
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "device": d["device"], "device_type": d["type"], "device_version": d["version"],
        "driver_version": d["driver"], "platform": d["platform"],
        "compute_units": d["compute_units"],
        "unbend": unbend.__version__, "git_commit": commit, "dask": dask.__version__,
        "distributed": distributed.__version__, "pyopencl": pyopencl.VERSION_TEXT,
        "numpy": np.__version__, "opencv": cv2.__version__, "python": platform.python_version(),
        "nproc": os.cpu_count(), "nproc_affinity": len(os.sched_getaffinity(0)),
        "machine": platform.machine(), "os": platform.platform(),
        "POCL_MAX_PTHREAD_COUNT": os.environ.get("POCL_MAX_PTHREAD_COUNT"),
    }


def _series(label: str, run, n_files: int, repeats: int, workdir: Path) -> dict:
    rates, walls, per_worker = [], [], []
    stage = None
    for r in range(repeats):
        out = workdir / f"{label}-{r}"
        t0 = time.perf_counter()
        rep = run(out)
        wall = time.perf_counter() - t0
        if len(rep.ok) != n_files or rep.failed:
            raise SystemExit(f"{label}: expected {n_files} ok, got {len(rep.ok)} ok, "
                             f"{len(rep.failed)} failed")
        walls.append(wall)
        rates.append(n_files / wall)
        per_worker.append(sorted(getattr(rep, "workers", {}).values()))
        stage = {k: round(v, 4) for k, v in rep.stage_seconds().items()}
        shutil.rmtree(out)
    return {"label": label, "files_per_s": rates, "wall_s": walls,
            "files_per_s_stats": _quantiles(rates), "wall_s_stats": _quantiles(walls),
            "files_per_worker": per_worker, "stage_seconds_summed_last_repeat": stage}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--files", type=int, default=48)
    ap.add_argument("--size", default="640x480", help="WxH")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    ap.add_argument("--chunk-size", type=int, default=8)
    ap.add_argument("--device", default=None)
    ap.add_argument("--no-baseline", action="store_true", help="skip the local batch baseline")
    ap.add_argument("--out", default=str(HERE / "results" / "dask_scaling.json"))
    a = ap.parse_args(argv)
    size = tuple(int(s) for s in a.size.lower().split("x"))
    counts = [int(s) for s in a.workers.split(",") if s.strip()]

    from distributed import Client

    from unbend import dask as ud
    from unbend.workflows.batch import correct_files as local_correct_files

    doc = {"format": "unbend-bench-dask/1", "environment": environment(a.device),
           "loadavg_start": list(os.getloadavg()),
           "settings": {"files": a.files, "size": list(size), "format": "png", "channels": 3,
                        "dtype": "uint8", "repeats": a.repeats, "warmup_runs": 1,
                        "chunk_size": a.chunk_size, "threads_per_worker": 1,
                        "durable": True, "refine": "auto", "framing": "same"},
           "statistic": "files/s per repeat (files / wall time of the whole correct_files call); "
                        "median and IQR (25th-75th percentile) over the repeats",
           "series": [], "scaling": []}
    tmp = Path(tempfile.mkdtemp(prefix="unbend-bench-dask-"))
    try:
        src, cal = make_inputs(tmp, a.files, size)
        if not a.no_baseline:
            for jobs in (1, 2):
                def run_local(out, jobs=jobs):
                    return local_correct_files([str(src)], cal, out, jobs=jobs, device=a.device)
                run_local(tmp / "warm-local")
                shutil.rmtree(tmp / "warm-local")
                s = _series(f"local_batch_jobs{jobs}", run_local, a.files, a.repeats, tmp)
                s.update(kind="local", jobs=jobs)
                doc["series"].append(s)
                print(f"{s['label']}: {s['files_per_s_stats']['median']:.1f} files/s (median)",
                      file=sys.stderr)
        for n in counts:
            t0 = time.perf_counter()
            cluster = ud.local_cluster(n)
            client = Client(cluster)
            try:
                client.wait_for_workers(n, timeout=120)
                startup = time.perf_counter() - t0

                def run_dask(out):
                    return ud.correct_files([str(src)], cal, out, client=client,
                                            chunk_size=a.chunk_size, device=a.device)
                run_dask(tmp / "warm-dask")
                shutil.rmtree(tmp / "warm-dask")
                s = _series(f"dask_workers{n}", run_dask, a.files, a.repeats, tmp)
                s.update(kind="dask", workers=n, cluster_startup_s=startup)
                doc["series"].append(s)
                print(f"{s['label']}: {s['files_per_s_stats']['median']:.1f} files/s (median)",
                      file=sys.stderr)
            finally:
                client.close()
                cluster.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    doc["loadavg_end"] = list(os.getloadavg())

    med = {s["label"]: s["files_per_s_stats"]["median"] for s in doc["series"]}
    one = med.get("dask_workers1")
    base = med.get("local_batch_jobs1")
    for s in doc["series"]:
        if s["kind"] != "dask":
            continue
        m = s["files_per_s_stats"]["median"]
        doc["scaling"].append({
            "workers": s["workers"], "files_per_s_median": m,
            "files_per_s_iqr": s["files_per_s_stats"]["iqr"],
            "speedup_vs_1_worker": m / one if one else None,
            "efficiency": (m / one) / s["workers"] if one else None,
            "ratio_vs_local_batch_jobs1": m / base if base else None,
        })
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc["scaling"], indent=1))
    print(f"-> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

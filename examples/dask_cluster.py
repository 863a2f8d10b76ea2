"""Correct a folder of images on a Dask cluster with ``unbend.dask``.

On a real cluster (every machine sees the images and the output directory at
the same paths, e.g. an NFS mount, and has unbend + ``unbend[dask]``
installed, same versions)::

    dask scheduler                                  # on one machine: tcp://HOST:8786
    dask worker tcp://HOST:8786 --nworkers 1 --nthreads 1     # on each worker machine
    python examples/dask_cluster.py --scheduler tcp://HOST:8786 \\
        -c /shared/cam.json -o /shared/corrected /shared/shots

Without ``--scheduler`` it starts a LocalCluster of 2 worker processes here;
without images it first makes a small synthetic set (and its calibration)
in a temporary directory, so ``python examples/dask_cluster.py`` runs as is.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


def synthetic_inputs(root: Path, n: int = 16, size=(320, 240)) -> tuple:
    """``n`` smooth random PNGs and a mild barrel-distortion calibration."""
    import cv2
    import numpy as np

    from unbend.calib.calfile import Calibration, save_calibration
    from unbend.calib.model import BrownModel, Gain

    w, h = size
    rng = np.random.default_rng(0)
    (root / "shots").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 2.0)
        img = (img - img.min()) / (img.max() - img.min())
        cv2.imwrite(str(root / "shots" / f"shot{i:03d}.png"), np.round(img * 255).astype(np.uint8))
    L = 0.5 * np.hypot(w, h)
    cal = Calibration((w, h), BrownModel((w / 2 + 0.3, h / 2 - 0.2), (0.03 / L ** 2,), (),
                                         Gain("none", {})))
    save_calibration(cal, root / "cam.json")
    return [str(root / "shots")], str(root / "cam.json"), str(root / "corrected")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="unbend on a Dask cluster")
    ap.add_argument("images", nargs="*", help="image files, directories or globs")
    ap.add_argument("-c", "--calibration")
    ap.add_argument("-o", "--output")
    ap.add_argument("--scheduler", help="scheduler address (default: a local cluster)")
    ap.add_argument("--device", help="OpenCL device spec, selected on each worker")
    a = ap.parse_args(argv)

    from dask.distributed import Client, LocalCluster

    from unbend.dask import correct_files

    tmp = None
    if a.images:
        if not (a.calibration and a.output):
            ap.error("-c/--calibration and -o/--output are required with images")
        images, cal, out = a.images, a.calibration, a.output
    else:
        tmp = tempfile.TemporaryDirectory(prefix="unbend-dask-example-")
        images, cal, out = synthetic_inputs(Path(tmp.name))

    if a.scheduler:
        client, cluster = Client(a.scheduler), None
    else:
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        print("workers:", ", ".join(sorted(client.nthreads())))

        def progress(result, done, total):
            if result.status == "failed":
                print(f"  {result.path}: {result.reason}", file=sys.stderr)
            if done == total or done % 8 == 0:
                print(f"  {done}/{total}")

        rep = correct_files(images, cal, out, client=client, recursive=True,
                            device=a.device, chunk_size=4, progress=progress)
        print(f"corrected {len(rep.ok)}, failed {len(rep.failed)}, skipped {len(rep.skipped)} "
              f"in {rep.seconds:.2f} s ({rep.images_per_s:.1f} images/s) on {rep.device}")
        print("files per worker:", rep.workers)
        return 1 if rep.failed else 0
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":   # required: worker processes re-import this file
    sys.exit(main())

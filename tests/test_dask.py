"""Batch correction on Dask (``unbend.dask``, ``unbend correct --dask``).

One LocalCluster for the module: 2 worker processes, 1 thread each.  The
inputs are 12 small PNGs (64x48: grey 8-bit, BGR 8-bit, grey 16-bit, in two
subdirectories), so each worker builds several engines.  PNG is lossless and
the engine deterministic, so the Dask outputs must be byte-identical to the
local batch's (:func:`unbend.workflows.batch.correct_files`).

The fault test patches the write step on one worker (through ``Client.run``)
so that the worker writes half a temporary file and dies (``os._exit``) at
its first output: the run must still give the complete, identical output set
with no temporary file left.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("distributed")

import cloudpickle  # noqa: E402 - a dependency of distributed
from distributed import Client  # noqa: E402

from unbend.calib.calfile import Calibration, save_calibration  # noqa: E402
from unbend.calib.model import BrownModel, Gain  # noqa: E402
from unbend.cli.main import main  # noqa: E402
from unbend.workflows.batch import (TEMP_SUFFIX, BatchInterrupted, OutputError,  # noqa: E402
                                    correct_files as local_correct_files)

import unbend.dask as ud  # noqa: E402

# functions sent with Client.run must travel by value: the workers cannot import this file
cloudpickle.register_pickle_by_value(sys.modules[__name__])

W, H = 64, 48
N_FILES = 12


def make_calibration() -> Calibration:
    """Mild barrel distortion, centre off the pixel grid."""
    L = 0.5 * np.hypot(W, H)
    fwd = BrownModel((31.37, 23.61), (0.05 / L ** 2, 0.01 / L ** 4), (), Gain("none", {}))
    return Calibration((W, H), fwd)


def smooth(rng, shape, dtype=np.uint8):
    a = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 1.5)
    a = (a - a.min()) / (a.max() - a.min() + 1e-9)
    return np.round(a * np.iinfo(dtype).max).astype(dtype)


def digest_tree(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def temps(root: Path) -> list:
    return [p for p in root.rglob("*") if p.name.endswith(TEMP_SUFFIX)]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """``(input dir, calibration path)``: 12 PNGs in ``a/`` and ``b/``."""
    root = tmp_path_factory.mktemp("dask_in")
    rng = np.random.default_rng(7)
    kinds = [((H, W), np.uint8), ((H, W, 3), np.uint8), ((H, W), np.uint16)]
    for i in range(N_FILES):
        shape, dt = kinds[i % 3]
        p = root / "img" / ("a" if i < N_FILES // 2 else "b") / f"f{i:02d}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(p), smooth(rng, shape, dt))
    cal = root / "cal.json"
    save_calibration(make_calibration(), cal)
    return root / "img", str(cal)


@pytest.fixture(scope="module")
def reference(data, device, tmp_path_factory):
    """The local batch's outputs (digests)."""
    out = tmp_path_factory.mktemp("dask_ref")
    rep = local_correct_files([str(data[0])], data[1], out, recursive=True, device=device, jobs=2)
    assert len(rep.ok) == N_FILES and not rep.failed
    return digest_tree(out)


@pytest.fixture(scope="module")
def client():
    """2 worker processes, 1 thread each; closed at the end of the module."""
    cluster = ud.local_cluster(2)
    c = Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


# ------------------------------------------------------------------ without a cluster
def test_importing_unbend_does_not_import_dask():
    code = ("import sys, unbend, unbend.dask, unbend.cli.main, unbend.cli.correct\n"
            "unbend.cli.main.build_parser()\n"
            "bad = [m for m in sys.modules if m == 'dask' or m.startswith(('dask.', 'distributed'))]\n"
            "assert not bad, bad\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)


def test_missing_dask_says_how_to_install(monkeypatch, data, tmp_path):
    for m in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(sys.modules, m, None)   # import raises ImportError
    with pytest.raises(ud.DaskError, match=r"pip install 'unbend\[dask\]'"):
        ud.correct_files([str(data[0])], data[1], tmp_path / "out", address="local:1")
    assert not (tmp_path / "out").exists()   # before any work
    assert main(["correct", str(data[0]), "-r", "-c", data[1], "-o", str(tmp_path / "o"),
                 "--dask", "local:1", "-q"]) == 2


def test_parse_address(tmp_path):
    assert ud.parse_address("local") == ("local", None)
    assert ud.parse_address("local:3") == ("local", 3)
    assert ud.parse_address("tcp://10.0.0.1:8786") == ("address", "tcp://10.0.0.1:8786")
    f = tmp_path / "scheduler.json"
    f.write_text("{}")
    assert ud.parse_address(str(f)) == ("scheduler_file", str(f))
    for bad in ("", "local:0", "local:x", None):
        with pytest.raises(ValueError, match="address: expected"):
            ud.parse_address(bad)


def test_bad_options_fail_before_connecting(data, tmp_path):
    with pytest.raises(ValueError, match="chunk_size: expected a positive integer"):
        ud.correct_files([str(data[0])], data[1], tmp_path, address="local:1", chunk_size=0)
    with pytest.raises(ValueError, match="device: expected a device spec string"):
        ud.correct_files([str(data[0])], data[1], tmp_path, address="local:1", device=object())
    with pytest.raises(ValueError, match="framing: expected one of"):
        ud.correct_files([str(data[0])], data[1], tmp_path, address="local:1", framing="wide")
    with pytest.raises(ValueError, match="give client= or address=, not both"):
        ud.correct_files([str(data[0])], data[1], tmp_path, address="local:1", client=object())


# ------------------------------------------------------------------ on the cluster
def test_same_bytes_as_local_batch(client, data, reference, device, tmp_path):
    seen = []
    rep = ud.correct_files([str(data[0])], data[1], tmp_path / "out", client=client,
                           recursive=True, device=device, chunk_size=2,
                           progress=lambda r, done, total: seen.append((done, total, r.status)))
    assert len(rep.ok) == N_FILES and not rep.failed and not rep.cancelled
    assert digest_tree(tmp_path / "out") == reference
    assert not temps(tmp_path / "out")
    # progress: once per file, in the client, counting up to the total
    assert [s[0] for s in seen] == list(range(1, N_FILES + 1))
    assert {s[1] for s in seen} == {N_FILES} and {s[2] for s in seen} == {"ok"}
    # both workers took part; each built its engines once per kind
    d = rep.to_dict()
    assert d["dask"]["tasks"] == N_FILES // 2 and sum(rep.workers.values()) == N_FILES
    assert len(rep.workers) == 2 and rep.jobs == 2
    assert sorted((e["channels"], e["dtype"]) for e in rep.engines) == \
        [(1, "uint16"), (1, "uint8"), (3, "uint8")]
    assert rep.device
    # the results are named as the client named the inputs
    assert {Path(r.path).name for r in rep.ok} == {f"f{i:02d}.png" for i in range(N_FILES)}

    # resume: everything already there is skipped
    rep2 = ud.correct_files([str(data[0])], data[1], tmp_path / "out", client=client,
                            recursive=True, device=device, skip_existing=True)
    assert len(rep2.skipped) == N_FILES and not rep2.ok and not rep2.failed
    assert digest_tree(tmp_path / "out") == reference


def test_worker_cache_reused_across_chunks(client, data, device, tmp_path):
    """The engine cache lives in the worker process: a second job with the
    same calibration and options finds it (no new UndistorterCache)."""
    def caches():
        import unbend.dask as m

        return {k: id(v) for k, v in m._worker_caches.items()}

    ud.correct_files([str(data[0])], data[1], tmp_path / "o1", client=client, recursive=True,
                     device=device, chunk_size=1)
    before = client.run(caches)
    ud.correct_files([str(data[0])], data[1], tmp_path / "o2", client=client, recursive=True,
                     device=device, chunk_size=1)
    after = client.run(caches)
    assert before == after and all(len(v) >= 1 for v in after.values())


def test_per_file_errors_come_back(client, data, reference, device, tmp_path):
    src = tmp_path / "in"
    for p in data[0].rglob("*.png"):
        dst = src / p.relative_to(data[0])
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(p.read_bytes())
    (src / "a" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    assert cv2.imwrite(str(src / "b" / "small.png"), np.zeros((10, 12), np.uint8))
    rep = ud.correct_files([str(src)], data[1], tmp_path / "out", client=client, recursive=True,
                           device=device, chunk_size=5)
    assert len(rep.ok) == N_FILES
    reasons = {Path(r.path).name: r.reason for r in rep.failed}
    assert set(reasons) == {"corrupt.png", "small.png"}
    assert "cannot decode" in reasons["corrupt.png"]
    assert "12x10 but the calibration is for 64x48" in reasons["small.png"]
    assert digest_tree(tmp_path / "out") == reference   # nothing written for the bad files


def test_refuses_overwrite_before_submitting(client, data, device, tmp_path, monkeypatch):
    submitted = []
    monkeypatch.setattr(client, "submit", lambda *a, **k: submitted.append(a))
    monkeypatch.setattr(client, "run", lambda *a, **k: submitted.append(a))
    src = tmp_path / "in"
    src.mkdir()
    p = data[0] / "a" / "f00.png"
    (src / "x.png").write_bytes(p.read_bytes())
    before = digest_tree(src)
    with pytest.raises(OutputError, match="would overwrite the input"):
        ud.correct_files([str(src / "x.png")], data[1], src, client=client, device=device)
    assert digest_tree(src) == before
    assert not submitted              # refused on the client: nothing sent to the cluster


def test_bad_device_fails_on_the_workers_before_work(client, data, tmp_path):
    from unbend.errors import OpenCLError

    with pytest.raises(OpenCLError, match="worker check failed"):
        ud.correct_files([str(data[0])], data[1], tmp_path / "out", client=client,
                         recursive=True, device="no-such-device-xyz")
    assert not list((tmp_path / "out").rglob("*.png"))


def test_cancel_stops_the_workers(client, data, reference, device, tmp_path):
    stop = threading.Event()
    with pytest.raises(BatchInterrupted) as ei:
        ud.correct_files([str(data[0])], data[1], tmp_path / "out", client=client,
                         recursive=True, device=device, chunk_size=1, cancel=stop,
                         progress=lambda r, d, t: stop.set())
    rep = ei.value.report
    assert rep.interrupted and rep.cancelled and rep.ok
    assert len(rep.ok) + len(rep.cancelled) == N_FILES and not rep.failed
    got = digest_tree(tmp_path / "out")
    # what was written is complete (identical to the local batch), and reported ok
    assert all(got[k] == reference[k] for k in got)
    assert set(got) == {str(Path(r.output).relative_to(tmp_path / "out")) for r in rep.ok}
    assert not temps(tmp_path / "out")


def _die_at_first_write(marker: str) -> int:
    """Installed on one worker: its first output write leaves half a
    temporary file and kills the worker process."""
    import os as _os
    import tempfile as _tempfile

    from unbend.workflows import batch as _batch

    def dying_write(dest, data, **kw):
        fd, _tmp = _tempfile.mkstemp(prefix=f".{dest.name}.", suffix=_batch.TEMP_SUFFIX,
                                     dir=dest.parent)
        _os.write(fd, data[: len(data) // 2])
        with open(marker, "w") as f:
            f.write(str(dest))
        _os._exit(1)

    _batch.atomic_write_bytes = dying_write
    return _os.getpid()


def test_worker_killed_mid_run_loses_nothing(client, data, reference, device, tmp_path):
    """Last on this cluster: one worker dies (its nanny restarts it)."""
    marker = tmp_path / "died"
    victim = sorted(client.nthreads())[0]
    # a first job so that both workers are warm and take tasks at once
    ud.correct_files([str(data[0])], data[1], tmp_path / "warm", client=client, recursive=True,
                     device=device, chunk_size=1)
    client.run(_die_at_first_write, str(marker), workers=[victim])
    rep = ud.correct_files([str(data[0])], data[1], tmp_path / "out", client=client,
                           recursive=True, device=device, chunk_size=2, retries=1)
    assert marker.exists(), "the fault was not triggered"
    assert len(rep.ok) == N_FILES and not rep.failed, rep.to_dict()["failed"]
    assert rep.stale_temps_removed >= 1        # the dead worker's half-written temp
    assert digest_tree(tmp_path / "out") == reference
    assert not temps(tmp_path / "out")
    assert victim not in rep.workers or rep.workers[victim] < N_FILES


# ------------------------------------------------------------------ the CLI
def test_cli_dask_local(data, reference, device, tmp_path, capsys):
    src = tmp_path / "in"
    for p in data[0].rglob("*.png"):
        dst = src / p.relative_to(data[0])
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(p.read_bytes())
    (src / "b" / "corrupt.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    rc = main(["correct", str(src), "-r", "-c", data[1], "-o", str(out), "--device", device,
               "--dask", "local:2", "--chunk-size", "4", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 1                                   # one file failed
    assert d["ok"] == N_FILES and [Path(f["path"]).name for f in d["failed"]] == ["corrupt.png"]
    assert d["dask"]["tasks"] == 4 and d["jobs"] == 2
    assert digest_tree(out) == reference and not temps(out)

"""Shared pieces of the robustness and fault-injection tests.

* :func:`tally` counts what the tests tried (inputs, injected faults, what
  survived).  With ``UNBEND_ROBUSTNESS_REPORT=path.json`` set the counts are
  written there when the test process exits; ``docs/robustness.md`` quotes
  such a run.
* small calibrations sized to match a frame, a deterministic textured image,
  and the engine's output recomputed on the CPU from its own maps
  (``reference.remap_bilinear`` + ``to_dtype`` on ``Undistorter.maps()``);
* :func:`cli` runs ``python -m unbend.cli.main`` in a subprocess, optionally
  with a shim run first (block pyopencl, slow down fsync, ...);
* :class:`FullDisk` makes file writes fail with ENOSPC after a byte budget;
* :class:`DeviceBudget` makes ``pyopencl.Buffer`` fail like a device whose
  memory (or per-allocation limit) is exhausted, and tracks live bytes.
"""
from __future__ import annotations

import atexit
import errno
import json
import math
import os
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------ counts
_COUNTS: dict = defaultdict(lambda: defaultdict(int))
_COUNTS_LOCK = threading.Lock()


def tally(section: str, **counts: int) -> None:
    """Add ``counts`` (e.g. ``tried=1, rejected=1``) to ``section``."""
    with _COUNTS_LOCK:
        for k, v in counts.items():
            _COUNTS[section][k] += int(v)


def counts() -> dict:
    with _COUNTS_LOCK:
        return {s: dict(v) for s, v in sorted(_COUNTS.items())}


def _dump() -> None:
    path = os.environ.get("UNBEND_ROBUSTNESS_REPORT")
    if not path or not _COUNTS:
        return
    p = Path(path)
    old = {}
    if p.exists():   # both test files add to one report
        try:
            old = json.loads(p.read_text())
        except ValueError:
            old = {}
    for s, v in counts().items():
        old.setdefault(s, {})
        for k, n in v.items():
            old[s][k] = old[s].get(k, 0) + n
    p.write_text(json.dumps(dict(sorted(old.items())), indent=2) + "\n")


atexit.register(_dump)


# ------------------------------------------------------------------ data
def tiny_calibration(w: int, h: int, k1: float = 0.05, k2: float = 0.0, tangential=True):
    """Mild barrel distortion scaled to a ``w x h`` frame (k1 * L at the corners,
    L half the diagonal), centre off the pixel grid."""
    from unbend.calib.calfile import Calibration
    from unbend.calib.model import BrownModel

    L = 0.5 * math.hypot(w, h)
    tang = (0.001 / L, -0.002 / L) if tangential else ()
    fwd = BrownModel(((w - 1) / 2 + 0.137, (h - 1) / 2 - 0.071), (k1 / L ** 2, k2 / L ** 4), tang)
    return Calibration((w, h), fwd)


def textured(shape, dtype, seed=0) -> np.ndarray:
    """Noise plus a smooth pattern over most of the dtype's range (never constant)."""
    rng = np.random.default_rng(seed)
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    v = 0.5 + 0.4 * np.sin(xx / 3.1 + 0.3) * np.cos(yy / 2.3 - 0.2)
    if len(shape) == 3:
        v = v[..., None] * np.linspace(1.0, 0.6, shape[2])
    v = 0.5 * v + 0.5 * rng.uniform(0.0, 1.0, shape)
    dt = np.dtype(dtype)
    if dt.kind == "u":
        return np.floor(v * np.iinfo(dt).max).astype(dt)
    return v.astype(dt)


def cpu_output(und, image) -> np.ndarray:
    """What ``und(image)`` must return: the float64 bilinear sampler at the
    engine's own source positions, rounded like the kernel."""
    from unbend.calib.reference import remap_bilinear, to_dtype

    mx, my = und.maps()
    return to_dtype(remap_bilinear(np.asarray(image), mx, my, und.border, und.border_value),
                    und.dtype)


def assert_matches_cpu(got, und, image) -> None:
    """Integer outputs within 1 LSB (float32 weights in the kernel, float64 on
    the CPU: a value on a rounding boundary may round the other way); float32
    within 1e-4 of the [0, 1] data range."""
    ref = cpu_output(und, image)
    assert got.shape == ref.shape and got.dtype == ref.dtype, (got.shape, ref.shape)
    d = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    tol = 1.0 if und.dtype.kind == "u" else 1e-4
    assert d.max() <= tol, f"max |diff| {d.max()} at {np.unravel_index(d.argmax(), d.shape)}"


def read_frames(path) -> list:
    """Every frame ``cv2.VideoCapture`` decodes from ``path``, in order."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


# ------------------------------------------------------------------ processes
def env(**extra) -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e.pop("UNBEND_ROBUSTNESS_REPORT", None)
    e.update({k: str(v) for k, v in extra.items()})
    return e


def cli_command(args, shim: str = "") -> list:
    """``python -c "<shim>; main(args)"``: the CLI as a user runs it, after ``shim``."""
    code = (shim + "\n" if shim else "") + \
        "import sys\nfrom unbend.cli.main import main\nsys.exit(main(sys.argv[1:]))\n"
    return [sys.executable, "-c", code] + [str(a) for a in args]


def cli(args, shim: str = "", timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cli_command(args, shim), env=env(), capture_output=True, text=True,
                          timeout=timeout, **kw)


#: a shim that makes ``import pyopencl`` fail, as on a machine without it
NO_PYOPENCL = "import sys\nsys.modules['pyopencl'] = None"

#: a shim that makes every fsync take 40 ms, so a kill lands mid-batch (and
#: often between a temporary file's write and its rename)
SLOW_FSYNC = ("import os, time\n_fsync = os.fsync\n"
              "def _slow(fd):\n    time.sleep(0.04)\n    return _fsync(fd)\nos.fsync = _slow")

#: a shim that makes every engine call take 25 ms more and print
#: ``unbend-test: frame N`` to stderr after it, so a test can signal a video
#: run at a known frame
SLOW_FRAMES = ("import sys, time, itertools\nfrom unbend.host.engine import Undistorter as _U\n"
               "_call, _n = _U.__call__, itertools.count(1)\n"
               "def _slow(self, *a, **k):\n    r = _call(self, *a, **k)\n    time.sleep(0.025)\n"
               "    print('unbend-test: frame', next(_n), file=sys.stderr, flush=True)\n"
               "    return r\n_U.__call__ = _slow")


def file_size_limit(nbytes: int, before: str = "") -> str:
    """A shim that makes the process unable to grow any file past ``nbytes``
    (``RLIMIT_FSIZE``; writes beyond fail with EFBIG, SIGXFSZ ignored): a full
    disk as native code (FFmpeg inside ``cv2.VideoWriter``) meets it.
    ``before="module:function"``: only from the first call of that function on
    (so kernel caches written earlier are not affected)."""
    limit = ("import resource, signal\nsignal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
             f"resource.setrlimit(resource.RLIMIT_FSIZE, ({int(nbytes)}, {int(nbytes)}))")
    if not before:
        return limit
    mod, fn = before.split(":")
    body = "\n".join("    " + line for line in limit.splitlines())
    return (f"import importlib\n_m = importlib.import_module({mod!r})\n_f = _m.{fn}\n"
            f"def _limited(*a, **k):\n{body}\n    return _f(*a, **k)\n_m.{fn} = _limited")


# ------------------------------------------------------------------ faults
class FullDisk:
    """Patch ``os.fdopen`` in a module so files it opens for writing accept
    ``budget`` bytes (shared by all of them), then fail with ENOSPC after a
    partial write, as a full disk does.  ``failures`` counts the refusals."""

    def __init__(self, monkeypatch, module, budget: int):
        self.budget = budget
        self.written = 0
        self.failures = 0
        real = os.fdopen
        outer = self

        class File:
            def __init__(self, f):
                self._f = f

            def write(self, data):
                room = outer.budget - outer.written
                if len(data) > room:
                    if room > 0:
                        self._f.write(data[:room])
                        self._f.flush()
                        outer.written += room
                    outer.failures += 1
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                outer.written += len(data)
                return self._f.write(data)

            def __getattr__(self, name):
                return getattr(self._f, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self._f.close()
                return False

        def fdopen(fd, mode="r", *a, **k):
            f = real(fd, mode, *a, **k)
            return File(f) if ("w" in mode or "a" in mode) else f

        monkeypatch.setattr(module.os, "fdopen", fdopen)


class DeviceBudget:
    """Replace ``pyopencl.Buffer`` by a subclass that refuses allocations like a
    device: one larger than ``max_alloc`` fails as PoCL does
    (``LogicError: INVALID_BUFFER_SIZE``), and once the live bytes would pass
    ``total`` it fails with ``MemoryError: MEM_OBJECT_ALLOCATION_FAILURE``.
    Live bytes are tracked until each buffer is released or collected."""

    def __init__(self, monkeypatch, total: int | None = None, max_alloc: int | None = None):
        import weakref

        import pyopencl as cl

        self.total, self.max_alloc = total, max_alloc
        self.live = 0
        self.peak = 0
        self.refused = 0
        self.allocated = 0
        lock = threading.Lock()
        outer = self

        class Buffer(cl.Buffer):
            def __init__(self, context, flags, size=0, hostbuf=None):
                nbytes = int(size) if hostbuf is None else np.asarray(hostbuf).nbytes
                with lock:
                    if outer.max_alloc is not None and nbytes > outer.max_alloc:
                        outer.refused += 1
                        raise cl.LogicError("clCreateBuffer failed: INVALID_BUFFER_SIZE")
                    if outer.total is not None and outer.live + nbytes > outer.total:
                        outer.refused += 1
                        raise cl.MemoryError("clCreateBuffer failed: MEM_OBJECT_ALLOCATION_FAILURE")
                    outer.live += nbytes
                    outer.allocated += 1
                    outer.peak = max(outer.peak, outer.live)
                super().__init__(context, flags, size, hostbuf)
                self._fin = weakref.finalize(self, outer._free, nbytes)

            def release(self):
                super().release()
                self._fin()

        self.cls = Buffer
        monkeypatch.setattr(cl, "Buffer", Buffer)

    def _free(self, nbytes):
        self.live -= nbytes

"""The performance benchmark: unbend beside OpenCV, the §5.1 ablations and the copy floor.

For every (frame size, case) -- a case is a pixel type and channel count,
``gray8`` = uint8 HxW, ``rgb8`` = uint8 HxWx3, ``rgba8``, ``gray16`` = uint16,
``grayf32`` = float32 -- on one input image and one strong lens
(:func:`bench_lens`), in one process, the timed methods are:

* ``unbend_e2e``: :class:`~unbend.host.engine.Undistorter` ``__call__`` with
  ``out=`` preallocated, NumPy in and out (wall clock, ``time.perf_counter``);
* ``unbend_kernel``: the same calls' kernel time (OpenCL event profiling on a
  queue with ``PROFILING_ENABLE``);
* ``closed_kernel`` / ``lut_kernel`` / ``newton_kernel``: the ablation
  kernels of ``unbend/kernels/ablation.cl``, which share one sampler (thesis
  §5.1 method 3: the engine's closed-form coordinate function; method 2:
  bilinear sampling at positions read from precomputed float32 maps;
  method 1: Newton on the forward model per pixel), kernel time by event
  profiling;
* ``cv2_remap_32f``: ``cv2.remap`` with precomputed CV_32FC1 maps and a
  preallocated ``dst``; ``cv2_remap_16s``: the same with
  ``cv2.convertMaps`` CV_16SC2 + CV_16UC1 maps; ``cv2_undistort``:
  ``cv2.undistort`` with ``(K, dist)`` from :func:`opencv_camera` (an exact
  conversion of the closed-form R3P2 inverse, not a fit); ``cv2_umat_remap``:
  ``cv2.remap`` on ``cv2.UMat`` (maps resident, NumPy in and out) when
  ``cv2.ocl.haveOpenCL()``, reported absent otherwise;
* ``numpy_copy`` (``np.copyto`` of the frame), ``cl_copy_kernel`` (the
  ``copy_words`` kernel, event time) and ``cl_copy_buffer``
  (``enqueue_copy`` buffer to buffer, event time): the copy floor.

Every repeat runs every method once, in an order rotated by one per repeat
(interleaved, so a burst of load from other processes hits all methods);
warm-up rounds run first, outside the timed region; the garbage collector is
off while timing.  Statistics: median and IQR (75th - 25th percentile) in
milliseconds, megapixels per second of the median.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV).
"""
from __future__ import annotations

import datetime as _dt
import gc
import hashlib
import json
import math
import os
import platform as _platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..calib.calfile import Calibration
from ..calib.inverse import fit_inverse, mapping_error
from ..calib.model import BrownModel
from ..calib.reference import invert, output_positions

__all__ = [
    "CASES", "DEFAULT_SIZES", "QUICK_SIZES", "bench_lens", "bench_calibration", "opencv_camera",
    "reference_maps", "ablation_defines", "Ablations", "CopyFloor", "parse_sizes", "parse_cases",
    "summarise", "environment", "run_bench", "format_markdown", "write_json",
]

#: case name -> (channels, dtype)
CASES = {
    "gray8": (1, np.uint8), "rgb8": (3, np.uint8), "rgba8": (4, np.uint8),
    "gray16": (1, np.uint16), "rgb16": (3, np.uint16), "rgba16": (4, np.uint16),
    "grayf32": (1, np.float32), "rgbf32": (3, np.float32), "rgbaf32": (4, np.float32),
}
DEFAULT_CASES = ("gray8", "rgb8", "rgba8", "gray16", "grayf32")
DEFAULT_SIZES = ((1920, 1080), (3840, 2160))
QUICK_SIZES = ((320, 240),)
#: the Newton ablation: iteration limit and step tolerance (source pixels)
NEWTON_MAX_ITER = 10
NEWTON_TOL_PX = 1e-3
LOCAL_X = 64                       # work-group width, as the engine
RAMP_MARGIN = 1.0                  # ramp probe: keep positions 1 px inside the frame

METHODS = ("unbend", "closed_kernel", "lut_kernel", "newton_kernel", "cv2_remap_32f", "cv2_remap_16s",
           "cv2_undistort", "cv2_umat_remap", "numpy_copy", "cl_copy_kernel", "cl_copy_buffer")
BASELINES = ("cv2_remap_32f", "cv2_remap_16s", "cv2_undistort", "cv2_umat_remap")


# ----------------------------------------------------------------- the lens
def bench_lens(size) -> BrownModel:
    """A strong, wide-angle, real-lens-like forward model for a ``W x H`` frame.

    Normalised to ``L`` = half the frame diagonal (so it scales with the
    frame): barrel ``K = (0.052, 0.011, 0.004) / L^2i``, tangential
    ``P = (0.0011, -0.0007) / L``, and a distortion centre 0.9 % of the width
    right of and 0.8 % of the height above the frame centre.  The
    displacement is about 7 % of ``L`` at the farthest corner (see
    ``lens.corner_displacement`` in the report).
    """
    w, h = int(size[0]), int(size[1])
    L = 0.5 * math.hypot(w, h)
    centre = ((w - 1) / 2 + 0.009 * w, (h - 1) / 2 - 0.008 * h)
    k = (0.052, 0.011, 0.004)
    p = (0.0011, -0.0007)
    return BrownModel(centre, tuple(ki / L ** (2 * (i + 1)) for i, ki in enumerate(k)),
                      tuple(pi / L for pi in p))


def bench_calibration(size, framing: str = "same") -> Calibration:
    """:func:`bench_lens` with its closed-form R3P2 inverse fitted for ``framing``."""
    fwd = bench_lens(size)
    fit = fit_inverse(fwd, size, framing, spec="R3P2")
    return Calibration(tuple(int(s) for s in size), fwd, fit.model, dict(fit.domain),
                       fit={"inverse_fit": fit.stats})


def _lens_summary(fwd: BrownModel, size) -> dict:
    w, h = size
    L = 0.5 * math.hypot(w, h)
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    dx, dy = fwd.displacement(corners[:, 0], corners[:, 1])
    d = np.hypot(dx, dy)
    return {"forward": fwd.to_dict(), "half_diagonal_px": L,
            "corner_displacement_px": [float(v) for v in d],
            "corner_displacement_max_pct_of_half_diagonal": float(100 * d.max() / L)}


def opencv_camera(inverse: BrownModel, size, focal: float | None = None):
    """``(K, dist)`` for ``cv2.undistort`` equal to ``inverse`` (no fit needed).

    OpenCV's 5-coefficient model maps an undistorted normalised point
    ``(x, y) = (q - c) / f`` to its distorted position -- the direction of
    unbend's inverse model -- and has the same form as an R3P2 Brown model
    without gain.  With ``fx = fy = f`` and the principal point at the
    inverse's centre: ``k_i = K_i f^2i``, and (OpenCV writes the tangential
    pair the other way round) ``p1 = P2 f``, ``p2 = P1 f``.  ``f`` is
    arbitrary (default: half the frame diagonal).  ``newCameraMatrix=K``
    then gives the ``same`` framing.  Raises ``ValueError`` for models
    OpenCV's 5-coefficient form cannot express (gain, > 3 radial or > 2
    tangential terms).
    """
    if inverse.gain.kind != "none" and not inverse.gain.is_unity:
        raise ValueError(f"inverse model: expected no angular gain for OpenCV, got {inverse.gain.kind}")
    if len(inverse.radial) > 3 or len(inverse.tangential) not in (0, 2):
        raise ValueError("inverse model: expected at most 3 radial and 0 or 2 tangential terms "
                         f"for OpenCV, got {len(inverse.radial)} and {len(inverse.tangential)}")
    f = float(focal) if focal else 0.5 * math.hypot(*size)
    k = list(inverse.radial) + [0.0] * (3 - len(inverse.radial))
    P1, P2 = inverse.tangential if inverse.tangential else (0.0, 0.0)
    cx, cy = inverse.centre
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    dist = np.array([k[0] * f ** 2, k[1] * f ** 4, P2 * f, P1 * f, k[2] * f ** 6])
    return K, dist


def reference_maps(forward: BrownModel, size, scale: float = 1.0, rows: int = 128):
    """Exact float64 source positions of every output pixel (Newton inverse of
    ``forward``, ``reference.invert``), computed in blocks of ``rows`` rows to
    bound memory.  Returns ``(map_x, map_y, converged)``, each ``(H, W)``."""
    w, h = int(size[0]), int(size[1])
    px, py = output_positions(size, forward.centre, scale)
    mx = np.empty((h, w))
    my = np.empty((h, w))
    ok = np.empty((h, w), bool)
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        res = invert(forward, px[r0:r1], py[r0:r1])
        mx[r0:r1], my[r0:r1], ok[r0:r1] = res.x, res.y, res.converged
    return mx, my, ok


def _position_error(mx, my, ref, mask=None) -> dict:
    """RMS / worst case / 99th percentile of the Euclidean distance (source px)."""
    rx, ry, ok = ref
    m = ok if mask is None else (ok & mask)
    e = np.hypot(np.asarray(mx, np.float64)[m] - rx[m], np.asarray(my, np.float64)[m] - ry[m])
    if e.size == 0:
        return {"rms_px": None, "max_px": None, "p99_px": None, "pixels": 0}
    return {"rms_px": float(np.sqrt(np.mean(e * e))), "max_px": float(e.max()),
            "p99_px": float(np.percentile(e, 99)), "pixels": int(e.size)}


# ---------------------------------------------------------- ablation kernels
def ablation_defines(forward: BrownModel, size, scale: float, channels: int, dtype,
                     border: str = "constant", border_value: float = 0.0,
                     max_iter: int = NEWTON_MAX_ITER, tol_px: float = NEWTON_TOL_PX,
                     inverse: BrownModel | None = None, refine: int = 0) -> dict:
    """The ``-D`` macros of ``ablation.cl``: the geometry and the models
    exactly as the engine sets them for the undistortion program (centre split into
    integer and fraction, ``L`` = half the diagonal, normalised models), plus
    pixel type, border, the closed form's ``REFINE`` steps and the Newton
    limits (``NEWTON_TOL`` in normalised units: ``tol_px / L``).  Without
    ``inverse`` the closed-form kernel starts from the point itself."""
    from ..host import codegen
    from ..host.plan import BORDERS, DTYPES

    w, h = size
    L = 0.5 * math.hypot(w, h)
    s = float(scale)
    cx, cy = forward.centre
    cix, ciy = int(round(cx)), int(round(cy))
    d = {
        "CXI": cix, "CYI": ciy, "CXF": cx - cix, "CYF": cy - ciy,
        "LEN": L, "INV_SL": 1.0 / (s * L), "HAS_SCALE": int(s != 1.0), "SM1": 1.0 / s - 1.0,
        "DTYPE": DTYPES[np.dtype(dtype)], "CHANNELS": int(channels),
        "BORDER": BORDERS[border], "BORDER_VALUE": float(border_value),
        "NEWTON_MAX_ITER": int(max_iter), "NEWTON_TOL": float(tol_px) / L,
    }
    d.update(codegen.model_defines("FWD", forward.normalised(L)))
    d["REFINE"] = int(refine)
    if inverse is not None:
        icx, icy = inverse.centre
        d["DCX"], d["DCY"] = (cx - icx) / L, (cy - icy) / L
        d.update(codegen.model_defines("INV", inverse.normalised(L)))
    return d


def _ev_seconds(ev) -> float:
    return (ev.profile.end - ev.profile.start) * 1e-9


def _gsize(w, h):
    return ((w + LOCAL_X - 1) // LOCAL_X * LOCAL_X, h)


class Ablations:
    """The §5.1 kernels of ``ablation.cl`` for one frame size, pixel type and lens.

    ``queue``: a pyopencl CommandQueue (with ``PROFILING_ENABLE`` for event
    timings).  ``inverse`` / ``refine``: the closed-form kernel's inverse
    model and Newton steps (use the engine's ``inverse`` and ``refine``).
    :meth:`set_image` uploads a source frame, :meth:`set_maps` the float32
    source-position maps of the lookup-table kernel; :meth:`launch_closed`,
    :meth:`launch_lut` and :meth:`launch_newton` enqueue one kernel, wait,
    and return its event; :meth:`result` reads the output back.
    :meth:`closed`, :meth:`lut` and :meth:`newton` do all of it for one image.
    """

    def __init__(self, queue, forward: BrownModel, size, scale: float = 1.0, channels: int = 1,
                 dtype=np.uint8, border: str = "constant", border_value: float = 0.0,
                 max_iter: int = NEWTON_MAX_ITER, tol_px: float = NEWTON_TOL_PX,
                 inverse: BrownModel | None = None, refine: int = 0):
        from ..host import codegen
        from ..host.cache import get_program, kernel_source
        from ..host.context import import_cl

        cl = import_cl()
        self._cl = cl
        self.queue = queue
        self.context = queue.context
        self.size = (int(size[0]), int(size[1]))
        self.channels = int(channels)
        self.dtype = np.dtype(dtype)
        self.max_iter = int(max_iter)
        self.refine = int(refine)
        defines = ablation_defines(forward, self.size, scale, channels, dtype, border,
                                   border_value, max_iter, tol_px, inverse, refine)
        self.program = get_program(self.context, kernel_source("ablation.cl"),
                                   codegen.build_options(defines))
        tag = {0: "u8", 1: "u16", 2: "f32"}[defines["DTYPE"]] + f"_c{self.channels}"
        self._lut_knl = cl.Kernel(self.program, "lut_" + tag)
        self._newton_knl = cl.Kernel(self.program, "newton_" + tag)
        self._closed_knl = cl.Kernel(self.program, "closed_" + tag)
        self._maps_knl = cl.Kernel(self.program, "newton_maps")
        self._closed_maps_knl = cl.Kernel(self.program, "closed_maps")
        w, h = self.size
        self.shape = (h, w) if self.channels == 1 else (h, w, self.channels)
        self.frame_bytes = w * h * self.channels * self.dtype.itemsize
        mf = cl.mem_flags
        self.src_g = cl.Buffer(self.context, mf.READ_ONLY, self.frame_bytes)
        self.dst_g = cl.Buffer(self.context, mf.WRITE_ONLY, self.frame_bytes)
        self.mx_g = cl.Buffer(self.context, mf.READ_ONLY, w * h * 4)
        self.my_g = cl.Buffer(self.context, mf.READ_ONLY, w * h * 4)
        self._lut_knl.set_args(self.src_g, self.dst_g, self.mx_g, self.my_g, np.int32(w), np.int32(h))
        self._newton_knl.set_args(self.src_g, self.dst_g, np.int32(w), np.int32(h))
        self._closed_knl.set_args(self.src_g, self.dst_g, np.int32(w), np.int32(h))

    @property
    def device_bytes(self) -> dict:
        """Device memory of each method: frames in and out, plus the maps for the LUT."""
        w, h = self.size
        return {"closed": 2 * self.frame_bytes, "lut": 2 * self.frame_bytes + 8 * w * h,
                "newton": 2 * self.frame_bytes}

    def set_image(self, image) -> None:
        a = np.ascontiguousarray(image, self.dtype)
        if a.size * a.itemsize != self.frame_bytes:
            raise ValueError(f"image: expected {self.dtype.name} {self.shape}, got {a.dtype.name} {a.shape}")
        self._cl.enqueue_copy(self.queue, self.src_g, a)
        self.queue.finish()

    def set_maps(self, map_x, map_y) -> None:
        w, h = self.size
        for m, g in ((map_x, self.mx_g), (map_y, self.my_g)):
            a = np.ascontiguousarray(m, np.float32)
            if a.shape != (h, w):
                raise ValueError(f"map: expected float32 ({h}, {w}), got {a.shape}")
            self._cl.enqueue_copy(self.queue, g, a)
        self.queue.finish()

    def _launch(self, knl):
        ev = self._cl.enqueue_nd_range_kernel(self.queue, knl, _gsize(*self.size), (LOCAL_X, 1))
        ev.wait()
        return ev

    def launch_closed(self):
        return self._launch(self._closed_knl)

    def launch_lut(self):
        return self._launch(self._lut_knl)

    def launch_newton(self):
        return self._launch(self._newton_knl)

    def result(self) -> np.ndarray:
        out = np.empty(self.shape, self.dtype)
        self._cl.enqueue_copy(self.queue, out, self.dst_g)
        self.queue.finish()
        return out

    def closed(self, image) -> np.ndarray:
        """The closed-form method (the engine's, with this file's sampler) on one image."""
        self.set_image(image)
        self.launch_closed()
        return self.result()

    def lut(self, image, map_x, map_y) -> np.ndarray:
        """The lookup-table method on one image."""
        self.set_image(image)
        self.set_maps(map_x, map_y)
        self.launch_lut()
        return self.result()

    def newton(self, image) -> np.ndarray:
        """The per-pixel Newton method on one image."""
        self.set_image(image)
        self.launch_newton()
        return self.result()

    def _maps(self, knl, with_steps: bool):
        cl = self._cl
        w, h = self.size
        mf = cl.mem_flags
        arrays = [np.empty((h, w), np.float32), np.empty((h, w), np.float32)]
        if with_steps:
            arrays.append(np.empty((h, w), np.int32))
        bufs = [cl.Buffer(self.context, mf.WRITE_ONLY, a.nbytes) for a in arrays]
        knl.set_args(*bufs, np.int32(w), np.int32(h))
        cl.enqueue_nd_range_kernel(self.queue, knl, _gsize(w, h), (LOCAL_X, 1))
        for a, b in zip(arrays, bufs):
            cl.enqueue_copy(self.queue, a, b)
        self.queue.finish()
        for b in bufs:
            b.release()
        return tuple(arrays)

    def newton_maps(self):
        """``(map_x, map_y, steps)``: the Newton kernel's float32 source
        positions and its steps per pixel (``max_iter + 1``: not converged)."""
        return self._maps(self._maps_knl, True)

    def closed_maps(self):
        """``(map_x, map_y)``: the closed-form kernel's float32 source positions."""
        return self._maps(self._closed_maps_knl, False)


class CopyFloor:
    """OpenCL copies of ``nbytes`` (rounded up to 16): the ``copy_words``
    kernel and ``enqueue_copy`` buffer to buffer; each launch returns its event."""

    def __init__(self, queue, nbytes: int):
        from ..host.cache import get_program, kernel_source
        from ..host.context import import_cl

        cl = import_cl()
        self._cl = cl
        self.queue = queue
        self.nbytes = int(nbytes)
        self.words = (self.nbytes + 15) // 16
        mf = cl.mem_flags
        fill = np.random.default_rng(1).integers(0, 2 ** 32, self.words * 4, dtype=np.uint32)
        self.src_g = cl.Buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=fill)
        self.dst_g = cl.Buffer(queue.context, mf.READ_WRITE, self.words * 16)
        prg = get_program(queue.context, kernel_source("ablation.cl"), [])
        self._knl = cl.Kernel(prg, "copy_words")
        self._knl.set_args(self.src_g, self.dst_g, np.int32(self.words))
        self._g = ((self.words + LOCAL_X - 1) // LOCAL_X * LOCAL_X,)

    def launch_kernel(self):
        ev = self._cl.enqueue_nd_range_kernel(self.queue, self._knl, self._g, (LOCAL_X,))
        ev.wait()
        return ev

    def launch_buffer_copy(self):
        ev = self._cl.enqueue_copy(self.queue, self.dst_g, self.src_g, byte_count=self.words * 16)
        ev.wait()
        return ev

    def check(self) -> bool:
        a = np.empty(self.words * 4, np.uint32)
        b = np.empty_like(a)
        self._cl.enqueue_copy(self.queue, a, self.src_g)
        self._cl.enqueue_copy(self.queue, b, self.dst_g)
        self.queue.finish()
        return bool(np.array_equal(a, b))


class PeakRate:
    """The device's float multiply-add throughput (``fma_peak`` and
    ``fma_peak16`` in ablation.cl, 8 and 16 lanes per chain): operations per
    second, each multiply and each add one operation, the best kernel's best
    of ``rounds`` launches of ``items`` work items."""

    ITERS = 512
    KERNELS = {"fma_peak": (8 * 8 * 2, "8 float8 multiply-add chains per work item"),
               "fma_peak16": (8 * 16 * 2, "8 float16 multiply-add chains per work item "
                                          "(16 float8 without AVX-512)")}

    def __init__(self, queue, items: int = 1 << 15):
        from ..host.cache import get_program, kernel_source
        from ..host.context import import_cl

        cl = import_cl()
        self._cl = cl
        self.queue = queue
        self.items = int(items)
        self.out_g = cl.Buffer(queue.context, cl.mem_flags.WRITE_ONLY, 4 * self.items)
        prg = get_program(queue.context, kernel_source("ablation.cl"), [])
        self._knls = {}
        for name in self.KERNELS:
            k = cl.Kernel(prg, name)
            k.set_args(self.out_g, np.float32(0.999), np.float32(1e-3), np.int32(self.ITERS))
            self._knls[name] = k

    def measure(self, rounds: int = 5) -> dict:
        rates = {}
        for name, knl in self._knls.items():
            best = None
            for _ in range(rounds + 1):          # the first launch warms up
                ev = self._cl.enqueue_nd_range_kernel(self.queue, knl, (self.items,), (LOCAL_X,))
                ev.wait()
                t = _ev_seconds(ev)
                best = t if best is None or t < best else best
            ops = self.items * self.ITERS * self.KERNELS[name][0]
            rates[name] = (ops / best, best)
        name = max(rates, key=lambda k: rates[k][0])
        rate, seconds = rates[name]
        return {"ops_per_s": rate, "gops": rate / 1e9, "seconds": seconds,
                "by_kernel_gops": {k: v[0] / 1e9 for k, v in rates.items()},
                "kernel": f"{name} (ablation.cl): {self.KERNELS[name][1]}, the faster of "
                          + " and ".join(f"{k} {v[0] / 1e9:.0f}" for k, v in rates.items())
                          + " G ops/s"}


def _brown_ops(nr: int, nt: int, gain: str, jac: bool) -> int:
    """Lane operations of ``brown_eval`` (kernels/models/brown.cl) for one point."""
    ops = 3                                              # r2 = x*x + y*y
    if nr > 0:
        ops += 2 * (nr - 1) + 1 + 2                      # Horner, * r2; dx, dy = x gR, y gR
        if jac:
            ops += 2 * (nr - 1)                          # dR Horner
        if gain == "none":
            if jac:
                ops += 3 + 3 + 1 + 3                     # hx, hy; axx; axy (= ayx); ayy
        else:
            if jac:
                ops += 1 + 4 + 3 + 3 + 4                 # g2dR; axx, axy, ayx, ayy
            if gain in ("conic", "sine"):
                ops += 16 + (8 if jac else 0)            # direction, cos/sin t, f (+ df, dfx, dfy)
            else:                                        # zero-order, first-order
                ops += 12 + (8 if jac else 0)            # atan2 (one op here), wrap, f (+ df ...)
            ops += 1 + (6 if jac else 0)                 # gR = g R (+ R dgx terms)
    if nt >= 2:
        ops += 1 + 6 + 6 + 2                             # xy; tx, ty; dx += tx, dy += ty
        if nt > 2:
            ops += 2 * (nt - 3) + 2 + 2                  # S Horner, 1 + acc r2, tx S, ty S
        if jac:
            ops += 3 + 4 + 1 + 1 + 4                     # cross, axx, axy, ayx, ayy
            if nt > 2:
                ops += 2 * (nt - 3) + 12                 # dS Horner, the 2 t dS terms, * S
    return ops


#: lane operations of RECIP (kernels/lanes.cl): the estimate and one Newton-Raphson step
_RECIP_OPS = 4


def _newton_ops(nr: int, nt: int, gain: str) -> int:
    """Lane operations of one Newton step of ``source_offset`` (kernels/newton.cl, models/brown.cl)."""
    if gain == "none" and nt <= 2:                       # the written-out common case
        ops = 2 + 3                                      # X, Y; r2
        if nr > 0:
            ops += 4 * (nr - 1) + 1 + 4                  # R and h Horner, * r2; ex, ey += X R, Y R
            ops += 1 + 1 + 3 + 2 + 1                     # hX; a = 1 + R; d; a; b
        if nt == 2:
            ops += 1 + 7 + 7 + 4 + 4 + 4                 # XY; ex, ey tangential; a, b, d terms
    else:
        ops = 2 + _brown_ops(nr, nt, gain, True) + 2     # X, Y; forward + Jacobian; e += d
    return ops + 3 + _RECIP_OPS + 5 + 5                  # det, 1 / det; dx, dy updates


def kernel_ops_per_pixel(und) -> dict:
    """Arithmetic operations per output pixel of the engine's kernel, counted
    from the kernel's expressions (each add, multiply, divide, compare,
    select and conversion one lane operation; square roots and atan2 one
    each, so the count is a lower bound; per-row scalar work left out).
    The tap unpacking is counted for the per-lane loads; the x86 row
    windows (kernels/x86/rows.cl) replace it by a few shuffles per 8 pixels.
    Brown calibrations only (None for OpenCV ones); the engine's format must
    be known (given, or fixed by a first image)."""
    if und.inverse is None:
        return None
    if und.channels is None or und.dtype is None:
        raise ValueError("kernel_ops_per_pixel: the engine's channels/dtype are not known yet "
                         "(give them, or call it on an image first)")
    inv, fwd = und.inverse, und.forward
    closed = 3 + 2                                      # ax = u - CXI - CXF; tx, + DCX
    nr, nt = len(inv.radial), len(inv.tangential)
    # ROW_POLY: X = x^2, two Horner chains in X, the P1 / P2 terms
    row_poly = closed + 1 + 2 * nr + (3 if nt == 2 else 1)
    if inv.gain.kind == "none" and nr >= 1 and nt in (0, 2):
        closed = row_poly
    else:
        closed += _brown_ops(nr, nt, inv.gain.kind, False)
    newton = und.refine * _newton_ops(len(fwd.radial), len(fwd.tangential), fwd.gain.kind)
    gain_lattice = und.newton_lattice and "gain_lattice" in und.features
    if und.newton_lattice:
        # 16 lattice points per 64 pixels: the closed form and the steps there
        # (with the gain on the lattice, also the gain-free base there), the
        # correction (2); per pixel two picks, a lerp and an add per coordinate
        newton = (closed + newton + 2 + (row_poly if gain_lattice else 0)) * 16 / 64 + 2 * 5
        if gain_lattice:
            closed = row_poly                           # per pixel: the inverse without its gain
        if "lattice_full" in und.features:
            # the whole displacement on the lattice: per pixel only the picks and lerps; with
            # lattice rows, 2 lattice rows per LATTICE_ROWS pixel rows and a blend (2 ops per
            # lattice value, 32 values per row of an item: 1 op per pixel)
            at = (closed + und.refine * _newton_ops(len(fwd.radial), len(fwd.tangential),
                                                    fwd.gain.kind) + 2)
            if "lattice_rows" in und.features:
                from ..host.engine import LATTICE_ROWS
                newton = at * 2 * 16 / (64 * LATTICE_ROWS) + 1 + 2 * 5
            else:
                newton = at * 16 / 64 + 2 * 5
            closed = 0
    coords = int(round(closed + newton + 2 + (2 if und.scale != 1.0 else 0)))   # LEN * d (+ ax * SM1)
    sample = 11                                         # interior test (4 compares, 3 ands, converts)
    sample += 12 + 7                                    # floor, weights; tap indices
    per_channel = 9 + (5 if und.dtype.kind != "f" else 0)   # 3 lerps (+ round, saturate, convert)
    unpack = 3 * 4 * und.channels if und.dtype == np.uint8 else 4 * und.channels
    total = coords + sample + unpack + per_channel * und.channels
    return {"ops_per_px": int(total), "coordinates": coords,
            "refine": int(und.refine), "newton_lattice": bool(und.newton_lattice),
            "sampling": int(sample + unpack + per_channel * und.channels),
            "method": "counted from the kernel's expressions (kernel_ops_per_pixel); "
                      "a lower bound"}


# ------------------------------------------------------------------ parsing
def _parse_size(text: str):
    try:
        a, b = text.strip().lower().split("x")
        w, h = int(a), int(b)
    except ValueError:
        raise ValueError(f"size: expected WxH like 1920x1080, got {text!r}") from None
    if w < 8 or h < 8:
        raise ValueError(f"size: expected at least 8x8, got {text!r}")
    return w, h


def parse_cases(text) -> list:
    """``"gray8,rgb8"`` (or ``+`` separated, or a list) -> validated case names."""
    items = text if isinstance(text, (list, tuple)) else str(text).replace("+", ",").split(",")
    out = []
    for c in items:
        c = c.strip()
        if not c:
            continue
        if c not in CASES:
            raise ValueError(f"case: expected one of {', '.join(CASES)}, got {c!r}")
        if c not in out:
            out.append(c)
    if not out:
        raise ValueError("cases: expected at least one case")
    return out


def parse_sizes(text, default_cases=DEFAULT_CASES) -> list:
    """``"1920x1080,3840x2160:gray8+rgb8"`` -> ``[((W, H), [cases]), ...]``.

    A size may carry its own cases after ``:`` (``+`` separated); the others
    get ``default_cases``."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        size_text, _, cases = part.partition(":")
        out.append((_parse_size(size_text), parse_cases(cases) if cases else list(default_cases)))
    if not out:
        raise ValueError("sizes: expected at least one WxH")
    return out


# --------------------------------------------------------------- statistics
def summarise(seconds, pixels: int | None = None) -> dict:
    """Median, IQR (75th - 25th percentile), quartiles and min in ms, and
    megapixels per second of the median."""
    t = np.asarray([s for s in seconds if s is not None], np.float64) * 1e3
    if t.size == 0:
        return {"n": 0, "median_ms": None, "iqr_ms": None, "q25_ms": None, "q75_ms": None,
                "min_ms": None, "mpx_per_s": None}
    q25, med, q75 = np.percentile(t, [25, 50, 75])
    out = {"n": int(t.size), "median_ms": float(med), "iqr_ms": float(q75 - q25),
           "q25_ms": float(q25), "q75_ms": float(q75), "min_ms": float(t.min())}
    out["mpx_per_s"] = float(pixels / 1e6 / (med * 1e-3)) if pixels and med > 0 else None
    return out


# -------------------------------------------------------------- environment
def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return _platform.processor() or None


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=5)
        return r.stdout.strip() or None if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def environment(device) -> dict:
    """Device, driver, platform, library versions, CPU, core count, date."""
    import cv2
    import pyopencl as cl

    from .. import __version__
    from ..host.cache import kernel_source
    from ..host.source import undistort_source

    def get(fn):
        try:
            return fn()
        except Exception:  # noqa: BLE001 - a driver may not answer a query
            return None

    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "device": get(lambda: device.name.strip()),
        "device_type": get(lambda: cl.device_type.to_string(device.type)),
        "device_version": get(lambda: device.version),
        "driver_version": get(lambda: device.driver_version),
        "compute_units": get(lambda: int(device.max_compute_units)),
        "platform": get(lambda: device.platform.name),
        "platform_version": get(lambda: device.platform.version),
        "pyopencl": cl.VERSION_TEXT,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "opencv_have_opencl": bool(cv2.ocl.haveOpenCL()),
        "python": sys.version.split()[0],
        "unbend": __version__,
        "git_commit": _git_commit(),
        # the joined undistortion program (unbend/host/source.py), add-ons included
        "undistort_cl_sha256": hashlib.sha256(undistort_source().encode()).hexdigest(),
        "ablation_cl_sha256": hashlib.sha256(kernel_source("ablation.cl").encode()).hexdigest(),
        "cpu_model": _cpu_model(),
        "nproc": os.cpu_count(),
        "nproc_affinity": affinity,
        "machine": _platform.machine(),
        "os": _platform.platform(),
    }


def _loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


# -------------------------------------------------------------------- input
def _test_image(size, channels: int, dtype, seed: int = 3) -> np.ndarray:
    """A smooth pattern plus noise (never constant, never integer-only), in
    the dtype's range (float32: [0, 1])."""
    w, h = size
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 0.5 + 0.25 * np.sin(x / 7.3) * np.cos(y / 5.1)
    img = base[..., None] + 0.2 * rng.random((h, w, channels), dtype=np.float32) \
        + 0.05 * np.arange(channels, dtype=np.float32)
    img = np.clip(img, 0.0, 1.0)
    dt = np.dtype(dtype)
    if dt.kind == "u":
        img = np.floor(img * np.iinfo(dt).max + 0.5).astype(dt)
    else:
        img = img.astype(dt)
    return img[..., 0] if channels == 1 else img


def _ramp_probe(fn, size, ref):
    """Effective source positions of a black-box remap ``fn(float32 image)``:
    bilinear interpolation reproduces a linear ramp exactly, so remapping the
    images ``X = u`` and ``Y = v`` returns the positions actually sampled
    (after any internal quantisation).  Compared with the reference where the
    whole 2x2 neighbourhood is inside the frame (``RAMP_MARGIN``)."""
    w, h = size
    rx, ry, ok = ref
    X = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w)).copy()
    Y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
    ex, ey = fn(X), fn(Y)
    m = (rx >= RAMP_MARGIN) & (rx <= w - 1 - RAMP_MARGIN) & (ry >= RAMP_MARGIN) & (ry <= h - 1 - RAMP_MARGIN)
    return _position_error(ex, ey, ref, m)


def _diff(a, b) -> dict:
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return {"max_abs": float(d.max()), "mean_abs": float(d.mean()),
            "frac_differing": float(np.count_nonzero(d) / d.size)}


# ------------------------------------------------------------------- timing
def _time_rounds(methods: dict, repeats: int, warmup: int) -> dict:
    """Run every method ``warmup`` times, then ``repeats`` interleaved rounds.

    ``methods``: name -> callable returning ``{series: seconds}``.  Returns
    ``{series: [seconds, ...]}``."""
    names = list(methods)
    for _ in range(warmup):
        for n in names:
            methods[n]()
    out: dict = {}
    was = gc.isenabled()
    gc.disable()
    try:
        for r in range(repeats):
            k = r % len(names)
            for n in names[k:] + names[:k]:
                for series, s in methods[n]().items():
                    out.setdefault(series, []).append(s)
    finally:
        if was:
            gc.enable()
    return out


def _wall(fn):
    def run():
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0
    return run


# --------------------------------------------------------------------- main
def run_bench(sizes=None, cases=None, repeats: int | None = None, warmup: int | None = None,
              device=None, quick: bool = False, progress=None) -> dict:
    """Run the benchmark and return the report (a JSON-ready dict).

    ``sizes``: ``[(W, H), ...]``, ``[((W, H), [cases]), ...]`` or a string for
    :func:`parse_sizes`; default :data:`DEFAULT_SIZES` (``quick``:
    :data:`QUICK_SIZES`).  ``cases``: names of :data:`CASES` for sizes without
    their own list (default :data:`DEFAULT_CASES`).  ``repeats`` / ``warmup``:
    timed and untimed rounds (default 20 / 3; ``quick``: 3 / 1).  ``device``:
    as ``Undistorter``'s (a profiling queue is made on it).  ``progress``: a
    callable taking a message.
    """
    import cv2

    from ..host.context import get_queue
    from ..host.engine import Undistorter

    say = progress or (lambda msg: None)
    default_cases = parse_cases(cases) if cases else list(DEFAULT_CASES)
    if sizes is None:
        plan = [(s, list(default_cases)) for s in (QUICK_SIZES if quick else DEFAULT_SIZES)]
    elif isinstance(sizes, str):
        plan = parse_sizes(sizes, default_cases)
    else:
        plan = []
        for s in sizes:
            if len(s) == 2 and isinstance(s[1], (list, tuple)) and not isinstance(s[0], (int, np.integer)):
                plan.append(((int(s[0][0]), int(s[0][1])), parse_cases(s[1])))
            else:
                plan.append(((int(s[0]), int(s[1])), list(default_cases)))
    repeats = int(repeats if repeats is not None else (3 if quick else 20))
    warmup = int(warmup if warmup is not None else (1 if quick else 3))
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats/warmup: expected >= 1 / >= 0, got {repeats} / {warmup}")

    import pyopencl as cl

    queue = get_queue(device, profiling=True)
    if not queue.properties & cl.command_queue_properties.PROFILING_ENABLE:
        raise ValueError("device: a CommandQueue passed as device must have PROFILING_ENABLE")
    have_ocl = bool(cv2.ocl.haveOpenCL())
    t_start = time.perf_counter()
    report = {
        "format": "unbend-bench/1",
        "environment": environment(queue.device),
        "loadavg_start": _loadavg(),
        "settings": {
            "repeats": repeats, "warmup": warmup, "quick": bool(quick),
            "sizes": [f"{w}x{h}" for (w, h), _ in plan],
            "cases": {f"{w}x{h}": c for (w, h), c in plan},
            "statistic": "median and IQR (75th - 25th percentile) over the timed rounds, ms",
            "interleaving": "each round runs every method once, the order rotated by one per round",
            "border": "constant 0", "framing": "same", "interpolation": "bilinear",
            "newton_max_iter": NEWTON_MAX_ITER, "newton_tol_px": NEWTON_TOL_PX,
            "ratio": "baseline median time / unbend median time (> 1: unbend is faster)",
            "floor": "bytes moved (read the source frame + write the destination frame) at the "
                     "best measured copy bandwidth of a frame of that size",
            "arithmetic_floor": "the kernel's lane operations per pixel (kernel_ops_per_pixel, "
                                "counted from the kernel, a lower bound) x pixels at the "
                                "measured multiply-add peak (PeakRate)",
        },
        "sizes": [],
        "cases": [],
    }
    say("arithmetic peak")
    report["peak"] = PeakRate(queue).measure()
    for (w, h), size_cases in plan:
        size = (w, h)
        npx = w * h
        say(f"{w}x{h}: lens, inverse fit and float64 reference")
        t0 = time.perf_counter()
        cal = bench_calibration(size)
        fwd, inv = cal.forward, cal.inverse
        ref = reference_maps(fwd, size)
        t_ref = time.perf_counter() - t0
        # the lookup table: the exact positions, stored as float32 (cv2.remap gets the same maps)
        lut_x = ref[0].astype(np.float32)
        lut_y = ref[1].astype(np.float32)
        if not ref[2].all():  # pragma: no cover - the bench lens inverts everywhere
            lut_x[~ref[2]] = np.nan
            lut_y[~ref[2]] = np.nan
        K, dist = opencv_camera(inv, size)
        m16a, m16b = cv2.convertMaps(lut_x, lut_y, cv2.CV_16SC2)
        size_rec = {"size": [w, h], "pixels": npx, "lens": _lens_summary(fwd, size),
                    "inverse": inv.to_dict(), "inverse_fit": cal.fit["inverse_fit"],
                    "opencv_camera": {"K": K.tolist(), "dist": dist.tolist(),
                                      "note": "exact conversion of the R3P2 inverse (k1, k2, p1, p2, k3)"},
                    "reference": {"method": "reference.invert (float64 Newton, tol 1e-10 px), every "
                                            "output pixel", "seconds": t_ref,
                                  "unconverged": int(ref[2].size - np.count_nonzero(ref[2]))}}
        accuracy = {}
        for name in size_cases:
            channels, dtype = CASES[name]
            say(f"{w}x{h} {name}: build")
            und = Undistorter(cal, channels=channels, dtype=dtype, device=queue)
            abl = Ablations(queue, fwd, size, und.scale, channels, dtype, inverse=und.inverse,
                            refine=und.refine)
            img = _test_image(size, channels, dtype)
            frame_bytes = img.nbytes
            floor = CopyFloor(queue, frame_bytes)
            out_un = np.empty_like(img)
            out_32 = np.empty_like(img)
            out_16 = np.empty_like(img)
            out_ud = np.empty_like(img)
            out_np = np.empty_like(img)
            abl.set_image(img)
            abl.set_maps(lut_x, lut_y)

            if not accuracy:  # positions do not depend on the pixel type: once per size
                say(f"{w}x{h}: source-position accuracy")
                mx, my = und.maps()
                nx, ny, steps = abl.newton_maps()
                cx_, cy_ = abl.closed_maps()
                conv = steps <= NEWTON_MAX_ITER
                accuracy = {
                    "statistic": "Euclidean distance to the float64 reference, source px, every "
                                 "output pixel (ramp probes: where the 2x2 neighbourhood is inside)",
                    "closed_form": dict(_position_error(mx, my, ref), refine=und.refine,
                                        engine_mapping_error=und.mapping_error),
                    "closed_ablation": dict(_position_error(cx_, cy_, ref), refine=und.refine,
                                            note="closed_* of ablation.cl (the engine's "
                                                 "coordinate function, d73e73b)"),
                    "inverse_only_f64": dict(mapping_error(inv, fwd, size, und.scale, refine=0,
                                                           reference=ref[:2]),
                                             note="the R3P2 closed form alone, float64: what "
                                                  "refine=0 would give"),
                    "lut": dict(_position_error(lut_x, lut_y, ref),
                                note="the exact positions rounded to float32 (the map's storage)"),
                    "newton": dict(_position_error(nx, ny, ref),
                                   steps_mean=float(steps[conv].mean()) if conv.any() else None,
                                   steps_max=int(steps[conv].max()) if conv.any() else None,
                                   unconverged=int(steps.size - np.count_nonzero(conv)),
                                   max_iter=NEWTON_MAX_ITER, tol_px=NEWTON_TOL_PX),
                    "cv2_remap_32f": dict(_ramp_probe(
                        lambda a: cv2.remap(a, lut_x, lut_y, cv2.INTER_LINEAR), size, ref),
                        note="ramp probe (float32 ramps)"),
                    "cv2_remap_16s": dict(_ramp_probe(
                        lambda a: cv2.remap(a, m16a, m16b, cv2.INTER_LINEAR), size, ref),
                        note="ramp probe"),
                    "cv2_undistort": dict(_ramp_probe(
                        lambda a: cv2.undistort(a, K, dist, None, K), size, ref),
                        note="ramp probe; the closed-form inverse without refinement"),
                }
                size_rec["accuracy"] = accuracy

            def m_unbend():
                t = time.perf_counter()
                und(img, out=out_un)
                wall = time.perf_counter() - t
                return {"unbend_e2e": wall, "unbend_kernel": _ev_seconds(und.last_event)}

            methods = {
                "unbend": m_unbend,
                "closed_kernel": lambda: {"closed_kernel": _ev_seconds(abl.launch_closed())},
                "lut_kernel": lambda: {"lut_kernel": _ev_seconds(abl.launch_lut())},
                "newton_kernel": lambda: {"newton_kernel": _ev_seconds(abl.launch_newton())},
                "cv2_remap_32f": lambda: {"cv2_remap_32f": _wall(
                    lambda: cv2.remap(img, lut_x, lut_y, cv2.INTER_LINEAR, dst=out_32,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0))()},
                "cv2_remap_16s": lambda: {"cv2_remap_16s": _wall(
                    lambda: cv2.remap(img, m16a, m16b, cv2.INTER_LINEAR, dst=out_16,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0))()},
                "cv2_undistort": lambda: {"cv2_undistort": _wall(
                    lambda: cv2.undistort(img, K, dist, out_ud, K))()},
                "numpy_copy": lambda: {"numpy_copy": _wall(lambda: np.copyto(out_np, img))()},
                "cl_copy_kernel": lambda: {"cl_copy_kernel": _ev_seconds(floor.launch_kernel())},
                "cl_copy_buffer": lambda: {"cl_copy_buffer": _ev_seconds(floor.launch_buffer_copy())},
            }
            umat_note = None
            if have_ocl:
                u_mx, u_my = cv2.UMat(lut_x), cv2.UMat(lut_y)

                def m_umat():
                    t = time.perf_counter()
                    r = cv2.remap(cv2.UMat(img), u_mx, u_my, cv2.INTER_LINEAR)
                    r.get()
                    return {"cv2_umat_remap": time.perf_counter() - t}
                methods["cv2_umat_remap"] = m_umat
            else:
                umat_note = "absent: cv2.ocl.haveOpenCL() is False"

            say(f"{w}x{h} {name}: timing {len(methods)} methods, {warmup} + {repeats} rounds")
            samples = _time_rounds(methods, repeats, warmup)
            stats = {k: summarise(v, npx) for k, v in samples.items()}
            if not have_ocl:
                stats["cv2_umat_remap"] = {"n": 0, "median_ms": None, "absent": umat_note}

            # agreement of the outputs of the last round with unbend's
            abl.launch_closed()
            out_closed = abl.result()
            abl.launch_lut()
            out_lut = abl.result()
            abl.launch_newton()
            out_newton = abl.result()
            agreement = {"unit": "output levels (LSB; float32: value units)",
                         "closed_kernel": _diff(out_closed, out_un),
                         "lut_kernel": _diff(out_lut, out_un),
                         "newton_kernel": _diff(out_newton, out_un),
                         "cv2_remap_32f": _diff(out_32, out_un), "cv2_remap_16s": _diff(out_16, out_un),
                         "cv2_undistort": _diff(out_ud, out_un)}

            def med(k):
                return stats.get(k, {}).get("median_ms")

            ratios = {}
            for b in BASELINES:
                mb = med(b)
                ratios[b] = {"e2e": mb / med("unbend_e2e") if mb and med("unbend_e2e") else None,
                             "kernel": mb / med("unbend_kernel") if mb and med("unbend_kernel") else None}
            copies = {k: med(k) for k in ("cl_copy_kernel", "cl_copy_buffer", "numpy_copy")}
            best = min((v for v in copies.values() if v), default=None)
            moved = 2 * frame_bytes
            floor_rec = {
                "bytes_moved": moved, "floor_ms": best,
                "floor_from": min((k for k, v in copies.items() if v), key=lambda k: copies[k], default=None),
                "bandwidth_gb_s": {k: (moved / (v * 1e-3) / 1e9 if v else None) for k, v in copies.items()},
                "gap_kernel_over_floor": med("unbend_kernel") / best if best else None,
                "gap_e2e_over_floor": med("unbend_e2e") / best if best else None,
                "gap_closed_over_floor": med("closed_kernel") / best if best else None,
                "gap_lut_over_floor": med("lut_kernel") / best if best else None,
                "gap_newton_over_floor": med("newton_kernel") / best if best else None,
                "copy_check": floor.check(),
            }
            ops = kernel_ops_per_pixel(und)
            if ops is not None:
                arith_ms = npx * ops["ops_per_px"] / report["peak"]["ops_per_s"] * 1e3
                floor_rec["arithmetic"] = dict(
                    ops, floor_ms=arith_ms,
                    gap_kernel_over_floor=med("unbend_kernel") / arith_ms if arith_ms else None)
            info = und.info()
            memory = {
                "unbend_device_bytes": int(info.get("memory_bytes", 0)),
                "unbend_device_bytes_note": ("Undistorter.info()['memory_bytes']: 0, the kernel "
                                             "works in the caller's arrays (zero copy); no map"
                                             if und.zero_copy else
                                             "Undistorter.info()['memory_bytes']: source and "
                                             "destination frames; no map"),
                "closed_ablation_device_bytes": abl.device_bytes["closed"],
                "lut_ablation_device_bytes": abl.device_bytes["lut"],
                "newton_ablation_device_bytes": abl.device_bytes["newton"],
                "cv2_maps_32f_bytes": int(lut_x.nbytes + lut_y.nbytes),
                "cv2_maps_16s_bytes": int(m16a.nbytes + m16b.nbytes),
                "cv2_maps_per_px": {"32f": (lut_x.nbytes + lut_y.nbytes) / npx,
                                    "16s": (m16a.nbytes + m16b.nbytes) / npx},
                "cv2_undistort_note": "no resident maps: cv2.undistort computes them on every call",
                "frame_bytes": frame_bytes,
            }
            report["cases"].append({
                "case": name, "size": [w, h], "channels": channels, "dtype": np.dtype(dtype).name,
                "pixels": npx, "frame_bytes": frame_bytes, "refine": und.refine,
                "zero_copy": bool(und.zero_copy), "stats": stats, "ratios": ratios,
                "floor": floor_rec, "memory": memory, "agreement": agreement,
            })
            del und, abl, floor
        report["sizes"].append(size_rec)
    report["loadavg_end"] = _loadavg()
    report["wall_s"] = time.perf_counter() - t_start
    return report


# ------------------------------------------------------------------- output
def _ms(st: dict | None) -> str:
    if not st or st.get("median_ms") is None:
        return "absent" if st and st.get("absent") else "-"
    return f"{st['median_ms']:.2f} [{st['iqr_ms']:.2f}]"


def _x(v) -> str:
    return "-" if v is None else f"{v:.2f}x"


def _px(v) -> str:
    return "-" if v is None else f"{v:.2e}"


def _mib(b) -> str:
    return f"{b / 2 ** 20:.1f}"


def format_markdown(report: dict) -> str:
    """The report as Markdown tables (times, ratios, floor and memory, ablations)."""
    env = report["environment"]
    st = report["settings"]
    lines = [
        f"# unbend bench: {env['device']} ({env['platform']}, driver {env['driver_version']})",
        "",
        f"{env['cpu_model']}, nproc {env['nproc']}; pyopencl {env['pyopencl']}, numpy {env['numpy']}, "
        f"OpenCV {env['opencv']} ({env['opencv_threads']} threads, OpenCL "
        f"{'yes' if env['opencv_have_opencl'] else 'no'}); {env['date']}; load average "
        f"{report.get('loadavg_start')} -> {report.get('loadavg_end')}.",
        f"{st['repeats']} timed rounds after {st['warmup']} warm-up, interleaved; "
        "**median [IQR] ms**; bilinear, border constant 0, framing same.",
        "",
    ]
    if report.get("peak"):
        lines += [f"Arithmetic peak, measured: {report['peak']['gops']:.1f} G lane operations/s "
                  f"({report['peak']['kernel']}).", ""]
    for s in report["sizes"]:
        ln = s["lens"]
        lines.append(f"Lens {s['size'][0]}x{s['size'][1]}: R3P2 forward, corner displacement up to "
                     f"{ln['corner_displacement_max_pct_of_half_diagonal']:.1f} % of the half diagonal "
                     f"({max(ln['corner_displacement_px']):.0f} px); engine refine "
                     f"{s['accuracy']['closed_form']['refine']}.")
    lines += ["", "## Times (median [IQR] ms)", "",
              "| size | case | unbend kernel | unbend e2e | e2e MPx/s | cv2.remap 32F | cv2.remap 16SC2 "
              "| cv2.undistort | cv2 UMat remap | numpy copy | CL copy kernel |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        S = c["stats"]
        mp = S["unbend_e2e"].get("mpx_per_s")
        lines.append(f"| {c['size'][0]}x{c['size'][1]} | {c['case']} | {_ms(S.get('unbend_kernel'))} "
                     f"| {_ms(S.get('unbend_e2e'))} | {'-' if mp is None else f'{mp:.0f}'} "
                     f"| {_ms(S.get('cv2_remap_32f'))} | {_ms(S.get('cv2_remap_16s'))} "
                     f"| {_ms(S.get('cv2_undistort'))} | {_ms(S.get('cv2_umat_remap'))} "
                     f"| {_ms(S.get('numpy_copy'))} | {_ms(S.get('cl_copy_kernel'))} |")
    lines += ["", "## Ratios: baseline time / unbend time (> 1: unbend faster), e2e and kernel-only", "",
              "| size | case | vs remap 32F e2e | kernel | vs remap 16SC2 e2e | kernel "
              "| vs undistort e2e | kernel | vs UMat e2e |",
              "|---|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        R = c["ratios"]
        lines.append(f"| {c['size'][0]}x{c['size'][1]} | {c['case']} "
                     f"| {_x(R['cv2_remap_32f']['e2e'])} | {_x(R['cv2_remap_32f']['kernel'])} "
                     f"| {_x(R['cv2_remap_16s']['e2e'])} | {_x(R['cv2_remap_16s']['kernel'])} "
                     f"| {_x(R['cv2_undistort']['e2e'])} | {_x(R['cv2_undistort']['kernel'])} "
                     f"| {_x(R['cv2_umat_remap']['e2e'])} |")
    lines += ["", "## Floor and memory", "",
              "| size | case | bytes moved (MiB) | floor ms (from) "
              "| copy GB/s: CL kernel / CL buffer / numpy "
              "| kernel / floor | e2e / floor "
              "| arithmetic: ops/px / floor ms / kernel over it "
              "| unbend device MiB | cv2 32F maps MiB | cv2 16SC2+16UC1 MiB |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        F, M = c["floor"], c["memory"]
        bw = F["bandwidth_gb_s"]
        bws = " / ".join("-" if bw.get(k) is None else f"{bw[k]:.1f}"
                         for k in ("cl_copy_kernel", "cl_copy_buffer", "numpy_copy"))
        fl = "-" if F["floor_ms"] is None else f"{F['floor_ms']:.2f} ({F['floor_from']})"
        A = F.get("arithmetic") or {}
        af = "-" if not A else (f"{A['ops_per_px']} / {A['floor_ms']:.2f} / "
                                f"{_x(A['gap_kernel_over_floor'])}")
        lines.append(f"| {c['size'][0]}x{c['size'][1]} | {c['case']} | {_mib(F['bytes_moved'])} | {fl} "
                     f"| {bws} | {_x(F['gap_kernel_over_floor'])} | {_x(F['gap_e2e_over_floor'])} "
                     f"| {af} "
                     f"| {_mib(M['unbend_device_bytes'])}{' (zero copy)' if c.get('zero_copy') else ''} "
                     f"| {_mib(M['cv2_maps_32f_bytes'])} "
                     f"| {_mib(M['cv2_maps_16s_bytes'])} |")
    lines += ["", "## §5.1 methods side by side: kernel-only time (median [IQR] ms) and "
                  "source-position error vs float64 (px)", "",
              "The three ablation kernels share one sampler (ablation.cl); the engine column is "
              "the tuned undistortion program (unbend/kernels).", "",
              "| size | case | engine | closed form (ablation) | LUT (float32 maps) "
              "| Newton per pixel | LUT / closed | Newton / closed | engine / closed |",
              "|---|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        S = c["stats"]
        base = S["closed_kernel"].get("median_ms")

        def rel(k):
            v = S[k].get("median_ms")
            return v / base if base and v else None
        lines.append(f"| {c['size'][0]}x{c['size'][1]} | {c['case']} | {_ms(S['unbend_kernel'])} "
                     f"| {_ms(S['closed_kernel'])} | {_ms(S['lut_kernel'])} | {_ms(S['newton_kernel'])} "
                     f"| {_x(rel('lut_kernel'))} | {_x(rel('newton_kernel'))} "
                     f"| {_x(rel('unbend_kernel'))} |")
    lines += ["", "| size | method | RMS px | max px | p99 px | notes |", "|---|---|---|---|---|---|"]
    for s in report["sizes"]:
        A = s["accuracy"]
        sz = f"{s['size'][0]}x{s['size'][1]}"
        notes = {
            "closed_form": f"R3P2 inverse + {A['closed_form']['refine']} Newton step(s), float32",
            "closed_ablation": "the same coordinate function in ablation.cl",
            "inverse_only_f64": "the fitted inverse alone, float64 (refine 0)",
            "lut": "exact positions stored as float32",
            "newton": f"from the point itself; steps mean {A['newton']['steps_mean']:.2f}, max "
                      f"{A['newton']['steps_max']}, unconverged {A['newton']['unconverged']}"
            if A["newton"]["steps_mean"] is not None else "no pixel converged",
            "cv2_remap_32f": "ramp probe: the positions OpenCV actually samples",
            "cv2_remap_16s": "ramp probe",
            "cv2_undistort": "ramp probe; closed form, no refinement",
        }
        for k, label in (("closed_form", "closed form (engine)"),
                         ("closed_ablation", "closed form (ablation)"),
                         ("inverse_only_f64", "closed form, no refinement"), ("lut", "LUT"),
                         ("newton", "Newton"),
                         ("cv2_remap_32f", "cv2.remap 32F"), ("cv2_remap_16s", "cv2.remap 16SC2"),
                         ("cv2_undistort", "cv2.undistort")):
            a = A[k]
            lines.append(f"| {sz} | {label} | {_px(a['rms_px'])} | {_px(a['max_px'])} "
                         f"| {_px(a['p99_px'])} | {notes[k]} |")
    lines += ["", "## Output agreement with unbend (max / mean abs difference, levels)", "",
              "| size | case | closed (ablation) | LUT | Newton | cv2.remap 32F | cv2.remap 16SC2 "
              "| cv2.undistort |",
              "|---|---|---|---|---|---|---|---|"]
    for c in report["cases"]:
        G = c["agreement"]
        fmt = (lambda d: f"{d['max_abs']:.3g} / {d['mean_abs']:.3g}")
        lines.append(f"| {c['size'][0]}x{c['size'][1]} | {c['case']} | {fmt(G['closed_kernel'])} "
                     f"| {fmt(G['lut_kernel'])} "
                     f"| {fmt(G['newton_kernel'])} | {fmt(G['cv2_remap_32f'])} "
                     f"| {fmt(G['cv2_remap_16s'])} | {fmt(G['cv2_undistort'])} |")
    lines.append("")
    lines.append(f"Total wall time {report.get('wall_s', 0):.0f} s.")
    return "\n".join(lines) + "\n"


def write_json(report: dict, path) -> None:
    """Write ``report`` as JSON (no NaN/Infinity), atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)

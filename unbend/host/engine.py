"""The OpenCL undistortion engine: plan -> compile -> call.

>>> u = Undistorter("camera.json", channels=3)        # doctest: +SKIP
>>> corrected = u(frame)                              # doctest: +SKIP

* **plan** (:class:`~unbend.host.plan.UndistortPlan`, no device): validate
  the metadata (channels, dtype, framing, border, refine), load the
  calibration, take the inverse model valid for the framing
  (``Calibration.inverse_for``) and its scale; ``Undistorter(plan)`` or
  ``plan.compile(device)``;
* **compile**: build (or fetch from the program cache) the kernel
  specialised for this model, dtype, channel count, border and refinement;
  with ``refine="auto"`` measure the kernel's own source positions against
  the exact float64 inverse and keep the fewest Newton steps (and, on CPUs,
  the coarsest coordinate lattice) that are good enough;
* **call** (``__call__``): copy the image in, launch, copy the result out.
  Device buffers are allocated at the first call and reused afterwards.

Pixel convention: pixel centres at integer coordinates, (0, 0) the centre of
the top-left pixel (as OpenCV).  Output pixel ``q`` shows the undistorted
position ``p = c + (q - c) / scale`` (``c`` the forward model's centre); its
value is the bilinear sample (thesis Eq 2-2; or, with ``interpolation``, the
nearest pixel or the bicubic sample) of the input at the distorted position
``inverse(p)`` (thesis ch. 5), refined by 0-2 Newton steps on the forward
model.

OpenCV calibrations (``forward.kind`` ``opencv``, :class:`~unbend.calib.
opencv_model.OpenCVModel`): the kernel evaluates OpenCV's own closed form for
the source position of output pixel ``q`` (the map ``cv2.initUndistortRectifyMap``
builds, with the calibration's rectification ``R`` and projection ``P`` when it
has them), in float32 from float64 host constants -- no fitted inverse, no
Newton steps (``refine`` is 0); the output's framing is that of ``new_K`` (or
``P``; chosen at import with ``new_camera_matrix``, ``alpha`` or ``balance``),
so ``framing`` must be ``same``.  OpenCV's fisheye model (``forward.kind``
``opencv-fisheye``, :class:`~unbend.calib.opencv_fisheye.OpenCVFisheyeModel`)
is evaluated the same way, as ``cv2.fisheye.initUndistortRectifyMap``.  The
sampler is the same.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import threading

import numpy as np

from ..calib.calfile import _spec_name
from ..calib.fisheye import INVERSE_TERMS, FisheyeInverse, fit_closed_form_inverse
from ..calib.model import BrownModel
from ..calib.inverse import fit_inverses, refine_newton
from ..calib.reference import (CHECK_PIXELS, frame_stride, invert, kink_blocks, lattice_maps,
                               output_positions)
from ..errors import CalibrationError, ConvergenceError, ImageError, OpenCLError
from . import autocache
from .cache import get_program
from .context import import_cl, is_pocl, resolve, shares_host_memory
from .plan import (BORDERS, CHANNELS, DTYPES, MAX_REFINE, MAX_TERMS, UndistortPlan,  # noqa: F401
                   check_format)
from .source import ADDONS, decode_features, undistort_source

__all__ = ["Undistorter", "UndistortPlan", "kernel_paths", "program_features", "DTYPES", "BORDERS",
           "MAX_REFINE", "REFINE_TOLERANCE_PX"]

log = logging.getLogger(__name__)

#: ``refine="auto"`` keeps the fewest steps whose worst-case error is below this (pixels)
REFINE_TOLERANCE_PX = 0.01
#: frames up to this many pixels are checked at every pixel, larger ones on a
#: stride (reference.frame_stride)
FULL_CHECK_PIXELS = CHECK_PIXELS
#: output pixels per work item along x (one OpenCL vector) on CPU devices / others
CPU_VECTOR_WIDTH = 8
GPU_VECTOR_WIDTH = 1
#: output pixels per work item along x on CPU devices with 8-wide vectors (the
#: kernel's PPW), at most: 16 (on AVX-512 the coordinate function does all 16
#: as one float16, measured about 20 % off the 1080p gray8 kernel), or 64 on
#: frames at least LATTICE_MIN_WIDTH wide, where the Newton steps run at 16
#: points of the item's 64 pixels and their correction is interpolated
#: (kernels/lattice.cl; measured about 20 % off the 1080p
#: gray8 kernel, and 4e-5 px on the worst-case mapping error of the bench lens)
CPU_PIXELS_PER_ITEM = 64
#: refine="auto" tries these build options first on the lattice layout (PPW 64):
#: the whole source position on the lattice (kernels/lattice.cl), taken where its
#: measured worst-case mapping error is within REFINE_TOLERANCE_PX, on frames whose
#: width is a multiple of 64
FULL_LATTICE_OPTIONS = ("-DLATTICE_FULL=1",)
#: rows per work item of the two-dimensional full lattice, tried first: the lattice on
#: every LATTICE_ROWS-th row, blended between (kernels/lattice.cl, -DLATTICE_ROWS)
LATTICE_ROWS = 4
#: blocks of LATTICE_ROWS rows per work item, one below the other: each block's top
#: lattice row is the one before's bottom, so the model runs on B + 1 lattice rows per
#: B blocks instead of 2 B (the same values: -DLATTICE_BLOCKS, kernels/entry.cl)
LATTICE_BLOCKS = 4
FULL_LATTICE_2D_OPTIONS = FULL_LATTICE_OPTIONS + (f"-DLATTICE_ROWS={LATTICE_ROWS}",
                                                  f"-DLATTICE_BLOCKS={LATTICE_BLOCKS}")
#: the dense lattice, tried where those miss the tolerance: 32 points per 64-pixel item
#: (half the spacing, a quarter of the interpolation error along the row), on every
#: second row (-DLATTICE_POINTS=32, codegen.LATTICE_POINTS), then on every row
DENSE_LATTICE_OPTIONS = FULL_LATTICE_OPTIONS + ("-DLATTICE_POINTS=32",)
DENSE_LATTICE_2D_OPTIONS = DENSE_LATTICE_OPTIONS + (
    "-DLATTICE_ROWS=2", f"-DLATTICE_BLOCKS={2 * LATTICE_BLOCKS}")
#: the quadratic lattice, where the linear one misses the tolerance: 8 points per item on
#: every 4th row, second differences along and across rows correcting the linear
#: interpolation (-DLATTICE_QUAD, kernels/lattice.cl)
QUAD_LATTICE_2D_OPTIONS = FULL_LATTICE_2D_OPTIONS + ("-DLATTICE_POINTS=8", "-DLATTICE_QUAD=1")
#: ... then with 16 points (half the spacing: about an eighth of its error along the
#: row).  Measured on a 122-degree division-model lens framed to fit at 640x480, one
#: Newton step: 4.1e-3 px max over the frame, where 8 points gave 0.026 and the layouts
#: after it in LATTICE_CANDIDATES 0.043 (16 on every row), 0.014 (32 on every 2nd) and
#: 9.7e-3 px (32 on every row, which it took before: the kernel 1.09-1.17x faster
#: with this one, the five formats)
QUAD16_LATTICE_2D_OPTIONS = FULL_LATTICE_2D_OPTIONS + ("-DLATTICE_QUAD=1",)
#: ... then on every 2nd row (2 B blocks of 2 rows).  Measured on the wide lens with the
#: zero-order gain (its angle wraps across rows) framed to fit at 640x480, 2 steps: 0.0127 px
#: on every 4th row, 9.2e-3 px on every 2nd (RMS 1.5e-4 px), where 32 linear points on every
#: 2nd row, which it took before, gave 9.2e-3 px (RMS 3.1e-3); kernel 1.16-1.21x.  The error on
#: every 4th row lies along the gain's kink: with the kink blocks (_auto_kink_rescue) that
#: layout is taken instead where it needs no more steps
QUAD16_LATTICE_ROWS2_OPTIONS = FULL_LATTICE_OPTIONS + (
    "-DLATTICE_QUAD=1", "-DLATTICE_ROWS=2", f"-DLATTICE_BLOCKS={2 * LATTICE_BLOCKS}")
#: the lattice layouts refine="auto" tries, cheapest first (model evaluations per
#: pixel: 16 (B + 1) / (64 4 B); 8 (B + 3) / (64 4 B) and the corrections; 16 (B + 3) /
#: (64 4 B) and the corrections; 16 (2 B + 3) / (64 4 B) and the corrections; 1/4;
#: 32 (2 B + 1) / (64 4 B); 1/2)
LATTICE_CANDIDATES = (FULL_LATTICE_2D_OPTIONS, QUAD_LATTICE_2D_OPTIONS, QUAD16_LATTICE_2D_OPTIONS,
                      QUAD16_LATTICE_ROWS2_OPTIONS, FULL_LATTICE_OPTIONS, DENSE_LATTICE_2D_OPTIONS,
                      DENSE_LATTICE_OPTIONS)
#: the same for OpenCV calibrations, with a tolerance that keeps uint8 outputs within
#: 1 LSB of the float64 bilinear at OpenCV's own map: a position error e moves a
#: bilinear uint8 sample by at most 255 (|ex| + |ey|) <= 255 sqrt(2) e, under 0.9 LSB
#: for e <= 2.5e-3 px, so the two round at most 1 apart
DIRECT_LATTICE_TOLERANCE_PX = 2.5e-3
#: CPU frames at least this wide take the lattice layout (64 pixels per work
#: item).  The lattice's interpolation error grows as the frame shrinks (the same
#: lens at a smaller size bends faster per pixel): on the bench lens, float64,
#: 4.7e-5 px max at 1920 wide, 7.1e-5 at 1280, 1.1e-4 at 640, 2.8e-4 at 96 for the
#: Newton steps' lattice, far inside REFINE_TOLERANCE_PX; refine="auto" measures
#: the full lattices' error over the frame before it takes one.  Measured at
#: 640x480 (10 lenses, gray8 and rgb8): with the lattice layout 0.79-1.54x
#: cv2.remap e2e (median 1.08x), per pixel (the former bound of 1024) 0.22-1.33x
#: (median 0.57x)
LATTICE_MIN_WIDTH = 256
#: refine="auto" does not build a candidate (a Newton step count, a lattice layout)
#: whose float64 twin misses the tolerance by more than this factor: the same closed
#: form and steps (inverse.refine_newton), on the same lattice (reference.lattice_maps;
#: the kernel's maps match it within float32 rounding, 2e-4 px), checked on a subset
#: of the check pixels (so it can only under-estimate the twin's worst case).  The
#: kernel's own error differs from its twin's by float32 rounding (far less than the
#: margin) and, on the lattice layout without the full lattice, by the Newton and gain
#: lattices' interpolation, which the twin leaves out (it steps at every pixel): 1e-4 px
#: on the bench lens, 4e-3 px on the wide lens with the conic gain at 1024x190.  That
#: twin under-estimates, so it rules out only what the kernel misses too.  The choice
#: is the same (measured on the 10 suite lenses at 640x480 and 1280x960: the same
#: steps, options and error in every case, in 46 builds instead of 73), without the
#: builds of programs that would be thrown away (a cold PoCL build and first launch:
#: 0.5 to 3 s each)
PRESCREEN_FACTOR = 2.0
#: a lattice candidate that missed the tolerance with some steps is not built with more
#: where its twin misses it too and is no better than this share of the measured error:
#: the lattice's interpolation error, not the steps', is what misses there
PRESCREEN_NO_GAIN = 0.9
#: refine="auto" on Brown calibrations: once the Newton steps are chosen with the plan's
#: inverse, the inverse refitted with this many more radial terms (then also one more
#: tangential term) is tried, and taken where it needs fewer steps
#: (engine._auto_higher_inverse); 0: never.  Measured on the suite's wide lens with the
#: first-order and the sine gains at 1280x960 (R3P2 with two steps -> R5P2 with one,
#: same lattice): 1.09-1.16x the kernel's speed, worst-case mapping error 3.27e-3 ->
#: 3.18e-3 px
HIGHER_INVERSE = 2
#: the model kinds the search covers: Brown (R(n+2)P(m), then R(n+2)P(m+1), least
#: squares: calib.inverse.fit_inverse) and the fisheye families (the closed form with
#: HIGHER_INVERSE more m_i, up to the kernel's calib.fisheye.INVERSE_TERMS, fitted for
#: the smallest worst case: fit_closed_form_inverse(objective="max")).  Measured on the
#: real division-model calibrations (640x480 wide lens, 640x640 180-degree fisheye,
#: `same` framing): the closed form's worst case 0.213 -> 0.0031 px and 1.28 -> 0.054 px
HIGHER_INVERSE_KINDS = ("brown", "kannala-brandt", "division")
#: ... provided its worst-case mapping error is at most this many times the current
#: one, or this many pixels (accuracy is not traded for the step beyond that)
HIGHER_INVERSE_ERROR_RATIO = 1.25
HIGHER_INVERSE_ERROR_PX = 2.5e-3
#: samples per axis of the output frame the tried inverse is fitted on
#: (calib.inverse.fit_inverse; the stored inverse: 256): measured on the suite's wide
#: lens with the first-order gain, 5.6x faster to fit than 256, its residual RMS over
#: the grid within 1 % (0.2383 px against 0.2367 px, before the Newton steps)
HIGHER_INVERSE_GRID = 128
#: the float64 twin runs on at most about this many of the check pixels (the check
#: grid thinned evenly, its last row and column kept)
PRESCREEN_PIXELS = 1 << 16
#: work-group shape (work items along x, rows) on CPU devices (the x extent
#: adapted per frame, _compute_launch_size)
LOCAL_SIZE = (16, 4)
#: work items per work-group on GPUs at most (the device's and the kernel's own
#: limits permitting): rows of the kernel's preferred multiple (its SIMD width:
#: 32 on NVIDIA, 32 or 64 on AMD) stacked up to this many
GPU_GROUP_ITEMS = 256
#: On CPU devices (use_zero_copy: integrated GPUs only where enabled) the kernel reads
#: the caller's array and writes the result array where they are: each call
#: wraps them in CL_MEM_USE_HOST_PTR buffers (no device memory, no copies on
#: PoCL, where mapping such a buffer returns the array itself), and the result
#: is mapped for reading once the kernel is done, which is where a runtime
#: that keeps its own copy writes it back (not on PoCL's CPU devices, which
#: keep none: SKIP_MAP_ON_POCL_CPU).  Measured on PoCL, 1080p (bench):
#: end to end within 0.5 ms of the kernel time, where copying in and out of
#: engine-owned buffers added 1.5 ms (gray8) to 4.6 ms (float32 grey).  The
#: result goes straight into ``out``: a call that fails may leave it partly
#: written.  False: the copy path on every device.
USE_ZERO_COPY = True
#: On PoCL's CPU devices (its basic, pthread and tbb drivers) a CL_MEM_USE_HOST_PTR
#: buffer's device storage is the host array itself (pocl_driver_alloc_mem_obj:
#: the device pointer is the buffer's host pointer), so the kernel writes the
#: caller's array in place and the map, a no-op there, is skipped: the call waits
#: for the kernel's event alone.  Measured with cv2.remap interleaved (1280x960 grey
#: and RGBA, 800x600 RGB, 1080p float32 grey): 0.14-0.26 ms less a call (map, unmap
#: and their completions).  Other runtimes map.  False: map everywhere.
SKIP_MAP_ON_POCL_CPU = True
#: On those devices (``direct_host``) a call with the same image and out memory
#: as the last one (the same address, shape, strides, dtype and write flags,
#: compared in one ``__array_interface__`` each) skips the format checks and the
#: buffers: the last call's two USE_HOST_PTR buffers are still the kernel's
#: arguments, and their storage is the arrays themselves, so the call only
#: launches and waits.  Measured against the same call wrapping new buffers,
#: interleaved, PoCL, this 2-core Zen 3: see docs/performance-lenses.md.  The
#: engine holds the two arrays until a call with others.  False: every call
#: wraps new buffers.
REUSE_FRAME_BUFFERS = True
#: The steady-state call keeps the buffers of up to this many images and as many outs
#: (the arrays a stream rotates through: double buffering, or ``unbend video``'s rings of
#: queue_size + 2 = 6 frames each), any image with any out (their memory must not
#: overlap), the oldest dropped first; and at most FRAME_BUFFER_BYTES of the arrays held
#: in all.  A call without ``out`` drops them all (then nothing is held).
FRAME_BUFFER_ARRAYS = 6
FRAME_BUFFER_BYTES = 256 << 20
#: the name prefixes of PoCL's devices that run on this host's CPU and share its
#: memory (PoCL names its devices after the driver: "pthread-AMD EPYC"); other PoCL
#: CPU devices (a remote one) map as other runtimes do
POCL_HOST_DRIVERS = ("pthread", "basic", "cpu", "tbb")
#: Integrated GPUs (host-unified memory, not CPU devices) take the copy path:
#: zero copy is measured faster on CPU devices (PoCL, above) only; on an
#: integrated GPU a CL_MEM_USE_HOST_PTR buffer may be copied or left uncached
#: by the driver.  Set True where zero copy is measured faster on one.
ZERO_COPY_INTEGRATED_GPU = False


def use_zero_copy(cpu: bool, host_unified: bool) -> bool:
    """Whether the engine works in the caller's arrays (module notes above):
    CPU devices yes (USE_ZERO_COPY), integrated GPUs only with
    ZERO_COPY_INTEGRATED_GPU, discrete GPUs never."""
    if cpu:
        return USE_ZERO_COPY
    return USE_ZERO_COPY and ZERO_COPY_INTEGRATED_GPU and host_unified


def gpu_local_size(items_x: int, rows: int, multiple: int, max_items: int) -> tuple:
    """The work-group shape ``(lx, ly)`` on a GPU for ``items_x`` work items
    per row and ``rows`` rows: ``lx`` the kernel's preferred work-group size
    multiple (``CL_KERNEL_PREFERRED_WORK_GROUP_SIZE_MULTIPLE``, its SIMD
    width; at most ``items_x``), ``ly`` rows up to GPU_GROUP_ITEMS and
    ``max_items`` (the smaller of the device's max_work_group_size and the
    kernel's CL_KERNEL_WORK_GROUP_SIZE) work items in all."""
    max_items = max(1, int(max_items))
    lx = max(1, min(int(multiple) or 1, max_items, max(1, items_x)))
    ly = max(1, min(min(GPU_GROUP_ITEMS, max_items) // lx, max(1, rows)))
    return lx, ly


#: byte alignment the kernel needs of a frame's start (its whole-pixel RGBA
#: loads and stores; NumPy allocates at least this); others go through a copy
_FRAME_ALIGN = 16


def _memory_key(ai: dict) -> tuple:
    """What the steady-state call compares of an array (REUSE_FRAME_BUFFERS), from
    its ``__array_interface__``: (address, read-only), shape, strides, dtype."""
    return ai["data"], ai["shape"], ai["strides"], ai["typestr"]


class _Frames:
    """The steady-state call's buffers (REUSE_FRAME_BUFFERS, FRAME_BUFFER_ARRAYS):
    ``src`` and ``dst`` map an array's _memory_key to ``(buffer, first byte, end byte)``
    (insertion order: the oldest first; each buffer holds its array), ``args`` is the
    pair of keys whose buffers are the kernel's arguments now, ``launch`` its
    ``(global, local)`` size."""

    __slots__ = ("src", "dst", "ids", "args", "launch", "nbytes")

    def __init__(self, launch):
        self.src: dict = {}
        self.dst: dict = {}
        #: id() of each kept entry's array object (the one its buffer was made over,
        #: held by the entry) -> its key, for key()
        self.ids: dict = {}
        self.args = None
        self.launch = launch
        self.nbytes = 0

    def key(self, side: dict, a: np.ndarray):
        """_memory_key of ``a``: without building its ``__array_interface__`` (1.5-3.4
        us) where ``a`` is the array object a kept entry of ``side`` holds and its
        shape, dtype and layout are still the key's (its memory cannot have moved: the
        entry's reference keeps ``resize`` from reallocating it)."""
        k = self.ids.get(id(a))
        if k is not None:
            e = side.get(k)
            if (e is not None and e[3] is a and a.shape == k[1] and a.dtype.str == k[3]
                    and (a.flags.c_contiguous if k[2] is None else a.strides == k[2])):
                return k
        return _memory_key(a.__array_interface__)

    def add(self, side: dict, key, buf, lo: int, hi: int, obj) -> None:
        if key in side:
            return
        side[key] = (buf, lo, hi, obj)
        self.ids[id(obj)] = key
        self.nbytes += hi - lo
        while len(side) > FRAME_BUFFER_ARRAYS or (self.nbytes > FRAME_BUFFER_BYTES and len(side) > 1):
            old = next(iter(side))
            if old == key:
                break
            b, l0, h0, o = side.pop(old)
            if self.ids.get(id(o)) == old:
                del self.ids[id(o)]
            self.nbytes -= h0 - l0
            b.release()

    def release(self) -> None:
        for side in (self.src, self.dst):
            for b, _, _, _ in side.values():
                b.release()
            side.clear()
        self.ids.clear()
        self.args, self.nbytes = None, 0


def aligned_empty(shape, dtype, align: int = _FRAME_ALIGN) -> np.ndarray:
    """``np.empty(shape, dtype)`` whose data start is a multiple of ``align`` bytes
    (a view into a slightly larger byte array)."""
    dt = np.dtype(dtype)
    n = int(np.prod(shape)) * dt.itemsize
    raw = np.empty(n + align, np.uint8)
    off = (-raw.__array_interface__["data"][0]) % align
    return raw[off:off + n].view(dt).reshape(shape)


def _same_measure(a: dict, b) -> bool:
    """Whether two mapping-error measures agree: the same counts, and errors within
    1e-9 px (the float64 reference's Newton stops at 1e-10 px: its last bits follow
    its start)."""
    if not isinstance(b, dict) or set(a) != set(b):
        return False
    for k, v in a.items():
        if isinstance(v, float):
            w = b[k]
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not abs(v - w) <= 1e-9:
                return False
        elif b[k] != v or type(b[k]) is not type(v):
            return False
    return True


def _maps_digest(mx, my) -> str:
    """SHA-256 of a pair of float32 maps (their shape and bytes)."""
    import hashlib

    h = hashlib.sha256(repr((mx.shape, str(mx.dtype))).encode())
    h.update(np.ascontiguousarray(mx).tobytes())
    h.update(np.ascontiguousarray(my).tobytes())
    return h.hexdigest()


def _checked_measure(err, refine: int) -> dict:
    """A stored mapping-error measure, its fields checked (ValueError otherwise)."""
    fields = {"rms_px": float, "max_px": float, "pixels": int, "stride": int, "refine": int,
              "unconverged": int}
    if not isinstance(err, dict) or set(err) != set(fields):
        raise ValueError("a mapping error without its fields")
    out = {}
    for k, t in fields.items():
        v = err[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (t is int and not isinstance(v, int)):
            raise ValueError(f"mapping error {k}: {v!r}")
        v = t(v)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"mapping error {k}: {v!r}")
        out[k] = v
    if out["refine"] != refine or out["pixels"] < 1 or out["stride"] < 1:
        raise ValueError("a mapping error of another build")
    return out


def _known_auto_options() -> dict:
    """Every build option refine='auto' may choose, mapped to itself (the lattice
    layouts, the per-pixel fallbacks, the kink blocks): what the disk cache's
    entries are checked against (host.autocache)."""
    opts = {o for cand in LATTICE_CANDIDATES for o in cand}
    opts |= {"-DNO_GAIN_LATTICE=1", "-DNO_LATTICE=1"} | {f"-DKINK_RAYS={m}" for m in (1, 2, 3)}
    return {o: o for o in opts}


def _warn_missed(best) -> None:
    """refine='auto''s warning where its choice ``(refine, error)`` misses the tolerance."""
    if best[1]["max_px"] > REFINE_TOLERANCE_PX:
        log.warning("refine='auto': no build within %d Newton steps meets the tolerance: a "
                    "worst-case mapping error of %.3g px (> %g px) over the output frame "
                    "with %d", MAX_REFINE, best[1]["max_px"], REFINE_TOLERANCE_PX, best[0])


def _inverse_name(inverse):
    """``R3P2``, ``R5P2+first-order``...: the shape of the closed-form inverse the
    kernel evaluates (None: an OpenCV calibration, evaluated as it is)."""
    if isinstance(inverse, FisheyeInverse):
        return f"{inverse.kind} M{len(inverse.coeffs)}"
    if not isinstance(inverse, BrownModel):
        return None if inverse is None else type(inverse).__name__
    name = _spec_name(inverse)
    kind = getattr(getattr(inverse, "gain", None), "kind", "none")
    return name + ("" if kind == "none" else f"+{kind}")


def _copy_aligned(a: np.ndarray) -> np.ndarray:
    b = aligned_empty(a.shape, a.dtype)
    np.copyto(b, a)
    return b


_auto_lock = threading.Lock()
_auto_cache: dict = {}       # (device, models, size, scale, stride, VW, PPW) -> (refine, mapping_error)
_ref_cache: dict = {}        # (forward, inverse, size, scale, stride) -> (rx, ry, ok)


def _model_key(m) -> str:
    return repr(m.to_dict())


#: x86 AVX2 group pairs (kernels/x86/rows.cl x86_pair: two interior 8-pixel groups
#: sampled together) order their taps by the share of interior groups that fit a row
#: window (window_share, measured on the engine's own maps).  At least this share: the
#: windows first, and the gathered pairs (float32 grey: pair-loaded) where a pair misses
#: them.  Below it (framed to fit, a wide lens's or fisheye's rows slant across the 8
#: lanes): the gathers first (-DGATHER_FIRST).  Window pairs alone paid off only where most
#: groups fit (framed to fit, against -DNO_GROUP_PAIRS, 0.90-1.01x at 640x480; framed `same`
#: 1.12-1.20x), so frames below the share were built without pairs; with the gathered pairs
#: they keep them: 1.08-1.38x the kernel without the pairs, framed to fit on the suite's
#: wide and fisheye lenses and three real lenses (Zen 2, docs/performance-lenses.md).
WINDOWS_FIRST_MIN_SHARE = 0.5


#: The row lattice's blocks (LATTICE_ROWS rows by the 64 columns of a work item) whose
#: source positions all lie outside the image on one side take the constant border without
#: their positions where the image program is built with -DBLOCK_SKIP (kernels/lattice.cl).
#: Measured (kernel, same process, against the same engine without it; every output
#: identical): framed to fit, where a quarter to a third of the blocks are out (the suite's
#: wide and Kannala-Brandt lenses, a real 122-degree lens), 1.03-1.16x; framed `same`,
#: where none is, 0.98-1.02x.  Engines whose own maps show at least this share of such
#: blocks build it (docs/performance-lenses.md).
BLOCK_SKIP_MIN_SHARE = 0.05
#: refine='auto' rescues a row lattice layout that misses the tolerance only at the kink
#: of a zero- or first-order gain (kernels/lattice.cl -DKINK_RAYS: the blocks the kink
#: crosses take every pixel's own position) where at most this share of the blocks do
KINK_MAX_SHARE = 0.05
#: the kernel's test: every lattice position of the block's two lattice rows beyond -4 or
#: W + 3 (H + 3); the host's estimate takes every pixel of the block beyond the same bounds
BLOCK_SKIP_MARGIN = 4.0


def outside_block_share(map_x, map_y, rows: int, columns: int = 64,
                        margin: float = BLOCK_SKIP_MARGIN) -> float:
    """The share of the frame's lattice blocks (``rows`` rows from every multiple of
    ``rows``, by the ``columns`` columns of a work item, the last item's taken from
    the right edge as the kernel takes them) whose source positions all lie beyond
    ``margin`` px outside the image on one side: left of ``-margin``, right of
    ``W - 1 + margin``, above ``-margin`` or below ``H - 1 + margin``.  Pixel centres
    at integer coordinates, as the maps give them; NaN positions count as inside."""
    h, w = map_x.shape
    if w < columns or rows < 1:
        return 0.0
    starts = [min(u, w - columns) for u in range(0, w, columns)]
    cols = np.array(starts)[:, None] + np.arange(columns)            # items x columns
    X, Y = map_x[:, cols], map_y[:, cols]                             # H x items x columns
    with np.errstate(invalid="ignore"):
        sides = np.stack([(X < -margin).all(-1), (X > w - 1 + margin).all(-1),
                          (Y < -margin).all(-1), (Y > h - 1 + margin).all(-1)])
    tops = np.arange(0, h, rows)
    out = np.logical_and.reduceat(sides, tops, axis=1).any(0)         # blocks x items
    return float(out.mean())


def window_groups(map_x, map_y, row_step: int = 1):
    """(interior, fits): boolean arrays, one entry per 8-pixel group (columns
    8 k to 8 k + 7, the kernel's groups; every ``row_step``-th row), whether
    every lane's bilinear taps lie inside the frame, and whether the group is
    interior and fits the x86 row window (kernels/x86/rows.cl ROW_WINDOW): every
    lane's pair column within 14 px of the first lane's, every lane's top row
    at most one below the lower of lanes 0 and 7.  Pixel centres at integer
    coordinates, as the maps give them."""
    h, w = map_x.shape
    w8 = w - w % 8
    with np.errstate(invalid="ignore"):
        fx = np.floor(map_x[::row_step, :w8]).reshape(-1, w8 // 8, 8)
        fy = np.floor(map_y[::row_step, :w8]).reshape(-1, w8 // 8, 8)
        interior = ((fx >= 0) & (fx < w - 1) & (fy >= 0) & (fy < h - 1)).all(-1)
        wo = fx - fx[..., :1]
        wdy = fy - np.minimum(fy[..., :1], fy[..., 7:])
        fits = interior & ((wo >= 0) & (wo <= 14) & (wdy <= 1)).all(-1)
    return interior, fits


def window_share(map_x, map_y, row_step: int = 4) -> float:
    """The share of the frame's interior 8-pixel groups (every ``row_step``-th
    row) that fit the x86 row window (:func:`window_groups`).  0 where no group
    is interior."""
    interior, fits = window_groups(map_x, map_y, row_step)
    n = int(np.count_nonzero(interior))
    return float(np.count_nonzero(fits)) / n if n else 0.0


def _check_stride(size) -> int:
    return frame_stride(size, FULL_CHECK_PIXELS)


def _reference_opencv(model, size, stride: int):
    """float64 ``OpenCVModel.maps`` on the strided output frame (all valid)."""
    key = ("opencv", _model_key(model), tuple(size), stride)
    with _auto_lock:
        hit = _ref_cache.get(key)
    if hit is not None:
        return hit
    mx, my = model.maps(size)
    mx, my = mx[::stride, ::stride], my[::stride, ::stride]
    hit = (mx, my, np.isfinite(mx) & np.isfinite(my))
    with _auto_lock:
        if len(_ref_cache) > 8:
            _ref_cache.clear()
        _ref_cache[key] = hit
    return hit


def _exact_inverse(forward, inverse, px, py):
    """``(x, y, converged)``: reference.invert of the undistorted positions (px, py),
    Newton started from the closed-form ``inverse`` where it has a value."""
    x0, y0 = inverse.apply(px, py)
    ok0 = np.isfinite(x0) & np.isfinite(y0)
    res = invert(forward, px, py, x0=np.where(ok0, x0, px), y0=np.where(ok0, y0, py))
    return res.x, res.y, res.converged


def _reference(forward: BrownModel, inverse: BrownModel, size, scale: float, stride: int):
    """Exact float64 (Newton, ``reference.invert``) source positions on the
    strided output frame.  Newton starts from the float64 closed-form
    inverse (the thesis's "guess and refine"), which converges in about half
    the iterations of the default start; ``invert`` only reports a point as
    converged where the residual is below 1e-10 px and the map does not fold.
    Cached by the forward model and the frame, not by the start: the higher-order
    inverses refine='auto' tries measure against the one the plan's inverse
    started (it took 1.2-2.2 s a candidate on the wide lens with a zero-order
    gain framed to fit, 1280x960)."""
    key = (_model_key(forward), tuple(size), float(scale), stride)
    with _auto_lock:
        hit = _ref_cache.get(key)
    if hit is not None:
        return hit
    px, py = output_positions(size, forward.centre, scale)
    hit = _exact_inverse(forward, inverse, px[::stride, ::stride], py[::stride, ::stride])
    with _auto_lock:
        if len(_ref_cache) > 8:
            _ref_cache.clear()
        _ref_cache[key] = hit
    return hit


def kernel_layout(cpu: bool, width: int, portable: bool = False) -> tuple:
    """``(vector_width, pixels_per_item, addons)`` of the program the engine
    builds for a CPU (``cpu``) or another device, on frames ``width`` wide:
    the kernel's VW and PPW, and whether the CPU add-ons are joined."""
    vw = CPU_VECTOR_WIDTH if cpu else GPU_VECTOR_WIDTH
    while vw > width:
        vw //= 2
    vw = vw if vw in (1, 4, 8) else 1
    cpu8 = cpu and vw == 8
    ppw = next((p for p, wmin in ((64, LATTICE_MIN_WIDTH), (16, 16))
                if cpu8 and p <= CPU_PIXELS_PER_ITEM and width >= wmin), vw)
    return vw, ppw, bool(cpu) and not portable


def program_features(queue, program) -> list:
    """The names of the optional paths ``program`` (an undistortion program)
    compiled: one launch of its ``features`` kernel on ``queue``."""
    cl = import_cl()
    out = np.zeros(1, np.int32)
    buf = cl.Buffer(queue.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    try:
        cl.Kernel(program, "features")(queue, (1,), None, buf)
        cl.enqueue_copy(queue, out, buf)
        queue.finish()
    finally:
        buf.release()
    return decode_features(int(out[0]))


def kernel_paths(device=None, size=(1920, 1080)) -> dict:
    """The optional kernel paths ``device``'s compiler builds for a typical
    engine (uint8 grey, ``size``, one Newton step, the bench lens): ``{"format",
    "addons", "features"}``, for ``unbend info``.  One program build."""
    from ..workflows.bench import bench_calibration

    cl = import_cl()
    context, queue = resolve(device)
    w, h = (int(v) for v in size)
    plan = UndistortPlan(bench_calibration((w, h)), refine=1)
    vw, ppw, addons = kernel_layout(bool(queue.device.type & cl.device_type.CPU), w,
                                    plan.portable)
    program = get_program(context, undistort_source(addons), plan.build_options(1, vw, ppw))
    return {"format": f"uint8 grey, {w}x{h}, refine 1", "addons": sorted(ADDONS) if addons else [],
            "features": program_features(queue, program)}


class Undistorter:
    """Undistort images of one camera on an OpenCL device.

    Parameters
    ----------
    calibration : a :class:`~unbend.calib.calfile.Calibration` or the path of
        a calibration file (``unbend-calibration/1``), Brown or OpenCV kind
        (module docstring); or an :class:`~unbend.host.plan.UndistortPlan`,
        which holds all the options below but ``device`` (then give only
        ``device``).
    channels : 1, 3 or 4 (interleaved HxWxC; 1 accepts HxW and HxWx1), or
        ``None`` (the default): taken from the first image (HxW -> 1, HxWxC
        -> C).
    dtype : ``uint8``, ``uint16`` or ``float32``, or ``None`` (the default):
        the first image's.  Integer outputs are rounded to nearest
        (``floor(v + 0.5)``) and saturated; float32 is plain.
        The kernel is specialised to one format: an engine whose channels or
        dtype are left to the first image builds its image kernel at that
        first call (:meth:`maps`, :attr:`mapping_error` and :meth:`info`
        work before it: they use the format-free ``maps`` kernel), and from
        then on takes that format only, as one given them explicitly: an
        image of another format is an :class:`~unbend.errors.ImageError`
        naming the argument to pass.
    framing : ``same``, ``fit`` or ``fill`` (see :mod:`unbend.calib.inverse`).
        The inverse model is the one fitted for that framing (refitted when
        the calibration's own inverse serves another one).  OpenCV
        calibrations: only ``same`` (``new_K`` does the framing).
    border : ``constant`` (taps outside the image take ``border_value``) or
        ``replicate`` (taps are clamped to the nearest edge pixel).
    border_value : a finite number, within the dtype's range for integer types.
    interpolation : ``bilinear`` (thesis Eq 2-2, the default), ``nearest``
        (the source pixel at ``floor(x + 0.5), floor(y + 0.5)``: the nearest
        pixel centre, ties rounded up; its value unchanged -- for depth maps
        and label images) or ``bicubic`` (as ``cv2.INTER_CUBIC``: Keys cubic
        with a = -0.75 on the 4x4 neighbourhood, at the exact position).
        Border semantics alike: each tap outside the image is the border
        value or the nearest edge pixel.  Float64 references:
        ``reference.remap_bilinear`` / ``remap_nearest`` / ``remap_bicubic``.
        The CPU fast paths (``unbend/kernels/x86``) serve bilinear; nearest
        and bicubic run the portable samplers.
    refine : ``"auto"`` or 0 to 4 (MAX_REFINE) Newton steps on the forward
        model after the closed-form inverse.  ``"auto"`` builds the kernel with
        0, then 1, 2, ... steps and keeps the first whose source positions, computed by
        the kernel itself (:meth:`maps`), are within 0.01 px (worst case) of
        the exact float64 inverse (``reference.invert``) over the output
        frame -- every pixel for frames up to 4 MP (4 * 1024**2), every
        ``stride``-th row and column beyond; if even 4 steps miss it uses 4
        and logs a warning.  On CPU frames at least LATTICE_MIN_WIDTH wide and
        a multiple of 64, ``"auto"`` first tries the whole source position on
        a lattice (16 points per 64 pixels, on every 4th row and blended
        between rows; then 8 points on every 4th row with second differences
        along and across rows correcting the interpolation, then 16 such, then those
        on every 2nd row; then 16 on every row; then
        32 points, on every 2nd row, then on every row: LATTICE_CANDIDATES,
        ``kernels/lattice.cl``), with the same test: the first that stays
        within 0.01 px is kept (the ``lattice_rows`` / ``lattice_full`` /
        ``lattice_quad`` / ``lattice_dense`` features).  That is faster, and
        uses more of the tolerance (bench lens at 1280x960: 1.2e-3 px
        against 1.6e-4 px per pixel).  A candidate whose float64 twin (the
        same steps and lattice in NumPy) misses the tolerance by more than
        PRESCREEN_FACTOR is not built at all; the one kept is always built
        and measured.  An explicit count evaluates the closed
        form at every pixel; the same figure is then measured lazily, on
        first access of :attr:`mapping_error`.  OpenCV calibrations:
        ``"auto"`` or 0 (the closed form is exact; :attr:`mapping_error` is
        measured against the float64 ``OpenCVModel.maps``; ``"auto"`` takes
        the lattice only within 2.5e-3 px, DIRECT_LATTICE_TOLERANCE_PX).
    device : ``None`` (``PYOPENCL_CTX`` or the default device), a string
        (``"0:0"``, ``"pocl"``, ``"nvidia"``) or a pyopencl Device, Context
        or CommandQueue (a queue is used as is, e.g. one with profiling).
    portable : build the portable OpenCL core only, without the CPU add-ons
        (``unbend/kernels/x86``; ``unbend/kernels/README.md``); ``None``: the
        ``UNBEND_PORTABLE`` environment variable (set and not ``0``: portable).
        GPU devices always get the portable core.

    Attributes
    ----------
    plan : the :class:`~unbend.host.plan.UndistortPlan` compiled here (for an
        engine whose format is left to the first image, until that image: a
        plan for ``channels=1, dtype=float32`` whose image macros are unused).
    channels, dtype : the image format (``None`` until the first image where
        it is inferred).
    scale : the framing scale (1 for OpenCV calibrations).
    opencv : the :class:`~unbend.calib.opencv_model.OpenCVModel` of an OpenCV
        calibration (then ``forward`` is the same object and ``inverse`` None),
        else None.
    refine : the Newton steps the kernel does.
    mapping_error : ``{"rms_px", "max_px", "pixels", "stride", "refine",
        "unconverged"}``: RMS and worst-case Euclidean distance (source pixels)
        between the kernel's source positions and the exact inverse, over
        ``pixels`` output pixels (``unconverged`` pixels where the exact
        inverse does not exist are left out).  For OpenCV calibrations the
        exact positions are the float64 ``OpenCVModel.maps``.
    last_event : the ``pyopencl.Event`` of the last kernel launch (for
        profiling on a queue created with profiling enabled).
    features : the optional kernel paths the device's compiler built
        (``unbend.host.source.FEATURES``), as the program itself reports them
        (before the first image fixes an inferred format: the ``maps``
        program's).

    One instance may be shared by threads: launches and copies are serialised
    by a lock.  On CPU devices the kernel works in the caller's arrays,
    wrapped per call as ``CL_MEM_USE_HOST_PTR`` buffers: no device memory
    and, on PoCL, no copies (``USE_ZERO_COPY``; integrated GPUs only with
    ``ZERO_COPY_INTEGRATED_GPU``).  On other devices two frame buffers are
    allocated on the first call and reused, and input and output move with
    ``clEnqueueCopy``; work-groups are rows of the kernel's preferred size
    multiple (``gpu_local_size``).  Engines that
    differ only in dtype, channels or border share the compiled ``maps``
    kernel, and the ``refine="auto"`` decision is cached per device, model
    pair, frame size and scale.
    """

    def __init__(self, calibration, channels=None, dtype=None, framing: str = "same",
                 border: str = "constant", border_value: float = 0.0, refine="auto",
                 device=None, portable=None, interpolation: str = "bilinear"):
        # ------------------------------------------------------------ plan
        if isinstance(calibration, UndistortPlan):
            given = {"channels": channels, "dtype": dtype, "framing": framing, "border": border,
                     "border_value": border_value, "refine": refine, "portable": portable,
                     "interpolation": interpolation}
            defaults = {"channels": None, "dtype": None, "framing": "same", "border": "constant",
                        "border_value": 0.0, "refine": "auto", "portable": None,
                        "interpolation": "bilinear"}
            plan = calibration
            # the plan's own format repeated is fine (Undistorter(plan, channels=plan.channels))
            try:
                same_dt = dtype is not None and np.dtype(dtype) == plan.dtype
            except TypeError:
                same_dt = False
            same = {"channels": channels == plan.channels, "dtype": same_dt}
            other = sorted(k for k in given if given[k] is not defaults[k]
                           and given[k] != defaults[k] and not same.get(k, False))
            if other:
                raise ValueError(f"Undistorter(plan, ...): the plan holds the options "
                                 f"({', '.join(other)} given); give only device= (or use "
                                 f"plan.with_format / a new UndistortPlan)")
            plan = calibration
            infer = (False, False)
        else:
            # a format left to the first image: the plan is validated for float32 grey (any
            # finite border value; the first image's dtype checks its range) and fixed then
            infer = (channels is None, dtype is None)
            plan = UndistortPlan(calibration, 1 if infer[0] else channels,
                                 np.float32 if infer[1] else dtype, framing, border,
                                 border_value, refine, portable, interpolation)
        #: (channels, dtype) left to the first image (until it comes)
        self._infer = infer
        #: the validated, device-free plan this engine compiles (picklable)
        self.plan = plan
        self.calibration = plan.calibration
        self.channels = None if infer[0] else plan.channels
        self.dtype = None if infer[1] else plan.dtype
        self.framing = plan.framing
        self.border = plan.border
        self.border_value = plan.border_value
        self.interpolation = plan.interpolation
        self.size = plan.size
        self.forward = plan.forward
        self.opencv = plan.opencv
        self.inverse = plan.inverse
        self.scale = plan.scale
        #: the normalising length L (half the frame diagonal), pixels
        self.length = plan.length
        #: whether the program was built without the CPU add-ons (unbend/kernels/x86)
        self.portable = plan.portable
        w, h = self.size

        # --------------------------------------------------------- compile
        cl = import_cl()
        self._cl = cl
        self.context, self.queue = resolve(device)
        self.device = self.queue.device
        self._lock = threading.Lock()
        self._mapping_error = None
        self._features = None
        self._maps_feature_names = None
        self._launches: dict = {}
        self._buffers = None
        #: the steady-state call (REUSE_FRAME_BUFFERS): a _Frames of the buffers kept
        #: (which hold their arrays); None: no such call yet
        self._fast = None
        self.last_event = None
        self._cpu = bool(self.device.type & cl.device_type.CPU)
        self.zero_copy = use_zero_copy(self._cpu, shares_host_memory(self.device))
        #: whether the zero-copy path waits for the kernel alone, without mapping
        #: the result (SKIP_MAP_ON_POCL_CPU)
        self.direct_host = bool(self.zero_copy and self._cpu and SKIP_MAP_ON_POCL_CPU
                                and is_pocl(self.device)
                                and self.device.name.strip().lower().startswith(POCL_HOST_DRIVERS))
        #: whether the CPU add-ons were joined (CPU devices, not portable);
        #: vector_width: output pixels per vector (the kernel's VW); pixels_per_item
        #: (PPW): on CPUs (8 lanes) 64, where the Newton steps run on a lattice of
        #: 16 points per item, or 16 for frames narrower than 64; elsewhere VW
        self.vector_width, self.pixels_per_item, self.addons = kernel_layout(
            self._cpu, w, self.portable)
        self._check_device_memory()
        #: extra build options chosen by refine="auto": one of LATTICE_CANDIDATES where
        #: the whole source position on that lattice is within the tolerance, else
        #: ["-DNO_GAIN_LATTICE=1"] where it found the gain on the lattice short of
        #: the tolerance and the per-pixel gain not
        self._extra_options = []
        #: build options of the image program alone (_pair_options, per format);
        #: window_share: the share of interior groups in a row window, where measured
        self._image_options = []
        self.window_share = None
        #: block_skip_share: the share of the row lattice's blocks outside the image
        #: (outside_block_share), where measured; -DBLOCK_SKIP where it is at least
        #: BLOCK_SKIP_MIN_SHARE
        self.block_skip_share = None
        #: the closed-form inverse the plan started from (refine='auto' may take a
        #: higher-order one)
        self._start_inverse = self.inverse
        #: the disk cache's key of this engine's refine='auto' choice (_auto_from_disk);
        #: None: nothing to store
        self._disk_key_value = None
        #: _kink_share's results, per mask, layout and inverse
        self._kink_shares: dict = {}
        if self.opencv is not None:
            self.refine = 0
            if plan.refine == "auto" and not self._auto_from_disk():
                self._mapping_error = self._auto_direct_lattice()
                self._auto_to_disk()
        elif plan.refine == "auto":
            self.refine = 0
            if not self._auto_from_disk():
                higher = bool(HIGHER_INVERSE) and plan.model_kind in HIGHER_INVERSE_KINDS
                self.refine, self._mapping_error = self._auto_refine(warn=not higher)
                if higher and self.refine > 0:
                    self._auto_higher_inverse()
                if self.refine > 0:
                    self._auto_kink_rescue()
                if higher:
                    _warn_missed((self.refine, self._mapping_error))
                self._auto_to_disk()
        else:
            self.refine = int(plan.refine)
        self._maps_program = self._build(self.refine, image=False)
        self._maps_knl = cl.Kernel(self._maps_program, "maps")
        self._program = self._knl = None
        self._image_launch = None
        if not any(infer):
            self._build_image_kernel()

    def _build_image_kernel(self) -> None:
        """The undistort program and kernel for ``self.plan``'s format."""
        w, h = self.size
        # the engine's own maps, run once for both choices and only where one needs them
        maps = functools.lru_cache(maxsize=None)(self._build_maps)
        self._image_options = self._pair_options(maps) + self._skip_options(maps)
        self._program = self._build(self.refine)
        knl = self._cl.Kernel(self._program, self.plan.kernel_name)
        # the scalar arguments once; _set_args sets the two frame buffers per call
        knl.set_arg(2, np.int32(w))
        knl.set_arg(3, np.int32(h))
        knl.set_arg(4, np.int32(BORDERS[self.border]))
        knl.set_arg(5, np.float32(self.border_value))
        self._drop_fast()
        self._knl = knl
        # its launch size, once (the build options are fixed by now)
        self._image_launch = self._launch_size()

    def _pair_options(self, maps) -> list:
        """The group pairs' and gathers' build options of a one-channel bilinear engine
        on the x86 add-ons, from the share of its interior groups that fit a row window
        (``window_share``, measured on the engine's own maps, ``maps()``).  At least
        WINDOWS_FIRST_MIN_SHARE: none (the pairs with their windows first, the gathered
        pairs where a pair misses them).  Fewer: "-DGATHER_FIRST=1" (both groups'
        gathers, float32 grey's pair loads, before the windows' tests).  Where the maps
        program has no pairs (16-lane coordinates), uint16 grey takes the gathers first
        (x86/rows.cl; measured on Zen 2, docs/performance-lenses.md)."""
        self.window_share = None
        if not (self.addons and self.vector_width == 8 and self.plan.channels == 1
                and self.interpolation == "bilinear"):
            return []
        # the maps program is built without the format macros, so with the kernels'
        # defaults (one channel, uint8, bilinear): where its compiler did not build
        # the pairs (16-lane coordinates on AVX-512, no floor instruction), this
        # engine's image program does not either, and the share would be unused
        if "group_pairs" not in self._maps_features():
            # no pairs: the gathers before the row windows for uint16 grey, where they
            # measured faster one group at a time (x86/rows.cl -DGATHER_FIRST; uint8 and
            # float32 grey keep the windows first there)
            return ["-DGATHER_FIRST=1"] if self.dtype == np.uint16 else []
        # a build: under _fix_format's lock, or in the constructor
        self.window_share = window_share(*maps())
        if self.window_share >= WINDOWS_FIRST_MIN_SHARE:
            return []
        # few groups fit: the pairs with the gathers (float32: the pair loads) tried
        # first (x86/rows.cl X86_GATHER_PAIR)
        return ["-DGATHER_FIRST=1"]

    def _build_maps(self):
        """The engine's own maps, during an image build (under _fix_format's lock, or
        in the constructor)."""
        return self._run_maps(self._maps_knl, lock=False)

    def _skip_options(self, maps) -> list:
        """["-DBLOCK_SKIP=1"] for an engine on the row lattice with the constant border
        and the bilinear or nearest sampler, whose own maps show at least
        BLOCK_SKIP_MIN_SHARE of the lattice blocks outside the image (``maps()``), else []."""
        self.block_skip_share = None
        rows = int(self._defines().get("LATTICE_ROWS", 1))
        if (self.border != "constant" or self.interpolation not in ("bilinear", "nearest")
                or rows < 2 or "lattice_rows" not in self._maps_features()):
            return []
        try:
            mx, my = maps()
        except (OpenCLError, MemoryError) as e:
            # the maps take two float32 frames, more than a uint8 image's own buffers:
            # where the device cannot hold them the engine builds without the skip
            log.debug("block skip not measured (%s): built without it", e)
            return []
        self.block_skip_share = outside_block_share(mx, my, rows)
        return ["-DBLOCK_SKIP=1"] if self.block_skip_share >= BLOCK_SKIP_MIN_SHARE else []

    def _maps_features(self) -> list:
        """The features the maps program compiled (one launch, then cached)."""
        if self._maps_feature_names is None:
            self._maps_feature_names = program_features(self.queue, self._maps_program)
        return list(self._maps_feature_names)

    def _fix_format(self, image) -> None:
        """The first image of an engine whose channels or dtype were left to
        it: fix the format (those given explicitly kept), check the device's
        memory and build the image kernel (under the lock)."""
        if not isinstance(image, np.ndarray):
            raise ImageError(f"image: expected a numpy array (HxW or HxWxC), got "
                             f"{type(image).__name__}")
        if image.ndim not in (2, 3):
            raise ImageError(f"image: expected HxW or HxWxC (C = 1, 3 or 4), got "
                             f"{image.dtype.name} {tuple(image.shape)}")
        c = 1 if image.ndim == 2 else int(image.shape[2])
        channels = c if self._infer[0] else self.plan.channels
        dtype = image.dtype.newbyteorder("=") if self._infer[1] else self.plan.dtype
        try:
            channels, dtype = check_format(channels, dtype, ImageError)
        except ImageError as e:
            raise ImageError(f"image: {e} (shape {tuple(image.shape)})") from None
        try:
            plan = self.plan.with_format(channels, dtype)
        except ValueError as e:         # border_value outside the image dtype's range
            raise ImageError(f"image: {dtype.name}: {e}") from None
        plan.check_image(image)         # an image the format refuses fixes nothing
        prev = (self.plan, self.channels, self.dtype)
        self.plan, self.channels, self.dtype = plan, plan.channels, plan.dtype
        try:
            self._check_device_memory()
            self._build_image_kernel()
        except BaseException:
            self.plan, self.channels, self.dtype = prev
            self._drop_fast()
            self._program = self._knl = self._image_launch = None
            raise
        self._infer = (False, False)

    # ------------------------------------------------------------ memory
    def _frame_bytes(self) -> int:
        """Bytes of one frame (0 while the format is left to the first image)."""
        if self.channels is None or self.dtype is None:
            return 0
        w, h = self.size
        return w * h * self.channels * self.dtype.itemsize

    def _check_device_memory(self) -> None:
        """:class:`OpenCLError` at construction when the device cannot hold
        this engine's buffers (one frame in, one out; the float32 maps the
        accuracy check uses): a buffer beyond ``max_mem_alloc_size`` or a total
        beyond ``global_mem_size``."""
        w, h = self.size
        frame = self._frame_bytes()
        biggest = max(frame, 4 * w * h)
        dev = self.device
        limit, total = int(dev.max_mem_alloc_size), int(dev.global_mem_size)
        if biggest > limit:
            raise OpenCLError(self._memory_message(biggest, "one buffer of"))
        if 2 * frame > total:
            raise OpenCLError(self._memory_message(2 * frame, "buffers of"))

    def _memory_message(self, nbytes: int, what: str) -> str:
        w, h = self.size
        dev = self.device
        fmt = (f"{w}x{h}x{self.channels} {self.dtype.name}" if self._frame_bytes()
               else f"{w}x{h}")
        return (f"{dev.name.strip()}: a {fmt} engine needs "
                f"{what} {nbytes} bytes; the device allows {int(dev.max_mem_alloc_size)} bytes "
                f"per buffer (max_mem_alloc_size) and {int(dev.global_mem_size)} in all "
                f"(global_mem_size) -- correct the image in tiles, use a smaller dtype, or choose "
                f"a device with more memory (--device, PYOPENCL_CTX; `unbend info` lists them)")

    def _buffer(self, flags, nbytes: int):
        """``cl.Buffer``; an allocation the device refuses raises
        :class:`OpenCLError` naming the bytes, the device's limits and the fix."""
        cl = self._cl
        try:
            return cl.Buffer(self.context, flags, nbytes)
        except (cl.LogicError, cl.MemoryError, cl.RuntimeError) as e:
            raise self._cl_failure(e, nbytes) from None

    _EXHAUSTED = ("MEM_OBJECT_ALLOCATION_FAILURE", "OUT_OF_RESOURCES", "OUT_OF_HOST_MEMORY")

    def _exhausted(self, e) -> bool:
        return isinstance(e, self._cl.MemoryError) or any(k in str(e) for k in self._EXHAUSTED)

    def _cl_failure(self, e, nbytes: int) -> OpenCLError:
        """The :class:`OpenCLError` for a refused allocation (or an enqueue that
        failed allocating): the device's limits, and -- when its memory is used
        up rather than one buffer too large -- that other live engines and
        buffers hold it."""
        msg = f"{self._memory_message(nbytes, 'one buffer of')} [{type(e).__name__}: {e}]"
        if self._exhausted(e):
            msg = (f"{self.device.name.strip()}: device memory exhausted: could not allocate "
                   f"{nbytes} bytes; the engines and buffers still alive in this process hold "
                   f"the rest (each engine keeps 2 frames on the device, see "
                   f"info()['memory_bytes']) -- release the engines you no longer need (del), "
                   f"use fewer at once, or choose a device with more memory. " + msg)
        return OpenCLError(msg)

    # ------------------------------------------------------------ compile
    def _build(self, refine: int, image: bool = True):
        """The program for ``refine`` steps (``image=False``: the one the
        ``maps`` kernel is taken from, shared by engines that differ only in
        dtype or channels; UndistortPlan.build_options)."""
        return get_program(self.context, undistort_source(self.addons),
                           self.plan.build_options(refine, self.vector_width,
                                                   self.pixels_per_item, image=image)
                           + list(self._extra_options)
                           + (list(self._image_options) if image else []))

    def _auto_key(self):
        return (self.device.int_ptr, _model_key(self.forward), _model_key(self.inverse),
                self.size, self.scale, _check_stride(self.size), self.vector_width,
                self.pixels_per_item, self.addons)

    # ------------------------------------------------ refine='auto' on disk
    def _disk_key(self) -> dict:
        """What refine='auto''s choice depends on (host.autocache): the code, the
        device, the models, the frame, the framing and scale, the layout and the
        engine's constants."""
        dev = self.device
        plat = dev.platform
        models = {"forward": (self.opencv if self.opencv is not None else self.forward).to_dict(),
                  "inverse": None if self.inverse is None else self.inverse.to_dict()}
        consts = {k: repr(v) for k, v in sorted(globals().items())
                  if k.isupper() and isinstance(v, (bool, int, float, str, tuple))}
        return {"code": autocache.code_digest(),
                "device": [plat.name.strip(), plat.version.strip(), dev.name.strip(),
                           dev.vendor.strip(), dev.version.strip(), dev.driver_version.strip()],
                "models": models, "size": list(self.size), "framing": self.framing,
                "scale": float(self.scale), "kind": self.plan.model_kind,
                "layout": [self.vector_width, self.pixels_per_item, bool(self.addons),
                           _check_stride(self.size)],
                "options": self.plan.build_options(0, self.vector_width, self.pixels_per_item,
                                                   image=False),
                "constants": consts}

    def _disk_key_or_none(self):
        try:
            return self._disk_key()
        except (AttributeError, TypeError, ValueError) as e:   # a model without a dict form
            log.debug("auto cache: no key (%s)", e)
            return None

    def _auto_to_disk(self) -> None:
        """Store refine='auto''s choice just made (host.autocache)."""
        key = self._disk_key_value
        if key is None or not autocache.enabled():
            return
        inv = None
        if self.inverse is not None and self.inverse != self._start_inverse:
            inv = self.inverse.to_dict()
        value = {"refine": int(self.refine), "options": list(self._extra_options),
                 "inverse": inv, "mapping_error": self._mapping_error}
        if self.opencv is None and self._mapping_error is not None:
            # what a later process checks the entry by (_auto_from_disk): the maps'
            # digest and the worst pixel's error, against the exact inverse there
            try:
                mx, my = self._run_maps(self._cl.Kernel(self._build(self.refine, image=False),
                                                        "maps"))
                value["maps_sha256"] = _maps_digest(mx, my)
                value["worst_pixel"] = self._worst_pixel(mx, my)
            except (OpenCLError, ValueError) as e:
                log.debug("auto cache: not stored (%s)", e)
                return
        autocache.store(key, value)

    def _worst_pixel(self, mx, my) -> list:
        """``[x, y]`` of the output pixel with the largest error among the checked ones
        (_measure's), pixel centres at integer coordinates."""
        e, ok, stride = self._checked_errors(mx, my)
        e = np.where(ok & np.isfinite(e), e, -1.0)
        iy, ix = np.unravel_index(int(np.argmax(e)), e.shape)
        if not abs(float(e[iy, ix]) - self._mapping_error["max_px"]) <= 1e-9:
            raise ValueError("the worst pixel's error is not the measured one")
        return [int(ix * stride), int(iy * stride)]

    def _error_at(self, mx, my, x: int, y: int) -> float:
        """The distance (px) of the maps' position at output pixel (x, y) from the exact
        float64 inverse there (reference.invert, Newton from the plan's inverse)."""
        w, h = self.size
        if not (0 <= x < w and 0 <= y < h):
            raise ValueError(f"pixel ({x}, {y}) outside the {w}x{h} frame")
        c, s = self.forward.centre, self.scale
        rx, ry, ok = _exact_inverse(self.forward, self._start_inverse,
                                    np.array([c[0] + (x - c[0]) / s]),
                                    np.array([c[1] + (y - c[1]) / s]))
        if not bool(ok[0]):
            raise ValueError(f"the exact inverse does not converge at ({x}, {y})")
        return float(np.hypot(float(mx[y, x]) - rx[0], float(my[y, x]) - ry[0]))

    def _auto_from_disk(self) -> bool:
        """refine='auto''s choice from the disk cache (host.autocache), taken only
        where the program it names, built now, computes the maps the stored error was
        measured on (their SHA-256) and its worst pixel lies as far from the exact
        float64 inverse as stored (within 1e-9 px; OpenCV calibrations: the whole
        measure again, it needs no Newton inverse); False (the state untouched):
        choose afresh."""
        if not autocache.enabled():
            return False
        with _auto_lock:
            mem = self._auto_key() if self.opencv is None else self._direct_key()
            if mem in _auto_cache:      # chosen (and stored) in this process already
                return False
        key = self._disk_key_value = self._disk_key_or_none()
        if key is None:
            return False
        hit = autocache.load(key)
        if hit is None:
            return False
        where = str(autocache.entry_path(key))
        saved = (self.plan, self.inverse, list(self._extra_options), self.refine,
                 self._mapping_error)
        try:
            refine, options, inv, err = (hit.get("refine"), hit.get("options"), hit.get("inverse"),
                                         hit.get("mapping_error"))
            if isinstance(refine, bool) or not isinstance(refine, int) or \
                    not 0 <= refine <= MAX_REFINE or not isinstance(options, list):
                raise ValueError("refine or options out of range")
            known = _known_auto_options()
            if any(not isinstance(o, str) or o not in known for o in options):
                raise ValueError("an option the engine does not choose")
            # the engine's own strings, not the file's
            options = [known[o] for o in options]
            if inv is not None:
                if self.inverse is None:
                    raise ValueError("an inverse for a calibration without one")
                from ..calib.calfile import FORMAT, calibration_from_dict
                doc = {"format": FORMAT, "image_size": list(self.size),
                       "forward": self.forward.to_dict(), "inverse": inv}
                taken = calibration_from_dict(doc, source=where).inverse
                self.plan = self.plan.with_inverse(taken)
                self.inverse = taken
            self._extra_options = options
            self.refine = refine
            if err is None:
                if self.opencv is None or options:
                    raise ValueError("no mapping error")
                self._mapping_error = None
                return True
            if self.opencv is not None:
                # OpenCV's model is its own closed form: measured again over the frame
                measured = self._measure(self._build(refine, image=False), refine)
                if not _same_measure(measured, err):
                    raise ValueError(f"the program measures {measured.get('max_px')} px, the "
                                     f"entry {err.get('max_px') if isinstance(err, dict) else err}")
            else:
                # the program's maps are those the stored error was measured on, and its
                # worst pixel is as far from the exact inverse as stored
                measured = _checked_measure(err, refine)
                mx, my = self._run_maps(self._cl.Kernel(self._build(refine, image=False), "maps"))
                if hit.get("maps_sha256") != _maps_digest(mx, my):
                    raise ValueError("the program's maps are not those of the entry")
                at = hit.get("worst_pixel")
                if not (isinstance(at, list) and len(at) == 2
                        and all(isinstance(v, int) and not isinstance(v, bool) for v in at)):
                    raise ValueError("no worst pixel")
                e = self._error_at(mx, my, at[0], at[1])
                if not abs(e - measured["max_px"]) <= 1e-9:
                    raise ValueError(f"the worst pixel is {e} px from the exact inverse, the "
                                     f"entry {measured['max_px']}")
            self._mapping_error = measured
            if self.opencv is None:
                _warn_missed((self.refine, measured))
            log.debug("refine='auto': the choice of %s (%d steps, %s)", where, refine, options)
            return True
        except (CalibrationError, ValueError, TypeError, AttributeError, OpenCLError) as e:
            log.debug("auto cache: %s: not taken (%s)", where, e)
            (self.plan, self.inverse, self._extra_options, self.refine,
             self._mapping_error) = saved
            return False

    def _auto_refine(self, warn: bool = True):
        """(refine, mapping error) chosen with the current plan's inverse (the
        fewest steps, the cheapest lattice layout within the tolerance); with
        ``warn``, a warning where even MAX_REFINE steps miss it."""
        key = self._auto_key()
        with _auto_lock:
            hit = _auto_cache.get(key)
        if hit is not None:
            self._extra_options = list(hit[2])
            return hit[0], dict(hit[1])
        best = None
        if self.inverse is not None and self.pixels_per_item == 64 and self.size[0] % 64 == 0:
            # the whole source position on the lattice (kernels/lattice.cl,
            # -DLATTICE_FULL): no model evaluation per pixel, kept only where its
            # measured worst-case error over the output frame is within the tolerance.
            # Only on frames a whole number of work items wide: elsewhere the last
            # item of a row is moved back over its neighbour's pixels, and two
            # lattices would write (slightly) different values there
            # in LATTICE_CANDIDATES' order, each with the fewest steps within the
            # tolerance (0, 1, 2, ...: a lattice's interpolation error and the steps'
            # add up, so a denser lattice may need more steps than a coarser one
            # came closest with); a candidate is built only where its float64 twin
            # allows (_auto_steps(last=False))
            for opts in LATTICE_CANDIDATES:
                self._extra_options = list(opts)
                cand = self._auto_steps(last=False)
                if cand is not None and cand[1]["max_px"] <= REFINE_TOLERANCE_PX:
                    best, options = cand, list(opts)
                    break
            self._extra_options = []
        if best is None:
            best, options = self._auto_steps(), []
        inv_gain = getattr(getattr(self.inverse, "gain", None), "kind", "none")  # fisheye: none
        gain = inv_gain != "none" or self.forward.gain.kind != "none"
        if not options and self.inverse is not None and self.pixels_per_item == 64:
            # the lattice (kernels/lattice.cl) interpolates the Newton correction and
            # the gain's share; a strong gain with a kink (zero- and first-order wrap
            # their angle) may miss the tolerance there, and so may a correction too
            # large to interpolate (a wide lens framed to fit: its closed form is tens
            # of pixels off): then the gain at every pixel, then the Newton steps too
            for extra in ([["-DNO_GAIN_LATTICE=1"]] if gain else []) + [["-DNO_LATTICE=1"]]:
                if best[1]["max_px"] <= REFINE_TOLERANCE_PX:
                    break
                self._extra_options = extra
                cand = self._auto_steps()
                if cand[1]["max_px"] < best[1]["max_px"]:
                    best, options = cand, extra
        self._extra_options = list(options)
        if warn:
            _warn_missed(best)
        with _auto_lock:
            _auto_cache[key] = (best[0], dict(best[1]), list(self._extra_options))
        return best

    def _auto_higher_inverse(self) -> None:
        """refine='auto', Brown and fisheye-family calibrations, after the steps were
        chosen with the plan's inverse: the inverse refitted with HIGHER_INVERSE more
        terms (Brown: radial, the same tangential terms and gain kind, then one
        tangential term more, calib.inverse.fit_inverse, by least squares and then
        for the smallest worst case; the fisheye families: m_i,
        fitted for the worst case, calib.fisheye.fit_closed_form_inverse; over the
        same framing and scale) is taken where it needs fewer Newton steps within
        REFINE_TOLERANCE_PX and its worst-case error is at most
        max(HIGHER_INVERSE_ERROR_RATIO x the current one, HIGHER_INVERSE_ERROR_PX).
        A closed form closer to the exact inverse leaves less for the steps to do,
        and a step costs more than two terms of the closed form (on the CPU lattice
        the steps, with any angular gain, run at its points; elsewhere at every
        pixel).  Its float64 twin with one step fewer decides first whether it is
        worth building.  On Brown calibrations a taken inverse is the start of the
        next round (two more radial terms again, up to MAX_TERMS), while rounds save
        steps, all held to the bound the plan's inverse set; the first round chooses
        the lattice layout again for its inverse, the later ones keep it (one build:
        the interpolation error is the layout's, the steps' share is what falls).
        Measured on the suite's wide lenses framed to fit at 1280x960 (each gain kind):
        R3P2 with 4 steps -> R7P2 with 2 or, with the worst-case fits, R9P2 / R9P3 with
        1, kernel 1.05-1.51x (bench/results/ab-higher-inverse-chain-fit-1280x960.md).
        Sets the plan, the inverse, the steps, the build options and the mapping error;
        leaves them as they were otherwise."""
        bound = self._higher_inverse_bound()
        first = True
        while True:
            key = ("higher",) + self._auto_key() + (self.framing, bound)
            with _auto_lock:
                hit = _auto_cache.get(key, False)
            if hit is False:
                hit = self._higher_inverse_search(bound, relayout=first)
                with _auto_lock:
                    _auto_cache[key] = hit
            if hit is None:
                return
            self.plan = self.plan.with_inverse(hit)
            self.inverse = hit
            self.refine, self._mapping_error = self._auto_refine(warn=False)   # cached by the search
            if self.refine == 0 or (isinstance(hit, FisheyeInverse)
                                    and len(hit.coeffs) >= INVERSE_TERMS):   # the kernel's most
                return
            first = False

    def _higher_inverse_bound(self) -> float:
        """The worst-case error (px) a higher-order inverse may have to be taken: at most
        REFINE_TOLERANCE_PX, and at most max(HIGHER_INVERSE_ERROR_RATIO x the current
        choice's, HIGHER_INVERSE_ERROR_PX), except where the current choice left the
        lattice (or its gain) because it missed the tolerance there: its error is then
        not what auto chose but what the per-pixel fallback happened to give, and a
        candidate is held to the tolerance, as every layout auto takes is."""
        d = self._defines()
        if d.get("NO_LATTICE", "0") != "0" or d.get("NO_GAIN_LATTICE", "0") != "0":
            return REFINE_TOLERANCE_PX
        return min(REFINE_TOLERANCE_PX, max(HIGHER_INVERSE_ERROR_RATIO * self._mapping_error["max_px"],
                                            HIGHER_INVERSE_ERROR_PX))

    def _higher_inverse_candidates(self):
        """(name, fit) pairs, in the order _higher_inverse_search tries them: ``fit()``
        returns the candidate inverse for the engine's framing and scale."""
        inv = self.inverse
        if isinstance(inv, FisheyeInverse):
            # HIGHER_INVERSE more terms, then as many more again, up to the kernel's most
            n0 = len(inv.coeffs)
            counts = [*range(n0 + HIGHER_INVERSE, INVERSE_TERMS, HIGHER_INVERSE),
                      INVERSE_TERMS] if n0 < INVERSE_TERMS else []
            fw, (w, h) = self.forward, self.size
            # a grid of the output frame, its last row and column included (the worst
            # case of a radial fit is at the corners)
            cols = np.unique(np.linspace(0, w - 1, min(w, HIGHER_INVERSE_GRID)).round().astype(int))
            rows = np.unique(np.linspace(0, h - 1, min(h, HIGHER_INVERSE_GRID)).round().astype(int))
            px, py = output_positions(self.size, fw.centre, self.scale)

            def fit_fisheye(n):
                return fit_closed_form_inverse(fw, px[np.ix_(rows, cols)], py[np.ix_(rows, cols)],
                                               n_terms=n, objective="max")[0]
            return [(f"M{n} (minimax)", lambda n=n: fit_fisheye(n)) for n in counts]
        nr, nt = len(inv.radial), len(inv.tangential)
        specs = [(nr + HIGHER_INVERSE, nt)] + ([(nr + HIGHER_INVERSE, nt + 1)] if nt >= 2 else [])
        specs = [f"R{r}" + (f"P{t}" if t else "") for r, t in specs if r <= MAX_TERMS and t <= MAX_TERMS]
        gain = getattr(getattr(inv, "gain", None), "kind", None)
        fits: dict = {}

        def fit(spec, objective):
            # both objectives from one fit of the shape (the exact inverse on the grid
            # and the gain's nonlinear fit shared: calib.inverse.fit_inverses)
            if spec not in fits:
                fits[spec] = fit_inverses(self.forward, self.size, self.framing, spec=spec, gain=gain,
                                          scale=self.scale, grid=HIGHER_INVERSE_GRID)
            return fits[spec][objective].model
        # least squares first, then the worst case
        return [(spec + ("" if objective == "rms" else " (minimax)"),
                 lambda spec=spec, objective=objective: fit(spec, objective))
                for objective in ("rms", "max") for spec in specs]

    def _higher_inverse_search(self, bound: float, relayout: bool = True):
        """The inverse _auto_higher_inverse takes, or None (the state restored): one
        that needs fewer steps than the current one, within ``bound`` px; with
        ``relayout`` the steps and lattice layout chosen for it afresh
        (_auto_refine), else the fewest steps with the current layout (its twin
        within ``bound`` first, then built and measured; the choice cached as
        _auto_refine's for the new inverse).
        Tried in order, while none is taken (_higher_inverse_candidates): Brown,
        HIGHER_INVERSE more radial terms, then also one more tangential term (P3:
        the P1 P2 terms scaled radially) where there are P1 P2, by least squares,
        then the same two fitted for the worst case (fit_inverse(objective="max"));
        the fisheye families, HIGHER_INVERSE more m_i fitted for the worst case."""
        saved = (self.plan, self.inverse, list(self._extra_options), self.refine,
                 self._mapping_error)
        try:
            for spec, fit in self._higher_inverse_candidates():
                try:
                    cand = fit()
                    plan = saved[0].with_inverse(cand)
                except (CalibrationError, ConvergenceError, ValueError, np.linalg.LinAlgError) as e:
                    log.debug("refine='auto': no %s inverse to try (%s)", spec, e)
                    continue
                self.plan, self.inverse, self._extra_options = plan, cand, list(saved[2])
                twin = self._twin_max_error(saved[3] - 1)     # with the chosen lattice layout
                if twin is None or not twin <= bound:
                    continue
                r, err = self._auto_refine(warn=False) if relayout else \
                    self._steps_within(bound, saved[3])
                if r < saved[3] and err["max_px"] <= bound:
                    log.debug("refine='auto': a %s inverse needs %d Newton steps (%.3g px), the "
                              "plan's %d (%.3g px)", spec, r, err["max_px"], saved[3],
                              saved[4]["max_px"])
                    return cand
            return None
        finally:
            (self.plan, self.inverse, self._extra_options, self.refine,
             self._mapping_error) = saved

    def _steps_within(self, bound: float, below: int):
        """(refine, mapping error) with the current inverse and extra options: the
        fewest steps under ``below`` whose float64 twin and then measured error are
        within ``bound`` px, cached as _auto_refine's choice; (``below``, None) where
        there are none."""
        for r in range(below):
            twin = self._twin_max_error(r)
            if twin is None or not twin <= bound:
                continue
            err = self._measure(self._build(r, image=False), r)
            if err["max_px"] <= bound:
                with _auto_lock:
                    _auto_cache[self._auto_key()] = (r, dict(err), list(self._extra_options))
                return r, err
        return below, None

    def _direct_key(self):
        return ("direct", self.device.int_ptr, repr(self.opencv.to_dict()), self.size,
                _check_stride(self.size), self.vector_width, self.pixels_per_item, self.addons)

    def _auto_direct_lattice(self):
        """refine='auto' for an OpenCV calibration (no Newton steps): the
        source positions on the lattice (-DLATTICE_FULL, kernels/lattice.cl),
        kept where the measured worst case over the output frame is within
        DIRECT_LATTICE_TOLERANCE_PX and every output pixel has a source
        position (a lattice point behind the camera would be interpolated);
        returns that measure, or None (the per-pixel kernel, measured when
        asked)."""
        if not (self.pixels_per_item == 64 and self.size[0] % 64 == 0):
            return None
        key = self._direct_key()
        with _auto_lock:
            hit = _auto_cache.get(key)
        if hit is None:
            hit = (None, [])
            for opts in LATTICE_CANDIDATES:
                self._extra_options = list(opts)
                if self._rules_out(0, DIRECT_LATTICE_TOLERANCE_PX):
                    continue
                err = self._measure(self._build(0, image=False), 0)
                if err["max_px"] <= DIRECT_LATTICE_TOLERANCE_PX and err["unconverged"] == 0:
                    hit = (dict(err), list(opts))
                    break
            with _auto_lock:
                _auto_cache[key] = hit
        self._extra_options = list(hit[1])
        return None if hit[0] is None else dict(hit[0])

    def _auto_steps(self, last: bool = True):
        """(refine, mapping error) with the current extra options: the fewest steps
        within REFINE_TOLERANCE_PX, else the last measured (MAX_REFINE's).  A step
        count the float64 twin rules out (_rules_out) is not built.  With ``last``
        MAX_REFINE never is, so the result is always measured; without it (a lattice
        candidate, kept only within the tolerance) MAX_REFINE may be ruled out too,
        and so is a step count whose twin is no better than PRESCREEN_NO_GAIN times
        the error the kernel measured with fewer steps (the lattice's interpolation,
        not the steps, is what misses): then the result may be None."""
        best = None
        for r in range(MAX_REFINE + 1):
            if r < MAX_REFINE or not last:
                floor = None if last or best is None else best[1]["max_px"]
                if self._rules_out(r, REFINE_TOLERANCE_PX, floor):
                    continue
            err = self._measure(self._build(r, image=False), r)
            best = (r, err)
            if err["max_px"] <= REFINE_TOLERANCE_PX:
                break
        return best

    def _rules_out(self, refine: int, tolerance: float, floor=None) -> bool:
        """Whether the float64 twin rules out ``refine`` steps with the current
        extra build options: its worst case exceeds PRESCREEN_FACTOR *
        ``tolerance``, or (with ``floor``, the error measured with fewer steps)
        both ``tolerance`` and PRESCREEN_NO_GAIN * ``floor`` (a twin within the
        tolerance is always built).  Never where there is no twin, nor with
        PRESCREEN_FACTOR infinite (off: a test's comparison)."""
        twin = self._twin_max_error(refine)
        if twin is None or not np.isfinite(PRESCREEN_FACTOR):
            return False
        return bool(twin > PRESCREEN_FACTOR * tolerance                  # NaN: not ruled out
                    or (floor is not None and twin > tolerance
                        and twin > PRESCREEN_NO_GAIN * floor))

    def _auto_kink_rescue(self) -> None:
        """refine='auto', after the inverse, the steps and the layout were chosen: a row
        lattice layout cheaper than the one taken (earlier in LATTICE_CANDIDATES) may
        miss the tolerance only at the kink of a zero- or first-order gain, where the
        source positions bend along a ray (kernels/lattice.cl, -DKINK_RAYS: the blocks
        the ray crosses take every pixel's own position).  The first such layout that,
        with its kink blocks, meets REFINE_TOLERANCE_PX with no more steps than those
        taken replaces the choice, where at most KINK_MAX_SHARE of the blocks are
        kink blocks (_kink_options).  Measured on the suite's wide lens with the
        zero-order gain framed to fit at 1280x960 (2 Newton steps): the 8-point
        quadratic lattice on every 4th row instead of the 16-point one on every 2nd,
        0.0032 px instead of 0.0067 px, kernel 1.42x (uint8 grey;
        docs/performance-lenses.md).  Sets the
        steps, the build options and the mapping error; leaves them as they were
        otherwise."""
        if self.inverse is None or self.pixels_per_item != 64 or self.size[0] % 64 \
                or not self._kink_rays(3):
            return
        chosen = list(self._extra_options)
        key = ("kink",) + self._auto_key() + (tuple(chosen), self.refine)
        with _auto_lock:
            hit = _auto_cache.get(key, False)
        if hit is False:
            hit = None
            cands = list(LATTICE_CANDIDATES)
            taken = cands.index(tuple(chosen)) if tuple(chosen) in cands else len(cands)
            for opts in cands[:taken]:
                for extra in self._kink_options(opts):
                    self._extra_options = list(opts) + extra
                    for r in range(self.refine + 1):
                        if self._rules_out(r, REFINE_TOLERANCE_PX):
                            continue
                        err = self._measure(self._build(r, image=False), r)
                        if err["max_px"] <= REFINE_TOLERANCE_PX:
                            hit = (r, err, list(self._extra_options))
                            break
                    if hit is not None:
                        break
                if hit is not None:
                    break
            with _auto_lock:
                _auto_cache[key] = hit
        if hit is None:
            self._extra_options = chosen
            return
        self.refine, self._mapping_error, self._extra_options = hit[0], dict(hit[1]), list(hit[2])

    def _kink_options(self, opts) -> list:
        """The kink rescues refine='auto' tries for a row lattice layout ``opts`` that
        misses the tolerance: ``[["-DKINK_RAYS=M"], ...]`` for the masks of the kinked
        gains present (the forward's, the inverse's, both: kernels/lattice.cl), each
        only where at most KINK_MAX_SHARE of the frame's blocks would take every
        pixel's own position; none for other layouts and models."""
        macros = dict(o[2:].split("=", 1) for o in opts if o.startswith("-D") and "=" in o)
        rows = int(macros.get("LATTICE_ROWS", 1))
        if rows < 2 or self.opencv is not None or not self._kink_rays(3):
            return []
        masks = [m for m in (1, 2, 3) if len(self._kink_rays(m)) == bin(m).count("1")]
        quad = any(o.startswith("-DLATTICE_QUAD") for o in opts)
        points = int(macros.get("LATTICE_POINTS", 16))
        return [[f"-DKINK_RAYS={m}"] for m in masks
                if self._kink_share(m, rows, quad, points) <= KINK_MAX_SHARE]

    def _kink_share(self, mask: int, rows: int, quad: bool, points: int = 16) -> float:
        """The share of the row lattice's blocks (``rows`` rows by a 64-pixel work item,
        ``points`` lattice points each) that -DKINK_RAYS=``mask`` takes per pixel, from
        the float64 twin's rule (reference.kink_blocks) at source positions of the
        closed form and two Newton steps; computed once per engine, inverse and layout."""
        key = (mask, rows, quad, points, _model_key(self.inverse))
        if key not in self._kink_shares:
            self._kink_shares[key] = self._kink_share_now(mask, rows, quad, points)
        return self._kink_shares[key]

    def _kink_share_now(self, mask: int, rows: int, quad: bool, points: int) -> float:
        c, s = self.forward.centre, self.scale

        def source_at(qx, qy):
            px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
            x, y = self.inverse.apply(px, py)
            return refine_newton(self.forward, px, py, x, y, 2)
        with np.errstate(all="ignore"):
            return float(kink_blocks(source_at, self.size, self._kink_rays(mask), rows,
                                     self.pixels_per_item, points=points, quad=quad).mean())

    def _kink_rays(self, mask: int = 3) -> list:
        """The rays along which the kernel's positions bend, as the float64 twin's
        ``kinks`` (reference.lattice_maps), those of ``mask`` (-DKINK_RAYS): 1, the
        forward model's zero- or first-order gain, which bends the source positions
        where their angle about its centre is the gain's alpha; 2, the closed-form
        inverse's gain, where the undistorted positions' angle about the inverse's
        centre is its alpha (kernels/lattice.cl LAT_KINK_DECL).  Pixel centres at
        integer coordinates."""
        kinked = ("zero-order", "first-order")
        rays = []
        c, s = self.forward.centre, self.scale

        def ray(ox, oy, alpha, source: bool):
            ca, sa = np.cos(alpha), np.sin(alpha)

            def kink(qx, qy, sx, sy):
                if source:
                    x, y = sx - ox, sy - oy
                else:                           # the undistorted position of the output pixel
                    x, y = c[0] + (qx - c[0]) / s - ox, c[1] + (qy - c[1]) / s - oy
                return x * sa - y * ca, x * ca + y * sa
            return kink
        fg = getattr(self.forward, "gain", None)
        if mask & 1 and fg is not None and fg.kind in kinked:
            rays.append(ray(*self.forward.centre, fg.params["alpha"], True))
        ig = getattr(self.inverse, "gain", None) if isinstance(self.inverse, BrownModel) else None
        if mask & 2 and ig is not None and ig.kind in kinked:
            rays.append(ray(*self.inverse.centre, ig.params["alpha"], False))
        return rays

    def _twin_max_error(self, refine: int):
        """Worst-case distance (source pixels) between the float64 twin of the
        kernel that the current extra options and ``refine`` build, and the
        exact inverse, on a subset of the check pixels (PRESCREEN_PIXELS; inf
        where the twin is not finite).  The twin: the closed form and
        ``refine`` Newton steps (inverse.refine_newton) at each pixel, or with
        -DLATTICE_FULL at the lattice points and interpolated as the kernel
        does (reference.lattice_maps).  None where there is none: an OpenCV
        calibration's per-pixel kernel (exact), or a lattice that does not
        fit the frame."""
        stride = _check_stride(self.size)
        opts = self._defines()
        full = opts.get("LATTICE_FULL", "0") != "0"
        if self.opencv is not None:
            if not full:
                return None
            rx, ry, ok = _reference_opencv(self.opencv, self.size, stride)
            source_at = self.opencv.distort
        else:
            rx, ry, ok = _reference(self.forward, self.inverse, self.size, self.scale, stride)
            c, s = self.forward.centre, self.scale

            def source_at(qx, qy):
                px, py = c[0] + (qx - c[0]) / s, c[1] + (qy - c[1]) / s
                x, y = self.inverse.apply(px, py)
                return refine_newton(self.forward, px, py, x, y, refine)
        h, w = rx.shape
        k = max(1, int(np.sqrt(rx.size / PRESCREEN_PIXELS)))
        iy = np.unique(np.r_[np.arange(0, h, k), h - 1])
        ix = np.unique(np.r_[np.arange(0, w, k), w - 1])
        with np.errstate(all="ignore"):
            if full:
                if self.size[0] < self.pixels_per_item:
                    return None
                rows = int(opts.get("LATTICE_ROWS", 1))
                kinks = (self._kink_rays(int(opts.get("KINK_RAYS", 0)))
                         if rows > 1 and self.opencv is None else ())
                # only the output rows checked (and the lattice rows they need)
                mx, my = lattice_maps(source_at, self.size, self.pixels_per_item,
                                      points=int(opts.get("LATTICE_POINTS", 16)),
                                      rows=rows, quad=opts.get("LATTICE_QUAD", "0") != "0",
                                      out_rows=iy * stride, kinks=kinks)
                mx = mx[:, ::stride][:, ix]
                my = my[:, ::stride][:, ix]
            else:
                qx = (np.arange(w) * stride).astype(np.float64)[ix]
                qy = (np.arange(h) * stride).astype(np.float64)[iy]
                mx, my = source_at(*np.meshgrid(qx, qy))
            e = np.hypot(mx - rx[np.ix_(iy, ix)], my - ry[np.ix_(iy, ix)])
        e = e[ok[np.ix_(iy, ix)]]
        if e.size == 0:
            return None
        return float(np.where(np.isfinite(e), e, np.inf).max())

    def _checked_errors(self, mx, my):
        """``(e, ok, stride)``: the distance (px) of maps' positions from the exact
        float64 inverse on the check pixels (every ``stride``-th row and column), and
        where that inverse exists."""
        stride = _check_stride(self.size)
        if self.opencv is not None:
            rx, ry, ok = _reference_opencv(self.opencv, self.size, stride)
        else:
            rx, ry, ok = _reference(self.forward, self.inverse, self.size, self.scale, stride)
        with np.errstate(invalid="ignore", over="ignore"):   # non-finite maps: an infinite error
            e = np.hypot(mx[::stride, ::stride].astype(np.float64) - rx,
                         my[::stride, ::stride].astype(np.float64) - ry)
        return e, ok, stride

    def _measure(self, program, refine: int) -> dict:
        """Kernel source positions of ``program`` vs the exact float64 inverse."""
        e, ok, stride = self._checked_errors(*self._run_maps(self._cl.Kernel(program, "maps")))
        e = e[ok]
        if e.size == 0:
            raise CalibrationError("the forward model cannot be inverted anywhere on the output frame")
        return {"rms_px": float(np.sqrt(np.mean(e * e))), "max_px": float(e.max()),
                "pixels": int(e.size), "stride": stride, "refine": int(refine),
                "unconverged": int(ok.size - np.count_nonzero(ok))}

    @property
    def mapping_error(self) -> dict:
        """Worst-case / RMS error of the kernel's source positions (see the class doc)."""
        if self._mapping_error is None:
            err = self._measure(self._maps_program, self.refine)
            with self._lock:
                self._mapping_error = err
        return dict(self._mapping_error)

    # ----------------------------------------------------------------- call
    def _run_maps(self, knl, lock: bool = True):
        """The maps ``knl`` computes; ``lock=False`` where the caller holds the
        engine's lock or no other thread can reach the engine yet (a build)."""
        cl = self._cl
        w, h = self.size
        mf = cl.mem_flags
        map_x = np.empty((h, w), np.float32)
        map_y = np.empty((h, w), np.float32)
        mx_g = self._buffer(mf.WRITE_ONLY, map_x.nbytes)
        try:
            my_g = self._buffer(mf.WRITE_ONLY, map_y.nbytes)
        except OpenCLError:
            mx_g.release()
            raise
        try:
            with self._lock if lock else contextlib.nullcontext():
                knl.set_args(mx_g, my_g, np.int32(w), np.int32(h))
                cl.enqueue_nd_range_kernel(self.queue, knl, *self._launch_size(knl))
                cl.enqueue_copy(self.queue, map_x, mx_g)
                cl.enqueue_copy(self.queue, map_y, my_g)
                self.queue.finish()
        except cl.Error as e:
            if self._exhausted(e):
                raise self._cl_failure(e, map_x.nbytes) from None
            raise
        finally:
            mx_g.release()
            my_g.release()
        return map_x, map_y

    def _launch_size(self, knl=None):
        """(global, local) sizes: PPW pixels per work item, rounded up to whole
        work-groups (the kernel clamps, so extra items redo edge pixels).
        ``knl``: the kernel to launch (GPUs size the work-group from it; by
        default the undistort kernel)."""
        rows = self._rows_per_item()        # the current build options' rows per item
        if self._cpu:
            key = (self.size, self.pixels_per_item, LOCAL_SIZE, rows)
        elif knl is None or knl is self._knl:
            knl, key = self._knl, ("undistort", self.size, self.pixels_per_item, rows)
        else:
            return self._compute_launch_size(knl)     # maps kernels: rare, sized each time
        cached = self._launches.get(key)
        if cached is None:
            cached = self._launches[key] = self._compute_launch_size(knl)
        return cached

    def _defines(self) -> dict:
        """The current extra build options' macros, ``{"LATTICE_ROWS": "4", ...}``
        (``-DNAME`` alone: "1")."""
        return dict((o[2:] + "=1").split("=")[:2] for o in self._extra_options
                    if o.startswith("-D"))

    def _rows_per_item(self) -> int:
        """Rows per work item of the current build options (-DLATTICE_ROWS times
        -DLATTICE_BLOCKS), else 1."""
        d = self._defines()
        rows, blocks = int(d.get("LATTICE_ROWS", 1)), int(d.get("LATTICE_BLOCKS", 1))
        return rows * blocks if rows > 1 else 1

    def _compute_launch_size(self, knl=None):
        w, h = self.size
        h = -(-h // self._rows_per_item())          # work items along y
        lx, ly = LOCAL_SIZE
        ppw = self.pixels_per_item
        gx = (w + ppw - 1) // ppw
        if self._cpu:
            # the widest work-group up to twice LOCAL_SIZE's that pads the row
            # least (1920 px at 64 per item: 30 items, one group of 30, not 32)
            lx = min(range(1, min(2 * lx, gx) + 1), key=lambda n: (-(-gx // n) * n - gx, -n))
            # as many rows of pixels per work-group with several rows per item (each
            # work-group one unit the pthread device hands out)
            ly = min(max(1, ly // self._rows_per_item()), h)
        else:
            # from the device and the kernel: SIMD-wide rows, as many as fit
            cl = self._cl
            info = cl.kernel_work_group_info
            multiple = knl.get_work_group_info(info.PREFERRED_WORK_GROUP_SIZE_MULTIPLE,
                                               self.device)
            max_items = min(int(self.device.max_work_group_size),
                            knl.get_work_group_info(info.WORK_GROUP_SIZE, self.device))
            lx, ly = gpu_local_size(gx, h, multiple, max_items)
        return ((gx + lx - 1) // lx * lx, (h + ly - 1) // ly * ly), (lx, ly)

    def maps(self):
        """``(map_x, map_y)``: float32 HxW source positions, exactly those the
        undistort kernel samples (the same OpenCL function computes them).
        Usable with ``cv2.remap``.  Allocates temporary device buffers."""
        return self._run_maps(self._maps_knl)

    @property
    def shape(self) -> tuple:
        """The image shape this engine takes: ``(H, W)`` or ``(H, W, C)``;
        None while the channel count is left to the first image."""
        if self.channels is None:
            return None
        return self.plan.shape

    def _check_image(self, image) -> np.ndarray:
        return self.plan.check_image(image)

    def _alloc(self):
        """The engine's device buffers, one frame in and one out (the copy path): once."""
        cl = self._cl
        mf = cl.mem_flags
        w, h = self.size
        nbytes = w * h * self.channels * self.dtype.itemsize
        flags_in, flags_out = mf.READ_ONLY, mf.WRITE_ONLY
        src_g = self._buffer(flags_in, nbytes)
        try:
            dst_g = self._buffer(flags_out, nbytes)
        except OpenCLError:
            src_g.release()   # not held until the error is collected
            raise
        self._set_args(src_g, dst_g)
        self._buffers = (src_g, dst_g)
        self._buffer_bytes = 2 * nbytes

    def __call__(self, image, out=None):
        """Undistort ``image`` (HxW / HxWx1 for one channel, HxWxC otherwise,
        of this engine's dtype and the calibration's size).  Non-contiguous and
        read-only arrays are fine.  Returns a new array of the input's shape,
        or writes ``out`` (same shape and dtype, writeable) and returns it.

        Called again with an ``image`` and an ``out`` whose memory an earlier
        call with ``out`` used (the same address, shape, strides, dtype and write
        flags: a stream decoded into one array, or a few in turn, and corrected
        into another), the call only launches the kernel (REUSE_FRAME_BUFFERS,
        FRAME_BUFFER_ARRAYS); the engine then holds a reference to those arrays
        until they are the oldest of more than FRAME_BUFFER_ARRAYS, or a call
        without ``out``."""
        fast = self._fast
        if fast is not None and type(image) is np.ndarray and type(out) is np.ndarray:
            cl = self._cl
            with self._lock:
                s = d = None
                if self._fast is fast and out.flags.writeable:
                    ki = fast.key(fast.src, image)
                    s = fast.src.get(ki)
                    if s is not None:
                        ko = fast.key(fast.dst, out)
                        d = fast.dst.get(ko)
                if d is not None and (s[2] <= d[1] or d[2] <= s[1]):     # not overlapping
                    try:
                        if fast.args != (ki, ko):
                            self._set_args(s[0], d[0])
                            fast.args = (ki, ko)
                        self.last_event = ev = cl.enqueue_nd_range_kernel(
                            self.queue, self._knl, *fast.launch)
                        ev.wait()
                    except cl.Error as e:
                        if self._exhausted(e):
                            raise self._cl_failure(e, self._frame_bytes()) from None
                        raise
                    return out
        if self._knl is None:
            with self._lock:
                if self._knl is None:
                    self._fix_format(image)
        image = self._check_image(image)
        if out is not None:
            if not isinstance(out, np.ndarray) or out.dtype != self.dtype or out.shape != image.shape:
                raise ImageError(f"out: expected {self.dtype.name} {tuple(image.shape)}, got "
                                 + (f"{out.dtype.name} {tuple(out.shape)}" if isinstance(out, np.ndarray)
                                    else type(out).__name__))
            if out.__array_interface__["data"][1]:          # (address, read-only)
                raise ImageError("out: expected a writeable array, got a read-only one")
        caller_out = out is not None
        if not caller_out:
            out = aligned_empty(image.shape, self.dtype) if self.zero_copy else \
                np.empty(image.shape, self.dtype)
        cl = self._cl
        with self._lock:
            if not self.zero_copy and self._buffers is None:
                self._alloc()
            try:
                if self.zero_copy:
                    self._enqueue_in_place(image, out, keep=caller_out)
                else:
                    self._enqueue(image, out)
            except cl.Error as e:
                # a device that allocates lazily fails here, at the first use of a buffer
                if self._exhausted(e):
                    raise self._cl_failure(e, self._frame_bytes()) from None
                raise
        return out

    def _set_args(self, src_g, dst_g) -> None:
        """The frame buffers (the scalar arguments are set once, in __init__:
        set_args costs about 0.15 ms a call on PoCL, two set_arg calls a few
        microseconds)."""
        self._knl.set_arg(0, src_g)
        self._knl.set_arg(1, dst_g)

    def _wrap(self, flags, array):
        """A USE_HOST_PTR buffer over ``array`` (C-contiguous): no device memory."""
        cl = self._cl
        try:
            return cl.Buffer(self.context, flags | cl.mem_flags.USE_HOST_PTR, hostbuf=array)
        except (cl.LogicError, cl.MemoryError, cl.RuntimeError) as e:
            raise self._cl_failure(e, array.nbytes) from None

    def _drop_fast(self) -> None:
        """Forget the steady-state call (under the lock, or before any call):
        its buffers released, its arrays no longer held."""
        fast, self._fast = self._fast, None
        if fast is not None:
            fast.release()

    def _enqueue_in_place(self, image, out, keep: bool = False) -> None:
        """Launch on the caller's arrays (under the lock; ``zero_copy``).

        With ``keep`` (``out`` is the caller's) on a direct-host device, where
        the kernel reads and writes the two arrays themselves, their buffers
        are kept for the next calls with the same memory (``_fast``,
        REUSE_FRAME_BUFFERS, FRAME_BUFFER_ARRAYS); any other call drops them all.

        Everything before the launch is on the frame's critical path (measured
        0.1-0.25 ms a call with the checks written as separate NumPy calls, at
        1280x960 beside cv2.remap): one ``__array_interface__`` per array gives
        its address and whether it is C-contiguous (strides None)."""
        cl = self._cl
        mf = cl.mem_flags
        launch = self._image_launch
        gsize, lsize = launch if launch is not None else self._launch_size()
        q = self.queue
        src = image
        si = src.__array_interface__
        if si["strides"] is not None or si["data"][0] % _FRAME_ALIGN:
            # not C-contiguous, or not aligned for the whole-pixel loads (RGBA: up to 16 bytes)
            src = _copy_aligned(src)
            si = src.__array_interface__
        # the same for the output, which must not overlap the input either (the
        # kernel reads while it writes); both are C-contiguous here, so their
        # byte ranges tell
        oi = out.__array_interface__
        s0, o0 = si["data"][0], oi["data"][0]
        target = out if (oi["strides"] is None and o0 % _FRAME_ALIGN == 0
                         and (o0 >= s0 + src.nbytes or s0 >= o0 + out.nbytes)) else \
            aligned_empty(image.shape, self.dtype)
        keep = bool(keep and REUSE_FRAME_BUFFERS and self.direct_host and src is image
                    and target is out)
        fast = self._fast
        if not keep or (fast is not None and fast.launch != (gsize, lsize)):
            self._drop_fast()
            fast = None
        ki, ko = (_memory_key(si), _memory_key(oi)) if keep else (None, None)
        s_hit = fast.src.get(ki) if fast is not None else None
        d_hit = fast.dst.get(ko) if fast is not None else None
        src_g = s_hit[0] if s_hit is not None else self._wrap(mf.READ_ONLY, src)
        try:
            dst_g = d_hit[0] if d_hit is not None else self._wrap(mf.WRITE_ONLY, target)
        except OpenCLError:
            if s_hit is None:
                src_g.release()
            raise
        if fast is not None:
            fast.args = None                 # set below
        kept = False
        try:
            self._set_args(src_g, dst_g)
            self.last_event = cl.enqueue_nd_range_kernel(q, self._knl, gsize, lsize)
            if self.direct_host:
                # the kernel wrote ``target`` itself (SKIP_MAP_ON_POCL_CPU)
                self.last_event.wait()
            else:
                # not blocking: the kernel, the map and the unmap are waited for once
                # (measured 0.1 ms less a call than a blocking map on PoCL)
                m, map_ev = cl.enqueue_map_buffer(q, dst_g, cl.map_flags.READ, 0, target.shape,
                                                  self.dtype, wait_for=[self.last_event],
                                                  is_blocking=False)
                try:
                    if m.__array_interface__["data"][0] != (target.__array_interface__["data"][0]
                                                            if target is not out else o0):
                        map_ev.wait()
                        np.copyto(target, m)         # a runtime that kept its own copy
                finally:
                    m.base.release(q)
                q.finish()
            if keep:
                if fast is None:
                    self._fast = fast = _Frames((gsize, lsize))
                fast.add(fast.src, ki, src_g, s0, s0 + src.nbytes, src)
                fast.add(fast.dst, ko, dst_g, o0, o0 + out.nbytes, out)
                fast.args = (ki, ko)
                kept = True
        finally:
            if not kept:
                if s_hit is None:
                    src_g.release()
                if d_hit is None:
                    dst_g.release()
        if target is not out:
            np.copyto(out, target)

    def _enqueue(self, image, out) -> None:
        """Copy in, launch, copy out (under the lock, buffers allocated)."""
        cl = self._cl
        gsize, lsize = self._launch_size()
        src_g, dst_g = self._buffers
        q = self.queue
        cl.enqueue_copy(q, src_g, np.ascontiguousarray(image))
        self.last_event = cl.enqueue_nd_range_kernel(q, self._knl, gsize, lsize)
        if out.flags.c_contiguous:
            cl.enqueue_copy(q, out, dst_g)
        else:
            tmp = np.empty(image.shape, self.dtype)
            cl.enqueue_copy(q, tmp, dst_g)
            np.copyto(out, tmp)
        q.finish()

    # ----------------------------------------------------------------- info
    @property
    def newton_lattice(self) -> bool:
        """Whether the kernel runs its Newton steps (and an inverse's angular
        gain) on the lattice (16 points per 64-pixel work item, the correction
        interpolated; kernels/lattice.cl), rather than at every pixel: Brown
        calibrations with refine > 0 or a gain on CPU frames at least
        LATTICE_MIN_WIDTH wide, as the program's ``features`` report it.
        ``mapping_error`` measures the kernel either way."""
        return self.pixels_per_item == 64 and self.opencv is None and "lattice" in self.features

    @property
    def features(self) -> list:
        """The optional kernel paths this engine's program compiled (names of
        ``source.FEATURES``, e.g. ``row_windows``, ``wide_sampler``,
        ``lattice``), as its ``features`` kernel reports them: what the
        compiler of this device built, not what the host asked for."""
        if self._features is None:
            if self._program is None:    # the format not known yet: the maps program's
                return self._maps_features()
            self._features = program_features(self.queue, self._program)
        return list(self._features)

    def info(self) -> dict:
        """A summary for logs and ``unbend info``."""
        return {
            "device": self.device.name.strip(),
            "platform": self.device.platform.name.strip(),
            "image_size": list(self.size),
            "channels": self.channels,
            "dtype": self.dtype.name if self.dtype is not None else None,
            "model": self.plan.model_kind,
            "framing": self.framing,
            "scale": self.scale,
            "border": self.border,
            "border_value": self.border_value,
            "interpolation": self.interpolation,
            "refine": self.refine,
            "inverse_model": _inverse_name(self.inverse),
            "mapping_error": self.mapping_error,
            "zero_copy": self.zero_copy,
            "direct_host": self.direct_host,
            "vector_width": self.vector_width,
            "pixels_per_item": self.pixels_per_item,
            "newton_lattice": self.newton_lattice,
            "portable": self.portable,
            "addons": sorted(ADDONS) if self.addons else [],
            "features": self.features,
            "window_share": self.window_share,
            "block_skip_share": self.block_skip_share,
            "memory_bytes": int(getattr(self, "_buffer_bytes", 0)),
        }

    def __repr__(self) -> str:
        w, h = self.size
        dt = self.dtype.name if self.dtype is not None else None
        return (f"Undistorter({w}x{h}, channels={self.channels}, dtype={dt}, "
                f"framing={self.framing!r}, refine={self.refine}, device={self.device.name.strip()!r})")

"""OpenCL platform and device selection: the only module that touches them.

Everything else receives a context and a queue from here (gputools ``config``
style).  Selection is lazy: nothing is queried until the first engine (or
``list_devices``) asks.

A device is named by ``device=`` (every public entry point accepts it) or,
when that is ``None``, by the ``PYOPENCL_CTX`` environment variable, with
pyopencl's syntax.  Accepted forms:

* ``"0:1"`` -- platform index 0, device index 1; ``"0"`` -- platform 0, its
  default device;
* a case-insensitive substring of a platform or device name: ``"pocl"``,
  ``"nvidia"``, ``"pthread"``; ``"portable:pthread"`` matches the platform
  then the device (indices and substrings can be mixed);
* a ``pyopencl.Device``, ``pyopencl.Context`` or ``pyopencl.CommandQueue``.

Default choice: a GPU if any platform has one, else the first CPU device,
else the first device of any type.
"""
from __future__ import annotations

import os
import threading
from typing import Any

from ..errors import NoPlatformError, OpenCLError

__all__ = [
    "INSTALL_HINT",
    "import_cl",
    "list_devices",
    "select_device",
    "get_context",
    "get_queue",
    "resolve",
    "describe_device",
    "shares_host_memory",
    "lower_runtime_priority",
]

INSTALL_HINT = (
    "install an OpenCL platform: `pip install \"unbend[pocl]\"` (or "
    "`pip install pocl-binary-distribution`) for a CPU implementation, or a system ICD "
    "such as Debian's pocl-opencl-icd or the NVIDIA driver")

_lock = threading.RLock()
_contexts: dict = {}   # device int_ptr -> Context
#: platform int_ptr -> native ids of the threads that appeared while its devices were first
#: listed (the runtime's workers: PoCL's pthread driver starts one per core there); Linux only
_runtime_threads: dict = {}


def import_cl():
    """Import pyopencl or raise :class:`NoPlatformError` saying how to install it."""
    try:
        import pyopencl as cl  # noqa: F401
    except ImportError as e:  # pragma: no cover - exercised only without pyopencl
        raise NoPlatformError(f"pyopencl cannot be imported ({e}); install it with "
                              f"`pip install pyopencl`, and {INSTALL_HINT}") from None
    return cl


def _platforms():
    cl = import_cl()
    try:
        plats = cl.get_platforms()
    except cl.Error as e:
        raise NoPlatformError(f"no OpenCL platform found ({e}); {INSTALL_HINT}") from None
    if not plats:
        raise NoPlatformError(f"no OpenCL platform found; {INSTALL_HINT}")
    return plats


def _task_ids():
    """Native ids of this process' threads (Linux ``/proc``), or None elsewhere."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except (OSError, ValueError):
        return None


def _devices(platform):
    """Devices of ``platform``; an empty list when it has none or cannot list them.

    The first listing of a platform initialises its devices; the threads that
    appear meanwhile are remembered as the runtime's workers (see
    :func:`lower_runtime_priority`)."""
    cl = import_cl()
    key = getattr(platform, "int_ptr", id(platform))
    with _lock:
        first = key not in _runtime_threads
        before = _task_ids() if first else None
        try:
            return list(platform.get_devices())
        except cl.Error:
            return []
        finally:
            if first:
                after = _task_ids()
                _runtime_threads[key] = (
                    frozenset(after - before) if before is not None and after is not None
                    else frozenset())


def _pick(items, spec: str, what: str, names):
    """``items[int(spec)]`` or the first whose name contains ``spec``."""
    s = spec.strip()
    if s.isdigit():
        i = int(s)
        if i >= len(items):
            raise OpenCLError(f"{what} index {i} out of range: there are {len(items)} "
                              f"({', '.join(names) or 'none'})")
        return items[i]
    low = s.lower()
    for item, name in zip(items, names):
        if low in name.lower():
            return item
    return None


def _default_in(devices):
    cl = import_cl()
    for want in (cl.device_type.GPU, cl.device_type.CPU):
        for d in devices:
            if d.type & want:
                return d
    return devices[0] if devices else None


def _from_string(spec: str):
    """Resolve a device spec string (module docstring) to a Device."""
    plats = _platforms()
    pnames = [p.name for p in plats]
    spec = spec.strip()
    if ":" in spec:
        pspec, dspec = spec.split(":", 1)
        plat = _pick(plats, pspec, "platform", pnames)
        if plat is None:
            raise OpenCLError(f"no OpenCL platform matches {pspec!r} (platforms: {', '.join(pnames)})")
        devs = _devices(plat)
        if not devs:
            raise OpenCLError(f"OpenCL platform {plat.name!r} has no usable device")
        if not dspec.strip():
            return _default_in(devs)
        dev = _pick(devs, dspec, f"device (platform {plat.name!r})", [d.name for d in devs])
        if dev is None:
            raise OpenCLError(f"no device of platform {plat.name!r} matches {dspec!r} "
                              f"(devices: {', '.join(d.name for d in devs)})")
        return dev
    if spec.isdigit():
        plat = _pick(plats, spec, "platform", pnames)
        devs = _devices(plat)
        if not devs:
            raise OpenCLError(f"OpenCL platform {plat.name!r} has no usable device")
        return _default_in(devs)
    low = spec.lower()
    for p in plats:  # a platform name first ...
        if low in p.name.lower() or low in (p.vendor or "").lower():
            devs = _devices(p)
            if not devs:
                raise OpenCLError(f"OpenCL platform {p.name!r} has no usable device")
            return _default_in(devs)
    for p in plats:  # ... then a device name
        for d in _devices(p):
            if low in d.name.lower():
                return d
    alld = [f"{p.name}: {d.name}" for p in plats for d in _devices(p)]
    raise OpenCLError(f"no OpenCL platform or device matches {spec!r} "
                      f"(available: {'; '.join(alld) or 'none'})")


def select_device(device: Any = None):
    """The ``pyopencl.Device`` named by ``device`` (module docstring).

    ``None`` -> ``PYOPENCL_CTX`` if set, else the default choice.  Raises
    :class:`NoPlatformError` when no platform is installed and
    :class:`OpenCLError` when the named one does not exist or has no device.
    """
    cl = import_cl()
    if isinstance(device, cl.Device):
        return device
    if isinstance(device, cl.CommandQueue):
        return device.device
    if isinstance(device, cl.Context):
        return device.devices[0]
    if device is None:
        env = os.environ.get("PYOPENCL_CTX", "").strip()
        if env:
            return _from_string(env)
        plats = _platforms()
        all_devs = []
        empty = []
        for p in plats:
            devs = _devices(p)
            if not devs:
                empty.append(p.name)
            all_devs.extend(devs)
        if not all_devs:
            raise OpenCLError("no usable OpenCL device: platform(s) "
                              f"{', '.join(repr(n) for n in empty)} have no device; {INSTALL_HINT}")
        return _default_in(all_devs)
    if isinstance(device, str):
        return _from_string(device)
    raise OpenCLError(f"device: expected None, a string like '0:0' or 'pocl', or a pyopencl "
                      f"Device/Context/CommandQueue, got {type(device).__name__}")


def get_context(device: Any = None):
    """A shared ``pyopencl.Context`` for the device (one per device, cached),
    or the given context itself."""
    cl = import_cl()
    if isinstance(device, cl.Context):
        return device
    if isinstance(device, cl.CommandQueue):
        return device.context
    dev = select_device(device)
    with _lock:
        ctx = _contexts.get(dev.int_ptr)
        if ctx is None:
            try:
                ctx = cl.Context([dev])
            except cl.Error as e:
                raise OpenCLError(f"cannot create an OpenCL context on {dev.name!r}: {e}") from None
            _contexts[dev.int_ptr] = ctx
        return ctx


def get_queue(device: Any = None, profiling: bool = False):
    """A new in-order command queue (or the given queue itself).

    ``profiling=True`` enables event profiling (kernel timings).
    """
    cl = import_cl()
    if isinstance(device, cl.CommandQueue):
        return device
    ctx = get_context(device)
    props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
    try:
        return cl.CommandQueue(ctx, ctx.devices[0], properties=props)
    except cl.Error as e:
        raise OpenCLError(f"cannot create a command queue on {ctx.devices[0].name!r}: {e}") from None


def resolve(device: Any = None, profiling: bool = False):
    """``(context, queue)`` for ``device``."""
    q = get_queue(device, profiling)
    return q.context, q


def shares_host_memory(device) -> bool:
    """True for devices that work in host memory (CPU devices, integrated GPUs)."""
    cl = import_cl()
    if device.type & cl.device_type.CPU:
        return True
    try:
        return bool(device.host_unified_memory)
    except cl.Error:  # pragma: no cover - removed in some OpenCL 3 drivers
        return False


def is_pocl(device) -> bool:
    """Whether ``device`` belongs to PoCL (the platform "Portable Computing Language")."""
    cl = import_cl()
    try:
        return "portable computing language" in device.platform.name.lower()
    except cl.Error:  # pragma: no cover - a platform that cannot say its name
        return False


def describe_device(device) -> dict:
    """Facts about one device (the rows of :func:`list_devices`)."""
    cl = import_cl()

    def get(fn, default=None):
        try:
            return fn()
        except (cl.Error, AttributeError):
            return default

    return {
        "platform": get(lambda: device.platform.name),
        "device": get(lambda: device.name.strip()),
        "type": cl.device_type.to_string(device.type),
        "version": get(lambda: device.version),
        "driver": get(lambda: device.driver_version),
        "compute_units": get(lambda: int(device.max_compute_units)),
        "global_mem_bytes": get(lambda: int(device.global_mem_size)),
        "max_alloc_bytes": get(lambda: int(device.max_mem_alloc_size)),
        "max_image_size": get(lambda: [int(device.image2d_max_width),
                                       int(device.image2d_max_height)]),
        "host_unified_memory": get(lambda: shares_host_memory(device)),
    }


def list_devices() -> list[dict]:
    """Every device of every platform, with indices ``"platform:device"``
    usable as ``device=``.  A platform without a usable device is listed with
    ``device: None`` and an ``error``.  Raises :class:`NoPlatformError` when
    no platform is installed."""
    out = []
    for pi, p in enumerate(_platforms()):
        devs = _devices(p)
        if not devs:
            out.append({"index": f"{pi}", "platform": p.name, "device": None,
                        "error": "no usable device"})
            continue
        for di, d in enumerate(devs):
            row = {"index": f"{pi}:{di}"}
            row.update(describe_device(d))
            out.append(row)
    return out


def lower_runtime_priority(device, nice: int = 19) -> int:
    """Lower the CPU scheduling priority of the OpenCL runtime's worker threads
    for ``device`` (a CPU device, e.g. PoCL's pthread driver) to ``nice``.

    For pipelines whose pace is set by other threads, such as a video encoder:
    the kernels then run in the cycles those threads leave idle instead of
    preempting them.  Returns the number of worker threads at ``nice`` (or
    lower priority still) afterwards: 0 for devices other than CPUs, off
    Linux, or when this module did not see the platform initialise (a device
    listed before unbend first listed it).  A priority is only ever lowered;
    an unprivileged process cannot raise it again, so it holds for every
    later kernel on that platform in this process.
    """
    if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
        raise ValueError(f"nice: expected an integer from 0 to 19, got {nice!r}")
    cl = import_cl()
    dev = select_device(device)
    if not dev.type & cl.device_type.CPU or not hasattr(os, "setpriority"):
        return 0
    with _lock:
        tids = _runtime_threads.get(dev.platform.int_ptr, frozenset())
    alive = _task_ids() or set()
    lowered = 0
    for tid in sorted(tids & alive):
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) < nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            lowered += 1
        except OSError:   # the thread ended meanwhile, or a policy forbids it
            pass
    return lowered

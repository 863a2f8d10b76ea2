"""``unbend info``: the OpenCL platforms and devices found."""
from __future__ import annotations

from ._common import print_json


def add_parser(sub, verb):
    p = sub.add_parser(verb, help="list OpenCL platforms and devices",
                       description="List the OpenCL platforms and devices unbend can use.")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--no-kernels", action="store_true",
                   help="do not build the kernel on each device to show which optional paths "
                        "its compiler built")
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import __version__
    from ..host.context import list_devices

    devices = list_devices()
    if not args.no_kernels:
        from ..host.engine import kernel_paths

        for d in devices:
            if d.get("device"):
                try:
                    d["kernel"] = kernel_paths(d["index"])
                except Exception as e:  # noqa: BLE001 - a device whose build fails is still listed
                    d["kernel"] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0]}"}
    from ..host import autocache

    where = autocache.cache_dir()
    cache = {"dir": None if where is None else str(where), "enabled": autocache.enabled()}
    if args.json:
        print_json({"unbend": __version__, "devices": devices, "auto_cache": cache})
        return 0
    print(f"unbend {__version__}")
    if cache["dir"] is None:
        print("  refine='auto' choices: not cached (no home directory; set UNBEND_CACHE_DIR)")
    else:
        print(f"  refine='auto' choices cached in {cache['dir']}"
              + ("" if cache["enabled"] else " (off: UNBEND_NO_CACHE)"))
    for d in devices:
        if not d.get("device"):   # a platform that lists no usable device
            print(f"  [{d['index']}] {d['platform']}: {d.get('error') or 'no usable device'} "
                  f"(its driver found no device; check the driver installation)")
            continue
        print(f"  [{d['index']}] {d['platform']} / {d['device']} ({d['type']}, {d['version']}, "
              f"{d['compute_units']} CUs, {d['global_mem_bytes'] // 2**20} MiB)")
        k = d.get("kernel")
        if k and "error" in k:
            print(f"      kernel: build failed: {k['error']}")
        elif k:
            print(f"      kernel paths ({k['format']}; add-ons: {', '.join(k['addons']) or 'none'}): "
                  f"{', '.join(k['features']) or 'portable core only'}")
    return 0

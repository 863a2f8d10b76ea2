"""Shared fixtures: the OpenCL devices to run on.

Every test that takes the ``device`` fixture runs once per available OpenCL
device (``"platform:device"`` index strings, as ``device=`` accepts).  With no
platform at all, or no usable device, those tests are skipped with the reason
(the install hint of :class:`unbend.errors.NoPlatformError`).  Set
``UNBEND_TEST_DEVICES`` to a comma-separated list of device specs to restrict
the run (e.g. ``UNBEND_TEST_DEVICES=0:0``).
"""
from __future__ import annotations

import os

import pytest

# refine='auto''s disk cache (unbend.host.autocache) is off for the suite: tests that
# reset the in-process choices expect them made afresh, and nothing is written to the
# user's cache directory; tests/test_autocache.py turns it on in a temporary directory
os.environ["UNBEND_NO_CACHE"] = "1"


def _available_devices():
    """``([(index, label), ...], reason_if_none)``."""
    try:
        from unbend.host.context import list_devices
        rows = list_devices()
    except Exception as e:  # NoPlatformError, or pyopencl missing / broken
        return [], f"no OpenCL device: {e}"
    devs = [(r["index"], f"{r['index']}-{r['device']}") for r in rows if r.get("device")]
    want = os.environ.get("UNBEND_TEST_DEVICES", "").strip()
    if want:
        keep = {w.strip() for w in want.split(",") if w.strip()}
        devs = [d for d in devs if d[0] in keep]
    if not devs:
        return [], "no usable OpenCL device (platforms without devices: " + \
            ", ".join(r["platform"] for r in rows if not r.get("device")) + ")"
    return devs, ""


_DEVICES, _NO_DEVICE_REASON = _available_devices()


def _param_ids(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-:_." else "_" for ch in label)[:40]


@pytest.fixture(scope="session",
                params=[d[0] for d in _DEVICES] or [None],
                ids=[_param_ids(d[1]) for d in _DEVICES] or ["no-device"])
def device(request):
    """A device spec string (``"0:0"``); skips when there is no OpenCL device."""
    if request.param is None:
        pytest.skip(_NO_DEVICE_REASON)
    return request.param


@pytest.fixture(scope="session")
def cl_context(device):
    """The shared ``pyopencl.Context`` of ``device``."""
    from unbend.host.context import get_context

    return get_context(device)

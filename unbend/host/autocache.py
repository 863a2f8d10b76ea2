"""The disk cache of ``refine="auto"``'s choices, shared by processes.

``refine="auto"`` fits higher-order inverses, builds and measures candidate
programs: seconds for a wide lens or a fisheye (more on a cold compiler cache),
on every start of a process.  Its outcome -- the closed-form inverse taken, the
Newton steps, the lattice layout's build options and the measured mapping
error -- is a small JSON file here, one per device, calibration, frame size and
framing.  The next process that builds the same engine reads it and builds the
one program it names; the entry is taken only where that program's maps are those
the stored error was measured on (their SHA-256) and its worst pixel lies as far
from the exact float64 inverse as stored (OpenCV calibrations, whose reference
needs no Newton inverse: the whole measure again), else the choice is made afresh
and the entry replaced.

Where: ``$UNBEND_CACHE_DIR``, else ``$XDG_CACHE_HOME/unbend``, else
``~/.cache/unbend`` (beside the OpenCL compilers' own caches,
``~/.cache/pyopencl`` and ``~/.cache/pocl``).  ``UNBEND_NO_CACHE=1`` turns it
off.  Deleting the directory is always safe.

What is read is validated as a calibration file is
(:func:`unbend.calib.calfile.calibration_from_dict`: finite numbers only), and
build options are taken only from the engine's own list of candidates, never as
text from the file.  A file that cannot be read or written is ignored (logged
at debug level): the cache never makes an engine fail.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from importlib import resources
from pathlib import Path

__all__ = ["cache_dir", "enabled", "code_digest", "entry_path", "load", "store"]

log = logging.getLogger("unbend.cache")

#: the version of an entry's layout (a new layout ignores older entries)
ENTRY_FORMAT = "unbend-auto-choice/1"
#: at most this many entries are kept: past it, a write removes the oldest (by their
#: modification time) down to KEEP_ENTRIES
MAX_ENTRIES = 512
KEEP_ENTRIES = 384
#: an entry is a few kB; a larger file is not one
MAX_ENTRY_BYTES = 1 << 20

_lock = threading.Lock()
_digest: list = []


def enabled() -> bool:
    """Whether the cache is used: not with ``UNBEND_NO_CACHE`` set (and not ``0``),
    nor without a directory to keep it in."""
    return os.environ.get("UNBEND_NO_CACHE", "") in ("", "0") and cache_dir() is not None


def cache_dir() -> Path | None:
    """The directory of the entries (it need not exist yet); None where there is
    none to name (no ``UNBEND_CACHE_DIR`` or ``XDG_CACHE_HOME``, and no home
    directory): the cache is then off."""
    try:
        d = os.environ.get("UNBEND_CACHE_DIR", "").strip()
        if d:
            return Path(d).expanduser()
        xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
        root = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    except (RuntimeError, KeyError, OSError):      # no home directory to expand
        return None
    return root / "unbend"


def code_digest() -> str:
    """SHA-256 of every ``.py`` and ``.cl`` file of the installed package: an
    entry written by other code (an upgrade, an edit) is never read."""
    with _lock:
        if _digest:
            return _digest[0]
    h = hashlib.sha256()
    root = resources.files("unbend")
    stack = [root]
    files = []
    while stack:
        d = stack.pop()
        for p in d.iterdir():
            if p.is_dir():
                if p.name != "__pycache__":
                    stack.append(p)
            elif p.name.endswith((".py", ".cl")):
                files.append(p)
    for p in sorted(files, key=lambda p: str(p)):
        h.update(str(p.relative_to(root) if hasattr(p, "relative_to") else p.name).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    digest = h.hexdigest()
    with _lock:
        _digest[:] = [digest]
    return digest


def _canonical(key: dict) -> str:
    return json.dumps(key, sort_keys=True, separators=(",", ":"), allow_nan=False)


def entry_path(key: dict) -> Path:
    """The file of the entry for ``key`` (a JSON-able dict); the cache must have a
    directory (:func:`enabled`)."""
    name = hashlib.sha256(_canonical(key).encode()).hexdigest()[:40]
    d = cache_dir()
    if d is None:
        raise ValueError("no directory for the cache")
    return d / f"auto-{name}.json"


def load(key: dict):
    """The stored value for ``key`` (a dict), or None: no entry, the cache off,
    an unreadable file, or one whose key differs (a collision of the name)."""
    if not enabled():
        return None
    path = entry_path(key)
    try:
        if path.stat().st_size > MAX_ENTRY_BYTES:
            raise ValueError("larger than an entry")
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.debug("auto cache: %s: not read (%s)", path, e)
        return None
    if not isinstance(doc, dict) or doc.get("format") != ENTRY_FORMAT \
            or doc.get("key") != json.loads(_canonical(key)) or not isinstance(doc.get("value"), dict):
        log.debug("auto cache: %s: not an entry for this engine", path)
        return None
    return doc["value"]


def store(key: dict, value: dict) -> None:
    """Write the entry (atomically: a reader sees the old file or the new one)."""
    if not enabled():
        return
    from ..calib.calfile import atomic_write_text

    path = entry_path(key)
    try:
        text = json.dumps({"format": ENTRY_FORMAT, "key": json.loads(_canonical(key)),
                           "value": value}, indent=1, sort_keys=True, allow_nan=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text + "\n")
    except (OSError, ValueError, TypeError) as e:
        log.debug("auto cache: %s: not written (%s)", path, e)
        return
    _prune(path.parent)


def _prune(directory: Path) -> None:
    """Past MAX_ENTRIES entries, remove the oldest down to KEEP_ENTRIES (only this
    module's ``auto-*.json`` files; another process may remove them first)."""
    try:
        names = [p for p in directory.glob("auto-*.json") if p.is_file()]
        if len(names) <= MAX_ENTRIES:
            return
        aged = sorted(names, key=lambda p: p.stat().st_mtime)
    except OSError:
        return
    for p in aged[: len(aged) - KEEP_ENTRIES]:
        try:
            p.unlink()
        except OSError:
            pass

"""refine='auto''s disk cache (unbend.host.autocache): an entry is written once,
taken by a later engine only where its program measures the stored error, and an
entry that is damaged or names what the engine would not choose is ignored and
replaced."""
from __future__ import annotations

import json

import numpy as np
import pytest

from unbend.host import autocache
from unbend.host import engine as engine_mod
from unbend.host.engine import Undistorter
from unbend.workflows.bench_lenses import suite_calibration

SIZE = (640, 480)


@pytest.fixture
def disk(tmp_path, monkeypatch):
    """The cache on, in a fresh directory; the in-process choices forgotten."""
    monkeypatch.delenv("UNBEND_NO_CACHE", raising=False)
    monkeypatch.setenv("UNBEND_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(engine_mod, "_auto_cache", {})
    return tmp_path / "cache"


def _fresh(monkeypatch):
    """What a new process starts with: no choices in memory."""
    monkeypatch.setattr(engine_mod, "_auto_cache", {})


def _spy(monkeypatch):
    """Counts refine='auto''s own searches."""
    calls = []
    real = Undistorter._auto_refine
    real_direct = Undistorter._auto_direct_lattice

    def refine(self, *a, **k):
        calls.append("refine")
        return real(self, *a, **k)

    def direct(self, *a, **k):
        calls.append("direct")
        return real_direct(self, *a, **k)
    monkeypatch.setattr(Undistorter, "_auto_refine", refine)
    monkeypatch.setattr(Undistorter, "_auto_direct_lattice", direct)
    return calls


def _entries(d):
    return sorted(d.glob("auto-*.json")) if d.exists() else []


@pytest.mark.parametrize("lens,framing", [("wide", "fit"), ("opencv-fisheye", "same")])
def test_a_later_engine_takes_the_stored_choice(device, disk, monkeypatch, lens, framing):
    """The first engine chooses and writes one entry; an engine built later with no
    choice in memory (a new process) runs no search, takes the same inverse, steps,
    options and mapping error, and writes the same bytes."""
    cal = suite_calibration(lens, SIZE)
    first = Undistorter(cal, channels=1, dtype=np.uint8, framing=framing, device=device)
    files = _entries(disk)
    assert len(files) == 1, files
    doc = json.loads(files[0].read_text())
    assert doc["format"] == autocache.ENTRY_FORMAT
    assert doc["value"]["refine"] == first.refine
    assert doc["value"]["options"] == first._extra_options
    if lens == "wide":
        # the suite's wide lens takes a higher-order inverse: the entry holds it
        assert first.inverse != cal.inverse_for(framing)
        assert doc["value"]["inverse"] == first.inverse.to_dict()
    _fresh(monkeypatch)
    calls = _spy(monkeypatch)
    again = Undistorter(cal, channels=1, dtype=np.uint8, framing=framing, device=device)
    assert calls == []
    assert again.refine == first.refine and again._extra_options == first._extra_options
    assert again.inverse == first.inverse
    assert again.mapping_error == first.mapping_error
    img = np.random.default_rng(3).integers(0, 256, SIZE[::-1], dtype=np.uint8)
    assert np.array_equal(first(img), again(img))
    assert _entries(disk) == files


@pytest.fixture(scope="module")
def good_entry(tmp_path_factory, device):
    """(engine, path, text): the wide lens framed to fit chosen once, its entry's file."""
    d = tmp_path_factory.mktemp("good") / "cache"
    with pytest.MonkeyPatch.context() as m:
        m.delenv("UNBEND_NO_CACHE", raising=False)
        m.setenv("UNBEND_CACHE_DIR", str(d))
        m.setattr(engine_mod, "_auto_cache", {})
        u = Undistorter(suite_calibration("wide", SIZE), channels=1, dtype=np.uint8,
                        framing="fit", device=device)
    (path,) = _entries(d)
    return u, path, path.read_text()


@pytest.mark.parametrize("change", [
    lambda v: v.update(options=v["options"] + ["-DSOMETHING_ELSE=1"]),
    lambda v: v.update(options=["-DLATTICE_ROWS=4 -DX=1"]),
    lambda v: v["mapping_error"].update(max_px=v["mapping_error"]["max_px"] * 0.5),
    lambda v: v.update(refine=v["refine"] - 1),
    lambda v: v.update(refine="1"),
    lambda v: v.update(inverse={"centre": [0, 0], "radial": ["nan"], "tangential": [],
                                "gain": {"kind": "none"}}),
    lambda v: v.update(inverse={"centre": [0, 0], "radial": [1e400], "tangential": [],
                                "gain": {"kind": "none"}}),
    lambda v: v.update(maps_sha256="0" * 64),
    lambda v: v.update(worst_pixel=[v["worst_pixel"][0] + 1, v["worst_pixel"][1]]),
    lambda v: v.update(worst_pixel=[10 ** 6, 0]),
    lambda v: v["mapping_error"].update(pixels=1.5),
], ids=["unknown-option", "option-text", "error", "fewer-steps", "steps-text", "nan", "inf",
        "maps", "worst-pixel", "worst-pixel-outside", "pixels-float"])
def test_a_damaged_entry_is_chosen_afresh_and_replaced(device, disk, monkeypatch, good_entry,
                                                       change):
    """Each damage makes the engine choose afresh (the same choice, within the
    tolerance) and replace the entry with a good one."""
    first, good_path, good = good_entry
    path = disk / good_path.name
    disk.mkdir(parents=True, exist_ok=True)
    doc = json.loads(good)
    change(doc["value"])
    path.write_text(json.dumps(doc))
    calls = _spy(monkeypatch)
    again = Undistorter(suite_calibration("wide", SIZE), channels=1, dtype=np.uint8,
                        framing="fit", device=device)
    assert "refine" in calls                      # chosen afresh
    assert again.refine == first.refine and again._extra_options == first._extra_options
    assert again.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    assert json.loads(path.read_text())["value"] == json.loads(good)["value"]


@pytest.mark.parametrize("text", ["", "{", "[]", '{"format": "unbend-auto-choice/1"}', "\x00\xff"])
def test_an_unreadable_entry_is_ignored(device, disk, monkeypatch, text):
    cal = suite_calibration("bench", SIZE)
    Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    (path,) = _entries(disk)
    path.write_bytes(text.encode("latin-1"))
    _fresh(monkeypatch)
    calls = _spy(monkeypatch)
    u = Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    assert calls == ["refine"]
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX


def test_off_and_unwritable(device, disk, monkeypatch, tmp_path):
    """UNBEND_NO_CACHE=1 writes nothing; a cache directory that cannot be made
    leaves the engine as it would be without one."""
    cal = suite_calibration("bench", SIZE)
    monkeypatch.setenv("UNBEND_NO_CACHE", "1")
    Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    assert _entries(disk) == []
    monkeypatch.delenv("UNBEND_NO_CACHE")
    _fresh(monkeypatch)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("UNBEND_CACHE_DIR", str(blocker / "cache"))
    u = Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    assert blocker.read_text() == "not a directory"


def test_the_entry_follows_what_the_choice_depends_on(device, disk, monkeypatch):
    """Another frame size, framing or engine constant is another entry."""
    cal = suite_calibration("bench", SIZE)
    Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    Undistorter(cal, channels=3, dtype=np.uint8, device=device)       # the format: the same
    assert len(_entries(disk)) == 1
    Undistorter(cal, channels=1, dtype=np.uint8, framing="fit", device=device)
    assert len(_entries(disk)) == 2
    _fresh(monkeypatch)
    monkeypatch.setattr(engine_mod, "REFINE_TOLERANCE_PX", engine_mod.REFINE_TOLERANCE_PX * 0.5)
    Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    assert len(_entries(disk)) == 3


def test_the_oldest_entries_go_past_the_limit(tmp_path, monkeypatch):
    """Past MAX_ENTRIES a write removes the oldest entries down to KEEP_ENTRIES, and
    nothing else in the directory; a file larger than an entry is not read."""
    import os

    monkeypatch.delenv("UNBEND_NO_CACHE", raising=False)
    monkeypatch.setenv("UNBEND_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(autocache, "MAX_ENTRIES", 6)
    monkeypatch.setattr(autocache, "KEEP_ENTRIES", 4)
    (tmp_path / "other.txt").write_text("kept")
    for i in range(6):
        autocache.store({"n": i}, {"v": i})
        os.utime(autocache.entry_path({"n": i}), (1000 + i, 1000 + i))
    assert len(list(tmp_path.glob("auto-*.json"))) == 6
    autocache.store({"n": 6}, {"v": 6})
    left = {p.name for p in tmp_path.glob("auto-*.json")}
    assert left == {autocache.entry_path({"n": i}).name for i in (3, 4, 5, 6)}
    assert (tmp_path / "other.txt").read_text() == "kept"
    assert autocache.load({"n": 6}) == {"v": 6} and autocache.load({"n": 0}) is None
    monkeypatch.setattr(autocache, "MAX_ENTRY_BYTES", 10)
    assert autocache.load({"n": 6}) is None


def test_no_home_directory_turns_it_off(device, monkeypatch, capsys):
    """Without UNBEND_CACHE_DIR, XDG_CACHE_HOME or a home directory the cache is off:
    the engine is built as without it, and `unbend info` says so."""
    from pathlib import Path

    from unbend.cli.main import main

    monkeypatch.delenv("UNBEND_NO_CACHE", raising=False)
    monkeypatch.delenv("UNBEND_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)

    def no_home():
        raise RuntimeError("Could not determine home directory.")
    monkeypatch.setattr(Path, "home", staticmethod(no_home))
    assert autocache.cache_dir() is None and not autocache.enabled()
    _fresh(monkeypatch)
    u = Undistorter(suite_calibration("bench", SIZE), channels=1, dtype=np.uint8, device=device)
    assert u.mapping_error["max_px"] <= engine_mod.REFINE_TOLERANCE_PX
    assert main(["info", "--no-kernels"]) == 0
    assert "not cached (no home directory" in capsys.readouterr().out


def test_an_engine_chosen_in_this_process_writes_nothing_again(device, disk, monkeypatch):
    """A second engine of the same choice in one process (another format) takes the
    choice from memory and leaves the entry as the first wrote it."""
    cal = suite_calibration("bench", SIZE)
    Undistorter(cal, channels=1, dtype=np.uint8, device=device)
    (path,) = _entries(disk)
    stamp = path.stat().st_mtime_ns
    stores = []
    monkeypatch.setattr(autocache, "store", lambda *a, **k: stores.append(a))
    Undistorter(cal, channels=3, dtype=np.uint8, device=device)
    assert stores == [] and path.stat().st_mtime_ns == stamp

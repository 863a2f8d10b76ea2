"""The report figure (``unbend inspect CAL.json --plot report.png``)."""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from unbend.calib.calfile import Calibration, save_calibration  # noqa: E402
from unbend.calib.inverse import fit_inverse  # noqa: E402
from unbend.calib.model import BrownModel  # noqa: E402
from unbend.errors import UnbendError  # noqa: E402
from unbend.workflows.report import write_report  # noqa: E402

SIZE = (320, 240)


def _calibration(per_line: bool = True) -> Calibration:
    """Mild barrel (about 4 px at the corners), R3P2 inverse fitted over the frame."""
    w, h = SIZE
    L = 0.5 * math.hypot(w, h)
    fwd = BrownModel((w / 2 + 3.0, h / 2 - 2.0), (0.02 / L ** 2, 0.002 / L ** 4), (1e-6, -5e-7))
    inv = fit_inverse(fwd, SIZE, "same", spec="R3P2")
    rng = np.random.default_rng(0)
    before = list(rng.uniform(0.5, 2.0, 24))
    after = list(rng.uniform(0.01, 0.05, 24))
    train = {"before": {"rms_px": float(np.sqrt(np.mean(np.square(before)))), "max_px": 3.0},
             "after": {"rms_px": float(np.sqrt(np.mean(np.square(after)))), "max_px": 0.1}}
    if per_line:
        train["per_line_before"] = before
        train["per_line_after"] = after
    return Calibration(SIZE, fwd, inv.model, inv.domain, {"straightness": {"train": train}})


def _imread(path):
    cv2 = pytest.importorskip("cv2")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"cv2 cannot read {path}"
    return img


def test_png_is_written_and_readable(tmp_path):
    out = tmp_path / "report.png"
    rep = write_report(_calibration(), out)
    assert out.stat().st_size > 10_000
    img = _imread(out)
    h, w = img.shape[:2]
    assert 1000 <= w <= 3000 and 600 <= h <= 3000, img.shape
    assert img.std() > 10  # not a blank page
    assert sorted(os.listdir(tmp_path)) == ["report.png"]  # no temporary file left
    mask = os.umask(0o022)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    err = rep["inverse_error"]
    assert err["stride"] == 1 and err["refine0"]["pixels"] == SIZE[0] * SIZE[1]
    assert err["refine2"]["max_px"] < err["refine0"]["max_px"]
    assert rep["engine_refine"] in (0, 1, 2)
    assert err[f"refine{rep['engine_refine']}"]["max_px"] <= rep["tolerance_px"]
    # four panels, each labelled once: (1) .. (4)
    assert [t[:3] for t in rep["panels"]] == ["(1)", "(2)", "(3)", "(4)"], rep["panels"]


def test_every_text_lies_inside_the_figure(tmp_path, monkeypatch):
    """The figure's own texts (the title and the footer, whose inverse-error rows
    wrap at FOOTER_PER_LINE steps a line) and the panel titles fit the page:
    with steps 0 to 4 the footer took one line once and ran off both sides."""
    import unbend.workflows.report as report

    seen = {}
    real = report._atomic_save

    def keep(fig, p, fmt):
        seen["fig"] = fig
        real(fig, p, fmt)

    monkeypatch.setattr(report, "_atomic_save", keep)
    write_report(_calibration(), tmp_path / "report.png")
    fig = seen["fig"]
    renderer = fig.canvas.get_renderer()
    page = fig.bbox
    texts = list(fig.texts) + [a.title for a in fig.axes if a.get_title()]
    assert len(fig.texts) >= 2          # the title and the footer
    for t in texts:
        box = t.get_window_extent(renderer)
        assert (box.x0 >= page.x0 and box.x1 <= page.x1 and box.y0 >= page.y0
                and box.y1 <= page.y1), (t.get_text()[:60], box, page)


def test_without_per_line_data_and_without_inverse(tmp_path):
    cal = _calibration(per_line=False)
    cal.inverse = None  # fitted on the fly, as inspect does
    out = tmp_path / "r.png"
    out.write_bytes(b"old")
    write_report(cal, out, dpi=50)  # replaces the old file
    _imread(out)
    assert os.listdir(tmp_path) == ["r.png"]


def test_other_formats(tmp_path):
    cal = _calibration()
    write_report(cal, tmp_path / "r.svg", dpi=50)
    write_report(cal, tmp_path / "r.pdf", dpi=50)
    assert b"<svg" in (tmp_path / "r.svg").read_bytes()[:2000]
    assert (tmp_path / "r.pdf").read_bytes()[:5] == b"%PDF-"
    with pytest.raises(UnbendError, match=r"\.xyz"):
        write_report(cal, tmp_path / "r.xyz")
    with pytest.raises(UnbendError, match="directory"):
        write_report(cal, tmp_path)
    with pytest.raises(UnbendError, match="does not exist"):
        write_report(cal, tmp_path / "missing" / "r.png")
    assert sorted(os.listdir(tmp_path)) == ["r.pdf", "r.svg"]


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    out = tmp_path / "r.png"
    out.write_bytes(b"old")

    def boom(self, *a, **k):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(Figure, "savefig", boom)
    with pytest.raises(RuntimeError):
        write_report(_calibration(), out, dpi=50)
    assert out.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["r.png"]


def test_missing_matplotlib_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "r.png"
    with pytest.raises(UnbendError, match=r"--plot needs matplotlib: pip install 'unbend\[plot\]'"):
        write_report(_calibration(), out)
    assert not out.exists()

    from unbend.cli.main import main

    cal = tmp_path / "cal.json"
    save_calibration(_calibration(), cal)
    assert main(["inspect", str(cal), "--plot", str(out)]) == 2
    assert "pip install 'unbend[plot]'" in capsys.readouterr().err
    assert not out.exists()


def test_cli_inspect_plot(tmp_path, capsys):
    from unbend.cli.main import main

    cal = tmp_path / "cal.json"
    save_calibration(_calibration(), cal)
    out = tmp_path / "out.png"
    assert main(["inspect", str(cal), "--plot", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["plot"] == str(out)
    assert "refine0" in doc["inverse_error_recomputed"]["frame"]
    _imread(out)


def test_calibrate_lines_records_per_line_straightness():
    from unbend.calib.calibrate import LineSet, calibrate_lines
    from unbend.calib.synthetic import synthetic_jig_lines

    w, h = SIZE
    L = 0.5 * math.hypot(w, h)
    truth = BrownModel((w / 2, h / 2), (0.03 / L ** 2,), ())
    lines = synthetic_jig_lines(truth, SIZE, positions=1, n_squares=4, noise_sigma=0.02, rng=3)
    cal = calibrate_lines(LineSet(lines), SIZE, model="R2")
    train = cal.fit["straightness"]["train"]
    b, a = np.array(train["per_line_before"]), np.array(train["per_line_after"])
    assert b.size == a.size == len(lines)
    # the per-line figures and the overall RMS are the same measure (point-weighted here)
    n = np.array([len(l) for l in lines])
    assert math.isclose(float(np.sqrt(np.sum(n * a * a) / n.sum())), train["after"]["rms_px"],
                        rel_tol=1e-9)
    assert np.sqrt(np.mean(a * a)) < np.sqrt(np.mean(b * b))

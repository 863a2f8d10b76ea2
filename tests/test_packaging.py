"""The package as installed: kernels ship as package data, the CLI entry point exists.

CI (``.ci/run``) installs the package with ``pip install ".[pocl,test]"`` and
runs ``pytest`` from the checkout; these tests make sure the code under test
is the installed copy and that nothing it needs was left out of the wheel.
"""
import importlib.resources as resources
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import unbend

REPO = Path(__file__).resolve().parents[1]


def test_every_kernel_in_the_checkout_is_installed():
    installed = {p.name for p in resources.files("unbend.kernels").iterdir() if p.name.endswith(".cl")}
    in_checkout = {p.name for p in (REPO / "unbend" / "kernels").glob("*.cl")}
    assert in_checkout, "no .cl files found in the checkout"
    assert in_checkout <= installed, f"kernels missing from the installed package: {in_checkout - installed}"
    for name in in_checkout:
        text = resources.files("unbend.kernels").joinpath(name).read_text()
        assert "__kernel" in text or "kernel void" in text


@pytest.mark.skipif(not os.environ.get("CI"), reason="only CI is guaranteed to test an installed copy")
def test_ci_tests_the_installed_package_not_the_checkout():
    pkg = Path(unbend.__file__).resolve()
    assert REPO not in pkg.parents or ".ci-venv" in pkg.parts, f"unbend imported from the checkout: {pkg}"


def test_cli_entry_point_runs():
    exe = shutil.which("unbend")
    cmd = [exe] if exe else [sys.executable, "-m", "unbend.cli.main"]
    out = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"unbend {unbend.__version__}"

"""Lint covers the whole package: an exclude pattern that also matches a package folder (``policies`` matched
``probeflow_eval/policies/`` as well as the checkpoints folder) silently skips code while ``make test`` passes."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> str:
    found = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if found is None:
        pytest.fail("ruff is not installed (it is in the dev extra, which make test installs)")
    return found


def test_ruff_checks_every_module_of_the_package() -> None:
    listed = subprocess.run(
        [_ruff(), "check", "--show-files", "."], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    checked = {Path(line.strip()).resolve() for line in listed.splitlines() if line.strip().endswith(".py")}
    package = {p.resolve() for p in (ROOT / "probeflow_eval").rglob("*.py")}
    assert package, "no modules found"
    assert package <= checked, f"ruff skips {sorted(str(p.relative_to(ROOT)) for p in package - checked)}"

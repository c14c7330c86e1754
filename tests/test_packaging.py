"""The bundled policies ship with the package: an installed wheel runs `make run`'s job from any directory,
and a run of a bundled policy stays checkable when the package moves (another checkout, a wheel)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from probeflow_eval.policies import check_pin, pin_policy
from probeflow_eval.policies.checkpoint import bundled_policies, policies_dir

ROOT = Path(__file__).resolve().parents[1]


def test_bundled_policies_live_in_the_package():
    assert policies_dir() == ROOT / "probeflow_eval" / "policies" / "bundled"
    assert {"metaworld_wall_multimodal", "libero_spatial_rim"} <= set(bundled_policies().names())


@pytest.mark.slow
def test_the_wheel_holds_every_bundled_policy(tmp_path):
    pytest.importorskip("setuptools")
    src = tmp_path / "src"  # build from a copy: a test never writes build/ or *.egg-info into the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "probeflow_eval", src / "probeflow_eval", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), "."],
        cwd=src,
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("probeflow_eval-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in bundled_policies().names():
        for member in ("config.json", "model.safetensors", "MODEL_CARD.md"):
            assert f"probeflow_eval/policies/bundled/{name}/{member}" in names, (name, member)


def test_a_pin_of_a_bundled_policy_follows_the_package_and_still_checks_the_weights(tmp_path):
    pin = pin_policy("metaworld_wall_multimodal")
    elsewhere = {**pin, "location": str(tmp_path / "old_checkout" / "policies" / "metaworld_wall_multimodal")}
    assert check_pin(elsewhere) == pin["location"]  # made in another checkout: the bundled copy, same hash
    with pytest.raises(ValueError, match="changed since"):
        check_pin({**elsewhere, "sha256": "0" * 64})  # same name, other weights: refused
    gone = {**elsewhere, "spec": str(tmp_path / "mine")}  # not a bundled name: nothing to fall back on
    with pytest.raises(ValueError, match="cannot be read now"):
        check_pin(gone)


def test_a_missing_dependency_of_a_simulator_is_named_not_blamed_on_the_simulator(tmp_path, monkeypatch):
    from probeflow_eval.envs import MissingDependencyError
    from probeflow_eval.envs._suite import import_optional

    (tmp_path / "fake_sim.py").write_text("import not_installed_helper_pkg\n")  # what metaworld 3.1.1 did
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(MissingDependencyError, match="'fake_sim' cannot be imported: it needs 'not_installed_helper"):
        import_optional("fake_sim", extra="metaworld")
    with pytest.raises(MissingDependencyError, match=r"'no_such_sim' is not installed; install it with: pip"):
        import_optional("no_such_sim", extra="metaworld")

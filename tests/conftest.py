"""Shared fixtures: a tiny MetaWorld policy trained in seconds, for runner, CLI and interrupt tests."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    pytest.importorskip("metaworld")
    root = tmp_path_factory.mktemp("pipeline")
    cli = CliRunner()
    res = cli.invoke(app, ["collect", "--tasks", "reach-v3", "--episodes", "2", "--out", str(root / "demos")])
    assert res.exit_code == 0, res.output
    meta = json.loads((root / "demos" / "meta.json").read_text())
    assert meta["command"].startswith("probeflow-eval collect") and meta["expert_success"] == {"reach-v3": 1.0}
    res = cli.invoke(
        app,
        [
            "train",
            "--data",
            str(root / "demos"),
            "--out",
            str(root / "ckpt"),
            "--steps",
            "20",
            "--batch-size",
            "32",
            "--width",
            "32",
            "--blocks",
            "1",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    return root / "ckpt"


@pytest.fixture(scope="session")
def slots_policy(tmp_path_factory):
    """A tiny policy of the ``slots`` suite (numpy, no simulator), collected and trained in seconds."""
    root = tmp_path_factory.mktemp("slots")
    cli = CliRunner()
    res = cli.invoke(app, ["collect", "--suite", "slots", "--tasks", "two-slots", "--style", "slot_choice",
                           "--episodes", "4", "--max-steps", "160", "--out", str(root / "demos")])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, ["train", "--data", str(root / "demos"), "--out", str(root / "ckpt"), "--steps", "20",
                           "--batch-size", "32", "--width", "32", "--blocks", "1", "--no-progress"])  # fmt: skip
    assert res.exit_code == 0, res.output
    return root / "ckpt"


#: fixtures that run a simulator: a test that uses one is a ``sim`` test whether or not it says so, so
#: ``make test-fast`` (``-m "not sim and not slow and not system"``) never starts MetaWorld or LIBERO
SIM_FIXTURES = frozenset({"checkpoint"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SIM_FIXTURES & set(getattr(item, "fixturenames", ())) and not item.get_closest_marker("sim"):
            item.add_marker(pytest.mark.sim)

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

"""The lerobot: policy source where lerobot is not installed (this project's own .venv, Python 3.11)."""

from __future__ import annotations

import importlib.util

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.envs import MissingDependencyError
from probeflow_eval.policies import describe_policy
from probeflow_eval.policies.sources import split_spec

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("lerobot") is not None,
    reason="lerobot is installed: tests/lerobot covers the source there",
)


def test_lerobot_specs_name_the_lerobot_source_and_keep_the_rest():
    assert split_spec("lerobot:lerobot/smolvla_libero") == ("lerobot", "lerobot/smolvla_libero")
    assert split_spec("checkpoints/mine") == ("checkpoint", "checkpoints/mine")
    with pytest.raises(ValueError, match="no checkpoint after the ':'"):
        split_spec("lerobot:")


def test_without_lerobot_the_error_says_how_to_install_it(tmp_path):
    with pytest.raises(MissingDependencyError, match="make lerobot"):
        describe_policy("lerobot:lerobot/smolvla_libero")
    res = CliRunner().invoke(
        app,
        [
            "run",
            "--suite",
            "libero_object",
            "--policy",
            "lerobot:lerobot/smolvla_libero",
            "--solver",
            "euler:n=10",
            "--out",
            str(tmp_path / "run"),
        ],
    )
    assert res.exit_code == 2, res.output
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "install it with `make lerobot`" in lines[0], res.output
    assert not (tmp_path / "run").exists()

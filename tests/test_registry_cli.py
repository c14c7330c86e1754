from __future__ import annotations

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.core.registry import Registry
from probeflow_eval.solvers import list_solvers


def test_registry_rejects_duplicates_and_suggests_names():
    reg: Registry[int] = Registry("widget")
    reg.register("spanner")(1)
    with pytest.raises(ValueError, match="widget 'spanner' is already registered"):
        reg.register("spanner")(2)
    with pytest.raises(
        ValueError, match=r"unknown widget 'spaner'; expected one of: spanner \(did you mean 'spanner'\?\)"
    ):
        reg.get("spaner")
    assert reg.get("spanner") == 1 and "spanner" in reg and len(reg) == 1


@pytest.mark.parametrize("bad", ["Euler", "has space", "", "dash-name"])
def test_registry_names_are_lower_snake(bad):
    with pytest.raises(ValueError, match="lower_snake"):
        Registry("widget").register(bad)


def test_cli_lists_every_solver_with_options():
    result = CliRunner().invoke(app, ["solvers"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for name in list_solvers():
        assert f" {name} " in result.output
    assert "epsilon: float = 0.008" in result.output and "probe_dt: float = 0.5" in result.output

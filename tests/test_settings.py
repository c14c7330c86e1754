"""Each run setting is declared once, on its RunConfig field: the commands that take run flags, their help and
defaults, ``RunConfig.resolve`` and the reproducing command line are derived from it."""

from __future__ import annotations

import dataclasses

import pytest
import typer

from probeflow_eval.cli import app
from probeflow_eval.run import RunConfig
from probeflow_eval.run.config import run_settings

FIELDS = [f.name for f in dataclasses.fields(RunConfig)]


def _options(command: str) -> dict[str, object]:
    click_command = typer.main.get_command(app).commands[command]
    return {p.name: p for p in click_command.params}


#: what recommend takes of a run
RECOMMENDED = ("policy", "suite", "tasks", "episodes", "max_steps", "protocol", "latency", "execution", "control_hz")


@pytest.mark.parametrize(
    ("command", "excluded"),
    [
        ("run", ()),
        ("sweep", ("videos", "video_format", "record_chunks")),
        ("recommend", tuple(f for f in FIELDS if f not in RECOMMENDED)),
    ],
)
def test_a_command_takes_every_run_setting_with_the_flag_and_help_its_field_declares(command, excluded):
    options = _options(command)
    for name, flag, _, text in run_settings():
        if name in excluded:
            assert name not in options
            continue
        assert set(flag.split("/")) <= set(options[name].opts + options[name].secondary_opts), (command, name)
        assert options[name].help == text and options[name].default is None  # None: "not given"


def test_resolve_takes_exactly_the_fields_and_parses_each_raw_value_by_its_declaration():
    assert [name for name, *_ in run_settings()] == FIELDS
    config = RunConfig.resolve(tasks="reach-wall-v3", seeds="0,2", solvers=["euler:n=3"], episodes=2)
    assert config.tasks == ("reach-wall-v3",) and config.seeds == (0, 2) and config.specs == ("euler:n=3",)
    with pytest.raises(TypeError, match="no setting"):
        RunConfig.resolve(episode=2)
    with pytest.raises(ValueError, match="list of solver specs"):
        RunConfig.resolve(solvers="euler:n=3")  # a string would be iterated by character


#: the real-time settings: at their defaults (the synchronous loop) no flag, so old reproducing lines are unchanged
REALTIME = ("latency", "execution", "control_hz")


def test_the_reproducing_command_names_every_setting_back():
    config = RunConfig.resolve(
        tasks="reach-wall-v3", seeds="3", solvers=["euler:n=3"], episodes=2, batch=2, n_action_steps=4
    )
    line = config.command("runs/x")
    for name, flag, *_ in run_settings():
        if name not in ("videos", "video_format", "record_chunks", "terminate_on_success", *REALTIME):  # no flag
            assert flag in line, name
    realtime = RunConfig.resolve(
        tasks="reach-wall-v3", seeds="3", solvers=["euler:n=3"], latency="fixed:ms=20", execution="hold", control_hz=25
    ).command("runs/x")
    assert all(flag in realtime for name, flag, *_ in run_settings() if name in REALTIME)  # on: named back


def test_train_takes_every_training_setting_its_config_declares():
    from probeflow_eval.core._settings import declared
    from probeflow_eval.demos.train import TrainConfig

    options = _options("train")
    assert [d.name for d in declared(TrainConfig)] == [f.name for f in dataclasses.fields(TrainConfig)]
    for d in declared(TrainConfig):
        assert set(d.flag.split("/")) <= set(options[d.name].opts + options[d.name].secondary_opts), d.name
        assert options[d.name].default is None  # not given: TrainConfig's default, shown in the help
    config = TrainConfig.resolve(tasks="reach-v3,push-v3", state_keys="robot0_eef_pos", steps=3, progress=None)
    assert config.tasks == ("reach-v3", "push-v3") and config.state_keys == ("robot0_eef_pos",) and config.progress

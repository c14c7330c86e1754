"""Named evaluation protocols: what each sets, how a run applies it, and that old runs stay under `project`.

LeRobot's own envs are compared with ours under ``--protocol lerobot`` in tests/lerobot_adapter (they need
lerobot, which lives in .venv-lerobot).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.envs.protocols import get_protocol, list_protocols, protocols_markdown
from probeflow_eval.run import RunConfig
from probeflow_eval.run.config import canonical_identity

ROOT = Path(__file__).resolve().parents[1]
SPATIAL = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"


def test_each_protocol_states_its_evaluators_settings():
    lerobot, project, openvla = get_protocol("lerobot"), get_protocol("project"), get_protocol("openvla")
    assert [lerobot.max_steps(s) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] == [
        280,
        280,
        300,
        520,
    ]
    assert project.max_steps("libero_spatial") == openvla.max_steps("libero_spatial") == 220
    assert (lerobot.render_size("libero_goal"), lerobot.render_size("metaworld_mt50")) == (360, 480)
    assert project.render_size("libero_goal") is None and openvla.render_size("libero_goal") == 256
    assert lerobot.seeds == (1,) and project.seeds == (0, 1, 2, 3, 4)
    with pytest.raises(ValueError, match="protocol 'openvla'.*not 'metaworld_mt50'"):
        openvla.max_steps("metaworld_mt50")
    with pytest.raises(ValueError, match="unknown evaluation protocol 'lerobt'.*did you mean 'lerobot'"):
        get_protocol("lerobt")


def test_env_options_render_the_protocols_size_only_for_a_policy_that_resizes():
    lerobot = get_protocol("lerobot")
    fixed = {"pixels": True, "pixels_wrist": True, "image_size": (128, 128)}
    with pytest.raises(ValueError, match=r"renders libero_object at 360x360; this policy takes \(128, 128\)"):
        lerobot.env_options("libero_object", "pick_up_the_milk_and_place_it_in_the_basket", fixed)
    opts = lerobot.env_options(
        "libero_object", "pick_up_the_milk_and_place_it_in_the_basket", fixed, any_image_size=True
    )
    assert opts["image_size"] == 360 and opts["camera_observables"] and opts["max_episode_steps"] == 280
    project = get_protocol("project").env_options("libero_spatial", SPATIAL, fixed)
    assert project == {**fixed, "max_episode_steps": 220}  # the project's settings: nothing else changes
    state_only = get_protocol("openvla").env_options("libero_spatial", SPATIAL, {})
    assert "image_size" not in state_only and "camera_observables" not in state_only


@pytest.mark.sim
def test_camera_observables_are_the_images_robosuite_samples_inside_the_step():
    """Under `camera_observables` the frame is robosuite's camera observable (sampled before the last substep);
    the state is the same either way, and the frame is the same for the same seed."""
    pytest.importorskip("libero")
    from probeflow_eval.envs import make_env

    opts = dict(pixels=True, image_size=64, settle_steps=2)
    observed = make_env("libero_spatial", SPATIAL, camera_observables=True, **opts)
    rendered = make_env("libero_spatial", SPATIAL, **opts)
    action = np.array([0.8, 0, 0, 0, 0, 0, -1], np.float32)
    a, _ = observed.reset(seed=3)
    b, _ = rendered.reset(seed=3)
    differ = []
    for _ in range(3):
        a, *_ = observed.step(action)
        b, *_ = rendered.step(action)
        np.testing.assert_array_equal(a["state"], b["state"])
        differ.append(bool((a["pixels"] != b["pixels"]).any()))
    assert all(differ)  # a moving arm: one substep earlier is another image
    again, _ = observed.reset(seed=3)
    first, _ = make_env("libero_spatial", SPATIAL, camera_observables=True, **opts).reset(seed=3)
    np.testing.assert_array_equal(again["pixels"], first["pixels"])


def test_a_run_defaults_to_the_policy_sources_protocol_and_states_it():
    config = RunConfig.resolve(tasks="reach-wall-v3", solvers=["euler:n=2"], episodes=1)
    assert config.protocol == "project" and config.seeds == (0, 1, 2, 3, 4) and config.max_steps == 500
    assert config.to_json()["protocol"] == "project" and "--protocol project" in config.command("runs/x")
    assert config.header().startswith("protocol project (this project's settings")
    spatial = RunConfig.resolve(suite="libero_spatial", protocol="openvla", solvers=["euler:n=2"])
    assert (spatial.max_steps, spatial.seeds) == (220, (0,))
    with pytest.raises(ValueError, match="defines the suites libero_spatial"):
        RunConfig.resolve(protocol="openpi", tasks="reach-wall-v3")


def test_a_manifest_from_before_protocols_resumes_as_the_project_protocol():
    config = RunConfig.resolve(tasks="reach-wall-v3", solvers=["euler:n=2"], episodes=1)
    old = {k: v for k, v in config.to_json().items() if k != "protocol"}
    assert canonical_identity(old) == config.identity()
    assert RunConfig.from_json(old) == config


def test_the_lerobot_protocol_refuses_metaworld_without_lerobots_descriptions():
    import importlib.util

    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("lerobot is installed here: tests/lerobot_adapter checks its instructions")
    res = CliRunner().invoke(
        app, ["run", "--protocol", "lerobot", "--tasks", "reach-wall-v3", "--out", "/nonexistent/never-written"]
    )
    assert res.exit_code == 2
    assert "takes MetaWorld instructions from the installed lerobot package" in res.output


def test_a_report_refuses_runs_made_under_different_protocols(tmp_path):
    from probeflow_eval.report.markdown import check_one_protocol

    manifests = [{"config": {"protocol": "lerobot"}}, {"config": {}}]
    with pytest.raises(ValueError, match=r"different evaluation protocols.*a \(lerobot\), b \(project\)"):
        check_one_protocol(manifests, ["a", "b"])
    check_one_protocol([{"config": {"protocol": "project"}}, {"config": {}}], ["a", "b"])


def test_the_docs_protocol_table_is_the_registrys():
    readme = (ROOT / "docs" / "protocols.md").read_text()
    assert protocols_markdown() in readme
    assert set(re.findall(r"^\| `(\w+)` \|", protocols_markdown(), re.M)) == set(list_protocols())


@pytest.mark.sim
def test_run_prints_the_protocol_header_and_records_it(tmp_path, checkpoint):
    out = tmp_path / "run"
    args = ["run", "--policy", str(checkpoint), "--solver", "euler:n=2", "--tasks", "reach-v3"]
    res = CliRunner().invoke(app, [*args, "--episodes", "1", "--seeds", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[0].startswith("protocol project (this project's settings")
    assert json.loads((out / "manifest.json").read_text())["config"]["protocol"] == "project"
    res = CliRunner().invoke(
        app, [*args, "--episodes", "1", "--seeds", "0", "--protocol", "openvla", "--out", str(out)]
    )
    assert res.exit_code == 2 and "defines the suites libero_spatial" in res.output

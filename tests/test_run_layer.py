"""The run layer's contracts: settings resolved once (canonical specs, checks before anything is written), strict
JSON on disk, a run reproducible from its manifest, committed reports regenerating row for row, and the shape
of the package (no import cycle, short functions)."""

from __future__ import annotations

import ast
import json
import math
import re
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

from probeflow_eval.cli import app
from probeflow_eval.results.records import EpisodeRecord
from probeflow_eval.run import RunConfig
from probeflow_eval.solvers import make_solver

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "probeflow_eval"


def strict_json(text: str):
    """json.loads that refuses NaN / Infinity (what JavaScript's JSON.parse does)."""

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------- resolved once, refused up front
def tiny(checkpoint, out, *extra):
    return [
        "run",
        "--policy",
        str(checkpoint),
        "--episodes",
        "1",
        "--seeds",
        "0",
        "--max-steps",
        "8",
        "--out",
        str(out),
        *extra,
    ]


@pytest.mark.sim
@pytest.mark.parametrize(
    "extra,message",
    [
        (
            ["--solver", "probeflow", "--solver", "probeflow:epsilon=0.008"],
            "--solver probeflow and --solver probeflow:epsilon=0.008 are the same solver",
        ),
        (["--solver", "euler:n=10", "--solver", "euler"], "--solver euler:n=10 and --solver euler are the same solver"),
        (["--solver", "euler:n=2", "--n-action-steps", "0"], "--n-action-steps must be an int in 1..16"),
        (["--solver", "euler:n=2", "--n-action-steps", "17"], "--n-action-steps must be an int in 1..16"),
        (["--solver", "euler:n=2", "--max-steps", "0"], "--max-steps must be an int in 1..10000, got 0"),
        (["--solver", "euler:n=2", "--device", "cuda:0"], "CUDA is not available"),
    ],
)
def test_bad_settings_exit_2_with_one_line_and_nothing_written(checkpoint, tmp_path, extra, message):
    if "cuda:0" in extra:
        pytest.importorskip("torch").cuda.is_available() and pytest.skip("a GPU is present")
    res = CliRunner().invoke(app, tiny(checkpoint, tmp_path / "run", *extra))
    assert res.exit_code == 2, res.output
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_every_spelling_of_a_solver_resolves_to_one_canonical_spec():
    for a, b in [
        ("probeflow", "probeflow:epsilon=0.008,n_max=10"),
        ("euler", "euler:n=10"),
        ("rk45", "rk45:rtol=1e-3"),
    ]:
        assert make_solver(a).spec == make_solver(b).spec
        assert make_solver(make_solver(a).spec) == make_solver(a)


@pytest.mark.sim
def test_what_a_run_writes_is_strict_json_and_resuming_another_spelling_is_the_same_run(checkpoint, tmp_path):
    out = tmp_path / "run"
    assert (
        CliRunner().invoke(app, tiny(checkpoint, out, "--solver", "probeflow", "--solver", "euler:n=2")).exit_code == 0
    )
    records = [EpisodeRecord.from_json(strict_json(line)) for line in (out / "episodes.jsonl").read_text().splitlines()]
    summary, manifest = (
        strict_json((out / "summary.json").read_text()),
        strict_json((out / "manifest.json").read_text()),
    )
    assert {r.solver for r in records} == {make_solver("probeflow").spec, "euler:n=2"}
    assert all(math.isnan(x) for r in records if r.solver == "euler:n=2" for x in r.chunk_similarity)  # null -> NaN
    assert all(r.chunk_calls and len(r.chunk_calls) == r.chunks for r in records)
    assert manifest["format"] == "probeflow-run" and manifest["version"] == 2
    assert [s["label"] for s in summary["solvers"]] == ["probeflow", "euler:n=2"]
    # the same solvers spelled differently are the same run: it resumes (nothing new), the labels stay
    res = CliRunner().invoke(app, tiny(checkpoint, out, "--solver", "probeflow:epsilon=0.008", "--solver", "euler:n=2"))
    assert res.exit_code == 0, res.output
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(records)
    assert "| `probeflow` |" in res.output and "| Calls |" in res.output


@pytest.mark.sim
def test_a_run_reproduces_from_its_manifest(checkpoint, tmp_path):
    out = tmp_path / "run"
    assert CliRunner().invoke(app, tiny(checkpoint, out, "--solver", "euler:n=2", "--solver", "ab2:n=3")).exit_code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    # the manifest's own command, as a user would paste it, resumes the finished run: nothing new is written
    before = (out / "episodes.jsonl").read_text()
    args = shlex.split(manifest["command"])
    assert args[:2] == ["probeflow-eval", "run"]
    res = CliRunner().invoke(app, args[1:])
    assert res.exit_code == 0, res.output
    assert (out / "episodes.jsonl").read_text() == before
    # run --config into a fresh directory gives the same episodes
    again = tmp_path / "again"
    res = CliRunner().invoke(app, ["run", "--config", str(out / "manifest.json"), "--out", str(again)])
    assert res.exit_code == 0, res.output
    strip = lambda p: sorted(
        (r["solver"], r["episode"], r["success"], r["env_steps"], r["chunk_nfe"])
        for r in map(json.loads, (p / "episodes.jsonl").read_text().splitlines())
    )
    assert strip(again) == strip(out)
    res = CliRunner().invoke(
        app, ["run", "--config", str(out / "manifest.json"), "--episodes", "3", "--out", str(again)]
    )
    assert res.exit_code == 2 and "leave out the run flags given beside it (episodes)" in res.stderr


@pytest.mark.sim
def test_an_archived_run_reads_the_same_and_is_never_written(checkpoint, tmp_path):
    import gzip

    from probeflow_eval.run.rundir import read_run

    out = tmp_path / "run"
    assert (
        CliRunner().invoke(app, tiny(checkpoint, out, "--solver", "euler:n=2", "--solver", "euler:n=1")).exit_code == 0
    )
    _, before = read_run(out)
    episodes = out / "episodes.jsonl"
    (out / "episodes.jsonl.gz").write_bytes(gzip.compress(episodes.read_bytes()))
    episodes.unlink()
    _, after = read_run(out)
    assert after == before and len(after) == 2
    res = CliRunner().invoke(app, tiny(checkpoint, out, "--solver", "euler:n=2", "--solver", "euler:n=1"))
    assert res.exit_code == 2 and "is an archived run" in res.stderr and "gunzip" in res.stderr
    assert not episodes.exists()  # nothing appended beside the archive


def test_the_reproducing_command_names_a_whole_selection_by_its_name():
    for selection in ("all", "very_hard", "reach-v3,push-v3"):
        config = RunConfig.resolve(tasks=selection, solvers=["euler:n=2"])
        args = shlex.split(config.command("runs/x"))
        assert args[args.index("--tasks") + 1] == selection
        assert RunConfig.resolve(tasks=selection, solvers=["euler:n=2"]).tasks == config.tasks
    shuffled = RunConfig.resolve(tasks="reach-wall-v3,reach-v3", solvers=["euler:n=2"])  # not a group's order
    assert "--tasks reach-wall-v3,reach-v3" in shuffled.command("runs/x")


def test_config_json_round_trips():
    config = RunConfig.resolve(
        policy="metaworld_wall_multimodal",
        solvers=["euler:n=3", "probeflow:epsilon=0.002"],
        episodes=3,
        seeds="1,2",
        n_action_steps=4,
    )
    assert RunConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="unknown run config field"):
        RunConfig.from_json({**config.to_json(), "epsiodes": 3})


# ---------------------------------------------------------------- committed evidence still reads the same
def _committed_reports():
    for md in sorted((ROOT / "reports").glob("*/*.md")):
        found = re.search(r"report: `probeflow-eval report markdown ([^`]+)`", md.read_text())
        if found:
            args = shlex.split(found.group(1))
            runs = [
                a for i, a in enumerate(args) if not a.startswith("--") and (i == 0 or not args[i - 1].startswith("--"))
            ]
            fidelity = args[args.index("--fidelity") + 1] if "--fidelity" in args else None
            yield pytest.param(md, runs, fidelity, id=md.relative_to(ROOT / "reports").as_posix())


@pytest.mark.parametrize("report,runs,fidelity", list(_committed_reports()))
@pytest.mark.system
def test_committed_reports_regenerate_with_identical_table_rows(tmp_path, report, runs, fidelity):
    from probeflow_eval.report.markdown import write_markdown

    out = write_markdown(
        [ROOT / r for r in runs], tmp_path / "r.md", plots=False, fidelity=ROOT / fidelity if fidelity else None
    )
    rows = lambda p: [line for line in p.read_text().splitlines() if line.startswith(("|", "Policy `"))]
    assert rows(out) == rows(report)  # the tables, and the intro line that names the policy, suite and protocol


def test_an_allocation_figure_with_no_successful_episode_is_skipped_and_said(tmp_path):
    pytest.importorskip("matplotlib")
    from probeflow_eval.report.markdown import write_markdown

    run = tmp_path / "run"
    run.mkdir()
    spec = make_solver("probeflow").spec
    (run / "manifest.json").write_text(
        json.dumps(
            {
                "config": {"suite": "metaworld_mt50", "policy": "p", "solvers": ["probeflow"]},
                "command": "probeflow-eval run",
                "versions": {},
                "hardware": {},
                "torch_threads": 1,
            }
        )
    )
    rec = EpisodeRecord(
        suite="metaworld_mt50",
        task="reach-v3",
        seed=0,
        episode=0,
        solver=spec,
        success=False,
        env_steps=9,
        chunks=2,
        nfe=2.0,
        steps=2.0,
        calls=2.0,
        similarity=0.99,
        encoder_ms=1.0,
        solver_ms=1.0,
        total_ms=2.0,
        env_ms=0.1,
        wall_s=0.1,
        chunk_nfe=(2, 2),
        chunk_steps=(2, 2),
        chunk_calls=(2, 2),
        chunk_similarity=(0.99, 0.98),
    )
    (run / "episodes.jsonl").write_text(json.dumps(rec.to_json()) + "\n")
    text = write_markdown([run], tmp_path / "r.md").read_text()
    assert "No step-allocation figure: `probeflow` had no successful episode" in text
    assert not (tmp_path / "r_allocation.png").exists() and (tmp_path / "r_probe.png").exists()


# ---------------------------------------------------------------- the package's shape
def _module_imports(path: Path) -> set[str]:
    """Modules of this package that ``path`` imports at module level (not inside functions or TYPE_CHECKING)."""
    found = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in [node] if isinstance(node, (ast.Import, ast.ImportFrom)) else []:
            names = [a.name for a in sub.names] if isinstance(sub, ast.Import) else [sub.module or ""]
            found |= {n for n in names if n.startswith("probeflow_eval")}
    return found


def test_no_import_cycle_in_the_package():
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        modules[name] = _module_imports(path)

    def ancestors(name):
        return {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}

    def deps(name):  # importing a.b.c runs a/__init__ and a/b/__init__ first, unless they are this module's own
        direct = modules.get(name, set())
        packages = {p for d in direct for p in ancestors(d)} - ancestors(name)
        return {d for d in direct | packages if d in modules and d != name}

    state: dict[str, int] = {}

    def visit(name, stack):
        if state.get(name) == 2:
            return
        assert state.get(name) != 1, "import cycle: " + " -> ".join([*stack, name])
        state[name] = 1
        for d in sorted(deps(name)):
            visit(d, [*stack, name])
        state[name] = 2

    for name in sorted(modules):
        visit(name, [])


def test_package_functions_are_short():
    """No function body (docstring included) over 60 lines anywhere in the package. The signature is left out:
    a Typer command declares each of its flags there, one per line once formatted, and that is no logic."""
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.end_lineno - node.body[0].lineno + 1
                if body > 60:
                    long.append(f"{path.name}:{node.name} ({body} lines)")
    assert not long, long

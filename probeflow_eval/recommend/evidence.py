"""Reading a ``recommend`` output directory back: its file names, the request, the JSON stages (each read by
:func:`read_stage` against its schema), and the closed-loop evidence (every confirmation run directory's
records, one summary per solver, and each solver's role)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from probeflow_eval.recommend.config import RecommendConfig
from probeflow_eval.recommend.decide import Objective

REQUEST, STAGES, SCREEN, SHORTLIST, DECISION, REPORT = (
    "recommend.json",
    "stages.json",
    "screen.json",
    "shortlist.json",
    "decision.json",
    "report.md",
)
TIMING_SUMMARY = "timing/summary.json"
#: the run directories of the stages, besides confirm/*: all must come from one checkpoint
RUN_STAGES = ("timing", "record")


def confirm_dirs(out: Path) -> list[Path]:
    """The confirmation stage's run directories: the reference first, the Euler rungs by n, the shortlist."""
    confirm = Path(out) / "confirm"
    rungs = sorted(confirm.glob("euler_*"), key=lambda p: int("".join(filter(str.isdigit, p.name)) or 0))
    return [d for d in [confirm / "reference", *rungs, confirm / "screened"] if (d / "manifest.json").is_file()]


def evidence(out: Path) -> tuple[list[Any], list[Any], dict[str, str]]:
    """Every confirmation record, one summary per solver (labelled as its run spelled it), and each solver's role
    ("screened" for the shortlist, "euler" for the rest; the decision marks the reference). Refused when the
    stages were made with different checkpoints."""
    from probeflow_eval.report.markdown import load_runs
    from probeflow_eval.results.aggregate import summarize
    from probeflow_eval.run.rundir import read_manifest

    dirs = confirm_dirs(out)
    records, manifests = load_runs(dirs)
    runs = [Path(out) / name for name in RUN_STAGES if (Path(out) / name / "manifest.json").is_file()]
    check_one_policy(out, {**{d: read_manifest(d) for d in runs}, **dict(zip(dirs, manifests))})
    labels = {s["spec"]: s["label"] for m in manifests for s in m.get("solvers", [])}
    roles = {}
    for d, m in zip(dirs, manifests):
        for s in m.get("solvers", []):
            roles[s["spec"]] = "screened" if d.name == "screened" else "euler"
    return records, summarize(records, labels=labels), roles


def check_one_policy(out: Path, manifests: dict[Path, dict[str, Any]]) -> None:
    """ValueError when the stages' manifests pin different checkpoints (or some pin one and some none)."""
    groups: dict[str, list[str]] = {}
    for d, m in manifests.items():
        pin = m.get("policy_pin") or {}
        held = pin.get("sha256") or pin.get("location") or pin.get("spec")
        what = f"sha256 {held[:12]}" if pin.get("sha256") else f"{held}" if held else "no policy pin"
        groups.setdefault(what, []).append(Path(d).relative_to(out).as_posix())
    if len(groups) > 1:
        said = "; ".join(f"{', '.join(names)}: {what}" for what, names in groups.items())
        raise ValueError(
            f"{out}'s stages were made with different checkpoints ({said}); a decision on them would mix "
            "policies: rerun the recommendation into another --out"
        )


def read_request(out: Path) -> dict[str, Any]:
    request = read_stage(out, REQUEST)
    if request is None:
        raise ValueError(f"{out} is not a recommend output directory (no {REQUEST})")
    return request


def config_of(request: dict[str, Any]) -> RecommendConfig:
    """The RecommendConfig a stored request holds (one :func:`read_stage` checked)."""
    fields = dict(request["config"])
    fields["objective"] = Objective(**fields["objective"])
    for name in ("tasks", "calibration_seeds", "confirm_seeds"):
        fields[name] = tuple(fields[name])
    return RecommendConfig(**fields)


# ------------------------------------------------------------------ the JSON stages' schemas
@dataclasses.dataclass(frozen=True)
class Maybe:
    """``shape``, or null."""

    shape: Any


@dataclasses.dataclass(frozen=True)
class MapOf:
    """An object whose every value is ``shape`` (any keys)."""

    shape: Any


class Closed(dict):  # type: ignore[type-arg]
    """An object with exactly these keys (a plain dict shape allows others)."""


_WORDS = {str: "a string", int: "an integer", float: "a number", bool: "true or false", dict: "an object"}
_POINT = {"spec": str, "nfe": float, "error_mean": float, "error_p95": float}
_OBJECTIVE = Closed(name=str, budget=Maybe(float))
_CONFIG = Closed(
    {
        **{k: str for k in ("policy", "suite", "reference", "protocol")},
        **{k: int for k in ("episodes", "max_steps", "max_candidates")},
        **{k: [int] for k in ("calibration_seeds", "confirm_seeds")},
        "tasks": [str],
        "objective": _OBJECTIVE,
        "quick": bool,
        **{k: str for k in ("latency?", "execution?")},
        "control_hz?": float,
    }
)


@dataclasses.dataclass(frozen=True)
class StageFile:
    shape: Any
    expected: str  #: what the file holds, in words
    remedy: str  #: what to do when it is damaged


RECOMPUTED = "it is recomputed from the run directories: delete it and rerun the same command"
STAGE_FILES = {
    REQUEST: StageFile(
        {"version": int, "config": _CONFIG},
        'the request `recommend` wrote ({"version": 1, "config": {"policy", "suite", "tasks", ...}})',
        "it is the request this directory was made for and cannot be recomputed: restore it, or use another --out",
    ),
    STAGES: StageFile(
        MapOf(float),
        "an object of stage name -> wall seconds",
        "it only adds up wall times: delete it to start the count again (no result is lost)",
    ),
    SCREEN: StageFile(
        {
            "reference": str,
            **{k: [int] for k in ("fit_seeds", "test_seeds")},
            **{k: int for k in ("fit_chunks", "test_chunks")},
            **{k: [_POINT] for k in ("euler_fit", "euler_test")},
            "families": MapOf([_POINT]),
        },
        "the offline screen (reference, seeds, chunk counts, the Euler curves and every family's points)",
        f"{RECOMPUTED} (from record/, offline: minutes)",
    ),
    SHORTLIST: StageFile(
        {
            "euler_steps": int,
            "nfe_budget": Maybe(float),
            "picks": [{"family": str, "why": str, "fit": _POINT, "test": Maybe(_POINT)}],
        },
        'the shortlist ({"euler_steps", "nfe_budget", "picks": [{"family", "why", "fit", "test"}]})',
        f"{RECOMPUTED} (from screen.json and record/, offline)",
    ),
    TIMING_SUMMARY: StageFile(
        {"throughput?": Maybe({"wall_s?": Maybe(float)})},
        "a run summary (its throughput's wall_s feeds the estimate)",
        "delete it: the estimate then counts no start-up time (no result is lost)",
    ),
}


def read_stage(out: Path, name: str) -> Any:
    """``out/name`` (a :data:`STAGE_FILES` name) checked against its schema; None when it is not there.
    ValueError naming the file, what is wrong, what it should hold, and what to do."""
    path, spec = Path(out) / name, STAGE_FILES[name]
    if not path.exists() and not path.is_symlink():
        return None
    try:
        data = json.loads(path.read_bytes())
    except OSError as err:
        problem = f"unreadable: {err.strerror or err}"
    except ValueError as err:
        problem = f"not JSON: {err}"
    else:
        problem = shape_problem(data, spec.shape)
    if problem is None:
        return data
    raise ValueError(f"{path} is damaged ({problem}); expected {spec.expected}; {spec.remedy}")


def shape_problem(value: Any, shape: Any, at: str = "") -> str | None:
    """The first place where ``value`` does not have ``shape``, in words; None when it has it."""
    if isinstance(shape, Maybe):
        return None if value is None else shape_problem(value, shape.shape, at)
    if isinstance(shape, (MapOf, list)):
        kind, items = (dict, "items") if isinstance(shape, MapOf) else (list, "")
        if not isinstance(value, kind):
            return _got(value, "an object" if kind is dict else "a list", at)
        pairs = value.items() if kind is dict else enumerate(value)
        inner = shape.shape if isinstance(shape, MapOf) else shape[0]
        return next((p for k, v in pairs if (p := shape_problem(v, inner, _at(at, k, items)))), None)
    if isinstance(shape, dict):
        return _object_problem(value, shape, at)
    number = shape is float and isinstance(value, (int, float))
    if (number or isinstance(value, shape)) and (shape is bool or not isinstance(value, bool)):
        return None
    return _got(value, _WORDS.get(shape, shape.__name__), at)


def _object_problem(value: Any, shape: dict[str, Any], at: str) -> str | None:
    if not isinstance(value, dict):
        return _got(value, "an object", at)
    for key, inner in shape.items():
        name = key.rstrip("?")
        if name not in value:
            if key.endswith("?"):
                continue
            return f"{at or 'the file'} has no {name!r}"
        if problem := shape_problem(value[name], inner, _at(at, name, "keys")):
            return problem
    extra = sorted(set(value) - {k.rstrip("?") for k in shape}) if isinstance(shape, Closed) else []
    return f"{at or 'the file'} has unknown key(s) {', '.join(map(repr, extra))}" if extra else None


def _at(at: str, key: Any, kind: str) -> str:
    if isinstance(key, int):
        return f"{at}[{key}]"
    return f"{at}[{json.dumps(key)}]" if kind == "items" else f"{at}.{key}" if at else str(key)


def _got(value: Any, expected: str, at: str) -> str:
    words = {dict: "an object", list: "a list", type(None): "null"}
    shown = words.get(type(value)) or f"{json.dumps(value)[:40]}"
    return f"{at or 'the file'} is {shown}, expected {expected}"

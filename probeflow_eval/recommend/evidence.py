"""Reading a ``recommend`` output directory back: its file names, the request, and the closed-loop evidence
(every confirmation run directory's records, one summary per solver, and each solver's role)."""

from __future__ import annotations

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


def confirm_dirs(out: Path) -> list[Path]:
    """The confirmation stage's run directories: the reference first, the Euler rungs by n, the shortlist."""
    confirm = Path(out) / "confirm"
    rungs = sorted(confirm.glob("euler_*"), key=lambda p: int("".join(filter(str.isdigit, p.name)) or 0))
    return [d for d in [confirm / "reference", *rungs, confirm / "screened"] if (d / "manifest.json").is_file()]


def evidence(out: Path) -> tuple[list[Any], list[Any], dict[str, str]]:
    """Every confirmation record, one summary per solver (labelled as its run spelled it), and each solver's role
    ("screened" for the shortlist, "euler" for the rest; the decision marks the reference)."""
    from probeflow_eval.aggregate import summarize
    from probeflow_eval.report import load_runs

    dirs = confirm_dirs(out)
    records, manifests = load_runs(dirs)
    labels = {s["spec"]: s["label"] for m in manifests for s in m.get("solvers", [])}
    roles = {}
    for d, m in zip(dirs, manifests):
        for s in m.get("solvers", []):
            roles[s["spec"]] = "screened" if d.name == "screened" else "euler"
    return records, summarize(records, labels=labels), roles


def read_request(out: Path) -> dict[str, Any]:
    path = Path(out) / REQUEST
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{out} is not a recommend output directory ({REQUEST}: {err})") from None


def config_of(request: dict[str, Any]) -> RecommendConfig:
    """The RecommendConfig a stored request holds."""
    fields = dict(request["config"])
    fields["objective"] = Objective(**fields["objective"])
    for name in ("tasks", "calibration_seeds", "confirm_seeds"):
        fields[name] = tuple(fields[name])
    return RecommendConfig(**fields)

"""The package's shape: a short root, and pipelines stacked in floors, each importing only from the floors below
it (docs/layout.md). An import that runs back up a floor, or a new module at the root, fails here."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "probeflow_eval"
#: each top-level part of the package and its floor (docs/layout.md)
FLOORS = {
    "core": 1,
    "solvers": 2,
    "envs": 2,
    "results": 3,
    "policies": 3,
    "run": 4,
    "offline": 5,
    "demos": 5,
    "report": 6,
    "recommend": 7,
    "cli": 8,
    "__main__": 9,
    "__init__": 9,
}


def _part(module: str) -> str | None:
    """The top-level part of ``probeflow_eval.X...``, or None for another package."""
    head, _, rest = module.partition(".")
    return rest.split(".")[0] if head == "probeflow_eval" and rest else None


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):  # function-level imports count too
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            if node.module == "probeflow_eval":
                found.update(f"probeflow_eval.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


def test_the_package_root_holds_at_most_six_modules():
    root = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(root) <= 6, root
    assert {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()} <= set(FLOORS)


def test_every_import_runs_down_a_floor_or_stays_in_its_part():
    back_up = []
    for path in PACKAGE.rglob("*.py"):
        part = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for module in _imports(path):
            target = _part(module)
            if target is None or target == part:
                continue
            if FLOORS[target] >= FLOORS[part]:
                back_up.append(
                    f"{path.relative_to(PACKAGE)} (floor {FLOORS[part]}) imports {module} ({FLOORS[target]})"
                )
    assert not back_up, "\n".join(sorted(back_up))

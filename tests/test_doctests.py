"""The ``>>>`` examples in the package's docstrings run, so the usage they show cannot rot.

Every module holding an example is found by scanning the package, so a new example is tested without
editing a list here. Examples that build a simulator are marked like the other simulator tests.
"""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

import probeflow_eval

PACKAGE = Path(probeflow_eval.__file__).parent
#: modules whose examples build a LIBERO scene (several seconds each)
SLOW = {"probeflow_eval.demos.experts.libero"}


def _modules_with_examples() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if ">>>" in path.read_text():
            parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


MODULES = _modules_with_examples()


def test_the_package_has_examples():
    assert len(MODULES) >= 6, MODULES


@pytest.mark.sim
@pytest.mark.parametrize("name", [pytest.param(m, marks=pytest.mark.slow) if m in SLOW else m for m in MODULES])
def test_docstring_examples_run(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write (a run directory) write here
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, report=True)
    assert result.attempted > 0 and result.failed == 0, (
        f"{result.failed} of {result.attempted} examples in {name} failed"
    )

"""The solver registry and the spec strings the CLI speaks: ``NAME[:key=value,...]``."""

from __future__ import annotations

import difflib
from typing import Any

from probeflow_eval.core.registry import Registry
from probeflow_eval.solvers._base import Solver, coerce_option

SOLVERS: Registry[type[Solver]] = Registry("solver")


def register_solver(name: str):
    """Class decorator: ``@register_solver("euler")`` makes the class reachable by name and spec."""

    def add(cls: type[Solver]) -> type[Solver]:
        cls.name = name
        return SOLVERS.register(name)(cls)

    return add


def list_solvers() -> list[str]:
    return SOLVERS.names()


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """Split ``"probeflow:epsilon=0.008,probe_dt=0.5"`` into ``("probeflow", {"epsilon": "0.008", ...})``."""
    expected = "expected NAME or NAME:key=value,... (e.g. 'euler:n=50')"
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"malformed solver spec {spec!r}: {expected}")
    name, sep, rest = spec.strip().partition(":")
    name = name.strip()
    if not name:
        raise ValueError(f"malformed solver spec {spec!r}: missing solver name; {expected}")
    options: dict[str, str] = {}
    if sep and not rest.strip():
        raise ValueError(f"malformed solver spec {spec!r}: nothing after ':'; {expected}")
    for item in rest.split(",") if sep else []:
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise ValueError(f"malformed solver spec {spec!r}: {item.strip()!r} is not key=value; {expected}")
        if key in options:
            raise ValueError(f"malformed solver spec {spec!r}: option {key!r} given twice")
        options[key] = value
    return name, options


def make_solver(spec: str, **options: Any) -> Solver:
    """Build a solver from a name or spec string, with keyword options on top.

    >>> make_solver("probeflow", epsilon=0.008) == make_solver("probeflow:epsilon=0.008")
    True
    """
    name, spec_options = parse_spec(spec)
    cls = SOLVERS.get(name)
    infos = {info.name: info for info in cls.options()}
    for key in set(spec_options) & set(options):
        raise ValueError(f"option {key!r} of solver {name!r} given both in the spec and as a keyword")
    values: dict[str, Any] = {}
    for key, value in {**spec_options, **options}.items():
        if key not in infos:
            msg = f"unknown option {key!r} for solver {name!r}; expected one of: {', '.join(infos)}"
            close = difflib.get_close_matches(key, list(infos), n=1)
            raise ValueError(msg + (f" (did you mean {close[0]!r}?)" if close else ""))
        values[key] = coerce_option(name, infos[key], value)
    return cls(**values)


def canonical_spec(spec: str) -> str:
    """``make_solver(spec).spec`` (the key of stored results), or ``spec`` itself for a stored spec this version no
    longer parses."""
    try:
        return make_solver(spec).spec
    except ValueError:
        return spec

"""Strict JSON for everything the project writes: NaN and +-inf become ``null`` (the JSON spec has no NaN).

Python's ``json`` writes bare ``NaN`` tokens by default, which strict parsers (JavaScript's ``JSON.parse``,
``jq``, most databases) reject. Writers go through :func:`dumps`; typed readers map ``null`` back to NaN
where a field is a float.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (at any depth in dicts, lists and tuples) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` that never writes NaN/Infinity (they become null)."""
    return json.dumps(finite(obj), allow_nan=False, **kwargs)


def nan_if_none(value: Any) -> float:
    """The reader's half: a float field stored as null is NaN again."""
    return math.nan if value is None else float(value)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, never through a link (``probeflow_eval.core._io.write_text``)."""
    from probeflow_eval.core._io import write_text

    write_text(path, text)

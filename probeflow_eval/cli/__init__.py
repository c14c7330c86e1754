"""The ``probeflow-eval`` command line: one module per command group (``run``, ``recommend``, ``offline``,
``demos``, ``report``, ``registries``), registered in help panels by ``_app``; ``_common`` holds the exit codes, the
one error boundary and the flags derived from declared settings.

Each command is flags -> its config -> one library call. The names below load on first use, so importing this
package costs nothing: ``python -m probeflow_eval.cli`` imports it before its ``__main__`` can set the quiet
Ctrl-C of the entry point, and the app's imports (typer, torch) must come after that.
"""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_LAZY = {
    "app": "_app",
    "main": "_app",
    **dict.fromkeys(("boundary", "config_flags", "run_flags"), "_common"),
    **dict.fromkeys(
        ("EXIT_OK", "EXIT_FAULT", "EXIT_REFUSED", "EXIT_UNDECIDED", "EXIT_CLOSED_PIPE", "EXIT_INTERRUPTED"), "_common"
    ),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_LAZY)

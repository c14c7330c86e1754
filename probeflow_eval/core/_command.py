"""The one writer of reproducing command lines, and of the ``[default: ...]`` a flag's help shows.

Every command's config writes its own line through :func:`command_line` (``RunConfig.command``,
``CollectConfig.command``, ``TrainConfig.command``, ...), so every stored or printed line is shell-quoted the
same way and pastes back into a shell as it was run.
"""

from __future__ import annotations

import shlex
from collections.abc import Iterable
from typing import Any

from rich.markup import escape


def command_line(subcommand: str, flags: Iterable[tuple[str, Any]] = (), positional: Iterable[Any] = ()) -> str:
    """``probeflow-eval SUBCOMMAND POSITIONAL... FLAG VALUE...``, every word shell-quoted.

    A value of True writes the bare flag (a switch); None or False leaves the flag out; anything else is
    written as ``str(value)``, so a config formats values it wants spelled otherwise (``f"{x:g}"``) itself.
    """
    words = ["probeflow-eval", *subcommand.split(), *map(str, positional)]
    for flag, value in flags:
        if value is True:
            words.append(flag)
        elif value is not None and value is not False:
            words += [flag, str(value)]
    return " ".join(shlex.quote(w) for w in words)


def with_default(help_text: str, default: Any) -> str:
    """``help_text`` with the ``[default: ...]`` Typer shows, for options whose CLI default is None ("not given").

    Typer shows no default for None, and its help is rich markup, so the bracket is escaped.
    """
    if default is None or default is False or default == () or "default:" in help_text:
        return help_text
    shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
    return f"{help_text} {escape(f'[default: {shown}]')}"

"""A setting declared once: a dataclass field that carries its command-line flag, its help, the type the flag
takes and a parser from the raw value. The command-line flags (``cli._common.config_flags``), a config's
``resolve`` from raw values, and the help defaults are derived from the fields, so adding a setting is a field and
its use."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from probeflow_eval.core._command import with_default

#: ``parse(raw, context) -> value``: a raw command-line value (a comma list, a spec string) into the field's value
Parse = Callable[[Any, Any], Any]


def setting(default: Any, flag: str, help: str, *, cli: Any = str, parse: Parse | None = None, **kwargs: Any) -> Any:
    """A config field declared as a setting: ``flag`` (``--name``, or ``--on/--off`` for a bool switch), ``help``,
    ``cli`` the type the flag takes, ``parse`` for raw values that are not already the field's."""
    metadata = {"flag": flag, "help": help, "cli": cli, "parse": parse}
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


@dataclasses.dataclass(frozen=True)
class Declared:
    """One declared setting of a config class, as the command line takes it."""

    name: str
    flag: str
    cli: Any  #: the type its flag takes
    help: str  #: with the field's default, as ``--help`` shows it
    parse: Parse | None


def declared(cls: type) -> list[Declared]:
    """The declared settings of the dataclass ``cls``, in field order (fields declared without ``setting`` are left
    out)."""
    return [
        Declared(f.name, f.metadata["flag"], f.metadata["cli"], _help(f), f.metadata["parse"])
        for f in dataclasses.fields(cls)
        if "flag" in f.metadata
    ]


def parse_given(cls: type, raw: dict[str, Any], context: Any = None) -> dict[str, Any]:
    """The values of ``raw`` that were given (not None), each through its setting's ``parse``; TypeError for a name
    that is no setting of ``cls``."""
    settings = {d.name: d for d in declared(cls)}
    unknown = sorted(set(raw) - set(settings))
    if unknown:
        raise TypeError(f"{cls.__name__} has no setting(s) {', '.join(unknown)}")
    given = {k: v for k, v in raw.items() if v is not None}
    for name in list(given):
        parse = settings[name].parse
        if parse is not None:
            given[name] = parse(given[name], context)
    return given


def _help(field: dataclasses.Field) -> str:
    default = field.default if field.default is not dataclasses.MISSING else None
    if field.metadata["cli"] is bool and "/" in field.metadata["flag"]:
        return field.metadata["help"]  # a switch's help names both spellings; typer shows the default itself
    return with_default(field.metadata["help"], default).strip()

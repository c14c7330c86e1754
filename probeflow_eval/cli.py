"""The ``probeflow-eval`` command line."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    name="probeflow-eval",
    help="Pick the flow solver for your policy: success rate and latency, measured.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Pick the flow solver for your policy: success rate and latency, measured."""


@app.command("solvers")
def solvers_command() -> None:
    """List the registered solvers with their options and defaults (spec: NAME[:key=value,...])."""
    from probeflow_eval.solvers import SOLVERS

    table = Table(title="Registered solvers", show_lines=True)
    table.add_column("name", style="bold")
    table.add_column("what it is")
    table.add_column("options (default)")
    for name, cls in SOLVERS.items():
        opts = "\n".join(
            f"{o.name}: {o.type.__name__} = {_show(o.default)}  [dim]{o.doc}[/dim]" for o in cls.options()
        )
        table.add_row(name, cls.summary(), opts)
    Console().print(table)


def _show(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def main() -> None:
    app()


if __name__ == "__main__":
    main()

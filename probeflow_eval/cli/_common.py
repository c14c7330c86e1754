"""What every command shares: the exit codes, the one error boundary, and the run flags derived from
``RunConfig``'s fields."""

from __future__ import annotations

import errno
import functools
import os
import signal
import sys
from collections.abc import Callable
from typing import Any

import typer

#: Exit codes, the same for every command (docs/reliability.md "Exit codes"). EXIT_UNDECIDED: ``recommend``
#: finished, but its evidence cannot separate candidates, so it names no spec (its last line says so; a script's
#: ``set -e`` stops there instead of passing that line on as a solver).
EXIT_OK, EXIT_FAULT, EXIT_REFUSED, EXIT_UNDECIDED = 0, 1, 2, 3
#: The reader of stdout went away (``| head``): 128 + SIGPIPE, what a shell reports for any program it stopped.
EXIT_CLOSED_PIPE = 128 + signal.SIGPIPE
EXIT_INTERRUPTED = 128 + signal.SIGINT
#: OSErrors that mean the user named a path that cannot be used (refused), not a machine fault mid-work.
_BAD_PATH = {
    errno.ENOENT,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.EACCES,
    errno.EPERM,
    errno.ELOOP,
    errno.EROFS,
    errno.ENAMETOOLONG,
}


def _one_line(err: BaseException) -> str:
    text = str(err)
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        text = f"{err.filename}: {err.strerror}"
    return " ".join(text.split())


def boundary(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The one error boundary of every command: the project's errors and OSError become one line on stderr.

    Bad input (ValueError, a missing file, a missing optional dependency, a path that cannot be used) exits 2;
    a machine fault during the work (a full disk, an I/O error) or a diverged training exits 1. A bug still
    shows its traceback, so it can be reported. A reader that stopped reading (``| head -1``) ends the command
    with 141 and nothing on stderr, as a shell reports any program SIGPIPE stopped; a Ctrl-C before the command's
    own handler is in place (``run``'s and ``collect``'s clean stop) is one line and 130.
    """
    from probeflow_eval.envs import MissingDependencyError

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except BrokenPipeError as err:
            if not _reader_gone():
                typer.echo(f"error: {_one_line(err)}", err=True)  # a pipe of the work's own (a worker's)
                raise typer.Exit(EXIT_FAULT) from None
            raise typer.Exit(EXIT_CLOSED_PIPE) from None
        except (ValueError, MissingDependencyError, OSError, FloatingPointError) as err:
            typer.echo(f"error: {_one_line(err)}", err=True)
            raise typer.Exit(_exit_code(err)) from None
        except KeyboardInterrupt:  # a Ctrl-C before a command's own handler (run's, collect's) is in place
            typer.echo("interrupted", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    return wrapper


def _reader_gone() -> bool:
    """True when stdout or stderr is a pipe whose reader closed it (``| head -1``): stopping to read is normal,
    so the command leaves quietly. Python's "Note on SIGPIPE": the closed stream's descriptor is pointed at
    devnull, so the buffered rest is dropped there at exit instead of raising again."""
    import select

    gone = []
    for stream in (sys.stdout, sys.stderr):
        try:
            fd = stream.fileno()
            poll = select.poll()
            poll.register(fd, select.POLLOUT)
            if any(events & select.POLLERR for _, events in poll.poll(0)):  # a pipe with no reader left
                gone.append(fd)
        except (AttributeError, OSError, ValueError):  # no descriptor (a test's capture), or closed
            continue
    for fd in gone:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    return bool(gone)


def _exit_code(err: BaseException) -> int:
    if isinstance(err, (FileNotFoundError, PermissionError, NotADirectoryError, IsADirectoryError)):
        return EXIT_REFUSED
    if isinstance(err, OSError):
        return EXIT_REFUSED if err.errno in _BAD_PATH else EXIT_FAULT
    return EXIT_FAULT if isinstance(err, FloatingPointError) else EXIT_REFUSED


#: where --help lists the run settings of a command
RUN_PANEL = "Run settings (each declared once, on its RunConfig field)"


def config_flags(
    config: type, *, exclude: tuple[str, ...] = (), only: tuple[str, ...] | None = None, panel: str | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The command takes every setting declared on the dataclass ``config`` (``core._settings.setting``: flag,
    type, help and default once, on the field) but ``exclude`` (or just those in ``only``) as a flag, listed under
    ``panel`` in --help, and receives them as one ``settings`` dict of raw values (None: not given) for the config's
    ``resolve``. A new setting is a new field: every command using this gets its flag."""
    import inspect
    import typing

    from probeflow_eval.core._settings import declared

    chosen = [d for d in declared(config) if d.name not in exclude and (only is None or d.name in only)]

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        hints = typing.get_type_hints(fn)
        own = [p for p in inspect.signature(fn).parameters.values() if p.name != "settings"]
        arguments = [p for p in own if isinstance(p.default, typer.models.ArgumentInfo)]
        flags = [
            inspect.Parameter(
                d.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=typer.Option(None, d.flag, help=d.help, rich_help_panel=panel),
            )
            for d in chosen
        ]
        params = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in arguments]
        params += flags + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if p not in arguments]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            settings = {p.name: kwargs.pop(p.name) for p in flags}
            return fn(settings=settings, **kwargs)

        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        command.__annotations__ = {**hints, **{d.name: d.cli | None for d in chosen}}
        return command

    return wrap


def run_flags(
    *, exclude: tuple[str, ...] = (), only: tuple[str, ...] | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """:func:`config_flags` of ``RunConfig``: a command's run settings, declared on its fields in run/config.py."""
    from probeflow_eval.run.config import RunConfig

    return config_flags(RunConfig, exclude=exclude, only=only, panel=RUN_PANEL)


def _run_option(name: str) -> object:
    """A ``run``/``sweep`` option with the flag and help its RunConfig field declares; None is "not given", so the
    field's default (shown in the help) is the only one."""
    from probeflow_eval.run.config import flag_help

    flag, help_text = flag_help(name)
    return typer.Option(None, flag, help=help_text)


_WORKERS = typer.Option(1, "--workers", help="worker processes, one torch thread each (results do not depend on it)")
_BACKEND = typer.Option("local", "--backend", help="local (worker processes) or ray (RAY_ADDRESS, else a local Ray)")

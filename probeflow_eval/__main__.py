"""The ``probeflow-eval`` entry point (the console script, ``python -m probeflow_eval``, and
``python -m probeflow_eval.cli``): a quiet Ctrl-C is in place before the command line's imports start.

Importing the command line takes seconds (typer, rich, torch, the solvers); a Ctrl-C in that window would
otherwise print a ``KeyboardInterrupt`` traceback from deep inside some import. Here, with nothing but the
standard library loaded, SIGINT is set to leave with one line on stderr and exit 130 (nothing has been done yet,
so there is nothing to keep). Once the app is imported Python's own handler is back, so a command sees
``KeyboardInterrupt`` (its error boundary turns it into one line and 130; ``run`` and ``collect`` install their
own handlers for a clean stop).
"""

from __future__ import annotations

import os
import signal

#: 128 + SIGINT, as a shell reports a process that Ctrl-C stopped (README "Exit codes").
EXIT_INTERRUPTED = 128 + signal.SIGINT


def _interrupted_while_starting(signum: int, frame: object) -> None:
    os.write(2, b"\ninterrupted while starting; nothing was done\n")  # no buffered stream inside a handler
    os._exit(EXIT_INTERRUPTED)  # mid-import: nothing to flush or clean up, and nothing must print after this


def main() -> None:
    """Quiet Ctrl-C, then import the command line and run it (raises SystemExit with the command's code)."""
    quiet = signal.getsignal(signal.SIGINT) is signal.default_int_handler  # not when started with SIGINT ignored
    if quiet:
        signal.signal(signal.SIGINT, _interrupted_while_starting)
    from probeflow_eval.cli import app

    if quiet:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    app()


if __name__ == "__main__":
    main()

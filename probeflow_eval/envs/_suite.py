"""What every env suite shares: task names, task groups, option checks and the suite registry.

A suite is a named set of tasks that all build behind one normalised Gymnasium interface (see
``probeflow_eval.envs``). Suites are registered as zero-argument loaders, so listing suites never imports a
simulator, and a suite whose optional dependency is missing fails with the pip extra to install.
"""

from __future__ import annotations

import abc
import difflib
import importlib
from collections.abc import Callable, Mapping
from types import ModuleType
from typing import TYPE_CHECKING, Any, ClassVar

from probeflow_eval.registry import Registry

if TYPE_CHECKING:
    import gymnasium

#: The selection that means every task of a suite.
ALL = "all"


class MissingDependencyError(ImportError):
    """An optional simulator package is not installed; the message names the pip extra that installs it."""


def require(module: str, *, extra: str) -> ModuleType:
    """Import ``module`` or fail with the ``pip install 'probeflow-eval[extra]'`` line that provides it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        raise MissingDependencyError(
            f"{module!r} is not installed (needed by this env suite); "
            f"install it with: pip install 'probeflow-eval[{extra}]'"
        ) from err


def _unknown(kind: str, name: object, valid: list[str]) -> str:
    msg = f"unknown {kind} {name!r}; expected one of: {', '.join(valid)}"
    close = difflib.get_close_matches(str(name), valid, n=1)
    return msg + (f" (did you mean {close[0]!r}?)" if close else "")


class Suite(abc.ABC):
    """A named set of tasks; ``make`` builds one task as a ``gymnasium.Env`` with the shared interface.

    Subclasses implement ``tasks``, ``instruction`` and ``_make`` and list their ``options``; names, options
    and selections are checked here, once, so every suite rejects bad input the same way.
    """

    name: ClassVar[str] = ""
    #: option name -> one line of help; ``make`` rejects any other keyword.
    options: ClassVar[Mapping[str, str]] = {}

    @abc.abstractmethod
    def tasks(self) -> list[str]:
        """Every task name, in the suite's canonical order."""

    def default_max_steps(self) -> int:
        """The suite's own episode step limit (what ``max_episode_steps`` defaults to)."""
        return 500

    def groups(self) -> dict[str, list[str]]:
        """Named task subsets (e.g. difficulty levels); none by default."""
        return {}

    @abc.abstractmethod
    def instruction(self, task: str) -> str:
        """The natural-language instruction a language-conditioned policy gets for ``task``."""

    @abc.abstractmethod
    def _make(self, task: str, seed: int | None, **options: Any) -> gymnasium.Env:
        """Build ``task``; the name and option names are already checked."""

    def make(self, task: str, seed: int | None = None, **options: Any) -> gymnasium.Env:
        """Build one task; ``seed`` is the seed of the first ``reset()`` that is given none."""
        self.check_task(task)
        for key in options:
            if key not in self.options:
                raise ValueError(_unknown(f"option for env suite {self.name!r}", key, list(self.options)))
        return self._make(task, seed, **options)

    def check_task(self, task: str) -> None:
        if task not in self.tasks():
            raise ValueError(_unknown(f"task of env suite {self.name!r}", task, self.tasks()))

    def resolve(self, selection: str) -> list[str]:
        """Turn ``"all"``, a group name or a comma list of tasks and groups into task names (no duplicates)."""
        groups = self.groups()
        if not isinstance(selection, str) or not selection.strip():
            raise ValueError(f"task selection must be {ALL!r}, a group or comma-separated tasks, got {selection!r}")
        chosen: dict[str, None] = {}  # an ordered set: keeps the order the user wrote
        for item in (part.strip() for part in selection.split(",")):
            if item == ALL:
                chosen.update(dict.fromkeys(self.tasks()))
            elif item in groups:
                chosen.update(dict.fromkeys(groups[item]))
            elif item in self.tasks():
                chosen[item] = None
            else:
                valid = [ALL, *groups, *self.tasks()]
                raise ValueError(_unknown(f"task or group of env suite {self.name!r}", item, valid))
        return list(chosen)


SuiteLoader = Callable[[], Suite]

#: Suite name -> loader. A loader imports the suite's module, so a missing dependency surfaces only on use.
SUITES: Registry[SuiteLoader] = Registry("env suite")
_loaded: dict[str, Suite] = {}


def register_suite(name: str) -> Callable[[SuiteLoader], SuiteLoader]:
    """Decorator for a zero-argument function that imports and returns the suite called ``name``."""
    return SUITES.register(name)


def get_suite(name: str) -> Suite:
    """The suite called ``name``, loaded once (suites hold no per-episode state)."""
    if name not in _loaded:
        suite = SUITES.get(name)()
        if suite.name != name:
            raise RuntimeError(f"the loader of env suite {name!r} returned a suite named {suite.name!r}")
        _loaded[name] = suite
    return _loaded[name]

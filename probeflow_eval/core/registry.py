"""One small registry type for every kind of named thing (solvers, env suites, policies).

A duplicate name is an error; an unknown name fails with the valid names and a "did you mean".
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


def unknown_message(kind: str, name: object, valid: Iterable[str]) -> str:
    """``unknown {kind} {name!r}; expected one of: ...``, plus a "did you mean" for a close valid name."""
    valid = list(valid)
    msg = f"unknown {kind} {name!r}; expected one of: {', '.join(valid)}"
    close = difflib.get_close_matches(str(name), valid, n=1)
    return msg + (f" (did you mean {close[0]!r}?)" if close else "")


class Registry(Generic[T]):
    """Maps lower_snake names to objects of one kind.

    >>> solvers = Registry("solver")
    >>> @solvers.register("euler")
    ... class Euler: ...
    >>> solvers.get("euler") is Euler
    True
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        if not name or name != name.strip() or not name.replace("_", "").isalnum() or name.lower() != name:
            raise ValueError(f"{self.kind} names are lower_snake identifiers, got {name!r}")

        def add(obj: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is already registered (by {self._entries[name]!r})")
            self._entries[name] = obj
            return obj

        return add

    def get(self, name: str) -> T:
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(self.unknown_message(name)) from None

    def unknown_message(self, name: object) -> str:
        return unknown_message(self.kind, name, self.names())

    def names(self) -> list[str]:
        return sorted(self._entries)

    def items(self) -> list[tuple[str, T]]:
        return sorted(self._entries.items())

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"

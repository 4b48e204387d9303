"""Named extension points: selection operators, problems, topologies, migration policies.

A ``Registry`` maps a job file's name (``ga.selection = "rank"``) to the object that
implements it. The job schema reads the names from the registry when it checks a job,
so a new entry is usable from a job file as soon as it is registered, and a name that
is not registered is refused at job load, never run as something else::

    from distga.ga import SELECTIONS

    @SELECTIONS.register("truncation")
    def truncation(fitness, n_select, rng, config):
        ...

This module imports nothing of distga: every layer may hold a registry.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Names to implementations, in the order they were registered.

    Parameters
    ----------
    key : the job key the names are given for (``"ga.selection"``), named in errors
    """

    def __init__(self, key: str) -> None:
        self.key = key
        self._entries: dict[str, T] = {}

    def register(self, name: str, entry: T | None = None) -> Callable[[T], T] | T:
        """Add ``entry`` under ``name`` and return it; without ``entry``, a decorator.

        A name given twice is a ``ValueError`` (a second entry would silently replace
        the first one, and with it every job's meaning of the name).
        """
        if not (isinstance(name, str) and name.isidentifier()):
            raise ValueError(f"{self.key}: a name must be an identifier; got {name!r}")

        def add(obj: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.key}: {name!r} is registered already")
            self._entries[name] = obj
            return obj

        return add if entry is None else add(entry)

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests that register an entry take it away again)."""
        self.get(name)
        del self._entries[name]

    def get(self, name: str) -> T:
        """The entry of ``name``, or a ``ValueError`` naming the key and the allowed names."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(self.refusal(name)) from None

    def refusal(self, name: object) -> str:
        """The one-line error for a name that is not registered."""
        return f"{self.key}: unknown {name!r}; allowed: {', '.join(self._entries)}"

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.key!r}: {', '.join(self._entries)})"

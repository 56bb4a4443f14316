"""The one registry type behind every named family of the project: inference backends and
particle moves here, plant types and controllers in ``bcr_torch`` (same registration, lookup,
listing and error for an unknown name).

A ``dict`` subclass, so ``name in REGISTRY``, ``REGISTRY[name]`` and iteration keep working
for code that treats it as the plain mapping it used to be.
"""

from __future__ import annotations

import difflib
from typing import Generic, TypeVar

__all__ = ["Registry", "did_you_mean"]

T = TypeVar("T")


class Registry(dict, Generic[T]):
    """Named entries of one kind.

    Args:
        what: the name of the setting that picks an entry, for messages
            (``"posterior.backend"``, ``"plant.type"``).
        error: the exception raised for an unknown or repeated name (a ``ValueError``
            subclass of the owning package, naming the setting).
        entries: the initial ``{name: entry}``.
    """

    def __init__(self, what: str, error: type[Exception], entries: dict[str, T] | None = None):
        super().__init__(entries or {})
        self.what, self.error = what, error

    def register(self, name: str, entry: T) -> T:
        """Add ``entry`` under ``name`` (once); returns it."""
        if name in self:
            raise self.error(f"{self.what} {name!r} is already registered")
        self[name] = entry
        return entry

    def lookup(self, name: str) -> T:
        """The entry ``name``, or the registry's error listing the valid names (and the
        closest one for a misspelt name: ``did you mean 'ngvi'?``)."""
        if not isinstance(name, str) or name not in self:
            raise self.error(f"{self.what} must be one of {', '.join(self)}; got {name!r}"
                             f"{did_you_mean(name, self)}")
        return self[name]

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order (``bcr list``'s order)."""
        return tuple(self)


def did_you_mean(name, choices) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``choices`` to a misspelt ``name``
    (difflib's ratio >= 0.6), else ``""``."""
    if not isinstance(name, str):
        return ""
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""

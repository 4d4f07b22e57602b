"""Name -> factory registries whose lookup error lists every valid name.

Factories are given as "module:attribute" strings and imported on first use, so registering the
MJX or Meta-World envs costs nothing until one of them is made.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Dict, Union


class UnknownNameError(ValueError):
    """A name that no registry entry carries; the message lists the valid names."""


class Registry:
    def __init__(self, kind: str):
        self.kind = kind
        self._entries: Dict[str, Union[str, Callable[..., Any]]] = {}

    def register(self, name: str, factory: Union[str, Callable[..., Any]]) -> None:
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = factory

    def unregister(self, name: str) -> None:
        """Removes an entry (a plug-in's, say); unknown names raise UnknownNameError."""
        del self._entries[self.check(name)]

    def names(self) -> list:
        return sorted(self._entries)

    def check(self, name: str) -> str:
        if name not in self._entries:
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}; valid {self.kind}s: {', '.join(self.names())}")
        return name

    def get(self, name: str) -> Callable[..., Any]:
        factory = self._entries[self.check(name)]
        if isinstance(factory, str):
            module_name, attr = factory.split(":")
            factory = getattr(importlib.import_module(module_name), attr)
            self._entries[name] = factory
        return factory

    def __contains__(self, name: str) -> bool:
        return name in self._entries

"""Registries of extension points that are modules of a package (experiments, benchmarks).

Each module of the package decorates its entry with :meth:`Registry.register`;
:meth:`Registry.entries` imports every module of the package once (so a new entry is one new
file and no other edit) and returns what registered. The command line looks names up in a
registry and keeps no list of its own. Nothing is imported until an entry is asked for, so
building the command line stays fast.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError

__all__ = ["Entry", "Registry"]


@dataclass(frozen=True)
class Entry:
    """A registered entry.

    Attributes:
        name: the name on the command line (``torchikkt reproduce NAME``, ``bench NAME``).
        summary: one line for the command's ``list``.
        run: the entry point; what it takes and returns is the registry's contract.
        options: the extra command-line options it takes (e.g. ``("shapes",)``).
        module: the module that registered it.
    """

    name: str
    summary: str
    run: Callable[..., Any]
    options: tuple[str, ...] = ()
    module: str = ""


class Registry:
    """Name -> :class:`Entry` for the modules of one package.

    Args:
        kind: what an entry is, for messages (``"experiment"``).
        package: the package whose modules register (``"torchikkt.experiments"``).
        skip: modules of the package that are not entries (shared helpers).
        lister: the command that lists the entries, for messages.
    """

    def __init__(self, kind: str, package: str, skip: Iterable[str], lister: str) -> None:
        self.kind, self.package, self.lister = kind, package, lister
        self.skip = frozenset(skip) | {"registry"}
        self.known: dict[str, Entry] = {}
        """Entries of the modules imported so far (see :meth:`entries`)."""

    def register(
        self, name: str, summary: str, options: tuple[str, ...] = ()
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: register ``run`` as the entry ``name``.

        Raises:
            ConfigError: another module already registered that name.
        """

        def deco(run: Callable[..., Any]) -> Callable[..., Any]:
            old = self.known.get(name)
            if old is not None and old.module != run.__module__:
                raise ConfigError(f"{self.kind} {name!r} is registered twice ({old.module})")
            self.known[name] = Entry(name, summary, run, tuple(options), run.__module__)
            return run

        return deco

    def entries(self) -> dict[str, Entry]:
        """Every entry of the package, sorted by name (imports its modules on first call)."""
        package = importlib.import_module(self.package)
        for info in pkgutil.iter_modules(package.__path__):
            if not info.name.startswith("_") and info.name not in self.skip:
                importlib.import_module(f"{self.package}.{info.name}")
        return dict(sorted(self.known.items()))

    def get(self, name: str) -> Entry:
        """The entry ``name``.

        Raises:
            ConfigError: no such entry (the message lists the known ones).
        """
        known = self.entries()
        if name not in known:
            raise ConfigError(
                f"unknown {self.kind} {name!r}; known: {', '.join(known)} "
                f"(`{self.lister}` describes them)"
            )
        return known[name]

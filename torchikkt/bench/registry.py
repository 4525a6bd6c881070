"""The benchmarks of ``torchikkt bench``: each module registers its own.

A module of :mod:`torchikkt.bench` decorates its command-line entry with
:func:`register_benchmark`; :func:`benchmarks` imports every module of the package once (a
new benchmark is one new file) and returns the registry. The command line looks names up
here and keeps no list of its own. An entry prints its table as rows come and returns the
rows (``--json`` writes them).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError

__all__ = ["BENCHMARKS", "Benchmark", "benchmarks", "get_benchmark", "register_benchmark"]


@dataclass(frozen=True)
class Benchmark:
    """A registered benchmark.

    Attributes:
        name: the name on the command line (``torchikkt bench NAME``).
        summary: one line for ``torchikkt bench list``.
        run: ``run(**options) -> rows``; prints its table while it runs.
        options: the command-line options it takes besides ``--json`` (e.g. ``("seeds",)``).
        module: the module that registered it.
    """

    name: str
    summary: str
    run: Callable[..., list[dict[str, Any]]]
    options: tuple[str, ...] = ()
    module: str = ""


BENCHMARKS: dict[str, Benchmark] = {}
"""Name -> :class:`Benchmark` of the modules imported so far (see :func:`benchmarks`)."""

_NOT_BENCHMARKS = {"registry"}


def register_benchmark(
    name: str, summary: str, options: tuple[str, ...] = ()
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register ``run`` as the benchmark ``name``.

    Raises:
        ConfigError: another module already registered that name.
    """

    def deco(run: Callable[..., Any]) -> Callable[..., Any]:
        old = BENCHMARKS.get(name)
        if old is not None and old.module != run.__module__:
            raise ConfigError(f"benchmark {name!r} is registered twice ({old.module})")
        BENCHMARKS[name] = Benchmark(name, summary, run, tuple(options), run.__module__)
        return run

    return deco


def benchmarks() -> dict[str, Benchmark]:
    """Every benchmark of :mod:`torchikkt.bench` (imports its modules on first call)."""
    from .. import bench as package

    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_") and info.name not in _NOT_BENCHMARKS:
            importlib.import_module(f"{package.__name__}.{info.name}")
    return dict(sorted(BENCHMARKS.items()))


def get_benchmark(name: str) -> Benchmark:
    """The benchmark ``name``.

    Raises:
        ConfigError: no such benchmark (the message lists the known ones).
    """
    known = benchmarks()
    if name not in known:
        raise ConfigError(
            f"unknown benchmark {name!r}; known: {', '.join(known)} "
            f"(`torchikkt bench list` describes them)"
        )
    return known[name]

"""The experiments of ``torchikkt reproduce``: each module registers its own.

A module of :mod:`torchikkt.experiments` decorates its entry point with
:func:`register_experiment`; :func:`experiments` imports every module of the package once
(so a new module needs no edit anywhere else) and returns the registry. The command line
looks the name up here instead of keeping a list of its own.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError


@dataclass(frozen=True)
class Experiment:
    """A registered experiment.

    Attributes:
        name: the name on the command line (``torchikkt reproduce NAME``).
        summary: one line for ``torchikkt reproduce list``.
        run: ``run(json_path=None, out_dir=..., quick=False, **options) -> rows``.
        options: the extra command-line options it takes (e.g. ``("shapes",)``).
        module: the module that registered it.
    """

    name: str
    summary: str
    run: Callable[..., Any]
    options: tuple[str, ...] = ()
    module: str = ""


EXPERIMENTS: dict[str, Experiment] = {}
"""Name -> :class:`Experiment` of the modules imported so far (see :func:`experiments`)."""

_NOT_EXPERIMENTS = {"common", "registry", "robot_common"}


def register_experiment(
    name: str, summary: str, options: tuple[str, ...] = ()
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register ``run`` as the experiment ``name``.

    Raises:
        ConfigError: another module already registered that name.
    """

    def deco(run: Callable[..., Any]) -> Callable[..., Any]:
        old = EXPERIMENTS.get(name)
        if old is not None and old.module != run.__module__:
            raise ConfigError(f"experiment {name!r} is registered twice ({old.module})")
        EXPERIMENTS[name] = Experiment(name, summary, run, tuple(options), run.__module__)
        return run

    return deco


def experiments() -> dict[str, Experiment]:
    """Every experiment of :mod:`torchikkt.experiments` (imports its modules on first call)."""
    from .. import experiments as package

    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_") and info.name not in _NOT_EXPERIMENTS:
            importlib.import_module(f"{package.__name__}.{info.name}")
    return dict(sorted(EXPERIMENTS.items()))


def get_experiment(name: str) -> Experiment:
    """The experiment ``name``.

    Raises:
        ConfigError: no such experiment (the message lists the known ones).
    """
    known = experiments()
    if name not in known:
        raise ConfigError(
            f"unknown experiment {name!r}; known: {', '.join(known)} "
            f"(`torchikkt reproduce list` describes them)"
        )
    return known[name]

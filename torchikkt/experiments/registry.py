"""The experiments of ``torchikkt reproduce``: each module registers its own.

A module of :mod:`torchikkt.experiments` decorates its entry point with
:func:`register_experiment`; :func:`experiments` imports every module of the package once
(so a new module needs no edit anywhere else) and returns the registry
(:class:`torchikkt.registry.Registry`). The command line looks the name up here instead of
keeping a list of its own. An experiment's ``run`` takes ``run(json_path=None,
out_dir=..., quick=False, **options)`` and returns its table rows.
"""

from __future__ import annotations

from ..registry import Entry, Registry

__all__ = ["EXPERIMENTS", "Experiment", "experiments", "get_experiment", "register_experiment"]

Experiment = Entry
"""A registered experiment (:class:`torchikkt.registry.Entry`)."""

REGISTRY = Registry(
    "experiment",
    "torchikkt.experiments",
    skip={"common", "robot_common"},
    lister="torchikkt reproduce list",
)
EXPERIMENTS = REGISTRY.known
"""Name -> :class:`Experiment` of the modules imported so far (see :func:`experiments`)."""
register_experiment = REGISTRY.register
experiments = REGISTRY.entries
get_experiment = REGISTRY.get

"""The benchmarks of ``torchikkt bench``: each module registers its own.

A module of :mod:`torchikkt.bench` decorates its command-line entry with
:func:`register_benchmark`; :func:`benchmarks` imports every module of the package once (a
new benchmark is one new file) and returns the registry
(:class:`torchikkt.registry.Registry`). The command line looks names up here and keeps no
list of its own. An entry's ``run(**options)`` prints its table as rows come and returns
the rows (``--json`` writes them).
"""

from __future__ import annotations

from ..registry import Entry, Registry

__all__ = ["BENCHMARKS", "Benchmark", "benchmarks", "get_benchmark", "register_benchmark"]

Benchmark = Entry
"""A registered benchmark (:class:`torchikkt.registry.Entry`)."""

REGISTRY = Registry("benchmark", "torchikkt.bench", skip=(), lister="torchikkt bench list")
BENCHMARKS = REGISTRY.known
"""Name -> :class:`Benchmark` of the modules imported so far (see :func:`benchmarks`)."""
register_benchmark = REGISTRY.register
benchmarks = REGISTRY.entries
get_benchmark = REGISTRY.get

"""Training learned costs with Lightning: modules, the demo DataModule, the LightningCLI entry.

This subpackage is the only part of torchikkt that imports ``lightning``, and only when one
of the names below is used: ``import torchikkt.train.cli`` (for
:func:`~torchikkt.train.cli.wants_lightning`) stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DemoDataModule": ".data",
    "EvaluationCallback": ".evaluation",
    "KKTModule": ".module",
    "KernelCostModule": ".cost_modules",
    "LinearCostModule": ".cost_modules",
    "NeuralCostModule": ".cost_modules",
    "ProblemSpec": ".module",
    "demo_mean_guess": ".module",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

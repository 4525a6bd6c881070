"""Baseline IOC / imitation methods to compare inverse KKT against.

* :mod:`~torchikkt.baselines.cioc`: continuous inverse optimal control (Levine & Koltun 2012),
  the Laplace-approximated likelihood of the demos under a squared-feature cost.
"""

from .cioc import CIOCObjective, CIOCResult, fit_cioc

__all__ = [
    "CIOCObjective",
    "CIOCResult",
    "fit_cioc",
]

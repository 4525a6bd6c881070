"""The inverse KKT side: active sets and multipliers, the KKT loss, the exact and nonlinear fits."""

from .loss import KKTLoss, KKTOutput
from .multipliers import ActiveSet, Projector, RankDeficientWarning, active_sets
from .nonlinear import fit, fit_nonlinear
from .qp import FitResult, fit_linear

__all__ = [
    "ActiveSet",
    "FitResult",
    "KKTLoss",
    "KKTOutput",
    "Projector",
    "RankDeficientWarning",
    "active_sets",
    "fit",
    "fit_linear",
    "fit_nonlinear",
]

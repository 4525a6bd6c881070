"""Costs as ``nn.Module``s: squared features with weight maps (kernel and neural costs join)."""

from .base import Cost, Residual
from .curvature import DemoDerivatives
from .kernel import KernelCost
from .neural import NeuralCost
from .squared import SquaredFeatureCost
from .weights import (
    WEIGHT_MAPS,
    Direct,
    Gaussian,
    LinearMap,
    RBFTime,
    Shared,
    WeightMap,
    make_weight_map,
)

__all__ = [
    "WEIGHT_MAPS",
    "Cost",
    "DemoDerivatives",
    "Direct",
    "Gaussian",
    "KernelCost",
    "NeuralCost",
    "LinearMap",
    "RBFTime",
    "Residual",
    "Shared",
    "SquaredFeatureCost",
    "WeightMap",
    "make_weight_map",
]

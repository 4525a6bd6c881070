"""Costs as ``nn.Module``s: squared features with weight maps (kernel and neural costs join)."""

from .base import Cost, Residual
from .kernel import (
    KernelCost,
    KernelFit,
    WidthSearch,
    cross_validate_width,
    fit_kernel,
    kernel_omega,
    tangent_curvature,
)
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
    "Direct",
    "Gaussian",
    "KernelCost",
    "KernelFit",
    "NeuralCost",
    "WidthSearch",
    "cross_validate_width",
    "fit_kernel",
    "kernel_omega",
    "tangent_curvature",
    "LinearMap",
    "RBFTime",
    "Residual",
    "Shared",
    "SquaredFeatureCost",
    "WeightMap",
    "make_weight_map",
]

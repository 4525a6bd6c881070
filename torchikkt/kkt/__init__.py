"""The inverse KKT side: active sets and multipliers, the KKT loss, the exact and nonlinear fits.

Besides the fits of squared-feature costs (:mod:`~torchikkt.kkt.exact`,
:mod:`~torchikkt.kkt.nonlinear`): the exact fit and width cross-validation of the kernel cost
(:mod:`~torchikkt.kkt.kernel`), the trajectory-space (GLS) estimator for noisy demos, with or
without constraints (:mod:`~torchikkt.kkt.gls`), and the fit that corrects noisy demos to exact
KKT points of the learned cost (:mod:`~torchikkt.kkt.corrected`); and the check that demos are
isolated minima of a learned cost (:mod:`~torchikkt.kkt.minima`); the closed-form fit and plan of
a reference-tracking cost (:mod:`~torchikkt.kkt.tracking`) and leave-one-demo-out selection of
a protocol on training demos (:mod:`~torchikkt.kkt.select`).
"""

from ..fit_options import FitOptions
from .corrected import CorrectedFit, fit_corrected, plan_sensitivity
from .design import Design, design_cost, slot_weights, weight_errors
from .discovery import FeatureSelection, SelectionStep, select_features
from .exact import FitResult, PoorFitWarning, fit_linear
from .gls import ConstraintCurvature, GLSResult, fit_gls, gls_objective
from .identifiability import Identifiability, identifiability
from .joint import (
    JointFitResult,
    ParameterIdentifiability,
    UnidentifiableParametersError,
    UnidentifiableParametersWarning,
    fit_joint,
    reduced_residual,
)
from .kernel import (
    KernelFit,
    WidthSearch,
    cross_validate_width,
    fit_kernel,
    kernel_omega,
    tangent_curvature,
)
from .loss import KKTLoss, KKTOutput
from .minima import FlatCostWarning, check_isolated_minima
from .multipliers import (
    ActiveSet,
    Projector,
    RankDeficientWarning,
    active_sets,
    multipliers_by_constraint,
)
from .nonlinear import fit, fit_nonlinear
from .planned import PlannedScore, PlannedValidation, planned_error
from .select import Selection, leave_one_demo_out
from .tracking import TrackingFit, acceleration_operator, fit_tracking, plan_tracking

__all__ = [
    "FeatureSelection",
    "PlannedScore",
    "PlannedValidation",
    "SelectionStep",
    "planned_error",
    "select_features",
    "ActiveSet",
    "ConstraintCurvature",
    "CorrectedFit",
    "Design",
    "FitOptions",
    "FitResult",
    "FlatCostWarning",
    "GLSResult",
    "Identifiability",
    "JointFitResult",
    "KKTLoss",
    "KKTOutput",
    "KernelFit",
    "ParameterIdentifiability",
    "PoorFitWarning",
    "Projector",
    "RankDeficientWarning",
    "Selection",
    "TrackingFit",
    "UnidentifiableParametersError",
    "UnidentifiableParametersWarning",
    "WidthSearch",
    "acceleration_operator",
    "active_sets",
    "check_isolated_minima",
    "cross_validate_width",
    "design_cost",
    "fit",
    "fit_corrected",
    "plan_sensitivity",
    "fit_gls",
    "fit_joint",
    "fit_kernel",
    "fit_linear",
    "fit_tracking",
    "fit_nonlinear",
    "gls_objective",
    "identifiability",
    "kernel_omega",
    "leave_one_demo_out",
    "plan_tracking",
    "reduced_residual",
    "multipliers_by_constraint",
    "slot_weights",
    "tangent_curvature",
    "weight_errors",
]

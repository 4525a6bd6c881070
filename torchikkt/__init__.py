"""torchikkt: learn trajectory costs from demonstrations with Inverse KKT, then plan with them.

The public API; everything else is internal. Shapes are batch first:
trajectories ``(B, T+1, n)`` including the fixed ``x_0``, scenes ``(B, p)``.
"""

from . import deprecation
from .costs import (
    Cost,
    Direct,
    Gaussian,
    LinearMap,
    RBFTime,
    Shared,
    SquaredFeatureCost,
    WeightMap,
)
from .demos import DemoDataset, DemoSet, collate_demos
from .errors import (
    ConfigError,
    ConstraintViolationError,
    DegenerateFeaturesError,
    DemoValidationError,
    IKKTError,
    InputFileError,
    MissingDependencyError,
    NonFiniteError,
    OutputPathError,
    QPSolveError,
    RobotModelError,
    SchemaError,
    ShapeError,
)
from .fit_options import FitOptions
from .kkt import (
    FitResult,
    FlatCostWarning,
    KKTLoss,
    KKTOutput,
    PoorFitWarning,
    RankDeficientWarning,
    fit,
    fit_linear,
    fit_nonlinear,
)

# The planner is ``torchikkt.plan.plan``: exporting the function here would shadow the
# ``torchikkt.plan`` subpackage (``import torchikkt.plan.solver`` would then fail).
from .plan import (
    Planner,
    PlanNotConvergedError,
    PlanNotConvergedWarning,
    PlanOptions,
    PlanResult,
    make_demos,
)
from .problem import (
    Acceleration,
    DiscreteDynamics,
    FinalState,
    Function,
    Linear,
    Problem,
    Scaled,
    StartFromRestWarning,
    StateTarget,
    Term,
    Velocity,
)

__version__ = "0.2.0"

deprecation.install()

__all__ = [
    "Acceleration",
    "ConfigError",
    "ConstraintViolationError",
    "Cost",
    "DegenerateFeaturesError",
    "DemoDataset",
    "DemoSet",
    "DemoValidationError",
    "Direct",
    "DiscreteDynamics",
    "FinalState",
    "FitOptions",
    "FitResult",
    "FlatCostWarning",
    "Function",
    "Gaussian",
    "IKKTError",
    "InputFileError",
    "KKTLoss",
    "KKTOutput",
    "Linear",
    "LinearMap",
    "MissingDependencyError",
    "NonFiniteError",
    "OutputPathError",
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "Planner",
    "PlanResult",
    "PoorFitWarning",
    "Problem",
    "Scaled",
    "StartFromRestWarning",
    "QPSolveError",
    "RBFTime",
    "RankDeficientWarning",
    "RobotModelError",
    "SchemaError",
    "ShapeError",
    "Shared",
    "SquaredFeatureCost",
    "StateTarget",
    "Term",
    "Velocity",
    "WeightMap",
    "__version__",
    "collate_demos",
    "fit",
    "fit_linear",
    "fit_nonlinear",
    "make_demos",
]

"""torchikkt: learn trajectory costs from demonstrations with Inverse KKT, then plan with them.

The public API; everything else is internal. Shapes are batch first:
trajectories ``(B, T+1, n)`` including the fixed ``x_0``, scenes ``(B, p)``.

The names are imported on first use (a module ``__getattr__``), so ``import torchikkt`` and
the command line's ``--help`` do not load torch; ``from torchikkt import fit`` and
``torchikkt.fit`` work as before, and so does ``torchikkt.kkt`` without an import of it.
"""

import importlib
from typing import TYPE_CHECKING, Any

from . import deprecation

if TYPE_CHECKING:  # the real imports, for type checkers and IDEs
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
        DemoOutlierError,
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

_EXPORTS: dict[str, str] = {
    "Cost": "costs",
    "Direct": "costs",
    "Gaussian": "costs",
    "LinearMap": "costs",
    "RBFTime": "costs",
    "Shared": "costs",
    "SquaredFeatureCost": "costs",
    "WeightMap": "costs",
    "DemoDataset": "demos",
    "DemoSet": "demos",
    "collate_demos": "demos",
    "ConfigError": "errors",
    "ConstraintViolationError": "errors",
    "DegenerateFeaturesError": "errors",
    "DemoOutlierError": "errors",
    "DemoValidationError": "errors",
    "IKKTError": "errors",
    "InputFileError": "errors",
    "MissingDependencyError": "errors",
    "NonFiniteError": "errors",
    "OutputPathError": "errors",
    "QPSolveError": "errors",
    "RobotModelError": "errors",
    "SchemaError": "errors",
    "ShapeError": "errors",
    "FitOptions": "fit_options",
    "FitResult": "kkt",
    "FlatCostWarning": "kkt",
    "KKTLoss": "kkt",
    "KKTOutput": "kkt",
    "PoorFitWarning": "kkt",
    "RankDeficientWarning": "kkt",
    "fit": "kkt",
    "fit_linear": "kkt",
    "fit_nonlinear": "kkt",
    "PlanNotConvergedError": "plan",
    "PlanNotConvergedWarning": "plan",
    "PlanOptions": "plan",
    "PlanResult": "plan",
    "Planner": "plan",
    "make_demos": "plan",
    "Acceleration": "problem",
    "DiscreteDynamics": "problem",
    "FinalState": "problem",
    "Function": "problem",
    "Linear": "problem",
    "Problem": "problem",
    "Scaled": "problem",
    "StartFromRestWarning": "problem",
    "StateTarget": "problem",
    "Term": "problem",
    "Velocity": "problem",
}
"""Public name -> the submodule it lives in (imported when the name is first used)."""

__all__ = [
    "Acceleration",
    "ConfigError",
    "ConstraintViolationError",
    "Cost",
    "DegenerateFeaturesError",
    "DemoDataset",
    "DemoOutlierError",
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


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
        globals()[name] = value  # later uses skip this function
        return value
    if not name.startswith("_"):
        # a subpackage not imported yet (``torchikkt.kkt`` after ``import torchikkt``)
        try:
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

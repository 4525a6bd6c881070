"""Planning: the forward problem, constrained trajectory optimization.

:func:`plan` solves ``min f(x, y) s.t. h = 0, g ≤ 0`` for a batch of scenes by augmented
Lagrangian with a Gauss-Newton inner loop on block-banded matrices
(:class:`BlockBandedMatrix`) and a final KKT polish; :func:`make_demos` turns plans into a
:class:`~torchikkt.demos.DemoSet`; :func:`bench_plan` compares the planner with SLSQP.
"""

from .banded import BlockBandedMatrix, scalar_bandwidth, window_gram
from .bench import arm_problem, bench_banded_solve, bench_plan, scipy_plan
from .demos import make_demos
from .solver import (
    STATUSES,
    PlanNotConvergedError,
    PlanNotConvergedWarning,
    PlanOptions,
    PlanResult,
    kkt_residuals,
    plan,
)

__all__ = [
    "STATUSES",
    "BlockBandedMatrix",
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "PlanResult",
    "arm_problem",
    "bench_banded_solve",
    "bench_plan",
    "kkt_residuals",
    "make_demos",
    "plan",
    "scalar_bandwidth",
    "scipy_plan",
    "window_gram",
]

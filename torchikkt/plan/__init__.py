"""Planning: the forward problem, constrained trajectory optimization.

:func:`plan` solves ``min f(x, y) s.t. h = 0, g ≤ 0`` for a batch of scenes by augmented
Lagrangian with a Gauss-Newton inner loop on block-banded matrices
(:class:`BlockBandedMatrix`) and a final KKT polish; :func:`make_demos` turns plans into a
:class:`~torchikkt.demos.DemoSet`; :func:`bench_plan` compares the planner with SLSQP.

Modules: ``options`` (:class:`PlanOptions`, :class:`PlanResult`), ``model`` (evaluation of
cost and constraints), ``augmented`` (the augmented-Lagrangian outer and inner loops),
``polish`` (the KKT polish), ``backends`` (linear-algebra backends behind
:class:`~torchikkt.plan.backends.LinearSolver`, with a registry), ``banded`` (the block-banded
matrix), ``solver`` (:func:`plan`, :func:`kkt_residuals`).
"""

from . import backends
from .backends import LinearSolver, backend_names, get_backend, register_backend
from .banded import BlockBandedMatrix, scalar_bandwidth, window_gram
from .bench import arm_problem, bench_banded_solve, bench_plan, scipy_plan
from .demos import make_demos
from .solver import (
    STATUSES,
    Planner,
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
    "LinearSolver",
    "PlanNotConvergedError",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "Planner",
    "PlanResult",
    "arm_problem",
    "backend_names",
    "backends",
    "bench_banded_solve",
    "bench_plan",
    "get_backend",
    "kkt_residuals",
    "make_demos",
    "plan",
    "register_backend",
    "scalar_bandwidth",
    "scipy_plan",
    "window_gram",
]

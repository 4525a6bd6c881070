"""Planning: the forward problem, constrained trajectory optimization.

:func:`plan` solves ``min f(x, y) s.t. h = 0, g ≤ 0`` for a batch of scenes by augmented
Lagrangian with a Gauss-Newton inner loop on block-banded matrices
(:class:`BlockBandedMatrix`) and a final KKT polish; :func:`make_demos` turns plans into a
:class:`~torchikkt.demos.DemoSet`. Its benchmarks live in :mod:`torchikkt.bench`.

Modules: ``options`` (:class:`PlanOptions`, :class:`PlanResult`); the evaluation kernel,
``model`` (:class:`~torchikkt.plan.model.Model`: cost and constraints of a planning call),
``evaluation`` (an evaluation and its functions: violation, merit, Lagrangian gradient) and
``affine`` (affine terms stacked into constant sparse matrices); ``augmented`` (the
augmented-Lagrangian outer and inner loops), ``polish`` (the KKT polish), ``interior``,
``interior_kkt`` and ``interior_search`` (the primal-dual interior-point method of
``PlanOptions(method="interior")``: its iterations, its condensed banded step, its filter
line search), ``convex`` (the convex-QP path); ``backends`` (linear-algebra backends behind
:class:`~torchikkt.plan.backends.LinearSolver`, with a registry: every factorization and
solve), ``banded`` (the block-banded matrix), ``band_layout`` (its LAPACK storage maps),
``caches`` (the bounded module caches, :func:`clear_caches`), ``solver`` (:func:`plan`,
:func:`kkt_residuals`; a solve's inputs in ``inputs``; when :func:`plan` reuses a planner,
``structure_key``).
"""

from . import backends
from .backends import LinearSolver, backend_names, get_backend, register_backend
from .banded import BlockBandedMatrix, scalar_bandwidth, window_gram
from .caches import clear_caches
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
    "backend_names",
    "backends",
    "clear_caches",
    "get_backend",
    "kkt_residuals",
    "make_demos",
    "plan",
    "register_backend",
    "scalar_bandwidth",
    "window_gram",
]


def __getattr__(name: str):
    # names that moved out (the benchmarks to torchikkt.bench, arm_problem to torchikkt.tasks)
    from ..deprecation import moved_attribute

    return moved_attribute(__name__, name)

"""Shared test utilities: tolerances per dtype, finite-difference Jacobians, exact demo makers.

Everything here is independent of the library code it is used to check: Jacobians come from
central finite differences or ``torch.autograd.functional``, and optimal demonstrations come
from solving the KKT linear system of the (quadratic) forward problem directly.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import nn

from torchikkt.costs import Cost, SquaredFeatureCost
from torchikkt.problem import (
    Acceleration,
    Function,
    Linear,
    Problem,
    StateTarget,
    Term,
    Velocity,
)

F64 = torch.float64
F32 = torch.float32


# --------------------------------------------------------------------------------------------
# tolerances, in one place
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tol:
    """Tolerances of one dtype.

    Attributes:
        fd_eps: step of central finite differences.
        fd_atol: absolute tolerance of a finite-difference Jacobian check.
        rtol, atol: "equal up to rounding" comparisons of computed quantities.
        weights: relative error allowed on recovered weights.
        loss: absolute tolerance of a KKT loss that should vanish (normalized weights).
    """

    fd_eps: float
    fd_atol: float
    rtol: float
    atol: float
    weights: float
    loss: float


TOL: dict[torch.dtype, Tol] = {
    F64: Tol(fd_eps=1e-6, fd_atol=1e-8, rtol=1e-9, atol=1e-11, weights=1e-6, loss=1e-16),
    F32: Tol(fd_eps=1e-3, fd_atol=2e-2, rtol=1e-5, atol=1e-5, weights=1e-3, loss=1e-8),
}


def assert_close(actual, expected, dtype: torch.dtype = F64, *, rtol=None, atol=None, msg=""):
    """``torch.testing.assert_close`` with the tolerances of ``dtype`` (overridable)."""
    tol = TOL[dtype]
    torch.testing.assert_close(
        torch.as_tensor(actual, dtype=F64),
        torch.as_tensor(expected, dtype=F64),
        rtol=tol.rtol if rtol is None else rtol,
        atol=tol.atol if atol is None else atol,
        msg=(lambda m: f"{msg}\n{m}") if msg else None,
    )


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """``‖a - b‖ / ‖b‖`` in float64."""
    a, b = torch.as_tensor(a, dtype=F64), torch.as_tensor(b, dtype=F64)
    return float((a - b).norm() / b.norm())


# --------------------------------------------------------------------------------------------
# finite differences
# --------------------------------------------------------------------------------------------


def fd_jacobian(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, eps: float
) -> torch.Tensor:
    """Central differences of ``fn`` with respect to the free states ``x_{1:T}``.

    Args:
        fn: ``x (B, T+1, n) -> (B, M)``; demo ``b`` of the output may depend only on demo
            ``b`` of the input (so all demos are perturbed at once).
        x: ``(B, T+1, n)``; ``x_0`` is never perturbed.
        eps: step.

    Returns:
        ``(B, M, T*n)``, column ``(s - 1) * n + j`` is ``∂/∂x_s[j]``.
    """
    _, t1, n = x.shape
    cols = []
    for s in range(1, t1):
        for j in range(n):
            xp, xm = x.clone(), x.clone()
            xp[:, s, j] += eps
            xm[:, s, j] -= eps
            cols.append((fn(xp) - fn(xm)) / (2.0 * eps))
    return torch.stack(cols, dim=-1)


def fd_window_jacobian(term: Term, xw: torch.Tensor, y: torch.Tensor, t, eps: float = 1e-6):
    """Central differences of ``term.value_and_jacobian``'s values in the last state of the
    windows ``xw (W, k+1, n)``: ``(W, m, n)``, column ``i`` is ``∂/∂x_t[i]`` (compare with
    ``jac[:, :, -1]`` of the analytic Jacobian)."""
    cols = []
    for i in range(xw.shape[-1]):
        step = torch.zeros_like(xw)
        step[:, -1, i] = eps
        plus = term.value_and_jacobian(xw + step, y, t)[0]
        minus = term.value_and_jacobian(xw - step, y, t)[0]
        cols.append((plus - minus) / (2 * eps))
    return torch.stack(cols, dim=-1)


def check_term_jacobian(term: Term, x: torch.Tensor, y: torch.Tensor, atol: float | None = None):
    """Assert that a term's ``WindowJacobian.to_dense()`` equals central finite differences.

    The reference differentiates the map of the full trajectory ``x_{1:T} -> values`` (every
    active step stacked), perturbing one entry of ``x_{1:T}`` at a time and never ``x_0``.

    Returns:
        The dense Jacobian ``(B, R*m, T*n)`` that was checked.
    """
    tol = TOL[x.dtype]
    b, t1, n = x.shape
    tv = term.evaluate(x, y)
    dense = tv.jacobian.to_dense()
    assert dense.shape == (b, tv.values.shape[1] * tv.values.shape[2], (t1 - 1) * n)

    def flat_values(xx):
        return term.evaluate(xx, y, jacobian=False).values.reshape(b, -1)

    ref = fd_jacobian(flat_values, x, tol.fd_eps)
    err = float((dense - ref).abs().max()) if dense.numel() else 0.0
    limit = tol.fd_atol if atol is None else atol
    assert err <= limit, f"{term!r}: Jacobian differs from finite differences by {err:.3e}"
    return dense


# --------------------------------------------------------------------------------------------
# exact optimal demonstrations of quadratic problems with affine constraints
# --------------------------------------------------------------------------------------------


class DemoConstructionError(AssertionError):
    """A generated demo does not have the structure the test needs (a bad test design)."""


def trajectory(x0: torch.Tensor, z: torch.Tensor, horizon: int) -> torch.Tensor:
    """``(1, T+1, n)`` trajectory from ``x_0 (n,)`` and the flat free states ``z (T*n,)``."""
    n = x0.numel()
    return torch.cat([x0.reshape(1, 1, n), z.reshape(1, horizon, n)], dim=1)


def quadratic_model(cost, x0: torch.Tensor, y: torch.Tensor, horizon: int):
    """``f(z) = ½ zᵀ H z + bᵀ z + c`` of a cost quadratic in ``z = x_{1:T}``.

    ``H`` and ``b`` come from ``torch.autograd.functional`` at ``z = 0``; the model is
    checked to be exact at a random point.

    Returns:
        ``H (Tn, Tn)``, ``b (Tn,)``.
    """
    n = x0.numel()

    def fz(z):
        return cost(trajectory(x0, z, horizon), y[None]).sum()

    z0 = torch.zeros(horizon * n, dtype=F64)
    hess = torch.autograd.functional.hessian(fz, z0)
    grad = torch.autograd.functional.jacobian(fz, z0)
    c = fz(z0).detach()
    zr = torch.linspace(-1.0, 1.5, horizon * n, dtype=F64).sin()
    model = 0.5 * zr @ hess @ zr + grad @ zr + c
    if not torch.allclose(fz(zr).detach(), model, rtol=1e-10, atol=1e-10):
        raise DemoConstructionError("the cost is not quadratic in x_{1:T}")
    return hess.detach(), grad.detach()


def affine_model(terms: Sequence[Term], x0: torch.Tensor, y: torch.Tensor, horizon: int):
    """``values(z) = J z + c`` of affine terms, rows stacked term by term.

    Returns:
        ``J (C, Tn)``, ``c (C,)`` and the labels ``(name, step, component)`` of the rows.
    """
    n = x0.numel()
    z0 = torch.zeros(horizon * n, dtype=F64)
    jacs, offs, labels = [z0.new_zeros(0, horizon * n)], [z0.new_zeros(0)], []
    for term in terms:
        steps = term.steps(horizon)
        m = term.output_dim(n)

        def vals(z, term=term):
            return term.evaluate(trajectory(x0, z, horizon), y[None], jacobian=False).values

        jac = torch.autograd.functional.jacobian(lambda z: vals(z).reshape(-1), z0)
        c = vals(z0).reshape(-1).detach()
        zr = torch.linspace(-1.0, 1.5, horizon * n, dtype=F64).cos()
        if not torch.allclose(vals(zr).reshape(-1), jac @ zr + c, rtol=1e-10, atol=1e-10):
            raise DemoConstructionError(f"constraint {term.name!r} is not affine in x_{{1:T}}")
        jacs.append(jac.reshape(-1, horizon * n))
        offs.append(c)
        labels += [(term.name, int(s), i) for s in steps.tolist() for i in range(m)]
    return torch.cat(jacs), torch.cat(offs), labels


def solve_equality_qp(hess, grad, jac, off):
    """``min ½ zᵀHz + bᵀz  s.t.  J z + c = 0`` by the KKT system.

    Returns:
        ``z`` and ``λ`` with ``H z + b + Jᵀ λ = 0`` (the sign convention of ``L = f + λᵀh``).
    """
    tn, c = hess.shape[0], jac.shape[0]
    kkt = torch.zeros(tn + c, tn + c, dtype=F64)
    kkt[:tn, :tn] = hess
    kkt[:tn, tn:] = jac.T
    kkt[tn:, :tn] = jac
    sol = torch.linalg.solve(kkt, torch.cat([-grad, -off]))
    z, lam = sol[:tn], sol[tn:]
    stat = hess @ z + grad + jac.T @ lam
    feas = jac @ z + off
    if float(stat.abs().max()) > 1e-10 or (feas.numel() and float(feas.abs().max()) > 1e-10):
        raise DemoConstructionError("the KKT system was not solved accurately")
    return z, lam


@dataclass
class Demos:
    """Exact optimal demos: ``x (D, T+1, n)``, ``y (D, p)``, per-demo multipliers by label."""

    x: torch.Tensor
    y: torch.Tensor
    multipliers: list[dict[tuple[str, int, int], float]]


def make_optimal_demos(
    problem: Problem,
    cost,
    x0: torch.Tensor,
    y: torch.Tensor,
    force_active: Sequence[tuple[str, int, int]] = (),
    margin: float = 1e-3,
) -> Demos:
    """Optimal trajectories of a quadratic cost under affine constraints, exactly.

    Equalities are always imposed. Inequality rows named in ``force_active`` are imposed as
    equalities (the active set by construction); the result is checked to be the optimum of
    the inequality-constrained problem: forced rows have multipliers ``> margin`` and every
    other inequality row has ``g < -margin``.

    Args:
        problem: the problem (its features are not used; ``cost`` is).
        cost: ``cost(x (1, T+1, n), y (1, p)) -> (1,)``, quadratic in ``x_{1:T}``.
        x0: ``(D, n)`` start states.
        y: ``(D, p)`` scenes.
        force_active: labels ``(name, step, component)`` of the active inequality rows.
        margin: strictness of the checks.
    """
    horizon = problem.horizon
    xs, lams = [], []
    for d in range(x0.shape[0]):
        hess, grad = quadratic_model(cost, x0[d], y[d], horizon)
        j_eq, c_eq, l_eq = affine_model(problem.equalities, x0[d], y[d], horizon)
        j_in, c_in, l_in = affine_model(problem.inequalities, x0[d], y[d], horizon)
        forced = [i for i, lab in enumerate(l_in) if lab in set(force_active)]
        if len(forced) != len(set(force_active)):
            raise DemoConstructionError(f"unknown inequality rows in {force_active}")
        jac = torch.cat([j_eq, j_in[forced]])
        off = torch.cat([c_eq, c_in[forced]])
        z, lam = solve_equality_qp(hess, grad, jac, off)
        lam_in = lam[len(l_eq) :]
        if lam_in.numel() and float(lam_in.min()) <= margin:
            raise DemoConstructionError(f"demo {d}: forced rows have multipliers {lam_in}")
        rest = [i for i in range(len(l_in)) if i not in forced]
        g = j_in @ z + c_in
        if rest and float(g[rest].max()) >= -margin:
            raise DemoConstructionError(f"demo {d}: an unforced inequality is not strictly met")
        xs.append(trajectory(x0[d], z, horizon)[0])
        labels = l_eq + [l_in[i] for i in forced]
        lams.append({lab: float(v) for lab, v in zip(labels, lam)})
    return Demos(torch.stack(xs), y.clone(), lams)


# --------------------------------------------------------------------------------------------
# a small point-mass skill with affine features and constraints
# --------------------------------------------------------------------------------------------

HORIZON, STATE_DIM, SCENE_DIM = 6, 2, 4
# y = (goal_x, goal_y, via_x, wall): the goal of the final state, a via point for x_3[0] and the
# position of a wall x_4[0] ≤ wall.


def point_features() -> list[Term]:
    """Linear / affine features of the point skill.

    The acceleration starts at step 2: at step 1 it reads ``(x_0, x_0, x_1)`` and would be the
    same feature as the velocity at step 1 (their Direct weights not identifiable).
    """
    return [
        Acceleration("acc", times=range(2, HORIZON + 1)),
        Velocity("vel"),
        StateTarget("goal", target=(0, 2), times="final"),
        StateTarget("via", indices=[0], target=(2, 3), times=[3]),
        Linear("lin", C=[[1.0, -1.0]], order=0, times="all"),
    ]


def point_equalities() -> list[Term]:
    """``x_2[1] = 0.4`` and ``x_3[1] - x_2[1] = 0.2`` (orders 0 and 1)."""
    return [
        Linear("pin", C=[[0.0, 1.0]], c=[-0.4], order=0, times=[2]),
        Linear("slide", C=[[0.0, -1.0, 0.0, 1.0]], c=[-0.2], order=1, times=[3]),
    ]


def wall(name: str = "wall", sign: float = 1.0) -> Term:
    """``sign * (x_4[0] - y[3]) ≤ 0`` (sign -1 is the flipped half-space)."""
    return Function(name, lambda xw, y: sign * (xw[0, 0:1] - y[3:4]), dim=1, order=0, times=[4])


def point_inequalities() -> list[Term]:
    """The wall at step 4 and a box ``|x| ≤ 5`` at every step (never active)."""
    box = Linear("box", C=[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], c=[-5.0] * 4)
    return [wall(), box]


def point_problem(kind: str, features: Sequence[Term] | None = None) -> Problem:
    """``kind``: ``"free"``, ``"eq"`` (equalities) or ``"ineq"`` (equalities + inequalities)."""
    feats = list(point_features() if features is None else features)
    eqs = point_equalities() if kind in ("eq", "ineq") else []
    ineqs = point_inequalities() if kind == "ineq" else []
    return Problem(HORIZON, STATE_DIM, feats, eqs, ineqs, scene_dim=SCENE_DIM)


def flipped_problem() -> Problem:
    """The wall as ``y[3] - x_4[0] ≤ 0``: active at the demos, but pulling the wrong way
    (its least-squares multiplier is negative)."""
    return Problem(
        HORIZON,
        STATE_DIM,
        point_features(),
        point_equalities(),
        [wall("floor", sign=-1.0), point_inequalities()[1]],
    )


def point_scenes(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random start states ``(D, 2)`` and scenes ``(D, 4)`` (the wall is set later)."""
    gen = torch.Generator().manual_seed(seed)
    x0 = torch.rand(count, STATE_DIM, generator=gen, dtype=F64) - 0.5
    goal = 1.0 + 2.0 * torch.rand(count, 2, generator=gen, dtype=F64)
    via = 2.0 * torch.rand(count, 1, generator=gen, dtype=F64) - 1.0
    return x0, torch.cat([goal, via, torch.zeros(count, 1, dtype=F64)], dim=1)


def set_hidden_weights(cost: SquaredFeatureCost, seed: int, zero: Sequence[str] = ()) -> None:
    """Random positive map parameters, scaled so that the slot weights sum to 1.

    Features named in ``zero`` get zero weight.
    """
    gen = torch.Generator().manual_seed(seed)
    q = cost.parameter_vector().numel()
    rho = 0.5 + torch.rand(q, generator=gen, dtype=F64)
    k = 0
    for f in cost.features:
        size = cost.maps[f.name].rho.numel()
        if f.name in zero:
            rho[k : k + size] = 0.0
        k += size
    cost.set_parameter_vector(rho)
    with torch.no_grad():
        total = float(cost.slot_weights().sum())
    cost.set_parameter_vector(rho / total)


def point_demos(
    kind: str, cost: SquaredFeatureCost, count: int = 4, seed: int = 0, wall_gap: float = 0.5
) -> tuple[Problem, Demos]:
    """Exact optimal demos of the point skill under ``cost`` (hidden weights already set).

    For ``kind="ineq"`` the wall is placed ``wall_gap`` inside the optimum without it, so it is
    active by construction with a positive multiplier (checked).
    """
    feats = cost.features
    x0, y = point_scenes(count, seed)
    if kind != "ineq":
        problem = point_problem(kind, feats)
        return problem, make_optimal_demos(problem, cost, x0, y)
    free = make_optimal_demos(point_problem("eq", feats), cost, x0, y)
    y = y.clone()
    y[:, 3] = free.x[:, 4, 0] - wall_gap
    problem = point_problem("ineq", feats)
    return problem, make_optimal_demos(problem, cost, x0, y, force_active=[("wall", 4, 0)])


def two_target_demos():
    """Two point targets ``a = y[0:2]``, ``b = y[2:4]`` at steps 1-3 and nothing else; 3 demos
    sit at ``0.3 a + 0.7 b`` on those steps (exact KKT points of ``w_a : w_b = 3 : 7`` per
    step) and anywhere later (no feature there).

    Returns:
        ``(features, problem, x, y)``.
    """
    feats = [
        StateTarget("a", target=(0, 2), times=[1, 2, 3]),
        StateTarget("b", target=(2, 4), times=[1, 2, 3]),
    ]
    problem = Problem(HORIZON, STATE_DIM, feats, scene_dim=4)
    gen = torch.Generator().manual_seed(0)
    y = torch.rand(3, 4, generator=gen, dtype=F64)
    x = torch.rand(3, HORIZON + 1, STATE_DIM, generator=gen, dtype=F64)
    x[:, 1:4] = (0.3 * y[:, :2] + 0.7 * y[:, 2:])[:, None]
    return feats, problem, x, y


def active_rows(problem: Problem, x0: torch.Tensor, y: torch.Tensor, z: torch.Tensor, tol: float):
    """Independent active set of one demo: equalities and inequalities with ``|g| ≤ tol``.

    Returns:
        ``J (C, Tn)`` (by autograd) and the labels of the rows.
    """
    j_eq, _, l_eq = affine_model(problem.equalities, x0, y, problem.horizon)
    j_in, c_in, l_in = affine_model(problem.inequalities, x0, y, problem.horizon)
    g = j_in @ z + c_in
    keep = [i for i in range(len(l_in)) if abs(float(g[i])) <= tol]
    return torch.cat([j_eq, j_in[keep]]), l_eq + [l_in[i] for i in keep]


def identifiability(cost: SquaredFeatureCost, problem: Problem, x, y, tol: float = 1e-6):
    """Singular values (descending) of the stacked projected ``G_d A`` over demos.

    ``∇ₓf = G_d A ρ`` is linear in the map parameters ``ρ``; column ``q`` is computed by
    autograd with ``ρ = e_q``. The active constraint directions are projected out. Exact demos
    give a smallest value ~0; the weights are identifiable when the second smallest is not.
    """
    saved = cost.parameter_vector().clone()
    q_count = saved.numel()
    horizon, n = problem.horizon, problem.state_dim
    blocks = []
    for d in range(x.shape[0]):
        z = x[d, 1:].reshape(-1).clone()
        cols = []
        for q in range(q_count):
            cost.set_parameter_vector(torch.eye(q_count, dtype=F64)[q])
            zz = z.clone().requires_grad_(True)
            val = cost(trajectory(x[d, 0], zz, horizon), y[d : d + 1]).sum()
            (g,) = torch.autograd.grad(val, zz)
            cols.append(g)
        ga = torch.stack(cols, dim=1)
        jac, _ = active_rows(problem, x[d, 0], y[d], z, tol)
        if jac.shape[0]:
            basis = torch.linalg.svd(jac.T, full_matrices=False)[0]
            ga = ga - basis @ (basis.T @ ga)
        blocks.append(ga.reshape(horizon * n, q_count))
    cost.set_parameter_vector(saved)
    return torch.linalg.svdvals(torch.cat(blocks))


@pytest.fixture
def restore_threads():
    """Fail a test whose experiment leaves torch's thread count changed."""
    threads = torch.get_num_threads()
    yield
    assert torch.get_num_threads() == threads, "an experiment left the thread count changed"


def load_json(path):
    with open(path) as fh:
        return json.load(fh)


# ------------------------------------------------------------------------------ planner
# small planning problems and an independent KKT check (tests/plan and the planner's users)


def convex_problem():
    """n=2, T=8: convex cost and constraints, some inequality rows active, some not."""
    horizon, n = 8, 2
    features = [
        Acceleration(from_rest=True),
        StateTarget("goal", target=(0, 2), times="final"),
        Linear("speed0", C=[[-1.0, 0.0, 1.0, 0.0]], order=1, times="all"),
        Function("quartic", lambda xw, y: xw[0] ** 2, dim=2, times=[2, 5, 8]),
    ]
    equalities = [
        StateTarget("via", indices=[0], target=(2, 3), times=[3]),
        Linear("plane", C=[[-0.5, 1.0]], times=[6]),
    ]
    centre = torch.tensor([0.5, 0.0], dtype=F64)
    inequalities = [
        Linear("ceiling", C=[[0.0, 1.0]], c=[-0.4], times="all"),
        Function("disc", lambda xw, y: (((xw[0] - centre) ** 2).sum() - 0.6**2).reshape(1), dim=1),
        Linear("floor", C=[[0.0, -1.0]], c=[-1.0], times="all"),  # never active
    ]
    problem = Problem(horizon, n, features, equalities, inequalities, scene_dim=3)
    cost = SquaredFeatureCost(
        features,
        horizon,
        weights={
            "goal": {"type": "shared", "init": 50.0},
            "speed0": {"type": "shared", "init": 0.3},
            "quartic": {"type": "shared", "init": 0.5},
        },
    )
    x0 = torch.tensor([[0.0, 0.0], [0.1, -0.1], [0.0, 0.2]], dtype=F64)
    y = torch.tensor([[1.0, 0.8, 0.3], [1.1, 0.7, 0.5], [0.9, 1.0, 0.2]], dtype=F64)
    return cost, problem, x0, y


def problem_3d():
    """n=3, T=6: equalities at two steps, a plane inequality, a velocity feature."""
    horizon, n = 6, 3
    features = [
        Acceleration(from_rest=True),
        Velocity(indices=[2]),
        StateTarget("goal", target=(0, 3), times="final"),
    ]
    equalities = [StateTarget("height", indices=[2], target=[0.2], times=[2, 4])]
    inequalities = [Linear("plane", C=[[1.0, 1.0, 1.0]], c=[-1.0], times="all")]
    problem = Problem(horizon, n, features, equalities, inequalities)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 20.0}})
    x0 = torch.zeros(2, n, dtype=F64)
    y = torch.tensor([[0.8, 0.6, 0.1], [0.2, 0.3, 0.1]], dtype=F64)
    return cost, problem, x0, y


def obstacle_problem():
    """Nonconvex: keep out of a circle (active on some steps), a via point, goal."""
    horizon, n = 10, 2
    features = [Acceleration(from_rest=True), StateTarget("goal", target=(0, 2), times="final")]
    equalities = [StateTarget("via", indices=[1], target=[0.05], times=[5])]
    centre = torch.tensor([0.5, 0.0], dtype=F64)
    inequalities = [
        Function(
            "circle",
            lambda xw, y: (0.3**2 - ((xw[0] - centre) ** 2).sum()).reshape(1),
            dim=1,
        )
    ]
    problem = Problem(horizon, n, features, equalities, inequalities)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 30.0}})
    x0 = torch.zeros(2, n, dtype=F64)
    y = torch.tensor([[1.0, 0.1], [1.0, -0.05]], dtype=F64)
    return cost, problem, x0, y


class QuarticNet(Cost):
    """A general (non-residual) cost: accelerations, a quartic goal term and a small MLP."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(2, 8), nn.Tanh(), nn.Linear(8, 1)).to(F64)

    def forward(self, x, y):
        acc = x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]
        d = x[:, -1] - y
        return (
            (acc**2).sum((1, 2))
            + (d**4).sum(-1)
            + 5.0 * (d**2).sum(-1)
            + 0.1 * self.net(x[:, 1:]).sum((1, 2))
        )


def dense_kkt(cost, problem, x, y, multipliers):
    """(stationarity, violation) per scene, computed without the planner's machinery."""
    stats, viols = [], []
    horizon, n = problem.horizon, problem.state_dim
    terms = problem.equalities + problem.inequalities
    for b in range(x.shape[0]):
        x0 = x[b : b + 1, :1].detach()
        yb = y[b : b + 1]
        free = x[b : b + 1, 1:].detach().clone().requires_grad_(True)
        f = cost(torch.cat([x0, free], 1), yb).sum()
        (grad,) = torch.autograd.grad(f, free)
        grad = grad.reshape(-1)

        def cons(z, term, x0=x0, yb=yb):
            full = torch.cat([x0, z.reshape(1, horizon, n)], 1)
            return term.evaluate(full, yb, jacobian=False).values.reshape(-1)

        z = free.detach().reshape(-1)
        viol = 0.0
        for term in terms:
            jac = torch.func.jacrev(lambda zz, t=term: cons(zz, t))(z)
            lam = multipliers[term.name][b].reshape(-1)
            grad = grad + jac.T @ lam
            val = cons(z, term)
            amount = val.abs() if term in problem.equalities else val.clamp(min=0)
            if amount.numel():
                viol = max(viol, float(amount.max()))
        stats.append(float(grad.abs().max()))
        viols.append(viol)
    return np.array(stats), np.array(viols)

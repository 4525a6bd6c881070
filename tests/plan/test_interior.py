"""The interior-point method (``PlanOptions(method="interior")``) against independent references.

Small problems against SciPy (SLSQP / trust-constr) and the augmented Lagrangian, KKT
conditions by :func:`tests.helpers.dense_kkt` (autograd Jacobians, none of the planner's
machinery), a plan with active joint limits, an active nonlinear equality (the FK contact)
and a start that violates the inequalities; the condensed step against the dense primal-dual
Newton system; options, float32, batches and the fallback to the augmented Lagrangian.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers import QuarticNet, convex_problem, dense_kkt, obstacle_problem
from torchikkt.bench.scipy_reference import scipy_plan
from torchikkt.errors import ConfigError
from torchikkt.plan import Planner, PlanOptions, kkt_residuals, plan
from torchikkt.plan.backends import get_backend
from torchikkt.plan.evaluation import lagrangian_gradient, term_jacobian
from torchikkt.plan.interior import InteriorState
from torchikkt.plan.interior_kkt import (
    barrier_step,
    barrier_system,
    boundary_step,
    factorize_system,
    lagrangian_hessian,
)
from torchikkt.plan.model import Model
from torchikkt.problem import Acceleration, Linear, Problem, StateTarget
from torchikkt.tasks.arm import arm_problem
from torchikkt.tasks.scenes import reach_touch_task

F64 = torch.float64
IPM = {"method": "interior", "warn": False}


def _kkt_ok(cost, problem, res, y, tol=1e-8):
    stat, viol = dense_kkt(cost, problem, res.x, y, res.multipliers)
    assert np.all(stat <= tol), stat
    assert np.all(viol <= tol), viol
    for t in problem.inequalities:
        assert bool((res.multipliers[t.name] >= 0).all())


@pytest.mark.numerics
def test_fk_task_matches_augmented_lagrangian_and_kkt():
    """iiwa7 reach with the plane contact (an active nonlinear equality) and URDF limits."""
    cost, problem, x0, y = reach_touch_task("iiwa7", 12, 3, spread="wide", seed=1)
    ours = plan(cost, problem, x0, y, IPM)
    ref = plan(cost, problem, x0, y, {"warn": False})
    assert ours.all_converged
    assert all(s == "converged" for s in ours.status)
    rel = (ours.objective - ref.objective) / ref.objective.abs()
    assert float(rel.max()) <= 1e-6
    _kkt_ok(cost, problem, ours, y)
    stat, viol = kkt_residuals(cost, problem, ours.x, y, ours.multipliers)
    assert float(stat.max()) <= 1e-8 and float(viol.max()) <= 1e-10
    lam = ours.multipliers["contact"]
    assert float(lam.abs().max()) > 1e-6  # the contact is active: a nonzero multiplier


@pytest.mark.numerics
def test_active_bounds_against_scipy():
    """The arm QP (limits active at the last steps) off the QP path, against SLSQP."""
    cost, problem, x0, y = arm_problem(12, 4)
    ours = plan(cost, problem, x0, y, {**IPM, "qp": "off"})
    assert ours.all_converged
    ref = scipy_plan(cost, problem, x0[0], y[0], method="SLSQP")
    assert abs(float(ours.objective[0]) - ref["objective"]) <= 1e-7 * abs(ref["objective"])
    _kkt_ok(cost, problem, ours, y)
    lam = ours.multipliers[problem.inequalities[0].name]
    values = problem.evaluate_constraints(ours.x, y).inequalities[0].values
    active = lam > 0
    assert bool(active.any())  # some limits hold with a positive multiplier ...
    assert float(values[active].abs().max()) <= 1e-8  # ... and are active there
    assert bool((lam[values < -1e-6] == 0).all())  # inactive rows exactly 0


@pytest.mark.numerics
def test_nonconvex_obstacle_is_a_local_minimum():
    """SLSQP started at our plans stays there (two local minima: around the circle on either
    side; the first scene's is the augmented Lagrangian's)."""
    cost, problem, x0, y = obstacle_problem()
    ours = plan(cost, problem, x0, y, IPM)
    assert ours.all_converged
    _kkt_ok(cost, problem, ours, y)
    lam = ours.multipliers["circle"]
    assert bool((lam > 0).any()) and bool((lam == 0).any())
    for b in range(2):
        ref = scipy_plan(cost, problem, x0[b], y[b], init=ours.x[b])
        assert abs(ref["objective"] - float(ours.objective[b])) <= 1e-6
    al = plan(cost, problem, x0[:1], y[:1], {"warn": False})
    assert abs(float(ours.objective[0] - al.objective[0])) <= 1e-6 * float(al.objective[0])


@pytest.mark.numerics
def test_convex_problem_exact_multipliers():
    """Active and inactive rows of three inequality terms: inactive multipliers exactly 0,
    the reported residuals are the true ones, the same plans as SLSQP."""
    cost, problem, x0, y = convex_problem()
    res = plan(cost, problem, x0, y, {**IPM, "qp": "off"})
    assert res.all_converged
    stat, viol = dense_kkt(cost, problem, res.x, y, res.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10
    assert np.allclose(res.stationarity.numpy(), stat, atol=1e-10)
    cons = problem.evaluate_constraints(res.x, y, jacobian=False)
    for v in cons.inequalities:
        lam = res.multipliers[v.term.name]
        assert bool((lam >= 0).all())
        assert bool((lam[v.values < -1e-8] == 0).all())
    assert bool((res.multipliers["floor"] == 0).all())
    assert bool((res.multipliers["ceiling"] > 0).any())
    for b in range(3):
        ref = scipy_plan(cost, problem, x0[b], y[b], method="SLSQP")
        assert abs(float(res.objective[b]) - ref["objective"]) <= 1e-6 * max(1.0, ref["objective"])


def test_infeasible_start_is_planned():
    """A start outside the inequalities: the slacks start inside, ``g + s`` is driven to 0."""
    horizon, n = 8, 2
    features = [Acceleration(from_rest=True), StateTarget("goal", target=(0, 2), times="final")]
    upper = Linear("upper", torch.eye(n, dtype=F64), -0.5 * torch.ones(n, dtype=F64))
    problem = Problem(horizon, n, features, [], [upper])
    cost = plan_cost(features, horizon)
    x0 = torch.full((1, n), 0.5, dtype=F64)  # x_1 .. x_T start at 0.5 > ... see init
    init = torch.full((1, horizon + 1, n), 0.9, dtype=F64)  # violates x ≤ 0.5 everywhere
    y = torch.tensor([[1.0, -1.0]], dtype=F64)
    ours = Planner(cost, problem, IPM).solve(x0, y, init=init)
    ref = Planner(cost, problem, {"warn": False, "qp": "off"}).solve(x0, y, init=init)
    assert ours.all_converged
    assert abs(float(ours.objective[0] - ref.objective[0])) <= 1e-8 * float(ref.objective[0])
    _kkt_ok(cost, problem, ours, y)


def plan_cost(features, horizon):
    from torchikkt.costs import SquaredFeatureCost

    return SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 50.0}})


def test_general_cost_and_batch_equals_single():
    """A cost without residuals (autograd Hessian); a batch plans as its scenes alone."""
    cost = QuarticNet()
    horizon = 6
    problem = Problem(
        horizon, 2, [], [StateTarget("via", indices=[0], target=[0.3], times=[3])], []
    )
    x0 = torch.zeros(3, 2, dtype=F64)
    y = torch.tensor([[1.0, 0.5], [0.2, -0.4], [-0.5, 0.1]], dtype=F64)
    both = plan(cost, problem, x0, y, IPM)
    assert both.all_converged
    _kkt_ok(cost, problem, both, y)
    for b in range(3):
        one = plan(cost, problem, x0[b : b + 1], y[b : b + 1], IPM)
        assert torch.allclose(one.x, both.x[b : b + 1], atol=1e-8)


def test_float32_plans():
    """A float32 plan (convex: one minimum) near the float64 one, in float32 throughout."""
    cost, problem, x0, y = convex_problem()
    opts = {**IPM, "qp": "off"}
    res = plan(cost.to(torch.float32), problem, x0.float(), y.float(), opts)
    assert res.x.dtype == torch.float32
    assert all(s in ("converged", "precision_limited") for s in res.status)
    ref = plan(cost, problem, x0, y, opts)
    # the polish ends float32 plans on their active set (the barrier iterates alone: 2.5e-3)
    assert torch.allclose(res.x.double(), ref.x, atol=1e-5)


def test_condensed_step_matches_dense_newton_system():
    """The banded condensed step equals the dense primal-dual Newton step (x, s, λ, z)."""
    cost, problem, x0, y = reach_touch_task("iiwa7", 10, 1, seed=3)
    opts = PlanOptions(**IPM)
    x = x0[:, None].expand(-1, 11, -1).clone()
    x[:, 1:] += 0.05 * torch.randn(1, 10, 7, dtype=F64, generator=torch.Generator().manual_seed(0))
    model = Model(cost, problem, opts, x, y)
    lam_h = [0.3 * torch.ones(1, 3, 1, dtype=F64)]
    st = InteriorState(model, x, lam_h, [torch.zeros(1, 10, 14, dtype=F64)], opts)
    scenes = torch.arange(1)
    ev = model.evaluate(x, scenes, derivatives=True, curvature=True)
    mu = torch.tensor([1e-2], dtype=F64)
    system = barrier_system(model, ev, x, scenes, st.lam_h, st.s, st.z, mu)
    system.hessian.add_diagonal(100.0)  # a shift makes it definite (the dense one gets it too)
    delta, ok = factorize_system(get_backend("auto"), system, torch.zeros(1, dtype=F64))
    assert bool(ok.all()) and float(delta[0]) == 0.0  # definite: no inertia correction
    step = barrier_step(system)
    assert bool(step.ok.all())
    w = lagrangian_hessian(model, ev, x, scenes, st.lam_h, st.z).to_dense()[0].numpy()
    w = w + 100.0 * np.eye(w.shape[0])
    jh = term_jacobian(ev.eq[0]).to_dense()[0].numpy()
    jg = term_jacobian(ev.ineq[0]).to_dense()[0].numpy()
    h = ev.eq[0].values[0].reshape(-1).numpy()
    g = ev.ineq[0].values[0].reshape(-1).numpy()
    s, z = st.s[0][0].reshape(-1).numpy(), st.z[0][0].reshape(-1).numpy()
    rd = lagrangian_gradient(ev, st.lam_h, st.z)[0].reshape(-1).numpy()
    nx, mh, mg = w.shape[0], h.shape[0], g.shape[0]
    kkt = np.zeros((nx + mg + mh + mg,) * 2)
    kkt[:nx, :nx] = w
    kkt[:nx, nx + mg : nx + mg + mh] = jh.T
    kkt[:nx, nx + mg + mh :] = jg.T
    kkt[nx : nx + mg, :nx] = jg
    kkt[nx : nx + mg, nx : nx + mg] = np.eye(mg)
    kkt[nx + mg : nx + mg + mh, :nx] = jh
    kkt[nx + mg + mh :, nx : nx + mg] = np.diag(z)
    kkt[nx + mg + mh :, nx + mg + mh :] = np.diag(s)
    rhs = np.concatenate([-rd, -(g + s), -h, 1e-2 - s * z])
    sol = np.linalg.solve(kkt, rhs)
    np.testing.assert_allclose(step.dx[0].reshape(-1).numpy(), sol[:nx], atol=1e-9)
    np.testing.assert_allclose(step.ds[0][0].reshape(-1).numpy(), sol[nx : nx + mg], atol=1e-9)
    lam_new = step.lam_h[0][0].reshape(-1).numpy()
    np.testing.assert_allclose(lam_new, 0.3 + sol[nx + mg : nx + mg + mh], atol=1e-9)
    np.testing.assert_allclose(step.dz[0][0].reshape(-1).numpy(), sol[nx + mg + mh :], atol=1e-7)


def test_boundary_step():
    v = [torch.tensor([[[1.0, 2.0]]], dtype=F64)]
    dv = [torch.tensor([[[-2.0, 1.0]]], dtype=F64)]
    alpha = boundary_step(v, dv, torch.tensor([0.99], dtype=F64))
    assert float(alpha[0]) == pytest.approx(0.495)
    assert float(boundary_step(v, [-dv[0].abs() * 0], torch.tensor([0.99]))[0]) == 1.0


def test_options():
    opts = PlanOptions.from_dict({"method": "interior", "interior": {"mu_init": 1}})
    assert opts.method == "interior" and opts.interior.mu_init == 1.0
    assert PlanOptions.from_dict(opts.to_dict()) == opts
    with pytest.raises(ConfigError, match="method"):
        PlanOptions(method="sqp")
    with pytest.raises(ConfigError, match="interior.mu_linear"):
        PlanOptions(interior={"mu_linear": 1.5})
    with pytest.raises(ConfigError, match="unknown plan options"):
        PlanOptions(interior={"mu": 1.0})


def test_infeasible_scene_goes_to_the_augmented_lagrangian():
    """Contradicting equalities: the interior point fails, the AL certifies infeasibility."""
    horizon, n = 6, 1
    features = [Acceleration(from_rest=True)]
    eqs = [
        StateTarget("a", target=[1.0], times=[3]),
        StateTarget("b", target=[-1.0], times=[3]),
    ]
    from torchikkt.costs import SquaredFeatureCost

    problem = Problem(horizon, n, features, eqs, [])
    cost = SquaredFeatureCost(features, horizon)
    res = plan(cost, problem, torch.zeros(1, n, dtype=F64), None, {**IPM, "qp": "off"})
    assert res.status[0] == "infeasible"
    assert not bool(res.converged[0])


def test_polish_option_ends_with_the_kkt_polish():
    """``interior.polish``: the KKT polish from the barrier iterate (exact multipliers)."""
    cost, problem, x0, y = convex_problem()
    opts = {**IPM, "qp": "off", "interior": {"polish": True, "polish_mu": 1e-3}}
    res = plan(cost, problem, x0, y, opts)
    assert res.all_converged
    assert any(h["polished"] for h in res.history)  # some scene ended in the polish
    stat, viol = dense_kkt(cost, problem, res.x, y, res.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10

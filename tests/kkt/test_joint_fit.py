"""Constraints with learnable parameters: the dynamics term, the KKT loss's gradients with
respect to them, the reduced residual's Jacobian, and the joint fit against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
import torch
from torch import nn

import torchikkt as ik
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.kkt import (
    KKTLoss,
    UnidentifiableParametersError,
    fit_joint,
    fit_linear,
    reduced_residual,
)
from torchikkt.plan import plan

F64 = torch.float64
TRUE = (1.5, 2.0, 0.3)  # input gain b, stiffness k, damping c


def pendulum(x, u, theta):
    """A damped pendulum with input gain: q̈ = b u − k sin q − c q̇."""
    return torch.stack([x[1], theta[0] * u[0] - theta[1] * torch.sin(x[0]) - theta[2] * x[1]])


def pendulum_problem(params=TRUE, horizon=10, learn=True):
    dyn = ik.DiscreteDynamics(
        pendulum,
        state_dim=2,
        control_dim=1,
        dt=0.1,
        params=list(params),
        param_names=["b", "k", "c"],
        learn=learn,
    )
    feats = [
        ik.StateTarget("q", indices=[0], target=[1.0], times="all"),
        ik.StateTarget("dq", indices=[1], target=[0.0], times="all"),
        ik.StateTarget("u", indices=[2], target=[0.0], times="all"),
    ]
    problem = ik.Problem(horizon, 3, feats, equalities=[dyn])
    cost = ik.SquaredFeatureCost(feats, horizon, {f.name: "shared" for f in feats})
    return dyn, problem, cost


@pytest.fixture(scope="module")
def demos():
    dyn, problem, cost = pendulum_problem(learn=False)
    cost.set_parameter_vector(torch.tensor([1.0, 0.2, 0.05], dtype=F64))
    x0 = torch.tensor([[0.0, 0.0, 0.0], [-1.0, 0.5, 0.0], [2.0, -1.0, 0.0]], dtype=F64)
    res = plan(
        cost, problem, x0, torch.zeros(3, 0, dtype=F64), ik.PlanOptions(tol_stationarity=1e-12)
    )
    assert res.all_converged
    rho = torch.tensor([1.0, 0.2, 0.05], dtype=F64)
    return res.x, rho / (rho.sum() * problem.horizon)


def test_dynamics_term_rollout_is_feasible_and_jacobian_matches_fd():
    from tests.helpers import check_term_jacobian

    dyn, problem, _ = pendulum_problem()
    u = torch.randn(2, 10, 1, dtype=F64, generator=torch.Generator().manual_seed(0))
    x = dyn.rollout(torch.tensor([[0.1, 0.0], [1.0, -0.5]], dtype=F64), u)
    assert x.shape == (2, 11, 3)
    h = dyn.evaluate(x, x.new_zeros(2, 0), jacobian=False).values
    assert float(h.detach().abs().max()) <= 1e-14
    check_term_jacobian(dyn, x + 0.01, x.new_zeros(2, 0))
    assert dyn.learnable_parameters() == [dyn.theta]
    assert problem.constraint_parameters() == [dyn.theta]
    assert dyn.parameter_dict() == {"b": 1.5, "k": 2.0, "c": 0.3}


def test_dynamics_term_errors():
    with pytest.raises(ConfigError, match="exactly one of f"):
        ik.DiscreteDynamics(state_dim=2, control_dim=1)
    with pytest.raises(ConfigError, match="dt > 0"):
        ik.DiscreteDynamics(pendulum, state_dim=2, control_dim=1, params=[1.0, 1.0, 1.0])
    with pytest.raises(ConfigError, match=r"\(x, u, theta\)"):
        ik.DiscreteDynamics(lambda x, u: x, state_dim=2, control_dim=1, dt=0.1, params=[1.0])
    with pytest.raises(ConfigError, match="param_names"):
        ik.DiscreteDynamics(
            pendulum, state_dim=2, control_dim=1, dt=0.1, params=[1.0], param_names=["a", "b"]
        )
    dyn = ik.DiscreteDynamics(lambda x, u: x, state_dim=2, control_dim=1, dt=0.1)
    with pytest.raises(ShapeError, match="state_dim \\+ control_dim"):
        ik.Problem(5, 2, [ik.Velocity()], equalities=[dyn])


def test_function_term_parameters():
    class Wall(nn.Module):
        def __init__(self):
            super().__init__()
            self.height = nn.Parameter(torch.tensor([0.5], dtype=F64))

        def forward(self, xw, y):
            return xw[-1, 1:2] - self.height

    wall = Wall()
    assert ik.Function("wall", wall, dim=1).learnable_parameters() == [wall.height]
    assert ik.Function("wall", wall.forward, dim=1).learnable_parameters() == [wall.height]
    a = torch.tensor([1.0], dtype=F64, requires_grad=True)
    fixed = torch.tensor([2.0], dtype=F64)
    term = ik.Function("f", lambda xw, y: xw[-1, :1] * a, dim=1, params=[a, fixed, a])
    assert term.learnable_parameters() == [a]
    assert ik.Velocity().learnable_parameters() == []


def _loss_of(theta, problem, term, cost, x, nonneg=False):
    term.params = [theta]
    return KKTLoss(problem, nonneg=nonneg)(cost, x, x.new_zeros(x.shape[0], 0)).loss


def test_kkt_loss_gradcheck_in_constraint_parameters(demos):
    """gradcheck (float64) of the KKT loss, feasibility included, in a Function's params."""
    x, _ = demos
    _, problem0, cost = pendulum_problem()
    cost.set_parameter_vector(torch.tensor([1.0, 0.4, 0.1], dtype=F64))  # not the demos'

    def step(xw, y, theta_ref):
        z0, z1 = xw[0], xw[1]
        return z1[:2] - (z0[:2] + 0.1 * pendulum(z0[:2], z1[2:], theta_ref))

    holder = ik.Function("dynamics", lambda xw, y: step(xw, y, holder.params[0]), dim=2, order=1)
    problem = ik.Problem(problem0.horizon, 3, problem0.features, equalities=[holder])
    theta = torch.tensor([1.3, 2.2, 0.25], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda th: _loss_of(th, problem, holder, cost, x), (theta,), eps=1e-6, atol=1e-6
    )

    # the stationarity residual vector too (not just the loss): its derivative is exact
    def stationarity(th):
        holder.params = [th]
        return KKTLoss(problem)(cost, x, x.new_zeros(3, 0)).stationarity

    assert torch.autograd.gradcheck(stationarity, (theta,), eps=1e-6, atol=1e-6)


def test_kkt_loss_gradients_cost_and_dynamics_against_fd(demos):
    x, rho_true = demos
    dyn, problem, cost = pendulum_problem(params=(1.2, 2.4, 0.2))
    loss_fn = KKTLoss(problem, x, feasibility_weight=0.7)
    out = loss_fn(cost)
    out.loss.backward()
    g_theta = dyn.theta.grad.clone()
    g_rho = torch.cat([p.grad.reshape(-1) for p in cost.parameters()])

    def value():
        with torch.no_grad():
            return float(KKTLoss(problem, x, feasibility_weight=0.7)(cost).loss)

    h = 1e-6
    for prm, grad in [(dyn.theta, g_theta)] + [(p, p.grad) for p in cost.parameters()]:
        for i in range(prm.numel()):
            with torch.no_grad():
                prm.view(-1)[i] += h
            up = value()
            with torch.no_grad():
                prm.view(-1)[i] -= 2 * h
            down = value()
            with torch.no_grad():
                prm.view(-1)[i] += h
            fd = (up - down) / (2 * h)
            assert abs(fd - float(grad.view(-1)[i])) <= 1e-6 * max(1.0, abs(fd))
    assert float(out.feasibility.sum()) > 0  # wrong parameters: the demos violate them
    assert g_rho.abs().max() > 0
    # at the true parameters and weights the loss vanishes
    with torch.no_grad():
        dyn.theta.copy_(torch.tensor(TRUE, dtype=F64))
    cost.set_parameter_vector(rho_true)
    assert float(KKTLoss(problem, x)(cost).loss) <= 1e-20


def test_kkt_loss_nonneg_inequality_parameter_gradient():
    """A learnable inequality (a wall at height a) under nonneg=True, against FD."""
    from tests.helpers import point_demos, point_features, set_hidden_weights

    a = torch.tensor([0.0], dtype=F64, requires_grad=True)
    from tests.helpers import HORIZON

    cost = ik.SquaredFeatureCost(point_features(), HORIZON, default="shared")
    set_hidden_weights(cost, seed=0)
    problem, demos = point_demos("ineq", cost)
    g = problem.inequalities[0]
    wall = ik.Function(
        g.name,
        lambda xw, y, t: g.window(xw, y, t) + a * (xw[-1, 0] - y[3]),
        dim=1,
        order=g.order,
        times=g.times,
        params=[a],
    )
    prob = ik.Problem(problem.horizon, 2, problem.features, problem.equalities, [wall])
    cost.set_parameter_vector(cost.parameter_vector() * (1 + 0.1 * torch.arange(5, dtype=F64)))
    loss = KKTLoss(prob, demos.x, demos.y, nonneg=True)
    out = loss(cost)
    out.loss.backward()
    h = 1e-7

    def value(v):
        with torch.no_grad():
            a.fill_(v)
            return float(KKTLoss(prob, demos.x, demos.y, nonneg=True)(cost).loss)

    fd = (value(h) - value(-h)) / (2 * h)
    with torch.no_grad():
        a.fill_(0.0)
    assert abs(fd - float(a.grad)) <= 1e-5 * max(1.0, abs(fd))


def test_reduced_residual_jacobian_matches_fd_and_exact_fit(demos):
    x, _ = demos
    dyn, problem, cost = pendulum_problem(params=(1.2, 2.5, 0.2))
    ev = reduced_residual(cost, problem, x, jacobian=True, feasibility_weight=2.0)
    # the stationarity rows are the exact fit's residuals at these parameters
    fit = fit_linear(cost, problem, x, check_minima=False, check_feasibility=False)
    tn = problem.horizon * 3
    stat = ev["r"][: 3 * tn].reshape(3, tn)
    np.testing.assert_allclose((stat**2).sum(axis=1), fit.residuals.numpy(), rtol=1e-8, atol=1e-20)
    theta = dyn.theta.detach().clone()
    h = 1e-6
    for k in range(3):
        rs = []
        for sign in (1, -1):
            with torch.no_grad():
                dyn.theta.copy_(theta)
                dyn.theta[k] += sign * h
            rs.append(reduced_residual(cost, problem, x, feasibility_weight=2.0)["r"])
        fd = (rs[0] - rs[1]) / (2 * h)
        np.testing.assert_allclose(ev["jacobian"][:, k], fd, atol=1e-7 * np.abs(fd).max())


def _brute_force(problem, cost, dyn, x, theta0, beta=1.0):
    """scipy least_squares over θ with the exact QP (PIQP) and the KKT loss inside."""

    def residual(theta):
        with torch.no_grad():
            dyn.theta.copy_(torch.as_tensor(theta))
        fit = fit_linear(cost, problem, x, check_minima=False, check_feasibility=False)
        stat = np.sqrt(fit.residuals.numpy())  # per demo ‖P^⊥ G w‖
        h = dyn.evaluate(x, x.new_zeros(x.shape[0], 0), jacobian=False).values.detach()
        return np.concatenate([stat, np.sqrt(beta) * h.reshape(-1).numpy()])

    sol = scipy.optimize.least_squares(residual, theta0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x, float(sol.cost * 2)


def test_fit_joint_recovers_truth_and_matches_brute_force(demos):
    x, rho_true = demos
    start = np.array(TRUE) * np.array([1.35, 0.65, 1.4])  # ≥ 30 % off
    dyn, problem, cost = pendulum_problem(params=start)
    res = fit_joint(cost, problem, x)
    assert res.status == "converged" and res.identifiability.identifiable
    np.testing.assert_allclose(res.theta.numpy(), TRUE, rtol=1e-9)
    torch.testing.assert_close(res.weights.rho, rho_true, rtol=1e-9, atol=0)
    assert res.objective <= 1e-20
    assert res.identifiability.describe() == "the demos determine every constraint parameter"
    # noisy demos: the joint fit is the minimizer of the same objective as a brute-force
    # least squares over θ with the exact QP inside
    noisy = x.clone()
    noisy[:, 1:] += 1e-3 * torch.randn(
        noisy[:, 1:].shape, generator=torch.Generator().manual_seed(1), dtype=F64
    )
    dyn2, problem2, cost2 = pendulum_problem(params=start)
    joint = fit_joint(cost2, problem2, noisy, starts=3)
    ref_theta, ref_obj = _brute_force(problem2, cost2, dyn2, noisy, start)
    assert joint.objective <= ref_obj * (1 + 1e-9)
    np.testing.assert_allclose(joint.theta.numpy(), ref_theta, rtol=1e-6)
    assert len(joint.starts) == 3


def test_fit_joint_grid_reference_one_parameter(demos):
    """With only the stiffness free, the fit is the minimum of the objective over a grid."""
    x, _ = demos
    noisy = x.clone()
    noisy[:, 1:] += 3e-3 * torch.randn(
        noisy[:, 1:].shape, generator=torch.Generator().manual_seed(2), dtype=F64
    )
    k = torch.tensor([3.0], dtype=F64, requires_grad=True)
    dyn, problem0, cost = pendulum_problem(learn=False)

    def step(x_, u, theta):
        return pendulum(x_, u, torch.cat([theta[:1], k, theta[2:]]))

    free = ik.DiscreteDynamics(
        step, state_dim=2, control_dim=1, dt=0.1, params=list(TRUE), learn=False
    )
    term = ik.Function("dynamics", free.window, dim=2, order=1, params=[k])
    problem = ik.Problem(problem0.horizon, 3, problem0.features, equalities=[term])
    res = fit_joint(cost, problem, noisy)
    grid = np.linspace(1.5, 2.5, 41)
    values = []
    for v in grid:
        with torch.no_grad():
            k.fill_(v)
        ev = reduced_residual(cost, problem, noisy)
        values.append(float(ev["r"] @ ev["r"]))
    best = grid[int(np.argmin(values))]
    assert abs(float(res.theta[0]) - best) <= grid[1] - grid[0]
    assert res.objective <= min(values) + 1e-15
    assert res.names == ["dynamics[0]"]


def test_fit_joint_unidentifiable_scaling_is_reported():
    """q̈ = u / (m l²): only m·l² is determined; the error says so."""

    def f(x, u, theta):
        return torch.stack([x[1], u[0] / (theta[0] * theta[1] ** 2)])

    truth = ik.DiscreteDynamics(
        f,
        state_dim=2,
        control_dim=1,
        dt=0.1,
        params=[2.0, 0.5],
        param_names=["m", "l"],
        learn=False,
    )
    feats = [
        ik.StateTarget("q", indices=[0], target=[1.0], times="all"),
        ik.StateTarget("u", indices=[2], target=[0.0], times="all"),
    ]
    problem = ik.Problem(8, 3, feats, equalities=[truth])
    cost = ik.SquaredFeatureCost(feats, 8, {"q": "shared", "u": "shared"})
    cost.set_parameter_vector(torch.tensor([1.0, 0.1], dtype=F64))
    x0 = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=F64)
    x = plan(cost, problem, x0, torch.zeros(2, 0, dtype=F64)).x
    dyn = ik.DiscreteDynamics(
        f, state_dim=2, control_dim=1, dt=0.1, params=[3.0, 0.7], param_names=["m", "l"]
    )
    learn = ik.Problem(8, 3, feats, equalities=[dyn])
    with pytest.raises(
        UnidentifiableParametersError,
        match=r"free: scaling m ∝ s\^2, l ∝ s\^-1\n  determined: m·l\^2",
    ) as err:
        fit_joint(cost, learn, x)
    res = err.value.result
    m, l = res.theta.tolist()
    assert abs(m * l**2 - 0.5) <= 1e-9
    assert res.identifiability.determines([1, 2]) and not res.identifiability.determines([1, 0])
    assert res.identifiability.monomial_basis() == [[1, 2]]
    with pytest.warns(ik.kkt.UnidentifiableParametersWarning):
        fit_joint(cost, learn, x, unidentifiable="warn")


def test_fit_joint_errors(demos):
    x, _ = demos
    _, problem, cost = pendulum_problem(learn=False)
    with pytest.raises(ConfigError, match="no constraint has learnable parameters"):
        fit_joint(cost, problem, x)
    _, problem, cost = pendulum_problem()
    with pytest.raises(ConfigError, match="starts must be"):
        fit_joint(cost, problem, x, starts=np.ones((2, 5)))
    with pytest.raises(ConfigError, match="unidentifiable"):
        fit_joint(cost, problem, x, unidentifiable="maybe")
    assert math.isfinite(reduced_residual(cost, problem, x)["stationarity"])


def test_recipe_term_type_discrete_dynamics():
    from torchikkt.problem import build_term

    spec = {
        "type": "discrete_dynamics",
        "f": "tests.kkt.test_joint_fit:pendulum",
        "state_dim": 2,
        "control_dim": 1,
        "dt": 0.1,
        "params": list(TRUE),
        "param_names": ["b", "k", "c"],
        "learn": True,
    }
    term = build_term(spec)
    assert isinstance(term, ik.DiscreteDynamics) and term.theta.requires_grad
    assert term.parameter_dict() == {"b": 1.5, "k": 2.0, "c": 0.3}
    fixed = build_term({**spec, "learn": False, "name": "known"})
    assert fixed.learnable_parameters() == [] and fixed.name == "known"
    x = fixed.rollout(torch.zeros(1, 2, dtype=F64), torch.ones(1, 4, 1, dtype=F64))
    ref = pendulum_problem()[0].rollout(
        torch.zeros(1, 2, dtype=F64), torch.ones(1, 4, 1, dtype=F64)
    )
    torch.testing.assert_close(x, ref)
    with pytest.raises(ConfigError, match="package.module:function"):
        build_term({**spec, "f": "pendulum"})
    with pytest.raises(ConfigError, match="cannot import module"):
        build_term({**spec, "f": "no_such_module_xyz:f"})
    with pytest.raises(ConfigError, match="has no function 'nope'"):
        build_term({**spec, "f": "tests.kkt.test_joint_fit:nope"})
    with pytest.raises(ConfigError, match="exactly one of 'f'"):
        build_term({**spec, "step": "tests.kkt.test_joint_fit:pendulum"})
    with pytest.raises(ConfigError, match="unknown keys"):
        build_term({**spec, "gain": 2})


def test_fit_joint_with_a_weight_at_its_bound_matches_brute_force(demos):
    """Noisy demos and an extra feature the demos do not use: its least-squares weight goes
    negative, the inner QP holds it at 0 (its active set), and the joint fit still equals
    least squares over θ with the exact QP inside."""
    x, _ = demos
    noisy = x.clone()
    gen = torch.Generator().manual_seed(4)
    noisy[:, 1:] += 3e-3 * torch.randn(noisy[:, 1:].shape, generator=gen, dtype=F64)
    start = np.array(TRUE) * np.array([1.3, 0.7, 1.3])
    dyn, problem0, _ = pendulum_problem(params=start)
    extra = ik.StateTarget("far", indices=[0], target=[0.5], times="all")
    feats = [*problem0.features, extra]
    problem = ik.Problem(problem0.horizon, 3, feats, equalities=[dyn])
    cost = ik.SquaredFeatureCost(feats, problem.horizon, {f.name: "shared" for f in feats})
    joint = fit_joint(cost, problem, noisy)
    assert float(joint.weights.feature_weights["far"].max()) == 0.0
    ref_theta, ref_obj = _brute_force(problem, cost, dyn, noisy, start)
    assert joint.objective <= ref_obj * (1 + 1e-9)
    np.testing.assert_allclose(joint.theta.numpy(), ref_theta, rtol=1e-6)

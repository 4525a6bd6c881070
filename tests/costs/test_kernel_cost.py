"""Tests of the nonparametric (RBF-kernel) cost, torchikkt.costs.kernel, and its fit, kkt.kernel.

References are computed independently of the module's analytic formulas: the gradient
matrices ``G_e`` (``∇ₓf = G_e α``) by ``torch.func`` (``jacrev`` over ``α`` of ``grad`` over
``x`` of the cost's ``forward``), the active constraint directions by autograd
(:func:`helpers.active_rows`), the closed form ``α = Ω_r⁻¹1 / 1ᵀΩ_r⁻¹1`` by a dense solve.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import F64, active_rows, point_demos, point_features, rel_err, set_hidden_weights
from torch.func import functional_call, grad, jacrev

from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.kernel import KernelCost
from torchikkt.demos import DemoSet
from torchikkt.errors import ConfigError, DegenerateFeaturesError, ShapeError
from torchikkt.kkt import KKTLoss, cross_validate_width, fit_kernel, tangent_curvature
from torchikkt.plan import plan
from torchikkt.train.datasets import reach2d_problem
from torchikkt.train.module import demo_mean_guess

REACH = Path(__file__).resolve().parents[2] / "data" / "reach2d" / "demos.npz"


@pytest.fixture(scope="module")
def reach():
    return DemoSet.load(REACH).to(F64)


def point_case():
    """Exact demos of the helpers' point skill, a wall inequality active by construction."""
    cost = SquaredFeatureCost(point_features(), 6)
    set_hidden_weights(cost, 3)
    problem, demos = point_demos("ineq", cost, count=4, seed=1)
    return problem, demos.x, demos.y


def reach_case(demos):
    return reach2d_problem(features=False), demos.x[:4], demos.y[:4]


def reference_gradient_matrix(cost: KernelCost, x, y):
    """``G (E, T n, T D)`` by torch.func on ``forward`` (no analytic derivative)."""
    alpha0 = cost.alpha.detach().clone()

    def f(z, a, x0, yy):
        traj = torch.cat([x0[None, None], z.reshape(1, -1, x0.shape[0])], dim=1)
        return functional_call(cost, {"alpha": a.reshape(alpha0.shape)}, (traj, yy[None]))[0]

    out = []
    for e in range(x.shape[0]):
        z = x[e, 1:].reshape(-1)

        def grad_x(a, e=e, z=z):
            return grad(f)(z, a, x[e, 0], y[e])

        out.append(jacrev(grad_x)(alpha0.reshape(-1)))
    return torch.stack(out)


def reference_omega(cost, problem, x, y, tol=1e-6):
    g = reference_gradient_matrix(cost, x, y)
    blocks = []
    for e in range(x.shape[0]):
        jac, _ = active_rows(problem, x[e, 0], y[e], x[e, 1:].reshape(-1), tol)
        ge = g[e]
        if jac.shape[0]:
            q, _ = np.linalg.qr(jac.T.numpy())
            q = torch.as_tensor(q)
            ge = ge - q @ (q.T @ ge)
        blocks.append(ge)
    gt = torch.stack(blocks)
    return torch.einsum("eai,eaj->ij", gt, gt)


def closed_form(omega, reg):
    n = omega.shape[0]
    scale = torch.trace(omega) / n
    om = omega / scale + reg * torch.eye(n, dtype=omega.dtype)
    sol = torch.as_tensor(np.linalg.solve(om.numpy(), np.ones(n)))
    return sol / sol.sum()


# ------------------------------------------------------------------------------------------
# the cost
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", [0, 1, 2])
@pytest.mark.parametrize("scene_width", [None, 0.8])
def test_gradient_and_hessian_match_autograd(reach, order, scene_width):
    cost = KernelCost(reach.x[:5], reach.y[:5], [0.9, 1.4], order=order, scene_width=scene_width)
    with torch.no_grad():
        cost.alpha.copy_(torch.randn(cost.alpha.shape, generator=torch.Generator().manual_seed(0)))
    x, y = reach.x[5:8], reach.y[5:8]
    free = x[:, 1:].clone().requires_grad_(True)
    value = cost(torch.cat([x[:, :1], free], 1), y)
    (ref,) = torch.autograd.grad(value.sum(), free)
    torch.testing.assert_close(cost.gradient(x, y), ref, rtol=1e-12, atol=1e-13)
    hess = cost.hessian(x, y)
    for e in range(x.shape[0]):

        def f(z, e=e):
            return cost(torch.cat([x[e : e + 1, :1], z.reshape(1, -1, 2)], 1), y[e : e + 1])[0]

        ref_h = torch.autograd.functional.hessian(f, x[e, 1:].reshape(-1))
        torch.testing.assert_close(hess[e], ref_h, rtol=1e-11, atol=1e-12)
    # the gradient matrix reproduces the gradient: ∇f = G vec(α)
    g = cost.gradient_matrix(x, y)
    torch.testing.assert_close(
        g @ cost.alpha.detach().reshape(-1), ref.reshape(3, -1), rtol=1e-12, atol=1e-13
    )


def test_forward_is_the_kernel_expansion(reach):
    """f = Σ_t Σ_d α_td exp(-‖x_t - x̂_td‖²/w² - ‖y - ŷ_d‖²/s²), written out for order 0."""
    cost = KernelCost(reach.x[:3], reach.y[:3], 0.7, scene_width=1.3)
    with torch.no_grad():
        cost.alpha.copy_(torch.linspace(-1, 2, cost.alpha.numel()).reshape(cost.alpha.shape))
    x, y = reach.x[4:6], reach.y[4:6]
    ref = torch.zeros(2, dtype=F64)
    for b in range(2):
        for t in range(1, 21):
            for d in range(3):
                k = torch.exp(
                    -((x[b, t] - reach.x[d, t]) ** 2).sum() / 0.49
                    - ((y[b] - reach.y[d]) ** 2).sum() / 1.69
                )
                ref[b] += cost.alpha[t - 1, d].detach() * k
    torch.testing.assert_close(cost(x, y).detach(), ref, rtol=1e-13, atol=1e-15)


def test_bad_inputs_are_errors(reach):
    with pytest.raises(ShapeError):
        KernelCost(reach.x[0], None)
    with pytest.raises(ConfigError):
        KernelCost(reach.x, reach.y, width=0.0)
    with pytest.raises(ConfigError):
        KernelCost(reach.x, None, scene_width=1.0)
    cost = KernelCost(reach.x[:2], reach.y[:2], 1.0)
    with pytest.raises(ShapeError):
        cost(reach.x[:, :5], reach.y)


# ------------------------------------------------------------------------------------------
# the exact fit
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["reach_equality", "point_inequality"])
@pytest.mark.parametrize("order", [0, 1])
def test_fit_matches_closed_form(reach, case, order):
    problem, x, y = reach_case(reach) if case == "reach_equality" else point_case()
    cost = KernelCost(x, y, 1.5, order=order)
    reg = 1e-6
    fit = fit_kernel(cost, problem, reg=reg, orient="none")
    omega = reference_omega(cost, problem, x, y)
    torch.testing.assert_close(fit.omega, omega, rtol=1e-9, atol=1e-12 * float(omega.abs().max()))
    alpha = closed_form(omega, reg)
    assert rel_err(fit.alpha.reshape(-1), alpha) < 1e-7
    assert abs(float(fit.alpha.sum()) - 1.0) < 1e-12
    # the loss is the library's KKT loss of the fitted cost, and αᵀΩα
    out = KKTLoss(problem, x, y)(cost)
    torch.testing.assert_close(out.loss.detach(), alpha @ omega @ alpha, rtol=1e-6, atol=1e-20)
    torch.testing.assert_close(
        torch.tensor(fit.loss, dtype=F64), out.loss.detach(), rtol=1e-6, atol=1e-20
    )
    # optimality on Σα = 1: zero-sum perturbations do not decrease the regularized objective
    n = omega.shape[0]
    om = omega / (torch.trace(omega) / n) + reg * torch.eye(n, dtype=F64)
    gen = torch.Generator().manual_seed(0)
    a = fit.alpha.reshape(-1)
    for _ in range(5):
        d = torch.randn(n, generator=gen, dtype=F64)
        d = 1e-3 * (d - d.mean())
        assert (a + d) @ om @ (a + d) >= a @ om @ a


def test_fit_without_ridge_solves_the_kkt_system(reach):
    problem, x, y = reach_case(reach)
    cost = KernelCost(x, y, 2.0)
    fit = fit_kernel(cost, problem, reg=0.0, orient="none")
    omega = fit.omega / (torch.trace(fit.omega) / fit.omega.shape[0])
    a = fit.alpha.reshape(-1)
    # stationarity of the Lagrangian: 2Ωα = -ν 1 (equal entries)
    g = 2.0 * omega @ a
    assert float((g - g.mean()).abs().max()) <= 1e-8 * (1.0 + float(g.abs().max()))
    assert abs(float(a.sum()) - 1.0) < 1e-10


@pytest.mark.parametrize("case", ["reach_equality", "point_inequality"])
def test_nonneg_fit_satisfies_the_qp_optimality_conditions(reach, case):
    problem, x, y = reach_case(reach) if case == "reach_equality" else point_case()
    cost = KernelCost(x, y, 1.5)
    reg = 1e-6
    fit = fit_kernel(cost, problem, alpha_nonneg=True, reg=reg, orient="none")
    a = fit.alpha.reshape(-1)
    assert fit.method in ("piqp", "nnls")
    assert float(a.min()) >= 0.0 and abs(float(a.sum()) - 1.0) < 1e-12
    n = a.numel()
    omega = reference_omega(cost, problem, x, y)
    om = omega / (torch.trace(omega) / n) + reg * torch.eye(n, dtype=F64)
    g = 2.0 * om @ a  # KKT: g_i = -ν on the support, g_i ≥ -ν elsewhere
    support = a > 1e-6 * float(a.max())
    nu = -float(g[support].mean())
    scale = float(g.abs().max())
    assert float((g[support] + nu).abs().max()) <= 1e-5 * scale
    assert float((g[~support] + nu).min()) >= -1e-5 * scale
    # and no feasible point of a few random draws does better
    gen = torch.Generator().manual_seed(1)
    best = float(a @ om @ a)
    for _ in range(20):
        r = torch.rand(n, generator=gen, dtype=F64) ** 4
        r = r / r.sum()
        assert float(r @ om @ r) >= best - 1e-12 * abs(best)


def test_orientation_makes_the_demos_minima_on_average(reach):
    problem, x, y = reach_case(reach)
    plain = KernelCost(x, y, 2.0, order=1)
    ref = fit_kernel(plain, problem, orient="none")
    cost = KernelCost(x, y, 2.0, order=1)
    fit = fit_kernel(cost, problem)
    torch.testing.assert_close(fit.alpha, fit.sign * ref.alpha, rtol=1e-12, atol=0.0)
    assert fit.curvature > 0 and tangent_curvature(cost, problem, x, y) > 0
    assert fit.loss == pytest.approx(ref.loss, rel=1e-9)
    # reference curvature: autograd Hessian projected on the free directions
    total = 0.0
    for e in range(x.shape[0]):

        def f(z, e=e):
            return cost(torch.cat([x[e : e + 1, :1], z.reshape(1, -1, 2)], 1), y[e : e + 1])[0]

        h = torch.autograd.functional.hessian(f, x[e, 1:].reshape(-1))
        jac, _ = active_rows(problem, x[e, 0], y[e], x[e, 1:].reshape(-1), 1e-6)
        q = torch.as_tensor(np.linalg.qr(jac.T.numpy())[0])
        p = torch.eye(h.shape[0], dtype=F64) - q @ q.T
        total += float(torch.trace(p @ h @ p))
    assert fit.curvature == pytest.approx(total, rel=1e-9)


def test_too_narrow_kernel_is_degenerate(reach):
    """Demos far apart for the width: each sits on its own center, where ∂k = 0: Ω = 0."""
    problem = reach2d_problem(features=False)
    x = reach.x[:2].clone()
    x[1, 1:] += 10.0
    y = reach.y[:2].clone()
    y[1] += 10.0
    with pytest.raises(DegenerateFeaturesError):
        fit_kernel(KernelCost(x, y, 0.01), problem)


# ------------------------------------------------------------------------------------------
# cross-validation and planning
# ------------------------------------------------------------------------------------------


def test_cross_validation_kkt_scores_are_the_held_out_relative_residuals(reach):
    problem = reach2d_problem(features=False)
    x, y = reach.x[:5], reach.y[:5]
    search = cross_validate_width(problem, x, y, [0.5, 4.0], criterion="kkt", order=1)
    assert search.folds.shape == (2, 5)
    assert search.best == [0.5, 4.0][int(search.scores.argmin())]
    # recompute one fold by hand
    keep = [0, 1, 3, 4]
    cost = KernelCost(x[keep], y[keep], 4.0, order=1)
    fit_kernel(cost, problem)
    out = KKTLoss(problem, x[2:3], y[2:3])(cost)
    rel = float(out.residuals[0].detach()) / float(
        cost.gradient(x[2:3], y[2:3]).detach().pow(2).sum()
    )
    assert float(search.folds[1, 2]) == pytest.approx(rel, rel=1e-8)
    assert "chosen" in search.table()


def test_trajectory_cross_validation_and_planning_beat_the_mean_demo(reach):
    """Leave-one-out on held-out plans picks the width; the fitted cost then plans two new
    scenes much closer to their demos than the mean training demo (the planner's start)."""
    problem = reach2d_problem(features=False)
    train, test = reach[list(range(10))], reach[[10, 11]]
    widths = [1.0, 8.0]
    search = cross_validate_width(
        problem, train.x, train.y, widths, criterion="trajectory", order=1
    )
    torch.testing.assert_close(search.scores, search.folds.median(1).values)
    assert search.best == widths[int(search.scores.argmin())]
    # one fold by hand: fit on the other nine demos, plan demo 3's scene, RMS distance
    keep = [d for d in range(10) if d != 3]
    cost = KernelCost(train.x[keep], train.y[keep], 8.0, order=1)
    fit_kernel(cost, problem)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = plan(cost, problem, cost.initial_guess(train.x[3:4, 0], train.y[3:4]), train.y[3:4])
    err = float((res.x - train.x[3:4]).pow(2).sum(-1).mean().sqrt())
    assert float(search.folds[1, 3]) == pytest.approx(err, rel=1e-6)
    # the chosen width plans the held-out scenes
    cost = KernelCost(train.x, train.y, search.best, order=1)
    fit_kernel(cost, problem)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = plan(cost, problem, cost.initial_guess(test.x[:, 0], test.y), test.y)
    assert all(s == "converged" for s in res.status)
    assert float(res.violation.max()) <= 1e-9
    errors = (res.x - test.x).pow(2).sum(-1).mean(1).sqrt()
    guess = demo_mean_guess(train.x, test.x[:, 0])
    guess_err = (guess - test.x).pow(2).sum(-1).mean(1).sqrt()
    assert bool((errors < 0.5 * guess_err).all()), (errors, guess_err)


def test_nonneg_falls_back_to_nnls_when_piqp_fails(reach, monkeypatch):
    import qpsolvers
    from qpsolvers import Solution

    problem, x, y = reach_case(reach)
    ref = fit_kernel(KernelCost(x, y, 1.5), problem, alpha_nonneg=True, orient="none")

    def failing(qp, solver=None, **kwargs):
        return Solution(qp)  # found is None, x is None

    monkeypatch.setattr(qpsolvers, "solve_problem", failing)
    fit = fit_kernel(KernelCost(x, y, 1.5), problem, alpha_nonneg=True, orient="none")
    assert fit.method == "nnls"
    assert float(fit.alpha.min()) >= 0 and abs(float(fit.alpha.sum()) - 1) < 1e-12
    assert fit.loss <= ref.loss * (1 + 1e-6) + 1e-20


def test_trajectory_cross_validation_takes_plan_options_as_an_object(reach):
    """``plan_options`` may be a :class:`PlanOptions` (it was read as a mapping: TypeError),
    with the same folds as the mapping of the same keys."""
    from torchikkt.plan import PlanOptions

    problem = reach2d_problem(features=False)
    x, y = reach.x[:3], reach.y[:3]
    kw = {"criterion": "trajectory", "order": 1}
    got = cross_validate_width(
        problem, x, y, [4.0], plan_options=PlanOptions(warn=False, max_iterations=30), **kw
    )
    want = cross_validate_width(
        problem, x, y, [4.0], plan_options={"warn": False, "max_iterations": 30}, **kw
    )
    torch.testing.assert_close(got.folds, want.folds, rtol=0, atol=0)
    assert bool(torch.isfinite(got.folds).all())

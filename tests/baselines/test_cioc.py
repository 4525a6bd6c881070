"""CIOC baseline (Levine & Koltun 2012): objective, derivatives and recovery of weights.

References are independent of the code under test: Hessians and gradients of the cost come
from ``torch.autograd.functional``, exactly optimal demos of a quadratic problem from one
linear solve (``tests/helpers.quadratic_model``), objective gradients from central finite
differences.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import F64, quadratic_model, rel_err, trajectory

from torchikkt.baselines import CIOCObjective, fit_cioc
from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.problem import Acceleration, Function, StateTarget, Velocity

T, N = 8, 2
MAPS = {"acceleration": "shared", "velocity": "shared", "goal": "shared", "via": "direct"}
TRUTH = torch.tensor([1.0, 0.2, 20.0, 3.0, 6.0, 3.0], dtype=F64)  # acc, vel, goal, via(3)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def features():
    return [
        Acceleration(from_rest=True),
        Velocity(),
        StateTarget("goal", target=(0, 2), times="final"),
        StateTarget("via", target=(2, 4), times=[3, 4, 5]),
    ]


def scenes(count: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x0 = torch.randn(count, N, generator=gen, dtype=F64)
    y = 2.0 * torch.randn(count, 4, generator=gen, dtype=F64)
    return x0, y


def optimal_demos(cost, x0, y):
    """Exact minimizers of a quadratic unconstrained cost, one linear solve per scene."""
    demos = []
    for d in range(x0.shape[0]):
        hess, grad = quadratic_model(cost, x0[d], y[d], T)
        z = torch.linalg.solve(hess, -grad)
        demos.append(trajectory(x0[d], z, T))
    return torch.cat(demos)


def truth_cost():
    cost = SquaredFeatureCost(features(), T, MAPS)
    cost.set_parameter_vector(TRUTH)
    return cost


def wiggle(term_name="wiggle"):
    """A nonlinear feature (its exact Hessian has second-order terms)."""

    def fn(xw, y):
        return torch.stack([torch.sin(xw[1, 0] - xw[0, 1]), xw[1, 0] * xw[1, 1] - 0.3])

    return Function(term_name, fn, dim=2, order=1, times="all")


def test_gradients_and_hessians_match_autograd():
    feats = features() + [wiggle()]
    cost = SquaredFeatureCost(feats, T, {**MAPS, "wiggle": "direct"})
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in cost.parameters():
            p.copy_(0.5 + torch.rand(p.shape, generator=gen, dtype=F64))
    x0, y = scenes(2, seed=4)
    x = torch.cat([x0[:, None], torch.randn(2, T, N, generator=gen, dtype=F64)], 1)
    obj = CIOCObjective(cost, x, y, hessian="exact")
    gn = CIOCObjective(cost, x, y, hessian="gauss_newton")
    w = cost.slot_weights().detach()
    for d in range(2):

        def f(z, d=d):
            return cost(trajectory(x0[d], z, T), y[d : d + 1]).sum()

        z = x[d, 1:].reshape(-1)
        grad = torch.autograd.functional.jacobian(f, z)
        hess = torch.autograd.functional.hessian(f, z)
        torch.testing.assert_close(obj.gradients(w)[d], grad, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(obj.hessians(w)[d], hess, rtol=1e-10, atol=1e-10)
        # Gauss-Newton drops the second-order terms of the nonlinear feature only
        assert float((gn.hessians(w)[d] - hess).abs().max()) > 1e-3


def test_objective_gradient_matches_finite_differences():
    cost = truth_cost()
    x0, y = scenes(3)
    x = optimal_demos(cost, x0, y)
    x = x + 1e-2 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=F64)
    x[:, 0] = x0
    obj = CIOCObjective(cost, x, y, weight_decay=1e-3)
    w = (cost.slot_weights().detach() * 0.7).requires_grad_(True)
    (grad,) = torch.autograd.grad(obj(w), w)
    fd = torch.zeros_like(w)
    for i in range(w.numel()):
        e = torch.zeros_like(w)
        e[i] = 1e-6
        fd[i] = (obj(w.detach() + e) - obj(w.detach() - e)) / 2e-6
    assert float((grad - fd).abs().max()) <= 1e-6 * max(1.0, float(fd.abs().max()))
    # the objective is ½ gᵀH⁻¹g - ½ log|H| (+ γ Σ w) per demo, by direct evaluation
    with torch.no_grad():
        g, h = obj.gradients(w), obj.hessians(w)
        direct = (
            sum(
                0.5 * g[d] @ torch.linalg.solve(h[d], g[d]) - 0.5 * torch.logdet(h[d])
                for d in range(3)
            )
            + 1e-3 * w.sum()
        )
    assert math.isclose(float(obj(w.detach())), float(direct), rel_tol=1e-12)


def test_fit_recovers_weights_of_exactly_optimal_demos():
    truth = truth_cost()
    x0, y = scenes(4)
    x = optimal_demos(truth, x0, y)
    cost = SquaredFeatureCost(features(), T, MAPS)  # starts from all ones
    res = fit_cioc(cost, x, y, weight_decay=1e-8)
    w_true = truth.slot_weights().detach()
    w_true = w_true / w_true.sum()
    assert math.isclose(float(res.weights.sum()), 1.0, rel_tol=1e-12)
    assert rel_err(res.weights, w_true) <= 1e-3
    # the demos are near-stationary for the found weights, relative to the feature gradients
    scale = CIOCObjective(cost, x, y).gradient_columns.abs().max()
    assert float(res.gradient_norms.max()) <= 1e-4 * float(scale)
    # the cost was written normalized; the likelihood's own scale is reported separately
    torch.testing.assert_close(cost.slot_weights().detach(), res.weights)
    assert res.scale > 1.0 and res.converged


def test_fit_finds_the_likelihood_scale():
    truth = truth_cost()
    x0, y = scenes(4, seed=2)
    x = optimal_demos(truth, x0, y)
    x = x + 1e-3 * torch.randn(x.shape, generator=torch.Generator().manual_seed(5), dtype=F64)
    x[:, 0] = x0
    cost = SquaredFeatureCost(features(), T, MAPS)
    res = fit_cioc(cost, x, y)
    obj = CIOCObjective(cost, x, y)
    raw = res.weights * res.scale
    best = float(obj(raw))
    assert math.isclose(best, res.objective, rel_tol=1e-9)
    for s in (0.9, 1.1):
        assert float(obj(raw * s)) > best


def test_gaussian_map_is_fitted_through_its_own_parameters():
    feats = features()
    cost = SquaredFeatureCost(feats, T, {**MAPS, "via": {"type": "gaussian", "mean": 4.0}})
    truth = truth_cost()
    x0, y = scenes(4, seed=6)
    x = optimal_demos(truth, x0, y)
    res = fit_cioc(cost, x, y, weight_decay=1e-6)
    assert math.isfinite(res.objective)
    assert 3.0 <= float(cost.maps["via"].mean.detach()) <= 5.0
    torch.testing.assert_close(cost.slot_weights().detach().sum(), torch.tensor(1.0, dtype=F64))


def test_bad_inputs_are_rejected():
    cost = truth_cost()
    x0, y = scenes(2)
    x = optimal_demos(cost, x0, y)
    with pytest.raises(ConfigError):
        CIOCObjective(cost, x, y, hessian="newton")
    with pytest.raises(ConfigError):
        CIOCObjective(cost, x, y, weight_decay=-1.0)
    with pytest.raises(ShapeError):
        CIOCObjective(cost, x[:, :-1], y)
    with pytest.raises(ShapeError):
        CIOCObjective(cost, x, y[:1])

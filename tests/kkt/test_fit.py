"""End-to-end tests of the inverse KKT fits: hidden weights in, the same weights back out.

Demonstrations are made exactly optimal for hidden weights (normalized to ``Σw = 1``) by
solving the KKT linear system of the forward QP (:mod:`helpers`); the wall inequality is
active by construction, with a positive multiplier, and the box inequalities strictly
inactive. The fits must then recover the hidden weights.
"""

from __future__ import annotations

import functools
import importlib
import json
import math

import numpy as np
import pytest
import torch
from helpers import (
    F32,
    F64,
    HORIZON,
    STATE_DIM,
    TOL,
    assert_close,
    flipped_problem,
    identifiability,
    make_optimal_demos,
    point_demos,
    point_features,
    rel_err,
    set_hidden_weights,
)
from qpsolvers import Solution
from torch.func import functional_call

from torchikkt.costs import Gaussian, LinearMap, RBFTime, Shared, SquaredFeatureCost
from torchikkt.errors import ConfigError, DegenerateFeaturesError, QPSolveError
from torchikkt.kkt import KKTLoss, fit, fit_linear, fit_nonlinear
from torchikkt.problem import Acceleration, Linear, Problem, StateTarget, Velocity

qp_module = importlib.import_module("torchikkt.kkt.exact")
nonlinear_module = importlib.import_module("torchikkt.kkt.nonlinear")

# A tight solver tolerance, so that the 1e-6 bound on the weights measures the method and
# not PIQP's stopping rule (see test_default_solver_tolerance_recovers_weights).
EPS = 1e-12

A_ACC = [[1.0, 0.0], [0.8, 0.2], [0.5, 0.5], [0.2, 0.8], [0.0, 1.0]]  # 5 acc steps, 2 params
A_LIN = [
    [1.0, 0.2, 0.0],
    [0.6, 0.6, 0.0],
    [0.2, 1.0, 0.1],
    [0.0, 0.6, 0.6],
    [0.0, 0.2, 1.0],
    [0.1, 0.0, 1.0],
]

# weight-map table: name -> SquaredFeatureCost keyword arguments (fresh maps on every call)
MAPS = {
    "direct": lambda: dict(weights=None),
    "shared": lambda: dict(weights="shared"),
    "rbf": lambda: dict(
        weights={
            "acc": RBFTime(3, 2.0),
            "vel": RBFTime(2, 3.0),
            "lin": {"type": "rbf", "count": 2, "width": 2.0},
        },
        default=Shared(),
    ),
    "linear": lambda: dict(
        weights={"acc": LinearMap(A_ACC), "lin": LinearMap(torch.tensor(A_LIN))},
        default="shared",
    ),
}
# scenario table: name -> (problem kind, nonneg)
SCENARIOS = {
    "free": ("free", False),
    "eq": ("eq", False),
    "eq_ineq": ("ineq", False),
    "eq_ineq_nonneg": ("ineq", True),
}


def new_cost(map_name: str) -> SquaredFeatureCost:
    return SquaredFeatureCost(point_features(), HORIZON, **MAPS[map_name]())


@functools.cache
def hidden(map_name: str, kind: str, seed: int = 1, count: int = 4, zero: tuple = ()):
    """Hidden cost, its slot weights and exact demos (cached; do not modify them)."""
    cost = new_cost(map_name)
    set_hidden_weights(cost, seed, zero=zero)
    problem, demos = point_demos(kind, cost, count=count)
    return cost, cost.slot_weights().detach().clone(), problem, demos


def noisy(x: torch.Tensor, sigma: float, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    out = x.clone()
    out[:, 1:] += sigma * torch.randn(out[:, 1:].shape, generator=gen, dtype=F64)
    return out


def near_zero(w: torch.Tensor) -> int:
    return int((w.abs() <= 1e-6 * w.abs().max()).sum())


# --------------------------------------------------------------------------------------------
# exact recovery
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("map_name", list(MAPS))
def test_recovers_hidden_weights(map_name, scenario):
    kind, nonneg = SCENARIOS[scenario]
    true_cost, w_true, problem, demos = hidden(map_name, kind)
    # the design is identifiable: exactly one direction of ρ explains the demos
    sv = identifiability(true_cost, problem, demos.x, demos.y)
    assert sv[-1] <= 1e-10 * sv[0] and sv[-2] >= 1e-3 * sv[0]

    cost = new_cost(map_name)
    res = fit_linear(cost, problem, demos.x, demos.y, nonneg=nonneg, eps=EPS)
    assert res.status == "optimal" and res.method == "joint"
    assert rel_err(res.weights, w_true) <= TOL[F64].weights
    assert rel_err(res.rho, true_cost.parameter_vector()) <= 10 * TOL[F64].weights
    assert_close(res.weights.sum(), 1.0)
    assert res.loss <= TOL[F64].loss and res.residuals.shape == (demos.x.shape[0],)
    # the cost is updated in place, and the per-feature views agree with the slot weights
    assert_close(cost.slot_weights().detach(), res.weights, rtol=0, atol=0)
    assert list(res.feature_weights) == [f.name for f in cost.features]
    assert_close(torch.cat(list(res.feature_weights.values())), res.weights, rtol=0, atol=0)
    assert res.steps["goal"].tolist() == [HORIZON] and res.steps["acc"].tolist() == [2, 3, 4, 5, 6]
    assert res.relevant_features == [f.name for f in cost.features]
    # the fit's multipliers are the true ones of the forward problem
    for d, lam in enumerate(res.active_multipliers):
        assert len(lam) == len(res.labels[d]) == len(demos.multipliers[d])
        expected = [demos.multipliers[d][lab] for lab in res.labels[d]]
        assert_close(lam, torch.tensor(expected, dtype=F64), rtol=1e-5, atol=1e-7)
    # the planner's layout holds the same numbers: name -> (D, R, m), 0 where inactive
    assert set(res.multipliers) == {t.name for t in problem.equalities + problem.inequalities}
    for t in problem.equalities + problem.inequalities:
        steps = t.steps(HORIZON).tolist()
        assert res.multipliers[t.name].shape == (demos.x.shape[0], len(steps), t.output_dim(2))
    for d, (labels, lam) in enumerate(zip(res.labels, res.active_multipliers)):
        for (name, step, comp), value in zip(labels, lam):
            r = problem.terms[[t.name for t in problem.terms].index(name)].steps(HORIZON)
            assert res.multipliers[name][d, r.tolist().index(step), comp] == value
    placed = sum(int((v != 0).sum()) for v in res.multipliers.values())
    assert placed == sum(int((lam != 0).sum()) for lam in res.active_multipliers)
    if kind == "ineq":
        assert all(
            lab[-1] == ("wall", 4, 0) and lam[-1] > 0
            for lab, lam in zip(res.labels, res.active_multipliers)
        )


@pytest.mark.parametrize(
    "map_name, kind",
    [(m, k) for m in MAPS for k in ("free", "eq", "ineq")],
)
def test_default_solver_tolerance_recovers_weights(map_name, kind):
    _, w_true, problem, demos = hidden(map_name, kind)
    for method in ("joint", "projected"):
        res = fit_linear(new_cost(map_name), problem, demos.x, demos.y, method=method)
        assert rel_err(res.weights, w_true) <= TOL[F64].weights, method


def scaled_point_features(scales: dict[str, float]) -> list:
    """The point features with some of them multiplied by a factor (same weights' meaning)."""
    out = []
    for f in point_features():
        k = scales.get(f.name, 1.0)
        if isinstance(f, StateTarget):
            f.scale *= k
        elif k != 1.0:
            f = Linear(f.name, C=(k * f.C).tolist(), order=f.order, times=f.times)
        out.append(f)
    return out


@pytest.mark.parametrize("kind", ["free", "eq", "ineq"])
@pytest.mark.parametrize(
    "scales, tol",
    [
        ({"goal": 300.0, "via": 1e-2}, TOL[F64].weights),
        # gradients of "lin" are 1e-6 of the rest, so the demos pin its weights only to a
        # condition number of ~3e6 (without the equilibration the error was ~5e-3 here)
        ({"lin": 1e-3, "goal": 1e-2}, 1e-4),
    ],
)
def test_badly_scaled_features_are_recovered_at_the_default_tolerance(kind, scales, tol):
    # Gradient magnitudes differing by up to 1e9 between features: the QP is
    # column-equilibrated before PIQP (absolute tolerances), then polished on its active set.
    cost = SquaredFeatureCost(scaled_point_features(scales), HORIZON)
    set_hidden_weights(cost, seed=3)
    w_true = cost.slot_weights().detach().clone()
    problem, demos = point_demos(kind, cost)
    res = fit_linear(
        SquaredFeatureCost(scaled_point_features(scales), HORIZON),
        problem,
        demos.x,
        demos.y,
        nonneg=kind == "ineq",
    )
    assert res.status == "optimal" and res.polished
    assert rel_err(res.weights, w_true) <= tol
    assert res.loss <= 1e-20


@pytest.mark.parametrize("kind", ["free", "eq", "ineq"])
@pytest.mark.parametrize("map_name", list(MAPS))
def test_joint_and_projected_agree(map_name, kind):
    _, w_true, problem, demos = hidden(map_name, kind)
    joint = fit_linear(new_cost(map_name), problem, demos.x, demos.y, eps=EPS)
    proj = fit_linear(new_cost(map_name), problem, demos.x, demos.y, method="projected", eps=EPS)
    assert proj.method == "projected"
    assert rel_err(proj.weights, joint.weights) <= TOL[F64].weights
    assert rel_err(proj.weights, w_true) <= TOL[F64].weights
    assert proj.loss <= TOL[F64].loss
    for a, b in zip(joint.active_multipliers, proj.active_multipliers):
        assert_close(a, b, rtol=1e-5, atol=1e-7)
    for name, lam in joint.multipliers.items():
        assert_close(lam, proj.multipliers[name], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("method", ["joint", "projected"])
def test_noisy_demos_fit_matches_kkt_loss(method):
    """On noisy demos the QP optimum has loss > 0; its report agrees with KKTLoss."""
    _, _, problem, demos = hidden("direct", "free")
    x = noisy(demos.x, 3e-3)
    cost = new_cost("direct")
    res = fit_linear(cost, problem, x, demos.y, method=method, eps=EPS)
    out = KKTLoss(problem, x, demos.y)(cost)
    assert res.loss > 1e-8
    assert_close(res.loss, out.loss.item(), rtol=1e-8, atol=0)
    assert_close(res.residuals, out.residuals.detach(), rtol=1e-8, atol=1e-14)
    assert bool((res.weights >= -1e-12).all())


def test_nonneg_changes_the_fit_when_the_multiplier_would_be_negative():
    _, w_true, _, demos = hidden("shared", "ineq")
    problem = flipped_problem()
    plain = fit_linear(new_cost("shared"), problem, demos.x, demos.y, eps=EPS)
    assert rel_err(plain.weights, w_true) <= TOL[F64].weights
    assert all(lam[-1] < -1e-3 for lam in plain.active_multipliers)
    cost = new_cost("shared")
    res = fit_linear(cost, problem, demos.x, demos.y, nonneg=True, eps=EPS)
    assert all(lam[-1] >= -1e-10 for lam in res.active_multipliers)
    assert res.loss > 1e-6 and rel_err(res.weights, w_true) > 1e-2
    out = KKTLoss(problem, demos.x, demos.y, nonneg=True)(cost)
    assert_close(res.loss, out.loss.item(), rtol=1e-6, atol=0)
    assert_close(res.weights.sum(), 1.0)


def test_projected_method_rejects_nonneg():
    # the projected Λ has no multipliers to bound: nonneg needs the joint QP
    _, _, _, demos = hidden("shared", "ineq")
    with pytest.raises(ConfigError, match="nonneg"):
        fit_linear(
            new_cost("shared"),
            flipped_problem(),
            demos.x,
            demos.y,
            nonneg=True,
            method="projected",
        )


def test_fitted_weights_minimize_kkt_loss_by_lbfgs():
    """The QP optimum equals an L-BFGS minimum of the normalized KKT loss (noisy demos)."""
    _, _, problem, demos = hidden("shared", "free")
    x = noisy(demos.x, 3e-3)
    qp = fit_linear(new_cost("shared"), problem, x, demos.y, eps=EPS)
    assert qp.loss > 1e-8 and float(qp.weights.min()) > 1e-2  # an interior optimum

    cost = new_cost("shared")
    loss_fn = KKTLoss(problem, x, demos.y)
    names = [f"cost.maps.{f.name}.rho" for f in cost.features]
    wrapped = _LossOf(loss_fn, cost)
    counts = torch.tensor([len(cost.maps[f.name].steps) for f in cost.features], dtype=F64)

    def weights_of(theta):
        # softmax over features, spread over each feature's steps: Σ_slots w = 1
        return torch.softmax(theta, 0) / counts

    def loss_of(theta):
        rho = weights_of(theta)
        params = {n: rho[i : i + 1] for i, n in enumerate(names)}
        return functional_call(wrapped, params, ())

    theta = torch.zeros(len(names), dtype=F64, requires_grad=True)
    opt = torch.optim.LBFGS(
        [theta],
        max_iter=500,
        tolerance_grad=1e-15,
        tolerance_change=1e-18,
        line_search_fn="strong_wolfe",
    )

    def closure():
        opt.zero_grad()
        val = loss_of(theta)
        val.backward()
        return val

    opt.step(closure)
    with torch.no_grad():
        lbfgs_loss = loss_of(theta).item()
        rho = weights_of(theta)
    lbfgs_w = torch.cat([rho[i].expand(int(c)) for i, c in enumerate(counts)])
    assert abs(lbfgs_loss - qp.loss) <= 1e-6 * qp.loss
    assert lbfgs_loss >= qp.loss * (1 - 1e-9)  # the QP is the global minimum
    assert rel_err(lbfgs_w, qp.weights) <= 1e-5


class _LossOf(torch.nn.Module):
    def __init__(self, loss_fn, cost):
        super().__init__()
        self.loss_fn, self.cost = loss_fn, cost

    def forward(self):
        return self.loss_fn(self.cost).loss


# --------------------------------------------------------------------------------------------
# invariances and inputs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["joint", "projected"])
def test_demo_order_invariance(method):
    _, _, problem, demos = hidden("direct", "ineq")
    x = noisy(demos.x, 1e-3)  # a non-trivial optimum, so the check is not just w_true twice
    perm = torch.tensor([3, 1, 0, 2])
    kw = dict(method=method, eps=EPS, check_feasibility=False)  # noisy demos on purpose
    a = fit_linear(new_cost("direct"), problem, x, demos.y, **kw)
    b = fit_linear(new_cost("direct"), problem, x[perm], demos.y[perm], **kw)
    assert rel_err(b.weights, a.weights) <= TOL[F64].weights
    assert_close(b.loss, a.loss, rtol=1e-6, atol=1e-14)
    assert_close(b.residuals, a.residuals[perm], rtol=1e-5, atol=1e-12)
    assert b.labels == [a.labels[int(p)] for p in perm]


@pytest.mark.parametrize("map_name", ["direct", "rbf"])
def test_float32_demos_are_converted(map_name):
    _, w_true, problem, demos = hidden(map_name, "ineq")
    cost = new_cost(map_name)
    res = fit_linear(cost, problem, demos.x.to(F32), demos.y.to(F32), tol=1e-5, eps=EPS)
    assert res.weights.dtype == F64
    assert rel_err(res.weights, w_true) <= TOL[F32].weights
    assert all(lab[-1] == ("wall", 4, 0) for lab in res.labels)  # still active in float32


@pytest.mark.numerics
def test_relevant_features_excludes_a_zero_weight_feature():
    true_cost, w_true, problem, demos = hidden("shared", "eq", zero=("vel",))
    assert true_cost.maps["vel"].rho.item() == 0.0
    res = fit_linear(new_cost("shared"), problem, demos.x, demos.y)
    assert res.relevant_features == ["acc", "goal", "via", "lin"]
    assert res.feature_weights["vel"].abs().max().item() <= 1e-6 * res.weights.max().item()
    # a zero weight sits on the bound w ≥ 0 with a zero bound multiplier (no strict
    # complementarity): the weights must still come back exactly
    assert rel_err(res.weights, w_true) <= TOL[F64].weights
    # and no weight is reported below its bound, not even by round-off
    assert bool((res.weights >= 0).all())
    # the threshold is relative to the largest weight
    top = max(res.feature_weights, key=lambda k: res.feature_weights[k].max().item())
    strict = fit_linear(new_cost("shared"), problem, demos.x, demos.y, relevance=0.999)
    assert strict.relevant_features == [top]


@pytest.mark.parametrize("eps", [1e-10, 1e-12])
def test_eps_bounds_the_duality_gap(eps):
    _, _, problem, demos = hidden("shared", "eq", zero=("vel",))
    res = fit_linear(new_cost("shared"), problem, demos.x, demos.y, eps=eps)
    assert 0 <= res.duality_gap <= 1e3 * eps
    assert res.primal_residual <= 1e3 * eps and res.dual_residual <= 1e3 * eps


@pytest.mark.parametrize(
    "options",
    [dict(sparsity="l2", gamma=0.05), dict(sparsity="lp", p=3.0), dict(sparsity="lp", p=4.0)],
    ids=["l2", "lp3", "lp4"],
)
def test_sparsity_variants(options):
    _, _, problem, demos = hidden("direct", "free")
    x = noisy(demos.x, 2e-2)
    base = fit_linear(new_cost("direct"), problem, x, demos.y)
    res = fit_linear(new_cost("direct"), problem, x, demos.y, **options)
    w, w0 = res.weights, base.weights
    assert_close(w.sum(), 1.0)
    assert bool((w >= -1e-9).all())
    assert near_zero(w) >= near_zero(w0)
    # each variant lowers its own objective from the plain optimum it starts at
    if options["sparsity"] == "l2":
        gamma = options["gamma"]
        assert res.loss - gamma * float(w @ w) <= base.loss - gamma * float(w0 @ w0) + 1e-12
        assert near_zero(w) > near_zero(w0)
    else:
        p = options["p"]

        def ratio(r):
            return r.loss / float((r.weights.clamp(min=0) ** p).sum()) ** (2.0 / p)

        assert ratio(res) <= ratio(base) * (1 + 1e-9)
        assert near_zero(w) > near_zero(w0)


def test_result_table_and_dict():
    _, _, problem, demos = hidden("shared", "ineq")
    res = fit_linear(new_cost("shared"), problem, demos.x, demos.y)
    lines = res.table().splitlines()
    assert len(lines) == 2 + len(res.feature_weights)
    assert all(any(line.startswith(name) for line in lines) for name in res.feature_weights)
    assert "optimal" in lines[-1]
    data = json.loads(json.dumps(res.to_dict()))
    assert data["status"] == "optimal" and data["method"] == "joint"
    assert data["feature_weights"]["acc"] == res.feature_weights["acc"].tolist()
    assert math.isclose(sum(sum(v) for v in data["feature_weights"].values()), 1.0)


def test_fit_dispatches_on_linearity():
    _, w_true, problem, demos = hidden("rbf", "eq")
    res = fit(new_cost("rbf"), problem, demos.x, demos.y, eps=EPS)
    assert res.method == "joint" and rel_err(res.weights, w_true) <= TOL[F64].weights
    gauss = SquaredFeatureCost(
        point_features(), HORIZON, weights={"acc": "gaussian"}, default="shared"
    )
    res = fit(gauss, problem, demos.x, demos.y, restarts=1, max_iter=5)
    assert res.method == "lbfgs"
    assert_close(res.weights.sum(), 1.0)


# --------------------------------------------------------------------------------------------
# nonlinear: a Gaussian time profile
# --------------------------------------------------------------------------------------------

G_T, G_MEAN, G_STD = 10, 5.3, 1.4


def gaussian_setup():
    feats = [
        Acceleration("acc", from_rest=True),
        StateTarget("target", target=(0, 2), times=range(3, 9)),
    ]
    problem = Problem(G_T, STATE_DIM, feats, scene_dim=2)
    true = SquaredFeatureCost(
        feats, G_T, weights={"acc": Shared(0.3), "target": Gaussian(1.0, G_MEAN, G_STD)}
    )
    with torch.no_grad():  # normalize Σ w = 1
        total = float(true.slot_weights().sum())
        true.maps["acc"].rho.div_(total)
        true.maps["target"].log_amplitude.sub_(math.log(total))
    gen = torch.Generator().manual_seed(11)
    x0 = torch.rand(3, STATE_DIM, generator=gen, dtype=F64)
    y = 1.0 + 2.0 * torch.rand(3, 2, generator=gen, dtype=F64)
    demos = make_optimal_demos(problem, true, x0, y)
    return feats, problem, true, demos


def test_fit_nonlinear_recovers_a_gaussian_profile():
    feats, problem, true, demos = gaussian_setup()
    w_true = true.slot_weights().detach()
    assert_close(w_true.sum(), 1.0)
    cost = SquaredFeatureCost(feats, G_T, weights={"acc": "shared", "target": "gaussian"})
    res = fit_nonlinear(cost, problem, demos.x, demos.y, restarts=3, max_iter=200)
    assert res.method == "lbfgs" and res.status == "optimal"
    g = cost.maps["target"]
    assert abs(g.mean.item() - G_MEAN) <= 1e-4
    assert abs(g.log_std.exp().item() - G_STD) <= 1e-4
    # the amplitude-normalized profile over the window of steps 3..8
    profile = res.feature_weights["target"] / res.feature_weights["target"].max()
    true_profile = true.feature_weights()[1].detach()
    assert_close(profile, true_profile / true_profile.max(), rtol=0, atol=1e-4)
    assert rel_err(res.weights, w_true) <= 1e-4
    assert_close(res.weights.sum(), 1.0)
    assert res.loss <= 1e-12


@pytest.mark.parametrize("kind", ["free", "eq", "ineq"])
def test_slot_residuals_equal_the_kkt_loss(kind):
    # fit_nonlinear evaluates the features once and the loss as a linear map of w; it must be
    # the KKT loss itself, at the optimum (exact demos) and away from it.
    _, _, problem, demos = hidden("shared", kind)
    noisy_x = noisy(demos.x, 1e-3)
    cost = SquaredFeatureCost(point_features(), HORIZON, weights={"acc": "gaussian"})
    for x in (demos.x, noisy_x):
        fast = nonlinear_module._SlotResiduals(cost, problem, x, demos.y, 1e-6)
        reference = KKTLoss(problem, x, demos.y)
        for seed in range(3):
            nonlinear_module._randomize(cost, torch.Generator().manual_seed(seed))
            w = cost.slot_weights()
            want = reference(cost).loss
            got = fast.loss(w)
            assert_close(got, want, rtol=1e-10, atol=1e-24)
            # and its gradient in the map parameters
            (g_fast,) = torch.autograd.grad(got, cost.maps["acc"].mean)
            (g_ref,) = torch.autograd.grad(reference(cost).loss, cost.maps["acc"].mean)
            assert_close(g_fast, g_ref, rtol=1e-8, atol=1e-20)


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def test_all_zero_features_are_degenerate():
    problem = Problem(HORIZON, STATE_DIM, [Velocity(), Acceleration(from_rest=True)])
    x = torch.ones(3, HORIZON + 1, STATE_DIM, dtype=F64) * torch.tensor([0.5, -1.0], dtype=F64)
    cost = SquaredFeatureCost(problem.features, HORIZON)
    with pytest.raises(DegenerateFeaturesError, match="zero"):
        fit_linear(cost, problem, x)
    with pytest.raises(DegenerateFeaturesError):
        fit(cost, problem, x)


@pytest.mark.parametrize(
    "make_cost, options, match",
    [
        (lambda: SquaredFeatureCost(point_features(), HORIZON, weights="gaussian"), {}, "linear"),
        (lambda: new_cost("shared"), dict(method="dense"), "method"),
        (lambda: new_cost("shared"), dict(sparsity="l1"), "sparsity"),
    ],
    ids=["gaussian_map", "bad_method", "bad_sparsity"],
)
def test_fit_linear_config_errors(make_cost, options, match):
    _, _, problem, demos = hidden("shared", "eq")
    with pytest.raises(ConfigError, match=match):
        fit_linear(make_cost(), problem, demos.x, demos.y, **options)


def test_qp_not_found_raises(monkeypatch):
    _, _, problem, demos = hidden("shared", "eq")

    def not_found(qp, **kwargs):
        return Solution(problem=qp, found=False)

    monkeypatch.setattr(qp_module, "solve_problem", not_found)
    for method in ("joint", "projected"):
        with pytest.raises(QPSolveError, match="did not solve"):
            fit_linear(new_cost("shared"), problem, demos.x, demos.y, method=method)


def test_qp_solution_failing_its_checks_raises(monkeypatch):
    _, _, problem, demos = hidden("shared", "eq")
    real = qp_module.solve_problem

    def corrupted(qp, **kwargs):
        sol = real(qp, **kwargs)
        sol.x = np.asarray(sol.x) + 0.1  # violates Σ w = 1
        return sol

    monkeypatch.setattr(qp_module, "solve_problem", corrupted)
    with pytest.raises(QPSolveError, match="fails its checks"):
        fit_linear(new_cost("shared"), problem, demos.x, demos.y)

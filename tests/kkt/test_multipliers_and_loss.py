"""Tests of torchikkt.kkt: active sets, multiplier elimination and the KKT loss.

The reference throughout is an explicit computation independent of the library's sparse
machinery: the cost gradient by autograd of ``cost(x, y)``, the dense constraint Jacobian of
the active rows by ``torch.autograd.functional``, ``λ`` by ``torch.linalg.lstsq`` and the
residual ``‖∇f + J̃cᵀλ‖²``.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from helpers import (
    F64,
    HORIZON,
    STATE_DIM,
    TOL,
    active_rows,
    affine_model,
    assert_close,
    flipped_problem,
    make_optimal_demos,
    point_demos,
    point_equalities,
    point_features,
    point_inequalities,
    point_problem,
    point_scenes,
    set_hidden_weights,
    trajectory,
)
from torch import nn
from torch.func import functional_call

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ShapeError
from torchikkt.kkt import KKTLoss, RankDeficientWarning, active_sets
from torchikkt.problem import Acceleration, Linear, Problem, Velocity


class QuadraticFormCost(nn.Module):
    """A user cost with its own parameters: ``Σ_t v_tᵀ L Lᵀ v_t + s² ‖x_T - goal‖²``."""

    def __init__(self, scale: float = 0.7) -> None:
        super().__init__()
        self.L = nn.Parameter(torch.tensor([[1.0, 0.0], [0.3, 0.8]], dtype=F64))
        self.s = nn.Parameter(torch.tensor(scale, dtype=F64))

    def forward(self, x, y):
        v = x[:, 1:] - x[:, :-1]
        quad = torch.einsum("bti,ij,btj->b", v, self.L @ self.L.T, v)
        return quad + self.s**2 * (x[:, -1] - y[:, :2]).pow(2).sum(-1)


def squared_cost(seed: int = 3) -> SquaredFeatureCost:
    cost = SquaredFeatureCost(point_features(), HORIZON)
    set_hidden_weights(cost, seed)
    return cost


COSTS = {"squared_direct": squared_cost, "user_quadratic_form": QuadraticFormCost}


def random_demos(count: int = 4, seed: int = 0):
    """Non-optimal trajectories; the wall ``x_4[0] ≤ y[3]`` is touched by some demos.

    demo 0: exactly on the wall; demo 1: 0.3 inside (inactive); demo 2: 5e-7 inside (active
    within the default tol 1e-6); demo 3: 2e-6 outside (violated, |g| > tol: inactive).
    """
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(count, HORIZON + 1, STATE_DIM, generator=gen, dtype=F64)
    _, y = point_scenes(count, seed)
    gaps = [0.0, -0.3, -5e-7, 2e-6][:count]
    for d, gap in enumerate(gaps):
        y[d, 3] = x[d, 4, 0] - gap
    return x, y


def reference(problem, cost, x, y, tol=1e-6):
    """Explicit per-demo residuals, multipliers, labels and stationarity."""
    out = []
    for d in range(x.shape[0]):
        z = x[d, 1:].reshape(-1).clone().requires_grad_(True)
        val = cost(trajectory(x[d, 0], z, problem.horizon), y[d : d + 1]).sum()
        (grad,) = torch.autograd.grad(val, z)
        jac, labels = active_rows(problem, x[d, 0], y[d], z.detach(), tol)
        if jac.shape[0]:
            lam = torch.linalg.lstsq(jac.T, -grad[:, None], driver="gelsd").solution[:, 0]
        else:
            lam = grad.new_zeros(0)
        r = grad + jac.T @ lam
        out.append(dict(res=r.pow(2).sum(), lam=lam, labels=labels, stat=r, grad=grad))
    return out


# --------------------------------------------------------------------------------------------
# the loss against the explicit computation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["free", "eq", "ineq"])
@pytest.mark.parametrize("cost_name", list(COSTS))
def test_loss_equals_explicit_computation(kind, cost_name):
    problem = point_problem(kind)
    cost = COSTS[cost_name]()
    x, y = random_demos()
    out = KKTLoss(problem, x, y)(cost)
    ref = reference(problem, cost, x, y)
    res = torch.stack([r["res"] for r in ref])
    assert res.min().item() > 1e-3  # random demos: a non-trivial residual
    assert_close(out.residuals, res)
    assert_close(out.loss, res.sum())
    for d, r in enumerate(ref):
        assert out.labels[d] == r["labels"]
        assert_close(out.multipliers[d], r["lam"], msg=f"demo {d}")
        assert_close(out.stationarity[d].reshape(-1), r["stat"], msg=f"demo {d}")
        if kind == "free":
            assert_close(out.stationarity[d].reshape(-1), r["grad"])


def test_inactive_inequalities_are_excluded():
    problem = point_problem("ineq")
    x, y = random_demos()
    out = KKTLoss(problem, x, y)(squared_cost())
    eq_labels = [("pin", 2, 0), ("slide", 3, 0)]
    assert out.labels[0] == eq_labels + [("wall", 4, 0)]  # g = 0
    assert out.labels[1] == eq_labels  # g = -0.3
    assert out.labels[2] == eq_labels + [("wall", 4, 0)]  # |g| = 5e-7 ≤ tol
    assert out.labels[3] == eq_labels  # g = +2e-6 > tol
    assert all(lab[0] != "box" for labels in out.labels for lab in labels)
    # the tolerance is the knob: a wide one takes in the demo 0.3 inside the wall
    wide = KKTLoss(problem, x, y, tol=0.5)(squared_cost())
    assert wide.labels[1] == eq_labels + [("wall", 4, 0)]
    assert not torch.allclose(wide.residuals[1], out.residuals[1])
    # and the active set actually changes the residual
    without_wall = KKTLoss(point_problem("eq"), x, y)(squared_cost())
    assert out.residuals[0].item() < without_wall.residuals[0].item()


def test_active_sets_dense_jacobian_matches_autograd():
    problem = point_problem("ineq")
    x, y = random_demos()
    for d, aset in enumerate(active_sets(problem, x, y)):
        jac, labels = active_rows(problem, x[d, 0], y[d], x[d, 1:].reshape(-1), 1e-6)
        assert aset.labels == labels
        assert_close(aset.jacobian, jac)
        assert aset.inequality.tolist() == [lab[0] == "wall" for lab in labels]


def test_constructor_demos_equal_call_demos_and_y_defaults():
    problem = point_problem("ineq")
    cost = squared_cost()
    x, y = random_demos()
    a, b = KKTLoss(problem, x, y)(cost), KKTLoss(problem)(cost, x, y)
    assert_close(a.loss, b.loss, rtol=0, atol=0)
    # a problem that reads no scene works without y
    plain = Problem(
        HORIZON, STATE_DIM, [Velocity(), Acceleration(from_rest=True)], point_equalities()
    )
    vel = SquaredFeatureCost(plain.features, HORIZON)
    assert_close(
        KKTLoss(plain, x)(vel).loss, KKTLoss(plain)(vel, x, x.new_zeros(x.shape[0], 0)).loss
    )


# --------------------------------------------------------------------------------------------
# gradients with respect to the cost parameters
# --------------------------------------------------------------------------------------------


class _LossOf(nn.Module):
    def __init__(self, loss_fn, cost):
        super().__init__()
        self.loss_fn, self.cost = loss_fn, cost

    def forward(self):
        return self.loss_fn(self.cost).loss


@pytest.mark.parametrize("cost_name", list(COSTS))
@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_loss_gradcheck_in_cost_parameters(cost_name, reduction):
    problem = point_problem("ineq")
    cost = COSTS[cost_name]()
    x, y = random_demos()
    wrapped = _LossOf(KKTLoss(problem, x, y, reduction=reduction), cost)
    names = [f"cost.{n}" for n, _ in cost.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for p in cost.parameters())

    def loss_of(*ps):
        return functional_call(wrapped, dict(zip(names, ps)), ())

    assert torch.autograd.gradcheck(loss_of, params)
    # the gradient reaches the module's own parameters in the ordinary drop-in use
    cost.zero_grad()
    wrapped().backward()
    grads = [p.grad for p in cost.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().max().item() > 0 for g in grads)


# --------------------------------------------------------------------------------------------
# optimal demos
# --------------------------------------------------------------------------------------------


def test_optimal_demos_have_zero_loss_and_the_true_multipliers():
    cost = squared_cost(seed=1)
    problem, demos = point_demos("ineq", cost)
    out = KKTLoss(problem, demos.x, demos.y)(cost)
    assert out.loss.item() < TOL[F64].loss
    for d, lam in enumerate(out.multipliers):
        expected = torch.tensor([demos.multipliers[d][lab] for lab in out.labels[d]], dtype=F64)
        assert_close(lam, expected, atol=1e-9)
        assert lam[-1].item() > 0  # the wall pushes
    other = squared_cost(seed=2)
    assert KKTLoss(problem, demos.x, demos.y)(other).loss.item() > 1e-6


def test_user_cost_optimal_demos_have_zero_loss():
    cost = QuadraticFormCost()
    problem = point_problem("eq")
    x0, y = point_scenes(3, seed=4)
    demos = make_optimal_demos(problem, cost, x0, y)
    loss_fn = KKTLoss(problem, demos.x, demos.y)
    assert loss_fn(cost).loss.item() < TOL[F64].loss
    assert loss_fn(QuadraticFormCost(scale=1.5)).loss.item() > 1e-6


# --------------------------------------------------------------------------------------------
# rank-deficient active sets
# --------------------------------------------------------------------------------------------


def test_projector_warn_false_is_quiet_and_gives_the_same_basis():
    from torchikkt.kkt.multipliers import Projector

    jac = torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=torch.float64)
    with pytest.warns(RankDeficientWarning):
        loud = Projector(jac)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = Projector(jac, warn=False)
    assert quiet.rank == loud.rank == 1
    assert_close(quiet.basis, loud.basis)


def test_rank_deficient_active_set_warns_and_keeps_the_residual():
    single = point_problem("ineq")
    duplicated = Problem(
        HORIZON,
        STATE_DIM,
        point_features(),
        point_equalities() + [Linear("pin_copy", [[0.0, 1.0]], [-0.4], order=0, times=[2])],
        point_inequalities(),
    )
    cost = squared_cost()
    x, y = random_demos()
    with pytest.warns(RankDeficientWarning, match="rank-deficient"):
        dup = KKTLoss(duplicated, x, y)(cost)
    with pytest.warns(RankDeficientWarning):
        KKTLoss(duplicated)(cost, x, y)
    ref = KKTLoss(single, x, y)(cost)
    assert_close(dup.residuals, ref.residuals)
    assert_close(dup.stationarity, ref.stationarity)
    for d in range(x.shape[0]):
        labels = dup.labels[d]
        i, j = labels.index(("pin", 2, 0)), labels.index(("pin_copy", 2, 0))
        single_lam = ref.multipliers[d][ref.labels[d].index(("pin", 2, 0))]
        # minimum-norm least squares splits the multiplier evenly over the copies
        assert_close(dup.multipliers[d][i], single_lam / 2)
        assert_close(dup.multipliers[d][j], single_lam / 2)
        # and matches lstsq's minimum-norm solution
        ref_d = reference(duplicated, cost, x[d : d + 1], y[d : d + 1])[0]
        assert_close(dup.multipliers[d], ref_d["lam"], atol=1e-9)


# --------------------------------------------------------------------------------------------
# nonneg multipliers
# --------------------------------------------------------------------------------------------


def test_nonneg_equals_plain_when_multipliers_are_already_nonneg():
    cost = squared_cost(seed=1)
    problem, demos = point_demos("ineq", cost)
    plain = KKTLoss(problem, demos.x, demos.y)(cost)
    nonneg = KKTLoss(problem, demos.x, demos.y, nonneg=True)(cost)
    assert all(lam[-1].item() > 0 for lam in plain.multipliers)
    assert_close(nonneg.residuals, plain.residuals)
    for a, b in zip(nonneg.multipliers, plain.multipliers):
        assert_close(a, b, atol=1e-9)


@pytest.mark.numerics
def test_nonneg_drops_an_inequality_that_pulls_the_wrong_way():
    cost = squared_cost(seed=1)
    _, demos = point_demos("ineq", cost)
    problem = flipped_problem()
    plain = KKTLoss(problem, demos.x, demos.y)(cost)
    nonneg = KKTLoss(problem, demos.x, demos.y, nonneg=True)(cost)
    # least squares explains the demos with a negative multiplier ...
    assert plain.loss.item() < TOL[F64].loss
    assert all(lam[-1].item() < -1e-3 for lam in plain.multipliers)
    assert all(lab[-1] == ("floor", 4, 0) for lab in plain.labels)
    # ... which nonneg forbids: λ = 0 and the floor drops out of the projection
    assert all(lam[-1].item() == 0.0 for lam in nonneg.multipliers)
    without = KKTLoss(point_problem("eq"), demos.x, demos.y)(cost)
    assert_close(nonneg.residuals, without.residuals)
    assert nonneg.residuals.min().item() > 1e-6


@pytest.mark.numerics
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nonneg_residual_is_never_below_the_unconstrained_one(seed):
    problem = point_problem("ineq")
    cost = squared_cost(seed=seed + 10)
    x, y = random_demos(seed=seed)
    for p in (problem, flipped_problem()):
        plain = KKTLoss(p, x, y)(cost)
        nonneg = KKTLoss(p, x, y, nonneg=True)(cost)
        assert bool((nonneg.residuals >= plain.residuals - 1e-12).all())
        for d in range(x.shape[0]):
            ineq = [i for i, lab in enumerate(nonneg.labels[d]) if lab[0] in ("wall", "floor")]
            assert all(nonneg.multipliers[d][i].item() >= 0 for i in ineq)
            if all(plain.multipliers[d][i].item() >= 0 for i in ineq):
                assert_close(nonneg.residuals[d], plain.residuals[d])
            else:
                assert nonneg.residuals[d].item() > plain.residuals[d].item()


# --------------------------------------------------------------------------------------------
# reductions and invariances
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("nonneg", [False, True])
def test_residuals_sum_to_loss_and_mean_reduction(nonneg):
    problem = point_problem("ineq")
    cost = squared_cost()
    x, y = random_demos()
    total = KKTLoss(problem, x, y, nonneg=nonneg)(cost)
    mean = KKTLoss(problem, x, y, nonneg=nonneg, reduction="mean")(cost)
    assert_close(total.loss, total.residuals.sum())
    assert_close(mean.loss, total.loss / x.shape[0])
    assert_close(mean.residuals, total.residuals)


@pytest.mark.parametrize("nonneg", [False, True])
def test_demo_order_does_not_change_the_loss(nonneg):
    problem = point_problem("ineq")
    cost = squared_cost()
    x, y = random_demos()
    perm = torch.tensor([2, 0, 3, 1])
    a = KKTLoss(problem, x, y, nonneg=nonneg)(cost)
    b = KKTLoss(problem, x[perm], y[perm], nonneg=nonneg)(cost)
    assert_close(b.loss, a.loss)
    assert_close(b.residuals, a.residuals[perm])
    assert [b.labels[i] for i in range(4)] == [a.labels[int(p)] for p in perm]


def test_loss_is_quadratic_in_linear_weights():
    problem = point_problem("ineq")
    cost = squared_cost()
    x, y = random_demos()
    loss_fn = KKTLoss(problem, x, y)
    base = loss_fn(cost).loss
    cost.set_parameter_vector(3.0 * cost.parameter_vector())
    assert_close(loss_fn(cost).loss, 9.0 * base)


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def test_errors():
    problem = point_problem("ineq")
    x, y = random_demos()
    with pytest.raises(ShapeError, match="no demos"):
        KKTLoss(problem)(squared_cost())
    with pytest.raises(ValueError, match="reduction"):
        KKTLoss(problem, reduction="max")
    with pytest.raises(ShapeError):
        KKTLoss(problem, x[:, :-1], y)
    with pytest.raises(ShapeError):
        KKTLoss(problem)(squared_cost(), x, y[:2])
    with pytest.raises(ShapeError, match="one value per trajectory"):
        KKTLoss(problem, x, y)(lambda xx, yy: xx.pow(2).sum(dim=(1, 2))[None])


def affine_model_rows(terms, x, y):
    return affine_model(terms, x[0, 0], y[0], HORIZON)


def brute_force_nonneg(grad, j_eq, j_in):
    """min ‖grad + J_eqᵀμ + J_inᵀλ‖² over λ ≥ 0 by trying every subset of free inequality rows."""
    best = None
    count = j_in.shape[0]
    for mask in range(2**count):
        keep = [i for i in range(count) if mask >> i & 1]
        jac = torch.cat([j_eq, j_in[keep]])
        lam = torch.linalg.lstsq(jac.T, -grad[:, None], driver="gelsd").solution[:, 0]
        if bool((lam[j_eq.shape[0] :] >= -1e-12).all()):
            res = (grad + jac.T @ lam).pow(2).sum()
            if best is None or res < best:
                best = res
    return best


@pytest.mark.numerics
@pytest.mark.parametrize("seed", range(6))
def test_nonneg_matches_brute_force_bounded_least_squares(seed):
    """Three coupled active inequalities: ``λ ≥ 0`` is a real bounded least-squares problem."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, HORIZON + 1, STATE_DIM, generator=gen, dtype=F64)
    _, y = point_scenes(1, seed)
    C = torch.randn(3, 2 * STATE_DIM, generator=gen, dtype=F64)
    c = -(C @ x[0, 4:6].reshape(-1))  # active exactly at this demo
    fan = Linear("fan", C, c, order=1, times=[5])
    problem = Problem(HORIZON, STATE_DIM, point_features(), point_equalities(), [fan])
    cost = squared_cost(seed=seed + 20)
    out = KKTLoss(problem, x, y, nonneg=True)(cost)
    assert [lab[0] for lab in out.labels[0]].count("fan") == 3
    ref = reference(problem, cost, x, y)[0]
    j_eq, _, _ = affine_model_rows(problem.equalities, x, y)
    j_in, _, _ = affine_model_rows(problem.inequalities, x, y)
    expected = brute_force_nonneg(ref["grad"], j_eq, j_in)
    assert_close(out.residuals[0], expected, atol=1e-12)
    assert bool((out.multipliers[0][-3:] >= 0).all())

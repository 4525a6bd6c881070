"""Noise-robust fits for constrained problems: the tangent-space GLS and the corrected demos.

The problem is the 2-D point mass of Sec. 6.1 with its contact equalities (a line at steps 3
and 4, one unit down while in contact), fit with the teacher's own features (shared maps), so
exact demos must give the teacher's weights back. Noisy demos are seeded; the estimators must
beat the plain inverse KKT fit's parameter error on them.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import restore_threads  # noqa: F401  (fixture)

from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.curvature import DemoDerivatives
from torchikkt.errors import ConfigError
from torchikkt.experiments import point2d
from torchikkt.kkt import ConstraintCurvature, fit_corrected, fit_gls, fit_linear
from torchikkt.kkt.multipliers import active_sets
from torchikkt.problem import Problem

pytestmark = pytest.mark.usefixtures("restore_threads")
F64 = torch.float64


@pytest.fixture(scope="module")
def contact():
    """Teacher (in span), its constrained problem, 4 exact demos and scenes."""
    torch.set_num_threads(1)
    teacher = point2d.teacher("in-span")
    x0, y = point2d.make_scenes(4)
    x = point2d.reference_motions(x0, y, "in-span")
    problem = point2d.problem(features=teacher.features)
    truth = teacher.parameter_vector().detach().clone()
    return teacher, problem, x, y, truth / truth.sum()


def _cost(teacher):
    return SquaredFeatureCost(teacher.features, point2d.HORIZON, "shared")


def _error(cost, truth) -> float:
    rho = cost.parameter_vector().detach()
    return float((rho / rho.sum() - truth).abs().sum() / truth.abs().sum())


def _noisy(x, sigma, seed):
    gen = torch.Generator().manual_seed(seed)
    out = x.clone()
    out[:, 1:] += sigma * torch.randn(out[:, 1:].shape, generator=gen, dtype=F64)
    return out


def test_constrained_gls_exact_demos_give_exact_weights(contact):
    teacher, problem, x, y, truth = contact
    cost = _cost(teacher)
    res = fit_gls(cost, problem, x, y)
    assert _error(cost, truth) <= 1e-8
    assert math.isclose(float(res.weights.sum()), 1.0, rel_tol=1e-12)
    assert res.noise_scale <= 1e-10 and res.constraint_noise_scale <= 1e-10
    # 4 demos of 10 free coordinates, 3 independent active rows each
    assert res.tangent_dim == 4 * (10 - 3)


def test_constrained_gls_beats_ikkt_and_estimates_the_noise(contact):
    teacher, problem, x, y, truth = contact
    sigma = 0.01
    ikkt, gls = [], []
    for seed in range(3):
        xn = _noisy(x, sigma, seed)
        c1 = _cost(teacher)
        fit_linear(c1, problem, xn, y, check_minima=False, check_feasibility=False)  # noisy
        c2 = _cost(teacher)
        res = fit_gls(c2, problem, xn, y)
        ikkt.append(_error(c1, truth))
        gls.append(_error(c2, truth))
        # both noise estimates read σ off the data: the residual (tangent part) and the
        # constraint values (normal part), from 28 and 12 numbers
        assert 0.6 * sigma < res.noise_scale < 1.6 * sigma
        assert 0.5 * sigma < res.constraint_noise_scale < 1.6 * sigma
    assert sum(gls) < 0.6 * sum(ikkt), (gls, ikkt)


def test_corrected_fit_exact_demos(contact):
    teacher, problem, x, y, truth = contact
    cost = _cost(teacher)
    res = fit_corrected(cost, problem, x, y, options=point2d._PLAN)
    assert _error(cost, truth) <= 1e-8
    assert res.misfit <= 1e-20 and torch.allclose(res.x, x, atol=1e-10)


def test_corrected_fit_beats_ikkt_on_noisy_demos(contact):
    teacher, problem, x, y, truth = contact
    sigma = 0.1
    ikkt, corrected = [], []
    for seed in range(3):
        xn = _noisy(x, sigma, seed)
        c1 = _cost(teacher)
        fit_linear(c1, problem, xn, y, check_minima=False, check_feasibility=False)  # noisy
        c2 = _cost(teacher)
        res = fit_corrected(c2, problem, xn, y, options=point2d._PLAN)
        ikkt.append(_error(c1, truth))
        corrected.append(_error(c2, truth))
        assert res.history == sorted(res.history, reverse=True)  # every step a decrease
        assert 0.7 * sigma < res.noise_scale < 1.3 * sigma
        # the corrected demos are exact KKT points: on the line to machine precision
        cons = problem.evaluate_constraints(res.x, y, jacobian=False)
        assert float(cons.max_violation().max()) <= 1e-10
        assert res.x[:, 0].equal(xn[:, 0])
    assert all(c <= i + 1e-9 for c, i in zip(corrected, ikkt)), (corrected, ikkt)
    assert sum(corrected) < 0.75 * sum(ikkt), (corrected, ikkt)


def test_constraint_curvature_matches_autograd():
    # a nonlinear equality (the point on a circle) and its λ-weighted Hessian
    from torchikkt.problem import Function, Velocity

    circle = Function("circle", lambda xw, y: (xw[-1] ** 2).sum(-1, keepdim=True) - 1.0, dim=1)
    problem = Problem(3, 2, [Velocity()], equalities=[circle])
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 2, generator=gen, dtype=F64)
    y = x.new_zeros(2, 0)
    sets = active_sets(problem, x, y)
    curv = ConstraintCurvature(problem, x, y)
    lam = torch.tensor([0.3, -1.2, 2.0], dtype=F64)
    v = torch.randn(6, generator=gen, dtype=F64)
    for d in range(2):

        def lagrangian(z, d=d):
            full = torch.cat([x[d, :1], z.reshape(3, 2)])[None]
            vals = circle.evaluate(full, y[d : d + 1], jacobian=False).values
            return (vals.flatten() * lam).sum()

        ref = torch.autograd.functional.hessian(lagrangian, x[d, 1:].reshape(-1))
        got = curv.weighted(d, sets[d].labels, lam)
        assert torch.allclose(got, ref, atol=1e-12)
        cols = curv.apply(d, sets[d].labels, v)
        assert torch.allclose(cols @ lam, ref @ v, atol=1e-12)


def test_hessian_columns_match_hessians(contact):
    teacher, _, x, y, _ = contact
    obj = DemoDerivatives(_cost(teacher), x, y)
    gen = torch.Generator().manual_seed(1)
    v = torch.randn(x.shape[0], obj.size, generator=gen, dtype=F64)
    w = torch.rand(obj.num_slots, generator=gen, dtype=F64)
    cols = obj.hessian_columns(v)
    ref = torch.einsum("dab,db->da", obj.hessians(w), v)
    assert torch.allclose(torch.einsum("dae,e->da", cols, w), ref, atol=1e-12)


def test_corrected_fit_rejects_bad_options(contact):
    teacher, problem, x, y, _ = contact
    with pytest.raises(ConfigError, match="starts"):
        fit_corrected(_cost(teacher), problem, x, y, starts=("best",))
    gauss = SquaredFeatureCost(teacher.features, point2d.HORIZON, {"t_top": {"type": "gaussian"}})
    with pytest.raises(ConfigError, match="linear"):
        fit_corrected(gauss, problem, x, y)


@pytest.mark.numerics
@pytest.mark.parametrize("rows", [200, 40, 10])
def test_nonneg_lsq_matches_bvls_on_the_full_system(rows, jitter):
    # the QR-compressed BVLS of fit_gls / fit_corrected against scipy's BVLS on the full
    # (tall, ill-conditioned) system; with fewer rows than columns nothing is compressed
    import numpy as np
    from scipy.optimize import lsq_linear

    from torchikkt.kkt.gls import nonneg_lsq

    rng = np.random.default_rng(rows)
    a = jitter(rng.standard_normal((rows, 20)) @ np.diag(np.logspace(0, -6, 20)))
    b = jitter(rng.standard_normal(rows))
    ref = lsq_linear(a, b, bounds=(0.0, np.inf), method="bvls", tol=1e-14, lsmr_tol=None).x
    got = nonneg_lsq(a, b).x
    # projected onto x >= 0 by nonneg_lsq (BVLS alone leaves -1e-14 on some CPUs), so exact
    assert got.min() >= 0.0 and (got == 0).any()  # some bounds are active
    obj = lambda v: float(np.sum((a @ v - b) ** 2))  # noqa: E731
    assert obj(got) <= obj(ref) * (1 + 1e-10) + 1e-14
    assert np.allclose(got, ref, atol=1e-6 * max(1.0, np.abs(ref).max()))

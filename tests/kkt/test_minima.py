"""Tests of torchikkt.kkt.minima: are the demos isolated minima of the learned cost?"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from helpers import (
    HORIZON,
    assert_close,
    point_demos,
    point_features,
    quadratic_model,
    set_hidden_weights,
    two_target_demos,
)

from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.curvature import gauss_newton_hessians
from torchikkt.kkt import fit_linear
from torchikkt.kkt.minima import FlatCostWarning, check_isolated_minima, tangent_curvature_ratio


def test_gauss_newton_hessians_equal_the_exact_hessian_of_affine_features():
    # every point feature is affine in x, so the Gauss-Newton Hessian is the Hessian
    cost = SquaredFeatureCost(point_features(), HORIZON)
    set_hidden_weights(cost, seed=5)
    _, demos = point_demos("eq", cost, count=2)
    jacs: list = []
    cost.gradient_matrices(demos.x, demos.y, jacobians=jacs)
    with torch.no_grad():
        hs = gauss_newton_hessians(jacs, [w.detach() for w in cost.feature_weights()])
    for d in range(2):
        want, _ = quadratic_model(cost, demos.x[d, 0], demos.y[d], HORIZON)
        assert_close(torch.as_tensor(hs[d].toarray()), want)


def _reduced_min_eig(h: np.ndarray, jc: np.ndarray | None) -> float:
    """Reference: smallest eigenvalue of ``H`` on the null space of ``J_c`` (dense)."""
    if jc is None:
        return float(np.linalg.eigvalsh(h)[0])
    _, s, vt = np.linalg.svd(jc)
    z = vt[int((s > 1e-12 * s.max()).sum()) :].T
    return float(np.linalg.eigvalsh(z.T @ h @ z)[0])


@pytest.mark.parametrize("size", [6, 40])
def test_flat_directions_are_found_unless_the_constraints_fix_them(size):
    gen = np.random.default_rng(size)
    q = gen.standard_normal((size, size - 1))  # rank size-1: one flat direction
    h = q @ q.T
    null = np.linalg.svd(q.T)[2][-1]  # the flat direction
    assert _reduced_min_eig(h, None) < 1e-10
    assert tangent_curvature_ratio(sp.csc_matrix(h), None) <= 1e-10
    # a constraint along the flat direction removes it from the tangent space
    assert _reduced_min_eig(h, null[None, :]) > 1e-6
    assert tangent_curvature_ratio(sp.csc_matrix(h), null[None, :]) > 1e-6
    # a constraint orthogonal to it does not
    other = np.linalg.svd(null[None, :])[2][1]
    assert tangent_curvature_ratio(sp.csc_matrix(h), other[None, :]) <= 1e-10
    # positive definite: the ratio is bounded below by λ_min / Gershgorin bound
    h_pd = h + 0.5 * np.eye(size)
    ratio = tangent_curvature_ratio(sp.csc_matrix(h_pd), None)
    lam = np.linalg.eigvalsh(h_pd)
    assert lam[0] / np.abs(h_pd).sum(1).max() * 0.999 <= ratio <= lam[0] / lam[-1] * 1.001


def test_exact_fit_of_a_well_posed_skill_reports_positive_curvature():
    cost = SquaredFeatureCost(point_features(), HORIZON)
    set_hidden_weights(cost, seed=2)
    problem, demos = point_demos("ineq", cost)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatCostWarning)
        res = fit_linear(SquaredFeatureCost(point_features(), HORIZON), problem, demos.x, demos.y)
    assert len(res.curvature) == demos.x.shape[0]
    assert min(res.curvature) > 1e-6
    assert res.to_dict()["curvature"] == res.curvature


def test_a_cost_without_transition_weight_is_flagged_flat():
    # Two targets at steps 1-3 and nothing else: the demos sit at 0.3 a + 0.7 b there, which
    # the weights 0.3 / 0.7 explain exactly, but x_4 … x_6 have no curvature at all.
    feats, problem, x, y = two_target_demos()
    with pytest.warns(FlatCostWarning, match="not isolated minima"):
        res = fit_linear(SquaredFeatureCost(feats, HORIZON), problem, x, y)
    assert res.loss <= 1e-25 and max(res.curvature) <= 1e-10
    assert_close(res.feature_weights["a"].sum() / res.feature_weights["b"].sum(), 0.3 / 0.7)
    # the check can be switched off
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatCostWarning)
        quiet = fit_linear(SquaredFeatureCost(feats, HORIZON), problem, x, y, check_minima=False)
    assert quiet.curvature == []


def test_check_isolated_minima_names_the_flat_demos():
    good = sp.identity(4, format="csc")
    flat = sp.diags([1.0, 1.0, 1.0, 0.0], format="csc")
    with pytest.warns(FlatCostWarning, match=r"demo\(s\) \[1\]"):
        ratios = check_isolated_minima([good, flat], [None, None])
    assert ratios[0] == pytest.approx(1.0, rel=1e-6) and ratios[1] <= 1e-10

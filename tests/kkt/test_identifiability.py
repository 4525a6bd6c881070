"""Tests of torchikkt.kkt.identifiability: which weights do the demos determine?"""

from __future__ import annotations

import importlib
import warnings

import numpy as np
import pytest
import torch
from helpers import HORIZON, point_demos, point_features, set_hidden_weights, two_target_demos
from helpers import identifiability as autograd_singular_values

from torchikkt.costs import SquaredFeatureCost
from torchikkt.kkt import fit_linear, identifiability
from torchikkt.problem import Velocity


def test_a_well_posed_design_is_identifiable():
    cost = SquaredFeatureCost(point_features(), HORIZON)
    set_hidden_weights(cost, seed=4)
    problem, demos = point_demos("ineq", cost)
    ident = identifiability(
        SquaredFeatureCost(point_features(), HORIZON), problem, demos.x, demos.y
    )
    assert ident.identifiable and ident.nullity == 0 and ident.free_slots == []
    assert ident.singular_values.shape == (cost.num_slots,)
    assert ident.to_dict()["identifiable"] is True


def test_a_duplicated_feature_is_one_free_direction_per_slot():
    # "vel" and its copy "vel2" (shared weights): only their sum is determined.
    feats = point_features() + [Velocity("vel2")]
    maps = {"vel": "shared", "vel2": "shared"}
    cost = SquaredFeatureCost(feats, HORIZON, maps)
    set_hidden_weights(cost, seed=1)
    problem, demos = point_demos("eq", cost)
    ident = identifiability(SquaredFeatureCost(feats, HORIZON, maps), problem, demos.x, demos.y)
    assert ident.nullity == 1
    assert sorted(ident.free_features) == ["vel", "vel2"]
    # independent reference (autograd gradients, no Σ w row): the true ρ and the free
    # direction are both null, so two singular values vanish and the third does not
    ref = autograd_singular_values(cost, problem, demos.x, demos.y)
    assert ref[-2] <= 1e-10 * ref[0] and ref[-3] >= 1e-6 * ref[0]
    # the free direction trades one for the other and keeps Σ w
    d = ident.directions[:, 0]
    labels = cost.slot_index()
    i, j = labels.index(("vel", 1)), labels.index(("vel2", 1))
    assert abs(d[i] + d[j]) <= 1e-10 * abs(d[i]) and abs(d.sum()) <= 1e-10 * abs(d).max()
    # and fits along it are exact: the loss cannot tell them apart
    fit = fit_linear(SquaredFeatureCost(feats, HORIZON, maps), problem, demos.x, demos.y)
    assert fit.loss <= 1e-20


def test_closed_form_null_space_of_per_step_targets():
    # Two targets at steps 1-3 and demos at 0.3 a + 0.7 b: each step fixes w_a,t / w_b,t, the
    # scale of each step is free up to Σ w = 1: 3 steps - 1 = 2 free directions, 6 free slots.
    feats, problem, x, y = two_target_demos()
    ident = identifiability(SquaredFeatureCost(feats, HORIZON), problem, x, y)
    assert ident.nullity == 2 and ident.free_features == {"a": 3, "b": 3}
    # every free direction keeps the per-step ratio 3 : 7 of the weights
    d = ident.directions.reshape(2, 3, 2)  # (feature, step, direction)
    np.testing.assert_allclose(d[0] * 0.7, d[1] * 0.3, atol=1e-12)


@pytest.mark.numerics
def test_fit_of_free_directions_is_the_minimum_norm_optimum(jitter):
    # closed form: each step fixes w_a,t : w_b,t = 3 : 7 and leaves its scale s_t free up to
    # Σ s_t = 1; the minimum-norm weights spread the scale evenly, s_t = 1/3
    feats, problem, x, y = two_target_demos()
    fit = fit_linear(
        SquaredFeatureCost(feats, HORIZON), problem, jitter(x), jitter(y), check_minima=False
    )
    assert fit.free_directions == 2 and fit.to_dict()["free_directions"] == 2
    np.testing.assert_allclose(fit.feature_weights["a"].numpy(), [0.1] * 3, atol=1e-12)
    np.testing.assert_allclose(fit.feature_weights["b"].numpy(), [0.7 / 3] * 3, atol=1e-12)
    assert fit.loss <= 1e-20


@pytest.mark.numerics
def test_a_duplicated_feature_gets_half_the_weight_each(jitter):
    feats = point_features() + [Velocity("vel2")]
    maps = {"vel": "shared", "vel2": "shared"}
    cost = SquaredFeatureCost(feats, HORIZON, maps)
    set_hidden_weights(cost, seed=1)
    problem, demos = point_demos("eq", cost)
    fit = fit_linear(SquaredFeatureCost(feats, HORIZON, maps), problem, jitter(demos.x), demos.y)
    assert fit.free_directions == 1
    v1, v2 = float(fit.feature_weights["vel"][0]), float(fit.feature_weights["vel2"][0])
    assert v1 > 0 and abs(v1 - v2) <= 1e-12 * v1
    # an identifiable design counts none and is not moved
    plain = SquaredFeatureCost(point_features(), HORIZON)
    set_hidden_weights(plain, seed=4)
    problem, demos = point_demos("ineq", plain)
    assert (
        fit_linear(
            SquaredFeatureCost(point_features(), HORIZON), problem, demos.x, demos.y
        ).free_directions
        == 0
    )


@pytest.mark.numerics
def test_point2d_rich_features_give_the_same_weights_for_any_demo_order(jitter):
    # 182 weights from 4 demos: 153 directions free; the fit's answer must not depend on the
    # QP's path (demo order, last-bit jitter, BLAS kernel)
    from torchikkt.experiments import point2d

    x0, y = point2d.make_scenes(4, seed=0)
    ref = point2d.reference_motions(x0, y, "in-span")

    def fit(x, yy):
        cost = SquaredFeatureCost(
            point2d.rich_features(1.0), point2d.HORIZON, point2d._LEARNER_MAPS
        )
        prob = point2d.problem(features=cost.features)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fit_linear(cost, prob, x, yy, check_minima=False), cost, prob

    a, cost, prob = fit(ref, y)
    perm = [2, 0, 3, 1]
    b, _, _ = fit(jitter(ref[perm]), y[perm])
    assert a.free_directions == identifiability(cost, prob, ref, y).nullity > 100
    torch.testing.assert_close(a.weights, b.weights, rtol=0, atol=1e-10)
    assert float(a.weights.min()) >= 0.0  # projected: exactly non-negative


def _planted(m: int, n: int, k: int, seed: int):
    """A sparse banded ``(m, n)`` matrix whose null space is the span of ``k`` known
    orthonormal directions (a banded matrix times the projector that removes them)."""
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    band = sp.random(m, n, density=0.02, random_state=seed, format="csr")
    band = band + sp.eye(m, n, format="csr")
    basis, _ = np.linalg.qr(rng.standard_normal((n, k)))
    dense = band.toarray()
    return sp.csr_matrix(dense - (dense @ basis) @ basis.T), basis


@pytest.mark.parametrize("k", [0, 1, 5, 12])
def test_null_space_sparse_path_finds_planted_directions(monkeypatch, k):
    ident_mod = importlib.import_module("torchikkt.kkt.identifiability")

    S, basis = _planted(700, 500, k, seed=k)
    for columns in (10**9, 0):  # the dense SVD, then the sparse shift-invert path
        monkeypatch.setattr(ident_mod, "DENSE_NULL_COLUMNS", columns)
        found = ident_mod.null_space(S)
        assert found is not None
        null, top = found
        assert null.shape == (500, k)
        assert top == pytest.approx(np.linalg.norm(S.toarray(), 2), rel=1e-8)
        if k:
            # the same span as the planted one: orthonormal, and its projector equal
            np.testing.assert_allclose(null.T @ null, np.eye(k), atol=1e-12)
            np.testing.assert_allclose(null @ null.T, basis @ basis.T, atol=1e-10)


def test_null_space_falls_back_to_the_dense_svd_where_lanczos_does_not_converge(monkeypatch):
    """ARPACK's shift-invert Lanczos may stop without converging (the transfer experiment's
    Panda link-clearance fits did); the dense SVD then gives the same span."""
    from scipy.sparse.linalg import ArpackNoConvergence

    ident_mod = importlib.import_module("torchikkt.kkt.identifiability")
    S, basis = _planted(300, 200, 3, seed=7)
    monkeypatch.setattr(ident_mod, "DENSE_NULL_COLUMNS", 0)

    def no_convergence(*args, **kwargs):
        raise ArpackNoConvergence("ARPACK error -1: No convergence", np.zeros(0), np.zeros((0, 0)))

    monkeypatch.setattr(ident_mod, "eigsh", no_convergence)
    found = ident_mod.null_space(S)
    assert found is not None
    null, _ = found
    np.testing.assert_allclose(null @ null.T, basis @ basis.T, atol=1e-10)
    monkeypatch.setattr(ident_mod, "NULL_MAX_DENSE", 100)  # too large for the dense SVD
    assert ident_mod.null_space(S) is None


def test_null_space_constraints_cut_the_span_exactly():
    ident_mod = importlib.import_module("torchikkt.kkt.identifiability")

    S, basis = _planted(600, 450, 3, seed=7)
    # a constraint row that one planted direction violates and two do not
    row = basis[:, 0][None, :] * 4.0
    found = ident_mod.null_space(S, constraints=row)
    assert found is not None
    null = found[0]
    assert null.shape == (450, 2)
    np.testing.assert_allclose(row @ null, 0.0, atol=1e-12)
    np.testing.assert_allclose(null @ null.T, basis[:, 1:] @ basis[:, 1:].T, atol=1e-10)


@pytest.mark.numerics
def test_canonical_fit_is_the_same_on_the_dense_and_the_sparse_null_space(monkeypatch):
    # an exact fit of 537 weights with 3 free directions (the bench's third case): the
    # sparse path (the default above DENSE_NULL_COLUMNS columns) must give the dense one's
    # minimum-norm weights
    from torchikkt.bench.fit import build_case

    ident_mod = importlib.import_module("torchikkt.kkt.identifiability")

    problem, cost, x, y = build_case(features=5, T=100, n=13, extra=37)
    fits = []
    for columns in (10**9, 0):
        monkeypatch.setattr(ident_mod, "DENSE_NULL_COLUMNS", columns)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.append(fit_linear(cost, problem, x, y, check_minima=False))
    assert fits[0].free_directions == fits[1].free_directions == 3
    torch.testing.assert_close(fits[0].weights, fits[1].weights, rtol=0, atol=1e-12)

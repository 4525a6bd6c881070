"""Tests of torchikkt.kkt.identifiability: which weights do the demos determine?"""

from __future__ import annotations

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

"""Weight floors and fixed weights of the exact fit (issue 24's degenerate fits).

The demos ease from the origin to a goal given by the scene and swerve sideways on the way
(no feature explains the swerve). A goal-reaching term has a zero gradient at every demo
(they reach the goal exactly), so with ``Σ w = 1`` the unconstrained fit puts all weight
on it: residual ~0, velocity and acceleration 0, a flat cost and a FlatCostWarning. A floor
(``min_weight``) or a fixed weight must give the smallest residual among the weights that
respect it, exactly at the floor, checked against scipy on the small QP.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.optimize
import torch

from torchikkt.config import FitSection, recipe_from_dict
from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.weights import RBFTime
from torchikkt.errors import ConfigError, FlatCostWarning
from torchikkt.kkt import FitOptions, fit, fit_gls, fit_linear
from torchikkt.problem import Acceleration, Problem, StateTarget, Velocity

F64 = torch.float64
T = 12


def reach_demos():
    """3 demos, their goals, and a problem of acceleration, velocity and reach features."""
    feats = [
        Acceleration(from_rest=False),
        Velocity(),
        StateTarget("reach", target=(0, 2), times="final"),
    ]
    problem = Problem(T, 2, feats, scene_dim=2)
    goals = torch.tensor([[1.0, 0.5], [0.8, -0.4], [1.2, 1.0]], dtype=F64)
    s = torch.linspace(0, 1, T + 1, dtype=F64)
    x = goals[:, None, :] * ((1 - torch.cos(math.pi * s)) / 2)[None, :, None]
    x[:, :, 1] += 0.3 * torch.sin(math.pi * s) ** 2  # the swerve no feature explains
    return problem, x, goals


def scipy_minimum(cost, problem, x, y, floor, fixed=None):
    """``min_ρ Σ_d ‖G_d A ρ‖²`` s.t. ``A ρ ≥ floor``, ``1ᵀ A ρ = 1`` (and fixed rows) by
    SLSQP: the exact fit's QP without constraints in the problem (no multipliers)."""
    a = cost.weight_matrix().toarray()
    ga = np.vstack([g.toarray() @ a for g in cost.gradient_matrices(x, y)])
    h = ga.T @ ga
    cons = [{"type": "eq", "fun": lambda r: a.sum(0) @ r - 1.0, "jac": lambda r: a.sum(0)}]
    cons.append({"type": "ineq", "fun": lambda r: a @ r - floor, "jac": lambda r: a})
    if fixed is not None:
        rows, values = fixed
        cons.append({"type": "eq", "fun": lambda r: a[rows] @ r - values, "jac": lambda r: a[rows]})
    r0 = np.full(a.shape[1], 1.0 / a.sum())
    sol = scipy.optimize.minimize(
        lambda r: r @ h @ r,
        r0,
        jac=lambda r: 2 * h @ r,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-16, "maxiter": 1000},
    )
    assert sol.success, sol.message
    return float(sol.fun), a @ sol.x


def test_unconstrained_fit_degenerates_and_the_warning_names_the_options():
    problem, x, y = reach_demos()
    cost = SquaredFeatureCost.from_problem(problem, "shared")
    with pytest.warns(FlatCostWarning) as seen:
        res = fit_linear(cost, problem, x, y)
    w = res.feature_weights
    assert float(w["reach"][0]) > 1 - 1e-9 and float(w["velocity"].max()) < 1e-12
    message = str(seen[0].message)
    assert "min_weight={'" in message and "fixed_weights={'" in message
    assert "fit: {min_weight: {" in message  # the recipe key too


@pytest.mark.parametrize("maps", ["shared", {"acceleration": "direct", "velocity": "direct"}])
def test_floored_fit_is_exact_at_the_floor_curved_and_the_qp_minimum(maps):
    problem, x, y = reach_demos()
    default = "shared" if isinstance(maps, dict) else maps
    spec = maps if isinstance(maps, dict) else {}
    cost = SquaredFeatureCost.from_problem(problem, spec, default=default)
    floors = {"velocity": 0.004, "acceleration": 0.002}
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlatCostWarning)  # the floored cost is not flat
        res = fit_linear(cost, problem, x, y, min_weight=floors)
    floor = np.concatenate(
        [
            np.full(len(cost.weight_map(f.name).steps), floors.get(f.name, 0.0))
            for f in problem.features
        ]
    )
    w = res.weights.numpy()
    assert (w >= floor).all()  # exactly: no round-off below the floor
    assert math.isclose(float(w.sum()), 1.0, rel_tol=1e-12)
    assert min(res.curvature) > 1e-6
    ref, w_ref = scipy_minimum(cost, problem, x, y, floor)
    assert res.loss <= ref * (1 + 1e-7)
    assert res.loss >= ref * (1 - 1e-6)
    np.testing.assert_allclose(w, w_ref, atol=2e-6)
    # the weights the reference puts at their floor are exactly there; the loss rises with
    # the floor
    at = (np.abs(w_ref - floor) < 1e-7) & (floor > 0)
    assert at.sum() >= 2 and (w[at] == floor[at]).all()
    higher = fit_linear(
        SquaredFeatureCost.from_problem(problem, spec, default=default),
        problem,
        x,
        y,
        min_weight={"velocity": 0.006, "acceleration": 0.002},
    )
    assert higher.loss > res.loss


def test_fixed_weights_hold_exactly_and_the_rest_is_the_qp_minimum():
    problem, x, y = reach_demos()
    cost = SquaredFeatureCost.from_problem(problem, "shared")
    opts = FitOptions(fixed_weights={"velocity": 0.01}, min_weight={"acceleration": 0.001})
    res = fit(cost, problem, x, y, options=opts)
    assert (res.feature_weights["velocity"] == 0.01).all()
    assert (res.feature_weights["acceleration"] >= 0.001).all()
    a_rows = np.arange(T - 1, 2 * T - 1)  # the velocity slots (after acceleration's T - 1)
    floor = np.concatenate([np.full(T - 1, 0.001), np.zeros(T + 1)])
    # one row stands for the shared velocity weight (12 equal rows are dependent for SLSQP)
    ref, w_ref = scipy_minimum(cost, problem, x, y, floor, (a_rows[:1], np.full(1, 0.01)))
    assert abs(res.loss - ref) <= 1e-7 * ref
    np.testing.assert_allclose(res.weights.numpy(), w_ref, atol=2e-6)
    # the dense (projected) QP holds them too
    cost2 = SquaredFeatureCost.from_problem(problem, "shared")
    dense = fit(cost2, problem, x, y, options=opts, method="projected")
    assert (dense.feature_weights["velocity"] == 0.01).all()
    np.testing.assert_allclose(dense.weights.numpy(), res.weights.numpy(), atol=1e-9)


def test_weight_bounds_errors_say_what_to_change():
    problem, x, y = reach_demos()

    def cost(maps="shared"):
        return SquaredFeatureCost.from_problem(problem, maps)

    with pytest.raises(ConfigError, match=r"unknown features \['speed'\]"):
        fit_linear(cost(), problem, x, y, min_weight={"speed": 0.01})
    with pytest.raises(ConfigError, match="no weights with Σ w = 1 satisfy"):
        fit_linear(cost(), problem, x, y, min_weight=0.1)  # 24 slots × 0.1 > 1
    with pytest.raises(ConfigError, match="below its min_weight"):
        fit_linear(cost(), problem, x, y, min_weight={"reach": 0.5}, fixed_weights={"reach": 0.1})
    with pytest.raises(ConfigError, match="sparsity='lp'"):
        fit_linear(cost(), problem, x, y, min_weight=0.001, sparsity="lp")
    with pytest.raises(ConfigError, match=r"fit option min_weight: expected"):
        FitOptions(min_weight=-0.1)
    with pytest.raises(ConfigError, match=r"fit option fixed_weights: expected"):
        FitOptions(fixed_weights={})
    rbf = SquaredFeatureCost.from_problem(problem, {"velocity": RBFTime(2, 1.0)}, default="shared")
    with pytest.raises(ConfigError, match="cannot make all 12 of its weights equal"):
        fit_linear(rbf, problem, x, y, fixed_weights={"velocity": 0.01})
    gauss = SquaredFeatureCost.from_problem(problem, {"velocity": "gaussian"}, default="shared")
    with pytest.raises(ConfigError, match=r"\['min_weight'\] apply to the linear"):
        fit(gauss, problem, x, y, min_weight=0.001)
    with pytest.raises(ConfigError, match="fit_nonlinear .* cannot bound or fix weights"):
        fit(gauss, problem, x, y, options={"min_weight": 0.001})
    with pytest.raises(ConfigError, match="fit_gls cannot bound or fix weights"):
        fit_gls(cost(), problem, x, y, options={"fixed_weights": {"velocity": 0.01}})


def test_the_recipe_fit_section_and_lightning_take_them():
    section = FitSection(min_weight={"velocity": 0.01}, fixed_weights={"reach": 0.5})
    opts = section.to_options()
    assert opts.min_weight == {"velocity": 0.01} and opts.fixed_weights == {"reach": 0.5}
    recipe = {
        "name": "r",
        "demos": "demos.npz",
        "problem": {"features": [{"type": "velocity"}]},
        "fit": {"min_weight": 0.01},
    }
    assert recipe_from_dict(recipe).fit.min_weight == 0.01
    with pytest.raises(ConfigError, match="min_weight"):
        recipe_from_dict({**recipe, "fit": {"min_weight": "high"}})
    with pytest.raises(ConfigError, match="min_weight"):
        recipe_from_dict({**recipe, "fit": {"min_weight": 2.0}})
    from jsonargparse import ArgumentParser

    from torchikkt.train import LinearCostModule

    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(LinearCostModule, "model")
    cfg = parser.parse_object(
        {
            "model": {
                "problem_file": "recipes/point2d.yaml",
                "fit_options": {"min_weight": {"velocity": 0.01}},
            }
        }
    )
    module = parser.instantiate(cfg).model
    assert module.fit_options.min_weight == {"velocity": 0.01}


def test_torchikkt_fit_follows_the_recipe_floor(tmp_path, monkeypatch):
    import json

    import yaml

    from torchikkt.cli import main
    from torchikkt.demos import DemoSet

    _, x, y = reach_demos()
    DemoSet(x, y).save(tmp_path / "demos.npz")
    recipe = {
        "name": "reach_floor",
        "demos": "demos.npz",
        "problem": {
            "horizon": T,
            "features": [
                {"type": "acceleration", "from_rest": False},
                {"type": "velocity"},
                {"type": "state_target", "name": "reach", "y_slice": [0, 2], "times": "final"},
            ],
        },
        "weights": "shared",
        "fit": {"min_weight": {"velocity": 0.004, "acceleration": 0.002}},
    }
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(recipe))
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--config", "r.yaml", "--output", "out"]) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert set(report["feature_weights"]["velocity"]) == {0.004}
    assert set(report["feature_weights"]["acceleration"]) == {0.002}


def test_normalize_by_some_features_keeps_the_scale_against_scipy():
    """``normalize``: the weights of the named features sum to one instead of all of them.
    The reach term's gradient vanishes at the demos, so under ``Σ w = 1`` the fit puts the
    weight there (a residual ~0); normalized by velocity and acceleration it is the smallest
    residual with ``w_v + w_a = 1``, checked against SLSQP on the small QP."""
    problem, x, y = reach_demos()
    plain = fit_linear(
        SquaredFeatureCost.from_problem(problem, "shared"), problem, x, y,
        check_minima=False, warn=False,
    )  # fmt: skip
    cost = SquaredFeatureCost.from_problem(problem, "shared")
    res = fit_linear(
        cost, problem, x, y, normalize=["velocity", "acceleration"], check_minima=False,
        warn=False,
    )  # fmt: skip
    w = {k: float(v.sum()) for k, v in res.feature_weights.items()}
    assert w["velocity"] + w["acceleration"] == pytest.approx(1.0, abs=1e-9)
    assert plain.loss < 1e-3 * res.loss  # Σ w = 1 scaled the transition weights away
    a = cost.weight_matrix().toarray()
    ga = np.vstack([g.toarray() @ a for g in cost.gradient_matrices(x, y)])
    h = ga.T @ ga
    slots = [len(cost.weight_map(f.name).steps) for f in cost.features]
    mask = np.concatenate(
        [np.full(k, float(f.name != "reach")) for k, f in zip(slots, cost.features)]
    )
    row = mask @ a  # the slots of acceleration and velocity
    sol = scipy.optimize.minimize(
        lambda r: r @ h @ r,
        np.full(a.shape[1], 0.5),
        jac=lambda r: 2 * h @ r,
        constraints=[
            {"type": "eq", "fun": lambda r: row @ r - 1.0, "jac": lambda r: row},
            {"type": "ineq", "fun": lambda r: a @ r, "jac": lambda r: a},
        ],
        method="SLSQP",
        options={"ftol": 1e-16, "maxiter": 1000},
    )
    assert sol.success
    assert res.loss == pytest.approx(float(sol.fun), rel=1e-6)
    per = np.split(a @ sol.x, np.cumsum(slots)[:-1])
    got = {f.name: float(p.sum()) for f, p in zip(cost.features, per)}
    assert [w["acceleration"], w["velocity"]] == pytest.approx(
        [got["acceleration"], got["velocity"]], abs=1e-6
    )


def test_normalize_names_features_of_the_cost_and_only_the_exact_fit_takes_it():
    problem, x, y = reach_demos()
    cost = SquaredFeatureCost.from_problem(problem, "shared")
    with pytest.raises(ConfigError, match=r"normalize: \['jerk'\] are not features"):
        fit_linear(cost, problem, x, y, normalize=["jerk"])
    with pytest.raises(ConfigError, match="use it without them"):
        fit_linear(cost, problem, x, y, normalize=["velocity"], min_weight=0.1)
    with pytest.raises(ConfigError, match="fit option normalize: expected None or a non-empty"):
        FitOptions(normalize=[])
    assert FitOptions.from_dict(FitOptions(normalize=("velocity",)).to_dict()).normalize == [
        "velocity"
    ]
    with pytest.raises(ConfigError, match="fit_gls cannot normalize"):
        fit_gls(cost, problem, x, y, options=FitOptions(normalize=["velocity"]))

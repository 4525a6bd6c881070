"""The planner's convex-QP path (torchikkt.plan.convex) against the augmented Lagrangian."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from helpers import dense_kkt

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError
from torchikkt.plan import Planner, PlanNotConvergedWarning, PlanOptions, plan
from torchikkt.problem import Acceleration, Function, Linear, Problem, StateTarget
from torchikkt.tasks import arm_problem

DT = torch.float64
OFF = {"qp": "off"}


def used_qp(result) -> bool:
    """Whether a plan came from the QP path (its history records the active sets)."""
    return all("active_set" in h for h in result.history)


def random_qp(batch: int = 3, seed: int = 0):
    """A small strictly convex QP (n=2, T=6) with a few active, independent inequality rows."""
    gen = torch.Generator().manual_seed(seed)
    horizon, n = 6, 2
    features = [
        Acceleration(from_rest=True),
        StateTarget("goal", target=(0, 2), times="final"),
        Linear("mix", C=torch.randn(3, 2 * n, generator=gen, dtype=DT), order=1, times="all"),
    ]
    equalities = [Linear("via", C=[[1.0, 0.5]], c=[-0.3], times=[3])]
    inequalities = [
        Linear("cap", C=[[0.3, 1.0]], c=[-0.35], times="all"),
        Linear("side", C=[[1.0, 0.0]], c=[-0.9], times=[2, 4, 5, 6]),
    ]
    problem = Problem(horizon, n, features, equalities, inequalities, scene_dim=2)
    cost = SquaredFeatureCost(
        features,
        horizon,
        weights={"goal": {"type": "shared", "init": 30.0}, "mix": {"type": "shared", "init": 0.2}},
    )
    x0 = 0.1 * torch.randn(batch, n, generator=gen, dtype=DT)
    y = torch.tensor([1.2, 0.9], dtype=DT) + 0.1 * torch.randn(batch, 2, generator=gen, dtype=DT)
    return cost, problem, x0, y


def assert_kkt(cost, problem, result, y):
    assert result.converged.all() and result.status == ("converged",) * y.shape[0]
    stat, viol = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10
    assert float(result.stationarity.max()) <= 1e-9 and float(result.violation.max()) <= 1e-10
    for term in problem.inequalities:
        assert (result.multipliers[term.name] >= 0).all()


def test_random_qp_matches_augmented_lagrangian_with_multipliers():
    cost, problem, x0, y = random_qp()
    qp = plan(cost, problem, x0, y)
    al = plan(cost, problem, x0, y, OFF)
    assert used_qp(qp) and not used_qp(al)
    assert_kkt(cost, problem, qp, y)
    assert (qp.multipliers["cap"] > 0).any() and (qp.multipliers["cap"] == 0).any()
    assert torch.allclose(qp.x, al.x, atol=1e-9)
    assert torch.allclose(qp.objective, al.objective, rtol=1e-12, atol=1e-9)
    for name, lam in qp.multipliers.items():  # independent active rows: unique multipliers
        assert torch.allclose(lam, al.multipliers[name], atol=1e-7), name
    # inactive rows have exactly zero multipliers; the same rows are active
    for term in problem.inequalities:
        assert torch.equal(qp.multipliers[term.name] > 1e-8, al.multipliers[term.name] > 1e-8)
    assert (qp.iterations >= 1).all() and int(qp.iterations.max()) <= 6


def test_arm_problem_matches_augmented_lagrangian():
    cost, problem, x0, y = arm_problem(30, 7, batch=3)
    qp = plan(cost, problem, x0, y)
    al = plan(cost, problem, x0, y, OFF)
    assert used_qp(qp)
    assert_kkt(cost, problem, qp, y)
    assert torch.allclose(qp.x, al.x, atol=1e-9)
    assert torch.allclose(qp.objective, al.objective, rtol=1e-12, atol=1e-9)
    # the rest equality and the limits at the last two steps are dependent there, so their
    # multipliers are not unique: compare what is (the via point's), and the KKT check above
    assert torch.allclose(qp.multipliers["via"], al.multipliers["via"], atol=1e-7)
    assert (qp.multipliers["limits"] > 0).any() and (qp.multipliers["limits"] == 0).any()
    # history: one entry per active-set step, its last one the result's values
    assert len(qp.history) == int(qp.iterations.max())
    last = qp.history[-1]
    assert last["stationarity"] == qp.stationarity.tolist()
    assert last["violation"] == qp.violation.tolist()
    assert all(len(h["objective"]) == 3 and len(h["active_set"]) == 3 for h in qp.history)


def test_batched_equals_one_at_a_time():
    cost, problem, x0, y = arm_problem(20, 4, batch=4, seed=3)
    planner = Planner(cost, problem)
    batch = planner.solve(x0, y)
    assert used_qp(batch)
    for b in range(4):
        one = planner.solve(x0[b : b + 1], y[b : b + 1])
        assert used_qp(one)
        assert torch.allclose(one.x[0], batch.x[b], atol=1e-12)
        assert int(one.iterations[0]) == int(batch.iterations[b])
        for name, lam in batch.multipliers.items():
            assert torch.allclose(one.multipliers[name][0], lam[b], atol=1e-10), name


def test_non_affine_term_falls_back_to_the_augmented_lagrangian():
    cost, problem, x0, y = random_qp(batch=2)
    # the same cap written as a function: affine in fact, but it does not declare it
    cap = Function("cap", lambda xw, y: 0.3 * xw[0, :1] + xw[0, 1:] - 0.35, dim=1, times="all")
    other = Problem(
        problem.horizon,
        problem.state_dim,
        list(cost.features),
        problem.equalities,
        [cap, problem.inequalities[1]],
        scene_dim=2,
    )
    ref = plan(cost, problem, x0, y)
    res = plan(cost, other, x0, y)
    assert used_qp(ref) and not used_qp(res)
    assert res.converged.all()
    assert torch.allclose(res.x, ref.x, atol=1e-8)
    for name, lam in ref.multipliers.items():
        assert torch.allclose(res.multipliers[name], lam, atol=1e-6), name


def test_qp_off_and_iteration_limit_use_the_augmented_lagrangian():
    cost, problem, x0, y = arm_problem(20, 4, batch=2)
    qp = plan(cost, problem, x0, y)
    assert used_qp(qp) and int(qp.iterations.max()) >= 2
    # too few active-set steps allowed: the QP path gives up, the AL solves it
    limited = plan(cost, problem, x0, y, {"qp_iterations": 1})
    assert not used_qp(limited) and limited.converged.all()
    assert torch.allclose(limited.x, qp.x, atol=1e-9)


def test_warm_start_multipliers_start_the_working_set():
    cost, problem, x0, y = random_qp()
    cold = plan(cost, problem, x0, y)
    warm = plan(cost, problem, x0, y, multipliers=cold.multipliers)
    assert used_qp(warm) and (warm.iterations == 1).all()
    assert torch.allclose(warm.x, cold.x, atol=1e-12)


def test_infeasible_problems_give_the_same_answer_as_before():
    horizon, n = 5, 1
    features = [Acceleration(from_rest=True)]
    cost = SquaredFeatureCost(features, horizon)
    x0 = torch.zeros(1, 1, dtype=DT)
    contradictory = Problem(
        horizon,
        n,
        features,
        [StateTarget("a", target=[0.0], times="final"), StateTarget("b", target=[1.0], times=[5])],
    )
    empty_box = Problem(
        horizon,
        n,
        features,
        [],
        [
            Linear("up", C=[[1.0]], c=[-0.2], times=[3]),
            Linear("down", C=[[-1.0]], c=[0.5], times=[3]),
        ],
    )
    for problem in (contradictory, empty_box):
        with pytest.warns(PlanNotConvergedWarning):
            res = plan(
                cost, problem, x0, None, {"max_outer": 3, "max_inner": 5, "polish_iterations": 3}
            )
        with pytest.warns(PlanNotConvergedWarning):
            ref = plan(
                cost,
                problem,
                x0,
                None,
                {"max_outer": 3, "max_inner": 5, "polish_iterations": 3, "qp": "off"},
            )
        assert not used_qp(res) and not res.converged.any()
        assert res.status == ref.status
        assert torch.equal(res.x, ref.x)


def test_semidefinite_hessian_falls_back():
    # only the final state is costed: H is singular on x_1..x_{T-1}, not a strictly convex QP
    horizon, n = 4, 1
    features = [StateTarget("goal", target=[1.0], times="final")]
    problem = Problem(horizon, n, features, [], [Linear("cap", C=[[1.0]], c=[-0.5], times="all")])
    cost = SquaredFeatureCost(features, horizon)
    x0 = torch.zeros(1, 1, dtype=DT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlanNotConvergedWarning)
        res = plan(
            cost, problem, x0, None, {"max_outer": 3, "max_inner": 5, "polish_iterations": 3}
        )
        ref = plan(
            cost,
            problem,
            x0,
            None,
            {"max_outer": 3, "max_inner": 5, "polish_iterations": 3, "qp": "off"},
        )
    assert not used_qp(res)
    assert torch.equal(res.x, ref.x)


def test_changed_weights_rebuild_the_qp():
    cost, problem, x0, y = random_qp(batch=2)
    planner = Planner(cost, problem)
    first = planner.solve(x0, y)
    with torch.no_grad():
        for name, prm in cost.named_parameters():
            if "goal" in name:
                prm.mul_(1.7)
    again = planner.solve(x0, y)
    fresh = Planner(cost, problem).solve(x0, y)
    assert used_qp(again) and not torch.allclose(again.x, first.x, atol=1e-6)
    assert torch.allclose(again.x, fresh.x, atol=1e-12)


def test_float32_plans_keep_their_dtype():
    cost, problem, x0, y = arm_problem(20, 4, batch=2)
    with pytest.warns(PlanNotConvergedWarning, match="plan in float64"):
        res = plan(cost, problem, x0.float(), y.float())
    ref = plan(cost, problem, x0, y)
    assert used_qp(res) and res.status == ("precision_limited",) * 2
    assert res.x.dtype == torch.float32 and res.multipliers["limits"].dtype == torch.float32
    assert torch.allclose(res.x.double(), ref.x, atol=1e-5)
    assert res.stationarity.max() <= res.tolerances[0]


def test_qp_options_are_checked():
    with pytest.raises(ConfigError, match="qp"):
        PlanOptions(qp="always")
    with pytest.raises(ConfigError, match="qp_iterations"):
        PlanOptions(qp_iterations=0)
    assert PlanOptions.from_dict({"qp": "off"}).qp == "off"


def test_unconstrained_qp_is_one_step():
    horizon, n = 6, 2
    features = [Acceleration(from_rest=True), StateTarget("goal", target=(0, 2), times="final")]
    problem = Problem(horizon, n, features, scene_dim=2)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 10.0}})
    y = torch.tensor([[1.0, -1.0]], dtype=DT)
    res = plan(cost, problem, torch.zeros(1, n, dtype=DT), y)
    ref = plan(cost, problem, torch.zeros(1, n, dtype=DT), y, OFF)
    assert used_qp(res) and res.iterations.tolist() == [1] and res.multipliers == {}
    assert np.allclose(res.x.numpy(), ref.x.numpy(), atol=1e-10)


def test_scenes_the_qp_path_cannot_solve_go_to_the_augmented_lagrangian_alone():
    cost, problem, x0, y = arm_problem(20, 4, batch=3, seed=1)
    full = plan(cost, problem, x0, y)
    assert used_qp(full) and (full.iterations == 2).all()
    # scene 1 warm-started at its multipliers needs one step; one is all that is allowed,
    # so scenes 0 and 2 fall back to the AL
    warm = {
        k: torch.where(torch.arange(3)[:, None, None] == 1, v, 0.0)
        for k, v in full.multipliers.items()
    }
    mixed = plan(cost, problem, x0, y, {"qp_iterations": 1}, multipliers=warm)
    assert mixed.converged.all() and mixed.status == ("converged",) * 3
    assert torch.allclose(mixed.x, full.x, atol=1e-9)
    assert torch.allclose(mixed.x[1], full.x[1], atol=1e-12)
    assert int(mixed.iterations[1]) == 1 and (mixed.iterations[[0, 2]] > 1).all()
    qp_steps = [h for h in mixed.history if "active_set" in h]
    al_steps = [h for h in mixed.history if "active_set" not in h]
    assert len(qp_steps) == 1 and qp_steps[0]["polished"] == [1] and al_steps
    assert [h["outer"] for h in mixed.history] == list(range(len(mixed.history)))
    assert all(len(h["objective"]) == 3 for h in mixed.history)
    last = mixed.history[-1]
    assert last["stationarity"] == mixed.stationarity.tolist()
    assert set().union(*(h["polished"] for h in al_steps)) == {0, 2}
    stat, viol = dense_kkt(cost, problem, mixed.x, y, mixed.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10


def test_initial_trajectories_only_fix_the_start():
    cost, problem, x0, y = random_qp(batch=2)
    ref = plan(cost, problem, x0, y)
    init = x0[:, None, :] + torch.randn(2, problem.horizon + 1, 2, dtype=DT)
    init[:, 0] = x0
    res = plan(cost, problem, init, y)
    assert used_qp(res) and torch.allclose(res.x, ref.x, atol=1e-12)
    assert torch.equal(res.x[:, 0], x0)


def test_row_limit_of_the_dense_schur_complement():
    cost, problem, x0, y = arm_problem(20, 4, batch=2)
    ref = plan(cost, problem, x0, y)
    # more equality rows than the limit: the problem does not take the QP path
    few = plan(cost, problem, x0, y, PlanOptions(convex={"max_rows": 3}))
    assert not any("active_set" in h for h in few.history) and few.converged.all()
    assert torch.allclose(few.x, ref.x, atol=1e-9)
    # room for the equalities, not for a working set: each scene falls back after one step
    m_e = sum(v[0].numel() for k, v in ref.multipliers.items() if k != "limits")
    tight = plan(cost, problem, x0, y, PlanOptions(convex={"max_rows": m_e}))
    assert "active_set" in tight.history[0] and not used_qp(tight)
    assert tight.converged.all() and torch.allclose(tight.x, ref.x, atol=1e-9)


def test_float32_and_float64_plans_share_a_planner():
    cost, problem, x0, y = random_qp(batch=2)
    planner = Planner(cost, problem)
    a = planner.solve(x0, y)
    b = planner.solve(x0.float(), y.float())
    c = planner.solve(x0, y)
    assert used_qp(a) and used_qp(b) and used_qp(c)
    assert torch.equal(a.x, c.x) and b.x.dtype == torch.float32
    assert len(planner._qp) == 2


def test_the_host_matrices_are_the_stacks_of_the_rows_csr_arrays():
    """QPStructure's stacked matrices, built straight from the rows' CSR arrays, are the
    arrays scipy's vstack of the rows' own matrices gives (so their products' bits too)."""
    import scipy.sparse as sp

    cost, problem, x0, y = arm_problem(9, 3, batch=1, seed=4)
    planner = Planner(cost, problem)
    planner.solve(x0, y)
    ((prep, qp),) = planner._qp.values()
    stacks = [prep.feature_rows, prep.fused.eq, prep.fused.ineq]
    n = 3
    want = {
        "stacked_rows": sp.vstack([rows.host[0] for rows in stacks], format="csr"),
        "c_z": sp.vstack([rows.host[0][:, n:] for rows in stacks[1:]], format="csr"),
        "c_0": sp.vstack([rows.host[0][:, :n] for rows in stacks], format="csr"),
    }
    indptr, indices, data = qp.h
    h = sp.csr_matrix((data, indices, indptr), shape=(9 * n, 9 * n))
    want["c_zh"] = sp.vstack([want["c_z"], h], format="csr")
    for name, mat in want.items():
        got = getattr(qp, name)
        for part in ("indptr", "indices", "data"):
            assert np.array_equal(getattr(got, part), getattr(mat, part)), (name, part)
    assert qp.rho > 0


def test_the_host_plans_are_the_torch_paths():
    """On the CPU in float64 the QP path stays on the host to the end (the check by the
    stacked rows); the torch path (where the rows have no host matrices) gives the same plans,
    multipliers, objectives and working sets."""
    cost, problem, x0, y = arm_problem(12, 4, batch=3, seed=2)
    planner = Planner(cost, problem)
    host = planner.solve(x0, y)
    ((_, qp),) = planner._qp.values()
    qp.rows_zt = None  # (the torch path's switch: no host transpose of the stacked rows)
    ref = planner.solve(x0, y)
    assert used_qp(host) and used_qp(ref) and host.converged.all()
    assert torch.equal(host.x, ref.x) and torch.equal(host.iterations, ref.iterations)
    torch.testing.assert_close(host.objective, ref.objective, rtol=1e-13, atol=0)
    torch.testing.assert_close(host.stationarity, ref.stationarity, rtol=0, atol=1e-12)
    torch.testing.assert_close(host.violation, ref.violation, rtol=0, atol=1e-14)
    for name, lam in host.multipliers.items():
        assert torch.equal(lam, ref.multipliers[name]), name
    assert [h["active_set"] for h in host.history] == [h["active_set"] for h in ref.history]
    assert host.history[-1]["objective"] == host.objective.tolist()


def test_the_qp_path_reaches_piqps_optimum():
    """The QP path against an independent QP solver on the exported problem (small T)."""
    piqp = pytest.importorskip("piqp")
    from torchikkt.bench.convex import export_qp

    for cost, problem, x0, y in (arm_problem(12, 3, batch=3, seed=5), random_qp(batch=3)):
        ours = plan(cost, problem, x0, y)
        assert used_qp(ours) and ours.converged.all()
        qp = export_qp(cost, problem, x0, y)
        for b in range(x0.shape[0]):
            s = piqp.SparseSolver()
            s.settings.eps_abs = s.settings.eps_rel = 1e-11
            s.setup(qp.H, qp.g[b], qp.A, qp.b[b], qp.C, None, qp.d[b])
            s.solve()
            z = np.array(s.result.x)
            f = qp.objective(z, b)
            assert float(ours.objective[b]) == pytest.approx(f, rel=1e-9, abs=1e-12)
            mine = ours.x[b, 1:].reshape(-1).numpy()
            assert np.abs(mine - z).max() <= 1e-6
            # the same tight inequality rows, and ours' multipliers only on them (the arm's
            # rest equality and last limits are dependent: its multipliers are not unique)
            tight = qp.C @ mine - qp.d[b] > -1e-7
            assert np.array_equal(tight, qp.C @ z - qp.d[b] > -1e-7) and tight.any()
            lam = torch.cat([ours.multipliers[t.name][b].reshape(-1) for t in problem.inequalities])
            assert (lam.numpy() > 0).any() and not (lam.numpy() > 0)[~tight].any()


def test_kept_working_sets_give_the_same_plans():
    """The structure keeps the last working sets (their Y_K, Schur complement and factor):
    a scene solved again, its working sets all kept, gets the same bits; the store is
    bounded."""
    from torchikkt.plan.convex import WORKING_SETS

    cost, problem, x0, y = arm_problem(12, 3, batch=3, seed=1)
    planner = Planner(cost, problem)
    first = planner.solve(x0, y)
    ((_, qp),) = planner._qp.values()
    assert 1 <= len(qp._sets) <= WORKING_SETS and b"" in qp._sets  # (the equalities alone)
    again = planner.solve(x0, y)
    assert used_qp(again) and torch.equal(first.x, again.x)
    for name, lam in first.multipliers.items():
        assert torch.equal(lam, again.multipliers[name]), name
    qp._sets.clear()
    for b in range(3):  # one scene at a time, from an empty store
        one = planner.solve(x0[b : b + 1], y[b : b + 1])
        assert torch.equal(one.x[0], again.x[b])

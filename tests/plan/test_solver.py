"""Tests of the planner (torchikkt.plan): banded algebra, AL solver, KKT, demos, bench."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from helpers import QuarticNet, convex_problem, dense_kkt, obstacle_problem, problem_3d

from torchikkt.bench.plan import bench_banded_solve, bench_plan
from torchikkt.bench.scipy_reference import scipy_plan
from torchikkt.costs import Cost, SquaredFeatureCost
from torchikkt.demos import DemoSet
from torchikkt.errors import ConfigError
from torchikkt.plan import (
    BlockBandedMatrix,
    PlanNotConvergedError,
    PlanNotConvergedWarning,
    PlanOptions,
    make_demos,
    plan,
)
from torchikkt.plan.backends import ScipyBackend, ShiftedBands, get_backend
from torchikkt.problem import Acceleration, Function, Problem, StateTarget
from torchikkt.tasks import arm_problem

DT = torch.float64


# ------------------------------------------------------------------------------------------
# banded algebra
# ------------------------------------------------------------------------------------------


def _random_band(batch=2, horizon=7, n=3, order=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    k1 = order + 1
    jac = torch.randn(batch, horizon, k1 * n, k1 * n, generator=gen, dtype=DT)
    blocks = (jac.transpose(-1, -2) @ jac).reshape(batch, horizon, k1, n, k1, n)
    steps = torch.arange(1, horizon + 1)
    index = (steps[:, None] + torch.arange(-order, 1)[None, :]).clamp(min=0)
    mat = BlockBandedMatrix.zeros(batch, horizon, n, order)
    mat.add_window_blocks(blocks, index)
    mat.add_diagonal(0.5)
    # dense reference, assembled independently
    dense = torch.zeros(batch, horizon + 1, n, horizon + 1, n, dtype=DT)
    for r in range(horizon):
        for a in range(k1):
            for c in range(k1):
                dense[:, index[r, a], :, index[r, c], :] += blocks[:, r, a, :, c, :]
    dense = dense[:, 1:, :, 1:, :].reshape(batch, horizon * n, horizon * n)
    dense = dense + 0.5 * torch.eye(horizon * n, dtype=DT)
    return mat, dense


def test_window_blocks_follow_an_index_written_in_place():
    """The scatter plan found by the index tensor itself is not reused once that tensor is
    written in place: the blocks go where the index says now (against the dense sum)."""
    gen = torch.Generator().manual_seed(3)
    horizon, n = 5, 2
    index = torch.tensor([[1, 2], [3, 4]])
    blocks = torch.randn(1, 2, 2, n, 2, n, generator=gen, dtype=DT)
    blocks = blocks + blocks.permute(0, 1, 4, 5, 2, 3)  # symmetric window blocks
    BlockBandedMatrix.zeros(1, horizon, n, 1).add_window_blocks(blocks, index)
    index[1] = torch.tensor([4, 5])  # the same tensor object, new windows
    mat = BlockBandedMatrix.zeros(1, horizon, n, 1).add_window_blocks(blocks, index)
    dense = torch.zeros(horizon + 1, n, horizon + 1, n, dtype=DT)
    for r in range(2):
        for a in range(2):
            for c in range(2):
                dense[index[r, a], :, index[r, c], :] += blocks[0, r, a, :, c, :]
    ref = dense[1:, :, 1:, :].reshape(horizon * n, horizon * n)
    torch.testing.assert_close(mat.to_dense()[0], ref, atol=0, rtol=0)


def test_banded_assembly_and_views_match_dense():
    mat, dense = _random_band()
    assert torch.allclose(mat.to_dense(), dense, atol=1e-12)
    b, big_n = dense.shape[0], dense.shape[1]
    ab = mat.to_lapack()
    assert ab.shape == (b, mat.bandwidth + 1, big_n)
    assert mat.bandwidth == 3 * 3 - 1
    for d in range(ab.shape[1]):
        diag = torch.diagonal(dense, offset=-d, dim1=1, dim2=2)
        assert torch.allclose(ab[:, d, : big_n - d], diag, atol=1e-12)
    assert np.allclose(mat.to_scipy(1).toarray(), dense[1].numpy(), atol=1e-12)
    v = torch.randn(b, mat.horizon, mat.n, dtype=DT)
    hv = (dense @ v.reshape(b, -1, 1)).reshape(v.shape)
    assert torch.allclose(mat.matvec(v), hv, atol=1e-10)
    back = BlockBandedMatrix.from_dense(dense, n=3, order=2)
    assert torch.allclose(back.to_dense(), dense, atol=1e-12)


@pytest.mark.parametrize("backend", ["scipy", "torch", "dense"])
def test_banded_solve_agrees_with_dense_solve(backend):
    mat, dense = _random_band(batch=3, horizon=9, n=2, order=3, seed=1)
    rhs = torch.randn(3, 9, 2, dtype=DT)
    want = torch.linalg.solve(dense, rhs.reshape(3, -1, 1)).reshape(rhs.shape)
    got, ok = mat.solve(rhs, backend)
    assert ok.all()
    assert torch.allclose(got, want, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("backend", ["scipy", "torch", "dense"])
def test_banded_solve_flags_indefinite_matrix_per_scene(backend):
    mat, _ = _random_band(batch=2, horizon=5, n=2, order=1, seed=2)
    mat.data[1, 2, 0] -= 1e3 * torch.eye(2, dtype=DT)  # scene 1 indefinite
    _, ok = mat.solve(torch.ones(2, 5, 2, dtype=DT), backend)
    assert ok.tolist() == [True, False]


@pytest.mark.parametrize("backend", ["scipy", "torch", "dense"])
def test_shifted_solves_match_dense_shifted_systems(backend):
    # the damping searches' solves (H_b + δ_b I) z = r on some scenes: the host form of the
    # scipy backend must give the generic form's results (the same sums: bit for bit)
    mat, dense = _random_band(batch=4, horizon=6, n=2, order=2, seed=3)
    mat.data[2, 1, 0] -= 60.0 * torch.eye(2, dtype=DT)  # scene 2 indefinite at small shifts
    dense = mat.to_dense()
    before = mat.data.clone()
    solver = get_backend(backend)
    systems = solver.shifted(mat)
    rows = torch.tensor([3, 2, 0])
    shift = torch.tensor([0.25, 1e-3, 2.0], dtype=DT)
    rhs = torch.randn(3, 6, 2, dtype=DT)
    z, ok = systems.solve(rows, shift, rhs)
    assert ok.tolist() == [True, False, True]
    assert torch.equal(z[1], torch.zeros_like(z[1]))
    eye = torch.eye(12, dtype=DT)
    for i in (0, 2):
        want = torch.linalg.solve(dense[rows[i]] + shift[i] * eye, rhs[i].reshape(-1))
        assert torch.allclose(z[i].reshape(-1), want, atol=1e-10, rtol=1e-10)
    generic = ShiftedBands(solver, mat).solve(rows, shift, rhs)
    assert torch.equal(generic[1], ok) and torch.equal(generic[0], z)
    z_all, ok_all = systems.solve(None, None, torch.ones(4, 6, 2, dtype=DT))
    assert ok_all.tolist() == [True, True, False, True]
    assert torch.equal(mat.data, before)  # the matrix is left as it was


def test_a_scipy_subclass_with_its_own_solve_gets_every_shifted_solve():
    calls = []

    class Counting(ScipyBackend):
        def solve(self, matrix, rhs):
            calls.append(matrix.batch)
            return super().solve(matrix, rhs)

    mat, dense = _random_band(batch=2, horizon=5, n=2, order=1, seed=5)
    rhs = torch.randn(2, 5, 2, dtype=DT)
    z, ok = Counting().shifted(mat).solve(torch.tensor([1]), torch.tensor([0.5], dtype=DT), rhs[1:])
    assert calls == [1] and ok.all()
    want = torch.linalg.solve(dense[1] + 0.5 * torch.eye(10, dtype=DT), rhs[1].reshape(-1))
    assert torch.allclose(z[0].reshape(-1), want, atol=1e-10)
    assert ScipyBackend.host_shifts and not Counting.host_shifts


def test_shifted_factors_match_the_backends_factorize():
    mat, _ = _random_band(batch=3, horizon=6, n=2, order=2, seed=4)
    mat.data[1, 1, 0] -= 60.0 * torch.eye(2, dtype=DT)  # scene 1 indefinite below δ ≈ 60
    solver = get_backend("scipy")
    host, generic = solver.shifted(mat), ShiftedBands(solver, mat)
    assert type(host) is not ShiftedBands
    rhs = torch.randn(12, 2, dtype=DT)
    for row, shift in ((0, 0.0), (2, 0.3), (1, 1e3)):
        got, want = host.factor(row, shift), generic.factor(row, shift)
        assert got is not None and want is not None
        assert torch.equal(got.solve(rhs), want.solve(rhs))
    assert host.factor(1, 0.0) is None and generic.factor(1, 0.0) is None


def test_gauss_newton_band_of_problem_terms_matches_dense_jacobians():
    cost, problem, x0, y = convex_problem()
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(3, problem.horizon + 1, 2, generator=gen, dtype=DT)
    blocks = cost.residuals(x, y)
    mat = BlockBandedMatrix.zeros(3, problem.horizon, 2, 2)
    want = torch.zeros(3, problem.horizon * 2, problem.horizon * 2, dtype=DT)
    for blk in blocks:
        w = blk.weights.detach()
        mat.add_gram(blk.jacobian, 2.0 * w)
        jd = blk.jacobian.to_dense()
        wr = (2.0 * w).repeat_interleave(blk.values.shape[2])
        want += jd.transpose(1, 2) @ (wr[None, :, None] * jd)
    assert torch.allclose(mat.to_dense(), want.detach(), atol=1e-10)


# ------------------------------------------------------------------------------------------
# planning
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def convex_result():
    cost, problem, x0, y = convex_problem()
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlanNotConvergedWarning)
        result = plan(cost, problem, x0, y)
    return cost, problem, x0, y, result


def test_plan_agrees_with_slsqp(convex_result):
    cost, problem, x0, y, result = convex_result
    assert result.converged.all() and result.status == ("converged",) * 3
    for b in range(3):
        ref = scipy_plan(cost, problem, x0[b], y[b], method="SLSQP")
        # SLSQP's line search can stop at the optimum with "Positive directional derivative"
        # (exit mode 8), depending on the BLAS's rounding (thread count): accept that exit
        # where its point is feasible; the objective and trajectory checks below decide.
        stalled = "Positive directional derivative" in ref["message"]
        assert ref["success"] or stalled, ref["message"]
        if stalled:
            viol = problem.evaluate_constraints(ref["x"][None], y[b : b + 1], jacobian=False)
            assert float(viol.max_violation().max()) <= 1e-8, ref["message"]
        ours = float(result.objective[b])
        assert abs(ours - ref["objective"]) <= 1e-6 * max(1.0, abs(ref["objective"]))
        assert torch.allclose(result.x[b], ref["x"], atol=1e-4)


def test_plan_3d_agrees_with_trust_constr():
    cost, problem, x0, y = problem_3d()
    result = plan(cost, problem, x0, y)
    assert result.converged.all()
    assert (result.multipliers["plane"] > 0).any()  # the plane is active somewhere
    for b in range(2):
        ref = scipy_plan(cost, problem, x0[b], y[b], method="trust-constr")
        assert abs(float(result.objective[b]) - ref["objective"]) <= 1e-6 * max(
            1.0, abs(ref["objective"])
        )
    stat, viol = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10


def test_kkt_conditions_at_default_tolerances(convex_result):
    cost, problem, x0, y, result = convex_result
    stat, viol = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9, stat
    assert viol.max() <= 1e-10, viol
    assert torch.equal(result.x[:, 0], x0)
    # the reported residuals are the true ones
    assert np.allclose(result.stationarity.numpy(), stat, atol=1e-11)
    assert (result.violation.numpy() <= 1e-10).all()
    with torch.no_grad():
        cons = problem.evaluate_constraints(result.x, y, jacobian=False)
    n_active = n_inactive = 0
    for v in cons.inequalities:
        lam = result.multipliers[v.term.name]
        assert lam.shape == v.values.shape
        assert (lam >= 0).all()
        inactive = v.values < -1e-8
        assert (lam[inactive] == 0).all()  # exactly zero
        assert (v.values[lam > 0].abs() <= 1e-10).all()  # complementarity
        n_active += int((lam > 0).sum())
        n_inactive += int(inactive.sum())
    assert n_active >= 3 and n_inactive >= 10  # the test problem exercises both
    assert (result.multipliers["floor"] == 0).all()
    assert (result.multipliers["ceiling"] > 0).any() and (result.multipliers["disc"] > 0).any()
    for v in cons.equalities:
        assert result.multipliers[v.term.name].shape == v.values.shape


def test_nonconvex_obstacle_kkt():
    cost, problem, x0, y = obstacle_problem()
    result = plan(cost, problem, x0, y)
    assert result.converged.all()
    stat, viol = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10
    lam = result.multipliers["circle"]
    assert (lam > 0).any() and (lam == 0).any() and (lam >= 0).all()
    # a local minimum: SLSQP started at our solution stays there
    ref = scipy_plan(cost, problem, x0[0], y[0], init=result.x[0])
    assert abs(ref["objective"] - float(result.objective[0])) <= 1e-6


def test_batched_equals_one_at_a_time(convex_result):
    cost, problem, x0, y, result = convex_result
    for b in range(3):
        single = plan(cost, problem, x0[b : b + 1], y[b : b + 1])
        assert single.converged.all()
        assert torch.allclose(single.x[0], result.x[b], atol=1e-8)
        assert torch.allclose(single.objective[0], result.objective[b], atol=1e-10)
        for name, lam in result.multipliers.items():
            assert torch.allclose(single.multipliers[name][0], lam[b], atol=1e-6), name


def test_scenes_converge_independently(convex_result):
    cost, problem, x0, y, result = convex_result
    # scene 0 warm-started at its solution, scenes 1 and 2 cold
    init = x0[:, None, :].repeat(1, problem.horizon + 1, 1)
    init[0] = result.x[0]
    warm = plan(cost, problem, init, y)
    assert warm.converged.all()
    assert warm.iterations[0] < warm.iterations[1] and warm.iterations[0] < warm.iterations[2]
    assert torch.allclose(warm.x, result.x, atol=1e-8)


def test_warm_start_from_solution_is_cheap(convex_result):
    cost, problem, x0, y, result = convex_result
    warm = plan(cost, problem, result.x, y, multipliers=result.multipliers)
    assert warm.converged.all()
    assert int(warm.iterations.max()) <= 3
    assert torch.allclose(warm.x, result.x, atol=1e-9)


def test_general_cost_module_plans_and_is_stationary():
    _, problem, x0, y = convex_problem()
    problem = Problem(
        problem.horizon, 2, [Acceleration(from_rest=True)], problem.equalities, problem.inequalities
    )
    ys = y[:2]

    class OnGoal(Cost):
        """The goal is ``y[:, :2]``; ``y[:, 2]`` is the via target of the constraints."""

        def __init__(self):
            super().__init__()
            self.inner = QuarticNet()

        def forward(self, x, y):
            return self.inner(x, y[:, :2])

    wrapped = OnGoal()
    cost = wrapped.inner
    assert wrapped.residuals(torch.zeros(1, 9, 2, dtype=DT), ys[:1]) is None
    result = plan(wrapped, problem, x0[:2], ys)
    assert result.converged.all()
    stat, viol = dense_kkt(wrapped, problem, result.x, ys, result.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10
    ref = scipy_plan(wrapped, problem, x0[0], ys[0], init=result.x[0])
    assert abs(ref["objective"] - float(result.objective[0])) <= 1e-6
    # the banded Hessian option gives the same plan (this cost couples only nearby states)
    banded = plan(wrapped, problem, x0[:2], ys, {"general_hessian": "banded", "cost_order": 2})
    assert torch.allclose(banded.x, result.x, atol=1e-8)
    # parameters of the cost get no gradient from planning
    assert all(p.grad is None for p in cost.parameters())


def test_unconstrained_problem():
    horizon, n = 6, 2
    features = [Acceleration(from_rest=True), StateTarget("goal", target=(0, 2), times="final")]
    problem = Problem(horizon, n, features)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 10.0}})
    y = torch.tensor([[1.0, -1.0]], dtype=DT)
    result = plan(cost, problem, torch.zeros(1, n, dtype=DT), y)
    assert result.converged.all() and result.multipliers == {}
    stat, _ = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9


def test_history_and_result_fields(convex_result):
    *_, result = convex_result
    assert len(result.history) >= 1
    for h in result.history:
        assert {"objective", "violation", "stationarity", "mu", "outer"} <= set(h)
        assert len(h["objective"]) == 3
    last = result.history[-1]
    assert max(last["violation"]) <= 1e-10 and max(last["stationarity"]) <= 1e-9
    assert result.iterations.shape == (3,) and (result.iterations > 0).all()
    assert result.x.dtype == DT and result.objective.shape == (3,)
    with pytest.raises(AttributeError):
        result.x = None  # frozen


def test_not_converged_warns_and_reports_status():
    cost, problem, x0, y = convex_problem()
    with pytest.warns(PlanNotConvergedWarning):
        result = plan(cost, problem, x0, y, {"max_outer": 1, "max_inner": 1, "polish": False})
    assert result.status == ("max_iterations",) * 3
    assert not result.converged.any()
    # infeasible constraints: certified infeasible (or, without the check, the AL stalls)
    horizon, n = 5, 1
    features = [Acceleration(from_rest=True)]
    bad = Problem(
        horizon,
        n,
        features,
        [StateTarget("a", target=[0.0], times="final"), StateTarget("b", target=[1.0], times=[5])],
    )
    with pytest.warns(PlanNotConvergedWarning, match="infeasible"):
        res = plan(SquaredFeatureCost(features, horizon), bad, torch.zeros(1, 1, dtype=DT))
    assert res.status == ("infeasible",) and not res.converged.any()
    with pytest.warns(PlanNotConvergedWarning, match="stalled"):  # without the certificate
        res = plan(
            SquaredFeatureCost(features, horizon),
            bad,
            torch.zeros(1, 1, dtype=DT),
            None,
            {"tolerances": {"infeasible_steps": 0}},
        )
    assert res.status == ("stalled",) and not res.converged.any()
    quiet = PlanOptions(max_outer=1, max_inner=1, polish=False, warn=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plan(cost, problem, x0, y, quiet)


def test_plan_options_from_dict():
    opts = PlanOptions.from_dict({"max_outer": 5, "mu_init": 100, "backend": "torch"})
    assert opts.max_outer == 5 and opts.mu_init == 100.0 and isinstance(opts.mu_init, float)
    assert PlanOptions.from_dict(opts.to_dict()) == opts
    with pytest.raises(ConfigError, match="unknown plan options"):
        PlanOptions.from_dict({"max_outer": 5, "tolerance": 1e-3})
    with pytest.raises(ConfigError):
        PlanOptions(tol_stationarity=-1.0)
    with pytest.raises(ConfigError):
        PlanOptions(backend="cuda-magic")


def test_torch_backend_gives_same_plan(convex_result):
    cost, problem, x0, y, result = convex_result
    other = plan(cost, problem, x0, y, {"backend": "torch"})
    assert other.converged.all()
    assert torch.allclose(other.x, result.x, atol=1e-8)


def test_sparse_kkt_fallback_gives_same_plan(convex_result):
    cost, problem, x0, y, result = convex_result
    # no row may use the Schur complement: the sparse LU polish
    other = plan(cost, problem, x0, y, backend=ScipyBackend(schur_max_rows=0))
    assert other.converged.all()
    assert torch.allclose(other.x, result.x, atol=1e-8)
    for name, lam in result.multipliers.items():
        assert torch.allclose(other.multipliers[name], lam, atol=1e-6), name


def test_arm_problem_with_active_limits():
    cost, problem, x0, y = arm_problem(30, 7, batch=2)
    result = plan(cost, problem, x0, y)
    assert result.converged.all()
    assert (result.multipliers["limits"] > 0).any() and (result.multipliers["limits"] == 0).any()
    stat, viol = dense_kkt(cost, problem, result.x, y, result.multipliers)
    assert stat.max() <= 1e-9 and viol.max() <= 1e-10


def test_float32_inputs_keep_their_dtype():
    cost, problem, x0, y = convex_problem()
    result = plan(
        cost, problem, x0.float(), y.float(), {"tol_stationarity": 1e-3, "tol_violation": 1e-5}
    )
    assert result.x.dtype == torch.float32 and result.multipliers["via"].dtype == torch.float32
    assert result.converged.all()


# ------------------------------------------------------------------------------------------
# demos and bench
# ------------------------------------------------------------------------------------------


def test_make_demos(tmp_path, convex_result):
    cost, problem, x0, y, result = convex_result
    demos = make_demos(cost, problem, x0, y, dt=0.1, names=["a", "b", "c"])
    assert isinstance(demos, DemoSet)
    assert demos.x.shape == (3, problem.horizon + 1, 2) and demos.names == ("a", "b", "c")
    assert torch.allclose(demos.x, result.x, atol=1e-9)
    noisy = make_demos(cost, problem, x0, y, noise_std=0.01, seed=1)
    again = make_demos(cost, problem, x0, y, noise_std=0.01, seed=1)
    assert torch.equal(noisy.x, again.x)
    assert torch.equal(noisy.x[:, 0], x0)  # x_0 stays exact
    diff = (noisy.x - result.x)[:, 1:]
    assert 0.003 < float(diff.std()) < 0.03
    demos.save(tmp_path / "demos.npz")
    assert torch.allclose(DemoSet.load(tmp_path / "demos.npz").x, demos.x)


def test_make_demos_raises_when_not_converged():
    cost, problem, x0, y = convex_problem()
    opts = {"max_outer": 1, "max_inner": 1, "polish": False}
    with pytest.raises(PlanNotConvergedError, match="did not converge"):
        make_demos(cost, problem, x0, y, options=opts)
    with pytest.warns(PlanNotConvergedWarning):
        demos = make_demos(cost, problem, x0, y, options=opts, allow_unconverged=True)
    assert demos.x.shape[0] == 3


def test_bench_plan_rows():
    rows = bench_plan(sizes=((3, 8), (3, 30)), repeats=1, scipy_max_vars=30)
    keys = {"problem", "T", "n", "ours_s", "scipy_s", "speedup", "objective_rel_diff"}
    assert all(keys <= set(r) for r in rows)
    small, big = rows
    assert small["converged"] and small["objective_rel_diff"] <= 1e-6
    assert small["speedup"] == pytest.approx(small["scipy_s"] / small["ours_s"])
    assert big["scipy_s"] is None and big["speedup"] is None and big["ours_s"] > 0


def test_bench_banded_solve_backends_agree():
    rows = bench_banded_solve(sizes=((2, 20, 3),), repeats=1)
    assert [r["backend"] for r in rows] == ["scipy", "torch"]
    assert rows[1]["max_abs_diff"] <= 1e-9


def test_exact_hessian_skips_zero_weights_without_changing_it():
    # A zero-weight nonlinear feature placed before a weighted one, and a direct map with a
    # zero step: the planner skips them, and its exact Hessian must still be the cost's.
    import torchikkt.plan.solver as solver

    _, problem, x0, y = convex_problem()
    features = [
        Function("unused", lambda xw, y: torch.sin(xw[0]) * xw[0, :1], dim=2, times="all"),
        Acceleration(from_rest=True),
        StateTarget("goal", target=(0, 2), times="final"),
        Function("quartic", lambda xw, y: xw[0] ** 2, dim=2, times=[2, 5, 8]),
    ]
    cost = SquaredFeatureCost(features, 8, weights={"acceleration": "shared", "goal": "shared"})
    rho = cost.parameter_vector().clone()
    rho[:8] = 0.0  # "unused": every step
    rho[-3:] = torch.tensor([0.5, 0.0, 0.7], dtype=DT)  # "quartic": step 5 off
    cost.set_parameter_vector(rho)
    x = torch.cat([x0[:, None], 0.3 * torch.randn(3, 8, 2, dtype=DT)], dim=1)
    model = solver.Model(cost, problem, solver.PlanOptions(), x, y)
    assert [t.name for t in model.feature_terms] == ["acceleration", "goal", "quartic"]
    ev = model.evaluate(x, model.all_scenes(), derivatives=True, curvature=True)
    for b in range(3):

        def f(z, b=b):
            full = torch.cat([x[b : b + 1, :1], z.reshape(1, 8, 2)], dim=1)
            return cost(full, y[b : b + 1]).sum()

        want = torch.autograd.functional.hessian(f, x[b, 1:].reshape(-1))
        torch.testing.assert_close(ev.hess_f.to_dense()[b], want, rtol=1e-10, atol=1e-10)

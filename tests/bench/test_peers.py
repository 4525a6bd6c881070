"""The peers of ``bench plan`` get their natural formulation and solve the same problem."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torchikkt.bench.convex import CONVEX_KEYS, bench_convex, check_export, export_qp
from torchikkt.bench.fk_peers import DEVICE_KEYS, FK_KEYS, bench_device, bench_fk
from torchikkt.bench.ipopt import IpoptReference, require_casadi
from torchikkt.bench.ocp import FatropReference, HpipmReference, OcpLayout
from torchikkt.cli import main
from torchikkt.errors import ConfigError
from torchikkt.plan import plan
from torchikkt.tasks import arm_problem, iiwa_task
from torchikkt.tasks.scenes import reach_touch_task

DT = torch.float64


def _f(cost, x, y):
    with torch.no_grad():
        return cost(x, y).detach()


def test_bounds_as_bounds_give_the_inequalities_answer():
    for cost, problem, x0, y in (arm_problem(12, 7), iiwa_task(10, 1)):
        bounds = IpoptReference(cost, problem, scene_dim=y.shape[1])
        rows = IpoptReference(cost, problem, scene_dim=y.shape[1], bounds=False)
        assert bounds.n_ineq == 0 and rows.n_ineq == 2 * 7 * problem.horizon
        assert bounds.n_bounds == rows.n_ineq and rows.n_bounds == 0
        a, b = bounds.solve(x0[0], y[0]), rows.solve(x0[0], y[0])
        assert a["success"] and b["success"]
        fa, fb = _f(cost, a["x"][None], y), _f(cost, b["x"][None], y)
        assert float(fa) == pytest.approx(float(fb), rel=1e-8)
        torch.testing.assert_close(a["x"], b["x"], atol=1e-5, rtol=0)
        # bound_relax_factor = 0: inside the limits
        viol = problem.evaluate_constraints(a["x"][None], y, jacobian=False).max_violation()
        assert float(viol[0]) <= 1e-12


def test_arm_limits_become_the_bounds_of_every_step():
    cost, problem, x0, y = arm_problem(5, 4)
    ref = IpoptReference(cost, problem, scene_dim=y.shape[1])
    upper = 1.0 + 0.1 * (np.arange(4) % 5)
    np.testing.assert_allclose(ref.ubx, np.tile(upper, 5), rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref.lbx, -np.tile(upper, 5), rtol=0, atol=1e-15)
    # the objective is ours at a random point (bounds change the constraints only)
    x = torch.randn(1, 6, 4, generator=torch.Generator().manual_seed(0), dtype=DT)
    x[:, 0] = x0
    assert ref.objective(x[0], y[0]) == pytest.approx(float(_f(cost, x, y)), rel=1e-12)


@pytest.mark.parametrize("task", ["arm", "iiwa"])
def test_ocp_layout_is_our_problem(task):
    cost, problem, x0, y = arm_problem(6, 7) if task == "arm" else iiwa_task(10, 1)
    ca = require_casadi()
    lay = OcpLayout(cost, problem, scene_dim=y.shape[1])
    horizon = problem.horizon
    assert len(lay.nx) == horizon + 1 and lay.nu[-1] == 0
    assert sum(lay.ng) + 2 * 7 * horizon == lay.g.shape[0]
    fn = ca.Function("f", [lay.w, lay.p], [lay.f, lay.g])
    x = x0[:, None] + 0.3 * torch.randn(1, horizon + 1, 7, generator=torch.Generator(), dtype=DT)
    x[:, 0] = x0
    f, g = fn(lay.initial(x0[0], x[0]), lay.params(x0[0], y[0]))
    assert float(f) == pytest.approx(float(_f(cost, x, y)), rel=1e-12)
    g = np.asarray(g).reshape(-1)
    eq = lay.lbg == lay.ubg
    np.testing.assert_allclose(g[eq][: 2 * 7], 0.0, atol=1e-15)  # dyn_0 holds at x's layout
    torch.testing.assert_close(lay.trajectory(lay.initial(x0[0], x[0]), x0[0]), x[0])


def test_fatrop_agrees_with_ipopt_on_a_tiny_problem():
    cost, problem, x0, y = iiwa_task(10, 2)
    ipopt = IpoptReference(cost, problem, scene_dim=4)
    fatrop = FatropReference(cost, problem, scene_dim=4)
    for b in range(2):
        a, f = ipopt.solve(x0[b], y[b]), fatrop.solve(x0[b], y[b])
        assert f["success"], f["status"]
        fa, ff = _f(cost, a["x"][None], y[b : b + 1]), _f(cost, f["x"][None], y[b : b + 1])
        assert float(ff) == pytest.approx(float(fa), rel=1e-7)
        viol = problem.evaluate_constraints(f["x"][None], y[b : b + 1], jacobian=False)
        assert float(viol.max_violation()[0]) <= 1e-7


def test_hpipm_solves_the_arm_qp():
    cost, problem, x0, y = arm_problem(10, 7)
    sol = HpipmReference(cost, problem, scene_dim=y.shape[1]).solve(x0[0], y[0])
    ours = plan(cost, problem, x0, y)
    assert float(_f(cost, sol["x"][None], y)) == pytest.approx(float(ours.objective[0]), rel=1e-8)


def test_exported_qp_matches_our_objective_and_constraints():
    cost, problem, x0, y = arm_problem(9, 5, batch=3)
    qp = export_qp(cost, problem, x0, y)
    assert qp.H.shape == (45, 45) and qp.A.shape[1] == 45 and qp.C.shape == (90, 45)
    assert qp.C_rest.shape[0] == 0 and np.isfinite(qp.lb).all() and np.isfinite(qp.ub).all()
    assert check_export(qp, cost, problem, x0, y) <= 1e-12
    # the check can fail: a wrong Hessian, a wrong bound
    bad = type(qp)(**{**qp.__dict__, "H": (qp.H + sp.eye(45) * 1e-6).tocsc()})
    assert check_export(bad, cost, problem, x0, y) > 1e-9
    ub = qp.ub.copy()
    ub[:, 0] += 0.5
    bad = type(qp)(**{**qp.__dict__, "ub": ub})
    assert check_export(bad, cost, problem, x0, y) == math.inf
    # the QP's minimizer is our plan (scipy's SLSQP-free check: KKT of the dense QP)
    ours = plan(cost, problem, x0, y)
    z = ours.x[0, 1:].reshape(-1).numpy()
    assert qp.objective(z, 0) == pytest.approx(float(ours.objective[0]), rel=1e-12)


def test_export_refuses_nonlinear_terms():
    cost, problem, x0, y = iiwa_task(10, 1)
    with pytest.raises(ConfigError, match="affine"):
        export_qp(cost, problem, x0, y)


def test_qp_peers_reach_our_objective():
    rows = bench_convex((10,), repeats=2, min_seconds=0.0)
    by = {r["peer"]: r for r in rows}
    for r in rows:  # the table's columns first, the fastest at most the median
        assert list(r)[: len(CONVEX_KEYS)] == list(CONVEX_KEYS), r["peer"]
        assert r["fresh_calls"] == r["reuse_calls"] == 2
        assert 0 < r["fresh_s"] <= r["fresh_median_s"] and r["reuse_s"] <= r["reuse_median_s"]
    assert set(by) == {"ours", "piqp", "osqp", "proxsuite", "clarabel", "hpipm"}
    assert by["ours"]["export_error"] <= 1e-12
    assert all(r["ours_cold_s"] > 0 for r in rows)  # a new Planner's first solve
    for name in ("piqp", "clarabel", "hpipm", "proxsuite"):
        assert abs(by[name]["objective_rel_diff"]) < 1e-7, (name, by[name])
        assert by[name]["violation"] < 1e-7
    assert abs(by["osqp"]["objective_rel_diff"]) < 1e-4
    with pytest.raises(ConfigError, match="unknown QP peers"):
        bench_convex((10,), peers=["gurobi"])


def test_reach_touch_scenes_are_seeded_and_reachable():
    a = reach_touch_task("panda", 12, 3, seed=4)
    b = reach_touch_task("panda", 12, 3, seed=4)
    torch.testing.assert_close(a[3], b[3])
    torch.testing.assert_close(a[2], b[2])
    assert not torch.equal(a[3], reach_touch_task("panda", 12, 3, seed=5)[3])
    wide = reach_touch_task("ur5e", 12, 64, spread="wide")[3]
    narrow = reach_touch_task("ur5e", 12, 64, spread="narrow")[3]
    assert wide[:, :3].std(0).sum() > narrow[:, :3].std(0).sum()
    # the plane lies 5-20 cm below the lower of start and target tool heights
    assert bool((wide[:, 3] < wide[:, 2] - 0.05 + 1e-12).all())
    for kw, match in (
        ({"arm": "kuka"}, "unknown arm"),
        ({"spread": "huge"}, "unknown spread"),
        ({"horizon": 5}, "T ≥ 10"),
    ):
        with pytest.raises(ConfigError, match=match):
            reach_touch_task(**kw)


def test_fk_bench_row_and_device_row():
    (row,) = bench_fk([("ur5e", "narrow", 10, 1)], scenes=2)
    assert set(FK_KEYS) <= set(row)
    assert row["scenes"] == 2 and row["ours_converged"] == 2 and row["ipopt_succeeded"] == 2
    assert row["fatrop_succeeded"] == 2
    assert row["worse"] == len(row["worse_scenes"])
    assert row["ours_median_s"] <= row["ours_worst_s"]
    assert row["ipm_converged"] == 2 and row["ipm_worse"] == 0  # the interior-point column
    assert row["ipm_median_s"] <= row["ipm_worst_s"]
    dev = bench_device("cpu", batch=3, horizon=10, check=2)
    assert set(DEVICE_KEYS) <= set(dev)
    assert dev["B"] == 3 and dev["checked"] == 2 and dev["ours_converged"] == 3
    assert dev["rel_worst"] < 1e-6
    with pytest.raises(ConfigError, match="not available"):
        bench_device("nosuchdevice", batch=2)


def test_bench_plan_option_errors(capsys):
    assert main(["bench", "plan", "--batch", "4"]) == 2
    assert "--batch applies to the --device row" in capsys.readouterr().err
    assert main(["bench", "plan", "--suite", "bogus"]) == 2
    assert "unknown --suite 'bogus'" in capsys.readouterr().err
    assert main(["bench", "plan", "--suite", "fk", "--seeds", "2"]) == 2
    assert "give one of" in capsys.readouterr().err
    assert main(["bench", "fit", "--suite", "fk"]) == 2
    assert "--suite applies to" in capsys.readouterr().err

"""Tests of the planner's stacked affine terms and the analytic form of the built-in affine
terms: both must give exactly what the per-term ``torch.func`` path gives."""

from __future__ import annotations

import pytest
import torch

from torchikkt.errors import ShapeError
from torchikkt.plan import Planner, PlanOptions
from torchikkt.plan.affine import AffineJacobian, AffineRows, sparse_csr
from torchikkt.plan.banded import BlockBandedMatrix
from torchikkt.problem import Acceleration, FinalState, Linear, StateTarget, Velocity
from torchikkt.problem.terms import Scaled
from torchikkt.problem.windows import evaluate_windows
from torchikkt.tasks import arm_problem


def _affine_terms():
    gen = torch.Generator().manual_seed(3)
    return [
        Velocity(),
        Velocity("v_sel", indices=[1, -1], times=[2, 5, 9]),
        Acceleration(from_rest=True),
        Acceleration("a_sel", indices=[0, 2], times=[1, 3, 7], from_rest=True),
        StateTarget("s_y", indices=[0, 1], target=(2, 4), times="all", scale=-2.0),
        FinalState("s_fixed", target=[1.0, 2.0, 3.0, 4.0]),
        Linear(
            "lin",
            C=torch.randn(5, 8, generator=gen, dtype=torch.float64),
            c=torch.randn(5, generator=gen, dtype=torch.float64),
            order=1,
        ),
        Scaled(Velocity("scaled"), 3.0),
    ]


@pytest.mark.parametrize("term", _affine_terms(), ids=lambda t: t.name)
def test_builtin_affine_terms_analytic_equals_torch_func(term):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3, 11, 4, generator=gen, dtype=torch.float64)
    y = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    got = term.evaluate(x, y)
    steps = term.steps(10)
    values, jac = evaluate_windows(term.window, x, y, steps, term.order, term.output_dim(4))
    assert jac is not None and got.jacobian is not None
    torch.testing.assert_close(got.values, values, atol=1e-14, rtol=0)
    torch.testing.assert_close(got.jacobian.values, jac.values, atol=0, rtol=0)


def test_overriding_window_drops_the_analytic_form():
    class Doubled(Velocity):
        def window(self, xw, y, t):
            return 2.0 * (xw[1] - xw[0])

    xw = torch.randn(4, 2, 3, dtype=torch.float64)
    assert Velocity().value_and_jacobian(xw, None, None) is not None
    assert Doubled().value_and_jacobian(xw, None, None) is None
    assert Scaled(Doubled(), 2.0).value_and_jacobian(xw, None, None) is None
    x = torch.randn(2, 6, 3, dtype=torch.float64)
    got = Doubled().evaluate(x, torch.zeros(2, 0, dtype=torch.float64))
    torch.testing.assert_close(got.values, 2.0 * (x[:, 1:] - x[:, :-1]))


def test_stacked_rows_equal_the_terms():
    """Values, Jᵀ v and the weighted Gram of the stacked rows against each term's own."""
    horizon, n, order = 10, 4, 2
    terms = _affine_terms()
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(3, horizon + 1, n, generator=gen, dtype=torch.float64)
    y = torch.randn(3, 6, generator=gen, dtype=torch.float64)
    zero = torch.zeros_like(x[:1])
    parts = [AffineJacobian(t, zero, y[:1]) for t in terms]
    rows = AffineRows(parts, horizon, n, order)
    tvs = [t.evaluate(x, y) for t in terms]
    offset = torch.cat([t.evaluate(torch.zeros_like(x), y).values.reshape(3, -1) for t in terms], 1)
    flat = rows.values(x, offset)
    for view, tv in zip(rows.split(flat), tvs):
        torch.testing.assert_close(view, tv.values, atol=1e-13, rtol=0)
    v = torch.randn(3, rows.rows, generator=gen, dtype=torch.float64)
    want = sum(tv.jacobian.rmatvec(part) for tv, part in zip(tvs, rows.split(v)))
    torch.testing.assert_close(rows.rmatvec(v), want, atol=1e-12, rtol=0)
    d = torch.rand(3, rows.rows, generator=gen, dtype=torch.float64)
    ref = BlockBandedMatrix.zeros(3, horizon, n, order, dtype=torch.float64)
    for tv, part in zip(tvs, rows.split(d)):
        ref.add_gram(tv.jacobian, part)
    got = rows.gram(d).reshape(ref.data.shape)
    torch.testing.assert_close(got, ref.data, atol=1e-12, rtol=0)


def test_gram_map_equals_dense_outer_products_of_the_rows():
    """The Gram map (built from the pairs of nonzeros per row) against the dense rows' outer
    products, lower band of ``x_{1:T}``; a term wider than the band order is refused."""
    horizon, n, order = 10, 4, 2
    terms = _affine_terms()
    gen = torch.Generator().manual_seed(2)
    zero = torch.zeros(1, horizon + 1, n, dtype=torch.float64)
    y1 = torch.randn(1, 6, generator=gen, dtype=torch.float64)
    rows = AffineRows([AffineJacobian(t, zero, y1) for t in terms], horizon, n, order)
    dense = torch.from_numpy(rows.host[0].toarray())[:, n:]  # (rows, T n)
    d = torch.rand(2, rows.rows, generator=gen, dtype=torch.float64)
    full = torch.einsum("bi,ip,iq->bpq", d, dense, dense)
    want = BlockBandedMatrix.from_dense(full, n, order).data
    got = rows.gram(d).reshape(want.shape)
    torch.testing.assert_close(got, want, atol=1e-13, rtol=0)
    with pytest.raises(ShapeError, match="band order 0"):
        AffineRows([AffineJacobian(Velocity(), zero, y1)], horizon, n, 0)


def test_band_gram_equals_the_gram_map():
    """The one-off scatter-add and the stored map give the same band, bit for bit."""
    horizon, n, order = 10, 4, 2
    gen = torch.Generator().manual_seed(4)
    zero = torch.zeros(1, horizon + 1, n, dtype=torch.float64)
    y1 = torch.randn(1, 6, generator=gen, dtype=torch.float64)
    rows = AffineRows([AffineJacobian(t, zero, y1) for t in _affine_terms()], horizon, n, order)
    d = torch.rand(rows.rows, generator=gen, dtype=torch.float64)
    once = rows.band_gram(d)
    assert once.shape == (horizon, order + 1, n, n)
    assert torch.equal(once.reshape(-1), rows.gram(d[None])[0])


def test_sparse_csr_sorts_sums_and_checks_its_entries():
    rows = torch.tensor([2, 0, 1, 0, 2])
    cols = torch.tensor([1, 3, 0, 0, 1])
    vals = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    want = torch.zeros(3, 4, dtype=torch.float64)
    want.index_put_((rows, cols), vals, accumulate=True)
    assert torch.equal(sparse_csr(rows, cols, vals, (3, 4)).to_dense(), want)  # repeated
    distinct = sparse_csr(rows[:4], cols[:4], vals[:4], (3, 4))  # unsorted, distinct
    assert torch.equal(distinct.to_dense()[2, 1], vals[0]) and distinct.values().numel() == 4
    assert torch.equal(distinct.crow_indices(), torch.tensor([0, 2, 3, 4]))
    with pytest.raises(ShapeError, match="outside the shape"):
        sparse_csr(torch.tensor([0, 1]), torch.tensor([0, 4]), vals[:2], (3, 4))


def test_fused_planner_equals_the_per_term_reference():
    """The planner on the arm (stacked affine terms) against the dense optimality check."""
    cost, problem, x0, y = arm_problem(12, 3, batch=3, seed=2)
    res = Planner(cost, problem, PlanOptions()).solve(x0, y)
    assert res.all_converged
    from torchikkt.plan import kkt_residuals

    stat, viol = kkt_residuals(cost, problem, res.x, y, res.multipliers)
    assert float(stat.max()) <= 1e-9 and float(viol.max()) <= 1e-10


@pytest.mark.parametrize("method", ["augmented", "interior"])
def test_a_plan_on_the_cpu_in_float64_makes_no_torch_sparse_tensor(method):
    """Its stacked rows' products are scipy's on the CSR arrays: torch's CSR tensors (and
    torch's "sparse CSR support is in beta" notice) are made only where torch multiplies;
    both methods off the QP path (their Grams too)."""
    cost, problem, x0, y = arm_problem(8, 3, batch=2, seed=1)
    planner = Planner(cost, problem, PlanOptions(qp="off", method=method))
    assert planner.solve(x0, y).all_converged
    (prep,) = planner._prepared.values()
    stacks = [prep.fused.eq, prep.fused.ineq, prep.feature_rows]
    assert all(rows is not None and not rows._torch for rows in stacks)
    # on demand (another device or dtype, gradients): the same matrix as scipy's
    rows = prep.fused.ineq
    assert torch.equal(rows.mat.to_dense(), torch.from_numpy(rows.host[0].toarray()))

"""Tests of the polish's host-side layouts (cached per shape and support) and of the polish
where an inequality term's working set is empty in some sweeps and not in others."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import convex_problem, dense_kkt

from torchikkt.plan import Planner, PlanOptions, plan
from torchikkt.plan.backends import get_backend, host_band, kkt_host
from torchikkt.plan.banded import BlockBandedMatrix
from torchikkt.plan.model import Model
from torchikkt.plan.polish import polish
from torchikkt.problem.windows import WindowJacobian


def _dense_band(ab: np.ndarray) -> np.ndarray:
    """The symmetric dense matrix of LAPACK lower band storage ``ab``."""
    nb, size = ab.shape
    out = np.zeros((size, size))
    for d in range(nb):
        idx = np.arange(size - d)
        out[idx + d, idx] = ab[d, : size - d]
        out[idx, idx + d] = ab[d, : size - d]
    return out


def test_band_add_gram_matches_the_dense_gram_for_changing_supports():
    """The cached band layout is keyed by the rows' support: alternating supports (and the
    band width) each add exactly the band of ``scale · AᵀA``."""
    rng = np.random.default_rng(0)
    size = 24
    for nb in (5, 9):
        ab = np.zeros((nb, size))
        expect = np.zeros((size, size))
        supports = [range(3, 7), range(10, 14), range(3, 7), [0, 1, 2, 3], range(size - 4, size)]
        for i, cols in enumerate(supports):
            rows = np.zeros((2, size))
            rows[:, list(cols)] = rng.standard_normal((2, len(cols)))
            scale = 0.5 + i
            host_band.band_add_gram(ab, rows, scale)
            expect += scale * rows.T @ rows
        band = np.abs(np.subtract.outer(np.arange(size), np.arange(size))) < nb
        np.testing.assert_allclose(_dense_band(ab), np.where(band, expect, 0.0), rtol=0, atol=1e-12)


@pytest.mark.parametrize("horizon,order,n", [(5, 1, 2), (7, 2, 3), (3, 2, 2)])
def test_host_band_equals_to_lapack(horizon, order, n):
    """The host gather (cached per shape) gives :meth:`BlockBandedMatrix.to_lapack` exactly,
    also where the band is capped at the matrix (``T n - 1``)."""
    gen = torch.Generator().manual_seed(horizon)
    dense = torch.randn(2, horizon * n, horizon * n, generator=gen, dtype=torch.float64)
    mat = BlockBandedMatrix.from_dense(dense + dense.transpose(1, 2), n, order)
    np.testing.assert_array_equal(host_band.host_band(mat), mat.to_lapack().numpy())


def test_batched_rows_match_the_dense_jacobian_for_any_mask():
    """Dense rows of all scenes (all rows, then two different masks in a row), with windows
    that read ``x_0`` (dropped) and a window that reads one state twice (its slots summed)."""
    gen = torch.Generator().manual_seed(3)
    horizon, n = 5, 2
    index = torch.tensor([[0, 0, 1], [1, 2, 3], [3, 3, 4], [3, 4, 5]])
    values = torch.randn(3, 4, 2, 3, n, generator=gen, dtype=torch.float64)
    jac = WindowJacobian(values, index, horizon)

    def dense(b: int) -> np.ndarray:
        out = np.zeros((8, (horizon + 1) * n))
        for r in range(4):
            for j in range(3):
                s = int(index[r, j])
                out[2 * r : 2 * r + 2, s * n : s * n + n] += values[b, r, :, j].numpy()
        return out[:, n:]

    rows, counts = kkt_host._batched_rows(jac, None)
    np.testing.assert_array_equal(counts, [8, 8, 8])
    np.testing.assert_allclose(rows, np.concatenate([dense(b) for b in range(3)]), atol=1e-15)
    for seed in (1, 2):
        mask = torch.rand(3, 8, generator=torch.Generator().manual_seed(seed)) > 0.5
        rows, counts = kkt_host._batched_rows(jac, mask)
        np.testing.assert_array_equal(counts, mask.sum(1).numpy())
        want = np.concatenate([dense(b)[mask[b].numpy()] for b in range(3)])
        np.testing.assert_allclose(rows, want, atol=1e-15)


class _Recorder:
    """A backend wrapper keeping each KKT system with its step."""

    def __init__(self) -> None:
        self.inner = get_backend("scipy")
        self.log: list = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def kkt_step(self, system):
        step = self.inner.kkt_step(system)
        self.log.append((system, step))
        return step


def test_polish_adds_rows_to_an_empty_working_set():
    """The polish of one scene started from its plan with every inequality working set empty
    (terms without working-set rows skip the band and the multiplier updates): the violated
    rows join, each step's multipliers are those the next system starts from, and it ends
    at the plan's KKT point."""
    cost, problem, x0, y = convex_problem()
    x0, y = x0[:1], y[:1]
    opts = PlanOptions(qp="off")
    ref = plan(cost, problem, x0, y, opts)
    assert ref.converged.all()
    names_g = [t.name for t in problem.inequalities]
    assert all(bool((ref.multipliers[k] > 0).any()) for k in names_g[:2])
    planner = Planner(cost, problem, opts)
    model = Model(cost, problem, opts, ref.x, y, planner._prepare(ref.x, y))
    lam_h = [ref.multipliers[t.name].clone() for t in problem.equalities]
    lam_g = [torch.zeros_like(ref.multipliers[k]) for k in names_g]
    empty = [torch.zeros_like(v, dtype=torch.bool) for v in lam_g]
    backend = _Recorder()
    ok, x, nu_h, nu_g, stat, viol, steps = polish(
        model, opts, backend, ref.x, torch.arange(1), lam_h, lam_g, empty
    )
    assert bool(ok.all())
    torch.testing.assert_close(x, ref.x, atol=1e-8, rtol=0)
    multipliers = dict(zip([t.name for t in problem.equalities] + names_g, nu_h + nu_g))
    for k in names_g:
        torch.testing.assert_close(multipliers[k], ref.multipliers[k], atol=1e-6, rtol=0)
    kkt_stat, kkt_viol = dense_kkt(cost, problem, x, y, multipliers)
    assert kkt_stat.max() <= 1e-9 and kkt_viol.max() <= 1e-10
    # the working sets start empty and rows join; rows active in two systems in a row
    # carry the multipliers of the step between them
    counts = [[int(a.sum()) for a in sys_.active] for sys_, _ in backend.log]
    assert counts[0] == [0, 0, 0] and max(c[0] for c in counts) > 0
    carried = 0
    for (sys_a, step_a), (sys_b, _) in zip(backend.log, backend.log[1:]):
        assert bool(step_a.ok.all())
        for act_a, act_b, nu_a, nu_b in zip(sys_a.active, sys_b.active, step_a.nu_g, sys_b.nu_g):
            both = act_a & act_b
            torch.testing.assert_close(nu_b[both], nu_a[both], atol=0, rtol=0)
            carried += int(both.sum())
    assert carried > 0

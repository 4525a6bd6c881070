"""Scaled keeps the wrapped term's analytic derivatives (the recipes' ``scale:``)."""

from __future__ import annotations

import torch

from torchikkt.problem import Scaled
from torchikkt.problem.terms import Term
from torchikkt.robot import AxisAlignment, Position, Robot, StateLayout, shipped_urdf

DT = torch.float64


def _terms():
    robot = Robot(shipped_urdf("iiwa7"))
    ee = StateLayout(robot).frame("ee")
    return [
        Position("hover", ee, point=(0.0, 0.0, 0.1), target=(0.5, 0.1, 0.3), times=[2, 4]),
        AxisAlignment("down", ee, direction=(0.0, 0.0, -1.0)),
    ]


def test_scaled_robot_terms_match_torch_func_of_the_scaled_window():
    gen = torch.Generator().manual_seed(0)
    x = 0.4 * torch.randn(2, 5, 7, generator=gen, dtype=DT)
    y = torch.zeros(2, 0, dtype=DT)
    for term in _terms():
        scaled = Scaled(term, 100.0)
        # the analytic path answers (not torch.func's fallback)
        flat = x[:, 1:3].reshape(-1, 1, 7)
        vj = scaled.value_and_jacobian(flat, y[:1].expand(4, -1), torch.ones(4, dtype=DT))
        own = term.value_and_jacobian(flat, y[:1].expand(4, -1), torch.ones(4, dtype=DT))
        assert vj is not None and own is not None
        torch.testing.assert_close(vj[0], 100.0 * own[0])
        got = scaled.evaluate(x, y)
        # the reference: torch.func over the scaled window (Term's generic path)
        ref_values, ref_jac = [], []
        xw = x[:, :, None, :]  # order-0 windows
        for b in range(2):
            steps = got.steps.tolist()
            win = torch.stack([xw[b, s] for s in steps])
            t = torch.tensor(steps, dtype=DT)
            vals = torch.stack([scaled.window(w, y[b], tt) for w, tt in zip(win, t)])
            jac = torch.stack(
                [torch.func.jacrev(scaled.window)(w, y[b], tt) for w, tt in zip(win, t)]
            )
            ref_values.append(vals)
            ref_jac.append(jac)
        torch.testing.assert_close(got.values, torch.stack(ref_values), rtol=1e-12, atol=1e-12)
        assert got.jacobian is not None
        torch.testing.assert_close(
            got.jacobian.values, torch.stack(ref_jac), rtol=1e-12, atol=1e-10
        )
        # the weighted Hessian: the wrapped term's with s * w, against torch.func's
        win = x[0, 1:4, None, :]
        t = torch.tensor([1.0, 2.0, 3.0], dtype=DT)
        w = torch.rand(3, term.output_dim(7), generator=gen, dtype=DT)
        yy = y[:1].expand(3, -1)
        want = Term.window_hessian(scaled, win, yy, t, w)
        torch.testing.assert_close(scaled.window_hessian(win, yy, t, w), want, rtol=1e-9, atol=1e-8)


def test_a_subclass_with_its_own_window_keeps_torch_func():
    class Doubled(Scaled):
        def window(self, xw, y, t):
            return 2.0 * super().window(xw, y, t)

    term = Doubled(_terms()[0], 3.0)
    x = torch.zeros(1, 5, 7, dtype=DT)
    assert term.value_and_jacobian(x[:, :1], torch.zeros(1, 0), torch.ones(1)) is None
    assert term.values(x[:, :1], torch.zeros(1, 0), torch.ones(1)) is None

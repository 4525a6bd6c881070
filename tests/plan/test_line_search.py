"""The inner loop's line search: several step sizes per evaluation take the same steps."""

from __future__ import annotations

import pytest
import torch

from torchikkt.errors import ConfigError
from torchikkt.plan import Planner, PlanOptions
from torchikkt.plan.model import Model
from torchikkt.tasks import reach_touch_task

pytestmark = pytest.mark.numerics


def _counted_solve(monkeypatch, cost, problem, x0, y, trials):
    calls = []
    evaluate = Model.evaluate

    def counting(self, *args, **kwargs):
        calls.append(kwargs.get("derivatives"))
        return evaluate(self, *args, **kwargs)

    monkeypatch.setattr(Model, "evaluate", counting)
    opts = PlanOptions(warn=False, line_search={"trials": trials})
    result = Planner(cost, problem, opts).solve(x0, y)
    monkeypatch.setattr(Model, "evaluate", evaluate)
    return result, len(calls)


def test_batched_step_sizes_take_the_steps_of_one_at_a_time_backtracking(monkeypatch):
    # wide FK reaches backtrack often; the largest passing step size of each round is the
    # one sequential backtracking takes, so the plans agree to the last bits
    cost, problem, x0, y = reach_touch_task("iiwa7", 12, 3, spread="wide", seed=1)
    one, calls_one = _counted_solve(monkeypatch, cost, problem, x0, y, 1)
    four, calls_four = _counted_solve(monkeypatch, cost, problem, x0, y, 4)
    assert bool(one.converged.all()) and bool(four.converged.all())
    assert one.iterations.tolist() == four.iterations.tolist()
    torch.testing.assert_close(four.x, one.x, rtol=0, atol=1e-12)
    torch.testing.assert_close(four.objective, one.objective, rtol=1e-13, atol=0)
    assert calls_four < calls_one  # fewer evaluation calls for the same steps


def test_line_search_trials_must_be_a_positive_int():
    with pytest.raises(ConfigError, match="line_search.trials"):
        PlanOptions(line_search={"trials": 0})
    with pytest.raises(ConfigError, match="line_search.trials"):
        PlanOptions.from_dict({"line_search": {"trials": 2.5}})


def test_values_do_not_depend_on_whether_derivatives_come_with_them(monkeypatch):
    # the line search evaluates full steps with derivatives and shorter ones values only;
    # the merits, and so the steps taken, are the same either way only if the values agree
    # to the last bit (plan/line_search.py; docs/concepts/planner.md)
    cost, problem, x0, y = reach_touch_task("ur5e", 12, 2, spread="wide", seed=0)
    evaluate = Model.evaluate
    checked = []

    def both(self, x, scenes, *, derivatives, **kwargs):
        ev = evaluate(self, x, scenes, derivatives=derivatives, **kwargs)
        if derivatives:
            values = evaluate(self, x, scenes, derivatives=False, **kwargs)
            assert torch.equal(ev.f, values.f)
            for a, b in zip(ev.eq + ev.ineq, values.eq + values.ineq):
                assert torch.equal(a.values, b.values)
            checked.append(x.shape[0])
        return ev

    monkeypatch.setattr(Model, "evaluate", both)
    opts = PlanOptions(warn=False, max_iterations=30)
    Planner(cost, problem, opts).solve(x0, y)
    assert len(checked) > 5

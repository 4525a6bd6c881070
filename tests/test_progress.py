"""torchikkt.progress: bars only on a terminal and never when quiet; the planner's reports
reach a bar; fit_joint and LASA draw theirs."""

from __future__ import annotations

import io

import pytest
import torch

from torchikkt import progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def redraw_every_update(monkeypatch):
    monkeypatch.setattr(progress, "MIN_INTERVAL", 0.0)


def test_bars_show_on_a_terminal_only_and_never_when_quiet(monkeypatch):
    monkeypatch.setenv("TORCHIKKT_QUIET", "0")
    assert progress.enabled(Terminal()) and not progress.enabled(io.StringIO())
    progress.set_quiet(True)
    assert progress.quiet() and not progress.enabled(Terminal())
    progress.set_quiet(False)
    assert not progress.quiet()
    with progress.bar(3, "piped", file=io.StringIO()) as b:
        assert not b.active
        b.update(1, loss=0.5)  # counted, nothing drawn
    assert b.n == 1 and b.fields == {"loss": "0.5"}


def test_a_bar_shows_the_count_and_the_current_figures():
    out = Terminal()
    with progress.bar(4, "fit", unit="start", file=out) as b:
        assert b.active
        b.update(1, residual=1.25e-7)
        b.set(3, residual=2.5e-9)
    text = out.getvalue()
    assert "fit" in text and "3/4" in text and "residual=2.5e-09" in text


def test_track_counts_an_iterable():
    out = Terminal()
    assert list(progress.track([1, 2, 3], desc="items", file=out)) == [1, 2, 3]
    assert "3/3" in out.getvalue()


def test_reports_reach_watchers_only_inside_the_block():
    seen = []
    assert not progress.watched("x")
    progress.report("x", a=1)  # nobody watches: nothing happens
    with progress.watching("x", lambda **f: seen.append(f)):
        assert progress.watched("x")
        progress.report("x", a=2)
    progress.report("x", a=3)
    assert seen == [{"a": 2}] and not progress.watched("x")


def test_the_planner_reports_its_outer_iterations_to_a_planning_bar():
    from helpers import make_optimal_demos, point_problem, point_scenes  # noqa: F401

    from torchikkt.costs import SquaredFeatureCost
    from torchikkt.plan import plan

    problem = point_problem("eq")
    cost = SquaredFeatureCost(problem.features, problem.horizon, "shared")
    x0, y = point_scenes(3, 0)
    seen = []
    out = Terminal()
    with progress.planning("plan", file=out) as b:
        with progress.watching("plan.progress", lambda **f: seen.append(f)):
            res = plan(cost, problem, x0, y)
    assert seen and seen[-1]["done"] == seen[-1]["total"] == 3
    assert seen[-1]["violation"] == pytest.approx(float(res.violation.max()), abs=1e-12)
    assert b.n == 3 and "violation=" in out.getvalue()
    # a planning block inside another draws nothing of its own
    with progress.planning("outer", file=Terminal()):
        with progress.planning("inner", file=Terminal()) as inner:
            assert not inner.active


def test_fit_joint_draws_its_bar(monkeypatch, capsys):
    import torchikkt as ik
    from torchikkt.kkt import fit_joint

    monkeypatch.setattr(progress, "enabled", lambda file=None: True)
    feats = [ik.StateTarget("q", indices=[0], target=[1.0], times="all")]
    dyn = ik.DiscreteDynamics(
        lambda x, u, th: torch.stack([x[1], th[0] * u[0]]),
        state_dim=2,
        control_dim=1,
        dt=0.1,
        params=[1.0],
        param_names=["b"],
        learn=False,
    )
    problem = ik.Problem(6, 3, feats + [ik.Velocity()], equalities=[dyn])
    cost = ik.SquaredFeatureCost(problem.features, 6, "shared")
    cost.set_parameter_vector(torch.tensor([1.0, 0.1], dtype=torch.float64))
    x0 = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=torch.float64)
    x = plan(cost, problem, x0, torch.zeros(2, 0, dtype=torch.float64)).x
    learn = ik.DiscreteDynamics(
        lambda x, u, th: torch.stack([x[1], th[0] * u[0]]),
        state_dim=2,
        control_dim=1,
        dt=0.1,
        params=[1.5],
        param_names=["b"],
        learn=True,
    )
    problem2 = ik.Problem(6, 3, feats + [ik.Velocity()], equalities=[learn])
    cost2 = ik.SquaredFeatureCost(problem2.features, 6, "shared")
    fit_joint(cost2, problem2, x, starts=2, unidentifiable="ignore")
    err = capsys.readouterr().err
    assert "fit_joint" in err and "2/2" in err and "residual=" in err


def plan(*args, **kwargs):
    from torchikkt.plan import plan as real

    return real(*args, **kwargs)

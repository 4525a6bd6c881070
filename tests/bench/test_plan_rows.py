"""``torchikkt bench plan --rows PATTERN``: only the matching rows of a suite run."""

from __future__ import annotations

import json

import pytest

from torchikkt.bench import convex, fk_peers, plan_ipopt, plan_status
from torchikkt.cli import main
from torchikkt.errors import ConfigError


def test_labels_are_the_printed_problem_t_and_b_of_every_table():
    labels = plan_ipopt.row_labels("all")
    assert list(labels) == ["default", "fk", "convex", "precision", "infeasible", "batch"]
    assert labels["default"][0] == "arm7 T=50 B=1" and len(labels["default"]) == 6
    assert "fk_panda_wide T=30 B=64" in labels["fk"] and len(labels["fk"]) == 18
    assert labels["convex"] == ["arm7 T=50", "arm7 T=200", "arm7 T=1000"]
    assert labels["batch"] == ["arm7 T=50 B=64", "arm7 T=50 B=1024"]
    # --suite infeasible prints two tables: the time to report and the batch
    assert list(plan_ipopt.row_labels("infeasible")) == ["infeasible", "batch"]


@pytest.fixture
def calls(monkeypatch):
    """Each table's function replaced by one that records the rows it was asked for."""
    seen: dict[str, object] = {}

    def fake(name, key):
        def run(progress=None, **kw):
            seen[name] = tuple(kw[key])
            return []

        return run

    monkeypatch.setattr(plan_ipopt, "bench_plan_ipopt", fake("default", "problems"))
    monkeypatch.setattr(fk_peers, "bench_fk", fake("fk", "rows"))
    monkeypatch.setattr(convex, "bench_convex", fake("convex", "horizons"))
    monkeypatch.setattr(plan_status, "bench_precision", fake("precision", "problems"))
    monkeypatch.setattr(plan_status, "bench_infeasible", fake("infeasible", "problems"))
    monkeypatch.setattr(plan_status, "bench_batch_with_infeasible", fake("batch", "batches"))
    return seen


def test_only_the_matching_rows_of_each_table_run(calls, capsys):
    plan_ipopt._suite_rows("all", r"arm7 T=50\b")
    assert calls == {
        "default": (("arm7", 50, 1), ("arm7", 50, 64)),
        "convex": (50,),
        "precision": (("arm7", 50, 4),),
        "batch": (64, 1024),
    }
    out = capsys.readouterr().out
    assert "planner vs CasADi" in out and "drawn FK scenes" not in out  # no empty tables
    calls.clear()
    plan_ipopt._suite_rows("fk", "iiwa7.*B=1$")
    assert calls == {"fk": (("iiwa7", "wide", 20, 1), ("iiwa7", "narrow", 20, 1))}
    calls.clear()
    plan_ipopt._suite_rows("default")  # no pattern: every row
    assert calls == {"default": plan_ipopt.PROBLEMS}


def test_the_batch_table_plans_the_same_scenes_whichever_rows_run(monkeypatch):
    drawn = []

    def arm(horizon, n, batch, seed):
        drawn.append(batch)
        raise StopIteration  # the draw is all this test needs

    monkeypatch.setattr(plan_status, "arm_problem", arm)
    with pytest.raises(StopIteration):
        plan_status.bench_batch_with_infeasible((64,))
    assert drawn == [1024]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--rows", "nothing"], "matches no row of --suite default; its rows: arm7 T=50 B=1"),
        (["--rows", "("], "not a regular expression"),
        (["--rows", "arm7", "--seeds", "2"], "--rows picks rows of a --suite"),
        (["--rows", "arm7", "--device", "cpu"], "--rows picks rows of a --suite"),
        (["--suite", "fk", "--rows", "arm7"], "matches no row of --suite fk"),
    ],
)
def test_bad_rows_are_refused_before_any_work(argv, needle, calls, capsys):
    assert main(["bench", "plan", *argv]) == 2
    assert needle in capsys.readouterr().err
    assert calls == {}


def test_run_cli_checks_the_pattern_itself(calls):
    with pytest.raises(ConfigError, match="matches no row of --suite convex"):
        plan_ipopt.run_cli(suite="convex", rows="B=1")
    assert calls == {}


def test_rows_applies_to_bench_plan_only(capsys):
    assert main(["bench", "fit", "--rows", "x"]) == 2
    assert "--rows applies to benchmarks that take rows (plan)" in capsys.readouterr().err


def test_one_row_runs_end_to_end(tmp_path, capsys):
    pytest.importorskip("casadi")
    out = tmp_path / "rows.json"
    assert main(["bench", "plan", "--rows", "^arm7 T=50 B=1$", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [(r["problem"], r["T"], r["B"]) for r in rows] == [("arm7", 50, 1)]
    assert rows[0]["ours_s"] > 0 and rows[0]["ipopt_s"] > 0

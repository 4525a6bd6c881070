"""``report.json`` after ``torchikkt plan``: the ``plans`` key is filled, no key dropped."""

from __future__ import annotations

from pathlib import Path

from torchikkt.cli import main
from torchikkt.report import REPORT_KEYS, read_report

ROOT = Path(__file__).resolve().parents[1]


def test_plan_fills_the_fits_report(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHIKKT_QUIET", "0")  # --quiet sets it: restored after the test
    recipe = str(ROOT / "recipes" / "point2d.yaml")
    out = tmp_path / "run"
    assert main(["fit", "--config", recipe, "--output", str(out), "--quiet"]) == 0
    assert read_report(out / "report.json")["plans"] is None  # no plan yet
    assert main(["plan", "--config", recipe, "--output", str(out), "--quiet"]) == 0
    rep = read_report(out / "report.json")
    assert tuple(rep) == REPORT_KEYS  # the same keys, in order
    plans = rep["plans"]
    assert plans["on"] == "scenes" and plans["rmse"] is None
    assert plans["status"] and all(s == "converged" for s in plans["status"])
    assert plans["messages"] == [""] * len(plans["status"])  # said only when needed
    assert Path(rep["files"]["plan_report"]) == out / "plan.json"
    assert rep["truth_rel_error"] < 1e-6  # the fit's facts stay


def test_the_messages_of_an_infeasible_plan_reach_the_report(tmp_path):
    """``plans.messages``: the conflicting constraints of an infeasible scene, as
    ``plan.json``'s ``message`` says them."""
    import json

    text = (ROOT / "recipes" / "point2d.yaml").read_text()
    text = text.replace("data/point2d/demos.npz", str(ROOT / "data" / "point2d" / "demos.npz"))
    out = tmp_path / "run"
    fitted = tmp_path / "point2d.yaml"
    fitted.write_text(text)
    assert main(["fit", "--config", str(fitted), "--output", str(out), "--no-plots"]) == 0
    # the same recipe (its name, so the fit's report is the one filled) with a pin of the
    # height far below the line that it must stay above at step 5: no plan is feasible
    pinned = tmp_path / "pinned" / "point2d.yaml"
    pinned.parent.mkdir()
    pin = "    - {type: state_target, name: pin, indices: [1], target: [-5.0], times: [5]}\n"
    pinned.write_text(text.replace("  inequalities:\n", pin + "  inequalities:\n"))
    assert main(["plan", "--config", str(pinned), "--output", str(out), "--no-plots"]) == 0
    plan = json.loads((out / "plan.json").read_text())
    plans = read_report(out / "report.json")["plans"]
    assert plans["status"] == [s["status"] for s in plan["scenes"]]
    assert set(plans["status"]) == {"infeasible"}
    assert plans["messages"] == [s["message"] for s in plan["scenes"]]
    assert all("pin" in m and "above_line" in m for m in plans["messages"])

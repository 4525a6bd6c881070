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
    assert Path(rep["files"]["plan_report"]) == out / "plan.json"
    assert rep["truth_rel_error"] < 1e-6  # the fit's facts stay

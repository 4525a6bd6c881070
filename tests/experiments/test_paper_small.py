"""Quick versions of the paper-reproduction experiments (Sec. 6.1-6.3) run and meet thresholds."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import load_json, restore_threads  # noqa: F401  (fixture)

from torchikkt.errors import ConfigError
from torchikkt.experiments import noise, point2d, time_profile
from torchikkt.experiments.common import format_table, write_rows
from torchikkt.kkt import fit_gls, fit_linear

pytestmark = pytest.mark.usefixtures("restore_threads")


def test_point2d_quick(tmp_path):
    out = tmp_path / "p2d"
    rows = point2d.run(json_path=str(out / "rows.json"), out_dir=str(out), quick=True)
    by = {(r["setting"], r["method"]): r for r in rows}
    assert set(by) == {
        (s, m)
        for s in point2d.SETTINGS
        for m in ("IKKT (feature)", "IKKT (rich features)", "IKKT (kernel)", "CIOC")
    }
    for setting in point2d.SETTINGS:
        ikkt, cioc = by[setting, "IKKT (feature)"], by[setting, "CIOC"]
        kernel = by[setting, "IKKT (kernel)"]
        # constraints hold to machine precision for both IKKT variants, not for CIOC
        for r in (ikkt, kernel):
            assert r["violation_train"] <= 1e-12 and r["violation_test"] <= 1e-12
        assert cioc["violation_test"] > 1e3 * ikkt["violation_test"]
        # IKKT generalizes better than CIOC (the paper's finding) and than the kernel
        assert ikkt["error_test"] < cioc["error_test"]
        assert ikkt["error_test"] < kernel["error_test"]
    # with the teacher inside the feature span the references are reproduced exactly
    exact = by["in-span", "IKKT (feature)"]
    assert exact["error_train"] <= 1e-8 and exact["error_test"] <= 1e-8
    assert exact["error_test"] < point2d.PAPER["IKKT (feature)"][1]
    # model mismatch: the anchors' convex hull holds the teacher's attractor, so the rich
    # features (spacing cross-validated on the training demos) get below the paper's 0.469
    rich = by["mismatch", "IKKT (rich features)"]
    assert rich["error_test"] < point2d.PAPER["IKKT (feature)"][1]
    assert rich["error_test"] < 0.5 * by["mismatch", "IKKT (feature)"]["error_test"]
    assert rich["violation_test"] <= 1e-12 and rich["hyper"] in point2d.RICH_SPACINGS
    saved = load_json(out / "rows.json")
    assert len(saved) == len(rows)
    for key in ("method", "error_train", "error_test", "violation_train", "violation_test"):
        assert all(key in r for r in saved)
    assert (out / "point2d_in-span.png").stat().st_size > 0
    assert (out / "point2d_mismatch.png").stat().st_size > 0


def test_time_profile_quick(tmp_path, capsys):
    out = tmp_path / "tp"
    rows = time_profile.run(json_path=str(out / "rows.json"), out_dir=str(out), quick=True)
    # progress as it goes: the stages are printed before the table
    text = capsys.readouterr().out
    marks = ["planning the 3 ground-truth demos", "demos planned in", "fitting the direct map"]
    marks += ["direct: profile error", "fitting the gaussian map", "Sec. 6.2 (Fig. 6)"]
    where = [text.find(m) for m in marks]
    assert -1 not in where and where == sorted(where), text
    by = {r["map"]: r for r in rows}
    assert set(by) == {"direct", "rbf", "gaussian"}
    assert [by[m]["params"] for m in ("direct", "rbf", "gaussian")] == [50, 30, 3]
    direct = by["direct"]
    assert direct["window_found"] and direct["window"] == [25, 30]
    assert direct["profile_error"] <= 1e-6
    for r in rows:
        assert r["window_found"], r
    assert 25.0 <= by["gaussian"]["mean"] <= 30.0
    saved = load_json(out / "rows.json")
    for key in ("map", "params", "profile_error", "window_found"):
        assert all(key in r for r in saved)
    assert (out / "time_profile.png").stat().st_size > 0


def test_noise_quick(tmp_path):
    out = tmp_path / "nz"
    rows = noise.run(
        json_path=str(out / "rows.json"),
        out_dir=str(out),
        quick=True,
        tasks=("time-profile", "contact-reach"),
    )
    by = {(r["task"], r["variant"], r["sigma"]): r for r in rows}
    tp = "time-profile"
    assert by[tp, "ikkt", 0.0]["param_error"] <= 1e-6 and by[tp, "ikkt", 0.0]["success_rate"] == 1
    assert by[tp, "gls", 0.0]["param_error"] <= 1e-6
    # the paper's estimator degrades with noise; the Newton-step residual degrades much less
    assert by[tp, "ikkt", 2e-5]["param_error"] > 0.3
    assert by[tp, "gls", 2e-5]["param_error"] < 0.25 * by[tp, "ikkt", 2e-5]["param_error"]
    assert by[tp, "gls", 2e-5]["trajectory_error"] < 0.01 * by[tp, "ikkt", 2e-5]["trajectory_error"]
    assert by[tp, "gls", 2e-5]["success_rate"] == 1.0
    # with the plane contact: both noise-robust fits beat IKKT by an order of magnitude, read
    # the noise level off the data, and their plans keep the contact
    ikkt, gls, cor = (by["contact-reach", v, 1e-5] for v in ("ikkt", "gls", "corrected"))
    assert ikkt["param_error"] > 0.1
    assert gls["param_error"] < 0.1 * ikkt["param_error"]
    assert cor["param_error"] < 0.1 * ikkt["param_error"]
    for r in (gls, cor):
        assert 0.7e-5 < r["noise_scale"] < 1.4e-5
        assert r["success_rate"] == 1.0 and r["violation"] <= noise.CONTACT_TOL
    saved = load_json(out / "rows.json")
    for key in ("task", "variant", "sigma", "param_error", "success_rate", "noise_scale"):
        assert all(key in r for r in saved)
    assert (out / "noise.png").stat().st_size > 0
    with pytest.raises(ConfigError, match="unknown noise task"):
        noise.run(tasks=("door-slam",))


def test_noise_box_slide_task_exact_demos():
    """The box-slide noise task's parametrization identifies the hidden weights on exact
    demos (shared transition weights), and its success criterion accepts the demos."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = noise.BoxSlideTask()
        cost = task.cost()
        fit_linear(cost, task.problem, task.x, task.y, nonneg=True)
        assert task.param_error(cost) <= 1e-6
        ok, viol = task.success(task.x)
        assert ok == [True] * 3 and viol <= 1e-9
        # the linearized ML estimate's error is first order in σ and not small here
        low, high = task.ml_param_error(1e-5), task.ml_param_error(1e-4)
        assert math.isclose(high, 10 * low, rel_tol=1e-9) and 0.05 < low < 1.0
        # uniform weights are far from the hidden ones
        cost.set_parameter_vector(cost.parameter_vector() * 0 + 1)
        assert task.param_error(cost) > 1.0
    finally:
        torch.set_num_threads(threads)


def test_noise_box_slide_quick(tmp_path):
    """One seed of noisy box-slide demos: the corrected demos beat the paper's estimator on
    the parameters, read σ off their misfit, and their plans slide the box to its targets."""
    out = tmp_path / "nzb"
    rows = noise.run(out_dir=str(out), quick=True, tasks=("box-slide",))
    sigma = noise.BOX_QUICK_SIGMA
    assert {(r["task"], r["sigma"], r["seeds"]) for r in rows} == {("box-slide", sigma, 1)}
    by = {r["variant"]: r for r in rows}
    assert set(by) == set(noise.VARIANTS)
    ikkt, cor = by["ikkt"], by["corrected"]
    assert ikkt["param_error"] > 1.0  # biased by the noise
    assert cor["param_error"] < 0.2 * ikkt["param_error"], (cor, ikkt)
    assert 0.7 * sigma < cor["noise_scale"] < 1.4 * sigma
    assert cor["success_rate"] == 1.0 and cor["violation"] <= 1e-9
    assert all(r["ml_param_error"] > 0 for r in rows)
    assert (out / "noise.png").stat().st_size > 0


def test_fit_gls_recovers_exact_weights():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        setup = time_profile.make_setup()
        cost = setup.cost("direct")
        res = fit_gls(cost, setup.problem, setup.x, setup.y)
        assert noise.param_error(cost, setup.truth) <= 1e-6
        assert math.isclose(float(res.weights.sum()), 1.0, rel_tol=1e-12)
        assert math.isnan(res.constraint_noise_scale)  # no constraints
    finally:
        torch.set_num_threads(threads)


def test_common_table_and_json(tmp_path):
    rows = [{"a": 1.23456789, "b": True, "c": None, "d": [1, 2.5]}, {"a": float("nan")}]
    text = format_table(rows, ["a", "b", "c", "d"], title="t")
    assert text.splitlines()[0] == "t"
    assert "1.235" in text and "yes" in text and "nan" in text
    path = write_rows(tmp_path / "x" / "rows.json", [{"v": torch.tensor([1.0]), "w": math.inf}])
    assert load_json(path) == [{"v": [1.0], "w": None}]
    assert write_rows(None, rows) is None

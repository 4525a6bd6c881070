"""The command line and recipe pipeline on the shipped point2d data."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import torchikkt
from torchikkt.cli import build_parser, main
from torchikkt.config import load_recipe, recipe_from_dict
from torchikkt.demos import DemoSet
from torchikkt.errors import ConfigError, SchemaError
from torchikkt.pipeline import build_cost, build_problem, load_cost, run_fit, truth_weights
from torchikkt.report import REPORT_KEYS, REPORT_VERSION, new_report, read_report

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "point2d.yaml"


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("point2d")
    run = run_fit(load_recipe(RECIPE), out)
    return run, out


def test_fit_recovers_hidden_weights_of_shipped_demos(fitted):
    run, out = fitted
    assert run.report["truth_rel_error"] <= 1e-6
    assert run.result.status.startswith("optimal")
    assert "velocity" not in run.result.relevant_features  # hidden weight 0
    assert {"acceleration", "goal", "via"} <= set(run.result.relevant_features)
    report = read_report(out / "report.json")
    assert report["truth_rel_error"] == pytest.approx(run.report["truth_rel_error"])
    assert (out / "weights.png").stat().st_size > 1000
    # the one report layout: every key, in order, with the schema version
    assert tuple(report) == REPORT_KEYS and report["schema_version"] == REPORT_VERSION
    assert report["front_end"] == "exact" and report["cost"] == "SquaredFeatureCost"
    assert report["demos"] == {"D": 3, "T": 20, "n": 2, "p": 5}
    assert report["fit"]["status"] == run.result.status and report["training"] is None
    assert report["kkt_loss"]["train"] == pytest.approx(run.result.loss / 3)
    assert set(report["files"]) == {"cost", "report", "plot", "viewer"}  # the 2-D plot page
    assert sum(sum(w) for w in report["feature_weights"].values()) == pytest.approx(1.0)


def test_report_readers_check_the_schema(tmp_path):
    bad = tmp_path / "r.json"
    bad.write_text(json.dumps({"schema": "other"}))
    with pytest.raises(SchemaError, match="not a torchikkt report"):
        read_report(bad)
    bad.write_text(json.dumps(new_report("exact", "x", "C", {}, params=1) | {"schema_version": 99}))
    with pytest.raises(SchemaError, match="newer"):
        read_report(bad)
    with pytest.raises(SchemaError, match="not in the schema"):
        new_report("exact", "x", "C", {}, extra=1)


def test_saved_cost_round_trips(fitted):
    run, out = fitted
    recipe = load_recipe(RECIPE)
    demos = DemoSet.load(ROOT / "data" / "point2d" / "demos.npz")
    problem = build_problem(recipe, demos.T, demos.n, demos.p)
    cost = load_cost(out / "cost.npz", build_cost(recipe, problem))
    torch.testing.assert_close(cost.slot_weights().detach(), run.result.weights)


def test_shipped_demos_are_what_make_demos_plans(tmp_path):
    path = tmp_path / "demos.npz"
    assert main(["make-demos", "--config", str(RECIPE), "--output", str(path)]) == 0
    new = DemoSet.load(path)
    old = DemoSet.load(ROOT / "data" / "point2d" / "demos.npz")
    assert new.names == old.names
    torch.testing.assert_close(new.x, old.x, atol=1e-9, rtol=0)


def test_plan_command_writes_trajectories_and_report(fitted, tmp_path, capsys):
    _, out = fitted
    rc = main(
        [
            "plan",
            "--config",
            str(RECIPE),
            "--cost",
            str(out / "cost.npz"),
            "--output",
            str(tmp_path),
        ]
    )
    assert rc == 0
    report = json.loads((tmp_path / "plan.json").read_text())
    assert [s["status"] for s in report["scenes"]] == ["converged"] * 4
    assert [s["message"] for s in report["scenes"]] == [""] * 4  # said only when needed
    assert max(s["violation"] for s in report["scenes"]) <= 1e-10
    with np.load(tmp_path / "plan.npz") as data:
        assert data["x"].shape == (4, 21, 2)
        assert data["lambda/above_line"].min() >= 0.0
    assert "converged" in capsys.readouterr().out


def test_no_plots_draws_no_figures_and_plans_the_same(fitted, tmp_path):
    """``--no-plots`` (and the recipe key ``plots: false``) leaves the PNG figures out of the
    folder and out of the reports' ``files``; the plans are those of a run with figures."""
    _, out = fitted
    plan = ["plan", "--config", str(RECIPE), "--cost", str(out / "cost.npz")]
    assert main([*plan, "--output", str(tmp_path / "with")]) == 0
    assert main([*plan, "--output", str(tmp_path / "without"), "--no-plots"]) == 0
    assert (tmp_path / "with" / "plan.png").is_file()
    assert not list((tmp_path / "without").glob("*.png"))
    files = json.loads((tmp_path / "without" / "plan.json").read_text())["files"]
    assert set(files) == {"trajectories", "report", "viewer"}
    with (
        np.load(tmp_path / "with" / "plan.npz") as a,
        np.load(tmp_path / "without" / "plan.npz") as b,
    ):
        np.testing.assert_array_equal(a["x"], b["x"])
    # the recipe key does the same, for the fit too
    text = RECIPE.read_text().replace(
        "data/point2d/demos.npz", str(ROOT / "data/point2d/demos.npz")
    )
    recipe = tmp_path / "r.yaml"
    recipe.write_text(text + "plots: false\n")
    assert main(["fit", "--config", str(recipe), "--output", str(tmp_path / "fit")]) == 0
    report = read_report(tmp_path / "fit" / "report.json")
    assert "plot" not in report["files"] and not list((tmp_path / "fit").glob("*.png"))
    assert main(["plan", "--config", str(recipe), "--output", str(tmp_path / "fit")]) == 0
    assert not list((tmp_path / "fit").glob("*.png"))
    # and --no-plots on the fit
    assert (
        main(["fit", "--config", str(RECIPE), "--output", str(tmp_path / "f2"), "--no-plots"]) == 0
    )
    assert not (tmp_path / "f2" / "weights.png").exists()


def test_plan_with_learned_cost_matches_plan_with_truth(fitted):
    """The learned weights are the hidden ones up to scale, so they plan the same motions."""
    from torchikkt.pipeline import scene_tensors, truth_cost
    from torchikkt.plan import plan

    run, out = fitted
    recipe = load_recipe(RECIPE)
    problem = build_problem(recipe, 20, 2, 5)
    x0, y = scene_tensors(recipe, 2)
    learned = load_cost(out / "cost.npz", build_cost(recipe, problem))
    a = plan(learned, problem, x0, y).x
    b = plan(truth_cost(recipe, problem), problem, x0, y).x
    torch.testing.assert_close(a, b, atol=1e-7, rtol=0)


def test_fit_reports_identifiability(fitted, tmp_path, capsys):
    # the shipped recipe asks for it, and every weight is determined
    run, _ = fitted
    assert run.report["identifiability"]["identifiable"] is True
    # a copy of the goal feature (shared weights) leaves one direction free
    text = RECIPE.read_text().replace(
        "    - {type: final_state, name: goal, y_slice: [0, 2]}\n",
        "    - {type: final_state, name: goal, y_slice: [0, 2]}\n"
        "    - {type: final_state, name: goal2, y_slice: [0, 2]}\n",
    )
    text = text.replace("data/point2d/demos.npz", str(ROOT / "data" / "point2d" / "demos.npz"))
    assert "goal2" in text
    import yaml

    data = yaml.safe_load(text)
    data.pop("truth", None)  # the truth names the recipe's own features only
    cfg = tmp_path / "dup.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["fit", "--config", str(cfg), "--output", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "1 weight direction(s) left free" in out and "goal2 (1)" in out
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["identifiability"]["nullity"] == 1
    assert report["identifiability"]["free_features"] == {"goal": 1, "goal2": 1}


def test_unknown_recipe_key_is_an_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(RECIPE.read_text() + "\nfitt: {}\n")
    assert main(["fit", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "unknown keys ['fitt']" in err


@pytest.mark.parametrize(
    "patch, match",
    [
        ({"fit": {"tol": 1e-6, "nonnegg": True}}, r"fit: unknown keys \['nonnegg'\]"),
        ({"problem": {"features": [{"type": "accel"}]}}, "unknown term type 'accel'"),
        ({"problem": {"features": [{"type": "velocity", "idx": [0]}]}}, r"unknown keys \['idx'\]"),
        ({"weights": {"default": "rbff"}}, "unknown weight map 'rbff'"),
        ({"truth": {"nope": 1.0}}, "unknown features"),
    ],
)
def test_recipe_errors_name_the_problem(patch, match):
    import yaml

    data = yaml.safe_load(RECIPE.read_text())
    data.update(patch)
    with pytest.raises(ConfigError, match=match):
        recipe = recipe_from_dict(data, str(RECIPE))
        problem = build_problem(recipe, 20, 2, 5)
        build_cost(recipe, problem)
        truth_weights(recipe, problem)


def test_demos_violating_contact_are_rejected(tmp_path, capsys):
    demos = DemoSet.load(ROOT / "data" / "point2d" / "demos.npz")
    x = demos.x.clone()
    x[1, 13, 1] += 0.01
    DemoSet(x=x, y=demos.y, names=demos.names).save(tmp_path / "demos.npz")
    text = RECIPE.read_text().replace("data/point2d/demos.npz", str(tmp_path / "demos.npz"))
    cfg = tmp_path / "r.yaml"
    cfg.write_text(text)
    assert main(["fit", "--config", str(cfg), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "demo 1 (mid)" in err and "'contact'" in err and "step 13" in err
    assert not (tmp_path / "out" / "cost.npz").exists()


def test_missing_recipe_file(capsys):
    assert main(["fit", "--config", "no/such.yaml"]) == 2
    assert "no recipe file" in capsys.readouterr().err


def test_bench_fit_rows_have_the_contract_keys(tmp_path):
    from torchikkt.bench.fit import bench_fit

    rows = bench_fit([{"features": 3, "T": 10, "n": 3, "extra": 0}])
    assert set(rows[0]) >= {"params", "demos", "T", "n", "seconds", "peak_mb"}
    assert rows[0]["params"] == 30 and rows[0]["seconds"] > 0


def _flags(parser, where="torchikkt"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _flags(sub, f"{where} {name}")
        else:
            yield where, action


def test_every_argument_has_help_text():
    missing = [
        f"{where} {'/'.join(a.option_strings) or a.dest}"
        for where, a in _flags(build_parser())
        if not a.help
    ]
    assert not missing, missing


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"torchikkt {torchikkt.__version__}\n"
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert f'version = "{torchikkt.__version__}"' in pyproject

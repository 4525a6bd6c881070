"""The Lightning front end from the command line: ``torchikkt train``, the path rule, a
``robot:`` section, and a run without LightningCLI's argv warning or Lightning's adverts."""

from __future__ import annotations

import logging
import shutil
import sys
import warnings
from pathlib import Path

import yaml

from torchikkt import progress
from torchikkt.cli import main
from torchikkt.report import read_report

ROOT = Path(__file__).resolve().parents[2]


def test_train_runs_a_copied_lightning_recipe_from_another_folder(
    tmp_path, monkeypatch, capsys, caplog
):
    monkeypatch.chdir(tmp_path)
    assert main(["recipes", "copy", "linear_lightning_reach2d", "copied"]) == 0
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    argv = ["train", "--config", "../copied/linear_lightning_reach2d.yaml", "--output", "run"]
    monkeypatch.setattr(sys, "argv", ["torchikkt", *argv])  # as the console script has it
    monkeypatch.setenv("TORCHIKKT_QUIET", "0")  # restored after the test
    caplog.set_level(logging.INFO)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main([*argv, "--quiet"]) == 0
    assert progress.quiet()  # --quiet anywhere on the line
    assert not [w for w in seen if "args parameter" in str(w.message)]
    printed = capsys.readouterr()
    for text in (printed.out, printed.err, caplog.text):
        assert "Tip:" not in text and "litlogger" not in text
    report = read_report(Path("run") / "report.json")
    assert report["truth_rel_error"] < 1e-8
    assert sys.argv == ["torchikkt", *argv]  # restored


def test_train_points_exact_recipes_to_fit(tmp_path, capsys):
    assert main(["train", "--config", str(ROOT / "recipes" / "point2d.yaml")]) == 2
    err = capsys.readouterr().err
    assert "exact-fit recipe" in err and "torchikkt fit --config" in err


def test_lightning_demos_missing_in_both_places(tmp_path, monkeypatch, capsys):
    recipe = tmp_path / "r" / "lin.yaml"
    recipe.parent.mkdir()
    shutil.copyfile(ROOT / "recipes" / "linear_lightning_reach2d.yaml", recipe)
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "--config", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert "neither data/reach2d/demos.npz nor" in err
    assert str(tmp_path / "r" / "data" / "reach2d" / "demos.npz") in err
    # the hint writes where the run looks first
    assert "--out data/reach2d/demos.npz" in err


def test_lightning_recipe_with_a_robot_section(tmp_path, monkeypatch):
    exact = yaml.safe_load((ROOT / "recipes" / "reach_touch.yaml").read_text())
    recipe = {
        "model": {
            "class_path": "torchikkt.train.LinearCostModule",
            "init_args": {
                "problem": exact["problem"],
                "robot": exact["robot"],
                "weights": exact["weights"],
                "truth": exact["truth"],
                "nonneg": True,
                "tol": 1e-9,
                "evaluate_plans": False,
                "plots": False,
            },
        },
        "data": {"demos": "data/reach_touch/demos.npz"},
        "trainer": {"max_epochs": 1},
    }
    folder = tmp_path / "r"
    (folder / "data" / "reach_touch").mkdir(parents=True)
    shutil.copyfile(
        ROOT / "data" / "reach_touch" / "demos.npz", folder / "data/reach_touch/demos.npz"
    )
    (folder / "robot_lightning.yaml").write_text(yaml.safe_dump(recipe))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TORCHIKKT_QUIET", "0")
    argv = ["fit", "--config", "r/robot_lightning.yaml", "--output", "out", "--quiet"]
    assert main(argv) == 0
    report = read_report(tmp_path / "out" / "report.json")
    assert report["truth_rel_error"] < 1e-8  # the exact front end gets 5e-11

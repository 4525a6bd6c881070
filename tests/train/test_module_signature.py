"""The Lightning modules take their parent's keywords through ``**kwargs`` and their fit
options as one :class:`~torchikkt.kkt.FitOptions`; LightningCLI (jsonargparse) reads the
parent's signature, so a recipe may set every one of them and a typo is still an error."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest
import yaml
from jsonargparse import ArgumentParser

from torchikkt.cli import main
from torchikkt.kkt import FitOptions
from torchikkt.report import read_report
from torchikkt.train import KKTModule, LinearCostModule, NeuralCostModule

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cls", [LinearCostModule, NeuralCostModule])
def test_lightning_reads_the_parent_keywords_through_kwargs(cls):
    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(cls, "model")
    defaults = parser.get_defaults().model
    parent = inspect.signature(KKTModule.__init__).parameters
    for name, param in parent.items():
        if name != "self":
            assert getattr(defaults, name) == param.default, name
    cfg = parser.parse_args(
        ["--model.problem_file=recipes/point2d.yaml", "--model.lr=0.5", "--model.tol=1e-7"]
    )
    module = parser.instantiate(cfg).model
    assert (module.lr, module.tol) == (0.5, 1e-7)
    assert module.hparams["lr"] == 0.5  # saved for checkpoints, as before
    with pytest.raises(Exception, match="lrr"):
        parser.parse_args(["--model.problem_file=recipes/point2d.yaml", "--model.lrr=0.5"])


def test_linear_module_fit_options_and_flat_keys():
    module = LinearCostModule(
        problem_file="recipes/point2d.yaml",
        fit_options=FitOptions(eps=1e-11, method="projected", tol=1e-3),
        sparsity="l2",
        tol=1e-7,
    )
    opts = module.fit_options
    # the flat key and the module's tol win; the rest comes from fit_options
    assert (opts.eps, opts.method, opts.sparsity, opts.tol) == (1e-11, "projected", "l2", 1e-7)
    assert LinearCostModule(problem_file="recipes/point2d.yaml").fit_options == FitOptions()


def test_torchikkt_train_takes_parent_keywords_and_fit_options(tmp_path, monkeypatch, capsys):
    recipe = yaml.safe_load((ROOT / "recipes" / "linear_lightning_reach2d.yaml").read_text())
    args = recipe["model"]["init_args"]
    args.update(lr=0.5, plots=False, fit_options={"eps": 1e-11}, method="projected")
    args["nonneg"] = False  # method="projected" takes no nonneg
    recipe["data"]["demos"] = str(ROOT / recipe["data"]["demos"])
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--config", str(path), "--output", "run", "--quiet"]) == 0
    report = read_report(Path("run") / "report.json")
    assert report["truth_rel_error"] < 1e-8
    again = LinearCostModule.load_trained(Path("run") / "checkpoints" / "last.ckpt")
    assert again.fit_options == FitOptions(eps=1e-11, method="projected")
    assert again.lr == 0.5
    args["lrr"] = 1.0
    path.write_text(yaml.safe_dump(recipe))
    assert main(["train", "--config", str(path), "--output", "run2", "--quiet"]) != 0
    assert "lrr" in capsys.readouterr().err

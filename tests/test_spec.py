"""One spec layer for both front ends: a problem section, weight spec, fit section and truth
mean the same in a torchikkt recipe and in a Lightning module, and the evaluation at the end
of training is a Lightning callback."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from helpers import assert_close

from torchikkt import config
from torchikkt.config import FitSection, ProblemSection, load_recipe
from torchikkt.demos import DemoSet
from torchikkt.errors import ConfigError
from torchikkt.pipeline import build_cost, build_problem, truth_weights
from torchikkt.report import REPORT_KEYS

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "point2d.yaml"
REACH = ROOT / "data" / "reach2d" / "demos.npz"


def test_lightning_module_builds_what_the_recipe_builds():
    from torchikkt.train import LinearCostModule

    recipe = load_recipe(RECIPE)
    demos = DemoSet.load(ROOT / "data/point2d/demos.npz").to(torch.float64)
    module = LinearCostModule(
        problem=recipe.problem, weights=recipe.weights, truth=recipe.truth, nonneg=True
    )
    assert isinstance(module.spec, ProblemSection)
    a = build_problem(recipe, demos.T, demos.n, demos.p)
    b = module.build_problem(demos)
    assert [repr(t) for t in a.terms] == [repr(t) for t in b.terms]
    ca, cb = build_cost(recipe, a), module.build_cost(b, demos)
    assert list(ca.state_dict()) == list(cb.state_dict())
    assert ca.num_slots == cb.num_slots
    # the truth error is the same function on both sides
    module.problem, module.cost = b, cb
    count = cb.parameter_vector().numel()
    cb.set_parameter_vector(torch.linspace(0.5, 2.0, count, dtype=torch.float64))
    with torch.no_grad():
        slots = cb.slot_weights()
    err = config.truth_rel_error(slots, recipe.truth, a)
    assert err is not None and err > 0.1
    assert module.truth_error() == err
    assert config.truth_rel_error(slots, None, a) is None


def test_problem_file_is_read_as_a_recipe_section(tmp_path):
    from torchikkt.train import KernelCostModule

    module = KernelCostModule(problem_file=str(RECIPE))
    assert module.spec == load_recipe(RECIPE).problem
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"problem": {"features": [], "constraints": []}}))
    with pytest.raises(ConfigError, match=r"unknown keys \['constraints'\]"):
        KernelCostModule(problem_file=str(bad))
    with pytest.raises(ConfigError, match="unknown keys"):
        KernelCostModule(problem={"features": [], "extra": 1})


def test_truth_checks_are_shared(tmp_path):
    from torchikkt.train import LinearCostModule

    recipe = load_recipe(RECIPE)
    demos = DemoSet.load(ROOT / "data/point2d/demos.npz").to(torch.float64)
    problem = build_problem(recipe, demos.T, demos.n, demos.p)
    with pytest.raises(ConfigError, match="unknown features"):
        truth_weights(recipe.__class__(**{**recipe.__dict__, "truth": {"nope": 1.0}}), problem)
    module = LinearCostModule(problem=recipe.problem, truth={"via": [1.0, 2.0]})
    with pytest.raises(ConfigError, match=r"model.truth for 'via' has 2 values"):
        module.build_cost(module.build_problem(demos), demos)


def test_fit_options_of_a_fit_section():
    sec = FitSection(tol=1e-7, nonneg=True, method="projected", restarts=3)
    linear = config.fit_options(sec, linear=True)
    assert linear["method"] == "projected" and linear["tol"] == 1e-7 and "restarts" not in linear
    nonlinear = config.fit_options(sec, linear=False)
    assert nonlinear == {"tol": 1e-7, "nonneg": True, "relevance": 1e-6, "restarts": 3}


def test_problem_horizon_is_checked_on_both_sides():
    sec = ProblemSection(features=[{"type": "velocity"}], horizon=7)
    with pytest.raises(ConfigError, match="horizon is 7 but the demos have T=20"):
        config.build_problem(sec, 20, 2, 0, "model.problem")
    problem = config.build_problem(ProblemSection(), 20, 2, 0)
    assert problem.features == [] and not problem.has_constraints


def test_evaluation_callback_writes_the_report(tmp_path, capsys):
    """A Trainer with the callback: report.json in the logger's folder, nothing printed
    with echo=False, the module keeps the report."""
    import lightning.pytorch as pl
    from lightning.pytorch.loggers import CSVLogger

    from torchikkt.train import DemoDataModule, EvaluationCallback, LinearCostModule

    module = LinearCostModule(
        problem={
            "features": [{"type": "acceleration"}, {"type": "velocity"}],
            "equalities": [{"type": "final_state", "name": "goal", "y_slice": [0, 2]}],
        },
        weights="shared",
        evaluate_plans=False,
        plots=False,
    )
    trainer = pl.Trainer(
        max_epochs=1,
        logger=CSVLogger(tmp_path, name="cb"),
        callbacks=[EvaluationCallback(echo=False)],
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
        accelerator="cpu",
    )
    trainer.fit(module, DemoDataModule(str(REACH), val_demos=2))
    rep = module.last_report
    assert rep is not None and tuple(rep) == REPORT_KEYS
    assert Path(rep["files"]["report"]) == tmp_path / "cb" / "version_0" / "report.json"
    assert rep["training"]["global_step"] == 1 and rep["training"]["checkpoint"] is None
    assert "training step" not in capsys.readouterr().out
    assert_close(sum(sum(w) for w in rep["feature_weights"].values()), 1.0)

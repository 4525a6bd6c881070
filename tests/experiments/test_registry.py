"""The experiment registry of ``torchikkt reproduce`` and the library's feature design."""

from __future__ import annotations

import pytest
import torch

from torchikkt import Acceleration, FinalState, Problem, SquaredFeatureCost, StateTarget
from torchikkt.cli import main
from torchikkt.errors import ConfigError
from torchikkt.experiments import registry
from torchikkt.kkt import design_cost, slot_weights, weight_errors


def test_every_reproduce_module_registers_its_experiment():
    known = registry.experiments()
    assert set(known) == {
        "point2d",
        "time-profile",
        "noise",
        "box-slide",
        "door",
        "drawer",
        "lasa",
        "pdp-arm",
        "transfer",
    }
    assert known["door"].module == "torchikkt.experiments.door"
    assert known["lasa"].options == ("shapes", "seeds", "cost")
    with pytest.raises(ConfigError, match="unknown experiment 'nope'; known: box-slide"):
        registry.get_experiment("nope")


def test_cli_runs_a_registered_experiment(monkeypatch, tmp_path, capsys):
    calls = []

    def run(json_path=None, out_dir="x", quick=False, shapes=None):
        calls.append((json_path, out_dir, quick, shapes))
        return []

    registry.experiments()
    monkeypatch.setitem(
        registry.EXPERIMENTS, "fake", registry.Experiment("fake", "a test", run, ("shapes",))
    )
    out = str(tmp_path / "out")
    assert main(["reproduce", "fake", "--quick", "--output", out, "--shapes", "A", "B"]) == 0
    assert calls == [(None, out, True, ["A", "B"])]
    assert main(["reproduce", "list"]) == 0
    assert "fake           a test" in capsys.readouterr().out
    assert main(["reproduce", "door", "--shapes", "A"]) == 2
    assert "--shapes applies to experiments that take shapes" in capsys.readouterr().err
    assert main(["reproduce", "fake", "--seeds", "0", "1"]) == 2
    assert "--seeds applies to experiments that take seeds (lasa)" in capsys.readouterr().err
    seeded = []

    def run_seeded(json_path=None, out_dir="x", quick=False, shapes=None, seeds=None):
        seeded.append((shapes, seeds))
        return []

    monkeypatch.setitem(
        registry.EXPERIMENTS,
        "fake2",
        registry.Experiment("fake2", "seeded", run_seeded, ("shapes", "seeds")),
    )
    assert (
        main(["reproduce", "fake2", "--output", out, "--shapes", "all", "--seeds", "3", "5"]) == 0
    )
    assert seeded == [(["all"], [3, 5])]
    assert known_options("noise") == ("tasks",)
    assert main(["reproduce", "door", "--tasks", "box-slide"]) == 2
    assert "--tasks applies to experiments that take tasks" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="registered twice"):
        registry.register_experiment("door", "again")(run)


def known_options(name: str) -> tuple[str, ...]:
    return registry.experiments()[name].options


def test_design_cost_drops_the_weights_the_demos_cannot_inform():
    """A feature at T, where an equality holds the final state, is inert; a feature equal on
    every demo is a constraint candidate; the rest are kept."""
    T = 6
    x = torch.zeros(3, T + 1, 2, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    x[:, 1:] = torch.randn(3, T, 2, generator=gen, dtype=torch.float64)
    x[:, 3, 0] = 0.5  # every demo passes x0 = 0.5 at t = 3
    y = x[:, -1].clone()
    feats = [
        Acceleration(from_rest=True),
        StateTarget("pass", indices=[0], target=[0.5], times=[2, 3]),
        FinalState("goal", target=[5.0, 5.0]),  # x_T is held by "reach": inert
    ]
    problem = Problem(T, 2, feats, [FinalState("reach", target=(0, 2))], scene_dim=2)
    design = design_cost(problem, x, y, {"acceleration": "shared"})
    assert design.equal["pass"] == [3] and design.kept["pass"] == [2]
    assert design.inert["goal"] == [T] and "goal" not in design.maps
    assert design.maps["acceleration"].shape == (T, 1)
    assert design.candidates == T + 2 + 1
    truth = {
        "acceleration": torch.ones(T),
        "pass": torch.tensor([2.0, 0.0]),
        "goal": torch.zeros(1),
    }
    cost = SquaredFeatureCost(feats, T, "direct")
    cost.set_parameter_vector(torch.cat(list(truth.values())).double())
    w = slot_weights(feats, T, cost)
    assert float(w.sum()) == pytest.approx(1.0) and w.shape == (T + 3,)
    assert weight_errors(feats, T, truth, cost) == {"slot": 0.0, "feature": 0.0}
    half = design.cost  # all kept parameters 1: pass at t=2 weighs 1, not 2
    assert weight_errors(feats, T, truth, half)["slot"] > 0.1


def test_the_reproduce_help_names_every_registered_experiment():
    from torchikkt.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    reproduce = sub.choices["reproduce"]
    text = next(a.help for a in reproduce._actions if a.dest == "name")
    assert [name for name in registry.experiments() if name not in text] == []

"""Tests of torchikkt.train: the drop-in KKT loss, the Lightning modules, LightningCLI, resume
from a checkpoint and DDP on CPU.

Runs go through ``torchikkt.train.cli.main`` (LightningCLI) in this process, except the DDP
comparison, which starts ``python -m torchikkt.train.cli`` (Lightning's DDP launcher starts
the second process by re-running that command).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
import yaml
from helpers import F64

import torchikkt as ik
from torchikkt.demos import DemoSet
from torchikkt.kkt import fit_linear
from torchikkt.plan import plan
from torchikkt.report import REPORT_KEYS, read_report
from torchikkt.train import LinearCostModule, NeuralCostModule
from torchikkt.train.cli import is_lightning_config, main, output_overrides, wants_lightning

ROOT = Path(__file__).resolve().parents[2]
REACH = ROOT / "data" / "reach2d" / "demos.npz"
GOAL = [{"type": "final_state", "name": "goal", "y_slice": [0, 2]}]
FLOOR = [
    {
        "type": "state_target",
        "name": "floor",
        "indices": [1],
        "target": [-0.3],
        "scale": -1.0,
        "times": "all",
    }
]


# ------------------------------------------------------------------------------------------
# the KKT loss as a drop-in loss (the README's loop)
# ------------------------------------------------------------------------------------------


class MyCost(torch.nn.Module):
    def __init__(self, n):
        super().__init__()
        self.L = torch.nn.Parameter(torch.eye(n, dtype=torch.float64))

    def forward(self, x, y):  # (B, T+1, n), (B, p) -> (B,)
        v = x[:, 1:] - x[:, :-1]
        return ((v @ self.L) ** 2).sum(dim=(1, 2)) + ((x[:, -1] - y[:, :2]) ** 2).sum(-1)


class AsCost(ik.Cost):
    """Hands a plain module to the planner (which wants the Cost interface)."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, x, y):
        return self.inner(x, y)


def test_dropin_plain_loop():
    """The README snippet: a user's own cost module, KKTLoss, Adam, 200 steps. The demos are
    optima of the same model with hidden ``L*`` (planned with torchikkt.plan through
    autograd); the loop must drive the loss down and recover ``L Lᵀ``."""
    T, n = 8, 2
    features = [ik.Velocity(), ik.FinalState("goal", target=(0, 2))]
    contact = ik.StateTarget("contact", indices=[1], target=(2, 3), times=[4, 5])
    problem = ik.Problem(T, n, features, equalities=[contact])
    hidden = MyCost(n)
    with torch.no_grad():
        hidden.L.copy_(torch.tensor([[1.2, 0.0], [0.3, 0.8]], dtype=F64))
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(5, n, generator=gen, dtype=F64)
    y = torch.cat(
        [
            torch.rand(5, 2, generator=gen, dtype=F64) * 3 + 1,
            torch.rand(5, 1, generator=gen, dtype=F64),
        ],
        dim=1,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = plan(AsCost(hidden), problem, x0, y)
    assert res.all_converged
    demos = ik.DemoSet(res.x.detach(), y)

    loss_fn = ik.KKTLoss(problem, demos.x, demos.y)
    model = MyCost(n)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _step in range(200):
        opt.zero_grad()
        out = loss_fn(model)  # out.loss, out.residuals, out.multipliers
        out.loss.backward()
        opt.step()
        first = float(out.loss.detach()) if first is None else first
    final = float(loss_fn(model).loss.detach())
    assert final < first / 100.0, (first, final)
    m_true = hidden.L @ hidden.L.T
    m0 = torch.eye(n, dtype=F64)
    err = float(((model.L @ model.L.T) - m_true).norm() / m_true.norm())
    err0 = float((m0 - m_true).norm() / m_true.norm())
    assert err < 0.2 * err0, (err, err0)
    assert len(out.multipliers) == 5 and out.multipliers[0].shape == (2,)


# ------------------------------------------------------------------------------------------
# LightningCLI runs
# ------------------------------------------------------------------------------------------


def write_config(path: Path, model: dict, data: dict, trainer: dict, name: str) -> Path:
    cfg = {
        "seed_everything": 0,
        "model": model,
        "data": {"demos": str(REACH), **data},
        "trainer": {
            "enable_progress_bar": False,
            "enable_model_summary": False,
            "logger": {
                "class_path": "lightning.pytorch.loggers.CSVLogger",
                "init_args": {"save_dir": str(path.parent / "runs"), "name": name},
            },
            **trainer,
        },
    }
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def neural_model(**extra) -> dict:
    args = {
        "problem": {"features": [{"type": "acceleration", "from_rest": True}], "equalities": GOAL},
        "hidden": [8, 8],
        "features": 2,
        "order": 0,
        "scene_inputs": False,
        "lr": 0.01,
        "evaluate_plans": False,
        "plots": False,
        **extra,
    }
    return {"class_path": "torchikkt.train.NeuralCostModule", "init_args": args}


def metrics(run_dir: Path) -> dict[int, float]:
    """``step -> train/kkt_loss_step`` of a CSV logger run."""
    out = {}
    with open(run_dir / "metrics.csv") as fh:
        for row in csv.DictReader(fh):
            if row.get("train/kkt_loss_step"):
                out[int(row["step"])] = float(row["train/kkt_loss_step"])
    return out


def state(ckpt: Path) -> dict[str, torch.Tensor]:
    return torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]


def test_resume_from_checkpoint_continues_the_same_run(tmp_path, capsys):
    cfg = write_config(
        tmp_path / "neural.yaml",
        neural_model(),
        {"val_demos": [8, 9, 10, 11], "batch_size": 4},
        {"max_epochs": 4},
        "resume",
    )
    runs = tmp_path / "runs" / "resume"
    main(
        [
            "fit",
            "--config",
            str(cfg),
            "--model.init_args.evaluate_plans",
            "true",
            "--model.init_args.plots",
            "true",
        ]
    )  # version_0: 4 epochs in one go
    main(["fit", "--config", str(cfg), "--trainer.max_epochs", "2"])  # version_1: 2 epochs
    ckpt = runs / "version_1" / "checkpoints" / "last.ckpt"
    mid = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert mid["global_step"] == 4 and mid["epoch"] == 1
    main(["fit", "--config", str(cfg), "--ckpt_path", str(ckpt)])  # version_2: resumed
    full, first, resumed = (metrics(runs / f"version_{v}") for v in range(3))
    assert sorted(full) == list(range(8))
    assert sorted(first) == list(range(4)) and sorted(resumed) == list(range(4, 8))
    for step, value in {**first, **resumed}.items():
        assert value == pytest.approx(full[step], rel=1e-12, abs=0.0), step
    end_full = torch.load(runs / "version_0" / "checkpoints" / "last.ckpt", weights_only=True)
    end_resumed = torch.load(runs / "version_2" / "checkpoints" / "last.ckpt", weights_only=True)
    assert end_full["global_step"] == end_resumed["global_step"] == 8
    for k, v in end_full["state_dict"].items():
        torch.testing.assert_close(end_resumed["state_dict"][k], v, rtol=1e-12, atol=0.0)
    # the first run wrote its report and plots; the printed summary names them
    out = capsys.readouterr().out
    assert "resume (NeuralCost): 8 training steps" in out
    rep = json.loads((runs / "version_0" / "report.json").read_text())
    assert rep["training"]["global_step"] == 8 and len(rep["plans"]["rmse"]) == 4
    # the planner's message per scene (why a scene stopped; "" where the status says it)
    assert len(rep["plans"]["messages"]) == 4 == len(rep["plans"]["status"])
    assert all(isinstance(m, str) for m in rep["plans"]["messages"])
    for name in ("cost.png", "plans.png", "step_costs.png", "metrics.csv", "config.yaml"):
        assert (runs / "version_0" / name).is_file(), name
    # a checkpoint loads without a Trainer and plans
    module = NeuralCostModule.load_trained(runs / "version_2" / "checkpoints" / "last.ckpt")
    for k, v in end_resumed["state_dict"].items():
        torch.testing.assert_close(module.state_dict()[k], v, rtol=0.0, atol=0.0)
    res = module.plan_scenes(module.val_demos)
    assert res.x.shape == (4, 21, 2)


def test_ddp_two_processes_give_the_same_losses_as_one(tmp_path):
    """Two CPU processes (gloo), each with half of the 4 training demos, against one process
    with all of them: same per-step losses and the same parameters after 3 Adam steps."""
    cfg = write_config(
        tmp_path / "ddp.yaml",
        neural_model(),
        {"val_demos": [4, 5, 6, 7, 8, 9, 10, 11]},
        {"max_epochs": 3, "num_sanity_val_steps": 0},
        "ddp",
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    for devices, strategy in ((1, "auto"), (2, "ddp")):
        cmd = [
            sys.executable,
            "-m",
            "torchikkt.train.cli",
            "fit",
            "--config",
            str(cfg),
            "--trainer.devices",
            str(devices),
            "--trainer.strategy",
            strategy,
            "--trainer.accelerator",
            "cpu",
        ]
        proc = subprocess.run(
            cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
    runs = tmp_path / "runs" / "ddp"
    one, two = metrics(runs / "version_0"), metrics(runs / "version_1")
    assert sorted(one) == sorted(two) == [0, 1, 2]
    for step in one:
        assert two[step] == pytest.approx(one[step], rel=1e-9), step
    assert one[2] < one[0]  # it trained
    s1 = state(runs / "version_0" / "checkpoints" / "last.ckpt")
    s2 = state(runs / "version_1" / "checkpoints" / "last.ckpt")
    assert set(s1) == set(s2)
    for k, v in s1.items():
        torch.testing.assert_close(s2[k], v, rtol=1e-9, atol=1e-12)


def test_cli_rejects_unknown_keys(tmp_path, capsys):
    good = write_config(tmp_path / "good.yaml", neural_model(), {}, {"max_epochs": 1}, "bad")
    cfg = yaml.safe_load(good.read_text())
    bad_top = dict(cfg, unknown_section={"a": 1})
    (tmp_path / "bad_top.yaml").write_text(yaml.safe_dump(bad_top))
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(tmp_path / "bad_top.yaml")])
    assert exc.value.code == 2
    assert "unknown_section" in capsys.readouterr().err
    bad_model = yaml.safe_load(good.read_text())
    bad_model["model"]["init_args"]["hiddden"] = [4]
    (tmp_path / "bad_model.yaml").write_text(yaml.safe_dump(bad_model))
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(tmp_path / "bad_model.yaml")])
    assert exc.value.code == 2
    assert "hiddden" in capsys.readouterr().err
    bad_term = yaml.safe_load(good.read_text())
    bad_term["model"]["init_args"]["problem"]["equalities"] = [
        {"type": "final_state", "name": "goal", "y_slice": [0, 2], "colour": "red"}
    ]
    (tmp_path / "bad_term.yaml").write_text(yaml.safe_dump(bad_term))
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(tmp_path / "bad_term.yaml")])
    assert exc.value.code == 2
    assert "colour" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(good), "--data.batchsize", "3"])
    assert exc.value.code == 2


RECIPES = sorted(
    p
    for pat in ("kernel_*.yaml", "neural_*.yaml", "linear_lightning*.yaml")
    for p in (ROOT / "recipes").glob(pat)
)


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.name)
def test_recipes_are_valid_lightning_configs(recipe, capsys):
    assert is_lightning_config(recipe)
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(recipe), "--print_config"])
    assert exc.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    assert {"model", "data", "trainer"} <= set(printed)
    assert (
        Path(ROOT / printed["data"]["demos"]).is_file() or Path(printed["data"]["demos"]).is_file()
    )


def test_is_lightning_config_tells_the_recipe_kinds(tmp_path):
    assert len(RECIPES) >= 3
    assert not is_lightning_config(ROOT / "recipes" / "point2d.yaml")
    assert not is_lightning_config(tmp_path / "missing.yaml")
    neural = str(ROOT / "recipes" / "neural_reach2d.yaml")
    assert wants_lightning(["fit", "--config", neural, "--trainer.max_epochs", "3"])
    assert wants_lightning(["fit", f"--config={neural}"])
    assert not wants_lightning(["plan", "--config", neural])
    assert not wants_lightning(["fit", "--config", str(ROOT / "recipes" / "point2d.yaml")])
    # deciding imports no Lightning
    code = (
        "import sys; from torchikkt.train.cli import wants_lightning; "
        f"assert wants_lightning(['fit', '--config', {neural!r}]); "
        "assert 'lightning' not in sys.modules, 'lightning imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_shipped_reach2d_demos_are_reproducible():
    """``python -m torchikkt.train.datasets reach2d`` remakes data/reach2d/demos.npz: the
    first scenes of the same seed give the same optimal demos."""
    from torchikkt.train.datasets import make_reach2d

    shipped = DemoSet.load(REACH)
    fresh = make_reach2d(count=2, seed=0)
    assert shipped.D == 12 and shipped.names[:2] == fresh.names
    torch.testing.assert_close(fresh.y, shipped.y[:2], rtol=0, atol=0)
    torch.testing.assert_close(fresh.x, shipped.x[:2], rtol=0, atol=1e-8)


def test_kernel_module_cross_validates_and_beats_the_mean_demo(tmp_path, capsys):
    model = {
        "class_path": "torchikkt.train.KernelCostModule",
        "init_args": {
            "problem": {"equalities": GOAL, "inequalities": FLOOR},
            "widths": [1.0, 8.0],
            "criterion": "kkt",
            "order": 1,
        },
    }
    cfg = write_config(
        tmp_path / "kernel.yaml", model, {"val_demos": 2}, {"max_epochs": 1}, "kernel"
    )
    main(["fit", "--config", str(cfg)])
    run = tmp_path / "runs" / "kernel" / "version_0"
    rep = json.loads((run / "report.json").read_text())
    assert rep["fit"]["width"] == 8.0 and rep["fit"]["cv"]["best"] == 8.0
    assert rep["fit"]["sign"] in (1.0, -1.0)
    assert max(rep["plans"]["rmse"]) < min(rep["plans"]["initial_guess_rmse"])
    for name in ("cost.png", "alpha.png", "plans.png"):
        assert (run / name).is_file()
    assert "held-out" in capsys.readouterr().out
    # the 2-D page of torchikkt.viz: the training demos ghosted, the held-out plans
    assert rep["files"]["viewer"] == str(run / "viewer.html")
    page = (run / "viewer.html").read_text()
    data = json.loads(page.split('id="torchikkt-data">', 1)[1].split("</script>", 1)[0])
    assert [t["kind"] for t in data["tracks"]] == ["demo"] * 10 + ["plan"] * 2
    assert "goal" in data["tracks"][-1]["multipliers"]


def test_linear_module_runs_the_exact_fit(tmp_path, recwarn):
    model = {
        "class_path": "torchikkt.train.LinearCostModule",
        "init_args": {
            "problem": {
                "features": [
                    {"type": "acceleration", "from_rest": True},
                    {
                        "type": "state_target",
                        "name": "via",
                        "target": [1.5, 1.0],
                        "times": [8, 9, 10, 11, 12],
                    },
                ],
                "equalities": GOAL,
                "inequalities": FLOOR,
            },
            "weights": {"default": "direct", "acceleration": "shared"},
            "truth": {"acceleration": 1.0, "via": [1.0, 3.0, 5.0, 3.0, 1.0]},
            "evaluate_plans": False,
            "plots": False,
        },
    }
    cfg = write_config(
        tmp_path / "linear.yaml", model, {"val_demos": 2}, {"max_epochs": 2}, "linear"
    )
    # --output DIR: the run folder itself, as for exact-fit recipes
    main(["fit", "--config", str(cfg), "--output", str(tmp_path / "linear_run")])
    run = tmp_path / "linear_run"
    assert not (tmp_path / "runs").exists()
    assert {"metrics.csv", "config.yaml", "report.json"} <= {p.name for p in run.iterdir()}
    rep = read_report(run / "report.json")
    assert tuple(rep) == REPORT_KEYS and rep["front_end"] == "lightning"
    assert rep["recipe"] == "linear_run" and rep["cost"] == "SquaredFeatureCost"
    assert rep["files"]["report"] == str(run / "report.json")
    assert rep["training"]["global_step"] == 2 and rep["plans"] is None
    # the exact fit trains nothing by Lightning's manual optimization: its training steps
    # return no loss without Lightning's "`training_step` returned `None`" warning
    assert not [w for w in recwarn if "returned `None`" in str(w.message)]
    assert rep["kkt_loss"]["val"] is not None and rep["demos"]["D"] == 10
    assert rep["truth_rel_error"] < 1e-8
    assert rep["kkt_loss"]["train"] < 1e-20
    module = LinearCostModule.load_trained(run / "checkpoints" / "last.ckpt")
    demos = DemoSet.load(REACH)[list(range(10))]
    ref = module.build_cost(module.problem, demos)
    fit_linear(ref, module.problem, demos.x, demos.y)
    torch.testing.assert_close(
        module.cost.slot_weights().detach(), ref.slot_weights().detach(), rtol=1e-9, atol=1e-12
    )
    # the exact fit ran once: the second epoch did not change the weights
    assert bool(module.fitted)
    # the output-folder contract (issue 23): a rerun into the folder is refused (exit 2, one
    # line) and replaces nothing; a run into a folder another run holds names the holder
    from torchikkt.cli import main as cli_main
    from torchikkt.io import read_manifest, run_folder

    made = read_manifest(run)
    assert {"metrics.csv", "report.json", "checkpoints/last.ckpt"} <= set(made)
    metrics = (run / "metrics.csv").read_bytes()
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    argv = ["fit", "--config", str(cfg), "--output", str(run)]
    assert cli_main(argv) == 2
    assert (run / "metrics.csv").read_bytes() == metrics
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ckpts
    other = tmp_path / "held"
    with run_folder(other, "fit"):
        assert cli_main(["fit", "--config", str(cfg), "--output", str(other)]) == 2
    assert not (other / "metrics.csv").exists()


def test_output_flag_becomes_logger_overrides():
    base = "--trainer.logger.init_args."
    args = ["fit", "--config", "x.yaml", "--output", "d", "--trainer.max_epochs", "3"]
    assert output_overrides(args) == [
        "fit", "--config", "x.yaml", "--trainer.max_epochs", "3",
        f"{base}save_dir", "d", f"{base}name", "", f"{base}version", "",
    ]  # fmt: skip
    assert output_overrides(["fit", "--output=e"])[-5] == "e"
    assert output_overrides(["fit", "--config", "x.yaml"]) == ["fit", "--config", "x.yaml"]


def test_a_module_used_before_setup_says_to_call_setup_from():
    from torchikkt.errors import ConfigError
    from torchikkt.train import DemoDataModule, LinearCostModule

    module = LinearCostModule(problem_file="recipes/point2d.yaml")
    with pytest.raises(ConfigError, match=r"not set up: call setup_from"):
        module.scale()
    with pytest.raises(ConfigError, match=r"not set up: call setup_from"):
        module.initial_guess(torch.zeros(1, 2), torch.zeros(1, 0))
    with pytest.raises(ConfigError, match=r"setup\('fit'\) first"):
        DemoDataModule("data/reach2d/demos.npz").train_dataloader()


def test_gradient_options_for_an_exact_fit_are_refused_naming_the_fix(tmp_path, capsys):
    """A cost solved exactly runs Lightning's manual optimization: clipping or accumulating
    gradients would act on nothing, so the run is refused before it writes anything."""
    from types import SimpleNamespace

    from torchikkt.errors import ConfigError
    from torchikkt.train.cli import check_exact_fit_trainer

    recipe = Path(__file__).resolve().parents[2] / "recipes" / "linear_lightning_reach2d.yaml"
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", str(recipe), "--output", str(out)]
             + ["--trainer.gradient_clip_val", "1.0"])  # fmt: skip
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err
    assert "gradient_clip_val=1.0" in err and "solve_exact: false" in err
    assert not out.exists()
    exact, trained = SimpleNamespace(automatic_optimization=False), SimpleNamespace()
    both = SimpleNamespace(gradient_clip_val=0.5, accumulate_grad_batches=4)
    with pytest.raises(ConfigError, match="gradient_clip_val=0.5 and .*accumulate_grad_batches=4"):
        check_exact_fit_trainer(exact, both)
    check_exact_fit_trainer(trained, both)  # a cost trained by gradient steps takes them
    check_exact_fit_trainer(
        exact, SimpleNamespace(gradient_clip_val=None, accumulate_grad_batches=1)
    )


def test_automatic_optimization_is_lightnings_switch_and_leaves_trainable_alone():
    exact = LinearCostModule(problem_file="recipes/point2d.yaml", solve_exact=True)
    trained = LinearCostModule(problem_file="recipes/point2d.yaml", solve_exact=False)
    assert not exact.automatic_optimization and trained.automatic_optimization
    trained.automatic_optimization = False  # manual optimization of a trained cost
    assert not trained.automatic_optimization and trained.trainable
    exact.automatic_optimization = True  # an exact fit stays manual
    assert not exact.automatic_optimization and not exact.trainable
    trained.automatic_optimization = True
    assert trained.automatic_optimization and trained.trainable

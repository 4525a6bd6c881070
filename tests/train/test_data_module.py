"""The Lightning DataModule reads every demo format the exact fit reads, through the same
loader (torchikkt.data.load_demos), with the same options and checks."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

pytest.importorskip("lightning")

from torchikkt import DemoSet  # noqa: E402
from torchikkt.data import load_demos, save_demos  # noqa: E402
from torchikkt.errors import ConfigError, DemoOutlierError, InputFileError  # noqa: E402
from torchikkt.train import DemoDataModule  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
REACH = ROOT / "data" / "reach2d" / "demos.npz"
LEROBOT = ROOT / "tests" / "data" / "fixtures" / "lerobot_v30"
ENV = "observation.environment_state"


def same(a: DemoSet, b: DemoSet) -> None:
    assert a.dtype == b.dtype and a.names == b.names and a.dt == b.dt
    torch.testing.assert_close(a.x, b.x, rtol=0, atol=0)
    torch.testing.assert_close(a.y, b.y, rtol=0, atol=0)


def split(demos, **kw) -> DemoDataModule:
    dm = DemoDataModule(demos, **kw)
    dm.setup("fit")
    return dm


def test_the_shipped_lerobot_fixture_with_loader_options():
    pytest.importorskip("pyarrow")
    spec = {"path": str(LEROBOT), "scene_keys": [ENV], "T": 6}
    dm = split(spec, val_demos=1)
    ref = load_demos(LEROBOT, scene_keys=[ENV], T=6).to(torch.float64)
    same(dm.demos, ref)
    same(dm.train_data(), ref[: ref.D - 1])
    same(dm.val_set, ref[ref.D - 1 :])
    assert dm.hparams["demos"] == spec  # recorded, so load_trained reads it the same way


@pytest.mark.parametrize("fmt", ["csv", "hdf5", "npz"])
def test_csv_hdf5_and_npz_give_the_npz_demos(tmp_path, fmt):
    if fmt == "hdf5":
        pytest.importorskip("h5py")
    reach = DemoSet.load(REACH)
    target = tmp_path / {"csv": "csv", "hdf5": "d.h5", "npz": "d.npz"}[fmt]
    save_demos(reach, target, format=fmt)
    dm = split(str(target), val_demos=2, dtype="float32")
    expected = load_demos(target).to(torch.float32)
    same(dm.demos, expected)
    assert dm.train_data().D == reach.D - 2 and dm.demos.dtype == torch.float32
    if fmt != "csv":  # csv orders its files naturally by name; the others keep the order
        same(dm.demos, reach.to(torch.float32))


def test_the_outlier_check_and_its_opt_out(tmp_path):
    reach = DemoSet.load(REACH)
    x = reach.x.clone()
    x[3, 5, 0] = 1e30
    DemoSet(x, reach.y, reach.dt, reach.names, reach.y_fields).save(tmp_path / "g.npz")
    with pytest.raises(DemoOutlierError, match="step 5"):
        split(str(tmp_path / "g.npz"))
    dm = split({"path": str(tmp_path / "g.npz"), "check_outliers": False})
    assert dm.demos.x[3, 5, 0] == 1e30


def test_bad_demos_specs_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="data.dtype"):
        DemoDataModule({"path": str(REACH), "dtype": "float32"})
    with pytest.raises(ConfigError, match="path"):
        DemoDataModule({"T": 5})
    with pytest.raises(ConfigError, match="does not take"):
        split({"path": str(REACH), "state_key": "obs"})  # not an npz option
    with pytest.raises(InputFileError, match="data.demos"):
        split(str(tmp_path / "none"))


def test_a_lightning_fit_reads_a_csv_folder_and_load_trained_keeps_the_options(tmp_path):
    from torchikkt.train import LinearCostModule
    from torchikkt.train.cli import main

    save_demos(DemoSet.load(REACH), tmp_path / "csv", format="csv")
    spec = {"path": str(tmp_path / "csv"), "check_outliers": True}
    cfg = {
        "seed_everything": 0,
        "model": {
            "class_path": "torchikkt.train.LinearCostModule",
            "init_args": {
                "problem": {
                    "features": [{"type": "acceleration", "from_rest": True}],
                    "equalities": [{"type": "final_state", "name": "goal", "y_slice": [0, 2]}],
                },
                "weights": {"acceleration": "shared"},
                "evaluate_plans": False,
                "plots": False,
            },
        },
        "data": {"demos": spec, "val_demos": 2},
        "trainer": {"max_epochs": 1, "enable_progress_bar": False},
    }
    path = tmp_path / "csv_fit.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    main(["fit", "--config", str(path), "--output", str(tmp_path / "run")])
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    module = LinearCostModule.load_trained(ckpt)
    assert module.problem.horizon == DemoSet.load(REACH).T
    (tmp_path / "csv").rename(tmp_path / "moved")
    moved = LinearCostModule.load_trained(ckpt, demos=str(tmp_path / "moved"))
    torch.testing.assert_close(moved.cost.slot_weights(), module.cost.slot_weights())

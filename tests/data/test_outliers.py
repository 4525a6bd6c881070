"""Outlier detection where demos enter the library (torchikkt.data.outliers): a glitch is
named with its demo and step by every loader, real demos are never flagged, and the
opt-out (keyword and recipe key) keeps a glitch the user means."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchikkt import DemoSet
from torchikkt.config import recipe_from_dict
from torchikkt.data import (
    LASA_SHAPES,
    load_demos,
    load_lasa,
    read_csv,
    read_npz,
    write_csv,
)
from torchikkt.data.outliers import OUTLIER_THRESHOLD, find_outliers, reject_outliers
from torchikkt.errors import ConfigError, DemoOutlierError, DemoValidationError, NonFiniteError

ROOT = Path(__file__).resolve().parents[2]
POINT2D = ROOT / "data" / "point2d" / "demos.npz"
SHIPPED = sorted((ROOT / "data").glob("*/demos.npz"))


def point2d() -> DemoSet:
    return DemoSet.load(POINT2D)


def glitched(demos: DemoSet, demo: int, step: int, dim: int, value: float) -> DemoSet:
    x = demos.x.clone()
    x[demo, step, dim] = value
    return DemoSet(x, demos.y, demos.dt, demos.names, demos.y_fields, demos.x_names)


def test_the_shipped_demos_have_no_outlier_even_at_a_third_of_the_threshold():
    assert len(SHIPPED) >= 4
    for path in SHIPPED:
        assert find_outliers(DemoSet.load(path), OUTLIER_THRESHOLD / 3) == [], path
        load_demos(path)  # the loader's check passes


def test_the_lasa_shapes_have_no_outlier():
    for shape in LASA_SHAPES:
        demos = load_lasa(shape)  # every sample as recorded (1000 per demo)
        assert find_outliers(demos, OUTLIER_THRESHOLD / 3) == [], shape


def test_generated_demos_have_no_outlier():
    from torchikkt.experiments.point2d import make_scenes, reference_motions
    from torchikkt.train.datasets import make_reach2d

    x0, y = make_scenes(6, seed=1)
    assert find_outliers([x.numpy() for x in reference_motions(x0, y)], 10 / 3) == []
    assert find_outliers(make_reach2d(6, seed=2), OUTLIER_THRESHOLD / 3) == []


def test_a_1e30_sample_is_named_with_demo_step_and_value(tmp_path):
    glitched(point2d(), 1, 7, 0, 1e30).save(tmp_path / "d.npz")
    with pytest.raises(DemoOutlierError) as info:
        load_demos(tmp_path / "d.npz")
    message = str(info.value)
    for needle in ("d.npz", "demo 1 ('mid')", "step 7", "state dim 0", "1e+30", "neighbours"):
        assert needle in message, needle
    assert "check_outliers=False" in message and "check_outliers: false" in message
    assert isinstance(info.value, DemoValidationError)  # caught as before, exit 2 on the CLI


@pytest.mark.parametrize("step", [0, 1, 9, 19, 20])
@pytest.mark.parametrize("dim", [0, 1])
def test_a_single_1e3_jump_is_named_at_its_step(step, dim):
    demos = glitched(point2d(), 2, step, dim, 1e3)
    found = find_outliers(demos)
    assert [(o.demo, o.step, o.dim) for o in found] == [(2, step, dim)]
    assert found[0].value == 1e3 and found[0].spike == (0 < step < demos.T)
    with pytest.raises(
        DemoOutlierError, match=f"demo 2 \\('high'\\) holds an outlier at step {step}"
    ):
        reject_outliers(demos)


def test_a_jump_in_the_velocity_names_the_sample_after_it():
    # ten demos; the last two samples of demo 4 teleport by 1e3 (under 5 % of the samples)
    t = torch.linspace(0, 1, 21, dtype=torch.float64)
    x = torch.stack([torch.stack([t * (1 + k / 10), t**2], dim=1) for k in range(10)])
    x[4, 19:, 0] += 1e3
    found = find_outliers(DemoSet(x))
    assert [(o.demo, o.step, o.dim, o.spike) for o in found] == [(4, 19, 0, False)]
    with pytest.raises(DemoOutlierError, match="step 19.*after a jump in the velocity"):
        reject_outliers(DemoSet(x))


def test_a_nan_is_named_with_demo_and_step(tmp_path):
    with np.load(POINT2D) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["x"][2, 5, 1] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(NonFiniteError, match=r"demo 2 \('high'\) holds nan at time step 5"):
        load_demos(tmp_path / "nan.npz")
    write_csv(point2d(), tmp_path / "csv")
    path = tmp_path / "csv" / "mid.csv"
    lines = path.read_text().splitlines()
    cells = lines[4].split(",")
    cells[1] = "nan"
    lines[4] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(NonFiniteError, match="mid.csv: data row 5"):
        load_demos(tmp_path / "csv")


def test_the_check_is_scale_free():
    demos = point2d()
    for factor in (1e-30, 1e-3, 1e3, 1e30):
        scaled = DemoSet(demos.x * factor, demos.y)
        assert find_outliers(scaled) == []
        found = find_outliers(glitched(scaled, 0, 11, 1, 1e3 * factor))
        assert [(o.demo, o.step, o.dim) for o in found] == [(0, 11, 1)]


def test_every_loader_checks_and_names_the_demo(tmp_path):
    demos = glitched(point2d(), 1, 12, 1, -1e6)
    write_csv(demos, tmp_path / "csv")
    with pytest.raises(DemoOutlierError, match=r"demo 2 \('mid', .*mid.csv\) .* step 12"):
        read_csv(tmp_path / "csv")
    with pytest.raises(DemoOutlierError, match="step 12"):  # before resampling: the file's step
        read_csv(tmp_path / "csv", T=40)
    pytest.importorskip("h5py")
    from torchikkt.data import read_hdf5, write_hdf5

    write_hdf5(demos, tmp_path / "d.h5")
    with pytest.raises(DemoOutlierError, match=r"demo 1 \('mid'.*d.h5:data/demo_1\).*step 12"):
        read_hdf5(tmp_path / "d.h5")
    pytest.importorskip("pyarrow")
    from torchikkt.data import read_lerobot, write_lerobot

    write_lerobot(demos, tmp_path / "lerobot")
    with pytest.raises(DemoOutlierError, match=r"demo 1 \('mid'.*episode 1\).*step 12"):
        read_lerobot(tmp_path / "lerobot")
    assert read_lerobot(tmp_path / "lerobot", check_outliers=False).x[1, 12, 1] == -1e6


def test_the_opt_out_keeps_the_glitch_keyword_and_recipe_key(tmp_path):
    from torchikkt.pipeline import load_demos as recipe_demos

    glitched(point2d(), 1, 7, 0, 1e30).save(tmp_path / "d.npz")
    assert read_npz(tmp_path / "d.npz", check_outliers=False).x[1, 7, 0] == 1e30
    assert load_demos(tmp_path / "d.npz", check_outliers=False).x[1, 7, 0] == 1e30
    data = copy.deepcopy(yaml.safe_load((ROOT / "recipes" / "point2d.yaml").read_text()))
    data["demos"] = {"path": str(tmp_path / "d.npz"), "check_outliers": False}
    assert recipe_demos(recipe_from_dict(data, str(tmp_path / "r.yaml"))).x[1, 7, 0] == 1e30
    data["demos"] = {"path": str(tmp_path / "d.npz")}
    with pytest.raises(DemoOutlierError, match="step 7"):
        recipe_demos(recipe_from_dict(data, str(tmp_path / "r.yaml")))
    data["demos"] = {"path": str(tmp_path / "d.npz"), "check_outliers": "off"}
    with pytest.raises(ConfigError, match="check_outliers must be true or false"):
        recipe_demos(recipe_from_dict(data, str(tmp_path / "r.yaml")))


def test_a_set_too_small_to_judge_is_accepted():
    # 3 samples per dimension: the full range, so even 0 -> 1 -> 2 (or a glitch) passes
    assert find_outliers([np.array([[0.0], [1.0], [2.0]])]) == []
    assert find_outliers([np.array([[0.0], [1e30], [2.0]])]) == []


def test_inspect_reports_the_outlier_a_load_refuses(tmp_path):
    from torchikkt.data import inspect_file

    demos = glitched(point2d(), 1, 7, 0, 1e30)
    demos.save(tmp_path / "d.npz")
    write_csv(demos, tmp_path / "csv")
    for path in (tmp_path / "d.npz", tmp_path / "csv"):
        report = inspect_file(path)
        assert not report.ok and "step 7" in report.problems[0], path
    assert inspect_file(POINT2D).ok

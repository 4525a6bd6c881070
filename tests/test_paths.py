"""The path rule of every front end: the current folder, else beside the recipe; a missing
input names both places; new files go to the current folder (where the next run looks)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from torchikkt.cli import main
from torchikkt.config import (
    current_recipe,
    load_recipe,
    path_candidates,
    recipe_context,
    resolve_input,
    resolve_output,
)
from torchikkt.errors import InputFileError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def two_folders(tmp_path, monkeypatch):
    """A recipe folder ``r`` with ``r/data/d.npz`` and a work folder ``w`` (the cwd)."""
    (tmp_path / "r" / "data").mkdir(parents=True)
    (tmp_path / "r" / "data" / "d.npz").write_bytes(b"x")
    (tmp_path / "r" / "recipe.yaml").write_text("name: r\n")
    (tmp_path / "w").mkdir()
    monkeypatch.chdir(tmp_path / "w")
    return tmp_path / "r" / "recipe.yaml", tmp_path / "w"


def test_inputs_come_from_the_current_folder_else_beside_the_recipe(two_folders):
    recipe, work = two_folders
    assert resolve_input("data/d.npz", recipe) == recipe.parent / "data/d.npz"
    (work / "data").mkdir()
    (work / "data" / "d.npz").write_bytes(b"y")
    assert resolve_input("data/d.npz", recipe) == Path("data/d.npz")  # the current folder first
    absolute = recipe.parent / "data/d.npz"
    assert path_candidates(absolute, recipe) == [absolute]


def test_a_missing_input_names_both_places(two_folders):
    recipe, _ = two_folders
    with pytest.raises(InputFileError) as err:
        resolve_input("data/none.npz", recipe, "demos", hint="make them")
    message = str(err.value)
    assert "neither data/none.npz nor" in message
    assert str(recipe.parent / "data/none.npz") in message and message.endswith("make them")


def test_outputs_are_found_where_they_are_and_made_in_the_current_folder(two_folders):
    recipe, _ = two_folders
    assert resolve_output("runs/r", recipe) == Path("runs/r")  # new: the current folder
    (recipe.parent / "runs" / "r").mkdir(parents=True)
    assert resolve_output("runs/r", recipe) == recipe.parent / "runs/r"  # existing: there


def test_recipe_context_gives_the_recipe_to_code_without_it(two_folders):
    recipe, _ = two_folders
    assert current_recipe() is None
    with recipe_context(recipe):
        assert resolve_input("data/d.npz") == recipe.parent / "data/d.npz"
    assert current_recipe() is None
    with pytest.raises(InputFileError):
        resolve_input("data/d.npz")


def test_exact_recipe_run_from_another_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["recipes", "copy", "point2d", "copied"]) == 0
    work = tmp_path / "elsewhere"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["fit", "--config", "../copied/point2d.yaml"]) == 0
    assert (work / "runs" / "point2d" / "cost.npz").is_file()  # output: the current folder
    # make-demos says where it wrote: the file it read, beside the recipe
    capsys.readouterr()
    assert main(["make-demos", "--config", "../copied/point2d.yaml", "--force"]) == 0
    out = capsys.readouterr().out
    assert "wrote ../copied/data/point2d/demos.npz" in out
    # without the data: the error names both places, the hint writes where fit looks first
    shutil.rmtree(tmp_path / "copied" / "data")
    assert main(["fit", "--config", "../copied/point2d.yaml", "--output", "second"]) == 2
    err = capsys.readouterr().err
    assert "neither data/point2d/demos.npz nor ../copied/data/point2d/demos.npz" in err
    assert "it writes data/point2d/demos.npz" in err
    assert main(["make-demos", "--config", "../copied/point2d.yaml"]) == 0
    assert "wrote data/point2d/demos.npz" in capsys.readouterr().out
    assert main(["fit", "--config", "../copied/point2d.yaml", "--output", "again"]) == 0


def test_robot_urdf_follows_the_path_rule(tmp_path, monkeypatch):
    from torchikkt.robot import shipped_urdf

    recipe_dir = tmp_path / "r"
    (recipe_dir / "models").mkdir(parents=True)
    shutil.copyfile(shipped_urdf("iiwa7"), recipe_dir / "models" / "arm.urdf")
    text = (ROOT / "recipes" / "reach_touch.yaml").read_text()
    text = text.replace("model: iiwa7", "urdf: models/arm.urdf")
    (recipe_dir / "reach_touch.yaml").write_text(text)
    monkeypatch.chdir(tmp_path)
    from torchikkt.pipeline import robot_context

    recipe = load_recipe(recipe_dir / "reach_touch.yaml")
    assert robot_context(recipe).state_dim == 7
    (recipe_dir / "models" / "arm.urdf").unlink()
    with pytest.raises(InputFileError, match="neither models/arm.urdf nor"):
        robot_context(recipe)

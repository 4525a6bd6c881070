"""A robot run made once for the viewer tests by the command line itself: ``torchikkt fit``
of the shipped reach_touch recipe (iiwa7 touching a table point given by the scene) on its
shipped demos, written to a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from torchikkt.cli import main

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "reach_touch.yaml"


@pytest.fixture(scope="session")
def robot_run(tmp_path_factory) -> tuple[Path, Path]:
    """``(recipe, run folder)`` after ``torchikkt fit`` of reach_touch (its identifiability
    check left out: the viewer does not need it, the robot recipe tests run it)."""
    folder = tmp_path_factory.mktemp("robot_run")
    data = yaml.safe_load(RECIPE.read_text())
    data["fit"] = {"tol": 1.0e-9, "nonneg": True}
    data["demos"] = str(ROOT / "data" / "reach_touch" / "demos.npz")
    data["output"] = str(folder / "run")
    recipe = folder / "reach_touch.yaml"
    recipe.write_text(yaml.safe_dump(data))
    assert main(["fit", "--config", str(recipe)]) == 0
    return recipe, folder / "run"

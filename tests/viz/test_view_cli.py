"""``torchikkt view`` on run folders and demo files, the pages that ``fit`` writes, and the
errors (exit status 2) of bad input."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from torchikkt.cli import main
from torchikkt.demos import DemoSet

ROOT = Path(__file__).resolve().parents[2]


def page_data(path: Path) -> dict:
    page = path.read_text()
    m = re.search(r'<script type="application/json" id="torchikkt-data">(.*?)</script>', page, re.S)
    assert m is not None
    return json.loads(m.group(1))


def test_fit_writes_the_viewer_beside_its_report(robot_run):
    _, run = robot_run
    report = json.loads((run / "report.json").read_text())
    assert set(report["files"]) == {"cost", "report", "plot", "viewer"}
    assert Path(report["files"]["viewer"]) == run / "viewer.html"
    data = page_data(run / "viewer.html")
    assert [t["kind"] for t in data["tracks"]] == ["demo"] * 4
    # the fit's multipliers of the touch equality: nonzero contact forces at the last step
    touch = data["tracks"][0]["multipliers"]["touch"]
    assert touch["steps"] == [16] and max(abs(v) for v in touch["values"][0]) > 1e-6
    assert "joint_limits" in data["tracks"][0]["multipliers"]


def fake_plans(run: Path) -> None:
    """A plan.npz like `torchikkt plan` writes: two scenes with their multipliers."""
    demos = DemoSet.load(ROOT / "data" / "reach_touch" / "demos.npz")
    lam_touch = np.tile(np.array([[[0.1, 0.2, 0.3]]]), (2, 1, 1))
    arrays = {"x": demos.x[:2].numpy(), "y": demos.y[:2].numpy()}
    arrays.update({"lambda/touch": lam_touch, "lambda/joint_limits": np.zeros((2, 16, 14))})
    np.savez(run / "plan.npz", **arrays)


def test_view_a_run_folder(robot_run, tmp_path, capsys, monkeypatch):
    recipe, run = robot_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    fake_plans(copy)
    assert main(["view", str(copy), "--config", str(recipe)]) == 0
    assert f"wrote {copy / 'view.html'}" in capsys.readouterr().out
    data = page_data(copy / "view.html")
    assert [t["kind"] for t in data["tracks"]] == ["demo"] * 4 + ["plan"] * 2
    assert data["tracks"][4]["multipliers"]["touch"]["values"] == [[0.1, 0.2, 0.3]]
    # without --config: the recipe its report names, recipes/reach_touch.yaml from here
    monkeypatch.chdir(ROOT)
    assert main(["view", str(copy), "--output", str(tmp_path / "again.html")]) == 0
    assert page_data(tmp_path / "again.html")["links"] == data["links"]


def test_view_demo_files(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["view", str(ROOT / "data" / "point2d" / "demos.npz")]) == 0
    page = (tmp_path / "demos.html").read_text()
    assert 'id="torchikkt-plane"' in page and "MeshCat" not in page
    touch = ROOT / "data" / "reach_touch" / "demos.npz"
    assert main(["view", str(touch), "--robot", "iiwa7", "--output", "robot.html"]) == 0
    data = page_data(tmp_path / "robot.html")
    assert len(data["links"]) == 8 and data["tracks"][0]["markers"] == []
    config = str(ROOT / "recipes" / "reach_touch.yaml")
    assert main(["view", str(touch), "--config", config, "--output", "scene.html"]) == 0
    assert page_data(tmp_path / "scene.html")["tracks"][0]["markers"]
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, match",
    [
        (["no/such/run"], "no such file or folder"),
        (["{tmp}"], "not a torchikkt run folder"),
        (["{root}/data/pdp_arm/demos.npz"], "n=6 coordinates"),
        (
            ["{root}/data/pdp_arm/demos.npz", "--config", "{root}/recipes/pdp_arm.yaml"],
            "nothing to draw",
        ),
        (["{root}/data/reach_touch/demos.npz", "--robot", "hand2f"], "has 10 joints"),
        (["{root}/data/reach_touch/demos.npz", "--robot", "iiwa7", "--urdf", "x.urdf"], "not both"),
        (["{root}/data/reach_touch/demos.npz", "--robot", "ur5"], "no shipped robot model"),
    ],
)
def test_bad_input_is_a_clear_error(argv, match, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [a.format(root=ROOT, tmp=tmp_path) for a in argv]
    assert main(["view", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchikkt view: error:") and match in err, err


def test_a_run_whose_recipe_is_nowhere(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "report.json").write_text(json.dumps({"recipe": "my_own"}))
    assert main(["view", "run"]) == 2
    err = capsys.readouterr().err
    assert "my_own.yaml" in err and "recipes/my_own.yaml" in err and "--config" in err
    (tmp_path / "run" / "report.json").write_text(
        json.dumps({"recipe": "k", "front_end": "lightning"})
    )
    assert main(["view", "run"]) == 2
    assert "a Lightning run" in capsys.readouterr().err


def test_view_keeps_an_existing_page_without_force(tmp_path, capsys, monkeypatch):
    # the output contract of one file: a rerun is refused (exit 2, the page unchanged),
    # --force replaces it, and a run that fails leaves the earlier page in place
    monkeypatch.chdir(tmp_path)
    demos = str(ROOT / "data" / "point2d" / "demos.npz")
    page = tmp_path / "mine.html"
    page.write_text("my own page")
    assert main(["view", demos, "--output", str(page)]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and page.read_text() == "my own page"
    assert main(["view", demos, "--output", str(page), "--force"]) == 0
    drawn = page.read_text()
    assert 'id="torchikkt-plane"' in drawn
    pdp = str(ROOT / "data" / "pdp_arm" / "demos.npz")
    config = str(ROOT / "recipes" / "pdp_arm.yaml")
    assert main(["view", pdp, "--config", config, "--output", str(page), "--force"]) == 2
    assert "nothing to draw" in capsys.readouterr().err
    assert page.read_text() == drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.html"]  # no temporaries

"""Shipped recipes and data: listing, copying, the wheel that carries them, and a copied
recipe that fits and plans from a clean venv outside the repository."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from torchikkt.cli import main
from torchikkt.errors import ConfigError
from torchikkt.resources import copy_recipe, data_dir, find_recipe, recipe_dir, shipped_recipes
from torchikkt.resources.manifest import data_files, package_readme, recipe_files

ROOT = Path(__file__).resolve().parents[1]


def test_a_checkout_ships_its_own_recipes_and_data():
    assert recipe_dir() == ROOT / "recipes" and data_dir() == ROOT / "data"
    names = [r.name for r in shipped_recipes()]
    assert names == sorted(p.stem for p in (ROOT / "recipes").glob("*.yaml"))
    point = find_recipe("point2d.yaml")
    assert point.kind == "exact" and point.data == ("data/point2d/demos.npz",)
    assert point.summary.startswith("A 2-D point reaches a goal")
    lightning = find_recipe("kernel_reach2d")
    assert lightning.kind == "lightning" and lightning.data == ("data/reach2d/demos.npz",)
    # every demo file a shipped recipe reads is shipped; the README figures are not
    shipped = {f.as_posix() for f in data_files(ROOT / "data")}
    assert "point2d/demos.npz" in shipped and not any(f.startswith("figures") for f in shipped)
    assert [p.as_posix() for p in recipe_files(ROOT / "recipes")] == [f"{n}.yaml" for n in names]


def test_unknown_recipe_lists_the_shipped_ones():
    with pytest.raises(ConfigError, match="shipped recipes: .*point2d"):
        find_recipe("nope")


def test_copy_writes_recipe_and_data_and_refuses_to_overwrite(tmp_path):
    written = copy_recipe("point2d", tmp_path / "here")
    assert written == [tmp_path / "here/point2d.yaml", tmp_path / "here/data/point2d/demos.npz"]
    assert (tmp_path / "here/data/point2d/demos.npz").read_bytes() == (
        ROOT / "data/point2d/demos.npz"
    ).read_bytes()
    with pytest.raises(ConfigError, match="not overwriting"):
        copy_recipe("point2d", tmp_path / "here")
    copy_recipe("point2d", tmp_path / "here", overwrite=True)


def test_cli_recipes_list_and_copy(tmp_path, capsys, monkeypatch):
    assert main(["recipes", "list"]) == 0
    out = capsys.readouterr().out
    assert all(r.name in out for r in shipped_recipes())
    monkeypatch.chdir(tmp_path)
    assert main(["recipes", "copy", "linear_lightning_reach2d", "mine"]) == 0
    assert (tmp_path / "mine/data/reach2d/demos.npz").is_file()
    assert "cd mine && torchikkt fit --config linear_lightning_reach2d.yaml" in (
        capsys.readouterr().out
    )
    assert main(["recipes", "copy", "linear_lightning_reach2d", "mine"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["recipes", "copy", "linear_lightning_reach2d", "mine", "--force"]) == 0


def test_missing_demos_suggest_make_demos(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(ROOT / "recipes/point2d.yaml", tmp_path / "point2d.yaml")
    assert main(["fit", "--config", "point2d.yaml"]) == 2
    err = capsys.readouterr().err
    assert "no demos at data/point2d/demos.npz" in err
    assert "torchikkt make-demos --config point2d.yaml" in err
    assert "torchikkt recipes copy point2d" in err


def test_package_readme_has_no_relative_images():
    text = (ROOT / "README.md").read_text()
    assert "](data/figures/" in text
    out = package_readme(text)
    assert "](data/figures/" not in out
    assert "*[figure: end-effector paths of plans with a learned cost" in out
    kept = "![logo](https://example.org/logo.png)"
    assert package_readme(kept) == kept


def _run(cmd, cwd, env):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{cmd} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory):
    """Build the wheel from a copy of the sources, install it (no dependencies: the test
    interpreter's site-packages provide torch and the rest) into a fresh venv outside the
    repository; ``(venv, its site-packages, the environment to run it in)``."""
    tmp_path = tmp_path_factory.mktemp("wheel")
    src = tmp_path / "src"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "figures", "resources/recipes")
    for name in ("torchikkt", "recipes", "data"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    for name in ("pyproject.toml", "setup.py", "README.md", "LICENSE", "MANIFEST.in"):
        shutil.copyfile(ROOT / name, src / name)
    # no PYTHONPATH into the checkout (pip would take its metadata as the installed package)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", str(src), "-w", str(dist)],
        tmp_path,
        None,
    )
    (wheel,) = dist.glob("torchikkt-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        meta = zf.read(next(n for n in names if n.endswith("/METADATA"))).decode()
    assert "torchikkt/resources/recipes/point2d.yaml" in names
    assert "torchikkt/resources/data/point2d/demos.npz" in names
    assert {"torchikkt/viz/viewer.js", "torchikkt/viz/plot2d.js"} <= set(names)
    assert any(n.endswith("/licenses/LICENSE") for n in names)
    assert not any("figures" in n for n in names)
    assert "](data/figures/" not in meta and "License" in meta

    env_dir = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], tmp_path, env)
    _run(
        [*pip, "--python", str(env_dir / "bin/python"), "install", "--no-deps", str(wheel)],
        tmp_path,
        None,
    )
    # the dependencies come from the test interpreter's site-packages, after the venv's own
    site = next((env_dir / "lib").glob("python*/site-packages"))
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env_dir, site, env


def test_built_wheel_fits_and_plans_a_copied_recipe_outside_the_repo(tmp_path, installed_wheel):
    """The copied point2d recipe fits and plans from the installed wheel, with no path into
    the repository."""
    env_dir, site, env = installed_wheel
    work = tmp_path / "work"
    work.mkdir()
    # the console script once, then the rest in one process of the venv's interpreter
    # (each start imports torch: several seconds on a loaded machine)
    assert "point2d" in _run([str(env_dir / "bin" / "torchikkt"), "recipes", "list"], work, env)
    script = (
        "import sys, torchikkt\n"
        "from torchikkt.cli import main\n"
        "print(torchikkt.__file__)\n"
        "for argv in (['recipes', 'copy', 'point2d'], ['fit', '--config', 'point2d.yaml'],\n"
        "             ['plan', '--config', 'point2d.yaml']):\n"
        "    code = main(argv)\n"
        "    if code:\n"
        "        sys.exit(f'torchikkt {argv} exited with {code}')\n"
    )
    out = _run([str(env_dir / "bin/python"), "-c", script], work, env)
    assert Path(out.splitlines()[0]).is_relative_to(site)
    assert (work / "data/point2d/demos.npz").is_file()
    report = json.loads((work / "runs/point2d/report.json").read_text())
    assert report["truth_rel_error"] < 1e-8
    assert "torchikkt-plane" in (work / "runs/point2d/plan_viewer.html").read_text()
    scenes = json.loads((work / "runs/point2d/plan.json").read_text())["scenes"]
    assert len(scenes) == 4 and all(s["status"] == "converged" for s in scenes)


def test_wheel_bar_copied_robot_and_lightning_recipes_run_from_another_folder(
    tmp_path, installed_wheel
):
    """The wheel bar: a robot recipe and a Lightning recipe copied with `recipes copy` into
    one folder run from another folder, each finding its data beside the recipe."""
    env_dir, _, env = installed_wheel
    shared, other = tmp_path / "shared", tmp_path / "other"
    other.mkdir()
    script = (
        "import os, sys\n"
        "from torchikkt.cli import main\n"
        "runs = [\n"
        f"    ({str(tmp_path)!r}, ['recipes', 'copy', 'reach_touch', 'shared']),\n"
        f"    ({str(tmp_path)!r}, ['recipes', 'copy', 'linear_lightning_reach2d', 'shared']),\n"
        f"    ({str(other)!r}, ['fit', '--config', '../shared/reach_touch.yaml', '--quiet']),\n"
        f"    ({str(other)!r}, ['train', '--config', '../shared/linear_lightning_reach2d.yaml',\n"
        "                      '--output', 'lightning', '--quiet']),\n"
        "]\n"
        "for cwd, argv in runs:\n"
        "    os.chdir(cwd)\n"
        "    code = main(argv)\n"
        "    if code:\n"
        "        sys.exit(f'torchikkt {argv} exited with {code}')\n"
    )
    _run([str(env_dir / "bin/python"), "-c", script], tmp_path, env)
    assert (shared / "data/reach_touch/demos.npz").is_file()
    assert not (other / "data").exists()  # read beside the recipes, nothing made here
    robot = json.loads((other / "runs/reach_touch/report.json").read_text())
    assert robot["truth_rel_error"] < 1e-8
    lightning = json.loads((other / "lightning/report.json").read_text())
    assert lightning["front_end"] == "lightning" and lightning["truth_rel_error"] < 1e-8

"""``torchikkt.robot.find_urdf``: the URDF inside an installed package, or a file."""

from __future__ import annotations

import shutil

import pytest

from torchikkt.robot import Robot, RobotModelError, find_urdf, package_dir, shipped_urdf


def test_find_urdf_in_an_installed_package_and_on_disk(tmp_path, monkeypatch):
    pkg = tmp_path / "site" / "my_robot_models"
    (pkg / "arms").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    shutil.copyfile(shipped_urdf("iiwa7"), pkg / "arms" / "arm.urdf")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    found = find_urdf(package="my_robot_models", path="arms/arm.urdf")
    assert found == package_dir("my_robot_models") / "arms" / "arm.urdf" and found.is_file()
    assert Robot(found).n_joints == Robot(shipped_urdf("iiwa7")).n_joints
    monkeypatch.chdir(pkg)
    assert find_urdf("arms/arm.urdf") == found.relative_to(pkg)  # a file path, from the cwd


def test_find_urdf_errors_name_the_fix(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RobotModelError, match="pip install no-such-models"):
        find_urdf(package="no_such_models", path="x.urdf")
    with pytest.raises(RobotModelError, match="no URDF file at none.urdf"):
        find_urdf("none.urdf")
    (tmp_path / "site" / "my_models").mkdir(parents=True)
    (tmp_path / "site" / "my_models" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    with pytest.raises(RobotModelError, match="not in package 'my_models'"):
        find_urdf(package="my_models", path="arm.urdf")

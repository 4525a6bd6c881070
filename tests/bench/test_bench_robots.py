"""The Panda and UR5e models: FK as yourdfpy reads the files and as the published DH
parameters they were written from give it."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from torchikkt.robot import Robot, shipped_models, shipped_urdf

PANDA_DH = [  # Franka's modified (Craig) DH: a, d, alpha; then the flange d = 0.107
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]
UR5E_DH = [  # Universal Robots' standard DH of the UR5e: a, d, alpha
    (0.0, 0.1625, math.pi / 2),
    (-0.425, 0.0, 0.0),
    (-0.3922, 0.0, 0.0),
    (0.0, 0.1333, math.pi / 2),
    (0.0, 0.0997, -math.pi / 2),
    (0.0, 0.0996, 0.0),
]


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tr(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _panda_dh(q):
    pose = np.eye(4)
    for (a, d, alpha), qi in zip(PANDA_DH, q):
        pose = pose @ _rx(alpha) @ _tr(a, 0, 0) @ _rz(qi) @ _tr(0, 0, d)
    return pose @ _tr(0, 0, 0.107)


def _ur5e_dh(q):
    pose = np.eye(4)
    for (a, d, alpha), qi in zip(UR5E_DH, q):
        pose = pose @ _rz(qi) @ _tr(0, 0, d) @ _tr(a, 0, 0) @ _rx(alpha)
    return pose


@pytest.mark.parametrize("name,dh", [("panda", _panda_dh), ("ur5e", _ur5e_dh)])
def test_fk_matches_yourdfpy_and_the_published_dh(name, dh):
    assert name in shipped_models()
    robot = Robot(shipped_urdf(name))
    lo, hi = robot.joint_limits()
    gen = torch.Generator().manual_seed(7)
    q = lo + (hi - lo) * torch.rand(5, lo.numel(), generator=gen, dtype=torch.float64)
    poses = robot.fk(q)
    for k in range(q.shape[0]):
        robot.urdf.update_cfg(q[k].numpy())
        for link in robot.link_names:
            ref = robot.urdf.get_transform(link, robot.root_link)
            np.testing.assert_allclose(poses[link][k].numpy(), ref, atol=1e-12, rtol=0)
        np.testing.assert_allclose(poses["ee"][k].numpy(), dh(q[k].tolist()), atol=1e-12)


def test_published_joint_ranges():
    lo, hi = Robot(shipped_urdf("panda")).joint_limits()
    assert lo.tolist() == [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
    assert hi.tolist() == [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
    lo, hi = Robot(shipped_urdf("ur5e")).joint_limits()
    assert hi.tolist() == pytest.approx([2 * math.pi] * 2 + [math.pi] + [2 * math.pi] * 3)
    assert lo.tolist() == pytest.approx([-v for v in hi.tolist()])


@pytest.mark.parametrize("name", ["panda", "ur5e"])
def test_models_use_primitive_geometry_only(name):
    root = ET.parse(shipped_urdf(name)).getroot()
    assert not list(root.iter("mesh"))
    assert {g.tag for geo in root.iter("geometry") for g in geo} <= {"cylinder", "sphere"}

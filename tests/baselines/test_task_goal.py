"""Task-space goals for the copying baselines (torchikkt.baselines.TaskGoal): the IK goal
reaches the target (checked with the robot's FK), and MeanDemo / DemoBlend / ProMP end there."""

from __future__ import annotations

import pytest
import torch

from torchikkt.baselines import DemoBlend, MeanDemo, ProMP, TaskGoal
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.robot import Robot, shipped_urdf
from torchikkt.tasks.scenes import ARMS

DT = torch.float64
SPEC = ARMS["iiwa7"]


@pytest.fixture(scope="module")
def ik():
    return TaskGoal(Robot(shipped_urdf(SPEC.urdf)), "ee", point=SPEC.tool)


def tool(ik, q):
    pose = ik.robot.fk(q, ["ee"])["ee"]
    return pose[..., :3, :3] @ torch.tensor(SPEC.tool, dtype=DT) + pose[..., :3, 3]


def demos(count=5, T=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    bent = torch.tensor(SPEC.bent, dtype=DT)
    a = bent + 0.1 * torch.randn(count, 1, 7, generator=gen, dtype=DT)
    b = bent + 0.3 * torch.randn(count, 1, 7, generator=gen, dtype=DT)
    s = torch.linspace(0, 1, T + 1, dtype=DT)[None, :, None]
    return a + (b - a) * s + 0.1 * torch.sin(torch.pi * s)


def test_the_ik_goal_reaches_the_target_within_the_limits(ik):
    gen = torch.Generator().manual_seed(1)
    bent = torch.tensor(SPEC.bent, dtype=DT)
    q_true = bent + 0.4 * (2 * torch.rand(4, 7, generator=gen, dtype=DT) - 1)
    target = tool(ik, q_true)
    q = ik.solve(target, bent)
    assert float((tool(ik, q) - target).norm(dim=1).max()) <= 1e-9
    lower, upper = ik.robot.joint_limits()
    assert bool(((q >= lower) & (q <= upper)).all())
    # a seed that is already a solution is returned as it is (minimum-norm steps)
    torch.testing.assert_close(ik.solve(target, q_true), q_true, rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", [MeanDemo, lambda **k: DemoBlend(width=0.3, **k), ProMP])
def test_the_copying_baselines_end_at_the_task_space_target(ik, model):
    x = demos()
    fitted = model(ik=ik).fit(x)
    target = tool(ik, x[:, -1]) + torch.tensor([0.03, -0.02, 0.05], dtype=DT)
    got = fitted.rollout(x[:, 0], target=target)
    assert float((tool(ik, got[:, -1]) - target).norm(dim=1).max()) <= 1e-4
    # the same motion as with that joint-space goal
    torch.testing.assert_close(got, fitted.rollout(x[:, 0], got[:, -1]), rtol=0, atol=1e-6)


def test_bad_targets_are_library_errors(ik):
    x = demos()
    with pytest.raises(ConfigError, match="needs inverse kinematics"):
        MeanDemo().fit(x).rollout(x[0, 0], target=torch.zeros(3))
    with pytest.raises(ConfigError, match="not both"):
        MeanDemo(ik=ik).fit(x).rollout(x[0, 0], x[0, -1], target=torch.zeros(3))
    with pytest.raises(ConfigError, match="does not reach"):
        short = TaskGoal(ik.robot, "ee", point=SPEC.tool, max_iterations=20)
        short.solve(torch.tensor([5.0, 0.0, 0.0], dtype=DT), torch.tensor(SPEC.bent, dtype=DT))
    with pytest.raises(ShapeError):
        ik.solve(torch.zeros(2, 3, dtype=DT), torch.zeros(3, 7, dtype=DT))
    with pytest.raises(ConfigError, match="point"):
        TaskGoal(ik.robot, "ee", point=(0.0, 0.0))


def test_next_to_a_limit_the_message_asks_for_more_steps():
    """Next to a joint limit the clipped steps crawl: a Panda target is left 8.8e-9 m away
    after the default 200 steps; the error says more steps would do, and they do."""
    spec = ARMS["panda"]
    robot = Robot(shipped_urdf(spec.urdf))
    ik = TaskGoal(robot, "ee", point=spec.tool)
    lower, upper = robot.joint_limits()
    gen = torch.Generator().manual_seed(0)
    bent = torch.tensor(spec.bent, dtype=DT)
    q_goal = bent + 1.2 * (2 * torch.rand(64, 7, generator=gen, dtype=DT) - 1)
    q_goal = torch.minimum(torch.maximum(q_goal, lower), upper)
    seed = q_goal + 0.3 * (2 * torch.rand(64, 7, generator=gen, dtype=DT) - 1)
    seed = torch.minimum(torch.maximum(seed, lower), upper)
    target = ik.position(q_goal[43:44])
    with pytest.raises(ConfigError, match="still shrinking: raise max_iterations"):
        ik.solve(target, seed[43:44])
    more = TaskGoal(robot, "ee", point=spec.tool, max_iterations=1000)
    q = more.solve(target, seed[43:44])
    assert float((ik.position(q) - target).norm()) <= 1e-9
    assert bool(((q >= lower) & (q <= upper)).all())


def test_the_tolerance_is_scale_aware_and_the_message_says_what_to_change(ik):
    assert ik.tolerance(torch.zeros(3, dtype=DT)) == 1e-9
    assert ik.tolerance(torch.tensor([5e4, 0.0, 0.0], dtype=DT)) == pytest.approx(5e-8)
    gen = torch.Generator().manual_seed(2)
    bent = torch.tensor(SPEC.bent, dtype=DT)
    target = tool(ik, bent + 0.4 * (2 * torch.rand(1, 7, generator=gen, dtype=DT) - 1))
    short = TaskGoal(ik.robot, "ee", point=SPEC.tool, max_iterations=12, damping=10.0)
    with pytest.raises(ConfigError, match="still shrinking: raise max_iterations"):
        short.solve(target, bent)  # heavy damping: slow, but on its way
    few = TaskGoal(ik.robot, "ee", point=SPEC.tool, max_iterations=20)
    with pytest.raises(ConfigError, match="give a reachable target"):
        few.solve(torch.tensor([5.0, 0.0, 0.0], dtype=DT), bent)

"""Tests of the planner's core: backends and their registry, the Planner object, batching,
the affine-term capability and float32 convergence."""

from __future__ import annotations

import pytest
import torch
from test_plan import convex_problem

from torchikkt.errors import ConfigError
from torchikkt.plan import PlanOptions, arm_problem, plan
from torchikkt.plan.backends import (
    LinearSolver,
    ScipyBackend,
    TorchBackend,
    backend_names,
    get_backend,
    register_backend,
)
from torchikkt.plan.backends.base import _REGISTRY


class CountingBackend(ScipyBackend):
    """LAPACK solves, counting the calls (a backend injected by a test)."""

    def __init__(self) -> None:
        super().__init__()
        self.solves = 0
        self.kkt_steps = 0

    def solve(self, matrix, rhs):
        self.solves += 1
        return super().solve(matrix, rhs)

    def kkt_step(self, system):
        self.kkt_steps += 1
        return super().kkt_step(system)


@pytest.fixture(scope="module")
def convex():
    cost, problem, x0, y = convex_problem()
    return cost, problem, x0, y, plan(cost, problem, x0, y)


def test_injected_backend_is_used_and_gives_the_same_plan(convex):
    cost, problem, x0, y, ref = convex
    backend = CountingBackend()
    got = plan(cost, problem, x0, y, backend=backend)
    assert backend.solves > 0 and backend.kkt_steps > 0
    assert torch.equal(got.x, ref.x) and torch.equal(got.iterations, ref.iterations)
    for name, lam in ref.multipliers.items():
        assert torch.equal(got.multipliers[name], lam), name


def test_registered_backend_is_selected_by_name(convex):
    cost, problem, x0, y, ref = convex
    created: list[CountingBackend] = []

    def factory() -> CountingBackend:
        created.append(CountingBackend())
        return created[-1]

    register_backend("counting-test", factory)
    try:
        assert "counting-test" in backend_names()
        got = plan(cost, problem, x0, y, PlanOptions(backend="counting-test"))
        assert len(created) == 1 and created[0].solves > 0
        assert torch.equal(got.x, ref.x)
    finally:
        del _REGISTRY["counting-test"]
    with pytest.raises(ConfigError, match="backend"):
        PlanOptions(backend="counting-test")


def test_backend_lookup():
    assert isinstance(get_backend("auto"), ScipyBackend)
    assert isinstance(get_backend("torch"), TorchBackend)
    mine = TorchBackend()
    assert get_backend(mine) is mine
    with pytest.raises(ConfigError, match="known backends"):
        get_backend("cuda-magic")
    with pytest.raises(NotImplementedError):
        LinearSolver().solve(None, None)  # type: ignore[arg-type]


def test_torch_backend_plan_agrees_on_the_arm():
    cost, problem, x0, y = arm_problem(30, 7, batch=2)
    ref = plan(cost, problem, x0, y)
    got = plan(cost, problem, x0, y, backend=TorchBackend())
    assert got.all_converged
    torch.testing.assert_close(got.x, ref.x, atol=1e-9, rtol=0)

"""Tests of the planner's core: backends and their registry, the Planner object, batching,
the affine-term capability and float32 convergence."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from helpers import convex_problem

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.plan import Planner, PlanNotConvergedWarning, PlanOptions, plan
from torchikkt.plan.backends import (
    LinearSolver,
    ScipyBackend,
    TorchBackend,
    backend_names,
    get_backend,
    register_backend,
)
from torchikkt.plan.backends.base import _REGISTRY
from torchikkt.plan.backends.kkt_host import host_kkt_step
from torchikkt.plan.backends.torch_banded import batched_kkt_step
from torchikkt.problem import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    Problem,
    StateTarget,
    Velocity,
)
from torchikkt.robot.constraints import FixedDoF
from torchikkt.tasks import arm_problem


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


# ------------------------------------------------------------------------------------------
# the affine capability and window_hessian
# ------------------------------------------------------------------------------------------


class CountedLinear(Linear):
    """A Linear term counting the (traced) calls of its window function."""

    affine = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.calls = 0

    def window(self, xw, y, t):
        self.calls += 1
        return super().window(xw, y, t)


class CountedOpaque(CountedLinear):
    """The same function, not declared affine."""

    affine = False


def _counted_problem(cls):
    horizon, n = 10, 2
    speed = cls("speed", C=[[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]], order=1)
    plane = cls("plane", C=[[-0.5, 1.0]], times=[5])
    features = [speed, StateTarget("goal", target=(0, 2), times="final")]
    problem = Problem(horizon, n, features, [plane], [], scene_dim=2)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 30}})
    x0 = torch.zeros(2, n, dtype=torch.float64)
    y = torch.tensor([[1.0, 0.5], [0.8, 1.2]], dtype=torch.float64)
    return cost, problem, x0, y, speed, plane


def test_affine_terms_are_not_differentiated_per_iteration():
    cost, problem, x0, y, speed, plane = _counted_problem(CountedLinear)
    got = plan(cost, problem, x0, y)
    affine_calls = speed.calls + plane.calls
    cost2, problem2, _, _, speed2, plane2 = _counted_problem(CountedOpaque)
    ref = plan(cost2, problem2, x0, y)
    opaque_calls = speed2.calls + plane2.calls
    assert got.all_converged and ref.all_converged
    torch.testing.assert_close(got.x, ref.x, atol=1e-10, rtol=0)
    # affine: one evaluation per term when the planner is built, none in the iterations
    assert affine_calls <= 2 * 2
    # the opaque terms: once per evaluation (18 here: a full step is evaluated once)
    assert opaque_calls >= 4 * affine_calls


def test_affine_flag_is_not_inherited_by_an_overriding_window():
    class Squared(Velocity):
        def window(self, xw, y, t):
            return (xw[1] - xw[0]) ** 2

    class StillAffine(Velocity):
        affine = True

        def window(self, xw, y, t):
            return 2.0 * (xw[1] - xw[0])

    assert Velocity().affine and Acceleration().affine and FinalState(target=[0.0]).affine
    assert not Squared().affine and StillAffine().affine
    assert not Function("f", lambda xw, y: xw[0], dim=2).affine
    assert FixedDoF("held", indices=[0]).affine


def test_window_hessian_default_matches_autograd():
    def fn(xw, y, t):
        return torch.stack([xw[1, 0] ** 3 * y[0], t * xw[0, 1] * xw[1, 0]])

    term = Function("f", fn, dim=2, order=1)
    gen = torch.Generator().manual_seed(0)
    xw = torch.randn(4, 2, 2, generator=gen, dtype=torch.float64)
    y = torch.randn(4, 1, generator=gen, dtype=torch.float64)
    t = torch.arange(1.0, 5.0, dtype=torch.float64)
    w = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    got = term.window_hessian(xw, y, t, w)
    assert got.shape == (4, 4, 4)
    for j in range(4):

        def scalar(z, j=j):
            return (term.window(z.reshape(2, 2), y[j], t[j]) * w[j]).sum()

        want = torch.autograd.functional.hessian(scalar, xw[j].reshape(-1))
        torch.testing.assert_close(got[j], want, rtol=1e-12, atol=1e-12)


def test_planner_uses_a_term_window_hessian_override():
    calls = []

    class Bowl(Function):
        def window_hessian(self, xw, y, t, weights):
            calls.append(xw.shape[0])
            return super().window_hessian(xw, y, t, weights)

    features = [Acceleration(), Bowl("bowl", lambda xw, y: xw[0] ** 2, dim=2)]
    problem = Problem(6, 2, features, [], [], scene_dim=0)
    cost = SquaredFeatureCost(features, 6)
    x0 = torch.ones(1, 2, dtype=torch.float64)
    result = plan(cost, problem, x0)
    assert result.all_converged and calls and all(c == 6 for c in calls)


# ------------------------------------------------------------------------------------------
# the Planner object and batching
# ------------------------------------------------------------------------------------------


def test_planner_reused_equals_plan(convex):
    cost, problem, x0, y, ref = convex
    planner = Planner(cost, problem)
    for _ in range(2):  # the second solve reuses the prepared structure
        got = planner.solve(x0, y)
        assert torch.equal(got.x, ref.x) and torch.equal(got.iterations, ref.iterations)
        for name, lam in ref.multipliers.items():
            assert torch.equal(got.multipliers[name], lam), name
    assert len(planner._prepared) == 1
    # other scenes through the same planner: the same as a fresh plan of them
    y2 = y + 0.1
    torch.testing.assert_close(planner.solve(x0, y2).x, plan(cost, problem, x0, y2).x)


def test_planner_sees_changed_weights():
    cost, problem, x0, y = convex_problem()
    planner = Planner(cost, problem)
    before = planner.solve(x0, y)
    rho = cost.parameter_vector().clone()
    cost.set_parameter_vector(rho * (1.0 + torch.arange(rho.numel()) % 3))  # not a scaling
    after = planner.solve(x0, y)
    torch.testing.assert_close(after.x, plan(cost, problem, x0, y).x)
    assert not torch.allclose(after.x, before.x)


def test_planner_init_is_a_warm_start(convex):
    cost, problem, x0, y, ref = convex
    planner = Planner(cost, problem)
    init = ref.x.clone()
    init[:, 0] += 5.0  # x_0 of init is replaced by the start states
    got = planner.solve(x0, y, init=init)
    assert got.all_converged and int(got.iterations.max()) <= int(ref.iterations.min())
    torch.testing.assert_close(got.x, ref.x, atol=1e-9, rtol=0)
    with pytest.raises(ShapeError, match="init"):
        planner.solve(x0, y, init=ref.x[:2])


@pytest.mark.parametrize("backend", ["scipy", "torch"])
def test_batched_equals_one_at_a_time(backend):
    cost, problem, x0, y = arm_problem(12, 7, batch=3, seed=3)
    planner = Planner(cost, problem, {"backend": backend})
    together = planner.solve(x0, y)
    assert together.all_converged
    for i in range(3):
        alone = planner.solve(x0[i : i + 1], y[i : i + 1])
        torch.testing.assert_close(alone.x[0], together.x[i], atol=1e-10, rtol=0)
        assert int(alone.iterations[0]) == int(together.iterations[i])
        for name, lam in together.multipliers.items():
            torch.testing.assert_close(alone.multipliers[name][0], lam[i], atol=1e-8, rtol=0)


# ------------------------------------------------------------------------------------------
# float32
# ------------------------------------------------------------------------------------------


def test_float32_plans_with_default_options_are_precision_limited(convex):
    """float32 cannot hold the default tolerances: the plans stop at the float32 floors and
    say so (``precision_limited``, advice: float64); asked for tolerances float32 can reach,
    the same plans are ``converged``."""
    cost, problem, x0, y, ref = convex
    with pytest.warns(PlanNotConvergedWarning, match="plan in float64"):
        got = plan(cost, problem, x0.float(), y.float())
    assert got.status == ("precision_limited",) * len(got.status) and not got.converged.any()
    assert all("float32" in m for m in got.messages)
    tol_s, tol_v = got.tolerances
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlanNotConvergedWarning)
        held = plan(
            cost,
            problem,
            x0.float(),
            y.float(),
            {"tol_stationarity": tol_s, "tol_violation": tol_v},
        )
    assert held.all_converged and held.messages == ("",) * len(held.status)
    torch.testing.assert_close(held.x, got.x, atol=0, rtol=0)
    assert got.x.dtype == torch.float32
    assert int(got.iterations.max()) <= 2 * int(ref.iterations.max())
    tol_s, tol_v = got.tolerances
    eps = torch.finfo(torch.float32).eps
    assert 1e-9 < tol_s <= 1e4 * eps * 100 and 1e-10 < tol_v <= 1e3 * eps
    assert float(got.stationarity.max()) <= tol_s and float(got.violation.max()) <= tol_v
    torch.testing.assert_close(got.x.double(), ref.x, atol=1e-5, rtol=0)
    for name, lam in ref.multipliers.items():
        torch.testing.assert_close(got.multipliers[name].double(), lam, atol=1e-3, rtol=1e-3)
    assert ref.tolerances == (1e-9, 1e-10)  # float64 keeps the options' tolerances


# ------------------------------------------------------------------------------------------
# the batched KKT step of the torch backend
# ------------------------------------------------------------------------------------------


class RecordingBackend(ScipyBackend):
    """Keeps every KKT system of the polish."""

    def __init__(self) -> None:
        super().__init__()
        self.systems = []

    def kkt_step(self, system):
        self.systems.append(system)
        return super().kkt_step(system)


def test_batched_kkt_step_equals_the_host_step(convex):
    cost, problem, x0, y, _ = convex
    recorder = RecordingBackend()
    plan(cost, problem, x0, y, backend=recorder)
    assert recorder.systems
    fallbacks = 0
    for system in recorder.systems:
        host = host_kkt_step(system)
        batched = batched_kkt_step(system)
        assert torch.equal(batched.ok, host.ok)
        torch.testing.assert_close(batched.dx, host.dx, atol=1e-10, rtol=0)
        for a, b in zip(batched.nu_h + batched.nu_g, host.nu_h + host.nu_g):
            torch.testing.assert_close(a, b, atol=1e-8, rtol=0)
        # released rows (ν = 0 on the working set) go through the host's dual QP
        fallbacks += sum(int((a & (nu == 0)).sum()) for a, nu in zip(system.active, host.nu_g))
    assert fallbacks > 0  # the convex problem exercises the fallback too


def _kkt_case(seed: int, shift: float):
    """A banded ``H = H₀ - shift·AᵀA`` (``H₀`` positive definite), rows ``A`` and data."""
    from torchikkt.plan.backends.kkt_host import _dense_rows
    from torchikkt.plan.banded import BlockBandedMatrix
    from torchikkt.problem.windows import WindowJacobian

    gen = torch.Generator().manual_seed(seed)
    horizon, n = 6, 2
    jac = WindowJacobian(
        torch.randn(1, 3, 1, 2, n, generator=gen, dtype=torch.float64),
        torch.tensor([[1, 2], [3, 4], [5, 6]]),
        horizon,
    )
    amat = torch.as_tensor(_dense_rows(jac, 0, None))
    lower = torch.randn(horizon * n, horizon * n, generator=gen, dtype=torch.float64)
    h0 = lower @ lower.T + horizon * n * torch.eye(horizon * n, dtype=torch.float64)
    band = BlockBandedMatrix.from_dense(h0[None], n, 1).to_dense()[0]  # keep the band
    h0 = band + horizon * n * torch.eye(horizon * n, dtype=torch.float64)  # diagonally dominant
    hmat = h0 - shift * amat.T @ amat
    grad = torch.randn(horizon * n, generator=gen, dtype=torch.float64).numpy()
    c = torch.randn(3, generator=gen, dtype=torch.float64).numpy()
    return jac, amat.numpy(), hmat, grad, c


def test_indefinite_hessian_step_equals_the_sparse_lu():
    """Where ``Ĥ`` stays indefinite the banded LU + Schur step is the sparse LU's step."""
    from torchikkt.plan.backends.kkt_host import _indefinite_solve, _sparse_kkt_solve
    from torchikkt.plan.banded import BlockBandedMatrix

    jac, amat, hmat, grad, c = _kkt_case(0, 0.0)
    hmat = hmat - 2.0 * float(torch.linalg.eigvalsh(hmat)[-1]) * torch.eye(12, dtype=torch.float64)
    assert float(torch.linalg.eigvalsh(hmat)[0]) < 0
    ab = BlockBandedMatrix.from_dense(hmat[None], 2, 1).to_lapack()[0].numpy()
    dx, nu = _indefinite_solve(ab, grad.copy(), amat, c)
    ref_dx, ref_nu = _sparse_kkt_solve(ab, [(jac, None)], 0, grad.copy(), c, np.zeros(3))
    np.testing.assert_allclose(dx, ref_dx, atol=1e-10, rtol=0)
    np.testing.assert_allclose(nu, ref_nu, atol=1e-10, rtol=0)
    np.testing.assert_allclose(amat @ dx, -c, atol=1e-10)


def test_larger_shift_keeps_the_banded_path_and_the_step():
    """``H + ρAᵀA`` indefinite at ρ but not at 100ρ: the Cholesky path's step is the LU's."""
    from torchikkt.plan.backends.kkt_host import _schur_solve, _sparse_kkt_solve
    from torchikkt.plan.banded import BlockBandedMatrix

    jac, amat, hmat, grad, c = _kkt_case(1, 50.0)
    rho = 1.0
    shifted = hmat + rho * torch.as_tensor(amat.T @ amat)
    assert float(torch.linalg.eigvalsh(shifted)[0]) < 0  # the first factorization fails
    ab = BlockBandedMatrix.from_dense(shifted[None], 2, 1).to_lapack()[0].numpy()
    grad_aug = grad + rho * amat.T @ c
    bounded = np.zeros(3, dtype=bool)
    dx, nu = _schur_solve(ab, amat, grad_aug, c, np.zeros(3), bounded, rho)
    ref_dx, ref_nu = _sparse_kkt_solve(ab, [(jac, None)], 0, grad_aug, c, np.zeros(3))
    np.testing.assert_allclose(dx, ref_dx, atol=1e-9, rtol=0)
    np.testing.assert_allclose(nu, ref_nu, atol=1e-8, rtol=0)


def test_indefinite_reduced_hessian_gives_the_damped_descent_step():
    """``Ĥ`` indefinite at every shift: the step is that of ``Ĥ + δ s I`` (``δ`` the margin
    times the first tried damping that factorizes), which keeps ``A dx = -c`` and, for
    ``c = 0``, descends the Lagrangian: ``∇ᵀdx < 0``."""
    from torchikkt.plan.backends import kkt_host
    from torchikkt.plan.banded import BlockBandedMatrix

    jac, amat, hmat, grad, _ = _kkt_case(2, 0.0)
    hmat = hmat - 1.5 * float(torch.linalg.eigvalsh(hmat)[-1]) * torch.eye(12, dtype=torch.float64)
    shifted = hmat + torch.as_tensor(amat.T @ amat)  # ρ = 1; c = 0, so ∇ carries no shift
    c = np.zeros(3)
    ab = BlockBandedMatrix.from_dense(shifted[None], 2, 1).to_lapack()[0].numpy()
    dx, nu = kkt_host._schur_solve(
        ab, amat, grad.copy(), c, np.zeros(3), np.zeros(3, bool), 1.0, damp=True
    )
    # the reference: the same search for δ, by eigenvalues, and a dense KKT solve (damped
    # scenes try no larger ρ: the damping acts on Ĥ at the given shift)
    scale = float(np.abs(ab[0]).mean())
    assert float(torch.linalg.eigvalsh(shifted)[0]) < 0  # so the damping is needed
    delta = kkt_host._DAMPING_FIRST
    eye = torch.eye(12, dtype=torch.float64)
    while float(torch.linalg.eigvalsh(shifted + delta * scale * eye)[0]) <= 0:
        delta *= kkt_host._DAMPING_GROWTH
    assert delta > 10 * kkt_host._DAMPING_FIRST  # the search passes several values
    damped = (shifted + kkt_host._DAMPING_MARGIN * delta * scale * eye).numpy()
    kkt = np.block([[damped, amat.T], [amat, np.zeros((3, 3))]])
    ref = np.linalg.solve(kkt, np.concatenate([-grad, c]))
    np.testing.assert_allclose(dx, ref[:12], atol=1e-10, rtol=1e-8)
    np.testing.assert_allclose(nu, ref[12:], atol=1e-10, rtol=1e-8)
    np.testing.assert_allclose(amat @ dx, 0.0, atol=1e-10)
    assert float(grad @ dx) < 0
    # without ``damp`` the step is plain Newton's (the banded LU of the undamped matrix)
    newton, _ = kkt_host._indefinite_solve(ab.copy(), grad.copy(), amat, c)
    plain, _ = kkt_host._schur_solve(ab, amat, grad.copy(), c, np.zeros(3), np.zeros(3, bool), 1.0)
    np.testing.assert_allclose(plain, newton, atol=1e-12, rtol=0)
    assert np.abs(newton - dx).max() > 1e-3 * np.abs(dx).max()


def test_damping_search_from_any_start_finds_the_same_shift(monkeypatch):
    """The search for the inertia correction's ``δ`` ends at the smallest tried value that
    factorizes whether it starts below, at or above it (definiteness is monotone in ``δ``),
    returns the same factor, and from the last ``δ`` it needs fewer factorizations."""
    from torchikkt.plan.backends import kkt_host
    from torchikkt.plan.banded import BlockBandedMatrix

    _, _, hmat, _, _ = _kkt_case(2, 0.0)
    hmat = hmat - 1.5 * float(torch.linalg.eigvalsh(hmat)[-1]) * torch.eye(12, dtype=torch.float64)
    ab = BlockBandedMatrix.from_dense(hmat[None], 2, 1).to_lapack()[0].numpy()
    scale = float(np.abs(ab[0]).mean())
    calls = []
    real = kkt_host.cholesky_banded
    monkeypatch.setattr(kkt_host, "cholesky_banded", lambda m: calls.append(1) or real(m))
    levels = kkt_host._DAMPING_LEVELS
    results = {}
    for start in (0.0, 1e-5, None, 1e3, 1e6):
        memory = kkt_host._Damping(start=results[0.0][1] if start is None else start)
        work = ab.copy()
        calls.clear()
        chol = kkt_host._factor_damped(work, scale, memory)
        assert chol is not None
        results[start] = (chol, memory.found, len(calls), work)
    chol0, found, count0, work0 = results[0.0]
    assert found in levels and found > levels[1]  # not the first level: a real search
    eye = torch.eye(12, dtype=torch.float64)
    assert float(torch.linalg.eigvalsh(hmat + found * scale * eye)[0]) > 0
    below = levels[levels.index(found) - 1]
    assert float(torch.linalg.eigvalsh(hmat + below * scale * eye)[0]) <= 0
    for chol, f, _, work in results.values():
        assert f == found
        np.testing.assert_array_equal(chol, chol0)
        np.testing.assert_array_equal(work, work0)  # the damped matrix is left in ab
    assert results[None][2] < count0


def test_fk_task_polish_converges_from_the_first_outer_iteration():
    """The iiwa7 FK task (T = 20, B = 4) enters the polish where the reduced Hessian is
    indefinite on every scene; plain Newton diverges on two of the four (which then needed
    24 and 33 more augmented-Lagrangian steps and a second polish), and their second attempt
    with damped steps converges, so every scene's first polish does."""
    from torchikkt.tasks import iiwa_task

    cost, problem, x0, y = iiwa_task(20, 4)
    res = Planner(cost, problem).solve(x0, y)
    assert res.all_converged
    assert res.history[0]["polished"] == [0, 1, 2, 3]
    assert float(res.stationarity.max()) <= 1e-9 and float(res.violation.max()) <= 1e-10
    plain = Planner(cost, problem, {"polish_damped": False}).solve(x0, y)
    assert plain.history[0]["polished"] == [0, 1]
    assert plain.all_converged
    torch.testing.assert_close(plain.x, res.x, atol=1e-6, rtol=0)  # the same minima
    assert int(res.iterations.sum()) < int(plain.iterations.sum())


@pytest.mark.parametrize("backend", ["scipy", "torch"])
def test_fk_task_batched_equals_one_at_a_time(backend):
    """The damped polish steps are per scene: a batch plans what each scene plans alone."""
    from torchikkt.tasks import iiwa_task

    cost, problem, x0, y = iiwa_task(12, 2)
    planner = Planner(cost, problem, {"backend": backend})
    together = planner.solve(x0, y)
    assert together.all_converged
    for i in range(2):
        alone = planner.solve(x0[i : i + 1], y[i : i + 1])
        torch.testing.assert_close(alone.x[0], together.x[i], atol=1e-9, rtol=0)
        assert int(alone.iterations[0]) == int(together.iterations[i])

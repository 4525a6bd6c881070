"""Benchmarks of the planner against :func:`scipy.optimize.minimize` (SLSQP).

:func:`bench_plan` solves a 7-DoF reaching problem (acceleration cost, goal target, a via
point and a rest condition as equality constraints, joint limits as inequalities, some of
them active) with :func:`~torchikkt.plan.plan` and, where it is small enough, with SLSQP.
SLSQP gets exact analytic gradients and constant constraint Jacobians (dense numpy arrays of
the same quadratic program, built once outside the timing), so its time is its own.

:func:`scipy_plan` is the SLSQP / trust-constr reference solver of any problem (torch
callbacks with dense Jacobians; for small problems and tests). :func:`bench_banded_solve`
times the banded solver backends.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.optimize
import torch

from .._threads import torch_threads
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import Acceleration, Linear, StateTarget, Term, Velocity
from .banded import BlockBandedMatrix
from .solver import PlanOptions, plan

__all__ = [
    "DEFAULT_SIZES",
    "arm_problem",
    "bench_banded_solve",
    "bench_plan",
    "scipy_plan",
]

DEFAULT_SIZES: tuple[tuple[int, int], ...] = ((7, 50), (7, 100), (7, 200), (7, 500), (7, 1000))
"""Default ``(n, T)`` of :func:`bench_plan`: the 7-DoF problem, then the series in ``T``."""


def arm_problem(
    horizon: int = 50, n: int = 7, *, batch: int = 1, seed: int = 0
) -> tuple[SquaredFeatureCost, Problem, torch.Tensor, torch.Tensor]:
    """A constrained ``n``-DoF reaching problem.

    Cost: squared accelerations (weight 1) and the final state relative to a goal ``y[:n]``
    (weight 100). Equalities: three joints pass a via point ``y[n:n+3]`` at ``T // 2``, and the
    final velocity is zero. Inequalities: joint limits ``|x_t| ≤ u`` at every step; the goal
    of joint 0 lies beyond its limit, so the limit is active at the last steps.

    Args:
        horizon: ``T``.
        n: state size (≥ 3).
        batch: number of scenes ``B`` (random goals and via points around the nominal ones).
        seed: seed of the scene perturbations.

    Returns:
        ``cost, problem, x0 (B, n), y (B, n + 3)``.
    """
    if n < 3:
        raise ConfigError(f"arm_problem needs n ≥ 3, got n={n}")
    gen = torch.Generator().manual_seed(seed)
    features: list[Term] = [
        Acceleration(from_rest=True),
        StateTarget("goal", target=(0, n), times="final"),
    ]
    equalities: list[Term] = [
        StateTarget("via", indices=[0, 1, 2], target=(n, n + 3), times=[horizon // 2]),
        Velocity("rest", times="final"),
    ]
    upper = 1.0 + 0.1 * (torch.arange(n, dtype=torch.float64) % 5)
    c_mat = torch.cat([torch.eye(n), -torch.eye(n)]).to(torch.float64)
    inequalities: list[Term] = [
        Linear("limits", C=c_mat, c=torch.cat([-upper, -upper]), times="all")
    ]
    problem = Problem(horizon, n, features, equalities, inequalities, scene_dim=n + 3)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 1e2}})
    goal = 0.6 * torch.sin(torch.arange(n, dtype=torch.float64) + 1.0)
    goal[0] = 1.3 * upper[0]
    via = torch.tensor([-0.5, 0.8, 0.3], dtype=torch.float64)
    y = torch.cat([goal, via]).repeat(batch, 1)
    if batch > 1:
        y[1:, 1:] += 0.1 * torch.randn(batch - 1, n + 2, generator=gen, dtype=torch.float64)
    x0 = 0.05 * torch.randn(batch, n, generator=gen, dtype=torch.float64)
    return cost, problem, x0, y


# ------------------------------------------------------------------------------------------
# scipy reference
# ------------------------------------------------------------------------------------------


def _dense_constraints(problem: Problem, x: torch.Tensor, y: torch.Tensor):
    cons = problem.evaluate_constraints(x, y)

    def stack(vals, jac):
        parts_v = [v.values[0].reshape(-1) for v in vals if v.values.shape[1] > 0]
        parts_j = [v.jacobian.to_dense()[0] for v in vals if v.values.shape[1] > 0]
        if not parts_v:
            return None, None
        return torch.cat(parts_v).numpy(), torch.cat(parts_j).numpy()

    h, jh = stack(cons.equalities, True)
    g, jg = stack(cons.inequalities, True)
    return h, jh, g, jg


def _quadratic_model(cost: SquaredFeatureCost, problem: Problem, x0: torch.Tensor, y: torch.Tensor):
    """Exact ``f = ½ zᵀQz + qᵀz + c``, ``h = A z + a``, ``g = G z + g0`` for affine terms."""
    horizon, n = problem.horizon, problem.state_dim
    x = torch.zeros(1, horizon + 1, n, dtype=torch.float64)
    x[:, 0] = x0
    with torch.no_grad():
        blocks = cost.residuals(x, y)
        big_n = horizon * n
        q_mat, q_vec, c0 = np.zeros((big_n, big_n)), np.zeros(big_n), 0.0
        for blk in blocks:
            a = blk.jacobian.to_dense()[0].numpy()
            b = blk.values[0].reshape(-1).numpy()
            w = np.repeat(blk.weights.detach().reshape(-1).numpy(), blk.values.shape[2])
            q_mat += 2.0 * a.T @ (w[:, None] * a)
            q_vec += 2.0 * a.T @ (w * b)
            c0 += float((w * b * b).sum())
        h, jh, g, jg = _dense_constraints(problem, x, y)
    return q_mat, q_vec, c0, h, jh, g, jg


def scipy_plan(
    cost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    method: str = "SLSQP",
    init: torch.Tensor | None = None,
    callbacks: str = "auto",
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Solve one scene with :func:`scipy.optimize.minimize` (reference solver).

    Args:
        cost: the cost.
        problem: the problem.
        x0: start state ``(n,)`` or ``(1, n)``.
        y: scene ``(p,)`` or ``(1, p)``.
        method: ``"SLSQP"`` or ``"trust-constr"``.
        init: initial trajectory ``(T+1, n)`` (default: ``x0`` repeated).
        callbacks: ``"quadratic"`` (exact numpy model; all terms affine and a
            :class:`~torchikkt.costs.SquaredFeatureCost`), ``"torch"`` (evaluate the torch
            cost and constraints, dense Jacobians) or ``"auto"``.
        options: passed to ``minimize`` (default: tight tolerances).

    Returns:
        dict with ``x (T+1, n)`` tensor, ``objective``, ``seconds`` (wall), ``cpu_seconds``,
        ``iterations``, ``success``, ``message``.
    """
    horizon, n = problem.horizon, problem.state_dim
    x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(1, n)
    y = torch.zeros(1, 0, dtype=torch.float64) if y is None else torch.as_tensor(y).reshape(1, -1)
    y = y.to(torch.float64)
    if callbacks == "auto":
        affine = isinstance(cost, SquaredFeatureCost) and all(
            t.affine for t in list(cost.features) + problem.equalities + problem.inequalities
        )
        callbacks = "quadratic" if affine else "torch"
    z0 = (
        x0.repeat(horizon, 1).reshape(-1).numpy()
        if init is None
        else torch.as_tensor(init, dtype=torch.float64)[1:].reshape(-1).numpy()
    )

    def full(z):
        x = torch.empty(1, horizon + 1, n, dtype=torch.float64)
        x[:, 0] = x0
        x[0, 1:] = torch.as_tensor(z).reshape(horizon, n)
        return x

    constraints = []
    if callbacks == "quadratic":
        q_mat, q_vec, c0, h, jh, g, jg = _quadratic_model(cost, problem, x0, y)

        def fun(z):
            qz = q_mat @ z
            return 0.5 * z @ qz + q_vec @ z + c0, qz + q_vec

        if h is not None:
            constraints.append({"type": "eq", "fun": lambda z: jh @ z + h, "jac": lambda z: jh})
        if g is not None:
            constraints.append(
                {"type": "ineq", "fun": lambda z: -(jg @ z + g), "jac": lambda z: -jg}
            )
    elif callbacks == "torch":
        cache: dict[str, Any] = {}

        def evaluate(z):
            key = z.tobytes()
            if cache.get("key") != key:
                x = full(z)
                with torch.no_grad():
                    f = float(cost(x, y)[0])
                    grad = cost.gradient(x, y)[0].reshape(-1).numpy()
                    cache.update(key=key, f=f, grad=grad, cons=_dense_constraints(problem, x, y))
            return cache

        def fun(z):
            c = evaluate(z)
            return c["f"], c["grad"]

        if problem.equalities:
            constraints.append(
                {
                    "type": "eq",
                    "fun": lambda z: evaluate(z)["cons"][0],
                    "jac": lambda z: evaluate(z)["cons"][1],
                }
            )
        if problem.inequalities:
            constraints.append(
                {
                    "type": "ineq",
                    "fun": lambda z: -evaluate(z)["cons"][2],
                    "jac": lambda z: -evaluate(z)["cons"][3],
                }
            )
    else:
        raise ConfigError(f"callbacks must be 'auto', 'quadratic' or 'torch', got {callbacks!r}")
    if options is None:
        options = (
            {"maxiter": 3000, "ftol": 1e-12}
            if method == "SLSQP"
            else {"maxiter": 5000, "gtol": 1e-12, "xtol": 1e-14}
        )
    start, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():  # scipy's own chatter about its iterations only
        warnings.filterwarnings("ignore", category=scipy.optimize.OptimizeWarning)
        warnings.filterwarnings("ignore", category=RuntimeWarning, module=r"scipy\.")
        res = scipy.optimize.minimize(
            fun, z0, jac=True, method=method, constraints=constraints, options=options
        )
    seconds = time.perf_counter() - start
    cpu_seconds = time.process_time() - cpu
    x = full(res.x)[0]
    with torch.no_grad():
        objective = float(cost(x[None], y)[0])
    return {
        "x": x,
        "objective": objective,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "iterations": int(getattr(res, "nit", -1)),
        "success": bool(res.success),
        "message": str(res.message),
    }


# ------------------------------------------------------------------------------------------
# benchmarks
# ------------------------------------------------------------------------------------------


def _best_time(fn, repeats: int) -> tuple[float, float, Any]:
    """Fastest wall time of ``repeats`` calls, the CPU time of that call, and its result."""
    best, best_cpu, out = math.inf, math.inf, None
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        out = fn()
        wall = time.perf_counter() - start
        if wall < best:
            best, best_cpu = wall, time.process_time() - cpu
    return best, best_cpu, out


def bench_plan(
    sizes: Sequence[tuple[int, int]] = DEFAULT_SIZES,
    *,
    repeats: int = 3,
    scipy_max_vars: int = 400,
    options: PlanOptions | dict | None = None,
    threads: int | None = 1,
) -> list[dict[str, Any]]:
    """Time :func:`plan` (and SLSQP where ``T n ≤ scipy_max_vars``) on :func:`arm_problem`.

    Args:
        sizes: ``(n, T)`` pairs.
        repeats: runs of the planner per size (the fastest counts; SLSQP runs once).
        scipy_max_vars: largest ``T n`` solved with SLSQP (it is ``O((T n)^3)`` per
            iteration); larger sizes get ``scipy_s = None``.
        options: planner options.
        threads: torch intra-op threads during the benchmark (restored afterwards; SLSQP is
            single-threaded, and small-tensor work is fastest on one thread); ``None`` keeps
            the current setting.

    Returns:
        One row per size: ``{"problem", "T", "n", "ours_s", "scipy_s", "speedup",
        "objective_rel_diff", "ours_cpu_s", "scipy_cpu_s", "ours_objective",
        "scipy_objective", "ours_iterations", "scipy_iterations", "converged"}`` (times in
        seconds, wall clock unless ``_cpu_``; scipy entries ``None`` where skipped).
    """
    with torch_threads(threads):
        return [_bench_one(n, horizon, repeats, scipy_max_vars, options) for n, horizon in sizes]


def _bench_one(n, horizon, repeats, scipy_max_vars, options) -> dict[str, Any]:
    cost, problem, x0, y = arm_problem(horizon, n)
    plan(cost, problem, x0, y, options)  # warm-up (allocations, caches)
    ours_s, ours_cpu, result = _best_time(lambda: plan(cost, problem, x0, y, options), repeats)
    ours_obj = float(result.objective[0])
    row: dict[str, Any] = {
        "problem": f"arm{n}_T{horizon}",
        "T": horizon,
        "n": n,
        "ours_s": ours_s,
        "scipy_s": None,
        "speedup": None,
        "objective_rel_diff": None,
        "ours_cpu_s": ours_cpu,
        "scipy_cpu_s": None,
        "ours_objective": ours_obj,
        "scipy_objective": None,
        "ours_iterations": int(result.iterations[0]),
        "scipy_iterations": None,
        "converged": bool(result.converged[0]),
    }
    if horizon * n <= scipy_max_vars:
        ref = scipy_plan(cost, problem, x0[0], y[0], method="SLSQP")
        row.update(
            scipy_s=ref["seconds"],
            scipy_cpu_s=ref["cpu_seconds"],
            speedup=ref["seconds"] / ours_s,
            scipy_objective=ref["objective"],
            objective_rel_diff=abs(ours_obj - ref["objective"]) / max(1.0, abs(ref["objective"])),
            scipy_iterations=ref["iterations"],
        )
    return row


def bench_banded_solve(
    sizes: Sequence[tuple[int, int, int]] = (
        (1, 50, 7),
        (8, 50, 7),
        (1, 1000, 7),
        (8, 1000, 7),
        (64, 200, 7),
    ),
    *,
    order: int = 2,
    backends: Sequence[str] = ("scipy", "torch"),
    repeats: int = 3,
    device: str | torch.device = "cpu",
) -> list[dict[str, Any]]:
    """Time the Cholesky solve of random SPD block-banded systems per backend.

    Args:
        sizes: ``(B, T, n)`` triples.
        order: block bandwidth ``k``.
        backends: backends of :meth:`BlockBandedMatrix.solve`.
        repeats: the fastest of this many runs counts.
        device: where the matrices live.

    Returns:
        Rows ``{"B", "T", "n", "order", "backend", "seconds", "max_abs_diff"}`` where
        ``max_abs_diff`` compares with the first backend.
    """
    rows = []
    gen = torch.Generator().manual_seed(0)
    for b, horizon, n in sizes:
        k1 = order + 1
        jac = torch.randn(b, horizon, k1 * n, k1 * n, generator=gen, dtype=torch.float64)
        blocks = (jac.transpose(-1, -2) @ jac).reshape(b, horizon, k1, n, k1, n)
        steps = torch.arange(1, horizon + 1)
        index = (steps[:, None] + torch.arange(-order, 1)[None, :]).clamp(min=0)
        mat = BlockBandedMatrix.zeros(b, horizon, n, order, device=device)
        mat.add_window_blocks(blocks.to(device), index)
        mat.add_diagonal(1.0)
        rhs = torch.randn(b, horizon, n, generator=gen, dtype=torch.float64).to(device)
        ref = None
        for backend in backends:
            seconds, _, (z, _ok) = _best_time(
                lambda m=mat, r=rhs, be=backend: m.solve(r, be), repeats
            )
            diff = 0.0 if ref is None else float((z - ref).abs().max())
            ref = z if ref is None else ref
            rows.append(
                {
                    "B": b,
                    "T": horizon,
                    "n": n,
                    "order": order,
                    "backend": backend,
                    "seconds": seconds,
                    "max_abs_diff": diff,
                }
            )
    return rows

"""Benchmarks of the planner against :func:`scipy.optimize.minimize` (SLSQP).

:func:`bench_plan` solves a 7-DoF reaching problem (acceleration cost, goal target, a via
point and a rest condition as equality constraints, joint limits as inequalities, some of
them active) with :func:`~torchikkt.plan.plan` and, where it is small enough, with SLSQP.
SLSQP gets exact analytic gradients and constant constraint Jacobians (dense numpy arrays of
the same quadratic program, built once outside the timing), so its time is its own.

:func:`bench_banded_solve` times the banded solver backends; the SLSQP reference is
:func:`torchikkt.bench.scipy_reference.scipy_plan`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import torch

from .._threads import torch_threads
from ..plan.banded import BlockBandedMatrix
from ..plan.solver import PlanOptions, plan
from ..tasks.arm import arm_problem
from .scipy_reference import scipy_plan

__all__ = [
    "DEFAULT_SIZES",
    "bench_banded_solve",
    "bench_plan",
]

DEFAULT_SIZES: tuple[tuple[int, int], ...] = ((7, 50), (7, 100), (7, 200), (7, 500), (7, 1000))
"""Default ``(n, T)`` of :func:`bench_plan`: the 7-DoF problem, then the series in ``T``."""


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

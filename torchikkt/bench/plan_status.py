"""``torchikkt bench plan --suite precision|infeasible``: what the planner's statuses cost and mean.

:func:`bench_precision` plans the same scenes in float64 and float32 and compares the
objectives (both evaluated in float64) and trajectories: the float32 plans hold only the
tolerances float32 can reach and say so (status ``precision_limited``). :func:`bench_infeasible`
times how long an infeasible plan takes to report ``infeasible`` (the rows ``infeasible
T=20``), beside CasADi + IPOPT's ``Infeasible_Problem_Detected`` and the planner without its
infeasibility check (``tolerances.infeasible_steps = 0``: it ends ``stalled``).

Timing: the fastest of ``repeats`` runs of a prepared :class:`~torchikkt.plan.Planner`
after one warm-up solve (IPOPT: one solver built once, a warm-up solve, scene after scene).
"""

from __future__ import annotations

import math
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._threads import torch_threads
from ..errors import ConfigError, PlanNotConvergedWarning
from ..plan.solver import Planner, PlanOptions
from ..tasks.arm import arm_problem
from ..tasks.iiwa import iiwa_task
from .ipopt import IpoptReference

__all__ = [
    "BATCH_KEYS",
    "INFEASIBLE_KEYS",
    "INFEASIBLE_PROBLEMS",
    "PRECISION_KEYS",
    "PRECISION_PROBLEMS",
    "bench_batch_with_infeasible",
    "bench_infeasible",
    "bench_precision",
    "infeasible_problem",
]

PRECISION_KEYS = (
    "problem",
    "T",
    "B",
    "f64_s",
    "f32_s",
    "f64_status",
    "f32_status",
    "rel_objective",
    "max_dx",
)
"""The keys printed by ``bench plan --suite precision`` (rows have more)."""

PRECISION_PROBLEMS: tuple[tuple[str, int, int], ...] = (
    ("iiwa7_reach_plane", 20, 4),
    ("arm7", 50, 4),
)
"""``(problem, T, B)`` rows of :func:`bench_precision`."""

INFEASIBLE_KEYS = (
    "problem",
    "T",
    "B",
    "ours_s",
    "ours_status",
    "ours_steps",
    "ipopt_s",
    "ipopt_status",
    "unchecked_s",
    "unchecked_status",
)
"""The keys printed by ``bench plan --suite infeasible`` (rows have more)."""

INFEASIBLE_PROBLEMS: tuple[tuple[str, int, int], ...] = (
    ("arm7_via_beyond_limit", 20, 3),
    ("iiwa7_plane_out_of_reach", 20, 3),
)
"""``(problem, T, B)`` rows of :func:`bench_infeasible`: the "infeasible T=20" rows."""


BATCH_KEYS = (
    "problem",
    "T",
    "B",
    "infeasible",
    "ours_ms_per_scene",
    "ours_cpu_ms_per_scene",
    "unchecked_ms_per_scene",
    "unchecked_cpu_ms_per_scene",
    "ours_steps",
    "unchecked_steps",
)
"""The keys of :func:`bench_batch_with_infeasible`'s rows."""


def infeasible_problem(name: str, horizon: int, batch: int):
    """An infeasible variant of a bench problem: ``(cost, problem, x0, y)``.

    ``"arm7_via_beyond_limit"``: :func:`~torchikkt.tasks.arm_problem` with the via point of
    joint 1 at 1.15, beyond its limit 1.1 (affine constraints). ``"iiwa7_plane_out_of_reach"``:
    :func:`~torchikkt.tasks.iiwa_task` with the contact plane 1.5 m up, beyond the iiwa7's
    reach (nonlinear constraints).

    Raises:
        ConfigError: an unknown name.
    """
    if name == "arm7_via_beyond_limit":
        cost, problem, x0, y = arm_problem(horizon, 7, batch=batch, seed=1)
        y = y.clone()
        y[:, 8] = 1.15
        return cost, problem, x0, y
    if name == "iiwa7_plane_out_of_reach":
        cost, problem, x0, y = iiwa_task(horizon, batch)
        y = y.clone()
        y[:, 3] = 1.5
        return cost, problem, x0, y
    raise ConfigError(
        f"unknown infeasible bench problem {name!r}; known: "
        f"{', '.join(p for p, _, _ in INFEASIBLE_PROBLEMS)}"
    )


def _feasible_problem(name: str, horizon: int, batch: int):
    if name == "arm7":
        return arm_problem(horizon, 7, batch=batch)
    if name == "iiwa7_reach_plane":
        return iiwa_task(horizon, batch)
    raise ConfigError(f"unknown bench problem {name!r}; known: arm7, iiwa7_reach_plane")


def _timed(planner: Planner, x0, y, repeats: int, warm: bool = True):
    """The fastest of ``repeats`` solves after a warm-up (``warm``): ``(seconds, cpu seconds,
    result)``."""
    best, best_cpu, out = math.inf, math.inf, None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlanNotConvergedWarning)
        if warm:
            planner.solve(x0, y)
        for _ in range(repeats):
            start, cpu = time.perf_counter(), time.process_time()
            got = planner.solve(x0, y)
            wall = time.perf_counter() - start
            if wall < best:
                best, best_cpu, out = wall, time.process_time() - cpu, got
    return best, best_cpu, out


def _statuses(status: Sequence[str]) -> str:
    """``("converged", "converged", "stalled")`` as ``"2 converged, 1 stalled"``."""
    return ", ".join(f"{v} {k}" for k, v in Counter(status).items())


def bench_precision(
    problems: Sequence[tuple[str, int, int]] = PRECISION_PROBLEMS,
    *,
    repeats: int = 3,
    threads: int | None = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """float32 against float64 plans of the same scenes (default options).

    Returns:
        One row per problem with the keys of :data:`PRECISION_KEYS`: ``f64_s`` / ``f32_s``
        seconds per batch, the statuses counted, ``rel_objective`` the worst scene's
        ``(f(x32) - f(x64)) / |f(x64)|`` (both in float64), ``max_dx`` the largest
        ``|x32 - x64|``; and ``f32_tolerances`` (what float32 was held to), ``f32_steps``,
        ``f64_steps``.
    """
    rows = []
    with torch_threads(threads):
        for name, horizon, batch in problems:
            cost, problem, x0, y = _feasible_problem(name, horizon, batch)
            planner = Planner(cost, problem, PlanOptions())
            f64_s, _, r64 = _timed(planner, x0, y, repeats)
            f32_s, _, r32 = _timed(planner, x0.float(), y.float(), repeats)
            with torch.no_grad():
                f64 = cost(r64.x, y).detach()
                f32 = cost(r32.x.double(), y).detach()
            row = {
                "problem": name,
                "T": horizon,
                "B": batch,
                "f64_s": f64_s,
                "f32_s": f32_s,
                "f64_status": _statuses(r64.status),
                "f32_status": _statuses(r32.status),
                "rel_objective": float(((f32 - f64) / f64.abs().clamp(min=1e-12)).max()),
                "max_dx": float((r32.x.double() - r64.x).abs().max()),
                "f32_tolerances": list(r32.tolerances),
                "f32_steps": int(r32.iterations.sum()),
                "f64_steps": int(r64.iterations.sum()),
            }
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


def bench_infeasible(
    problems: Sequence[tuple[str, int, int]] = INFEASIBLE_PROBLEMS,
    *,
    repeats: int = 3,
    threads: int | None = 1,
    unchecked: bool = True,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """How long an infeasible plan takes to say so: ours, IPOPT, ours without the check.

    Args:
        problems: ``(name, T, B)`` of :func:`infeasible_problem`.
        repeats: timed runs (the fastest counts) after a warm-up.
        threads: torch intra-op threads during the run (restored afterwards).
        unchecked: also time the planner with ``tolerances.infeasible_steps = 0`` (one run:
            it takes seconds to end ``stalled``); ``unchecked_*`` keys are None otherwise.
        progress: called with each row as soon as it is measured.

    Returns:
        One row per problem with the keys of :data:`INFEASIBLE_KEYS` (``ours_s``, ``ipopt_s``
        and ``unchecked_s`` wall seconds for the whole batch, statuses counted,
        ``ours_steps`` the steps summed over scenes) and ``ours_cpu_s``,
        ``ipopt_iterations``, ``unchecked_steps``, ``message`` (the first scene's).

    Raises:
        MissingDependencyError: CasADi is not installed (``pip install 'torchikkt[bench]'``).
    """
    rows = []
    with torch_threads(threads):
        for name, horizon, batch in problems:
            cost, problem, x0, y = infeasible_problem(name, horizon, batch)
            ours_s, ours_cpu, res = _timed(Planner(cost, problem), x0, y, repeats)
            ref = IpoptReference(cost, problem, scene_dim=y.shape[1])
            ref.solve(x0[0], y[0])  # warm-up
            start = time.perf_counter()
            sols = [ref.solve(x0[b], y[b]) for b in range(batch)]
            ipopt_s = time.perf_counter() - start
            row: dict[str, Any] = {
                "problem": name,
                "T": horizon,
                "B": batch,
                "ours_s": ours_s,
                "ours_status": _statuses(res.status),
                "ours_steps": int(res.iterations.sum()),
                "ipopt_s": ipopt_s,
                "ipopt_status": _statuses([s["status"] for s in sols]),
                "unchecked_s": None,
                "unchecked_status": None,
                "ours_cpu_s": ours_cpu,
                "ipopt_iterations": sum(s["iterations"] for s in sols),
                "unchecked_steps": None,
                "message": res.messages[0],
            }
            if unchecked:
                off = PlanOptions(tolerances={"infeasible_steps": 0})
                un_s, _, un = _timed(Planner(cost, problem, off), x0, y, 1, warm=False)
                row.update(
                    unchecked_s=un_s,
                    unchecked_status=_statuses(un.status),
                    unchecked_steps=int(un.iterations.sum()),
                )
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


BATCHES = (64, 1024)
"""Default ``B`` of :func:`bench_batch_with_infeasible`."""


def bench_batch_with_infeasible(
    batches: Sequence[int] = BATCHES,
    *,
    draw: int = 1024,
    threads: int | None = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """What infeasible scenes cost a batch: the first ``B`` scenes of
    ``arm_problem(50, 7, batch=1024, seed=1)`` in one call (scenes 839 and 967 are
    infeasible, so ``B = 1024`` holds two), with the check and without it
    (``tolerances.infeasible_steps = 0``: they stall and keep the batch iterating).

    Returns:
        One row per ``B`` with the keys of :data:`BATCH_KEYS` (milliseconds per scene, wall
        and CPU, of one solve after a warm-up; steps summed over scenes).
    """
    # the same 1024 scenes whichever rows run (``draw``: how many are drawn; a batch of B
    # plans the first B of them)
    cost, problem, x0, y = arm_problem(50, 7, batch=max(draw, *batches), seed=1)
    rows = []
    with torch_threads(threads):
        for batch in batches:
            row: dict[str, Any] = {"problem": "arm7", "T": 50, "B": batch}
            for key, opts in (
                ("ours", PlanOptions()),
                ("unchecked", PlanOptions(tolerances={"infeasible_steps": 0})),
            ):
                wall, cpu, res = _timed(Planner(cost, problem, opts), x0[:batch], y[:batch], 1)
                row[f"{key}_ms_per_scene"] = 1e3 * wall / batch
                row[f"{key}_cpu_ms_per_scene"] = 1e3 * cpu / batch
                row[f"{key}_steps"] = int(res.iterations.sum())
                if key == "ours":
                    row["infeasible"] = sum(s == "infeasible" for s in res.status)
            rows.append({k: row[k] for k in BATCH_KEYS})
            if progress is not None:
                progress(rows[-1])
    return rows

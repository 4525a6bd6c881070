"""FK planning on drawn scenes: the planner against CasADi + IPOPT and FATROP.

:func:`bench_fk` runs :func:`~torchikkt.tasks.reach_touch_task` (a reach with a plane
contact on the iiwa7, Panda or UR5e; scenes drawn from wide or narrow seeded
distributions, never chosen) for each ``(arm, spread, T, B)`` row of :data:`FK_ROWS`:

* ``B = 1``: ``scenes`` scenes solved one at a time by each solver (ours: one
  :class:`~torchikkt.plan.Planner` built once, as the CasADi solvers are);
* ``B > 1``: ours solves the ``B`` scenes in one batched call; IPOPT and FATROP solve them
  one after another (one solver object each, scene data as parameters).

Ours runs twice: with the given options (``ours_*``, the augmented Lagrangian by default) and
with ``method="interior"`` (``ipm_*``, the primal-dual interior-point method), so one run
compares both with IPOPT.

Every solver starts from the same start (``x_0`` repeated) with its tolerance at 1e-10
(ours: ``tol_stationarity`` 1e-9, ``tol_violation`` 1e-10, the defaults); the objectives
compared are our cost at each solution. A scene where ours ends above the better peer by
more than ``rtol`` (1e-6) relative is counted in ``worse`` and listed in
``worse_scenes``. Times exclude the builds (``ipopt_build_s``, ``fatrop_build_s``) and one
warm-up solve of another scene (its draw is seeded apart).

:func:`bench_device` is the ``--device`` row: ``B = 1024`` scenes (``batch``) in one call
on a device, with IPOPT on the first few scenes to check the objectives.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._threads import torch_threads
from ..errors import ConfigError
from ..plan.solver import Planner, PlanOptions
from ..tasks.scenes import reach_touch_task
from .ipopt import IpoptReference, require_casadi
from .ocp import FatropReference

__all__ = ["DEVICE_KEYS", "FK_KEYS", "FK_ROWS", "bench_device", "bench_fk"]

FK_ROWS: tuple[tuple[str, str, int, int], ...] = tuple(
    [(arm, spread, t, b) for arm in ("iiwa7", "panda", "ur5e") for spread in ("wide", "narrow")
     for t, b in ((20, 1), (50, 8))]
    + [(arm, "wide", t, b) for arm in ("iiwa7", "panda", "ur5e") for t, b in ((100, 8), (30, 64))]
)  # fmt: skip
"""Default ``(arm, spread, T, B)`` rows of :func:`bench_fk`."""

FK_KEYS = (
    "problem",
    "T",
    "B",
    "scenes",
    "ours_s",
    "ipopt_s",
    "fatrop_s",
    "ratio",
    "fatrop_ratio",
    "rel_median",
    "rel_worst",
    "worse",
    "ours_iterations",
    "ipopt_iterations",
    "fatrop_iterations",
    "ipm_s",
    "ipm_ratio",
    "ipm_iterations",
    "ipm_worse",
)
"""The keys printed by ``bench plan --suite fk`` (every row has more, see :func:`bench_fk`)."""

DEVICE_KEYS = (
    "problem",
    "device",
    "T",
    "B",
    "ours_total_s",
    "ours_s",
    "ours_converged",
    "ours_iterations",
    "checked",
    "rel_worst",
    "ipopt_s",
)
"""The keys printed by ``bench plan --device``."""


def _rel(f: torch.Tensor, ref: torch.Tensor) -> list[float]:
    return ((f - ref) / ref.abs().clamp(min=1e-12)).tolist()


def _peer_run(ref, x0: torch.Tensor, y: torch.Tensor) -> list[dict[str, Any]]:
    return [ref.solve(x0[b], y[b]) for b in range(x0.shape[0])]


def _ours_run(planner: Planner, x0: torch.Tensor, y: torch.Tensor, batch: int):
    """A planner's plans of the row's scenes: one at a time (``B = 1``) or in one call.

    Returns:
        ``x``, iterations (sum), converged scenes, worst violation, total seconds and the
        per-scene seconds (``B = 1``; else empty).
    """
    times: list[float] = []
    if batch == 1:
        parts = []
        for b in range(x0.shape[0]):
            start = time.perf_counter()
            parts.append(planner.solve(x0[b : b + 1], y[b : b + 1]))
            times.append(time.perf_counter() - start)
        x = torch.cat([r.x for r in parts])
        iters = sum(int(r.iterations.sum()) for r in parts)
        conv = sum(int(r.converged.sum()) for r in parts)
        viol = max(float(r.violation.max()) for r in parts)
        return x, iters, conv, viol, sum(times), times
    start = time.perf_counter()
    res = planner.solve(x0, y)
    total = time.perf_counter() - start
    x, iters = res.x, int(res.iterations.sum())
    return x, iters, int(res.converged.sum()), float(res.violation.max()), total, times


def _run_columns(
    prefix: str, total: float, times: list[float], iters: int, conv: int, viol: float,
    f: torch.Tensor, count: int,
) -> dict[str, Any]:  # fmt: skip
    """The columns of one of our methods' runs (``ours_*`` the default, ``ipm_*`` the interior
    point): time per scene, total, median and worst scene, iterations, converged, the largest
    violation and the summed objective."""
    return {
        f"{prefix}_s": total / count,
        f"{prefix}_total_s": total,
        f"{prefix}_median_s": statistics.median(times) if times else None,
        f"{prefix}_worst_s": max(times) if times else None,
        f"{prefix}_iterations": iters,
        f"{prefix}_converged": conv,
        f"{prefix}_violation": viol,
        f"{prefix}_objective": float(f.sum()),
    }


def _fk_row(
    arm: str, spread: str, horizon: int, batch: int, scenes: int, seed: int, rtol: float,
    options: PlanOptions | dict | None,
) -> dict[str, Any]:  # fmt: skip
    count = scenes if batch == 1 else batch
    cost, problem, x0, y = reach_touch_task(arm, horizon, count, spread=spread, seed=seed)
    _, _, wx0, wy = reach_touch_task(arm, horizon, 1, spread=spread, seed=seed + 10_000)
    planner = Planner(cost, problem, dataclasses.replace(PlanOptions.coerce(options), warn=False))
    planner.solve(wx0, wy)  # warm-up: the scene-independent preparation
    ipopt = IpoptReference(cost, problem, scene_dim=4)
    ipopt.solve(wx0[0], wy[0])
    fatrop = FatropReference(cost, problem, scene_dim=4)
    fatrop.solve(wx0[0], wy[0])
    x_ours, iters, conv, viol, ours_total, ours_times = _ours_run(planner, x0, y, batch)
    ipm = Planner(cost, problem, dataclasses.replace(planner.options, method="interior"))
    ipm.solve(wx0, wy)
    x_ipm, ipm_it, ipm_conv, ipm_viol, ipm_total, ipm_times = _ours_run(ipm, x0, y, batch)
    sols = {"ipopt": _peer_run(ipopt, x0, y), "fatrop": _peer_run(fatrop, x0, y)}
    with torch.no_grad():
        f_ours = cost(x_ours, y).detach()
        f_ipm = cost(x_ipm, y).detach()
        f_peer = {k: cost(torch.stack([s["x"] for s in v]), y).detach() for k, v in sols.items()}
        v_peer = {
            k: float(
                problem.evaluate_constraints(torch.stack([s["x"] for s in v]), y, jacobian=False)
                .max_violation()
                .max()
            )
            for k, v in sols.items()
        }
    best = torch.minimum(f_peer["ipopt"], f_peer["fatrop"])
    rel_best = _rel(f_ours, best)
    worse = [(b, r) for b, r in enumerate(rel_best) if r > rtol]
    row: dict[str, Any] = {
        "problem": f"fk_{arm}_{spread}",
        "arm": arm,
        "spread": spread,
        "seed": seed,
        "T": horizon,
        "B": batch,
        "scenes": count,
        "n": problem.state_dim,
        **_run_columns("ours", ours_total, ours_times, iters, conv, viol, f_ours, count),
        "rel_median": statistics.median(rel_best),
        "rel_worst": max(rel_best),
        "worse": len(worse),
        "worse_scenes": [{"scene": b, "rel_diff": r} for b, r in worse],
    }
    for name, ref in (("ipopt", ipopt), ("fatrop", fatrop)):
        times = [s["seconds"] for s in sols[name]]
        total = sum(times)
        rel = _rel(f_ours, f_peer[name])
        row.update(
            {
                f"{name}_s": total / count,
                f"{name}_total_s": total,
                f"{name}_median_s": statistics.median(times),
                f"{name}_worst_s": max(times),
                f"{name}_iterations": sum(s["iterations"] for s in sols[name]),
                f"{name}_succeeded": sum(int(s["success"]) for s in sols[name]),
                f"{name}_violation": v_peer[name],
                f"{name}_objective": float(f_peer[name].sum()),
                f"{name}_build_s": ref.build_seconds,
                f"rel_vs_{name}_median": statistics.median(rel),
                f"rel_vs_{name}_worst": max(rel),
            }
        )
    rel_ipm = _rel(f_ipm, best)
    row.update(
        {
            **_run_columns("ipm", ipm_total, ipm_times, ipm_it, ipm_conv, ipm_viol, f_ipm, count),
            "ipm_rel_median": statistics.median(rel_ipm),
            "ipm_rel_worst": max(rel_ipm),
            "ipm_worse": sum(r > rtol for r in rel_ipm),
            "ipm_ratio": row["ipopt_total_s"] / ipm_total,
        }
    )
    row["ratio"] = row["ipopt_total_s"] / ours_total
    row["fatrop_ratio"] = row["fatrop_total_s"] / ours_total
    return row


def bench_fk(
    rows: Sequence[tuple[str, str, int, int]] = FK_ROWS,
    *,
    scenes: int = 8,
    seed: int = 0,
    rtol: float = 1e-6,
    options: PlanOptions | dict | None = None,
    threads: int | None = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """The planner against IPOPT and FATROP on drawn FK scenes (module docstring).

    Args:
        rows: ``(arm, spread, T, B)``; arms of :data:`~torchikkt.tasks.scenes.ARMS`,
            spreads ``"wide"`` / ``"narrow"``.
        scenes: scenes of a ``B = 1`` row (solved one at a time).
        seed: seed of the scene draws (the same for every row).
        rtol: relative objective difference counted as ours being worse.
        options: planner options.
        threads: torch intra-op threads (IPOPT, FATROP and MUMPS run on one).
        progress: called with each row as soon as it is measured.

    Returns:
        One row per entry: ``problem`` (``fk_<arm>_<spread>``), ``T``, ``B``, ``scenes``;
        for ours, ``ipopt`` and ``fatrop``: ``*_s`` (seconds per scene: total / scenes),
        ``*_total_s``, ``*_median_s`` and ``*_worst_s`` (per-scene solve times; ours only
        where ``B = 1``, else None), ``*_iterations`` (sums), ``*_converged`` /
        ``*_succeeded``, ``*_violation`` (worst), ``*_objective`` (sums of our cost);
        ``ratio`` / ``fatrop_ratio`` (peer total / ours), ``rel_vs_ipopt_median``,
        ``rel_vs_ipopt_worst`` (and FATROP's): ``(f_ours - f_peer) / |f_peer|`` over the
        scenes; ``rel_median``, ``rel_worst`` against the better peer per scene;
        ``worse`` and ``worse_scenes`` (ours above the better peer by > ``rtol``);
        ``ipopt_build_s``, ``fatrop_build_s``; ``ipm_*``: the same planner with
        ``method="interior"`` (:mod:`torchikkt.plan.interior`; ``ipm_s``, ``ipm_total_s``,
        ``ipm_median_s``, ``ipm_worst_s``, ``ipm_iterations``, ``ipm_converged``,
        ``ipm_violation``, ``ipm_objective``, ``ipm_rel_median``, ``ipm_rel_worst`` and
        ``ipm_worse`` against the better peer, ``ipm_ratio`` = IPOPT total / its total).

    Raises:
        MissingDependencyError: CasADi is not installed.
        ConfigError: an unknown arm or spread.
    """
    require_casadi()
    out = []
    with torch_threads(threads):
        for arm, spread, horizon, batch in rows:
            row = _fk_row(arm, spread, horizon, batch, scenes, seed, rtol, options)
            out.append(row)
            if progress is not None:
                progress(row)
    return out


def bench_device(
    device: str = "cuda",
    *,
    batch: int = 1024,
    horizon: int = 30,
    arm: str = "iiwa7",
    spread: str = "wide",
    check: int = 8,
    seed: int = 0,
    options: PlanOptions | dict | None = None,
    threads: int | None = 1,
) -> dict[str, Any]:
    """``B`` drawn FK scenes planned in one call on ``device``; IPOPT checks ``check``.

    The planner is built once and warmed up on the device (one solve of 2 other scenes);
    the row times one batched solve of all ``batch`` scenes. IPOPT (on the CPU) solves the
    first ``check`` scenes for ``rel_worst`` (ours against IPOPT, our cost at each) and
    ``ipopt_s`` (its mean seconds per scene).

    Returns:
        A row with :data:`DEVICE_KEYS` and ``ours_violation``, ``worse`` (checked scenes
        ours is above IPOPT by > 1e-6 relative), ``device_name``.

    Raises:
        ConfigError: a device torch cannot use (the message names it), ``batch`` below 1.
        MissingDependencyError: CasADi is not installed.
    """
    if batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {batch}")
    try:
        dev = torch.device(device)
        torch.zeros(1, device=dev)
    except (RuntimeError, AssertionError) as err:
        raise ConfigError(
            f"device {device!r} is not available to torch here ({err}); run with --device cpu "
            "or on a machine with that device"
        ) from err
    require_casadi()
    with torch_threads(threads):
        cost, problem, x0, y = reach_touch_task(arm, horizon, batch, spread=spread, seed=seed)
        _, _, wx0, wy = reach_touch_task(arm, horizon, 2, spread=spread, seed=seed + 10_000)
        opts = dataclasses.replace(PlanOptions.coerce(options), warn=False)
        planner = Planner(cost.to(dev), problem, opts)
        planner.solve(wx0.to(dev), wy.to(dev))
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        start = time.perf_counter()
        res = planner.solve(x0.to(dev), y.to(dev))
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        total = time.perf_counter() - start
        k = min(check, batch)
        ref = IpoptReference(cost, problem, scene_dim=4)
        sols = _peer_run(ref, x0[:k], y[:k])
        with torch.no_grad():
            f_ours = cost.cpu()(res.x[:k].cpu(), y[:k]).detach()
            f_ipopt = cost(torch.stack([s["x"] for s in sols]), y[:k]).detach()
    rel = _rel(f_ours, f_ipopt)
    return {
        "problem": f"fk_{arm}_{spread}",
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "T": horizon,
        "B": batch,
        "ours_total_s": total,
        "ours_s": total / batch,
        "ours_converged": int(res.converged.sum()),
        "ours_iterations": int(res.iterations.sum()),
        "ours_violation": float(res.violation.max()),
        "checked": k,
        "rel_worst": max(rel) if rel else math.nan,
        "worse": sum(r > 1e-6 for r in rel),
        "ipopt_s": sum(s["seconds"] for s in sols) / max(k, 1),
    }

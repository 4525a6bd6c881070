"""``torchikkt bench plan``: the planner against CasADi + IPOPT on the same problems.

:func:`bench_plan_ipopt` solves each problem with a :class:`~torchikkt.plan.Planner` (built
once, solved after a warm-up solve that prepares it) and with
:class:`~torchikkt.plan.ipopt.IpoptReference` (the same objective and constraints built
symbolically in CasADi; exact Hessian, MUMPS, tol 1e-10, one thread), from the same start
(the start state repeated over the horizon). Problems:

- ``arm7`` at ``T = 50, 200, 1000``: :func:`~torchikkt.plan.arm_problem` (joint space,
  acceleration cost, goal, via point and rest equalities, joint limits partly active);
- ``arm7`` at ``T = 50`` with ``B = 64`` scenes: ours batched in one call; IPOPT one solver
  built once, the scenes solved one after another (its build time is ``ipopt_build_s``);
- ``iiwa7_reach_plane`` (:func:`iiwa_task`): the shipped iiwa7 with forward kinematics,
  ``T = 30``, 8 scenes, and ``T = 20``, 4 scenes (ours batched; the second is the issue's
  "4 scenes of a 7-DoF FK task at T = 20": its total time is ``ours_total_s``).

Timing: the fastest of ``repeats`` runs after one warm-up run, for both solvers.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._threads import torch_threads
from ..errors import ConfigError
from ..plan.solver import Planner, PlanOptions
from ..tables import print_header, print_row
from ..tasks.arm import arm_problem
from ..tasks.iiwa import iiwa_task
from .ipopt import IpoptReference, require_casadi
from .ocp import FatropReference
from .registry import register_benchmark
from .scipy_reference import scipy_plan

__all__ = [
    "BENCH_KEYS",
    "MINIMA_KEYS",
    "PROBLEMS",
    "SUITES",
    "bench_plan_ipopt",
    "compare_minima",
]

BENCH_KEYS = (
    "problem",
    "T",
    "B",
    "ours_s",
    "ipopt_s",
    "ratio",
    "objective_rel_diff",
    "ours_steps",
    "ipopt_iterations",
)
"""The keys every row of :func:`bench_plan_ipopt` has (a contract; rows add more)."""

PROBLEMS: tuple[tuple[str, int, int], ...] = (
    ("arm7", 50, 1),
    ("arm7", 200, 1),
    ("arm7", 1000, 1),
    ("arm7", 50, 64),
    ("iiwa7_reach_plane", 30, 8),
    ("iiwa7_reach_plane", 20, 4),
)
"""Default ``(problem, T, B)`` rows of :func:`bench_plan_ipopt`."""


def _make(name: str, horizon: int, batch: int):
    if name == "arm7":
        return arm_problem(horizon, 7, batch=batch)
    if name == "iiwa7_reach_plane":
        return iiwa_task(horizon, batch)
    raise ConfigError(f"unknown bench problem {name!r}; known: arm7, iiwa7_reach_plane")


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    best, out = math.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        got = fn()
        wall = time.perf_counter() - start
        if wall < best:
            best, out = wall, got
    return best, out


def _row(name, horizon, batch, repeats, options, slsqp_max_vars) -> dict[str, Any]:
    cost, problem, x0, y = _make(name, horizon, batch)
    n = problem.state_dim
    opts = PlanOptions.coerce(options)
    planner = Planner(cost, problem, opts)  # built once, like the IPOPT solver
    planner.solve(x0, y)  # warm-up: lazy imports, the scene-independent preparation
    ours_s, result = _best(lambda: planner.solve(x0, y), repeats)
    ref = IpoptReference(cost, problem, scene_dim=y.shape[1])
    ref.solve(x0[0], y[0])  # warm-up: plugin load

    def ipopt_all():
        return [ref.solve(x0[b], y[b]) for b in range(batch)]

    ipopt_s, sols = _best(ipopt_all, repeats)
    with torch.no_grad():
        x_ipopt = torch.stack([s["x"] for s in sols])
        f_ipopt = cost(x_ipopt, y).detach()
        f_ours = cost(result.x, y).detach()
        viol_ipopt = problem.evaluate_constraints(x_ipopt, y, jacobian=False).max_violation()
    rel = (f_ours - f_ipopt) / f_ipopt.abs().clamp(min=1e-12)
    row: dict[str, Any] = {
        "problem": name,
        "T": horizon,
        "B": batch,
        "ours_s": ours_s / batch,
        "ipopt_s": ipopt_s / batch,
        "ratio": ipopt_s / ours_s,
        "objective_rel_diff": float(rel.max()),
        "ours_steps": int(result.iterations.sum()),
        "ipopt_iterations": sum(s["iterations"] for s in sols),
        "n": n,
        "ours_total_s": ours_s,
        "ipopt_total_s": ipopt_s,
        "ipopt_build_s": ref.build_seconds,
        "ours_converged": int(result.converged.sum()),
        "ipopt_succeeded": sum(int(s["success"]) for s in sols),
        "ours_violation": float(result.violation.max()),
        "ipopt_violation": float(viol_ipopt.max()),
        "ours_objective": float(f_ours.sum()),
        "ipopt_objective": float(f_ipopt.sum()),
        "slsqp_s": None,
    }
    if batch == 1 and horizon * n <= slsqp_max_vars:
        row["slsqp_s"] = scipy_plan(cost, problem, x0[0], y[0], method="SLSQP")["seconds"]
    if name != "arm7":  # the FK rows: FATROP too (its stage-wise layout, bench/ocp.py)
        fat = FatropReference(cost, problem, scene_dim=y.shape[1])
        fat.solve(x0[0], y[0])  # warm-up
        fatrop_s, fsols = _best(lambda: [fat.solve(x0[b], y[b]) for b in range(batch)], repeats)
        with torch.no_grad():
            x_f = torch.stack([s["x"] for s in fsols])
            f_f = cost(x_f, y).detach()
            viol_f = problem.evaluate_constraints(x_f, y, jacobian=False).max_violation()
        row.update(
            fatrop_s=fatrop_s / batch,
            fatrop_total_s=fatrop_s,
            fatrop_build_s=fat.build_seconds,
            fatrop_iterations=sum(s["iterations"] for s in fsols),
            fatrop_succeeded=sum(int(s["success"]) for s in fsols),
            fatrop_violation=float(viol_f.max()),
            fatrop_objective=float(f_f.sum()),
            fatrop_rel_diff=float(((f_ours - f_f) / f_f.abs().clamp(min=1e-12)).max()),
        )
    return row


def bench_plan_ipopt(
    problems: Sequence[tuple[str, int, int]] = PROBLEMS,
    *,
    repeats: int = 3,
    options: PlanOptions | dict | None = None,
    threads: int | None = 1,
    slsqp_max_vars: int = 0,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Time :class:`~torchikkt.plan.Planner` against CasADi + IPOPT on the same problems.

    Args:
        problems: ``(name, T, B)`` rows; names ``"arm7"`` (:func:`arm_problem`) and
            ``"iiwa7_reach_plane"`` (:func:`iiwa_task`).
        repeats: timed runs of each solver (the fastest counts) after one warm-up.
        options: planner options.
        threads: torch intra-op threads during the run (restored afterwards); IPOPT and
            MUMPS run on one thread.
        slsqp_max_vars: single-scene rows with ``T n`` up to this also time SLSQP
            (``slsqp_s``; None elsewhere; 0, the default, skips SLSQP: it takes seconds to
            minutes at T = 50).
        progress: called with each row as soon as it is measured.

    Returns:
        One row per problem with the keys of :data:`BENCH_KEYS`: ``ours_s`` and ``ipopt_s``
        are seconds per scene (total over the scenes divided by ``B``), ``ratio`` = IPOPT
        seconds / ours, ``objective_rel_diff`` the worst scene's ``(f_ours - f_ipopt) /
        |f_ipopt|`` (negative: ours lower; both objectives are our cost evaluated at each
        solution), ``ours_steps`` the Gauss-Newton and polish steps summed over scenes,
        ``ipopt_iterations`` IPOPT's iterations summed over scenes. Further keys:
        ``ours_total_s``, ``ipopt_total_s``, ``ipopt_build_s`` (building the CasADi
        expressions and the solver, once per row, not in ``ipopt_s``), ``ours_converged``,
        ``ipopt_succeeded`` (scene counts), ``ours_violation``, ``ipopt_violation`` (worst
        scene), ``ours_objective``,
        ``ipopt_objective`` (sums over scenes), ``slsqp_s``, ``n``; the FK rows also time
        FATROP (:class:`~torchikkt.bench.ocp.FatropReference`, one solver built once):
        ``fatrop_s``, ``fatrop_total_s``, ``fatrop_build_s``, ``fatrop_iterations``,
        ``fatrop_succeeded``, ``fatrop_violation``, ``fatrop_objective`` and
        ``fatrop_rel_diff`` (the worst scene's ``(f_ours - f_fatrop) / |f_fatrop|``).

    Raises:
        MissingDependencyError: CasADi is not installed (``pip install 'torchikkt[bench]'``).
    """
    require_casadi()
    rows = []
    with torch_threads(threads):
        for name, horizon, batch in problems:
            row = _row(name, horizon, batch, repeats, options, slsqp_max_vars)
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


MINIMA_KEYS = (
    "problem",
    "T",
    "B",
    "seed",
    "worse",
    "better",
    "same",
    "worst_rel_diff",
    "ours_converged",
    "ipopt_succeeded",
)
"""The keys every row of :func:`compare_minima` has."""


def compare_minima(
    horizons: Sequence[int] = (30, 50),
    seeds: Sequence[int] = range(5),
    *,
    batch: int = 8,
    rtol: float = 1e-6,
    options: PlanOptions | dict | None = None,
    threads: int | None = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Which local minimum each solver ends in: ours against IPOPT, scene by scene.

    Both start from the same start (the start state repeated); on a nonconvex problem they
    may converge to different local minima. For each horizon and seed of
    :func:`iiwa_task` (``batch`` scenes, ours batched, IPOPT one scene after another), a scene
    counts as ``worse`` where ``(f_ours - f_ipopt) / |f_ipopt| > rtol``, ``better`` where it
    is below ``-rtol`` and ``same`` otherwise (both objectives are our cost at each solution;
    a scene where one solver did not converge is counted as not converged, not compared).

    Args:
        horizons: ``T`` values.
        seeds: seeds of the scene draws.
        batch: scenes per seed.
        rtol: relative objective difference counted as a different minimum.
        options: planner options.
        threads: torch intra-op threads during the run (restored afterwards).
        progress: called with each row as soon as it is measured.

    Returns:
        One row per ``(T, seed)`` with the keys of :data:`MINIMA_KEYS` (``worst_rel_diff``:
        the largest ``(f_ours - f_ipopt) / |f_ipopt|`` over the compared scenes) and
        ``ours_s``, ``ipopt_s`` (total wall seconds of one run each), ``ours_steps``,
        ``ipopt_iterations`` (sums over scenes), ``rel_diff`` (per scene; None where not
        compared).

    Raises:
        MissingDependencyError: CasADi is not installed (``pip install 'torchikkt[bench]'``).
    """
    require_casadi()
    rows: list[dict[str, Any]] = []
    with torch_threads(threads):
        for horizon in horizons:
            ref = None
            for seed in seeds:
                cost, problem, x0, y = iiwa_task(horizon, batch, seed=seed)
                if ref is None:  # the same structure for every seed: one solver per T
                    ref = IpoptReference(cost, problem, scene_dim=y.shape[1])
                start = time.perf_counter()
                result = Planner(cost, problem, options).solve(x0, y)
                ours_s = time.perf_counter() - start
                start = time.perf_counter()
                sols = [ref.solve(x0[b], y[b]) for b in range(batch)]
                ipopt_s = time.perf_counter() - start
                with torch.no_grad():
                    x_ipopt = torch.stack([s["x"] for s in sols])
                    f_ipopt = cost(x_ipopt, y).detach()
                    f_ours = cost(result.x, y).detach()
                rel = ((f_ours - f_ipopt) / f_ipopt.abs().clamp(min=1e-12)).tolist()
                both = [
                    bool(c) and bool(s["success"]) for c, s in zip(result.converged.tolist(), sols)
                ]
                compared = [r for r, ok in zip(rel, both) if ok]
                row: dict[str, Any] = {
                    "problem": "iiwa7_reach_plane",
                    "T": horizon,
                    "B": batch,
                    "seed": seed,
                    "worse": sum(r > rtol for r in compared),
                    "better": sum(r < -rtol for r in compared),
                    "same": sum(abs(r) <= rtol for r in compared),
                    "worst_rel_diff": max(compared) if compared else math.nan,
                    "ours_converged": int(result.converged.sum()),
                    "ipopt_succeeded": sum(int(s["success"]) for s in sols),
                    "ours_s": ours_s,
                    "ipopt_s": ipopt_s,
                    "ours_steps": int(result.iterations.sum()),
                    "ipopt_iterations": sum(s["iterations"] for s in sols),
                    "rel_diff": [r if ok else None for r, ok in zip(rel, both)],
                }
                rows.append(row)
                if progress is not None:
                    progress(row)
    return rows


SUITES = ("default", "fk", "convex", "precision", "infeasible", "all")
"""``bench plan --suite``: ``default`` (:data:`PROBLEMS`, FATROP on its FK rows), ``fk``
(:func:`~torchikkt.bench.fk_peers.bench_fk`: drawn scenes on three arms against IPOPT and
FATROP), ``convex`` (:func:`~torchikkt.bench.convex.bench_convex`: the arm QP against the QP
solvers), ``precision`` (:func:`~torchikkt.bench.plan_status.bench_precision`: float32
against float64 plans), ``infeasible`` (:func:`~torchikkt.bench.plan_status.bench_infeasible`:
the time to report an infeasible T = 20 plan, against IPOPT) or ``all`` (all of them in that
order)."""


def _print_rows(title: str, keys: list[str], run: Callable[..., list], **kw) -> list:
    print(title)
    print_header(keys)
    return run(progress=lambda r: print_row(r, keys), **kw)


@register_benchmark(
    "plan",
    "planner vs CasADi + IPOPT and FATROP, --suite fk|convex|precision|infeasible|all (drawn "
    "FK scenes on three arms; the arm QP vs PIQP/OSQP/ProxSuite/Clarabel/HPIPM; float32 vs "
    "float64; the time to report infeasible T=20 plans), --device D [--batch B]; --seeds N: "
    "the local minima each ends in on the FK task; --rows PATTERN: only the rows it matches",
    options=("seeds", "suite", "device", "batch", "rows"),
)
def run_cli(
    seeds: int | None = None,
    suite: str | None = None,
    device: str | None = None,
    batch: int | None = None,
    rows: str | None = None,
) -> list[dict[str, Any]]:
    """``torchikkt bench plan [--seeds N | --suite S [--rows P] | --device D [--batch B]]``.

    The default suite is :func:`bench_plan_ipopt` (rows of :data:`BENCH_KEYS`); ``--seeds``
    runs :func:`compare_minima`; ``--suite`` picks :data:`SUITES`; ``--device`` runs the
    one batched row of :func:`~torchikkt.bench.fk_peers.bench_device` (``B`` = ``--batch``,
    default 1024) instead. ``--rows`` runs only the rows of the suite whose label (see
    :func:`row_labels`, e.g. ``arm7 T=50 B=1``, ``fk_panda_wide T=30 B=64``) the regular
    expression matches (:func:`re.search`).

    Raises:
        ConfigError: ``seeds`` below 1, an unknown suite, ``--batch`` without ``--device``,
            ``--rows`` with ``--seeds`` or ``--device``, a ``--rows`` that is no regular
            expression or matches no row, or options that exclude each other.
        MissingDependencyError: CasADi (or a QP peer) is not installed (before any work).
    """
    if seeds is not None and seeds < 1:
        raise ConfigError(f"--seeds must be at least 1, got {seeds}")
    if suite is not None and suite not in SUITES:
        raise ConfigError(f"unknown --suite {suite!r}; known: {', '.join(SUITES)}")
    given = [k for k, v in (("--seeds", seeds), ("--suite", suite), ("--device", device)) if v]
    if len(given) > 1:
        raise ConfigError(f"give one of --seeds, --suite and --device, got {' and '.join(given)}")
    if batch is not None and device is None:
        raise ConfigError("--batch applies to the --device row: add --device cuda (or cpu)")
    if rows is not None and (seeds is not None or device is not None):
        raise ConfigError(
            f"--rows picks rows of a --suite; {'--seeds' if seeds else '--device'} runs its "
            f"own rows: drop one of them"
        )
    if rows is not None:
        _picked(suite or "default", rows)  # a pattern that matches nothing: before any work
    require_casadi()  # fail before printing a header
    if device is not None:
        from .fk_peers import DEVICE_KEYS, bench_device

        row = bench_device(device, batch=1024 if batch is None else batch)
        print_header(list(DEVICE_KEYS))
        print_row(row, list(DEVICE_KEYS))
        return [row]
    if seeds is not None:
        return _minima_rows(seeds)
    return _suite_rows(suite or "default", rows)


def _minima_rows(seeds: int) -> list[dict[str, Any]]:
    """``--seeds N``: :func:`compare_minima`'s rows, printed, and the count of worse scenes."""
    keys = list(MINIMA_KEYS)
    print(
        "local minima of the FK task, ours vs CasADi + IPOPT from the same start "
        f"({seeds} seeds x 8 scenes per T; worse: ours higher by > 1e-6 relative)"
    )
    print_header(keys)
    minima = compare_minima(seeds=range(seeds), progress=lambda r: print_row(r, keys))
    total = {k: sum(r[k] for r in minima) for k in ("worse", "better", "same")}
    compared = sum(total.values())
    print(
        f"scenes where ours is worse: {total['worse']} of {compared} compared "
        f"(better: {total['better']}, same: {total['same']})"
    )
    return minima


def row_labels(suite: str) -> dict[str, list[str]]:
    """The labels ``--rows`` matches, per table of ``suite`` (``SUITES``), in run order:
    ``PROBLEM T=T B=B`` (``problem`` as the table prints it: ``arm7``,
    ``fk_iiwa7_wide``, ...), and ``arm7 T=T`` for the convex table (one label per ``T``:
    ours and every QP solver)."""
    from .convex import HORIZONS
    from .fk_peers import FK_ROWS
    from .plan_status import BATCHES, INFEASIBLE_PROBLEMS, PRECISION_PROBLEMS

    tables = {
        "default": [f"{p} T={t} B={b}" for p, t, b in PROBLEMS],
        "fk": [f"fk_{arm}_{spread} T={t} B={b}" for arm, spread, t, b in FK_ROWS],
        "convex": [f"arm7 T={t}" for t in HORIZONS],
        "precision": [f"{p} T={t} B={b}" for p, t, b in PRECISION_PROBLEMS],
        "infeasible": [f"{p} T={t} B={b}" for p, t, b in INFEASIBLE_PROBLEMS],
        "batch": [f"arm7 T=50 B={b}" for b in BATCHES],
    }
    chosen = {
        "all": list(tables),
        "infeasible": ["infeasible", "batch"],
    }.get(suite, [suite])
    return {k: tables[k] for k in chosen}


def _picked(suite: str, rows: str | None) -> dict[str, list[int]]:
    """Per table of ``suite``, the indices of its rows whose label matches the regular
    expression ``rows`` (:func:`re.search`; all rows when None); tables with none are left
    out.

    Raises:
        ConfigError: ``rows`` is not a regular expression, or matches no row (the message
            lists the labels).
    """
    labels = row_labels(suite)
    if rows is None:
        return {k: list(range(len(v))) for k, v in labels.items()}
    try:
        rx = re.compile(rows)
    except re.error as err:
        raise ConfigError(
            f"--rows {rows!r} is not a regular expression ({err}); e.g. --rows 'arm7 T=50 '"
        ) from None
    picked = {k: [i for i, lab in enumerate(v) if rx.search(lab)] for k, v in labels.items()}
    picked = {k: v for k, v in picked.items() if v}
    if not picked:
        known = "; ".join(lab for v in labels.values() for lab in v)
        raise ConfigError(f"--rows {rows!r} matches no row of --suite {suite}; its rows: {known}")
    return picked


def _suite_rows(suite: str, rows: str | None = None) -> list[dict[str, Any]]:
    """The rows of ``--suite`` (``default``: the IPOPT table), printed as they come; with
    ``rows``, only those whose label matches it (:func:`row_labels`), checked before any
    work."""
    picked = _picked(suite, rows)

    def some(table: str, specs: Sequence) -> list:
        return [specs[i] for i in picked[table]]

    out: list[dict[str, Any]] = []
    if "default" in picked:
        out += _print_rows(
            "planner vs CasADi + IPOPT (seconds per scene; ratio = IPOPT / ours)",
            [*BENCH_KEYS, "ipopt_build_s", "fatrop_s"],
            bench_plan_ipopt,
            problems=some("default", PROBLEMS),
        )
    if "fk" in picked:
        from .fk_peers import FK_KEYS, FK_ROWS, bench_fk

        fk = _print_rows(
            "drawn FK scenes, ours vs IPOPT and FATROP (seconds per scene; ratio = peer / "
            "ours; rel: (f_ours - f_best_peer) / |f_best_peer|; worse: > 1e-6)",
            list(FK_KEYS),
            bench_fk,
            rows=some("fk", FK_ROWS),
        )
        worse = [(r["problem"], r["T"], r["B"], w) for r in fk for w in r["worse_scenes"]]
        print(f"scenes where ours is worse by > 1e-6: {len(worse)}")
        for problem, t, b, w in worse:
            print(f"  {problem} T={t} B={b} scene {w['scene']}: {w['rel_diff']:.3e}")
        out += fk
    if "convex" in picked:
        from .convex import CONVEX_KEYS, HORIZONS, bench_convex

        out += _print_rows(
            "the arm QP, ours vs QP solvers (fresh: setup + solve / plan() again; reuse: "
            "setup reused on a new scene / a prepared Planner; ours_cold: a new Planner's "
            "first solve; seconds)",
            [k for k in CONVEX_KEYS if k != "settings"],
            bench_convex,
            horizons=some("convex", HORIZONS),
        )
    if "precision" in picked:
        from .plan_status import PRECISION_KEYS, PRECISION_PROBLEMS, bench_precision

        out += _print_rows(
            "float32 vs float64 plans (seconds per batch; rel_objective: (f(x32) - f(x64)) / "
            "|f(x64)|, worst scene, both in float64)",
            list(PRECISION_KEYS),
            bench_precision,
            problems=some("precision", PRECISION_PROBLEMS),
        )
    if "infeasible" in picked:
        from .plan_status import INFEASIBLE_KEYS, INFEASIBLE_PROBLEMS, bench_infeasible

        infeasible = _print_rows(
            "infeasible T=20: seconds to report it for the batch (ours; IPOPT scene after "
            "scene; unchecked: ours without the infeasibility check)",
            list(INFEASIBLE_KEYS),
            bench_infeasible,
            problems=some("infeasible", INFEASIBLE_PROBLEMS),
        )
        for r in infeasible:
            if r.get("message"):
                print(f"  {r['problem']}: {r['message']}")
        out += infeasible
    if "batch" in picked:
        from .plan_status import BATCH_KEYS, BATCHES, bench_batch_with_infeasible

        out += _print_rows(
            "a batch with infeasible scenes: arm_problem(50, 7, batch=1024, seed=1), the first "
            "B scenes in one call (B = 1024 holds the infeasible 839 and 967; ms per scene)",
            list(BATCH_KEYS),
            bench_batch_with_infeasible,
            batches=some("batch", BATCHES),
        )
    return out

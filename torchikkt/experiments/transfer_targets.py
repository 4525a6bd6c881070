"""Which of issue 24's targets the rows of ``torchikkt reproduce transfer`` meet.

:func:`targets` reads the experiment's rows (one per task, arm, teacher, split and method)
and gives one row per task, arm and teacher, the issue's four targets side by side:

* ``constraints``: on the extrapolation split every IKKT learner (a method named
  ``ikkt-*``) is feasible on every test scene (``feasible == 1``: converged and within the
  experiment's tolerance) with a largest violation ≤ :data:`VIOLATION`, and the copying
  baselines are not (none of them is feasible on every scene);
* ``dtw``: the best IKKT learner's mean DTW on the extrapolation split is at least 10 %
  below every baseline's (CIOC's and the copies': ``≤ 0.9×`` the best of them);
* ``interpolation``: on the interpolation split the best IKKT learner's mean DTW is not
  above the best baseline's;
* ``cost``: the teacher's cost of the best IKKT learner's plans is within 10 % of the
  teacher's optimum on every test scene of both splits (the worst scene's ratio ≤ 1.1).

"The best IKKT learner" is the one with the lowest mean DTW on the extrapolation split,
named in ``best``; the same learner is scored on the interpolation split and by cost.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["DTW_MARGIN", "COST_MARGIN", "VIOLATION", "targets"]

VIOLATION = 1e-8
"""The largest constraint violation the constraint target allows an IKKT plan."""
DTW_MARGIN = 0.9
"""The best IKKT learner's mean DTW over the best baseline's, at most (10 % below)."""
COST_MARGIN = 1.1
"""The teacher's cost of a plan over the teacher's optimum, at most (within 10 %)."""


def _is_ikkt(method: str) -> bool:
    return method.startswith("ikkt-")


def _is_copy(method: str) -> bool:
    """A baseline that copies the demos (does not plan with the scene's constraints)."""
    return not (_is_ikkt(method) or method.startswith("cioc-"))


def _best(rows: list[Mapping[str, Any]]) -> Mapping[str, Any]:
    """The row of least mean DTW (ties: the first in the experiment's order)."""
    return min(rows, key=lambda r: r["dtw_mean"])


def _group(rows: list[Mapping[str, Any]]) -> dict[str, Any]:
    by_split: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by_split.setdefault(r["split"], []).append(r)
    missing = {"interpolation", "extrapolation"} - set(by_split)
    if missing:
        raise ValueError(f"transfer rows need both splits; missing {sorted(missing)}")
    ext, inter = by_split["extrapolation"], by_split["interpolation"]
    ikkt = [r for r in ext if _is_ikkt(r["method"])]
    if not ikkt or len(ikkt) == len(ext):
        raise ValueError("transfer rows need IKKT rows (ikkt-*) and baseline rows")
    copies_ext = [r for r in ext if _is_copy(r["method"])]
    copies_int = [r for r in inter if _is_copy(r["method"])]
    short = [r["method"] for r in ikkt if r["feasible"] < 1]
    violation = max(r["violation_max"] for r in ikkt)
    copies_feasible = max((r["feasible"] for r in copies_ext), default=0.0)
    best = _best(ikkt)
    base_ext = _best([r for r in ext if not _is_ikkt(r["method"])])
    name = best["method"]
    best_int = next(r for r in inter if r["method"] == name)
    base_int = _best([r for r in inter if not _is_ikkt(r["method"])])
    cost_median = max(best["teacher_cost_median"], best_int["teacher_cost_median"])
    cost_worst = max(best["teacher_cost_max"], best_int["teacher_cost_max"])
    ratio = best["dtw_mean"] / base_ext["dtw_mean"]
    return {
        "ikkt_feasible": min(r["feasible"] for r in ikkt),
        "ikkt_short": ", ".join(short),
        "ikkt_violation_max": violation,
        "copies_feasible": copies_feasible,
        "copies_feasible_interpolation": max((r["feasible"] for r in copies_int), default=0.0),
        "constraints": not short and violation <= VIOLATION and copies_feasible < 1,
        "best": name,
        "best_dtw": best["dtw_mean"],
        "baseline": base_ext["method"],
        "baseline_dtw": base_ext["dtw_mean"],
        "dtw_ratio": ratio,
        "dtw": ratio <= DTW_MARGIN,
        "best_dtw_interpolation": best_int["dtw_mean"],
        "baseline_interpolation": base_int["method"],
        "baseline_dtw_interpolation": base_int["dtw_mean"],
        "interpolation": best_int["dtw_mean"] <= base_int["dtw_mean"],
        "teacher_cost_median": cost_median,
        "teacher_cost_worst": cost_worst,
        "cost": cost_worst <= COST_MARGIN,
    }


def targets(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per task, arm and teacher (in the order they first appear): the issue's
    targets, each a bool, beside the figures it reads (see the module's docstring).

    Raises:
        ValueError: a group lacks a split, IKKT rows or baseline rows.
    """
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        key = (r.get("task", "plane"), r["arm"], r["teacher"])
        groups.setdefault(key, []).append(r)
    return [
        {"task": task, "arm": arm, "teacher": teacher, **_group(group)}
        for (task, arm, teacher), group in groups.items()
    ]

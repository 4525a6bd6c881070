"""LASA handwriting: learn a trajectory cost from a few human demos, reproduce held-out ones.

For each shape and seed, ``train`` of the 7 demonstrations (a seeded random split) teach a
cost; the others are held out. From each held-out demo's start point the learned cost is
planned with (goal: the origin, where every LASA demo ends), and the plan is scored against
that human demo with DTW distance, swept error area and RMSE (:mod:`torchikkt.data.metrics`).

Methods (the ``method`` of a row)
---------------------------------
* ``ikkt``: the learned tracking cost (:mod:`torchikkt.kkt.tracking`): per-step weights
  ``β_t`` of an attractor to a reference, against an acceleration term, with the goal as the
  equality ``x_T = g``; exact Inverse KKT in closed form. The reference is a feature of the
  scene, built in frames attached to the start and goal: the *start-weighted demo blend*
  (:class:`~torchikkt.baselines.DemoBlend`), every training demo moved to the new start and
  goal (linear blend of the start and goal offsets over normalized time) and averaged with
  Gaussian-kernel weights on the distance of its start to the new start. During the fit each
  demo's reference blends the *other* training demos (a demo is trivially a KKT point of a
  cost that tracks itself). The plan weights the attractor by ``s β_t``, with the factor
  ``s`` of the protocol (``s = ∞``: the plan is the reference).
* ``blend``: that reference alone, without the cost (what the tracking weights add).
* ``mean-demo``: :class:`~torchikkt.baselines.MeanDemo`, the mean training demo moved to the
  new start and goal, ``m_t + (1 - t/T)(x_0 - m_0) + (t/T)(g - m_T)`` (the blend with
  equal weights).
* ``dmp``: a discrete DMP (:class:`~torchikkt.baselines.DMP`, 50 basis functions,
  ``α_z = 25``, ``scaling="none"``) fit to the average training demo.

The protocol (chosen on training demos only)
--------------------------------------------
The kernel width ``h`` and the alignment of the blend are chosen per shape and split by
leave-one-demo-out on the *training* demos (:func:`torchikkt.kkt.leave_one_demo_out`): among
``h = f · d̃`` with ``d̃`` the median distance between the training starts and ``f`` in
:data:`WIDTH_FACTORS` (``None``: equal weights), each with the demos blended at equal times or
at equal path-length fractions (:data:`ALIGNMENTS`; time with equal weights is the mean demo
as reference), each candidate is fit on all training demos but one, planned from the left-out
demo's start, and scored by DTW against it; the lowest mean DTW wins (ties: the earlier
candidate). Each width/alignment candidate also comes with a factor ``s`` on the fitted
weights at plan time (``s β_t``, ``s`` in :data:`BETA_SCALES`, ``∞``: the plan is the blend
itself): the fit's leave-one-out references blend one demo fewer than the plan-time
reference and sit farther from their demos, which biases ``β`` low. The held-out demos are
not passed to the selection (:func:`choose_protocol` takes the training demos only).

Metrics are in millimetres (SEA: mm²) at ``T + 1`` samples per trajectory; each row averages
a method's scores over the held-out demos of one shape and seed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..baselines.demo_blend import DemoBlend, MeanDemo
from ..baselines.dmp import DMP
from ..data.lasa import LASA_DEMOS, LASA_SHAPES, load_lasa
from ..data.metrics import dtw_distances, score
from ..demos import DemoSet
from ..errors import ConfigError
from ..kkt.select import Selection, leave_one_demo_out
from ..kkt.tracking import TrackingFit, fit_tracking, plan_tracking
from ..progress import bar
from .common import format_table, new_figure, one_thread, save_figure, write_rows
from .lasa_velocity import VelocityTrackingFit, fit_velocity_tracking, plan_velocity_tracking
from .registry import register_experiment

__all__ = [
    "DEFAULT_SEEDS",
    "DEFAULT_SHAPES",
    "METHODS",
    "METRICS",
    "ALIGNMENTS",
    "BETA_SCALES",
    "COSTS",
    "WIDTH_FACTORS",
    "LasaProtocol",
    "choose_protocol",
    "fit_lasa_cost",
    "leave_one_out_references",
    "main_lasa",
    "plan_lasa",
    "run",
    "run_lasa",
    "split_demos",
    "summary_rows",
]

DEFAULT_SHAPES: tuple[str, ...] = LASA_SHAPES
"""The shapes :func:`run_lasa` runs by default: all 30."""

DEFAULT_SEEDS: tuple[int, ...] = (0, 1, 2)
"""The split seeds :func:`run_lasa` runs by default."""

QUICK_SHAPES: tuple[str, ...] = ("Angle", "Sine")
"""The shapes of ``--quick`` (one seed, ``T = 40``)."""

METRICS = ("dtw", "sea", "rmse")
"""The metric keys of a row."""

METHODS = ("ikkt", "blend", "mean-demo", "dmp")
"""The methods of the rows, in table order."""

WIDTH_FACTORS: tuple[float | None, ...] = (None, 2.0, 1.0, 0.5, 0.25)
"""Candidate kernel widths of the blend, as multiples of the median distance between the
training starts (``None``: equal weights, the mean demo)."""

ALIGNMENTS: tuple[str, ...] = ("time", "arc")
"""Candidate alignments of the blend (:class:`~torchikkt.baselines.DemoBlend`): at equal
normalized times, or at equal path-length fractions re-timed by the blended timing."""

BETA_SCALES: tuple[float | None, ...] = (1.0, 2.0, 4.0, 8.0, None)
"""Candidate factors ``s`` on the fitted weights at plan time (``s β_t``; ``None``: ``s = ∞``,
the plan is the reference itself). The fit's leave-one-out references blend one demo fewer
than the plan-time reference and sit farther from their demos, which biases ``β`` low;
the leave-one-demo-out protocol picks how much to trust the reference over the
acceleration term."""


def split_demos(
    train: int | Sequence[int], seed: int = 0, total: int = LASA_DEMOS
) -> tuple[list[int], list[int]]:
    """Training and held-out demo indices.

    Args:
        train: How many demos to train on (a seeded random choice), or their indices.
        seed: Seed of the random split.
        total: Demos per shape.

    Returns:
        ``(train indices, held-out indices)``, each sorted.

    Raises:
        ConfigError: no demo left to train on or to hold out.
    """
    if isinstance(train, bool):
        raise ConfigError(f"train must be a number of demos or a list of indices, got {train}")
    if isinstance(train, (int, np.integer)):
        if not 1 <= int(train) < total:
            raise ConfigError(f"train must be 1 .. {total - 1} demos, got {train}")
        perm = np.random.default_rng(seed).permutation(total)
        tr = sorted(int(i) for i in perm[: int(train)])
    else:
        tr = sorted({int(i) for i in train})
        if not tr or len(tr) >= total or not all(0 <= i < total for i in tr):
            raise ConfigError(f"train indices must be a proper subset of 0 .. {total - 1}")
    return tr, [i for i in range(total) if i not in tr]


@dataclass(frozen=True)
class LasaProtocol:
    """The protocol of one shape and split, chosen on its training demos.

    Attributes:
        align: the chosen entry of :data:`ALIGNMENTS`.
        factor: the chosen entry of :data:`WIDTH_FACTORS`.
        width: the kernel width in mm (``None``: equal weights).
        selection: the leave-one-demo-out scores (mean DTW per candidate, in mm); its
            candidates are ``(align, factor, width, scale)``.
        scale: the chosen entry of :data:`BETA_SCALES` (``None``: ``∞``, plan the blend).
    """

    align: str
    factor: float | None
    width: float | None
    selection: Selection
    scale: float | None = 1.0

    def blend(self) -> DemoBlend:
        """The (unfitted) blend of this protocol."""
        return DemoBlend(self.width, align=self.align)


def _goal(x: torch.Tensor) -> torch.Tensor:
    return x[:, -1]


def leave_one_out_references(
    x: torch.Tensor, width: float | None, align: str = "time"
) -> torch.Tensor:
    """Each demo's reference blended from the other demos (``D >= 2``).

    Args:
        x: ``(D, T+1, n)`` training demos.
        width: kernel width of the blend (``None``: equal weights).
        align: ``"time"`` or ``"arc"`` (:class:`~torchikkt.baselines.DemoBlend`).

    Returns:
        ``(D, T+1, n)``: row ``d`` is the blend of the demos ``≠ d`` moved to demo ``d``'s
        start and goal.
    """
    if x.shape[0] < 2:
        raise ConfigError("a leave-one-out reference needs at least 2 demos")
    rows = []
    for d in range(x.shape[0]):
        others = torch.cat([x[:d], x[d + 1 :]])
        blend = DemoBlend(width, align=align).fit(others)
        rows.append(blend.rollout(x[d : d + 1, 0], x[d : d + 1, -1])[0])
    return torch.stack(rows)


COSTS = ("position", "velocity")
"""The learned costs of the ``ikkt`` rows: ``"position"``, the tracking cost of
:mod:`torchikkt.kkt.tracking`; ``"velocity"``, the idea of issue 24 that also tracks the
reference's velocities (:mod:`torchikkt.experiments.lasa_velocity`)."""


def fit_lasa_cost(
    x: torch.Tensor, width: float | None, align: str = "time", cost: str = "position"
) -> TrackingFit | VelocityTrackingFit:
    """Fit the tracking cost (module docstring; ``cost``: one of :data:`COSTS`) on training
    demos ``x (D, T+1, n)``."""
    refs = leave_one_out_references(x, width, align)
    return fit_velocity_tracking(x, refs) if cost == "velocity" else fit_tracking(x, refs)


def plan_lasa(
    cost: TrackingFit | VelocityTrackingFit,
    x: torch.Tensor,
    width: float | None,
    start,
    goal,
    align: str = "time",
    scale: float | None = 1.0,
) -> torch.Tensor:
    """Plan with a fitted cost from new starts ``(B, n)`` to goals ``(B, n)``.

    The reference is the blend of all the training demos ``x`` for each start and goal; the
    weights are ``scale · β`` (``scale=None``: ``∞``, the plan is the reference).
    """
    reference = DemoBlend(width, align=align).fit(x).rollout(start, goal)
    return _plan_scaled(cost, reference, start, goal, scale)


def _plan_scaled(cost, reference, start, goal, scale: float | None):
    if scale is None:
        return reference
    if not scale > 0:
        raise ConfigError(f"the weight scale must be > 0 or None (infinite), got {scale!r}")
    if isinstance(cost, VelocityTrackingFit):
        return plan_velocity_tracking(scale * cost.beta, scale * cost.gamma, reference, start, goal)
    return plan_tracking(scale * cost.beta, reference, start, goal)


def _width(x: torch.Tensor, factor: float | None) -> float | None:
    if factor is None:
        return None
    starts = x[:, 0]
    d = torch.pdist(starts)
    median = float(d.median()) if d.numel() else 0.0
    return factor * median if median > 0 else None


def choose_protocol(train: DemoSet, cost: str = "position") -> LasaProtocol:
    """Choose the width, alignment and weight scale by leave-one-demo-out on training demos.

    Args:
        train: the training demos of one shape (``D >= 3``).
        cost: the learned cost, one of :data:`COSTS`.

    Returns:
        The :class:`LasaProtocol`.

    Raises:
        ConfigError: fewer than 3 training demos (a fold's fit needs 2, for the
            leave-one-out references).
    """
    x = train.x.to(torch.float64)
    if x.shape[0] < 3:
        raise ConfigError(
            f"choosing the protocol needs at least 3 training demos, got {x.shape[0]}"
        )
    # candidate widths are fixed from all training starts before any fold is scored
    candidates = [
        (a, f, _width(x, f), s)
        for f in WIDTH_FACTORS
        for a in ALIGNMENTS
        for s in BETA_SCALES
        if f is None or _width(x, f) is not None
    ]
    # the fit and the reference of a fold do not depend on the scale: one fit and one
    # batched DTW per (alignment, width, fold) score every scale
    cache: dict[tuple, dict[float | None, float]] = {}

    def fold_score(cand, fit_idx: list[int], k: int) -> float:
        align, _, width, scale = cand
        key = (align, width, k)
        if key not in cache:
            xf = x[fit_idx]
            start, goal = x[k : k + 1, 0], x[k : k + 1, -1]
            ref = DemoBlend(width, align=align).fit(xf).rollout(start, goal)
            fitted = fit_lasa_cost(xf, width, align, cost)
            plans = torch.cat([_plan_scaled(fitted, ref, start, goal, s) for s in BETA_SCALES])
            dtw = dtw_distances(plans.numpy(), x[k].numpy())
            cache[key] = {s: float(v) for s, v in zip(BETA_SCALES, dtw)}
        return cache[key][scale]

    sel = leave_one_demo_out(candidates, x.shape[0], fold_score)
    align, factor, width, scale = sel.best
    return LasaProtocol(align=align, factor=factor, width=width, selection=sel, scale=scale)


def _mean_scores(planned: torch.Tensor, demos: torch.Tensor) -> dict[str, float]:
    per = [score(p, d) for p, d in zip(planned, demos)]
    return {k: float(np.mean([s[k] for s in per])) for k in METRICS}


_STYLE = {
    "ikkt": ("tab:blue", "Inverse KKT (tracking cost)", 3),
    "mean-demo": ("tab:green", "mean demo, moved", 2),
    "dmp": ("tab:orange", "DMP", 2),
}


def _figure(shape, seed, demos, tr, te, plans, protocol, path) -> Path:
    fig, ax = new_figure(figsize=(4.8, 5.0))
    x = demos.x.numpy()
    for i in tr:
        ax.plot(x[i, :, 0], x[i, :, 1], color="0.75", lw=1.6, zorder=1)
    for i in te:
        ax.plot(x[i, :, 0], x[i, :, 1], color="0.45", lw=1.6, ls="--", zorder=1)
    for method, (color, label, z) in _STYLE.items():
        p = plans[method].numpy()
        for k in range(len(te)):
            ax.plot(
                p[k, :, 0],
                p[k, :, 1],
                color=color,
                lw=1.3,
                zorder=z,
                label=label if k == 0 else None,
            )
    ax.scatter(x[:, 0, 0], x[:, 0, 1], s=14, color="k", zorder=4, label="starts")
    ax.scatter([0.0], [0.0], s=70, marker="*", color="k", zorder=4, label="goal")
    ax.plot([], [], color="0.75", lw=1.6, label="train demos")
    ax.plot([], [], color="0.45", lw=1.6, ls="--", label="held-out demos")
    width = "equal weights" if protocol.width is None else f"h = {protocol.width:.1f} mm"
    width += f", {protocol.align}-aligned"
    ax.set_title(f"LASA {shape} (seed {seed}; {width})", fontsize=10)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    return save_figure(fig, path)


def _check_shapes(shapes) -> list[str]:
    if shapes is None:
        return list(DEFAULT_SHAPES)
    shapes = list(shapes)
    if shapes == ["all"]:
        return list(LASA_SHAPES)
    if not shapes:
        raise ConfigError("give at least one LASA shape (or 'all')")
    return shapes


def _check_seeds(seeds) -> list[int]:
    if seeds is None:
        return list(DEFAULT_SEEDS)
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ConfigError(f"seeds must be non-negative ints, got {s!r}")
        out.append(int(s))
    if not out or len(set(out)) != len(out):
        raise ConfigError(f"seeds must be a non-empty list of distinct ints, got {seeds!r}")
    return out


def run_lasa(
    shapes: Sequence[str] | None = None,
    T: int = 100,
    train: int | Sequence[int] = 4,
    seeds: Sequence[int] | None = None,
    out_dir: str | Path | None = "runs/lasa",
    figures: str = "first",
    cost: str = "position",
) -> list[dict]:
    """Run the LASA benchmark (module docstring) per shape and seed.

    Args:
        shapes: LASA shape names, or ``["all"]`` (default: all 30).
        T: Horizon: every demo is resampled to ``T + 1`` samples (``T >= 3``).
        train: Number of training demos per shape (seeded random split, ``>= 3``), or their
            indices; the other demos are held out.
        seeds: Seeds of the splits (default :data:`DEFAULT_SEEDS`).
        out_dir: Folder for the figures ``lasa_<shape>.png`` (``None``: no figures).
        figures: ``"first"`` (one figure per shape, for the first seed) or ``"all"``
            (``lasa_<shape>_seed<k>.png`` for every seed).
        cost: the learned cost of the ``ikkt`` rows, one of :data:`COSTS`.

    Returns:
        Rows ``{"shape", "seed", "method", "dtw", "sea", "rmse"}``, one per shape, seed
        and method (:data:`METHODS`), each the mean over the held-out demos; the ``ikkt``
        and ``blend`` rows also hold the chosen ``align``, ``width_factor``, ``width``
        (mm) and ``beta_scale`` (the factor on ``β`` of the ``ikkt`` plan; ``None``: ``∞``),
        the ``ikkt`` rows ``cost``.

    Raises:
        ConfigError: an unknown shape (the message lists the valid ones), a bad split, seed
            or T.
    """
    shapes = _check_shapes(shapes)
    seeds = _check_seeds(seeds)
    if isinstance(T, bool) or not isinstance(T, int) or T < 3:
        raise ConfigError(f"T must be an int >= 3, got {T!r}")
    if figures not in ("first", "all"):
        raise ConfigError(f"figures must be 'first' or 'all', got {figures!r}")
    if cost not in COSTS:
        raise ConfigError(f"cost must be one of {', '.join(COSTS)}, got {cost!r}")
    # the ops are tiny (T = 100): more torch threads only add contention (40x slower when
    # the cores are busy)
    with one_thread():
        # a bar on a terminal (torchikkt.progress): splits done, the last one's IKKT DTW
        with bar(total=len(shapes) * len(seeds), desc="lasa", unit="split") as progress:
            return _run_splits(shapes, T, train, seeds, out_dir, figures, progress, cost)


def _run_splits(shapes, T, train, seeds, out_dir, figures, progress, cost) -> list[dict]:
    rows: list[dict] = []
    for shape in shapes:
        demos = load_lasa(shape, T=T)
        for si, seed in enumerate(seeds):
            tr, te = split_demos(train, seed)
            train_set, test_set = demos[tr], demos[te]
            protocol = choose_protocol(train_set, cost)
            x = train_set.x
            start, goal = test_set.x[:, 0], test_set.y_field("goal")
            fitted = fit_lasa_cost(x, protocol.width, protocol.align, cost)
            plans = {
                "ikkt": plan_lasa(
                    fitted, x, protocol.width, start, goal, protocol.align, protocol.scale
                ),
                "blend": protocol.blend().fit(x).rollout(start, goal),
                "mean-demo": MeanDemo().fit(x).rollout(start, goal),
                "dmp": DMP(scaling="none").fit(x).rollout(start, goal),
            }
            for method in METHODS:
                row = {"shape": shape, "seed": seed, "method": method}
                row.update(_mean_scores(plans[method], test_set.x))
                if method in ("ikkt", "blend"):
                    row["align"] = protocol.align
                    row["width_factor"] = protocol.factor
                    row["width"] = protocol.width
                    row["beta_scale"] = protocol.scale
                if method == "ikkt":
                    row["cost"] = cost
                rows.append(row)
            if out_dir is not None and (figures == "all" or si == 0):
                name = f"lasa_{shape}.png" if figures == "first" else f"lasa_{shape}_seed{seed}.png"
                _figure(shape, seed, demos, tr, te, plans, protocol, Path(out_dir) / name)
            ikkt = next(r for r in rows[::-1] if r["method"] == "ikkt")
            progress.update(1, shape=shape, seed=seed, ikkt_dtw=ikkt["dtw"])
    return rows


def summary_rows(rows: Sequence[dict]) -> list[dict]:
    """Per shape and method the metrics averaged over the seeds, then one ``shape="mean"``
    row per method averaged over the shapes (``seeds``: how many seeds each averages)."""
    out = []
    shapes = list(dict.fromkeys(r["shape"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for shape in shapes:
        for method in methods:
            mine = [r for r in rows if r["shape"] == shape and r["method"] == method]
            out.append(
                {
                    "shape": shape,
                    "method": method,
                    "seeds": len(mine),
                    **{k: float(np.mean([r[k] for r in mine])) for k in METRICS},
                }
            )
    for method in methods:
        mine = [r for r in out if r["method"] == method]
        out.append(
            {
                "shape": "mean",
                "method": method,
                "seeds": mine[0]["seeds"],
                **{k: float(np.mean([r[k] for r in mine])) for k in METRICS},
            }
        )
    return out


def target_lines(summary: Sequence[dict]) -> list[str]:
    """How far the ``ikkt`` mean is below each baseline's (the issue's target: >= 10%)."""
    mean = {r["method"]: r for r in summary if r["shape"] == "mean"}
    if "ikkt" not in mean:
        return []
    lines = []
    for base in ("mean-demo", "dmp", "blend"):
        if base not in mean:
            continue
        parts = [f"{k} {100.0 * (1.0 - mean['ikkt'][k] / mean[base][k]):+.1f}%" for k in METRICS]
        lines.append(f"ikkt below {base}: " + ", ".join(parts))
    return lines


def main_lasa(
    shapes: Sequence[str] | None,
    json_path: str | None,
    out_dir: str,
    seeds: Sequence[int] | None = None,
    T: int = 100,
    cost: str = "position",
) -> list[dict]:
    """Run :func:`run_lasa`, print the per-shape table (means over the seeds) and write JSON.

    Args:
        shapes: Shape names, ``["all"]`` or ``None`` (all 30).
        json_path: Write the rows of :func:`run_lasa` (per shape, seed and method) here as a
            JSON list, or ``None``.
        out_dir: Folder of the figures.
        seeds: Split seeds (``None``: :data:`DEFAULT_SEEDS`).
        T: Horizon.
        cost: the learned cost of the ``ikkt`` rows (:data:`COSTS`).

    Returns:
        The rows of :func:`run_lasa`.
    """
    start = time.perf_counter()
    rows = run_lasa(shapes, T=T, seeds=seeds, out_dir=out_dir, cost=cost)
    seconds = time.perf_counter() - start
    table = summary_rows(rows)
    nseeds = len({r["seed"] for r in rows})
    title = (
        f"LASA: held-out demos, means over {nseeds} split(s) (DTW / RMSE in mm, SEA in mm^2; "
        f"{seconds:.1f} s)"
    )
    print(format_table(table, ["shape", "method", *METRICS], title=title), flush=True)
    for line in target_lines(table):
        print(line, flush=True)
    chosen = [(r["align"], r["width_factor"]) for r in rows if r["method"] == "ikkt"]
    counts = {f"{a}/{f}": chosen.count((a, f)) for f in WIDTH_FACTORS for a in ALIGNMENTS}
    print(f"chosen align/width factor (leave-one-demo-out on training demos): {counts}", flush=True)
    scales = [r.get("beta_scale", 1.0) for r in rows if r["method"] == "ikkt"]
    by_scale = {("inf" if s is None else f"{s:g}"): scales.count(s) for s in BETA_SCALES}
    print(f"chosen weight scale s (s*beta; inf: the blend): {by_scale}", flush=True)
    print(f"figures: {Path(out_dir)}/lasa_<shape>.png", flush=True)
    written = write_rows(json_path, rows)
    if written is not None:
        print(f"wrote {written}", flush=True)
    return rows


def run(json_path: str | None = None, out_dir: str = "runs/lasa", quick: bool = False) -> list:
    """The uniform experiment entry point: :func:`main_lasa` on all 30 shapes and
    :data:`DEFAULT_SEEDS` (``quick``: :data:`QUICK_SHAPES`, seed 0, ``T = 40``)."""
    if quick:
        return main_lasa(QUICK_SHAPES, json_path, out_dir, seeds=(0,), T=40)
    return main_lasa(None, json_path, out_dir)


@register_experiment(
    "lasa",
    "LASA handwriting: a learned tracking cost against the mean demo and a DMP, held-out demos",
    options=("shapes", "seeds", "cost"),
)
def reproduce(
    json_path: str | None = None,
    out_dir: str = "runs/lasa",
    quick: bool = False,
    shapes: list[str] | None = None,
    seeds: list[int] | None = None,
    cost: str | None = None,
) -> list:
    """``torchikkt reproduce lasa [--shapes ...|all] [--seeds ...] [--cost velocity]
    [--quick]``: :func:`main_lasa` on the shapes and seeds given (all 30 and 0 1 2 by
    default) with the learned cost ``cost`` (:data:`COSTS`; default ``"position"``);
    ``--quick`` alone runs :data:`QUICK_SHAPES` with one seed at ``T = 40``."""
    if quick and not shapes and not seeds and not cost:
        return run(json_path, out_dir, quick=True)
    return main_lasa(
        shapes or None,
        json_path,
        out_dir,
        seeds=seeds or None,
        T=40 if quick else 100,
        cost=cost or "position",
    )

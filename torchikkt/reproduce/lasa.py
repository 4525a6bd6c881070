"""LASA handwriting: learn a trajectory cost from a few human demos, reproduce held-out ones.

For each shape, ``train`` of the 7 demonstrations (a seeded random split) teach a cost; the
others are held out. From each held-out demo's start point the learned cost is planned with
(goal: the origin, where every LASA demo ends), and the plan is scored against that human
demo with DTW distance, swept error area and RMSE (:mod:`torchikkt.data.metrics`). A DMP
fit to the same training demos (:class:`~torchikkt.baselines.dmp.DMP`) is the baseline.

The cost (Inverse KKT, exact QP)
--------------------------------
With ``m_t`` the mean training demo (in normalized time), start ``x_0`` and goal ``g`` (the
scene ``y = (start, goal)`` of :func:`~torchikkt.data.load_lasa`), two *shape attractors*
track the mean shape placed relative to the new start and goal:

* ``from_start``: ``φ_t = x_t - (m_t + x_0 - m_0)``, the mean shape moved to start at ``x_0``;
* ``to_goal``: ``φ_t = x_t - (g + m_t - m_T)``, the mean shape moved to end at ``g``;

both on steps ``1 .. T-1`` with a free weight per step (``Direct``), plus ``acceleration``
``x_t - 2 x_{t-1} + x_{t-2}`` with one shared weight. The goal is the equality constraint
``x_T = g`` (a final-state *feature* would have zero gradient on every demo, since they all end
exactly at the goal, and would take all the weight under ``Σ w = 1``). Where the weights
``a_t`` and ``c_t`` of the two attractors are not both zero they pull ``x_t`` to the mean shape
shifted by ``a_t / (a_t + c_t)`` of the start offset: Inverse KKT learns from the demos where
along the motion the start or the goal anchors the shape, and, against the acceleration
weight, how closely to follow it (the exact fit gives sparse per-step profiles).
The fit is :func:`torchikkt.kkt.fit` (the sparse PIQP QP); planning is
:func:`torchikkt.plan.plan`.

The baseline
------------
A discrete DMP (50 basis functions, ``α_z = 25``) fit by locally weighted regression to the
average training demo and rolled out from each held-out start to the same goal. It uses
``scaling="none"`` (forcing term not scaled by ``g - x_0``): with the 2013 spatial scaling a
small start offset in one coordinate (common in LASA) divides the learned forcing term by a
small number and the rollouts from other starts diverge.

Metrics are in millimetres (SEA: mm²) at ``T + 1`` samples per trajectory; each row averages
a method's scores over the held-out demos of a shape.
"""

from __future__ import annotations

import io
import time
from collections.abc import Sequence
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..baselines.dmp import DMP
from ..costs import SquaredFeatureCost
from ..data.lasa import LASA_DEMOS, load_lasa
from ..data.metrics import score
from ..demos import DemoSet
from ..errors import ConfigError
from ..kkt import fit
from ..plan import PlanOptions, plan
from ..problem import Acceleration, FinalState, Problem, Term
from .common import format_table, new_figure, save_figure, write_rows
from .registry import register_experiment

__all__ = [
    "DEFAULT_SHAPES",
    "METRICS",
    "ShapeAttractor",
    "fit_lasa_cost",
    "main_lasa",
    "plan_lasa",
    "run",
    "run_lasa",
    "split_demos",
]

DEFAULT_SHAPES: tuple[str, ...] = (
    "Angle",
    "CShape",
    "GShape",
    "JShape",
    "LShape",
    "Sine",
    "Snake",
    "Worm",
)
"""The shapes :func:`run_lasa` runs by default (single-motion shapes of varied difficulty)."""

METRICS = ("dtw", "sea", "rmse")
"""The metric keys of a row."""

_START, _GOAL = (0, 2), (2, 4)  # slices of y = (start, goal) from load_lasa


class ShapeAttractor(Term):
    """``φ_t = x_t - r_t(y)``: pull towards a reference shape placed by the scene (order 0).

    ``r_t = m_t + b (x_0 - m_0) + (1 - b) (g - m_T)`` with the reference ``m (T+1, n)``,
    ``x_0 = y[start]`` and ``g = y[goal]``: ``b = 1`` moves the shape to the start, ``b = 0``
    to the goal.

    Args:
        name: Term name.
        reference: ``(T+1, n)`` the reference shape ``m`` (e.g. the mean training demo).
        anchor: ``b``, in ``[0, 1]``.
        start: ``(lo, hi)`` slice of ``y`` holding the start.
        goal: ``(lo, hi)`` slice of ``y`` holding the goal.
        times: Active steps (default ``1 .. T-1``).
    """

    def __init__(
        self,
        name: str,
        reference: torch.Tensor,
        anchor: float,
        start: tuple[int, int] = _START,
        goal: tuple[int, int] = _GOAL,
        times=None,
    ) -> None:
        ref = torch.as_tensor(reference, dtype=torch.float64)
        if ref.ndim != 2 or ref.shape[0] < 3:
            raise ConfigError(f"{name}: reference must have shape (T+1, n) with T >= 2")
        horizon = ref.shape[0] - 1
        super().__init__(
            name, order=0, dim=ref.shape[1], times=range(1, horizon) if times is None else times
        )
        self.reference = ref
        self.anchor = float(anchor)
        self.start, self.goal = start, goal

    def window(self, xw, y, t):
        ref = self.reference.to(xw)
        onehot = (torch.arange(ref.shape[0], device=xw.device, dtype=xw.dtype) == t).to(xw)
        m_t = onehot @ ref
        x0 = y[self.start[0] : self.start[1]]
        g = y[self.goal[0] : self.goal[1]]
        b = self.anchor
        return xw[0] - (m_t + b * (x0 - ref[0]) + (1.0 - b) * (g - ref[-1]))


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


def fit_lasa_cost(train: DemoSet) -> tuple[SquaredFeatureCost, Problem, Any]:
    """Build and fit the LASA cost (module docstring) on training demos.

    Args:
        train: Demos of one shape from :func:`~torchikkt.data.load_lasa` (``y = (start,
            goal)``), ``x`` of shape ``(D, T+1, 2)``, ``T >= 3``.

    Returns:
        ``(cost, problem, fit result)``; the cost holds the fitted weights.
    """
    T, n = train.T, train.n
    reference = train.x.detach().to(torch.float64).mean(dim=0)
    features = [
        Acceleration(from_rest=True),
        ShapeAttractor("from_start", reference, anchor=1.0),
        ShapeAttractor("to_goal", reference, anchor=0.0),
    ]
    problem = Problem(T, n, features, equalities=[FinalState("goal", target=_GOAL)], scene_dim=4)
    cost = SquaredFeatureCost(features, T, {"acceleration": "shared"}, default="direct")
    result = fit(cost, problem, train.x.to(torch.float64), train.y.to(torch.float64))
    return cost, problem, result


def plan_lasa(
    cost: SquaredFeatureCost, problem: Problem, start: torch.Tensor, goal: torch.Tensor
) -> torch.Tensor:
    """Plan with the fitted LASA cost from starts to goals.

    Args:
        cost: The fitted cost.
        problem: Its problem (goal constraint).
        start: ``(B, 2)`` start points.
        goal: ``(B, 2)`` goals.

    Returns:
        ``(B, T+1, 2)`` planned trajectories.
    """
    start = torch.as_tensor(start, dtype=torch.float64)
    goal = torch.as_tensor(goal, dtype=torch.float64)
    y = torch.cat([start, goal], dim=1)
    options = PlanOptions(exact_polish_hessian=False, warn=False)
    with redirect_stdout(io.StringIO()):
        result = plan(cost, problem, start, y, options)
    return result.x.detach()


def _mean_scores(planned: torch.Tensor, demos: torch.Tensor) -> dict[str, float]:
    per = [score(p, d) for p, d in zip(planned, demos)]
    return {k: float(np.mean([s[k] for s in per])) for k in METRICS}


def _figure(shape, demos, tr, te, ikkt, dmp, path) -> Path:
    fig, ax = new_figure(figsize=(4.8, 5.0))
    x = demos.x.numpy()
    for i in tr:
        ax.plot(x[i, :, 0], x[i, :, 1], color="0.75", lw=1.6, zorder=1)
    for i in te:
        ax.plot(x[i, :, 0], x[i, :, 1], color="0.45", lw=1.6, ls="--", zorder=1)
    for k in range(len(te)):
        ax.plot(
            ikkt[k, :, 0],
            ikkt[k, :, 1],
            color="tab:blue",
            lw=1.4,
            zorder=3,
            label="Inverse KKT" if k == 0 else None,
        )
        ax.plot(
            dmp[k, :, 0],
            dmp[k, :, 1],
            color="tab:orange",
            lw=1.4,
            zorder=2,
            label="DMP" if k == 0 else None,
        )
    ax.scatter(x[:, 0, 0], x[:, 0, 1], s=14, color="k", zorder=4, label="starts")
    ax.scatter([0.0], [0.0], s=70, marker="*", color="k", zorder=4, label="goal")
    ax.plot([], [], color="0.75", lw=1.6, label="train demos")
    ax.plot([], [], color="0.45", lw=1.6, ls="--", label="held-out demos")
    ax.set_title(f"LASA {shape}")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, frameon=False)
    return save_figure(fig, path)


def run_lasa(
    shapes: Sequence[str] | None = None,
    T: int = 100,
    train: int | Sequence[int] = 4,
    seed: int = 0,
    out_dir: str | Path | None = "runs/lasa",
) -> list[dict]:
    """Run the LASA benchmark (module docstring): Inverse KKT against a DMP, per shape.

    Args:
        shapes: LASA shape names (default :data:`DEFAULT_SHAPES`).
        T: Horizon: every demo is resampled to ``T + 1`` samples (``T >= 3``).
        train: Number of training demos per shape (seeded random split), or their indices;
            the other demos are held out.
        seed: Seed of the split.
        out_dir: Folder for the figures ``lasa_<shape>.png`` (``None``: no figures).

    Returns:
        Rows ``{"shape", "method", "dtw", "sea", "rmse"}``, two per shape (``method``
        ``"ikkt"`` and ``"dmp"``), each the mean over the held-out demos.

    Raises:
        ConfigError: an unknown shape (the message lists the valid ones), a bad split or T.
    """
    shapes = list(DEFAULT_SHAPES if shapes is None else shapes)
    if isinstance(T, bool) or not isinstance(T, int) or T < 3:
        raise ConfigError(f"T must be an int >= 3, got {T!r}")
    tr, te = split_demos(train, seed)
    rows: list[dict] = []
    for shape in shapes:
        demos = load_lasa(shape, T=T)
        train_set, test_set = demos[tr], demos[te]
        cost, problem, _ = fit_lasa_cost(train_set)
        goal = test_set.y_field("goal")
        ikkt = plan_lasa(cost, problem, test_set.x[:, 0], goal)
        dmp = DMP(scaling="none").fit(train_set.x).rollout(test_set.x[:, 0], goal)
        for method, planned in (("ikkt", ikkt), ("dmp", dmp)):
            rows.append({"shape": shape, "method": method, **_mean_scores(planned, test_set.x)})
        if out_dir is not None:
            _figure(
                shape, demos, tr, te, ikkt.numpy(), dmp.numpy(), Path(out_dir) / f"lasa_{shape}.png"
            )
    return rows


def summary_rows(rows: Sequence[dict]) -> list[dict]:
    """One ``shape="mean"`` row per method: the metrics averaged over the shapes."""
    out = []
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        out.append(
            {
                "shape": "mean",
                "method": method,
                **{k: float(np.mean([r[k] for r in mine])) for k in METRICS},
            }
        )
    return out


def main_lasa(shapes: list[str] | None, json_path: str | None, out_dir: str) -> list[dict]:
    """Run :func:`run_lasa`, print its table (plus a mean row per method) and write JSON.

    Args:
        shapes: Shape names, or ``None`` for :data:`DEFAULT_SHAPES`.
        json_path: Write the rows (without the mean rows) here as a JSON list, or ``None``.
        out_dir: Folder of the figures.

    Returns:
        The rows of :func:`run_lasa`.
    """
    start = time.perf_counter()
    rows = run_lasa(shapes, out_dir=out_dir)
    table = rows + summary_rows(rows)
    title = (
        f"LASA: Inverse KKT vs DMP on held-out demos (DTW / RMSE in mm, SEA in mm^2; "
        f"{time.perf_counter() - start:.1f} s)"
    )
    print(format_table(table, ["shape", "method", *METRICS], title=title), flush=True)
    print(f"figures: {Path(out_dir)}/lasa_<shape>.png", flush=True)
    written = write_rows(json_path, rows)
    if written is not None:
        print(f"wrote {written}", flush=True)
    return rows


def run(json_path: str | None = None, out_dir: str = "runs/lasa", quick: bool = False) -> list:
    """The uniform experiment entry point: :func:`main_lasa` (``quick``: 2 shapes, T = 40)."""
    if quick:
        rows = run_lasa(DEFAULT_SHAPES[:2], T=40, out_dir=out_dir)
        print(format_table(rows, ["shape", "method", *METRICS]), flush=True)
        write_rows(json_path, rows)
        return rows
    return main_lasa(None, json_path, out_dir)


@register_experiment(
    "lasa",
    "LASA handwriting: Inverse KKT against a DMP baseline on held-out demos",
    options=("shapes",),
)
def reproduce(
    json_path: str | None = None,
    out_dir: str = "runs/lasa",
    quick: bool = False,
    shapes: list[str] | None = None,
) -> list:
    """``torchikkt reproduce lasa [--shapes ...] [--quick]``: :func:`main_lasa` on the shapes
    given (all by default), or the quick :func:`run` when ``--quick`` names none."""
    if quick and not shapes:
        return run(json_path, out_dir, quick=True)
    return main_lasa(shapes or None, json_path, out_dir)

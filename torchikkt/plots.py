"""Figures people look at: weight profiles over time and planned trajectories (PNG).

matplotlib is imported on the first figure (importing this module costs nothing), and the
figures are drawn on their own Agg canvas (no pyplot state, no display needed).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

DPI = 110
"""Resolution of every figure here."""


def _figure(**kwargs):
    """A matplotlib ``Figure`` on an Agg canvas (``kwargs``: ``Figure``'s, e.g. figsize)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def plot_weight_profiles(
    weights: Mapping[str, torch.Tensor],
    steps: Mapping[str, torch.Tensor],
    path: str | Path,
    truth: Mapping[str, torch.Tensor] | None = None,
    title: str = "learned weights",
) -> Path:
    """One line per feature: weight against time step (truth dashed when given)."""
    fig = _figure(figsize=(7, 4))
    ax = fig.subplots()
    for name, w in weights.items():
        s = steps[name].cpu().numpy()
        w_np = w.detach().cpu().numpy()
        if len(s) == 1:
            line = ax.plot(s, w_np, "o", label=name)[0]
        else:
            line = ax.plot(s, w_np, "-", label=name)[0]
        if truth is not None and name in truth:
            ax.plot(s, truth[name].cpu().numpy(), "--", color=line.get_color(), alpha=0.6)
    ax.set_xlabel("time step t")
    ax.set_ylabel("weight w_t")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_title(title + (" (dashed: ground truth)" if truth else ""))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectories(
    x: torch.Tensor,
    path: str | Path,
    reference: torch.Tensor | None = None,
    dims: tuple[int, int] | None = None,
    title: str = "trajectories",
) -> Path:
    """Planned trajectories ``(B, T+1, n)``: a 2-D path plot when ``dims`` is given,
    else every coordinate against time. ``reference`` (e.g. demos) in grey."""
    fig = _figure(figsize=(7, 4))
    ax = fig.subplots()
    x = x.detach().cpu()
    if dims is not None:
        i, j = dims
        if reference is not None:
            for r in reference.detach().cpu():
                ax.plot(r[:, i], r[:, j], color="0.7", lw=3)
        for b, traj in enumerate(x):
            ax.plot(traj[:, i], traj[:, j], "-o", ms=2, label=f"scene {b}")
        ax.set_xlabel(f"x[{i}]")
        ax.set_ylabel(f"x[{j}]")
        ax.axis("equal")
    else:
        if reference is not None:
            for r in reference.detach().cpu():
                ax.plot(r, color="0.7", lw=3)
        for traj in x:
            ax.plot(traj)
        ax.set_xlabel("time step t")
        ax.set_ylabel("state")
    ax.set_title(title)
    if dims is not None and len(x) <= 10:
        ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.13, top=0.9)
    return _save(fig, path)


def plot_ee_paths(
    paths: torch.Tensor,
    path: str | Path,
    reference: torch.Tensor | None = None,
    title: str = "end-effector paths",
) -> Path:
    """End-effector paths ``(B, T+1, 3)`` seen from above (x-y) and from the side (x-z);
    ``reference`` paths (e.g. the demos') in grey. Starts are circles, ends crosses."""
    fig = _figure(figsize=(9, 4))
    axes = fig.subplots(1, 2)
    p = paths.detach().cpu()
    for ax, (i, j) in zip(axes, ((0, 1), (0, 2))):
        if reference is not None:
            for r in reference.detach().cpu():
                ax.plot(r[:, i], r[:, j], color="0.75", lw=3)
        for b, traj in enumerate(p):
            (line,) = ax.plot(traj[:, i], traj[:, j], "-", lw=1.2, label=f"scene {b}")
            ax.plot(traj[0, i], traj[0, j], "o", color=line.get_color(), ms=4)
            ax.plot(traj[-1, i], traj[-1, j], "x", color=line.get_color(), ms=6)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.axis("equal")
    axes[0].set_title("from above")
    axes[1].set_title("from the side")
    if len(p) <= 10:
        axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.13, top=0.84, wspace=0.3)  # fixed
    return _save(fig, path)


def plot_joint_trajectories(
    x: torch.Tensor,
    path: str | Path,
    names: list[str] | None = None,
    reference: torch.Tensor | None = None,
    title: str = "joint trajectories",
) -> Path:
    """Every state coordinate of ``x (B, T+1, n)`` against time, one panel per
    coordinate (named by ``names``); ``reference`` trajectories in grey."""
    x = x.detach().cpu()
    n = x.shape[-1]
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig = _figure(figsize=(3 * cols, 2.2 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for k in range(rows * cols):
        ax = axes[k // cols][k % cols]
        if k >= n:
            ax.axis("off")
            continue
        if reference is not None:
            for r in reference.detach().cpu():
                ax.plot(r[:, k], color="0.75", lw=3)
        for traj in x:
            ax.plot(traj[:, k], lw=1.2)
        ax.set_title(names[k] if names else f"x[{k}]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.locator_params(nbins=4)
    fig.suptitle(title)
    # a fixed layout: tight_layout drew the figure twice and cost half of `torchikkt plan`'s
    # plotting time (issue 22)
    top = 1.0 - 0.45 / (2.2 * rows)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.1 / rows, top=top, wspace=0.3, hspace=0.45)
    return _save(fig, path)

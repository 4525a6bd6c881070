"""PNG plots of learned costs: cost landscapes, kernel coefficients, per-step costs, plans."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from ..demos import DemoSet  # noqa: E402

__all__ = ["plot_alpha", "plot_cost_landscape", "plot_plans", "plot_step_costs"]


@torch.no_grad()
def plot_cost_landscape(
    cost,
    demos: DemoSet,
    path: str | Path,
    *,
    demo: int = 0,
    steps: list[int] | None = None,
    dims: tuple[int, int] = (0, 1),
    resolution: int = 41,
    title: str = "learned cost",
) -> Path:
    """The change of the cost when one state of a demo moves, over a 2-D grid.

    Panel ``t`` shows ``f(x̂ with x_t → (u, v)) - f(x̂)`` for demo ``demo`` over the state
    coordinates ``dims`` (other coordinates kept), with all demos in grey and ``x̂_t``
    marked: where the learned cost pulls the state at that step.

    Args:
        cost: ``cost(x (B, T+1, n), y (B, p)) -> (B,)``.
        demos: the demos (for the grid's extent and the overlay).
        path: PNG file.
        demo: which demo's trajectory is perturbed.
        steps: the steps shown (default: four spread over ``1..T``).
        dims: the two state coordinates of the grid.
        resolution: grid points per axis.
        title: figure title.
    """
    x, y = demos.x.to(torch.float64), demos.y.to(torch.float64)
    horizon = x.shape[1] - 1
    if steps is None:
        steps = sorted({max(1, round(horizon * f)) for f in (0.25, 0.5, 0.75, 1.0)})
    i, j = dims
    lo = x[..., [i, j]].reshape(-1, 2).amin(0)
    hi = x[..., [i, j]].reshape(-1, 2).amax(0)
    pad = 0.15 * (hi - lo).clamp(min=1e-3)
    u = torch.linspace(float(lo[0] - pad[0]), float(hi[0] + pad[0]), resolution, dtype=x.dtype)
    v = torch.linspace(float(lo[1] - pad[1]), float(hi[1] + pad[1]), resolution, dtype=x.dtype)
    gu, gv = torch.meshgrid(u, v, indexing="xy")
    base = x[demo : demo + 1]
    f0 = cost(base, y[demo : demo + 1])
    fig, axes = plt.subplots(1, len(steps), figsize=(3.2 * len(steps), 3.2), squeeze=False)
    for ax, t in zip(axes[0], steps):
        batch = base.expand(gu.numel(), -1, -1).clone()
        batch[:, t, i] = gu.reshape(-1)
        batch[:, t, j] = gv.reshape(-1)
        vals = (cost(batch, y[demo : demo + 1].expand(gu.numel(), -1)) - f0).reshape(gu.shape)
        im = ax.contourf(gu.numpy(), gv.numpy(), vals.numpy(), levels=20, cmap="viridis")
        for traj in x:
            ax.plot(traj[:, i], traj[:, j], color="0.75", lw=1)
        ax.plot(base[0, :, i], base[0, :, j], color="w", lw=1.5)
        ax.plot([float(base[0, t, i])], [float(base[0, t, j])], "r*", ms=10)
        ax.set_title(f"t = {t}", fontsize=9)
        ax.set_xlabel(f"x[{i}]")
        fig.colorbar(im, ax=ax, fraction=0.046)
    axes[0][0].set_ylabel(f"x[{j}]")
    fig.suptitle(f"{title}: f(x_t moved) - f(demo {demo})", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_alpha(alpha: torch.Tensor, path: str | Path) -> Path:
    """Heat map of the kernel coefficients ``α (T, D)``."""
    a = alpha.detach().cpu().numpy()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    lim = float(abs(a).max()) or 1.0
    im = ax.imshow(
        a.T,
        aspect="auto",
        cmap="RdBu_r",
        vmin=-lim,
        vmax=lim,
        extent=(0.5, a.shape[0] + 0.5, a.shape[1] - 0.5, -0.5),
    )
    ax.set_xlabel("time step t")
    ax.set_ylabel("center (demo) d")
    ax.set_title(f"kernel coefficients α (Σα = {a.sum():.3g})")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_step_costs(values: torch.Tensor, steps: torch.Tensor, path: str | Path) -> Path:
    """The learned part of the cost per step along each demo, ``values (D, R)``."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    s = steps.cpu().numpy()
    for row in values.detach().cpu().numpy():
        ax.plot(s, row, "-", lw=1)
    ax.set_xlabel("time step t")
    ax.set_ylabel("‖φ_θ(x̃_t, y, t)‖²")
    ax.set_title("learned per-step cost along the training demos")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_plans(
    plans: torch.Tensor,
    targets: torch.Tensor,
    train: torch.Tensor,
    path: str | Path,
    dims: tuple[int, int] = (0, 1),
) -> Path:
    """Planned trajectories (colored) against their demos (dashed) and training demos (grey)."""
    i, j = dims
    fig, ax = plt.subplots(figsize=(6, 4))
    for traj in train.detach().cpu():
        ax.plot(traj[:, i], traj[:, j], color="0.8", lw=2)
    for b, (p, d) in enumerate(zip(plans.detach().cpu(), targets.detach().cpu())):
        line = ax.plot(p[:, i], p[:, j], "-o", ms=2, label=f"plan {b}")[0]
        ax.plot(d[:, i], d[:, j], "--", color=line.get_color(), lw=1)
    ax.set_xlabel(f"x[{i}]")
    ax.set_ylabel(f"x[{j}]")
    ax.axis("equal")
    ax.set_title("plans (solid), their demos (dashed), training demos (grey)", fontsize=9)
    if len(plans) <= 10:
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path

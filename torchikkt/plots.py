"""Figures people look at: weight profiles over time and planned trajectories (PNG).

matplotlib is imported on the first figure (importing this module costs nothing), and the
figures are drawn on their own Agg canvas (no pyplot state, no display needed), at their
final resolution (:data:`DPI`; saving does not rescale them), with fixed layouts (no
``tight_layout``, which draws a figure twice) and a fast PNG compression. Each ``*_figure``
function returns the :class:`matplotlib.figure.Figure` it draws (for tests and for users
who want to restyle it); the matching ``plot_*`` function writes it to a PNG file.

Drawing allocates many small Python objects. In a process that holds a large heap (torch,
a planned problem), the garbage collector's full passes over that heap were a fifth of the
figures' time (issue 22); :func:`drawing` leaves the objects that exist when it is entered
out of those passes while the figures are drawn.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator, Mapping
from pathlib import Path

import torch

DPI = 110
"""Resolution of every figure here."""


TITLE_Y = 1.0
"""Where the panels' titles sit (axes coordinates), given: matplotlib otherwise measures
every tick label of an axis at each draw to move its title clear of them, which only tick
labels on top need (none here)."""

PNG_COMPRESSION = 1
"""zlib level of the PNG files (PIL's default is 6): the figures are mostly flat colour, so
level 1 makes files a few percent larger in a fraction of the time."""


@contextlib.contextmanager
def drawing() -> Iterator[None]:
    """While drawing figures, keep the objects that already exist out of the garbage
    collector's passes (:func:`gc.freeze`; they go back on exit, :func:`gc.unfreeze`).

    Nothing is leaked: objects made inside are collected as usual, and garbage among the
    older ones is found by the next full pass after the block. A process that froze its
    heap itself (e.g. before forking) is left as it is.
    """
    # inside a block of ours nothing is asked: gc.get_freeze_count walks the frozen heap
    if _frozen_by_drawing[0] or gc.get_freeze_count():
        yield
        return
    gc.freeze()
    _frozen_by_drawing[0] = True
    try:
        yield
    finally:
        _frozen_by_drawing[0] = False
        gc.unfreeze()


_frozen_by_drawing = [False]
"""Whether a :func:`drawing` block holds the heap frozen now."""


def _figure(figsize: tuple[float, float]):
    """A matplotlib ``Figure`` of ``figsize`` inches at :data:`DPI`, on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` to the PNG file ``path`` at its own resolution; returns the path."""
    path = Path(path)
    with drawing():
        fig.savefig(path, dpi=DPI, pil_kwargs={"compress_level": PNG_COMPRESSION})
    return path


def plot_weight_profiles(
    weights: Mapping[str, torch.Tensor],
    steps: Mapping[str, torch.Tensor],
    path: str | Path,
    truth: Mapping[str, torch.Tensor] | None = None,
    title: str = "learned weights",
) -> Path:
    """One line per feature: weight against time step (truth dashed when given)."""
    with drawing():
        return save_figure(weight_profiles_figure(weights, steps, truth, title), path)


def weight_profiles_figure(
    weights: Mapping[str, torch.Tensor],
    steps: Mapping[str, torch.Tensor],
    truth: Mapping[str, torch.Tensor] | None = None,
    title: str = "learned weights",
):
    """The figure of :func:`plot_weight_profiles`."""
    fig = _figure((7, 4))
    ax = fig.subplots()
    for name, w in weights.items():
        s = steps[name].cpu().numpy()
        w_np = w.detach().cpu().numpy()
        line = ax.plot(s, w_np, "o" if len(s) == 1 else "-", label=name)[0]
        if truth is not None and name in truth:
            ax.plot(s, truth[name].cpu().numpy(), "--", color=line.get_color(), alpha=0.6)
    ax.set_xlabel("time step t")
    ax.set_ylabel("weight w_t")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_title(title + (" (dashed: ground truth)" if truth else ""))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()  # one figure per fit, legend of any size: worth the second draw
    return fig


def plot_trajectories(
    x: torch.Tensor,
    path: str | Path,
    reference: torch.Tensor | None = None,
    dims: tuple[int, int] | None = None,
    title: str = "trajectories",
) -> Path:
    """Planned trajectories ``(B, T+1, n)``: a 2-D path plot when ``dims`` is given,
    else every coordinate against time. ``reference`` (e.g. demos) in grey."""
    with drawing():
        return save_figure(trajectories_figure(x, reference, dims, title), path)


def trajectories_figure(
    x: torch.Tensor,
    reference: torch.Tensor | None = None,
    dims: tuple[int, int] | None = None,
    title: str = "trajectories",
):
    """The figure of :func:`plot_trajectories`."""
    fig = _figure((7, 4))
    ax = fig.subplots()
    xs = x.detach().cpu().numpy()
    ref = None if reference is None else reference.detach().cpu().numpy()
    if dims is not None:
        i, j = dims
        for r in () if ref is None else ref:
            ax.plot(r[:, i], r[:, j], color="0.7", lw=3)
        for b, traj in enumerate(xs):
            ax.plot(traj[:, i], traj[:, j], "-o", ms=2, label=f"scene {b}")
        ax.set_xlabel(f"x[{i}]")
        ax.set_ylabel(f"x[{j}]")
        ax.axis("equal")
    else:
        for r in () if ref is None else ref:
            ax.plot(r, color="0.7", lw=3)
        for traj in xs:
            ax.plot(traj)
        ax.set_xlabel("time step t")
        ax.set_ylabel("state")
    ax.set_title(title, y=TITLE_Y)
    if dims is not None and len(xs) <= 10:
        ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.13, top=0.9)
    return fig


def plot_ee_paths(
    paths: torch.Tensor,
    path: str | Path,
    reference: torch.Tensor | None = None,
    title: str = "end-effector paths",
) -> Path:
    """End-effector paths ``(B, T+1, 3)`` seen from above (x-y) and from the side (x-z);
    ``reference`` paths (e.g. the demos') in grey. Starts are circles, ends crosses."""
    with drawing():
        return save_figure(ee_paths_figure(paths, reference, title), path)


def ee_paths_figure(
    paths: torch.Tensor,
    reference: torch.Tensor | None = None,
    title: str = "end-effector paths",
):
    """The figure of :func:`plot_ee_paths`."""
    fig = _figure((9, 4))
    axes = fig.subplots(1, 2)
    p = paths.detach().cpu().numpy()
    ref = None if reference is None else reference.detach().cpu().numpy()
    for ax, (i, j) in zip(axes, ((0, 1), (0, 2))):
        for r in () if ref is None else ref:
            ax.plot(r[:, i], r[:, j], color="0.75", lw=3)
        for b, traj in enumerate(p):
            (line,) = ax.plot(traj[:, i], traj[:, j], "-", lw=1.2, label=f"scene {b}")
            ax.plot(traj[[0], i], traj[[0], j], "o", color=line.get_color(), ms=4)
            ax.plot(traj[[-1], i], traj[[-1], j], "x", color=line.get_color(), ms=6)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.axis("equal")
    axes[0].set_title("from above", y=TITLE_Y)
    axes[1].set_title("from the side", y=TITLE_Y)
    if len(p) <= 10:
        axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.13, top=0.84, wspace=0.3)  # fixed
    return fig


def plot_joint_trajectories(
    x: torch.Tensor,
    path: str | Path,
    names: list[str] | None = None,
    reference: torch.Tensor | None = None,
    title: str = "joint trajectories",
) -> Path:
    """Every state coordinate of ``x (B, T+1, n)`` against time, one panel per
    coordinate (named by ``names``); ``reference`` trajectories in grey."""
    with drawing():
        return save_figure(joint_trajectories_figure(x, names, reference, title), path)


def joint_trajectories_figure(
    x: torch.Tensor,
    names: list[str] | None = None,
    reference: torch.Tensor | None = None,
    title: str = "joint trajectories",
):
    """The figure of :func:`plot_joint_trajectories`: ``n`` panels on a grid of up to four
    columns, sharing the time axis (its labels under the lowest panel of each column)."""
    xs = x.detach().cpu().numpy()
    ref = None if reference is None else reference.detach().cpu().numpy()
    n = xs.shape[-1]
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig = _figure((3 * cols, 2.2 * rows))
    first = None
    for k in range(n):  # only the panels that are drawn (no empty ones to lay out)
        ax = fig.add_subplot(rows, cols, k + 1, sharex=first)
        first = first or ax
        for r in () if ref is None else ref:
            ax.plot(r[:, k], color="0.75", lw=3)
        for traj in xs:
            ax.plot(traj[:, k], lw=1.2)
        ax.set_title(names[k] if names else f"x[{k}]", fontsize=8, y=TITLE_Y)
        ax.tick_params(labelsize=7, labelbottom=k + cols >= n)
        ax.locator_params(nbins=4)
    fig.suptitle(title)
    # a fixed layout: tight_layout drew the figure twice and cost half of `torchikkt plan`'s
    # plotting time (issue 22)
    top = 1.0 - 0.45 / (2.2 * rows)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.1 / rows, top=top, wspace=0.3, hspace=0.45)
    return fig

"""Demo-shifting baselines: the mean demo, or a start-weighted blend of demos, moved to a new
start and goal.

Every training demo ``x^i (T+1, n)`` is moved to a new start ``x_0`` and goal ``g`` by a linear
blend of its start offset and its goal offset over normalized time ``s_t = t / T``:

.. math::

    \\tilde x^i_t(x_0, g) = x^i_t + (1 - s_t)\\,(x_0 - x^i_0) + s_t\\,(g - x^i_T),

so ``\\tilde x^i_0 = x_0`` and ``\\tilde x^i_T = g`` exactly, and the offset to the demo fades
linearly from the start offset to the goal offset.

* :class:`MeanDemo` returns the mean of the moved demos, which is the mean training demo
  ``m_t`` moved the same way: ``m_t + (1 - s_t)(x_0 - m_0) + s_t (g - m_T)``. It is the
  trivial baseline a learned cost must beat: it knows the average shape and nothing about
  how a motion from another start differs.
* :class:`DemoBlend` weights the moved demos by how close their starts are to the new start,
  a Nadaraya-Watson average with a Gaussian kernel of width ``h`` (state units):
  ``κ_i ∝ exp(-‖x_0 - x^i_0‖² / (2 h²))``, ``Σ κ_i = 1``. ``h → ∞`` gives :class:`MeanDemo`,
  ``h → 0`` the moved demo whose start is nearest.

:class:`DemoBlend` with ``align="arc"`` blends over arc length instead of time: each demo
is resampled at equal fractions ``q_k = k / T`` of its path length (and moved to the new
start and goal with ``(1 - q)`` and ``q`` in place of ``(1 - s_t)`` and ``s_t``), the moved
demos are averaged with the same weights, and the blended path is re-timed by the blended
timing profile (each demo's path fraction at step ``t``, averaged with the same weights).
Demos drawn at different speeds then average point by point along their paths instead of
at equal times, which cuts fewer corners.

Both take tensors or array-likes; the trajectories they return are ``torch.float64`` (the
computations are differentiable in the start and goal, so the blend can serve as the
reference of a cost term: :class:`~torchikkt.problem.ReferenceTracking`).

A scene may give the goal in task space (a point the tool must reach): built with
``ik=TaskGoal(robot, link, point)`` (:class:`~torchikkt.baselines.TaskGoal`), both take
``rollout(start, target=p)`` and move the demos to the joint state that inverse kinematics
finds for ``p``, seeded with the blend's own goal (the demos' weighted final state), so the
goal posture is the demos' moved only as far as the target asks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError, NonFiniteError, ShapeError
from .task_goal import TaskGoal

__all__ = ["DemoBlend", "MeanDemo", "arc_fractions", "blend_weights", "shift_demos"]

DT = torch.float64


def _tensor(value, name: str) -> torch.Tensor:
    out = torch.as_tensor(value, dtype=DT) if not isinstance(value, torch.Tensor) else value
    if not out.is_floating_point():
        out = out.to(DT)
    if not bool(torch.isfinite(out).all()):
        raise NonFiniteError(f"{name} must be finite; it holds NaN or inf")
    return out


def as_demos(demos) -> torch.Tensor:
    """Demos as a float ``(D, T+1, n)`` tensor (one ``(T+1, n)`` gets ``D = 1``).

    Raises:
        ShapeError: another shape. NonFiniteError: NaN or inf.
    """
    x = _tensor(demos, "demos")
    if x.ndim == 2:
        x = x[None]
    if x.ndim != 3 or x.shape[0] < 1 or x.shape[1] < 2 or x.shape[2] < 1:
        raise ShapeError(
            f"demos must have shape (T+1, n) or (D, T+1, n) with T >= 1, got {tuple(x.shape)}"
        )
    return x


def as_points(value, n: int, name: str, like: torch.Tensor) -> torch.Tensor:
    """States ``(n,)`` or ``(B, n)`` as a ``(B, n)`` tensor of ``like``'s dtype and device.

    Raises:
        ShapeError: another shape. NonFiniteError: NaN or inf.
    """
    p = _tensor(value, name).to(like)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != n:
        raise ShapeError(
            f"{name} must have shape (n,) or (B, n) with n = {n}, got {tuple(p.shape)}"
        )
    return p


def shift_demos(demos: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Move every demo to every new start and goal (module docstring).

    Args:
        demos: ``(D, T+1, n)`` demos.
        start: ``(B, n)`` new starts.
        goal: ``(B, n)`` new goals.

    Returns:
        ``(B, D, T+1, n)``: ``out[b, i]`` is demo ``i`` moved to ``start[b]`` and ``goal[b]``.
    """
    T = demos.shape[1] - 1
    s = torch.linspace(0.0, 1.0, T + 1, dtype=demos.dtype, device=demos.device)[:, None]
    d_start = start[:, None, :] - demos[None, :, 0, :]  # (B, D, n)
    d_goal = goal[:, None, :] - demos[None, :, -1, :]
    return demos[None] + (1.0 - s) * d_start[:, :, None, :] + s * d_goal[:, :, None, :]


def arc_fractions(demos: torch.Tensor) -> torch.Tensor:
    """Fraction of its path length each demo has covered at each step.

    Args:
        demos: ``(D, T+1, n)``.

    Returns:
        ``(D, T+1)``, non-decreasing from 0 to 1 (a demo that does not move: ``t / T``).
    """
    seg = (demos[:, 1:] - demos[:, :-1]).norm(dim=2)
    cum = torch.cat([seg.new_zeros(seg.shape[0], 1), seg.cumsum(dim=1)], dim=1)
    total = cum[:, -1:]
    T = demos.shape[1] - 1
    even = torch.linspace(0.0, 1.0, T + 1, dtype=demos.dtype, device=demos.device)
    return torch.where(total > 0, cum / torch.where(total > 0, total, 1.0), even)


def _interp(grid: torch.Tensor, values: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear interpolation along dim -2 of ``values (..., K, n)`` given at the
    increasing ``grid (K,)`` or per row ``grid (..., K)``, at ``query (..., L)``."""
    K = values.shape[-2]
    if grid.ndim == 1:
        grid = grid.expand(*query.shape[:-1], K)
    hi = torch.searchsorted(grid.contiguous(), query.contiguous()).clamp(1, K - 1)
    lo = hi - 1
    g_lo, g_hi = grid.gather(-1, lo), grid.gather(-1, hi)
    span = g_hi - g_lo
    frac = torch.where(span > 0, (query - g_lo) / torch.where(span > 0, span, 1.0), 0.0)
    frac = frac.clamp(0.0, 1.0)[..., None]
    idx = lambda i: i[..., None].expand(*i.shape, values.shape[-1])  # noqa: E731
    v_lo, v_hi = values.gather(-2, idx(lo)), values.gather(-2, idx(hi))
    return v_lo + frac * (v_hi - v_lo)


def blend_weights(starts: torch.Tensor, start: torch.Tensor, width: float | None) -> torch.Tensor:
    """Gaussian-kernel weights of demos by the distance of their starts to new starts.

    Args:
        starts: ``(D, n)`` the demos' starts.
        start: ``(B, n)`` new starts.
        width: Kernel width ``h`` (state units), or ``None`` for equal weights (``h = ∞``).

    Returns:
        ``(B, D)`` weights, each row summing to 1.
    """
    B, D = start.shape[0], starts.shape[0]
    if width is None:
        return torch.full((B, D), 1.0 / D, dtype=start.dtype, device=start.device)
    d2 = ((start[:, None, :] - starts[None, :, :]) ** 2).sum(dim=2)
    # softmax subtracts the row maximum, so a tiny width never underflows to 0 / 0
    return torch.softmax(-0.5 * d2 / width**2, dim=1)


@dataclass
class DemoBlend:
    """The start-weighted blend of the training demos moved to a new start and goal.

    Args:
        width: Kernel width ``h`` in state units (``> 0``), or ``None`` for equal weights
            (then, with ``align="time"``, this is :class:`MeanDemo`).
        align: ``"time"`` (blend the demos at equal normalized times) or ``"arc"`` (at
            equal fractions of their path length, re-timed by the blended timing profile;
            module docstring).
        ik: a :class:`~torchikkt.baselines.TaskGoal`, so that :meth:`rollout` takes a
            task-space ``target`` in place of a joint-space goal.

    Attributes:
        demos: ``(D, T+1, n)`` float64 training demos after :meth:`fit`.

    Raises:
        ConfigError: a width that is not a positive number.
    """

    width: float | None = None
    align: str = "time"
    demos: torch.Tensor | None = field(default=None, repr=False)
    ik: TaskGoal | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.align not in ("time", "arc"):
            raise ConfigError(f"align must be 'time' or 'arc', got {self.align!r}")
        if self.width is not None:
            w = self.width
            if (
                isinstance(w, bool)
                or not isinstance(w, (int, float))
                or not (math.isfinite(w) and w > 0)
            ):
                raise ConfigError(f"width must be a positive number or None, got {w!r}")
            self.width = float(w)

    def fit(self, demos) -> DemoBlend:
        """Keep the training demos.

        Args:
            demos: ``(D, T+1, n)`` (or one ``(T+1, n)``) demos sampled at the same times.

        Returns:
            ``self``.

        Raises:
            ShapeError: a wrong shape. NonFiniteError: NaN or inf.
        """
        self.demos = as_demos(demos).detach().to(DT).clone()
        if self.align == "arc":
            x = self.demos
            T = x.shape[1] - 1
            self._profile = arc_fractions(x)  # (D, T+1)
            q = torch.linspace(0.0, 1.0, T + 1, dtype=DT)
            # each demo at equal path fractions q (a demo that does not move: its samples)
            self._by_arc = _interp(self._profile, x, q.expand(x.shape[0], T + 1))
        return self

    def _fitted(self) -> torch.Tensor:
        if self.demos is None:
            raise ConfigError(f"{type(self).__name__}: call fit() before weights() or rollout()")
        return self.demos

    def weights(self, start) -> torch.Tensor:
        """``(B, D)`` blend weights of the training demos for new starts ``(B, n)``."""
        x = self._fitted()
        start = as_points(start, x.shape[2], "start", x)
        return blend_weights(x[:, 0], start, self.width)

    def rollout(self, start, goal=None, *, target=None) -> torch.Tensor:
        """The blend moved to new starts and goals.

        Args:
            start: ``(n,)`` or ``(B, n)`` starts (differentiable).
            goal: ``(n,)`` or ``(B, n)`` goals; ``None``: the mean of the demos' goals.
            target: ``(3,)`` or ``(B, 3)`` task-space targets in place of ``goal`` (needs
                ``ik``): the goal is the joint state that :attr:`ik` solves for the target,
                seeded with the blend's own goal ``Σ_i κ_i x^i_T``.

        Returns:
            ``(B, T+1, n)``; ``[:, 0]`` is ``start`` and ``[:, -1]`` is ``goal``.

        Raises:
            ConfigError: not fitted; a target without ``ik`` or with a goal; a target IK
                does not reach. ShapeError: a start or goal without ``n`` columns.
        """
        x = self._fitted()
        n = x.shape[2]
        start = as_points(start, n, "start", x)
        if target is not None:
            seed = blend_weights(x[:, 0], start, self.width) @ x[:, -1]
            goal = ik_goal(type(self).__name__, self.ik, goal, target, seed)
        goal = x[:, -1].mean(dim=0) if goal is None else goal
        goal = as_points(goal, n, "goal", x)
        if goal.shape[0] == 1 and start.shape[0] > 1:
            goal = goal.expand(start.shape[0], n)
        if goal.shape[0] != start.shape[0]:
            raise ShapeError(
                f"goal must have one row or as many rows as start ({start.shape[0]}), "
                f"got {goal.shape[0]}"
            )
        kappa = blend_weights(x[:, 0], start, self.width)  # (B, D)
        if self.align == "time":
            moved = shift_demos(x, start, goal)  # (B, D, T+1, n)
            return torch.einsum("bd,bdtn->btn", kappa, moved)
        T = x.shape[1] - 1
        q = torch.linspace(0.0, 1.0, T + 1, dtype=x.dtype)
        path = torch.einsum("bd,bdtn->btn", kappa, shift_demos(self._by_arc, start, goal))
        timing = kappa @ self._profile  # (B, T+1), from 0 to 1
        out = _interp(q, path, timing)
        # the ends are exact whatever the rounding of the interpolation
        return torch.cat([start[:, None], out[:, 1:-1], goal[:, None]], dim=1)


def ik_goal(owner: str, ik: TaskGoal | None, goal, target, seed: torch.Tensor) -> torch.Tensor:
    """The joint-space goal of a task-space ``target`` for the baseline ``owner``: ``ik``'s
    solution seeded with ``seed (B, n)``.

    Raises:
        ConfigError: no ``ik``, or both a goal and a target.
    """
    if ik is None:
        raise ConfigError(
            f"{owner}: a task-space target needs inverse kinematics; build it with "
            f"{owner}(..., ik=TaskGoal(robot, link, point))"
        )
    if goal is not None:
        raise ConfigError(f"{owner}: give a joint-space goal or a task-space target, not both")
    return ik.solve(target, seed.detach())


@dataclass
class MeanDemo(DemoBlend):
    """The mean training demo moved to a new start and goal (module docstring):
    ``m_t + (1 - s_t)(x_0 - m_0) + s_t (g - m_T)`` with ``s_t = t / T``.

    A :class:`DemoBlend` with equal weights over normalized time; it takes no width and no
    alignment.
    """

    def __post_init__(self) -> None:
        if self.width is not None:
            raise ConfigError("MeanDemo weighs all demos equally; it takes no width")
        if self.align != "time":
            raise ConfigError("MeanDemo averages at equal times; use DemoBlend(align='arc')")

"""Task-space goals for the copying baselines: inverse kinematics of a target point.

A copying baseline (:class:`~torchikkt.baselines.MeanDemo`,
:class:`~torchikkt.baselines.DemoBlend`, :class:`~torchikkt.baselines.ProMP`) moves
demos to a *joint-space* goal. A scene that gives the goal as a point in the world (a
target for the tool) needs a joint state there first:
:class:`TaskGoal` solves

.. math::

    p(q) = p^\\star, \\qquad p(q) = R(q)\\, a + o(q)

(``a`` a point in the frame of ``link``, ``(R, o)`` its forward kinematics) by damped
Gauss-Newton steps ``Δq = J^\\top (J J^\\top + λ I)^{-1} (p^\\star - p(q))`` from a seed,
each step clipped to the URDF joint limits. Next to a limit the clipped steps converge
slowly (linearly): a target there may need more than the default 200 steps to 1e-9 m, and
the error then says so ("still shrinking: raise max_iterations"); holding the joints at
their limits instead (an active set) is not used: it converges to the bounded problem's
nearest stationary point, which can be far from the target where the clipped path gets
there. The steps are minimum-norm, so on a redundant
arm the solution is the one reached from the seed (close to it; not the globally nearest):
the baselines seed it with their own goal (the blended demos' final state), so the goal
posture stays that of the demos and only moves as far as the target asks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch.func import jacrev, vmap

from ..errors import ConfigError, ShapeError
from ..robot import Robot

__all__ = ["TaskGoal"]

DT = torch.float64


@dataclass
class TaskGoal:
    """Inverse kinematics of a point of one link (module docstring).

    Args:
        robot: the arm; states are its joint vectors ``(n,)``.
        link: the link whose point must reach the target.
        point: ``a``, the point in the link's frame (m).
        tol: stop when ``‖p(q) - p*‖ ≤ tol`` (m) for every target (or at rounding level,
            ``1e-12 max(1, max |p*|)``, where that is larger: :meth:`tolerance`).
        max_iterations: most Gauss-Newton steps.
        damping: ``λ`` of the steps (m²).

    Raises:
        ConfigError: bad settings. RobotModelError: an unknown link.
    """

    robot: Robot
    link: str
    point: Sequence[float] = (0.0, 0.0, 0.0)
    tol: float = 1e-9
    max_iterations: int = 200
    damping: float = 1e-8

    def __post_init__(self) -> None:
        self.robot.check_link(self.link)
        if len(self.point) != 3:
            raise ConfigError(f"TaskGoal: point must have 3 entries, got {self.point!r}")
        if not (self.tol > 0 and self.damping >= 0 and self.max_iterations >= 1):
            raise ConfigError(
                "TaskGoal: tol > 0, damping >= 0 and max_iterations >= 1 expected, got "
                f"{self.tol}, {self.damping}, {self.max_iterations}"
            )

    def position(self, q: torch.Tensor) -> torch.Tensor:
        """``p(q)``: the point in the world, ``(..., 3)`` for joint vectors ``(..., n)``."""
        pose = self.robot.link_pose(q, self.link)
        a = torch.as_tensor(self.point, dtype=q.dtype, device=q.device)
        return pose[..., :3, :3] @ a + pose[..., :3, 3]

    def solve(self, target, seed) -> torch.Tensor:
        """Joint states whose point is at the targets.

        Args:
            target: ``(3,)`` or ``(B, 3)`` world points.
            seed: ``(n,)`` or ``(B, n)`` starting joint states (one row: shared).

        Returns:
            ``(B, n)`` float64 joint states within the joint limits.

        Raises:
            ShapeError: wrong shapes. ConfigError: a target the steps do not reach within
                ``tol`` (out of reach, or behind a joint limit from this seed).
        """
        p_star = torch.as_tensor(target, dtype=DT).reshape(-1, 3)
        n = self.robot.n_joints
        q = torch.as_tensor(seed, dtype=DT).detach().clone()
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != n:
            raise ShapeError(
                f"TaskGoal: seed must be (n,) or (B, n) with n = {n}, got {tuple(q.shape)}"
            )
        if q.shape[0] == 1 and p_star.shape[0] > 1:
            q = q.expand(p_star.shape[0], n).clone()
        if q.shape[0] != p_star.shape[0]:
            raise ShapeError(
                f"TaskGoal: {p_star.shape[0]} targets and {q.shape[0]} seeds; "
                "give one seed or one per target"
            )
        lower, upper = (v.to(DT) for v in self.robot.joint_limits())
        q = torch.minimum(torch.maximum(q, lower), upper)
        jac = vmap(jacrev(self.position))
        eye = torch.eye(3, dtype=DT)
        tol = self.tolerance(p_star)
        history = []
        for _ in range(self.max_iterations):
            err = p_star - self.position(q)
            history.append(float(err.norm(dim=1).max()))
            if history[-1] <= tol:
                return q
            J = jac(q)  # (B, 3, n)
            step = self._step(J, err, eye)
            q = torch.minimum(torch.maximum(q + step, lower), upper)
        miss = (p_star - self.position(q)).norm(dim=1)
        if float(miss.max()) <= tol:
            return q
        worst = int(miss.argmax())
        # still shrinking over the last steps (by more than a tenth): more steps would do
        moving = len(history) >= 10 and float(miss.max()) < 0.9 * history[-10]
        why = (
            "it was still shrinking: raise max_iterations"
            if moving
            else "give a reachable target, another seed, or a joint-space goal"
        )
        raise ConfigError(
            f"TaskGoal: the {self.link} point does not reach target {worst} "
            f"({p_star[worst].tolist()}) within {tol:.3g} m from its seed: "
            f"{float(miss[worst]):.3g} m left after {self.max_iterations} steps; {why}"
        )

    def tolerance(self, target: torch.Tensor) -> float:
        """The distance (m) a solution may leave: ``tol``, or rounding level where that is
        larger: ``1e-12 × max(1, max |p*|)`` (a target far from the origin, or a model in
        other units, cannot be met to an absolute 1e-9 in float64)."""
        scale = max(1.0, float(torch.as_tensor(target, dtype=DT).abs().max()))
        return max(self.tol, 1e-12 * scale)

    def _step(self, J: torch.Tensor, err: torch.Tensor, eye: torch.Tensor) -> torch.Tensor:
        """The damped minimum-norm Gauss-Newton step ``(B, n)``."""
        step = J.transpose(1, 2) @ torch.linalg.solve(
            J @ J.transpose(1, 2) + self.damping * eye, err[:, :, None]
        )
        return step[:, :, 0]

"""The inner loop's linear steps: damped Newton / Gauss-Newton solves per scene.

:class:`StepSolver` turns the matrices the augmented-Lagrangian inner loop assembles
(:mod:`torchikkt.plan.augmented`) into steps through the linear-algebra backend: the
Levenberg-Marquardt damped step (raising the damping where the matrix is not positive
definite), the Gauss-Newton step at most a given length, and the per-scene choice of
``second_order="auto"`` between the Newton and the Gauss-Newton matrix.
"""

from __future__ import annotations

import torch

from .backends import LinearSolver
from .banded import BlockBandedMatrix
from .options import PlanOptions

__all__ = ["StepSolver"]


class StepSolver:
    """The inner loop's step computations for one planning call.

    Args:
        opts: the options (the damping schedule).
        backend: the linear-algebra backend that solves the systems.
    """

    def __init__(self, opts: PlanOptions, backend: LinearSolver) -> None:
        self.opts = opts
        self.backend = backend

    def chosen_step(self, gn, curv, grad, damping, first, radius, ndamp, slow, try_newton):
        """The step of ``second_order="auto"``: the matrix is chosen per scene.

        With ``G`` the Gauss-Newton matrix and ``C`` the second derivatives, a scene that
        tries it (``try_newton``) steps with the Newton matrix ``G + C + δ s I`` where that is
        positive definite at its current damping ``δ``. On its first step (``first``) ``δ``
        is raised until ``G + C + δ s I`` is definite, as for ``second_order=True``, but not
        carried on to later steps; that raised damping is remembered (``ndamp``). A scene
        whose Gauss-Newton progress was slow (``slow``, see ``InnerSolver.gn_slow``)
        tries the Newton matrix at ``ndamp`` next (raising ``ndamp`` where it is indefinite).
        Elsewhere the step is with ``G + δ s_G I`` (``G`` is positive semidefinite by
        construction; damped further only where even that factorization fails), at most
        ``radius`` long
        (``InnerSolver.gn_step_growth`` times the scene's last accepted step).

        Raising ``δ`` until the Newton matrix is definite and carrying it on (``True``)
        shrinks a scene's steps for many iterations, since ``δ`` falls by
        ``damping_decrease`` per full step only. The damped Newton first step keeps a start
        far from any minimizer from jumping by a long Gauss-Newton step into another
        basin (measured on the learned door cost, see the README).

        Args:
            gn: the Gauss-Newton matrices ``G``.
            curv: the second derivatives ``C`` (same band).
            grad: ``(B, T, n)`` the gradients.
            damping: ``(B,)`` the current relative dampings.
            first: ``(B,)`` bool, the scenes taking their first step.
            radius: ``(B,)`` the longest Gauss-Newton step (Euclidean norm over ``x``).
            ndamp: ``(B,)`` the remembered Newton dampings.
            slow: ``(B,)`` bool, the scenes with slow Gauss-Newton progress.
            try_newton: ``(B,)`` bool, the scenes that try the Newton matrix at ``δ``.

        Returns:
            ``step``, ``solved (B,)`` and the new dampings, as :meth:`damped_step`, then
            the remembered Newton dampings, the scenes that took a Gauss-Newton step and
            those whose attempt at the Newton matrix at ``δ`` failed.
        """
        opts = self.opts
        newton = BlockBandedMatrix(gn.data + curv.data)
        scale = newton.diagonal().abs().mean(1).clamp(min=1e-300)
        ndamp = torch.where(first, damping, ndamp)
        b = grad.shape[0]
        step = torch.zeros_like(grad)
        solved = torch.zeros(b, dtype=torch.bool, device=grad.device)
        systems = self.backend.shifted(newton)  # every try with the Newton matrix
        att = torch.nonzero(try_newton).flatten()
        if att.numel() == b:
            z, ok = systems.solve(None, damping * scale, -grad)
            if bool(ok.all()):
                none = torch.zeros_like(ok)
                return z, ok, damping, ndamp, none, none
            step[ok] = z[ok]
            solved |= ok
        elif att.numel() > 0:
            self._solve_into(systems, att, damping[att] * scale[att], grad, step, solved)
        failed_n = try_newton & ~solved
        damping = damping.clone()
        # the first step: the damped Newton step; its raised damping is not kept
        search = torch.nonzero(~solved & first).flatten()
        if search.numel() > 0:
            z, ok, d = self._damped(systems, search, scale[search], grad[search], damping[search])
            step[search] = z
            solved[search] = ok
            ndamp[search] = d
        # slow Gauss-Newton progress: the Newton matrix at the scene's remembered damping
        retry = torch.nonzero(~solved & ~first & slow & (ndamp > damping)).flatten()
        if retry.numel() > 0:
            ok = self._solve_into(systems, retry, ndamp[retry] * scale[retry], grad, step, solved)
            bad = retry[~ok]
            ndamp[bad] = (ndamp[bad] * opts.damping_increase).clamp(max=opts.damping_max)
        # the others: the Gauss-Newton matrix
        used_gn = ~solved & ~first
        fall = torch.nonzero(used_gn).flatten()
        if fall.numel() > 0:
            z, ok, dmp = self.gn_step(gn.select(fall), grad[fall], damping[fall], radius[fall])
            step[fall] = z
            solved[fall] = ok
            damping[fall] = dmp
        return step, solved, damping, ndamp, used_gn, failed_n

    def solve_rows(self, matrix, rows, shift, grad, step, solved) -> torch.Tensor:
        """Solve ``(M + shift I) z = -∇`` for the scenes ``rows`` of ``matrix``; write ``z``
        into ``step`` and mark ``solved`` where the factorization succeeded.

        Returns:
            ``ok``: bool over ``rows``.
        """
        return self._solve_into(self.backend.shifted(matrix), rows, shift, grad, step, solved)

    @staticmethod
    def _solve_into(systems, rows, shift, grad, step, solved) -> torch.Tensor:
        """:meth:`solve_rows` on prepared :class:`~torchikkt.plan.backends.ShiftedBands`."""
        z, ok = systems.solve(rows, shift, -grad[rows])
        step[rows[ok]] = z[ok]
        solved[rows[ok]] = True
        return ok

    def gn_step(self, gn, grad, damping, radius):
        """The damped Gauss-Newton step, at most ``radius (B,)`` long (where that is > 0)."""
        z, ok, dmp = self.damped_step(gn, grad, damping)
        zn = z.flatten(1).norm(dim=1)
        cap = (zn > radius) & (radius > 0)
        z = z * torch.where(cap, radius / zn, torch.ones_like(zn))[:, None, None]
        return z, ok, dmp

    def damped_step(self, hess, grad, damping):
        """Solve ``(H + δ s I) z = -∇`` per scene, raising ``δ`` where ``H + δ s I`` is not
        positive definite (at most 30 tries, or until ``δ`` passes ``damping_max``).

        Returns:
            ``step``, ``solved (B,)`` and the (raised) dampings.
        """
        scale = hess.diagonal().abs().mean(1).clamp(min=1e-300)
        return self._damped(self.backend.shifted(hess), None, scale, grad, damping)

    def _damped(self, systems, rows, scale, grad, damping):
        """:meth:`damped_step` of the scenes ``rows`` (``None``: all) of prepared
        :class:`~torchikkt.plan.backends.ShiftedBands`, with their ``scale``, ``grad`` and
        ``damping``; every try a solve of the tried scenes only (the band prepared once)."""
        opts = self.opts
        step, solved = systems.solve(rows, damping * scale, -grad)
        if bool(solved.all()):
            return step, solved, damping
        step = torch.where(solved[:, None, None], step, torch.zeros_like(step))
        for _attempt in range(opts.inner.damping_tries - 1):
            damping = torch.where(solved, damping, damping * opts.damping_increase)
            if bool(((damping > opts.damping_max) & ~solved).any()):
                break
            pending = torch.nonzero(~solved).flatten()
            outer = pending if rows is None else rows[pending]
            z, ok = systems.solve(outer, damping[pending] * scale[pending], -grad[pending])
            step[pending[ok]] = z[ok]
            solved[pending[ok]] = True
            if bool(solved.all()):
                break
        return step, solved, damping

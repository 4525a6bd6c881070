"""The polish's KKT systems and their solutions: what a backend receives and returns.

Kept apart from :mod:`~torchikkt.plan.backends.base` (the interface and the registry) so that
the solvers (:mod:`~torchikkt.plan.backends.kkt_host`, the torch backend) depend on these
data types only, not on the registry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from ...problem.windows import WindowJacobian

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = ["KKTStep", "KKTSystem"]


@dataclass
class KKTSystem:
    """The KKT systems of one polish step over a batch of ``B`` scenes.

    ``hessian``, ``grad_f`` and ``grad_l`` carry ``ρ A_Wᵀ A_W`` and ``ρ A_Wᵀ c_W`` of the
    working set ``W`` (the equality rows and the active inequality rows): the same KKT solution,
    better conditioned where only the constraints pin the trajectory.

    Attributes:
        hessian: ``H + ρ A_Wᵀ A_W``, ``B`` matrices.
        grad_f: ``(B, T, n)`` cost gradient (plus the shift).
        grad_l: ``(B, T, n)`` Lagrangian gradient at ``(nu_h, nu_g)`` (plus the shift).
        eq_jac: per equality term, its Jacobian (values ``(B, R, m, K, n)``).
        eq_values: per equality term, ``h`` of shape ``(B, R, m)``.
        nu_h: per equality term, the current multipliers ``(B, R, m)``.
        ineq_jac: per inequality term, its Jacobian.
        ineq_values: per inequality term, ``g`` of shape ``(B, R, m)``.
        nu_g: per inequality term, the current multipliers (0 off the working set).
        active: per inequality term, ``(B, R, m)`` bool: the working set.
        rho: ``(B,)`` the ``ρ`` of the shift.
        damped: ``(B,)`` bool, where ``Ĥ`` stays indefinite at every tried ``ρ``, take the step
            of ``Ĥ + δ s I`` (an inertia correction) instead of the plain Newton step;
            ``None``: nowhere.
        damping: ``(B,)`` where the search for ``δ`` starts (the relative ``δ`` of the scene's
            last damped step, :attr:`KKTStep.damping`; 0 or ``None``: at the first tried
            value). The search ends at the same ``δ`` from any start; a start near it saves
            the factorizations of the values below.
    """

    hessian: BlockBandedMatrix
    grad_f: torch.Tensor
    grad_l: torch.Tensor
    eq_jac: list[WindowJacobian]
    eq_values: list[torch.Tensor]
    nu_h: list[torch.Tensor]
    ineq_jac: list[WindowJacobian]
    ineq_values: list[torch.Tensor]
    nu_g: list[torch.Tensor]
    active: list[torch.Tensor]
    rho: torch.Tensor
    damped: torch.Tensor | None = None
    damping: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        """``B``."""
        return self.grad_f.shape[0]


@dataclass
class KKTStep:
    """The solution of a :class:`KKTSystem`.

    Attributes:
        dx: ``(B, T, n)`` Newton steps of ``x_{1:T}`` (zero where not ``ok``).
        nu_h: per equality term, the new multipliers ``(B, R, m)``.
        nu_g: per inequality term, the new multipliers, ``≥ 0``, exactly 0 off the working
            set and on rows the step released from it.
        ok: ``(B,)`` bool, ``False`` where the system could not be solved.
        damping: ``(B,)`` the smallest tried relative ``δ`` at which ``Ĥ + δ s I`` factorized
            (the step used the margin times it), 0 where no damping entered; ``None``: not
            reported.
    """

    dx: torch.Tensor
    nu_h: list[torch.Tensor]
    nu_g: list[torch.Tensor]
    ok: torch.Tensor
    damping: torch.Tensor | None = None

"""A pass that several terms share: computed once per evaluation on the states they read.

Terms of window order 0 that read the same expensive function of a state (the robot terms:
forward kinematics of some frames, with their twists) may say so with
:meth:`~torchikkt.problem.Term.shared_pass`: a :class:`SharedSource` and the *items* the term
needs from it (its frames). A solver that evaluates many such terms at once (the planner's
:class:`~torchikkt.plan.model.Model`) then unites the items of all terms with the same
source, computes them in one :meth:`SharedSource.compute` on the union of the terms' active
steps, and hands each term its rows (:meth:`SharedSource.take`) through
:meth:`~torchikkt.problem.Term.from_shared` (values and Jacobian) and
:meth:`~torchikkt.problem.Term.hessian_from_shared` (weighted second derivatives), instead
of one pass per term and derivative.

The shared results are the same numbers the term's own :meth:`~torchikkt.problem.Term.
value_and_jacobian` and :meth:`~torchikkt.problem.Term.window_hessian` compute: a term
implements both through the same code.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import torch

__all__ = ["SharedSource"]


class SharedSource:
    """A computation of per-item results on ``N`` states at once (e.g. frame kinematics).

    Items are hashable and compared by equality (a term's frames); results are opaque to the
    caller, which only passes them back to the terms and selects rows with :meth:`take`.
    Sources are compared by identity: terms share a pass when their sources are one object.
    """

    def compute(
        self, items: Sequence[Hashable], x: torch.Tensor, y: torch.Tensor, *, derivatives: bool
    ) -> list[object]:
        """The results of ``items`` on the states ``x (N, n)`` of the scenes ``y (N, p)``.

        Args:
            items: the items, in the caller's order.
            x: ``(N, n)`` states.
            y: ``(N, p)`` their scenes.
            derivatives: also what derivatives need (False: values only).

        Returns:
            One result per item.

        Raises:
            UnsupportedAnalyticForm: an item this source has no form for (the caller then
                evaluates the terms that need it on their own).
        """
        raise NotImplementedError

    def take(self, result: object, index: torch.Tensor) -> object:
        """The rows ``index (M,)`` of one item's result."""
        raise NotImplementedError

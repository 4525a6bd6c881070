"""A feature that tracks a reference trajectory given in the scene.

:class:`ReferenceTracking` is ``φ_t = x_t - r_t(y)`` where the reference ``r (T+1, n)`` is a
block of the scene vector ``y``. What computes the reference is the caller's choice: a
trajectory predicted from the start and goal (e.g. the start-weighted demo blend of
:class:`~torchikkt.baselines.DemoBlend`), a teleoperated path, a planner's output. The cost
then learns, per step, how closely a motion follows it against its other terms.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError, ShapeError
from .terms import Term, Times

__all__ = ["ReferenceTracking"]


class ReferenceTracking(Term):
    """``φ_t = x_t - r_t`` with the reference ``r`` read from the scene (order 0).

    The scene holds ``r`` flattened from ``y[offset]`` on: ``y[offset : offset + (T+1) n]``
    is ``r.reshape(-1)`` (steps ``0 .. T``, state coordinates fastest), so ``y`` has
    ``p = offset + (T+1) n`` entries.

    Args:
        name: Term name.
        n: State size.
        offset: Index of ``r_0[0]`` in ``y``.
        times: Active steps (default ``"all"``; a tracking term at ``T`` is inert when a
            final-state equality holds ``x_T``).

    Raises:
        ConfigError: ``n < 1`` or ``offset < 0``.
    """

    affine = True

    def __init__(self, name: str, n: int, offset: int = 0, times: Times = "all") -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{name}: n must be an int >= 1, got {n!r}")
        if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
            raise ConfigError(f"{name}: offset must be an int >= 0, got {offset!r}")
        super().__init__(name, order=0, dim=n, times=times)
        self.n = n
        self.offset = offset

    def output_dim(self, n: int) -> int:
        if n != self.n:
            raise ShapeError(f"term {self.name!r} tracks an n = {self.n} reference, got n = {n}")
        return n

    def reference(self, y: torch.Tensor) -> torch.Tensor:
        """The reference ``(T+1, n)`` held by one scene ``y (p,)``."""
        return y[self.offset :].reshape(-1, self.n)

    def window(self, xw, y, t):
        ref = self.reference(y)
        onehot = (torch.arange(ref.shape[0], device=xw.device) == t).to(xw)
        return xw[0] - onehot @ ref

    def scene_size(self, horizon: int) -> int:
        """``p = offset + (T+1) n``: the scene size this term needs for horizon ``T``."""
        return self.offset + (horizon + 1) * self.n

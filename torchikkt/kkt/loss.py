"""The inverse KKT loss as a drop-in ``nn.Module`` loss.

:class:`KKTLoss` behaves like a torch loss module: the demos it holds are buffers (``.to()``
moves and casts them, ``state_dict`` holds them and ``load_state_dict`` restores them), the
active sets of the held demos are computed once per device/dtype/contents and cached, and
``reduction`` is ``"sum"`` (the paper's loss), ``"mean"`` or ``"none"``.

Gradients. The loss is ``‖(I − P) ∇ₓf‖²`` with ``∇ₓf`` itself an autograd gradient of the
cost, so ``loss.backward()`` is a double backward (``create_graph=True``). Two consequences:

* Under ``torch.no_grad`` or ``torch.inference_mode`` (Lightning's default for
  ``validate`` / ``test``) the loss still needs ``∇ₓf``: it is computed in a local
  grad-enabled, non-inference region on copies of the inputs, and every tensor of the
  returned :class:`KKTOutput` is detached (a value without gradients).
* ``torch.compile`` of a cost or a step through this loss fails: compiled autograd does not
  support double backward. A cost that supplies ``gradient(x, y, *, create_graph)`` returning
  ``∇ₓf`` of shape ``(B, T, n)`` (as :class:`~torchikkt.costs.Cost` does from its
  residual blocks) is used instead of autograd; that hook is the place for an analytic or
  separately compiled gradient.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import nn

from ..errors import ConfigError, NonFiniteError, ShapeError
from ..problem.problem import Problem
from .multipliers import (
    ActiveSet,
    Projector,
    active_sets,
    live_active_sets,
    nonneg_multipliers,
)

REDUCTIONS = ("sum", "mean", "none")
"""The accepted ``reduction`` arguments of :class:`KKTLoss`."""


@dataclass(frozen=True, eq=False)
class KKTOutput(Mapping):
    """What :class:`KKTLoss` returns; also a read-only mapping of its fields.

    Being a mapping with a ``"loss"`` key, it can be returned as is from a Lightning
    ``training_step`` (the other keys become the step's extra outputs).

    Attributes:
        loss: ``Σ_d ‖∇ₓL⁽ᵈ⁾‖²`` (``reduction="sum"``), its mean over demos (``"mean"``), or
            the per-demo values ``(D,)`` (``"none"``).
        residuals: ``(D,)`` per-demo ``‖∇ₓL⁽ᵈ⁾‖²``.
        stationarity: ``(D, T, n)`` the Lagrangian gradients ``∇ₓL⁽ᵈ⁾``.
        multipliers: per demo, ``λ (C_d,)`` of the active rows, for the cost as given (no
            normalization of its scale).
        labels: per demo, ``(term, step, component)`` of each active row.
        feasibility: ``(D,)`` per-demo ``‖h‖² + ‖max(g, 0)‖²`` at the demos when the
            constraints have learnable parameters (then ``feasibility_weight`` times it is in
            the loss); zeros otherwise.
    """

    loss: torch.Tensor
    residuals: torch.Tensor
    stationarity: torch.Tensor
    multipliers: list[torch.Tensor]
    labels: list[list[tuple[str, int, int]]]
    feasibility: torch.Tensor | None = None

    def __getitem__(self, key: str) -> Any:
        if key not in _OUTPUT_KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_OUTPUT_KEYS)

    def __len__(self) -> int:
        return len(_OUTPUT_KEYS)

    def detach(self) -> KKTOutput:
        """The same output with every tensor detached from the autograd graph."""
        return KKTOutput(
            self.loss.detach(),
            self.residuals.detach(),
            self.stationarity.detach(),
            [m.detach() for m in self.multipliers],
            self.labels,
            None if self.feasibility is None else self.feasibility.detach(),
        )


_OUTPUT_KEYS = tuple(f.name for f in fields(KKTOutput))


class KKTLoss(nn.Module):
    """Inverse KKT loss ``ℓ(θ) = Σ_d ‖∇ₓf(x̂⁽ᵈ⁾, ŷ⁽ᵈ⁾; θ) + J̃cᵀ λ⁽ᵈ⁾(θ)‖²``.

    The multipliers of the active constraints are eliminated by least squares
    (see :mod:`torchikkt.kkt.multipliers`); the loss is differentiable with
    respect to the cost's parameters, and to the constraints' learnable parameters
    (:meth:`~torchikkt.problem.Term.learnable_parameters`, e.g. a
    :class:`~torchikkt.problem.DiscreteDynamics` model's ``theta``). With such parameters
    the active sets are recomputed at every call, and the loss adds the demos' primal
    feasibility ``feasibility_weight · Σ_d (‖h‖² + ‖max(g, 0)‖²)``: stationarity alone
    would reward parameters that let the constraints absorb the cost gradient however
    badly the demos then violate them.

    .. math::

        \\ell^{(d)}(\\theta) = \\| (I - \\tilde J_c^\\top (\\tilde J_c \\tilde J_c^\\top)^{+}
        \\tilde J_c)\\, \\nabla_x f \\|^2

    Args:
        problem: constraints (and horizon / state size) of the skill; its features are not
            used, so a problem with no features works for a cost of your own.
        x: optional ``(D, T+1, n)`` demos, held as the buffer ``x`` (``None``: pass demos to
            each call).
        y: optional ``(D, p)`` scenes for ``x`` (buffer ``y``; default ``p = 0``).
        tol: activity tolerance ``|g| ≤ tol`` of inequalities.
        nonneg: enforce ``λ ≥ 0`` on active inequalities.
        reduction: ``"sum"`` (the paper's loss), ``"mean"`` over demos, or ``"none"``
            (the ``(D,)`` per-demo residuals).
        rtol: relative singular-value cutoff for rank detection.
        feasibility_weight: weight of the feasibility term (only with learnable constraint
            parameters).

    Raises:
        ConfigError: an unknown ``reduction``.
        ShapeError: demos or scenes that do not fit the problem.
        NonFiniteError: NaN / inf in the demos (a NaN loss would train nothing).

    Call ``loss(cost)`` with the held demos, or ``loss(cost, x, y)`` for a new batch.
    ``cost`` is any module or callable ``cost(x, y) -> (B,)``; one with a ``gradient(x, y,
    *, create_graph)`` method gives ``∇ₓf (B, T, n)`` itself. ``.to(device, dtype)`` moves the
    held demos; the active sets are recomputed for the new device, dtype or contents.
    """

    x: torch.Tensor | None
    y: torch.Tensor | None

    def __init__(
        self,
        problem: Problem,
        x: torch.Tensor | None = None,
        y: torch.Tensor | None = None,
        *,
        tol: float = 1e-6,
        nonneg: bool = False,
        reduction: str = "sum",
        rtol: float = 1e-10,
        feasibility_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.feasibility_weight = float(feasibility_weight)
        if reduction not in REDUCTIONS:
            raise ConfigError(f"reduction must be one of {list(REDUCTIONS)}, got {reduction!r}")
        self.problem = problem
        self.tol, self.nonneg, self.reduction, self.rtol = tol, nonneg, reduction, rtol
        self.register_buffer("x", None)
        self.register_buffer("y", None)
        self._cache: tuple[tuple, list[ActiveSet], list[Projector]] | None = None
        if x is not None:
            self.set_demos(x, y)
        elif y is not None:
            raise ShapeError("KKTLoss got scenes y but no demos x; pass both or neither")

    def set_demos(self, x: torch.Tensor, y: torch.Tensor | None = None) -> None:
        """Replace the held demos ``x (D, T+1, n)`` and scenes ``y (D, p)`` (checked now;
        their active sets are computed on the next call)."""
        y = x.new_zeros(x.shape[0], 0) if y is None else y
        self.problem.check_inputs(x, y)
        self.problem.check_finite(x, y)
        self.x, self.y = x.detach(), y.detach()
        self._cache = None

    def extra_repr(self) -> str:
        demos = "none" if self.x is None else f"{tuple(self.x.shape)}"
        return (
            f"demos={demos}, tol={self.tol:g}, nonneg={self.nonneg}, reduction={self.reduction!r}"
        )

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ) -> None:
        # The held demos are data, not weights of a fixed shape: a state dict restores them
        # whatever their number, also into a loss built without demos.
        for name in ("x", "y"):
            key = prefix + name
            if key in state_dict:
                self._buffers[name] = torch.empty_like(state_dict[key])
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
        )
        self._cache = None
        if self.x is not None and self.y is not None:
            self.problem.check_inputs(self.x, self.y)

    @staticmethod
    def _key(x: torch.Tensor, y: torch.Tensor) -> tuple:
        return tuple((t.data_ptr(), t._version, t.device, t.dtype, tuple(t.shape)) for t in (x, y))

    def _prepare(self, x: torch.Tensor, y: torch.Tensor):
        sets = (
            active_sets(self.problem, x, y, self.tol)
            if self.problem.has_constraints
            else [
                ActiveSet(
                    x.new_zeros(0, (x.shape[1] - 1) * x.shape[2]),
                    [],
                    torch.zeros(0, dtype=torch.bool, device=x.device),
                )
                for _ in range(x.shape[0])
            ]
        )
        projs = [Projector(a.jacobian, self.rtol, f"demo {d}: ") for d, a in enumerate(sets)]
        return sets, projs

    def _held(self) -> tuple[torch.Tensor, torch.Tensor, list[ActiveSet], list[Projector]]:
        if self.x is None or self.y is None:
            raise ShapeError(
                "KKTLoss has no demos: pass x (and y) here, to the constructor, or to set_demos"
            )
        if self.x.is_inference() or self.y.is_inference():
            # Demos set or moved under inference mode cannot enter autograd; hold normal
            # copies instead (made here, where inference mode is off).
            self._buffers["x"], self._buffers["y"] = self.x.clone(), self.y.clone()
        key = self._key(self.x, self.y)
        if self._cache is None or self._cache[0] != key:
            sets, projs = self._prepare(self.x, self.y)
            self._cache = (key, sets, projs)
        return self.x, self.y, self._cache[1], self._cache[2]

    def forward(
        self,
        cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        x: torch.Tensor | None = None,
        y: torch.Tensor | None = None,
    ) -> KKTOutput:
        """The KKT loss of ``cost`` on the held demos, or on ``x (B, T+1, n)``,
        ``y (B, p)``.

        Returns:
            :class:`KKTOutput`; detached when called under ``torch.no_grad`` or
            ``torch.inference_mode``.
        """
        if torch.is_inference_mode_enabled():
            # ∇ₓf needs autograd, which inference mode switches off: leave it locally and
            # work on normal (non-inference) copies of the inputs.
            with torch.inference_mode(False), torch.enable_grad():
                xs = None if x is None else x.clone()
                ys = None if y is None else y.clone()
                return self._compute(cost, xs, ys).detach()
        if not torch.is_grad_enabled():
            with torch.enable_grad():
                return self._compute(cost, x, y).detach()
        return self._compute(cost, x, y)

    def _compute(self, cost, x, y) -> KKTOutput:
        if x is None:
            if y is not None:
                raise ShapeError("KKTLoss got scenes y but no demos x; pass both or neither")
            x, y, sets, projs = self._held()
        else:
            y = x.new_zeros(x.shape[0], 0) if y is None else y
            self.problem.check_inputs(x, y)
            self.problem.check_finite(x, y)
            sets, projs = self._prepare(x, y)
        live, feas = None, x.new_zeros(x.shape[0])
        if self.problem.constraint_parameters():
            # learnable constraints: active sets and projections at the current parameters
            sets, live, feas = live_active_sets(self.problem, x, y, self.tol)
            projs = [Projector(a.jacobian, self.rtol, f"demo {d}: ") for d, a in enumerate(sets)]
        grad = _cost_gradient(cost, x, y)  # (D, T, n), differentiable in θ
        finite = torch.isfinite(grad.detach())
        if not bool(finite.all()):
            d, t, i = (int(v) for v in (~finite).nonzero()[0])
            raise NonFiniteError(
                f"the cost's gradient ∇ₓf is {float(grad.detach()[d, t, i])} at demo {d}, step "
                f"{t + 1}, coordinate {i} (and {int((~finite).sum()) - 1} more entries): the "
                f"cost returns NaN/inf there; check its parameters and operations (a log or "
                f"sqrt of a negative, a division by zero)"
            )
        d_count, shape = grad.shape[0], grad.shape[1:]
        res, lams, stat = [], [], []
        for d in range(d_count):
            g = grad[d].reshape(-1)
            proj = projs[d]
            if self.nonneg and bool(sets[d].inequality.any()):
                lam0 = nonneg_multipliers(sets[d], g)
                keep = ~sets[d].inequality.to(lam0.device) | (lam0 > 0)
                proj_d = Projector(sets[d].jacobian[keep], self.rtol, f"demo {d}: ")
                r, lam_k = proj_d.project(g, None if live is None else live[d][keep])
                lam = g.new_zeros(sets[d].size)
                lam = lam.index_put((keep.nonzero().flatten(),), lam_k)
                # the kept rows' λ ≥ 0 up to round-off: projected so λ_g ≥ 0 holds exactly
                # (the residual is that of the unprojected λ, equal to round-off)
                ineq_d = sets[d].inequality.to(lam.device)
                lam = torch.where(ineq_d, lam.clamp(min=0), lam)
            else:
                r, lam = proj.project(g, None if live is None else live[d])
            res.append(r.pow(2).sum())
            stat.append(r.reshape(shape))
            lams.append(lam)
        residuals = torch.stack(res)
        total = residuals + self.feasibility_weight * feas if live is not None else residuals
        if self.reduction == "sum":
            loss = total.sum()
        elif self.reduction == "mean":
            loss = total.mean()
        else:
            loss = total
        labels = [s.labels for s in sets]
        return KKTOutput(loss, residuals, torch.stack(stat), lams, labels, feas)


def _cost_gradient(cost, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``∇ₓ f`` on ``x_{1:T}``, differentiable with respect to the cost's parameters."""
    if hasattr(cost, "gradient"):
        g = cost.gradient(x, y, create_graph=True)
        want = (x.shape[0], x.shape[1] - 1, x.shape[2])
        if tuple(g.shape) != want:
            raise ShapeError(
                f"cost.gradient(x, y) must return ∇ₓf on x_1:T of shape {want}; "
                f"got {tuple(g.shape)}"
            )
        return g
    with torch.enable_grad():
        free = x[:, 1:].detach().requires_grad_(True)
        full = torch.cat([x[:, :1].detach(), free], dim=1)
        out = cost(full, y)
        if out.ndim != 1 or out.shape[0] != x.shape[0]:
            raise ShapeError(
                f"a cost must return one value per trajectory, shape ({x.shape[0]},); "
                f"got {tuple(out.shape)}"
            )
        (g,) = torch.autograd.grad(out.sum(), free, create_graph=True)
    return g

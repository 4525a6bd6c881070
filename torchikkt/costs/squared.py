"""The weighted squared-feature cost ``f = Σ_i Σ_{t ∈ steps_i} w_{i,t} ‖φ_{i,t}(x̃_t, y)‖²``."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, cast

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from .._checks import as_int
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import Term
from .base import Cost, Residual
from .weights import Direct, WeightMap, make_weight_map


class SquaredFeatureCost(Cost):
    """Weighted sum of squared features, each with its own weight map.

    Args:
        features: the feature terms ``φ_i``.
        horizon: ``T``.
        weights: a weight map (or its name / dict spec) used for every feature,
            or a mapping from feature name to map; features not named get
            ``default``.
        default: map for features missing from a mapping (``Direct`` when None).

    The weight vector over all slots, ``w ∈ R^E`` with ``E = Σ_i R_i``, is
    ``w = A ρ`` for linear maps, ``A`` block-diagonal (:meth:`weight_matrix`).
    """

    sums_squared_features: ClassVar[bool] = True
    """The cost states it is the plain weighted sum of squares of its features
    (:attr:`Cost.sums_squared_features`); a subclass that defines its own :meth:`forward` or
    :meth:`residuals` no longer does, unless it sets this itself."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        own = vars(cls)
        if ("forward" in own or "residuals" in own) and "sums_squared_features" not in own:
            cls.sums_squared_features = False

    def __init__(
        self,
        features: Sequence[Term],
        horizon: int,
        weights: WeightMap | str | dict | Mapping[str, WeightMap | str | dict] | None = None,
        default: WeightMap | str | dict | None = None,
    ) -> None:
        super().__init__()
        self.features = list(features)
        if not self.features:
            raise ConfigError(
                "a squared-feature cost needs at least one feature; for a cost of your own on "
                "a problem without features, pass that module to KKTLoss / plan directly"
            )
        self.horizon = as_int(horizon, "SquaredFeatureCost horizon", minimum=1)
        names = [f.name for f in self.features]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(
                f"feature names must be unique (each has its own weight map), repeated: {dup}; "
                f"give the features distinct name=... values"
            )
        if isinstance(weights, Mapping) and "type" not in weights:
            unknown = sorted(set(weights) - set(names))
            if unknown:
                raise ConfigError(
                    f"weights given for unknown features {unknown}; features: {names}"
                )
            specs = {n: weights.get(n, default) for n in names}
        else:
            specs = {n: weights if weights is not None else default for n in names}
        maps = {}
        for f in self.features:
            spec = specs[f.name]
            m = Direct() if spec is None else make_weight_map(copy.deepcopy(spec))
            m.build(f.steps(self.horizon))
            maps[f.name] = m
        self.maps = nn.ModuleDict(maps)

    @classmethod
    def from_problem(
        cls,
        problem: Problem,
        weights: WeightMap | str | dict | Mapping[str, WeightMap | str | dict] | None = None,
        default: WeightMap | str | dict | None = None,
    ) -> SquaredFeatureCost:
        """The cost over ``problem.features`` and ``problem.horizon`` (the features are given
        once, to the problem).

        Args:
            problem: the :class:`~torchikkt.problem.Problem` whose features are weighted.
            weights: as in the constructor.
            default: as in the constructor.

        Raises:
            ConfigError: the problem has no features, or ``weights`` names unknown ones.
        """
        return cls(problem.features, problem.horizon, weights, default=default)

    def weight_map(self, name: str) -> WeightMap:
        """The weight map of feature ``name`` (``self.maps[name]``, typed)."""
        return cast(WeightMap, self.maps[name])

    def weight_maps(self) -> list[WeightMap]:
        """All weight maps, in the order of ``self.maps``."""
        return [cast(WeightMap, m) for m in self.maps.values()]

    @property
    def linear(self) -> bool:
        """Whether all maps are linear (then the exact QP applies)."""
        return all(m.linear for m in self.weight_maps())

    @property
    def num_slots(self) -> int:
        return sum(len(m.steps) for m in self.weight_maps())

    def feature_weights(self) -> list[torch.Tensor]:
        """Weights ``(R_i,)`` per feature, in feature order."""
        return [self.weight_map(f.name)() for f in self.features]

    def slot_weights(self) -> torch.Tensor:
        """All slot weights concatenated, ``(E,)``."""
        return torch.cat(self.feature_weights())

    def residuals(self, x: torch.Tensor, y: torch.Tensor) -> list[Residual]:
        out = []
        for f, w in zip(self.features, self.feature_weights()):
            tv = f.evaluate(x, y)
            out.append(Residual(tv.values, tv.required_jacobian(), w.to(x)))
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        total = x.new_zeros(x.shape[0])
        for f, w in zip(self.features, self.feature_weights()):
            vals = f.evaluate(x, y, jacobian=False).values
            total = total + (vals.pow(2).sum(-1) * w.to(x)).sum(-1)
        return total

    # --- the linear structure used by the exact fit -------------------------------------

    def weight_matrix(self) -> sp.csr_matrix:
        """Block-diagonal ``A`` of shape ``(E, Q)`` (linear maps only)."""
        if not self.linear:
            raise ConfigError("weight_matrix needs linear weight maps (not Gaussian)")
        return sp.block_diag(
            [self.weight_map(f.name).matrix() for f in self.features], format="csr"
        )

    def parameter_vector(self) -> torch.Tensor:
        """Concatenated parameters ``ρ`` of the linear maps ``(Q,)``."""
        return torch.cat([self.weight_map(f.name).rho.detach().reshape(-1) for f in self.features])

    def set_parameter_vector(self, rho) -> None:
        """Set ``ρ`` (the layout of :meth:`weight_matrix`'s columns)."""
        rho = torch.as_tensor(rho, dtype=torch.float64).reshape(-1)
        k = 0
        for f in self.features:
            m = self.weight_map(f.name)
            q = m.rho.numel()
            m.set_params(rho[k : k + q])
            k += q
        if k != rho.numel():
            raise ConfigError(f"expected {k} parameters, got {rho.numel()}")

    def slot_index(self) -> list[tuple[str, int]]:
        """``(feature name, step)`` of every slot, in slot order."""
        return [
            (f.name, int(t)) for f in self.features for t in self.weight_map(f.name).steps.tolist()
        ]

    def gradient_matrices(
        self, x: torch.Tensor, y: torch.Tensor, jacobians: list | None = None
    ) -> list[sp.csc_matrix]:
        """Per demo, ``G`` of shape ``(T n, E)`` with ``∇_x f = G w``.

        Column ``e`` (feature ``i``, step ``t``) is ``2 J_{i,t}ᵀ φ_{i,t}``, which
        touches only the ``k_i + 1`` states of its window.

        Args:
            x: ``(B, T+1, n)`` trajectories.
            y: ``(B, p)`` scenes.
            jacobians: when a list is given, each feature's
                :class:`~torchikkt.problem.windows.WindowJacobian` is appended to it (for
                curvature checks without evaluating the features again).
        """
        b_count, horizon, n = x.shape[0], x.shape[1] - 1, x.shape[2]
        rows: list[list[np.ndarray]]
        cols: list[list[np.ndarray]]
        vals: list[list[np.ndarray]]
        rows, cols, vals = (
            [[] for _ in range(b_count)],
            [[] for _ in range(b_count)],
            [[] for _ in range(b_count)],
        )
        offset = 0
        with torch.no_grad():
            for f in self.features:
                tv = f.evaluate(x, y)
                jac = tv.required_jacobian()
                if jacobians is not None:
                    jacobians.append(jac)
                contrib = 2.0 * torch.einsum("brm,brmkn->brkn", tv.values, jac.values)
                r, k = jac.index.shape
                idx = jac.index.cpu().numpy()
                row = (idx[:, :, None] - 1) * n + np.arange(n)[None, None, :]
                col = np.broadcast_to(offset + np.arange(r)[:, None, None], row.shape)
                keep = np.broadcast_to(idx[:, :, None] > 0, row.shape)
                c = contrib.cpu().numpy()
                for b in range(b_count):
                    rows[b].append(row[keep])
                    cols[b].append(col[keep])
                    vals[b].append(c[b][keep])
                offset += r
        return [
            sp.csc_matrix(
                (np.concatenate(vals[b]), (np.concatenate(rows[b]), np.concatenate(cols[b]))),
                shape=(horizon * n, offset),
            )
            for b in range(b_count)
        ]

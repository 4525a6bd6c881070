"""Weight maps: from learned parameters ``ρ`` to one weight per feature and active step.

Each feature ``i`` active on ``R_i`` steps gets a weight vector ``w_i ∈ R^{R_i}``,
shared over the feature's dimensions. A map is bound to its steps by
:meth:`WeightMap.build` (the cost does it). Linear maps ``w = A ρ`` expose
``A`` through :meth:`WeightMap.matrix`, which the exact QP fit uses.

============  ===========================================  ===============
map           weights                                      parameters
============  ===========================================  ===============
Direct        ``w_r = ρ_r`` (one per active step)          ``R``
Shared        ``w_r = ρ`` for all steps                    1
LinearMap     ``w = A ρ`` (dense or scipy-sparse ``A``)    ``A.shape[1]``
RBFTime       ``w_r = Σ_j ρ_j exp(-(t_r - c_j)² / 2s²)``   ``count``
Gaussian      ``w_r = a exp(-(t_r - μ)² / 2σ²)`` (nonlin.) 3
============  ===========================================  ===============
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from ..errors import ConfigError, ShapeError


class WeightMap(nn.Module):
    """Base class of weight maps. ``forward() -> (R,)`` weights of the bound steps."""

    linear: bool = True
    #: The bound active steps ``(R,)`` (a non-persistent buffer).
    steps: torch.Tensor
    #: The parameters ``ρ`` of linear maps (created by :meth:`build`).
    rho: nn.Parameter

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("steps", torch.zeros(0), persistent=False)

    def build(self, steps: torch.Tensor) -> None:
        """Bind to the active steps ``(R,)`` and create the parameters."""
        self.steps = steps.to(torch.float64)
        self._build(self.steps)

    def _build(self, steps: torch.Tensor) -> None:
        raise NotImplementedError

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def matrix(self) -> sp.csr_matrix:
        """``A`` of shape ``(R, q)`` for linear maps."""
        raise ConfigError(f"{type(self).__name__} is nonlinear and has no matrix A")

    def set_params(self, rho: torch.Tensor) -> None:
        """Set the parameters from a flat vector (linear maps: ``ρ``)."""
        with torch.no_grad():
            self.rho.copy_(torch.as_tensor(rho, dtype=self.rho.dtype).reshape(self.rho.shape))


class Direct(WeightMap):
    """One free weight per active step (``A = I``)."""

    def __init__(self, init: float = 1.0) -> None:
        super().__init__()
        self.init = float(init)

    def _build(self, steps):
        self.rho = nn.Parameter(torch.full((len(steps),), self.init, dtype=torch.float64))

    def forward(self) -> torch.Tensor:
        return self.rho

    def matrix(self):
        return sp.identity(len(self.steps), format="csr")


class Shared(WeightMap):
    """One weight shared over all active steps."""

    def __init__(self, init: float = 1.0) -> None:
        super().__init__()
        self.init = float(init)

    def _build(self, steps):
        self.rho = nn.Parameter(torch.full((1,), self.init, dtype=torch.float64))

    def forward(self) -> torch.Tensor:
        return self.rho.expand(len(self.steps))

    def matrix(self):
        return sp.csr_matrix(np.ones((len(self.steps), 1)))


class LinearMap(WeightMap):
    """General linear map ``w = A ρ``.

    Args:
        A: ``(R, q)`` array, tensor or scipy sparse matrix.
        init: initial ``ρ`` (ones when None).
    """

    A_dense: torch.Tensor  # buffer: dense ``A`` (created by :meth:`build`)

    def __init__(self, A, init=None) -> None:
        super().__init__()
        self._A = sp.csr_matrix(A) if not isinstance(A, torch.Tensor) else sp.csr_matrix(A.numpy())
        self._init = init

    def _build(self, steps):
        if self._A.shape[0] != len(steps):
            raise ShapeError(
                f"LinearMap: A has {self._A.shape[0]} rows but the feature is active on "
                f"{len(steps)} steps; give one row per active step"
            )
        q = self._A.shape[1]
        init = torch.ones(q) if self._init is None else torch.as_tensor(self._init)
        self.rho = nn.Parameter(init.to(torch.float64).reshape(q).clone())
        self.register_buffer(
            "A_dense", torch.as_tensor(self._A.toarray(), dtype=torch.float64), persistent=False
        )

    def forward(self) -> torch.Tensor:
        return self.A_dense.to(self.rho) @ self.rho

    def matrix(self):
        return self._A


class RBFTime(WeightMap):
    """Radial basis functions over time: ``count`` Gaussians with std ``width`` (in steps).

    Centers are spread evenly over the first..last active step.
    """

    # Buffers created by :meth:`build`.
    basis: torch.Tensor
    centers: torch.Tensor

    def __init__(self, count: int, width: float, init: float = 1.0) -> None:
        super().__init__()
        if count < 1 or width <= 0:
            raise ConfigError(f"RBFTime needs count ≥ 1 and width > 0, got {count}, {width}")
        self.count = int(count)
        self.width = float(width)
        self.init = float(init)

    def _build(self, steps):
        lo, hi = float(steps.min()), float(steps.max())
        centers = torch.linspace(lo, hi, self.count, dtype=torch.float64)
        basis = torch.exp(-((steps[:, None] - centers[None, :]) ** 2) / (2 * self.width**2))
        self.register_buffer("basis", basis, persistent=False)
        self.register_buffer("centers", centers, persistent=False)
        self.rho = nn.Parameter(torch.full((self.count,), self.init, dtype=torch.float64))

    def forward(self) -> torch.Tensor:
        return self.basis.to(self.rho) @ self.rho

    def matrix(self):
        return sp.csr_matrix(self.basis.numpy())


class Gaussian(WeightMap):
    """Nonlinear Gaussian time profile ``w_t = a exp(-(t - μ)² / (2σ²))``.

    Parametrized by ``log a``, ``μ`` and ``log σ`` so that ``a, σ > 0``.

    Args:
        amplitude: initial ``a``.
        mean: initial ``μ`` in steps (middle of the active steps when None).
        std: initial ``σ`` in steps (a quarter of the active range when None).
    """

    linear = False

    def __init__(self, amplitude: float = 1.0, mean: float | None = None, std: float | None = None):
        super().__init__()
        self._a, self._mu, self._sigma = amplitude, mean, std

    def _build(self, steps):
        lo, hi = float(steps.min()), float(steps.max())
        mu = 0.5 * (lo + hi) if self._mu is None else float(self._mu)
        sigma = max(0.25 * (hi - lo), 1.0) if self._sigma is None else float(self._sigma)
        if self._a <= 0 or sigma <= 0:
            raise ConfigError("Gaussian needs amplitude > 0 and std > 0")
        self.log_amplitude = nn.Parameter(torch.tensor(math.log(self._a), dtype=torch.float64))
        self.mean = nn.Parameter(torch.tensor(mu, dtype=torch.float64))
        self.log_std = nn.Parameter(torch.tensor(math.log(sigma), dtype=torch.float64))

    def forward(self) -> torch.Tensor:
        s = self.steps.to(self.mean)
        z = (s - self.mean) / torch.exp(self.log_std)
        return torch.exp(self.log_amplitude - 0.5 * z**2)

    def set_params(self, rho) -> None:
        a, mu, sigma = (float(v) for v in rho)
        with torch.no_grad():
            self.log_amplitude.fill_(math.log(a))
            self.mean.fill_(mu)
            self.log_std.fill_(math.log(sigma))


WEIGHT_MAPS: dict[str, type[WeightMap]] = {
    "direct": Direct,
    "shared": Shared,
    "linear": LinearMap,
    "rbf": RBFTime,
    "gaussian": Gaussian,
}


def make_weight_map(spec) -> WeightMap:
    """A weight map from a name (``"direct"``) or a dict ``{"type": "rbf", "count": 30, ...}``."""
    if isinstance(spec, WeightMap):
        return spec
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict) or "type" not in spec:
        raise ConfigError(f"a weight map is a name or a dict with 'type'; got {spec!r}")
    kind = spec["type"]
    if kind not in WEIGHT_MAPS:
        raise ConfigError(f"unknown weight map {kind!r}; choose one of {sorted(WEIGHT_MAPS)}")
    kwargs = {k: v for k, v in spec.items() if k != "type"}
    try:
        return WEIGHT_MAPS[kind](**kwargs)
    except TypeError as err:
        raise ConfigError(f"bad options for weight map {kind!r}: {err}") from None

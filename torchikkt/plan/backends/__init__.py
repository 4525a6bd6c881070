"""Linear-algebra backends of the planner behind one small interface, with a registry.

Built in: ``"scipy"`` (LAPACK banded Cholesky per scene; ``"auto"``), ``"torch"`` (batched block
Cholesky in torch, any device) and ``"dense"`` (dense Cholesky; tests). A backend is a
:class:`LinearSolver` subclass registered with :func:`register_backend`; pass a name as
``PlanOptions.backend`` or an instance as ``backend=`` of :func:`~torchikkt.plan.plan` and
:class:`~torchikkt.plan.Planner`.
"""

from . import dense, lapack, torch_banded
from .base import (
    BandFactor,
    KKTStep,
    KKTSystem,
    LinearSolver,
    ShiftedBands,
    backend_names,
    get_backend,
    register_backend,
)
from .dense import DenseBackend
from .lapack import ScipyBackend
from .torch_banded import TorchBackend

__all__ = [
    "BandFactor",
    "DenseBackend",
    "KKTStep",
    "KKTSystem",
    "LinearSolver",
    "ScipyBackend",
    "ShiftedBands",
    "TorchBackend",
    "backend_names",
    "dense",
    "get_backend",
    "lapack",
    "register_backend",
    "torch_banded",
]

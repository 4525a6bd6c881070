"""Are the demos isolated minima of the learned cost? (a check after a fit)

A zero KKT residual makes every demo *stationary*; it does not make it a strict
minimum. When the learned weights leave some direction that the active
constraints do not fix without curvature (typical: all transition weights at
zero, so each step is pulled to a target on its own and a step with no target
weight is free), the planner's solution is not unique and plans drift from the
demos although the fit looks perfect.

The check: per demo, the Gauss-Newton Hessian of the learned cost
``H = 2 Σ_e w_e J_eᵀ J_e`` (positive semidefinite; the planner's curvature without the
second-order terms, which vanish at an exact fit of affine features) on the tangent space
of the active constraints ``J_c``. Its smallest eigenvalue
vanishes exactly when ``H + s J_cᵀ J_c`` (``s > 0``) is singular, which keeps the
test sparse: inverse iteration with one sparse factorization of the block-banded
matrix.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import FlatCostWarning  # re-exported (old place)

FLAT_RTOL = 1e-10
"""Relative curvature below which a demo counts as not an isolated minimum."""


__all__ = [
    "FLAT_RTOL",
    "FlatCostWarning",
    "check_isolated_minima",
    "tangent_curvature_ratio",
]


def tangent_curvature_ratio(hessian: sp.spmatrix, constraints: np.ndarray | None) -> float:
    """Smallest eigenvalue of ``H + s J_cᵀ J_c`` over a bound of ``H``'s largest (``0``: flat).

    ``s`` matches the constraint block's scale to the Hessian's, so the ratio measures the
    curvature left on the tangent space of the constraints relative to the cost's largest
    (bounded by the largest absolute row sum, so the ratio is a slight underestimate).

    Args:
        hessian: ``(N, N)`` positive semidefinite Gauss-Newton Hessian.
        constraints: ``(C, N)`` Jacobian of the active constraints (or ``None``).
    """
    h = sp.csc_matrix(hessian)
    h = 0.5 * (h + h.T)
    top = float(abs(h).sum(axis=1).max()) if h.nnz else 0.0  # Gershgorin bound of λ_max
    if top <= 0.0:
        return 0.0
    if constraints is not None and constraints.size:
        jc = sp.csc_matrix(constraints)
        gram = (jc.T @ jc).tocsc()
        g_top = float(abs(gram).sum(axis=1).max())
        if g_top > 0:
            h = (h + (top / g_top) * gram).tocsc()
    return _smallest_eigenvalue(h, top) / top


def _smallest_eigenvalue(h: sp.csc_matrix, top: float, iterations: int = 12) -> float:
    """An upper estimate of ``λ_min(H)`` of a PSD sparse ``H`` by inverse iteration.

    ``H + σI`` with a tiny ``σ`` is factored once (sparse LU; block-banded matrices factor in
    linear time), then a fixed random vector is iterated; the Rayleigh quotient bounds
    ``λ_min`` from above, so a small value is never a false alarm, and tiny eigenvalues
    dominate the iteration within a few steps.
    """
    from scipy.sparse.linalg import splu

    size = h.shape[0]
    shift = 1e-13 * top
    try:
        lu = splu((h + shift * sp.identity(size, format="csc")).tocsc(), permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:  # exactly singular to working precision
        return 0.0
    v = np.random.default_rng(0).standard_normal(size)
    v /= np.linalg.norm(v)
    for _ in range(iterations):
        u = lu.solve(v)
        norm = float(np.linalg.norm(u))
        if not np.isfinite(norm) or norm == 0.0:
            return 0.0
        v = u / norm
    return max(float(v @ (h @ v)), 0.0)


GENERIC_ADVICE = (
    "give a transition feature (velocity / acceleration) a positive weight, or add demos or "
    "features"
)
"""The last clause of :class:`FlatCostWarning` where the fit names no options."""


def check_isolated_minima(
    hessians: list[sp.spmatrix],
    constraints: list[np.ndarray | None],
    *,
    rtol: float = FLAT_RTOL,
    warn: bool = True,
    advice: str | None = None,
) -> list[float]:
    """The curvature ratio of every demo; warn (:class:`FlatCostWarning`) about flat ones.

    Args:
        hessians: per demo, the Gauss-Newton Hessian of the learned cost.
        constraints: per demo, the active constraints' Jacobian (or ``None``).
        rtol: ratios at or below this are flat.
        warn: emit the warning.
        advice: how to fix it, the warning's last clause (None: the generic advice; the
            exact fit names its options, see :func:`torchikkt.kkt.weight_bounds.flat_cost_advice`).

    Returns:
        Per demo, :func:`tangent_curvature_ratio`.
    """
    ratios = [tangent_curvature_ratio(h, c) for h, c in zip(hessians, constraints)]
    flat = [d for d, r in enumerate(ratios) if r <= rtol]
    if warn and flat:
        warnings.warn(
            f"demo(s) {flat} are stationary for the learned cost but not isolated minima: its "
            f"curvature vanishes along a direction the active constraints leave free "
            f"(relative curvature {min(ratios[d] for d in flat):.1e}), so plans with it may "
            f"drift from the demos; {advice or GENERIC_ADVICE}",
            FlatCostWarning,
            stacklevel=3,
        )
    return ratios

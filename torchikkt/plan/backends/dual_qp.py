"""The small dense dual QPs of a KKT step: bound-constrained QPs over the multipliers.

Both the polish's host KKT step (:mod:`~torchikkt.plan.backends.kkt_host`) and the convex path
(:mod:`torchikkt.plan.convex`) reduce a KKT system to its Schur complement ``S = C Ĥ⁻¹ Cᵀ``
over the rows ``C`` of the equalities and a working set of inequalities, and solve

.. math::

    \\min_ν \\tfrac12 νᵀ S ν - rᵀ ν \\quad\\text{s.t.}\\quad ν_j ≥ 0 \\text{ on the inequality rows}

on the host with LAPACK's dense Cholesky (``?potrf`` / ``?potrs``), a proximal term making
dependent rows harmless. :func:`dual_qp` is exact (bounded least squares on the Cholesky
factor); :func:`active_set_dual` is the cheaper active-set solve the convex path tries first.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.optimize

from .host_band import POTRF, POTRS

__all__ = ["PIVOT_RTOL", "active_set_dual", "dual_qp", "schur_factor"]


PIVOT_RTOL = 1e-6
"""The dual solve adds its proximal term only where a Cholesky pivot of ``S`` is below this
fraction of the largest (dependent or nearly dependent rows; condition number above 1e12)."""


def dual_qp(schur: np.ndarray, r: np.ndarray, nu_old: np.ndarray, bounded: np.ndarray):
    """``min ½ νᵀ(S + εI)ν - (r + ε ν_old)ᵀν`` s.t. ``ν ≥ 0`` on ``bounded`` rows.

    The proximal term ``ε‖ν - ν_old‖²/2`` makes dependent constraint rows harmless without
    moving the fixed point. Bound-constrained rows are solved exactly by BVLS on the Cholesky
    factor, then the free rows are re-solved for full precision.
    """
    m = schur.shape[0]
    eps = 1e-12 * max(float(schur.trace()) / m, 1e-300)
    mat = schur + eps * np.eye(m)
    q = r + eps * nu_old
    chol, info = POTRF(mat, lower=0, clean=1)
    if info != 0:
        return None
    nu, info = POTRS(chol, q, lower=0)
    if info != 0:
        return None
    if not bounded.any() or bool((nu[bounded] >= 0).all()):
        return nu
    upper = chol
    b = scipy.linalg.solve_triangular(upper, q, trans="T", lower=False, check_finite=False)
    lb = np.where(bounded, 0.0, -np.inf)
    res = scipy.optimize.lsq_linear(upper, b, bounds=(lb, np.inf), method="bvls", tol=1e-15)
    nu = np.where(bounded, np.maximum(res.x, 0.0), res.x)
    free = ~bounded | (nu > 0)
    if free.any():
        sub = mat[np.ix_(free, free)]
        try:
            refined = scipy.linalg.solve(sub, q[free], assume_a="pos", check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            refined = None
        if refined is not None and bool((refined[bounded[free]] >= 0).all()):
            nu = np.zeros(m)
            nu[free] = refined
    nu[bounded & ~free] = 0.0
    return nu


def schur_factor(schur: np.ndarray) -> tuple[np.ndarray, bool]:
    """``?potrf``'s lower Cholesky factor of ``S`` and whether it is usable as it is (``S``
    positive definite, its pivots within :data:`PIVOT_RTOL` of the largest): where
    :func:`active_set_dual` starts (a caller that solves with the same ``S`` again passes
    it as ``factor``; LAPACK's ``?potrs`` only reads it)."""
    first, info = POTRF(schur, lower=1, clean=1)
    pivots = np.abs(np.diag(first))
    return first, bool(info == 0 and pivots.min() > PIVOT_RTOL * pivots.max())


def active_set_dual(
    schur: np.ndarray,
    r: np.ndarray,
    nu_old: np.ndarray,
    bounded: np.ndarray,
    tol: float,
    factor: tuple[np.ndarray, bool] | None = None,
) -> np.ndarray | None:
    """``min ½νᵀ(S + εI)ν - (r + εν_old)ᵀν`` s.t. ``ν ≥ 0`` on ``bounded`` rows, by active sets.

    The dual of the QP restricted to a working set (the proximal term, relative ``1e-12`` and
    only where ``S`` is near singular, makes dependent rows harmless, as in the polish's dual
    QP). Rows whose multiplier turns
    negative are fixed at 0; a fixed row whose gradient ``(S ν - r)_j = -g_j`` is below
    ``-tol`` (its constraint violated by more than ``tol``) is released again. ``None`` where
    this does not settle (the caller then uses bounded least squares). ``factor``:
    :func:`schur_factor` of ``schur``, where the caller has it.
    """
    m = schur.shape[0]
    chol0, well = schur_factor(schur) if factor is None else factor
    first: np.ndarray | None = chol0
    # rows independent (well-conditioned S): no proximal term, so no bias to refine away
    # (and the first solve is on this factor: S itself)
    if well:
        mat, q = schur, r
        nu, info = POTRS(chol0, r, lower=1)  # the first pass of the loop below, on S itself
        if info == 0 and not (nu[bounded] < 0).any():  # no row to fix: its answer
            return nu if np.all(np.isfinite(nu)) else None
    else:
        eps = 1e-12 * max(float(np.trace(schur)) / m, 1e-300)
        mat = schur.copy()
        mat[np.diag_indices(m)] += eps
        q = r + eps * nu_old
        first = None
    fixed = np.zeros(m, dtype=bool)
    for _ in range(2 * m + 4):
        free = ~fixed
        nu = np.zeros(m)
        if free.any():
            if first is not None and not fixed.any():
                chol = first
            else:
                sub = mat if not fixed.any() else mat[np.ix_(free, free)]
                chol, info = POTRF(sub, lower=1, clean=1)
                if info != 0:
                    return None
            sol, info = POTRS(chol, q[free], lower=1)
            if info != 0:
                return None
            nu[free] = sol
        neg = bounded & free & (nu < 0)
        if neg.any():
            fixed |= neg
            continue
        grad = mat @ nu - q
        wrong = fixed & (grad < -tol)
        if wrong.any():
            fixed[np.argmin(np.where(wrong, grad, np.inf))] = False
            continue
        return nu if np.all(np.isfinite(nu)) else None
    return None

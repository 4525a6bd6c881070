"""The polish's KKT step on the host, one scene at a time (numpy / scipy).

Per scene, the step solves the KKT system of the equality rows and the working set of
inequality rows through the banded Cholesky factor of ``Ĥ = H + ρ A_Wᵀ A_W`` and the small dense
Schur complement ``A Ĥ⁻¹ Aᵀ``, keeping ``ν ≥ 0`` on inequality rows by a bound-constrained dual
QP (rows it releases leave the working set by a rank-one downdate of the band). Where ``Ĥ`` is
not positive definite the shift ``ρ`` grows (the KKT solution does not depend on it); where it
stays indefinite (the reduced Hessian is, far from a minimum) a banded LU of ``Ĥ`` and the
Schur complement give the same step as an LU of the whole KKT matrix. A sparse LU of the whole
KKT matrix is the fallback for many rows or a singular ``Ĥ``. This is the default
:meth:`~torchikkt.plan.backends.LinearSolver.kkt_step` of every backend.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ...problem.windows import WindowJacobian
from ..banded import lapack_band_to_scipy
from .base import KKTStep, KKTSystem

__all__ = ["host_kkt_step"]


def _dense_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> np.ndarray:
    """Rows of a window Jacobian of scene ``b`` as a dense ``(rows, T n)`` array."""
    vals = jac.values[b].detach().cpu().numpy()  # (R, m, K, n)
    idx = jac.index.cpu().numpy()  # (R, K)
    r, m, k, n = vals.shape
    rows = vals.reshape(r * m, k, n)
    ridx = np.repeat(idx, m, axis=0)
    if mask is not None:
        rows, ridx = rows[mask], ridx[mask]
    out = np.zeros((rows.shape[0], jac.horizon + 1, n), dtype=np.float64)
    np.add.at(out, (np.arange(rows.shape[0])[:, None], ridx), rows)
    return out[:, 1:].reshape(rows.shape[0], -1)


def _sparse_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> sp.csr_matrix:
    rows = jac.to_scipy(b)
    return rows if mask is None else rows[np.nonzero(mask)[0]]


def _dual_qp(schur: np.ndarray, r: np.ndarray, nu_old: np.ndarray, bounded: np.ndarray):
    """``min ½ νᵀ(S + εI)ν - (r + ε ν_old)ᵀν`` s.t. ``ν ≥ 0`` on ``bounded`` rows.

    The proximal term ``ε‖ν - ν_old‖²/2`` makes dependent constraint rows harmless without
    moving the fixed point. Bound-constrained rows are solved exactly by BVLS on the Cholesky
    factor, then the free rows are re-solved for full precision.
    """
    m = schur.shape[0]
    eps = 1e-12 * max(float(np.trace(schur)) / m, 1e-300)
    mat = schur + eps * np.eye(m)
    q = r + eps * nu_old
    try:
        chol = scipy.linalg.cho_factor(mat, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    nu = scipy.linalg.cho_solve(chol, q, check_finite=False)
    if not bounded.any() or bool((nu[bounded] >= 0).all()):
        return nu
    upper = np.triu(chol[0])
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


def _band_add_rank_one(ab: np.ndarray, a: np.ndarray, scale: float) -> None:
    """``ab += scale · a aᵀ`` in LAPACK lower band storage, in place (``a`` sparse in fact)."""
    idx = np.nonzero(a)[0]
    p, q = np.meshgrid(idx, idx, indexing="ij")
    keep = p >= q
    p, q = p[keep], q[keep]
    np.add.at(ab, (p - q, q), scale * a[p] * a[q])


_RHO_BOOSTS = (1e2, 1e4)
"""Factors by which the polish's shift ``ρ`` grows when ``H + ρ A_Wᵀ A_W`` is not positive
definite. Where the reduced Hessian ``Zᵀ H Z`` is positive definite (near a strict local
minimum) a large enough ``ρ`` makes ``Ĥ`` positive definite, and the KKT solution does not
depend on ``ρ``: a larger shift keeps the cheap banded path instead of the sparse LU."""


def _factor_shifted(ab, grad_f, aw, cw, rho):
    """Banded Cholesky factor of ``ab`` (``Ĥ``), raising the shift ``ρ`` where it fails.

    ``ab`` and ``grad_f`` are updated in place to the shift that was factorized
    (``+ Δρ A_Wᵀ A_W`` and ``+ Δρ A_Wᵀ c_W``); the caller's later rank-one downdates of
    released rows use the returned ``ρ``, so the step solves the same KKT system.

    Returns:
        ``(factor, ρ)`` with the shift now in ``ab``, or ``(None, ρ)`` if ``Ĥ`` is not
        positive definite at any tried shift.
    """
    try:
        return scipy.linalg.cholesky_banded(ab, lower=True, check_finite=False), rho
    except np.linalg.LinAlgError:
        pass
    if aw.shape[0] == 0 or not rho > 0:
        return None, rho
    base = rho
    for boost in _RHO_BOOSTS:
        extra = boost * base - rho
        for row, ci in zip(aw, cw):
            _band_add_rank_one(ab, row, extra)
            grad_f += extra * ci * row
        rho = boost * base
        try:
            return scipy.linalg.cholesky_banded(ab, lower=True, check_finite=False), rho
        except np.linalg.LinAlgError:
            continue
    return None, rho


def _band_lu_solve(ab: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``Ĥ⁻¹ rhs`` for a symmetric (possibly indefinite) band given in LAPACK lower storage.

    A banded LU with partial pivoting (:func:`scipy.linalg.solve_banded`) of the full band,
    which is built from the lower one (``ab[d, j] = Ĥ[j + d, j]``).
    """
    nb, big_n = ab.shape
    low = nb - 1
    full = np.zeros((2 * low + 1, big_n))
    full[low:] = ab
    for d in range(1, nb):
        full[low - d, d:] = ab[d, : big_n - d]
    return scipy.linalg.solve_banded((low, low), full, rhs, check_finite=False)


def _indefinite_solve(ab, grad_f, amat, c):
    """The KKT step where ``Ĥ`` is indefinite: ``Ĥ⁻¹`` by a banded LU, then the Schur complement.

    ``Ĥ dx + Aᵀ ν = -∇f``, ``A dx = -c`` with ``u = Ĥ⁻¹ ∇f``, ``Y = Ĥ⁻¹ Aᵀ`` and
    ``(A Y + εI) ν = c - A u`` (the ``-εI`` block of the sparse LU's KKT matrix, relative
    ``1e-12``), ``dx = -(u + Y ν)``: the same step as the sparse LU of the whole KKT matrix
    (no sign constraint on ``ν``), at the cost of one banded LU and a small dense solve.

    Returns:
        ``(dx, ν)`` or ``None`` (singular ``Ĥ`` or Schur complement, or a non-finite step).
    """
    m = c.shape[0]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            sol = _band_lu_solve(ab, np.concatenate([grad_f[:, None], amat.T], axis=1))
    except (np.linalg.LinAlgError, ValueError, Warning):
        return None
    u, ymat = sol[:, 0], sol[:, 1:]
    if m == 0:
        dx = -u
        nu = np.zeros(0)
    else:
        schur = amat @ ymat
        schur = 0.5 * (schur + schur.T)
        scale = max(float(np.abs(ab[0]).mean()), 1e-300)
        row_sq = float((amat * amat).sum()) / m
        eps = 1e-12 * row_sq / scale
        try:
            nu = scipy.linalg.solve(schur + eps * np.eye(m), c - amat @ u, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            return None
        dx = -(u + ymat @ nu)
    if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(nu))):
        return None
    return dx, nu


def _schur_solve(ab, blocks, b, grad_f, c, nu_old, bounded, rho, rounds=10):
    """KKT step by the banded Cholesky of ``Ĥ`` and the dense Schur complement ``A Ĥ⁻¹ Aᵀ``.

    ``ab`` and ``grad_f`` carry ``ρ A_Wᵀ A_W`` and ``ρ A_Wᵀ c_W`` of the working set ``W``
    (which leaves the solution unchanged and conditions ``Ĥ``). Inequality rows keep
    ``ν ≥ 0`` (a small dual QP); rows it releases are taken out of ``W`` (a rank-one
    downdate of the band each) and the step is recomputed, so the returned step is the
    exact equality-constrained step of the final working set.

    Returns:
        ``(dx, ν_new)`` (released rows have ``ν = 0``) or ``None`` (``Ĥ`` not positive
        definite, or a failed solve).
    """
    ab = ab.astype(np.float64, copy=True)
    grad_f = grad_f.copy()
    m = c.shape[0]
    amat = (
        np.concatenate([_dense_rows(jac, b, mask) for jac, mask in blocks])
        if m
        else np.zeros((0, ab.shape[1]))
    )
    work = np.ones(m, dtype=bool)
    nu_full = np.zeros(m)
    for _ in range(rounds):
        chol, rho = _factor_shifted(ab, grad_f, amat[work], c[work], rho)
        if chol is None:
            if not work.all():
                return None
            return _indefinite_solve(ab, grad_f, amat, c)
        u = scipy.linalg.cho_solve_banded((chol, True), grad_f, check_finite=False)
        if not work.any():
            return -u, np.zeros(m)
        aw = amat[work]
        y = scipy.linalg.cho_solve_banded((chol, True), aw.T, check_finite=False)
        schur = aw @ y
        schur = 0.5 * (schur + schur.T)
        nu = _dual_qp(schur, c[work] - aw @ u, nu_old[work], bounded[work])
        if nu is None:
            return None
        released = bounded[work] & (nu == 0)
        if not released.any():
            dx = -(u + y @ nu)
            nu_full[:] = 0.0
            nu_full[work] = nu
            if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(nu_full))):
                return None
            return dx, nu_full
        for i in np.nonzero(work)[0][released]:
            _band_add_rank_one(ab, amat[i], -rho)
            grad_f -= rho * c[i] * amat[i]
            work[i] = False
    return None


def _sparse_kkt_solve(ab, blocks, b, grad_l, c, nu_old):
    """KKT step by a sparse LU factorization of ``[H Aᵀ; A -εI]`` (any symmetric ``H``).

    Returns:
        ``(dx, ν_new)`` or ``None``.
    """
    hmat = lapack_band_to_scipy(ab.astype(np.float64, copy=False))
    n_x, m = hmat.shape[0], c.shape[0]
    amat = (
        sp.vstack([_sparse_rows(jac, b, mask) for jac, mask in blocks], format="csr")
        if blocks
        else sp.csr_matrix((0, n_x))
    )
    scale = max(float(np.abs(hmat.diagonal()).mean()), 1e-300)
    row_sq = float(amat.multiply(amat).sum()) / max(m, 1)
    for eps in (1e-12 * row_sq / scale, 1e-8 * row_sq / scale):
        kkt = sp.bmat([[hmat, amat.T], [amat, -eps * sp.identity(m)]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                sol = spla.splu(kkt).solve(np.concatenate([-grad_l, -c]))
        except (RuntimeError, Warning):
            continue
        if np.all(np.isfinite(sol)):
            return sol[:n_x], nu_old + sol[n_x:]
    return None


def host_kkt_step(system: KKTSystem, schur_max_rows: int = 400) -> KKTStep:
    """Solve the KKT systems of ``system`` scene by scene on the host.

    With a positive definite ``H`` and at most ``schur_max_rows`` working-set rows a scene uses
    the banded Cholesky factor and the dense Schur complement (keeping ``ν ≥ 0`` on inequality
    rows, raising ``ρ`` or, where ``Ĥ`` stays indefinite, by a banded LU); otherwise, or where
    that fails, a sparse LU factorization of the KKT matrix.

    Args:
        system: the batch of KKT systems.
        schur_max_rows: most rows for the Schur-complement path.

    Returns:
        The :class:`KKTStep`.
    """
    b = system.batch
    ab_all = system.hessian.to_lapack().detach().cpu().numpy()
    dx = torch.zeros_like(system.grad_f)
    nu_h = [v.clone() for v in system.nu_h]
    nu_g = [v.clone() for v in system.nu_g]
    ok = torch.zeros(b, dtype=torch.bool, device=dx.device)
    for bi in range(b):
        sol = _kkt_solve_one(ab_all[bi], system, bi, schur_max_rows)
        if sol is None:
            continue
        step, nu_new = sol
        dx[bi] = step
        k = 0
        for vals, nu in zip(system.eq_values, nu_h):
            if vals.shape[1] == 0:
                continue
            size = nu[bi].numel()
            nu[bi] = nu_new[k : k + size].reshape(nu[bi].shape)
            k += size
        for vals, nu, a in zip(system.ineq_values, nu_g, system.active):
            mask = a[bi]
            cnt = int(mask.sum())
            if vals.shape[1] == 0 or cnt == 0:
                continue
            nu[bi][mask] = nu_new[k : k + cnt]
            k += cnt
        ok[bi] = True
    return KKTStep(dx, nu_h, nu_g, ok)


def _kkt_solve_one(ab: np.ndarray, system: KKTSystem, bi: int, schur_max_rows: int):
    """One Newton step on the KKT system of scene ``bi``.

    Args:
        ab: LAPACK lower band of ``Ĥ`` of this scene, ``(L+1, T n)``.
        system: the batch.
        bi: the scene.
        schur_max_rows: see :func:`host_kkt_step`.

    Returns:
        ``(dx (T, n), ν_new (m_A,))`` (equality rows first, then the active rows of each
        inequality term) or ``None`` when the system could not be solved.
    """
    grad_l, grad_f = system.grad_l, system.grad_f
    shape = grad_l[bi].shape
    blocks: list[tuple[WindowJacobian, np.ndarray | None]] = []
    rhs_c: list[np.ndarray] = []
    nus: list[np.ndarray] = []
    bounded: list[np.ndarray] = []
    for jac, vals, nu in zip(system.eq_jac, system.eq_values, system.nu_h):
        if vals.shape[1] > 0:
            blocks.append((jac, None))
            rhs_c.append(vals[bi].reshape(-1).detach().cpu().numpy())
            nus.append(nu[bi].reshape(-1).detach().cpu().numpy())
            bounded.append(np.zeros(rhs_c[-1].shape[0], dtype=bool))
    for jac, vals, a, nu in zip(system.ineq_jac, system.ineq_values, system.active, system.nu_g):
        mask = a[bi].reshape(-1).cpu().numpy()
        if vals.shape[1] > 0 and mask.any():
            blocks.append((jac, mask))
            rhs_c.append(vals[bi].reshape(-1).detach().cpu().numpy()[mask])
            nus.append(nu[bi].reshape(-1).detach().cpu().numpy()[mask])
            bounded.append(np.ones(rhs_c[-1].shape[0], dtype=bool))

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs).astype(np.float64)

    c = cat(rhs_c) if rhs_c else np.zeros(0)
    nu_old = cat(nus) if nus else np.zeros(0)
    bnd = np.concatenate(bounded) if bounded else np.zeros(0, dtype=bool)
    sol = None
    if c.shape[0] <= schur_max_rows:
        gf = grad_f[bi].reshape(-1).detach().cpu().numpy().astype(np.float64)
        sol = _schur_solve(ab, blocks, bi, gf, c, nu_old, bnd, float(system.rho[bi]))
    if sol is None:
        g = grad_l[bi].reshape(-1).detach().cpu().numpy().astype(np.float64)
        sol = _sparse_kkt_solve(ab, blocks, bi, g, c, nu_old)
    if sol is None:
        return None
    dx, nu = sol
    dev, dt = grad_l.device, grad_l.dtype
    return (
        torch.as_tensor(dx, dtype=dt, device=dev).reshape(shape),
        torch.as_tensor(nu, dtype=dt, device=dev),
    )

"""The polish's KKT step on the host, one scene at a time (numpy / scipy).

Per scene, the step solves the KKT system of the equality rows and the working set of
inequality rows through the banded Cholesky factor of ``Ĥ = H + ρ A_Wᵀ A_W`` and the small dense
Schur complement ``A Ĥ⁻¹ Aᵀ``, keeping ``ν ≥ 0`` on inequality rows by a bound-constrained dual
QP (rows it releases leave the working set by a rank-one downdate of the band). Where ``Ĥ`` is
not positive definite the shift ``ρ`` grows (the KKT solution does not depend on it); where it
stays indefinite (the reduced Hessian is, far from a minimum or at a saddle) a banded LU of
``Ĥ`` and the Schur complement give the plain Newton step (that of an LU of the whole KKT
matrix), or, for the scenes the system marks ``damped``, the step of ``Ĥ + δ s I`` with the
smallest tried ``δ`` that makes it definite, times a margin (an inertia correction: a descent
direction of the Lagrangian on the rows' null space instead of Newton's step toward a
saddle). A sparse LU of
the whole KKT matrix is the fallback for many rows or a singular ``Ĥ``. This is the default
:meth:`~torchikkt.plan.backends.LinearSolver.kkt_step` of every backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ...problem.windows import WindowJacobian
from ..band_layout import lapack_band_to_scipy
from .dual_qp import dual_qp
from .host_band import (
    band_add_gram,
    band_lu_solve,
    cho_solve_banded,
    cholesky_banded,
    from_host,
    host_band,
    to_host,
)
from .kkt_system import KKTStep, KKTSystem

__all__ = ["host_kkt_step"]


def _batched_rows(jac: WindowJacobian, mask: torch.Tensor | None) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a window Jacobian of all scenes at once, as one dense ``(P, T n)`` array.

    Args:
        jac: the Jacobian, values ``(B, R, m, K, n)``.
        mask: ``(B, R m)`` bool, the rows to take per scene, or ``None`` for all rows.

    Returns:
        ``(rows, counts)``: the rows of scene 0, then those of scene 1, … (each scene's in row
        order), and ``counts (B,)`` how many rows each scene has.
    """
    b, r, m, k, n = jac.values.shape
    # on the host in numpy: a handful of small array operations, cheaper there than in torch
    vals = to_host(jac.values).reshape(b, r * m, k, n)
    ridx = jac.index.cpu().numpy().repeat(m, axis=0)  # (R m, K)
    if mask is None:  # all rows of all scenes, in order: no gather
        p = b * r * m
        src = vals.reshape(p, k, n)
        cols = np.tile(ridx, (b, 1))
        counts = np.full(b, r * m, dtype=np.int64)
    else:
        mask_np = mask.cpu().numpy()
        sel_b, sel_r = np.nonzero(mask_np)
        p = sel_b.shape[0]
        src, cols = vals[sel_b, sel_r], ridx[sel_r]
        counts = mask_np.sum(1).astype(np.int64)
    out = np.zeros((p, jac.horizon + 1, n), dtype=src.dtype)
    every = np.arange(p)
    for j in range(k):  # window slots in order (a repeated state sums its slots)
        out[every, cols[:, j]] += src[:, j]
    return out[:, 1:].reshape(p, -1).astype(np.float64, copy=False), counts


def _dense_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> np.ndarray:
    """Rows of a window Jacobian of scene ``b`` as a dense ``(rows, T n)`` array."""
    full = torch.zeros(jac.batch, jac.rows, dtype=torch.bool)
    full[b] = True if mask is None else torch.as_tensor(mask)
    return _batched_rows(jac, full)[0]


def _sparse_rows(jac: WindowJacobian, b: int, mask: np.ndarray | None) -> sp.csr_matrix:
    rows = jac.to_scipy(b)
    return rows if mask is None else rows[np.nonzero(mask)[0]]


_RHO_BOOSTS = (1e2, 1e4)
"""Factors by which the polish's shift ``ρ`` grows when ``H + ρ A_Wᵀ A_W`` is not positive
definite. Where the reduced Hessian ``Zᵀ H Z`` is positive definite (near a strict local
minimum) a large enough ``ρ`` makes ``Ĥ`` positive definite, and the KKT solution does not
depend on ``ρ``: a larger shift keeps the cheap banded path instead of the sparse LU. Scenes
with damped steps skip them (the damping follows at once): on the iiwa7 FK task a boost made
``Ĥ`` definite once in 212 tries, and without them ``bench plan --seeds 5``'s 80 scenes take
the same steps less one with 28 % fewer factorizations."""


def _factor_shifted(ab, grad_f, aw, cw, rho, boost=True):
    """Banded Cholesky factor of ``ab`` (``Ĥ``), raising the shift ``ρ`` where it fails.

    ``ab`` and ``grad_f`` are updated in place to the shift that was factorized
    (``+ Δρ A_Wᵀ A_W`` and ``+ Δρ A_Wᵀ c_W``); the caller's later rank-one downdates of
    released rows use the returned ``ρ``, so the step solves the same KKT system. Without
    ``boost`` only the given shift is tried.

    Returns:
        ``(factor, ρ)`` with the shift now in ``ab``, or ``(None, ρ)`` if ``Ĥ`` is not
        positive definite at any tried shift.
    """
    chol = cholesky_banded(ab)
    if chol is not None:
        return chol, rho
    if not boost or aw.shape[0] == 0 or not rho > 0:
        return None, rho
    base = rho
    for factor in _RHO_BOOSTS:
        extra = factor * base - rho
        band_add_gram(ab, aw, extra)
        grad_f += extra * (cw @ aw)
        rho = factor * base
        chol = cholesky_banded(ab)
        if chol is not None:
            return chol, rho
    return None, rho


_DAMPING_FIRST = 1e-7
"""The first inertia-correction damping ``δ`` tried where ``Ĥ`` stays indefinite, relative to
the mean absolute diagonal of ``Ĥ``; each failed factorization multiplies it by
:data:`_DAMPING_GROWTH`."""

_DAMPING_GROWTH = 10.0
_DAMPING_LAST = 1e6
"""Largest relative ``δ`` tried; beyond it the banded LU gives the plain Newton step."""

_DAMPING_MARGIN = 10.0
"""The step uses this multiple of the first ``δ`` at which ``Ĥ + δ s I`` factorized. With the
smallest such ``δ`` the damped matrix is nearly singular and the step still runs far along
its flattest direction; on the iiwa7 FK task (T = 30, B = 8 and T = 20, B = 4, seeds 0-3)
margins 1, 3, 10 and 30 took 1323, 1101, 981 and 1199 batched evaluations in all (plain
Newton: 1597), with the same minima."""


_DAMPING_LEVELS: tuple[float, ...] = tuple(
    _DAMPING_FIRST * _DAMPING_GROWTH**k
    for k in range(int(round(np.log(_DAMPING_LAST / _DAMPING_FIRST) / np.log(_DAMPING_GROWTH))) + 1)
)
"""The tried relative dampings ``δ``: :data:`_DAMPING_FIRST` times powers of
:data:`_DAMPING_GROWTH` up to :data:`_DAMPING_LAST`."""


@dataclass
class _Damping:
    """A scene's inertia-correction memory between polish steps.

    Attributes:
        start: the relative ``δ`` the search begins at (the scene's last one; 0: the first
            tried value).
        found: the smallest tried ``δ`` at which ``Ĥ + δ s I`` factorized in this step (0: no
            damping entered).
    """

    start: float = 0.0
    found: float = 0.0


def _factor_damped(
    ab: np.ndarray, scale: float, memory: _Damping | None = None
) -> np.ndarray | None:
    """Banded Cholesky factor of ``Ĥ + δ s I`` for the smallest tried ``δ`` that makes it
    positive definite, times :data:`_DAMPING_MARGIN` (``s``: ``scale``).

    An inertia correction: with ``Ĥ`` indefinite on the null space of the working set's rows
    (far from a strict local minimum) the Newton step of the KKT system heads for a saddle
    or runs far along a direction of negative curvature; the damped step is a descent
    direction of the Lagrangian on that null space and still satisfies ``A dx = -c``. Where
    ``Ĥ`` is positive definite (near a strict minimum) no damping enters, so the polish keeps
    Newton's quadratic convergence. ``ab`` holds the damping on return (the caller's
    downdates of released rows then act on the damped matrix).

    The search over :data:`_DAMPING_LEVELS` starts at ``memory.start`` (the scene's last
    ``δ``: it changes little from step to step) and goes down while the factorization
    succeeds, up while it fails: definiteness is monotone in ``δ``, so it ends at the same
    ``δ`` as a search from the first level, with fewer failed factorizations (an inertia
    correction's memory, as in IPOPT, but without its bias toward the last, larger value).
    The found ``δ`` goes to ``memory.found``.

    Returns:
        The factor, or ``None`` (``ab`` unchanged) when no ``δ`` up to
        :data:`_DAMPING_LAST` helps.
    """
    levels = _DAMPING_LEVELS
    factors: dict[int, np.ndarray | None] = {}

    def factor(k: int) -> np.ndarray | None:
        if k not in factors:
            work = ab.copy()
            work[0] += levels[k] * scale
            factors[k] = cholesky_banded(work)
        return factors[k]

    start = 0.0 if memory is None else memory.start
    k = max([i for i, d in enumerate(levels) if d <= start * (1 + 1e-9)], default=0)
    if factor(k) is not None:
        while k > 0 and factor(k - 1) is not None:
            k -= 1
    else:
        k += 1
        while k < len(levels) and factor(k) is None:
            k += 1
        if k == len(levels):
            return None
    if memory is not None:
        memory.found = levels[k]
    final = _DAMPING_MARGIN * levels[k]
    ab[0] += final * scale
    above = k + 1 if k + 1 < len(levels) and levels[k + 1] == final else None
    chol = factors.get(above) if above is not None else None
    return chol if chol is not None else cholesky_banded(ab)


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
        sol = band_lu_solve(ab, np.concatenate([grad_f[:, None], amat.T], axis=1))
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(sol)):  # a nearly singular Ĥ: no usable step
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


def _schur_solve(
    ab, amat, grad_f, c, nu_old, bounded, rho, rounds=10, damp=False, scale=None, memory=None
):
    """KKT step by the banded Cholesky of ``Ĥ`` and the dense Schur complement ``A Ĥ⁻¹ Aᵀ``.

    ``ab`` and ``grad_f`` carry ``ρ A_Wᵀ A_W`` and ``ρ A_Wᵀ c_W`` of the working set ``W``
    (which leaves the solution unchanged and conditions ``Ĥ``). Inequality rows keep
    ``ν ≥ 0`` (a small dual QP); rows it releases are taken out of ``W`` (one downdate of
    the band by their Gram) and the step is recomputed, so the returned step is the exact
    equality-constrained step of the final working set. ``amat`` is the dense ``(m, T n)``
    matrix of the rows (equality rows first, then the working set's inequality rows).
    Where ``Ĥ`` stays indefinite at every tried ``ρ`` the step is, with ``damp``, that of
    ``Ĥ + δ s I`` (:func:`_factor_damped`, an inertia correction; ``s`` the mean absolute
    diagonal of ``Ĥ``; the search for ``δ`` starts at ``memory``, a :class:`_Damping`, and
    no larger ``ρ`` is tried first: they rarely make ``Ĥ`` definite where the damping
    follows), otherwise (or where no ``δ`` helps) the plain Newton step of a banded LU.

    ``scale``: that mean, if the caller has it (:func:`host_kkt_step` takes it for all scenes
    at once).

    Returns:
        ``(dx, ν_new)`` (released rows have ``ν = 0``) or ``None`` (a failed solve).
    """
    ab = ab.astype(np.float64, copy=True)
    scale = max(float(np.abs(ab[0]).mean() if scale is None else scale), 1e-300)
    grad_f = grad_f.copy()
    m = c.shape[0]
    work = np.ones(m, dtype=bool)
    nu_full = np.zeros(m)
    for _ in range(rounds):
        chol, rho = _factor_shifted(ab, grad_f, amat[work], c[work], rho, boost=not damp)
        if chol is None and damp:
            chol = _factor_damped(ab, scale, memory)
        if chol is None:
            if not work.all():
                return None
            return _indefinite_solve(ab, grad_f, amat, c)
        if not work.any():
            return -cho_solve_banded(chol, grad_f), np.zeros(m)
        aw = amat[work]
        # ``Ĥ⁻¹ ∇f`` and ``Ĥ⁻¹ A_Wᵀ`` in one call (LAPACK solves column by column)
        sol = cho_solve_banded(chol, np.column_stack([grad_f, aw.T]))
        u, y = sol[:, 0], sol[:, 1:]
        schur = aw @ y
        schur = 0.5 * (schur + schur.T)
        nu = dual_qp(schur, c[work] - aw @ u, nu_old[work], bounded[work])
        if nu is None:
            return None
        released = bounded[work] & (nu == 0)
        if not released.any():
            dx = -(u + y @ nu)
            nu_full[:] = 0.0
            nu_full[work] = nu
            if not (np.isfinite(dx).all() and np.isfinite(nu_full).all()):
                return None
            return dx, nu_full
        out = np.nonzero(work)[0][released]
        band_add_gram(ab, amat[out], -rho)
        grad_f -= rho * (c[out] @ amat[out])
        work[out] = False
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
        try:  # an exactly singular matrix raises; a nearly singular one gives non-finite values
            sol = spla.splu(kkt).solve(np.concatenate([-grad_l, -c]))
        except RuntimeError:
            continue
        if np.all(np.isfinite(sol)):
            return sol[:n_x], nu_old + sol[n_x:]
    return None


def host_kkt_step(system: KKTSystem, schur_max_rows: int = 400) -> KKTStep:
    """Solve the KKT systems of ``system`` scene by scene on the host.

    With a positive definite ``H`` and at most ``schur_max_rows`` working-set rows a scene uses
    the banded Cholesky factor and the dense Schur complement (keeping ``ν ≥ 0`` on inequality
    rows, raising ``ρ`` or, where ``Ĥ`` stays indefinite, by a banded LU); otherwise, or where
    that fails, a sparse LU factorization of the KKT matrix. Everything the scenes share is
    prepared for all of them at once (the band, the gradients, the constraint values and
    multipliers, and the dense working-set rows: one gather per term, not per scene), so the
    per-scene loop holds only the factorizations and the small dense solves.

    Args:
        system: the batch of KKT systems.
        schur_max_rows: most rows for the Schur-complement path.

    Returns:
        The :class:`KKTStep`.
    """
    b = system.batch
    ab_all = host_band(system.hessian)
    grad_f_all = _host(system.grad_f.reshape(b, -1))
    grad_l_all: np.ndarray | None = None  # only the sparse-LU fallback needs it
    blocks, rows, starts = _host_blocks(system)
    n_x = grad_f_all.shape[1]
    dx = np.zeros((b, n_x))
    new_nu = [blk[3].copy() for blk in blocks]
    ok = np.zeros(b, dtype=bool)
    rho_all = to_host(system.rho)
    # the mean absolute diagonal of each band (as _schur_solve takes it, in float64)
    scale_all = np.abs(ab_all[:, 0].astype(np.float64, copy=False)).mean(1)
    damp_all = np.zeros(b, dtype=bool) if system.damped is None else system.damped.cpu().numpy()
    start_all = np.zeros(b) if system.damping is None else _host(system.damping)
    found_all = np.zeros(b)
    for bi in range(b):
        amat_parts, c, nu_old, bnd, scene_blocks = _scene_rows(bi, blocks, rows, starts)
        sol = None
        memory = _Damping(start=float(start_all[bi]))
        if c.shape[0] <= schur_max_rows:
            amat = _join(amat_parts, np.zeros((0, n_x)))
            sol = _schur_solve(
                ab_all[bi],
                amat,
                grad_f_all[bi],
                c,
                nu_old,
                bnd,
                float(rho_all[bi]),
                damp=bool(damp_all[bi]),
                scale=float(scale_all[bi]),
                memory=memory,
            )
            found_all[bi] = memory.found
        if sol is None:
            if grad_l_all is None:
                grad_l_all = _host(system.grad_l.reshape(b, -1))
            sol = _sparse_kkt_solve(ab_all[bi], scene_blocks, bi, grad_l_all[bi], c, nu_old)
        if sol is None:
            continue
        dx[bi], nu_scene = sol
        k = 0
        for (_, sel, _, _, _), out in zip(blocks, new_nu):
            if sel is None:
                size = out.shape[1]
                out[bi] = nu_scene[k : k + size]
            else:
                size = int(sel[bi].sum())
                out[bi][sel[bi]] = nu_scene[k : k + size]
            k += size
        ok[bi] = True
    return _host_step(system, dx, new_nu, ok, found_all)


_Block = tuple[WindowJacobian, "np.ndarray | None", np.ndarray, np.ndarray, bool]


def _host_blocks(system: KKTSystem) -> tuple[list[_Block], list[np.ndarray], list[np.ndarray]]:
    """The rows of all scenes on the host, per block of rows (equality terms, then inequality
    terms with their working set): ``(blocks, rows, starts)`` with per block ``(Jacobian, mask
    (B, R m) or None, values (B, R m), multipliers (B, R m), bounded)``, its dense rows of all
    scenes and ``(B + 1,)`` where each scene's rows begin."""
    b = system.batch
    blocks: list[_Block] = []
    rows: list[np.ndarray] = []
    starts: list[np.ndarray] = []
    for jac, vals, nu in zip(system.eq_jac, system.eq_values, system.nu_h):
        if vals.shape[1] > 0:
            blocks.append((jac, None, _host(vals.reshape(b, -1)), _host(nu.reshape(b, -1)), False))
            dense, counts = _batched_rows(jac, None)
            rows.append(dense)
            starts.append(np.concatenate([[0], np.cumsum(counts)]))
    for jac, vals, a, nu in zip(system.ineq_jac, system.ineq_values, system.active, system.nu_g):
        if vals.shape[1] > 0:
            mask_t = a.reshape(b, -1)
            if not bool(mask_t.any()):
                continue
            mask = mask_t.cpu().numpy()
            blocks.append((jac, mask, _host(vals.reshape(b, -1)), _host(nu.reshape(b, -1)), True))
            dense, counts = _batched_rows(jac, mask_t)
            rows.append(dense)
            starts.append(np.concatenate([[0], np.cumsum(counts)]))
    return blocks, rows, starts


def _scene_rows(bi: int, blocks: list[_Block], rows: list[np.ndarray], starts: list[np.ndarray]):
    """Scene ``bi``'s dense rows (per block), values ``c``, multipliers, bounded-row mask and
    ``(Jacobian, mask)`` per block with rows."""
    amat_parts, cs, nus, bnds, scene_blocks = [], [], [], [], []
    for (jac, sel, c_np, nu_np, bounded), dense, st in zip(blocks, rows, starts):
        if sel is None:
            cs.append(c_np[bi])
            nus.append(nu_np[bi])
        else:
            if st[bi + 1] == st[bi]:
                continue
            cs.append(c_np[bi][sel[bi]])
            nus.append(nu_np[bi][sel[bi]])
        amat_parts.append(dense[st[bi] : st[bi + 1]])
        bnds.append(np.full(cs[-1].shape[0], bounded))
        scene_blocks.append((jac, None if sel is None else sel[bi]))
    c = _join(cs, np.zeros(0))
    nu_old = _join(nus, np.zeros(0))
    bnd = _join(bnds, np.zeros(0, dtype=bool))
    return amat_parts, c, nu_old, bnd, scene_blocks


def _host_step(system: KKTSystem, dx, new_nu, ok, found_all) -> KKTStep:
    """The host solutions as a :class:`KKTStep` in the system's dtype and device."""

    def back(arr: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        return from_host(arr, system.grad_l).reshape(like.shape)

    # the multipliers of the terms with rows from the host (in order: equalities, then
    # inequalities with a working set), the others copies of the system's
    it = iter(new_nu)
    nu_h = [
        back(next(it), v) if vals.shape[1] > 0 else v.clone()
        for vals, v in zip(system.eq_values, system.nu_h)
    ]
    nu_g = [
        back(next(it), v) if vals.shape[1] > 0 and bool(a.any()) else v.clone()
        for vals, a, v in zip(system.ineq_values, system.active, system.nu_g)
    ]
    return KKTStep(
        back(dx, system.grad_f),
        nu_h,
        nu_g,
        from_host(ok, system.grad_f, torch.bool),
        from_host(found_all, system.grad_l),
    )


def _join(parts: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
    """``np.concatenate(parts)`` (``empty`` for none), without the copy of a single part (the
    step reads these arrays, never writes them)."""
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts) if parts else empty


def _host(t: torch.Tensor) -> np.ndarray:
    """A float64 numpy copy-or-view of a tensor (detached, on the host)."""
    return to_host(t).astype(np.float64, copy=False)

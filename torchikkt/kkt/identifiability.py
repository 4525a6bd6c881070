"""Which weights do the demos determine? (a diagnostic of a feature design)

The inverse KKT loss of linear maps ``w = A ρ`` is ``Σ_d ‖P_d G_d A ρ‖²`` with ``P_d`` the
projection that eliminates the multipliers of demo ``d``'s active constraints. A direction
``δρ`` with ``P_d G_d A δρ = 0`` on every demo and ``1ᵀ A δρ = 0`` changes neither the loss
nor the normalization: along it the demos cannot tell weightings apart, and an exact fit
may land anywhere on that affine set (the plans of all of them agree at the demos, but
the weights do not). :func:`identifiability` finds these directions from the singular values
of the stacked matrix ``[P_1 G_1 A; …; P_D G_D A; 1ᵀA]`` and names the weight slots they
move, so a user can drop, merge or constrain those slots before reading weights off a fit.

It is a dense SVD over the ``Q`` map parameters (``Q`` up to a few thousand), meant for
designing features, not for every fit. The exact fit's own canonical point
(:func:`minimum_norm_optimum`) finds the null space of its sparse matrix with
:func:`null_space` (dense SVD when small, sparse shift-invert Lanczos when large).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import ArpackNoConvergence, eigsh
from scipy.sparse.linalg import norm as sparse_norm

from ..costs.squared import SquaredFeatureCost
from ..problem.problem import Problem
from .multipliers import Projector, active_sets


@dataclass
class Identifiability:
    """Result of :func:`identifiability`.

    Attributes:
        singular_values: ``(Q,)`` of the stacked projected gradient matrix, descending.
        nullity: number of parameter directions the demos leave free.
        free_slots: ``(feature, step)`` of the weight slots those directions move.
        free_features: feature name -> number of its free slots.
        directions: ``(E, nullity)`` slot-weight directions (orthonormal in ``ρ``).
    """

    singular_values: np.ndarray
    nullity: int
    free_slots: list[tuple[str, int]]
    free_features: dict[str, int] = field(default_factory=dict)
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def identifiable(self) -> bool:
        """Whether the demos determine every weight."""
        return self.nullity == 0

    def to_dict(self) -> dict:
        """JSON-ready summary (without the directions)."""
        return {
            "nullity": self.nullity,
            "identifiable": self.identifiable,
            "free_features": dict(self.free_features),
            "free_slots": [list(s) for s in self.free_slots],
            "singular_values": self.singular_values.tolist(),
        }


def identifiability(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
    rtol: float = 1e-9,
    slot_tol: float = 1e-6,
) -> Identifiability:
    """The weight directions that the demos do not determine.

    Args:
        cost: a :class:`SquaredFeatureCost` with linear maps (its weights are not used).
        problem: the constraints.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        tol: activity tolerance of inequalities.
        rtol: singular values at most ``rtol`` times the largest count as zero.
        slot_tol: a slot is free when a null direction moves it by more than ``slot_tol``
            times that direction's largest slot change.

    Returns:
        :class:`Identifiability`.
    """
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    a = cost.weight_matrix().toarray()
    gs = cost.gradient_matrices(x, y)
    sets = active_sets(problem, x, y, tol) if problem.has_constraints else [None] * len(gs)
    blocks = []
    for d, (g, s) in enumerate(zip(gs, sets)):
        m = np.asarray(g @ a)
        if s is not None and s.size:
            b = Projector(s.jacobian, context=f"demo {d}: ").basis.numpy()
            m = m - b @ (b.T @ m)
        blocks.append(m)
    blocks.append(a.sum(axis=0, keepdims=True))
    stacked = np.vstack(blocks)
    # equilibrate the columns (the gradients of features differ by orders of magnitude)
    norms = np.linalg.norm(stacked, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    q = stacked.shape[1]
    # with at least Q rows the thin SVD has all Q right singular vectors
    _, sv, vt = np.linalg.svd(stacked / norms, full_matrices=stacked.shape[0] < q)
    sv_full = np.zeros(q)
    sv_full[: sv.size] = sv
    top = float(sv_full.max()) if q else 0.0
    null = vt[sv_full <= rtol * top] if top > 0 else vt
    directions = a @ (null.T / norms[:, None])  # slot changes, (E, nullity)
    labels = cost.slot_index()
    free: list[tuple[str, int]] = []
    if directions.size:
        scale = np.abs(directions).max(axis=0, keepdims=True)
        moved = (np.abs(directions) > slot_tol * np.where(scale > 0, scale, 1.0)).any(axis=1)
        free = [labels[e] for e in np.nonzero(moved)[0]]
    counts: dict[str, int] = {}
    for name, _ in free:
        counts[name] = counts.get(name, 0) + 1
    return Identifiability(
        singular_values=sv_full,
        nullity=int(null.shape[0]),
        free_slots=free,
        free_features=counts,
        directions=directions,
    )


NULL_RTOL = 10.0
"""Singular values of the (column-equilibrated) exact-fit matrix at most ``NULL_RTOL ·
max(rows, columns) · ε`` (``ε`` the float64 epsilon) times the largest count as zero, the
round-off level of the SVD (numpy's ``matrix_rank`` uses the factor 1): their directions
are not identifiable from the demos. Directions only ill-determined (a singular value of
1e-10, say) are left to the QP."""

NULL_MAX_COLUMNS = 50_000
"""Above this many QP variables :func:`minimum_norm_optimum` does not run (nor where the
demos leave more than a quarter of over :data:`NULL_MAX_DENSE` variables free: a dense
SVD would be needed)."""

NULL_MAX_DENSE = 4000
"""The largest number of columns :func:`null_space` hands to a dense SVD."""

DENSE_NULL_COLUMNS = 100
"""Up to this many columns :func:`null_space` takes a dense SVD; above, the sparse path
(`bench fit`: 1.6x faster at 180 columns, 5x at 597, as fast at 36)."""

NULL_SCREEN = 1e-5
"""The sparse path of :func:`null_space` takes the eigenvectors of ``SᵀS`` whose singular
values are below ``NULL_SCREEN · σ_max`` as candidates (far above the null threshold, so
that every null direction is among them on any machine) and decides on their singular
values from ``S`` itself (a Rayleigh-Ritz step), not from ``SᵀS``."""


def null_space(S, rtol: float | None = None, constraints=None) -> tuple[np.ndarray, float] | None:
    """An orthonormal basis of the directions that a (sparse) matrix maps to ~0.

    The right singular vectors of ``S`` with singular values at most ``rtol · σ_max``
    (default ``NULL_RTOL · max(rows, columns) · ε``, see :data:`NULL_RTOL`); with
    ``constraints`` (a few rows ``C``, e.g. the fit's normalization ``Σ w = 1``), the
    directions of that space with ``C v = 0`` exactly (the null space of ``C N``, an SVD
    of a ``(rows of C, k)`` matrix: ``C``'s dense rows never enter ``SᵀS``).

    Up to :data:`DENSE_NULL_COLUMNS` columns this is a dense SVD. Above, a dense SVD costs
    ``O(rows · columns²)`` (seconds for the exact fit's matrices of a few thousand rows),
    while the fit's matrices are sparse and banded: the candidates are then the
    eigenvectors of ``SᵀS`` nearest 0 (shift-invert Lanczos on a sparse LU, starting from
    a fixed vector, more of them until one lies above :data:`NULL_SCREEN`), and the null
    directions are those of the candidates' span that ``S`` maps below the threshold (an
    SVD of ``S V``: singular values measured on ``S``, to round-off, not squared). Both
    paths span the same space; the basis within it is not unique, and the users of this
    function (:func:`minimum_norm_optimum`) depend on the span only.

    Returns:
        ``(N, σ_max)``: ``N`` of shape ``(columns, k)``, orthonormal; ``σ_max`` of ``S``.

        ``None`` when more than a quarter of over :data:`NULL_MAX_DENSE` columns are
        near-null (a dense SVD of that size is not attempted).
    """
    found = _null_space(sp.csr_matrix(S), rtol)
    if found is None:
        return None
    null, top = found
    if constraints is None or null.shape[1] == 0:
        return null, top
    C = sp.csr_matrix(constraints)
    c = np.asarray(C @ null)
    # C's rows count as zero on a direction where they are at round-off of C's own size
    scale = max(float(sparse_norm(C)), 1e-300)
    if rtol is None:
        rtol = NULL_RTOL * max(S.shape) * float(np.finfo(np.float64).eps)
    _, cs, ct = np.linalg.svd(c, full_matrices=True)
    rank = int((cs > rtol * scale).sum())
    return null @ ct[rank:].T, top


def _null_space(S: sp.csr_matrix, rtol: float | None) -> tuple[np.ndarray, float] | None:
    """:func:`null_space` of ``S`` alone."""
    m, n = S.shape
    if rtol is None:
        rtol = NULL_RTOL * max(m, n) * float(np.finfo(np.float64).eps)
    if n == 0:
        return np.zeros((0, 0)), 0.0
    if n <= DENSE_NULL_COLUMNS:
        return _dense_null_space(S.toarray(), rtol)
    try:
        return _sparse_null_space(S, rtol)
    except ArpackNoConvergence:
        # Lanczos did not converge (seen on the transfer experiment's Panda link-clearance
        # fits): the dense SVD spans the same space
        return None if n > NULL_MAX_DENSE else _dense_null_space(S.toarray(), rtol)


def _sparse_null_space(S: sp.csr_matrix, rtol: float) -> tuple[np.ndarray, float] | None:
    """:func:`_null_space` by shift-invert Lanczos on ``SᵀS`` (see :func:`null_space`)."""
    n = S.shape[1]
    P = (S.T @ S).tocsc()
    v0 = np.linspace(1.0, 2.0, n)  # a fixed start: the same iterates on every machine
    lam_max = float(eigsh(P, k=1, which="LA", v0=v0, return_eigenvectors=False)[0])
    top = float(np.sqrt(max(lam_max, 0.0)))
    if top == 0.0:
        return np.eye(n), 0.0
    screen = (NULL_SCREEN * top) ** 2
    k = min(8, n - 2)
    while True:
        vals, vecs = eigsh(P, k=k, sigma=-screen, which="LM", v0=v0, tol=0.0)
        small = vals <= screen
        if not small.all():
            break
        if k >= n // 4:  # very many candidates: the dense SVD is the cheaper way
            if n > NULL_MAX_DENSE:
                return None
            return _dense_null_space(S.toarray(), rtol)
        k = min(2 * k, n // 4)
    if not small.any():
        return np.zeros((n, 0)), top
    basis, _ = np.linalg.qr(vecs[:, small])
    _, sv, wt = np.linalg.svd(np.asarray(S @ basis), full_matrices=False)
    return basis @ wt[sv <= rtol * top].T, top


def _dense_null_space(stacked: np.ndarray, rtol: float) -> tuple[np.ndarray, float]:
    """:func:`null_space` by a dense SVD."""
    n = stacked.shape[1]
    if stacked.shape[0] < n:  # zero rows: the thin SVD then has all n right vectors
        stacked = np.vstack([stacked, np.zeros((n - stacked.shape[0], n))])
    _, sv, vt = np.linalg.svd(stacked, full_matrices=False)
    top = float(sv.max()) if sv.size else 0.0
    null = vt[sv <= rtol * top].T if top > 0 else vt.T
    return null, top


@dataclass
class CanonicalOptimum:
    """Result of :func:`minimum_norm_optimum`.

    Attributes:
        z: the canonical optimal point (the same layout and scaling as the input).
        weight_directions: number of weight directions the demos leave free (the rank of
            the null space's image in ``w``); 0 when the weights are identifiable.
        multiplier_directions: directions that move only multipliers (redundant
            constraint rows); left where the QP put them.
        moved: largest change of a weight, relative to the largest weight.
    """

    z: np.ndarray
    weight_directions: int
    multiplier_directions: int
    moved: float


def minimum_norm_optimum(
    M,
    A,
    Aeq,
    z: np.ndarray,
    lb: np.ndarray | None,
    q_count: int,
    *,
    rtol: float | None = None,
    w_floor: np.ndarray | None = None,
) -> CanonicalOptimum | None:
    """The minimum-norm weights among the optimal ones of the exact fit's QP.

    The exact fit minimizes ``‖M z‖²`` over ``z = (ρ, λ)`` with ``w = A ρ ≥ 0`` (``≥
    w_floor`` with weight floors), ``Aeq z = beq`` and bounds ``z ≥ lb``. Where the demos do
    not identify the weights, the optimal set is the polytope ``{z* + N t}`` (``N`` an
    orthonormal basis of the null space of ``[M; Aeq]``) cut by the bounds, and which point
    of it an interior-point solver ends on depends on its path and on the last bits of the
    BLAS. This returns the point of that set with the smallest ``‖w‖²``: unique (strictly
    convex in ``w``), so the same demos give the same weights on every machine. With ``B = A
    N_ρ = U Σ Vᵀ`` (rank ``r``) and ``w = w* + U_r v`` it is the least-distance problem

    .. math::

        \\min_v \\|v + U_r^\\top w^*\\|^2 \\quad\\text{s.t.}\\quad U_r v \\ge -w^*,\\;
        \\lambda^*_b + N_{\\lambda_b} V_r \\Sigma_r^{-1} v \\ge lb_b

    solved by PIQP and then exactly on the active set it identifies
    (:func:`_least_distance`).

    Args:
        M: ``(rows, n)`` sparse fit matrix (column-equilibrated).
        A: ``(E, Q)`` sparse weight map in the same scaling (``w = A z[:Q]``).
        Aeq: ``(k, n)`` normalization row (and the rows of fixed weights).
        z: ``(n,)`` an optimal point.
        lb: ``(n,)`` lower bounds (``-1e30`` where none) or ``None``.
        q_count: ``Q``.
        rtol: relative singular-value threshold of the null space (default: see
            :data:`NULL_RTOL`).
        w_floor: ``(E,)`` lower bounds of ``w`` (None: 0).

    Returns:
        :class:`CanonicalOptimum`, or ``None`` when the problem has more than
        :data:`NULL_MAX_COLUMNS` variables (then nothing is changed or counted).
    """
    n = z.shape[0]
    if n > NULL_MAX_COLUMNS:
        return None
    if rtol is None:
        rtol = NULL_RTOL * max(M.shape[0] + 1, n) * float(np.finfo(np.float64).eps)
    found = null_space(M, rtol, constraints=Aeq)
    if found is None:
        return None
    null, _ = found
    if null.shape[1] == 0:
        return CanonicalOptimum(z, 0, 0, 0.0)
    a = sp.csr_matrix(A)
    w = a @ z[:q_count]
    b = np.asarray(a @ null[:q_count])  # (E, k)
    u, s, v_t = np.linalg.svd(b, full_matrices=False)
    rank = int((s > rtol * max(float(s.max()) if s.size else 0.0, 1e-300)).sum()) if s.size else 0
    other = null.shape[1] - rank
    if rank == 0:
        return CanonicalOptimum(z, 0, other, 0.0)
    u_r, s_r, v_r = u[:, :rank], s[:rank], v_t[:rank].T
    to_z = null @ (v_r / s_r)  # z change per unit of v
    # constraints G v >= h: the weights, then the bounded multipliers
    g_rows, h_rows = [u_r], [-w if w_floor is None else w_floor - w]
    if lb is not None:
        bounded = np.nonzero(lb > -1e30)[0]
        if bounded.size:
            g_rows.append(to_z[bounded])
            h_rows.append(lb[bounded] - z[bounded])
    g, h = np.vstack(g_rows), np.concatenate(h_rows)
    # the point itself is feasible up to round-off: relax by that round-off only
    h = np.minimum(h, 0.0)
    c = u_r.T @ w  # objective ‖v + c‖²; with v' = v + c: G v' >= h + G c
    vp = _least_distance(g, h + g @ c)
    if vp is None:
        return CanonicalOptimum(z, rank, other, 0.0)
    v = vp - c
    z_new = z + to_z @ v
    w_new = a @ z_new[:q_count]
    moved = float(np.abs(w_new - w).max() / max(float(np.abs(w).max()), 1e-300))
    return CanonicalOptimum(z_new, rank, other, moved)


def _least_distance(g: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """``argmin ‖v‖²`` subject to ``g v ≥ h`` (a least-distance problem; ``v = 0`` need not
    be feasible).

    PIQP's interior-point solution names the active rows; the minimum-norm solution of
    ``g_act v = h_act`` (an SVD least squares) is then the exact minimizer when it is
    feasible and its multipliers are non-negative, and is returned; else PIQP's point.
    ``None`` when PIQP fails.
    """
    from qpsolvers import solve_qp

    k = g.shape[1]
    scale = max(float(np.abs(h).max()) if h.size else 0.0, 1e-300)
    sol = solve_qp(np.eye(k), np.zeros(k), -g, -h, solver="piqp", eps_abs=1e-12, eps_rel=1e-12)
    if sol is None or not np.all(np.isfinite(sol)):
        return None
    slack = g @ sol - h
    for tol in (1e-9, 1e-7, 1e-11):
        act = np.nonzero(slack <= tol * scale)[0]
        if act.size == 0:
            return np.zeros(k) if (h <= 0).all() else sol
        ga = g[act]
        v, *_ = np.linalg.lstsq(ga, h[act], rcond=None)
        mult, *_ = np.linalg.lstsq(ga.T, v, rcond=None)
        if (g @ v - h).min() >= -1e-12 * scale and mult.min() >= -1e-9 * max(
            float(np.abs(mult).max()), 1e-300
        ):
            return v
    return sol

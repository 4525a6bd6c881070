"""The convex-QP path's results: the KKT check on the host, the per-term multipliers, the
history (see :mod:`torchikkt.plan.convex`).

On the CPU in float64 the plans of :class:`~torchikkt.plan.convex.QPStructure` stay numpy
arrays to the end: the check evaluates the model's stacked rows (features, equalities,
inequalities) by one scipy product, the gradient of the Lagrangian by one product of their
transpose, and the results become tensors once (``torch.from_numpy``), instead of a few dozen
small torch operations per call (each costs several times a numpy one at these sizes).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from .affine import AffineRows

__all__ = ["host_kkt_check", "host_per_term", "per_term", "qp_history"]


def host_kkt_check(
    rows: sp.csr_matrix,
    rows_zt: sp.csr_matrix,
    w: np.ndarray,
    offset: np.ndarray,
    x: np.ndarray,
    nu: np.ndarray,
    m_f: int,
    m_e: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Objective, stationarity and violation ``(B,)`` of plans on the host.

    Args:
        rows: the stacked rows ``[F; A; G]`` over ``vec(x_{0:T})`` (``m_f`` feature rows,
            ``m_e`` equality rows, then the inequality rows).
        rows_zt: their transpose over ``x_{1:T}``, CSR.
        w: ``(m_f,)`` the feature rows' weights.
        offset: ``(B, rows)`` the rows' offsets (the model's, stacked in the same order).
        x: ``(B, T+1, n)`` the plans.
        nu: ``(B, m_e + m_i)`` the stacked multipliers.
    """
    b = x.shape[0]
    values = (rows @ x.reshape(b, -1).T).T + offset
    r, h, g = values[:, :m_f], values[:, m_f : m_f + m_e], values[:, m_f + m_e :]
    wr = w * r
    f = (wr * r).sum(1)
    grad = rows_zt @ np.concatenate([2.0 * wr, nu], 1).T  # (N, B) ∇f + Aᵀν_h + Gᵀν_g
    stat = np.abs(grad).max(0, initial=0.0)
    viol = np.maximum(np.abs(h).max(1, initial=0.0), g.max(1, initial=0.0))
    return f, stat, viol


def per_term(flat: torch.Tensor, rows: AffineRows | None, pos: list[int], caches):
    """Per term ``(B, R, m)`` multipliers from the stacked ``flat (B, rows)``: the stacked
    terms' parts, zeros for the others (terms without active steps)."""
    b = flat.shape[0]
    out: list[torch.Tensor | None] = [None] * len(caches)
    if rows is not None and flat.shape[1]:
        for i, v in zip(pos, rows.split(flat)):
            out[i] = v.clone()
    return [flat.new_zeros(b, *c.offset.shape[1:]) if v is None else v for v, c in zip(out, caches)]


def host_per_term(
    flat: np.ndarray, rows: AffineRows | None, pos: list[int], caches
) -> list[torch.Tensor]:
    """:func:`per_term` of a float64 host array (each term's part one new tensor)."""
    b = flat.shape[0]
    out: list[torch.Tensor | None] = [None] * len(caches)
    if rows is not None and flat.shape[1]:
        for i, (s, r, m) in zip(pos, rows.slices):
            out[i] = torch.from_numpy(flat[:, s : s + r * m].reshape(b, r, m).copy())
    return [
        torch.zeros(b, *c.offset.shape[1:], dtype=torch.float64) if v is None else v
        for v, c in zip(out, caches)
    ]


def qp_history(trace, steps, solved_l, objective, viol, stat) -> list[dict[str, Any]]:
    """One history entry per active-set step; a scene's values stay once it has finished
    (those of the accepted plans: the model's)."""
    b = len(solved_l)
    obj_l, viol_l, stat_l = [math.nan] * b, [math.inf] * b, [math.inf] * b
    size_l = [0] * b
    history: list[dict[str, Any]] = []
    last = steps - 1
    for k, entries in enumerate(trace):
        finished = []
        for bi, fv, v, sv, size in entries:
            obj_l[bi], viol_l[bi], stat_l[bi], size_l[bi] = fv, v, sv, size
            if k == last[bi] and solved_l[bi]:  # the model's values of the accepted plan
                finished.append(bi)
                obj_l[bi] = float(objective[bi])
                viol_l[bi] = float(viol[bi])
                stat_l[bi] = float(stat[bi])
        history.append(
            {
                "outer": k,
                "objective": list(obj_l),
                "violation": list(viol_l),
                "stationarity": list(stat_l),
                "mu": [0.0] * b,
                "polished": finished,
                "active_set": list(size_l),
            }
        )
    return history

"""Dense linear algebra of the joint fit (:mod:`torchikkt.kkt.joint`): forward derivatives
through reverse mode, the truncated SVD that eliminates a demo's multipliers, null spaces and
equality-constrained least squares."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["constrained_lsq", "forward_derivatives", "null_space", "svd_projector"]


def forward_derivatives(outs, params, p):
    """``∂ out / ∂θ_k`` for every output and scalar parameter ``k``: ``(p, *out.shape)``.

    Forward derivatives through reverse mode (the double-vjp trick): ``g(a) = (∂out/∂θ)ᵀ a``
    is linear in a dummy cotangent ``a``, so ``∂g/∂a · e_k`` is the column ``k``.
    """
    needs = [o.requires_grad for o in outs]
    zero = [torch.zeros((p, *o.shape), dtype=o.dtype) for o in outs]
    if not any(needs):
        return zero
    dummies = [torch.zeros_like(o, requires_grad=True) for o in outs]
    used = [(o, a) for o, a, n in zip(outs, dummies, needs) if n]
    grads = torch.autograd.grad(
        [o for o, _ in used],
        params,
        grad_outputs=[a for _, a in used],
        create_graph=True,
        allow_unused=True,
    )
    flat = torch.cat(
        [
            (g if g is not None else torch.zeros_like(prm)).reshape(-1)
            for g, prm in zip(grads, params)
        ]
    )
    if not flat.requires_grad:
        return zero
    result = [torch.empty((p, *o.shape), dtype=o.dtype) for o in outs]
    for k in range(p):
        e = torch.zeros_like(flat)
        e[k] = 1.0
        cols = torch.autograd.grad(
            flat, dummies, grad_outputs=e, retain_graph=True, allow_unused=True
        )
        for i, c in enumerate(cols):
            result[i][k] = 0.0 if c is None else c.detach()
    return result


def svd_projector(jd: np.ndarray, rtol: float):
    """``(V, s, U)`` of ``J_dᵀ = V S Uᵀ`` truncated at ``rtol``: the multiplier elimination."""
    if jd.shape[0] == 0:
        return np.zeros((jd.shape[1], 0)), np.zeros(0), np.zeros((0, 0))
    # torch's LAPACK follows torch's thread setting (numpy's BLAS pool may oversubscribe)
    vt, st, uht = torch.linalg.svd(torch.from_numpy(jd.T), full_matrices=False)
    v, s, uh = vt.numpy(), st.numpy(), uht.numpy()
    rank = int((s > rtol * s.max()).sum()) if s.size else 0
    return v[:, :rank], s[:rank], uh[:rank].T


def null_space(C: np.ndarray, q: int) -> np.ndarray:
    """An orthonormal basis ``(q, k)`` of the null space of ``C (r, q)``."""
    _, s, vt = np.linalg.svd(C, full_matrices=True)
    rank = int((s > 1e-12 * max(float(s.max()) if s.size else 0.0, 1e-300)).sum())
    return vt[rank:].T if rank < q else np.zeros((q, 0))


def constrained_lsq(M, C, e):
    """``min Σ_d ‖M_d ρ‖²`` s.t. ``C ρ = e``: ``ρ``, ``N`` (a basis of null(C)), ``ν``."""
    q = C.shape[1]
    rho0 = np.linalg.lstsq(C, e, rcond=None)[0]
    N = null_space(C, q)
    Ms = np.vstack(M)
    if N.shape[1]:
        s = np.linalg.lstsq(Ms @ N, -(Ms @ rho0), rcond=None)[0]
        rho = rho0 + N @ s
    else:
        rho = rho0
    grad = 2.0 * Ms.T @ (Ms @ rho)
    nu = np.linalg.lstsq(C.T, -grad, rcond=None)[0]
    return rho, N, nu

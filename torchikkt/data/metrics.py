"""Trajectory similarity metrics of the LASA benchmark: DTW distance, swept error area, RMSE.

All functions take two trajectories ``a (N, n)`` and ``b (M, n)`` (numpy arrays, tensors or
nested lists; float64 inside) and return a float in the units of the states (SEA: squared
units). None of them needs equal lengths: SEA and RMSE first bring both to
``K = max(N, M)`` samples with :func:`resample_curve` (linear interpolation over the
normalized sample index, i.e. normalized time for uniformly sampled trajectories).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..errors import NonFiniteError, ShapeError

__all__ = [
    "dtw_distance",
    "dtw_distances",
    "quadrilateral_areas",
    "resample_curve",
    "rmse",
    "score",
    "swept_error_area",
]


def _curve(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a numeric array (N, n): {exc}") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ShapeError(f"{name} must have shape (N, n) with N, n >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} holds NaN or inf")
    return arr


def _pair(a: Any, b: Any) -> tuple[np.ndarray, np.ndarray]:
    a, b = _curve(a, "a"), _curve(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ShapeError(
            f"a and b must have the same dimension n, got {a.shape[1]} and {b.shape[1]}"
        )
    return a, b


def resample_curve(x: Any, num: int) -> np.ndarray:
    """Resample a trajectory to ``num`` samples, linearly over the normalized sample index.

    Sample ``k`` of the result lies at ``s_k = k / (num - 1)`` of the way from the first to
    the last sample (for ``num = 1``: the first sample).

    Args:
        x: ``(N, n)`` trajectory.
        num: Number of samples, ``>= 1``.

    Returns:
        ``(num, n)`` float64.
    """
    arr = _curve(x, "x")
    if int(num) != num or num < 1:
        raise ShapeError(f"num must be an int >= 1, got {num!r}")
    if arr.shape[0] == num:
        return arr.copy()
    if arr.shape[0] == 1:
        return np.repeat(arr, num, axis=0)
    s = np.linspace(0.0, 1.0, arr.shape[0])
    q = np.linspace(0.0, 1.0, int(num)) if num > 1 else np.zeros(1)
    return np.stack([np.interp(q, s, arr[:, j]) for j in range(arr.shape[1])], axis=1)


def _equalize(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = max(a.shape[0], b.shape[0])
    return resample_curve(a, k), resample_curve(b, k)


def dtw_distance(a: Any, b: Any) -> float:
    """Dynamic time warping distance with the Euclidean point distance.

    The minimum over monotone, continuous alignments (warping paths from ``(0, 0)`` to
    ``(N-1, M-1)`` moving by ``(1, 0)``, ``(0, 1)`` or ``(1, 1)``) of the *sum* of
    ``‖a_i - b_j‖`` over the aligned pairs:
    ``D(i, j) = ‖a_i - b_j‖ + min(D(i-1, j), D(i, j-1), D(i-1, j-1))``, ``DTW = D(N-1, M-1)``.
    It is not normalized by the path length, so it grows with the number of samples.

    Args:
        a: ``(N, n)`` trajectory.
        b: ``(M, n)`` trajectory.

    Returns:
        The DTW distance (state units).
    """
    a, b = _pair(a, b)
    return float(dtw_distances(a[None], b)[0])


def dtw_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`dtw_distance` of each of ``a (K, N, n)`` against one ``b (M, n)``: ``(K,)``.

    One sweep for all ``K`` curves (e.g. the plans of several candidates scored against one
    demo); the inputs are float arrays, not checked as :func:`dtw_distance`'s are.
    """
    K, N, M = a.shape[0], a.shape[1], b.shape[0]
    cost = np.sqrt(((a[:, :, None, :] - b[None, None, :, :]) ** 2).sum(axis=3))  # (K, N, M)
    acc = np.full((K, N + 1, M + 1), np.inf)
    acc[:, 0, 0] = 0.0
    # Sweep anti-diagonals i + j = k (1-based indices of acc): each depends on the two before.
    for k in range(2, N + M + 1):
        i = np.arange(max(1, k - M), min(N, k - 1) + 1)
        j = k - i
        prev = np.minimum(np.minimum(acc[:, i - 1, j], acc[:, i, j - 1]), acc[:, i - 1, j - 1])
        acc[:, i, j] = cost[:, i - 1, j - 1] + prev
    return acc[:, N, M]


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def _triangle_area(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    return 0.5 * np.abs(_cross(q - p, r - p))


def _crossing(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray):
    """Where the segments ``p→q`` and ``r→s`` cross in their interiors: ``(mask, point)``."""
    d1, d2 = q - p, s - r
    den = _cross(d1, d2)
    ok = den != 0.0
    safe = np.where(ok, den, 1.0)
    t = _cross(r - p, d2) / safe
    u = _cross(r - p, d1) / safe
    mask = ok & (t > 0.0) & (t < 1.0) & (u > 0.0) & (u < 1.0)
    return mask, p + t[:, None] * d1


def quadrilateral_areas(p0, p1, p2, p3) -> np.ndarray:
    """Areas of the quadrilaterals ``p0 p1 p2 p3`` (vertices in order, arrays ``(K, 2)``).

    A simple quadrilateral (convex or not) has the shoelace area. A self-intersecting one (a
    "bow tie", whose opposite edges cross at a point ``P``) has the summed areas of its two
    triangular lobes, so that its area is never cancelled by orientation.

    Returns:
        ``(K,)`` non-negative areas.
    """
    p0, p1, p2, p3 = (np.asarray(v, dtype=np.float64) for v in (p0, p1, p2, p3))
    area = 0.5 * np.abs(_cross(p0, p1) + _cross(p1, p2) + _cross(p2, p3) + _cross(p3, p0))
    m1, c1 = _crossing(p0, p1, p2, p3)  # edges 01 and 23 cross: lobes (p0, P, p3), (P, p1, p2)
    lobes1 = _triangle_area(p0, c1, p3) + _triangle_area(c1, p1, p2)
    m2, c2 = _crossing(p1, p2, p3, p0)  # edges 12 and 30 cross: lobes (p0, p1, Q), (Q, p2, p3)
    lobes2 = _triangle_area(p0, p1, c2) + _triangle_area(c2, p2, p3)
    return np.where(m1, lobes1, np.where(m2, lobes2, area))


def swept_error_area(a: Any, b: Any) -> float:
    """Swept error area (SEA) between two planar trajectories.

    Both are resampled to ``K = max(N, M)`` samples (:func:`resample_curve`); the SEA is the
    sum over ``k = 0 .. K-2`` of the areas of the quadrilaterals
    ``a_k, a_{k+1}, b_{k+1}, b_k`` swept by the segment from ``a`` to ``b``
    (:func:`quadrilateral_areas`: the shoelace area, or, where the two curves (or the two
    connecting segments) cross inside a step, the sum of the two triangles on either side of
    the crossing). This follows Khansari-Zadeh & Billard (2014), who define it for
    time-aligned reproductions and demonstrations.

    Args:
        a: ``(N, 2)`` trajectory.
        b: ``(M, 2)`` trajectory.

    Returns:
        The area (squared state units).

    Raises:
        ShapeError: the trajectories are not planar (``n != 2``).
    """
    a, b = _pair(a, b)
    if a.shape[1] != 2:
        raise ShapeError(
            f"the swept error area is defined for planar (n = 2) curves, got n = {a.shape[1]}"
        )
    a, b = _equalize(a, b)
    if a.shape[0] < 2:
        return 0.0
    return float(quadrilateral_areas(a[:-1], a[1:], b[1:], b[:-1]).sum())


def rmse(a: Any, b: Any) -> float:
    """Root mean squared Euclidean distance between time-aligned samples.

    Both are resampled to ``K = max(N, M)`` samples (:func:`resample_curve`), then
    ``RMSE = sqrt(mean_k ‖a_k - b_k‖²)``.

    Args:
        a: ``(N, n)`` trajectory.
        b: ``(M, n)`` trajectory.

    Returns:
        The RMSE (state units).
    """
    a, b = _equalize(*_pair(a, b))
    return float(np.sqrt(((a - b) ** 2).sum(axis=1).mean()))


def score(a: Any, b: Any) -> Mapping[str, float]:
    """All three metrics: ``{"dtw": ..., "sea": ..., "rmse": ...}`` (SEA only for ``n = 2``)."""
    a, b = _pair(a, b)
    out = {"dtw": dtw_distance(a, b), "rmse": rmse(a, b)}
    out["sea"] = swept_error_area(a, b) if a.shape[1] == 2 else float("nan")
    return {k: out[k] for k in ("dtw", "sea", "rmse")}

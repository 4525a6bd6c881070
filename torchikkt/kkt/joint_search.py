"""The outer loop of :func:`~torchikkt.kkt.fit_joint`: Levenberg-Marquardt over the
constraint parameters ``θ`` on the reduced KKT residual, from one or several starts (the
best final residual is kept). The inner problem, the weights' exact QP at each ``θ``, is
:mod:`torchikkt.kkt.joint`'s."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch

from ..errors import ConfigError
from ..progress import bar

__all__ = ["ResidualModel", "levenberg_marquardt", "run_starts", "start_points"]


class ResidualModel(Protocol):
    """What the outer loop needs of the inner problem: the reduced residual ``r`` and its
    Jacobian at ``θ`` (``evaluate(θ, True)["r"]``, ``["jacobian"]``), and the inner active
    set of weights held at zero (reset before each start)."""

    active_w: np.ndarray

    def evaluate(self, theta: np.ndarray, jacobian: bool) -> dict[str, Any]: ...


def levenberg_marquardt(
    model: ResidualModel, theta0: np.ndarray, max_iterations, xtol, ftol, rank_rtol, on_step=None
):
    """Levenberg-Marquardt on ``model``'s reduced residual from ``theta0``, in relative
    parameter units with a truncated SVD (cutoff ``rank_rtol``), so that directions the demos
    do not determine are not moved.

    Returns:
        ``(θ, evaluation, ‖r‖², iterations, status, history)``; status ``"converged"`` or
        ``"max_iterations"``.
    """
    theta = theta0.copy()
    ev = model.evaluate(theta, True)
    f = float(ev["r"] @ ev["r"])
    history = [f]
    mu = None
    status = "max_iterations"
    iterations = 0
    f0 = f
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (reported after the loop)
        jac, r = ev["jacobian"], ev["r"]
        scale = np.where(np.abs(theta) > 0, np.abs(theta), 1.0)
        js = jac * scale[None, :]
        u, s, vt = np.linalg.svd(js, full_matrices=False)
        keep = s > rank_rtol * max(float(s.max()) if s.size else 0.0, 1e-300)
        u, s, vt = u[:, keep], s[keep], vt[keep]
        ur = u.T @ r
        if mu is None:
            mu = 1e-6 * float(s.max()) ** 2 if s.size else 1.0
        accepted = False
        for _ in range(12):
            coef = s / (s**2 + mu) * ur
            # decrease predicted by the Gauss-Newton model: ‖r‖² − ‖r + J δ‖²
            predicted = float(2.0 * (s * coef) @ ur - ((s * coef) ** 2).sum())
            if predicted <= 1e-13 * f:
                break  # a stationary point: no step can gain more than round-off
            step = -(vt.T @ coef) * scale
            trial = theta + step
            ev_t = model.evaluate(trial, True)
            f_t = float(ev_t["r"] @ ev_t["r"])
            if np.isfinite(f_t) and f_t < f:
                # predicted decrease of the Gauss-Newton model, for the damping update
                accepted = True
                shrink = (f - f_t) / max(f, 1e-300)
                mu = mu * (0.2 if shrink > 0.5 else 0.7)
                break
            mu *= 8.0
        if not accepted:
            status = "converged"  # no step decreases the residual: a (local) minimum
            break
        small_step = np.abs(step).max() <= xtol * (np.abs(theta).max() + xtol)
        theta, ev, f_prev, f = trial, ev_t, f, f_t
        history.append(f)
        if on_step is not None:
            on_step(iterations, f)
        if small_step or f <= ftol * max(f0, 1e-300) or f_prev - f <= 1e-15 * f_prev:
            status = "converged"
            break
    return theta, ev, f, iterations, status, history


def start_points(
    starts: int | torch.Tensor | np.ndarray | None,
    theta_init: np.ndarray,
    spread: float,
    seed: int,
    names: list[str],
) -> list[np.ndarray]:
    """The starting parameter vectors of :func:`fit_joint` (see its ``starts``)."""
    if starts is None:
        return [theta_init]
    if isinstance(starts, int):
        if starts < 1:
            raise ConfigError(f"starts must be ≥ 1, got {starts}")
        rng = np.random.default_rng(seed)
        p = len(theta_init)
        return [theta_init] + [
            theta_init * np.exp(spread * rng.standard_normal(p)) for _ in range(starts - 1)
        ]
    arr = np.asarray(starts, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != len(theta_init):
        raise ConfigError(
            f"starts must be an int or an array (S, {len(theta_init)}) of parameter vectors "
            f"({', '.join(names)}), got shape {arr.shape}"
        )
    return list(arr)


def run_starts(model: ResidualModel, start_list, max_iterations, xtol, ftol, rank_rtol):
    """Levenberg-Marquardt from every start: the best run and ``(start, residual, status)``
    of each."""
    best = None
    tried = []
    # a bar on a terminal (torchikkt.progress): starts done, the residual of the current one
    with bar(total=len(start_list), desc="fit_joint", unit="start") as progress:
        for theta0 in start_list:
            model.active_w = np.zeros(0, dtype=int)
            out = levenberg_marquardt(
                model,
                theta0,
                max_iterations,
                xtol,
                ftol,
                rank_rtol,
                on_step=lambda k, f: progress.update(0, iteration=k, residual=f),
            )
            tried.append((theta0.tolist(), out[2], out[3]))
            if best is None or out[2] < best[2]:
                best = out
            progress.update(1, best=best[2])
    if best is None:  # start_list is never empty (starts ≥ 1, or S ≥ 1 rows)
        raise ConfigError("fit_joint needs at least one start")
    return best, tried

"""A reference solver of any problem: :func:`scipy.optimize.minimize` (SLSQP or trust-constr).

Torch callbacks with dense Jacobians, for small problems and tests: the planner is checked
against it, and ``torchikkt bench plan`` times SLSQP beside the planner where it is small
enough.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import scipy.optimize
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem

__all__ = ["scipy_plan"]


def _dense_constraints(problem: Problem, x: torch.Tensor, y: torch.Tensor):
    cons = problem.evaluate_constraints(x, y)

    def stack(vals, jac):
        parts_v = [v.values[0].reshape(-1) for v in vals if v.values.shape[1] > 0]
        parts_j = [v.jacobian.to_dense()[0] for v in vals if v.values.shape[1] > 0]
        if not parts_v:
            return None, None
        return torch.cat(parts_v).numpy(), torch.cat(parts_j).numpy()

    h, jh = stack(cons.equalities, True)
    g, jg = stack(cons.inequalities, True)
    return h, jh, g, jg


def _quadratic_model(cost: SquaredFeatureCost, problem: Problem, x0: torch.Tensor, y: torch.Tensor):
    """Exact ``f = ½ zᵀQz + qᵀz + c``, ``h = A z + a``, ``g = G z + g0`` for affine terms."""
    horizon, n = problem.horizon, problem.state_dim
    x = torch.zeros(1, horizon + 1, n, dtype=torch.float64)
    x[:, 0] = x0
    with torch.no_grad():
        blocks = cost.residuals(x, y)
        big_n = horizon * n
        q_mat, q_vec, c0 = np.zeros((big_n, big_n)), np.zeros(big_n), 0.0
        for blk in blocks:
            a = blk.jacobian.to_dense()[0].numpy()
            b = blk.values[0].reshape(-1).numpy()
            w = np.repeat(blk.weights.detach().reshape(-1).numpy(), blk.values.shape[2])
            q_mat += 2.0 * a.T @ (w[:, None] * a)
            q_vec += 2.0 * a.T @ (w * b)
            c0 += float((w * b * b).sum())
        h, jh, g, jg = _dense_constraints(problem, x, y)
    return q_mat, q_vec, c0, h, jh, g, jg


def _quadratic_callbacks(cost, problem: Problem, x0: torch.Tensor, y: torch.Tensor, full):
    """``minimize``'s objective and constraints from the exact quadratic model."""
    q_mat, q_vec, c0, h, jh, g, jg = _quadratic_model(cost, problem, x0, y)

    def fun(z):
        qz = q_mat @ z
        return 0.5 * z @ qz + q_vec @ z + c0, qz + q_vec

    constraints = []
    if h is not None:
        constraints.append({"type": "eq", "fun": lambda z: jh @ z + h, "jac": lambda z: jh})
    if g is not None:
        constraints.append({"type": "ineq", "fun": lambda z: -(jg @ z + g), "jac": lambda z: -jg})
    return fun, constraints


def _torch_callbacks(cost, problem: Problem, x0: torch.Tensor, y: torch.Tensor, full):
    """``minimize``'s objective and constraints evaluated by torch (one evaluation per z)."""
    cache: dict[str, Any] = {}

    def evaluate(z):
        key = z.tobytes()
        if cache.get("key") != key:
            x = full(z)
            with torch.no_grad():
                f = float(cost(x, y)[0])
                grad = cost.gradient(x, y)[0].reshape(-1).numpy()
                cache.update(key=key, f=f, grad=grad, cons=_dense_constraints(problem, x, y))
        return cache

    def fun(z):
        c = evaluate(z)
        return c["f"], c["grad"]

    constraints = []
    if problem.equalities:
        constraints.append(
            {
                "type": "eq",
                "fun": lambda z: evaluate(z)["cons"][0],
                "jac": lambda z: evaluate(z)["cons"][1],
            }
        )
    if problem.inequalities:
        constraints.append(
            {
                "type": "ineq",
                "fun": lambda z: -evaluate(z)["cons"][2],
                "jac": lambda z: -evaluate(z)["cons"][3],
            }
        )
    return fun, constraints


_CALLBACKS = {"quadratic": _quadratic_callbacks, "torch": _torch_callbacks}


def scipy_plan(
    cost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    method: str = "SLSQP",
    init: torch.Tensor | None = None,
    callbacks: str = "auto",
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Solve one scene with :func:`scipy.optimize.minimize` (reference solver).

    Args:
        cost: the cost.
        problem: the problem.
        x0: start state ``(n,)`` or ``(1, n)``.
        y: scene ``(p,)`` or ``(1, p)``.
        method: ``"SLSQP"`` or ``"trust-constr"``.
        init: initial trajectory ``(T+1, n)`` (default: ``x0`` repeated).
        callbacks: ``"quadratic"`` (exact numpy model; all terms affine and a
            :class:`~torchikkt.costs.SquaredFeatureCost`), ``"torch"`` (evaluate the torch
            cost and constraints, dense Jacobians) or ``"auto"``.
        options: passed to ``minimize`` (default: tight tolerances).

    Returns:
        dict with ``x (T+1, n)`` tensor, ``objective``, ``seconds`` (wall), ``cpu_seconds``,
        ``iterations``, ``success``, ``message``.
    """
    horizon, n = problem.horizon, problem.state_dim
    x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(1, n)
    y = torch.zeros(1, 0, dtype=torch.float64) if y is None else torch.as_tensor(y).reshape(1, -1)
    y = y.to(torch.float64)
    if callbacks == "auto":
        affine = isinstance(cost, SquaredFeatureCost) and all(
            t.affine for t in list(cost.features) + problem.equalities + problem.inequalities
        )
        callbacks = "quadratic" if affine else "torch"
    z0 = (
        x0.repeat(horizon, 1).reshape(-1).numpy()
        if init is None
        else torch.as_tensor(init, dtype=torch.float64)[1:].reshape(-1).numpy()
    )

    def full(z):
        x = torch.empty(1, horizon + 1, n, dtype=torch.float64)
        x[:, 0] = x0
        x[0, 1:] = torch.as_tensor(z).reshape(horizon, n)
        return x

    if callbacks not in _CALLBACKS:
        raise ConfigError(f"callbacks must be 'auto', 'quadratic' or 'torch', got {callbacks!r}")
    fun, constraints = _CALLBACKS[callbacks](cost, problem, x0, y, full)
    if options is None:
        options = (
            {"maxiter": 3000, "ftol": 1e-12}
            if method == "SLSQP"
            else {"maxiter": 5000, "gtol": 1e-12, "xtol": 1e-14}
        )
    start, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():  # scipy's own chatter about its iterations only
        warnings.filterwarnings("ignore", category=scipy.optimize.OptimizeWarning)
        warnings.filterwarnings("ignore", category=RuntimeWarning, module=r"scipy\.")
        res = scipy.optimize.minimize(
            fun, z0, jac=True, method=method, constraints=constraints, options=options
        )
    seconds = time.perf_counter() - start
    cpu_seconds = time.process_time() - cpu
    x = full(res.x)[0]
    with torch.no_grad():
        objective = float(cost(x[None], y)[0])
    return {
        "x": x,
        "objective": objective,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "iterations": int(getattr(res, "nit", -1)),
        "success": bool(res.success),
        "message": str(res.message),
    }

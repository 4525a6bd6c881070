"""The CasADi + IPOPT reference planner: the same problem, built symbolically.

:class:`IpoptReference` translates a :class:`~torchikkt.costs.SquaredFeatureCost` and a
:class:`~torchikkt.problem.Problem` into a CasADi ``SX`` nonlinear program over
``z = vec(x_{1:T})`` with parameters ``p = (x_0, y)``, and builds one IPOPT solver for it
(exact Hessian, MUMPS, ``tol = 1e-10``, one thread). The solver is built once; scenes
are solved one after another by changing ``p``, as a CasADi user would.

Every term is translated from its definition, not from torch, by the translators of
:mod:`torchikkt.bench.casadi_terms` (:data:`TRANSLATORS`, named here too), so the reference
shares the URDF, not the code. A term type without a translator (a user's
:class:`~torchikkt.problem.Function`, or a subclass that overrides ``window``) raises
:class:`~torchikkt.errors.ConfigError`.

CasADi is an optional dependency: ``pip install 'torchikkt[bench]'``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, MissingDependencyError
from ..problem.problem import Problem
from ..problem.terms import Term
from .casadi_terms import (
    TRANSLATORS,
    bound_rows,
    scene_parameters,
    split_bounds,
    squared_objective,
    term_rows,
    timed_solve,
)

__all__ = [
    "INSTALL_HINT",
    "IPOPT_OPTIONS",
    "IpoptReference",
    "TRANSLATORS",
    "bound_rows",
    "require_casadi",
    "split_bounds",
    "squared_objective",
    "term_rows",
]

INSTALL_HINT = "pip install 'torchikkt[bench]'"

IPOPT_OPTIONS: dict[str, Any] = {
    "ipopt.tol": 1e-10,
    "ipopt.linear_solver": "mumps",
    "ipopt.hessian_approximation": "exact",
    "ipopt.max_iter": 3000,
    "ipopt.bound_relax_factor": 0.0,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
}
"""IPOPT settings of the reference: exact Hessian, MUMPS, tol 1e-10, quiet, and
``bound_relax_factor = 0`` (IPOPT's default 1e-8 returns points up to 1e-8 beyond the bounds
and inequalities, outside the library's violation tolerance)."""


def require_casadi():
    """Import CasADi, or explain how to install it.

    Returns:
        The ``casadi`` module.

    Raises:
        MissingDependencyError: CasADi is not installed (the message names the extra).
    """
    # one thread for IPOPT/MUMPS and their BLAS (read when the libraries load)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import casadi
    except ImportError as err:
        raise MissingDependencyError(
            f"the IPOPT reference needs CasADi (with its bundled IPOPT), which is not "
            f"installed; install it with: {INSTALL_HINT}"
        ) from err
    return casadi


class IpoptReference:
    """One IPOPT solver for a planning problem, built once, solved per scene.

    The natural formulation of a CasADi user: box rows of the inequalities (every
    :class:`~torchikkt.robot.JointLimits` row, and each one-entry row of an order-0
    :class:`~torchikkt.problem.Linear` term, as :func:`~torchikkt.tasks.arm_problem`'s
    limits) are variable bounds ``lbx``/``ubx`` (IPOPT treats them natively: no slacks, no
    Jacobian rows); the other rows are ``g(x) ≤ 0``. ``bounds=False`` keeps every row in
    ``g`` (the older formulation, to compare).

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` (its current weights are
            constants of the NLP).
        problem: the problem (horizon, state size, constraints).
        scene_dim: size ``p`` of ``y`` (default ``problem.scene_dim``, else 0).
        options: CasADi ``nlpsol`` options, merged over :data:`IPOPT_OPTIONS`.
        bounds: box rows as variable bounds (default) or as general inequalities.

    Attributes:
        build_seconds: wall time of building the expressions and the solver.
        objective_fn: CasADi function ``(z, p) -> f`` (``p = (x_0, y)``).
        constraints_fn: CasADi function ``(z, p) -> (h, g)`` (every row, as ours, whatever
            ``bounds`` is).
        lbx, ubx: the variable bounds ``(T n,)`` (infinite where none).
        n_bounds: the number of finite bounds.

    Raises:
        MissingDependencyError: CasADi is not installed.
        ConfigError: a cost that is not a sum of squared features, or a term without
            a CasADi translation.
    """

    def __init__(
        self,
        cost: SquaredFeatureCost,
        problem: Problem,
        *,
        scene_dim: int | None = None,
        options: Mapping[str, Any] | None = None,
        bounds: bool = True,
    ) -> None:
        ca = require_casadi()
        if not isinstance(cost, SquaredFeatureCost):
            raise ConfigError(
                f"the IPOPT reference needs a SquaredFeatureCost, got {type(cost).__name__}"
            )
        start = time.perf_counter()
        self.problem = problem
        horizon, n = problem.horizon, problem.state_dim
        p = scene_dim if scene_dim is not None else (problem.scene_dim or 0)
        self.n, self.horizon, self.scene_dim = n, horizon, p
        z = ca.SX.sym("z", horizon * n)
        x0 = ca.SX.sym("x0", n)
        y = ca.SX.sym("y", p)
        states = [x0] + [z[s * n : (s + 1) * n] for s in range(horizon)]
        cache: dict[int, dict] = {}

        def rows_of(term: Term) -> dict:
            if id(term) not in cache:
                cache[id(term)] = term_rows(ca, term, horizon, lambda i, t: states[i], y)
            return cache[id(term)]

        f = squared_objective(ca, cost, rows_of)
        eqs = [v for term in problem.equalities for v in rows_of(term).values()]
        ineqs = [v for term in problem.inequalities for v in rows_of(term).values()]
        h = ca.vertcat(*eqs) if eqs else ca.SX(0, 1)
        g = ca.vertcat(*ineqs) if ineqs else ca.SX(0, 1)
        par = ca.vertcat(x0, y)
        self.objective_fn = ca.Function("objective", [z, par], [f])
        self.constraints_fn = ca.Function("constraints", [z, par], [h, g])
        if bounds:
            lower, upper, kept = split_bounds(ca, problem, rows_of)
            # the remaining rows in term order, as ours
            g_rows = [v for t in sorted(kept) for v in kept[t]]
            g = ca.vertcat(*g_rows) if g_rows else ca.SX(0, 1)
            self.lbx, self.ubx = lower.reshape(-1), upper.reshape(-1)
        else:
            self.lbx, self.ubx = np.full(horizon * n, -np.inf), np.full(horizon * n, np.inf)
        self.n_bounds = int(np.isfinite(self.lbx).sum() + np.isfinite(self.ubx).sum())
        opts = dict(IPOPT_OPTIONS)
        opts.update(options or {})
        self.solver = ca.nlpsol(
            "torchikkt_ipopt", "ipopt", {"x": z, "p": par, "f": f, "g": ca.vertcat(h, g)}, opts
        )
        self.n_eq, self.n_ineq = int(h.shape[0]), int(g.shape[0])
        self.lbg = np.concatenate([np.zeros(self.n_eq), np.full(self.n_ineq, -np.inf)])
        self.ubg = np.zeros(self.n_eq + self.n_ineq)
        self.build_seconds = time.perf_counter() - start
        self._ca = ca

    def _params(self, x0: torch.Tensor, y: torch.Tensor | None) -> np.ndarray:
        return scene_parameters(self.n, self.scene_dim, x0, y)

    def objective(self, x: torch.Tensor, y: torch.Tensor | None = None) -> float:
        """The CasADi objective at a trajectory ``x (T+1, n)`` (``x[0]`` is the start)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        z = x[1:].reshape(-1).cpu().numpy()
        return float(self.objective_fn(z, self._params(x[0], y)))

    def constraints(
        self, x: torch.Tensor, y: torch.Tensor | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The CasADi ``h`` and ``g`` rows at ``x (T+1, n)`` (term by term, step by step)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        z = x[1:].reshape(-1).cpu().numpy()
        h, g = self.constraints_fn(z, self._params(x[0], y))
        return np.asarray(h).reshape(-1), np.asarray(g).reshape(-1)

    def solve(
        self, x0: torch.Tensor, y: torch.Tensor | None = None, init: torch.Tensor | None = None
    ) -> dict[str, Any]:
        """Solve one scene.

        Args:
            x0: start state ``(n,)``.
            y: scene ``(p,)``.
            init: initial trajectory ``(T+1, n)`` (default: ``x0`` repeated, as :func:`plan`).

        Returns:
            dict with ``x (T+1, n)`` tensor, ``objective`` (IPOPT's), ``seconds`` (wall
            time of the solve call), ``iterations``, ``success``, ``status``.
        """
        par = self._params(x0, y)
        x0t = torch.as_tensor(x0, dtype=torch.float64).reshape(1, self.n)
        if init is None:
            z0 = np.tile(x0t.cpu().numpy(), self.horizon).reshape(-1)
        else:
            z0 = torch.as_tensor(init, dtype=torch.float64)[1:].reshape(-1).cpu().numpy()
        sol, record = timed_solve(
            self.solver, x0=z0, p=par, lbg=self.lbg, ubg=self.ubg, lbx=self.lbx, ubx=self.ubx
        )
        z = np.asarray(sol["x"]).reshape(self.horizon, self.n)
        return {"x": torch.cat([x0t, torch.as_tensor(z)], dim=0), **record}

"""The stage-wise (optimal-control) layout of a planning problem, for FATROP and HPIPM.

FATROP (``ca.nlpsol(..., "fatrop", ...)``) and HPIPM (``ca.qpsol(..., "hpipm", ...)``)
exploit the stage structure of an optimal control problem; they need the variables and
constraints in stage order. A window cost of order ≤ 2 fits with the stage state
``s_k = (x_k, x_{k-1})`` and control ``u_k = x_{k+1}`` (``k = 0..T-1``; ``s_T`` ends):

* variables ``[s_0, u_0, s_1, u_1, …, s_T]``;
* constraints ``[dyn_0, path_0, …, dyn_{T-1}, path_{T-1}]`` with
  ``dyn_k = s_{k+1} - (u_k, s_k[:n]) = 0`` (the identity on ``s_{k+1}``), ``path_0`` starting
  with ``s_0 = (x_0, x_0)`` (the from-rest window at step 1, as torch clamps it), then the
  equality and the remaining inequality rows of step ``t = k + 1``;
* the terms of step ``t`` live on stage ``t - 1``: its window ``(x_{t-2}, x_{t-1}, x_t)``
  is ``(s_{t-1}[n:], s_{t-1}[:n], u_{t-1})``;
* box rows of the inequalities (:func:`~torchikkt.bench.casadi_terms.bound_rows`) are bounds on
  ``u_{t-1} = x_t``.

Each term is translated by the same translators as :class:`~torchikkt.bench.ipopt.IpoptReference`
(:data:`~torchikkt.bench.casadi_terms.TRANSLATORS`); scene data are parameters ``p = (x_0, y)``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import Term
from .casadi_terms import (
    scene_parameters,
    split_bounds,
    squared_objective,
    term_rows,
    timed_solve,
)
from .ipopt import require_casadi

__all__ = ["FATROP_OPTIONS", "FatropReference", "HPIPM_OPTIONS", "HpipmReference", "OcpLayout"]

FATROP_OPTIONS: dict[str, Any] = {
    "fatrop.tol": 1e-10,
    "fatrop.max_iter": 3000,
    "fatrop.print_level": 0,
    "structure_detection": "auto",
    "print_time": False,
}
"""FATROP settings: the IPOPT reference's tolerance, quiet, the stage structure detected."""

HPIPM_OPTIONS: dict[str, Any] = {
    "hpipm": {
        "mode": "balance",
        "iter_max": 200,
        "res_g_max": 1e-8,
        "res_b_max": 1e-8,
        "res_d_max": 1e-8,
        "res_m_max": 1e-8,
    },
    "print_time": False,
    "error_on_fail": False,
}
"""HPIPM settings: ``balance`` mode, residuals 1e-8 (at 1e-9 it stops at ``iter_max`` on
the arm problem, ``speed`` mode at 1e-8 too)."""


class OcpLayout:
    """A cost and problem written as a stage-wise OCP (the module's layout) in CasADi SX.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` (current weights).
        problem: the problem (every term of window order ≤ 2).
        scene_dim: size of ``y`` (default ``problem.scene_dim``, else 0).

    Attributes:
        w, p, f, g: the variables, parameters ``(x_0, y)``, objective and constraints.
        lbg, ubg, lbx, ubx: their bounds (numpy).
        nx, nu, ng: per stage (``T + 1`` entries; ``nu[T] = 0``).

    Raises:
        ConfigError: a term of order above 2, a cost that is not a sum of squared
            features, or a term without a CasADi translation.
    """

    def __init__(
        self, cost: SquaredFeatureCost, problem: Problem, *, scene_dim: int | None = None
    ) -> None:
        ca = require_casadi()
        horizon, n = problem.horizon, problem.state_dim
        p = scene_dim if scene_dim is not None else (problem.scene_dim or 0)
        self.horizon, self.n, self.scene_dim = horizon, n, p
        terms: list[Term] = [*cost.features, *problem.equalities, *problem.inequalities]
        for term in terms:
            if term.order > 2:
                raise ConfigError(
                    f"term {term.name!r} has window order {term.order}; the stage-wise layout "
                    f"(s_k = (x_k, x_(k-1)), u_k = x_(k+1)) fits orders up to 2"
                )
        x0 = ca.SX.sym("x0", n)
        y = ca.SX.sym("y", p)
        s = [ca.SX.sym(f"s{k}", 2 * n) for k in range(horizon + 1)]
        u = [ca.SX.sym(f"u{k}", n) for k in range(horizon)]

        def state(i: int, t: int):
            k = t - 1  # the stage of step t
            if i == t:
                return u[k]
            if i == t - 1:
                return s[k][:n]
            return s[k][n:]  # i == t - 2 (or x_0 clamped at t = 1: s_0 = (x_0, x_0))

        cache: dict[int, dict] = {}

        def rows_of(term: Term) -> dict:
            if id(term) not in cache:
                cache[id(term)] = term_rows(ca, term, horizon, state, y)
            return cache[id(term)]

        self.f = squared_objective(ca, cost, rows_of)
        lower, upper, kept = split_bounds(ca, problem, rows_of)
        eq_at: dict[int, list] = {t: [] for t in range(1, horizon + 1)}
        for term in problem.equalities:
            for t, val in rows_of(term).items():
                eq_at[t].append(val)
        w, g, lbg, ubg, lbx, ubx = [], [], [], [], [], []
        self.nx, self.nu, self.ng = [], [], []
        for k in range(horizon):
            t = k + 1
            dyn = s[k + 1] - ca.vertcat(u[k], s[k][:n])
            path_eq = ([s[0] - ca.vertcat(x0, x0)] if k == 0 else []) + eq_at[t]
            path_in = kept[t]
            heq = ca.vertcat(*path_eq) if path_eq else ca.SX(0, 1)
            gin = ca.vertcat(*path_in) if path_in else ca.SX(0, 1)
            g += [dyn, heq, gin]
            lbg += [np.zeros(2 * n), np.zeros(heq.shape[0]), np.full(gin.shape[0], -np.inf)]
            ubg += [np.zeros(2 * n), np.zeros(heq.shape[0]), np.zeros(gin.shape[0])]
            w += [s[k], u[k]]
            lbx += [np.full(2 * n, -np.inf), lower[k]]
            ubx += [np.full(2 * n, np.inf), upper[k]]
            self.nx.append(2 * n)
            self.nu.append(n)
            self.ng.append(int(heq.shape[0] + gin.shape[0]))
        w.append(s[horizon])
        lbx.append(np.full(2 * n, -np.inf))
        ubx.append(np.full(2 * n, np.inf))
        self.nx.append(2 * n)
        self.nu.append(0)
        self.ng.append(0)
        self.w, self.g, self.p = ca.vertcat(*w), ca.vertcat(*g), ca.vertcat(x0, y)
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.lbx, self.ubx = np.concatenate(lbx), np.concatenate(ubx)
        self.n_bounds = int(np.isfinite(self.lbx).sum() + np.isfinite(self.ubx).sum())
        self._ca = ca

    def params(self, x0: torch.Tensor, y: torch.Tensor | None) -> np.ndarray:
        """The parameter vector ``p = (x_0, y)`` of a scene."""
        return scene_parameters(self.n, self.scene_dim, x0, y)

    def initial(self, x0: torch.Tensor, init: torch.Tensor | None = None) -> np.ndarray:
        """The stage variables of a trajectory ``(T+1, n)`` (default ``x_0`` repeated)."""
        horizon = self.horizon
        x0n = torch.as_tensor(x0, dtype=torch.float64).reshape(-1).cpu().numpy()
        if init is None:
            xs = np.tile(x0n, (horizon + 1, 1))
        else:
            xs = torch.as_tensor(init, dtype=torch.float64).cpu().numpy().copy()
            xs[0] = x0n
        out = []
        for k in range(horizon):
            out += [xs[k], xs[max(k - 1, 0)], xs[k + 1]]
        out += [xs[horizon], xs[horizon - 1]]
        return np.concatenate(out).reshape(-1)

    def trajectory(self, w: np.ndarray, x0: torch.Tensor) -> torch.Tensor:
        """``x (T+1, n)`` from the stage variables (``x_t = u_{t-1}``)."""
        n = self.n
        w = np.asarray(w).reshape(-1)
        stride = 3 * n
        xs = [w[k * stride + 2 * n : k * stride + 3 * n] for k in range(self.horizon)]
        x0t = torch.as_tensor(x0, dtype=torch.float64).reshape(1, n)
        return torch.cat([x0t, torch.as_tensor(np.stack(xs))], dim=0)


class _StageSolver:
    """A CasADi solver on :class:`OcpLayout`, built once, solved per scene (the base of
    :class:`FatropReference` and :class:`HpipmReference`, which say how to build it)."""

    def __init__(
        self,
        cost: SquaredFeatureCost,
        problem: Problem,
        *,
        scene_dim: int | None = None,
        options: Mapping[str, Any] | None = None,
    ) -> None:
        ca = require_casadi()
        self._check_plugin(ca)
        start = time.perf_counter()
        self.layout = lay = OcpLayout(cost, problem, scene_dim=scene_dim)
        form = {"x": lay.w, "p": lay.p, "f": lay.f, "g": lay.g}
        self.solver = self._make(ca, lay, form, dict(options or {}))
        self.build_seconds = time.perf_counter() - start

    def _check_plugin(self, ca) -> None:
        raise NotImplementedError

    def _make(self, ca, lay: OcpLayout, form: dict, options: dict) -> Any:
        raise NotImplementedError

    def solve(
        self, x0: torch.Tensor, y: torch.Tensor | None = None, init: torch.Tensor | None = None
    ) -> dict[str, Any]:
        """Solve one scene; the dict of :meth:`~torchikkt.bench.ipopt.IpoptReference.solve`."""
        lay = self.layout
        sol, record = timed_solve(
            self.solver,
            x0=lay.initial(x0, init),
            p=lay.params(x0, y),
            lbg=lay.lbg,
            ubg=lay.ubg,
            lbx=lay.lbx,
            ubx=lay.ubx,
        )
        return {"x": lay.trajectory(np.asarray(sol["x"]), x0), **record}


class FatropReference(_StageSolver):
    """One FATROP solver (CasADi's ``nlpsol(..., "fatrop", ...)``), built once, per scene.

    The problem in :class:`OcpLayout` (exact Hessian, box rows as bounds, scene data as
    parameters), solved from ``x_0`` repeated as :func:`~torchikkt.plan.plan` starts.

    Args:
        cost, problem, scene_dim: as :class:`OcpLayout`.
        options: ``nlpsol`` options merged over :data:`FATROP_OPTIONS`.

    Attributes:
        build_seconds: wall time of building the layout and the solver.
        layout: the :class:`OcpLayout`.

    Raises:
        MissingDependencyError: CasADi is not installed.
        ConfigError: as :class:`OcpLayout`, or a CasADi without the FATROP plugin.
    """

    def _check_plugin(self, ca) -> None:
        if not ca.has_nlpsol("fatrop"):
            raise ConfigError(
                f"this CasADi ({ca.__version__}) has no FATROP plugin; the PyPI wheels since "
                "3.6 ship it: pip install -U casadi"
            )

    def _make(self, ca, lay: OcpLayout, form: dict, options: dict) -> Any:
        opts = dict(FATROP_OPTIONS)
        opts["equality"] = [bool(v) for v in lay.lbg == lay.ubg]  # for structure detection
        opts.update(options)
        return ca.nlpsol("torchikkt_fatrop", "fatrop", form, opts)


class HpipmReference(_StageSolver):
    """HPIPM through CasADi (``qpsol(..., "hpipm", ...)``) on :class:`OcpLayout`.

    HPIPM has no binding on the package index; CasADi's plugin takes the QP in OCP form
    (``N``, ``nx``, ``nu``, ``ng`` given). Convex problems only (the layout's objective and
    constraints must be quadratic and affine; CasADi checks).

    Args:
        cost, problem, scene_dim: as :class:`OcpLayout`.
        options: ``qpsol`` options merged over :data:`HPIPM_OPTIONS`.
    """

    def _check_plugin(self, ca) -> None:
        if not ca.has_conic("hpipm"):
            raise ConfigError(f"this CasADi ({ca.__version__}) has no HPIPM plugin")

    def _make(self, ca, lay: OcpLayout, form: dict, options: dict) -> Any:
        opts = dict(HPIPM_OPTIONS)
        opts.update({"N": lay.horizon, "nx": lay.nx, "nu": lay.nu, "ng": lay.ng})
        opts.update(options)
        return ca.qpsol("torchikkt_hpipm", "hpipm", form, opts)

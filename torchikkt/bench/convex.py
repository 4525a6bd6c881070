"""The convex arm problem against the QP solvers: the planner's QP exported once, each
peer in its own form.

:func:`export_qp` writes a convex problem (every cost feature and constraint affine, as
:func:`~torchikkt.tasks.arm_problem`) as the sparse QP

    min ½ zᵀ H z + gᵀ z + c   s.t.   A z = b,   C z ≤ d      (z = vec(x_{1:T}))

from the library's own objects: the cost's residuals and their window Jacobians
(:meth:`~torchikkt.costs.SquaredFeatureCost.residuals`, ``H = 2 JᵀWJ``, ``g = 2 JᵀW r₀``)
and the constraint values and Jacobians of
:meth:`~torchikkt.problem.Problem.evaluate_constraints`, evaluated at ``x_{1:T} = 0`` (the
affine terms are exact there). :func:`check_export` checks it against our objective and
constraints at random points. Rows of ``C`` with one nonzero entry are also given as
bounds ``lb ≤ z ≤ ub`` (with the other rows as ``C_rest z ≤ d_rest``) for the solvers that
take bounds natively (PIQP, HPIPM).

:func:`bench_convex` times, on the same scenes from the same (cold) start: a fresh
:func:`~torchikkt.plan.plan` and a prepared :class:`~torchikkt.plan.Planner` on a new
scene against each peer's setup + solve and its solve with the setup reused for the new
scene (the vectors updated): :data:`PEERS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from .._threads import torch_threads
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, MissingDependencyError
from ..plan.solver import Planner, plan
from ..problem.problem import Problem
from ..tasks.arm import arm_problem
from .timing import MIN_SECONDS, Timing, timed

__all__ = [
    "CONVEX_KEYS",
    "ExportedQP",
    "PEERS",
    "bench_convex",
    "check_export",
    "export_qp",
]


@dataclass(frozen=True)
class ExportedQP:
    """A convex problem as a sparse QP over ``z = vec(x_{1:T})`` (``B`` scenes).

    Attributes:
        H: ``(N, N)`` CSC, the Hessian (scene-independent).
        g: ``(B, N)`` linear terms; ``const`` ``(B,)`` constants (``f = ½zᵀHz + gᵀz + c``).
        A, b: equalities ``A z = b`` (``A`` CSC ``(m_e, N)``, ``b (B, m_e)``).
        C, d: inequalities ``C z ≤ d`` (every row, in our order).
        lb, ub: ``(B, N)`` bounds from the one-entry rows of ``C`` (±inf where none).
        C_rest, d_rest: the other rows of ``C``.
        horizon, n: ``T`` and the state size.
    """

    H: sp.csc_matrix
    g: np.ndarray
    const: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    C: sp.csc_matrix
    d: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    C_rest: sp.csc_matrix
    d_rest: np.ndarray
    horizon: int
    n: int

    def objective(self, z: np.ndarray, scene: int) -> float:
        return float(0.5 * z @ (self.H @ z) + self.g[scene] @ z + self.const[scene])

    def trajectory(self, z: np.ndarray, x0: torch.Tensor) -> torch.Tensor:
        """``x (T+1, n)`` from ``z`` and the start ``x0 (n,)``."""
        zt = torch.as_tensor(np.asarray(z, dtype=np.float64).reshape(self.horizon, self.n))
        return torch.cat([torch.as_tensor(x0, dtype=torch.float64).reshape(1, -1), zt])


def _stack_rows(values: list[torch.Tensor], b: int) -> np.ndarray:
    parts = [v[b].reshape(-1).detach().cpu().numpy() for v in values]
    return np.concatenate(parts) if parts else np.zeros(0)


def _stack_jac(jacs: list, b: int, cols: int) -> sp.csc_matrix:
    mats = [j.to_scipy(b) for j in jacs]
    return sp.vstack(mats, format="csc") if mats else sp.csc_matrix((0, cols))


def export_qp(
    cost: SquaredFeatureCost, problem: Problem, x0: torch.Tensor, y: torch.Tensor
) -> ExportedQP:
    """The QP of a convex problem, built from the cost's residuals and the constraints.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` of affine features.
        problem: a problem of affine constraints.
        x0: start states ``(B, n)``; y: scenes ``(B, p)``.

    Raises:
        ConfigError: a term that is not affine, or matrices that change with the scene.
    """
    bad = [t.name for t in [*cost.features, *problem.terms] if not getattr(t, "affine", False)]
    if bad:
        raise ConfigError(f"export_qp needs affine terms; not affine: {sorted(set(bad))}")
    horizon, n = problem.horizon, problem.state_dim
    big_n = horizon * n
    x = torch.zeros(x0.shape[0], horizon + 1, n, dtype=torch.float64)
    x[:, 0] = x0
    with torch.no_grad():
        res = cost.residuals(x, y)
        cons = problem.evaluate_constraints(x, y, jacobian=True)
    nb = x0.shape[0]
    hs, gs, cs, As, bs, Cs, ds = [], [], [], [], [], [], []
    for b in range(nb):
        h_mat, g_vec, const = sp.csc_matrix((big_n, big_n)), np.zeros(big_n), 0.0
        for r in res:
            w = r.weights if r.weights.ndim == 1 else r.weights[b]
            m = r.values.shape[2]
            wr = np.repeat(w.detach().cpu().numpy(), m)
            jac = r.jacobian.to_scipy(b).tocsc()
            r0 = r.values[b].reshape(-1).detach().cpu().numpy()
            h_mat = h_mat + 2.0 * (jac.T @ sp.diags(wr) @ jac)
            g_vec += 2.0 * (jac.T @ (wr * r0))
            const += float(r0 @ (wr * r0))
        hs.append(h_mat.tocsc())
        gs.append(g_vec)
        cs.append(const)
        As.append(_stack_jac([v.jacobian for v in cons.equalities], b, big_n))
        bs.append(-_stack_rows([v.values for v in cons.equalities], b))
        Cs.append(_stack_jac([v.jacobian for v in cons.inequalities], b, big_n))
        ds.append(-_stack_rows([v.values for v in cons.inequalities], b))
    for name, mats in (("H", hs), ("A", As), ("C", Cs)):
        for m in mats[1:]:
            if (m - mats[0]).count_nonzero() and abs(m - mats[0]).max() > 1e-14:
                raise ConfigError(f"export_qp: {name} changes with the scene")
    for m in (hs[0], As[0], Cs[0]):
        m.eliminate_zeros()  # the window Jacobians store their zero entries
    C = Cs[0].tocsr()
    C.eliminate_zeros()
    lb, ub = np.full((nb, big_n), -np.inf), np.full((nb, big_n), np.inf)
    one = np.diff(C.indptr) == 1
    rest = np.flatnonzero(~one)
    for row in np.flatnonzero(one):
        j, a = C.indices[C.indptr[row]], C.data[C.indptr[row]]
        for b in range(nb):
            v = ds[b][row] / a
            if a > 0:
                ub[b, j] = min(ub[b, j], v)
            else:
                lb[b, j] = max(lb[b, j], v)
    d = np.stack(ds) if ds else np.zeros((nb, 0))
    return ExportedQP(
        H=hs[0],
        g=np.stack(gs),
        const=np.asarray(cs),
        A=As[0].tocsc(),
        b=np.stack(bs),
        C=C.tocsc(),
        d=d,
        lb=lb,
        ub=ub,
        C_rest=C[rest].tocsc(),
        d_rest=d[:, rest],
        horizon=horizon,
        n=n,
    )


def check_export(
    qp: ExportedQP,
    cost: SquaredFeatureCost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor,
    *,
    points: int = 3,
    seed: int = 0,
) -> float:
    """The largest relative difference between the QP and ours at random points.

    Objective, ``A z - b`` against the equality values and ``C z - d`` against the
    inequality values, each relative to ``max(1, |ours|)``, at ``points`` random
    trajectories per scene. The bounds are checked against our inequalities directly:
    a point strictly inside them (and feasible for ``C_rest``) must satisfy ours, and
    moving one bounded coordinate 1e-3 beyond its bound must violate ours (``inf`` where
    either fails).
    """
    gen = torch.Generator().manual_seed(seed)
    worst = 0.0
    for b in range(x0.shape[0]):
        for _ in range(points):
            z = torch.randn(qp.horizon * qp.n, generator=gen, dtype=torch.float64)
            x = qp.trajectory(z.numpy(), x0[b])[None]
            with torch.no_grad():
                f = float(cost(x, y[b : b + 1]).detach())
                cons = problem.evaluate_constraints(x, y[b : b + 1], jacobian=False)
            zn = z.numpy()
            worst = max(worst, abs(qp.objective(zn, b) - f) / max(1.0, abs(f)))
            for mat, vec, vals in (
                (qp.A, qp.b[b], cons.equalities),
                (qp.C, qp.d[b], cons.inequalities),
            ):
                ours = _stack_rows([v.values for v in vals], 0)
                if ours.size:
                    diff = np.abs(mat @ zn - vec - ours).max()
                    worst = max(worst, float(diff / max(1.0, np.abs(ours).max())))
        worst = max(worst, _check_bounds(qp, problem, x0, y, b, gen))
    return worst


def _check_bounds(qp: ExportedQP, problem: Problem, x0, y, b: int, gen) -> float:
    """``inf`` where the bounds are not our inequalities at (up to 64 per side) bounded
    coordinates: moved to 1e-3 inside its bound (the rest strictly inside) a point must
    satisfy ours, moved 1e-3 beyond it must violate ours."""
    lb, ub = qp.lb[b], qp.ub[b]
    both = np.isfinite(lb) & np.isfinite(ub)
    u = torch.rand(lb.size, generator=gen, dtype=torch.float64).numpy()
    z = np.where(both, lb + (ub - lb) * (0.1 + 0.8 * u), 0.0)
    z = np.where(np.isfinite(lb) & ~both, lb + u, z)
    z = np.where(np.isfinite(ub) & ~both, ub - u, z)
    if qp.d_rest.size and np.any(qp.C_rest @ z > qp.d_rest[b]):
        return 0.0  # this point is no test of the bounds
    points, want = [z], [False]
    for bound, sign in ((ub, 1.0), (lb, -1.0)):
        idx = np.flatnonzero(np.isfinite(bound))
        for j in idx[:: max(1, idx.size // 64)]:
            for step, violated in ((-1e-3, False), (1e-3, True)):
                zz = z.copy()
                zz[j] = bound[j] + sign * step
                points.append(zz)
                want.append(violated)
    x = torch.stack([qp.trajectory(p, x0[b]) for p in points])
    with torch.no_grad():
        cons = problem.evaluate_constraints(x, y[b : b + 1].expand(len(points), -1), jacobian=False)
    vals = [v.values.flatten(1) for v in cons.inequalities]
    got = (torch.cat(vals, dim=1).amax(dim=1) > 0).tolist() if vals else [False] * len(points)
    return 0.0 if got == want else math.inf


# ------------------------------------------------------------------------------------------
# the peers: setup(qp, scene) -> handle; resolve(handle, qp, scene) -> z (setup reused)
# ------------------------------------------------------------------------------------------


def _import(name: str):
    try:
        return __import__(name)
    except ImportError as err:
        raise MissingDependencyError(
            f"the convex bench needs {name}; install it with: pip install 'torchikkt[bench]'"
        ) from err


class _Peer:
    name = ""
    settings = ""

    def setup_solve(self, qp: ExportedQP, scene: int) -> tuple[Any, np.ndarray, dict]:
        raise NotImplementedError

    def resolve(self, handle: Any, qp: ExportedQP, scene: int) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


class _Piqp(_Peer):
    name, settings = "piqp", "sparse, bounds as x_l/x_u, eps_abs = eps_rel = 1e-9"

    def setup_solve(self, qp, scene):
        piqp = _import("piqp")
        s = piqp.SparseSolver()
        s.settings.eps_abs = s.settings.eps_rel = 1e-9
        s.setup(
            qp.H, qp.g[scene], qp.A, qp.b[scene], qp.C_rest, None, qp.d_rest[scene],
            qp.lb[scene], qp.ub[scene],
        )  # fmt: skip
        status = s.solve()
        return s, np.array(s.result.x), self._info(s, status)

    def resolve(self, s, qp, scene):
        s.update(
            c=qp.g[scene], b=qp.b[scene], h_u=qp.d_rest[scene], x_l=qp.lb[scene], x_u=qp.ub[scene]
        )
        status = s.solve()
        return np.array(s.result.x), self._info(s, status)

    @staticmethod
    def _info(s, status):
        return {"status": str(status).split(".")[-1], "iterations": int(s.result.info.iter)}


class _Osqp(_Peer):
    name, settings = "osqp", "eps_abs = eps_rel = 1e-8, polish"

    def setup_solve(self, qp, scene):
        osqp = _import("osqp")
        s = osqp.OSQP()
        mat = sp.vstack([qp.A, qp.C], format="csc")
        me = qp.A.shape[0]
        lo = np.concatenate([qp.b[scene], np.full(qp.C.shape[0], -np.inf)])
        hi = np.concatenate([qp.b[scene], qp.d[scene]])
        s.setup(
            sp.triu(qp.H, format="csc"), qp.g[scene], mat, lo, hi,
            eps_abs=1e-8, eps_rel=1e-8, polish=True, verbose=False,
        )  # fmt: skip
        res = s.solve(raise_error=False)
        s._me = me  # type: ignore[attr-defined]
        return s, np.array(res.x), self._info(res)

    def resolve(self, s, qp, scene):
        lo = np.concatenate([qp.b[scene], np.full(qp.C.shape[0], -np.inf)])
        hi = np.concatenate([qp.b[scene], qp.d[scene]])
        s.update(q=qp.g[scene], l=lo, u=hi)
        res = s.solve(raise_error=False)
        return np.array(res.x), self._info(res)

    @staticmethod
    def _info(res):
        return {"status": str(res.info.status), "iterations": int(res.info.iter)}


class _Proxsuite(_Peer):
    name, settings = "proxsuite", "sparse, eps_abs = 1e-9"

    def setup_solve(self, qp, scene):
        prox = _import("proxsuite")
        big_n, me, mi = qp.H.shape[0], qp.A.shape[0], qp.C.shape[0]
        s = prox.proxqp.sparse.QP(big_n, me, mi)
        s.settings.eps_abs = 1e-9
        s.settings.eps_rel = 0.0
        s.settings.verbose = False
        s.init(qp.H, qp.g[scene], qp.A, qp.b[scene], qp.C, np.full(mi, -1e20), qp.d[scene])
        s.solve()
        return s, np.array(s.results.x), self._info(s)

    def resolve(self, s, qp, scene):
        s.update(g=qp.g[scene], b=qp.b[scene], u=qp.d[scene])
        s.solve()
        return np.array(s.results.x), self._info(s)

    @staticmethod
    def _info(s):
        return {
            "status": str(s.results.info.status).split(".")[-1],
            "iterations": int(s.results.info.iter),
        }


class _Clarabel(_Peer):
    name, settings = "clarabel", "tol_gap_abs = tol_gap_rel = tol_feas = 1e-9"

    def setup_solve(self, qp, scene):
        clarabel = _import("clarabel")
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-9
        mat = sp.vstack([qp.A, qp.C], format="csc")
        cones = [clarabel.ZeroConeT(qp.A.shape[0]), clarabel.NonnegativeConeT(qp.C.shape[0])]
        s = clarabel.DefaultSolver(
            sp.triu(qp.H, format="csc"), qp.g[scene], mat,
            np.concatenate([qp.b[scene], qp.d[scene]]), cones, st,
        )  # fmt: skip
        sol = s.solve()
        return s, np.array(sol.x), self._info(sol)

    def resolve(self, s, qp, scene):
        s.update(q=qp.g[scene], b=np.concatenate([qp.b[scene], qp.d[scene]]))
        sol = s.solve()
        return np.array(sol.x), self._info(sol)

    @staticmethod
    def _info(sol):
        return {"status": str(sol.status), "iterations": int(sol.iterations)}


class _Hpipm(_Peer):
    """HPIPM through CasADi's ``qpsol``, on the stage-wise layout (:mod:`.ocp`)."""

    name, settings = "hpipm", "CasADi qpsol, OCP layout, mode balance, residuals 1e-8"

    def __init__(self, cost: SquaredFeatureCost, problem: Problem, p: int) -> None:
        from .ocp import HpipmReference

        self.ref = HpipmReference(cost, problem, scene_dim=p)
        self.build_seconds = self.ref.build_seconds

    def setup_solve(self, qp, scene):
        raise NotImplementedError  # timed apart: the CasADi build is once per problem

    def solve(self, x0, y):
        return self.ref.solve(x0, y)


PEERS: tuple[str, ...] = ("piqp", "osqp", "proxsuite", "clarabel", "hpipm")
"""The QP peers of :func:`bench_convex`."""

_SOLVERS: dict[str, type[_Peer]] = {
    "piqp": _Piqp,
    "osqp": _Osqp,
    "proxsuite": _Proxsuite,
    "clarabel": _Clarabel,
}

CONVEX_KEYS = (
    "problem",
    "T",
    "n",
    "peer",
    "settings",
    "fresh_s",
    "reuse_s",
    "ours_plan_s",
    "ours_prepared_s",
    "ours_cold_s",
    "objective_rel_diff",
    "violation",
    "iterations",
    "status",
    "fresh_median_s",
    "reuse_median_s",
    "ours_plan_median_s",
    "ours_prepared_median_s",
    "ours_cold_median_s",
    "fresh_calls",
    "reuse_calls",
)
"""The keys of every row of :func:`bench_convex`: ``*_s`` the fastest timed call,
``*_median_s`` the median, ``fresh_calls`` / ``reuse_calls`` how many calls were timed
(:func:`~torchikkt.bench.timing.timed`)."""


def _figure(row: dict[str, Any], key: str, t: Timing, calls: bool = True) -> None:
    """``key_s`` the fastest, ``key_median_s`` the median (and ``key_calls``) of ``t``."""
    row[f"{key}_s"], row[f"{key}_median_s"] = t.fastest, t.median
    if calls:
        row[f"{key}_calls"] = t.calls


def _ordered(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with :data:`CONVEX_KEYS` first, in their order."""
    return {k: row[k] for k in CONVEX_KEYS if k in row} | row


def _convex_rows(
    horizon: int,
    n: int,
    peers: Sequence[str],
    time_it: Callable[[Callable[[], Any]], Timing],
    progress: Callable[[dict[str, Any]], None] | None,
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    cost, problem, x0, y = arm_problem(horizon, n, batch=2)
    qp = export_qp(cost, problem, x0, y)
    err = check_export(qp, cost, problem, x0, y, points=2)
    if not err <= 1e-12:
        raise ConfigError(f"the exported QP differs from ours by {err:.3g} at T={horizon}")
    plan(cost, problem, x0[:1], y[:1])  # warm-up (lazy imports)
    fresh = time_it(lambda: plan(cost, problem, x0[:1], y[:1]))
    cold = time_it(lambda: Planner(cost, problem).solve(x0[:1], y[:1]))
    planner = Planner(cost, problem)
    planner.solve(x0[:1], y[:1])
    prepared = time_it(lambda: planner.solve(x0[1:], y[1:]))
    res = prepared.result
    with torch.no_grad():
        f_ours = float(cost(res.x, y[1:]).detach())

    def measure(x: torch.Tensor) -> tuple[float, float]:
        with torch.no_grad():
            f = float(cost(x[None], y[1:]).detach())
            v = problem.evaluate_constraints(x[None], y[1:], jacobian=False)
        return (f - f_ours) / max(abs(f_ours), 1e-300), float(v.max_violation()[0])

    base: dict[str, Any] = {"problem": "arm7", "T": horizon, "n": horizon * n}
    for key, t in (("ours_plan", fresh), ("ours_prepared", prepared), ("ours_cold", cold)):
        _figure(base, key, t, calls=False)
    ours = {**base, "peer": "ours", "settings": "plan() fresh / Planner prepared"}
    _figure(ours, "fresh", fresh)
    _figure(ours, "reuse", prepared)
    ours.update(
        objective_rel_diff=0.0,
        violation=float(res.violation[0]),
        iterations=int(res.iterations[0]),
        status=res.status[0],
        export_error=err,
    )
    rows.append(_ordered(ours))
    if progress is not None:
        progress(rows[-1])
    for name in peers:
        row = {**base, "peer": name}
        if name == "hpipm":
            peer = _Hpipm(cost, problem, y.shape[1])
            peer.solve(x0[0], y[0])
            t = time_it(partial(peer.solve, x0[1], y[1]))
            sol = t.result
            rel, viol = measure(sol["x"])
            _figure(row, "fresh", t)
            _figure(row, "reuse", t)
            row.update(
                settings=peer.settings,
                build_s=peer.build_seconds,
                iterations=sol["iterations"],
                status=sol["status"],
            )
        else:
            solver = _SOLVERS[name]()
            setup = time_it(partial(solver.setup_solve, qp, 0))
            reuse = time_it(partial(solver.resolve, setup.result[0], qp, 1))
            z, info = reuse.result
            rel, viol = measure(qp.trajectory(z, x0[1]))
            _figure(row, "fresh", setup)
            _figure(row, "reuse", reuse)
            row.update(settings=solver.settings, **info)
        row.update(objective_rel_diff=rel, violation=viol)
        rows.append(_ordered(row))
        if progress is not None:
            progress(rows[-1])
    return rows


HORIZONS = (50, 200, 1000)
"""Default ``T`` of :func:`bench_convex` (one table row per peer at each)."""


def bench_convex(
    horizons: Sequence[int] = HORIZONS,
    *,
    n: int = 7,
    peers: Sequence[str] = PEERS,
    repeats: int = 3,
    min_seconds: float = MIN_SECONDS,
    threads: int | None = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Time the convex arm problem: ours against the QP solvers.

    For each ``T``, :func:`~torchikkt.tasks.arm_problem` with 2 scenes: a
    :func:`~torchikkt.plan.plan` of scene 0 called again (``ours_plan_s``: it reuses the
    planner of the call before, as every repeated ``plan()`` on the same objects does), a
    new :class:`Planner`'s first solve of scene 0 (``ours_cold_s``: everything prepared in
    the call, what ``plan()`` cost before it reused planners) and a :class:`Planner`
    prepared on scene 0 solving scene 1 (``ours_prepared_s``); each peer's setup + solve of
    scene 0 (``fresh_s``) and its solve of scene 1 with the setup reused, the vectors
    updated (``reuse_s``). HPIPM is built once through CasADi (``build_s``) and its solve
    call is both ``fresh_s`` and ``reuse_s``. Each figure is timed over at least
    ``repeats`` calls and ``min_seconds`` of timed total
    (:func:`~torchikkt.bench.timing.timed`; one call where it takes over
    :data:`~torchikkt.bench.timing.SLOW_S` seconds): ``*_s`` is the fastest call,
    ``*_median_s`` the median, the same for ours and the peers.

    Returns:
        One row per ``(T, peer)`` with :data:`CONVEX_KEYS`, plus a first row per ``T`` with
        ``peer = "ours"``; ``objective_rel_diff`` is the peer's ``(f - f_ours) / |f_ours|``
        on scene 1 (our cost at its point), ``violation`` our worst constraint violation at
        its point, ``export_error`` the largest relative difference of the exported QP at
        random points (:func:`check_export`).

    Raises:
        MissingDependencyError: a peer's package is not installed.
        ConfigError: an unknown peer, or an export that does not match (above 1e-12).
    """
    unknown = sorted(set(peers) - set(PEERS))
    if unknown:
        raise ConfigError(f"unknown QP peers {unknown}; known: {', '.join(PEERS)}")
    time_it = partial(timed, min_calls=repeats, min_seconds=min_seconds)
    rows: list[dict[str, Any]] = []
    with torch_threads(threads):
        for horizon in horizons:
            rows += _convex_rows(horizon, n, peers, time_it, progress)
    return rows

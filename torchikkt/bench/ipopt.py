"""The CasADi + IPOPT reference planner: the same problem, built symbolically.

:class:`IpoptReference` translates a :class:`~torchikkt.costs.SquaredFeatureCost` and a
:class:`~torchikkt.problem.Problem` into a CasADi ``SX`` nonlinear program over
``z = vec(x_{1:T})`` with parameters ``p = (x_0, y)``, and builds one IPOPT solver for it
(exact Hessian, MUMPS, ``tol = 1e-10``, one thread). The solver is built once; scenes
are solved one after another by changing ``p``, as a CasADi user would.

Every term is translated from its definition, not from torch: each built-in
:class:`~torchikkt.problem.Term` class has a translator here (:data:`TRANSLATORS`), and
robot frames are built from the chain data :class:`~torchikkt.robot.Robot` parses
(:meth:`~torchikkt.robot.Robot.path_factors`), so the reference shares the URDF, not the
code. A term type without a translator (a user's :class:`~torchikkt.problem.Function`, or a
subclass that overrides ``window``) raises :class:`~torchikkt.errors.ConfigError`.

CasADi is an optional dependency: ``pip install 'torchikkt[bench]'``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, MissingDependencyError
from ..problem.problem import Problem
from ..problem.terms import (
    Acceleration,
    Linear,
    StateTarget,
    Term,
    Velocity,
    resolve_times,
)
from ..robot.constraints import (
    JointLimits,
    MovementDirection,
    PointContact,
    PointOnPlane,
    SphereCollision,
)
from ..robot.features import AxisAlignment, Position, RelativeOrientation
from ..robot.objects import (
    FixedFrame,
    Frame,
    Hinge,
    LinkFrame,
    ObjectFrame,
    ObjectModel,
    PlanarBody,
    SceneFrame,
    SceneSlice,
    Slide,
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


# ------------------------------------------------------------------------------------------
# frames
# ------------------------------------------------------------------------------------------


class _Ctx:
    """Symbols of one window: ``xw`` (list of ``k+1`` states), ``y``, step ``t``."""

    def __init__(self, ca, xw: list, y, t: int) -> None:
        self.ca, self.xw, self.y, self.t = ca, xw, y, t
        self._fk: dict[tuple, Any] = {}

    def dm(self, a) -> Any:
        arr = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        return self.ca.DM(np.asarray(arr, dtype=np.float64))

    def pick(self, v, idx) -> Any:
        return self.ca.vertcat(*[v[int(i)] for i in idx])

    def take(self, s: SceneSlice) -> Any:
        return self.y[s.start : s.stop]

    def link_pose(self, frame: LinkFrame, x) -> Any:
        key = (id(frame.robot), tuple(frame.indices), frame.link, id(x))
        if key not in self._fk:
            q = self.pick(x, frame.indices)
            pose = self.ca.DM.eye(4)
            for fac in frame.robot.path_factors(frame.link):
                theta = fac.offset if fac.joint is None else fac.mult * q[fac.joint] + fac.offset
                g = (
                    self.dm(fac.static)
                    + self.ca.sin(theta) * self.dm(fac.basis[0])
                    + self.ca.cos(theta) * self.dm(fac.basis[1])
                )
                if fac.kind == "prismatic":
                    g = g + theta * self.dm(fac.basis[2])
                pose = self.ca.mtimes(pose, g)
            self._fk[key] = pose
        return self._fk[key]

    def object_pose(self, obj: ObjectModel, dofs) -> Any:
        ca = self.ca
        base = self.dm(obj.frame)
        if obj.base_offset is not None:
            shift = ca.vertcat(self.take(obj.base_offset), 0.0)
            base = base + ca.horzcat(ca.DM.zeros(4, 3), shift)
        if isinstance(obj, PlanarBody):
            c, s = ca.cos(dofs[2]), ca.sin(dofs[2])
            local = ca.vertcat(
                ca.horzcat(c, -s, 0.0, dofs[0]),
                ca.horzcat(s, c, 0.0, dofs[1]),
                ca.horzcat(0.0, 0.0, 1.0, obj.height),
                ca.horzcat(0.0, 0.0, 0.0, 1.0),
            )
        elif isinstance(obj, Hinge):
            a = self.dm(obj.axis)
            k = ca.skew(a)
            rot = ca.DM.eye(3) + ca.sin(dofs[0]) * k + (1.0 - ca.cos(dofs[0])) * ca.mtimes(k, k)
            local = ca.vertcat(ca.horzcat(rot, ca.DM.zeros(3, 1)), ca.DM([[0, 0, 0, 1]]))
        elif isinstance(obj, Slide):
            pos = (dofs[0] + obj.offset) * self.dm(obj.axis)
            local = ca.vertcat(ca.horzcat(ca.DM.eye(3), pos), ca.DM([[0, 0, 0, 1]]))
        else:
            raise ConfigError(
                f"the IPOPT reference has no CasADi form of object model "
                f"{type(obj).__name__!r}; supported: PlanarBody, Hinge, Slide"
            )
        return ca.mtimes(base, local)

    def pose(self, frame: Frame | None, x=None) -> Any:
        """World pose (4×4 SX) of a frame on state ``x`` (the window's newest by default)."""
        x = self.xw[0] if x is None else x
        if frame is None:
            return self.ca.DM.eye(4)
        if isinstance(frame, LinkFrame):
            return self.link_pose(frame, x)
        if isinstance(frame, FixedFrame):
            return self.dm(frame.matrix)
        if isinstance(frame, SceneFrame):
            return self.object_pose(frame.obj, self.take(frame.dofs))
        if isinstance(frame, ObjectFrame):
            return self.object_pose(frame.obj, x[frame.start : frame.start + frame.obj.dof])
        raise ConfigError(
            f"the IPOPT reference has no CasADi form of frame type {type(frame).__name__!r}"
        )

    def target(self, value) -> Any:
        if isinstance(value, SceneSlice):
            return self.take(value)
        return self.dm(value)


def _point(ctx: _Ctx, pose, local) -> Any:
    return ctx.ca.mtimes(pose[:3, :3], ctx.dm(local)) + pose[:3, 3]


def _express(ctx: _Ctx, pose, p) -> Any:
    return ctx.ca.mtimes(pose[:3, :3].T, p - pose[:3, 3])


def _select(ctx: _Ctx, v, indices) -> Any:
    return v if indices is None else ctx.pick(v, indices)


# ------------------------------------------------------------------------------------------
# term translators: f(term, ctx) -> SX column (m,)
# ------------------------------------------------------------------------------------------


def _velocity(term: Velocity, ctx: _Ctx):
    return _select(ctx, ctx.xw[1] - ctx.xw[0], term.indices)


def _acceleration(term: Acceleration, ctx: _Ctx):
    return _select(ctx, ctx.xw[2] - 2.0 * ctx.xw[1] + ctx.xw[0], term.indices)


def _state_target(term: StateTarget, ctx: _Ctx):
    goal = ctx.y[term.y_slice[0] : term.y_slice[1]] if term.y_slice else ctx.dm(term.target)
    return term.scale * (_select(ctx, ctx.xw[0], term.indices) - goal)


def _linear(term: Linear, ctx: _Ctx):
    return ctx.ca.mtimes(ctx.dm(term.C), ctx.ca.vertcat(*ctx.xw)) + ctx.dm(term.c)


def _position(term: Position, ctx: _Ctx):
    p = _point(ctx, ctx.pose(term.body), term.point)
    if term.relative_to is not None:
        p = _express(ctx, ctx.pose(term.relative_to), p)
    if term.coords is not None:
        p = ctx.pick(p, term.coords)
    if term.target is not None:
        p = p - ctx.target(term.target)
    return p


def _axis_alignment(term: AxisAlignment, ctx: _Ctx):
    a = ctx.ca.mtimes(ctx.pose(term.body)[:3, :3], ctx.dm(term.axis))
    d = ctx.target(term.direction)
    if term.reference is not None:
        d = ctx.ca.mtimes(ctx.pose(term.reference)[:3, :3], d)
    if term.mode == "dot":
        return ctx.ca.dot(a, d) - 1.0
    return ctx.ca.cross(a, d)


def _relative_orientation(term: RelativeOrientation, ctx: _Ctx):
    rot = ctx.pose(term.body)[:3, :3]
    if term.reference is not None:
        rot = ctx.ca.mtimes(ctx.pose(term.reference)[:3, :3].T, rot)
    diff = rot - ctx.dm(term.goal)
    return ctx.ca.reshape(diff.T, 9, 1)  # row-major, as torch's reshape(9)


def _point_contact(term: PointContact, ctx: _Ctx):
    fa, fb = term.frames
    d = _point(ctx, ctx.pose(fa), term.point_a) - _point(ctx, ctx.pose(fb), term.point_b)
    return d if term.coords is None else ctx.pick(d, term.coords)


def _point_on_plane(term: PointOnPlane, ctx: _Ctx):
    fb, fp = term.frames
    p = _express(ctx, ctx.pose(fp), _point(ctx, ctx.pose(fb), term.point))
    dist = ctx.ca.dot(ctx.dm(term.normal), p - ctx.dm(term.plane_point)) - term.offset
    return term.sign * dist


def _joint_limits(term: JointLimits, ctx: _Ctx):
    q = ctx.pick(ctx.xw[0], term.indices)
    return ctx.ca.vertcat(q - ctx.dm(term.upper), ctx.dm(term.lower) - q)


def _movement_direction(term: MovementDirection, ctx: _Ctx):
    ca = ctx.ca
    nrm = ctx.dm(term.normal)
    if term.frame is not None:
        nrm = ca.mtimes(ctx.pose(term.frame, ctx.xw[0])[:3, :3], nrm)
    k = len(term.indices)
    n = nrm[:k]
    move = ctx.pick(ctx.xw[1], term.indices) - ctx.pick(ctx.xw[0], term.indices)
    push = ca.dot(n, move)
    if term.lateral is None:
        return -push
    side = ca.dot(ca.vertcat(-n[1], n[0]), move)
    return ca.vertcat(-push, side - term.lateral * push, -side - term.lateral * push)


def _sphere_collision(term: SphereCollision, ctx: _Ctx):
    ca = ctx.ca
    centers, radii = [], []
    for s in term.spheres + term.obstacles:
        if s.scene is not None:
            centers.append(ctx.y[s.scene : s.scene + 3])
            radii.append(ctx.y[s.scene + 3])
        elif s.frame is not None:
            centers.append(_point(ctx, ctx.pose(s.frame), s._c))
            radii.append(s.radius)
        else:
            centers.append(ctx.dm(s._c))
            radii.append(s.radius)
    k = len(term.spheres)
    out = []
    for i in range(k):
        for j in range(k, len(centers)):
            diff = centers[i] - centers[j]
            dist = ca.sqrt(ca.dot(diff, diff) + term.eps**2)
            out.append(radii[i] + radii[j] + term.margin - dist)
    return ca.vertcat(*out)


TRANSLATORS: dict[type, Callable[[Any, _Ctx], Any]] = {
    Velocity: _velocity,
    Acceleration: _acceleration,
    StateTarget: _state_target,
    Linear: _linear,
    Position: _position,
    AxisAlignment: _axis_alignment,
    RelativeOrientation: _relative_orientation,
    PointContact: _point_contact,
    PointOnPlane: _point_on_plane,
    JointLimits: _joint_limits,
    MovementDirection: _movement_direction,
    SphereCollision: _sphere_collision,
}
"""CasADi translation of each built-in term type (subclasses that keep ``window`` use it)."""


def _translator(term: Term) -> Callable[[Any, _Ctx], Any]:
    for cls in type(term).__mro__:
        fn = TRANSLATORS.get(cls)
        if fn is not None:
            if term.window_owner is not getattr(cls, "window_owner", None):
                break  # a subclass with its own window function: its math is unknown here
            return fn
    raise ConfigError(
        f"term {term.name!r} ({type(term).__name__}) has no CasADi translation; the IPOPT "
        f"reference supports {sorted(c.__name__ for c in TRANSLATORS)}"
    )


# ------------------------------------------------------------------------------------------
# the NLP
# ------------------------------------------------------------------------------------------


def term_rows(ca, term: Term, horizon: int, state: Callable[[int, int], Any], y) -> dict:
    """Step ``t`` -> the CasADi rows of ``term`` at ``t``.

    ``state(i, t)`` is the symbol of ``x_i`` as seen from step ``t`` (the window is
    ``(x_{t-k}, …, x_t)``, clamped at ``x_0`` as in torch).
    """
    fn = _translator(term)
    out = {}
    for t in resolve_times(term.times, horizon).tolist():
        idx = [max(t - term.order + j, 0) for j in range(term.order + 1)]
        out[t] = fn(term, _Ctx(ca, [state(i, t) for i in idx], y, t))
    return out


def bound_rows(term: Term, n: int) -> list[tuple[int, float, float] | None] | None:
    """Which rows of an inequality term are a bound on one coordinate of ``x_t``.

    ``None`` where the term is no box (its rows stay general inequalities); else one entry
    per row: ``(coordinate, lower, upper)`` (one of them infinite) or ``None`` for a row
    that stays an inequality. :class:`~torchikkt.robot.JointLimits` rows are all bounds;
    a :class:`~torchikkt.problem.Linear` term of order 0 contributes each row with one
    nonzero entry (``a x_j + c ≤ 0``).
    """
    try:
        fn = _translator(term)
    except ConfigError:
        return None
    if fn is _joint_limits:
        jl: Any = term
        upper = [(j, -np.inf, float(u)) for j, u in zip(jl.indices, jl.upper.tolist())]
        lower = [(j, float(lo), np.inf) for j, lo in zip(jl.indices, jl.lower.tolist())]
        return [*upper, *lower]
    if fn is _linear and term.order == 0:
        lin: Any = term
        c_mat, c_vec = lin.C.detach().cpu().numpy(), lin.c.detach().cpu().numpy()
        out: list[tuple[int, float, float] | None] = []
        for row, c in zip(c_mat, c_vec):
            nz = np.flatnonzero(row)
            if nz.size != 1:
                out.append(None)
                continue
            j, a = int(nz[0]), float(row[nz[0]])
            out.append((j, -np.inf, -c / a) if a > 0 else (j, -c / a, np.inf))
        return out
    return None


def split_bounds(
    ca, problem: Problem, rows_of: Callable[[Term], dict]
) -> tuple[np.ndarray, np.ndarray, dict[int, list]]:
    """Box rows of the inequalities as bounds on ``x_{1:T}``, the other rows by step.

    Returns:
        ``lower (T, n)``, ``upper (T, n)`` and step -> list of the remaining inequality
        rows at that step (CasADi columns, in term order).
    """
    horizon, n = problem.horizon, problem.state_dim
    lower, upper = np.full((horizon, n), -np.inf), np.full((horizon, n), np.inf)
    kept: dict[int, list] = {t: [] for t in range(1, horizon + 1)}
    for term in problem.inequalities:
        boxes = bound_rows(term, n)
        for t, val in rows_of(term).items():
            if boxes is None:
                kept[t].append(val)
                continue
            rest = [r for r, box in enumerate(boxes) if box is None]
            for box in boxes:
                if box is not None:
                    j, lo, hi = box
                    lower[t - 1, j] = max(lower[t - 1, j], lo)
                    upper[t - 1, j] = min(upper[t - 1, j], hi)
            if rest:
                kept[t].append(ca.vertcat(*[val[r] for r in rest]))
    return lower, upper, kept


def squared_objective(ca, cost: SquaredFeatureCost, rows_of: Callable[[Term], dict]) -> Any:
    """``Σ_i Σ_t w_{i,t} ‖φ_i(x̃_t)‖²`` as CasADi (the cost's current weights)."""
    if not isinstance(cost, SquaredFeatureCost):
        raise ConfigError(
            f"the CasADi references need a SquaredFeatureCost, got {type(cost).__name__}"
        )
    with torch.no_grad():
        weights = [w.detach().cpu().numpy() for w in cost.feature_weights()]
    f = ca.SX(0.0)
    for term, w in zip(cost.features, weights):
        if w.ndim != 1:
            raise ConfigError(
                f"{term.name}: the CasADi references need one weight per step, got shape {w.shape}"
            )
        for val, wr in zip(rows_of(term).values(), w):
            f = f + float(wr) * ca.sumsqr(val)
    return f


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
        x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(-1)
        yv = torch.zeros(0) if y is None else torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        if x0.numel() != self.n or yv.numel() != self.scene_dim:
            raise ConfigError(
                f"expected x0 with {self.n} and y with {self.scene_dim} entries, got "
                f"{x0.numel()} and {yv.numel()}"
            )
        return np.concatenate([x0.cpu().numpy(), yv.cpu().numpy()])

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
        start = time.perf_counter()
        sol = self.solver(x0=z0, p=par, lbg=self.lbg, ubg=self.ubg, lbx=self.lbx, ubx=self.ubx)
        seconds = time.perf_counter() - start
        stats = self.solver.stats()
        z = np.asarray(sol["x"]).reshape(self.horizon, self.n)
        x = torch.cat([x0t, torch.as_tensor(z)], dim=0)
        return {
            "x": x,
            "objective": float(sol["f"]),
            "seconds": seconds,
            "iterations": int(stats.get("iter_count", -1)),
            "success": bool(stats.get("success", False)),
            "status": str(stats.get("return_status", "")),
        }

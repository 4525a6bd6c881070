"""Paper Sec. 6.1 (Fig. 3-5): IOC on a 2-D point-mass problem with a contact constraint.

A point moves from a start to a goal in ``T = 5`` steps (``x_{0:5} ∈ R^{12}``). At steps 3 and
4 it must touch a line (equality constraints ``n·(x_t - a) = 0``) and while in contact it moves
1 unit down (``x_4[1] - x_3[1] = -1``). The scene ``y`` holds the start, the goal and the line.
Four methods learn a cost from 4 training scenes and plan the 8 test scenes with it:

* **IKKT (feature)**: transition features (velocity and acceleration, one weight each) and
  linear features around 4 points of the scene (start, goal and the two ends of the contact
  segment; one weight per step), the contact as equality constraints; the exact QP fit.
* **IKKT (rich features)** (beyond the paper): the same plus attractors around each scene
  point, offset in the world frame and in the line's frame (:func:`rich_features`), whose
  non-negative combinations express any attractor in the anchors' convex hull; the spacing is
  chosen by leave-one-demo-out cross-validation on the training demos (:func:`fit_rich_cost`).
* **IKKT (kernel)**: the nonparametric cost of Sec. 4 (:mod:`torchikkt.costs.kernel`), an RBF
  kernel per step on the state augmented with ``y``, width by leave-one-out cross-validation.
* **CIOC** (:func:`torchikkt.baselines.fit_cioc`): the same features plus the contact as cost
  features (CIOC has no constraints), planned without constraints.

Reference motions. The paper does not say how its 12 motions were made; here they are
*planned* with a hidden teacher cost (acceleration, velocity, the goal at the last step and an
attractor at step 2) under the contact constraints, in two settings (:func:`teacher`):
``"in-span"``, where the step-2 attractor is the top of the line, so the teacher is expressible
by the learners' features, and ``"mismatch"``, where it sits beside and above the top, which no
non-negative combination of the learners' points expresses (so no method can fit the demos
exactly, as in the paper, where the training errors are not zero).

Metrics (the paper's Fig. 4): *error* is the sum of absolute differences between the planned
and the reference motion, summed over all steps, coordinates and scenes of the split; the
*constraint violation* is the distance to the line at the contact steps (the largest over the
split's scenes and the two steps).
"""

from __future__ import annotations

import time
import warnings

import torch

from ..costs import SquaredFeatureCost
from ..errors import ConfigError, PlanNotConvergedError
from ..kkt import FlatCostWarning, PoorFitWarning, RankDeficientWarning, fit_linear
from ..plan import plan
from ..problem import Acceleration, Linear, Problem, StateTarget, Term, Velocity
from .common import new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment

__all__ = [
    "CONTACT_STEPS",
    "LineDistance",
    "HORIZON",
    "RICH_SPACINGS",
    "Anchor",
    "fit_rich_cost",
    "rich_features",
    "PAPER",
    "contact_terms",
    "evaluate",
    "learner_features",
    "make_scenes",
    "reference_motions",
    "run",
]

HORIZON = 5
"""``T``: the trajectory has 6 states ``x_0 … x_5``."""

CONTACT_STEPS = (3, 4)
"""Steps in contact with the line."""

PAPER = {
    "IKKT (feature)": (0.027475, 0.46944, 1.1102e-15, 1.6653e-15),
    "IKKT (kernel)": (0.94625, 66.065, 4.4409e-16, 8.2469e-16),
    "CIOC": (0.014732, 0.64592, 0.00058039, 0.001128),
}
"""The paper's Fig. 4: error train / test, violation train / test."""

# y = [start (2), goal (2), line top a (2), line point b one unit lower (2), line normal (2)]
_START, _GOAL, _TOP, _BOTTOM, _NORMAL = (0, 2), (2, 4), (4, 6), (6, 8), (8, 10)
SCENE_DIM = 10
_PLAN = {"warn": False, "tol_stationarity": 1e-12, "tol_violation": 1e-13}


def make_scenes(count: int = 12, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random scenes: a start on the left, a goal on the right, a tilted line between.

    Args:
        count: number of scenes.
        seed: random seed.

    Returns:
        ``x0 (count, 2)`` (the start) and ``y (count, 10)``: start, goal, the top ``a`` of the
        contact segment, its bottom ``b`` (one unit lower, on the line) and the line's unit
        normal.
    """
    gen = torch.Generator().manual_seed(seed)

    def u(lo, hi, size=()):
        return lo + (hi - lo) * torch.rand(size or (count,), generator=gen, dtype=torch.float64)

    start = torch.stack([u(-2.4, -1.6), u(0.0, 1.0)], 1)
    goal = torch.stack([u(1.6, 2.4), u(-1.5, -0.5)], 1)
    top = torch.stack([u(-0.3, 0.3), u(0.2, 0.8)], 1)
    angle = u(-0.3, 0.3)  # tilt of the line from the vertical
    bottom = top + torch.stack([torch.tan(angle), -torch.ones_like(angle)], 1)
    normal = torch.stack([torch.cos(angle), torch.sin(angle)], 1)
    y = torch.cat([start, goal, top, bottom, normal], 1)
    return start.clone(), y


class LineDistance(Term):
    """Signed distance ``n·(x_t - a)`` of the point to the scene's line (order 0, one entry)."""

    def __init__(self, name: str = "on_line", times=CONTACT_STEPS) -> None:
        super().__init__(name, order=0, dim=1, times=list(times))

    def window(self, xw, y, t):
        a, nrm = y[_TOP[0] : _TOP[1]], y[_NORMAL[0] : _NORMAL[1]]
        return (nrm * (xw[0] - a)).sum(-1, keepdim=True)


def contact_terms() -> list:
    """The contact: on the line at steps 3 and 4, and 1 unit down from step 3 to 4.

    Returns:
        ``[on_line, move_down]`` terms (equality constraints for IKKT, features for CIOC).
    """
    on_line = LineDistance("on_line")
    # x_4[1] - x_3[1] + 1 on the window (x_3, x_4) flattened as (x3_0, x3_1, x4_0, x4_1)
    move = Linear("move_down", [[0.0, -1.0, 0.0, 1.0]], [1.0], order=1, times=[CONTACT_STEPS[1]])
    return [on_line, move]


def learner_features() -> list:
    """Transition features and linear features around 4 scene points (both methods)."""
    return [
        Velocity("velocity"),
        Acceleration("acceleration", from_rest=True),
        StateTarget("near_start", target=_START, times="all"),
        StateTarget("near_goal", target=_GOAL, times="all"),
        StateTarget("near_top", target=_TOP, times="all"),
        StateTarget("near_bottom", target=_BOTTOM, times="all"),
    ]


_LEARNER_MAPS = {"velocity": "shared", "acceleration": "shared"}


class Anchor(Term):
    """An attractor ``x_t - (p + o)`` at a scene point ``p`` plus a fixed offset ``o``.

    The offset is given in the world frame or in the line's frame (``o = a n + b u`` with the
    line's unit normal ``n`` and its tangent ``u = (-n_y, n_x)``). Why offsets help: a
    non-negative combination ``Σ_k w_k ‖x - p_k‖²`` equals ``W ‖x - p̄‖²`` plus a constant,
    with ``p̄ = Σ_k w_k p_k / W``, so anchors around a scene point make every attractor in
    their convex hull (in both frames at once) expressible.
    """

    affine = True  # the offset depends on the scene only, the Jacobian is the identity

    def __init__(self, name: str, point: tuple[int, int], offset, frame: str = "world") -> None:
        super().__init__(name, order=0, dim=2, times="all")
        if frame not in ("world", "line"):
            raise ValueError(f"frame must be 'world' or 'line', got {frame!r}")
        self.point = point
        self.offset = torch.as_tensor(offset, dtype=torch.float64)
        self.frame = frame

    def window(self, xw, y, t):
        p = y[self.point[0] : self.point[1]]
        off = self.offset.to(xw)
        if self.frame == "line":
            nrm = y[_NORMAL[0] : _NORMAL[1]]
            tangent = torch.stack([-nrm[1], nrm[0]])
            off = off[0] * nrm + off[1] * tangent
        return xw[0] - (p + off)


RICH_SPACINGS = (0.5, 1.0, 2.0)
"""Candidate anchor spacings of :func:`rich_features`, chosen by leave-one-demo-out
cross-validation on the training demos (:func:`fit_rich_cost`)."""


def rich_features(spacing: float = 1.0) -> list:
    """The learner features plus 8 anchors around each of the 4 scene points.

    Around the start, the goal, the line's top and its bottom: the point itself and the point
    moved by ``±spacing`` along the world axes and along the line's normal and tangent
    (:class:`Anchor`), one weight per step each; velocity and acceleration shared. 36
    attractors, 182 weights.
    """
    feats = learner_features()
    points = {"start": _START, "goal": _GOAL, "top": _TOP, "bottom": _BOTTOM}
    offsets = ((spacing, 0.0), (-spacing, 0.0), (0.0, spacing), (0.0, -spacing))
    for name, point in points.items():
        for frame in ("world", "line"):
            for k, off in enumerate(offsets):
                feats.append(Anchor(f"{name}_{frame}{k}", point, off, frame))
    return feats


def fit_rich_cost(
    x: torch.Tensor, y: torch.Tensor, spacings=RICH_SPACINGS
) -> tuple[SquaredFeatureCost, float, dict[float, float]]:
    """IKKT with :func:`rich_features`, the spacing chosen on the training demos only.

    Each spacing is scored by leave-one-demo-out: fit on the other training demos, plan the
    held-out scene from its start, sum the paper's error over the held-out demos; the best
    spacing is refit on all training demos.

    Returns:
        ``(cost, spacing, scores)``: the fitted cost, the chosen spacing and the
        cross-validation error per spacing (``inf`` where a fold's fit failed).
    """
    scores = {}
    for sp in spacings:
        total = 0.0
        for k in range(x.shape[0]):
            keep = [i for i in range(x.shape[0]) if i != k]
            cost = SquaredFeatureCost(rich_features(sp), HORIZON, _LEARNER_MAPS)
            prob = problem(features=cost.features)
            try:
                with warnings.catch_warnings():  # about cross-validation folds only
                    for kind in (RankDeficientWarning, FlatCostWarning, PoorFitWarning):
                        warnings.simplefilter("ignore", kind)
                    fit_linear(cost, prob, x[keep], y[keep], check_minima=False)
            except Exception:  # a failed fold disqualifies the spacing
                total = float("inf")
                break
            xs = _plan_quiet(cost, prob, x[[k], 0], y[[k]])
            total += evaluate(xs, x[[k]], y[[k]])[0]
        scores[sp] = total
    best = min(scores, key=lambda k: scores[k])
    cost = SquaredFeatureCost(rich_features(best), HORIZON, _LEARNER_MAPS)
    with warnings.catch_warnings():  # the rich features are redundant by design
        for kind in (RankDeficientWarning, FlatCostWarning, PoorFitWarning):
            warnings.simplefilter("ignore", kind)
        fit_linear(cost, problem(features=cost.features), x, y, check_minima=False)
    return cost, best, scores


class _Approach(Term):
    """The teacher's approach point beside the top of the line (hidden from the learners)."""

    def __init__(self, times=(2,)) -> None:
        super().__init__("t_approach", order=0, dim=2, times=list(times))

    def window(self, xw, y, t):
        a, nrm = y[_TOP[0] : _TOP[1]], y[_NORMAL[0] : _NORMAL[1]]
        lift = torch.zeros_like(a) + torch.tensor([0.0, 0.2], dtype=xw.dtype)
        return xw[0] - (a - 0.4 * nrm + lift)


SETTINGS = ("in-span", "mismatch")
"""Teachers of the reference motions: inside the learners' feature span, or outside it."""


def teacher(setting: str = "mismatch") -> SquaredFeatureCost:
    """The hidden cost that plans the reference motions.

    Args:
        setting: ``"in-span"``: acceleration, velocity, the goal at the last step and the top
            of the line at step 2 (all expressible by the learners' features, so exact
            recovery is possible); ``"mismatch"``: the same but the step-2 attractor sits
            0.4 beside and 0.2 above the line's top, which no non-negative combination of the
            learners' points expresses.

    Returns:
        The teacher cost.
    """
    if setting not in SETTINGS:
        raise ConfigError(f"setting must be one of {SETTINGS}, got {setting!r}")
    step2 = _Approach() if setting == "mismatch" else StateTarget("t_top", target=_TOP, times=[2])
    feats = [
        Acceleration("t_acceleration", from_rest=True),
        Velocity("t_velocity"),
        StateTarget("t_goal", target=_GOAL, times="final"),
        step2,
    ]
    cost = SquaredFeatureCost(feats, HORIZON, "shared")
    cost.set_parameter_vector(torch.tensor([1.0, 0.3, 30.0, 3.0], dtype=torch.float64))
    return cost


def problem(constrained: bool = True, features=None) -> Problem:
    """The planning problem (features are carried by the costs; constraints here)."""
    feats = learner_features() if features is None else features
    eq = contact_terms() if constrained else []
    return Problem(HORIZON, 2, feats, equalities=eq, scene_dim=SCENE_DIM)


def reference_motions(x0: torch.Tensor, y: torch.Tensor, setting: str = "mismatch") -> torch.Tensor:
    """Plan the reference motions with the hidden :func:`teacher` under the contact constraints."""
    res = plan(teacher(setting), problem(), x0, y, _PLAN)
    if not res.all_converged:
        raise PlanNotConvergedError(f"the reference motions did not converge: {res.status}")
    return res.x


def evaluate(x: torch.Tensor, ref: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    """The paper's metrics of planned motions against reference motions.

    Args:
        x: ``(B, 6, 2)`` planned motions.
        ref: ``(B, 6, 2)`` reference motions.
        y: ``(B, 10)`` scenes.

    Returns:
        ``(error, violation)``: the sum of ``|x - ref|`` over scenes, steps and coordinates,
        and the largest distance to the line at the contact steps.
    """
    err = float((x - ref).abs().sum())
    steps = list(CONTACT_STEPS)
    a, nrm = y[:, None, _TOP[0] : _TOP[1]], y[:, None, _NORMAL[0] : _NORMAL[1]]
    dist = ((x[:, steps] - a) * nrm).sum(-1).abs()
    return err, float(dist.max())


def _plan_quiet(cost, prob, init, y) -> torch.Tensor:
    return plan(cost, prob, init, y, _PLAN).x  # _PLAN has warn=False


def fit_feature_cost(x: torch.Tensor, y: torch.Tensor) -> SquaredFeatureCost:
    """IKKT with features: the exact QP fit of :func:`learner_features` under the contact."""
    cost = SquaredFeatureCost(learner_features(), HORIZON, _LEARNER_MAPS)
    fit_linear(cost, problem(), x, y)
    return cost


def fit_kernel_cost(
    x: torch.Tensor,
    y: torch.Tensor,
    widths: list[float],
    scene_width: float = 1.0,
    criterion: str = "trajectory",
):
    """IKKT with the RBF kernel (Sec. 4) on the state augmented with ``y``.

    The state width is chosen by leave-one-demo-out cross-validation among ``widths``.

    Returns:
        ``(cost, width)``.
    """
    from ..costs.kernel import KernelCost
    from ..kkt.kernel import cross_validate_width, fit_kernel

    prob = problem()
    search = cross_validate_width(
        prob, x, y, widths, criterion=criterion, scene_width=scene_width, plan_options=_PLAN
    )
    cost = KernelCost(x, y, search.best, scene_width=scene_width)
    fit_kernel(cost, prob)
    return cost, search.best


CIOC_WEIGHT_DECAY = 1e-6
"""CIOC's prior ``γ Σ w``: the contact features vanish on every demo, so without a prior their
CIOC weights grow without bound; ``γ`` sets how hard the contact is enforced (smaller: harder,
but the optimization gets ill-conditioned below about ``1e-8``)."""


def fit_cioc_cost(
    x: torch.Tensor, y: torch.Tensor, weight_decay: float = CIOC_WEIGHT_DECAY
) -> SquaredFeatureCost:
    """CIOC on the learner features plus the contact written as cost features."""
    from ..baselines.cioc import fit_cioc

    cost = SquaredFeatureCost(learner_features() + contact_terms(), HORIZON, _LEARNER_MAPS)
    fit_cioc(cost, x, y, weight_decay=weight_decay)
    return cost


@register_experiment(
    "point2d", "Sec. 6.1: 2-D point mass with a contact; IKKT (features, kernel) against CIOC"
)
def run(
    json_path: str | None = None, out_dir: str = "runs/reproduce/point2d", quick: bool = False
) -> list[dict]:
    """Run the Sec. 6.1 comparison, print the Fig. 4 table, write JSON rows and Fig. 5.

    Both teacher settings (:data:`SETTINGS`) are run on the same 12 scenes (4 train, 8 test).

    Args:
        json_path: where to write the rows (``None``: nowhere).
        out_dir: folder of the figures ``point2d_<setting>.png``.
        quick: fewer kernel widths, cross-validated by the held-out KKT residual instead of
            planning (for the test suite).

    Returns:
        One row per setting and method: ``setting``, ``method``, ``error_train``,
        ``error_test``, ``violation_train``, ``violation_test``, ``seconds`` (fit and plan),
        ``hyper`` (the kernel width or CIOC's prior ``γ``, :data:`CIOC_WEIGHT_DECAY`) and
        the paper's values.
    """
    with one_thread():
        return _run(json_path, out_dir, quick)


def _run(json_path, out_dir, quick) -> list[dict]:
    x0, y = make_scenes(12, seed=0)
    train, test = list(range(4)), list(range(4, 12))
    rows: list[dict] = []
    widths = [0.3, 1.0, 3.0] if quick else [0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0]
    for setting in SETTINGS:
        rows += _setting_rows(setting, x0, y, train, test, widths, quick, out_dir)
    _print_report(rows)
    write_rows(json_path, rows)
    return rows


def _setting_rows(setting, x0, y, train, test, widths, quick, out_dir) -> list[dict]:
    """The four methods fitted to one teacher setting's training motions, and its figure."""
    rows = []
    ref = reference_motions(x0, y, setting)
    xt, yt = ref[train], y[train]
    planned: dict[str, torch.Tensor] = {}

    def record(name, cost, prob, init_fn, fit_seconds, hyper):
        t0 = time.perf_counter()
        xs = _plan_quiet(cost, prob, init_fn(x0, y), y)
        e_tr, v_tr = evaluate(xs[train], ref[train], y[train])
        e_te, v_te = evaluate(xs[test], ref[test], y[test])
        planned[name] = xs
        paper = PAPER.get(name, PAPER["IKKT (feature)"])
        rows.append(
            {
                "setting": setting,
                "method": name,
                "error_train": e_tr,
                "error_test": e_te,
                "violation_train": v_tr,
                "violation_test": v_te,
                "seconds": fit_seconds + time.perf_counter() - t0,
                "hyper": hyper,
                "paper_error_train": paper[0],
                "paper_error_test": paper[1],
                "paper_violation_train": paper[2],
                "paper_violation_test": paper[3],
            }
        )

    t0 = time.perf_counter()
    cost_f = fit_feature_cost(xt, yt)
    record("IKKT (feature)", cost_f, problem(), lambda a, b: a, time.perf_counter() - t0, None)

    t0 = time.perf_counter()
    cost_r, spacing, _ = fit_rich_cost(xt, yt)
    record(
        "IKKT (rich features)",
        cost_r,
        problem(features=cost_r.features),
        lambda a, b: a,
        time.perf_counter() - t0,
        spacing,
    )

    t0 = time.perf_counter()
    cost_k, width = fit_kernel_cost(
        xt, yt, widths, scene_width=1.0, criterion="kkt" if quick else "trajectory"
    )
    record(
        "IKKT (kernel)",
        cost_k,
        problem(),
        cost_k.initial_guess,
        time.perf_counter() - t0,
        width,
    )

    t0 = time.perf_counter()
    gamma = CIOC_WEIGHT_DECAY
    cost_c = fit_cioc_cost(xt, yt, gamma)
    feats_c = learner_features() + contact_terms()
    record("CIOC", cost_c, problem(False, feats_c), lambda a, b: a, time.perf_counter() - t0, gamma)
    _figure(ref, planned, y, train[0], test[0], f"{out_dir}/point2d_{setting}.png", setting)
    return rows


def _print_report(rows: list[dict]) -> None:
    print_table(
        rows,
        [
            "setting",
            "method",
            "error_train",
            "error_test",
            "violation_train",
            "violation_test",
            "hyper",
            "seconds",
        ],
        title="Sec. 6.1 (Fig. 4): 2-D point mass with contact, 4 train / 8 test scenes",
    )
    print_table(
        [
            {
                "method": k,
                "error_train": v[0],
                "error_test": v[1],
                "violation_train": v[2],
                "violation_test": v[3],
            }
            for k, v in PAPER.items()
        ],
        title="paper (Fig. 4)",
    )
    print(
        "reference motions: PLANNED with a hidden teacher cost under the contact constraints "
        "(the paper does not say how its 12 motions were made); 'in-span': the teacher is "
        "expressible by the learners' features, 'mismatch': its step-2 attractor is not. "
        "error = sum of |x - x_ref| over the split's scenes, steps and coordinates; "
        "violation = largest distance to the line at steps 3-4; hyper = kernel width "
        "(leave-one-out), the rich features' anchor spacing (leave-one-demo-out on the "
        "training demos) or CIOC's prior gamma (fixed; the contact features vanish on the "
        "demos, so CIOC needs a prior). IKKT (rich features) is beyond the paper; its paper "
        "columns repeat IKKT (feature)'s.",
        flush=True,
    )
    for row in rows:
        if row["method"] in ("IKKT (feature)", "IKKT (rich features)"):
            paper = PAPER["IKKT (feature)"][1]
            verdict = "below" if row["error_test"] < paper else "ABOVE"
            print(
                f"{row['method']}, {row['setting']} teacher: test error {row['error_test']:.3g} "
                f"is {verdict} the paper's {paper} (violation {row['violation_test']:.1e})"
            )


def _figure(ref, planned, y, i_train, i_test, path, setting) -> None:
    fig, axes = new_figure(1, 2, figsize=(10, 4.2))
    styles = {
        "IKKT (feature)": "C0-o",
        "IKKT (rich features)": "C2-D",
        "IKKT (kernel)": "C1-s",
        "CIOC": "C3-^",
    }
    for ax, i, label in ((axes[0], i_train, "training scene"), (axes[1], i_test, "test scene")):
        a, b = y[i, 4:6], y[i, 6:8]
        d = (b - a) / (b - a).norm()
        ends = torch.stack([a - 0.6 * d, b + 0.6 * d])
        ax.plot(ends[:, 0], ends[:, 1], "m-", lw=3, alpha=0.6, label="line")
        ax.plot(ref[i, :, 0], ref[i, :, 1], "k--", lw=2, label="reference")
        for name, xs in planned.items():
            ax.plot(xs[i, :, 0], xs[i, :, 1], styles[name], ms=4, label=name)
        ax.plot(*y[i, 0:2], "go", ms=10, label="start")
        ax.plot(*y[i, 2:4], "bo", ms=10, label="goal")
        ax.set_title(f"{label} ({setting} teacher)")
        pts = torch.cat([ref[i], ends, y[i, 0:4].reshape(2, 2)])
        lo, hi = pts.min(0).values - 0.8, pts.max(0).values + 0.8
        ax.set_xlim(float(lo[0]), float(hi[0]))  # a diverging plan may leave the view
        ax.set_ylim(float(lo[1]), float(hi[1]))
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    save_figure(fig, path)


if __name__ == "__main__":  # pragma: no cover
    run()

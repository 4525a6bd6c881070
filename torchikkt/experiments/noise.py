"""Paper Sec. 6.3 (Fig. 7): inverse KKT on demonstrations with Gaussian noise.

The exact demos of Sec. 6.2 (:mod:`torchikkt.experiments.time_profile`: 7-DoF arm, ``T = 50``,
target weights on steps 25-30, direct map) get i.i.d. Gaussian noise of standard deviation
``σ`` (radians) on every joint of ``x_{1:T}`` (the start ``x_0`` stays exact). For each ``σ`` and
seed the weights are re-estimated and the motions re-planned (from the noisy demos as the
initial guess) with them. A second task, ``contact-reach`` (:class:`ReachTask`), holds the end
effector on a plane during steps 20-35 (an equality constraint), which the paper does not
have. A third, ``box-slide`` (:class:`BoxSlideTask`), is the two-finger hand of Sec. 6.4
(:func:`~torchikkt.tasks.robot.box_slide_task`): contact equalities, the box held still
before contact and a one-sided push (an inequality); its noise is on all 13 coordinates
(the hand's joints and the box's planar pose) of ``x_{1:T}``, so the noisy demos violate
the contacts and the still box. Three estimators:

* ``ikkt`` (the paper): the exact QP of the KKT loss ``Σ_d ‖∇ₓf(x̂_d; w)‖²``.
* ``gls`` (ours, beyond the paper): the KKT residual measured in trajectory space,
  ``Σ_d ‖H_d^{-1} ∇ₓf(x̂_d; w)‖²`` with ``H_d`` the exact Hessian of ``f`` at the demo under the
  estimated weights (feasible generalized least squares, :func:`~torchikkt.kkt.fit_gls`); on
  the constrained task the tangential Newton step of the KKT system.
* ``corrected`` (ours): the trajectory misfit ``Σ_d ‖x*(w) - x̂_d‖²`` to exact KKT points of
  the learned cost, by Gauss-Newton with warm-started plans (:func:`~torchikkt.kkt.fit_corrected`).

Why the paper's estimator breaks: to first order ``∇f(x̂) = ∇f(x) + H ε``, so
``E‖∇f(x̂; w)‖² = ‖∇f(x; w)‖² + σ² tr(H(w)ᵀ H(w))``: the noise term grows with the weights
of high-curvature features (here the acceleration term, whose gradient is a 4th difference
of the noisy trajectory), so the fit shrinks them (an errors-in-variables bias). The
Newton-step residual ``H⁻¹∇f(x̂) ≈ H⁻¹∇f(x) + ε`` carries noise that does not depend on ``w``
to first order (generalized least squares with the residual's covariance ``σ² H Hᵀ``); it is
the linearization of the trajectory misfit ``‖x*(w) - x̂‖²``, which ``corrected`` minimizes
itself, so that its error stays first order in ``σ`` where the linearization at the noisy
demos breaks down.

Metrics per ``σ`` (over seeds; the paper used 100 seeds, we use fewer and say so):
``param_error`` = median over seeds of ``‖ρ/ρ_acc - ρ^{GT}‖₁ / ‖ρ^{GT}‖₁`` (all 52 map parameters
in units of the acceleration weight), ``success_rate`` = share of (seed, scene) plans whose
end effector comes within 1 cm of the target on steps 25-30 (the paper's criterion; on
contact-reach the plan must also converge and keep the contact within 1e-6 m; on box-slide
the box must end within 1 cm and 0.05 rad of its target, the plan converge and the
fingertips keep contact within 1e-6 m: :mod:`torchikkt.experiments.box_slide`'s criterion), and
``trajectory_error`` = median RMS joint-space distance (rad) of the plans to the noise-free
demos. On box-slide the parameters are the slot weights over all candidate slots in units
of the summed acceleration weight (its acceleration weight is one per step).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch

from ..costs import SquaredFeatureCost
from ..errors import ConfigError
from ..kkt import PoorFitWarning, fit_corrected, fit_gls, fit_linear, plan_sensitivity
from ..kkt.design import design_cost, slot_weights
from ..plan import PlanOptions, PlanResult, plan
from ..tasks.robot import PLAN_OPTIONS, box_slide_task, box_start_states
from . import box_slide
from .common import new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment
from .time_profile import WINDOW, DemoSetup, make_setup

__all__ = [
    "BOX_FIT_PLAN",
    "BOX_HORIZON",
    "BOX_QUICK_SIGMA",
    "BOX_SEEDS",
    "CONSTRAINED_SIGMAS",
    "SIGMAS",
    "TASKS",
    "VARIANTS",
    "BoxSlideTask",
    "ReachTask",
    "param_error",
    "run",
]

SIGMAS = (0.0, 1e-6, 3e-6, 1e-5, 2e-5, 5e-5, 1e-4, 3e-4, 1e-3)
"""Noise levels (rad) of the full run of the unconstrained task (IKKT and GLS)."""

CONSTRAINED_SIGMAS = (1e-5, 1e-4, 1e-3)
"""Noise levels (rad) of the constrained tasks and of the corrected fit on every task."""

TASKS = ("time-profile", "contact-reach", "box-slide")
"""The tasks of the full run: Sec. 6.2's reach, its constrained variant and Sec. 6.4's box."""

BOX_HORIZON = 12
"""``T`` of the box-slide noise task (the reproduction's 40 cut to 12: a corrected fit plans
the demo scenes 5-20 times; at ``T = 20`` its starts were far from the demos and 6
Gauss-Newton steps took 5 min)."""

BOX_QUICK_SIGMA = 1e-4
"""``σ`` of the box-slide task in the quick run (the test suite), one seed."""

BOX_SEEDS = 2
"""Seeds per ``σ`` of the box-slide task in the full run."""

BOX_FIT_PLAN = PlanOptions.from_dict({**PLAN_OPTIONS.to_dict(), "max_iterations": 150})
"""The corrected fit's planner on box-slide: the robot experiments' planner with at most 150
Gauss-Newton steps per scene (a trial weight whose plan does not converge scores ``inf``;
warm-started plans converge in 5-20)."""

VARIANTS = ("ikkt", "gls", "corrected")
"""The estimators: the paper's exact fit, the Newton-step GLS and the corrected demos."""

SUCCESS_RADIUS = 0.01
"""The task succeeds when the end effector comes this close (m) to the target in 25-30."""

CONTACT_STEPS = (20, 35)
"""First and last step of the contact-reach task's plane contact."""

CONTACT_TOL = 1e-6
"""A contact-reach plan succeeds only if the end effector stays this close (m) to the plane."""

_PLAN = {"warn": False, "max_iterations": 150}


class ReachTask:
    """A reach task of Sec. 6.2 with its demos: unconstrained or with a plane contact.

    ``contact-reach``: the time-profile reach with the end effector held on a horizontal
    plane (a :class:`~torchikkt.robot.PointOnPlane` equality) on steps
    :data:`CONTACT_STEPS`; the plane passes through the targets (moved to the mean target
    height), so the arm lowers its end effector onto the plane, slides to the target and
    stays in contact while it returns towards the start pose. Same features and hidden
    weights as time-profile.

    Attributes:
        name: ``"time-profile"`` or ``"contact-reach"``.
        setup: the :class:`~torchikkt.experiments.time_profile.DemoSetup` (robot, features).
        problem: the problem (with the contact for ``contact-reach``).
        y: ``(3, 10)`` scenes.
        x: ``(3, 51, 7)`` exact demos planned with the hidden weights.
        truth: the hidden cost.
    """

    def __init__(self, name: str, setup: DemoSetup | None = None) -> None:
        from ..problem import Problem
        from ..robot import FixedFrame, LinkFrame, PointOnPlane

        if name not in ("time-profile", "contact-reach"):
            raise ConfigError(f"unknown noise task {name!r}; known: {TASKS}")
        self.name = name
        self.setup = make_setup() if setup is None else setup
        self.truth = self.setup.truth
        if name == "time-profile":
            self.problem, self.y, self.x = self.setup.problem, self.setup.y, self.setup.x
            return
        y = self.setup.y.clone()
        height = float(y[:, 2].mean())
        y[:, 2] = height
        contact = PointOnPlane(
            "table",
            LinkFrame(self.setup.robot, "ee"),
            FixedFrame(),
            plane_point=(0.0, 0.0, height),
            times=list(range(CONTACT_STEPS[0], CONTACT_STEPS[1] + 1)),
        )
        self.problem = Problem(
            self.setup.problem.horizon, 7, self.setup.features, [contact], scene_dim=10
        )
        self.y = y
        res = plan(self.truth, self.problem, self.setup.x0, y, _PLAN)
        if not res.all_converged:
            raise RuntimeError(f"the contact-reach demos did not converge: {res.status}")
        self.x = res.x

    nonneg = False
    """The exact fit is unconstrained in sign here (as in time-profile)."""

    @property
    def fit_options(self) -> dict:
        return _PLAN

    def cost(self) -> SquaredFeatureCost:
        return self.setup.cost("direct")

    def param_error(self, cost: SquaredFeatureCost) -> float:
        """:func:`param_error` against the hidden cost."""
        return param_error(cost, self.truth)

    def plan(self, cost: SquaredFeatureCost, xn: torch.Tensor) -> PlanResult:
        """Plan the demo scenes with ``cost`` from the noisy demos (the paper's protocol)."""
        return plan(cost, self.problem, xn, self.y, _PLAN)  # warn=False: failures are counted

    def success(self, x: torch.Tensor) -> tuple[list[bool], float]:
        """Per plan: the end effector within :data:`SUCCESS_RADIUS` of the target on steps
        25-30 (and on the plane within :data:`CONTACT_TOL`); the largest contact violation."""
        p = self.setup.robot.link_pose(x, "ee")[..., :3, 3]
        dist = (p - self.y[: x.shape[0], None, :3]).norm(dim=-1)
        dist = dist[:, WINDOW[0] : WINDOW[1] + 1].min(dim=1).values
        ok = (dist <= SUCCESS_RADIUS) & torch.isfinite(dist)
        viol = 0.0
        if self.problem.has_constraints:
            with torch.no_grad():
                cons = self.problem.evaluate_constraints(x, self.y[: x.shape[0]], jacobian=False)
            per = cons.max_violation()
            ok = ok & (per <= CONTACT_TOL)
            viol = float(per.max())
        return ok.tolist(), viol


class BoxSlideTask:
    """The box slide of Sec. 6.4 with its demos, as a noise task.

    The problem and the hidden weights are
    :func:`~torchikkt.tasks.robot.box_slide_task`'s (``T =`` :data:`BOX_HORIZON`, the
    8 candidate features without the five zero-weight extras); the 3 demos are planned from
    :data:`torchikkt.experiments.box_slide.TRAIN_STARTS` to its targets. The learned cost is
    the feature design of the exact demos (:func:`~torchikkt.kkt.design_cost`: the
    parametrization is fixed before any noise, as time-profile's features are) with one
    weight per step for the task features and one shared weight for ``acc`` and ``vel``
    (per-step transition weights leave a direction the demos do not determine: acceleration
    against velocity, see ``torchikkt reproduce box-slide``).

    Attributes:
        name: ``"box-slide"``.
        problem: the problem (contacts, still box, push cone).
        y: ``(3, 3)`` target box poses.
        x: ``(3, T+1, 13)`` exact demos.
        x0: ``(3, 13)`` their start states.
        robot_task: the :class:`~torchikkt.tasks.robot.RobotTask`.
    """

    nonneg = True
    """The exact fit is non-negative (as in the box-slide reproduction)."""

    def __init__(self, horizon: int = BOX_HORIZON) -> None:
        self.name = "box-slide"
        self.robot_task = box_slide_task(horizon, extra_candidates=False)
        self.problem = self.robot_task.problem
        self.x0 = box_start_states(box_slide.TRAIN_STARTS)
        self.y = torch.tensor(box_slide.TRAIN_TARGETS, dtype=torch.float64)
        self.x = self.robot_task.demos(self.x0, self.y).x
        maps = {**self.robot_task.weights, "acc": "shared", "vel": "shared"}
        self._design = design_cost(self.problem, self.x, self.y, maps)
        self._box = self.robot_task.layout.slice("box")

    @property
    def fit_options(self) -> PlanOptions:
        return BOX_FIT_PLAN

    def cost(self) -> SquaredFeatureCost:
        """A fresh learned cost (the design's parametrization, all parameters 1)."""
        return self._design.new_cost()

    def param_error(self, cost: SquaredFeatureCost) -> float:
        """``‖w/Σw_acc - w^{GT}/Σw^{GT}_acc‖₁ / ‖w^{GT}/Σw^{GT}_acc‖₁`` over all candidate
        slots (``inf`` if the acceleration weight is 0)."""
        feats, horizon = self.robot_task.features, self.problem.horizon
        n_acc = len(feats[0].steps(horizon))  # acc is the first candidate
        w = slot_weights(feats, horizon, cost)
        gt = self.robot_task.truth_weights()
        gt = gt / gt[:n_acc].sum()
        acc = float(w[:n_acc].sum())
        if not acc > 0:
            return math.inf
        return float((w / acc - gt).abs().sum() / gt.abs().sum())

    def ml_param_error(self, sigma: float, samples: int = 400, seed: int = 0) -> float:
        """The median :meth:`param_error` of the linearized maximum-likelihood estimate at
        noise ``σ``: what the demos can tell about the weights at all.

        At the hidden weights (the exact fit of the exact demos, which identify them) the
        optimal motions' sensitivity ``S = ∂x*/∂ρ``
        (:func:`~torchikkt.kkt.plan_sensitivity`) gives the estimate's first-order error
        ``δρ ~ N(0, σ² (S_{-acc}ᵀ S_{-acc})⁻¹)`` with the acceleration weight fixed (the
        units of the error); sampled ``samples`` times, without the sign bounds.
        """
        cost = self.cost()
        if cost.features[0].name != "acc":
            raise RuntimeError("the design's first parameter must be the shared acc weight")
        fit_linear(cost, self.problem, self.x, self.y, nonneg=True)
        sens = plan_sensitivity(cost, self.problem, self.x, self.y).numpy()
        a = cost.weight_matrix().toarray()
        rho = cost.parameter_vector().detach().numpy()
        free = np.arange(len(rho)) != 0
        _, sv, vt = np.linalg.svd(sens[:, free], full_matrices=False)
        z = np.random.default_rng(seed).standard_normal((samples, len(sv)))
        delta = np.zeros((samples, len(rho)))
        delta[:, free] = sigma * (z / sv) @ vt
        errs = np.abs(delta @ a.T).sum(axis=1) / np.abs(a @ rho).sum()
        return float(np.median(errs))

    def plan(self, cost: SquaredFeatureCost, xn: torch.Tensor) -> PlanResult:
        """Plan the demo scenes with ``cost`` from their start states (as the box-slide
        reproduction plans; ``xn`` is not used as the initial guess)."""
        return plan(cost, self.problem, self.x0, self.y, PLAN_OPTIONS)

    def success(self, x: torch.Tensor) -> tuple[list[bool], float]:
        """Per plan: the box ends within :data:`~torchikkt.experiments.box_slide.POSITION_TOL`
        and :data:`~torchikkt.experiments.box_slide.ANGLE_TOL` of its target and the contacts
        hold within :data:`~torchikkt.experiments.box_slide.CONTACT_TOL`; the largest
        constraint violation."""
        box = x[:, -1, self._box]
        pos = (box[:, :2] - self.y[:, :2]).norm(dim=1)
        ang = (box[:, 2] - self.y[:, 2]).abs()
        contact = self.robot_task.contact_violation(x, self.y)
        ok = (pos <= box_slide.POSITION_TOL) & (ang <= box_slide.ANGLE_TOL)
        ok = ok & (contact <= box_slide.CONTACT_TOL)
        with torch.no_grad():
            cons = self.problem.evaluate_constraints(x, self.y, jacobian=False)
        return ok.tolist(), float(cons.max_violation().max())


def param_error(cost: SquaredFeatureCost, truth: SquaredFeatureCost) -> float:
    """``‖ρ/ρ_acc - ρ^{GT}/ρ^{GT}_acc‖₁ / ‖ρ^{GT}/ρ^{GT}_acc‖₁`` (``inf`` if ``ρ_acc = 0``)."""
    rho = cost.parameter_vector()
    gt = truth.parameter_vector()
    gt = gt / gt[0]
    if not float(rho[0]) > 0:
        return math.inf
    return float((rho / rho[0] - gt).abs().sum() / gt.abs().sum())


def _evaluate(task: ReachTask | BoxSlideTask, cost: SquaredFeatureCost, xn: torch.Tensor):
    res = task.plan(cost, xn)
    ok, viol = task.success(res.x)
    ok = [bool(o) and bool(c) for o, c in zip(ok, res.converged.tolist())]
    diff = (res.x - task.x)[:, 1:]
    rms = float(diff.pow(2).sum(-1).mean().sqrt())
    return ok, (rms if math.isfinite(rms) else math.inf), viol


def _fit(
    task: ReachTask | BoxSlideTask, variant: str, xn: torch.Tensor
) -> tuple[SquaredFeatureCost, float]:
    """Fit one estimator; returns the cost and its noise estimate (``nan`` for IKKT)."""
    cost = task.cost()
    with warnings.catch_warnings():  # noisy demos on purpose: the fit warns that they are
        warnings.simplefilter("ignore", PoorFitWarning)
        if variant == "gls":
            res = fit_gls(cost, task.problem, xn, task.y)
            return cost, res.noise_scale
        if variant == "corrected":
            cor = fit_corrected(
                cost,
                task.problem,
                xn,
                task.y,
                options=task.fit_options,
                progress=lambda line: print(f"    corrected: {line}", flush=True),
            )
            return cost, cor.noise_scale
        # the demos are noisy on purpose: they violate the constraints
        fit_linear(cost, task.problem, xn, task.y, nonneg=task.nonneg, check_feasibility=False)
    return cost, math.nan


@register_experiment(
    "noise",
    "Sec. 6.3: noisy demos, with and without contacts (a reach, the box slide); IKKT, GLS, "
    "corrected demos",
    options=("tasks",),
)
def run(
    json_path: str | None = None,
    out_dir: str = "runs/reproduce/noise",
    quick: bool = False,
    tasks: tuple[str, ...] | None = None,
) -> list[dict]:
    """Run Sec. 6.3 for the three estimators: print the table, write JSON rows and Fig. 7.

    Args:
        json_path: where to write the rows (``None``: nowhere).
        out_dir: folder of ``noise.png``.
        quick: time-profile at ``σ ∈ {0, 2e-5}`` (IKKT and GLS), contact-reach at
            ``σ = 1e-5`` and box-slide at ``σ =`` :data:`BOX_QUICK_SIGMA` (all three), one
            seed each. Full: time-profile at :data:`SIGMAS` with 8 seeds
            (IKKT, GLS) and every task at :data:`CONSTRAINED_SIGMAS` with 3 seeds
            (box-slide: :data:`BOX_SEEDS`; all three estimators).
        tasks: subset of :data:`TASKS` (default all).

    Returns:
        One row per ``(task, variant, σ)``: ``task``, ``variant``, ``sigma``,
        ``param_error`` (median over seeds), ``param_error_max``, ``success_rate``,
        ``trajectory_error`` (median, rad), ``noise_scale`` (median of the estimator's own
        estimate of σ, ``nan`` for IKKT), ``violation`` (largest constraint violation of the
        plans), ``seeds``, ``seconds`` and, on box-slide, ``ml_param_error``
        (:meth:`BoxSlideTask.ml_param_error`; ``nan`` elsewhere).
    """
    tasks = TASKS if tasks is None else tuple(tasks)
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ConfigError(f"unknown noise task(s) {unknown}; known: {list(TASKS)}")
    with one_thread():
        return _run(json_path, out_dir, quick, tasks)


def _schedule(task: str, quick: bool) -> list[tuple[str, float, int]]:
    """``(variant, σ, seeds)`` runs of one task."""
    if quick:
        if task == "time-profile":
            return [(v, s, 1) for v in ("ikkt", "gls") for s in (0.0, 2e-5)]
        sigma = BOX_QUICK_SIGMA if task == "box-slide" else 1e-5
        return [(v, sigma, 1) for v in VARIANTS]
    runs = []
    for v in VARIANTS:
        if task == "time-profile" and v != "corrected":
            runs += [(v, s, 8 if s > 0 else 1) for s in SIGMAS]
        else:
            seeds = BOX_SEEDS if task == "box-slide" else 3
            runs += [(v, s, seeds) for s in CONSTRAINED_SIGMAS]
    return runs


def _run(json_path, out_dir, quick, tasks) -> list[dict]:
    setup = make_setup() if set(tasks) - {"box-slide"} else None
    rows = []
    for name in tasks:
        rows += _task_rows(name, setup, quick)
    _print_report(rows)
    write_rows(json_path, rows)
    _figure(rows, f"{out_dir}/noise.png")
    return rows


def _task_rows(name: str, setup, quick: bool) -> list[dict]:
    """One task's rows: each estimator at each noise level of :func:`_schedule`."""
    rows: list[dict] = []
    task: ReachTask | BoxSlideTask
    if name == "box-slide":
        task = BoxSlideTask(BOX_HORIZON)
    else:
        task = ReachTask(name, setup)
    print(f"task {name}: {len(task.x)} demos planned", flush=True)
    base = [
        torch.randn(
            task.x[:, 1:].shape,
            generator=torch.Generator().manual_seed(s),
            dtype=torch.float64,
        )
        for s in range(8)
    ]
    bounds: dict[float, float] = {}
    # a task that can say what its demos determine offers ml_param_error
    ml_param_error = getattr(task, "ml_param_error", None)
    if ml_param_error is not None:
        for sigma in sorted({s for _, s, _ in _schedule(name, quick)}):
            bounds[sigma] = ml_param_error(sigma)
            print(
                f"  {name} sigma={sigma:g}: the linearized maximum-likelihood estimate's "
                f"param error is {bounds[sigma]:.3g} (median; the demos' information)",
                flush=True,
            )
    for variant, sigma, seeds in _schedule(name, quick):
        t0 = time.perf_counter()
        errs, oks, rms, scales, viols = [], [], [], [], []
        for s in range(seeds):
            xn = task.x.clone()
            xn[:, 1:] = xn[:, 1:] + sigma * base[s]
            try:
                cost, scale = _fit(task, variant, xn)
            except Exception:  # a failed fit counts as a failed run
                errs.append(math.inf)
                oks += [False] * task.x.shape[0]
                rms.append(math.inf)
                continue
            errs.append(task.param_error(cost))
            ok, r, viol = _evaluate(task, cost, xn)
            oks += ok
            rms.append(r)
            scales.append(scale)
            viols.append(viol)
        rows.append(
            {
                "task": name,
                "variant": variant,
                "sigma": sigma,
                "param_error": float(np.median(errs)),
                "param_error_max": float(np.max(errs)),
                "success_rate": sum(oks) / len(oks),
                "trajectory_error": float(np.median(rms)),
                "noise_scale": float(np.median(scales)) if scales else math.nan,
                "violation": max(viols) if viols else math.nan,
                "seeds": len(errs),
                "seconds": time.perf_counter() - t0,
                "ml_param_error": bounds.get(sigma, math.nan),
            }
        )
        r = rows[-1]
        print(
            f"  {name} {variant} sigma={sigma:g}: param error {r['param_error']:.3g}, "
            f"success {r['success_rate']:.2f}, sigma estimate {r['noise_scale']:.3g} "
            f"({r['seconds']:.1f} s)",
            flush=True,
        )
    return rows


def _print_report(rows: list[dict]) -> None:
    print_table(
        rows,
        [
            "task",
            "variant",
            "sigma",
            "param_error",
            "param_error_max",
            "success_rate",
            "trajectory_error",
            "noise_scale",
            "violation",
            "ml_param_error",
            "seeds",
            "seconds",
        ],
        digits=3,
        title="Sec. 6.3 (Fig. 7): noisy demos of Sec. 6.2 (with a plane contact) and Sec. 6.4",
    )
    print(
        "demos: the PLANNED exact demos plus Gaussian noise on x_1..x_T; param_error = median "
        "relative L1 error of the map parameters in units of the acceleration weight; success "
        f"= end effector within {SUCCESS_RADIUS * 100:.0f} cm of the target on steps "
        f"{WINDOW[0]}-{WINDOW[1]} after planning with the estimate (contact-reach: and on the "
        f"plane within {CONTACT_TOL:g} m); box-slide: parameters = slot weights in units of "
        f"the summed acceleration weight, success = box within {box_slide.POSITION_TOL:g} m "
        f"and {box_slide.ANGLE_TOL:g} rad of its target with the contacts held; the paper "
        "reports failures above sigma = 2e-5.",
        flush=True,
    )


def _figure(rows: list[dict], path: str) -> None:
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = new_figure(1, 2 * len(tasks), figsize=(5.5 * len(tasks), 3.6), squeeze=False)
    colors = {"ikkt": "C0", "gls": "C2", "corrected": "C3"}
    labels = {
        "ikkt": "IKKT (paper)",
        "gls": "Newton-step GLS",
        "corrected": "corrected demos (misfit)",
    }
    for k, task in enumerate(tasks):
        pair = (axes[0][2 * k], axes[0][2 * k + 1])
        for variant in VARIANTS:
            sel = [r for r in rows if r["task"] == task and r["variant"] == variant]
            sel = [r for r in sel if r["sigma"] > 0]
            if not sel:
                continue
            s = [r["sigma"] for r in sel]
            for ax, key in zip(pair, ("param_error", "trajectory_error")):
                vals = [r[key] if math.isfinite(r[key]) else np.nan for r in sel]
                ax.plot(s, vals, "-", color=colors[variant], label=labels[variant])
                for si, v, r in zip(s, vals, sel):
                    ok = r["success_rate"] >= 0.9
                    ax.plot(si, v, "o" if ok else "x", color=colors[variant], ms=6, mfc="none")
        for ax, lab in zip(pair, ("parameter error (rel. L1)", "trajectory error (RMS rad)")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("noise sigma (rad)")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3, which="both")
            ax.set_title(f"{task} (o: success >= 90%, x: below)", fontsize=8)
    axes[0][0].legend(fontsize=7)
    save_figure(fig, path)


if __name__ == "__main__":  # pragma: no cover
    run()

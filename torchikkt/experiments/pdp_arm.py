"""``pdp-arm``: PDP's two-link-arm inverse optimal control benchmark, cost *and* dynamics.

PDP (Jin et al., NeurIPS 2020) learns a two-link arm's cost weights and its link lengths
and masses ``(l1, m1, l2, m2)`` from 4 demonstrations. The benchmark (their
``JinEnv.RobotArm`` with ``g = 0``, explicit Euler ``dt = 0.1``, ``T = 35``):

* dynamics ``M(q) q̈ + C(q, q̇) q̇ = u`` of two uniform rods (centre of mass at mid-link,
  ``I_i = m_i l_i² / 12``), state ``x = (q1, q2, q̇1, q̇2)``, control ``u = (u1, u2)``;
* cost ``Σ_t [1·(q1 − π/2)² + 1·q2² + 0.5·q̇1² + 0.5·q̇2² + 0.01·‖u_t‖²]`` over the path plus
  the same state terms at ``T``; true parameters ``l1 = m1 = l2 = m2 = 1``;
* starts ``q = (−π/2, 0), (−3π/4, −π/2), (−π/4, π/2), (−π/2, π)``, ``q̇ = 0``.

Here the demos are planned by our planner (:func:`torchikkt.plan.plan`) with those true
weights and parameters, the state of the trajectory is ``z_t = (x_t, u_{t−1})`` and the
dynamics the :class:`~torchikkt.problem.DiscreteDynamics` equality. Inverse KKT learns the
weights and the parameters together with :func:`torchikkt.kkt.fit_joint` (variable
projection: the weights are an exact QP for each parameter vector).

Identifiability. With ``g = 0`` the arm's dynamics depend on ``θ`` only through the three
inertia parameters

.. math::

    a = m_1 l_1^2/3 + m_2 l_1^2 + m_2 l_2^2/3, \\quad b = m_2 l_1 l_2 / 2, \\quad
    c = m_2 l_2^2 / 3

(``M11 = a + 2b cos q2``, ``M12 = c + b cos q2``, ``M22 = c``, Coriolis terms ``∝ b``):
scaling the lengths by ``s`` and the masses by ``1/s²`` leaves the motion unchanged, so no
demonstration determines ``l1, m1, l2, m2`` themselves; the demos determine exactly
``m1 l1², m2 l1², m2 l2²`` (equivalently ``a, b, c``), which is what the fit reports and what
``dynamics_rel_error`` scores.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..kkt.exact import fit_linear
from ..kkt.joint import JointFitResult, fit_joint
from ..plan.options import PlanOptions
from ..plan.solver import plan
from ..problem.dynamics import DiscreteDynamics
from ..problem.problem import Problem
from ..problem.terms import StateTarget
from .common import ensure_dir, new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment

DT = torch.float64
NAME = "pdp-arm"
HORIZON = 35
STEP = 0.1
TRUE_THETA = (1.0, 1.0, 1.0, 1.0)
"""``(l1, m1, l2, m2)`` of the benchmark."""
PARAM_NAMES = ("l1", "m1", "l2", "m2")
TRUE_WEIGHTS = (1.0, 1.0, 0.5, 0.5, 0.01)
"""Weights on ``(q1 − π/2, q2, q̇1, q̇2, u)``."""
STARTS = (
    (-math.pi / 2, 0.0),
    (-3 * math.pi / 4, -math.pi / 2),
    (-math.pi / 4, math.pi / 2),
    (-math.pi / 2, math.pi),
)
LEARN_START = (1.35, 0.65, 1.4, 0.6)
"""The start of the parameter fit: every parameter 35–40 % off."""
KEYS = ("method", "weight_rel_error", "dynamics_rel_error", "seconds")
"""The keys of every row (a contract of ``--json``)."""
SIGMAS = (1e-5, 1e-4, 1e-3, 1e-2)
SEEDS = 3
PDP_REPORTED: list[dict[str, Any]] = [
    # the reading of PDP's published result files for this benchmark
    {"method": "PDP (reported)", "weight_rel_error": [9e-4, 1.3e-2], "seconds": 3600.0},
    {
        "method": "PDP's inverse-KKT baseline (reported)",
        "weight_rel_error": [3e-3, 9e-3],
        "seconds": [1650.0, 1950.0],
    },
]
NOTE = (
    "PDP's demos came from its own optimal-control solver; ours are planned by "
    "torchikkt.plan with the same cost, parameters, starts, dt and T."
)


def arm_dynamics(x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """``ẋ`` of the two-link arm with ``g = 0`` (uniform rods).

    Args:
        x: ``(4,)`` ``(q1, q2, q̇1, q̇2)``.
        u: ``(2,)`` joint torques.
        theta: ``(4,)`` ``(l1, m1, l2, m2)``.

    Returns:
        ``(4,)`` ``(q̇1, q̇2, q̈1, q̈2)`` with ``q̈ = M(q)⁻¹ (u − C(q, q̇) q̇)``.
    """
    a, b, c = inertia_parameters(theta)
    q2, dq1, dq2 = x[1], x[2], x[3]
    cos2, sin2 = torch.cos(q2), torch.sin(q2)
    m11 = a + 2.0 * b * cos2
    m12 = c + b * cos2
    m22 = c
    # Coriolis and centrifugal torques (h = m2 l1 (l2/2) sin q2 = b sin q2)
    h = b * sin2
    tau1 = u[0] + h * dq2 * dq2 + 2.0 * h * dq1 * dq2
    tau2 = u[1] - h * dq1 * dq1
    det = m11 * m22 - m12 * m12
    ddq1 = (m22 * tau1 - m12 * tau2) / det
    ddq2 = (m11 * tau2 - m12 * tau1) / det
    return torch.stack([dq1, dq2, ddq1, ddq2])


def inertia_parameters(theta) -> tuple[Any, Any, Any]:
    """``(a, b, c)``: the combinations of ``(l1, m1, l2, m2)`` the dynamics depend on."""
    l1, m1, l2, m2 = theta[0], theta[1], theta[2], theta[3]
    c = m2 * l2 * l2 / 3.0
    return m1 * l1 * l1 / 3.0 + m2 * l1 * l1 + c, m2 * l1 * l2 / 2.0, c


def determined_monomials(theta) -> np.ndarray:
    """``(m1 l1², m2 l1², m2 l2²)``: a basis of what the demos determine."""
    l1, m1, l2, m2 = (float(v) for v in theta)
    return np.array([m1 * l1**2, m2 * l1**2, m2 * l2**2])


def arm_problem(
    theta=TRUE_THETA, *, learn: bool, horizon: int = HORIZON
) -> tuple[Problem, SquaredFeatureCost, DiscreteDynamics]:
    """The benchmark's problem (state ``z = (q1, q2, q̇1, q̇2, u1, u2)``) and cost."""
    dyn = DiscreteDynamics(
        arm_dynamics,
        state_dim=4,
        control_dim=2,
        dt=STEP,
        params=list(theta),
        param_names=list(PARAM_NAMES),
        learn=learn,
    )
    feats = [
        StateTarget("q1", indices=[0], target=[math.pi / 2], times="all"),
        StateTarget("q2", indices=[1], target=[0.0], times="all"),
        StateTarget("dq1", indices=[2], target=[0.0], times="all"),
        StateTarget("dq2", indices=[3], target=[0.0], times="all"),
        StateTarget("u", indices=[4, 5], target=[0.0, 0.0], times="all"),
    ]
    problem = Problem(horizon, 6, feats, equalities=[dyn])
    cost = SquaredFeatureCost(feats, horizon, {f.name: "shared" for f in feats})
    return problem, cost, dyn


def start_states(count: int = len(STARTS)) -> torch.Tensor:
    """``(D, 6)`` start states ``z_0 = (q, 0, 0)``."""
    z0 = torch.zeros(count, 6, dtype=DT)
    z0[:, :2] = torch.tensor(STARTS[:count], dtype=DT)
    return z0


def plan_demos(count: int = len(STARTS), horizon: int = HORIZON) -> torch.Tensor:
    """Demos ``(D, T+1, 6)`` planned with the true weights and parameters."""
    problem, cost, _ = arm_problem(learn=False, horizon=horizon)
    cost.set_parameter_vector(torch.tensor(TRUE_WEIGHTS, dtype=DT))
    res = plan(
        cost,
        problem,
        start_states(count),
        torch.zeros(count, 0, dtype=DT),
        PlanOptions(tol_stationarity=1e-12),
    )
    if not res.all_converged:
        raise RuntimeError(f"pdp-arm: the demo plans did not converge: {res.status}")
    return res.x


def weight_error(rho: torch.Tensor) -> float:
    """Relative error of the state weights with the control weight scaled to PDP's 0.01."""
    w = rho.detach().numpy() * (TRUE_WEIGHTS[-1] / float(rho[-1]))
    true = np.array(TRUE_WEIGHTS)
    return float(np.linalg.norm(w[:4] - true[:4]) / np.linalg.norm(true[:4]))


def dynamics_error(theta) -> float:
    """Largest relative error of the inertia parameters ``(a, b, c)``."""
    est = np.array([float(v) for v in inertia_parameters([float(t) for t in theta])])
    true = np.array(inertia_parameters(TRUE_THETA))
    return float(np.abs(est / true - 1.0).max())


def learn_joint(x: torch.Tensor, starts: int | None = None) -> JointFitResult:
    """The joint fit from :data:`LEARN_START` (``starts``: restarts around it)."""
    problem, cost, _ = arm_problem(LEARN_START, learn=True, horizon=x.shape[1] - 1)
    return fit_joint(cost, problem, x, starts=starts, unidentifiable="ignore", seed=0)


def replan(result: JointFitResult, x: torch.Tensor) -> torch.Tensor:
    """Plans ``(D, T+1, 6)`` with the learned weights and dynamics from the demos' starts."""
    problem, cost, _ = arm_problem(result.theta.tolist(), learn=False, horizon=x.shape[1] - 1)
    cost.set_parameter_vector(result.weights.rho)
    y = torch.zeros(x.shape[0], 0, dtype=DT)
    return plan(cost, problem, x[:, 0], y, PlanOptions(tol_stationarity=1e-12)).x


def _figure(out: Path, x: torch.Tensor, replans: torch.Tensor) -> str:
    t = torch.arange(x.shape[1]) * STEP
    fig, axes = new_figure(1, 2, figsize=(10, 3.6))
    for k, name in enumerate(("q1", "q2")):
        for d in range(x.shape[0]):
            axes[k].plot(t, x[d, :, k], color="0.6", lw=4, alpha=0.5)
            axes[k].plot(t, replans[d, :, k], lw=1)
        axes[k].set_xlabel("time [s]")
        axes[k].set_ylabel(f"{name} [rad]")
    axes[0].set_title("demos (grey) and plans with the learned cost + dynamics", fontsize=9)
    return str(save_figure(fig, out / "pdp_arm.png"))


@register_experiment(NAME, "PDP two-link arm: learn the cost and the dynamics together")
def run(
    json_path: str | None = None, out_dir: str = "runs/reproduce/pdp-arm", quick: bool = False
) -> list[dict]:
    """Run the benchmark; print its table, write the JSON rows and a figure.

    Args:
        json_path: where to write the rows (default ``out_dir/pdp-arm.json``).
        out_dir: folder of the figure and the details file.
        quick: a small version for the test suite (2 demos, ``T = 20``, one σ).

    Returns:
        Rows ``{"method", "weight_rel_error", "dynamics_rel_error", "seconds"}``: ours
        (dynamics given; weights and dynamics learned from exact demos; the same from
        noisy demos, one row per σ, medians over seeds) and PDP's reported figures
        (ranges as ``[low, high]``; ``None`` where the issue quotes none).
    """
    with one_thread():
        return _run(json_path, Path(out_dir), quick)


def _run(json_path, out: Path, quick: bool) -> list[dict]:
    count, horizon = (2, 20) if quick else (len(STARTS), HORIZON)
    sigmas, seeds = ((1e-3,), 1) if quick else (SIGMAS, SEEDS)
    t0 = time.perf_counter()
    x = plan_demos(count, horizon)
    plan_seconds = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []

    # 1. dynamics given: the exact fit of the weights alone
    problem, cost, _ = arm_problem(learn=False, horizon=horizon)
    t0 = time.perf_counter()
    given = fit_linear(cost, problem, x, check_minima=False)
    rows.append(
        {
            "method": "inverse KKT, dynamics given (exact QP)",
            "weight_rel_error": weight_error(given.rho),
            "dynamics_rel_error": None,
            "seconds": time.perf_counter() - t0,
        }
    )
    # 2. weights and dynamics from exact demos, from a start 35-40 % off
    t0, c0 = time.perf_counter(), time.process_time()
    joint = learn_joint(x)
    joint_seconds, joint_cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append(
        {
            "method": "inverse KKT, weights + dynamics (variable projection)",
            "weight_rel_error": weight_error(joint.weights.rho),
            "dynamics_rel_error": dynamics_error(joint.theta),
            "seconds": joint_seconds,
        }
    )
    replans = replan(joint, x)
    replan_err = float((replans - x).abs().max())
    monomials = determined_monomials(joint.theta)
    # 3. noisy demos: σ on every coordinate of z_1:T (angles, velocities, torques)
    noise_rows, noise = _noise_rows(x, sigmas, seeds)
    rows += noise_rows
    for reported in PDP_REPORTED:
        row = {"dynamics_rel_error": None, **reported}
        rows.append({k: row[k] for k in KEYS})

    out = ensure_dir(out)
    figure = _figure(out, x, replans)
    details = {
        "experiment": NAME,
        "quick": quick,
        "note": NOTE,
        "horizon": horizon,
        "demos": count,
        "plan_seconds": plan_seconds,
        "learn_start": dict(zip(PARAM_NAMES, LEARN_START)),
        "theta": joint.parameters(),
        "determined_monomials": dict(zip(("m1*l1^2", "m2*l1^2", "m2*l2^2"), monomials.tolist())),
        "identifiability": joint.identifiability.to_dict(),
        "joint_iterations": joint.iterations,
        "joint_cpu_seconds": joint_cpu,
        "joint_objective": joint.objective,
        "replan_max_abs_error": replan_err,
        "noise": noise,
        "figures": [figure],
        "rows": rows,
    }
    path = write_rows(json_path or out / f"{NAME}.json", rows)
    write_rows(out / f"{NAME}-details.json", [details])
    _print_report(
        rows, horizon, count, plan_seconds, joint, joint_seconds, joint_cpu, monomials, replan_err
    )
    print(NOTE)
    print(f"wrote {path}", flush=True)
    return rows


def _noise_rows(x: torch.Tensor, sigmas, seeds: int) -> tuple[list[dict], list[dict]]:
    """The joint fit on demos with noise ``σ`` (each of ``seeds`` draws): median rows, and
    every draw's errors and times."""
    rows: list[dict[str, Any]] = []
    noise = []
    for sigma in sigmas:
        w_err, d_err, secs = [], [], []
        for seed in range(seeds):
            gen = torch.Generator().manual_seed(seed)
            noisy = x.clone()
            noisy[:, 1:] += sigma * torch.randn(noisy[:, 1:].shape, generator=gen, dtype=DT)
            t0 = time.perf_counter()
            fit = learn_joint(noisy)
            secs.append(time.perf_counter() - t0)
            w_err.append(weight_error(fit.weights.rho))
            d_err.append(dynamics_error(fit.theta))
        row = {
            "method": f"inverse KKT, weights + dynamics, noise sigma={sigma:g}",
            "weight_rel_error": float(np.median(w_err)),
            "dynamics_rel_error": float(np.median(d_err)),
            "seconds": float(np.median(secs)),
        }
        rows.append(row)
        noise.append({"sigma": sigma, "weight": w_err, "dynamics": d_err, "seconds": secs})
    return rows, noise


def _print_report(
    rows, horizon, count, plan_seconds, joint, joint_seconds, joint_cpu, monomials, replan_err
) -> None:
    print(
        f"pdp-arm: two-link arm (g = 0, uniform rods), explicit Euler dt={STEP}, T={horizon}, "
        f"{count} demos planned in {plan_seconds:.1f} s; parameters learned from "
        f"{dict(zip(PARAM_NAMES, LEARN_START))}"
    )
    print_table(rows, list(KEYS))
    print(
        f"joint fit: {joint.iterations} Levenberg-Marquardt iterations, {joint_seconds:.2f} s "
        f"wall, {joint_cpu:.2f} s CPU"
    )
    print(joint.identifiability.describe())
    print(
        f"fitted (l1, m1, l2, m2) = {tuple(round(v, 6) for v in joint.theta.tolist())}: one point "
        f"of the solution set; m1·l1², m2·l1², m2·l2² = "
        f"{', '.join(f'{v:.15g}' for v in monomials)} (true 1, 1, 1)"
    )
    print(
        f"plans with the learned cost and dynamics match the demos to {replan_err:.2e} (max |Δz|)"
    )

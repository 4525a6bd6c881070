"""Paper Sec. 6.2 (Fig. 6): recover the time profile of a cost with three weight maps.

A 7-DoF arm (the shipped ``iiwa7`` model) moves for ``T = 50`` steps; the ground-truth cost
makes its end effector stay close to a target sphere's center during steps 25-30:

.. math::

    f = w_{acc} \\sum_t \\|x_t - 2x_{t-1} + x_{t-2}\\|^2
        + \\sum_t w_t \\|p_{ee}(x_t) - c\\|^2 + w_{rest} \\|x_T - x_0\\|^2,
    \\qquad w_t = 10 \\text{ for } 25 ≤ t ≤ 30, \\; 0 \\text{ otherwise}.

The final *rest* term (return to the start pose, shared weight) is our addition: without it the
arm stays at the target after step 30, where the position features vanish and their weights
cannot be identified from any demo. Three demos (different start poses and targets) are
planned with this cost (the paper's demos are synthetic too) and inverse KKT refits the
target feature's weights with

* the **direct** map (one weight per step, 50 parameters; the exact QP),
* an **RBF** map (30 Gaussian bases over time, std 0.8 steps; the exact QP),
* the nonlinear **Gaussian** map (amplitude, mean, std; L-BFGS with random restarts),

the acceleration and rest weights being shared (one parameter each).

Metrics: the profile ``r_t = w_t / w_{acc}`` (scale free) is compared with the ground truth:
``profile_error = max_t |r_t - r^{GT}_t| / max_t r^{GT}_t``; ``mass_in_window`` is the share
of ``Σ_t r_t`` on steps 25-30; ``window`` is the first and last step with ``r_t`` at least 10%
of its peak; ``window_found`` means the peak lies in 25-30 and ``mass_in_window ≥ 0.8``.
"""

from __future__ import annotations

import time

import torch

from ..costs import SquaredFeatureCost
from ..errors import PlanNotConvergedError
from ..kkt import fit_linear, fit_nonlinear
from ..plan import plan
from ..problem import Acceleration, FinalState, Problem
from .common import new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment

__all__ = [
    "HORIZON",
    "MAPS",
    "WINDOW",
    "DemoSetup",
    "ee_distance",
    "features",
    "ground_truth_profile",
    "make_setup",
    "profile_metrics",
    "run",
]

HORIZON = 50
WINDOW = (25, 30)
"""First and last step of the ground-truth activation."""

TARGET_WEIGHT = 10.0
REST_WEIGHT = 1.0
MAPS = {
    "direct": "direct",
    "rbf": {"type": "rbf", "count": 30, "width": 0.8},
    "gaussian": {"type": "gaussian"},
}
"""Weight maps of the target feature compared in Fig. 6."""

_PLAN = {"warn": False}
_START = torch.tensor(
    [
        [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0],
        [0.3, 0.4, -0.2, -1.4, 0.1, 0.9, 0.2],
        [-0.3, 0.6, 0.2, -1.0, -0.1, 0.7, -0.2],
    ],
    dtype=torch.float64,
)
_OFFSET = torch.tensor(
    [[0.15, 0.2, 0.1], [0.1, -0.25, 0.15], [-0.1, 0.2, 0.2]], dtype=torch.float64
)


class DemoSetup:
    """The arm, the features, the scenes and the ground-truth demos of Sec. 6.2.

    Attributes:
        robot: the :class:`~torchikkt.robot.Robot` (shipped ``iiwa7``).
        features: ``[acceleration, target, rest]`` terms.
        problem: the (unconstrained) :class:`~torchikkt.problem.Problem`.
        x0: ``(3, 7)`` start poses.
        y: ``(3, 10)`` scenes: target center (3) and rest pose (7, the start pose).
        truth: the ground-truth :class:`~torchikkt.costs.SquaredFeatureCost` (direct map).
        x: ``(3, 51, 7)`` demos planned with ``truth``.
        plan_seconds: time to plan them.
    """

    def __init__(self) -> None:
        from ..robot import Robot, shipped_urdf

        self.robot = Robot(shipped_urdf("iiwa7"))
        self.features = features(self.robot)
        self.problem = Problem(HORIZON, 7, self.features, scene_dim=10)
        self.x0 = _START.clone()
        start_ee = self.robot.link_pose(self.x0, "ee")[:, :3, 3]
        self.y = torch.cat([start_ee + _OFFSET, self.x0], dim=1)
        self.truth = self.cost("direct")
        rho = torch.cat(
            [
                torch.ones(1, dtype=torch.float64),
                ground_truth_profile(),
                torch.tensor([REST_WEIGHT], dtype=torch.float64),
            ]
        )
        self.truth.set_parameter_vector(rho)
        t0 = time.perf_counter()
        res = plan(self.truth, self.problem, self.x0, self.y, _PLAN)
        self.plan_seconds = time.perf_counter() - t0
        if not res.all_converged:
            raise PlanNotConvergedError(f"the ground-truth demos did not converge: {res.status}")
        self.x = res.x

    def cost(self, target_map="direct") -> SquaredFeatureCost:
        """A cost on the features with the given map for the target feature."""
        return SquaredFeatureCost(
            self.features,
            HORIZON,
            {"acceleration": "shared", "target": target_map, "rest": "shared"},
        )

    def truth_weights(self) -> torch.Tensor:
        """Ground-truth slot weights normalized to ``Σ w = 1`` (the fit's normalization)."""
        w = self.truth.slot_weights().detach()
        return w / w.sum()


def features(robot) -> list:
    """``[acceleration, target (end effector to y[0:3]), rest (x_T to y[3:10])]``."""
    from ..robot import LinkFrame, Position, SceneSlice

    ee = LinkFrame(robot, "ee")
    return [
        Acceleration("acceleration", from_rest=True),
        Position("target", ee, target=SceneSlice(0, 3), times="all"),
        FinalState("rest", target=(3, 10)),
    ]


def ground_truth_profile() -> torch.Tensor:
    """``(50,)`` ground-truth target weights per step (relative to ``w_acc = 1``)."""
    prof = torch.zeros(HORIZON, dtype=torch.float64)
    prof[WINDOW[0] - 1 : WINDOW[1]] = TARGET_WEIGHT
    return prof


def make_setup() -> DemoSetup:
    """Build :class:`DemoSetup` (plans the ground-truth demos)."""
    return DemoSetup()


def ee_distance(setup: DemoSetup, x: torch.Tensor) -> torch.Tensor:
    """``(B, T+1)`` distance of the end effector to the target center of each scene."""
    p = setup.robot.link_pose(x, "ee")[..., :3, 3]
    return (p - setup.y[: x.shape[0], None, :3]).norm(dim=-1)


def profile_metrics(profile: torch.Tensor, truth: torch.Tensor | None = None) -> dict:
    """Compare a learned profile ``r_t`` (steps 1..T) with the ground truth.

    Args:
        profile: ``(T,)`` learned ``w_t / w_acc``.
        truth: ``(T,)`` ground truth (default :func:`ground_truth_profile`).

    Returns:
        ``profile_error``, ``mass_in_window``, ``peak`` (step), ``window`` ([first, last] step
        with ``r_t ≥ 0.1 max r``) and ``window_found``.
    """
    truth = ground_truth_profile() if truth is None else truth
    prof = profile.detach().to(torch.float64)
    err = float((prof - truth).abs().max() / truth.abs().max())
    total = float(prof.clamp(min=0).sum())
    inside = float(prof[WINDOW[0] - 1 : WINDOW[1]].clamp(min=0).sum())
    mass = inside / total if total > 0 else 0.0
    peak = int(prof.argmax()) + 1
    above = (prof >= 0.1 * prof.max()).nonzero().flatten() + 1
    window = [int(above.min()), int(above.max())] if above.numel() else [0, 0]
    found = WINDOW[0] <= peak <= WINDOW[1] and mass >= 0.8
    return {
        "profile_error": err,
        "mass_in_window": mass,
        "peak": peak,
        "window": window,
        "window_found": bool(found),
    }


def fit_map(setup: DemoSetup, name: str, x=None, *, restarts: int = 8, seed: int = 0):
    """Fit the target feature's weights with map ``name`` (one of :data:`MAPS`).

    Args:
        setup: the demos and features.
        name: ``"direct"``, ``"rbf"`` or ``"gaussian"``.
        x: demos to fit (default: the exact ones).
        restarts: random restarts of the Gaussian map's fit.
        seed: seed of those restarts.

    Returns:
        ``(cost, FitResult, profile (T,))``.
    """
    cost = setup.cost(MAPS[name])
    x = setup.x if x is None else x
    if cost.linear:
        res = fit_linear(cost, setup.problem, x, setup.y)
    else:
        res = fit_nonlinear(cost, setup.problem, x, setup.y, restarts=restarts, seed=seed)
    prof = res.feature_weights["target"] / res.feature_weights["acceleration"][0]
    return cost, res, prof


@register_experiment(
    "time-profile", "Sec. 6.2: recover a time profile with direct / RBF / Gaussian weight maps"
)
def run(
    json_path: str | None = None,
    out_dir: str = "runs/reproduce/time-profile",
    quick: bool = False,
) -> list[dict]:
    """Run Sec. 6.2: fit the three maps, print the table, write JSON rows and Fig. 6.

    Args:
        json_path: where to write the rows (``None``: nowhere).
        out_dir: folder of ``time_profile.png``.
        quick: 2 restarts of the Gaussian fit instead of 8.

    Returns:
        One row per map: ``map``, ``params`` (parameters of the target feature's map),
        ``profile_error``, ``window_found``, plus ``window``, ``peak``, ``mass_in_window``,
        ``loss`` (KKT loss), ``seconds`` and, for the Gaussian map, its ``mean`` and ``std``.
    """
    with one_thread():
        print("time-profile: planning the 3 ground-truth demos (iiwa7, T=50) ...", flush=True)
        setup = make_setup()
        print(f"  demos planned in {setup.plan_seconds:.1f} s", flush=True)
        rows, profiles = [], {}
        for name in MAPS:
            t0 = time.perf_counter()
            print(f"  fitting the {name} map ...", flush=True)
            cost, res, prof = fit_map(setup, name, restarts=2 if quick else 8)
            metrics = profile_metrics(prof)
            row = {
                "map": name,
                "params": int(cost.maps["target"].num_params),
                **metrics,
                "loss": res.loss,
                "seconds": time.perf_counter() - t0,
            }
            if name == "gaussian":
                m = cost.maps["target"]
                row["mean"] = float(m.mean.detach())
                row["std"] = float(m.log_std.detach().exp())
            rows.append(row)
            profiles[name] = prof
            print(
                f"  {name}: profile error {row['profile_error']:.3g}, window found "
                f"{row['window_found']} ({row['seconds']:.2f} s)",
                flush=True,
            )
        dist = ee_distance(setup, setup.x)[:, WINDOW[0] : WINDOW[1] + 1]
        print_table(
            rows,
            [
                "map",
                "params",
                "profile_error",
                "window_found",
                "window",
                "peak",
                "mass_in_window",
                "loss",
                "seconds",
            ],
            title="Sec. 6.2 (Fig. 6): time profile of the target cost, 7-DoF arm, 3 demos, T=50",
        )
        print(
            f"demos: PLANNED with the ground-truth cost (as in the paper, synthetic) in "
            f"{setup.plan_seconds:.1f} s; end effector within {float(dist.max()) * 1e3:.2f} mm "
            f"of the target on steps {WINDOW[0]}-{WINDOW[1]}; profile r_t = w_t / w_acc; "
            f"window = steps with r_t >= 10% of its peak; found = peak in {WINDOW[0]}-"
            f"{WINDOW[1]} and >= 80% of the profile's mass there.",
            flush=True,
        )
        write_rows(json_path, rows)
        _figure(profiles, f"{out_dir}/time_profile.png")
        return rows


def _figure(profiles: dict, path: str) -> None:
    fig, ax = new_figure(1, 1, figsize=(7, 3.8))
    steps = torch.arange(1, HORIZON + 1)
    ax.step(steps, ground_truth_profile(), "g-", where="mid", lw=2.5, label="ground truth")
    if "direct" in profiles:
        ax.plot(steps, profiles["direct"], "ko", ms=4, label="direct (50)")
    if "gaussian" in profiles:
        ax.plot(steps, profiles["gaussian"], "r-", lw=1.8, label="Gaussian (3)")
    if "rbf" in profiles:
        ax.plot(steps, profiles["rbf"], "b-", lw=1.8, label="RBF (30, std 0.8)")
    ax.axvspan(WINDOW[0] - 0.5, WINDOW[1] + 0.5, color="g", alpha=0.08)
    ax.set_xlabel("time step t")
    ax.set_ylabel("weight of the target feature / w_acc")
    ax.set_title("learned time profiles (Fig. 6)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)


if __name__ == "__main__":  # pragma: no cover
    run()

"""Paper Sec. 6.3 (Fig. 7): inverse KKT on demonstrations with Gaussian noise.

The exact demos of Sec. 6.2 (:mod:`torchikkt.reproduce.time_profile`: 7-DoF arm, ``T = 50``,
target weights on steps 25-30, direct map) get i.i.d. Gaussian noise of standard deviation
``σ`` (radians) on every joint of ``x_{1:T}`` (the start ``x_0`` stays exact). For each ``σ`` and
seed the weights are re-estimated and the motions re-planned (from the noisy demos as the
initial guess) with them. Two estimators:

* ``ikkt`` (the paper): the exact QP of the KKT loss ``Σ_d ‖∇ₓf(x̂_d; w)‖²``.
* ``gls`` (ours, beyond the paper): the KKT residual measured in trajectory space,
  ``Σ_d ‖H_d^{-1} ∇ₓf(x̂_d; w)‖²`` with ``H_d`` the exact Hessian of ``f`` at the demo under the
  estimated weights (feasible generalized least squares, :func:`~torchikkt.kkt.fit_gls`).

Why the paper's estimator breaks: to first order ``∇f(x̂) = ∇f(x) + H ε``, so
``E‖∇f(x̂; w)‖² = ‖∇f(x; w)‖² + σ² tr(H(w)ᵀ H(w))``: the noise term grows with the weights
of high-curvature features (here the acceleration term, whose gradient is a 4th difference
of the noisy trajectory), so the fit shrinks them (an errors-in-variables bias). The
Newton-step residual ``H⁻¹∇f(x̂) ≈ H⁻¹∇f(x) + ε`` carries noise that does not depend on ``w``
to first order (generalized least squares with the residual's covariance ``σ² H Hᵀ``); it is
the linearization of the trajectory misfit ``‖x*(w) - x̂‖²``.

Metrics per ``σ`` (over seeds; the paper used 100 seeds, we use fewer and say so):
``param_error`` = median over seeds of ``‖ρ/ρ_acc - ρ^{GT}‖₁ / ‖ρ^{GT}‖₁`` (all 52 map parameters
in units of the acceleration weight), ``success_rate`` = share of (seed, scene) plans whose
end effector comes within 1 cm of the target on steps 25-30 (the paper's criterion), and
``trajectory_error`` = median RMS joint-space distance (rad) of the plans to the noise-free
demos.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from ..costs import SquaredFeatureCost
from ..kkt import fit_gls, fit_linear
from ..plan import plan
from .common import new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment
from .time_profile import WINDOW, DemoSetup, ee_distance, make_setup

__all__ = ["SIGMAS", "run"]

SIGMAS = (0.0, 1e-6, 3e-6, 1e-5, 2e-5, 5e-5, 1e-4, 3e-4, 1e-3)
"""Noise levels (rad) of the full run."""

SUCCESS_RADIUS = 0.01
"""The task succeeds when the end effector comes this close (m) to the target in 25-30."""

_PLAN = {"warn": False, "max_iterations": 150}


def param_error(cost: SquaredFeatureCost, truth: SquaredFeatureCost) -> float:
    """``‖ρ/ρ_acc - ρ^{GT}/ρ^{GT}_acc‖₁ / ‖ρ^{GT}/ρ^{GT}_acc‖₁`` (``inf`` if ``ρ_acc = 0``)."""
    rho = cost.parameter_vector()
    gt = truth.parameter_vector()
    gt = gt / gt[0]
    if not float(rho[0]) > 0:
        return math.inf
    return float((rho / rho[0] - gt).abs().sum() / gt.abs().sum())


def _evaluate(setup: DemoSetup, cost: SquaredFeatureCost, init: torch.Tensor):
    res = plan(cost, setup.problem, init, setup.y, _PLAN)  # warn=False: failures are counted
    dist = ee_distance(setup, res.x)[:, WINDOW[0] : WINDOW[1] + 1].min(dim=1).values
    ok = (dist <= SUCCESS_RADIUS) & torch.isfinite(dist)
    diff = (res.x - setup.x)[:, 1:]
    rms = float(diff.pow(2).sum(-1).mean().sqrt())
    return ok.tolist(), rms if math.isfinite(rms) else math.inf


def _fit(setup: DemoSetup, variant: str, xn: torch.Tensor) -> SquaredFeatureCost:
    cost = setup.cost("direct")
    if variant == "gls":
        fit_gls(cost, setup.problem, xn, setup.y)
    else:
        fit_linear(cost, setup.problem, xn, setup.y, check_feasibility=False)  # noisy on purpose
    return cost


@register_experiment("noise", "Sec. 6.3: noisy demos; IKKT against a GLS variant")
def run(
    json_path: str | None = None, out_dir: str = "runs/reproduce/noise", quick: bool = False
) -> list[dict]:
    """Run Sec. 6.3 for both estimators: print the table, write JSON rows and Fig. 7.

    Args:
        json_path: where to write the rows (``None``: nowhere).
        out_dir: folder of ``noise.png``.
        quick: ``σ ∈ {0, 2e-5}`` and one seed (full: :data:`SIGMAS`, 8 seeds).

    Returns:
        One row per ``(variant, σ)``: ``variant``, ``sigma``, ``param_error`` (median over
        seeds), ``param_error_max``, ``success_rate``, ``trajectory_error`` (median, rad),
        ``seeds`` and ``seconds``.
    """
    with one_thread():
        return _run(json_path, out_dir, quick)


def _run(json_path, out_dir, quick) -> list[dict]:
    setup = make_setup()
    sigmas = (0.0, 2e-5) if quick else SIGMAS
    seeds = 1 if quick else 8
    base = [
        torch.randn(
            setup.x[:, 1:].shape, generator=torch.Generator().manual_seed(s), dtype=torch.float64
        )
        for s in range(seeds)
    ]
    rows = []
    for variant in ("ikkt", "gls"):
        for sigma in sigmas:
            t0 = time.perf_counter()
            errs, oks, rms = [], [], []
            for s in range(seeds if sigma > 0 else 1):
                xn = setup.x.clone()
                xn[:, 1:] = xn[:, 1:] + sigma * base[s]
                try:
                    cost = _fit(setup, variant, xn)
                except Exception:  # a failed QP counts as a failed run
                    errs.append(math.inf)
                    oks += [False] * setup.x.shape[0]
                    rms.append(math.inf)
                    continue
                errs.append(param_error(cost, setup.truth))
                ok, r = _evaluate(setup, cost, xn)
                oks += ok
                rms.append(r)
            rows.append(
                {
                    "variant": variant,
                    "sigma": sigma,
                    "param_error": float(np.median(errs)),
                    "param_error_max": float(np.max(errs)),
                    "success_rate": sum(oks) / len(oks),
                    "trajectory_error": float(np.median(rms)),
                    "seeds": len(errs),
                    "seconds": time.perf_counter() - t0,
                }
            )
            r = rows[-1]
            print(
                f"  {variant} sigma={sigma:g}: param error {r['param_error']:.3g}, success "
                f"{r['success_rate']:.2f} ({r['seconds']:.1f} s)",
                flush=True,
            )
    print_table(
        rows,
        [
            "variant",
            "sigma",
            "param_error",
            "param_error_max",
            "success_rate",
            "trajectory_error",
            "seeds",
            "seconds",
        ],
        digits=3,
        title="Sec. 6.3 (Fig. 7): noisy demos of Sec. 6.2, direct map",
    )
    print(
        f"demos: the PLANNED exact demos of Sec. 6.2 plus Gaussian noise on x_1..x_T; "
        f"{seeds} seed(s) per sigma (the paper: 100); param_error = median relative L1 error "
        f"of the map parameters in units of the acceleration weight; success = end effector "
        f"within {SUCCESS_RADIUS * 100:.0f} cm of the target on steps {WINDOW[0]}-{WINDOW[1]} "
        f"after planning with the estimate; the paper reports failures above sigma = 2e-5.",
        flush=True,
    )
    write_rows(json_path, rows)
    _figure(rows, f"{out_dir}/noise.png")
    return rows


def _figure(rows: list[dict], path: str) -> None:
    fig, axes = new_figure(1, 2, figsize=(11, 4))
    colors = {"ikkt": "C0", "gls": "C2"}
    labels = {"ikkt": "IKKT (paper)", "gls": "IKKT, Newton-step residual (ours)"}
    for variant in ("ikkt", "gls"):
        sel = [r for r in rows if r["variant"] == variant and r["sigma"] > 0]
        if not sel:
            continue
        s = [r["sigma"] for r in sel]
        for ax, key in ((axes[0], "param_error"), (axes[1], "trajectory_error")):
            vals = [r[key] if math.isfinite(r[key]) else np.nan for r in sel]
            ax.plot(s, vals, "-", color=colors[variant], label=labels[variant])
            for si, v, r in zip(s, vals, sel):
                ok = r["success_rate"] >= 1.0
                ax.plot(
                    si,
                    v,
                    "o" if ok else "x",
                    color="g" if ok else "r",
                    ms=7,
                    mfc="none" if ok else None,
                )
    for ax, lab in (
        (axes[0], "parameter error (relative L1)"),
        (axes[1], "trajectory error (RMS rad)"),
    ):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("noise sigma (rad)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
        ax.axvline(2e-5, color="k", ls=":", lw=1)
    axes[0].legend(fontsize=8)
    axes[0].set_title("o: all plans reach the target (1 cm), x: some fail")
    save_figure(fig, path)


if __name__ == "__main__":  # pragma: no cover
    run()

"""Black-box inverse optimal control (paper Sec. 5.2 and Fig. 11): CMA-ES around the planner.

The outer loop is CMA-ES (Hansen & Ostermeier 2001, the ``cma`` package) over the cost's
parameters; each candidate is evaluated by planning every demonstrated scene with the
forward planner (:func:`torchikkt.plan.plan`) and scoring the squared distance to the
demonstrations,

.. math::

    F(\\rho) = \\sum_d \\sum_t \\lVert x_t^{(d)}(\\rho) - \\hat x_t^{(d)} \\rVert^2 .

It needs no gradients and no optimality conditions, only many forward solves, which is what
makes it slow next to inverse KKT. CMA-ES has no notion of ``w ≥ 0``; here it searches
``z = log ρ`` so that every candidate is a valid cost (the weight maps must have
non-negative matrices ``A``), and each candidate is normalized to ``Σ w = 1`` before
planning.

``cma`` is an optional dependency: ``pip install 'torchikkt[baselines]'``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, IKKTError, MissingDependencyError, ShapeError
from ..plan import PlanOptions, plan
from ..problem.problem import Problem

__all__ = ["BlackBoxResult", "MissingDependencyError", "fit_blackbox"]


def _import_cma():
    try:
        import cma
    except ImportError as err:
        raise MissingDependencyError(
            "fit_blackbox needs the optional package 'cma' (CMA-ES); install it with "
            "pip install 'torchikkt[baselines]' (or: pip install cma)"
        ) from err
    return cma


@dataclass
class BlackBoxResult:
    """Result of :func:`fit_blackbox`.

    Attributes:
        weights: ``(E,)`` slot weights of the best candidate, ``Σ w = 1``.
        rho: ``(Q,)`` its map parameters (the same normalization).
        fitness: its fitness ``Σ_d Σ_t ‖x_t - x̂_t‖²``.
        fitness_history: best fitness so far after each completed CMA generation.
        evaluations: candidates evaluated (each one plans all demonstrated scenes).
        iterations: completed CMA generations (the outer iterations).
        seconds: wall time.
        stop_reason: ``"budget_seconds"``, ``"max_evaluations"`` or CMA's own criterion
            (e.g. ``"tolfun"``).
        x: ``(D, T+1, n)`` the best candidate's plans of the demonstrated scenes.
        trace: per evaluation ``{"evaluation", "seconds", "fitness", "best"}``.
    """

    weights: torch.Tensor
    rho: torch.Tensor
    fitness: float
    fitness_history: list[float]
    evaluations: int
    iterations: int
    seconds: float
    stop_reason: str
    x: torch.Tensor | None = field(default=None, repr=False)
    trace: list[dict[str, float]] = field(default_factory=list, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the weight vectors)."""
        return {
            "fitness": self.fitness,
            "evaluations": self.evaluations,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "stop_reason": self.stop_reason,
            "fitness_history": self.fitness_history,
        }


def _check(cost: SquaredFeatureCost, problem: Problem, x: torch.Tensor, y: torch.Tensor):
    if not isinstance(cost, SquaredFeatureCost) or not cost.linear:
        raise ConfigError(
            "fit_blackbox needs a SquaredFeatureCost with linear weight maps (w = A ρ)"
        )
    a = cost.weight_matrix()
    if a.nnz and a.data.min() < 0:
        raise ConfigError(
            "fit_blackbox searches log ρ, which keeps w = A ρ ≥ 0 only for weight maps with "
            "non-negative A; this cost has negative entries in A"
        )
    problem.check_inputs(x, y)
    return a


def _settings(
    q_count: int,
    budget_seconds: float,
    max_evaluations: int | None,
    initial: torch.Tensor | None,
    plan_options: PlanOptions | Mapping[str, Any] | None,
) -> tuple[torch.Tensor, PlanOptions]:
    """The checked initial ``ρ`` and the inner planner's options (without warnings)."""
    if not budget_seconds > 0:
        raise ConfigError(f"budget_seconds must be > 0, got {budget_seconds}")
    if max_evaluations is not None and max_evaluations < 1:
        raise ConfigError(f"max_evaluations must be ≥ 1 or None, got {max_evaluations}")
    rho0 = torch.ones(q_count, dtype=torch.float64) if initial is None else torch.as_tensor(initial)
    rho0 = rho0.to(torch.float64).reshape(-1)
    if rho0.numel() != q_count or not bool((rho0 > 0).all()):
        raise ShapeError(f"initial must be {q_count} positive parameters, got {tuple(rho0.shape)}")
    if plan_options is None:
        return rho0, PlanOptions(warn=False)
    return rho0, PlanOptions.from_dict(
        {**PlanOptions.coerce(plan_options).to_dict(), "warn": False}
    )


@dataclass
class _Search:
    """The CMA-ES loop of :func:`fit_blackbox` under its budget: the best candidate, the
    trace of every evaluation, and why it stopped."""

    fitness: Callable[[np.ndarray], tuple[float, torch.Tensor | None]]
    start: float
    budget_seconds: float
    max_evaluations: int | None
    progress: Callable[[dict[str, float]], None] | None
    best_z: np.ndarray = field(default_factory=lambda: np.zeros(0))
    best_f: float = math.inf
    best_x: torch.Tensor | None = None
    history: list[float] = field(default_factory=list)
    trace: list[dict[str, float]] = field(default_factory=list)
    evaluations: int = 0
    generations: int = 0
    stop: str = ""

    def _out_of_budget(self) -> bool:
        elapsed = time.perf_counter() - self.start
        if self.evaluations and elapsed * (1.0 + 1.0 / self.evaluations) > self.budget_seconds:
            self.stop = "budget_seconds"  # the next evaluation (of mean length) would overrun
            return True
        if self.max_evaluations is not None and self.evaluations >= self.max_evaluations:
            self.stop = "max_evaluations"
            return True
        return False

    def _evaluate(self, z: np.ndarray) -> float:
        f, planned = self.fitness(z)
        self.evaluations += 1
        if f < self.best_f:
            self.best_f, self.best_z, self.best_x = f, np.array(z), planned
        self.trace.append(
            {
                "evaluation": self.evaluations,
                "seconds": time.perf_counter() - self.start,
                "fitness": f if math.isfinite(f) else float("nan"),
                "best": self.best_f,
            }
        )
        if self.progress is not None:
            self.progress(self.trace[-1])
        return f

    def run(self, es) -> None:
        while not self.stop:
            if es.stop():
                self.stop = ",".join(sorted(es.stop()))
                break
            candidates = es.ask()
            values = []
            for z in candidates:
                if self._out_of_budget():
                    break
                values.append(self._evaluate(z))
            if self.stop:
                break
            finite = [v for v in values if math.isfinite(v)]
            worst = 10.0 * max(finite) if finite else 1e300
            es.tell(candidates, [v if math.isfinite(v) else worst for v in values])
            self.generations += 1
            self.history.append(self.best_f)


def fit_blackbox(
    cost: SquaredFeatureCost,
    problem: Problem,
    demos_x: torch.Tensor,
    demos_y: torch.Tensor | None = None,
    *,
    budget_seconds: float = 600.0,
    max_evaluations: int | None = None,
    sigma0: float = 1.0,
    seed: int = 0,
    popsize: int | None = None,
    initial: torch.Tensor | None = None,
    plan_options: PlanOptions | Mapping[str, Any] | None = None,
    progress: Callable[[dict[str, float]], None] | None = None,
) -> BlackBoxResult:
    """Fit a cost's weights by CMA-ES with the forward planner in the loop.

    Every candidate ``ρ = exp(z)`` is normalized to ``Σ w = 1`` and used to plan all
    demonstrated scenes from their start states ``demos_x[:, 0]`` (the planner's usual
    initial guess: the start state repeated); its fitness is the summed squared distance of
    the plans to the demonstrations. The run stops when the next evaluation would exceed
    ``budget_seconds`` (predicted from the mean evaluation time), after
    ``max_evaluations``, or when CMA-ES stops by itself. The best candidate is written into
    ``cost``.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` with linear, non-negative
            weight maps (updated in place).
        problem: horizon, state size and constraints.
        demos_x: ``(D, T+1, n)`` demonstrations.
        demos_y: ``(D, p)`` their scenes (``None``: ``p = 0``).
        budget_seconds: wall-time budget.
        max_evaluations: most candidates to evaluate (``None``: no limit).
        sigma0: initial CMA step size in ``log ρ``.
        seed: seed of CMA-ES's sampling.
        popsize: CMA population size (``None``: CMA's default ``4 + 3 ln Q``).
        initial: initial ``ρ (Q,)``, positive (``None``: all ones, i.e. equal weights).
        plan_options: options of the inner planner (``None``: defaults without warnings).
        progress: called after every evaluation with its trace entry (``evaluation``,
            ``seconds``, ``fitness``, ``best``; a run can take minutes).

    Returns:
        A :class:`BlackBoxResult`.

    Raises:
        MissingDependencyError: ``cma`` is not installed.
        ConfigError: a nonlinear or signed weight map, a bad budget or initial point.
        ShapeError: demos that do not fit the problem.
    """
    cma = _import_cma()
    start = time.perf_counter()
    x = torch.as_tensor(demos_x).to(torch.float64)
    y = x.new_zeros(x.shape[0], 0) if demos_y is None else torch.as_tensor(demos_y).to(x)
    a = _check(cost, problem, x, y)
    rho0, opts = _settings(a.shape[1], budget_seconds, max_evaluations, initial, plan_options)
    col_sums = np.asarray(a.sum(axis=0)).ravel()

    def normalized(z: np.ndarray) -> np.ndarray:
        rho = np.exp(np.clip(z, -700.0, 700.0))
        return rho / float(col_sums @ rho)

    def fitness(z: np.ndarray) -> tuple[float, torch.Tensor | None]:
        cost.set_parameter_vector(torch.as_tensor(normalized(z)))
        try:
            res = plan(cost, problem, x[:, 0], y, opts)
        except (IKKTError, RuntimeError, ValueError):
            return math.inf, None
        value = float((res.x - x).pow(2).sum())
        return (value, res.x) if math.isfinite(value) else (math.inf, None)

    # seed + 1: cma takes 0 as "seed from the clock"
    options: dict[str, Any] = {"seed": int(seed) + 1, "verbose": -9, "verb_log": 0, "verb_disp": 0}
    options["maxfevals"] = math.inf if max_evaluations is None else int(max_evaluations)
    if popsize is not None:
        options["popsize"] = int(popsize)
    es = cma.CMAEvolutionStrategy(np.log(rho0.numpy()), float(sigma0), options)
    search = _Search(
        fitness, start, budget_seconds, max_evaluations, progress, best_z=np.log(rho0.numpy())
    )
    search.run(es)
    best_z, best_f, best_x = search.best_z, search.best_f, search.best_x
    rho = torch.as_tensor(normalized(best_z))
    cost.set_parameter_vector(rho)
    with torch.no_grad():
        weights = cost.slot_weights().detach().clone()
    return BlackBoxResult(
        weights=weights,
        rho=rho,
        fitness=best_f,
        fitness_history=search.history,
        evaluations=search.evaluations,
        iterations=search.generations,
        seconds=time.perf_counter() - start,
        stop_reason=search.stop,
        x=best_x,
        trace=search.trace,
    )

"""Feature discovery: which candidate features can explain the training demos.

Where the demonstrator's cost is not built from the features one has, an exact fit of a
fixed feature set leaves a residual, and its weights pile onto whatever term is cheapest
to move. :func:`select_features` searches a candidate library
(:func:`torchikkt.robot.feature_library`) by forward selection on the training demos only:
starting from ``base``, it adds the candidate whose exact fit (after the feature design of
Sec. 3.4, :func:`~torchikkt.kkt.design_cost`) has the smallest KKT loss, and stops when the
loss is within ``rtol`` of the whole library's, when it is at rounding level (``exact_rtol``
times the first set's), or when no candidate lowers it by more than ``min_gain``. A
backward pass then drops every feature whose removal keeps the loss within those bounds (a
greedy early pick that a later one made redundant). Every step of the search is kept
(:attr:`FeatureSelection.path`), so the report says how well each candidate set can fit the
demos.

The greedy search can be trapped by a proxy: in the transfer experiment's ``ikkt-links``
(a teacher keeping the iiwa7's elbow above the table) its first pick is the clearance of
``link_7``, next to the tool, which with per-step weights stands in for the tool's hover and
orientation and fits the demos to 1e-10; after it no single addition lowers the loss by
``min_gain``, and its plans of new scenes are 0.7 rad off. So a second search runs beside it
(``strategy="both"``, the default): the **ranked** search fits the whole library once and adds
the candidates in the order of their weight there. With ``w ≥ 0`` and ``Σ w = 1`` that fit
is sparse like a lasso's -- the terms the demos need carry the weight, proxies little (there:
the elbow's clearance, the tool's clearances, jerk and the orientation carry 99.8 %) -- and
the same stopping rule and backward pass follow. An arbiter keeps one of the two searches'
sets: the smaller KKT loss, where losses within ``rtol`` of the library's or at rounding
level tie and the fewer parameters win. With ``validation`` (a
:class:`~torchikkt.kkt.PlannedValidation`) it compares them first by what the cost is for,
the held-out planned error (:func:`~torchikkt.kkt.planned.planned_error`: each fold of the
training demos planned with the set fitted on the other folds, against its demos).

The loss compared is the exact fit's ``Σ_d ‖∇ₓL⁽ᵈ⁾‖²`` at weights normalized to ``Σ w = 1``
(:attr:`~torchikkt.kkt.FitResult.loss`): sets of different sizes are compared on the same
normalization. Ties go to the candidate listed first, so the result does not depend on
floating-point noise in the last bits of two equal losses (``tie_rtol``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from ..costs import SquaredFeatureCost
from ..errors import ConfigError, QPSolveError
from ..fit_options import FitOptions
from ..problem import Problem, Term
from .design import Design, design_cost
from .exact import fit_linear
from .planned import PlannedValidation, planned_error
from .result import FitResult

__all__ = ["FeatureSelection", "SelectionStep", "select_features"]


@dataclass(frozen=True)
class SelectionStep:
    """One candidate set tried by :func:`select_features`.

    Attributes:
        features: its feature names, in the order added.
        loss: the exact fit's KKT loss at ``Σ w = 1``.
        parameters: learned parameters after the feature design.
        status: the fit's status.
        planned: with a planned validation, the median over the training demos of the
            joint RMSE between each demo and its plan with the set fitted without its fold
            (:func:`~torchikkt.kkt.planned.planned_error`); None where not planned.
        planned_errors: those RMSEs per training demo (empty where not planned).
    """

    features: tuple[str, ...]
    loss: float
    parameters: int
    status: str
    planned: float | None = None
    planned_errors: tuple[float, ...] = ()


@dataclass
class FeatureSelection:
    """The result of :func:`select_features`.

    Attributes:
        chosen: the selected feature names.
        design: the :class:`~torchikkt.kkt.Design` of the selected set (its ``cost`` holds
            the fitted weights).
        fit: the exact fit of the selected set.
        problem: the problem with the selected features and the given constraints.
        library: the fit of the whole library (the best any subset can do).
        path: the set chosen at each step of the search that gave ``chosen`` (first the
            base, then the additions, then the backward removals).
        tried: every set tried, in order.
        seconds: wall time of the search.
        strategy: the search that gave ``chosen``: ``"forward"`` or ``"ranked"``.
        finalists: search -> the set it ended with (with its ``planned`` error where a
            planned validation compared them): what the arbiter chose from.
    """

    chosen: tuple[str, ...]
    design: Design
    fit: FitResult
    problem: Problem
    library: SelectionStep
    path: list[SelectionStep]
    tried: list[SelectionStep] = field(default_factory=list)
    seconds: float = 0.0
    strategy: str = "forward"
    finalists: dict[str, SelectionStep] = field(default_factory=dict)

    def table(self) -> str:
        """The search path as a text table: loss, planned error (with a planned validation)
        and parameters per step."""
        lines = [f"{'loss':>12}  {'planned':>9}  {'params':>6}  features", "-" * 72]
        for step in [*self.path, self.library]:
            label = "+ ".join(step.features) if step is not self.library else "(whole library)"
            planned = "" if step.planned is None else f"{step.planned:.3g}"
            lines.append(f"{step.loss:12.4e}  {planned:>9}  {step.parameters:6d}  {label}")
        for name, step in self.finalists.items():
            planned = "" if step.planned is None else f"{step.planned:.3g}"
            mark = "*" if name == self.strategy else " "
            label = f"{mark} {name} search: " + "+ ".join(step.features)
            lines.append(f"{step.loss:12.4e}  {planned:>9}  {step.parameters:6d}  {label}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "chosen": list(self.chosen),
            "library_loss": self.library.loss,
            "path": [
                {
                    "features": list(s.features),
                    "loss": s.loss,
                    "parameters": s.parameters,
                    "planned": s.planned,
                    "planned_errors": list(s.planned_errors),
                }
                for s in self.path
            ],
            "tried": len(self.tried),
            "seconds": self.seconds,
            "strategy": self.strategy,
            "finalists": {
                name: {
                    "features": list(s.features),
                    "loss": s.loss,
                    "parameters": s.parameters,
                    "planned": s.planned,
                    "planned_errors": list(s.planned_errors),
                }
                for name, s in self.finalists.items()
            },
        }


@dataclass
class _Fits:
    """The exact fits of candidate sets on the training demos (one per set tried)."""

    terms: dict[str, Term]
    maps: dict[str, str]
    template: Problem
    x: torch.Tensor
    y: torch.Tensor
    options: FitOptions
    tried: list[SelectionStep] = field(default_factory=list)
    scored: dict[tuple[str, ...], SelectionStep] = field(default_factory=dict)

    def step(self, names: Sequence[str]) -> SelectionStep:
        """The fit of the set ``names`` (recorded in :attr:`tried`); a set whose QP PIQP
        does not solve (a tried set may be badly conditioned: e.g. several members of a
        family whose nonnegative combinations include a flat cost) scores ``inf`` with
        status ``"qp_failed"``, so the search goes on without it."""
        try:
            step = self.fit(names)[0]
        except QPSolveError:
            step = SelectionStep(tuple(names), math.inf, 0, "qp_failed")
        self.tried.append(step)
        return step

    def fit(
        self, names: Sequence[str], final: bool = False
    ) -> tuple[SelectionStep, Design, FitResult, Problem]:
        terms = [self.terms[n] for n in names]
        t = self.template
        problem = Problem(
            t.horizon, t.state_dim, terms, t.equalities, t.inequalities, scene_dim=t.scene_dim
        )
        # a tried set's fit is expected to be poor: only the chosen set's fit warns
        design = design_cost(problem, self.x, self.y, {n: self.maps[n] for n in names})
        opts = self.options
        if not final:
            opts = opts.replace(check_minima=False, warn=False)
        result = fit_linear(design.cost, problem, self.x, self.y, options=opts)
        step = SelectionStep(tuple(names), float(result.loss), design.parameters, result.status)
        return step, design, result, problem

    def fit_on(self, names: Sequence[str], demos: list[int]) -> tuple[SquaredFeatureCost, Problem]:
        """The set ``names`` designed and fitted on the training demos ``demos`` only."""
        t, idx = self.template, torch.tensor(demos)
        problem = Problem(
            t.horizon,
            t.state_dim,
            [self.terms[n] for n in names],
            t.equalities,
            t.inequalities,
            scene_dim=t.scene_dim,
        )
        x, y = self.x[idx], self.y[idx]
        design = design_cost(problem, x, y, {n: self.maps[n] for n in names})
        opts = self.options.replace(check_minima=False, warn=False)
        fit_linear(design.cost, problem, x, y, options=opts)
        return design.cost, problem

    def planned(self, step: SelectionStep, spec: PlannedValidation) -> SelectionStep:
        """``step`` with its held-out planned error (computed once per set)."""
        key = step.features
        if key not in self.scored:
            score = planned_error(step.features, self.fit_on, self.x, self.y, spec)
            self.scored[key] = replace(step, planned=score.median, planned_errors=score.errors)
        return self.scored[key]


def _library(candidates: Sequence, base: Sequence[str]) -> tuple[dict[str, Term], dict[str, str]]:
    """The candidates' terms and weight maps by name (checked)."""
    if not candidates:
        raise ConfigError("select_features needs at least one candidate feature")
    terms = {c.term.name: c.term for c in candidates}
    if len(terms) != len(candidates):
        raise ConfigError("select_features: candidate names must be unique")
    maps = {c.term.name: c.weights for c in candidates}
    bad = {k: v for k, v in maps.items() if v not in ("shared", "direct")}
    if bad:
        raise ConfigError(f"select_features: weight maps must be 'shared' or 'direct', got {bad}")
    missing = [b for b in base if b not in terms]
    if missing:
        raise ConfigError(f"select_features: base features {missing} are not candidates")
    return terms, maps


def _forward(
    fits: _Fits,
    chosen: list[str],
    path: list[SelectionStep],
    library: SelectionStep,
    limit: int,
    rtol: float,
    min_gain: float,
    tie_rtol: float,
    exact_rtol: float,
) -> tuple[list[str], float]:
    """Add the best candidate while it helps; the chosen names and the exact-fit floor."""
    floor = 0.0
    while len(chosen) < limit:
        current = path[-1].loss if path else float("inf")
        if path and current <= max(rtol * library.loss, floor):
            break
        best: SelectionStep | None = None
        for name in fits.terms:
            if name in chosen:
                continue
            step = fits.step([*chosen, name])
            if best is None or step.loss < best.loss * (1.0 - tie_rtol):
                best = step
        if best is None or (path and best.loss > (1.0 - min_gain) * current):
            break
        chosen = list(best.features)
        path.append(best)
        if len(path) == 1 or floor == 0.0:
            floor = exact_rtol * path[0].loss
    return chosen, floor


def _backward(
    fits: _Fits,
    chosen: list[str],
    path: list[SelectionStep],
    base: Sequence[str],
    bound: float,
    tie_rtol: float,
) -> list[str]:
    """Drop what a later addition made redundant (a greedy first pick, e.g. velocity
    standing in for acceleration before the feature that needs it was added), while the
    loss stays within ``bound``."""
    while True:
        best: SelectionStep | None = None
        for name in chosen:
            if name in base:
                continue
            rest = [n for n in chosen if n != name]
            if not rest:
                continue
            step = fits.step(rest)
            if step.loss <= bound and (best is None or step.loss < best.loss * (1 - tie_rtol)):
                best = step
        if best is None:
            return chosen
        chosen = list(best.features)
        path.append(best)


def _ranked(
    fits: _Fits,
    chosen: list[str],
    path: list[SelectionStep],
    weights: Mapping[str, float],
    limit: int,
    bound: Callable[[list[SelectionStep]], float],
) -> list[str]:
    """Add the candidates in the order of their weight in the whole library's fit until the
    loss is within ``bound(path)`` (the library's nonnegative weights with ``Σ w = 1`` are
    sparse like a lasso's: the terms the demos need carry them, proxies little)."""
    order = sorted(
        (n for n in fits.terms if n not in chosen and weights.get(n, 0.0) > 0.0),
        key=lambda n: -weights[n],
    )
    for name in order:
        if len(chosen) >= limit or (path and path[-1].loss <= bound(path)):
            break
        chosen = [*chosen, name]
        path.append(fits.step(chosen))
    return chosen


def _lower(a: float, b: float, tie_rtol: float) -> bool:
    return a < b * (1.0 - tie_rtol)


def _arbiter(
    fits: _Fits,
    finalists: list[SelectionStep],
    bound: float,
    validation: PlannedValidation | None,
    tie_rtol: float,
) -> int:
    """The index of the finalist to keep. With a validation (each finalist then gets its
    ``planned`` entry) the smallest held-out planned error first (errors at most its
    ``atol`` tie); then the smallest KKT loss (losses within ``bound``, the rounding level or
    ``rtol`` of the library's, tie); then the fewest parameters; then the first."""
    if validation is not None:
        for i, step in enumerate(finalists):
            finalists[i] = fits.planned(step, validation)
    atol = validation.atol if validation is not None else 0.0

    def keys(step: SelectionStep) -> tuple[float, float, float]:
        planned = 0.0 if step.planned is None or step.planned <= atol else step.planned
        return (planned, 0.0 if step.loss <= bound else step.loss, float(step.parameters))

    best = 0
    for i in range(1, len(finalists)):
        for new, old in zip(keys(finalists[i]), keys(finalists[best])):
            if _lower(new, old, tie_rtol):
                best = i
                break
            if _lower(old, new, tie_rtol):
                break
    return best


@dataclass(frozen=True)
class _Rules:
    """The stopping rules and ties of the search (the keywords of :func:`select_features`)."""

    base: tuple[str, ...]
    limit: int
    rtol: float
    min_gain: float
    tie_rtol: float
    exact_rtol: float


def _forward_path(
    fits: _Fits, library: SelectionStep, rules: _Rules
) -> tuple[list[str], list[SelectionStep]]:
    """The greedy forward search with its backward pass (the chosen names, the path)."""
    chosen, path = list(rules.base), []
    if chosen:
        path.append(fits.step(chosen))
    chosen, floor = _forward(
        fits,
        chosen,
        path,
        library,
        rules.limit,
        rules.rtol,
        rules.min_gain,
        rules.tie_rtol,
        rules.exact_rtol,
    )
    if path:
        bound = max(rules.rtol * library.loss, floor, (1.0 + rules.min_gain) * path[-1].loss)
        chosen = _backward(fits, chosen, path, rules.base, bound, rules.tie_rtol)
    return chosen, path


def _ranked_path(
    fits: _Fits, library: SelectionStep, weights: Mapping[str, float], rules: _Rules
) -> tuple[list[str], list[SelectionStep]]:
    """The candidates in the order of their weight in the library's fit, then the backward
    pass (the chosen names, the path)."""
    chosen, path = list(rules.base), []
    if chosen:
        path.append(fits.step(chosen))

    def bound(p: list[SelectionStep]) -> float:
        return max(rules.rtol * library.loss, rules.exact_rtol * p[0].loss)

    chosen = _ranked(fits, chosen, path, weights, rules.limit, bound)
    if path:
        within = max(bound(path), (1.0 + rules.min_gain) * path[-1].loss)
        chosen = _backward(fits, chosen, path, rules.base, within, rules.tie_rtol)
    return chosen, path


STRATEGIES = ("both", "forward", "ranked")
"""The search strategies of :func:`select_features`."""


def select_features(
    candidates: Sequence,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    base: Sequence[str] = (),
    rtol: float = 10.0,
    min_gain: float = 0.05,
    max_features: int | None = None,
    nonneg: bool | None = None,
    tie_rtol: float = 1e-9,
    exact_rtol: float = 1e-12,
    strategy: str = "both",
    validation: PlannedValidation | None = None,
) -> FeatureSelection:
    """Select features from a candidate library on the training demos: the forward and the
    ranked searches and the arbiter between them (see the module docstring).

    Args:
        candidates: the library, objects with ``term`` (a :class:`~torchikkt.problem.Term`)
            and ``weights`` (``"shared"`` or ``"direct"``), e.g. from
            :func:`torchikkt.robot.feature_library`.
        problem: the horizon, state size, scene size and constraints (its features are
            not used).
        x: ``(D, T+1, n)`` training demos.
        y: ``(D, p)`` their scenes.
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys) of the exact
            fits (the sets tried fit without warnings and minimum checks; the chosen set's
            fit with them).
        base: names of candidates every set keeps (e.g. the reach term).
        rtol: a search stops once the loss is at most ``rtol`` times the whole library's.
        min_gain: the forward search stops when the best addition lowers the loss by less
            than this fraction; the backward passes drop what costs less than it.
        max_features: at most this many features (default: all candidates).
        nonneg: the exact fit's ``nonneg`` (multipliers of active inequalities ≥ 0); None:
            True without ``options``, else ``options.nonneg``.
        tie_rtol: losses within this relative distance count as equal (the earlier
            candidate wins), so the choice is the same on every machine.
        exact_rtol: a loss below ``exact_rtol`` times the first set's loss counts as an
            exact fit (rounding error): the search stops there, since below it the losses
            of two sets say nothing about which explains the demos better.
        strategy: ``"forward"`` (the greedy search), ``"ranked"`` (the library-ranked
            search) or ``"both"`` (the default: both, and the arbiter keeps one).
        validation: a :class:`~torchikkt.kkt.PlannedValidation`: the arbiter compares the
            searches' sets by their held-out planned error first. None: by KKT loss.

    Returns:
        The :class:`FeatureSelection`.

    Raises:
        ConfigError: no candidates, duplicate names, an unknown base name, a weight map
            other than ``"shared"``/``"direct"``, an unknown strategy, or a planned
            validation with fewer than 2 training demos.
    """
    start = time.perf_counter()
    terms, maps = _library(candidates, base)
    if strategy not in STRATEGIES:
        raise ConfigError(
            f"select_features: strategy must be one of {STRATEGIES}, got {strategy!r}"
        )
    if validation is not None and x.shape[0] < 2:
        raise ConfigError(
            "select_features: a planned validation needs at least 2 training demos, got "
            f"{x.shape[0]}; pass validation=None"
        )
    if nonneg is None and options is None:
        nonneg = True
    opts = FitOptions.resolve(options, {"nonneg": nonneg}, where="select_features")
    fits = _Fits(terms, maps, problem, x, y, opts)
    limit = len(terms) if max_features is None else int(max_features)
    rules = _Rules(tuple(base), limit, rtol, min_gain, tie_rtol, exact_rtol)
    library, _, library_fit, _ = fits.fit(list(terms))
    fits.tried.append(library)
    searches: dict[str, tuple[list[str], list[SelectionStep]]] = {}
    if strategy in ("both", "forward"):
        searches["forward"] = _forward_path(fits, library, rules)
    if strategy in ("both", "ranked"):
        weights = {k: float(v.sum()) for k, v in library_fit.feature_weights.items()}
        searches["ranked"] = _ranked_path(fits, library, weights, rules)
    names = [k for k, (chosen, _) in searches.items() if chosen]
    finalists = [searches[k][1][-1] for k in names]
    floor = exact_rtol * max((p[0].loss for _, p in searches.values() if p), default=0.0)
    pick = _arbiter(fits, finalists, max(rtol * library.loss, floor), validation, tie_rtol)
    chosen, path = searches[names[pick]]
    _, design, result, selected = fits.fit(chosen, final=True)
    return FeatureSelection(
        tuple(chosen),
        design,
        result,
        selected,
        library,
        path,
        fits.tried,
        time.perf_counter() - start,
        names[pick],
        dict(zip(names, finalists)),
    )

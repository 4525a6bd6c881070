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

The loss compared is the exact fit's ``Σ_d ‖∇ₓL⁽ᵈ⁾‖²`` at weights normalized to ``Σ w = 1``
(:attr:`~torchikkt.kkt.FitResult.loss`): sets of different sizes are compared on the same
normalization. Ties go to the candidate listed first, so the result does not depend on
floating-point noise in the last bits of two equal losses (``tie_rtol``).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..errors import ConfigError
from ..fit_options import FitOptions
from ..problem import Problem, Term
from .design import Design, design_cost
from .exact import fit_linear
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
    """

    features: tuple[str, ...]
    loss: float
    parameters: int
    status: str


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
        path: the set chosen at each step of the search (first the base, then the forward
            additions, then the backward removals).
        tried: every set tried, in order.
        seconds: wall time of the search.
    """

    chosen: tuple[str, ...]
    design: Design
    fit: FitResult
    problem: Problem
    library: SelectionStep
    path: list[SelectionStep]
    tried: list[SelectionStep] = field(default_factory=list)
    seconds: float = 0.0

    def table(self) -> str:
        """The search path as a text table: loss and parameters per step."""
        lines = [f"{'loss':>12}  {'params':>6}  features", "-" * 60]
        for step in [*self.path, self.library]:
            label = "+ ".join(step.features) if step is not self.library else "(whole library)"
            lines.append(f"{step.loss:12.4e}  {step.parameters:6d}  {label}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "chosen": list(self.chosen),
            "library_loss": self.library.loss,
            "path": [
                {"features": list(s.features), "loss": s.loss, "parameters": s.parameters}
                for s in self.path
            ],
            "tried": len(self.tried),
            "seconds": self.seconds,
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

    def step(self, names: Sequence[str]) -> SelectionStep:
        """The fit of the set ``names`` (recorded in :attr:`tried`)."""
        step = self.fit(names)[0]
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
) -> FeatureSelection:
    """Forward selection of features from a candidate library on the training demos.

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
        rtol: stop once the loss is at most ``rtol`` times the whole library's.
        min_gain: stop when the best addition lowers the loss by less than this fraction.
        max_features: at most this many features (default: all candidates).
        nonneg: the exact fit's ``nonneg`` (multipliers of active inequalities ≥ 0); None:
            True without ``options``, else ``options.nonneg``.
        tie_rtol: losses within this relative distance count as equal (the earlier
            candidate wins), so the choice is the same on every machine.
        exact_rtol: a loss below ``exact_rtol`` times the first set's loss counts as an
            exact fit (rounding error): the search stops there, since below it the losses
            of two sets say nothing about which explains the demos better.

    Returns:
        The :class:`FeatureSelection`.

    Raises:
        ConfigError: no candidates, duplicate names, an unknown base name, or a weight
            map other than ``"shared"``/``"direct"``.
    """
    start = time.perf_counter()
    terms, maps = _library(candidates, base)
    if nonneg is None and options is None:
        nonneg = True
    opts = FitOptions.resolve(options, {"nonneg": nonneg}, where="select_features")
    fits = _Fits(terms, maps, problem, x, y, opts)
    limit = len(terms) if max_features is None else int(max_features)
    library = fits.step(list(terms))
    chosen = list(base)
    path: list[SelectionStep] = []
    if chosen:
        path.append(fits.step(chosen))
    chosen, floor = _forward(
        fits, chosen, path, library, limit, rtol, min_gain, tie_rtol, exact_rtol
    )
    if path:
        bound = max(rtol * library.loss, floor, (1.0 + min_gain) * path[-1].loss)
        chosen = _backward(fits, chosen, path, base, bound, tie_rtol)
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
    )

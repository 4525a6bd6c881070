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
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError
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


def _fit(
    terms: Sequence[Term],
    maps: dict[str, str],
    template: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    nonneg: bool,
    final: bool = False,
) -> tuple[SelectionStep, Design, FitResult, Problem]:
    problem = Problem(
        template.horizon,
        template.state_dim,
        list(terms),
        template.equalities,
        template.inequalities,
        scene_dim=template.scene_dim,
    )
    # a tried set's fit is expected to be poor: only the chosen set's fit warns
    design = design_cost(problem, x, y, {t.name: maps[t.name] for t in terms})
    result = fit_linear(design.cost, problem, x, y, nonneg=nonneg, check_minima=final, warn=final)
    names = tuple(t.name for t in terms)
    step = SelectionStep(names, float(result.loss), design.parameters, result.status)
    return step, design, result, problem


def select_features(
    candidates: Sequence,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    *,
    base: Sequence[str] = (),
    rtol: float = 10.0,
    min_gain: float = 0.05,
    max_features: int | None = None,
    nonneg: bool = True,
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
        base: names of candidates every set keeps (e.g. the reach term).
        rtol: stop once the loss is at most ``rtol`` times the whole library's.
        min_gain: stop when the best addition lowers the loss by less than this fraction.
        max_features: at most this many features (default: all candidates).
        nonneg: the exact fit's ``nonneg`` (multipliers of active inequalities ≥ 0).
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
    limit = len(terms) if max_features is None else int(max_features)
    tried: list[SelectionStep] = []
    library, *_ = _fit(list(terms.values()), maps, problem, x, y, nonneg)
    tried.append(library)
    chosen = list(base)
    path: list[SelectionStep] = []
    if chosen:
        step, *_ = _fit([terms[n] for n in chosen], maps, problem, x, y, nonneg)
        tried.append(step)
        path.append(step)
    floor = 0.0
    while len(chosen) < limit:
        current = path[-1].loss if path else float("inf")
        if path and current <= max(rtol * library.loss, floor):
            break
        best: SelectionStep | None = None
        for name in terms:
            if name in chosen:
                continue
            step, *_ = _fit([terms[n] for n in [*chosen, name]], maps, problem, x, y, nonneg)
            tried.append(step)
            if best is None or step.loss < best.loss * (1.0 - tie_rtol):
                best = step
        if best is None or (path and best.loss > (1.0 - min_gain) * current):
            break
        chosen = list(best.features)
        path.append(best)
        if len(path) == 1 or floor == 0.0:
            floor = exact_rtol * path[0].loss
    # backward pass: drop what a later addition made redundant (a greedy first pick, e.g.
    # velocity standing in for acceleration before the feature that needs it was added)
    if path:
        bound = max(rtol * library.loss, floor, (1.0 + min_gain) * path[-1].loss)
        while True:
            best = None
            for name in chosen:
                if name in base:
                    continue
                rest = [n for n in chosen if n != name]
                if not rest:
                    continue
                step, *_ = _fit([terms[n] for n in rest], maps, problem, x, y, nonneg)
                tried.append(step)
                if step.loss <= bound and (best is None or step.loss < best.loss * (1 - tie_rtol)):
                    best = step
            if best is None:
                break
            chosen = list(best.features)
            path.append(best)
    _, design, result, selected = _fit(
        [terms[n] for n in chosen], maps, problem, x, y, nonneg, final=True
    )
    return FeatureSelection(
        tuple(chosen),
        design,
        result,
        selected,
        library,
        path,
        tried,
        time.perf_counter() - start,
    )

"""Every recipe value takes effect or is an error: the checks that no key is silently ignored.

The schema (:mod:`torchikkt.config`) rejects unknown keys and wrong types; these checks reject
known keys whose value nothing would read in the combination at hand, naming the key, why it
has no effect and the fix:

- what the recipe alone shows (:func:`check_recipe`, run by
  :func:`~torchikkt.config.recipe_from_dict`): ``path`` written in the file, a make-demos key
  set under ``scenes``, ``demo_scenes.seed`` without noise, a ``plan`` section in a recipe that
  plans nothing;
- what needs the problem: a ``weights.default`` no feature takes (:func:`check_weights`), a
  fit option the chosen fit does not read (:func:`check_fit`, run by ``torchikkt fit``), a
  plan option of a path the planner never takes on the problem (:func:`check_plan`, run by
  ``plan`` and ``make-demos``), a named frame of ``robot.frames`` that no term refers to
  (:func:`check_frames`, run wherever a problem is built from a recipe);
- what needs the demos: the joint order of the ``robot`` section against the names the demos
  give their coordinates (:func:`check_demo_coordinates`).

The table of every field, where it is read and which of these checks guards it, is in
``docs/reference/recipes.md`` (and ``tests/test_recipe_usage.py`` proves each field is read).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from .errors import ConfigError

__all__ = [
    "DEMO_SCENE_KEYS",
    "check_demo_coordinates",
    "check_fit",
    "check_frames",
    "check_plan",
    "check_recipe",
    "check_weights",
]

DEMO_SCENE_KEYS = ("noise_std", "seed", "dt", "y_fields")
"""Keys of a scenes section that only ``make-demos`` reads (``demo_scenes``)."""

EXACT_ONLY = (
    "method",
    "sparsity",
    "gamma",
    "p",
    "check_minima",
    "min_weight",
    "fixed_weights",
    "normalize",
)
"""Fit options of the exact fit (linear weight maps) only."""
LBFGS_ONLY = ("restarts",)
"""Fit options of the L-BFGS fit (a nonlinear weight map) only."""
JOINT_READS = ("tol", "identifiability")
"""Fit options the joint fit (constraints with ``learn: true``) reads."""


def check_recipe(recipe: Any, where: str) -> None:
    """The checks of a :class:`~torchikkt.config.Recipe` that need only the recipe.

    Args:
        recipe: the parsed recipe.
        where: the recipe's name in messages.

    Raises:
        ConfigError: a make-demos key set under ``scenes``, a ``demo_scenes.seed`` without
            noise, or a ``plan`` section in a recipe with neither ``scenes`` nor
            ``demo_scenes``.
    """
    scenes = recipe.scenes
    if scenes is not None:
        defaults = {f.name: f.default for f in dataclasses.fields(scenes)}
        demo_only = [k for k in DEMO_SCENE_KEYS if getattr(scenes, k) != defaults[k]]
        if demo_only:
            raise ConfigError(
                f"{where}: scenes.{demo_only[0]} is a make-demos key (of demo_scenes); "
                f"`torchikkt plan` does not read it: move it to demo_scenes or remove it"
            )
    sc = recipe.demo_scenes
    if sc is not None and sc.seed != 0 and sc.noise_std == 0:
        raise ConfigError(
            f"{where}: demo_scenes.seed is the seed of the demo noise, and noise_std is 0 "
            f"(no noise): set demo_scenes.noise_std or remove the seed"
        )
    if recipe.plan and recipe.scenes is None and recipe.demo_scenes is None:
        raise ConfigError(
            f"{where}: plan: planner options are read by `torchikkt plan` (the scenes "
            f"section) and `make-demos` (demo_scenes); the recipe has neither: add scenes "
            f"or remove plan"
        )


def check_weights(weights: Any, feature_names: Sequence[str]) -> None:
    """Raise :class:`ConfigError` for a ``weights.default`` that no feature takes (every
    feature has its own map)."""
    if not isinstance(weights, Mapping) or "type" in weights or "default" not in weights:
        return
    names = list(feature_names)
    if names and all(n in weights for n in names):
        raise ConfigError(
            f"weights.default has no effect: every feature ({', '.join(names)}) has its own "
            f"map; remove the default (or the map of a feature that should take it)"
        )


def check_fit(
    section: Any,
    *,
    linear: bool,
    learned: bool,
    inequalities: bool,
    constraints: bool,
    where: str = "fit",
) -> None:
    """Raise :class:`ConfigError` for a fit option set (to other than its default) that the
    fit the section drives would not read.

    Args:
        section: a :class:`~torchikkt.config.FitSection`.
        linear: every weight map is linear (the exact QP; else the L-BFGS fit).
        learned: constraints with learned parameters (the joint fit, which reads
            :data:`JOINT_READS` only).
        inequalities: the problem has inequalities (``tol`` and ``nonneg`` are about them).
        constraints: the problem has any constraint (the feasibility check is about them).
        where: the recipe's name in messages.

    Raises:
        ConfigError: names the key, why it has no effect and the fix.
    """
    default = type(section)()
    given = [
        f.name
        for f in dataclasses.fields(section)
        if getattr(section, f.name) != getattr(default, f.name)
    ]
    if learned:
        unused = [k for k in given if k not in JOINT_READS]
        why = (
            "the joint fit of the weights and the learned constraint parameters (learn: "
            f"true) reads only {', '.join('fit.' + k for k in JOINT_READS)}"
        )
    elif linear:
        unused = [k for k in given if k in LBFGS_ONLY]
        why = "it belongs to the L-BFGS fit, and every weight map is linear (the exact fit)"
    else:
        unused = [k for k in given if k in EXACT_ONLY]
        why = "it belongs to the exact fit, and a weight map is nonlinear (the L-BFGS fit)"
    if unused:
        raise ConfigError(f"{where}: fit.{unused[0]} has no effect: {why}; remove it")
    rules = (
        ("gamma", section.sparsity != "l2", "it is the strength of sparsity: l2", "set that"),
        ("p", section.sparsity != "lp", "it is the exponent of sparsity: lp", "set that"),
        ("tol", not inequalities, "the problem has no inequalities to be active", None),
        ("nonneg", not inequalities, "the problem has no inequality multipliers", None),
        ("feasibility_tol", not constraints, "the problem has no constraints", None),
        ("check_feasibility", not constraints, "the problem has no constraints", None),
    )
    for key, moot, why, fix in rules:
        if key in given and moot:
            raise ConfigError(
                f"{where}: fit.{key} has no effect: {why}; "
                + (f"{fix} or remove it" if fix else "remove it")
            )


def _plan_groups(section: Mapping[str, Any]) -> dict[str, str]:
    """Each key of a ``plan`` section -> the option group it sets (a group's own name, a
    flat name's group, or the key itself for the options outside the groups)."""
    from .plan.option_groups import FLAT_NAMES

    return {str(k): FLAT_NAMES[k][0] if k in FLAT_NAMES else str(k) for k in section}


def check_plan(section: Mapping[str, Any], problem: Any, where: str = "plan") -> None:
    """Raise :class:`ConfigError` for a ``plan`` option of a path the planner never takes on
    ``problem``.

    * The interior-point method's options (``interior``) where ``method`` is not
      ``"interior"``: only that method reads them.
    * The convex-QP path's options (``convex``, ``qp``, ``qp_iterations``) where a term of
      the problem is not affine: that path is taken only where every term is
      (:attr:`~torchikkt.problem.Term.affine`).

    The augmented Lagrangian's options are never rejected: it is the fallback of both other
    paths, for the scenes they do not finish.

    Args:
        section: the recipe's ``plan`` mapping (checked by the schema already).
        problem: the :class:`~torchikkt.problem.Problem` the options plan.
        where: the recipe's name in messages.
    """
    groups = _plan_groups(section)
    method = section.get("method", "augmented")
    for key, group in groups.items():
        if group == "interior" and method != "interior":
            raise ConfigError(
                f"{where}: plan.{key} has no effect: it tunes the interior-point method, and "
                f"plan.method is {method!r}; set plan.method: interior or remove it"
            )
    terms = [*problem.features, *problem.equalities, *problem.inequalities]
    curved = [t.name for t in terms if not getattr(t, "affine", False)]
    for key, group in groups.items():
        if group == "convex" and curved:
            raise ConfigError(
                f"{where}: plan.{key} has no effect: it tunes the convex-QP path, which the "
                f"planner takes only where every term is affine, and {curved[0]!r} is not; "
                f"remove it"
            )


def check_frames(context: Any, where: str = "robot") -> None:
    """Raise :class:`ConfigError` for a named frame of ``robot.frames`` that no term (and no
    other named frame) refers to: a frame there is for the terms, and one nothing reads is a
    typo or a leftover.

    Args:
        context: the :class:`~torchikkt.robot.RobotScene`, after the problem's terms were
            built from it (its ``frames_used`` records the names they looked up).
        where: the robot section's place in the file, for messages.
    """
    unused = [name for name in context.frames if name not in context.frames_used]
    if unused:
        name = unused[0]
        raise ConfigError(
            f"{where}.frames.{name} is a named frame that no term refers to; refer to it where "
            f"a term takes a frame (e.g. relative_to: {name}, reference: {name}) or remove it"
        )


def check_demo_coordinates(
    demo_names: Sequence[str] | None, layout_names: Sequence[str], where: str
) -> None:
    """Raise :class:`ConfigError` where the demos name a coordinate that the ``robot``
    section puts elsewhere in the state (the joints in another order, another tip).

    A demo name matches a coordinate by its full name (``robot.joint_1``, as ``make-demos``
    writes them) or, where that is unique, by the name within its block (``joint_1``, a
    URDF joint name); names the robot section does not know (a dataset's own) are not
    compared.
    """
    if not demo_names:
        return
    layout = list(layout_names)
    places: dict[str, list[int]] = {}
    for i, full in enumerate(layout):
        for key in {full, full.partition(".")[2] or full}:
            places.setdefault(key, []).append(i)
    for i, name in enumerate(demo_names):
        at = places.get(name, [])
        if len(at) == 1 and at[0] != i:
            raise ConfigError(
                f"{where}: the demos' coordinate {i} is {name!r}, but the robot section puts "
                f"{layout[at[0]]!r} at coordinate {at[0]} (state: {', '.join(layout)}); "
                f"order robot.joints as the demos are (or choose robot.tip) so every "
                f"coordinate means what the demos recorded"
            )

"""Recipe files (YAML): a typed schema that rejects unknown keys.

A recipe names the demos, the problem (features and constraints), the weight
maps, the fit options and where results go. The same file drives
``torchikkt fit``, ``torchikkt plan`` and ``torchikkt make-demos``::

    name: reach2d
    demos: data/reach2d/demos.npz               # or {path: FOLDER, T: 50, ...}: loader options
    output: runs/reach2d
    problem:
      features:
        - {type: acceleration, from_rest: true}
        - {type: final_state, name: goal, y_slice: [0, 2]}
      equalities: []
      inequalities: []
    weights: {default: direct, goal: shared}
    fit: {tol: 1.0e-6, nonneg: false}
    truth: {acceleration: 1.0, goal: 100.0}     # optional hidden weights
    demo_scenes: {x0: [[0, 0]], y: [[1, 2]]}    # make-demos plans these with truth
    scenes: {x0: [[0, 0]], y: [[1, 2]]}         # plan plans these with the fit
    plan: {}                                    # planner options
    robot: {model: iiwa7, tip: ee}              # optional: a robot and objects in the state

The ``robot:`` section and the robot term types (``position``, ``point_contact``,
``joint_limits``, ...) are described in :mod:`torchikkt.robot.recipe`.

**The path rule** (every front end: exact-fit and Lightning recipes, ``torchikkt fit``,
``train``, ``plan``, ``make-demos``): a relative path in a recipe — demos, a problem file,
a URDF, the output folder — is taken from the current folder when it exists there, else
from the recipe's folder when it exists there (:func:`resolve_input`,
:func:`resolve_output`). A missing input is an :class:`~torchikkt.errors.InputFileError`
that names both places tried; a new file or folder (``make-demos``' demos, a first fit's
output) goes to the current folder, the first place the next run looks.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import yaml

from ._checks import check_value
from .errors import ConfigError, InputFileError
from .fit_options import (
    FIT_KEYS,
    METHODS,
    SPARSITY,
    FitOptions,
    fit_option_fields,
    fixed_weights_ok,
    min_weight_ok,
    normalize_ok,
)
from .recipe_usage import check_recipe, check_weights

# ------------------------------------------------------------------------------------------
# The path rule: the current folder, else beside the recipe.
# ------------------------------------------------------------------------------------------

_RECIPE_ENV = "TORCHIKKT_RECIPE"
"""The recipe file of the run in progress, for code that gets paths without the recipe (the
Lightning DataModule and modules; an environment variable, so DDP's child processes that
Lightning starts see it too). Set by :func:`recipe_context`."""


@contextmanager
def recipe_context(path: str | Path | None) -> Iterator[None]:
    """Inside the block, relative paths resolved without a recipe are taken beside ``path``
    when not in the current folder (:func:`current_recipe`)."""
    old = os.environ.get(_RECIPE_ENV)
    if path is not None:
        os.environ[_RECIPE_ENV] = str(Path(path).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(_RECIPE_ENV, None)
        else:
            os.environ[_RECIPE_ENV] = old


def current_recipe() -> str | None:
    """The recipe file of the run in progress (see :func:`recipe_context`), or ``None``."""
    return os.environ.get(_RECIPE_ENV) or None


def path_candidates(rel: str | Path, recipe: str | Path | None = None) -> list[Path]:
    """Where a recipe's relative path is looked for, in order: the current folder, then the
    recipe's folder (``recipe`` defaults to :func:`current_recipe`). An absolute path is
    its own only candidate."""
    p = Path(rel).expanduser()
    if p.is_absolute():
        return [p]
    recipe = recipe if recipe is not None else current_recipe()
    out = [p]
    if recipe is not None:
        beside = Path(recipe).parent / p
        if beside.resolve() != p.resolve():
            out.append(beside)
    return out


def resolve_input(
    rel: str | Path, recipe: str | Path | None = None, what: str = "file", hint: str = ""
) -> Path:
    """An existing file or folder named by a recipe (the path rule).

    Args:
        rel: the path as written in the recipe.
        recipe: the recipe file (default :func:`current_recipe`).
        what: what the path is, for the error (``"demos"``, ``"robot.urdf"``).
        hint: how to make the missing file (appended to the error).

    Raises:
        InputFileError: it is in neither place; the message names both.
    """
    tried = path_candidates(rel, recipe)
    for p in tried:
        if p.exists():
            return p
    if len(tried) > 1:
        looked = f"looked in the current folder and the recipe's: neither {tried[0]} nor {tried[1]}"
    else:
        looked = f"{tried[0]} does not"
    raise InputFileError(f"no {what} at {rel} ({looked} exists)" + (f"; {hint}" if hint else ""))


def resolve_output(rel: str | Path, recipe: str | Path | None = None) -> Path:
    """Where a recipe's output path (a folder, or a file such as the demos ``make-demos``
    writes) is: the first candidate of :func:`path_candidates` that exists, else the
    current folder's (where the next run looks first)."""
    tried = path_candidates(rel, recipe)
    for p in tried:
        if p.exists():
            return p
    return tried[0]


def _from_dict(cls, data: Any, where: str, top: bool = False):
    """A ``cls`` from a mapping: unknown keys, missing keys, wrong types and out-of-range
    values are :class:`ConfigError` naming the key, the expected type and what came."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{where}: expected a mapping (key: value lines), got {type(data).__name__}"
        )
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names, key=str)
    if unknown:  # the loader's own fields (Recipe.path) are no keys to write
        allowed = sorted(names - set(getattr(cls, "_SET_BY_LOADER", ())))
        raise ConfigError(f"{where}: unknown keys {unknown}; allowed keys: {allowed}")
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
        and f.name not in data
    ]
    if missing:
        raise ConfigError(f"{where}: missing required keys {missing}")
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in data.items():
        hint = hints[key]
        sub = _section_class(hint)
        key_where = f"{where}: {key}" if top else f"{where}.{key}"
        if sub is not None and isinstance(value, sub):
            values[key] = value
        elif sub is not None and value is not None:
            values[key] = _from_dict(sub, value, key_where)
        else:
            values[key] = check_value(value, hint, key_where)
    for key, (ok, expected) in getattr(cls, "_RANGES", {}).items():
        if key in values and values[key] is not None and not ok(values[key]):
            kw = f"{where}: {key}" if top else f"{where}.{key}"
            raise ConfigError(f"{kw}: expected {expected}, got {values[key]!r}")
    return cls(**values)


def _section_class(hint: Any) -> type | None:
    """The dataclass inside ``X`` or ``X | None``, else None."""
    for a in (hint, *typing.get_args(hint)):
        if dataclasses.is_dataclass(a) and isinstance(a, type):
            return a
    return None


def _positive(v) -> bool:
    return v > 0


def _nonneg(v) -> bool:
    return v >= 0


@dataclass(frozen=True)
class ProblemSection:
    """Terms of the problem as lists of term dicts (see :mod:`torchikkt.problem.registry`).

    Shared by the exact-fit recipes and the Lightning recipes (``model.problem``).
    """

    features: list[dict[str, Any]] = field(default_factory=list)
    equalities: list[dict[str, Any]] = field(default_factory=list)
    inequalities: list[dict[str, Any]] = field(default_factory=list)
    horizon: int | None = None

    _RANGES: ClassVar[dict] = {"horizon": (_positive, "an integer ≥ 1")}


def problem_section(data: Any, where: str = "problem") -> ProblemSection:
    """A checked :class:`ProblemSection` from a mapping (unknown keys and wrong types are
    :class:`ConfigError`; every term must be a mapping with a ``type``)."""
    sec = _from_dict(ProblemSection, data, where)
    for kind in ("features", "equalities", "inequalities"):
        for i, spec in enumerate(getattr(sec, kind)):
            if "type" not in spec:
                raise ConfigError(
                    f"{where}.{kind}[{i}]: a term needs a 'type' key (e.g. "
                    f"{{type: acceleration}}), got {spec!r}"
                )
    return sec


@fit_option_fields
class FitSection:
    """The recipe's ``fit`` section: the :class:`torchikkt.kkt.FitOptions` fields of
    :data:`~torchikkt.fit_options.FIT_KEYS` (their types and defaults taken from it;
    :meth:`to_options` gives them as one) and ``identifiability`` (a front-end action).
    ``check_feasibility: false`` opts out of the demos' feasibility check (noisy demos).
    """

    identifiability: bool = False

    _RANGES: ClassVar[dict] = {
        "tol": (_positive, "a number > 0"),
        "feasibility_tol": (_positive, "a number > 0"),
        "method": (lambda v: v in METHODS, f"one of {list(METHODS)}"),
        "sparsity": (lambda v: v in SPARSITY, "null, 'l2' or 'lp'"),
        "gamma": (_nonneg, "a number ≥ 0"),
        "p": (lambda v: v > 1, "a number > 1"),
        "restarts": (_positive, "an integer ≥ 1"),
        "relevance": (_nonneg, "a number ≥ 0"),
        "min_weight": (min_weight_ok, "a number in [0, 1] or a mapping feature → number"),
        "fixed_weights": (fixed_weights_ok, "a mapping feature → number in [0, 1]"),
        "normalize": (normalize_ok, "null or a non-empty list of feature names"),
    }

    if typing.TYPE_CHECKING:  # the fields of FIT_KEYS, made by fit_option_fields

        def __init__(self, **values: Any) -> None: ...

        def __getattr__(self, name: str) -> Any: ...

    def to_options(self, **changes: Any) -> FitOptions:
        """The section's fit options as :class:`torchikkt.kkt.FitOptions` (with ``changes``)."""
        given = {k: getattr(self, k) for k in FIT_KEYS}
        return FitOptions(**{**given, **changes})


@dataclass(frozen=True)
class ScenesSection:
    """Scenes to plan: start states ``x0 (B, n)`` and scene vectors ``y (B, p)``."""

    x0: list[list[float]]
    y: list[list[float]] = field(default_factory=list)
    names: list[str] | None = None
    noise_std: float = 0.0
    seed: int = 0
    dt: float | None = None
    y_fields: dict[str, int] | None = None

    _RANGES: ClassVar[dict] = {
        "noise_std": (_nonneg, "a number ≥ 0 (the standard deviation of the demo noise)"),
        "dt": (_positive, "a number > 0 (seconds per step)"),
    }


@dataclass(frozen=True)
class Recipe:
    """A whole recipe file."""

    name: str
    problem: ProblemSection
    demos: str | dict[str, Any] | None = None
    output: str | None = None
    weights: str | dict[str, Any] = "direct"
    fit: FitSection = field(default_factory=FitSection)
    truth: dict[str, float | list[float]] | None = None
    scenes: ScenesSection | None = None
    demo_scenes: ScenesSection | None = None
    plan: dict[str, Any] = field(default_factory=dict)
    robot: dict[str, Any] | None = None
    horizon: int | None = None
    state_dim: int | None = None
    plots: bool = True
    path: str | None = None

    _SET_BY_LOADER: ClassVar[tuple[str, ...]] = ("path",)
    _RANGES: ClassVar[dict] = {
        "horizon": (_positive, "an integer ≥ 1"),
        "state_dim": (_positive, "an integer ≥ 1"),
        "name": (lambda v: bool(v), "a non-empty string"),
    }

    def resolve(self, rel: str) -> Path:
        """A path of the recipe by the path rule (the current folder, else the recipe's;
        neither: the current folder's): :func:`resolve_output`."""
        return resolve_output(rel, self.path or "")

    def find(self, rel: str, what: str, hint: str = "") -> Path:
        """An input of the recipe by the path rule (:func:`resolve_input`).

        Raises:
            InputFileError: in neither place (the message names both).
        """
        try:
            return resolve_input(rel, self.path or "", what, hint)
        except InputFileError as err:
            raise InputFileError(f"{self.name}: {err}") from None

    @property
    def demos_path(self) -> str | None:
        """The demos' path: ``demos`` itself, or the ``path`` of a ``demos`` mapping."""
        return self.demos.get("path") if isinstance(self.demos, dict) else self.demos

    @property
    def demos_options(self) -> dict[str, Any]:
        """Loader options of a ``demos`` mapping (``format``, ``T``, ``state_key``, ...:
        :func:`torchikkt.data.load_demos`); ``{}`` for a plain path."""
        if not isinstance(self.demos, dict):
            return {}
        return {k: v for k, v in self.demos.items() if k != "path"}

    @property
    def output_dir(self) -> Path:
        """The ``output`` folder (default ``runs/NAME``) by the path rule."""
        return self.resolve(self.output or str(Path("runs") / self.name))


def load_recipe(path: str | Path) -> Recipe:
    """Read and check a recipe file.

    Raises:
        FileNotFoundError: no such file.
        ConfigError: bad YAML, unknown or missing keys.
    """
    path = Path(path)
    if not path.is_file():
        what = "a directory, not a recipe file" if path.is_dir() else "no recipe file"
        raise InputFileError(f"{path}: {what}; recipes live in recipes/*.yaml")
    try:
        data = yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (YAML) file; give a recipe .yaml") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    return recipe_from_dict(data, str(path))


def recipe_from_dict(data: Any, path: str | None = None) -> Recipe:
    """A :class:`Recipe` from a parsed mapping (unknown keys are errors)."""
    where = path or "recipe"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: a recipe is a mapping of sections")
    data = dict(data)
    data.setdefault("name", Path(path).stem if path else "recipe")
    if "problem" not in data:
        raise ConfigError(f"{where}: missing required keys ['problem'] (the features)")
    data["problem"] = problem_section(data["problem"], f"{where}: problem")
    demos = data.get("demos")
    if isinstance(demos, dict) and not (isinstance(demos.get("path"), str) and demos["path"]):
        raise ConfigError(
            f"{where}: demos: a mapping needs 'path' (the file or folder) beside the loader "
            f"options, e.g. {{path: data/pusht, state_key: observation.state, T: 50}}; got "
            f"{demos!r}"
        )
    if "path" in data:  # a value here would be replaced: an error, not ignored
        raise ConfigError(
            f"{where}: path is not a key to write (the loader sets it to the recipe file's "
            f"path); remove it"
        )
    data["path"] = path
    recipe = _from_dict(Recipe, data, where, top=True)
    check_recipe(recipe, where)  # no value that nothing reads
    return recipe


# ------------------------------------------------------------------------------------------
# The spec layer both front ends share: the exact-fit pipeline (torchikkt.pipeline) and the
# Lightning modules (torchikkt.train) build problems, weight maps, fit options and the error
# to hidden weights from these sections through the functions below, so a section means the
# same in a torchikkt recipe and in a LightningCLI recipe's model.init_args.
# ------------------------------------------------------------------------------------------


def load_problem_section(path: str | Path) -> ProblemSection:
    """The ``problem`` section of a YAML file (a torchikkt recipe, or a file holding just the
    section), checked like a recipe's.

    Raises:
        InputFileError: no such file (a ``FileNotFoundError``).
        ConfigError: bad YAML, no mapping, unknown keys, wrong types.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a folder" if path.is_dir() else "does not exist"
        raise InputFileError(f"problem file {path} {what}; give a YAML file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (UnicodeDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    sec = data.get("problem", data) if isinstance(data, dict) else None
    if not isinstance(sec, dict):
        raise ConfigError(f"{path}: expected a mapping with a 'problem' section")
    return problem_section(sec, f"{path}: problem")


def robot_context(section: Any, recipe: str | Path | None = None, where: str = "robot"):
    """The :class:`~torchikkt.robot.RobotScene` of a ``robot:`` section (both front ends:
    a recipe's top-level ``robot``, a Lightning recipe's ``model.init_args.robot``), or
    ``None`` for no section. A relative ``urdf`` (without ``package``) follows the path rule
    (the current folder, else beside ``recipe``, default :func:`current_recipe`).

    Raises:
        ConfigError, RobotModelError: a bad section, an unknown package or model.
        InputFileError: no URDF file in either place.
    """
    if section is None:
        return None
    from .robot import robot_scene  # importing torchikkt.robot registers its term types

    if isinstance(section, dict) and section.get("urdf") is not None and not section.get("package"):
        urdf = resolve_input(str(section["urdf"]), recipe, f"{where}.urdf (a URDF file)")
        section = {**section, "urdf": str(urdf)}
    return robot_scene(section, None, where)


def problem_from_section(
    section: ProblemSection,
    horizon: int,
    state_dim: int,
    scene_dim: int | None,
    where: str = "problem",
    context: Any = None,
):
    """The :class:`~torchikkt.problem.Problem` of a problem section for the given sizes (fresh
    term objects; the section may have no features when the cost is not a squared-feature
    cost).

    Args:
        section: the term dicts.
        horizon: ``T`` of the demos (checked against ``section.horizon`` when that is set).
        state_dim: ``n``.
        scene_dim: ``p`` (checked by the problem when not ``None``).
        where: the section's place in the file, for error messages.
        context: a :class:`~torchikkt.robot.RobotScene` (the recipe's ``robot:`` section)
            that robot term types read frames and state blocks from; a block name under
            ``indices`` is replaced by its coordinates.

    Raises:
        ConfigError: a bad term dict, or a horizon that disagrees with the demos.
    """
    from .problem import Problem, build_term

    if section.horizon is not None and section.horizon != horizon:
        raise ConfigError(f"{where}.horizon is {section.horizon} but the demos have T={horizon}")
    if context is not None and context.state_dim != state_dim:
        raise ConfigError(
            f"{where}: the robot section gives a state of n={context.state_dim} "
            f"({', '.join(context.layout.coordinate_names)}) but the demos have n={state_dim}; "
            f"choose the joints with robot.tip / robot.joints (others held by robot.fixed) "
            f"and list the objects of the state under robot.objects"
        )

    def terms(kind: str) -> list:
        out = []
        for i, s in enumerate(getattr(section, kind)):
            at = f"{where}.{kind}[{i}]"
            spec = context.expand(s, at) if context is not None else dict(s)
            out.append(build_term(spec, at, context))
        return out

    return Problem(
        horizon,
        state_dim,
        terms("features"),
        terms("equalities"),
        terms("inequalities"),
        scene_dim=scene_dim,
    )


def build_weighted_cost(weights: Any, problem):
    """The :class:`~torchikkt.costs.SquaredFeatureCost` over the problem's features with the
    weight spec of a recipe: a map name or dict for every feature, or a mapping feature name
    -> map with an optional ``default`` (``"direct"`` when missing)."""
    from .costs.squared import SquaredFeatureCost

    check_weights(weights, [f.name for f in problem.features])
    if isinstance(weights, dict) and "type" not in weights:
        spec = dict(weights)
        default = spec.pop("default", "direct")
        return SquaredFeatureCost.from_problem(problem, spec, default=default)
    return SquaredFeatureCost.from_problem(problem, weights)


def fit_options(section: FitSection, linear: bool) -> dict[str, Any]:
    """The keywords of :func:`torchikkt.kkt.fit` that a fit section gives, for a cost with
    linear maps only (the exact QP) or with a nonlinear map (L-BFGS).

    ``identifiability`` and ``feasibility_tol`` are not fit keywords (the front ends act on
    them). Prefer ``fit(..., options=section.to_options())``: one object, every option.
    """
    opts = section.to_options()
    names: tuple[str, ...] = ("tol", "nonneg", "relevance")
    if linear:
        names += ("method", "sparsity", "gamma", "p", "check_minima")
    else:
        names += ("restarts",)
    return opts.keywords(names)


def truth_weights(truth: dict | None, problem, where: str = "truth"):
    """Hidden weights per feature and active step (not normalized), or ``None``.

    Args:
        truth: feature name -> one value (every active step) or one per active step;
            features not named get 0.
        problem: the problem whose features they weight.
        where: the section's name, for error messages.

    Raises:
        ConfigError: an unknown feature, a wrong number of values, a negative or non-finite
            weight, or all weights 0.
    """
    import torch

    if truth is None:
        return None
    names = [f.name for f in problem.features]
    unknown = sorted(set(truth) - set(names))
    if unknown:
        raise ConfigError(f"{where} names unknown features {unknown}; know {names}")
    out = {}
    for f in problem.features:
        steps = f.steps(problem.horizon)
        v = torch.as_tensor(truth.get(f.name, 0.0), dtype=torch.float64).reshape(-1)
        if v.numel() == 1:
            v = v.expand(len(steps)).clone()
        if v.numel() != len(steps):
            raise ConfigError(
                f"{where} for {f.name!r} has {v.numel()} values, the feature is active on "
                f"{len(steps)} steps (give one value or one per step)"
            )
        # checked here, before a planner runs for minutes on a cost that is not one
        bad = [i for i, x in enumerate(v.tolist()) if not math.isfinite(x) or x < 0]
        if bad:
            raise ConfigError(
                f"{where} for {f.name!r}: weights must be finite and >= 0, got "
                f"{v[bad[0]].item()} at step {int(steps[bad[0]])}; a squared feature with a "
                f"negative weight makes the cost unbounded below"
            )
        out[f.name] = v
    if out and float(sum(float(v.sum()) for v in out.values())) <= 0.0:
        raise ConfigError(f"{where}: every weight is 0; give at least one positive weight")
    return out


def truth_rel_error(weights, truth: dict | None, problem, where: str = "truth") -> float | None:
    """``‖w − w_true‖ / ‖w_true‖`` of slot weights ``w (E,)`` against the hidden ``truth``
    (both normalized to ``Σ w = 1``), or ``None`` without a truth section."""
    true = truth_weights(truth, problem, where)
    if true is None:
        return None
    import torch

    t = torch.cat([true[f.name] for f in problem.features])
    t = t / t.sum()
    w = weights.detach().to(t) / weights.detach().to(t).sum()
    return float((w - t).norm() / t.norm())


def __getattr__(name: str) -> Any:
    """Moved names (:mod:`torchikkt.deprecation`): ``build_problem`` is
    :func:`problem_from_section` (the recipe-level one is
    :func:`torchikkt.pipeline.build_problem`)."""
    from .deprecation import moved_attribute

    return moved_attribute(__name__, name)

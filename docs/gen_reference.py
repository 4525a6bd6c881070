"""Generate the tables of the reference pages from the code, so that they cannot drift.

The pages keep their prose; each generated table sits between ``<!-- generated: NAME -->``
and ``<!-- /generated -->``. The tables come from

- ``cli``: :func:`torchikkt.cli.build_parser` (every command, argument, default and help);
- ``recipe``, ``recipe-fit``, ``recipe-scenes``, ``recipe-problem``: the dataclasses of
  :mod:`torchikkt.config` (every key, its type and default) with the descriptions below;
- ``recipe-plan``: :class:`torchikkt.plan.PlanOptions` (fields, defaults, its docstring);
- ``recipe-robot``: :data:`torchikkt.robot.recipe.ROBOT_KEYS`;
- ``term-types``: the term registry (:data:`torchikkt.problem.registry.TERM_TYPES`, robot
  types included) and each factory's keys;
- ``report``: :data:`torchikkt.report.REPORT_KEYS`, described by :mod:`torchikkt.report`'s
  docstring.

    python docs/gen_reference.py --write    # rewrite the tables in docs/reference/*.md
    python docs/gen_reference.py --check    # exit 1 if a page is stale (the test does this)
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MARKER = re.compile(r"(<!-- generated: ([\w-]+) -->\n)(.*?)(<!-- /generated -->)", re.S)

# What a recipe key means (the dataclasses give its type and default).
RECIPE_KEYS = {
    "name": "the run's name (also the default output folder `runs/NAME`)",
    "problem": "the features and constraints: the `problem` section below",
    "demos": "the demo file: `.npz`, `.h5`/`.hdf5`, a folder of `.csv` files, or a LeRobot "
    "dataset folder; or a mapping `{path: ..., OPTION: ...}` with the loader's options "
    "(`T`, `state_key`, `scene_keys`, `episodes`, ...: "
    "[LeRobot datasets](../guides/lerobot.md); `check_outliers: false` keeps a sample that "
    "the [outlier check](data-formats.md#outliers) refuses)",
    "output": "the output folder (default `runs/NAME`)",
    "weights": "a weight map name for every feature (`direct`, `shared`, `rbf`, `gaussian`, "
    "`linear`), or a mapping feature → map with an optional `default`; a map with options "
    "is a dict `{type: rbf, count: 30, width: 0.8}`",
    "fit": "the fit's options: the `fit` section below",
    "truth": "hidden weights per feature (one value, or one per active step): `make-demos` "
    "plans with them, `fit` reports the relative error to them",
    "scenes": "the scenes `plan` plans with the fitted cost: the `scenes` section below",
    "demo_scenes": "the scenes `make-demos` plans with `truth` (the `scenes` section's keys)",
    "plan": "planner options (`PlanOptions` fields, below)",
    "robot": "a robot, its objects and named frames: the `robot` section below",
    "horizon": "`T`, for `make-demos` (fit and plan read it from the demos)",
    "state_dim": "`n`, for `make-demos` without a robot",
    "plots": "draw the PNG figures (`fit`: `weights.png`; `plan`: `plan.png`, a robot "
    "recipe's `ee_paths.png` and `joints.png`); `false` skips matplotlib, most of what "
    "`plan` costs beyond the plan itself (the command line's `--no-plots` does the same)",
}
PROBLEM_KEYS = {
    "features": "cost features: a list of term dicts `{type: ..., name: ..., ...}`",
    "equalities": "equality constraints `h = 0`: term dicts",
    "inequalities": "inequality constraints `g ≤ 0`: term dicts",
    "horizon": "`T` (optional; Lightning recipes read it from the demos otherwise)",
}
FIT_KEYS = {
    "tol": "activity tolerance: inequalities with `|g| ≤ tol` count as active",
    "feasibility_tol": "how far the demos may violate a constraint before the fit refuses them",
    "check_feasibility": "check the demos' feasibility first (`false`: the opt-out for noisy "
    "demos fitted on purpose)",
    "nonneg": "bound the multipliers of active inequalities below by 0",
    "method": "`joint` (sparse QP over weights and multipliers) or `projected` (dense Λ)",
    "sparsity": "`null`, `l2` (subtract γ wᵀw) or `lp` (Σ wᵖ = 1): the paper's Sec. 3.2",
    "gamma": "γ of `sparsity: l2`",
    "p": "p of `sparsity: lp`",
    "restarts": "random restarts of the nonlinear (L-BFGS) fit",
    "relevance": "a feature is relevant when its weight is above `relevance × max w`",
    "check_minima": "warn when a demo is not an isolated minimum of the learned cost",
    "min_weight": "a floor under the weights (`Σ w = 1` units): one number for every weight, "
    "or feature name → floor (e.g. `{velocity: 0.01}`); exact in the QP "
    "([Fit a cost](../guides/fit.md#degenerate-fits-floors-and-fixed-weights))",
    "fixed_weights": "feature name → the value every weight of that feature takes "
    "(`Σ w = 1` units); the other weights are fit",
    "normalize": "feature names whose weights sum to one (`null`: every feature's); "
    "for a library whose features can sum to a flat cost "
    "([Fit a cost](../guides/fit.md#choosing-features-from-a-library))",
    "identifiability": "add the weight directions the demos leave free to `report.json` and "
    "the printout",
}
SCENES_KEYS = {
    "x0": "start states, one list of `n` numbers per scene",
    "y": "scene vectors, one list of `p` numbers per scene (empty when `p = 0`)",
    "names": "scene names (default `scene_0`, …)",
    "noise_std": "`demo_scenes` only: standard deviation of Gaussian noise added to the demos",
    "seed": "`demo_scenes` only: the noise's seed (an error without `noise_std`)",
    "dt": "`demo_scenes` only: seconds per step, stored in the demo file",
    "y_fields": "`demo_scenes` only: names of consecutive slices of `y` and their widths, "
    "stored in the demo file",
}
ROBOT_KEYS_TEXT = {
    "model": "a shipped robot: `iiwa7` or `hand2f`",
    "urdf": "a URDF path, relative to the recipe's folder; with `package`, a path inside "
    "that installed Python package",
    "package": "a Python package that holds the URDF (`example_robot_data`, "
    "`pybullet_data`, …); a missing one is an error naming its `pip install`",
    "tip": "keep the joints on the path to this link (`Robot.reduced(tip=...)`)",
    "joints": "keep these joints, in this order (`Robot.reduced(joints=...)`)",
    "fixed": "`{joint: value}` for the joints not kept (default 0, clamped into the limits)",
    "objects": "objects whose DoFs follow the joints in the state, in order: "
    "`{type: planar | hinge | slide | translation, name, frame, base_offset, height, axis, "
    "offset}`",
    "extra": "further named state blocks `{name: size}` (e.g. a handle angle)",
    "frames": "named frames: `{scene: OBJECT, y_slice: [a, b]}` (read from y), "
    "`{position: [x, y, z], rpy: [r, p, y]}` or `{matrix: ...}` (fixed), "
    "`{hinge_on: FRAME, mount: POSE, index: BLOCK, axis: [...]}` (an attached hinge)",
    "ee": "`{link, point}`: the end effector `plan` draws (default: `tip`, else the last link)",
}
TERM_TEXT = {
    "velocity": "`x_t − x_{t−1}` (configuration space)",
    "acceleration": "`x_t − 2x_{t−1} + x_{t−2}`; say `from_rest` (see the robot guide)",
    "state_target": "state coordinates minus a fixed `target` or a slice `y_slice` of y",
    "final_state": "the same at T only",
    "linear": "`C vec(x̃_t) + c`",
    "discrete_dynamics": "`x_t − F(x_{t−1}, u_{t−1}; θ)` with `f` (explicit Euler, `dt`) or "
    "`step` given as `package.module:function`; `learn: true` fits θ with the weights",
    "position": "a body point, in the world or relative to a frame, minus a target "
    "(fixed or from y)",
    "axis_alignment": "a body axis against a direction (`dot` or `cross`)",
    "relative_orientation": "a body's orientation relative to a reference, against a goal",
    "axis_dots": "axis dot products of two frames (a full-rank orientation contact)",
    "point_contact": "a point of one body on a point of another",
    "point_on_plane": "a body point's signed distance to a plane (offset fixed or from y)",
    "fixed_dof": "state coordinates held still (an object while not manipulated)",
    "movement_direction": "motion only along a normal (push along the contact normal)",
    "joint_limits": "the URDF's (or given) joint limits with a margin",
    "sphere_collision": "sphere approximations of links against obstacles",
}
PIPELINE_ONLY = {"steps", "context"}


def _md(text: str) -> str:
    """reStructuredText roles and literals of a docstring as Markdown."""
    text = re.sub(r":\w+:`~?([\w.]+)`", lambda m: f"`{m.group(1).split('.')[-1]}`", text)
    text = re.sub(r"``(.+?)``", r"`\1`", text)
    return " ".join(text.split()).replace("|", "\\|")


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _default(value) -> str:
    if value is dataclasses.MISSING:
        return "required"
    if value is None:
        return "`null`"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f"`{value}`"
    return f"`{value!r}`"


# --- the command line -------------------------------------------------------------------


def _arguments(parser: argparse.ArgumentParser) -> list[list[str]]:
    rows = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.option_strings:
            name = ", ".join(f"`{o}`" for o in action.option_strings)
            if action.nargs == 0:
                value = "flag"
            else:
                meta = action.metavar or action.dest.upper()
                value = f"`{meta} ...`" if action.nargs in ("*", "+") else f"`{meta}`"
        else:
            name = f"`{action.metavar or action.dest}`"
            value = "optional" if action.nargs == "?" else "positional"
        default = action.default
        if action.required:
            shown = "required"
        elif action.nargs == 0 or default in (None, argparse.SUPPRESS):
            shown = "–"
        else:
            shown = _default(default)
        rows.append([name, value, shown, _md(action.help or "")])
    return rows


def _commands(parser: argparse.ArgumentParser, prefix: str = "torchikkt"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield f"{prefix} {name}", helps.get(name, ""), sub
                yield from _commands(sub, f"{prefix} {name}")


def cli() -> str:
    from torchikkt.cli import build_parser

    parser = build_parser()
    parts = [f"### `torchikkt`\n\n{_md(parser.description or '')}\n\n"]
    parts.append(_table(["argument", "takes", "default", "meaning"], _arguments(parser)))
    for command, help_text, sub in _commands(parser):
        rows = _arguments(sub)
        has_sub = any(isinstance(a, argparse._SubParsersAction) for a in sub._actions)
        parts.append(f"\n### `{command}`\n\n{_md(sub.description or help_text or '')}\n")
        if rows:
            parts.append("\n" + _table(["argument", "takes", "default", "meaning"], rows))
        elif has_sub:
            parts.append("\nA group of the commands below.\n")
        else:
            parts.append("\nNo arguments.\n")
    return "".join(parts)


# --- recipes ----------------------------------------------------------------------------


def _type_name(hint) -> str:
    text = str(hint).replace("typing.", "")
    text = re.sub(r"<class '([\w.]+)'>", lambda m: m.group(1).split(".")[-1], text)
    text = re.sub(r"\b[\w.]+\.(\w+Section)\b", r"\1", text)
    return " or ".join(f"`{t}`" for t in text.replace("None", "null").split(" | "))


def _section(cls, texts: dict[str, str]) -> str:
    hints = typing.get_type_hints(cls)
    rows = []
    # the loader's own fields (Recipe.path: the file's path) are no keys to write
    loader = set(getattr(cls, "_SET_BY_LOADER", ()))
    for f in dataclasses.fields(cls):
        if f.name in loader:
            continue
        default = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
            default = "a section" if dataclasses.is_dataclass(value) else value
            shown = "the section's defaults" if default == "a section" else _default(default)
        else:
            shown = _default(default)
        if f.name not in texts:
            raise KeyError(
                f"{cls.__name__}.{f.name} has no description in docs/gen_reference.py; add one"
            )
        rows.append([f"`{f.name}`", _type_name(hints[f.name]), shown, texts[f.name]])
    extra = sorted(set(texts) - {f.name for f in dataclasses.fields(cls)} - loader)
    if extra:
        raise KeyError(f"docs/gen_reference.py describes keys {cls.__name__} has not: {extra}")
    return _table(["key", "type", "default", "meaning"], rows)


def _docstring_args(cls) -> dict[str, str]:
    """``name: text`` entries of a Google-style ``Args:`` / ``Attributes:`` block."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    block = False
    name = None
    for line in doc.splitlines():
        if re.match(r"^(Args|Attributes):\s*$", line):
            block = True
            continue
        if block and line and not line.startswith(" "):
            block = False
        if not block:
            continue
        m = re.match(r"^    (\w+)(?: \([^)]*\))?: (.*)$", line)
        if m:
            name = m.group(1)
            out[name] = m.group(2)
        elif name and line.startswith("        "):
            out[name] += " " + line.strip()
    return {k: _md(v) for k, v in out.items()}


def _options_rows(cls, prefix: str = "") -> list[list[str]]:
    texts = _docstring_args(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        default = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if dataclasses.is_dataclass(default):
            rows += _options_rows(type(default), f"{prefix}{f.name}.")
            continue
        text = texts.get(f.name)
        if text is None:
            raise KeyError(f"{cls.__name__}.{f.name} is not described in its docstring")
        rows.append([f"`{prefix}{f.name}`", _default(default), text])
    return rows


def recipe() -> str:
    from torchikkt.config import Recipe

    return _section(Recipe, RECIPE_KEYS)


def recipe_problem() -> str:
    from torchikkt.config import ProblemSection

    return _section(ProblemSection, PROBLEM_KEYS)


def recipe_fit() -> str:
    from torchikkt.config import FitSection

    return _section(FitSection, FIT_KEYS)


def recipe_scenes() -> str:
    from torchikkt.config import ScenesSection

    return _section(ScenesSection, SCENES_KEYS)


def recipe_plan() -> str:
    from torchikkt.plan import PlanOptions

    return _table(["key", "default", "meaning"], _options_rows(PlanOptions))


def recipe_robot() -> str:
    from torchikkt.robot.recipe import ROBOT_KEYS

    missing = [k for k in ROBOT_KEYS if k not in ROBOT_KEYS_TEXT]
    extra = sorted(set(ROBOT_KEYS_TEXT) - set(ROBOT_KEYS))
    if missing or extra:
        raise KeyError(f"robot keys: describe {missing}, drop {extra} in docs/gen_reference.py")
    return _table(["key", "meaning"], [[f"`{k}`", ROBOT_KEYS_TEXT[k]] for k in ROBOT_KEYS])


def term_types() -> str:
    import torchikkt.robot  # noqa: F401  (registers the robot term types)
    from torchikkt.problem.registry import TERM_TYPES

    rows = []
    for kind, factory in TERM_TYPES.items():
        if kind not in TERM_TEXT:
            raise KeyError(f"term type {kind!r} has no description in docs/gen_reference.py")
        params = inspect.signature(factory).parameters
        keys = []
        for p in params.values():
            if p.name in PIPELINE_ONLY or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                continue
            if p.default is p.empty:
                keys.append(f"`{p.name}`")
            else:
                keys.append(f"`{p.name}={_default(p.default).strip('`')}`")
        rows.append([f"`{kind}`", TERM_TEXT[kind], ", ".join(keys)])
    extra = sorted(set(TERM_TEXT) - set(TERM_TYPES))
    if extra:
        raise KeyError(f"docs/gen_reference.py describes term types that are gone: {extra}")
    return _table(["type", "what", "keys (`key=default`; no default: required)"], rows)


# --- report.json ------------------------------------------------------------------------


def report() -> str:
    import torchikkt.report as rep

    doc = rep.__doc__ or ""
    texts: dict[str, str] = {}
    for m in re.finditer(r"^``(\w+)``\n((?:    .*\n?)+)", doc, flags=re.M):
        texts[m.group(1)] = _md(m.group(2))
    missing = [k for k in rep.REPORT_KEYS if k not in texts]
    if missing:
        raise KeyError(f"report keys without a description in torchikkt/report.py: {missing}")
    return _table(["key", "value"], [[f"`{k}`", texts[k]] for k in rep.REPORT_KEYS])


GENERATORS = {
    "cli": cli,
    "recipe": recipe,
    "recipe-problem": recipe_problem,
    "recipe-fit": recipe_fit,
    "recipe-scenes": recipe_scenes,
    "recipe-plan": recipe_plan,
    "recipe-robot": recipe_robot,
    "term-types": term_types,
    "report": report,
}
PAGES = ("reference/cli.md", "reference/recipes.md", "reference/report.md")


def render_page(text: str) -> str:
    """``text`` with every generated table made afresh."""
    return MARKER.sub(lambda m: m.group(1) + GENERATORS[m.group(2)]() + m.group(4), text)


def stale_pages() -> list[str]:
    return [
        p
        for p in PAGES
        if render_page((ROOT / "docs" / p).read_text()) != (ROOT / "docs" / p).read_text()
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the pages' tables")
    parser.add_argument("--check", action="store_true", help="exit 1 if a page is stale")
    args = parser.parse_args(argv)
    if args.write:
        for p in PAGES:
            path = ROOT / "docs" / p
            path.write_text(render_page(path.read_text()))
        return 0
    stale = stale_pages()
    if stale:
        print(f"stale: {stale}; run python docs/gen_reference.py --write")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Property tests of the recipe schema: any mapping gives a recipe or a ConfigError.

Hypothesis builds mappings from the schema's own keys, unknown keys (text, integers) and
values of every YAML kind (nested too), at the top level, in each section and in the
``robot:`` section. Whatever comes, :func:`~torchikkt.config.recipe_from_dict` returns a
:class:`~torchikkt.config.Recipe` or raises :class:`~torchikkt.errors.ConfigError`: never a
raw ``TypeError`` / ``KeyError`` / ``ValueError`` from inside. A recipe that loads writes back
to YAML and loads again as the same recipe.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import yaml

from torchikkt import errors as E
from torchikkt.config import FitSection, ProblemSection, Recipe, ScenesSection, recipe_from_dict
from torchikkt.robot import robot_scene
from torchikkt.robot.recipe import ROBOT_KEYS

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / "recipes" / "point2d.yaml").read_text())

SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.one_of(st.text(max_size=4), st.integers(0, 3)), inner, max_size=3),
    ),
    max_leaves=8,
)


def keys_of(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def section_mapping(names: list[str]):
    """Mappings with the section's keys (and some unknown ones) and any values."""
    key = st.one_of(st.sampled_from(names), st.text(max_size=4), st.integers(0, 2))
    return st.dictionaries(key, VALUES, max_size=4)


SETTINGS = hypothesis.settings(max_examples=150, deadline=None, derandomize=True)


def load_or_config_error(data) -> Recipe | None:
    try:
        return recipe_from_dict(data, "prop.yaml")
    except E.ConfigError:
        return None


def as_yaml(recipe: Recipe) -> str:
    data = dataclasses.asdict(recipe)
    data.pop("path")
    return yaml.safe_dump(data, sort_keys=True)


def check_round_trip(recipe: Recipe | None) -> None:
    if recipe is not None:
        again = recipe_from_dict(yaml.safe_load(as_yaml(recipe)), "prop.yaml")
        assert as_yaml(again) == as_yaml(recipe)


@SETTINGS
@hypothesis.given(data=section_mapping([*keys_of(Recipe)]))
def test_any_top_level_mapping_loads_or_is_a_config_error(data):
    check_round_trip(load_or_config_error(data))


@SETTINGS
@hypothesis.given(
    section=st.sampled_from(["problem", "fit", "scenes", "demo_scenes"]),
    body=st.one_of(VALUES, section_mapping([*keys_of(FitSection), *keys_of(ScenesSection)])),
)
def test_any_section_loads_or_is_a_config_error(section, body):
    data = copy.deepcopy(BASE)
    data[section] = body
    check_round_trip(load_or_config_error(data))


@SETTINGS
@hypothesis.given(edits=section_mapping(keys_of(ProblemSection)))
def test_any_problem_section_edit_loads_or_is_a_config_error(edits):
    data = copy.deepcopy(BASE)
    data["problem"] = {**data["problem"], **edits}
    check_round_trip(load_or_config_error(data))


@hypothesis.settings(max_examples=50, deadline=None, derandomize=True)
@hypothesis.given(
    fit=st.fixed_dictionaries(
        {},
        optional={
            "tol": st.floats(1e-12, 1.0),
            "feasibility_tol": st.floats(1e-12, 1.0),
            "check_feasibility": st.booleans(),
            "nonneg": st.booleans(),
            "method": st.sampled_from(["joint", "projected"]),
            "sparsity": st.sampled_from([None, "l2", "lp"]),
            "gamma": st.floats(0.0, 10.0),
            "p": st.floats(1.01, 6.0),
            "restarts": st.integers(1, 20),
            "relevance": st.floats(0.0, 1.0),
            "check_minima": st.booleans(),
            "identifiability": st.booleans(),
        },
    )
)
def test_valid_fit_sections_load_and_round_trip(fit):
    data = copy.deepcopy(BASE)
    data["fit"] = fit
    recipe = recipe_from_dict(data, "prop.yaml")  # every value in range: it loads
    assert dataclasses.asdict(recipe.fit) == {**dataclasses.asdict(FitSection()), **fit}
    check_round_trip(recipe)


ROBOT_VALUES = st.one_of(
    VALUES,
    st.sampled_from(["iiwa7", "hand2f", "ee", "link_3", "joint_1", "robot", "world"]),
    st.lists(st.sampled_from(["joint_1", "joint_2", "joint_9"]), max_size=3),
    st.fixed_dictionaries({"link": st.sampled_from(["ee", "link_2", "nope"])}),
)


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(
    section=st.dictionaries(
        st.one_of(st.sampled_from(ROBOT_KEYS), st.text(max_size=3)), ROBOT_VALUES, max_size=4
    )
)
def test_any_robot_section_gives_a_scene_or_a_library_error(section):
    try:
        robot_scene(section)
    except (E.ConfigError, E.RobotModelError):
        pass

"""Recipe ``times`` as inclusive ranges: ``"1:15"`` and ``{from: 1, to: 15}``."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from torchikkt.config import recipe_from_dict
from torchikkt.errors import ConfigError
from torchikkt.pipeline import build_problem
from torchikkt.problem.terms import resolve_times

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "spec, steps",
    [
        ("1:5", [1, 2, 3, 4, 5]),  # both ends included
        ({"from": 1, "to": 5}, [1, 2, 3, 4, 5]),
        ("2:10:4", [2, 6, 10]),
        ({"from": 1, "to": 15, "step": 7}, [1, 8, 15]),
        ("-3:-1", [18, 19, 20]),  # negative ends count from the end, as single steps do
        ("7:7", [7]),
    ],
)
def test_ranges_give_the_listed_steps(spec, steps):
    assert resolve_times(spec, 20).tolist() == steps
    assert resolve_times(spec, 20).tolist() == resolve_times(steps, 20).tolist()


@pytest.mark.parametrize(
    "spec, match",
    [
        ("5:1", "empty range"),
        ({"from": 1}, "keys from and to"),
        ({"from": 1, "to": 3, "every": 1}, "keys from and to"),
        ("a:b", "inclusive range"),
        ("0:3", "outside 1..20"),
        ("1:25", "outside 1..20"),
        ({"from": 1.5, "to": 3}, "from"),
    ],
)
def test_bad_ranges_are_config_errors(spec, match):
    with pytest.raises(ConfigError, match=match):
        resolve_times(spec, 20)


def test_a_recipe_with_ranges_builds_the_same_problem_as_with_lists():
    data = yaml.safe_load((ROOT / "recipes" / "point2d.yaml").read_text())
    listed = build_problem(recipe_from_dict(data, "point2d.yaml"), 20, 2, 5)
    features = data["problem"]["features"]
    for f in features:
        if f.get("name") == "via":
            f["times"] = "6:8"
        if f.get("name") == "contact":
            f["times"] = {"from": 12, "to": 14}
    ranged = build_problem(recipe_from_dict(data, "point2d.yaml"), 20, 2, 5)
    for a, b in zip(listed.features, ranged.features):
        assert a.name == b.name and a.steps(20).tolist() == b.steps(20).tolist()

"""``FitResult.compare``: the relative error to known weights, as report.json's
``truth_rel_error``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchikkt.config import load_recipe
from torchikkt.errors import ConfigError
from torchikkt.pipeline import run_fit

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def point2d(tmp_path_factory):
    recipe = load_recipe(ROOT / "recipes" / "point2d.yaml")
    return recipe, run_fit(recipe, tmp_path_factory.mktemp("fit"))


def test_compare_is_the_reports_truth_rel_error(point2d):
    recipe, run = point2d
    assert run.result.compare(recipe.truth) == pytest.approx(run.report["truth_rel_error"])
    assert run.result.compare(recipe.truth) < 1e-6


def test_compare_against_slot_weights_and_by_hand(point2d):
    _, run = point2d
    w = run.result.weights
    assert run.result.compare(w * 7.0) == pytest.approx(0.0, abs=1e-15)  # scale-free
    other = w.clone()
    other[0] += 0.1
    t = other / other.sum()
    expected = float((w / w.sum() - t).norm() / t.norm())
    assert run.result.compare(other) == pytest.approx(expected, rel=1e-12)
    # a mapping with one value per active step equals the flat vector
    per_step = {k: v.tolist() for k, v in run.result.feature_weights.items()}
    assert run.result.compare(per_step) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize(
    "weights, match",
    [
        ({"nope": 1.0}, "unknown features"),
        ({"via": [1.0, 2.0]}, "active on 3 steps"),
        ({"via": 0.0}, "nonzero sum"),
        (torch.ones(2), "slot weights given"),
    ],
)
def test_compare_rejects_bad_weights(point2d, weights, match):
    _, run = point2d
    with pytest.raises(ConfigError, match=match):
        run.result.compare(weights)

"""FitOptions: one home for the fit options; every keyword keeps working beside it."""

from __future__ import annotations

import dataclasses

import pytest
from helpers import assert_close
from test_fit import hidden, new_cost

import torchikkt
from torchikkt.config import FitSection, fit_options
from torchikkt.errors import ConfigError
from torchikkt.kkt import FitOptions, fit, fit_linear


def test_fit_options_reject_unknown_keys_and_bad_values():
    with pytest.raises(ConfigError, match=r"unknown fit options \['tolerance'\]; known: "):
        FitOptions.from_dict({"tolerance": 1e-6})
    with pytest.raises(ConfigError, match=r"fit option method: expected one of"):
        FitOptions(method="dense")
    with pytest.raises(ConfigError, match=r"fit option tol: expected a number > 0"):
        FitOptions.from_dict({"tol": -1})
    with pytest.raises(ConfigError, match=r"unknown fit options \['nope'\]"):
        FitOptions().replace(nope=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        FitOptions().tol = 1.0  # type: ignore[misc]
    opts = FitOptions.from_dict({"tol": 1e-7, "nonneg": True, "restarts": 3})
    assert (opts.tol, opts.nonneg, opts.restarts, opts.method) == (1e-7, True, 3, "joint")
    assert FitOptions.from_dict(opts.to_dict()) == opts
    assert torchikkt.FitOptions is FitOptions


def test_options_give_the_same_fit_as_keywords_and_keywords_override():
    _, _, problem, demos = hidden("direct", "ineq")
    by_keywords = fit_linear(new_cost("direct"), problem, demos.x, demos.y, nonneg=True, eps=1e-11)
    opts = FitOptions(nonneg=True, eps=1e-11)
    by_options = fit_linear(new_cost("direct"), problem, demos.x, demos.y, options=opts)
    assert_close(by_options.weights, by_keywords.weights, rtol=0, atol=0)
    mapping = fit(new_cost("direct"), problem, demos.x, demos.y, options={"nonneg": True})
    assert_close(mapping.weights, by_keywords.weights, rtol=1e-8, atol=1e-10)
    # a keyword given beside the options wins over the same field
    projected = fit_linear(
        new_cost("direct"),
        problem,
        demos.x,
        demos.y,
        options=FitOptions(method="joint"),
        method="projected",
    )
    assert projected.method == "projected"


def test_the_recipe_section_is_fit_options_with_the_same_defaults():
    section = FitSection(tol=1e-7, nonneg=True, method="projected", restarts=3)
    opts = section.to_options()
    assert isinstance(opts, FitOptions)
    assert (opts.tol, opts.nonneg, opts.method, opts.restarts) == (1e-7, True, "projected", 3)
    # every recipe key but identifiability is a fit option, with the same default
    default = FitOptions()
    for f in dataclasses.fields(FitSection):
        if f.name != "identifiability":
            assert getattr(FitSection(), f.name) == getattr(default, f.name), f.name
    assert fit_options(section, True)["method"] == "projected"

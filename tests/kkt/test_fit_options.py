"""FitOptions: one home for the fit options; every keyword keeps working beside it."""

from __future__ import annotations

import dataclasses

import pytest
from helpers import assert_close
from test_fit import hidden, new_cost

import torchikkt
from torchikkt.config import FitSection, fit_options
from torchikkt.errors import ConfigError
from torchikkt.fit_options import FitKeywords, LinearKeywords, NonlinearKeywords, SharedKeywords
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


def test_the_recipe_section_takes_its_fields_from_fit_options():
    """``FitSection`` declares no fit option itself (duplicates D7): its fields are
    ``FIT_KEYS`` with FitOptions' types and defaults, then its own ``identifiability``."""
    import typing

    from torchikkt.fit_options import FIT_KEYS, fit_option_fields

    names = [f.name for f in dataclasses.fields(FitSection)]
    assert names == [*FIT_KEYS, "identifiability"]
    section_types = typing.get_type_hints(FitSection)
    option_types = typing.get_type_hints(FitOptions)
    defaults = {f.name: f.default for f in dataclasses.fields(FitOptions)}
    for k in FIT_KEYS:
        assert section_types[k] == option_types[k], k
        assert getattr(FitSection(), k) == defaults[k], k
    assert set(FIT_KEYS) < set(defaults)  # the rest (eps, seed, ...) are no recipe keys
    # the decorator copies whatever FitOptions declares, before the class's own fields

    @fit_option_fields
    class Section:
        extra: int = 1

    made = Section()
    assert [f.name for f in dataclasses.fields(made)][-1] == "extra"
    assert made.tol == FitOptions().tol and made.extra == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.tol = 1.0  # type: ignore[misc]


def test_keywords_are_checked_per_fit():
    _, _, problem, demos = hidden("direct", "ineq")
    with pytest.raises(ConfigError, match=r"fit_linear takes no keyword restarts \(the nonlinear"):
        fit_linear(new_cost("direct"), problem, demos.x, demos.y, restarts=2)
    with pytest.raises(TypeError, match="unexpected keyword argument 'tolerance'"):
        fit_linear(new_cost("direct"), problem, demos.x, demos.y, tolerance=1e-7)
    # the keyword lists are FitOptions' fields, grouped as FitOptions groups them
    fields = {f.name for f in dataclasses.fields(FitOptions)}
    assert set(FitKeywords.__annotations__) == fields
    assert set(SharedKeywords.__annotations__) == set(FitOptions.SHARED)
    assert set(LinearKeywords.__annotations__) == set(FitOptions.SHARED + FitOptions.LINEAR)
    assert set(NonlinearKeywords.__annotations__) == set(FitOptions.SHARED + FitOptions.NONLINEAR)


def test_every_fit_entry_point_takes_fit_options():
    """``options`` (``fit_options`` beside fit_corrected's planner options) gives the same
    fit as the keyword it replaces; the keyword, where given, wins."""
    from test_noisy_fits import _cost as contact_cost

    from torchikkt.experiments import point2d
    from torchikkt.kkt import fit_gls, select_features

    teacher = point2d.teacher("in-span")
    x0, y = point2d.make_scenes(3)
    x = point2d.reference_motions(x0, y, "in-span")
    problem = point2d.problem(features=teacher.features)
    by_kw = fit_gls(contact_cost(teacher), problem, x, y, active_tol=1e-5, iterations=2)
    by_opt = fit_gls(
        contact_cost(teacher), problem, x, y, options=FitOptions(tol=1e-5), iterations=2
    )
    assert_close(by_opt.rho, by_kw.rho, rtol=0, atol=0)
    with pytest.raises(ConfigError, match="fit option tol"):
        fit_gls(contact_cost(teacher), problem, x, y, options={"tol": -1.0})
    # select_features: nonneg from the options where no keyword is given
    from torchikkt.kkt.discovery import _Fits

    fits = _Fits({}, {}, problem, x, y, FitOptions(nonneg=False))
    assert fits.options.nonneg is False
    candidates = [dataclasses.make_dataclass("C", ["term", "weights"])(t, "shared")
                  for t in teacher.features]  # fmt: skip
    a = select_features(candidates, problem, x, y, options={"nonneg": True})
    b = select_features(candidates, problem, x, y)
    assert a.chosen == b.chosen and [s.loss for s in a.tried] == [s.loss for s in b.tried]
    assert_close(a.fit.weights, b.fit.weights, rtol=1e-7, atol=1e-9)
    assert len(a.tried) == len(b.tried) > 1


def test_kernel_and_joint_fits_read_tol_from_the_options():
    import inspect

    from torchikkt.kkt import cross_validate_width, fit_corrected, fit_joint, fit_kernel

    for entry in (fit_joint, fit_kernel, cross_validate_width):
        params = inspect.signature(entry).parameters
        assert "options" in params and params["tol"].default is None, entry.__name__
    params = inspect.signature(fit_corrected).parameters
    assert "fit_options" in params and params["active_tol"].default is None

"""PlanOptions in groups: every flat name of before still works, groups reject unknown keys."""

from __future__ import annotations

import copy
import dataclasses
import pickle

import pytest

from torchikkt.errors import ConfigError
from torchikkt.plan import PlanOptions
from torchikkt.plan.option_groups import FLAT_NAMES, GROUPS, InnerSolver, LineSearch, Tolerances

OLD_DEFAULTS = {
    "tol_stationarity": 1e-9,
    "tol_violation": 1e-10,
    "max_outer": 60,
    "max_inner": 50,
    "max_iterations": 1000,
    "mu_init": 10.0,
    "mu_relative": True,
    "mu_factor": 10.0,
    "mu_max": 1e9,
    "violation_decrease": 0.25,
    "inner_tol_init": 1e-3,
    "inner_tol_factor": 0.1,
    "inner_rtol": 1e-3,
    "damping_init": 1e-9,
    "damping_min": 1e-12,
    "damping_max": 1e8,
    "damping_increase": 10.0,
    "damping_decrease": 0.3,
    "armijo": 1e-4,
    "backtrack": 0.5,
    "max_backtracks": 30,
    "polish": True,
    "polish_start": 1e-2,
    "polish_iterations": 30,
    "polish_active_tol": 0.0,
    "polish_active_set_changes": 20,
    "polish_damped": True,
    "second_order": True,
    "exact_polish_hessian": True,
    "general_hessian": "auto",
    "cost_order": None,
    "backend": "auto",
    "qp": "auto",
    "qp_iterations": 30,
    "stall_outer": 6,
    "warn": True,
}
"""The 36 flat fields of PlanOptions before the groups, with their defaults."""


def test_every_old_flat_name_is_an_attribute_with_its_old_default():
    opts = PlanOptions()
    assert set(OLD_DEFAULTS) == set(FLAT_NAMES) | {"max_iterations", "backend", "warn"}
    for name, default in OLD_DEFAULTS.items():
        assert getattr(opts, name) == default, name


@pytest.mark.parametrize("name", sorted(FLAT_NAMES))
def test_a_flat_keyword_sets_its_group_field(name):
    group, key = FLAT_NAMES[name]
    value = {bool: lambda v: not v, float: lambda v: v * 0.5, int: lambda v: v + 1}
    old = OLD_DEFAULTS[name]
    if name == "second_order":
        new = "auto"
    elif name in ("general_hessian",):
        new = "dense"
    elif name == "qp":
        new = "off"
    elif name == "cost_order":
        new = 2
    elif name == "polish_active_tol":
        new = 1e-3
    else:
        new = value[type(old)](old)
    opts = PlanOptions(**{name: new})
    assert getattr(opts, name) == new and getattr(getattr(opts, group), key) == new
    assert PlanOptions.from_dict({name: new}) == opts
    assert dataclasses.replace(PlanOptions(), **{name: new}) == opts


def test_groups_are_frozen_and_reject_unknown_keys():
    opts = PlanOptions(line_search={"armijo": 1e-3}, mu_init=0.1)
    assert opts.line_search == LineSearch(armijo=1e-3) and opts.armijo == 1e-3
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.line_search.armijo = 0.1  # type: ignore[misc]
    with pytest.raises(ConfigError, match=r"line_search\.armij.*armijo"):
        PlanOptions.from_dict({"line_search": {"armij": 1e-3}})
    with pytest.raises(ConfigError, match="unknown plan options"):
        PlanOptions.from_dict({"tolerance": 1e-3})
    with pytest.raises(TypeError):
        PlanOptions(mu_initial=0.1)
    with pytest.raises(ConfigError, match="plan option inner must be"):
        PlanOptions(inner=3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="inner.gn_slow"):
        PlanOptions(inner=InnerSolver(gn_slow=-1.0))
    with pytest.raises(ConfigError, match="tol_stationarity"):
        PlanOptions(tolerances=Tolerances(stationarity=0.0))


def test_flat_names_win_over_their_group_and_dicts_round_trip():
    opts = PlanOptions(warn=False, mu_init=0.1, max_iterations=400, polish_damped=False)
    assert PlanOptions.from_dict(opts.to_dict()) == opts
    standalone = {"method", "max_iterations", "backend", "warn"}
    assert set(opts.to_dict()) == {g.key for g in GROUPS} | standalone
    # the recipe pattern {**opts.to_dict(), key: value}
    more = PlanOptions.from_dict({**opts.to_dict(), "mu_init": 1.0, "max_iterations": 50})
    assert (more.mu_init, more.max_iterations, more.polish_damped) == (1.0, 50, False)
    both = PlanOptions(penalty={"mu_init": 5.0, "mu_factor": 3.0}, mu_init=0.5)
    assert (both.mu_init, both.mu_factor) == (0.5, 3.0)
    assert PlanOptions.from_dict({"mu_init": 1}).mu_init == 1.0  # ints become floats
    nested = PlanOptions.from_dict({"penalty": {"mu_init": 2}}).mu_init
    assert nested == 2.0 and isinstance(nested, float)
    assert pickle.loads(pickle.dumps(opts)) == opts and hash(copy.deepcopy(opts)) == hash(opts)


def test_key_types_name_every_flat_key():
    types = PlanOptions.key_types()
    assert set(types) == set(OLD_DEFAULTS) | {"method"}  # method: a new standalone key
    assert types["method"] is str
    assert types["tol_stationarity"] is float and types["max_outer"] is int

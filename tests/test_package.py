"""The package's public surface: names at the top level do not shadow its subpackages."""

from __future__ import annotations

import importlib
import types

import pytest

import torchikkt

SUBPACKAGES = ["problem", "costs", "kkt", "plan", "robot", "data", "baselines", "reproduce"]


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackages_stay_reachable_as_attributes(name):
    module = importlib.import_module(f"torchikkt.{name}")
    # `import torchikkt.plan.solver as s` resolves torchikkt.plan by attribute: a top-level
    # function named like a subpackage would break it.
    assert getattr(torchikkt, name) is module
    assert isinstance(module, types.ModuleType)


def test_every_exported_name_exists():
    missing = [name for name in torchikkt.__all__ if not hasattr(torchikkt, name)]
    assert not missing, missing

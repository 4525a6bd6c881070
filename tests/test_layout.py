"""The package's layout: what is shipped never imports what is measured; moved names still work."""

from __future__ import annotations

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

import torchikkt
from torchikkt import deprecation

PACKAGE = Path(torchikkt.__file__).resolve().parent
MEASURED = ("torchikkt.experiments", "torchikkt.bench")
"""Packages of experiments and benchmarks: beside the product, never under it."""
ON_TOP = ("torchikkt.cli",)
"""Modules that dispatch to the measured packages (through their registries)."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def product_modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        if not name.startswith(MEASURED) and name not in ON_TOP:
            yield name, path


def test_product_never_imports_experiments_or_benchmarks():
    offenders = {
        name: sorted(m for m in imports_of(path) if m.startswith(MEASURED))
        for name, path in product_modules()
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert offenders == {}


def test_the_import_graph_test_sees_relative_imports():
    # the check above must be able to fail: the CLI does import the registries
    assert "torchikkt.bench.registry" in imports_of(PACKAGE / "cli.py")
    assert "torchikkt.experiments.registry" in imports_of(PACKAGE / "cli.py")
    assert "torchikkt.plan.solver" in imports_of(PACKAGE / "plan" / "__init__.py")


def test_plan_exports_no_bench_helper():
    import torchikkt.plan as plan

    assert not [n for n in plan.__all__ if "bench" in n or n in ("arm_problem", "scipy_plan")]


@pytest.mark.parametrize(
    ("old", "new"),
    sorted(deprecation.MOVED_MODULES.items())
    + [
        ("torchikkt.reproduce", "torchikkt.experiments"),
        ("torchikkt.reproduce.lasa", "torchikkt.experiments.lasa"),
        ("torchikkt.reproduce.registry", "torchikkt.experiments.registry"),
    ],
)
def test_a_moved_module_is_the_new_module_and_warns(old, new):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        module = importlib.import_module(old)
    assert module is importlib.import_module(new)
    assert module.__spec__.name == new  # the real module keeps its own spec


@pytest.mark.parametrize(("key", "target"), sorted(deprecation.MOVED_NAMES.items()))
def test_a_moved_name_resolves_and_warns(key, target):
    module, name = key
    new_module, _, qualname = target.partition(":")
    with pytest.warns(DeprecationWarning, match=f"{module}.{name} moved to"):
        obj = getattr(importlib.import_module(module), name)
    assert obj is getattr(importlib.import_module(new_module), qualname)


def test_the_old_scenes_module_serves_tasks_and_the_experiment_steps():
    sys.modules.pop("torchikkt.reproduce.scenes", None)
    from torchikkt.experiments.robot_common import learn_and_plan
    from torchikkt.tasks.robot import RobotTask, door_task

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        scenes = importlib.import_module("torchikkt.reproduce.scenes")
        with pytest.raises(DeprecationWarning):
            scenes.door_task  # noqa: B018
    with pytest.warns(DeprecationWarning):
        assert scenes.door_task is door_task
    with pytest.warns(DeprecationWarning):
        assert scenes.learn_and_plan is learn_and_plan
    with pytest.warns(DeprecationWarning):
        assert scenes.design_cost is RobotTask.design
    with pytest.raises(AttributeError):
        scenes.no_such_name  # noqa: B018


def test_an_unknown_name_is_still_an_attribute_error():
    import torchikkt.plan as plan

    with pytest.raises(AttributeError, match="no_such_name"):
        plan.no_such_name  # noqa: B018

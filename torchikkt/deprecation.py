"""Deprecated names: where a public module or name moved, and the alias that keeps it working.

A moved name keeps working for one minor version and warns (:class:`DeprecationWarning`)
when used. The tables name the new places as strings, so the product packages that install
the aliases never import what moved out of them (the experiments and benchmarks).

- :data:`MOVED_MODULES`: old module -> new module. ``import old`` gives the new module object
  itself (one module, so state set on either name is seen by both).
- :data:`MOVED_PACKAGES`: old package -> new package; every submodule follows.
- :data:`MOVED_NAMES`: ``(old module, name)`` -> ``"new.module:qualified.name"``, served by the
  old module's ``__getattr__`` (:func:`moved_attribute`).
- :data:`COMPOSITE_MODULES`: an old module whose names went to several new places.

Removed in 0.3.0 (the release after the one that moved them, 0.2.0).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
import warnings
from typing import Any

__all__ = [
    "COMPOSITE_MODULES",
    "MOVED_MODULES",
    "MOVED_NAMES",
    "MOVED_PACKAGES",
    "REMOVED_IN",
    "install",
    "moved_attribute",
]

REMOVED_IN = "0.3.0"

MOVED_PACKAGES: dict[str, str] = {"torchikkt.reproduce": "torchikkt.experiments"}

MOVED_MODULES: dict[str, str] = {
    "torchikkt.plan.bench": "torchikkt.bench.plan",
    "torchikkt.plan.bench_ipopt": "torchikkt.bench.plan_ipopt",
    "torchikkt.plan.ipopt": "torchikkt.bench.ipopt",
    "torchikkt.plan.qp": "torchikkt.plan.convex",
    "torchikkt.kkt.bench": "torchikkt.bench.fit",
    "torchikkt.kkt.qp": "torchikkt.kkt.exact",
    "torchikkt.robot.bench": "torchikkt.bench.kinematics",
}

MOVED_NAMES: dict[tuple[str, str], str] = {
    ("torchikkt.plan", "arm_problem"): "torchikkt.tasks.arm:arm_problem",
    ("torchikkt.plan", "bench_plan"): "torchikkt.bench.plan:bench_plan",
    ("torchikkt.plan", "bench_banded_solve"): "torchikkt.bench.plan:bench_banded_solve",
    ("torchikkt.plan", "scipy_plan"): "torchikkt.bench.scipy_reference:scipy_plan",
    # two functions were named build_problem: the section-level one got its own name
    ("torchikkt.config", "build_problem"): "torchikkt.config:problem_from_section",
}

COMPOSITE_MODULES: dict[str, dict[str, str]] = {
    # The robot tasks went to the product, the learning steps around them stayed with the
    # experiments; the task helpers became methods of RobotTask.
    "torchikkt.reproduce.scenes": {
        "*": "torchikkt.tasks.robot",
        "Learned": "torchikkt.experiments.robot_common:Learned",
        "learn_and_plan": "torchikkt.experiments.robot_common:learn_and_plan",
        "trajectory_error": "torchikkt.experiments.robot_common:trajectory_error",
        "design_cost": "torchikkt.tasks.robot:RobotTask.design",
        "full_weights": "torchikkt.tasks.robot:RobotTask.full_weights",
        "weight_errors": "torchikkt.tasks.robot:RobotTask.weight_errors",
        "contact_violation": "torchikkt.tasks.robot:RobotTask.contact_violation",
        "Design": "torchikkt.kkt.design:Design",
        "Scaled": "torchikkt.problem:Scaled",
        "AttachedHinge": "torchikkt.robot:AttachedHinge",
        "AxisDots": "torchikkt.robot:AxisDots",
    }
}


def _warn(old: str, new: str, stacklevel: int = 3) -> None:
    warnings.warn(
        f"{old} moved to {new}; the old name is removed in torchikkt {REMOVED_IN}",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def _resolve(target: str) -> Any:
    """``"pkg.module:Qual.name"`` -> the object (``"pkg.module"`` alone: the module)."""
    module_name, _, qualname = target.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in filter(None, qualname.split(".")):
        obj = getattr(obj, part)
    return obj


def moved_attribute(module: str, name: str) -> Any:
    """The object behind a moved ``module.name`` (a module's ``__getattr__`` calls this).

    Raises:
        AttributeError: ``name`` never lived in ``module``.
    """
    target = MOVED_NAMES.get((module, name))
    if target is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    _warn(f"{module}.{name}", target.replace(":", "."))
    return _resolve(target)


def _new_module_name(fullname: str) -> str | None:
    if fullname in MOVED_MODULES:
        return MOVED_MODULES[fullname]
    for old, new in MOVED_PACKAGES.items():
        if fullname == old or fullname.startswith(old + "."):
            return new + fullname[len(old) :]
    return None


def _composite(fullname: str, table: dict[str, str]) -> types.ModuleType:
    module = types.ModuleType(fullname, f"Deprecated: {fullname} (see torchikkt.deprecation).")

    def __getattr__(name: str) -> Any:
        target = table.get(name)
        if target is None:
            base = _resolve(table["*"])
            if not hasattr(base, name) or name.startswith("_"):
                raise AttributeError(f"module {fullname!r} has no attribute {name!r}")
            target = f"{table['*']}:{name}"
        _warn(f"{fullname}.{name}", target.replace(":", "."))
        return _resolve(target)

    module.__getattr__ = __getattr__  # type: ignore[method-assign]
    return module


class _AliasLoader(importlib.abc.Loader):
    """Loads an old module name as the new module object (or a composite of several)."""

    def __init__(self, new: str | None):
        self.new = new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        if self.new is None:
            return _composite(spec.name, COMPOSITE_MODULES[spec.name])
        _warn(spec.name, self.new, stacklevel=5)
        module = importlib.import_module(self.new)
        # the import system sets __spec__ on what create_module returns: keep the real one
        self._real_spec = module.__spec__
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        if self.new is not None:
            module.__spec__ = self._real_spec


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):  # noqa: ANN001 (the finder protocol)
        if fullname in COMPOSITE_MODULES:
            return importlib.util.spec_from_loader(fullname, _AliasLoader(None))
        new = _new_module_name(fullname)
        if new is None:
            return None
        return importlib.util.spec_from_loader(fullname, _AliasLoader(new))


_FINDER = _AliasFinder()


def install() -> None:
    """Put the alias finder first on :data:`sys.meta_path` (idempotent; torchikkt calls it)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _FINDER)

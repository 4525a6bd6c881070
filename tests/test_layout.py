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


# --- seams: what crosses a module line is public ------------------------------------------

PRIVATE_IMPORTS_ALLOWED: set[str] = set()
"""Empty: the planner's kernel has its public internal interface (plan/evaluation.py,
plan/affine.py, plan/model.py, plan/backends/host_band.py; issue 20, item 5)."""


def private_imports(path: Path) -> list[str]:
    """``module:name`` of every name with one leading underscore that ``path`` imports
    (``from m import _x``, ``from m import _x as y``, ``import m._x``; dunders are fine)."""

    def private(part: str) -> bool:
        return part.startswith("_") and not part.startswith("__")

    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            mod = "." * node.level + (node.module or "")
            out.extend(f"{mod}:{a.name}" for a in node.names if private(a.name))
        elif isinstance(node, ast.Import):
            out.extend(a.name for a in node.names if any(map(private, a.name.split("."))))
    return out


def test_no_private_name_is_imported_across_modules():
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        got = private_imports(path)
        if got:
            found[module_name(path)] = got
    assert all(k.startswith("torchikkt.plan.") for k in PRIVATE_IMPORTS_ALLOWED)
    assert {k: v for k, v in found.items() if k not in PRIVATE_IMPORTS_ALLOWED} == {}
    # the list only shrinks: an entry that no longer imports a private name must go
    assert sorted(PRIVATE_IMPORTS_ALLOWED - set(found)) == []


def test_the_private_import_scan_sees_every_form(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "from .a import (\n    public,\n    _one,\n)\nfrom ..b import _two as two\n"
        "import torch._C\nfrom c import __version__\n"
    )
    assert private_imports(src) == [".a:_one", "..b:_two", "torch._C"]


METHOD_IDENTITY_ALLOWED: set[str] = set()
"""Empty: the planner asks the cost's capability (``Cost.sums_squared_features``)."""


def method_identity_checks(path: Path) -> list[int]:
    """Lines of ``type(x).attr is ...`` / ``is not`` comparisons (either side)."""

    def on_type(node: ast.AST) -> bool:
        return (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Call)
            and isinstance(node.value.func, ast.Name)
            and node.value.func.id == "type"
        )

    return [
        node.lineno
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Compare)
        and any(isinstance(op, (ast.Is, ast.IsNot)) for op in node.ops)
        and any(on_type(n) for n in [node.left, *node.comparators])
    ]


def test_capabilities_not_method_identity_checks(tmp_path):
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        got = method_identity_checks(path)
        if got:
            found[module_name(path)] = got
    assert {k: v for k, v in found.items() if k not in METHOD_IDENTITY_ALLOWED} == {}
    assert all(k.startswith("torchikkt.plan.") for k in METHOD_IDENTITY_ALLOWED)
    src = tmp_path / "m.py"
    src.write_text("if type(a).f is not B.f and x:\n    pass\nok = type(a) is B\n")
    assert method_identity_checks(src) == [1]  # the scan can fail; type(a) is B is fine


def test_every_warning_and_exception_class_is_defined_in_errors():
    from torchikkt import errors

    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path == PACKAGE / "errors.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and any(
                isinstance(b, ast.Name) and b.id.endswith(("Error", "Warning", "Exception"))
                for b in node.bases
            ):
                found.append(f"{module_name(path)}:{node.name}")
    assert found == []
    for name in dir(errors):
        obj = getattr(errors, name)
        if isinstance(obj, type) and issubclass(obj, Warning) and obj is not errors.IKKTWarning:
            assert issubclass(obj, errors.IKKTWarning) and issubclass(obj, UserWarning)


@pytest.mark.parametrize(
    ("old", "name"),
    [
        ("torchikkt.kkt", "FlatCostWarning"),
        ("torchikkt.kkt.minima", "FlatCostWarning"),
        ("torchikkt.kkt", "PoorFitWarning"),
        ("torchikkt.kkt.exact", "PoorFitWarning"),
        ("torchikkt.kkt", "RankDeficientWarning"),
        ("torchikkt.kkt.multipliers", "RankDeficientWarning"),
        ("torchikkt.kkt.joint", "UnidentifiableParametersWarning"),
        ("torchikkt.problem.terms", "StartFromRestWarning"),
        ("torchikkt.plan", "PlanNotConvergedWarning"),
        ("torchikkt.plan.options", "PlanNotConvergedWarning"),
        ("torchikkt.plan", "PlanNotConvergedError"),
    ],
)
def test_the_old_import_paths_of_the_warnings_are_the_same_class(old, name):
    from torchikkt import errors

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the same object: no alias
        assert getattr(importlib.import_module(old), name) is getattr(errors, name)


def test_no_library_code_silences_warnings_or_calls_private_torch():
    """Outside the measurement packages, a caller that does not want a warning passes a flag
    down (``warn=False``); no ``torch._C``."""
    measured = tuple(m.replace(".", "/") for m in MEASURED)
    silencing, private_torch = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).as_posix()
        text = path.read_text()
        if "torch._C" in text:
            private_torch.append(rel)
        if rel.startswith(measured):
            continue
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Attribute) and node.attr in (
                "simplefilter",
                "filterwarnings",
                "catch_warnings",
            ):
                silencing.append(f"{rel}:{node.lineno}")
    assert silencing == []
    assert private_torch == []


def test_no_assert_outside_plan():
    """User-reachable conditions raise the library's errors (asserts vanish under -O); the
    plan engineer converts plan/'s."""
    found = [
        f"{module_name(path)}:{node.lineno}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if not module_name(path).startswith("torchikkt.plan")
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Assert)
    ]
    assert found == []


FILE_LINES = 600
FUNCTION_LINES = 100


def long_code(root: Path) -> tuple[list[str], list[str]]:
    """Files of ``root`` over :data:`FILE_LINES` lines and functions over
    :data:`FUNCTION_LINES` (docstring included)."""
    files, functions = [], []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        name = str(path.relative_to(root))
        if text.count("\n") > FILE_LINES:
            files.append(name)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if (
                    node.end_lineno is not None
                    and node.end_lineno - node.lineno + 1 > FUNCTION_LINES
                ):
                    functions.append(f"{name}:{node.name}")
    return files, functions


def test_no_long_file_or_function_in_the_package():
    # issue 20: split along concepts before a module or a function outgrows one screenful
    # of ideas; a new exception needs a reason in the architecture page, not a raised limit
    assert long_code(PACKAGE) == ([], [])


def test_the_length_check_can_fail(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(FUNCTION_LINES + 1))
    (tmp_path / "big.py").write_text("def f():\n" + body + "\n" + "\n" * FILE_LINES)
    (tmp_path / "small.py").write_text("def g():\n    return 1\n")
    assert long_code(tmp_path) == (["big.py"], ["big.py:f"])

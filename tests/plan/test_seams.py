"""The planner's seams: no import cycle, no assert, short files and functions.

Static checks of torchikkt/plan read from the AST (the package-wide ones, no private import,
no method-identity check, no silenced warning, are in tests/test_layout.py), and the
behaviour behind the seams: the convex path runs on every registered backend, the module
caches are bounded and clearable, a cost states whether the planner may evaluate its
features itself.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import torchikkt.plan as plan_pkg
from torchikkt.costs import SquaredFeatureCost
from torchikkt.plan import (
    BlockBandedMatrix,
    Planner,
    PlanOptions,
    backend_names,
    clear_caches,
    plan,
)
from torchikkt.plan.backends import get_backend
from torchikkt.problem import Acceleration, Linear, Problem, StateTarget

PLAN = Path(plan_pkg.__file__).resolve().parent
PACKAGE = PLAN.parent
DT = torch.float64


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def plan_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PLAN.rglob("*.py"))}


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the statements under ``if TYPE_CHECKING:`` (not executed: no import at run time)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING"):
            for child in node.body:
                out.update(id(n) for n in ast.walk(child))
    return out


def imports(name: str, path: Path, source: str | None = None):
    """``(module, imported names, node)`` for every import the module runs (any depth)."""
    tree = ast.parse(path.read_text() if source is None else source)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    skip = _type_checking_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, [a.name for a in node.names], node


def import_graph(extra: dict[str, str] | None = None) -> dict[str, set[str]]:
    """Edges between modules of torchikkt.plan (a submodule's import runs its packages too)."""
    modules = plan_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        src = (extra or {}).get(name)
        deps: set[str] = set()
        for mod, names, _ in imports(name, path, src):
            targets = [mod] + [f"{mod}.{n}" for n in names]
            for t in targets:
                parts = t.split(".")
                for k in range(len(parts), 2, -1):  # the module and its packages
                    cand = ".".join(parts[:k])
                    if cand in modules and cand != name and not name.startswith(cand + "."):
                        deps.add(cand)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state:
                got = visit(v)
                if got:
                    return got
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state:
            got = visit(u)
            if got:
                return got
    return None


def test_no_import_cycle_inside_plan():
    assert find_cycle(import_graph()) is None


def test_the_cycle_check_can_fail():
    # band_layout importing the matrix type back (even inside a function) closes a circle
    src = (PLAN / "band_layout.py").read_text() + "\n\ndef f():\n    from .banded import x\n"
    cycle = find_cycle(import_graph({"torchikkt.plan.band_layout": src}))
    assert cycle is not None and "torchikkt.plan.banded" in cycle


def _nodes(kind):
    for path in sorted(PLAN.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, kind):
                yield path.relative_to(PLAN), node


def test_no_assert_in_plan_code():
    # user-reachable conditions raise the library's errors; invariants are raised as such too
    assert [f"{p}:{n.lineno}" for p, n in _nodes(ast.Assert)] == []


def test_files_and_functions_are_short():
    long_files = [
        str(p.relative_to(PLAN))
        for p in sorted(PLAN.rglob("*.py"))
        if p.read_text().count("\n") > 600
    ]
    long_functions = [
        f"{p}:{n.name}"
        for p, n in _nodes((ast.FunctionDef, ast.AsyncFunctionDef))
        if n.end_lineno - n.lineno + 1 > 100
    ]
    assert long_files == [] and long_functions == []


# ------------------------------------------------------------------------------------------
# behaviour behind the seams
# ------------------------------------------------------------------------------------------


def small_qp(batch: int = 2):
    horizon, n = 6, 2
    features = [Acceleration(from_rest=True), StateTarget("goal", target=(0, 2), times="final")]
    equalities = [Linear("via", C=[[1.0, 0.5]], c=[-0.3], times=[3])]
    inequalities = [Linear("cap", C=[[0.3, 1.0]], c=[-0.35], times="all")]
    problem = Problem(horizon, n, features, equalities, inequalities, scene_dim=2)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 30.0}})
    x0 = torch.tensor([[0.0, 0.0], [0.1, -0.1]], dtype=DT)[:batch]
    y = torch.tensor([[1.2, 0.9], [1.0, 1.1]], dtype=DT)[:batch]
    return cost, problem, x0, y


@pytest.mark.parametrize("backend", [b for b in backend_names() if b != "auto"])
def test_convex_path_runs_on_every_backend_and_agrees(backend, monkeypatch):
    cost, problem, x0, y = small_qp()
    ref = plan(cost, problem, x0, y, {"qp": "off"})
    solver = get_backend(backend)
    calls = []
    real = solver.factorize
    monkeypatch.setattr(solver, "factorize", lambda m: calls.append(m.batch) or real(m))
    got = Planner(cost, problem, backend=solver).solve(x0, y)
    assert calls == [1]  # the QP path factorized Ĥ with this backend, once
    assert all("active_set" in h for h in got.history) and got.converged.all()
    torch.testing.assert_close(got.x, ref.x, rtol=0, atol=1e-8)
    for name, lam in ref.multipliers.items():
        torch.testing.assert_close(got.multipliers[name], lam, rtol=0, atol=1e-6)


@pytest.mark.parametrize("backend", [b for b in backend_names() if b != "auto"])
def test_every_backend_factorizes_and_solves_like_dense(backend):
    gen = torch.Generator().manual_seed(3)
    horizon, n, order = 5, 2, 1
    dense = torch.randn(1, horizon * n, horizon * n, generator=gen, dtype=DT)
    dense = dense @ dense.transpose(1, 2) + horizon * n * torch.eye(horizon * n, dtype=DT)
    mat = BlockBandedMatrix.from_dense(dense, n, order)
    band = mat.to_dense()[0]
    rhs = torch.randn(horizon * n, 3, generator=gen, dtype=DT)
    factor = get_backend(backend).factorize(mat)
    assert factor is not None
    torch.testing.assert_close(factor.solve(rhs), torch.linalg.solve(band, rhs))
    mat.data[0, 2, 0] = -mat.data[0, 2, 0]  # indefinite
    assert get_backend(backend).factorize(mat) is None


def test_clear_caches_empties_the_module_caches():
    from torchikkt.plan import banded
    from torchikkt.plan.backends import host_band
    from torchikkt.plan.band_layout import lapack_gather

    cost, problem, x0, y = small_qp()
    plan(cost, problem, x0, y, {"qp": "off"})
    host_band.band_add_gram(np.zeros((3, 6)), np.eye(6)[:2], 1.0)
    assert len(banded._SCATTER_PLANS) > 0 and lapack_gather.cache_info().currsize > 0
    assert len(host_band._BAND_LAYOUTS) > 0
    clear_caches()
    assert len(banded._SCATTER_PLANS) == 0 and lapack_gather.cache_info().currsize == 0
    assert len(host_band._BAND_LAYOUTS) == 0
    again = plan(cost, problem, x0, y, {"qp": "off"})
    assert again.converged.all()


def test_a_cost_states_whether_it_is_a_plain_sum_of_squared_features():
    cost, problem, x0, y = small_qp()

    class AccelerationOnly(SquaredFeatureCost):
        """Its own value and residuals: the first feature only (the goal weight is ignored)."""

        def residuals(self, x, y):
            return super().residuals(x, y)[:1]

        def forward(self, x, y):
            r = self.residuals(x, y)[0]
            return (r.values.pow(2).sum(-1) * r.weights).sum(-1)

    class Relabelled(SquaredFeatureCost):
        """A subclass that changes nothing of the value keeps the capability."""

    assert cost.sums_squared_features and Relabelled.sums_squared_features
    assert not AccelerationOnly.sums_squared_features
    own = AccelerationOnly(
        cost.features, problem.horizon, weights={"goal": {"type": "shared", "init": 30.0}}
    )
    no_goal = SquaredFeatureCost(
        cost.features, problem.horizon, weights={"goal": {"type": "shared", "init": 0.0}}
    )
    want = plan(no_goal, problem, x0, y, PlanOptions(qp="off"))
    got = plan(own, problem, x0, y, PlanOptions(qp="off"))  # planned by its residuals
    torch.testing.assert_close(got.x, want.x, rtol=0, atol=1e-7)
    assert (plan(cost, problem, x0, y, PlanOptions(qp="off")).x - want.x).abs().max() > 1e-2

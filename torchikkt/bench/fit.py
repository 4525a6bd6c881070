"""``torchikkt bench fit``: exact-fit time and memory against problem size.

Each case runs in a fresh process (so the memory figure is its own): it builds
``D`` smooth random demos (cumulative sums of Gaussian steps, with coordinate 0
held still on a block of steps to make the "object fixed" equality constraint
active), a problem of direct-weighted features, and times :func:`fit_linear`
(Jacobians, gradient matrices, the sparse QP and its checks) after one warm-up.
``peak_mb`` is the growth of the process' peak resident memory during the
first (cold) fit.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import time

from ..progress import bar
from ..tables import print_header, print_row
from .registry import register_benchmark

CASES = [
    # (features, T, n, extra shared finals) -> params = features * T + extras
    {"features": 3, "T": 10, "n": 3, "extra": 0},
    {"features": 3, "T": 50, "n": 7, "extra": 0},
    {"features": 5, "T": 100, "n": 13, "extra": 37},
    {"features": 5, "T": 200, "n": 13, "extra": 0},
    {"features": 10, "T": 300, "n": 13, "extra": 0},
]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_case(features: int, T: int, n: int, extra: int, demos: int = 3, seed: int = 0):
    """Problem, cost and demos of one benchmark case (also used by tests)."""
    import torch

    from ..costs.squared import SquaredFeatureCost
    from ..problem import Acceleration, Function, Problem, StateTarget, Velocity

    gen = torch.Generator().manual_seed(seed)
    x = torch.cumsum(0.05 * torch.randn(demos, T + 1, n, generator=gen, dtype=torch.float64), 1)
    lo, hi = T // 3, T // 3 + max(T // 5, 1)
    x[:, lo : hi + 1, 0] = x[:, lo : lo + 1, 0]
    p = 3 * max(features - 2, 0) + extra
    y = torch.randn(demos, max(p, 1), generator=gen, dtype=torch.float64)
    feats = [Acceleration(from_rest=True), Velocity()]
    for i in range(features - 2):
        idx = [(3 * i + j) % n for j in range(3)]
        feats.append(StateTarget(f"target{i}", indices=idx, target=(3 * i, 3 * i + 3), times="all"))
    for j in range(extra):
        k = 3 * (features - 2) + j
        feats.append(StateTarget(f"final{j}", indices=[j % n], target=(k, k + 1), times="final"))
    eq = Function(
        "hold0",
        lambda xw, yy: xw[1, :1] - xw[0, :1],
        dim=1,
        order=1,
        times=list(range(lo + 1, hi + 1)),
    )
    problem = Problem(T, n, feats, equalities=[eq], scene_dim=y.shape[1])
    maps = {f.name: "direct" for f in feats[:features]}
    cost = SquaredFeatureCost(feats, T, maps, default="shared")
    return problem, cost, x, y


def _run_case(case: dict, queue) -> None:

    from ..kkt.exact import fit_linear

    problem, cost, x, y = build_case(**case)
    before = _rss_mb()
    t0 = time.perf_counter()
    res = fit_linear(cost, problem, x, y)
    cold = time.perf_counter() - t0
    peak = max(_peak_mb() - before, 0.0)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        fit_linear(cost, problem, x, y)
        times.append(time.perf_counter() - t0)
    queue.put(
        {
            "params": int(res.rho.numel()),
            "demos": int(x.shape[0]),
            "T": case["T"],
            "n": case["n"],
            "seconds": min(times),
            "cold_seconds": cold,
            "peak_mb": round(peak, 1),
            "status": res.status,
        }
    )


def bench_fit(cases: list[dict] | None = None, progress=None) -> list[dict]:
    """Rows ``{"params", "demos", "T", "n", "seconds", "peak_mb"}`` (plus cold time, status)."""
    ctx = mp.get_context("spawn")
    rows = []
    todo = cases or CASES
    with bar(total=len(todo), desc="bench fit", unit="case") as b:  # a bar on a terminal
        for case in todo:
            queue = ctx.Queue()
            proc = ctx.Process(target=_run_case, args=(case, queue))
            proc.start()
            row = queue.get()
            proc.join()
            rows.append(row)
            if progress is not None:
                progress(row)
            b.update(1, params=row["params"], seconds=row["seconds"])
    return rows


@register_benchmark("fit", "exact-fit time and memory (a fresh process per row)")
def run_cli() -> list[dict]:
    """``torchikkt bench fit``: the table of :func:`bench_fit`, row by row."""
    keys = ["params", "demos", "T", "n", "seconds", "cold_seconds", "peak_mb"]
    print("exact fit (a fresh process per row; seconds = best of 3 after a cold run)")
    print_header(keys)
    return bench_fit(progress=lambda r: print_row(r, keys))

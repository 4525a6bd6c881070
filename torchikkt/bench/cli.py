"""``torchikkt bench cli``: how fast the command line answers, and what it costs over the
Python API.

Each command runs as a fresh process, the way a user's shell starts it (the console script's
``from torchikkt.cli import main; sys.exit(main())`` under this interpreter), once cold and
then :data:`REPEATS` times warm; the rows give the cold time and the best and median warm
time in seconds. ``python -c pass`` is the interpreter's own start-up, and ``import torch``
what every command that works on tensors pays before its work, for scale. The goal for
``--version``, ``--help`` and ``recipes list`` is under 0.5 s warm.

The second table (:func:`bench_plan_front_ends`) plans one shipped recipe's scenes
(:data:`PLAN_RECIPE`, fitted once first) three ways, each a fresh process, in turn round
after round so that a change in the machine's load meets all three alike: the script a
user writes with the Python API (:data:`API_SCRIPT`: load the recipe, build the problem
and cost, plan, write the plans), the same script drawing the figures ``torchikkt plan``
draws (:data:`API_FIGURES_SCRIPT`), ``torchikkt plan`` and ``torchikkt plan --no-plots``.
Its rows add the median CPU time (user + system of the process), the CPU and wall-clock
ratios to the API script (medians over the rounds of each round's ratio) and the CPU ratio
to the API script that writes the same figures (``cpu_ratio_same_outputs``: ``torchikkt
plan`` against the script with figures, ``--no-plots`` against the one without); the target
of issue 22 is a CLI within 1.2x of the API.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..progress import bar
from ..tables import print_header, print_row
from .registry import register_benchmark

REPEATS = 5
"""Warm runs per command (after one cold run)."""

CONSOLE = "import sys; from torchikkt.cli import main; sys.exit(main())"
"""What the ``torchikkt`` console script runs."""

COMMANDS: list[tuple[str, list[str]]] = [
    ("python -c pass", ["-c", "pass"]),
    ("torchikkt --version", ["-c", CONSOLE, "--version"]),
    ("torchikkt --help", ["-c", CONSOLE, "--help"]),
    ("torchikkt recipes list", ["-c", CONSOLE, "recipes", "list"]),
    ("torchikkt fit -h", ["-c", CONSOLE, "fit", "-h"]),
    ("import torch", ["-c", "import torch"]),
]


PLAN_RECIPE = "reach_touch"
"""The shipped recipe whose scenes the second table plans (the iiwa7 touch, 3 scenes)."""

API_SCRIPT = """\
import sys
from pathlib import Path

import numpy as np

from torchikkt.config import load_recipe
from torchikkt.pipeline import (
    build_cost, build_problem, load_cost, load_demos, plan_options, robot_context,
    scene_tensors,
)
from torchikkt.plan import plan

recipe = load_recipe(sys.argv[1])
cost_file, out = Path(sys.argv[2]), Path(sys.argv[3])
demos = load_demos(recipe)
context = robot_context(recipe)
problem = build_problem(recipe, demos.T, demos.n, demos.p, context)
cost = load_cost(cost_file, build_cost(recipe, problem), problem)
x0, y = scene_tensors(recipe, demos.n)
init = x0[:, None, :].expand(-1, demos.T + 1, -1).clone()
res = plan(cost, problem, init, y, plan_options(recipe))
np.savez(out / "plan.npz", x=res.x.detach().numpy(), y=y.numpy())
"""
"""What a user of the Python API writes to plan a fitted recipe's scenes and keep the plans
(``python api_plan.py RECIPE COST_NPZ OUT_DIR``)."""

API_FIGURES_SCRIPT = (
    API_SCRIPT
    + """\
from torchikkt.pipeline import robot_plots
from torchikkt.plots import drawing, plot_trajectories

with drawing():
    plot_trajectories(
        res.x, out / "plan.png", reference=demos.x, dims=(0, 1) if demos.n >= 2 else None,
        title=f"{recipe.name}: planned (demos grey)",
    )
    if context is not None:
        robot_plots(context, res.x, y, demos, out, recipe.name)
"""
)
""":data:`API_SCRIPT` drawing the figures ``torchikkt plan`` draws (the trajectories, and for
a robot recipe the end-effector paths and the joints)."""


def _time_once(args: list[str], cwd: str | Path | None = None) -> float:
    return _run_once(args, cwd)[0]


def _run_once(args: list[str], cwd: str | Path | None = None) -> tuple[float, float]:
    """Wall-clock and CPU seconds (user + system) of one fresh process ``python ARGS``."""
    before = os.times()
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        check=True,
        cwd=cwd,
        env={**os.environ, "TORCHIKKT_QUIET": "1"},
    )
    wall = time.perf_counter() - start
    after = os.times()
    cpu = (after.children_user - before.children_user) + (
        after.children_system - before.children_system
    )
    return wall, cpu


def bench_cli(
    commands: list[tuple[str, list[str]]] | None = None, repeats: int = REPEATS, progress=None
) -> list[dict]:
    """Rows ``{"command", "cold_s", "best_s", "median_s", "runs"}``, one per command."""
    rows = []
    todo = commands or COMMANDS
    with bar(total=len(todo) * (repeats + 1), desc="bench cli", unit="run") as b:
        for name, args in todo:
            b.update(0, command=name)
            times = []
            for _ in range(repeats + 1):  # the first is the cold run
                times.append(_time_once(args))
                b.update(1)
            rows.append(_row(name, times, progress))
    return rows


def _row(name: str, times: list[float], progress) -> dict:
    """The row of one command from its cold run and its warm runs (``times``)."""
    warm = times[1:]
    row = {
        "command": name,
        "cold_s": times[0],
        "best_s": min(warm),
        "median_s": statistics.median(warm),
        "runs": len(warm),
    }
    if progress is not None:
        progress(row)
    return row


PLAN_KEYS = [
    "command",
    "cold_s",
    "best_s",
    "median_s",
    "cpu_median_s",
    "cpu_ratio",
    "wall_ratio",
    "cpu_ratio_same_outputs",
]
"""The columns of the second table (its rows also carry ``runs`` and ``recipe``)."""


def bench_plan_front_ends(
    recipe: str = PLAN_RECIPE, repeats: int = REPEATS, progress=None
) -> list[dict]:
    """The Python API against ``torchikkt plan`` on one shipped recipe (module docstring).

    The recipe and its demos are copied to a temporary folder and fitted once (not timed);
    then each round runs the API script, the API script with figures, ``torchikkt plan
    --force`` and ``torchikkt plan --force --no-plots`` once each, ``repeats + 1`` rounds (the
    first is the cold one).

    Returns:
        Rows ``{"command", "cold_s", "best_s", "median_s", "cpu_median_s", "cpu_ratio",
        "wall_ratio", "cpu_ratio_same_outputs", "runs", "recipe"}``, the API script's first
        (its ratios are 1).
    """
    from ..resources import copy_recipe

    with tempfile.TemporaryDirectory(prefix="torchikkt-bench-cli-") as tmp:
        config = str(copy_recipe(recipe, tmp)[0])
        out, api_out, fig_out = Path(tmp) / "run", Path(tmp) / "api", Path(tmp) / "api_fig"
        api_out.mkdir()
        fig_out.mkdir()
        script, fig_script = Path(tmp) / "api_plan.py", Path(tmp) / "api_plan_figures.py"
        script.write_text(API_SCRIPT)
        fig_script.write_text(API_FIGURES_SCRIPT)
        fit = ["fit", "--config", config, "--output", str(out), "--no-plots"]
        _run_once(["-c", CONSOLE, *fit], cwd=tmp)
        plan = ["-c", CONSOLE, "plan", "--config", config, "--output", str(out), "--force"]
        commands = [
            (
                "python API (load, build, plan, write)",
                [str(script), config, str(out / "cost.npz"), str(api_out)],
            ),
            (
                "python API + figures (load, build, plan, write, draw)",
                [str(fig_script), config, str(out / "cost.npz"), str(fig_out)],
            ),
            ("torchikkt plan", plan),
            ("torchikkt plan --no-plots", [*plan, "--no-plots"]),
        ]
        runs: dict[str, list[tuple[float, float]]] = {name: [] for name, _ in commands}
        with bar(total=len(commands) * (repeats + 1), desc="bench cli: plan", unit="run") as b:
            for _ in range(repeats + 1):
                for name, args in commands:
                    b.update(0, command=name)
                    runs[name].append(_run_once(args, cwd=tmp))
                    b.update(1)
    api, api_fig = runs[commands[0][0]][1:], runs[commands[1][0]][1:]
    same_outputs = {commands[1][0]: api_fig, commands[2][0]: api_fig}
    rows = []
    for name, _ in commands:
        warm = runs[name][1:]
        like = same_outputs.get(name, api)
        row = {
            **_row(name, [wall for wall, _ in runs[name]], None),
            "cpu_median_s": statistics.median(cpu for _, cpu in warm),
            "cpu_ratio": statistics.median(c / a for (_, c), (_, a) in zip(warm, api)),
            "wall_ratio": statistics.median(w / a for (w, _), (a, _) in zip(warm, api)),
            "cpu_ratio_same_outputs": statistics.median(
                c / a for (_, c), (_, a) in zip(warm, like)
            ),
            "recipe": recipe,
        }
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows


@register_benchmark(
    "cli", "command-line start-up, and torchikkt plan against the Python API (processes)"
)
def run_cli() -> list[dict]:
    """``torchikkt bench cli``: the tables of :func:`bench_cli` and
    :func:`bench_plan_front_ends`, row by row."""
    keys = ["command", "cold_s", "best_s", "median_s", "runs"]
    print(f"command-line start-up (a fresh process per run; {REPEATS} warm runs after a cold one)")
    print(f"python {sys.version.split()[0]}, {_load()}")
    print_header(keys)
    rows = bench_cli(progress=lambda r: print_row(r, keys))
    print()
    print(
        f"planning the {PLAN_RECIPE} recipe's scenes: the Python API against torchikkt plan "
        f"(fresh processes in turn; {REPEATS} warm rounds after a cold one; ratios to the API)"
    )
    print_header(PLAN_KEYS)
    rows += bench_plan_front_ends(progress=lambda r: print_row(r, PLAN_KEYS))
    print(f"after the runs: {_load()}")
    return rows


def _load() -> str:
    try:
        return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover (no load average on this system)
        return "load average unknown"

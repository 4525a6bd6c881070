"""``torchikkt bench cli``: registered, its rows' arithmetic, and the processes it times."""

from __future__ import annotations

import pytest

from torchikkt.bench import cli as bench_cli_module
from torchikkt.bench.registry import benchmarks


def test_cli_benchmark_is_registered_and_times_the_console_commands():
    assert benchmarks()["cli"].run is bench_cli_module.run_cli
    names = [name for name, _ in bench_cli_module.COMMANDS]
    for command in ("torchikkt --version", "torchikkt --help", "torchikkt recipes list"):
        assert command in names


def test_cli_benchmark_rows():
    seen = []
    commands = [("torchikkt --version", ["-c", bench_cli_module.CONSOLE, "--version"])]
    rows = bench_cli_module.bench_cli(commands, repeats=2, progress=seen.append)
    assert seen == rows and [r["command"] for r in rows] == ["torchikkt --version"]
    row = rows[0]
    assert row["runs"] == 2 and 0 < row["best_s"] <= row["median_s"]
    assert row["cold_s"] > 0


def test_plan_front_ends_rows_time_the_api_and_the_cli_on_one_problem(monkeypatch):
    """The second table: the API script (with and without figures), ``torchikkt plan`` and
    ``--no-plots`` on the same fitted recipe, in turn round after round, the cold round left
    out; ratios to the API script (1 by construction) and to the script with the same
    outputs. The processes' times are given here (the scripts themselves run in the next
    test, the commands in tests/test_cli.py), so the arithmetic is checked exactly."""
    calls: list[list[str]] = []
    cpu = {"api_plan.py": 2.0, "api_plan_figures.py": 3.0, "--force": 4.0, "--no-plots": 2.5}

    def kind(args):
        return args[-1] if args[0] == "-c" else args[0].rsplit("/", 1)[-1]

    def fake_run_once(args, cwd=None):
        calls.append(args)
        if "fit" in args:
            return 9.0, 9.0
        rnd = sum(1 for a in calls if kind(a) == kind(args) and "fit" not in a)
        slow = 10.0 if rnd == 1 else 1.0 + 0.1 * rnd  # the cold round is slow for all
        return slow * cpu[kind(args)] * 1.5, slow * cpu[kind(args)]

    monkeypatch.setattr(bench_cli_module, "_run_once", fake_run_once)
    seen: list[dict] = []
    rows = bench_cli_module.bench_plan_front_ends("point2d", repeats=3, progress=seen.append)
    assert seen == rows
    assert [r["command"] for r in rows] == [
        "python API (load, build, plan, write)",
        "python API + figures (load, build, plan, write, draw)",
        "torchikkt plan",
        "torchikkt plan --no-plots",
    ]
    assert "fit" in calls[0] and len(calls) == 1 + 4 * 4  # the fit, then 4 rounds of 4
    assert [kind(c) for c in calls[1:5]] == list(cpu)  # in turn
    api, fig, cli, bare = rows
    for row, base in zip(rows, cpu.values()):
        assert row["runs"] == 3 and row["recipe"] == "point2d"
        # warm rounds 2-4 are 1.2, 1.3, 1.4 times the base: the cold one is left out
        assert row["cpu_median_s"] == pytest.approx(1.3 * base, rel=1e-12)
        assert row["cold_s"] == pytest.approx(15 * base, rel=1e-12)
        assert row["cpu_ratio"] == pytest.approx(base / 2.0, rel=1e-12)
        assert row["wall_ratio"] == pytest.approx(base / 2.0, rel=1e-12)
    assert api["cpu_ratio"] == 1.0 and api["wall_ratio"] == 1.0
    assert api["cpu_ratio_same_outputs"] == 1.0 == fig["cpu_ratio_same_outputs"]
    assert cli["cpu_ratio_same_outputs"] == pytest.approx(4.0 / 3.0, rel=1e-12)
    assert bare["cpu_ratio_same_outputs"] == pytest.approx(2.5 / 2.0, rel=1e-12)


def test_the_api_script_plans_what_the_cli_plans(tmp_path):
    """The script the table times is a working use of the API: the same plans as the CLI."""
    import subprocess
    import sys

    import numpy as np

    from torchikkt.cli import main
    from torchikkt.resources import copy_recipe

    config = copy_recipe("point2d", tmp_path)[0]
    out, api = tmp_path / "run", tmp_path / "api"
    api.mkdir()
    assert main(["fit", "--config", str(config), "--output", str(out), "--no-plots"]) == 0
    assert main(["plan", "--config", str(config), "--output", str(out), "--no-plots"]) == 0
    script = tmp_path / "api_plan.py"
    script.write_text(bench_cli_module.API_SCRIPT)
    subprocess.run(
        [sys.executable, str(script), str(config), str(out / "cost.npz"), str(api)],
        check=True,
        cwd=tmp_path,
    )
    with np.load(out / "plan.npz") as a, np.load(api / "plan.npz") as b:
        np.testing.assert_allclose(a["x"], b["x"], rtol=0, atol=1e-12)
    # the script with figures draws what plan draws: a trajectory figure, not blank
    (tmp_path / "fig").mkdir()
    script.write_text(bench_cli_module.API_FIGURES_SCRIPT)
    subprocess.run(
        [sys.executable, str(script), str(config), str(out / "cost.npz"), str(tmp_path / "fig")],
        check=True,
        cwd=tmp_path,
    )
    from PIL import Image

    with Image.open(tmp_path / "fig" / "plan.png") as img:
        lo, hi = img.convert("L").getextrema()
        assert img.size[0] > 100 and img.size[1] > 100 and lo < hi

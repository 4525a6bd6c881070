"""``torchikkt bench cli``: registered, and its rows time real processes (no figures checked)."""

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


def test_plan_front_ends_rows_time_the_api_and_the_cli_on_one_problem():
    """The second table: the API script, ``torchikkt plan`` and ``--no-plots`` on the same
    fitted recipe, ratios to the API script (which is 1 by construction)."""
    seen = []
    rows = bench_cli_module.bench_plan_front_ends("point2d", repeats=1, progress=seen.append)
    assert seen == rows
    assert [r["command"] for r in rows] == [
        "python API (load, build, plan, write)",
        "python API + figures (load, build, plan, write, draw)",
        "torchikkt plan",
        "torchikkt plan --no-plots",
    ]
    assert rows[0]["cpu_ratio"] == 1.0 and rows[0]["wall_ratio"] == 1.0
    # each against the script with the same outputs: the figures' own against itself
    assert rows[0]["cpu_ratio_same_outputs"] == 1.0 == rows[1]["cpu_ratio_same_outputs"]
    api, fig, cli, bare = (r["cpu_median_s"] for r in rows)
    assert rows[2]["cpu_ratio_same_outputs"] == pytest.approx(cli / fig, rel=1e-12)
    assert rows[3]["cpu_ratio_same_outputs"] == pytest.approx(bare / api, rel=1e-12)
    for row in rows:
        assert row["runs"] == 1 and row["recipe"] == "point2d"
        assert row["cpu_median_s"] > 0 and row["cpu_ratio"] > 0 and row["median_s"] > 0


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

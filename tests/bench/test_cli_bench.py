"""``torchikkt bench cli``: registered, and its rows time real processes (no figures checked)."""

from __future__ import annotations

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

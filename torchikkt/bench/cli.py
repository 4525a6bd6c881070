"""``torchikkt bench cli``: how fast the command line answers.

Each command runs as a fresh process, the way a user's shell starts it (the console script's
``from torchikkt.cli import main; sys.exit(main())`` under this interpreter), once cold and
then :data:`REPEATS` times warm; the rows give the cold time and the best and median warm
time in seconds. ``python -c pass`` is the interpreter's own start-up, and ``import torch``
what every command that works on tensors pays before its work, for scale. The goal for
``--version``, ``--help`` and ``recipes list`` is under 0.5 s warm.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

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


def _time_once(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        check=True,
        env={**os.environ, "TORCHIKKT_QUIET": "1"},
    )
    return time.perf_counter() - start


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


@register_benchmark("cli", "command-line start-up: --version, --help, recipes list (processes)")
def run_cli() -> list[dict]:
    """``torchikkt bench cli``: the table of :func:`bench_cli`, row by row."""
    keys = ["command", "cold_s", "best_s", "median_s", "runs"]
    print(f"command-line start-up (a fresh process per run; {REPEATS} warm runs after a cold one)")
    try:
        load = "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover (no load average on this system)
        load = "load average unknown"
    print(f"python {sys.version.split()[0]}, {load}")
    print_header(keys)
    return bench_cli(progress=lambda r: print_row(r, keys))

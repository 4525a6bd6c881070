"""Record a new benchmark run as a dated result file in benchmarks/results/.

Run the benchmark with ``--json``, then record its rows; the date, the load (the
1-minute load average now, i.e. right after the run), the versions and the commit are
filled in here, and what cannot be known here is given on the command line::

    torchikkt bench plan --json plan.json
    python benchmarks/record.py plan timing plan.json \\
        --command "torchikkt bench plan --json plan.json" --idle \\
        --machine "8-core laptop, Intel i7-1185G7" --peer "CasADi + IPOPT"
    python benchmarks/render.py --write      # the docs page shows it if it is the latest

Columns are the keys of the first row (in order); ``--columns`` picks and orders them.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(["git", "diff", "--quiet"], check=False).returncode != 0
        return f"commit {out.stdout.strip()}" + (" with local changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "not recorded (no git checkout)"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("benchmark", help="the bench name: fit, plan, fk, kinematics, ...")
    p.add_argument("table", help="which of its tables: timing, minima, compile, all-links, ...")
    p.add_argument("rows", help="the JSON rows the benchmark wrote (--json)")
    p.add_argument("--command", required=True, help="the command that produced the rows")
    p.add_argument("--machine", required=True, help="CPU model, cores, memory, shared or not")
    p.add_argument("--idle", action="store_true", help="nothing else ran on the machine")
    p.add_argument("--threads", default="default", help="torch / BLAS threads of the run")
    p.add_argument("--peer", default=None, help="what the benchmark compares against")
    p.add_argument("--aggregate", default="as the benchmark prints them", help="what a figure is")
    p.add_argument("--notes", default="", help="anything a reader needs to read the table")
    p.add_argument("--columns", nargs="*", help="the row keys to keep, in order")
    args = p.parse_args(argv)

    rows = json.loads(Path(args.rows).read_text())
    if isinstance(rows, dict):
        rows = rows.get("rows", [rows])
    columns = args.columns or list(rows[0])
    now = dt.datetime.now(dt.timezone.utc)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    record = {
        "schema": "torchikkt.benchmark-result",
        "schema_version": 1,
        "benchmark": args.benchmark,
        "table": args.table,
        "date": now.strftime("%Y-%m-%d"),
        "time_utc": now.strftime("%H:%M"),
        "command": args.command,
        "machine": args.machine,
        "load": f"load average {load:.1f}" if load is not None else "not recorded",
        "idle": bool(args.idle),
        "threads": args.threads,
        "versions": {
            "torchikkt": _commit(),
            "torch": _version("torch"),
            "python": platform.python_version(),
            "casadi": _version("casadi"),
        },
        "peer": args.peer,
        "aggregate": args.aggregate,
        "notes": args.notes,
        "source": "benchmarks/record.py",
        "columns": columns,
        "rows": [{c: row.get(c) for c in columns} for row in rows],
    }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"{now:%Y-%m-%d-%H%M}-{args.benchmark}-{args.table}.json"
    out.write_text(json.dumps(record, indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

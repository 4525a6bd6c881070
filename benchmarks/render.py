"""Render the measured tables of the docs from the dated results in benchmarks/results/.

Each result file is one run of a benchmark or experiment (``benchmark``, ``table``,
``date``, ``command``, ``machine``, ``load``, ``idle``, ``versions``, ``rows``; see
benchmarks/README.md). A docs page (docs/benchmarks.md, and any other page of docs/ with a
marker, such as an experiment's) holds a table between the markers
``<!-- render: BENCHMARK/TABLE -->`` and ``<!-- /render -->``; each is rendered from the
latest idle run of that benchmark and table (the latest run if none was idle).

    python benchmarks/render.py           # print the rendered tables
    python benchmarks/render.py --write   # rewrite them in the pages
    python benchmarks/render.py --check   # exit 1 if a page differs (what the test checks)
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGE = ROOT / "docs" / "benchmarks.md"
REQUIRED = (
    "schema", "schema_version", "benchmark", "table", "date", "time_utc", "command",
    "machine", "load", "idle", "threads", "versions", "peer", "aggregate", "notes",
    "source", "columns", "rows",
)  # fmt: skip
MARKER = re.compile(r"(<!-- render: ([\w-]+)/([\w: -]+) -->\n)(.*?)(<!-- /render -->)", re.S)


def load_results(folder: Path = RESULTS) -> list[dict]:
    """Every result file, checked: the keys above, and rows keyed by the columns."""
    results = []
    for path in sorted(folder.glob("*.json")):
        rec = json.loads(path.read_text())
        missing = [k for k in REQUIRED if k not in rec]
        if missing or rec["schema"] != "torchikkt.benchmark-result":
            raise ValueError(f"{path.name}: not a benchmark result (missing {missing})")
        if not path.name.startswith(rec["date"]):
            raise ValueError(f"{path.name}: the file name must start with its date {rec['date']}")
        for row in rec["rows"]:
            if list(row) != rec["columns"]:
                raise ValueError(f"{path.name}: a row's keys {list(row)} are not the columns")
        rec["file"] = path.name
        results.append(rec)
    return results


def latest(results: list[dict], benchmark: str, table: str) -> dict:
    """The latest idle run of a benchmark's table, else its latest run."""
    runs = [r for r in results if r["benchmark"] == benchmark and r["table"] == table]
    if not runs:
        raise KeyError(f"no result for {benchmark}/{table} in {RESULTS}")
    idle = [r for r in runs if r["idle"]]
    return max(idle or runs, key=lambda r: r["file"])


def fmt(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, dict):
        return f"{fmt(value['min'])}–{fmt(value['max'])}"
    if isinstance(value, list):
        return ", ".join(fmt(v) for v in value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def render(rec: dict) -> str:
    """One run as Markdown: what, where and when it was measured, then its table."""
    when = rec["date"]
    if not rec["time_utc"].startswith("not recorded"):
        when += f", {rec['time_utc']} UTC"
    versions = "; ".join(f"{k}: {v}" for k, v in rec["versions"].items())
    lines = [
        f"- **Command:** `{rec['command']}`",
        f"- **Measured:** {when}; {rec['load']}; threads: {rec['threads']}",
        f"- **Machine:** {rec['machine']}",
    ]
    if rec["peer"]:
        lines.append(f"- **Peer:** {rec['peer']}")
    lines += [
        f"- **Figures:** {rec['aggregate']}",
        f"- **Versions:** {versions}",
        f"- **Result file:** `benchmarks/results/{rec['file']}`",
        "",
        "| " + " | ".join(rec["columns"]) + " |",
        "|" + "---|" * len(rec["columns"]),
    ]
    lines += ["| " + " | ".join(fmt(row[c]) for c in rec["columns"]) + " |" for row in rec["rows"]]
    if rec["notes"]:
        lines += ["", f"{rec['notes'][0].upper()}{rec['notes'][1:]}."]
    return "\n".join(lines) + "\n"


def render_page(text: str, results: list[dict]) -> str:
    """``text`` with every marked table rendered afresh."""

    def sub(m: re.Match) -> str:
        return m.group(1) + render(latest(results, m.group(2), m.group(3))) + m.group(5)

    return MARKER.sub(sub, text)


def pages(docs: Path = ROOT / "docs") -> list[Path]:
    """Every page of ``docs`` with a table marker (docs/benchmarks.md first)."""
    marked = [p for p in sorted(docs.rglob("*.md")) if MARKER.search(p.read_text())]
    return sorted(marked, key=lambda p: p != PAGE)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help="rewrite the marked pages")
    group.add_argument("--check", action="store_true", help="exit 1 if a page is stale")
    args = parser.parse_args(argv)
    results = load_results()
    stale = []
    for page in pages():
        text = page.read_text()
        new = render_page(text, results)
        name = page.relative_to(ROOT)
        if args.write:
            if new != text:
                page.write_text(new)
        elif args.check:
            if new != text:
                stale.append(name)
        else:
            for m in MARKER.finditer(text):
                table = render(latest(results, m.group(2), m.group(3)))
                print(f"## {name}: {m.group(2)}/{m.group(3)}\n\n{table}")
    for name in stale:
        print(f"{name} is stale: run python benchmarks/render.py --write")
    if stale:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

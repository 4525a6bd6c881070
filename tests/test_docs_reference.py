"""The reference pages and the benchmarks page show what the code and the result files
say: their generated tables are current, and they name every command, flag, recipe key,
report.json key and benchmark result."""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def gen():
    return _load(DOCS / "gen_reference.py", "_docs_gen_reference")


@pytest.fixture(scope="module")
def bench_render():
    return _load(ROOT / "benchmarks" / "render.py", "_benchmarks_render")


def test_generated_reference_tables_are_current(gen):
    stale = gen.stale_pages()
    assert not stale, f"{stale} are stale: run python docs/gen_reference.py --write"


def test_every_generated_table_is_on_a_page(gen):
    names = set()
    for page in gen.PAGES:
        names |= {m.group(2) for m in gen.MARKER.finditer((DOCS / page).read_text())}
    assert names == set(gen.GENERATORS)


def test_cli_reference_names_every_command_and_flag():
    from torchikkt.cli import build_parser

    text = (DOCS / "reference" / "cli.md").read_text()

    def walk(parser, prefix):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    command = f"{prefix} {name}"
                    assert f"### `{command}`" in text, command
                    section = text.split(f"### `{command}`", 1)[1].split("\n### ", 1)[0]
                    for a in sub._actions:
                        for flag in a.option_strings:
                            if flag not in ("-h", "--help"):
                                assert f"`{flag}`" in section, (command, flag)
                    walk(sub, command)

    walk(build_parser(), "torchikkt")


def test_cli_reference_defaults_are_the_parsers():
    from torchikkt.cli import build_parser

    text = (DOCS / "reference" / "cli.md").read_text()
    copy = build_parser().parse_args(["recipes", "copy", "point2d"])
    section = text.split("### `torchikkt recipes copy`", 1)[1].split("\n### ", 1)[0]
    assert re.search(rf"\| `dest` \| optional \| `{re.escape(copy.dest)}` \|", section)


def test_recipe_reference_names_every_key():
    import dataclasses

    from torchikkt.config import FitSection, ProblemSection, Recipe, ScenesSection
    from torchikkt.plan import PlanOptions
    from torchikkt.problem.registry import TERM_TYPES
    from torchikkt.robot.recipe import ROBOT_KEYS

    text = (DOCS / "reference" / "recipes.md").read_text()
    for cls in (Recipe, ProblemSection, FitSection, ScenesSection):
        for f in dataclasses.fields(cls):
            assert f"| `{f.name}` |" in text, (cls.__name__, f.name)

    def option_keys(cls, prefix=""):  # a group of PlanOptions: its fields as group.field
        for f in dataclasses.fields(cls):
            default = f.default
            if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            if dataclasses.is_dataclass(default):
                yield from option_keys(type(default), f"{prefix}{f.name}.")
            else:
                yield prefix + f.name

    for key in option_keys(PlanOptions):
        assert f"| `{key}` |" in text, key
    for key in PlanOptions.key_types():  # the flat keys of earlier versions, named in the text
        assert f"`{key}`" in text or f".{key}` |" in text, key
    for key in ROBOT_KEYS:
        assert f"| `{key}` |" in text, key
    for kind in TERM_TYPES:
        assert f"| `{kind}` |" in text, kind


def test_report_reference_names_every_key():
    from torchikkt.report import REPORT_KEYS

    text = (DOCS / "reference" / "report.md").read_text()
    for key in REPORT_KEYS:
        assert f"| `{key}` |" in text, key


def test_benchmark_results_are_well_formed(bench_render):
    results = bench_render.load_results()
    assert len(results) >= 20
    for rec in results:
        assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", rec["date"]), rec["file"]
        assert rec["command"] and rec["machine"] and rec["load"], rec["file"]
        assert rec["rows"], rec["file"]
    # the files are UTF-8 JSON as record.py writes them
    for path in (ROOT / "benchmarks" / "results").glob("*.json"):
        json.loads(path.read_text(encoding="utf-8"))


def test_benchmarks_page_tables_are_the_rendered_ones(bench_render):
    page = bench_render.PAGE.read_text()
    assert bench_render.render_page(page, bench_render.load_results()) == page, (
        "docs/benchmarks.md is stale: run python benchmarks/render.py --write"
    )
    markers = bench_render.MARKER.findall(page)
    assert {(m[1], m[2]) for m in markers} >= {
        ("plan", "timing"), ("plan", "minima"), ("fit", "timing"), ("fk", "timing"),
        ("kinematics", "timing"),
    }  # fmt: skip


def test_every_marked_page_shows_the_rendered_tables(bench_render):
    results = bench_render.load_results()
    pages = bench_render.pages()
    assert pages[0] == bench_render.PAGE
    assert ROOT / "docs" / "experiments" / "transfer.md" in pages
    for page in pages:
        text = page.read_text()
        assert bench_render.render_page(text, results) == text, (
            f"{page.name} is stale: run python benchmarks/render.py --write"
        )


def test_benchmarks_page_shows_the_latest_idle_run(bench_render):
    results = bench_render.load_results()
    rec = bench_render.latest(results, "plan", "timing")
    assert rec["idle"]
    key = ("plan", "timing", True)
    later_idle = [
        r
        for r in results
        if (r["benchmark"], r["table"], r["idle"]) == key and r["file"] > rec["file"]
    ]
    assert not later_idle
    assert f"`benchmarks/results/{rec['file']}`" in bench_render.PAGE.read_text()


def test_record_writes_a_result_that_renders(tmp_path, monkeypatch, bench_render):
    record = _load(ROOT / "benchmarks" / "record.py", "_benchmarks_record")
    rows = tmp_path / "rows.json"
    rows.write_text(json.dumps([{"problem": "arm7", "T": 50, "ours_s": 0.002, "extra": 1}]))
    monkeypatch.setattr(record, "RESULTS", tmp_path / "results")
    argv = [
        "plan", "timing", str(rows), "--command", "torchikkt bench plan --json rows.json",
        "--machine", "a test", "--columns", "problem", "T", "ours_s",
    ]  # fmt: skip
    assert record.main(argv) == 0
    (rec,) = bench_render.load_results(tmp_path / "results")
    assert rec["columns"] == ["problem", "T", "ours_s"] and rec["rows"][0]["ours_s"] == 0.002
    assert rec["versions"]["torch"] != "not recorded"
    assert "| arm7 | 50 | 0.002 |" in bench_render.render(rec)


def test_errors_page_names_every_error_and_warning():
    import inspect

    import torchikkt.errors as errors

    text = (DOCS / "reference" / "errors.md").read_text()
    for name, cls in vars(errors).items():
        if inspect.isclass(cls) and cls.__module__ == errors.__name__:
            if issubclass(cls, (errors.IKKTError, errors.IKKTWarning)):
                assert f"`{name}`" in text, name


def _dotted_names() -> set[str]:
    pages = [ROOT / "README.md", *DOCS.rglob("*.md")]  # not CHANGELOG.md: it names old homes
    found = set()
    for page in pages:
        for name in re.findall(r"`(torchikkt(?:\.\w+)+)", page.read_text()):
            found.add(name)
    return found


def test_every_dotted_name_in_the_docs_resolves_without_a_deprecation():
    import importlib
    import warnings

    assert len(_dotted_names()) > 50
    missing = []
    for name in sorted(_dotted_names()):
        parts = name.split(".")
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            try:
                for i in range(len(parts), 0, -1):
                    try:
                        obj = importlib.import_module(".".join(parts[:i]))
                        break
                    except ModuleNotFoundError:
                        continue
                for attr in parts[i:]:
                    obj = getattr(obj, attr)
            except (AttributeError, DeprecationWarning, ImportError) as err:
                missing.append(f"{name}: {err}")
    assert not missing, missing


def test_data_formats_page_lists_the_npz_keys(tmp_path):
    import numpy as np

    from torchikkt import DemoSet

    text = (DOCS / "reference" / "data-formats.md").read_text()
    table = text.split("| key ", 1)[1].split("\n\n", 1)[0]
    documented = re.findall(r"^\| `(\w+)` +\|", table, flags=re.M)
    DemoSet.load(ROOT / "data" / "point2d" / "demos.npz").save(tmp_path / "d.npz")
    with np.load(tmp_path / "d.npz", allow_pickle=False) as f:
        assert sorted(documented) == sorted(f.files)

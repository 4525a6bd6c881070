"""The output-folder contract of every front end (issue 23): a run never overwrites a file
it did not make, a rerun is refused without --force, one run per folder at a time, and a
run that fails or is killed leaves the earlier results in place and no temporaries."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchikkt.cli import main
from torchikkt.errors import OutputPathError
from torchikkt.io import LOCK_NAME, MANIFEST_NAME, read_manifest, run_folder

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "point2d.yaml"


def _stray(d: Path) -> list[str]:
    return [p.name for p in d.rglob("*") if p.name.endswith(".tmp") or "previous" in p.name]


def test_fit_never_overwrites_a_users_report(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("my notes\n")
    assert main(["fit", "--config", str(RECIPE), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert "report.json" in err and "--force" in err and "Traceback" not in err
    assert (out / "report.json").read_text() == "my notes\n"
    assert not (out / "cost.npz").exists()
    assert main(["fit", "--config", str(RECIPE), "--output", str(out), "--force"]) == 0
    assert json.loads((out / "report.json").read_text())["schema"] == "torchikkt.report"


def test_a_rerun_is_refused_without_force_and_plan_shares_the_folder(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["fit", "--config", str(RECIPE), "--output", str(out)]) == 0
    made = read_manifest(out)
    assert {"cost.npz", "report.json", "weights.png"} <= set(made)
    assert all(v["kind"] == "fit" for v in made.values())
    before = (out / "cost.npz").read_bytes()
    capsys.readouterr()
    assert main(["fit", "--config", str(RECIPE), "--output", str(out)]) == 2
    assert "earlier fit run" in capsys.readouterr().err
    assert (out / "cost.npz").read_bytes() == before
    # a plan reads the fit's cost.npz in the same folder: not a rerun
    assert main(["plan", "--config", str(RECIPE), "--output", str(out)]) == 0
    assert main(["plan", "--config", str(RECIPE), "--output", str(out)]) == 2
    assert main(["plan", "--config", str(RECIPE), "--output", str(out), "--force"]) == 0
    assert {v["kind"] for v in read_manifest(out).values()} == {"fit", "plan"}
    assert _stray(out) == [] and not (out / LOCK_NAME).exists()


def _results(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file() and p.name[0] != "."}


def test_a_failed_forced_run_leaves_the_earlier_results(tmp_path):
    d = tmp_path / "out"
    with run_folder(d, "fit", writes=("a.txt",)):
        (d / "a.txt").write_text("first")
        (d / "sub").mkdir()
        (d / "sub" / "b.txt").write_text("first b")
    first = _results(d)
    with pytest.raises(RuntimeError, match="boom"):
        with run_folder(d, "fit", force=True, writes=("a.txt",)):
            assert not (d / "a.txt").exists()  # set aside while the run works
            (d / "a.txt").write_text("second")
            (d / "c.txt").write_text("half-made")
            raise RuntimeError("boom")
    assert _results(d) == first and (d / "sub" / "b.txt").read_text() == "first b"
    assert _stray(d) == [] and not (d / "c.txt").exists()
    with pytest.raises(KeyboardInterrupt):
        with run_folder(d, "fit", force=True):
            (d / "a.txt").write_text("third")
            raise KeyboardInterrupt
    assert _results(d) == first


def _forced_run_killed_by(d: Path, signal_name: str) -> int:
    """A forced rerun into ``d`` that writes half its results and is then sent
    ``signal_name`` (in a child process); its return code."""
    script = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from torchikkt.io import run_folder
        with run_folder({str(d)!r}, "fit", force=True):
            open({str(d / "a.txt")!r}, "w").write("half")
            os.kill(os.getpid(), signal.{signal_name})
        """
    )
    return subprocess.run([sys.executable, "-c", script], capture_output=True).returncode


def test_a_killed_forced_run_gets_its_results_back_on_the_next_run(tmp_path):
    d = tmp_path / "out"
    with run_folder(d, "fit"):
        (d / "a.txt").write_text("first")
    assert _forced_run_killed_by(d, "SIGKILL") == -9
    # the next run into the folder (any kind) puts the set-aside results back first
    with pytest.raises(OutputPathError, match="earlier fit run"):
        with run_folder(d, "fit"):
            pass
    assert (d / "a.txt").read_text() == "first" and _stray(d) == []


def test_sigterm_restores_the_earlier_results(tmp_path):
    d = tmp_path / "out"
    with run_folder(d, "fit"):
        (d / "a.txt").write_text("first")
    assert _forced_run_killed_by(d, "SIGTERM") == -15
    assert (d / "a.txt").read_text() == "first" and _stray(d) == []


def test_a_second_run_into_a_held_folder_exits_2_naming_the_holder(tmp_path, capsys):
    d = tmp_path / "out"
    with run_folder(d, "plan"):  # this process holds the folder
        assert main(["fit", "--config", str(RECIPE), "--output", str(d)]) == 2
        err = capsys.readouterr().err
        assert f"pid {os.getpid()}" in err and "Traceback" not in err
    assert not (d / "cost.npz").exists() and MANIFEST_NAME in os.listdir(d)


# ------------------------------------------------------------------------------------------
# reproduce --output/--json and bench --json (issue 23: one contract for every front end)
# ------------------------------------------------------------------------------------------

# A registered experiment and benchmark that write like the real ones (a figure, then the
# --json rows) and fail or are killed where the test says: the real CLI path around them.
# In this process through fake_entries; killed ones in a child running FAKE.
FAKE = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {root!r})
    from tests.test_output_contract import fake_entries
    from torchikkt.cli import main

    def crash():
        os.kill(os.getpid(), getattr(signal, os.environ["SIGNAL"]))

    fake_entries(os.environ["TAG"], os.environ["CRASH"], crash)
    sys.exit(main(sys.argv[1:]))
    """
)


def fake_entries(tag: str = "x", at: str = "", crash=None, monkeypatch=None) -> None:
    """Register the fake experiment and benchmark (``crash()`` at step ``at``)."""
    from torchikkt.bench.registry import REGISTRY as BENCHES
    from torchikkt.bench.registry import benchmarks
    from torchikkt.experiments.common import write_rows
    from torchikkt.experiments.registry import REGISTRY as EXPERIMENTS
    from torchikkt.experiments.registry import experiments
    from torchikkt.registry import Entry

    def fail(step: str) -> None:
        if step == at:
            (crash or _boom)()

    def experiment(json_path=None, out_dir="runs/reproduce/fake", quick=False):
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fig.png").write_text(tag)
        fail("figure")
        rows = [{"tag": tag}]
        write_rows(json_path or out / "fake.json", rows)
        fail("rows")
        return rows

    def bench():
        fail("bench")
        return [{"tag": tag}]

    experiments(), benchmarks()  # the real ones first, as the CLI sees them
    for registry, run in ((EXPERIMENTS, experiment), (BENCHES, bench)):
        entry = Entry("fake", "a fake entry", run, (), __name__)
        if monkeypatch is None:
            registry.known["fake"] = entry
        else:
            monkeypatch.setitem(registry.known, "fake", entry)


def _boom() -> None:
    raise RuntimeError("boom")


@pytest.fixture
def fake(monkeypatch, capsys):
    """``fake(*argv, tag=, at=)``: the CLI's exit status with the fake entries; stderr in
    ``fake.err``."""

    def run(*argv: str, tag: str = "x", at: str = "") -> int:
        fake_entries(tag, at, monkeypatch=monkeypatch)
        capsys.readouterr()
        try:
            rc = main(list(argv))
        except RuntimeError:
            rc = 1
        run.err = capsys.readouterr().err.strip()
        return rc

    run.err = ""
    return run


def _killed(tmp_path: Path, signal_name: str, at: str, *argv: str, tag: str = "killed"):
    script = tmp_path / "fake_cli.py"
    script.write_text(FAKE.format(root=str(ROOT)))
    env = {**os.environ, "CRASH": at, "SIGNAL": signal_name, "TAG": tag}
    proc = subprocess.run([sys.executable, str(script), *argv], capture_output=True, env=env)
    assert proc.returncode == {"SIGTERM": -15, "SIGKILL": -9}[signal_name], proc.stderr
    return proc


def _refused(fake, *needles: str) -> None:
    lines = fake.err.splitlines()
    assert len(lines) == 1 and "Traceback" not in fake.err, fake.err
    for needle in needles:
        assert needle in lines[0], lines[0]


def _visible(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file() and p.name[0] != "."}


def test_reproduce_rerun_and_foreign_files_are_refused_without_force(tmp_path, fake):
    out, rows = tmp_path / "out", tmp_path / "rows.json"
    args = ("reproduce", "fake", "--output", str(out), "--json", str(rows))
    assert fake(*args, tag="first") == 0
    assert json.loads(rows.read_text()) == [{"tag": "first"}]
    assert set(read_manifest(out)) == {"fig.png"}
    # a rerun: the folder holds the earlier run's results
    assert fake(*args, tag="second") == 2
    _refused(fake, "earlier reproduce fake run", "--force", str(out))
    # another folder, the same --json file: refused too, nothing written
    other = tmp_path / "other"
    assert fake("reproduce", "fake", "--output", str(other), "--json", str(rows)) == 2
    _refused(fake, str(rows), "--force")
    assert not other.exists()
    # a user's file in the folder: an experiment may write any file, so it is refused
    (out / "notes.txt").write_text("mine")
    assert fake(*args) == 2
    _refused(fake, "notes.txt", "not made by", "--force")
    # a failed forced run changes nothing
    assert fake(*args, "--force", tag="second", at="rows") == 1
    assert (out / "fig.png").read_text() == "first"
    assert json.loads(rows.read_text()) == [{"tag": "first"}]
    assert fake(*args, "--force", tag="second") == 0
    assert (out / "fig.png").read_text() == "second" and (out / "notes.txt").read_text() == "mine"
    assert json.loads(rows.read_text()) == [{"tag": "second"}]
    assert _stray(out) == [] and _stray(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "rows.json"]


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGKILL"])
def test_a_killed_reproduce_leaves_the_earlier_results(tmp_path, fake, signal_name):
    out, rows = tmp_path / "out", tmp_path / "rows.json"
    args = ("reproduce", "fake", "--output", str(out), "--json", str(rows))
    assert fake(*args, tag="first") == 0
    before = _visible(out)
    _killed(tmp_path, signal_name, "rows", *args, "--force")
    if signal_name == "SIGKILL":  # nothing ran on the way out: the next run undoes it
        assert fake(*args) == 2
        _refused(fake, "earlier reproduce fake run")
    assert _visible(out) == before and json.loads(rows.read_text()) == [{"tag": "first"}]
    assert _stray(out) == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "fake_cli.py",
        "out",
        "rows.json",
    ]


def test_reproduce_into_a_held_folder_exits_2_naming_the_holder(tmp_path, fake):
    out = tmp_path / "out"
    with run_folder(out, "plan"):
        assert fake("reproduce", "fake", "--output", str(out)) == 2
    _refused(fake, f"pid {os.getpid()}", str(out))
    assert not (out / "fig.png").exists()


def test_bench_json_is_never_overwritten_without_force(tmp_path, fake):
    rows = tmp_path / "deep" / "rows.json"
    assert fake("bench", "fake", "--json", str(rows), tag="first") == 0
    assert fake("bench", "fake", "--json", str(rows)) == 2
    _refused(fake, str(rows), "--force")
    assert fake("bench", "fake", "--json", str(rows), "--force", at="bench") == 1
    for signal_name in ("SIGTERM", "SIGKILL"):
        _killed(tmp_path, signal_name, "bench", "bench", "fake", "--json", str(rows), "--force")
        assert json.loads(rows.read_text()) == [{"tag": "first"}]
    assert fake("bench", "fake", "--json", str(rows)) == 2  # and it undoes the killed run
    assert fake("bench", "fake", "--json", str(rows), "--force", tag="second") == 0
    assert json.loads(rows.read_text()) == [{"tag": "second"}]
    assert sorted(p.name for p in rows.parent.iterdir()) == ["rows.json"]
    # a failed first run leaves no folder behind
    new = tmp_path / "new" / "rows.json"
    assert fake("bench", "fake", "--json", str(new), at="bench") == 1
    assert not new.parent.exists()


def test_bench_json_held_by_another_run_exits_2_naming_it(tmp_path, fake):
    from torchikkt.io import output_file

    rows = tmp_path / "rows.json"
    with output_file(rows):
        assert fake("bench", "fake", "--json", str(rows)) == 2
    _refused(fake, f"pid {os.getpid()}", str(rows))
    assert not rows.exists()


def test_a_killed_first_run_into_a_file_leaves_none(tmp_path, fake):
    rows = tmp_path / "rows.json"
    out = str(tmp_path / "o")
    _killed(tmp_path, "SIGKILL", "rows", "reproduce", "fake", "--output", out, "--json", str(rows))
    assert rows.exists()  # written, then killed
    # the next run into the same file undoes the killed one's: there was no file before
    assert fake("bench", "fake", "--json", str(rows), tag="b") == 0
    assert json.loads(rows.read_text()) == [{"tag": "b"}]


# ------------------------------------------------------------------------------------------
# Lightning without --output: the logger's version folder is held too
# ------------------------------------------------------------------------------------------

LIGHTNING = ROOT / "recipes" / "linear_lightning_reach2d.yaml"


def _lightning(tmp_path: Path, *extra: str) -> list[str]:
    base = "--trainer.logger.init_args."
    return ["fit", "--config", str(LIGHTNING), f"{base}save_dir", str(tmp_path / "logs"), *extra]


def test_lightning_default_folder_is_a_run_folder(tmp_path, capsys):
    assert main(_lightning(tmp_path)) == 0
    run = tmp_path / "logs" / "linear_lightning_reach2d" / "version_0"
    made = read_manifest(run)
    assert "metrics.csv" in made and "report.json" in made
    assert not (run / LOCK_NAME).exists()
    # a fixed version that holds a run: refused without --force, replaced with it
    fixed = _lightning(tmp_path, "--trainer.logger.init_args.version", "0")
    report = (run / "report.json").read_bytes()
    capsys.readouterr()
    assert main(fixed) == 2
    err = capsys.readouterr().err
    assert "earlier fit run" in err and "--force" in err and "Traceback" not in err
    assert (run / "report.json").read_bytes() == report
    assert main([*fixed, "--force"]) == 0
    assert not (run / "checkpoints" / "last-v1.ckpt").exists()
    # the next default run takes a new version folder, as before
    assert main(_lightning(tmp_path)) == 0
    assert (run.parent / "version_1" / "report.json").exists()


def _not_empty_warnings(record) -> list[str]:
    return [str(w.message) for w in record if "not empty" in str(w.message)]


def test_a_held_lightning_folder_is_not_called_a_folder_of_old_logs(tmp_path, recwarn):
    """Lightning's "exists and is not empty" (the logger's, the checkpoint folder's) does
    not show for a run the contract holds: the folder lists only the contract's files (the
    lock, the journal, the earlier run set aside by --force)."""
    out = tmp_path / "out"
    first = ["fit", "--config", str(LIGHTNING), "--output", str(out)]
    assert main(first) == 0
    assert _not_empty_warnings(recwarn) == []
    earlier = (out / "metrics.csv").read_text()
    assert main([*first, "--force"]) == 0  # the earlier run is replaced on purpose
    assert _not_empty_warnings(recwarn) == []
    assert (out / "metrics.csv").read_text().splitlines()[0] == earlier.splitlines()[0]
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert len(ckpts) == 2 and "last.ckpt" in ckpts  # the new run's only, no last-v1.ckpt
    # the default run folder, a fixed version rerun with --force
    fixed = _lightning(tmp_path, "--trainer.logger.init_args.version", "0")
    assert main(fixed) == 0 and main([*fixed, "--force"]) == 0
    assert _not_empty_warnings(recwarn) == []
    # a file the contract did not set aside is still worth Lightning's warning
    (out / "notes.txt").write_text("mine")
    assert main([*first, "--force"]) == 0
    assert _not_empty_warnings(recwarn) != []
    assert (out / "notes.txt").read_text() == "mine"


def test_lightning_default_folder_held_by_another_run_exits_2(tmp_path, capsys):
    run = tmp_path / "logs" / "linear_lightning_reach2d" / "version_0"
    with run_folder(run, "plan"):
        rc = main(_lightning(tmp_path, "--trainer.logger.init_args.version", "0"))
        err = capsys.readouterr().err
    assert rc == 2 and f"pid {os.getpid()}" in err and "Traceback" not in err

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


def test_a_killed_forced_run_gets_its_results_back_on_the_next_run(tmp_path):
    d = tmp_path / "out"
    with run_folder(d, "fit"):
        (d / "a.txt").write_text("first")
    script = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from torchikkt.io import run_folder
        with run_folder({str(d)!r}, "fit", force=True):
            open({str(d / "a.txt")!r}, "w").write("half")
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9
    # the next run into the folder (any kind) puts the set-aside results back first
    with pytest.raises(OutputPathError, match="earlier fit run"):
        with run_folder(d, "fit"):
            pass
    assert (d / "a.txt").read_text() == "first" and _stray(d) == []


def test_sigterm_restores_the_earlier_results(tmp_path):
    d = tmp_path / "out"
    with run_folder(d, "fit"):
        (d / "a.txt").write_text("first")
    script = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from torchikkt.io import run_folder
        with run_folder({str(d)!r}, "fit", force=True):
            open({str(d / "a.txt")!r}, "w").write("half")
            os.kill(os.getpid(), signal.SIGTERM)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -15
    assert (d / "a.txt").read_text() == "first" and _stray(d) == []


def test_a_second_run_into_a_held_folder_exits_2_naming_the_holder(tmp_path, capsys):
    d = tmp_path / "out"
    with run_folder(d, "plan"):  # this process holds the folder
        assert main(["fit", "--config", str(RECIPE), "--output", str(d)]) == 2
        err = capsys.readouterr().err
        assert f"pid {os.getpid()}" in err and "Traceback" not in err
    assert not (d / "cost.npz").exists() and MANIFEST_NAME in os.listdir(d)

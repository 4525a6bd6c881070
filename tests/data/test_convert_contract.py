"""``torchikkt data convert`` under the output contract (issue 23): one run per destination
at a time, an existing destination refused without --force, a failed run leaves the
earlier destination and no temporaries, --force replaces a dataset folder as a whole."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from torchikkt import DemoSet
from torchikkt.cli import main
from torchikkt.data import read_csv
from torchikkt.io import MANIFEST_NAME, output_file, run_folder

ROOT = Path(__file__).resolve().parents[2]
DEMOS = ROOT / "data" / "point2d" / "demos.npz"


def _leftovers(d: Path) -> list[str]:
    """The contract's temporaries and set-aside files under ``d`` (none after any run)."""
    return sorted(
        p.name
        for p in d.rglob("*")
        if p.name.endswith(".tmp")
        or "previous" in p.name
        or "journal" in p.name
        or "torchikkt-new" in p.name
        or p.name.endswith(".lock")
    )


def _convert(*args: str) -> int:
    return main(["data", "convert", *args])


def test_an_existing_file_is_refused_without_force_and_replaced_with_it(tmp_path, capsys):
    dest = tmp_path / "demos.npz"
    dest.write_bytes(b"mine")
    assert _convert(str(DEMOS), str(dest)) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and "another DEST" in err
    assert dest.read_bytes() == b"mine"
    assert _convert(str(DEMOS), str(dest), "--force") == 0
    assert DemoSet.load(dest).D == DemoSet.load(DEMOS).D
    assert _leftovers(tmp_path) == []


def test_a_failed_forced_run_leaves_the_earlier_file_and_no_temporaries(tmp_path, capsys):
    dest = tmp_path / "demos.h5"
    dest.write_bytes(b"earlier")
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not an npz")
    assert _convert(str(bad), str(dest), "--force") == 2
    assert dest.read_bytes() == b"earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.npz", "demos.h5"]
    # a first run that fails leaves no file and no folder it made
    new = tmp_path / "new" / "demos.npz"
    assert _convert(str(bad), str(new)) == 2
    assert not new.parent.exists()


def test_a_held_destination_exits_2_naming_the_holder(tmp_path, capsys):
    dest = tmp_path / "demos.npz"
    with output_file(dest):  # this process holds the file
        assert _convert(str(DEMOS), str(dest)) == 2
        err = capsys.readouterr().err
        assert f"pid {os.getpid()}" in err and "Traceback" not in err
    folder = tmp_path / "csv"
    with run_folder(folder, "data convert --to csv"):
        assert _convert(str(DEMOS), str(folder), "--to", "csv") == 2
        assert f"pid {os.getpid()}" in capsys.readouterr().err
    assert not list(folder.glob("*.csv"))


def test_a_csv_folder_rerun_and_foreign_files_are_refused_without_force(tmp_path, capsys):
    folder = tmp_path / "csv"
    assert _convert(str(DEMOS), str(folder), "--to", "csv") == 0
    first = sorted(p.name for p in folder.glob("*.csv"))
    assert len(first) == DemoSet.load(DEMOS).D and MANIFEST_NAME in os.listdir(folder)
    assert _convert(str(DEMOS), str(folder), "--to", "csv") == 2
    assert "earlier data convert --to csv run" in capsys.readouterr().err
    # --force replaces the folder as a whole: a CSV of the earlier set that the new one
    # does not write does not come back (it would be read as one more demo)
    (folder / "extra.csv").write_text((folder / first[0]).read_text())
    assert _convert(str(DEMOS), str(folder), "--to", "csv", "--force") == 0
    assert sorted(p.name for p in folder.glob("*.csv")) == first
    assert read_csv(folder).D == len(first)
    assert _leftovers(tmp_path) == []
    # a folder of other files is never replaced, not even with --force
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert _convert(str(DEMOS), str(other), "--to", "csv") == 2
    assert _convert(str(DEMOS), str(other), "--to", "csv", "--force") == 2
    assert "never another folder" in capsys.readouterr().err
    assert sorted(os.listdir(other)) == ["notes.txt"]


def test_a_failed_forced_write_into_a_folder_leaves_the_earlier_files(tmp_path, monkeypatch):
    import torchikkt.data as data

    folder = tmp_path / "csv"
    assert _convert(str(DEMOS), str(folder), "--to", "csv") == 0
    before = {p.name: p.read_bytes() for p in folder.glob("*.csv")}
    real = data.save_demos

    def half(demos, path, **kw):  # writes one changed file, then fails
        real(demos._replace(x=demos.x + 1.0)[:1], path, **kw)
        raise OSError("disk full")

    monkeypatch.setattr(data, "save_demos", half)
    assert _convert(str(DEMOS), str(folder), "--to", "csv", "--force") == 2
    assert {p.name: p.read_bytes() for p in folder.glob("*.csv")} == before
    assert _leftovers(tmp_path) == []


def test_a_lerobot_dataset_is_replaced_as_a_whole(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    from torchikkt.data import read_lerobot

    out = tmp_path / "ds"
    args = [str(DEMOS), str(out), "--to", "lerobot", "--fps", "10"]
    assert _convert(*args) == 0
    assert read_lerobot(out).D == DemoSet.load(DEMOS).D
    assert _convert(*args) == 2 and "--force" in capsys.readouterr().err
    stale = out / "data" / "chunk-000" / "stale.parquet"
    stale.write_bytes(b"an earlier dataset's file")
    assert _convert(*args[:-1], "20", "--force") == 0
    assert not stale.exists() and read_lerobot(out).dt == 0.05
    assert _leftovers(tmp_path) == []
    # a plan has no time step: the message says --fps, and the dataset stays
    plan = tmp_path / "plan.npz"
    np.savez(plan, x=np.zeros((1, 3, 2)), y=np.zeros((1, 0)))
    assert _convert(str(plan), str(out), "--to", "lerobot", "--force") == 2
    assert "pass --fps" in capsys.readouterr().err
    assert read_lerobot(out).dt == 0.05 and _leftovers(tmp_path) == []

"""Demo file loaders and writers: exact round trips, resampling, malformed files, inspection."""

from __future__ import annotations

import json
import math
import os
import re
import tempfile

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchikkt import DemoSet, DemoValidationError, IKKTError, NonFiniteError, SchemaError
from torchikkt.data import (
    InspectReport,
    MissingDependencyError,
    assemble,
    detect_format,
    inspect_file,
    load_demos,
    parse_csv,
    read_csv,
    read_npz,
    resample_demos,
    save_demos,
    write_csv,
)
from torchikkt.data.resample import RawDemo, uniform_step
from torchikkt.errors import ConfigError

h5py = pytest.importorskip("h5py")

from torchikkt.data import read_hdf5, write_hdf5  # noqa: E402

# float extremes beside each other: outliers by design, so the round trips below read them
# with check_outliers=False (the opt-out), as a user keeps real extreme values
RAW = {"check_outliers": False}
AWKWARD = {
    torch.float64: [0.1, -0.0, 1e-300, 5e-324, 1.7976931348623157e308, math.pi, -2.5e-7, 1e22],
    torch.float32: [0.1, -0.0, 1e-40, 1.4e-45, 3.4e38, math.pi, -2.5e-7, 16777217.0],
}


def make_set(
    dtype=torch.float64, *, dt=0.01, names=True, fields=True, x_names=True, p=3, awkward=True
):
    g = torch.Generator().manual_seed(3)
    D, T, n = 3, 7, 3
    x = torch.randn(D, T + 1, n, generator=g, dtype=torch.float64) * 10
    if awkward:
        x[0, :, 0] = torch.tensor(AWKWARD[dtype], dtype=torch.float64)
    y = torch.randn(D, p, generator=g, dtype=torch.float64) if p else None
    return DemoSet(
        x.to(dtype),
        None if y is None else y.to(dtype),
        dt=dt,
        names=("pick_a", "pick b", "pick-10") if names else None,
        y_fields=(("goal", 2), ("mass", 1)) if fields and p == 3 else (),
        x_names=("px", "py", "angle") if x_names else None,
    )


def assert_same(a: DemoSet, b: DemoSet, *, names=True):
    assert a.dtype == b.dtype
    assert torch.equal(a.x, b.x)
    assert torch.equal(a.y, b.y)
    # bit-exact, -0.0 included
    assert np.array_equal(np.signbit(a.x.numpy()), np.signbit(b.x.numpy()))
    assert a.dt == b.dt
    assert a.y_fields == b.y_fields
    assert a.x_names == b.x_names
    if names:
        assert a.names == b.names


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_round_trip_npz_csv_hdf5(tmp_path, dtype):
    demos = make_set(dtype)
    demos.save(tmp_path / "a.npz")
    a = read_npz(tmp_path / "a.npz", **RAW)
    assert_same(a, demos)
    paths = write_csv(a, tmp_path / "csv")
    assert [p.name for p in paths] == ["pick_a.csv", "pick b.csv", "pick-10.csv"]
    b = read_csv(paths, dtype=dtype, **RAW)
    assert_same(b, demos)
    write_hdf5(b, tmp_path / "a.h5")
    c = read_hdf5(tmp_path / "a.h5", **RAW)
    assert_same(c, demos)
    c.save(tmp_path / "b.npz")
    assert_same(DemoSet.load(tmp_path / "b.npz"), demos)


def test_round_trip_without_metadata(tmp_path):
    demos = make_set(dt=None, names=False, fields=False, x_names=False, p=0)
    write_hdf5(demos, tmp_path / "a.h5")
    assert_same(read_hdf5(tmp_path / "a.h5", **RAW), demos)  # names=None survives in HDF5
    paths = write_csv(demos, tmp_path / "csv")
    back = read_csv(tmp_path / "csv", **RAW)  # directory: natural order of demo_000, demo_001, ...
    assert_same(back, demos, names=False)
    assert back.names == tuple(p.stem for p in paths)
    header = paths[0].read_text().splitlines()[0]
    assert header == "x0,x1,x2"  # no time column without dt, default state names


def test_round_trip_unnamed_scene_columns(tmp_path):
    demos = make_set(fields=False)
    paths = write_csv(demos, tmp_path)
    assert paths[0].read_text().splitlines()[0] == "t,px,py,angle,y_[0],y_[1],y_[2]"
    assert_same(read_csv(paths, **RAW), demos)


def test_save_and_load_demos_dispatch(tmp_path):
    demos = make_set()
    for target in ("s.npz", "s.h5", "csvdir"):
        save_demos(demos, tmp_path / target)
        back = load_demos(tmp_path / target, **RAW)
        if target == "csvdir":
            back = back[[1, 2, 0]]  # natural order: 'pick b', 'pick-10', 'pick_a'
            back = DemoSet(
                back.x,
                back.y,
                back.dt,
                ("pick b", "pick-10", "pick_a"),
                back.y_fields,
                back.x_names,
            )
            assert set(back.names) == set(demos.names)
        else:
            assert_same(back, demos)
    assert detect_format(tmp_path / "s.npz") == "npz"
    (tmp_path / "noext").write_bytes((tmp_path / "s.h5").read_bytes())
    assert detect_format(tmp_path / "noext") == "hdf5"
    with pytest.raises(ConfigError, match="directory"):
        save_demos(demos, tmp_path / "one.csv")
    with pytest.raises(ConfigError, match="format"):
        load_demos(tmp_path / "s.npz", format="xml")


@settings(max_examples=40, deadline=None)
@given(
    values=st.lists(
        st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=4, max_size=24
    ),
    dt=st.one_of(st.none(), st.floats(min_value=1e-6, max_value=1e3)),
)
def test_csv_round_trip_is_bit_exact_for_any_float(values, dt):
    n = 2
    L = len(values) // n
    x = np.asarray(values[: L * n], dtype=np.float64).reshape(1, L, n)
    demos = DemoSet(x, dt=dt, names=["d"])
    with tempfile.TemporaryDirectory() as tmp:
        back = read_csv(write_csv(demos, tmp), **RAW)
    assert np.array_equal(back.x.numpy().view(np.int64), x.view(np.int64))
    assert back.dt == demos.dt


# --------------------------------------------------------------------------------------------
# resampling, units, dt
# --------------------------------------------------------------------------------------------


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_dt_from_time_column_and_time_scale(tmp_path):
    rows = "\n".join(f"{k * 10},{k},{2 * k}" for k in range(5))
    f = _write(tmp_path / "a.csv", "t,x,y\n" + rows + "\n")
    assert read_csv(f).dt == 10.0
    ms = read_csv(f, time_scale=1e-3, scale=[1.0, 0.5])
    assert ms.dt == pytest.approx(0.01)
    assert ms.x_names == ("x", "y")
    assert torch.equal(ms.x[0, :, 1], torch.arange(5, dtype=torch.float64))


def test_ragged_demos_need_T_and_resample_normalized(tmp_path):
    # x = 3 t + 1 sampled at irregular times: normalized resampling is exact for linear data
    t1 = np.array([0.0, 0.1, 0.5, 0.6, 1.0])
    t2 = np.linspace(0.0, 2.0, 9)
    for name, t in (("a", t1), ("b", t2)):
        rows = "\n".join(f"{float(v)!r},{float(3 * v + 1)!r}" for v in t)
        _write(tmp_path / f"{name}.csv", "t,x\n" + rows + "\n")
    with pytest.raises(DemoValidationError, match="T="):
        read_csv(tmp_path)
    demos = read_csv(tmp_path, T=4)
    assert demos.x.shape == (2, 5, 1)
    torch.testing.assert_close(
        demos.x[0, :, 0], 3 * torch.linspace(0, 1, 5, dtype=torch.float64) + 1
    )
    torch.testing.assert_close(
        demos.x[1, :, 0], 3 * torch.linspace(0, 2, 5, dtype=torch.float64) + 1
    )
    assert demos.dt == pytest.approx((1.0 + 2.0) / 2 / 4)


def test_resample_time_mode_holds_the_final_state():
    raws = [
        RawDemo("a", np.array([[0.0], [1.0], [2.0]]), t=np.array([0.0, 0.5, 1.0])),
        RawDemo("b", np.array([[0.0], [4.0]]), t=np.array([0.0, 2.0])),
    ]
    demos = assemble(raws, T=4, resample="time")
    assert demos.dt == 0.5
    torch.testing.assert_close(
        demos.x[0, :, 0], torch.tensor([0.0, 1.0, 2.0, 2.0, 2.0], dtype=torch.float64)
    )
    torch.testing.assert_close(
        demos.x[1, :, 0], torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    )
    with pytest.raises(DemoValidationError, match="needs times"):
        assemble([RawDemo("c", np.zeros((3, 1)))], T=2, resample="time")
    with pytest.raises(ConfigError):
        assemble(raws, T=4, resample="cubic")
    with pytest.raises(ConfigError):
        assemble(raws, T=0)


def test_uniform_step_and_different_steps():
    assert uniform_step(np.arange(5) * 0.1) == 0.1
    assert uniform_step(np.array([0.0, 1.0, 3.0])) is None
    raws = [
        RawDemo("a", np.zeros((3, 1)), t=np.array([0.0, 1.0, 2.0])),
        RawDemo("b", np.zeros((3, 1)), t=np.array([0.0, 2.0, 4.0])),
    ]
    with pytest.raises(DemoValidationError, match="different time steps"):
        assemble(raws)
    assert assemble(raws, T=2).dt == pytest.approx(1.5)


def test_resample_demos_keeps_endpoints_and_scales_dt():
    demos = make_set(awkward=False)
    coarse = resample_demos(demos, 3)
    assert coarse.x.shape == (3, 4, 3)
    assert torch.equal(coarse.x[:, 0], demos.x[:, 0]) and torch.equal(
        coarse.x[:, -1], demos.x[:, -1]
    )
    assert coarse.dt == pytest.approx(demos.dt * 7 / 3)
    assert coarse.names == demos.names and coarse.y_fields == demos.y_fields


def test_dt_for_files_without_time_column(tmp_path):
    f = _write(tmp_path / "a.csv", "x0,x1\n0,0\n1,1\n2,2\n")
    assert read_csv(f).dt is None
    assert read_csv(f, dt=0.02).dt == 0.02
    assert read_csv(f).x_names is None  # default names read back as None


# --------------------------------------------------------------------------------------------
# malformed CSV
# --------------------------------------------------------------------------------------------

MALFORMED_CSV = [
    ("", SchemaError, "empty"),
    ("t,x\n", DemoValidationError, "0 data row"),
    ("t,x\n0,1\n", DemoValidationError, "at least 2"),
    ("t,x\n0,1\n1\n", SchemaError, "has 1 cells"),
    ("t,x\n0,1\n1,2,3\n", SchemaError, "has 3 cells"),
    ("t,x\n0,1\n1,nan\n", NonFiniteError, "row 3, column 'x'"),
    ("t,x\n0,1\n1,-inf\n", NonFiniteError, "finite"),
    ("t,x\n0,1\n1,1e999\n", NonFiniteError, "finite"),
    ("t,x\n0,1\n1,abc\n", SchemaError, "not a number"),
    ("t,x\n0,1\n1,\n", SchemaError, "empty"),
    ("t,x\n0,1\n0,2\n", DemoValidationError, "increase strictly"),
    ("t,x,x\n0,1,1\n1,2,2\n", SchemaError, "appears twice"),
    ("t,,x\n0,1,1\n1,2,2\n", SchemaError, "empty name"),
    ("t,y_g\n0,1\n1,2\n", SchemaError, "no state columns"),
    ("x,y_g\n0,1\n1,2\n", DemoValidationError, "same value on every row"),
    ("x,y_g[1]\n0,1\n1,1\n", SchemaError, "lacks column y_g\\[0\\]"),
    ("x,y_g,y_g[0]\n0,1,1\n1,1,1\n", SchemaError, "both a plain column"),
    ("x,y_[0],y_a\n0,1,1\n1,1,1\n", SchemaError, "cannot be mixed"),
    ("x,y_\n0,1\n1,1\n", SchemaError, "no field name"),
    ('x\n"1\n', SchemaError, "CSV"),
]


@pytest.mark.parametrize("text,error,match", MALFORMED_CSV)
def test_malformed_csv_gives_clear_errors(tmp_path, text, error, match):
    f = _write(tmp_path / "bad.csv", text)
    with pytest.raises(error, match=match) as info:
        read_csv(f)
    assert "bad.csv" in str(info.value)


def test_missing_state_columns_and_wrong_encoding(tmp_path):
    f = _write(tmp_path / "a.csv", "t,x,z\n0,1,2\n1,2,3\n")
    with pytest.raises(SchemaError, match=r"missing state column\(s\) \['y'\]"):
        read_csv(f, state_columns=["x", "y"])
    demos = read_csv(f, state_columns=["z"])
    assert demos.x_names == ("z",)
    (tmp_path / "b.csv").write_bytes(b"x\n\xff\xfe\n")
    with pytest.raises(SchemaError, match="UTF-8"):
        read_csv(tmp_path / "b.csv")
    with pytest.raises(FileNotFoundError):
        read_csv(tmp_path / "nope.csv")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SchemaError, match="no .csv"):
        read_csv(empty)


def test_files_that_disagree(tmp_path):
    _write(tmp_path / "a.csv", "x,y\n0,1\n1,2\n")
    _write(tmp_path / "b.csv", "x,z\n0,1\n1,2\n")
    with pytest.raises(DemoValidationError, match="state columns"):
        read_csv(tmp_path)


def test_writer_rejects_names_that_do_not_read_back(tmp_path):
    demos = make_set()
    with pytest.raises(DemoValidationError, match="file name"):
        write_csv(DemoSet(demos.x, demos.y, names=["a/b", "c", "d"]), tmp_path)
    with pytest.raises(DemoValidationError, match="x_names"):
        write_csv(DemoSet(demos.x, x_names=["t", "a", "b"], dt=0.1), tmp_path)
    with pytest.raises(DemoValidationError, match="x_names"):
        write_csv(DemoSet(demos.x, x_names=["y_a", "a", "b"]), tmp_path)


# --------------------------------------------------------------------------------------------
# fuzzing: arbitrary input never fails with anything but an IKKTError
# --------------------------------------------------------------------------------------------

CELLS = st.one_of(
    st.sampled_from(
        [
            "t",
            "x",
            "y",
            "y_",
            "y_g",
            "y_g[0]",
            "y_g[1]",
            "y_[0]",
            "x0",
            "nan",
            "inf",
            "-0",
            "1e999",
            "",
            " ",
            '"',
            '"a,b"',
            "1_0",
            "0x10",
            "\x00",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.text(max_size=6),
)
TABLES = st.lists(st.lists(CELLS, min_size=0, max_size=5), min_size=0, max_size=6).map(
    lambda rows: "\n".join(",".join(r) for r in rows)
)


def _read_text(text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "fuzz.csv")
        with open(path, "wb") as f:
            f.write(text.encode("utf-8", errors="surrogatepass"))
        try:
            demos = read_csv(path)
        except IKKTError:
            return
        assert isinstance(demos, DemoSet)
        report = inspect_file(path)
        assert report.ok


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.one_of(st.text(), TABLES))
def test_fuzz_csv_reader_only_raises_ikkt_errors(text):
    _read_text(text)
    try:
        parse_csv(text, "fuzz.csv")
    except IKKTError:
        pass


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=200))
def test_fuzz_csv_reader_on_bytes(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "fuzz.csv")
        with open(path, "wb") as f:
            f.write(data)
        try:
            read_csv(path)
        except IKKTError:
            pass
        assert isinstance(inspect_file(path), InspectReport)


# --------------------------------------------------------------------------------------------
# HDF5: robomimic layout, malformed files
# --------------------------------------------------------------------------------------------


def robomimic_file(path, *, control_freq=20, int_key=False, nan=False):
    """A file like robomimic writes: data/demo_N/{obs/..., actions}, env_args, mask."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(
            {"env_name": "Lift", "env_kwargs": {"control_freq": control_freq}}
        )
        for i, L in ((0, 5), (1, 6), (10, 5)):
            g = data.create_group(f"demo_{i}")
            pos = np.arange(L * 3, dtype=np.float64).reshape(L, 3) + i
            if nan and i == 1:
                pos[2, 1] = np.nan
            g.create_dataset("obs/eef_pos", data=pos)
            g.create_dataset("obs/gripper", data=np.full((L,), 0.5, dtype=np.float32))
            g.create_dataset("obs/count", data=np.arange(L) if int_key else np.zeros(L))
            g.create_dataset("actions", data=np.zeros((L, 7)))
            g.create_dataset("obs/image", data=np.zeros((L, 4, 4, 3), dtype=np.uint8))
            g.create_dataset("obs/depth", data=np.zeros((L, 4, 4), dtype=np.float32))
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_10"]))
    return path


def test_read_robomimic_layout(tmp_path):
    path = robomimic_file(tmp_path / "rm.hdf5")
    with pytest.raises(SchemaError, match="obs/eef_pos"):  # lists the datasets
        read_hdf5(path)
    with pytest.raises(DemoValidationError, match="T="):
        read_hdf5(path, state_key="obs/eef_pos")
    demos = read_hdf5(path, state_key=["obs/eef_pos", "obs/gripper"], T=4)
    assert demos.names == ("demo_0", "demo_1", "demo_10")  # numeric order
    assert demos.x.shape == (3, 5, 4)
    assert demos.x_names[0] == "obs/eef_pos[0]" and demos.x_names[3] == "obs/gripper"
    assert demos.dt == pytest.approx((4 + 5 + 4) / 3 * 0.05 / 4)  # control_freq 20 Hz
    train = read_hdf5(path, state_key="obs/eef_pos", filter_key="train")
    assert train.names == ("demo_0", "demo_10")
    assert train.dt == pytest.approx(0.05)
    assert torch.equal(train.x[1], torch.arange(15, dtype=torch.float64).reshape(5, 3) + 10)
    with pytest.raises(SchemaError, match="mask/valid"):
        read_hdf5(path, state_key="obs/eef_pos", filter_key="valid")
    with pytest.raises(SchemaError, match=r"\(L,\) or \(L, k\)"):
        read_hdf5(path, state_key="obs/depth")
    with pytest.raises(SchemaError, match="wrong dtype"):
        read_hdf5(path, state_key="obs/image", filter_key="train")


def test_malformed_hdf5(tmp_path):
    path = robomimic_file(tmp_path / "int.h5", int_key=True)
    with pytest.raises(SchemaError, match="wrong dtype"):
        read_hdf5(path, state_key="obs/count")
    with pytest.raises(SchemaError, match="lacks dataset 'obs/missing'"):
        read_hdf5(path, state_key="obs/missing")
    path = robomimic_file(tmp_path / "nan.h5", nan=True)
    with pytest.raises(NonFiniteError):
        read_hdf5(path, state_key="obs/eef_pos", T=4)
    with h5py.File(tmp_path / "flat.h5", "w") as f:
        f.create_dataset("x", data=np.zeros((3, 2)))
    with pytest.raises(SchemaError, match="no 'data' group"):
        read_hdf5(tmp_path / "flat.h5")
    with h5py.File(tmp_path / "nodemos.h5", "w") as f:
        f.create_group("data")
    with pytest.raises(SchemaError, match="no demo_N"):
        read_hdf5(tmp_path / "nodemos.h5", state_key="obs/x")
    # truncated: a valid file cut short
    write_hdf5(make_set(), tmp_path / "ok.h5")
    blob = (tmp_path / "ok.h5").read_bytes()
    for cut in (10, len(blob) // 2, len(blob) - 100):
        (tmp_path / "cut.h5").write_bytes(blob[:cut])
        with pytest.raises(SchemaError, match="truncated"):
            read_hdf5(tmp_path / "cut.h5")
        assert not inspect_file(tmp_path / "cut.h5").ok
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(SchemaError, match="HDF5"):
        read_hdf5(tmp_path / "junk.h5")


def test_missing_h5py_gives_install_hint(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "h5py":
            raise ImportError("No module named 'h5py'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(MissingDependencyError, match=r"torchikkt\[hdf5\]"):
        write_hdf5(make_set(), tmp_path / "a.h5")
    assert isinstance(MissingDependencyError("x"), ImportError)


# --------------------------------------------------------------------------------------------
# inspection
# --------------------------------------------------------------------------------------------


def test_inspect_reports_what_it_finds(tmp_path):
    demos = make_set(awkward=False)  # the float extremes are outliers a load refuses
    write_csv(demos, tmp_path / "good")
    report = inspect_file(tmp_path / "good")
    assert report.ok and report.file_format == "csv"
    assert report.demos == 3 and report.T == (7, 7, 7) and report.n == 3
    assert report.dt == 0.01 and report.y_fields == (("goal", 2), ("mass", 1))
    text = report.format()
    assert "T = 7" in text and "goal (2)" in text
    assert re.search(r"problems\s+none", text)
    json.dumps(report.to_dict())
    demos.save(tmp_path / "a.npz")
    assert inspect_file(tmp_path / "a.npz").T == (7, 7, 7)


def test_inspect_lists_every_problem(tmp_path):
    d = tmp_path / "mixed"
    d.mkdir()
    _write(d / "a.csv", "t,x\n0,1\n1,2\n2,3\n")
    _write(d / "b.csv", "t,x\n0,1\n1,2\n")
    _write(d / "c.csv", "t,x\n0,1\n1,nan\n")
    _write(d / "d.csv", "t,x\n0,1\n1,oops\n")
    report = inspect_file(d)
    assert not report.ok
    assert report.names == ("a", "b") and report.T == (2, 1)
    assert len(report.problems) == 2
    assert any("c.csv" in p for p in report.problems)
    assert any("d.csv" in p and "not a number" in p for p in report.problems)
    assert any("T=" in n for n in report.notes)  # ragged lengths need resampling
    text = report.format()
    assert "T = 1 .. 2" in text and "c.csv" in text


def test_inspect_hdf5(tmp_path):
    path = robomimic_file(tmp_path / "rm.h5")
    report = inspect_file(path)
    assert not report.ok and "state_key" in report.problems[0]
    assert "obs/eef_pos [5, 3] float64" in report.format()
    report = inspect_file(path, state_key="obs/eef_pos")
    assert report.ok and report.T == (4, 5, 4) and report.dt == 0.05
    assert any("T=" in n for n in report.notes)
    bad = inspect_file(robomimic_file(tmp_path / "nan.h5", nan=True), state_key="obs/eef_pos")
    assert any("NaN" in p for p in bad.problems)
    (tmp_path / "x.npz").write_bytes(b"PK\x03\x04garbage")
    assert not inspect_file(tmp_path / "x.npz").ok
    with pytest.raises(FileNotFoundError):
        inspect_file(tmp_path / "missing.h5")

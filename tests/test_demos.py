"""Tests of torchikkt.demos: validation, selection, noise, npz round trip, DataLoader."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from torch.utils.data import DataLoader

from torchikkt.demos import SCHEMA_NAME, DemoDataset, DemoSet, collate_demos
from torchikkt.errors import (
    DemoValidationError,
    IKKTError,
    NonFiniteError,
    SchemaError,
    ShapeError,
)

D, T1, N, P = 4, 6, 3, 5


def make_set(dtype: torch.dtype = torch.float64, **kw) -> DemoSet:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(D, T1, N, generator=g, dtype=dtype)
    y = torch.randn(D, P, generator=g, dtype=dtype)
    fields = {
        "dt": 0.05,
        "names": ("a", "b", "c", "d"),
        "y_fields": (("goal", 2), ("obstacle", 3)),
        "x_names": ("q0", "q1", "q2"),
    }
    fields.update(kw)
    return DemoSet(x, y, **fields)


def assert_bit_equal(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.dtype == b.dtype
    assert a.shape == b.shape
    assert a.numpy().tobytes() == b.numpy().tobytes()


def assert_same_set(a: DemoSet, b: DemoSet) -> None:
    assert_bit_equal(a.x, b.x)
    assert_bit_equal(a.y, b.y)
    assert a.dt == b.dt
    assert a.names == b.names
    assert a.y_fields == b.y_fields
    assert a.x_names == b.x_names


def base_npz_arrays() -> dict[str, np.ndarray]:
    return {
        "schema": np.array(SCHEMA_NAME),
        "version": np.array(1, dtype=np.int64),
        "x": np.zeros((2, 3, 1)),
        "y": np.zeros((2, 0)),
        "dt": np.array(np.nan),
        "names": np.array([], dtype=np.str_),
        "y_field_names": np.array([], dtype=np.str_),
        "y_field_sizes": np.array([], dtype=np.int64),
        "x_names": np.array([], dtype=np.str_),
    }


def write_npz(path, arrays) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# ------------------------------------------------------------------------------ construction


def test_basic_properties_and_conversion():
    ds = DemoSet(np.zeros((2, 4, 3)), [[1.0], [2.0]])
    assert (ds.D, ds.T, ds.n, ds.p) == (2, 3, 3, 1)
    assert len(ds) == 2
    assert isinstance(ds.x, torch.Tensor) and isinstance(ds.y, torch.Tensor)
    assert ds.dtype == torch.float64 and ds.y.dtype == torch.float64
    assert ds.device == torch.device("cpu")
    assert ds.dt is None and ds.names is None and ds.y_fields == () and ds.x_names is None


def test_y_none_means_p_zero_and_y_cast_to_x_dtype():
    ds = DemoSet(torch.zeros(3, 2, 1, dtype=torch.float32))
    assert ds.y.shape == (3, 0) and ds.p == 0 and ds.y.dtype == torch.float32
    ds2 = DemoSet(np.zeros((2, 2, 1), dtype=np.float32), np.ones((2, 2)))
    assert ds2.dtype == torch.float32 and ds2.y.dtype == torch.float32


def test_lists_default_to_float64_and_arrays_keep_float32():
    assert DemoSet([[[0.0], [1.0]]]).dtype == torch.float64
    assert DemoSet(np.zeros((1, 2, 1), dtype=np.float32)).dtype == torch.float32


def test_frozen_and_repr_is_short():
    ds = make_set()
    with pytest.raises(AttributeError):
        ds.dt = 1.0  # type: ignore[misc]
    assert repr(ds).startswith("DemoSet(D=4, T=5, n=3, p=5")


@pytest.mark.parametrize("shape", [(6, 3), (1, 2, 3, 4), (2, 1, 3), (0, 3, 2)])
def test_bad_x_shape_raises_shape_error(shape):
    with pytest.raises(ShapeError, match="x must"):
        DemoSet(torch.zeros(shape, dtype=torch.float64))


def test_y_demo_count_mismatch():
    with pytest.raises(ShapeError, match=r"expected y.shape\[0\] == D = 3"):
        DemoSet(torch.zeros(3, 2, 1), torch.zeros(2, 1))


def test_y_one_dimensional_gets_hint():
    with pytest.raises(ShapeError, match=r"y\[:, None\]"):
        DemoSet(torch.zeros(3, 2, 1), torch.zeros(3))


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((2, 3, 1), dtype=np.int64),
        np.zeros((2, 3, 1), dtype=bool),
        np.zeros((2, 3, 1), dtype=np.complex128),
        np.zeros((2, 3, 1), dtype=np.float16),
        torch.zeros(2, 3, 1, dtype=torch.int32),
        [[[1], [2], [3]]],
    ],
)
def test_non_float_x_raises_shape_error(bad):
    with pytest.raises(ShapeError, match="x must hold float32 or float64") as info:
        DemoSet(bad)
    msg = str(info.value)
    assert "astype(float)" in msg or ".double()" in msg


def test_int_y_raises_shape_error_naming_y():
    with pytest.raises(ShapeError, match=r"y must hold float.*int64.*astype\(float\)"):
        DemoSet(np.zeros((2, 3, 1)), np.zeros((2, 1), dtype=np.int64))


def test_nan_in_x_names_demo_and_step():
    x = torch.zeros(3, 5, 2)
    x[1, 3, 1] = float("nan")
    x[1, 4, 0] = float("inf")  # a later bad step of the same demo is not the one reported
    x[2, 1, 0] = float("inf")
    with pytest.raises(NonFiniteError) as info:
        DemoSet(x)
    msg = str(info.value)
    assert "demo 1" in msg and "time step 3" in msg and "nan" in msg
    assert "time step 4" not in msg and "[1, 2]" in msg


def test_nan_in_x_message_includes_demo_name():
    x = torch.zeros(2, 3, 1)
    x[1, 2, 0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"demo 1 \('right'\).*time step 2"):
        DemoSet(x, names=["left", "right"])


def test_nan_in_y_names_demo_and_field():
    y = torch.zeros(2, 3)
    y[0, 2] = float("nan")
    with pytest.raises(NonFiniteError, match=r"y must be finite.*demo 0.*column 2.*'b'"):
        DemoSet(torch.zeros(2, 3, 1), y, y_fields=(("a", 1), ("b", 2)))


@pytest.mark.parametrize("dt", [-0.1, 0.0, float("nan"), float("inf"), True, "0.1"])
def test_bad_dt(dt):
    with pytest.raises(DemoValidationError, match="dt must be"):
        DemoSet(torch.zeros(1, 2, 1), dt=dt)


def test_dt_accepts_numpy_scalar():
    assert DemoSet(torch.zeros(1, 2, 1), dt=np.float32(0.5)).dt == 0.5


def test_duplicate_names():
    with pytest.raises(DemoValidationError, match=r"names must be unique.*\['a'\]"):
        DemoSet(torch.zeros(3, 2, 1), names=["a", "b", "a"])


@pytest.mark.parametrize("names", [["a"], "ab", ["a", ""], ["a", 3], ["a", "b\x00"]])
def test_bad_names(names):
    with pytest.raises(DemoValidationError, match="names"):
        DemoSet(torch.zeros(2, 2, 1), names=names)


def test_y_fields_sum_mismatch():
    with pytest.raises(DemoValidationError, match="sum to p = y.shape\\[1\\] = 3, got 4"):
        DemoSet(torch.zeros(2, 2, 1), torch.zeros(2, 3), y_fields=(("a", 2), ("b", 2)))


@pytest.mark.parametrize(
    "fields",
    [(("a", 1), ("a", 2)), (("a", 0), ("b", 3)), (("a", 1.5), ("b", 1.5)), (("a",),), "ab"],
)
def test_bad_y_fields(fields):
    with pytest.raises(DemoValidationError, match="y_fields"):
        DemoSet(torch.zeros(2, 2, 1), torch.zeros(2, 3), y_fields=fields)


def test_y_fields_accepts_mapping():
    ds = DemoSet(torch.zeros(2, 2, 1), torch.zeros(2, 3), y_fields={"a": 1, "b": 2})
    assert ds.y_fields == (("a", 1), ("b", 2))


def test_x_names_length():
    with pytest.raises(DemoValidationError, match="x_names must hold one name per state"):
        DemoSet(torch.zeros(2, 2, 3), x_names=("a", "b"))


def test_errors_share_base_classes():
    with pytest.raises(IKKTError):
        DemoSet(torch.zeros(2, 2, 3), x_names=("a", "b"))
    with pytest.raises(ValueError):
        DemoSet(np.zeros((2, 3, 1), dtype=np.int64))


# ------------------------------------------------------------------------------ selection


def test_int_index_keeps_batch_dim():
    ds = make_set()
    one = ds[2]
    assert one.x.shape == (1, T1, N) and one.y.shape == (1, P)
    assert one.names == ("c",)
    assert torch.equal(one.x[0], ds.x[2])
    assert ds[-1].names == ("d",)
    assert one.dt == ds.dt and one.y_fields == ds.y_fields and one.x_names == ds.x_names


@pytest.mark.parametrize(
    "idx, expected",
    [
        (slice(1, 3), ("b", "c")),
        (slice(None, None, -2), ("d", "b")),
        ([3, 0], ("d", "a")),
        ([True, False, False, True], ("a", "d")),
        (torch.tensor([2, -4]), ("c", "a")),
        (torch.tensor([False, True, True, False]), ("b", "c")),
        (np.array([1]), ("b",)),
    ],
)
def test_subset_indexing(idx, expected):
    ds = make_set()
    sub = ds[idx]
    assert sub.names == expected
    pos = [ds.names.index(nm) for nm in expected]
    assert torch.equal(sub.x, ds.x[pos]) and torch.equal(sub.y, ds.y[pos])


def test_index_errors():
    ds = make_set()
    with pytest.raises(IndexError):
        ds[4]
    with pytest.raises(IndexError):
        ds[[0, 7]]
    with pytest.raises(IndexError):
        ds[[True, False]]
    with pytest.raises(ShapeError, match="at least one demonstration"):
        ds[2:2]
    with pytest.raises(DemoValidationError, match="unique"):
        ds[[0, 0]]
    assert DemoSet(torch.zeros(2, 2, 1))[[0, 0]].D == 2


def test_iteration_yields_single_demos():
    ds = make_set()
    assert [s.names for s in ds] == [("a",), ("b",), ("c",), ("d",)]


def test_y_field():
    ds = make_set()
    assert torch.equal(ds.y_field("goal"), ds.y[:, :2])
    assert torch.equal(ds.y_field("obstacle"), ds.y[:, 2:5])
    with pytest.raises(DemoValidationError, match=r"'nope'.*\['goal', 'obstacle'\]"):
        ds.y_field("nope")


def test_to_dtype():
    ds = make_set()
    f32 = ds.to(dtype=torch.float32)
    assert f32.dtype == torch.float32 and f32.y.dtype == torch.float32
    assert f32.names == ds.names and f32.dt == ds.dt
    assert ds.to().dtype == torch.float64
    with pytest.raises(ShapeError):
        ds.to(dtype=torch.int64)


# ------------------------------------------------------------------------------ noise, concat


def test_with_noise_keeps_x0_and_is_reproducible():
    ds = make_set()
    a = ds.with_noise(0.1, generator=torch.Generator().manual_seed(7))
    b = ds.with_noise(0.1, generator=torch.Generator().manual_seed(7))
    c = ds.with_noise(0.1, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a.x[:, 0], ds.x[:, 0])
    assert not torch.equal(a.x[:, 1:], ds.x[:, 1:])
    assert (a.x[:, 1:] != ds.x[:, 1:]).all()
    assert torch.equal(a.x, b.x)
    assert not torch.equal(a.x, c.x)
    assert torch.equal(a.y, ds.y) and a.names == ds.names
    assert torch.equal(ds.with_noise(0.0).x, ds.x)


def test_with_noise_per_dimension_and_bad_sigma():
    ds = make_set()
    noisy = ds.with_noise([0.0, 1.0, 0.0], generator=torch.Generator().manual_seed(0))
    assert torch.equal(noisy.x[..., 0], ds.x[..., 0])
    assert not torch.equal(noisy.x[:, 1:, 1], ds.x[:, 1:, 1])
    for bad in (-1.0, float("nan"), [1.0, 2.0]):
        with pytest.raises(DemoValidationError, match="sigma"):
            ds.with_noise(bad)


def test_concat_and_concatenate():
    ds = make_set()
    joined = ds[:2].concat(ds[2:])
    assert_same_set(joined, ds)
    assert_same_set(DemoSet.concatenate([ds[0], ds[1:3], ds[3]]), ds)
    unnamed = DemoSet(torch.zeros(2, 2, 1))
    assert DemoSet.concatenate([unnamed, unnamed]).D == 4


def test_concat_rejects_mismatches():
    ds = make_set()
    with pytest.raises(DemoValidationError, match="dtype"):
        ds.concat(ds.to(dtype=torch.float32))
    with pytest.raises(DemoValidationError, match="dt"):
        ds[:2].concat(make_set(dt=0.1)[2:])
    with pytest.raises(DemoValidationError, match="named and unnamed"):
        ds[:2].concat(make_set(names=None)[2:])
    with pytest.raises(DemoValidationError, match="unique"):
        ds.concat(ds)
    with pytest.raises(DemoValidationError, match="horizon"):
        DemoSet(torch.zeros(1, 2, 1)).concat(DemoSet(torch.zeros(1, 3, 1)))
    with pytest.raises(DemoValidationError, match="at least one"):
        DemoSet.concatenate([])


# ------------------------------------------------------------------------------ persistence


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_round_trip_exact(tmp_path, dtype):
    ds = make_set(dtype=dtype)
    path = tmp_path / "demos.npz"
    ds.save(path)
    back = DemoSet.load(path)
    assert_same_set(back, ds)
    assert back.dtype == dtype


def test_round_trip_dt_none_and_no_metadata(tmp_path):
    ds = DemoSet(torch.randn(2, 3, 1))
    path = str(tmp_path / "plain.npz")
    ds.save(path)
    back = DemoSet.load(path)
    assert back.dt is None and back.names is None and back.x_names is None
    assert back.y_fields == () and back.p == 0
    assert_same_set(back, ds)


def test_save_uses_exact_path(tmp_path):
    ds = make_set()
    for name in ("a.npz", "noext", "b.demos"):
        ds.save(tmp_path / name)
    assert sorted(os.listdir(tmp_path)) == ["a.npz", "b.demos", "noext"]
    assert_same_set(DemoSet.load(tmp_path / "noext"), ds)


def test_save_missing_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_set().save(tmp_path / "nope" / "a.npz")


def test_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "a.npz"
    old = make_set()
    old.save(path)
    before = path.read_bytes()

    def failing_savez(file, **arrays):
        file.write(b"PK\x03\x04 partial garbage")
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(RuntimeError, match="disk full"):
        make_set(dt=0.5).save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["a.npz"]  # the temp file is cleaned up
    assert_same_set(DemoSet.load(path), old)


def test_load_missing_file(tmp_path):
    path = tmp_path / "missing.npz"
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        DemoSet.load(path)


def test_load_wrong_schema_string(tmp_path):
    arrays = base_npz_arrays()
    arrays["schema"] = np.array("something.else")
    write_npz(tmp_path / "f.npz", arrays)
    with pytest.raises(SchemaError, match=r"'schema'.*'torchikkt.demos'"):
        DemoSet.load(tmp_path / "f.npz")


def test_load_newer_version(tmp_path):
    arrays = base_npz_arrays()
    arrays["version"] = np.array(2, dtype=np.int64)
    write_npz(tmp_path / "f.npz", arrays)
    with pytest.raises(SchemaError, match=r"'version' is 2.*upgrade"):
        DemoSet.load(tmp_path / "f.npz")


@pytest.mark.parametrize("key", ["schema", "version", "x", "y", "dt", "names", "x_names"])
def test_load_missing_key(tmp_path, key):
    arrays = base_npz_arrays()
    del arrays[key]
    write_npz(tmp_path / "f.npz", arrays)
    with pytest.raises(SchemaError, match=f"lacks key '{key}'"):
        DemoSet.load(tmp_path / "f.npz")


def test_load_base_arrays_and_ignores_unknown_keys(tmp_path):
    arrays = base_npz_arrays()
    arrays["extra"] = np.arange(3)
    write_npz(tmp_path / "f.npz", arrays)
    ds = DemoSet.load(tmp_path / "f.npz")
    assert (ds.D, ds.T, ds.n, ds.p, ds.dt) == (2, 2, 1, 0, None)


@pytest.mark.parametrize(
    "content", [b"hello, this is not an npz file\n", b"", b"PK\x03\x04truncated"]
)
def test_load_non_npz_file(tmp_path, content):
    path = tmp_path / "f.npz"
    path.write_bytes(content)
    with pytest.raises(SchemaError):
        DemoSet.load(path)


def test_load_single_npy_array(tmp_path):
    path = tmp_path / "f.npy"
    np.save(path, np.zeros((2, 3, 1)))
    with pytest.raises(SchemaError, match="single array"):
        DemoSet.load(path)


def test_load_object_array_is_schema_error(tmp_path):
    arrays = base_npz_arrays()
    arrays["names"] = np.array(["a", None], dtype=object)
    with open(tmp_path / "f.npz", "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(SchemaError, match="'names'"):
        DemoSet.load(tmp_path / "f.npz")


def test_load_invalid_content_raises_validation_error_with_path(tmp_path):
    arrays = base_npz_arrays()
    arrays["x"][1, 2, 0] = np.inf
    write_npz(tmp_path / "f.npz", arrays)
    with pytest.raises(NonFiniteError, match=r"f\.npz.*demo 1.*time step 2"):
        DemoSet.load(tmp_path / "f.npz")


name_text = st.text(min_size=1, max_size=6).filter(lambda s: "\x00" not in s)


@st.composite
def demo_sets(draw):
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    d = draw(st.integers(1, 4))
    t1 = draw(st.integers(2, 5))
    n = draw(st.integers(1, 3))
    p = draw(st.integers(0, 3))
    width = 32 if dtype is np.float32 else 64
    elems = st.floats(allow_nan=False, allow_infinity=False, width=width)
    x = draw(hnp.arrays(dtype, (d, t1, n), elements=elems))
    y = draw(hnp.arrays(dtype, (d, p), elements=elems))
    dt = draw(st.none() | st.floats(1e-6, 1e3))
    names = draw(st.none() | st.lists(name_text, min_size=d, max_size=d, unique=True))
    x_names = draw(st.none() | st.lists(name_text, min_size=n, max_size=n, unique=True))
    y_fields = ()
    if p > 0 and draw(st.booleans()):
        cut = draw(st.integers(1, p))
        y_fields = (("first", cut),) + ((("rest", p - cut),) if cut < p else ())
    return DemoSet(x, y, dt=dt, names=names, y_fields=y_fields, x_names=x_names)


@settings(max_examples=40, deadline=None)
@given(ds=demo_sets())
def test_round_trip_property(ds):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "demos.npz")
        ds.save(path)
        back = DemoSet.load(path)
    assert_same_set(back, ds)


# ------------------------------------------------------------------------------ data loading


def test_dataset_items():
    ds = make_set()
    data = DemoDataset(ds)
    assert len(data) == D
    item = data[2]
    assert item["x"].shape == (T1, N) and item["y"].shape == (P,)
    assert item["index"].dtype == torch.long and int(item["index"]) == 2
    assert int(data[-1]["index"]) == D - 1
    with pytest.raises(IndexError):
        data[D]
    with pytest.raises(DemoValidationError):
        DemoDataset(ds.x)  # type: ignore[arg-type]


def test_dataloader_with_collate_demos():
    ds = make_set()
    loader = DataLoader(DemoDataset(ds), batch_size=3, shuffle=False, collate_fn=collate_demos)
    batches = list(loader)
    assert [b["x"].shape for b in batches] == [(3, T1, N), (1, T1, N)]
    assert [b["y"].shape for b in batches] == [(3, P), (1, P)]
    assert batches[0]["index"].tolist() == [0, 1, 2]
    assert torch.equal(batches[0]["x"], ds.x[:3]) and torch.equal(batches[1]["y"], ds.y[3:])


def test_collate_demos_errors():
    with pytest.raises(DemoValidationError, match="empty"):
        collate_demos([])
    with pytest.raises(DemoValidationError, match="'index'"):
        collate_demos([{"x": torch.zeros(2, 1), "y": torch.zeros(0)}])

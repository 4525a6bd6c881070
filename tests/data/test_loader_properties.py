"""Property tests of the demo loaders (hypothesis): whatever a file holds -- any keys,
dtypes, shapes and values in an npz archive, any datasets and attributes in a robomimic
HDF5 file, any ``meta/info.json`` of a LeRobot folder, any samples -- a load gives a
:class:`~torchikkt.DemoSet` or a torchikkt error (an :class:`~torchikkt.IKKTError`), never
a raw exception of numpy, torch, h5py or pyarrow. The CSV reader's own fuzzing is in
test_loaders.py, byte flips of npz files in test_bad_inputs.py."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from torchikkt import DemoSet, IKKTError  # noqa: E402
from torchikkt.data import inspect_file, load_demos  # noqa: E402
from torchikkt.data.outliers import find_outliers, reject_outliers  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
POINT2D = ROOT / "data" / "point2d" / "demos.npz"
SETTINGS = settings(
    max_examples=50,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

DTYPES = st.sampled_from(
    [np.float64, np.float32, np.float16, np.int64, np.int8, np.bool_, np.complex128, "U3"]
)
SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)
ARRAYS = st.builds(lambda dt, sh: (dt, sh), DTYPES, SHAPES).flatmap(
    lambda ds: hnp.arrays(np.dtype(ds[0]), ds[1])
)
VALUES = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.sampled_from(
    [0.0, -0.0, 1e30, -1e30, 1e308, -1e308, 5e-324, 1e3, 1.0]
)


def loads_or_library_error(path, **options):
    """A load that gives a DemoSet or an IKKTError; anything else fails the test."""
    try:
        demos = load_demos(path, **options)
    except IKKTError:
        return None
    assert isinstance(demos, DemoSet)
    assert bool(torch.isfinite(demos.x).all()) and bool(torch.isfinite(demos.y).all())
    return demos


def point2d_arrays() -> dict[str, np.ndarray]:
    with np.load(POINT2D) as data:
        return {k: data[k] for k in data.files}


@SETTINGS
@given(
    replaced=st.dictionaries(
        st.sampled_from(
            ["schema", "version", "x", "y", "dt", "names", "y_field_names", "y_field_sizes"]
            + ["x_names", "extra"]
        ),
        ARRAYS,
        max_size=3,
    ),
    dropped=st.sets(st.sampled_from(["x", "y", "dt", "names", "x_names", "version"]), max_size=2),
)
def test_any_npz_content_loads_or_is_a_library_error(replaced, dropped):
    arrays = point2d_arrays()
    arrays.update(replaced)
    for key in dropped:
        arrays.pop(key, None)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "d.npz"
        np.savez(path, **arrays)
        loads_or_library_error(path)
        loads_or_library_error(path, T=7)
        inspect_file(path)


@SETTINGS
@given(
    shape=st.tuples(st.integers(1, 3), st.integers(2, 9), st.integers(1, 3)),
    values=st.lists(VALUES, min_size=81, max_size=81),
    dtype=st.sampled_from([np.float64, np.float32]),
)
def test_any_samples_load_or_are_a_library_error(shape, values, dtype):
    D, L, n = shape
    arrays = point2d_arrays()
    with np.errstate(over="ignore"):  # float32 of 1e308 is inf: refused as NonFinite
        arrays["x"] = np.asarray(values[: D * L * n], dtype=np.float64).reshape(shape).astype(dtype)
    arrays["y"] = np.zeros((D, 0), dtype=dtype)
    arrays["names"] = np.array([], dtype=np.str_)
    arrays["y_field_names"] = np.array([], dtype=np.str_)
    arrays["y_field_sizes"] = np.array([], dtype=np.int64)
    arrays["x_names"] = np.array([], dtype=np.str_)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "d.npz"
        np.savez(path, **arrays)
        demos = loads_or_library_error(path)
        if demos is not None:  # what the check accepts, the check of the set agrees with
            assert find_outliers(demos) == []
        loads_or_library_error(path, T=5, check_outliers=False)


@SETTINGS
@given(
    xs=st.lists(
        hnp.arrays(
            np.float64,
            st.tuples(st.integers(1, 12), st.just(2)),
            elements=VALUES,
        ),
        min_size=1,
        max_size=4,
    )
)
def test_the_outlier_check_takes_any_samples(xs):
    found = find_outliers(xs)  # demos of any lengths, NaN and inf included: no exception
    for o in found:
        assert 0 <= o.demo < len(xs) and 0 <= o.step < len(xs[o.demo]) and o.dim in (0, 1)
    try:
        reject_outliers(xs)
    except IKKTError:
        assert found


H5_DATA = st.one_of(
    ARRAYS,
    hnp.arrays(np.float64, st.tuples(st.integers(0, 6), st.integers(1, 3)), elements=VALUES),
)


@SETTINGS
@given(
    groups=st.dictionaries(
        st.sampled_from(["demo_0", "demo_1", "demo_10", "demo_x", "other"]),
        st.dictionaries(st.sampled_from(["obs/x", "t", "y", "obs"]), H5_DATA, max_size=3),
        max_size=3,
    ),
    attrs=st.dictionaries(
        st.sampled_from(["dt", "env_args", "torchikkt_schema", "torchikkt_version"]),
        st.one_of(st.floats(), st.integers(-3, 3), st.text(max_size=20)),
        max_size=2,
    ),
    keys=st.sampled_from([{}, {"y_key": "y"}, {"time_key": "t"}, {"T": 4}]),
)
def test_any_hdf5_content_loads_or_is_a_library_error(groups, attrs, keys):
    h5py = pytest.importorskip("h5py")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "d.h5"
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            for k, v in attrs.items():
                try:
                    data.attrs[k] = v
                except ValueError:  # h5py stores no NUL in a string
                    pass
            for name, datasets in groups.items():
                g = data.create_group(name)
                for key, arr in datasets.items():
                    if key == "obs" and "obs/x" in datasets:
                        continue
                    try:
                        g.create_dataset(key, data=arr)
                    except (TypeError, ValueError):  # a dtype h5py cannot store
                        pass
        loads_or_library_error(path, state_key="obs/x", **keys)
        inspect_file(path)


INFO_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-2, 1000),
    st.floats(),
    st.text(max_size=12),
    st.lists(st.integers(-1, 4), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(0, 3), max_size=2),
)


@pytest.fixture(scope="module")
def lerobot_folder(tmp_path_factory):
    pytest.importorskip("pyarrow")
    from torchikkt.data import write_lerobot

    root = tmp_path_factory.mktemp("lerobot") / "set"
    write_lerobot(DemoSet.load(POINT2D), root)
    return root


@SETTINGS
@given(
    edits=st.dictionaries(
        st.sampled_from(
            ["codebase_version", "fps", "features", "data_path", "total_episodes", "splits"]
            + ["robot_type", "chunks_size"]
        ),
        INFO_VALUES,
        min_size=1,
        max_size=3,
    ),
    feature_edit=st.one_of(
        st.none(),
        st.tuples(st.sampled_from(["dtype", "shape", "names"]), INFO_VALUES),
    ),
    options=st.sampled_from(
        [{}, {"T": 5}, {"episodes": "0:2"}, {"episodes": [0, 2]}, {"scene_keys": []}]
    ),
)
def test_any_lerobot_info_loads_or_is_a_library_error(lerobot_folder, edits, feature_edit, options):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "set"
        shutil.copytree(lerobot_folder, root)
        info_path = root / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info.update(edits)
        if feature_edit is not None and isinstance(info.get("features"), dict):
            feature = info["features"].get("observation.state")
            if isinstance(feature, dict):
                feature[feature_edit[0]] = feature_edit[1]
        info_path.write_text(json.dumps(info, allow_nan=True))
        loads_or_library_error(root, **options)
        inspect_file(root)


@SETTINGS
@given(
    values=st.lists(VALUES, min_size=6, max_size=6),
    where=st.tuples(st.integers(0, 2), st.integers(0, 20), st.integers(0, 1)),
)
def test_any_lerobot_samples_load_or_are_a_library_error(lerobot_folder, values, where):
    import pyarrow.parquet as pq

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "set"
        shutil.copytree(lerobot_folder, root)
        data = root / "data" / "chunk-000" / "file-000.parquet"
        table = pq.read_table(data)
        state = np.asarray(table.column("observation.state").to_pylist(), dtype=np.float64)
        rows = [21 * where[0] + (where[1] + k) % 21 for k in range(len(values))]
        for row, v in zip(rows, values):
            state[row, where[2]] = v
        import pyarrow as pa

        column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 2)
        i = table.schema.get_field_index("observation.state")
        table = table.set_column(i, table.schema.field(i), column)
        pq.write_table(table, data)
        demos = loads_or_library_error(root)
        if demos is not None and all(math.isfinite(v) for v in values):
            assert find_outliers(demos) == []

"""LeRobot dataset folders: read_lerobot / write_lerobot, inspection, the CLI and recipes.

``fixtures/lerobot_v30`` was written by lerobot 0.4.4's own writer (``LeRobotDataset.create``,
``add_frame``, ``save_episode``, ``finalize``), ``fixtures/lerobot_v21`` by lerobot 0.3.3's
(format v2.1: one parquet file per episode, ``meta/episodes.jsonl``), both by
``fixtures/make_lerobot_fixture.py``: three episodes of 5, 7 and 6 frames at 10 fps, state
``s_k = k / (L - 1) * (g0, g1, 0.25)`` with the goal ``g = (1 + e, -0.5 e)`` in
``observation.environment_state``, an image feature, and tasks alternating between two texts.
``fixtures/lerobot_v30_converted`` is the v2.1 one converted by lerobot 0.4.4's script.
"""

from __future__ import annotations

import inspect
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchikkt import DemoSet
from torchikkt.cli import main
from torchikkt.config import recipe_from_dict
from torchikkt.data import (
    detect_format,
    inspect_file,
    load_demos,
    read_lerobot,
    save_demos,
    write_lerobot,
)
from torchikkt.errors import (
    ConfigError,
    DemoValidationError,
    NonFiniteError,
    OutputPathError,
    SchemaError,
)

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

FIXTURE = Path(__file__).parent / "fixtures" / "lerobot_v30"
FIXTURE_V21 = Path(__file__).parent / "fixtures" / "lerobot_v21"
FIXTURE_CONVERTED = Path(__file__).parent / "fixtures" / "lerobot_v30_converted"
LENGTHS = (5, 7, 6)
ENV = "observation.environment_state"


def expected_state(e: int) -> np.ndarray:
    L = LENGTHS[e]
    goal = np.array([1.0 + e, -0.5 * e, 0.25], dtype=np.float32)
    return np.stack([(k / (L - 1)) * goal for k in range(L)]).astype(np.float32)


@pytest.fixture
def v30(tmp_path) -> Path:
    """A writable copy of the lerobot-written fixture."""
    return Path(shutil.copytree(FIXTURE, tmp_path / "v30"))


def demo_set(dtype=torch.float64, D=4, T=9, n=3, p=5, **kw) -> DemoSet:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(D, T + 1, n, generator=g, dtype=torch.float64).to(dtype)
    y = torch.randn(D, p, generator=g, dtype=torch.float64).to(dtype)
    return DemoSet(x, y if p else None, **kw)  # type: ignore[arg-type]


def same(a: DemoSet, b: DemoSet) -> None:
    assert a.x.dtype == b.x.dtype and torch.equal(a.x, b.x) and torch.equal(a.y, b.y)
    assert (a.dt, a.names, a.x_names, a.y_fields) == (b.dt, b.names, b.x_names, b.y_fields)


# --------------------------------------------------------------------------------------------
# datasets written by lerobot's own writer
# --------------------------------------------------------------------------------------------


def test_reads_lerobot_written_v30_episodes_as_demos():
    demos = read_lerobot(FIXTURE, episodes=[0])
    assert demos.names == ("episode_000000",)
    assert demos.dt == pytest.approx(0.1) and demos.x.dtype == torch.float32
    assert demos.x_names == ("x", "y", "z") and demos.p == 0
    np.testing.assert_array_equal(demos.x[0].numpy(), expected_state(0))


def test_ragged_episodes_need_a_horizon_and_resample_to_it():
    with pytest.raises(DemoValidationError, match=r"different lengths \(5 \.\. 7.*T="):
        read_lerobot(FIXTURE)
    demos = read_lerobot(FIXTURE, scene_keys=[ENV, "observation.state@last"], T=6)
    assert demos.x.shape == (3, 7, 3) and demos.dtype == torch.float64
    # normalized time: every episode keeps its start and end, the states are linear in k
    for e in range(3):
        goal = np.array([1.0 + e, -0.5 * e, 0.25])
        want = np.linspace(0, 1, 7)[:, None] * goal
        np.testing.assert_allclose(demos.x[e].numpy(), want, atol=1e-6)
        np.testing.assert_allclose(demos.y[e].numpy(), [*goal[:2], *goal], atol=1e-6)
    assert demos.y_fields == ((ENV, 2), ("observation.state@last", 3))
    # dt: the mean episode duration (0.4, 0.6, 0.5 s) over T
    assert demos.dt == pytest.approx(0.5 / 6)
    same_length = read_lerobot(FIXTURE, episodes=[1], T=6)
    np.testing.assert_array_equal(same_length.x[0].numpy(), expected_state(1))
    assert same_length.dt == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("episodes", "want"),
    [([2, 0], [2, 0]), ("1:3", [1, 2]), ("1:", [1, 2]), ("train", [0, 1, 2])],
)
def test_episode_filters(episodes, want):
    demos = read_lerobot(FIXTURE, episodes=episodes, T=4)
    assert demos.names == tuple(f"episode_{e:06d}" for e in want)


@pytest.mark.parametrize(
    ("episodes", "match"),
    [
        ([5], r"no episode 5 \(it has 3: 0\.\.2\)"),
        ([0, 0], "twice"),
        ("7:9", "selects none"),
        ("valid", "split name"),
        (1, "list of episode indices"),
    ],
)
def test_bad_episode_filters_name_what_exists(episodes, match):
    with pytest.raises(ConfigError, match=match):
        read_lerobot(FIXTURE, episodes=episodes, T=4)


def test_camera_features_are_skipped_with_a_note_and_refused_as_state():
    report = inspect_file(FIXTURE)
    assert report.ok and report.file_format == "lerobot"
    assert any(
        "camera features are not read" in n and "observation.images.cam" in n for n in report.notes
    )
    with pytest.raises(SchemaError, match="'observation.images.cam' is an image feature"):
        read_lerobot(FIXTURE, state_key="observation.images.cam", T=4)


def test_missing_feature_lists_the_float_features():
    with pytest.raises(SchemaError, match=r"no feature 'observation\.velocity'.*action \[3\]"):
        read_lerobot(FIXTURE, state_key="observation.velocity", T=4)
    with pytest.raises(SchemaError, match="dtype int64"):
        read_lerobot(FIXTURE, scene_keys="task_index", T=4)


def test_several_state_keys_are_concatenated():
    demos = read_lerobot(FIXTURE, state_key=["observation.state", "action"], episodes=[1])
    assert demos.n == 6
    assert demos.x_names[:1] == ("observation.state.x",) and demos.x_names[3] == "action.x"
    np.testing.assert_allclose(demos.x[0, :, 3:].numpy(), expected_state(1) + 0.01, atol=1e-6)


def test_const_scene_feature_must_not_vary():
    demos = read_lerobot(FIXTURE, scene_keys=f"{ENV}@const", T=4)
    assert demos.y_fields == ((ENV, 2),)
    with pytest.raises(DemoValidationError, match="must be constant.*@first or .*@last"):
        read_lerobot(FIXTURE, scene_keys="observation.state@const", T=4)
    with pytest.raises(ConfigError, match="after '@'"):
        read_lerobot(FIXTURE, scene_keys=f"{ENV}@middle", T=4)


@pytest.mark.parametrize("other", [FIXTURE_V21, FIXTURE_CONVERTED], ids=["v2.1", "converted"])
def test_every_lerobot_written_fixture_gives_the_same_demos(other):
    a = read_lerobot(other, scene_keys=ENV, T=5)
    same(a, read_lerobot(FIXTURE, scene_keys=ENV, T=5))
    assert a.x_names == ("x", "y", "z")
    b = read_lerobot(other, episodes=[2])
    np.testing.assert_array_equal(b.x[0].numpy(), expected_state(2))
    assert b.dt == pytest.approx(0.1)


def test_v21_written_by_lerobot_03_reads_the_same_demos(tmp_path):
    v21 = Path(shutil.copytree(FIXTURE_V21, tmp_path / "v21"))
    a = read_lerobot(v21, scene_keys=ENV, T=5)
    b = read_lerobot(FIXTURE, scene_keys=ENV, T=5)
    same(a, b)
    assert inspect_file(v21).details[0][1].startswith("v2.1")
    (v21 / "data" / "chunk-000" / "episode_000001.parquet").unlink()
    with pytest.raises(SchemaError, match=r"episode 1: no data file data/chunk-000/episode_0+1"):
        read_lerobot(v21, T=5)
    (v21 / "meta" / "episodes.jsonl").unlink()
    with pytest.raises(SchemaError, match=r"no meta/episodes\.jsonl"):
        read_lerobot(v21, T=5)


# --------------------------------------------------------------------------------------------
# broken datasets: the library's errors, naming the file / field and the fix
# --------------------------------------------------------------------------------------------


def edit_info(root: Path, **changes) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    info.update(changes)
    path.write_text(json.dumps(info))


def rewrite_frames(root: Path, change) -> Path:
    path = next((root / "data").glob("*/*.parquet"))
    pq.write_table(change(pq.read_table(path)), path)
    return path


def test_missing_meta(v30):
    (v30 / "meta" / "info.json").unlink()
    assert detect_format(v30) == "lerobot"  # parquet files and no CSV: a dataset without meta
    with pytest.raises(SchemaError, match=r"no meta/info\.json.*root folder"):
        read_lerobot(v30)
    shutil.rmtree(v30 / "meta")
    with pytest.raises(SchemaError, match=r"no meta/info\.json"):
        load_demos(v30)


def test_missing_episode_table(v30):
    shutil.rmtree(v30 / "meta" / "episodes")
    with pytest.raises(SchemaError, match=r"no meta/episodes/chunk-\*/file-\*\.parquet"):
        read_lerobot(v30, T=4)


@pytest.mark.parametrize(
    ("version", "match"),
    [
        ("v1.6", "too old.*convert"),
        ("v4.0", "newer than this torchikkt reads.*upgrade"),
        ("3.0-beta", None),
        ("latest", "expected a LeRobot version"),
        (None, "expected a LeRobot version"),
    ],
)
def test_versions(v30, version, match):
    edit_info(v30, codebase_version=version)
    if match is None:
        assert read_lerobot(v30, T=4).D == 3
        return
    with pytest.raises(SchemaError, match=match):
        read_lerobot(v30, T=4)


def test_newer_minor_version_is_read_with_a_note(v30):
    edit_info(v30, codebase_version="v3.1")
    assert read_lerobot(v30, T=4).D == 3
    assert any("v3.1 is newer than v3.0" in n for n in inspect_file(v30).notes)


@pytest.mark.parametrize("fps", [0, -5, "ten", None])
def test_bad_fps(v30, fps):
    edit_info(v30, fps=fps)
    with pytest.raises(SchemaError, match="fps must be a positive number"):
        read_lerobot(v30, T=4)


def test_missing_column_names_file_and_column(v30):
    path = rewrite_frames(v30, lambda t: t.drop_columns(["observation.state"]))
    with pytest.raises(SchemaError, match=rf"{path.name}: no column\(s\) \['observation\.state'\]"):
        read_lerobot(v30, T=4)
    report = inspect_file(v30)
    assert not report.ok and "observation.state" in report.problems[0]


def test_nan_names_file_episode_frame_and_the_fix(v30):
    def poison(table):
        rows = table.column("observation.state").to_pylist()
        rows[8][1] = float("nan")  # episode 1, frame 3
        return table.set_column(
            0, "observation.state", pa.array(rows, type=table.schema.field(0).type)
        )

    rewrite_frames(v30, poison)
    with pytest.raises(
        NonFiniteError,
        match=r"episode 1: observation\.state\[1\] is nan at frame_index 3.*"
        r"episodes=",
    ):
        read_lerobot(v30, T=4)
    assert read_lerobot(v30, episodes=[0, 2], T=4).D == 2
    assert "nan" in inspect_file(v30).problems[0]


def test_frames_that_disagree_with_the_episode_table(v30):
    rewrite_frames(v30, lambda t: t.slice(0, 17))  # the last frame of episode 2 is gone
    with pytest.raises(DemoValidationError, match=r"episode 2: has 5 frames, but .* says 6"):
        read_lerobot(v30, T=4)
    assert read_lerobot(v30, episodes=[0, 1], T=4).D == 2


def test_ragged_list_column(v30):
    def ragged(table):
        rows = table.column(ENV).to_pylist()
        rows[2] = rows[2] + [0.0]
        return table.set_column(2, ENV, pa.array(rows, type=pa.list_(pa.float32())))

    rewrite_frames(v30, ragged)
    with pytest.raises(SchemaError, match=r"column 'observation\.environment_state' has 3 values"):
        read_lerobot(v30, scene_keys=ENV, T=4)


def test_dropped_frames_keep_their_timestamps(v30):
    def drop(table):
        keep = [i for i in range(18) if i != 2]  # episode 0 loses frame 2
        table = table.take(keep)
        return table

    rewrite_frames(v30, drop)
    path = next((v30 / "meta" / "episodes").glob("*/*.parquet"))
    meta = pq.read_table(path)
    meta = meta.set_column(
        meta.schema.get_field_index("length"), "length", pa.array([4, 7, 6], pa.int64())
    )
    pq.write_table(meta, path)
    report = inspect_file(v30)
    assert any("timestamps off frame_index / fps" in n for n in report.notes)
    demos = read_lerobot(v30, episodes=[0], T=4)
    # resampled on the real time axis: the sample at s = 0.5 is the state at t = 0.2 s
    np.testing.assert_allclose(demos.x[0].numpy(), expected_state(0), atol=1e-6)
    with pytest.raises(DemoValidationError, match="not uniformly spaced"):
        read_lerobot(v30, episodes=[0], T=None)


# --------------------------------------------------------------------------------------------
# the writer
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_round_trip_is_exact(tmp_path, dtype):
    demos = demo_set(
        dtype,
        dt=0.1 / 3,
        names=["a", "b", "c", "d"],
        y_fields=[("goal", 2), ("obstacle", 3)],
        x_names=["q0", "q1", "q2"],
    )
    write_lerobot(demos, tmp_path / "ds", robot_type="arm", data_files_size_in_mb=0.001)
    assert len(list((tmp_path / "ds" / "data").glob("*/*.parquet"))) > 1  # several data files
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["fps"] == 30 and info["codebase_version"] == "v3.0"
    same(read_lerobot(tmp_path / "ds"), demos)
    same(read_lerobot(tmp_path / "ds", T=demos.T), demos.to(torch.float64))
    same(load_demos(tmp_path / "ds"), demos)


def test_round_trip_without_names_or_scene(tmp_path):
    demos = demo_set(p=0, dt=0.25)
    save_demos(demos, tmp_path / "ds", format="lerobot", action=False)
    back = read_lerobot(tmp_path / "ds")
    assert torch.equal(back.x, demos.x) and back.p == 0 and back.dt == 0.25
    assert back.names == tuple(f"episode_{d:06d}" for d in range(4))
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["fps"] == 4 and "action" not in info["features"]


def test_one_wide_features_are_plain_columns(tmp_path):
    demos = demo_set(n=1, p=1, dt=0.5, y_fields=[("goal", 1)], names=list("abcd"))
    write_lerobot(demos, tmp_path / "ds")
    schema = pq.read_schema(next((tmp_path / "ds" / "data").glob("*/*.parquet")))
    assert schema.field("observation.state").type == pa.float64()
    assert schema.field(ENV).type == pa.float64()
    same(read_lerobot(tmp_path / "ds"), demos)


def test_written_action_is_the_next_state(tmp_path):
    demos = demo_set(dt=0.1)
    write_lerobot(demos, tmp_path / "ds")
    action = read_lerobot(tmp_path / "ds", state_key="action")
    assert torch.equal(action.x[:, :-1], demos.x[:, 1:])
    assert torch.equal(action.x[:, -1], demos.x[:, -1])


def test_written_layout_is_lerobots(tmp_path):
    """Same files, info keys, episode-table columns, arrow types and stats as lerobot's."""
    demos = DemoSet(
        torch.from_numpy(np.stack([expected_state(0)] * 2)),
        torch.ones(2, 2, dtype=torch.float32),
        dt=0.1,
        x_names=["x", "y", "z"],
    )
    out = write_lerobot(demos, tmp_path / "ds", robot_type="point")

    def files(root):
        return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())

    assert files(out) == files(FIXTURE)
    ours = json.loads((out / "meta" / "info.json").read_text())
    theirs = json.loads((FIXTURE / "meta" / "info.json").read_text())
    assert list(ours) == list(theirs)
    assert {k: ours[k] for k in ("fps", "data_path", "chunks_size", "robot_type")} == {
        k: theirs[k] for k in ("fps", "data_path", "chunks_size", "robot_type")
    }
    del theirs["features"]["observation.images.cam"]
    assert ours["features"] == theirs["features"]
    ep_ours = pq.read_schema(next((out / "meta" / "episodes").glob("*/*.parquet")))
    ep_theirs = pq.read_schema(next((FIXTURE / "meta" / "episodes").glob("*/*.parquet")))
    cam = "observation.images.cam"
    assert [n for n in ep_ours.names] == [n for n in ep_theirs.names if cam not in n]
    for name in ep_ours.names:
        assert ep_ours.field(name).type == ep_theirs.field(name).type, name
    d_ours = pq.read_schema(next((out / "data").glob("*/*.parquet")))
    d_theirs = pq.read_schema(next((FIXTURE / "data").glob("*/*.parquet")))
    assert d_ours.names == [n for n in d_theirs.names if n != cam]
    for name in d_ours.names:
        assert d_ours.field(name).type == d_theirs.field(name).type, name
    assert pq.ParquetFile(next((out / "data").glob("*/*.parquet"))).num_row_groups == 2
    stats = json.loads((out / "meta" / "stats.json").read_text())
    s = stats["observation.state"]
    assert set(s) == set(json.loads((FIXTURE / "meta" / "stats.json").read_text())["action"])
    np.testing.assert_allclose(s["max"], expected_state(0)[-1], rtol=1e-6)
    assert s["count"] == [10]
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.column("task").to_pylist() == ["torchikkt motion"]
    assert b"pandas" in tasks.schema.metadata  # pandas reads the task text as the index


def test_writer_refuses_to_clobber(tmp_path):
    demos = demo_set(dt=0.1)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(OutputPathError, match="not empty; pass overwrite=True"):
        write_lerobot(demos, tmp_path / "busy")
    with pytest.raises(OutputPathError, match="holds no LeRobot dataset"):
        write_lerobot(demos, tmp_path / "busy", overwrite=True)
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"
    write_lerobot(demos, tmp_path / "ds")
    write_lerobot(demos[:2], tmp_path / "ds", overwrite=True)
    assert read_lerobot(tmp_path / "ds").D == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy", "ds"]  # no temporaries left
    with pytest.raises(ConfigError, match="pass fps="):
        write_lerobot(demo_set(), tmp_path / "nodt")
    with pytest.raises(ConfigError, match="fps must be a positive number"):
        write_lerobot(demos, tmp_path / "x", fps=0)
    with pytest.raises(ConfigError, match="must be distinct"):
        write_lerobot(demos, tmp_path / "x", state_key="action")
    write_lerobot(demo_set(), tmp_path / "fps", fps=15)
    assert read_lerobot(tmp_path / "fps").dt == pytest.approx(1 / 15)


# --------------------------------------------------------------------------------------------
# inspection, the CLI, recipes
# --------------------------------------------------------------------------------------------


def test_inspect_reports_what_the_dataset_holds():
    report = inspect_file(FIXTURE, scene_keys=[ENV])
    text = report.format()
    assert report.ok and report.lengths == LENGTHS and report.dt == pytest.approx(0.1)
    assert report.y_fields == ((ENV, 2),) and report.x_names == ("x", "y", "z")
    for part in (
        "format      lerobot",
        "v3.0, robot_type point",
        "fps         10",
        "3 selected, 18 frames, 2 task(s)",
        "load with T=...",
    ):
        assert part in text


def test_cli_data_inspect(capsys, v30):
    assert main(["data", "inspect", str(FIXTURE), "--episodes", "0,2", "--scene-key", ENV]) in (
        0,
        None,
    )
    out = capsys.readouterr().out
    assert "demos       2 (episode_000000, episode_000002)" in out
    edit_info(v30, codebase_version="v1.6")
    with pytest.raises(SystemExit) as exc:
        main(["data", "inspect", str(v30)])
    assert exc.value.code == 2
    assert "too old" in capsys.readouterr().out


def test_recipe_demos_mapping_reads_a_lerobot_folder(tmp_path):
    from torchikkt.pipeline import load_demos as recipe_demos

    shutil.copytree(FIXTURE, tmp_path / "data" / "ds")
    recipe = recipe_from_dict(
        {
            "problem": {"features": [{"type": "acceleration"}]},
            "demos": {"path": "data/ds", "T": 6, "scene_keys": [ENV], "episodes": "0:2"},
        },
        str(tmp_path / "r.yaml"),
    )
    demos = recipe_demos(recipe)
    assert demos.D == 2 and demos.T == 6 and demos.p == 2 and demos.dtype == torch.float64
    with pytest.raises(ConfigError, match="needs 'path'"):
        recipe_from_dict({"problem": {"features": []}, "demos": {"T": 6}})
    bad = recipe_from_dict(
        {"problem": {"features": []}, "demos": {"path": str(FIXTURE), "horizon": 6}}
    )
    with pytest.raises(ConfigError, match="does not take that option"):
        recipe_demos(bad)


# --------------------------------------------------------------------------------------------
# with the lerobot package (an optional test dependency: its torch pin may not fit)
# --------------------------------------------------------------------------------------------


def test_lerobot_reads_what_torchikkt_writes(tmp_path):
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    if lerobot_dataset.CODEBASE_VERSION != "v3.0":
        pytest.skip(f"this lerobot reads {lerobot_dataset.CODEBASE_VERSION}; torchikkt writes v3.0")
    demos = demo_set(torch.float32, p=1, dt=0.05, x_names=["a", "b", "c"])
    write_lerobot(demos, tmp_path / "ds")  # a one-wide scene: a plain column, as lerobot's
    ds = lerobot_dataset.LeRobotDataset("torchikkt/test", root=tmp_path / "ds")
    assert ds.num_episodes == 4 and ds.num_frames == 40 and ds.fps == 20
    item = ds[12]  # episode 1, frame 2
    np.testing.assert_array_equal(item["observation.state"].numpy(), demos.x[1, 2].numpy())
    np.testing.assert_array_equal(item[ENV].numpy(), demos.y[1].numpy())
    assert item["task"] == "torchikkt motion"


def test_torchikkt_reads_what_lerobot_writes(tmp_path):
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["u", "v"]},
        ENV: {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = lerobot_dataset.LeRobotDataset.create(
        "torchikkt/test", fps=25, features=features, root=tmp_path / "ds", use_videos=False
    )
    task_apart = "task" in inspect.signature(ds.add_frame).parameters  # lerobot < 0.4
    for e, L in enumerate((4, 6)):
        for k in range(L):
            frame = {
                "observation.state": np.array([k, e], dtype=np.float32),
                ENV: np.array([e + 0.5, -e], dtype=np.float32),
            }
            if task_apart:
                ds.add_frame(frame, task="push")
            else:
                ds.add_frame({**frame, "task": "push"})
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    demos = read_lerobot(tmp_path / "ds", scene_keys=ENV, episodes=[1])
    assert demos.dt == pytest.approx(0.04) and demos.x_names == ("u", "v")
    np.testing.assert_array_equal(demos.x[0, :, 0].numpy(), np.arange(6))
    assert demos.y.tolist() == [[1.5, -1.0]]


# --------------------------------------------------------------------------------------------
# torchikkt data convert: plans and demos to a LeRobot dataset (and back)
# --------------------------------------------------------------------------------------------


def test_cli_convert_plans_to_a_lerobot_dataset(tmp_path, capsys):
    from torchikkt.data import is_plan_file, read_plan

    g = np.random.default_rng(0)
    x, y = g.normal(size=(3, 11, 2)), g.normal(size=(3, 4))
    np.savez(tmp_path / "plan.npz", x=x, y=y, **{"lambda/contact": g.normal(size=(3, 11, 1))})
    assert is_plan_file(tmp_path / "plan.npz")
    out = tmp_path / "shared"
    args = ["data", "convert", str(tmp_path / "plan.npz"), str(out), "--to", "lerobot"]
    assert main([*args, "--fps", "20", "--task", "reach", "--robot-type", "point2d"]) in (0, None)
    assert "wrote 3 demos (T = 10, n = 2, p = 4)" in capsys.readouterr().out
    back = read_lerobot(out)
    np.testing.assert_array_equal(back.x.numpy(), x)
    np.testing.assert_array_equal(back.y.numpy(), y)
    assert back.names == ("plan_0", "plan_1", "plan_2") and back.dt == 0.05
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["robot_type"] == "point2d" and info["fps"] == 20
    assert pq.read_table(out / "meta" / "tasks.parquet").column("task").to_pylist() == ["reach"]
    assert main(args) == 2  # an existing dataset needs --force
    assert "pass --force" in capsys.readouterr().err
    assert main([*args, "--force"]) == 2  # plans record no time step
    assert "pass --fps" in capsys.readouterr().err
    assert main([*args, "--force", "--fps", "10"]) in (0, None)
    assert read_lerobot(out).dt == 0.1
    # a LeRobot dataset to the native npz, resampled on the way
    npz = tmp_path / "demos.npz"
    assert main(["data", "convert", str(FIXTURE), str(npz), "--T", "8", "--scene-key", ENV]) in (
        0,
        None,
    )
    demos = DemoSet.load(npz)
    assert demos.T == 8 and demos.y_fields == ((ENV, 2),) and not is_plan_file(npz)
    with pytest.raises(SchemaError, match="not plans"):
        np.savez(tmp_path / "bad.npz", x=x[0], y=y)
        read_plan(tmp_path / "bad.npz")

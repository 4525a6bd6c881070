"""No file the library reads runs code: checkpoints load with ``weights_only=True``, npz
without pickles, URDF without entity declarations, YAML with the safe loader (issue 23).

Every test plants a real payload (a pickle whose ``__reduce__`` writes a marker file, an
entity-expansion bomb, a ``!!python/object`` tag), shows it would fire, and proves it does
not."""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from torchikkt.errors import ConfigError, IKKTError, RobotModelError, SchemaError, UnsafeFileError
from torchikkt.io import load_torch_file


class Payload:
    """Unpickling this writes ``marker`` (what a malicious checkpoint would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def test_the_payload_is_real(tmp_path):
    marker = tmp_path / "marker"
    pickle.loads(pickle.dumps(Payload(marker)))  # the unsafe way runs it
    assert marker.read_text() == "pwned"


def _evil_checkpoint(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "marker"
    ckpt = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "hyper_parameters": Payload(marker)}, ckpt)
    assert not marker.exists()
    return ckpt, marker


def test_a_checkpoint_with_code_is_refused_unrun(tmp_path):
    ckpt, marker = _evil_checkpoint(tmp_path)
    with pytest.raises(UnsafeFileError, match="allow-list"):
        load_torch_file(ckpt)
    assert not marker.exists()


def test_load_trained_and_ckpt_path_refuse_a_checkpoint_with_code(tmp_path):
    from torchikkt.train import LinearCostModule
    from torchikkt.train.cli import check_checkpoint

    ckpt, marker = _evil_checkpoint(tmp_path)
    with pytest.raises(UnsafeFileError, match=str(ckpt.name)):
        LinearCostModule.load_trained(ckpt)
    with pytest.raises(UnsafeFileError):
        check_checkpoint(str(ckpt))
    assert not marker.exists()


def test_safe_checkpoints_still_load(tmp_path):
    path = tmp_path / "ok.ckpt"
    data = {"state_dict": {"w": torch.arange(3.0)}, "hyper_parameters": {"demos": Path("x.npz")}}
    torch.save(data, path)
    back = load_torch_file(path)
    assert torch.equal(back["state_dict"]["w"], data["state_dict"]["w"])
    assert back["hyper_parameters"]["demos"] == Path("x.npz")
    (tmp_path / "text.ckpt").write_text("not a checkpoint")
    with pytest.raises(SchemaError):
        load_torch_file(tmp_path / "text.ckpt")


def _evil_npz(tmp_path: Path, name: str, **arrays) -> tuple[Path, Path]:
    marker = tmp_path / "marker"
    path = tmp_path / name
    obj = np.empty(1, dtype=object)
    obj[0] = Payload(marker)
    np.savez(path, payload=obj, **arrays)
    return path, marker


def test_demo_and_cost_files_with_pickles_are_refused_unrun(tmp_path):
    from torchikkt.demos import DemoSet
    from torchikkt.pipeline import load_cost

    demos, marker = _evil_npz(tmp_path, "demos.npz", x=np.zeros((2, 3, 2)))
    with pytest.raises(IKKTError):
        DemoSet.load(demos)
    assert not marker.exists()
    cost, marker = _evil_npz(tmp_path, "cost.npz")
    from helpers import HORIZON, point_features

    from torchikkt.costs import SquaredFeatureCost

    with pytest.raises(SchemaError):
        load_cost(cost, SquaredFeatureCost(point_features(), HORIZON))
    assert not marker.exists()


BOMB = """<?xml version="1.0"?>
<!DOCTYPE robot [
  <!ENTITY a "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa">
  <!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
  <!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">
  <!ENTITY d "&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;">
  <!ENTITY e "&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;&d;">
  <!ENTITY f "&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;&e;">
  <!ENTITY g "&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;&f;">
]>
<robot name="&g;"><link name="base"/></robot>
"""

EXTERNAL = """<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY secret SYSTEM "file:///etc/passwd">]>
<robot name="r"><link name="&secret;"/></robot>
"""


@pytest.mark.parametrize("text", [BOMB, EXTERNAL], ids=["billion-laughs", "external-entity"])
def test_urdf_entity_declarations_are_refused(text, tmp_path):
    from torchikkt.robot import Robot

    start = time.process_time()
    with pytest.raises(RobotModelError, match="ENTITY"):
        Robot.from_string(text)
    path = tmp_path / "bomb.urdf"
    path.write_text(text)
    with pytest.raises(RobotModelError, match="ENTITY"):
        Robot(path)
    assert time.process_time() - start < 30  # a guard against a hang, not a timing test


def test_yaml_python_tags_are_refused_unrun(tmp_path, capsys):
    from torchikkt.cli import main
    from torchikkt.config import load_recipe

    marker = tmp_path / "marker"
    tag = f"!!python/object/apply:os.system ['touch {marker}']"
    exact = tmp_path / "exact.yaml"
    exact.write_text(f"name: evil\nhorizon: {tag}\n")
    with pytest.raises(ConfigError):
        load_recipe(exact)
    lightning = tmp_path / "lightning.yaml"
    lightning.write_text(f"model:\n  class_path: {tag}\ndata: {{}}\ntrainer: {{}}\n")
    for cfg in (exact, lightning):
        assert main(["fit", "--config", str(cfg), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert not marker.exists()


def test_every_loader_in_the_library_is_safe():
    # every torch.load goes through load_torch_file (weights_only=True), every np.load
    # refuses pickles, every YAML load is safe_load
    import re

    root = Path(__file__).resolve().parents[1] / "torchikkt"
    bad = []
    for path in root.rglob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if re.search(r"\btorch\.load\(", code) and "weights_only=True" not in code:
                bad.append(f"{path.name}:{n}: {line.strip()}")
            if re.search(r"\bnp\.load\(", code) and "allow_pickle=False" not in code:
                bad.append(f"{path.name}:{n}: {line.strip()}")
            if re.search(r"\byaml\.(load|full_load|unsafe_load)\(", code):
                bad.append(f"{path.name}:{n}: {line.strip()}")
            if "pickle.load" in code:
                bad.append(f"{path.name}:{n}: {line.strip()}")
    assert bad == []


# property-based: whatever bytes arrive, a loader gives a result or a library error
hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies


def _ckpt_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    torch.save({"state_dict": {"w": torch.arange(4.0)}, "epoch": 3}, buf)
    return buf.getvalue()


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(
    cut=st.integers(0, len(_ckpt_bytes())),
    flips=st.lists(
        st.tuples(st.integers(0, len(_ckpt_bytes()) - 1), st.integers(0, 255)), max_size=4
    ),
)
def test_fuzzed_checkpoints_load_or_raise_library_errors(tmp_path_factory, cut, flips):
    raw = bytearray(_ckpt_bytes()[:cut])
    for pos, byte in flips:
        if pos < len(raw):
            raw[pos] = byte
    path = tmp_path_factory.mktemp("ckpt") / "x.ckpt"
    path.write_bytes(bytes(raw))
    try:
        out = load_torch_file(path)
    except IKKTError:
        return
    assert isinstance(out, dict)


_XML = st.sampled_from(
    [
        "<robot",
        "</robot>",
        "<link name='a'/>",
        "<!DOCTYPE",
        "<!ENTITY x 'y'>",
        "&x;",
        "<joint",
        " name='j' type='revolute'>",
        "<parent link='a'/>",
        "<child link='b'/>",
        "</joint>",
        ">",
        "<link name='b'/>",
        "\x00",
        "é",
        "<?xml version='1.0'?>",
    ]
)


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(parts=st.lists(_XML, max_size=12))
def test_fuzzed_urdf_text_loads_or_raises_library_errors(parts):
    from torchikkt.robot import Robot

    try:
        Robot.from_string("".join(parts))
    except IKKTError:
        pass


@hypothesis.settings(max_examples=40, deadline=None, derandomize=True)
@hypothesis.given(
    dtype=st.sampled_from(
        [
            torch.float64,
            torch.float32,
            torch.float16,
            torch.bfloat16,
            torch.int64,
            torch.int32,
            torch.bool,
        ]
    ),
    batch=st.integers(0, 3),
    extra=st.integers(-1, 1),
)
def test_public_entry_points_take_any_dtype_and_batch_or_raise_library_errors(dtype, batch, extra):
    from helpers import HORIZON, STATE_DIM, point_features

    from torchikkt.costs import SquaredFeatureCost
    from torchikkt.kkt import KKTLoss
    from torchikkt.plan import plan
    from torchikkt.problem import Problem

    problem = Problem(HORIZON, STATE_DIM, point_features(), scene_dim=None)
    x = torch.ones(batch, HORIZON + 1 + extra, STATE_DIM).to(dtype)
    y = torch.zeros(batch, 4).to(dtype)
    cost = SquaredFeatureCost(point_features(), HORIZON)
    for call in (lambda: KKTLoss(problem, x, y)(cost), lambda: plan(cost, problem, x, y)):
        try:
            call()
        except IKKTError:
            pass

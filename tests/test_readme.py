"""The README's Python examples run as written (from the repository root)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(section: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    start = text.index(section)
    end = text.find("\n## ", start + len(section))
    body = text[start : end if end > 0 else None]
    return re.findall(r"```python\n(.*?)```", body, flags=re.S)


def test_python_api_examples_run(monkeypatch):
    blocks = _python_blocks("## Python API")
    assert len(blocks) >= 3
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    for code in blocks:
        exec(compile(code, "README.md", "exec"), scope)  # noqa: S102
    result = scope["result"]
    # The example's features, constraints and maps recover the hidden point2d weights.
    assert result.relevant_features == ["acceleration", "goal", "via"]
    via = result.feature_weights["via"]
    torch.testing.assert_close(via / via.sum(), torch.tensor([0.25, 0.5, 0.25], dtype=via.dtype))
    # Planning: new goals converge with non-negative inequality multipliers, and the demo
    # scenes give the demos back (they were planned with the weights the fit recovered).
    plans, again, demos = scope["plans"], scope["again"], scope["demos"]
    assert plans.all_converged and again.all_converged
    assert float(scope["lam_above"].min()) >= 0.0
    assert scope["contact_forces"].shape[:2] == (demos.x.shape[0], 3)
    assert float(plans.violation.max()) <= 1e-10 and float(plans.stationarity.max()) <= 1e-9
    assert float((plans.x - demos.x).abs().max()) > 0.1  # the new goals moved the plans
    torch.testing.assert_close(again.x, demos.x, rtol=0, atol=1e-7)
    # The drop-in loop made progress on its own cost module.
    initial = scope["loss_fn"](scope["MyCost"](2)).loss.detach()
    assert float(scope["out"].loss.detach()) < 0.5 * float(initial)
    assert os.path.exists(ROOT / "data" / "point2d" / "demos.npz")
    # The joint fit of weights and pendulum parameters recovers both.
    joint = scope["joint"]
    torch.testing.assert_close(joint.theta, torch.tensor([1.5, 2.0, 0.3]).to(joint.theta))
    assert joint.identifiability.identifiable and joint.objective <= 1e-20


def test_readme_links_to_files_that_exist():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?:data|recipes|tests|torchikkt)/[^)\s]+)\)", text)
    assert len(links) >= 7
    missing = [link for link in links if not (ROOT / link).exists()]
    assert not missing, missing


def test_robots_example_runs_and_recovers_the_hidden_weights(monkeypatch):
    blocks = _python_blocks("## Robots, objects and task-space features")
    assert len(blocks) == 1
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)  # noqa: S102
    result, demos, y = scope["result"], scope["demos"], scope["y"]
    per_step = torch.stack(
        [result.feature_weights[k][0] for k in ("acceleration", "velocity", "hover")]
    )
    want = torch.tensor([1.0, 0.1, 20.0], dtype=per_step.dtype)
    torch.testing.assert_close(per_step / per_step.sum(), want / want.sum(), rtol=0, atol=1e-9)
    assert result.feature_weights["acceleration"].numel() == scope["T"] - 1  # from_rest=False
    # the touch equality holds on the demos: the tool tip is at y[0:3] at T
    pose = scope["arm"].link_pose(demos.x[:, -1], "ee")
    tip = pose[:, :3, :3] @ torch.tensor(scope["tool"], dtype=pose.dtype) + pose[:, :3, 3]
    torch.testing.assert_close(tip, y[:, :3], rtol=0, atol=1e-9)

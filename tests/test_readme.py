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
    # The drop-in loop made progress on its own cost module.
    initial = scope["loss_fn"](scope["MyCost"](2)).loss.detach()
    assert float(scope["out"].loss.detach()) < 0.5 * float(initial)
    assert os.path.exists(ROOT / "data" / "point2d" / "demos.npz")

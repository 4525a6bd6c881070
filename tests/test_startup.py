"""The command line answers at once: its quick commands import no torch (the figures are
``torchikkt bench cli``; no timing here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import torchikkt

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "numpy", "scipy", "lightning", "matplotlib")


def loaded_after(code: str) -> list[str]:
    """The heavy packages in ``sys.modules`` after ``code`` ran in a fresh interpreter."""
    probe = (
        "import io, contextlib, json, sys\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        + "".join(f"    {line}\n" for line in code.splitlines())
        + f"print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_importing_the_cli_and_the_package_loads_no_torch():
    assert loaded_after("import torchikkt.cli") == []
    assert loaded_after("import torchikkt") == []


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["recipes", "list"], ["fit", "-h"]])
def test_quick_commands_load_no_torch(argv):
    code = f"from torchikkt.cli import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n    pass"
    assert loaded_after(code) == []


def test_lazy_package_keeps_the_public_names():
    # `from torchikkt import X` and attribute access load the name's module on first use
    assert loaded_after("from torchikkt import ConfigError") == []
    assert "torch" in loaded_after("from torchikkt import fit")
    for name in torchikkt.__all__:
        assert getattr(torchikkt, name) is not None
    assert set(torchikkt.__all__) <= set(dir(torchikkt))
    assert torchikkt.kkt.fit is torchikkt.fit  # a subpackage is an attribute without an import
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        torchikkt.nonesuch  # noqa: B018


def test_fit_time_leaves_out_torch_func_start_up():
    # A fresh process: the first torch.func transform imports torch._dynamo (seconds, once);
    # the fit's reported time leaves that out, the start-up is counted apart.
    code = (
        "import json, time\n"
        "from torchikkt._clock import startup_seconds\n"
        "from torchikkt.bench.fit import build_case\n"
        "from torchikkt.kkt import fit_linear\n"
        "problem, cost, x, y = build_case(3, 10, 3, 0)\n"
        "t = time.perf_counter()\n"
        "res = fit_linear(cost, problem, x, y)\n"
        "wall = time.perf_counter() - t\n"
        "print(json.dumps([wall, res.seconds, startup_seconds()]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    wall, seconds, startup = json.loads(done.stdout.strip().splitlines()[-1])
    assert startup > 0  # the equality term is a Function: torch.func, its start-up recorded
    assert 0 < seconds <= wall - startup + 1e-6


def test_own_seconds_subtracts_only_the_start_up_inside_the_interval(monkeypatch):
    from torchikkt import _clock

    monkeypatch.setattr(_clock, "_INTERVALS", [(10.0, 12.0), (20.0, 23.0)])
    assert _clock.startup_seconds() == 5.0
    assert _clock.startup_seconds(since=11.0) == 4.0  # half of the first, all of the second
    assert _clock.startup_seconds(since=30.0) == 0.0
    monkeypatch.setattr(_clock.time, "perf_counter", lambda: 25.0)
    assert _clock.own_seconds(11.0) == 25.0 - 11.0 - 4.0

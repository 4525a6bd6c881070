"""``torchikkt reproduce pdp-arm --quick``: weights and the arm's determined dynamics
combinations from exact demos, the row contract, and the arm model against its closed form."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from torchikkt.cli import main
from torchikkt.experiments import pdp_arm
from torchikkt.experiments.common import one_thread

F64 = torch.float64


def test_arm_dynamics_closed_form_and_scaling_symmetry():
    """M(q) q̈ + C(q, q̇) q̇ = u with uniform rods; (l, m) -> (s l, m / s²) changes nothing."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, dtype=F64, generator=gen)
    u = torch.randn(2, dtype=F64, generator=gen)
    theta = torch.tensor([0.9, 1.3, 1.1, 0.7], dtype=F64)
    l1, m1, l2, m2 = theta.tolist()
    ddq = pdp_arm.arm_dynamics(x, u, theta)[2:]
    q2, dq1, dq2 = x[1].item(), x[2].item(), x[3].item()
    # the textbook form (point masses at the rod centres plus I = m l² / 12)
    i1, i2, r1, r2 = m1 * l1**2 / 12, m2 * l2**2 / 12, l1 / 2, l2 / 2
    m11 = m1 * r1**2 + i1 + m2 * (l1**2 + r2**2 + 2 * l1 * r2 * math.cos(q2)) + i2
    m12 = m2 * (r2**2 + l1 * r2 * math.cos(q2)) + i2
    m22 = m2 * r2**2 + i2
    h = m2 * l1 * r2 * math.sin(q2)
    coriolis = np.array([-h * dq2**2 - 2 * h * dq1 * dq2, h * dq1**2])
    expected = np.linalg.solve([[m11, m12], [m12, m22]], u.numpy() - coriolis)
    np.testing.assert_allclose(ddq.numpy(), expected, rtol=1e-12)
    s = 1.7
    scaled = theta * torch.tensor([s, 1 / s**2, s, 1 / s**2], dtype=F64)
    torch.testing.assert_close(
        pdp_arm.arm_dynamics(x, u, scaled), pdp_arm.arm_dynamics(x, u, theta)
    )
    np.testing.assert_allclose(
        pdp_arm.determined_monomials(scaled.tolist()), pdp_arm.determined_monomials(theta.tolist())
    )


def test_reproduce_pdp_arm_quick(tmp_path, capsys):
    out = tmp_path / "rows.json"
    main(["reproduce", "pdp-arm", "--quick", "--json", str(out), "--output", str(tmp_path)])
    rows = json.loads(out.read_text())
    assert all(
        list(r) == ["method", "weight_rel_error", "dynamics_rel_error", "seconds"] for r in rows
    )
    given, joint, noisy = rows[0], rows[1], rows[2]
    assert given["weight_rel_error"] <= 1e-8 and given["dynamics_rel_error"] is None
    assert joint["weight_rel_error"] <= 1e-8 and joint["dynamics_rel_error"] <= 1e-8
    assert 1e-6 < noisy["weight_rel_error"] < 0.05 and 1e-6 < noisy["dynamics_rel_error"] < 0.05
    assert [r["method"] for r in rows[-2:]] == [
        "PDP (reported)",
        "PDP's inverse-KKT baseline (reported)",
    ]
    assert rows[-2]["weight_rel_error"] == [9e-4, 1.3e-2]
    details = json.loads((tmp_path / "pdp-arm-details.json").read_text())[0]
    assert details["replan_max_abs_error"] <= 1e-8
    np.testing.assert_allclose(list(details["determined_monomials"].values()), [1, 1, 1], rtol=1e-8)
    ident = details["identifiability"]
    assert ident["nullity"] == 1 and ident["determined_monomials"] == [
        "l1^2·m1",
        "l1·l2^-1",
        "l1^2·m2",
    ]
    text = capsys.readouterr().out
    assert "free: scaling l1 ∝ s, m1 ∝ s^-2, l2 ∝ s, m2 ∝ s^-2" in text
    assert (tmp_path / "pdp_arm.png").exists()


def test_shipped_recipe_learns_the_dynamics_and_plans_the_demos(tmp_path, capsys):
    import warnings

    import yaml

    from torchikkt.demos import DemoSet
    from torchikkt.kkt import UnidentifiableParametersWarning

    # the shipped recipe, planning two of its four scenes (the fit is the same)
    spec = yaml.safe_load(open("recipes/pdp_arm.yaml"))
    spec["demos"] = str(Path("data/pdp_arm/demos.npz").resolve())
    spec["scenes"] = {"x0": spec["scenes"]["x0"][:2], "y": [[], []]}
    recipe = tmp_path / "pdp_arm.yaml"
    recipe.write_text(yaml.safe_dump(spec))
    # one torch thread: the per-demo SVDs are small (two threads on a loaded 2-core
    # machine make each 10x slower)
    with warnings.catch_warnings(), one_thread():
        warnings.simplefilter("ignore", UnidentifiableParametersWarning)
        main(["fit", "--config", str(recipe), "--output", str(tmp_path)])
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["truth_rel_error"] <= 1e-8
    learned = report["constraint_parameters"]
    theta = [learned["theta"][k] for k in ("l1", "m1", "l2", "m2")]
    np.testing.assert_allclose(pdp_arm.determined_monomials(theta), [1, 1, 1], rtol=1e-8)
    assert learned["identifiability"]["nullity"] == 1
    assert "determined: l1^2·m1, l1·l2^-1, l1^2·m2" in capsys.readouterr().out
    # the plan restores the fitted parameters from cost.npz and gives the demos back
    with one_thread():
        main(["plan", "--config", str(recipe), "--output", str(tmp_path)])
    plans = np.load(tmp_path / "plan.npz")["x"]
    demos = DemoSet.load("data/pdp_arm/demos.npz").x.numpy()[:2]
    assert np.abs(plans - demos).max() <= 1e-8

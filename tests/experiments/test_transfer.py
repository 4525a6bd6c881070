"""``torchikkt reproduce transfer --quick``: a teacher outside the learner's features, scenes
outside the demos. The library learner recovers the teacher; the copying baselines miss the
moved constraints."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch
from helpers import restore_threads  # noqa: F401  (fixture)

from torchikkt.experiments import transfer, transfer_targets

pytestmark = [
    pytest.mark.usefixtures("restore_threads"),
    pytest.mark.skipif(
        importlib.util.find_spec("casadi") is None,
        reason="the teacher is planned by CasADi + IPOPT (torchikkt[bench])",
    ),
]


def tiny_run(monkeypatch):
    """``run(quick=True)`` made tinier for the suite: ``T = 12``, 3 training scenes and 1
    test scene per split, and the copying MLP and CIOC's L-BFGS cut short (their rows are
    checked only for what any copy does: missing the moved constraint)."""
    from functools import partial

    from torchikkt.baselines import SceneRegressor, fit_cioc

    monkeypatch.setattr(transfer, "QUICK_SIZES", (12, 3, 1))
    monkeypatch.setattr(transfer, "SceneRegressor", partial(SceneRegressor, steps=100))
    monkeypatch.setattr(transfer, "fit_cioc", partial(fit_cioc, max_iter=1))


def test_transfer_quick(tmp_path, monkeypatch):
    tiny_run(monkeypatch)
    rows = transfer.run(json_path=str(tmp_path / "rows.json"), out_dir=str(tmp_path), quick=True)
    assert json.loads((tmp_path / "rows.json").read_text()) == json.loads(json.dumps(rows))
    assert (tmp_path / "transfer_heights.png").stat().st_size > 10_000
    assert {r["task"] for r in rows} == {"plane"}  # the default task
    by = {(r["split"], r["method"]): r for r in rows}
    for split in transfer.SPLITS:
        library, fixed = by[split, "ikkt-library"], by[split, "ikkt-fixed"]
        # every IKKT learner keeps the moved constraints, the copying baselines do not
        rich = by[split, "ikkt-rich"]
        for r in (library, fixed, rich, by[split, "cioc-fixed"], by[split, "cioc-library"]):
            assert r["violation_max"] <= 1e-8
        for r in (library, fixed, rich):
            assert r["feasible"] == 1.0
        copying = ("mean-demo", "demo-blend", "dmp", "promp", "regressor")
        for name in copying + ("demo-blend-ik", "promp-ik"):
            assert by[split, name]["violation_max"] > 1e-3
        # quick has only the cheapest of the rich, kernel and neural learners
        assert (split, "ikkt-kernel") not in by and (split, "ikkt-neural") not in by
        # the whole library with per-step weights spans the teacher as well
        assert rich["fit_loss"] < 1e-18 and rich["teacher_cost_max"] < 1.01
        # the library's selected features express the teacher: its motions are the teacher's
        assert library["fit_loss"] < 1e-18 and library["rmse_median"] < 1e-6
        assert library["teacher_cost_max"] == pytest.approx(1.0, abs=1e-6)
        assert {"jerk", "axis_down"} <= set(library["selected"].split(", "))
        # the fixed features cannot: a residual, and plans away from the teacher's
        assert fixed["fit_loss"] > 1e-8 and fixed["rmse_median"] > 1e-3
        copies = ("mean-demo", "demo-blend", "dmp", "promp")
        best_copy = min(by[split, m]["dtw_mean"] for m in copies)
        assert library["dtw_mean"] < 0.9 * best_copy
    # the targets table reads these rows: on the quick span run every target holds
    (met,) = transfer_targets.targets(rows)
    assert (met["task"], met["arm"], met["teacher"]) == ("plane", "iiwa7", "span")
    assert met["constraints"] and met["dtw"] and met["interpolation"] and met["cost"], met


def test_scenes_are_seeded_and_split_by_the_table_drop():
    setup = transfer.make_setup("iiwa7", 16, "span")
    x0, y = transfer.draw_scenes(setup, 5, transfer.SPLITS["extrapolation"], seed=3)
    again = transfer.draw_scenes(setup, 5, transfer.SPLITS["extrapolation"], seed=3)
    torch.testing.assert_close(y, again[1], rtol=0, atol=0)
    tool = transfer.tool_points(setup, torch.stack([x0, x0], dim=1))[:, 0]
    target_z = y[:, 2]
    drop = torch.minimum(tool[:, 2], target_z) - y[:, 3]
    inside = [(lo <= d <= hi) for d in drop.tolist() for lo, hi in transfer.SPLITS["extrapolation"]]
    assert sum(inside) == 5  # every drop lies in one of the two outside ranges


def test_an_unknown_arm_is_a_config_error():
    from torchikkt.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown arm"):
        transfer.make_setup("atlas", 16, "span")


def test_the_elbow_of_the_outside_teacher_is_found_where_the_greedy_search_takes_proxies():
    """The planted case: the teacher's elbow term is the library member
    clear_table_link_4_30cm (and its hover a sum of the tool's 5 and 15 cm clearances). The
    greedy forward search takes link_7's clearance (a proxy of the tool with per-step
    weights, 1.8e-10) and cannot leave it; the search ranked by the whole library's fit
    finds the teacher's terms and fits them to rounding level."""
    from torchikkt.bench.ipopt import IpoptReference
    from torchikkt.kkt import select_features

    setup = transfer.make_setup("iiwa7", 16, "outside")  # the quick horizon, 4 demos
    reference = IpoptReference(setup.teacher, setup.teacher_problem)
    x0, y = transfer.draw_scenes(setup, 4, setup.train, 0)
    x = torch.stack([reference.solve(x0[b], y[b])["x"] for b in range(len(y))])
    got = select_features(setup.links, setup.constraints, x, y, base=("acceleration", "reach"))
    assert got.strategy == "ranked" and got.fit.loss < 1e-18
    assert {"clear_table_link_4_30cm", "jerk", "axis_down"} <= set(got.chosen)
    assert not any("link_7" in name for name in got.chosen)
    forward = got.finalists["forward"]
    assert any("link_7" in name for name in forward.features) and forward.loss > 1e-12

"""The targets table of the transfer experiment, on hand-made rows."""

import pytest

from torchikkt.experiments.transfer_targets import targets


def _row(split, method, feasible=1.0, violation=1e-12, dtw=1.0, median=1.0, worst=1.0):
    return {
        "task": "via",
        "arm": "iiwa7",
        "teacher": "span",
        "split": split,
        "method": method,
        "feasible": feasible,
        "violation_max": violation,
        "dtw_mean": dtw,
        "teacher_cost_median": median,
        "teacher_cost_max": worst,
    }


def _rows(change=None):
    rows = []
    for split in ("interpolation", "extrapolation"):
        rows += [
            _row(split, "ikkt-fixed", dtw=5.0, median=2.0, worst=3.0),
            _row(split, "ikkt-library", dtw=0.1, median=1.0, worst=1.05),
            _row(split, "cioc-fixed", dtw=2.0),
            _row(split, "mean-demo", feasible=0.0, violation=0.1, dtw=3.0),
            _row(split, "promp", feasible=0.25, violation=0.2, dtw=1.5),
        ]
    for (split, method), values in (change or {}).items():
        row = next(r for r in rows if (r["split"], r["method"]) == (split, method))
        row.update(values)
    return rows


def test_targets_met_when_every_figure_holds():
    (got,) = targets(_rows())
    assert (got["task"], got["arm"], got["teacher"]) == ("via", "iiwa7", "span")
    assert got["best"] == "ikkt-library" and got["baseline"] == "promp"
    assert got["dtw_ratio"] == pytest.approx(0.1 / 1.5)
    assert got["copies_feasible"] == 0.25 and got["ikkt_short"] == ""
    assert all(got[k] for k in ("constraints", "dtw", "interpolation", "cost"))


@pytest.mark.parametrize(
    ("change", "failed"),
    [
        # an IKKT learner short of a scene, though not the best one
        ({("extrapolation", "ikkt-fixed"): {"feasible": 0.875}}, "constraints"),
        ({("extrapolation", "ikkt-fixed"): {"violation_max": 2e-8}}, "constraints"),
        # a copy that happens to keep the constraints on every scene
        ({("extrapolation", "promp"): {"feasible": 1.0}}, "constraints"),
        # CIOC counts as a baseline: 10 % below it is needed
        ({("extrapolation", "cioc-fixed"): {"dtw_mean": 0.105}}, "dtw"),
        ({("interpolation", "ikkt-library"): {"dtw_mean": 1.6}}, "interpolation"),
        # the worst scene of either split counts
        ({("interpolation", "ikkt-library"): {"teacher_cost_max": 1.11}}, "cost"),
    ],
)
def test_each_target_fails_on_its_own_figure(change, failed):
    (got,) = targets(_rows(change))
    held = {k for k in ("constraints", "dtw", "interpolation", "cost") if got[k]}
    assert held == {"constraints", "dtw", "interpolation", "cost"} - {failed}


def test_the_short_learners_are_named():
    (got,) = targets(_rows({("extrapolation", "ikkt-fixed"): {"feasible": 0.5}}))
    assert got["ikkt_short"] == "ikkt-fixed" and got["ikkt_feasible"] == 0.5


def test_rows_without_a_split_or_baselines_are_refused():
    rows = [r for r in _rows() if r["split"] == "interpolation"]
    with pytest.raises(ValueError, match="both splits"):
        targets(rows)
    with pytest.raises(ValueError, match="baseline rows"):
        targets([r for r in _rows() if r["method"].startswith("ikkt-")])

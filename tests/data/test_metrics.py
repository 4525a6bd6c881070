"""Trajectory metrics against values computed by hand on tiny examples."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchikkt import NonFiniteError, ShapeError
from torchikkt.data.metrics import (
    dtw_distance,
    quadrilateral_areas,
    resample_curve,
    rmse,
    score,
    swept_error_area,
)

LOW = [(0.0, 0.0), (1.0, 0.0)]
HIGH = [(0.0, 1.0), (1.0, 1.0)]


def test_unit_square():
    # two parallel unit segments one apart: the swept area is the unit square
    assert swept_error_area(LOW, HIGH) == pytest.approx(1.0)
    assert rmse(LOW, HIGH) == pytest.approx(1.0)
    assert dtw_distance(LOW, HIGH) == pytest.approx(2.0)  # two aligned pairs, 1 each


def test_identical_curves_score_zero():
    a = np.cumsum(np.random.default_rng(0).normal(size=(20, 2)), axis=0)
    assert score(a, a) == {"dtw": 0.0, "sea": 0.0, "rmse": 0.0}
    assert score(torch.as_tensor(a), a.tolist())["dtw"] == 0.0


def test_dtw_by_hand():
    # costs |a_i - b_j|: [[0, 2], [1, 1], [2, 0]]; D(3, 2) = 0 + min(1, 3, 1) = 1
    assert dtw_distance([0.0, 1.0, 2.0], [0.0, 2.0]) == pytest.approx(1.0)
    # a pure time shift costs nothing
    assert dtw_distance([0.0, 0.0, 1.0], [0.0, 1.0, 1.0]) == 0.0
    # one sample against three: every pair is on the path
    assert dtw_distance([[0.0, 0.0]], [[3.0, 4.0], [0.0, 0.0], [0.0, 1.0]]) == pytest.approx(6.0)
    # symmetric
    a, b = np.random.default_rng(1).normal(size=(2, 7, 3))
    assert dtw_distance(a, b) == pytest.approx(dtw_distance(b, a))


def test_dtw_matches_the_textbook_double_loop():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(9, 2)), rng.normal(size=(6, 2))
    D = np.full((10, 7), np.inf)
    D[0, 0] = 0.0
    for i in range(1, 10):
        for j in range(1, 7):
            c = np.linalg.norm(a[i - 1] - b[j - 1])
            D[i, j] = c + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    assert dtw_distance(a, b) == pytest.approx(D[9, 6], rel=1e-12)


def test_sea_of_crossing_curves_counts_both_lobes():
    # b runs from (0, 1) to (1, -1) and crosses a at x = 0.5: two triangles of area 1/4
    assert swept_error_area(LOW, [(0.0, 1.0), (1.0, -1.0)]) == pytest.approx(0.5)
    # b reversed: the connecting segments cross at (0.5, 0.5): again two triangles of 1/4
    assert swept_error_area(LOW, [(1.0, 1.0), (0.0, 1.0)]) == pytest.approx(0.5)
    # a triangle: b collapses to a point
    assert swept_error_area(LOW, [(0.0, 2.0), (0.0, 2.0)]) == pytest.approx(1.0)


def test_sea_and_rmse_over_several_steps():
    a = np.stack([np.linspace(0, 4, 5), np.zeros(5)], axis=1)
    b = a + [0.0, 0.5]
    assert swept_error_area(a, b) == pytest.approx(2.0)  # 4 x 0.5
    assert rmse(a, b) == pytest.approx(0.5)
    # concave quadrilateral (0,0) (2,0) (1,1) (1,0.5): triangle of area 1 minus a notch of 1/4
    area = quadrilateral_areas(
        np.array([[0.0, 0.0]]),
        np.array([[2.0, 0.0]]),
        np.array([[1.0, 1.0]]),
        np.array([[1.0, 0.5]]),
    )
    assert area[0] == pytest.approx(0.75)


def test_different_lengths_are_resampled():
    a = [(0.0, 0.0), (2.0, 0.0)]
    b = [(0.0, 1.0), (1.0, 1.0), (2.0, 1.0)]
    assert rmse(a, b) == pytest.approx(1.0)
    assert swept_error_area(a, b) == pytest.approx(2.0)
    np.testing.assert_allclose(resample_curve(a, 3), [(0, 0), (1, 0), (2, 0)])
    np.testing.assert_allclose(resample_curve([[5.0]], 3), [[5.0]] * 3)


def test_bad_inputs():
    with pytest.raises(ShapeError, match="planar"):
        swept_error_area(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ShapeError, match="same dimension"):
        rmse(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(NonFiniteError):
        dtw_distance([[np.nan, 0.0]], [[0.0, 0.0]])
    with pytest.raises(ShapeError):
        rmse(np.zeros((0, 2)), np.zeros((2, 2)))
    assert np.isnan(score(np.zeros((2, 3)), np.ones((2, 3)))["sea"])


def _dtw_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Textbook DTW, cell by cell (independent of the library's anti-diagonal sweep)."""
    acc = np.full((len(a) + 1, len(b) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            d = float(np.linalg.norm(a[i - 1] - b[j - 1]))
            acc[i, j] = d + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[-1, -1])


def test_batched_dtw_matches_a_cell_by_cell_reference():
    """The batched sweep the LASA protocol scores with (and dtw_distance, which uses it)
    equals the textbook recursion row by row."""
    from torchikkt.data.metrics import dtw_distances

    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 17, 2)).cumsum(axis=1)
    b = rng.normal(size=(11, 2)).cumsum(axis=0)
    many = dtw_distances(a, b)
    assert many.shape == (4,)
    for k in range(4):
        want = _dtw_reference(a[k], b)
        assert many[k] == pytest.approx(want, rel=1e-12)
        assert dtw_distance(a[k], b) == pytest.approx(want, rel=1e-12)
    assert len(set(many.tolist())) == 4

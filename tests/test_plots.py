"""The PNG figures of torchikkt.plots as a person sees them: the panels, their titles and
labels, the curves drawn, and a decoded PNG of the figure's size that is not blank."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

from torchikkt.plots import (
    DPI,
    drawing,
    ee_paths_figure,
    joint_trajectories_figure,
    plot_ee_paths,
    plot_joint_trajectories,
    plot_trajectories,
    trajectories_figure,
)


def _paths(b: int, steps: int, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, steps, n, generator=g, dtype=torch.float64).cumsum(1)


def _png(path) -> np.ndarray:
    from matplotlib.image import imread

    return imread(path)


def test_joint_trajectories_one_panel_per_coordinate_with_the_time_axis_shared():
    x, ref = _paths(3, 9, 6), _paths(2, 9, 6, seed=1)
    names = [f"joint_{k}" for k in range(6)]
    fig = joint_trajectories_figure(x, names, ref, title="planned")
    axes = fig.axes
    assert len(axes) == 6  # no empty panel on the 2 x 4 grid
    assert [ax.get_title() for ax in axes] == names
    assert fig.get_suptitle() == "planned"
    for k, ax in enumerate(axes):
        assert len(ax.lines) == 2 + 3  # the references (grey) and the plans
        np.testing.assert_array_equal(ax.lines[2].get_ydata(), x[0, :, k].numpy())
        assert ax.get_shared_x_axes().joined(ax, axes[0])
    fig.canvas.draw()
    # time labels under the lowest panel of each column only: panels 0, 1 have one below
    labelled = [any(t.get_visible() and t.get_text() for t in ax.get_xticklabels()) for ax in axes]
    assert labelled == [False, False, True, True, True, True]


def test_ee_paths_from_above_and_from_the_side():
    p, ref = _paths(2, 7, 3), _paths(3, 7, 3, seed=2)
    fig = ee_paths_figure(p, ref, title="ee")
    above, side = fig.axes
    assert (above.get_title(), side.get_title()) == ("from above", "from the side")
    assert (above.get_xlabel(), above.get_ylabel()) == ("x (m)", "y (m)")
    assert (side.get_xlabel(), side.get_ylabel()) == ("x (m)", "z (m)")
    # per plan a path, its start and its end; the references first
    assert len(side.lines) == 3 + 2 * 3
    np.testing.assert_array_equal(side.lines[3].get_ydata(), p[0, :, 2].numpy())
    assert [t.get_text() for t in side.get_legend().get_texts()] == ["scene 0", "scene 1"]


def test_trajectories_in_the_plane_of_two_coordinates_or_against_time():
    x = _paths(2, 5, 3)
    fig = trajectories_figure(x, dims=(0, 2), title="plans")
    (ax,) = fig.axes
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) == ("x[0]", "x[2]", "plans")
    np.testing.assert_array_equal(ax.lines[1].get_xdata(), x[1, :, 0].numpy())
    (ax,) = trajectories_figure(x).axes
    assert ax.get_xlabel() == "time step t" and len(ax.lines) == 2 * 3


def test_the_files_are_pngs_of_the_figures_size_and_not_blank(tmp_path):
    x = _paths(2, 6, 5)
    files = [
        plot_trajectories(x, tmp_path / "plan.png", reference=x + 0.1, dims=(0, 1)),
        plot_ee_paths(x[..., :3], tmp_path / "ee_paths.png", reference=x[..., :3] - 0.1),
        plot_joint_trajectories(x, tmp_path / "joints.png", names=list("abcde")),
    ]
    sizes = [(7, 4), (9, 4), (3 * 4, 2.2 * 2)]
    for path, (w, h) in zip(files, sizes):
        image = _png(path)
        assert image.shape[:2] == (round(h * DPI), round(w * DPI))
        # white background, black text and axes, coloured curves: many colours, some dark
        rgb = (image[..., :3] * 255).astype(np.uint32)
        assert len(np.unique(rgb[..., 0] << 16 | rgb[..., 1] << 8 | rgb[..., 2])) > 50
        assert (image[..., :3].mean(-1) < 0.3).mean() > 0.001


def test_drawing_freezes_the_heap_once_and_leaves_a_frozen_one_alone():
    assert gc.get_freeze_count() == 0
    with drawing():
        frozen = gc.get_freeze_count()
        assert frozen > 0
        with drawing():  # nested: nothing changes
            assert gc.get_freeze_count() == frozen
        assert gc.get_freeze_count() == frozen
    assert gc.get_freeze_count() == 0
    gc.freeze()  # a process that froze its heap itself keeps it frozen
    try:
        with drawing():
            pass
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
    with pytest.raises(RuntimeError), drawing():  # unfrozen after an error too
        raise RuntimeError("while drawing")
    assert gc.get_freeze_count() == 0

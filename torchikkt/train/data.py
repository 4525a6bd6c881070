"""The Lightning DataModule over a demonstration file (:class:`~torchikkt.demos.DemoSet`)."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader

from ..config import resolve_input, resolve_output
from ..demos import DemoDataset, DemoSet, collate_demos
from ..errors import ConfigError

__all__ = ["DemoDataModule"]


class DemoDataModule(pl.LightningDataModule):
    """Demos from any demo file, split into training and held-out demos.

    The file is read by :func:`torchikkt.data.load_demos`, the loader of the exact fit's
    recipes: an ``.npz`` of :meth:`DemoSet.save`, an ``.h5`` / ``.hdf5`` file (robomimic
    layout; ``torchikkt[hdf5]``), a folder of ``.csv`` files, or a LeRobot dataset folder
    (``torchikkt[lerobot]``), with the same checks (the outlier check included) and the same
    loader options, given as a mapping ``{path: ..., OPTION: ...}`` as in a recipe's
    ``demos``.

    Nothing is read in ``__init__``; :meth:`setup` loads and splits the file (on every
    process under DDP; Lightning's distributed sampler then gives each process its shard of
    the training demos: make ``D_train`` a multiple of the number of processes, or the
    sampler repeats demos to even the shards out).

    Args:
        demos: path of a demo file or folder, or a mapping ``{path: ..., OPTION: ...}`` with
            the loader's options (``T``, ``format``, ``state_key``, ``scene_keys``,
            ``episodes``, ``check_outliers``, ...; not ``dtype``, which is this module's).
        val_demos: held-out demos: a count (the last ``k`` demos) or a list of indices.
        batch_size: demos per training step (``None``: all training demos, one step per
            epoch).
        shuffle: shuffle the training demos every epoch.
        num_workers: DataLoader workers (0: in the main process).
        dtype: ``"float64"`` or ``"float32"``.

    Attributes:
        train_set, val_set: the :class:`DemoSet` splits (after :meth:`setup`; ``val_set``
            is ``None`` without held-out demos).
    """

    def __init__(
        self,
        demos: str | dict[str, Any],
        val_demos: int | list[int] = 0,
        batch_size: int | None = None,
        shuffle: bool = False,
        num_workers: int = 0,
        dtype: str = "float64",
    ) -> None:
        super().__init__()
        if dtype not in ("float64", "float32"):
            raise ConfigError(f"data.dtype must be 'float64' or 'float32', got {dtype!r}")
        if batch_size is not None and batch_size < 1:
            raise ConfigError(f"data.batch_size must be ≥ 1 or null, got {batch_size}")
        self.path, self.options = _demos_spec(demos)
        self.save_hyperparameters()
        self.val_spec = val_demos
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.num_workers = num_workers
        self.dtype = getattr(torch, dtype)
        self.demos: DemoSet | None = None
        self.train_set: DemoSet | None = None
        self.val_set: DemoSet | None = None

    def setup(self, stage: str | None = None) -> None:
        """Load the demo file and split it (idempotent)."""
        if self.demos is not None:
            return
        # the path rule: the current folder, else beside the recipe (torchikkt.config)
        path = resolve_input(
            self.path,
            what="demos (data.demos)",
            hint=f"write it first, e.g. `python -m torchikkt.train.datasets reach2d --out "
            f"{resolve_output(self.path)}` for the reach2d recipes",
        )
        from ..data import load_demos  # the exact fit's loader: every format

        demos = load_demos(path, **self.options).to(self.dtype)
        d_count = demos.D
        if isinstance(self.val_spec, int):
            if not 0 <= self.val_spec < d_count:
                raise ConfigError(
                    f"data.val_demos={self.val_spec} must leave at least one of the {d_count} "
                    f"demos for training"
                )
            val = list(range(d_count - self.val_spec, d_count))
        else:
            val = sorted({int(i) % d_count for i in self.val_spec})
        train = [i for i in range(d_count) if i not in set(val)]
        if not train:
            raise ConfigError("data.val_demos holds out every demo; keep some for training")
        self.demos = demos
        self.train_indices, self.val_indices = train, val
        self.train_set = demos[train]
        self.val_set = demos[val] if val else None

    def _loader(self, demos: DemoSet, shuffle: bool, batch_size: int | None) -> DataLoader:
        return DataLoader(
            DemoDataset(demos),
            batch_size=batch_size or demos.D,
            shuffle=shuffle,
            collate_fn=collate_demos,
            num_workers=self.num_workers,
        )

    def train_data(self) -> DemoSet:
        """The training split.

        Raises:
            ConfigError: :meth:`setup` has not run yet.
        """
        if self.train_set is None:
            raise ConfigError(
                "DemoDataModule has no training split yet: call setup('fit') first (a "
                "Lightning Trainer does it)"
            )
        return self.train_set

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_data(), self.shuffle, self.batch_size)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            return []
        return self._loader(self.val_set, False, None)


def _demos_spec(demos: Any) -> tuple[str, dict[str, Any]]:
    """``(path, loader options)`` of ``data.demos``: a path or ``{path: ..., OPTION: ...}``."""
    if isinstance(demos, str) and demos:
        return demos, {}
    if isinstance(demos, dict) and isinstance(demos.get("path"), str) and demos["path"]:
        options = {k: v for k, v in demos.items() if k != "path"}
        if "dtype" in options:
            raise ConfigError(
                "data.demos: dtype is not a loader option here; set data.dtype ('float64' or "
                "'float32')"
            )
        return demos["path"], options
    raise ConfigError(
        f"data.demos must be a path or a mapping {{path: ..., OPTION: ...}} with the loader's "
        f"options (e.g. {{path: data/pusht, state_key: observation.state, T: 50}}), got "
        f"{demos!r}"
    )

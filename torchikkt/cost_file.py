"""The cost file ``torchikkt fit`` writes and ``torchikkt plan`` reads (``cost.npz``): the
cost's parameters, its weights per feature and active steps, and the learned constraint
parameters, versioned (:data:`WEIGHTS_SCHEMA`, :data:`WEIGHTS_VERSION`) and read without
pickles.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import cast

import numpy as np
import torch

from .costs.squared import SquaredFeatureCost
from .costs.weights import WeightMap
from .errors import InputFileError, SchemaError
from .io import atomic_write
from .problem import Problem

WEIGHTS_SCHEMA = "torchikkt.cost"
WEIGHTS_VERSION = 1


def save_cost(
    path: Path, cost: SquaredFeatureCost, recipe: str, problem: Problem | None = None
) -> None:
    """Write the cost's parameters (state dict) as a versioned ``.npz``; with ``problem``,
    also its learned constraint parameters (``constraint/<i>``, in
    :meth:`~torchikkt.problem.Problem.constraint_parameters` order)."""
    arrays = {
        "schema": np.array(WEIGHTS_SCHEMA),
        "version": np.array(WEIGHTS_VERSION),
        "recipe": np.array(recipe),
    }
    for i, prm in enumerate(problem.constraint_parameters() if problem is not None else []):
        arrays[f"constraint/{i}"] = prm.detach().cpu().numpy()
    for k, v in cost.state_dict().items():
        arrays["param/" + k] = v.detach().cpu().numpy()
    for f, w in zip(cost.features, cost.feature_weights()):
        arrays["weights/" + f.name] = w.detach().cpu().numpy()
        arrays["steps/" + f.name] = cast(WeightMap, cost.maps[f.name]).steps.cpu().numpy()

    def write(fh):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        fh.write(buf.getvalue())

    atomic_write(path, write)


def load_cost(
    path: Path, cost: SquaredFeatureCost, problem: Problem | None = None
) -> SquaredFeatureCost:
    """Load parameters written by :func:`save_cost` into a cost built from the same recipe
    (and, with ``problem``, the learned constraint parameters into its terms).

    Raises:
        InputFileError: no file at ``path`` (or a folder).
        SchemaError: not a cost file (truncated, text, pickled, another schema or version),
            or parameters that do not match the recipe's cost (names, shapes, active steps),
            or that are not finite, or negative weights.
    """
    import zipfile

    p = Path(path)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "does not exist"
        raise InputFileError(f"{p}: {what}; run `torchikkt fit` first, or pass --cost FILE")
    try:
        data = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise SchemaError(
            f"{p}: not a readable torchikkt cost file ({type(err).__name__}: {err}); it is "
            f"truncated or of another kind: fit again to rewrite it (`torchikkt fit`)"
        ) from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise SchemaError(f"{p}: holds a single array, not a torchikkt cost file (.npz)")
    try:
        with data:
            if "schema" not in data.files or str(data["schema"]) != WEIGHTS_SCHEMA:
                raise SchemaError(f"{p}: not a torchikkt cost file (schema {WEIGHTS_SCHEMA!r})")
            if int(data["version"]) > WEIGHTS_VERSION:
                raise SchemaError(
                    f"{p}: cost file version {int(data['version'])} is newer than "
                    f"this torchikkt ({WEIGHTS_VERSION}); upgrade torchikkt"
                )
            made_for = str(data["recipe"]) if "recipe" in data.files else "?"
            state = {k[6:]: torch.as_tensor(data[k]) for k in data.files if k.startswith("param/")}
            steps = {k[6:]: data[k] for k in data.files if k.startswith("steps/")}
            learned = [
                torch.as_tensor(data[k]) for k in sorted(data.files) if k.startswith("constraint/")
            ]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise SchemaError(
            f"{p}: a damaged cost file ({type(err).__name__}: {err}); fit again to rewrite it"
        ) from None
    if problem is not None and learned:
        params = problem.constraint_parameters()
        if [tuple(q.shape) for q in params] != [tuple(v.shape) for v in learned]:
            raise SchemaError(
                f"{p}: its learned constraint parameters do not match the recipe's "
                f"constraints; fit again with this recipe"
            )
        with torch.no_grad():
            for prm, value in zip(params, learned):
                prm.copy_(value.to(prm))
    want = cost.state_dict()
    if set(state) != set(want):
        raise SchemaError(
            f"{p}: its parameters {sorted(state)} (fitted for recipe {made_for!r}) do not match "
            f"the recipe's cost {sorted(want)}; fit again with this recipe"
        )
    for k, v in state.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise SchemaError(
                f"{p}: parameter {k!r} has shape {tuple(v.shape)}, the recipe's cost needs "
                f"{tuple(want[k].shape)} (fitted for recipe {made_for!r} with another horizon "
                f"or other active steps?); fit again with this recipe"
            )
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise SchemaError(f"{p}: parameter {k!r} holds NaN/inf; the file is damaged: fit again")
    for f in cost.features:
        have = steps.get(f.name)
        need = cast(WeightMap, cost.maps[f.name]).steps.cpu().numpy()
        if have is not None and (have.shape != need.shape or not np.array_equal(have, need)):
            raise SchemaError(
                f"{p}: feature {f.name!r} was fitted on steps {have.tolist()}, the recipe's "
                f"problem has it on steps {need.tolist()} (another horizon or times); fit "
                f"again with this recipe"
            )
    cost.load_state_dict(state)
    with torch.no_grad():
        for f, w in zip(cost.features, cost.feature_weights()):
            if bool((w < 0).any()):
                raise SchemaError(
                    f"{p}: feature {f.name!r} has negative weights (min {float(w.min()):.3g}); "
                    f"a squared-feature cost with a negative weight is unbounded below, so "
                    f"planning would diverge; the fit gives weights >= 0: fit again"
                )
    return cost

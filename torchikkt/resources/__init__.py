"""The shipped recipes (``recipes/*.yaml``) and demo data (``data/NAME/…``), wherever
torchikkt runs from.

In a source checkout they are the repository's ``recipes/`` and ``data/`` folders; a built
wheel carries copies of them inside this package (``torchikkt/resources/recipes`` and
``torchikkt/resources/data``, written by ``setup.py``'s build step), so that an installed
torchikkt can list its recipes and copy one, with the demos it reads, to a folder of the
user's (``torchikkt recipes list`` / ``torchikkt recipes copy NAME [DEST]``).

Shipped data files are the files directly inside ``data/NAME/`` with a suffix in
:data:`~torchikkt.resources.manifest.DATA_SUFFIXES` (demos, recordings, robot descriptions);
``data/figures`` (the README's images) is not shipped (:mod:`.manifest` decides, for the
build and for the checkout alike).
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError
from .manifest import data_files

__all__ = [
    "ShippedRecipe",
    "copy_recipe",
    "data_dir",
    "find_recipe",
    "recipe_dir",
    "shipped_recipes",
]

_HERE = Path(__file__).resolve().parent
_SUMMARY_WIDTH = 80


def _root(kind: str) -> Path:
    """``kind`` (``"recipes"`` or ``"data"``): the packaged copy, else the checkout's."""
    packaged = _HERE / kind
    if packaged.is_dir():
        return packaged
    return _HERE.parents[1] / kind


def recipe_dir() -> Path:
    """The folder of the shipped recipes (packaged copy or ``recipes/`` of a checkout)."""
    return _root("recipes")


def data_dir() -> Path:
    """The folder of the shipped data (packaged copy or ``data/`` of a checkout)."""
    return _root("data")


@dataclass(frozen=True)
class ShippedRecipe:
    """A recipe that ships with torchikkt.

    Attributes:
        name: the file stem (``point2d`` for ``point2d.yaml``).
        path: where the recipe file is.
        kind: ``"exact"`` (a torchikkt recipe) or ``"lightning"`` (a LightningCLI recipe).
        summary: the first sentence of the file's leading comment (at most 80 characters).
        data: the shipped data files it reads, relative paths as written in the recipe
            (``data/point2d/demos.npz``).
    """

    name: str
    path: Path
    kind: str
    summary: str
    data: tuple[str, ...]


def _strings(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        return [s for v in node.values() for s in _strings(v)]
    if isinstance(node, list):
        return [s for v in node for s in _strings(v)]
    return []


def _safe_yaml(text: str) -> Any:
    """``yaml.safe_load`` with libyaml's safe loader where PyYAML has it (10x faster: the
    listing parses every shipped recipe, and ``torchikkt recipes list`` should answer at
    once); the same safe subset of YAML either way (no Python tags)."""
    loader_class = getattr(yaml, "CSafeLoader", None)
    if loader_class is None:
        return yaml.safe_load(text)
    loader = loader_class(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _shipped_data() -> set[str]:
    """``data/…`` paths of every shipped data file (what a recipe may read)."""
    return {f"data/{f.as_posix()}" for f in data_files(data_dir())}


def _describe(path: Path, shipped: set[str]) -> ShippedRecipe:
    text = path.read_text()
    comments = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        comments.append(line.lstrip("#").strip())
    # the first sentence of the leading comment, on one line
    para = " ".join(c for c in comments if c)
    summary = re.split(r"(?<=\.)\s+(?=[A-Z])|:\s", para, maxsplit=1)[0]
    if len(summary) > _SUMMARY_WIDTH:
        summary = summary[: _SUMMARY_WIDTH - 1].rstrip() + "…"
    data = _safe_yaml(text)
    data = data if isinstance(data, dict) else {}
    kind = "lightning" if {"model", "data", "trainer"} & set(data) else "exact"
    reads = tuple(dict.fromkeys(s for s in _strings(data) if s in shipped))
    return ShippedRecipe(path.stem, path, kind, summary, reads)


def shipped_recipes() -> list[ShippedRecipe]:
    """Every shipped recipe, sorted by name."""
    shipped = _shipped_data()
    return [_describe(p, shipped) for p in sorted(recipe_dir().glob("*.yaml"))]


def find_recipe(name: str) -> ShippedRecipe:
    """The shipped recipe ``name`` (with or without ``.yaml``).

    Raises:
        ConfigError: no shipped recipe has that name (the message lists them).
    """
    stem = name[:-5] if name.endswith(".yaml") else name
    path = recipe_dir() / f"{stem}.yaml"
    if not path.is_file():
        names = [r.name for r in shipped_recipes()]
        raise ConfigError(f"no shipped recipe {name!r}; shipped recipes: {names}")
    return _describe(path, _shipped_data())


def copy_recipe(name: str, dest: str | Path = ".", *, overwrite: bool = False) -> list[Path]:
    """Copy a shipped recipe and the data files it reads to ``dest``.

    The recipe goes to ``dest/NAME.yaml`` and each data file to ``dest/data/…`` under its
    path in the recipe, so the copy runs from ``dest`` as the repository's recipe runs from
    the repository root (an exact-fit recipe also finds its data from any folder, since its
    paths fall back to the recipe's folder).

    Args:
        name: a shipped recipe (see :func:`shipped_recipes`).
        dest: the target folder (created when missing).
        overwrite: replace files that exist.

    Returns:
        The files written, the recipe first.

    Raises:
        ConfigError: an unknown recipe, or a target file that exists without ``overwrite``.
    """
    recipe = find_recipe(name)
    dest = Path(dest)
    root = data_dir()
    pairs = [(recipe.path, dest / recipe.path.name)]
    pairs += [(root / rel[len("data/") :], dest / rel) for rel in recipe.data]
    clash = [str(target) for _, target in pairs if target.exists()]
    if clash and not overwrite:
        raise ConfigError(
            f"not overwriting {clash}; remove them, choose another folder, or pass --force"
        )
    for source, target in pairs:
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
    return [target for _, target in pairs]

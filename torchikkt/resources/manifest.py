"""Which repository files a wheel carries as package data (no imports beyond the standard
library: ``setup.py`` loads this file before torchikkt is installed)."""

from __future__ import annotations

import re
from pathlib import Path

DATA_SUFFIXES = (".npz", ".csv", ".h5", ".hdf5", ".urdf", ".yaml", ".json", ".md")
"""Suffixes of the files of ``data/NAME/`` that a wheel carries."""

EXCLUDED_DATA = ("figures",)
"""Folders of ``data/`` that stay in the repository (the README's images)."""


def recipe_files(root: Path) -> list[Path]:
    """The shipped recipes of ``root`` (a ``recipes/`` folder), relative to it."""
    return sorted(p.relative_to(root) for p in root.glob("*.yaml")) if root.is_dir() else []


def data_files(root: Path) -> list[Path]:
    """The shipped data files of ``root`` (a ``data/`` folder), relative to it: the files
    directly inside ``data/NAME/`` with a suffix in :data:`DATA_SUFFIXES`."""
    if not root.is_dir():
        return []
    out: list[Path] = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir() and p.name not in EXCLUDED_DATA):
        out += [
            f.relative_to(root)
            for f in sorted(sub.iterdir())
            if f.is_file() and f.suffix in DATA_SUFFIXES
        ]
    return out


_IMAGE = re.compile(r"!\[([^\]]*)\]\((?!https?://)([^)\s]+)\)")


def package_readme(text: str) -> str:
    """The README as a package index shows it: images with a relative path (which no index
    page can resolve) become a line of text naming the figure and its file in the source
    repository; images with absolute URLs stay."""
    return _IMAGE.sub(lambda m: f"*[figure: {m.group(1)} — `{m.group(2)}` in the source]*", text)
